"""The event-based positive observer and its lower companion: an exact, guaranteed bracket.

Between events the paper's observer (its eq. 6, with the known input added) is

.. math::

    \\dot{\\hat x} = (A - L C)\\, \\hat x + B u + L\\, \\beta y(t_k),

a linear system with constant forcing on ``[t_k, t_{k+1})``, so it is propagated exactly by
:class:`~etpo.shared.propagation.BracketDynamics` (both observers as one system of ``2 n``
states). With ``e = \\hat x - x`` one gets
``\\dot e = (A - L C) e + L (\\beta y(t_k) - y)``: if ``A - L C`` is Metzler, ``L >= 0``,
``e(0) >= 0`` and the law keeps ``y <= \\beta y(t_k)``, then ``e(t) >= 0`` -- ``\\hat x`` is an
**upper** estimate. The same structure driven by the band's lower edge
``\\underline y = y(t_k) / (1 + \\alpha)`` and started below the truth (at 0) is a **lower**
estimate, so ``lower <= x <= upper`` for all ``t`` and the midpoint is the point estimate.
Both are non-negative because ``A - L C`` is Metzler and every forcing term is ``>= 0``.
"""

from __future__ import annotations

import itertools
from collections import OrderedDict
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from etpo.shared.event_law import drive_values
from etpo.shared.propagation import BracketDynamics

if TYPE_CHECKING:
    from etpo.shared.design_file import Design

__all__ = ["BRACKET_RTOL", "BracketObserver", "Estimate", "bracket_tolerance", "dynamics_for"]


#: Relative round-off allowance of a bracket check: the margins ``upper - x`` and ``x - lower`` are
#: differences of numbers of the size of ``x``.
BRACKET_RTOL = 1e-9


