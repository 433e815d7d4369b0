"""The event law and the sensor's event times: the band's algebra, exact event times against an
independent brute-force scan, the literal law's failure mode, and Zeno behaviour with and
without the guards."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.linalg import expm
from sim_helpers import design_of, example1, random_metzler_hurwitz

from etpo.shared.design_file import Design, EventLawConfig
from etpo.shared.event_law import TRIGGER_LATE, TRIGGER_LOWER, TRIGGER_UPPER, band, drive_values, violation
from etpo.shared.plant_file import InputSchedule
from etpo.shared.sensor_core import SampleSource, ZenoError

# -- the band ---------------------------------------------------------------------------


def test_lower_edge_is_the_papers_inequality_solved_for_y() -> None:
    """eps_i > (alpha beta + beta - 1) y_i  <=>  y_i < y_i(t_k) / (1 + alpha), for any sign of y."""
    rng = np.random.default_rng(7)
    for _ in range(2000):
        alpha, beta = rng.uniform(0.05, 3), rng.uniform(1.01, 4)
        law = EventLawConfig(alpha, beta, rule="paper")
        y_k, y = rng.uniform(-2, 2, 3), rng.uniform(-2, 2, 3)
        eps = beta * y_k - y
        lo, hi = band(law, y_k)
        paper_fires = eps > law.gamma * y
        assert np.all(np.isinf(hi))
        # Away from the edge itself (measure zero) both formulations agree component by component.
        clear = np.abs(y - lo) > 1e-12
        assert np.array_equal(paper_fires[clear], (y < lo)[clear])


def test_positive_rule_adds_the_upper_edge_eps_nonnegative() -> None:
    law = EventLawConfig(0.3, 1.5)
    lo, hi = band(law, np.array([1.2, 0.0]))
    np.testing.assert_allclose(lo, [1.2 / 1.3, 0.0])
    np.testing.assert_allclose(hi, [1.8, 0.0])
    assert violation(np.array([1.81, 0.0]), lo, hi) == (TRIGGER_UPPER, 0)
    assert violation(np.array([0.9, 0.0]), lo, hi) == (TRIGGER_LOWER, 0)
    assert violation(np.array([1.0, 1e-12]), lo, hi) == (TRIGGER_UPPER, 1)  # degenerate band at y_k = 0
    assert violation(np.array([1.0, 0.0]), lo, hi) is None


def test_abs_threshold_widens_both_edges_and_the_drives() -> None:
    law = EventLawConfig(0.5, 2.0, abs_threshold=0.1)
    lo, hi = band(law, np.array([0.3]))
    np.testing.assert_allclose([lo[0], hi[0]], [0.1, 0.7])
    up, low = drive_values(law, np.array([0.3]))
    np.testing.assert_allclose([up[0], low[0]], [0.7, 0.1])
    up0, low0 = drive_values(law, np.array([0.0]))
    assert low0[0] == 0.0 and up0[0] == pytest.approx(0.1)  # the lower drive is clipped at y >= 0


# -- exact event times against a brute-force scan ---------------------------------------------


class _BruteForce:
    """Independent reference: the plant by direct matrix exponentials, the law by a dense scan
    (step ``dt``) and bisection to 1e-13 s on the exact solution."""

    def __init__(self, design: Design, dt: float) -> None:
        s = design.system
        self.A, self.B, self.C = s.dense_A(), s.B, s.C
        self.law = design.law
        self.inputs = design.scenario.input
        self.T = design.scenario.horizon
        self.dt = dt
        cuts = [0.0, *self.inputs.switch_times(0.0, self.T), self.T]
        self.starts = []
        x = design.scenario.x0.astype(float)
        for a, b in itertools.pairwise(cuts):
            self.starts.append((a, x))
            x = self._from(a, x, b)
        self.cuts = cuts

    def _aug(self, a: float) -> np.ndarray:
        n = self.A.shape[0]
        M = np.zeros((n + 1, n + 1))
        M[:n, :n] = self.A
        M[:n, n] = self.B @ self.inputs.at(a) if self.B.shape[1] else 0.0
        return M

    def _from(self, a: float, xa: np.ndarray, t: float) -> np.ndarray:
        return (expm(self._aug(a) * (t - a)) @ np.append(xa, 1.0))[: len(xa)]

    def x(self, t: float) -> np.ndarray:
        a, xa = next(s for s in reversed(self.starts) if s[0] <= t)
        return self._from(a, xa, t)

    def outside(self, t: float, lo: np.ndarray, hi: np.ndarray) -> bool:
        y = self.C @ self.x(t)
        return bool(np.any((y < lo) | (y > hi)))

    def events(self) -> list[tuple[float, int, int]]:
        grid = np.arange(0.0, self.T + 1e-12, self.dt)
        n = self.A.shape[0]
        X = np.empty((len(grid), n))
        for (a, xa), b in zip(self.starts, self.cuts[1:], strict=True):
            sel = np.flatnonzero((grid >= a) & ((grid <= b) if b == self.T else (grid < b)))
            if not sel.size:
                continue
            step = expm(self._aug(a) * self.dt)
            z = np.append(self._from(a, xa, float(grid[sel[0]])), 1.0)
            for j in sel:
                X[j] = z[:n]
                z = step @ z
        Y = X @ self.C.T
        out = []
        t_k, y_k = 0.0, self.C @ self.x(0.0)
        while True:
            lo, hi = band(self.law, y_k)
            start = t_k + 1e-9 * max(1.0, t_k)
            j0 = int(np.searchsorted(grid, start, side="right"))
            bad = np.flatnonzero(np.any((Y[j0:] < lo) | (Y[j0:] > hi), axis=1))
            if bad.size == 0:
                return out
            j = j0 + int(bad[0])
            a, b = max(grid[j - 1], start), grid[j]
            while b - a > 1e-13:
                m = 0.5 * (a + b)
                a, b = (a, m) if self.outside(m, lo, hi) else (m, b)
            t_e = b
            y_e = self.C @ self.x(t_e)
            reason, idx = violation(y_e, lo, hi) or (0, -1)
            out.append((t_e, reason, idx))
            t_k, y_k = t_e, y_e


def _exact_events(design: Design) -> list[tuple[float, int, int]]:
    return [(e.t, e.reason, e.output) for e in list(SampleSource(design))[1:]]


def _random_design(seed: int, rule: str) -> Design:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 4))
    r = int(rng.integers(1, 3))
    A = random_metzler_hurwitz(rng, n)
    C = rng.uniform(0.2, 1.0, (r, n))
    B = rng.uniform(0, 1, (n, 1))
    inputs = InputSchedule(np.array([0.0, 1.1, 2.7]), rng.uniform(0, 3, (3, 1)))
    x0 = rng.uniform(0, 2, n)
    return design_of(A, C, np.zeros((n, r)), x0, B=B, inputs=inputs, alpha=0.2, beta=1.3, rule=rule, horizon=4.0)


@pytest.mark.parametrize(
    ("seed", "rule"), [(0, "positive"), (7, "positive"), (10, "positive"), (3, "paper"), (14, "paper")]
)
def test_exact_event_times_match_a_dense_scan(seed: int, rule: str) -> None:
    design = _random_design(seed, rule)
    got = _exact_events(design)
    ref = _BruteForce(design, dt=5e-4).events()
    assert len(got) == len(ref) and len(got) >= 2
    for (t, reason, idx), (t_ref, reason_ref, idx_ref) in zip(got, ref, strict=True):
        assert abs(t - t_ref) < 1e-9
        assert (reason, idx) == (reason_ref, idx_ref)


def test_example1_event_times_match_a_dense_scan() -> None:
    design = example1(0.3)
    got = _exact_events(design)
    ref = _BruteForce(design, dt=5e-4).events()
    assert len(got) == len(ref) == 26
    assert max(abs(a[0] - b[0]) for a, b in zip(got, ref, strict=True)) < 1e-9


def test_grazing_crossing_between_scan_points_is_found() -> None:
    """y peaks barely (1e-8 relative) above beta*y0 for ~1e-4 s, far less than the monitor's scan step."""
    design = example1(0.3)
    bf = _BruteForce(design, dt=1e-3)
    ts = np.linspace(0.5, 1.0, 20001)
    ys = np.array([(bf.C @ bf.x(float(t)))[0] for t in ts])
    y_peak = ys.max()
    beta = (y_peak / 1.2) * (1 - 1e-8)
    grazing = design.with_law(beta=beta)
    got = _exact_events(grazing)
    assert got[0][1] == TRIGGER_UPPER
    ref = _BruteForce(grazing.with_scenario(grazing.scenario.with_overrides(horizon=1.5)), dt=1e-5).events()
    assert abs(got[0][0] - ref[0][0]) < 1e-9
    assert 0.5 < got[0][0] < 1.0


