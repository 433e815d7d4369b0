"""The event-based positive observer and its lower companion: an exact, guaranteed bracket.

Between events the paper's observer (its eq. 6, with the known input added) is

.. math::

    \\dot{\\hat x} = (A - L C)\\, \\hat x + B u + L\\, \\beta y(t_k),

a linear system with constant forcing on ``[t_k, t_{k+1})``, so it is propagated exactly by
:class:`~shared.propagation.AffineFlow`. With ``e = \\hat x - x`` one gets
``\\dot e = (A - L C) e + L (\\beta y(t_k) - y)``: if ``A - L C`` is Metzler, ``L >= 0``,
``e(0) >= 0`` and the law keeps ``y <= \\beta y(t_k)``, then ``e(t) >= 0`` -- ``\\hat x`` is an
**upper** estimate. The same structure driven by the band's lower edge
``\\underline y = y(t_k) / (1 + \\alpha)`` and started below the truth (at 0) is a **lower**
estimate, so ``lower <= x <= upper`` for all ``t`` and the midpoint is the point estimate.
Both are non-negative because ``A - L C`` is Metzler and every forcing term is ``>= 0``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from shared.design_file import Design
from shared.event_law import drive_values
from shared.propagation import AffineFlow

__all__ = ["BracketObserver", "Estimate"]


@dataclass(frozen=True)
class Estimate:
    """The observer's bracket at time ``t``.

    Attributes
    ----------
    t : float
    upper, lower, midpoint : (n,) ndarray
    """

    t: float
    upper: np.ndarray
    lower: np.ndarray
    midpoint: np.ndarray


class BracketObserver:
    """Upper and lower event-based positive observers, propagated exactly.

    Parameters
    ----------
    design : Design
        Plant, gain ``L`` and event law (whose band edges drive the two observers).
    xhat0, xlow0 : (n,) array_like, optional
        Initial upper and lower estimates (default: the design's scenario).
    t0 : float
        Plant time of the initial estimates.

    Notes
    -----
    Before the first sample arrives the held outputs are zero, so the estimates follow the
    plant's free response (plus the known input). ``apply`` must be called with
    non-decreasing times; the services check that before calling.
    """

    def __init__(
        self, design: Design, *, xhat0: np.ndarray | None = None, xlow0: np.ndarray | None = None, t0: float = 0.0
    ) -> None:
        sysm = design.system
        self.design = design
        self.L = design.L
        self.B = sysm.B
        self.inputs = design.scenario.input
        self.flow = AffineFlow(sysm.dense_A() - self.L @ sysm.C)
        n = sysm.n
        self._z = np.concatenate(
            [
                np.asarray(design.scenario.xhat0 if xhat0 is None else xhat0, dtype=float).reshape(n),
                np.asarray(design.scenario.xlow0 if xlow0 is None else xlow0, dtype=float).reshape(n),
            ]
        )
        self.t = float(t0)
        self.y_held = np.zeros(sysm.r)
        self._drive_up = np.zeros(sysm.r)
        self._drive_lo = np.zeros(sysm.r)
        self.samples_applied = 0

    @property
    def n(self) -> int:
        return self.flow.n

    def _forcing(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        bu = self.B @ self.inputs.at(t) if self.B.shape[1] else np.zeros(self.n)
        return bu + self.L @ self._drive_up, bu + self.L @ self._drive_lo

    def _propagated(self, t: float) -> np.ndarray:
        if t < self.t:
            raise ValueError(f"observer time cannot go backwards: {t} < {self.t}")
        z = self._z.copy()
        n = self.n
        cuts = [self.t, *self.inputs.switch_times(self.t, t), t]
        for a, b in itertools.pairwise(cuts):
            g_up, g_lo = self._forcing(a)
            z[:n] = self.flow.propagate(z[:n], b - a, g_up)
            z[n:] = self.flow.propagate(z[n:], b - a, g_lo)
        return z

    def advance(self, t: float) -> None:
        """Move the observer's state to plant time ``t``."""
        self._z = self._propagated(t)
        self.t = float(t)

    def apply(self, t_k: float, y_k: np.ndarray) -> None:
        """Propagate to ``t_k`` and hold the new sample ``y(t_k)`` from then on."""
        self.advance(t_k)
        self.y_held = np.asarray(y_k, dtype=float).copy()
        self._drive_up, self._drive_lo = drive_values(self.design.law, self.y_held)
        self.samples_applied += 1

    def estimate(self, t: float | None = None) -> Estimate:
        """The bracket at ``t >= self.t`` (default: now), without changing the state."""
        t = self.t if t is None else float(t)
        z = self._propagated(t)
        n = self.n
        up, lo = z[:n], z[n:]
        return Estimate(t, up, lo, 0.5 * (up + lo))

    def estimates_on_grid(self, t_end: float, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(ts, U, Lo)`` at ``self.t, self.t + h, ... <= t_end`` for dense traces, without mutating.

        Uses one cached ``(Phi(h), Gamma(h))`` per step (exact within an input piece).
        """
        if t_end < self.t:
            return np.empty(0), np.empty((0, self.n)), np.empty((0, self.n))
        k = int(np.floor((t_end - self.t) / h + 1e-9))
        ts = self.t + h * np.arange(k + 1)
        switches = self.inputs.switch_times(self.t, t_end)
        if switches:
            ests = [self.estimate(float(t)) for t in ts]
            return ts, np.array([e.upper for e in ests]), np.array([e.lower for e in ests])
        g_up, g_lo = self._forcing(self.t)
        n = self.n
        U = self.flow.march(self._z[:n], h, k, g_up)
        Lo = self.flow.march(self._z[n:], h, k, g_lo)
        return ts, U, Lo
