"""How far ``y`` can move between two checks of a sampled event monitor.

A real sensor checks its event law only at its own sampling instants ``t_j = j h``. Between two
checks the output may leave the band unseen; the observer widens the band by a proven bound on
that excursion. For ``x' = A x + B u + w`` with ``A_lo <= A <= A_hi``, ``B_lo <= B <= B_hi``,
``w_lo <= w <= w_hi``, ``0 <= x <= x_max``, ``0 <= u <= u_max`` and ``C >= 0``, each term of
``x'_i = sum_j A_ij x_j + sum_k B_ik u_k + w_i`` is a product of a bounded coefficient and a
non-negative bounded factor, so

.. math::

    d^-_i = \\sum_j \\min(A^{lo}_{ij}, 0)\\, x^{max}_j + \\sum_k \\min(B^{lo}_{ik}, 0)\\, u^{max}_k + w^{lo}_i
    \\le \\dot x_i \\le
    \\sum_j \\max(A^{hi}_{ij}, 0)\\, x^{max}_j + \\sum_k \\max(B^{hi}_{ik}, 0)\\, u^{max}_k + w^{hi}_i = d^+_i,

and with ``C >= 0``, ``C d^- <= y' <= C d^+``: for ``t`` in ``[t_j, t_j + h]``

.. math::

    |y(t) - y(t_j)| \\le h \\max(C d^+, -C d^-, 0).

This is tighter than ``h C (|A|_max x_max + |B|_max u_max + |w|_max)`` (a Metzler row's negative
diagonal and non-negative off-diagonals cannot both push the same way). The exact monitor
(``h = 0``) keeps margin 0.
"""

from __future__ import annotations

import numpy as np

from etpo.shared.uncertainty import Uncertainty

__all__ = ["sampled_margin"]


def sampled_margin(
    C: np.ndarray, bounds: Uncertainty, x_max: np.ndarray, u_max: np.ndarray, period: float
) -> np.ndarray:
    """The per-output margin ``h max(C d+, -C d-, 0)`` of the module docstring (``(r,)``; zeros for ``period = 0``).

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
    rise = np.maximum(bounds.A_hi, 0.0) @ x_max + bounds.w_hi
    fall = np.minimum(bounds.A_lo, 0.0) @ x_max + bounds.w_lo
    if bounds.B_hi.size:
        rise = rise + np.maximum(bounds.B_hi, 0.0) @ u_max
        fall = fall + np.minimum(bounds.B_lo, 0.0) @ u_max
    C = np.asarray(C, dtype=float)
    return period * np.maximum(np.maximum(C @ rise, -(C @ fall)), 0.0)
