"""Figures of simulation results and sweeps (matplotlib, no GUI): shared by ``etpo simulate --plot``,
``etpo reproduce``, ``etpo sweep --plot`` and ``etpo demo --plot``.

Figures are built on :class:`matplotlib.figure.Figure` directly, not through ``pyplot``, so no
global backend state is touched and nothing needs a display; :func:`save_figure` writes PNG
through the Agg canvas.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from etpo.design_tool.simulation import SimulationResult
from etpo.shared.design_file import Design
from etpo.shared.errors import InputError

__all__ = [
    "FIGURE_FORMATS",
    "bound_figure",
    "check_figure_path",
    "demo_figure",
    "packets_figure",
    "plot_bracket",
    "plot_inter_event_times",
    "plot_inter_events",
    "plot_state",
    "save_figure",
    "simulation_figure",
    "sweep_figure",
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


def plot_bracket(
    ax: Axes,
    truth: tuple[np.ndarray, np.ndarray],
    bracket: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    *,
    label: str,
    unit_scale: float = 1.0,
) -> None:
    """A true state ``truth = (t, x)`` and its estimates ``bracket = (t, lower, upper, midpoint)`` on ``ax``.

    The two may be on different time grids (the demo's truth is recomputed, its estimates are
    what the observer published).
    """
    t_x, x = truth
    t_e, lower, upper, mid = bracket
    ax.plot(t_x, x * unit_scale, color="black", lw=1.6, label=label)
    ax.plot(t_e, upper * unit_scale, color="tab:red", lw=1.1, ls="--", label="upper")
    ax.plot(t_e, lower * unit_scale, color="tab:blue", lw=1.1, ls="--", label="lower")
    ax.plot(t_e, mid * unit_scale, color="tab:green", lw=1.0, ls=":", label="midpoint")
    ax.fill_between(t_e, lower * unit_scale, upper * unit_scale, color="0.85", lw=0)
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=7, ncols=4)


def plot_state(ax: Axes, result: SimulationResult, i: int, *, unit_scale: float = 1.0) -> None:
    """State ``x_i`` with its upper and lower estimates and their midpoint on ``ax``."""
    t = result.t
    bracket = (t, result.lower[:, i], result.upper[:, i], result.mid[:, i])
    plot_bracket(ax, (t, result.x[:, i]), bracket, label=f"${_tex(result.design, i)}$", unit_scale=unit_scale)


def plot_inter_events(ax: Axes, times: np.ndarray, horizon: float, bound: float | None = None) -> None:
    """Inter-event time ``t_{k+1} - t_k`` at ``t_{k+1}`` for event ``times``, with Theorem 2's ``bound`` if given."""
    times = np.asarray(times, dtype=float)
    iet = np.diff(times)
    if iet.size:
        if iet.size <= _STEM_LIMIT:
            ax.vlines(times[1:], 0 if np.min(iet) > 0 else np.min(iet), iet, color="tab:purple", lw=0.8)
        ax.plot(times[1:], iet, "o", color="tab:purple", ms=3, label=f"{iet.size} events")
    if bound is not None:
        ax.axhline(bound, color="tab:orange", lw=1.0, ls="--", label=f"Theorem 2 bound {bound:.4f} s")
    if iet.size and np.min(iet) > 0 and np.max(iet) / np.min(iet) > 1e3:
        ax.set_yscale("log")
    else:
        ax.set_ylim(bottom=0)
    ax.set_xlim(0, horizon)
    ax.set_ylabel("inter-event time [s]")
    ax.grid(True, lw=0.3)
    if iet.size or bound is not None:
        ax.legend(loc="best", fontsize=7)


def plot_inter_event_times(ax: Axes, result: SimulationResult) -> None:
    """Inter-event time ``t_{k+1} - t_k`` at ``t_{k+1}``, with Theorem 2's bound if it applies."""
    plot_inter_events(ax, result.event_times, result.settings.horizon, result.metrics.zeno_bound)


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


