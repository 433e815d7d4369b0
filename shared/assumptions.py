"""Honest status: which declared assumption a run has shown to fail, and when.

A robust bracket is guaranteed only while every declared bound holds (docs/design.md, "Robust
bracket"). Some failures are visible to the observer itself:

* a reading outside the sensor's declared range ``[y_min, y_max]`` (a reading *at* a limit is a
  saturated one, which proves a one-sided bound, and is fine);
* a band edge at or beyond the range: the sensor could not have seen the output leave the band
  there, so the band proves nothing on that side;
* an empty intersection of the bracket with a reading: some model, disturbance or noise bound
  (or the prior box) is wrong;
* the bracket leaving the declared state range: ``lower_i > x_max_i`` (or ``upper_i < x_min_i``)
  *proves* the state left it, so the interval model no longer covers the plant. An upper edge
  above ``x_max_i`` (or a lower edge below ``x_min_i``) only means the range is *unverified*
  there: the true state may still be inside, and the guarantee stands on that assumption.

A simulator, which knows the true state, adds :meth:`AssumptionMonitor.check_state`. The monitor is
pure: it records the first time each named assumption failed and never changes a bracket.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from etpo.shared.uncertainty import Uncertainty

__all__ = ["AssumptionMonitor", "Failure"]

#: Relative allowance before an edge counts as outside the declared state range (outward rounding).
_RTOL = 1e-9


@dataclass(frozen=True)
class Failure:
    """One declared assumption seen to fail (``proven``) or left unverified, first at time ``t``.

    Attributes
    ----------
    name : str
        What failed, e.g. ``"state range x_max[1]"``, ``"noise, disturbance or model bound"``.
    t : float
        Plant time of the first occurrence.
    proven : bool
        ``False``: not shown to fail, but no longer verified by what the observer sees.
    detail : str
        The numbers that showed it.
    """

    name: str
    t: float
    proven: bool = True
    detail: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "t": float(self.t), "detail": self.detail}


class AssumptionMonitor:
    """Collects :class:`Failure` records from what an observer (or a simulator) sees.

    Parameters
    ----------
    bounds : Uncertainty or None
        The declaration; ``None`` (an exactly known plant) checks nothing but what the caller adds.
    """

    def __init__(self, bounds: Uncertainty | None) -> None:
        self.bounds = bounds
        self._first: dict[str, Failure] = {}

    # -- results ------------------------------------------------------------------------------
    @property
    def failed(self) -> tuple[Failure, ...]:
        """Assumptions shown to fail, first occurrence each, in time order."""
        return tuple(sorted((f for f in self._first.values() if f.proven), key=lambda f: f.t))

    @property
    def unverified(self) -> tuple[Failure, ...]:
        """Assumptions the observer could no longer verify (not shown to fail), in time order."""
        return tuple(sorted((f for f in self._first.values() if not f.proven), key=lambda f: f.t))

    @property
    def failures(self) -> tuple[Failure, ...]:
        """Every record, proven and unverified, in time order."""
        return tuple(sorted(self._first.values(), key=lambda f: f.t))

    @property
    def guaranteed(self) -> bool:
        """No declared assumption has been shown to fail."""
        return not self.failed

    def record(self, name: str, t: float, *, proven: bool = True, detail: str = "") -> None:
        """Note a failure (only its first occurrence is kept; a proven one replaces an unverified one)."""
        old = self._first.get(name)
        if old is None or (proven and not old.proven):
            self._first[name] = Failure(name, float(t), proven, detail)

    # -- checks -------------------------------------------------------------------------------
    def check_reading(self, t: float, y: np.ndarray) -> None:
        """A reading outside the sensor's declared range contradicts the declaration."""
        if self.bounds is None:
            return
        y = np.asarray(y, dtype=float)
        for i in np.flatnonzero(y > self.bounds.y_max):
            self.record(f"sensor range y_max[{i}]", t, detail=f"reading {y[i]:.6g} > y_max {self.bounds.y_max[i]:.6g}")
        for i in np.flatnonzero(y < self.bounds.y_min):
            self.record(f"sensor range y_min[{i}]", t, detail=f"reading {y[i]:.6g} < y_min {self.bounds.y_min[i]:.6g}")

    def check_band(self, t: float, band_hi: np.ndarray, band_lo: np.ndarray) -> None:
        """A band edge at or beyond the sensor's range proves nothing on that side."""
        if self.bounds is None:
            return
        for i in np.flatnonzero(np.asarray(band_hi) >= self.bounds.y_max):
            self.record(
                f"sensor range y_max[{i}]",
                t,
                detail=f"band edge {band_hi[i]:.6g} >= y_max {self.bounds.y_max[i]:.6g}: a saturated sensor "
                "cannot see the output leave the band",
            )
        for i in np.flatnonzero((np.asarray(band_lo) <= self.bounds.y_min) & (np.asarray(band_lo) > 0)):
            self.record(
                f"sensor range y_min[{i}]",
                t,
                detail=f"band edge {band_lo[i]:.6g} <= y_min {self.bounds.y_min[i]:.6g}",
            )

    def check_intersection(self, t: float, empty: bool) -> None:
        """An empty intersection of bracket and reading proves a declared bound wrong."""
        if empty:
            self.record(
                "noise, disturbance or model bound",
                t,
                detail="the reading excludes every state of the bracket (empty intersection)",
            )

    def check_bracket(self, t: float, lower: np.ndarray, upper: np.ndarray) -> None:
        """The bracket against the declared state range (proven: outside; unverified: straddling)."""
        if self.bounds is None or (self.bounds.x_max is None and self.bounds.x_min is None):
            return
        # Round-off allowance: intersecting rounds the edges outward by a few ulps.
        tol = _RTOL * np.maximum(1.0, np.abs(np.nan_to_num(self.bounds.state_max, posinf=0.0)))
        x_min, x_max = self.bounds.state_min - tol, self.bounds.state_max + tol
        lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
        for i in np.flatnonzero(lower > x_max):
            self.record(f"state range x_max[{i}]", t, detail=f"lower {lower[i]:.6g} > x_max {x_max[i]:.6g}")
        for i in np.flatnonzero(upper < x_min):
            self.record(f"state range x_min[{i}]", t, detail=f"upper {upper[i]:.6g} < x_min {x_min[i]:.6g}")
        for i in np.flatnonzero((upper > x_max) & ~(lower > x_max)):
            self.record(
                f"state range x_max[{i}]", t, proven=False, detail=f"upper {upper[i]:.6g} > x_max {x_max[i]:.6g}"
            )
        for i in np.flatnonzero((lower < x_min) & ~(upper < x_min)):
            self.record(
                f"state range x_min[{i}]", t, proven=False, detail=f"lower {lower[i]:.6g} < x_min {x_min[i]:.6g}"
            )

    def check_state(self, t: float, x: np.ndarray) -> None:
        """The true state against the declared range (a simulator's offline check)."""
        if self.bounds is None or (self.bounds.x_max is None and self.bounds.x_min is None):
            return
        x = np.asarray(x, dtype=float)
        lo, hi = self.bounds.state_min, self.bounds.state_max
        for i in np.flatnonzero(x > hi):
            self.record(f"state range x_max[{i}]", t, detail=f"true state {x[i]:.6g} > x_max {hi[i]:.6g}")
        for i in np.flatnonzero(x < lo):
            self.record(f"state range x_min[{i}]", t, detail=f"true state {x[i]:.6g} < x_min {lo[i]:.6g}")

    def check_states(self, ts: np.ndarray, X: np.ndarray) -> None:
        """:meth:`check_state` on a trajectory (rows of ``X`` at times ``ts``): the first time per state."""
        if self.bounds is None or (self.bounds.x_max is None and self.bounds.x_min is None):
            return
        X = np.asarray(X, dtype=float)
        lo, hi = self.bounds.state_min, self.bounds.state_max
        out = (hi < X) | (lo > X)
        rows = np.flatnonzero(out.any(axis=1))
        seen: set[int] = set()
        for j in rows:
            fresh = [i for i in np.flatnonzero(out[j]) if i not in seen]
            if fresh:
                self.check_state(float(ts[j]), X[j])
                seen.update(fresh)
