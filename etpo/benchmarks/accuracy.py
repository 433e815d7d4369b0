"""Estimation error of an estimate stream, and the zero-order-hold Luenberger baseline.

The error of a point estimate ``m(t)`` is ``e(t) = ||m(t) - x(t)||_2`` against the true state of the
noiseless linear plant (recomputed here from the design's scenario, exactly as the sensor computed
it). Over the stream's times ``t_0 < t_1 < ... < t_M``

.. math::

    \\mathrm{IAE} = \\sum_j \\tfrac12 (e(t_j) + e(t_{j+1})) (t_{j+1} - t_j), \\qquad
    e_{max} = \\max_j e(t_j),

the trapezoid rule on the times the observer published (its grid plus every sample time), the
same rule :func:`etpo.design_tool.simulation.simulate` applies to its dense grid. A *bracket
violation* is a time where ``lower <= x <= upper`` fails by more than round-off
(``1e-9 max(1, |x|_inf)``).

Baseline: the etpo observer's point estimate is the midpoint of a bracket driven by the band's
edges ``beta y_k`` and ``y_k / (1 + alpha)``. A periodic or send-on-delta sensor keeps no such band,
so for those policies the textbook estimator is the Luenberger observer fed the held sample,

.. math::

    \\dot{\\tilde x} = (A - L C) \\tilde x + B u + L y(t_k), \\qquad t \\in [t_k, t_{k+1}),

with the same gain ``L`` and the same initial point estimate ``(xhat0 + xlow0) / 2``:
:func:`zoh_luenberger` computes it exactly (matrix exponentials) from the same transmissions.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from etpo.shared.design_file import Design
from etpo.shared.event_law import Event
from etpo.shared.observer import bracket_tolerance
from etpo.shared.propagation import AffineFlow
from etpo.shared.sensor_core import SampleSource
from etpo.shared.wire import EstimateMessage

__all__ = ["Accuracy", "point_accuracy", "stream_accuracy", "zoh_luenberger"]


@dataclass(frozen=True)
class Accuracy:
    """Error of a point estimate over a set of times (and of the bracket, if one was given).

    Attributes
    ----------
    iae, max_error, final_error : float
    points : int
        Distinct times evaluated.
    t_first, t_last : float
        The times covered.
    violations : int or None
        Times where ``lower <= x <= upper`` fails beyond round-off (None without a bracket).
    min_margin : float or None
        ``min_t min_i min(upper_i - x_i, x_i - lower_i)``.
    """

    iae: float
    max_error: float
    final_error: float
    points: int
    t_first: float
    t_last: float
    violations: int | None = None
    min_margin: float | None = None

    def to_dict(self) -> dict[str, float | int | None]:
        return asdict(self)


def _truth(design: Design, ts: np.ndarray) -> np.ndarray:
    """True states at ``ts``: grid-aligned times from one exact march, the others one by one.

    Estimate streams are mostly a uniform grid plus the sample times. ``state_at`` costs a matrix
    exponential per call (every step is new); the march over the grid reuses one step. The grid
    step is the most frequent spacing of ``ts``; a time within ``1e-10 max(T, 1)`` of a grid point
    takes that point's state (the state moves by ``|x'| 1e-10`` in that time).
    """
    source = SampleSource(design)
    T = source.horizon
    ts = np.minimum(np.asarray(ts, dtype=float), T)
    out = np.empty((len(ts), design.system.n))
    on_grid = np.zeros(len(ts), dtype=bool)
    spacings, counts = np.unique(np.round(np.diff(ts), 12), return_counts=True)
    if spacings.size and spacings[np.argmax(counts)] > 0:
        step = float(spacings[np.argmax(counts)])
        grid_t, grid_x, _ = source.trajectory(step)
        j = np.rint(ts / step).astype(int)
        on_grid = (j < len(grid_t)) & (np.abs(j * step - ts) <= 1e-10 * max(T, 1.0))
        out[on_grid] = grid_x[j[on_grid]]
    for i in np.flatnonzero(~on_grid):
        out[i] = source.state_at(float(ts[i]))
    return out


def point_accuracy(design: Design, ts: np.ndarray, estimates: np.ndarray) -> Accuracy:
    """IAE, maximum and final error of the point estimates ``estimates[j]`` at increasing ``ts[j]``."""
    ts = np.asarray(ts, dtype=float)
    err = np.linalg.norm(np.asarray(estimates) - _truth(design, ts), axis=1)
    iae = float(np.trapezoid(err, ts)) if len(ts) > 1 else 0.0
    return Accuracy(iae, float(np.max(err)), float(err[-1]), len(ts), float(ts[0]), float(ts[-1]))


def stream_accuracy(design: Design, messages: Sequence[EstimateMessage]) -> Accuracy:
    """Accuracy of the midpoints an observer published, and its bracket violations.

    Per plant time the last message counts: the observer publishes a real-time grid point again,
    corrected, when a sample for an earlier time arrives after it (``etpo.observer_service.state``).

    Raises
    ------
    ValueError
        If ``messages`` is empty.
    """
    latest = {float(m.t): m for m in messages}
    if not latest:
        raise ValueError("no estimates to evaluate")
    ts = np.array(sorted(latest))
    up = np.array([latest[t].upper for t in ts])
    lo = np.array([latest[t].lower for t in ts])
    mid = np.array([latest[t].midpoint for t in ts])
    X = _truth(design, ts)
    err = np.linalg.norm(mid - X, axis=1)
    margin = np.minimum(up - X, X - lo).min(axis=1)
    tol = bracket_tolerance(X, axis=1)
    iae = float(np.trapezoid(err, ts)) if len(ts) > 1 else 0.0
    return Accuracy(
        iae,
        float(np.max(err)),
        float(err[-1]),
        len(ts),
        float(ts[0]),
        float(ts[-1]),
        violations=int(np.count_nonzero(margin < -tol)),
        min_margin=float(np.min(margin)),
    )


def zoh_luenberger(design: Design, events: Sequence[Event], ts: np.ndarray) -> np.ndarray:
    """The zero-order-hold Luenberger estimate at the increasing times ``ts`` (one row each).

    ``events`` are the transmissions in time order; the held sample switches at each ``t_k``
    (before the first one the observer runs open loop, held output 0). Steps are split at the
    known input's switch times, so the propagation is exact.
    """
    sysm = design.system
    L = design.L
    flow = AffineFlow(sysm.dense_A() - L @ sysm.C)
    inputs = design.scenario.input
    sc = design.scenario
    z = 0.5 * (np.asarray(sc.xhat0, dtype=float) + np.asarray(sc.xlow0, dtype=float))
    y_held = np.zeros(sysm.r)
    t = 0.0
    out = np.empty((len(ts), sysm.n))
    k = 0

    def advance(z: np.ndarray, t0: float, t1: float) -> np.ndarray:
        for a, b in itertools.pairwise([t0, *inputs.switch_times(t0, t1), t1]):
            bu = sysm.B @ inputs.at(a) if sysm.B.shape[1] else np.zeros(sysm.n)
            z = flow.propagate(z, b - a, bu + L @ y_held)
        return z

    for j, s in enumerate(np.asarray(ts, dtype=float)):
        while k < len(events) and events[k].t <= s:
            z = advance(z, t, events[k].t)
            t = events[k].t
            y_held = np.asarray(events[k].y, dtype=float)
            k += 1
        z = advance(z, t, float(s))
        t = float(s)
        out[j] = z
    return out
