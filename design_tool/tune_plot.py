"""Figures of the accuracy search: transmissions against guaranteed accuracy, one curve per law.

``etpo tune --plot`` draws every evaluated point of one search (:func:`tune_figure`);
``etpo bench accuracy`` draws, per scenario, the fewest transmissions each law needs at each
accuracy level (:func:`levels_figure`). Built on :class:`matplotlib.figure.Figure`, no pyplot.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from etpo.design_tool.tune import TuneResult

__all__ = ["levels_figure", "tune_figure"]


def tune_figure(result: TuneResult) -> Figure:
    """Transmissions against ``achieved / bound`` (the worst requirement) of every guaranteed point, per law;
    with an input band search one curve per band, the band each law chose drawn solid, the others faint."""
    fig = Figure(figsize=(7, 4.5))
    ax = fig.add_subplot()
    spec = result.spec
    for i, (kind, lr) in enumerate(result.laws.items()):
        color = f"C{i % 10}"
        pts = [p for p in lr.points if p.valid and np.all(np.isfinite(p.achieved))]
        bands = list(dict.fromkeys(p.input_band for p in pts))
        chosen = lr.best.input_band if lr.best is not None else None
        for band in bands:
            curve = sorted((p for p in pts if p.input_band == band), key=lambda p: p.value)
            mine = band == chosen or len(bands) == 1
            label = kind if band is None or len(bands) == 1 else f"{kind} (input band {band:.3g})"
            ax.plot(
                [spec.worst_ratio(p.achieved) for p in curve], [p.sends for p in curve], "o-" if mine else "o:",
                ms=3, color=color, alpha=1.0 if mine else 0.3, label=label if mine else None,
            )  # fmt: skip
        if lr.best is not None:
            ax.plot([spec.worst_ratio(lr.best.achieved)], [lr.best.sends], "*", ms=12, color=color)
    ax.axvline(1.0, color="k", lw=0.8, ls="--")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(f"guaranteed half-width / bound (worst of {spec.text}; <= 1 meets it)")
    ax.set_ylabel("transmissions")
    ax.set_title(f"etpo tune on the {result.scenario} (star: each law's best)")
    ax.legend(fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    return fig


def levels_figure(
    levels: Sequence[float], sends: Mapping[str, Sequence[float | None]], *, title: str, xlabel: str
) -> Figure:
    """Fewest transmissions per law (``None``: no parameter met it) at each accuracy level."""
    fig = Figure(figsize=(7, 4.5))
    ax = fig.add_subplot()
    for name, ys in sends.items():
        xs = [lv for lv, y in zip(levels, ys, strict=True) if y is not None]
        vals = [y for y in ys if y is not None]
        style = "s--" if "ZOH" in name else "o-"
        ax.plot(xs, vals, style, ms=4, label=name)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.invert_xaxis()  # tighter accuracy to the right
    ax.set_xlabel(xlabel)
    ax.set_ylabel("transmissions")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    return fig
