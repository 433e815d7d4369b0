"""The event laws under declared bounds: random interval plants switching inside the bounds, disturbances,
bounded noise and the sampled monitor's margin -- each law's bracket holds, and breaks without its margin."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st
from robust_helpers import Piece, interval_design, linear_pieces, piece_between, run_switched

from etpo.design_tool.interval_design import design_interval_gain
from etpo.shared.design_file import Design, EventLawConfig
from etpo.shared.errors import DesignError
from etpo.shared.observer import BracketObserver, bracket_tolerance
from etpo.shared.predictive import Replica, replica_for
from etpo.shared.readings import Reading, ReadingTrigger
from etpo.shared.uncertainty import Uncertainty

H = 0.02  # the sensor's check period (s)

STATIC = {
    "relative": {},
    "absolute": {"kind": "absolute", "abs_threshold": 0.05},
    "mixed": {"kind": "mixed", "abs_threshold": 0.02, "rel": 0.1},
    "periodic": {"kind": "periodic", "period": 0.2},
    "predictive": {"kind": "predictive", "abs_threshold": 0.05},  # held from check to check (sampled)
    "predictive-relative": {"kind": "predictive", "width": "relative", "abs_threshold": 0.02},
}


def _bounds(rng: np.random.Generator, n: int, r: int, *, noisy: bool, period: float) -> Uncertainty:
    off_hi = rng.uniform(0.0, 1.5, (n, n)) * (rng.uniform(size=(n, n)) < 0.6)
    np.fill_diagonal(off_hi, 0.0)
    A_hi = off_hi.copy()
    np.fill_diagonal(A_hi, -(off_hi.sum(axis=1) + rng.uniform(0.3, 1.5, n)))
    A_lo = off_hi * rng.uniform(0.0, 1.0, (n, n))
    np.fill_diagonal(A_lo, np.diag(A_hi) - rng.uniform(0.0, 1.0, n))
    B_hi = rng.uniform(0.5, 1.5, (n, 1))
    inf = np.full(r, np.inf)
    return Uncertainty(
        A_lo,
        A_hi,
        B_hi * rng.uniform(0.6, 1.0, (n, 1)),
        B_hi,
        -rng.uniform(0.0, 0.2, n),
        rng.uniform(0.0, 0.3, n),
        rng.uniform(0.0, 0.05, r) if noisy else np.zeros(r),
        rng.uniform(0.0, 0.05, r) if noisy else np.zeros(r),
        -inf,
        inf,
        sample_period=period,
        x_max=np.full(n, 30.0),
    )


def _case(seed: int, n: int, r: int, law: dict, *, noisy: bool, period: float):
    rng = np.random.default_rng(seed)
    bounds = _bounds(rng, n, r, noisy=noisy, period=period)
    C = rng.uniform(0.0, 1.0, (r, n)) * (rng.uniform(size=(r, n)) < 0.7)
    for k in range(r):
        if not C[k].any():
            C[k, rng.integers(n)] = 1.0
    try:
        L = design_interval_gain(bounds.A_lo, bounds.A_hi, C).L
    except DesignError:
        return None
    x0 = rng.uniform(0.2, 2.0, n)
    x_lo0, x_hi0 = x0 * rng.uniform(0.0, 1.0, n), x0 * rng.uniform(1.0, 2.0, n) + 0.1
    design = interval_design(
        bounds, C, L, EventLawConfig(0.3, 1.5, **law), np.array([1.0]), x_lo0, x_hi0, x0, horizon=3.0
    )
    pieces = [piece_between(rng, bounds, t) for t in (0.0, *np.sort(rng.choice(np.arange(1, 150) * H, 4)))]

    def noise(y: np.ndarray) -> np.ndarray:
        b = bounds.noise_bound(y)
        k = rng.integers(3)
        return b if k == 0 else (-b if k == 1 else rng.uniform(-1.0, 1.0, y.shape) * b)

    return design, pieces, noise if noisy else None


def _run_readings(
    design: Design, pieces: list[Piece], noise, *, h: float = H, sub: int = 3
) -> tuple[int, int, list[str], float]:
    """The sensor's own trigger (ReadingTrigger) on readings every ``h``; the bracket checked at every
    check and ``sub`` instants between. Returns (violations, events, failed assumptions, x range max)."""
    sysm, sc = design.system, design.scenario
    u = sc.input.at(0.0)
    propagate = linear_pieces(pieces, u)
    obs = BracketObserver(design)
    trig = ReadingTrigger(design.law, sysm.r, sysm.m, predictor=replica_for(design))
    bad, events, x_top = 0, 0, 0.0

    def check(t: float, x: np.ndarray) -> int:
        e = obs.estimate(t)
        tol = float(bracket_tolerance(np.stack([x, e.upper])))
        return int(np.any(e.upper < x - tol) or np.any(e.lower > x + tol))

    x = sc.x0.copy()
    for j in range(round(sc.horizon / h) + 1):
        t = j * h
        if j:
            x_prev, x = x, propagate(x, t - h, h)
            for i in range(1, sub + 1):
                s_i = h * i / (sub + 1)
                bad += check(t - h + s_i, propagate(x_prev, t - h, s_i))
        y = sysm.C @ x
        y = y if noise is None else np.maximum(y + noise(y), 0.0)
        ev = trig.offer(Reading(t, y))
        if ev is not None:
            obs.apply(ev.t, ev.y)
            events += 1
        bad += check(t, x)
        x_top = max(x_top, float(x.max()), -float(x.min()) * 1e9)
    return bad, events, [f.name for f in obs.assumptions.failed], x_top


@pytest.mark.filterwarnings("ignore:.*not observable:UserWarning")
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 3), r=st.integers(1, 2), which=st.sampled_from(sorted(STATIC)))
def test_every_law_holds_under_noise_disturbance_and_the_sampled_margin(seed: int, n: int, r: int, which: str) -> None:
    """Readings every H with noise at the bound, models switching inside the bounds: 0 violations."""
    case = _case(seed, n, r, STATIC[which], noisy=True, period=H)
    assume(case is not None)
    design, pieces, noise = case
    bad, events, failed, x_top = _run_readings(design, pieces, noise)
    assume(x_top <= 30.0)
    assert bad == 0 and failed == []
    assert events >= 1


@pytest.mark.filterwarnings("ignore:.*not observable:UserWarning")
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(2, 3),
    r=st.integers(1, 2),
    which=st.sampled_from(["relative", "absolute", "mixed"]),
    open_loop=st.sampled_from([None, False]),
)
# Found by hypothesis: the state on the bracket's edge and the reading on the band's, the cut edges crossed by
# round-off (1e-14) and were taken as an empty intersection, a false "noise, disturbance or model bound".
@example(seed=2_684_912_390, n=2, r=2, which="absolute", open_loop=None)
def test_every_static_law_holds_under_the_exact_monitor_with_its_grid_cuts(
    seed: int, n: int, r: int, which: str, open_loop: bool | None
) -> None:
    """Exact monitor (the first crossing of the true output, by bisection) on models switching inside the
    bounds, with a disturbance: the observer cuts on its own grid (every instant is a silent check) and,
    by default, meets the open-loop bracket; the bracket holds at every step, event and in between."""
    case = _case(seed, n, r, {**STATIC[which], "open_loop": open_loop}, noisy=False, period=0.0)
    assume(case is not None)
    design, pieces, _ = case
    res = run_switched(design, pieces, h=H, monitor="exact")
    assume(res.x_max <= 30.0)
    assert res.violations == 0 and res.failed == [] and res.checked > 0


@pytest.mark.parametrize("which", ["absolute", "mixed", "predictive"])
def test_a_law_without_the_sampled_margin_breaks(which: str) -> None:
    """The same readings once a second into an observer whose design declares the exact monitor. (The
    predictive band follows an exact model's prediction, so its run needs a model error to break:
    a disturbance inside its declared bound, which the prediction's midpoint gets only half of.)"""
    A = np.array([[-3.0, 0.0], [0.0, -1.0]])
    C = np.array([[1.0, 0.0]])
    inf = np.full(1, np.inf)
    w = np.array([1.0, 0.0]) if which == "predictive" else np.zeros(2)

    def bounds(period: float) -> Uncertainty:
        z = np.zeros(2)
        return Uncertainty(A, A, np.zeros((2, 1)), np.zeros((2, 1)), z, w, z[:1], z[:1], -inf, inf,
                           sample_period=period, x_max=np.full(2, 20.0))  # fmt: skip

    delta = 0.05 if which == "predictive" else 0.3
    law = {"kind": which, "abs_threshold": delta, **({"rel": 0.2} if which == "mixed" else {})}
    start = (np.array([0.0]), np.zeros(2), np.array([12.0, 4.0]), np.array([10.0, 3.0]), 6.0)
    gain, config = np.array([[2.0], [0.0]]), EventLawConfig(0.3, 1.5, **law)
    designs = [interval_design(bounds(period), C, gain, config, *start) for period in (1.0, 0.0)]
    pieces = [Piece(0.0, A, np.zeros((2, 1)), w)]
    held = _run_readings(designs[0], pieces, None, h=1.0, sub=8)
    broken = _run_readings(designs[1], pieces, None, h=1.0, sub=8)
    assert held[0] == 0 and held[1] > 1
    assert broken[0] > 0


def _run_predictive_exact(design: Design, pieces: list[Piece], observer: Design | None = None) -> tuple[int, int]:
    """The predictive law with the exact monitor on the switched plant: the first crossing of the
    replica's band in each step, by bisection; the bracket of ``observer`` (default: the same design)
    checked at every step and event. Returns (violations, events)."""
    sysm, sc = design.system, design.scenario
    propagate = linear_pieces(pieces, sc.input.at(0.0))
    replica, obs = Replica(design), BracketObserver(observer or design)
    bad, events = 0, 0

    def check(t: float, x: np.ndarray) -> int:
        e = obs.estimate(t)
        tol = float(bracket_tolerance(np.stack([x, e.upper])))
        return int(np.any(e.upper < x - tol) or np.any(e.lower > x + tol))

    def outside(t: float, x: np.ndarray) -> bool:
        lo, hi = replica.band(t)
        y = sysm.C @ x
        return bool(np.any(y < lo) or np.any(y > hi))

    def send(t: float, x: np.ndarray) -> None:
        from etpo.shared.event_law import Event

        ev = Event(events, t, sysm.C @ x, 1, 0)
        replica.sent(ev)
        obs.apply(t, ev.y)

    x = sc.x0.copy()
    send(0.0, x)
    h = H / 2
    for j in range(1, round(sc.horizon / h) + 1):
        a, t = (j - 1) * h, j * h
        x_a = x
        x = propagate(x_a, a, h)
        while outside(t, x):
            left, right = a, t
            for _ in range(50):
                mid = 0.5 * (left + right)
                if outside(mid, propagate(x_a, a, mid - a)):
                    right = mid
                else:
                    left = mid
            x_e = propagate(x_a, a, right - a)
            bad += check(right, x_e)
            events += 1
            send(right, x_e)
            x_a, a = x_e, right
            x = propagate(x_a, a, t - a)
        bad += check(t, x)
    return bad, events


@pytest.mark.filterwarnings("ignore:.*not observable:UserWarning")
@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(2, 3),
    r=st.integers(1, 2),
    width=st.sampled_from([{"abs_threshold": 0.05}, {"width": "relative", "abs_threshold": 0.02}]),
)
def test_the_predictive_law_holds_on_interval_plants_with_disturbance(seed: int, n: int, r: int, width: dict) -> None:
    """Models switching inside the bounds and a disturbance inside its bound; exact monitor: 0 violations."""
    case = _case(seed, n, r, {"kind": "predictive", **width}, noisy=False, period=0.0)
    assume(case is not None)
    design, pieces, _ = case
    bad, events = _run_predictive_exact(design, pieces)
    assert bad == 0
    assert events < 2000


