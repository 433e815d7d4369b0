"""Equal-budget baselines: a periodic period and a send-on-delta deadband with ``N`` transmissions.

Periodic: transmissions at ``0, P, 2P, ... <= T`` number ``floor(T / P) + 1``, so ``P = T / (N - 1)``
gives exactly ``N``.

Send-on-delta (policy ``deadband``): the count ``N(d)`` of the exact sensor
(:class:`~etpo.shared.sensor_core.SampleSource`, which the sensor service runs) is a non-increasing step
function of the deadband ``d``, but one exact count costs about a millisecond per event. The
plateau ``{d : N(d) = N}`` is therefore located on a dense sampled trajectory first (a cheap,
vectorised count), its geometric midpoint is taken -- the point furthest from both steps, where
grid effects cannot change the count -- and the count is then confirmed with the exact sensor.
If the confirmation disagrees (a step within the grid's resolution), a bisection on exact counts
finishes the job.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from etpo.shared.design_file import Design
from etpo.shared.errors import InputError
from etpo.shared.sensor_core import SampleSource

__all__ = ["DeadbandTuning", "budget_period", "deadband_count_on_grid", "exact_count", "tune_deadband"]

#: Points of the dense trajectory the plateau is searched on.
_GRID_POINTS = 200_000
_MAX_HALVINGS = 60
_BISECTIONS = 80
_EXACT_BISECTIONS = 16


@dataclass(frozen=True)
class DeadbandTuning:
    """Result of :func:`tune_deadband`.

    Attributes
    ----------
    deadband : float
    transmissions : int
        Exact count at ``deadband`` (``t0`` included); equals the target unless no deadband hits it.
    target : int
    exact_evaluations : int
        Runs of the exact sensor spent (the grid search is not counted).
    plateau : tuple of float
        ``(d_low, d_high)``: the grid's estimate of the deadbands giving the target count.
    """

    deadband: float
    transmissions: int
    target: int
    exact_evaluations: int
    plateau: tuple[float, float]


def budget_period(horizon: float, transmissions: int) -> float:
    """The period whose periodic sensor sends ``transmissions`` samples over ``[0, horizon]``."""
    if transmissions < 2:
        raise InputError(f"an equal-budget periodic baseline needs at least 2 transmissions, got {transmissions}")
    return horizon / (transmissions - 1)


def deadband_count_on_grid(Y: np.ndarray, d: float) -> int:
    """Send-on-delta transmissions on a sampled output ``Y`` (rows in time order), ``t0`` included.

    A transmission happens at the first row where ``|y_i - y_i(t_k)| > d`` for some ``i``.
    """
    count, k = 1, 0
    n = Y.shape[0]
    while True:
        ref = Y[k]
        start, width, hit = k + 1, 1024, -1
        # Growing windows: the cost is proportional to the distance to the next crossing.
        while start < n:
            stop = min(n, start + width)
            out = np.flatnonzero(np.any(np.abs(Y[start:stop] - ref) > d, axis=1))
            if out.size:
                hit = start + int(out[0])
                break
            start, width = stop, 2 * width
        if hit < 0:
            return count
        k = hit
        count += 1


def exact_count(design: Design, d: float) -> int:
    """Transmissions of the exact send-on-delta sensor with deadband ``d`` (``t0`` included)."""
    return sum(1 for _ in SampleSource(design, policy="deadband", deadband=d))


def _edge(count: Callable[[float], int], lo: float, hi: float, accept: Callable[[int], bool]) -> float:
    """The boundary between ``lo`` (``accept`` false) and ``hi`` (true), by geometric bisection."""
    for _ in range(_BISECTIONS):
        if hi / lo < 1 + 1e-12:
            break
        mid = math.sqrt(lo * hi)
        if accept(count(mid)):
            hi = mid
        else:
            lo = mid
    return hi


def tune_deadband(design: Design, target: int) -> DeadbandTuning:
    """A deadband with ``target`` transmissions (``t0`` included) on ``design``'s scenario.

    Raises
    ------
    InputError
        If ``target < 1`` or the output does not vary over the horizon.
    """
    if target < 1:
        raise InputError(f"the deadband target must be at least 1 transmission, got {target}")
    T = design.scenario.horizon
    source = SampleSource(design)
    _, _, Y = source.trajectory(T / _GRID_POINTS)
    y_range = float(np.max(np.abs(Y - Y[0])))
    if y_range <= 0:
        raise InputError("the output is constant over the horizon: no deadband can reach the budget")

    def grid(d: float) -> int:
        return deadband_count_on_grid(Y, d)

    hi = 2.0 * y_range  # nothing ever leaves the band: 1 transmission
    lo = hi
    for _ in range(_MAX_HALVINGS):
        lo /= 2.0
        if grid(lo) > target:
            break
    # Plateau [d_low, d_high): d_low is the smallest d with count <= target, d_high the smallest with < target.
    d_low = _edge(grid, lo, hi, lambda n: n <= target)
    d_high = _edge(grid, lo, hi, lambda n: n < target)
    evaluations = 0

    def exact(d: float) -> int:
        nonlocal evaluations
        evaluations += 1
        return exact_count(design, d)

    # Without a plateau on the grid (two crossings merge at one step) no deadband gives the
    # target: take the count just above it, the side that favours the baseline.
    d = math.sqrt(d_low * d_high) if d_high > d_low * (1 + 1e-9) else d_low * (1 - 1e-6)
    n = exact(d)
    if n != target and d_high > d_low * (1 + 1e-9):
        # The grid missed a step: bisect on exact counts around the grid's estimate.
        a, b = (d, d_high * 1.5) if n > target else (d_low / 1.5, d)
        for _ in range(_EXACT_BISECTIONS):
            mid = math.sqrt(a * b)
            m = exact(mid)
            if abs(m - target) < abs(n - target) or (m == n and m > target):
                d, n = mid, m
            if m == target:
                break
            if m > target:
                a = mid
            else:
                b = mid
    return DeadbandTuning(float(d), int(n), int(target), evaluations, (float(d_low), float(d_high)))
