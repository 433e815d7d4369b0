"""Figures of simulation results (matplotlib, no GUI): shared by ``etpo simulate --plot`` and
``etpo reproduce``.

Figures are built on :class:`matplotlib.figure.Figure` directly, not through ``pyplot``, so no
global backend state is touched and nothing needs a display; :func:`save_figure` writes PNG
through the Agg canvas.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from etpo.design_tool.simulation import SimulationResult
from etpo.shared.errors import InputError

__all__ = [
    "FIGURE_FORMATS",
    "bound_figure",
    "check_figure_path",
    "packets_figure",
    "plot_inter_event_times",
    "plot_state",
    "save_figure",
    "simulation_figure",
]

#: File suffixes a figure may be written as.
FIGURE_FORMATS = (".png", ".svg", ".pdf")
#: Above this many events the inter-event plot shows markers only (vertical lines get slow).
_STEM_LIMIT = 2000


def check_figure_path(path: str | Path) -> Path:
    """Validate a figure's output path before any work is done (suffix, existing directory)."""
    p = Path(path)
    if p.suffix.lower() not in FIGURE_FORMATS:
        raise InputError(f"plot file {str(p)!r} must end in one of {', '.join(FIGURE_FORMATS)}")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"plot file {str(p)!r}: directory {str(parent)!r} does not exist")
    return p


def save_figure(fig: Figure, path: str | Path, *, dpi: int = 100) -> Path:
    """Write ``fig`` to ``path`` (format from the suffix)."""
    p = check_figure_path(path)
    try:
        fig.savefig(p, dpi=dpi, bbox_inches="tight")
    except OSError as exc:
        raise InputError(f"cannot write plot file {str(p)!r}: {exc.strerror}") from None
    return p


def plot_state(ax: Axes, result: SimulationResult, i: int, *, unit_scale: float = 1.0) -> None:
    """State ``x_i`` with its upper and lower estimates and their midpoint on ``ax``."""
    t = result.t
    ax.plot(t, result.x[:, i] * unit_scale, color="black", lw=1.6, label=f"${_tex(result, i)}$")
    ax.plot(t, result.upper[:, i] * unit_scale, color="tab:red", lw=1.1, ls="--", label="upper")
    ax.plot(t, result.lower[:, i] * unit_scale, color="tab:blue", lw=1.1, ls="--", label="lower")
    ax.plot(t, result.mid[:, i] * unit_scale, color="tab:green", lw=1.0, ls=":", label="midpoint")
    ax.fill_between(t, result.lower[:, i] * unit_scale, result.upper[:, i] * unit_scale, color="0.85", lw=0)
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=7, ncols=4)


def plot_inter_event_times(ax: Axes, result: SimulationResult) -> None:
    """Inter-event time ``t_{k+1} - t_k`` at ``t_{k+1}``, with Theorem 2's bound if it applies."""
    times = result.event_times
    iet = np.diff(times)
    if iet.size:
        if iet.size <= _STEM_LIMIT:
            ax.vlines(times[1:], 0 if np.min(iet) > 0 else np.min(iet), iet, color="tab:purple", lw=0.8)
        ax.plot(times[1:], iet, "o", color="tab:purple", ms=3, label=f"{iet.size} events")
    bound = result.metrics.zeno_bound
    if bound is not None:
        ax.axhline(bound, color="tab:orange", lw=1.0, ls="--", label=f"Theorem 2 bound {bound:.4f} s")
    if iet.size and np.min(iet) > 0 and np.max(iet) / np.min(iet) > 1e3:
        ax.set_yscale("log")
    else:
        ax.set_ylim(bottom=0)
    ax.set_xlim(0, result.settings.horizon)
    ax.set_ylabel("inter-event time [s]")
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=7)


def simulation_figure(
    result: SimulationResult,
    *,
    title: str | None = None,
    states: Sequence[int] | None = None,
    unit_scale: float = 1.0,
    unit_label: str | None = None,
) -> Figure:
    """States and estimates (one panel per state) above the inter-event times.

    Parameters
    ----------
    result : SimulationResult
    title : str, optional
    states : sequence of int, optional
        Which states to draw (default all, at most 6).
    unit_scale, unit_label : optional
        Multiply states by ``unit_scale`` and label the axis with ``unit_label`` (e.g. ``100``, ``"cm"``).
    """
    sysm = result.design.system
    idx = list(range(min(sysm.n, 6))) if states is None else list(states)
    fig = Figure(figsize=(7.0, 1.9 * (len(idx) + 1) + 0.4))
    axes = fig.subplots(len(idx) + 1, 1, sharex=True)
    for ax, i in zip(axes[:-1], idx, strict=True):
        plot_state(ax, result, i, unit_scale=unit_scale)
        unit = unit_label or sysm.state_units[i]
        ax.set_ylabel(f"{sysm.state_names[i]}" + (f" [{unit}]" if unit else ""))
    plot_inter_event_times(axes[-1], result)
    axes[-1].set_xlabel("t [s]")
    m = result.metrics
    law = result.design.law
    head = title or f"{sysm.name}: alpha = {law.alpha:g}, beta = {law.beta:g}, rule {law.rule}"
    fig.suptitle(f"{head}\n{m.events} events, bracket {'held' if m.bracket_held else 'BROKEN'}", fontsize=9)
    fig.tight_layout()
    return fig


def bound_figure(
    alphas: np.ndarray,
    bounds: np.ndarray,
    *,
    series: Sequence[tuple[str, Sequence[float], Sequence[float], str]] = (),
    title: str = "Minimum positive bound on the inter-event time",
) -> Figure:
    """Theorem 2's ``F(alpha)`` against ``alpha``, plus point series ``(label, alphas, values, marker)``."""
    fig = Figure(figsize=(6.0, 3.6))
    ax = fig.subplots()
    ax.plot(alphas, bounds, color="tab:orange", lw=1.5, label=r"$F(\alpha) = \alpha / ((\alpha + 1)\,\|A\|_2)$")
    for label, xs, ys, marker in series:
        ax.plot(xs, ys, marker, ms=6, ls="none", label=label)
    ax.set_xlabel(r"$\alpha$")
    ax.set_ylabel("inter-event time [s]")
    ax.set_title(title, fontsize=9)
    ax.set_ylim(bottom=0)
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    return fig


def packets_figure(labels: Sequence[str], counts: Sequence[int], *, title: str) -> Figure:
    """Bar chart of transmission counts (event-based against periodic)."""
    fig = Figure(figsize=(6.0, 3.2))
    ax = fig.subplots()
    bars = ax.bar(range(len(labels)), counts, color=["tab:green", "tab:red", "tab:gray", "tab:blue"][: len(labels)])
    for b, c in zip(bars, counts, strict=True):
        ax.annotate(str(c), (b.get_x() + b.get_width() / 2, b.get_height()), ha="center", va="bottom", fontsize=8)
    ax.set_xticks(range(len(labels)), labels, fontsize=8)
    ax.set_ylabel("transmissions")
    ax.set_title(title, fontsize=9)
    ax.grid(True, axis="y", lw=0.3)
    fig.tight_layout()
    return fig


def _tex(result: SimulationResult, i: int) -> str:
    """``H1`` -> ``H_{1}`` for mathtext labels."""
    return re.sub(r"^(.*?)(\d+)$", r"\1_{\2}", result.design.system.state_names[i])
