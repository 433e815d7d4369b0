"""The bracket observer is propagated exactly: it matches a high-accuracy ODE solve of its
defining equations, with known piecewise-constant inputs and held samples."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from sim_helpers import random_metzler_hurwitz

from etpo.shared.design_file import Design, EventLawConfig
from etpo.shared.event_law import drive_values
from etpo.shared.model import PositiveSystem
from etpo.shared.observer import BracketObserver
from etpo.shared.plant_file import InputSchedule, Scenario


def _random_case(seed: int):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 5))
    r = int(rng.integers(1, 3))
    m = int(rng.integers(0, 3))
    A = random_metzler_hurwitz(rng, n)
    C = rng.uniform(0, 1, (r, n))
    B = rng.uniform(0, 1, (n, m)) if m else None
    sysm = PositiveSystem(A, C, B, warn=False)
    times = np.array([0.0, 0.7, 1.9, 3.1])
    inputs = InputSchedule(times, rng.uniform(0, 2, (4, m))) if m else InputSchedule.constant([], 0)
    scen = Scenario(np.ones(n), rng.uniform(1, 3, n), rng.uniform(0, 0.5, n), 5.0, inputs)
    law = EventLawConfig(
        float(rng.uniform(0.1, 2)), float(rng.uniform(1.1, 3)), abs_threshold=float(rng.uniform(0, 0.1))
    )
    # Propagation does not need a certified gain: any L tests the arithmetic.
    design = Design(sysm, scen, law, L=rng.uniform(0, 1.5, (n, r)))
    # Sample times deliberately straddle the input switches (0.7, 1.9, 3.1).
    samples = [(0.0, rng.uniform(0, 2, r)), (0.45, rng.uniform(0, 2, r)), (1.9, rng.uniform(0, 2, r))]
    samples.append((2.6, rng.uniform(0, 2, r)))
    return design, samples


def _reference(design: Design, samples, t_query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Integrate xhat' = (A - L C) xhat + B u(t) + L y_drive(t) with DOP853 at rtol 1e-13."""
    sysm = design.system
    A, B, C, L = sysm.dense_A(), sysm.B, sysm.C, design.L
    F = A - L @ C
    held = [(t, *drive_values(design.law, y)) for t, y in samples]

    def drive(t: float) -> tuple[np.ndarray, np.ndarray]:
        cur = held[0]
        for h in held:
            if h[0] <= t:
                cur = h
        return cur[1], cur[2]

    def rhs(t: float, z: np.ndarray) -> np.ndarray:
        n = sysm.n
        bu = B @ design.scenario.input.at(t) if sysm.m else np.zeros(n)
        up, lo = drive(t)
        return np.concatenate([F @ z[:n] + bu + L @ up, F @ z[n:] + bu + L @ lo])

    # Integrate piecewise so that no step straddles a discontinuity of the forcing.
    cuts = sorted({0.0, *[t for t, _ in samples], *design.scenario.input.times.tolist(), float(t_query.max())})
    z = np.concatenate([design.scenario.xhat0, design.scenario.xlow0])
    out = np.empty((len(t_query), 2 * sysm.n))
    for a, b in itertools.pairwise(cuts):
        sel = (t_query >= a) & (t_query <= b)
        sol = solve_ivp(rhs, (a, b), z, method="DOP853", rtol=1e-13, atol=1e-15, dense_output=True)
        assert sol.success, sol.message
        if sel.any():
            out[sel] = sol.sol(t_query[sel]).T
        z = sol.y[:, -1]
    return out[:, : sysm.n], out[:, sysm.n :]


@pytest.mark.parametrize("seed", range(8))
def test_observer_matches_ode_solve(seed: int) -> None:
    design, samples = _random_case(seed)
    t_query = np.array([0.2, 0.45, 0.69, 0.71, 1.2, 1.9, 2.3, 2.6, 3.05, 3.15, 4.0, 5.0])
    ref_up, ref_lo = _reference(design, samples, t_query)
    obs = BracketObserver(design)
    got_up, got_lo = [], []
    pending = list(samples)
    for t in t_query:
        while pending and pending[0][0] <= t:
            obs.apply(*pending.pop(0))
        e = obs.estimate(float(t))
        got_up.append(e.upper)
        got_lo.append(e.lower)
        np.testing.assert_allclose(e.midpoint, 0.5 * (e.upper + e.lower), rtol=0, atol=0)
    np.testing.assert_allclose(np.array(got_up), ref_up, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.array(got_lo), ref_lo, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 3, 5])
def test_grid_estimates_equal_pointwise_estimates(seed: int) -> None:
    design, samples = _random_case(seed)
    obs = BracketObserver(design)
    for s in samples[:2]:
        obs.apply(*s)
    # From t = 0.45 to 1.5: crosses the input switch at 0.7 (pointwise path) ...
    ts, U, Lo = obs.estimates_on_grid(1.5, 0.01)
    # ... and from 1.9 to 3.0 without a switch (cached-power march).
    obs2 = BracketObserver(design)
    for s in samples[:3]:
        obs2.apply(*s)
    ts2, U2, Lo2 = obs2.estimates_on_grid(3.0, 0.001)
    for o, tt, UU, LL in ((obs, ts, U, Lo), (obs2, ts2, U2, Lo2)):
        for j in range(0, len(tt), max(1, len(tt) // 25)):
            e = o.estimate(float(tt[j]))
            np.testing.assert_allclose(UU[j], e.upper, rtol=1e-11, atol=1e-13)
            np.testing.assert_allclose(LL[j], e.lower, rtol=1e-11, atol=1e-13)


def test_observer_refuses_to_go_backwards() -> None:
    design, samples = _random_case(1)
    obs = BracketObserver(design)
    obs.apply(*samples[2])
    with pytest.raises(ValueError, match="backwards"):
        obs.apply(*samples[1])
