"""How far ``y`` can move between two checks of a sampled event monitor.

A real sensor checks its event law only at its own sampling instants ``t_j = j h``. Between two
checks the output may leave the band unseen; the observer widens the band by a proven bound on
that excursion. For ``x' = A x + B u + w`` with ``A_lo <= A <= A_hi``, ``B_lo <= B <= B_hi``,
``w_lo <= w <= w_hi``, ``0 <= x <= x_max``, ``0 <= u <= u_max`` and ``C >= 0``

.. math::

    |y(t) - y(t_j)| \\le h\\, C \\left(|A|_{\\max} x_{\\max} + |B|_{\\max} u_{\\max} + |w|_{\\max}\\right),
    \\qquad t \\in [t_j, t_j + h],

with ``|M|_max = max(|M_lo|, |M_hi|)`` entrywise. The exact monitor (``h = 0``) keeps margin 0.
"""

from __future__ import annotations

import numpy as np

from etpo.shared.uncertainty import Uncertainty

__all__ = ["sampled_margin"]


def sampled_margin(
    C: np.ndarray, bounds: Uncertainty, x_max: np.ndarray, u_max: np.ndarray, period: float
) -> np.ndarray:
    """The per-output margin ``h C (|A|max x_max + |B|max u_max + |w|max)`` (``(r,)``; zeros for ``period = 0``).

    Raises
    ------
    ValueError
        If ``period`` is negative or not finite, or ``x_max``/``u_max`` are negative or not finite.
    """
    if not (np.isfinite(period) and period >= 0):
        raise ValueError(f"the monitor's period must be a finite number >= 0, got {period}")
    x_max = np.asarray(x_max, dtype=float)
    u_max = np.asarray(u_max, dtype=float)
    for name, v in (("x_max", x_max), ("u_max", u_max)):
        if np.any(v < 0) or not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be finite and >= 0, got {v.tolist()}")
    if period == 0:
        return np.zeros(np.asarray(C).shape[0])
    A_abs = np.maximum(np.abs(bounds.A_lo), np.abs(bounds.A_hi))
    B_abs = np.maximum(np.abs(bounds.B_lo), np.abs(bounds.B_hi))
    w_abs = np.maximum(np.abs(bounds.w_lo), np.abs(bounds.w_hi))
    rate = A_abs @ x_max + (B_abs @ u_max if B_abs.size else 0.0) + w_abs
    return period * (np.asarray(C, dtype=float) @ rate)