def test_sampled_monitor_fires_at_the_first_check_after_the_crossing() -> None:
    design = example1(0.5)
    exact = [e.t for e in SampleSource(design)][1:]
    h = 1e-3
    sampled = [e.t for e in SampleSource(design, monitor="sampled", h=h)][1:]
    assert len(exact) == len(sampled) == 17
    d = np.array(sampled) - np.array(exact)
    # The k-th sampled event restarts from a slightly later sample, so it may drift a little more than h.
    assert np.all(d > -1e-12) and d[0] <= h + 1e-12 and np.all(d < 20 * h)
    assert all(abs(t / h - round(t / h)) < 1e-6 for t in sampled)


# -- the literal law's failure mode -------------------------------------------------------------


def test_paper_rule_lets_y_exceed_beta_y_tk() -> None:
    """Example 1: y rises from 1.2 to about 2.48 > beta*y0 = 1.8 and the literal law never fires
    on the way up, so eps = beta*y(t_k) - y < 0 -- the premise of the upper estimate is false."""
    design = example1(0.3, rule="paper")
    events = list(SampleSource(design))
    t1 = events[1].t
    assert events[1].reason == TRIGGER_LOWER
    bf = _BruteForce(design, dt=1e-3)
    ts = np.linspace(0.0, t1, 2001)
    y = np.array([(bf.C @ bf.x(float(t)))[0] for t in ts])
    eps = 1.5 * 1.2 - y
    assert y.max() == pytest.approx(2.4809, abs=1e-3)
    assert eps.min() < -0.68
    # The default rule sends the moment y reaches 1.8.
    first = list(SampleSource(example1(0.3)))[1]
    assert first.reason == TRIGGER_UPPER and first.y[0] == pytest.approx(1.8, abs=1e-9)


