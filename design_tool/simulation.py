"""The offline runner: sensor (:class:`~etpo.shared.sensor_core.SampleSource`) and observer
(:class:`~etpo.shared.observer.BracketObserver`) in one process, no network.

Every transmission ``(t_k, y(t_k))`` of the sensor is applied to the observer in plant-time
order; between transmissions the observer is propagated exactly, so the traces on the dense
grid and the values at the event times are the mathematical ones (up to round-off). The
result carries the metrics the CLI, the paper reproduction, the sweep's event column, the
benchmarks and the services' tests compare against:

.. math::

    m_{up} = \\min_{t, i} (\\hat x_i(t) - x_i(t)), \\qquad
    m_{lo} = \\min_{t, i} (x_i(t) - \\underline x_i(t)),

taken over the dense grid, every event time and the horizon, the point-estimate error
``e(t) = ||(\\hat x + \\underline x)/2 - x||_2`` (its final value, maximum and integral
``IAE = \\int_0^T e\\,dt``), and the Theorem-2 bound ``alpha / ((alpha + 1) ||A||_2)`` next to the
measured minimum inter-event time.

For a design with declared bounds the run also reports which declared assumption failed, and
when (``failed_assumptions``: what the observer saw, plus the offline check of the true state
against the declared range); any such failure makes ``guaranteed`` false.

This module is pure: no printing, no files, no plots.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from etpo.design_tool.certificate import matrix_two_norm
from etpo.design_tool.coupled_certificate import coupled_checks
from etpo.shared.assumptions import Failure
from etpo.shared.design_file import Design
from etpo.shared.errors import InputError
from etpo.shared.event_law import REASON_NAMES, TRIGGER_INITIAL, TRIGGER_LATE, Event
from etpo.shared.observer import BracketObserver, bracket_tolerance
from etpo.shared.sensor_core import DEFAULT_GRID_POINTS, SampleSource, bracket_guarantee

__all__ = [
    "DEFAULT_GRID_POINTS",
    "SimulationMetrics",
    "SimulationResult",
    "SimulationSettings",
    "bracket_guarantee",
    "event_columns",
    "simulate",
    "zeno_bound",
]


@dataclass(frozen=True)
class SimulationSettings:
    """How a run was made (everything :func:`simulate` was given, resolved)."""

    policy: str
    monitor: str
    h: float
    period: float
    deadband: float
    plant: str
    noise_std: float
    seed: int
    horizon: float
    grid_step: float
    x0: tuple[float, ...]
    xhat0: tuple[float, ...]
    xlow0: tuple[float, ...]

    def to_dict(self) -> dict[str, Any]:
        return {
            "policy": self.policy,
            "monitor": self.monitor,
            "h": self.h,
            "period": self.period,
            "deadband": self.deadband,
            "plant": self.plant,
            "noise_std": self.noise_std,
            "seed": self.seed,
            "horizon": self.horizon,
            "grid_step": self.grid_step,
            "x0": list(self.x0),
            "xhat0": list(self.xhat0),
            "xlow0": list(self.xlow0),
        }


@dataclass(frozen=True)
class SimulationMetrics:
    """The numbers of one run.

    Attributes
    ----------
    events : int
        Triggered transmissions after ``t0`` (the initial one at ``t0`` not counted), as the
        paper's Table 1 counts them.
    transmissions : int
        All transmissions, ``t0`` included (``events + 1``).
    event_times : tuple of float
        Times of the triggered transmissions.
    min_inter_event_time : float or None
        ``min_k (t_{k+1} - t_k)`` over all transmissions, ``t0`` included; None without events.
    zeno_bound : float or None
        Theorem 2's ``alpha / ((alpha + 1) ||A||_2)`` (``event`` policy only).
    min_upper_margin, min_lower_margin : float
        ``min (upper - x)`` and ``min (x - lower)`` over states, dense grid, event times and horizon.
    final_error : float
        ``||mid(T) - x(T)||_2`` at the horizon.
    iae : float
        ``int_0^T ||mid - x||_2 dt`` (trapezoid on the dense grid).
    max_error : float
        ``max_t ||mid - x||_2`` on the dense grid and at the event times.
    final_width : float
        ``max_i (upper_i - lower_i)`` at the horizon: how tight the bracket has become.
    late_half_width : tuple of float
        Per state, ``max (upper_i - lower_i) / 2`` over the dense grid for ``t >= late_from``: the accuracy
        the bracket keeps once settled (guaranteed when :attr:`guaranteed` is).
    late_from : float
        The settling time those maxima start at (default half the horizon).
    bracket_held : bool
        Both margins ``>= -tol`` with ``tol = 1e-9 max(1, max |x|, max |upper|)`` (round-off).
    guaranteed : bool
        Whether the theory promises the bracket for this run (see :func:`bracket_guarantee`).
    guarantee_notes : tuple of str
        Why it does not, one reason each.
    failed_assumptions : tuple of Failure
        Declared assumptions the run showed to fail, first time each: what the observer saw
        (:class:`~etpo.shared.assumptions.AssumptionMonitor`) and the true state leaving the
        declared range. Any of them withdraws :attr:`guaranteed`.
    unverified_assumptions : tuple of Failure
        Assumptions the observer alone could not verify (its upper edge above ``x_max``), first time each.
    reasons : dict
        Count of transmissions per trigger reason name.
    """

    events: int
    transmissions: int
    event_times: tuple[float, ...]
    min_inter_event_time: float | None
    zeno_bound: float | None
    min_upper_margin: float
    min_lower_margin: float
    final_error: float
    iae: float
    max_error: float
    final_width: float
    bracket_held: bool
    guaranteed: bool
    guarantee_notes: tuple[str, ...]
    reasons: dict[str, int] = field(default_factory=dict)
    late_half_width: tuple[float, ...] = ()
    late_from: float = 0.0
    failed_assumptions: tuple[Failure, ...] = ()
    unverified_assumptions: tuple[Failure, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {
            "events": self.events,
            "transmissions": self.transmissions,
            "event_times": list(self.event_times),
            "min_inter_event_time": self.min_inter_event_time,
            "zeno_bound": self.zeno_bound,
            "min_upper_margin": self.min_upper_margin,
            "min_lower_margin": self.min_lower_margin,
            "final_error": self.final_error,
            "iae": self.iae,
            "max_error": self.max_error,
            "final_width": self.final_width,
            "late_half_width": list(self.late_half_width),
            "late_from": self.late_from,
            "bracket_held": self.bracket_held,
            "guaranteed": self.guaranteed,
            "guarantee_notes": list(self.guarantee_notes),
            "failed_assumptions": [f.to_dict() for f in self.failed_assumptions],
            "unverified_assumptions": [f.to_dict() for f in self.unverified_assumptions],
            "reasons": dict(self.reasons),
        }


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """Events, dense traces and metrics of one offline run.

    Attributes
    ----------
    design : Design
        The design that ran (with the run's scenario and event law).
    settings : SimulationSettings
    events : tuple of Event
        Every transmission, the initial one (``seq = 0``) first.
    t : (N,) ndarray
        Dense grid ``0, dt, 2 dt, ...`` (``dt = settings.grid_step``).
    x, upper, lower, mid : (N, n) ndarray
        True state, upper and lower estimates and their midpoint on the grid.
    y : (N, r) ndarray
        Noiseless output ``C x`` on the grid.
    metrics : SimulationMetrics
    """

    design: Design
    settings: SimulationSettings
    events: tuple[Event, ...]
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    upper: np.ndarray
    lower: np.ndarray
    mid: np.ndarray
    metrics: SimulationMetrics

    @property
    def event_times(self) -> np.ndarray:
        """Times of all transmissions, ``t0`` included."""
        return np.array([e.t for e in self.events])

    @property
    def inter_event_times(self) -> np.ndarray:
        """``t_{k+1} - t_k`` for every pair of consecutive transmissions."""
        return np.diff(self.event_times)

    def summary(self) -> dict[str, Any]:
        """JSON-serialisable metrics, settings, event law and design id (no traces)."""
        return {
            **self.metrics.to_dict(),
            "design_id": self.design.design_id,
            "event_law": self.design.law.to_dict(),
            **({"law_dynamics": checks} if (checks := coupled_checks(self.design)) else {}),
            "settings": self.settings.to_dict(),
            "log": [
                {"seq": e.seq, "t": e.t, "y": [float(v) for v in e.y], "reason": e.reason_name, "output": e.output}
                for e in self.events
            ],
        }


def late_half_width(t: np.ndarray, upper: np.ndarray, lower: np.ndarray, settle: float) -> tuple[float, ...]:
    """Per column, ``max (upper - lower) / 2`` over the rows with ``t >= settle`` (the last row if none is).

    Raises
    ------
    InputError
        If ``settle`` is not a finite number.
    """
    if not np.isfinite(settle):
        raise InputError(f"the settling time must be a finite number of seconds, got {settle}")
    late = t >= settle
    if not late.any():
        late = t == t[-1]
    return tuple(float(v) for v in (0.5 * (upper[late] - lower[late])).max(axis=0))


def zeno_bound(design: Design) -> float:
    """Theorem 2's lower bound on the inter-event time, ``alpha / ((alpha + 1) ||A||_2)``."""
    a = design.law.alpha
    return float(a / ((a + 1.0) * matrix_two_norm(design.system.A)))


def event_columns(design: Design) -> dict[str, Any]:
    """Extra columns for ``etpo sweep`` (``sweep_rows(..., extra=event_columns)``): one exact run of the
    design's own scenario -- triggered events, minimum inter-event time, whether the bracket held,
    and the final point-estimate error."""
    m = simulate(design).metrics
    return {
        "events": m.events,
        "min_iet": m.min_inter_event_time,
        "bracket_held": m.bracket_held,
        "final_error": m.final_error,
    }


def simulate(
    design: Design,
    *,
    policy: str = "event",
    monitor: str = "exact",
    h: float = 1e-3,
    period: float = 1.0,
    deadband: float = 0.0,
    plant: str = "linear",
    noise_std: float = 0.0,
    seed: int = 0,
    x0: Any = None,
    xhat0: Any = None,
    horizon: float | None = None,
    grid: float | None = None,
    max_events: int = 100_000,
    clip_noise: bool = False,
    settle: float | None = None,
) -> SimulationResult:
    """Run the sensor and the observer of ``design`` together and measure the bracket.

    Parameters
    ----------
    design : Design
    policy, monitor, h, period, deadband, plant, noise_std, seed
        Passed to :class:`~etpo.shared.sensor_core.SampleSource` (see there).
    x0, xhat0 : array_like or str, optional
        Overrides of the true initial state and of the initial upper estimate.
    horizon : float, optional
        Override of the scenario's horizon in seconds.
    grid : float, optional
        Step of the dense trace in seconds (default ``horizon / 2000``).
    max_events : int
        A run with more transmissions stops with :class:`~etpo.shared.sensor_core.ZenoError`.
    clip_noise : bool
        Clip the noise to the design's declared bound (see :class:`~etpo.shared.sensor_core.SampleSource`).
    settle : float, optional
        The settling time of :attr:`SimulationMetrics.late_half_width` (default half the horizon).

    Returns
    -------
    SimulationResult

    Raises
    ------
    InputError
        On any invalid value (wrong length or negative ``x0``, NaN, unknown policy ...).
    """
    scenario = design.scenario.with_overrides(x0=x0, xhat0=xhat0, horizon=horizon)
    design = design.with_scenario(scenario)
    T = scenario.horizon
    step = T / DEFAULT_GRID_POINTS if grid is None else float(grid)
    if not np.isfinite(step) or step <= 0:
        raise InputError(f"grid step must be a positive number of seconds, got {grid}")
    if T / step > 5_000_000:
        raise InputError(f"grid step {step:g} s gives more than 5e6 points over {T:g} s; use a coarser grid")
    source = SampleSource(
        design,
        policy=policy,
        period=period,
        deadband=deadband,
        monitor=monitor,
        h=h,
        plant=plant,
        noise_std=noise_std,
        seed=seed,
        max_events=max_events,
        clip_noise=clip_noise,
    )
    observer = BracketObserver(design)
    events = tuple(source)
    policy, period = source.policy, source.period  # the periodic law runs the periodic policy

    ts, X, Y = source.trajectory(step)
    N, n = X.shape
    U = np.full((N, n), np.nan)
    Lo = np.full((N, n), np.nan)
    ev_up, ev_lo, ev_x = np.empty((len(events), n)), np.empty((len(events), n)), np.empty((len(events), n))
    switches = design.scenario.input
    for k, ev in enumerate(events):
        observer.apply(ev.t, ev.y)
        est = observer.estimate()
        ev_up[k], ev_lo[k], ev_x[k] = est.upper, est.lower, source.state_at(ev.t)
        # Grid points from this event up to (not including) the next one belong to this interval;
        # input switches split it further so that every piece is one cached-power march.
        t_next = events[k + 1].t if k + 1 < len(events) else T
        j1 = int(np.ceil(t_next / step - 1e-9)) - 1 if k + 1 < len(events) else N - 1
        starts = [int(np.ceil(t / step - 1e-9)) for t in (ev.t, *switches.switch_times(ev.t, t_next))]
        ends = [j - 1 for j in starts[1:]] + [min(j1, N - 1)]
        for ja, jb in zip(starts, ends, strict=True):
            if jb >= ja:
                _fill_grid(observer, U, Lo, ja, jb, step)
    if np.isnan(U).any() or np.isnan(Lo).any():  # every grid point belongs to exactly one interval
        raise RuntimeError("internal error: the dense grid was not covered by the inter-event intervals")
    end = observer.estimate(max(T, observer.t))  # the last grid point may exceed T by round-off
    x_end = source.final_state

    mid = 0.5 * (U + Lo)
    err = np.linalg.norm(mid - X, axis=1)
    ev_err = np.linalg.norm(0.5 * (ev_up + ev_lo) - ev_x, axis=1)
    up_margin = min(float(np.min(U - X)), float(np.min(ev_up - ev_x)), float(np.min(end.upper - x_end)))
    lo_margin = min(float(np.min(X - Lo)), float(np.min(ev_x - ev_lo)), float(np.min(x_end - end.lower)))
    tol = float(bracket_tolerance(np.stack([X, U])))

    late_from = 0.5 * T if settle is None else float(settle)
    times = np.array([e.t for e in events])
    triggered = [e for e in events if e.reason != TRIGGER_INITIAL]
    notes = bracket_guarantee(
        design, policy=policy, monitor=monitor, plant=plant, noise_std=noise_std, h=h, clip_noise=clip_noise
    )
    late = sum(1 for e in events if e.reason == TRIGGER_LATE)
    if late:
        notes.append(f"{late} LATE event(s): the output left the band during the minimum inter-event time")
    # The offline check of the truth: the true state against the declared range (grid and events).
    seen = observer.assumptions
    seen.check_states(ts, X)
    seen.check_states(times, ev_x)
    metrics = SimulationMetrics(
        events=len(triggered),
        transmissions=len(events),
        event_times=tuple(float(e.t) for e in triggered),
        min_inter_event_time=float(np.min(np.diff(times))) if len(times) > 1 else None,
        zeno_bound=zeno_bound(design) if policy == "event" else None,
        min_upper_margin=up_margin,
        min_lower_margin=lo_margin,
        final_error=float(np.linalg.norm(end.midpoint - x_end)),
        iae=float(np.trapezoid(err, ts) + 0.5 * (err[-1] + np.linalg.norm(end.midpoint - x_end)) * (T - ts[-1])),
        max_error=float(max(np.max(err), np.max(ev_err))),
        final_width=float(np.max(end.upper - end.lower)),
        late_half_width=late_half_width(ts, U, Lo, late_from),
        late_from=late_from,
        bracket_held=bool(up_margin >= -tol and lo_margin >= -tol),
        guaranteed=not notes and seen.guaranteed,
        guarantee_notes=tuple(notes),
        reasons=dict(Counter(REASON_NAMES.get(e.reason, str(e.reason)) for e in events)),
        failed_assumptions=seen.failed,
        unverified_assumptions=seen.unverified,
    )
    settings = SimulationSettings(
        policy=policy,
        monitor=monitor,
        h=float(h),
        period=float(period),
        deadband=float(deadband),
        plant=plant,
        noise_std=float(noise_std),
        seed=int(seed),
        horizon=float(T),
        grid_step=float(step),
        x0=tuple(float(v) for v in scenario.x0),
        xhat0=tuple(float(v) for v in scenario.xhat0),
        xlow0=tuple(float(v) for v in scenario.xlow0),
    )
    return SimulationResult(design, settings, events, ts, X, Y, U, Lo, mid, metrics)


def _fill_grid(observer: BracketObserver, U: np.ndarray, Lo: np.ndarray, ja: int, jb: int, step: float) -> None:
    """Estimates at grid points ``ja..jb`` (all before the next event) into ``U`` and ``Lo``.

    Advancing the observer inside an inter-event interval is harmless: its held drive does not
    change until the next sample is applied.
    """
    observer.advance(max(ja * step, observer.t))
    _, Ug, Lg = observer.estimates_on_grid(jb * step, step)
    m = min(len(Ug), jb - ja + 1)
    U[ja : ja + m], Lo[ja : ja + m] = Ug[:m], Lg[:m]
    for j in range(ja + m, jb + 1):  # float rounding of the grid length: fill the rest point by point
        e = observer.estimate(max(j * step, observer.t))
        U[j], Lo[j] = e.upper, e.lower