def bracket_tolerance(x: np.ndarray, axis: int | None = None) -> np.ndarray:
    """``BRACKET_RTOL * max(1, max |x|)`` (over ``axis``): how far outside ``[lower, upper]``
    round-off may put a state before a check calls the bracket broken."""
    return BRACKET_RTOL * np.maximum(1.0, np.abs(np.asarray(x, dtype=float)).max(axis=axis))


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
    The state is one representation: the time :attr:`t`, the bracket ``z = [upper; lower]``
    (``2 n`` floats), the held sample and the forcing it sets. Before the first sample arrives the
    held outputs are zero, so the estimates follow the plant's free response (plus the known
    input). ``apply`` must be called with non-decreasing times; the services check that before
    calling. The dynamics (:func:`dynamics_for`) are shared by every observer of the same design.
    """

    def __init__(
        self, design: Design, *, xhat0: np.ndarray | None = None, xlow0: np.ndarray | None = None, t0: float = 0.0
    ) -> None:
        sysm = design.system
        self.design = design
        self.law = design.law
        self.inputs = design.scenario.input
        self.dynamics = dynamics_for(design)
        n = sysm.n
        self._z = np.concatenate(
            [
                np.asarray(design.scenario.xhat0 if xhat0 is None else xhat0, dtype=float).reshape(n),
                np.asarray(design.scenario.xlow0 if xlow0 is None else xlow0, dtype=float).reshape(n),
            ]
        )
        self.t = float(t0)
        self._y = np.zeros(sysm.r)
        self._kd = np.zeros(2 * n)
        self._constant_input = len(self.inputs.times) == 1
        self._eu0 = self.dynamics.input_forcing(self.inputs.at(0.0))
        self.samples_applied = 0

    @property
    def n(self) -> int:
        return self.dynamics.n

    @property
    def constant_input(self) -> bool:
        """The known input never switches: the held forcing is constant between samples."""
        return self._constant_input

    @property
    def upper(self) -> np.ndarray:
        """Upper estimate at :attr:`t` (a copy)."""
        return self._z[: self.n].copy()

    @property
    def lower(self) -> np.ndarray:
        """Lower estimate at :attr:`t` (a copy)."""
        return self._z[self.n :].copy()

    @property
    def z(self) -> np.ndarray:
        """The bracket ``[upper; lower]`` at :attr:`t`, ``(2 n,)`` (a copy)."""
        return self._z.copy()

    @property
    def y_held(self) -> np.ndarray:
        """The sample ``y(t_k)`` held since the last one applied (zeros before the first; a copy)."""
        return self._y.copy()

    @property
    def finite(self) -> bool:
        """Both bounds are finite (a bound that overflowed is no bound)."""
        return bool(np.isfinite(self._z).all())

    def forcing(self, t: float) -> np.ndarray:
        """``g(t) = E u(t) + K d``, ``(2 n,)``, for the held band edges."""
        eu = self._eu0 if self._constant_input else self.dynamics.input_forcing(self.inputs.at(t))
        return eu + self._kd

    def _propagated(self, t: float) -> np.ndarray:
        if t < self.t:
            raise ValueError(f"observer time cannot go backwards: {t} < {self.t}")
        if t == self.t:
            return self._z
        if self._constant_input:
            return self.dynamics.step(self._z, t - self.t, self.forcing(self.t))
        z = self._z
        cuts = [self.t, *self.inputs.switch_times(self.t, t), t]
        for a, b in itertools.pairwise(cuts):
            z = self.dynamics.step(z, b - a, self.forcing(a))
        return z

    def advance(self, t: float) -> None:
        """Move the observer's state to plant time ``t``."""
        if t != self.t:
            self._z = self._propagated(t)
        self.t = float(t)  # also for an equal t: -0.0 after 0.0 is published as given

    def hold(self, y_k: np.ndarray) -> None:
        """Hold the sample ``y(t_k)`` from :attr:`t` on (the outputs that drive both observers)."""
        self._y = np.array(y_k, dtype=float)
        up, lo = drive_values(self.law, self._y)
        self._kd = self.dynamics.drive_forcing(up, lo)

    def apply(self, t_k: float, y_k: np.ndarray) -> None:
        """Propagate to ``t_k`` and hold the new sample ``y(t_k)`` from then on."""
        self.advance(t_k)
        self.hold(y_k)
        self.samples_applied += 1

    def take(self, t: float, z: np.ndarray, y_k: np.ndarray, kd: np.ndarray, count: int) -> None:
        """Take the result of ``count`` samples applied in bulk with this observer's own
        :attr:`dynamics` (its batch entry ``scan``; constant input only): the bracket ``z`` at
        the last sample's time ``t``, that sample ``y_k`` and the drive forcing ``kd`` it set
        (``dynamics.drive_forcing`` of its band edges)."""
        if t < self.t:
            raise ValueError(f"observer time cannot go backwards: {t} < {self.t}")
        if not self._constant_input:
            raise ValueError("samples are applied in bulk only under a constant known input")
        self.t = float(t)
        self._z = z
        self._y = y_k
        self._kd = kd
        self.samples_applied += int(count)

    def estimate(self, t: float | None = None) -> Estimate:
        """The bracket at ``t >= self.t`` (default: now), without changing the state."""
        t = self.t if t is None else float(t)
        z = self._propagated(t)
        n = self.n
        up, lo = z[:n].copy(), z[n:].copy()
        return Estimate(t, up, lo, 0.5 * (up + lo))

    def estimates_on_grid(self, t_end: float, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(ts, U, Lo)`` at ``self.t, self.t + h, ... <= t_end`` for dense traces, without mutating.

        Uses one cached ``(Phi(h), Gamma(h))`` per step (exact within an input piece).
        """
        n = self.n
        if t_end < self.t:
            return np.empty(0), np.empty((0, n)), np.empty((0, n))
        k = int(np.floor((t_end - self.t) / h + 1e-9))
        ts = self.t + h * np.arange(k + 1)
        if self.inputs.switch_times(self.t, t_end):
            ests = [self.estimate(float(t)) for t in ts]
            return ts, np.array([e.upper for e in ests]), np.array([e.lower for e in ests])
        Z = self.dynamics.flow.march(self._z, h, k, self.forcing(self.t))
        return ts, Z[:, :n], Z[:, n:]


#: Dynamics by design id (a content hash of A, B, C, L and the law): building them validates the
#: modal form against ``expm`` (~0.5 ms), which a new session must not pay again.
_DYNAMICS: OrderedDict[str, BracketDynamics] = OrderedDict()
_DYNAMICS_MAX = 32


def dynamics_for(design: Design) -> BracketDynamics:
    """The shared :class:`BracketDynamics` of ``design``'s observer pair: both halves run
    ``F = A - L C`` with input gain ``B`` and drive gain ``L`` (the paper's observer)."""
    key = design.design_id
    dyn = _DYNAMICS.get(key)
    if dyn is None:
        sysm = design.system
        F = sysm.dense_A() - design.L @ sysm.C
        dyn = _DYNAMICS[key] = BracketDynamics(F, F, sysm.B, sysm.B, design.L, design.L)
        if len(_DYNAMICS) > _DYNAMICS_MAX:
            _DYNAMICS.popitem(last=False)
    else:
        _DYNAMICS.move_to_end(key)
    return dyn
