"""The event-based positive observer and its lower companion: an exact, guaranteed bracket.

Between events the paper's observer (its eq. 6, with the known input added) is

.. math::

    \\dot{\\hat x} = (A - L C)\\, \\hat x + B u + L\\, \\beta y(t_k),

a linear system with constant forcing on ``[t_k, t_{k+1})``, so it is propagated exactly by
:class:`~etpo.shared.propagation.AffineFlow`. With ``e = \\hat x - x`` one gets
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
from typing import Any

import numpy as np

from etpo.shared.design_file import Design
from etpo.shared.event_law import drive_values
from etpo.shared.propagation import AffineFlow

__all__ = ["BRACKET_RTOL", "BracketObserver", "Estimate", "bracket_tolerance", "flow_for"]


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


class _Settled:
    """A :class:`BracketObserver` state attribute that first applies a step recorded by
    :meth:`BracketObserver.step_to` (read-only; the observer writes the underlying ``name``)."""

    def __init__(self, name: str, doc: str) -> None:
        self.name = name
        self.__doc__ = doc

    def __get__(self, obj: BracketObserver | None, owner: type | None = None) -> Any:
        if obj is None:
            return self
        if obj._later is not None:
            obj._settle()
        return getattr(obj, self.name)

    def __set__(self, obj: BracketObserver, value: Any) -> None:
        # An assignment would hide the pending step: the state changes only through the methods.
        raise AttributeError(f"{self.name.lstrip('_')} is read-only (use apply, hold or step_to)")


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

    Both observers share ``F = A - L C``, so they are propagated together as the columns of one
    ``(n, 2)`` state ``Z = [upper, lower]`` with forcing ``G = B u 1^T + L [y_up, y_lo]``: one
    ``Phi(s) Z + Gamma(s) G`` per input piece. The flow of ``F`` (its validated modal form and
    step cache) is shared by every observer of the same design.
    """

    def __init__(
        self, design: Design, *, xhat0: np.ndarray | None = None, xlow0: np.ndarray | None = None, t0: float = 0.0
    ) -> None:
        sysm = design.system
        self.design = design
        self.L = design.L
        self.B = sysm.B
        self.inputs = design.scenario.input
        self.flow = flow_for(design)
        n = sysm.n
        # The state: bracket, held output and its drive values (read through the _Settled
        # attributes below, which first apply a step recorded by ``step_to``).
        self._z = np.stack(
            [
                np.asarray(design.scenario.xhat0 if xhat0 is None else xhat0, dtype=float).reshape(n),
                np.asarray(design.scenario.xlow0 if xlow0 is None else xlow0, dtype=float).reshape(n),
            ],
            axis=1,
        )
        self.t = float(t0)
        self._y = np.zeros(sysm.r)
        self._up = np.zeros(sysm.r)
        self._lo = np.zeros(sysm.r)
        self._constant_input = len(self.inputs.times) == 1
        self._bu0 = self._bu(0.0)
        self._ld = np.zeros((n, 2))
        self._later: tuple[list[float], list[float], tuple[float, ...]] | None = None
        self.samples_applied = 0
        #: Bumped by every change of the state (time, bracket or held sample): a copy of the
        #: state kept elsewhere (``etpo.shared.modal_step``) is current while this has not moved.
        self.version = 0

    @property
    def n(self) -> int:
        return self.flow.n

    def _settle(self) -> None:
        """Turn a step recorded by :meth:`step_to` into the arrays (not a change: no version bump)."""
        upper, lower, y = self._later  # type: ignore[misc]
        self._later = None
        self._z = np.array((upper, lower), dtype=float).T.copy()
        self._hold(y)

    # The state, read through _settle: a step recorded by step_to becomes arrays on first read.
    _Z = _Settled("_z", "The bracket ``[upper, lower]`` as an ``(n, 2)`` array (not a copy).")
    _LD = _Settled("_ld", "``L [y_up, y_lo]``, ``(n, 2)``: the held outputs' forcing.")
    y_held = _Settled("_y", "The sample ``y(t_k)`` held since the last one applied (zeros before the first).")
    drive_up = _Settled("_up", "``y_up``: the held output that drives the upper observer (``drive_values``).")
    drive_lo = _Settled("_lo", "``y_lo``: the held output that drives the lower observer.")

    @property
    def upper(self) -> np.ndarray:
        """Upper estimate at :attr:`t` (a copy)."""
        return self._Z[:, 0].copy()

    @property
    def lower(self) -> np.ndarray:
        """Lower estimate at :attr:`t` (a copy)."""
        return self._Z[:, 1].copy()

    @property
    def finite(self) -> bool:
        """Both bounds are finite (a bound that overflowed is no bound)."""
        if self._later is not None:
            return True  # step_to's callers pass finite bounds only (its contract)
        return bool(np.isfinite(self._z).all())

    @property
    def bracket(self) -> np.ndarray:
        """``[upper, lower]`` at :attr:`t` as an ``(n, 2)`` array (a copy)."""
        return self._Z.copy()

    def _bu(self, t: float) -> np.ndarray:
        return self.B @ self.inputs.at(t) if self.B.shape[1] else np.zeros(self.n)

    def input_forcing(self, t: float) -> np.ndarray:
        """``B u(t)``, shape ``(n,)``."""
        return self._bu0 if self._constant_input else self._bu(t)

    def forcing(self, t: float) -> np.ndarray:
        """``G(t) = [B u(t) + L y_up, B u(t) + L y_lo]`` as an ``(n, 2)`` array, for the held outputs."""
        return self._LD + self.input_forcing(t)[:, None]

    def _propagated(self, t: float) -> np.ndarray:
        if t < self.t:
            raise ValueError(f"observer time cannot go backwards: {t} < {self.t}")
        if t == self.t:
            return self._Z
        if self._constant_input:
            return self.flow.propagate(self._Z, t - self.t, self.forcing(self.t))
        Z = self._Z
        cuts = [self.t, *self.inputs.switch_times(self.t, t), t]
        for a, b in itertools.pairwise(cuts):
            Z = self.flow.propagate(Z, b - a, self.forcing(a))
        return Z

    def advance(self, t: float) -> None:
        """Move the observer's state to plant time ``t``."""
        if t != self.t:
            self._z = self._propagated(t)
            self.version += 1
        self.t = float(t)  # also for an equal t: -0.0 after 0.0 is published as given

    def hold(self, y_k: np.ndarray) -> None:
        """Hold the sample ``y(t_k)`` from :attr:`t` on (the outputs that drive both observers)."""
        if self._later is not None:
            self._settle()
        self._hold(y_k)
        self.version += 1

    def _hold(self, y_k: Any) -> None:
        self._y = np.array(y_k, dtype=float)
        self._up, self._lo = drive_values(self.design.law, self._y)
        D = np.empty((self._y.shape[0], 2))
        D[:, 0], D[:, 1] = self._up, self._lo
        self._ld = self.L @ D

    def apply(self, t_k: float, y_k: np.ndarray) -> None:
        """Propagate to ``t_k`` and hold the new sample ``y(t_k)`` from then on."""
        self.advance(t_k)
        self.hold(y_k)
        self.samples_applied += 1

    def step_to(
        self, t: float, upper: list[float], lower: list[float], y_held: tuple[float, ...], applied: int = 1
    ) -> None:
        """Take a state propagated elsewhere (the fast paths): the bracket ``upper, lower`` at
        ``t`` (finite, in plain floats) after ``applied`` more samples, the last of which was
        ``y_held``. Recorded as it is, and turned into arrays only when something reads the
        state: a chain of such steps costs no array work at all."""
        if t < self.t:
            raise ValueError(f"observer time cannot go backwards: {t} < {self.t}")
        self._later = (upper, lower, y_held)
        self.t = float(t)
        self.samples_applied += int(applied)
        self.version += 1

    def estimate(self, t: float | None = None) -> Estimate:
        """The bracket at ``t >= self.t`` (default: now), without changing the state."""
        t = self.t if t is None else float(t)
        Z = self._propagated(t)
        up, lo = Z[:, 0].copy(), Z[:, 1].copy()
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
        G = self.forcing(self.t)
        U = self.flow.march(self._Z[:, 0], h, k, G[:, 0])
        Lo = self.flow.march(self._Z[:, 1], h, k, G[:, 1])
        return ts, U, Lo


#: Flows of ``A - L C`` by design id (a content hash of A, B, C, L and the law): building one
#: validates its modal form against ``expm`` (~0.5 ms), which a new session must not pay again.
_FLOWS: OrderedDict[str, AffineFlow] = OrderedDict()
_FLOWS_MAX = 32


def flow_for(design: Design) -> AffineFlow:
    """The shared :class:`AffineFlow` of ``F = A - L C`` for ``design``."""
    key = design.design_id
    flow = _FLOWS.get(key)
    if flow is None:
        sysm = design.system
        flow = _FLOWS[key] = AffineFlow(sysm.dense_A() - design.L @ sysm.C)
        if len(_FLOWS) > _FLOWS_MAX:
            _FLOWS.popitem(last=False)
    else:
        _FLOWS.move_to_end(key)
    return flow