# -- Zeno -------------------------------------------------------------------------------------


def test_lower_edge_events_respect_theorem2_bound_on_random_positive_plants() -> None:
    """For y = C x of a positive plant, y'/y >= min_j A_jj >= -||A||, so a drop by (1 + alpha) takes at
    least ln(1 + alpha)/||A|| >= alpha/((alpha + 1)||A||): Theorem 2 holds for the lower-edge events."""
    rng = np.random.default_rng(11)
    checked = 0
    for _ in range(12):
        n = int(rng.integers(1, 4))
        A = random_metzler_hurwitz(rng, n)
        C = rng.uniform(0.1, 1.0, (1, n))
        x0 = rng.uniform(0.1, 2, n)
        for alpha in (0.1, 0.5, 2.0):
            design = design_of(A, C, np.zeros((n, 1)), x0, alpha=alpha, rule="paper", horizon=6.0)
            times = np.array([e.t for e in SampleSource(design)])
            if len(times) < 2:
                continue
            bound = alpha / ((alpha + 1) * np.linalg.norm(A, 2))
            assert np.diff(times).min() >= bound
            checked += 1
    assert checked >= 20


def test_upper_edge_can_fire_faster_than_theorem2_bound() -> None:
    """The upper edge (default rule) is not covered by Theorem 2: with x1 small and x2 large,
    y = x1 grows at a rate far above ||A|| and reaches 1.5 y(t_k) in about 1 ms."""
    design = example1(0.3)
    design = design.with_scenario(design.scenario.with_overrides(x0=[0.01, 1.8]))
    times = np.array([e.t for e in SampleSource(design)])
    bound = 0.3 / (1.3 * np.linalg.norm(design.system.dense_A(), 2))
    assert np.diff(times).min() < bound / 50


