"""Error against samples sent, one curve per sampling policy (offline sweeps and their plot).

Each curve sweeps its policy's knob on one design (one plant, initial state and estimates, and
one gain ``L``): ``alpha`` for the event law (both rules), the period for periodic sampling, the
deadband for send-on-delta. Every point is one exact offline run
(:func:`etpo.design_tool.simulation.simulate`, the code the services run), so the curves are the
mathematical trade-off; the networked measurements of the packet benchmark are drawn on top and
must fall on them. Two error measures: the IAE of etpo's point estimate (the bracket's midpoint)
and of the zero-order-hold Luenberger estimate of the same transmissions
(:func:`etpo.benchmarks.accuracy.zoh_luenberger`). Sweeping ``alpha`` keeps ``L`` fixed: the bracket
stays guaranteed for any ``alpha`` (it needs ``L >= 0`` and ``A - L C`` Metzler only), although
Theorem 1's certificate was computed for the case's own ``alpha``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from etpo.benchmarks.accuracy import point_accuracy, zoh_luenberger
from etpo.design_tool.simulation import simulate
from etpo.shared.design_file import Design
from etpo.shared.errors import EtpoError
from etpo.shared.sensor_core import SampleSource

__all__ = ["CURVES", "ParetoPoint", "plot_pareto", "sweep"]

#: Curve id -> legend label.
CURVES = {
    "event": "event law, etpo rule (alpha swept)",
    "event-literal": "event law, paper's literal rule (alpha swept)",
    "periodic": "periodic (period swept)",
    "deadband": "send-on-delta (deadband swept)",
}
_ALPHAS_FULL = (0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0, 2.0, 4.0, 8.0)
_ALPHAS_QUICK = (0.3, 4.0)
_MAX_TRANSMISSIONS = 5000


@dataclass(frozen=True)
class ParetoPoint:
    """One offline run: the curve, its knob value, transmissions and the two errors."""

    curve: str
    knob: float
    transmissions: int
    iae: float
    max_error: float
    zoh_iae: float
    zoh_max_error: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _point(design: Design, curve: str, knob: float, **kw: Any) -> ParetoPoint:
    res = simulate(design, max_events=_MAX_TRANSMISSIONS, **kw)
    zoh = point_accuracy(design, res.t, zoh_luenberger(design, res.events, res.t))
    m = res.metrics
    return ParetoPoint(curve, float(knob), m.transmissions, m.iae, m.max_error, zoh.iae, zoh.max_error)


def sweep(design: Design, *, quick: bool) -> list[ParetoPoint]:
    """Offline points of every curve of :data:`CURVES` for ``design`` (its gain and scenario)."""
    T = design.scenario.horizon
    counts = (3, 30) if quick else (2, 3, 5, 10, 20, 50, 100, 200, 500, 1000)
    points = []
    for a in _ALPHAS_QUICK if quick else _ALPHAS_FULL:
        for curve, rule in (("event", "positive"), ("event-literal", "paper")):
            try:
                points.append(_point(design.with_law(alpha=a, rule=rule), curve, a))
            except EtpoError:
                continue  # a law firing without bound is no point on a trade-off curve
    for k in counts:
        points.append(_point(design, "periodic", T / k, policy="periodic", period=T / k))
    _, _, Y = SampleSource(design).trajectory(T / 2000)
    y_range = float(np.max(np.abs(Y - Y[0])))
    for f in (0.5, 0.1) if quick else (0.8, 0.5, 0.3, 0.1, 0.05, 0.03, 0.01, 0.005, 0.003):
        d = f * y_range
        try:
            points.append(_point(design, "deadband", d, policy="deadband", deadband=d))
        except EtpoError:
            continue
    return points


def plot_pareto(
    points: Sequence[ParetoPoint],
    measured: Sequence[dict[str, Any]],
    path: Path,
    *,
    title: str,
    dpi: int = 100,
) -> Path:
    """Two panels (etpo midpoint, ZOH Luenberger): IAE against transmissions, log-log; measured rows on top.

    ``measured`` are rows of the packet benchmark (``samples_sent``, ``label``, ``accuracy``, ``zoh``).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), sharey=False)
    markers = {"event": "o", "event-literal": "s", "periodic": "^", "deadband": "D"}
    for ax, key, zkey, name in (
        (axes[0], "iae", "accuracy", "etpo point estimate (bracket midpoint)"),
        (axes[1], "zoh_iae", "zoh", "zero-order-hold Luenberger estimate"),
    ):
        for curve, label in CURVES.items():
            pts = sorted((p for p in points if p.curve == curve), key=lambda p: p.transmissions)
            if pts:
                ax.plot(
                    [p.transmissions for p in pts],
                    [getattr(p, key) for p in pts],
                    marker=markers[curve],
                    markersize=4,
                    linewidth=1.2,
                    label=label,
                )
        for row in measured:
            acc = row.get(zkey)
            if acc is None or not row.get("samples_sent"):
                continue
            ax.plot(row["samples_sent"], acc["iae"], "k*", markersize=10, zorder=5)
            ax.annotate(row["tag"], (row["samples_sent"], acc["iae"]), fontsize=7, xytext=(4, 4),
                        textcoords="offset points")  # fmt: skip
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("samples sent (t0 included)")
        ax.set_ylabel("IAE of ||estimate - x||_2")
        ax.set_title(name, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].plot([], [], "k*", label="measured over Zenoh (this run)")
    axes[0].legend(fontsize=7, loc="best")
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