def demo_figure(
    design: Design,
    truth: tuple[np.ndarray, np.ndarray],
    estimates: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    sample_times: np.ndarray,
    *,
    title: str,
) -> Figure:
    """One panel per state (at most 6): truth and bracket, with the sample instants; then inter-event times.

    Parameters
    ----------
    design : Design
    truth : (t (k,), X (k, n))
        The true state.
    estimates : (t (m,), lower (m, n), upper (m, n), midpoint (m, n))
        The observer's estimates, sorted by time.
    sample_times : (s,) array
        Plant times of the samples the sensor sent (a tick on every state panel).
    title : str
    """
    sysm = design.system
    idx = list(range(min(sysm.n, 6)))
    fig = Figure(figsize=(7.0, 1.9 * (len(idx) + 1) + 0.4))
    axes = fig.subplots(len(idx) + 1, 1, sharex=True)
    t_x, X = truth
    t_e, lower, upper, mid = estimates
    for ax, i in zip(axes[:-1], idx, strict=True):
        plot_bracket(ax, (t_x, X[:, i]), (t_e, lower[:, i], upper[:, i], mid[:, i]), label=f"${_tex(design, i)}$")
        for t in sample_times:
            ax.axvline(t, color="tab:purple", lw=0.5, alpha=0.4)
        unit = sysm.state_units[i]
        ax.set_ylabel(f"{sysm.state_names[i]}" + (f" [{unit}]" if unit else ""))
    plot_inter_events(axes[-1], sample_times, float(design.scenario.horizon))
    axes[-1].set_xlabel("t [s] (vertical lines: samples sent)")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig


def sweep_figure(rows: Sequence[Mapping[str, Any]], *, title: str) -> Figure:
    """``etpo sweep``'s rows against alpha: Theorem 2's bound (and the simulated minimum inter-event
    time), the certified decay rate, and the simulated event count when the rows have it.

    Failed rows (``feasible`` false) are left out and named in the title.
    """
    ok = [r for r in rows if r.get("feasible", False)]
    failed = [r["alpha"] for r in rows if not r.get("feasible", False)]
    alphas = np.array([r["alpha"] for r in ok], dtype=float)

    def col(key: str) -> np.ndarray:
        return np.array([np.nan if r.get(key) is None else float(r[key]) for r in ok], dtype=float)

    has_events = any("events" in r for r in ok)
    fig = Figure(figsize=(6.0, 2.2 * (3 if has_events else 2) + 0.4))
    axes = fig.subplots(3 if has_events else 2, 1, sharex=True)
    axes[0].plot(alphas, col("zeno_bound"), "o-", color="tab:orange", ms=4, label="Theorem 2 bound")
    if any("min_iet" in r for r in ok):
        axes[0].plot(alphas, col("min_iet"), "s", color="tab:purple", ms=4, label="simulated min inter-event time")
    axes[0].set_ylabel("inter-event time [s]")
    axes[1].plot(alphas, col("decay_rate"), "o-", color="tab:green", ms=4, label="certified decay rate")
    axes[1].set_ylabel("decay [1/s]")
    if has_events:
        axes[2].plot(alphas, col("events"), "o-", color="tab:blue", ms=4, label="events in the scenario")
        axes[2].set_ylabel("events")
    for ax in axes:
        ax.grid(True, lw=0.3)
        ax.legend(loc="best", fontsize=7)
    axes[-1].set_xlabel(r"$\alpha$")
    note = f" (no design for alpha {', '.join(f'{a:g}' for a in failed)})" if failed else ""
    fig.suptitle(title + note, fontsize=9)
    fig.tight_layout()
    return fig


def _tex(design: Design, i: int) -> str:
    """``H1`` -> ``H_{1}`` for mathtext labels."""
    return re.sub(r"^(.*?)(\d+)$", r"\1_{\2}", design.system.state_names[i])