def test_output_at_zero_without_guards_is_a_finite_geometric_cascade() -> None:
    """Mathematically, y(0) = 0 makes the band [0, 0] and events accumulate at t0 (Zeno). The exact
    monitor starts each search 1e-12 s after t_k, which turns that into a finite cascade whose
    inter-event times grow geometrically (y grows linearly from 0, each event multiplies y_k by beta):
    about log(0.36 s / 1e-12 s) / log(1.5) = 65 upper events before y turns."""
    design = example1(0.3)
    design = design.with_scenario(design.scenario.with_overrides(x0=[0.0, 1.8]))
    events = list(SampleSource(design))
    upper = [e for e in events if e.reason == TRIGGER_UPPER]
    assert 55 <= len(upper) <= 75
    iet = np.diff([e.t for e in upper[:20]])
    assert iet[0] < 1e-11
    np.testing.assert_allclose(iet[5:] / iet[4:-1], 1.5, rtol=0.05)


@pytest.mark.parametrize(
    ("guard", "max_events", "min_iet"),
    [({"abs_threshold": 1e-3}, 45, 1e-4), ({"min_inter_event": 0.05}, 35, 0.05 - 1e-12)],
)
def test_guards_stop_the_cascade_at_zero(guard: dict, max_events: int, min_iet: float) -> None:
    design = example1(0.3, **guard)
    design = design.with_scenario(design.scenario.with_overrides(x0=[0.0, 1.8]))
    events = list(SampleSource(design))
    assert 1 < len(events) - 1 <= max_events
    assert np.diff([e.t for e in events]).min() >= min_iet
    if "min_inter_event" in guard:
        assert any(e.reason == TRIGGER_LATE for e in events)


def test_noisy_output_near_zero_storms_without_guard_and_not_with_it() -> None:
    """y = x1 decays towards 0 under noise of std 1e-3: once y is comparable to the noise, the relative
    band is left at almost every check (a storm); an absolute term of 5 sigma stops it."""
    design = example1(0.3)
    design = design.with_scenario(design.scenario.with_overrides(x0=[1.2, 0.0], horizon=10.0))
    with pytest.raises(ZenoError):
        list(SampleSource(design, monitor="sampled", noise_std=1e-3, seed=1, max_events=300))
    guarded = design.with_law(abs_threshold=5e-3)
    events = list(SampleSource(guarded, monitor="sampled", noise_std=1e-3, seed=1, max_events=300))
    assert len(events) - 1 < 40
    # Pure noise around an output that is exactly zero: no storm either.
    zero = guarded.with_scenario(guarded.scenario.with_overrides(x0=[0.0, 0.0]))
    assert len(list(SampleSource(zero, monitor="sampled", noise_std=1e-3, seed=2, max_events=300))) - 1 <= 2


def test_drive_edges_are_drive_values_bit_for_bit() -> None:
    """The plain-float form of the band edges (a lone sample's path) and the array form (batches
    and the full path) are the same arithmetic; a change to one alone fails here."""
    from etpo.shared.event_law import drive_edges

    rng = np.random.default_rng(3)
    for alpha, beta, delta in ((0.3, 1.5, 0.0), (0.5, 2.0, 1e-3), (0.9, 1.1, 0.25)):
        law = EventLawConfig(alpha=alpha, beta=beta, abs_threshold=delta)
        for y in (rng.uniform(0, 3, 4), np.zeros(2), np.array([delta * (1 + alpha)]), np.array([1e100])):
            up, lo = drive_values(law, y)
            assert drive_edges(law, y.tolist()) == [*up.tolist(), *lo.tolist()]
