"""What one reading proves about the state, and the bracket cut down to it.

A reading ``y_meas = C x + v`` with ``|v_i| <= v_abs_i + v_rel_i y_i`` (``y = C x >= 0``) proves
``y_i`` lies in :func:`reading_interval`; at the top of the sensor's range it proves only a lower
bound, at the bottom only an upper one. For a row ``c >= 0`` of ``C`` and a valid bracket
``l <= x <= u``, every state ``j`` with ``c_j > 0`` obeys

.. math::

    \\frac{\\underline y - \\sum_{k \\ne j} c_k u_k}{c_j} \\le x_j \\le
    \\frac{\\overline y - \\sum_{k \\ne j} c_k l_k}{c_j},

so :func:`intersect` keeps a valid bracket valid (it only removes states the reading excludes).
An empty result proves a declared bound wrong; it is reported, never silently repaired.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["EMPTY_RTOL", "Intersection", "intersect", "reading_interval"]

#: Relative outward rounding of every computed edge: round-off must never cut the true state out.
_OUTWARD = 8 * np.finfo(float).eps
#: How far (relative to ``max(1, |edge|)``) the cut edges may cross before the reading counts as excluding the
#: bracket: the bracket itself carries the propagation's round-off (a state on its edge, a reading on the band's
#: edge), which the outward rounding of the cut does not cover; closer edges are kept, in order, not taken as proof.
EMPTY_RTOL = 1e-9
_TINY = float(np.finfo(float).tiny)


def _out_up(v: np.ndarray) -> np.ndarray:
    return v + _OUTWARD * np.abs(v) + _TINY


def _out_down(v: np.ndarray) -> np.ndarray:
    return v - _OUTWARD * np.abs(v) - _TINY


def reading_interval(
    y_meas: np.ndarray,
    v_abs: np.ndarray,
    v_rel: np.ndarray,
    y_min: np.ndarray,
    y_max: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The interval ``[lo, hi]`` that must hold the true output ``y >= 0`` given a reading.

    From ``|y_meas - y| <= v_abs + v_rel y``: ``(y_meas - v_abs) / (1 + v_rel) <= y`` and, for
    ``v_rel < 1``, ``y <= (y_meas + v_abs) / (1 - v_rel)``. A reading at or above ``y_max`` is
    saturated (``hi = inf``), at or below ``y_min`` likewise (``lo = 0``). ``lo`` is never below 0.

    Raises
    ------
    ValueError
        If some ``v_rel >= 1`` (such a reading proves no upper bound at all).
    """
    y_meas = np.asarray(y_meas, dtype=float)
    if (np.asarray(v_rel) >= 1).any():
        raise ValueError("a relative noise bound v_rel >= 1 proves no upper bound on the output")
    # min(y, y_max) is y_max exactly where the reading is saturated at the top, max(y, y_min) likewise.
    lo = np.where(y_meas <= y_min, 0.0, np.maximum(_out_down((np.minimum(y_meas, y_max) - v_abs) / (1.0 + v_rel)), 0.0))
    hi = np.where(y_meas >= y_max, np.inf, _out_up((np.maximum(y_meas, y_min) + v_abs) / (1.0 - v_rel)))
    return lo, hi


@dataclass(frozen=True)
class Intersection:
    """A bracket cut down to a reading.

    Attributes
    ----------
    lower, upper : (n,) ndarray
        The new edges (``lower <= upper`` unless :attr:`empty`).
    empty : bool
        The reading excludes every state of the bracket: a declared bound (model, disturbance,
        noise, prior box) does not hold. The edges are then the input's, unchanged.
    """

    lower: np.ndarray
    upper: np.ndarray
    empty: bool


def intersect(
    lower: np.ndarray, upper: np.ndarray, C: np.ndarray, y_lo: np.ndarray, y_hi: np.ndarray, passes: int = 2
) -> Intersection:
    """The bracket ``[lower, upper]`` intersected with ``{x >= 0 : y_lo <= C x <= y_hi}`` row by row.

    Each pass applies every row once, using the edges the previous rows tightened (each step
    keeps every state of the intersection, so any number of passes is valid; two settle one-row
    and diagonal ``C`` exactly).
    """
    lo = np.array(lower, dtype=float)
    up = np.array(upper, dtype=float)
    C = np.asarray(C, dtype=float)
    for _ in range(passes):
        for i in range(C.shape[0]):
            c = C[i]
            seen = c > 0
            if not seen.any():
                continue
            cs = c[seen]
            s_lo = float(cs @ lo[seen])
            s_up = float(cs @ up[seen])  # inf when a seen state has no upper bound yet
            if np.isfinite(y_hi[i]):
                cap = _out_up((y_hi[i] - s_lo + cs * lo[seen]) / cs)
                up[seen] = np.minimum(up[seen], cap)
            if y_lo[i] > 0 and np.isfinite(s_up):
                floor = _out_down((y_lo[i] - s_up + cs * up[seen]) / cs)
                lo[seen] = np.maximum(lo[seen], floor)
    lo = np.maximum(lo, 0.0)
    crossed = lo - up
    if (crossed > 0).any():
        if (crossed > EMPTY_RTOL * np.maximum(1.0, np.maximum(np.abs(lo), np.abs(up)))).any():
            return Intersection(np.array(lower, dtype=float), np.array(upper, dtype=float), True)
        lo, up = np.minimum(lo, up), np.maximum(lo, up)  # crossed by round-off only: the state is there
    return Intersection(lo, up, False)
