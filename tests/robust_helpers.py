"""A small exact simulator of an uncertain plant for the robust-bracket tests.

The true plant ``x' = A(t) x + B(t) u + w(t)`` is piecewise constant on pieces aligned to the
sensor's check grid ``t_j = j h`` (each piece's ``A, B, w`` drawn inside the declared bounds, the
extremes included) and propagated exactly with the matrix exponential of the augmented system.
Readings carry bounded noise (``|v| <= v_abs + v_rel y`` at its extremes or anywhere inside).
The sensor runs the event law on the readings at the checks (``sampled``) or on the true output
continuously (``exact``: the crossing inside a grid step is found by bisection on the exact flow),
sends to a :class:`~etpo.shared.observer.BracketObserver`, and every check and every event time
compares the bracket with the true state.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm

from etpo.shared.design_file import Design, EventLawConfig
from etpo.shared.event_law import band
from etpo.shared.model import PositiveSystem
from etpo.shared.observer import BracketObserver, bracket_tolerance
from etpo.shared.plant_file import InputSchedule, Scenario
from etpo.shared.uncertainty import Uncertainty

__all__ = [
    "Piece",
    "RunResult",
    "flow",
    "interval_design",
    "linear_pieces",
    "one_tank_design",
    "piece_between",
    "run_switched",
]


def one_tank_design(band: float, h: float, t_end: float, inputs: InputSchedule, *, reference: str = "held") -> Design:
    """``x' = -x + u + w``, ``y = x`` checked every ``h``: ``w`` covers exactly an input within ``band`` of its
    reference (no other disturbance), noise 0.01, no gain, the scenario's input ``inputs`` (the sampled margin
    covers inputs up to its largest), and send-on-delta with a delta so wide that only the input makes it send."""
    bounds = Uncertainty(
        A_lo=np.array([[-1.0]]), A_hi=np.array([[-1.0]]), B_lo=np.array([[1.0]]), B_hi=np.array([[1.0]]),
        w_lo=np.array([-band]), w_hi=np.array([band]), v_abs=np.array([0.01]), v_rel=np.zeros(1),
        y_min=np.array([-np.inf]), y_max=np.array([np.inf]), x0_lo=np.array([0.0]), x0_hi=np.array([5.0]),
        sample_period=h, x_max=np.array([10.0]), input_band=band, input_reference=reference,
    )  # fmt: skip
    system = PositiveSystem(np.array([[-1.0]]), np.array([[1.0]]), np.array([[1.0]]), name="one")
    scenario = Scenario(np.array([1.0]), np.array([5.0]), np.array([0.0]), t_end, inputs)
    law = EventLawConfig(alpha=0.1, beta=1.1, kind="absolute", abs_threshold=100.0)
    bounds.check(system)
    return Design(system, scenario, law, np.zeros((1, 1)), method="lp", uncertainty=bounds)


@dataclass(frozen=True)
class Piece:
    """The true plant on ``[t0, next piece)``."""

    t0: float
    A: np.ndarray
    B: np.ndarray
    w: np.ndarray


@dataclass
class RunResult:
    """What a run showed: worst bracket margins, the truth's range, events, what the observer flagged."""

    min_upper: float = np.inf
    min_lower: float = np.inf
    x_min: float = np.inf
    x_max: float = -np.inf
    events: int = 0
    violations: int = 0
    checked: int = 0
    observer: BracketObserver | None = None
    times: list[float] = field(default_factory=list)

    @property
    def failed(self) -> list[str]:
        return [] if self.observer is None else [f.name for f in self.observer.assumptions.failed]


def flow(A: np.ndarray, g: np.ndarray, x: np.ndarray, s: float) -> np.ndarray:
    """``x(s)`` of ``x' = A x + g`` from ``x``, exactly (Van Loan)."""
    n = len(x)
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n] = A, g
    E = expm(M * s)
    return E[:n, :n] @ x + E[:n, n]


