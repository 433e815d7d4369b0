"""Plant simulators: the exact linear plant and the nonlinear three-tank plant.

Both expose the same two operations the sensor needs: the state at any time, and a
:class:`Segment` (the trajectory over an interval with constant input) on which event
times are found by root finding. Measurement noise is added by the sensor, not here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.integrate import solve_ivp

from etpo.shared.plant_file import InputSchedule
from etpo.shared.propagation import AffineFlow
from etpo.shared.three_tank import TankParameters, linearise, nonlinear_rhs

__all__ = ["LinearPlant", "NonlinearTankPlant", "Plant", "Segment"]


class Segment(Protocol):
    """The plant's trajectory on ``[t0, t1]`` with the input held constant."""

    t0: float
    t1: float

    def x(self, t: float) -> np.ndarray:
        """State at ``t`` in ``[t0, t1]``."""
        ...

    def xdot(self, t: float) -> np.ndarray:
        """State derivative at ``t``."""
        ...

    def states(self, t_start: float, h: float, k: int) -> np.ndarray:
        """States at ``t_start + j h`` for ``j = 0..k`` as a ``(k + 1, n)`` array."""
        ...

    def derivs(self, X: np.ndarray) -> np.ndarray:
        """State derivatives at the rows of ``X``."""
        ...


class Plant(Protocol):
    """What the sensor drives: an input schedule and segments between input switches."""

    inputs: InputSchedule

    def segment(self, t0: float, x0: np.ndarray, t1: float) -> Segment: ...

    def rate_scale(self) -> float:
        """A bound on how fast the state changes, ``1 / (fastest time constant)``."""
        ...


@dataclass
class _LinearSegment:
    flow: AffineFlow
    A: np.ndarray
    g: np.ndarray
    t0: float
    t1: float
    x0: np.ndarray

    def x(self, t: float) -> np.ndarray:
        return self.flow.propagate(self.x0, t - self.t0, self.g)

    def xdot(self, t: float) -> np.ndarray:
        return self.A @ self.x(t) + self.g

    def states(self, t_start: float, h: float, k: int) -> np.ndarray:
        return self.flow.march(self.x(t_start), h, k, self.g)

    def derivs(self, X: np.ndarray) -> np.ndarray:
        return X @ self.A.T + self.g


class LinearPlant:
    """``xdot = A x + B u`` propagated exactly (matrix exponential, piecewise-constant ``u``).

    Parameters
    ----------
    A : (n, n) ndarray
    B : (n, m) ndarray
    inputs : InputSchedule
    """

    def __init__(self, A: np.ndarray, B: np.ndarray, inputs: InputSchedule) -> None:
        self.A = np.asarray(A, dtype=float)
        self.B = np.asarray(B, dtype=float)
        self.inputs = inputs
        self.flow = AffineFlow(self.A)

    def segment(self, t0: float, x0: np.ndarray, t1: float) -> _LinearSegment:
        g = self.B @ self.inputs.at(t0) if self.B.shape[1] else np.zeros(self.A.shape[0])
        return _LinearSegment(self.flow, self.A, g, t0, t1, np.asarray(x0, dtype=float))

    def rate_scale(self) -> float:
        return max(float(np.linalg.norm(self.A, 2)), 1e-12)


@dataclass
class _OdeSegment:
    sol: object
    rhs: object
    t0: float
    t1: float

    def x(self, t: float) -> np.ndarray:
        return np.asarray(self.sol(t), dtype=float)  # type: ignore[operator]

    def xdot(self, t: float) -> np.ndarray:
        return np.asarray(self.rhs(t, self.x(t)), dtype=float)  # type: ignore[operator]

    def states(self, t_start: float, h: float, k: int) -> np.ndarray:
        ts = np.minimum(t_start + h * np.arange(k + 1), self.t1)
        return np.asarray(self.sol(ts), dtype=float).T.reshape(k + 1, -1)  # type: ignore[operator]

    def derivs(self, X: np.ndarray) -> np.ndarray:
        return np.array([self.rhs(0.0, x) for x in X]).reshape(X.shape)  # type: ignore[operator]


class NonlinearTankPlant:
    """The nonlinear three-tank model (square-root outflows, variable cross-sections).

    The input of the linear model is ``u = Q - Q0 + u0`` (see :mod:`etpo.shared.three_tank`), so the
    pump inflow applied to the nonlinear tanks is ``Q = u - u0 + Q0``. Integrated with DOP853
    at ``rtol = 1e-10``; the segment's dense output is what event times are found on.
    """

    def __init__(self, params: TankParameters, inputs: InputSchedule, u0: float, *, rtol: float = 1e-10) -> None:
        self.params = params
        self.inputs = inputs
        self.u0 = float(u0)
        self.rtol = rtol

    def inflow(self, t: float) -> float:
        return float(self.inputs.at(t)[0] - self.u0 + self.params.Q0)

    def segment(self, t0: float, x0: np.ndarray, t1: float) -> _OdeSegment:
        Q = self.inflow(t0)

        def rhs(_t: float, H: np.ndarray) -> np.ndarray:
            return nonlinear_rhs(self.params, H, Q)

        sol = solve_ivp(
            rhs, (t0, t1), np.asarray(x0, dtype=float), method="DOP853", rtol=self.rtol, atol=1e-14, dense_output=True
        )
        if not sol.success:
            raise RuntimeError(f"three-tank integration failed: {sol.message}")
        return _OdeSegment(sol.sol, rhs, t0, t1)

    def rate_scale(self) -> float:
        A, _, _ = linearise(self.params)
        return max(float(np.linalg.norm(A, 2)), 1e-12)