def test_the_predictive_law_breaks_with_a_narrower_observer_band_on_an_interval_plant() -> None:
    """A tight plant (A within 2 %, a small disturbance): the sensor keeps +/- 0.5 around the prediction;
    an observer that assumes +/- 0.001 loses the truth, the one that assumes the sensor's band does not."""
    A = np.array([[-1.0, 2.5], [0.0, -0.8]])
    inf = np.full(1, np.inf)
    bounds = Uncertainty(
        A * np.array([[1.02, 0.98], [1.0, 1.02]]), A * np.array([[0.98, 1.02], [1.0, 0.98]]),
        np.array([[0.8], [0.4]]), np.array([[0.8], [0.4]]), np.zeros(2), np.full(2, 0.01),
        np.zeros(1), np.zeros(1), -inf, inf, x_max=np.full(2, 30.0),
    )  # fmt: skip
    C = np.array([[1.0, 0.0]])
    L = np.array([[2.0], [0.0]])  # the band drives the bracket only through L (the LP's gain here is 0)
    law = EventLawConfig(0.3, 1.5, kind="predictive", abs_threshold=0.5)
    design = interval_design(
        bounds, C, L, law, np.array([1.0]), np.zeros(2), np.array([8.0, 6.0]), np.array([3.0, 1.0]), horizon=6.0
    )
    pieces = [Piece(0.0, bounds.A_hi, bounds.B_hi, bounds.w_hi)]
    narrow = design.with_law(abs_threshold=0.001)
    assert _run_predictive_exact(design, pieces)[0] == 0
    assert _run_predictive_exact(design, pieces, observer=narrow)[0] > 0