def piece_between(rng: np.random.Generator, bounds: Uncertainty, t0: float) -> Piece:
    """A piece with ``A, B, w`` inside the bounds: a corner (low or high) or a random point, per piece."""

    def pick(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        k = rng.integers(3)
        if k == 0:
            return lo.copy()
        if k == 1:
            return hi.copy()
        return lo + rng.uniform(size=lo.shape) * (hi - lo)

    return Piece(t0, pick(bounds.A_lo, bounds.A_hi), pick(bounds.B_lo, bounds.B_hi), pick(bounds.w_lo, bounds.w_hi))


def interval_design(
    bounds: Uncertainty,
    C: np.ndarray,
    L: np.ndarray,
    law: EventLawConfig,
    u: np.ndarray,
    x_lo0: np.ndarray,
    x_hi0: np.ndarray,
    x0: np.ndarray,
    horizon: float,
) -> Design:
    """A design of the interval model (nominal: the midpoint) with the given gain and bounds."""
    A = 0.5 * (bounds.A_lo + bounds.A_hi)
    B = 0.5 * (bounds.B_lo + bounds.B_hi)
    system = PositiveSystem(A, C, B, name="interval")
    scenario = Scenario(x0, x_hi0, x_lo0, horizon, InputSchedule.constant(u, B.shape[1]))
    bounds.check(system)
    return Design(system, scenario, law, L, method="lp", uncertainty=bounds)


def linear_pieces(pieces: list[Piece], u: np.ndarray) -> Callable[[np.ndarray, float, float], np.ndarray]:
    """``propagate(x, t, s)``: the state ``s`` later of the switched linear plant (pieces aligned to the
    grid, so a step never crosses a switch)."""
    starts = [p.t0 for p in pieces]

    def propagate(x: np.ndarray, t: float, s: float) -> np.ndarray:
        p = pieces[int(np.searchsorted(starts, t + 1e-12, side="right")) - 1]
        return flow(p.A, p.B @ u + p.w, x, s)

    return propagate


def run_switched(
    design: Design,
    pieces: list[Piece] | Callable[[np.ndarray, float, float], np.ndarray],
    *,
    h: float,
    monitor: str,
    noise: Callable[[np.ndarray], np.ndarray] | None = None,
    sub: int = 3,
) -> RunResult:
    """Run the sensor and the observer of ``design`` on the switched plant ``pieces`` (see the module notes).

    ``pieces`` may also be a ``propagate(x, t, s)`` callable (a nonlinear plant, for example).
    ``noise(y)`` returns the reading's noise for the true outputs ``y`` (sampled monitor only). The
    bracket is also checked at ``sub`` instants inside every step (between the sensor's checks).
    """
    sysm, sc = design.system, design.scenario
    C, u, T = sysm.C, sc.input.at(0.0), sc.horizon
    obs = BracketObserver(design)
    res = RunResult(observer=obs)
    propagate = linear_pieces(pieces, u) if isinstance(pieces, list) else pieces

    def read(x: np.ndarray) -> np.ndarray:
        y = C @ x
        return y if noise is None else np.maximum(y + noise(y), 0.0)

    def check(t: float, x: np.ndarray) -> None:
        e = obs.estimate(t)
        tol = float(bracket_tolerance(np.stack([x, e.upper])))
        up, lo = float(np.min(e.upper - x)), float(np.min(x - e.lower))
        res.min_upper, res.min_lower = min(res.min_upper, up), min(res.min_lower, lo)
        res.violations += int(up < -tol or lo < -tol)
        res.checked += 1
        res.x_min, res.x_max = min(res.x_min, float(x.min())), max(res.x_max, float(x.max()))

    x = sc.x0.copy()
    y_k = read(x)
    obs.apply(0.0, y_k)
    check(0.0, x)
    steps = round(T / h)
    for j in range(1, steps + 1):
        t_prev, t = (j - 1) * h, j * h
        x_prev, x = x, propagate(x, t_prev, h)
        if monitor == "sampled":
            for i in range(1, sub + 1):  # between two checks: nothing is sent, the bracket must hold
                s_i = h * i / (sub + 1)
                check(t_prev + s_i, propagate(x_prev, t_prev, s_i))
            y = read(x)
            lo, hi = band(design.law, y_k)
            if np.any(y < lo) or np.any(y > hi):
                obs.apply(t, y)
                res.events += 1
                res.times.append(t)
                y_k = y
        else:
            a = t_prev
            while True:  # exact monitor: the first crossing of the true output in (a, t], by bisection
                lo, hi = band(design.law, y_k)
                yt = C @ x
                if not (np.any(yt < lo) or np.any(yt > hi)):
                    break
                xa = propagate(x_prev, t_prev, a - t_prev)
                left, right = a, t
                for _ in range(60):
                    mid = 0.5 * (left + right)
                    ym = C @ propagate(xa, a, mid - a)
                    if np.any(ym < lo) or np.any(ym > hi):
                        right = mid
                    else:
                        left = mid
                x_e = propagate(xa, a, right - a)
                check(right, x_e)  # the bracket just before the event, at the event time
                y_k = C @ x_e
                obs.apply(right, y_k)
                res.events += 1
                res.times.append(right)
                a = right
        check(t, x)
    return res
