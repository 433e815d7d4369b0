"""The robust bracket (docs/design.md, "Robust bracket"): random interval plants, switching inside the
bounds, disturbances and bounded noise, exact and sampled monitors -- and the runs that must break it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from robust_helpers import Piece, interval_design, piece_between, run_switched

from etpo.design_tool.interval_design import design_interval_gain
from etpo.shared.design_file import EventLawConfig
from etpo.shared.errors import DesignError
from etpo.shared.law_dynamics import dynamics_for, intersects
from etpo.shared.observer import BracketObserver
from etpo.shared.proven_band import ProvenBand
from etpo.shared.uncertainty import Uncertainty

H = 0.02  # the sensor's check period in these runs (s)


def _bounds(rng: np.random.Generator, n: int, r: int, *, noisy: bool, period: float) -> Uncertainty:
    """Metzler bounds ``A_lo <= A_hi`` (A_hi diagonally dominant, so Hurwitz), B, w and noise bounds."""
    off_hi = rng.uniform(0.0, 1.5, (n, n)) * (rng.uniform(size=(n, n)) < 0.6)
    np.fill_diagonal(off_hi, 0.0)
    off_lo = off_hi * rng.uniform(0.0, 1.0, (n, n))
    A_hi = off_hi.copy()
    np.fill_diagonal(A_hi, -(off_hi.sum(axis=1) + rng.uniform(0.3, 1.5, n)))
    A_lo = off_lo.copy()
    np.fill_diagonal(A_lo, np.diag(A_hi) - rng.uniform(0.0, 1.0, n))
    B_hi = rng.uniform(0.5, 1.5, (n, 1))
    B_lo = B_hi * rng.uniform(0.6, 1.0, (n, 1))
    w_lo = -rng.uniform(0.0, 0.2, n)
    w_hi = rng.uniform(0.0, 0.3, n)
    v_abs = rng.uniform(0.0, 0.05, r) if noisy else np.zeros(r)
    v_rel = rng.uniform(0.0, 0.05, r) if noisy else np.zeros(r)
    return Uncertainty(
        A_lo,
        A_hi,
        B_lo,
        B_hi,
        w_lo,
        w_hi,
        v_abs,
        v_rel,
        np.full(r, -np.inf),
        np.full(r, np.inf),
        sample_period=period,
        x_max=np.full(n, 30.0),
    )


def _case(seed: int, n: int, r: int, monitor: str):
    rng = np.random.default_rng(seed)
    noisy = monitor == "sampled"
    bounds = _bounds(rng, n, r, noisy=noisy, period=H if monitor == "sampled" else 0.0)
    C = rng.uniform(0.0, 1.0, (r, n)) * (rng.uniform(size=(r, n)) < 0.7)
    for k in range(r):
        if not C[k].any():
            C[k, rng.integers(n)] = 1.0
    try:
        L = design_interval_gain(bounds.A_lo, bounds.A_hi, C, objective=str(rng.choice(["feasible", "decay"]))).L
    except DesignError:
        return None
    law = EventLawConfig(float(rng.choice([0.1, 0.3, 1.0])), float(rng.choice([1.1, 1.5])), abs_threshold=0.02)
    x0 = rng.uniform(0.2, 2.0, n)
    x_lo0, x_hi0 = x0 * rng.uniform(0.0, 1.0, n), x0 * rng.uniform(1.0, 2.0, n) + 0.1
    design = interval_design(bounds, C, L, law, np.array([1.0]), x_lo0, x_hi0, x0, horizon=4.0)
    pieces = [piece_between(rng, bounds, t) for t in (0.0, *np.sort(rng.choice(np.arange(1, 200) * H, 5)))]

    def noise(y: np.ndarray) -> np.ndarray:
        b = bounds.noise_bound(y)
        k = rng.integers(3)  # the extremes of the bound, or anywhere inside
        return b if k == 0 else (-b if k == 1 else rng.uniform(-1.0, 1.0, y.shape) * b)

    return design, pieces, noise if noisy else None


@pytest.mark.filterwarnings("ignore:.*not observable:UserWarning")
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(2, 4),
    r=st.integers(1, 2),
    monitor=st.sampled_from(["exact", "sampled"]),
)
def test_random_interval_plants_never_break_the_bracket(seed: int, n: int, r: int, monitor: str) -> None:
    """Models, inputs, disturbances and noise drawn inside the bounds (corners included, switching
    between pieces): zero violations at every check and event time, and no assumption flagged."""
    case = _case(seed, n, r, monitor)
    assume(case is not None)
    design, pieces, noise = case
    res = run_switched(design, pieces, h=H, monitor=monitor, noise=noise)
    assume(res.x_min >= 0 and res.x_max <= 30.0)  # the plant stayed positive and in its declared range
    assert res.violations == 0, (res.min_upper, res.min_lower)
    assert res.failed == []
    assert res.checked > 100


def _academic_interval(w_hi: float, *, v_abs: float = 0.0, period: float = 0.0, u: float = 1.0, L=None):
    """A fixed 2-state interval plant (measured first state) with a gain from the interval LP."""
    A_lo = np.array([[-1.3, 2.5], [0.0, -1.2]])
    A_hi = np.array([[-0.8, 3.0], [0.0, -0.9]])
    C = np.array([[1.0, 0.0]])
    bounds = Uncertainty(
        A_lo,
        A_hi,
        np.array([[0.8], [0.4]]),
        np.array([[1.0], [0.5]]),
        np.zeros(2),
        np.full(2, w_hi),
        np.array([v_abs]),
        np.zeros(1),
        np.full(1, -np.inf),
        np.full(1, np.inf),
        sample_period=period,
        x_max=np.full(2, 20.0),
    )
    L = design_interval_gain(A_lo, A_hi, C).L if L is None else np.asarray(L, dtype=float)
    law = EventLawConfig(0.1, 1.1, abs_threshold=0.01)
    x0 = np.array([3.0, 3.5])
    return bounds, interval_design(bounds, C, L, law, np.array([u]), np.zeros(2), np.array([4.0, 4.0]), x0, 8.0)


def test_a_disturbance_inside_the_bound_holds_and_one_beyond_it_breaks_the_bracket() -> None:
    """The upper half runs w_hi: a true disturbance 0.5 above the declared w_hi = 0.1 must show up."""
    bounds, design = _academic_interval(0.1)
    inside = [Piece(0.0, bounds.A_hi, bounds.B_hi, bounds.w_hi)]
    held = run_switched(design, inside, h=H, monitor="exact")
    assert held.violations == 0 and held.failed == []
    beyond = [Piece(0.0, bounds.A_hi, bounds.B_hi, bounds.w_hi + 0.5)]
    broken = run_switched(design, beyond, h=H, monitor="exact")
    assert broken.violations > 0 or broken.failed, "a disturbance beyond the declared bound went unnoticed"
    assert broken.min_upper < 0 or "noise, disturbance or model bound" in broken.failed


def test_noise_beyond_the_bound_is_reported_as_an_empty_intersection() -> None:
    """Readings 0.5 off the truth (either sign) with a declared noise bound of 0.01: two readings
    contradict each other, the intersection is empty and the failure is named with its time."""
    bounds, design = _academic_interval(0.0, v_abs=0.01, period=H)
    pieces = [Piece(0.0, bounds.A_lo, bounds.B_lo, bounds.w_lo)]
    rng = np.random.default_rng(3)
    ok = run_switched(design, pieces, h=H, monitor="sampled", noise=lambda y: rng.choice([-0.01, 0.01], y.shape))
    assert ok.violations == 0 and ok.failed == []
    bad = run_switched(design, pieces, h=H, monitor="sampled", noise=lambda y: rng.choice([-0.5, 0.5], y.shape))
    assert "noise, disturbance or model bound" in bad.failed
    assert bad.observer is not None and bad.observer.assumptions.failed[0].t > 0


def test_the_sampled_monitor_needs_its_margin() -> None:
    """A fast decay checked once a second: with the margin for that period the bracket holds between
    and at the checks; the same run on a design that declares the exact monitor (no margin) breaks."""
    gain = [[2.0], [0.0]]  # the band drives the bracket only through L (the LP's gain here is 0)
    bounds, with_margin = _academic_interval(0.0, period=1.0, u=0.0, L=gain)
    _, no_margin = _academic_interval(0.0, period=0.0, u=0.0, L=gain)
    pieces = [Piece(0.0, bounds.A_lo, bounds.B_lo, bounds.w_lo)]
    held = run_switched(with_margin, pieces, h=1.0, monitor="sampled")
    assert held.violations == 0 and held.events > 0
    assert run_switched(no_margin, pieces, h=1.0, monitor="sampled").violations > 0


def test_the_exact_design_keeps_the_nominal_dynamics_and_no_intersection() -> None:
    """All-default bounds are the exact observer: same matrices, no constant forcing, bulk allowed."""
    from sim_helpers import example1

    d = example1()
    exact = Uncertainty.exact(d.system)
    assert not exact.needs_robust_observer
    for design in (d, d.__class__(d.system, d.scenario, d.law, d.L, uncertainty=None)):
        obs = BracketObserver(design)
        assert not intersects(design) and obs.bulk_ok
        F = d.system.dense_A() - d.L @ d.system.C
        np.testing.assert_array_equal(dynamics_for(design).flow.F[:2, :2], F)
        np.testing.assert_array_equal(dynamics_for(design).flow.F[2:, 2:], F)


def test_the_robust_halves_run_the_bounds() -> None:
    bounds, design = _academic_interval(0.1)
    dyn = dynamics_for(design)
    LC = design.L @ design.system.C
    np.testing.assert_array_equal(dyn.flow.F[:2, :2], bounds.A_hi - LC)
    np.testing.assert_array_equal(dyn.flow.F[2:, 2:], bounds.A_lo - LC)
    g = np.array(dyn.bracket(dyn.input_forcing(np.array([1.0]))))
    np.testing.assert_allclose(g, np.concatenate([bounds.B_hi[:, 0] + 0.1, bounds.B_lo[:, 0]]), atol=1e-12)
    assert not BracketObserver(design).bulk_ok


def test_a_transmitted_input_replaces_the_scenario_input_from_its_sample_on() -> None:
    from sim_helpers import design_of

    A = np.array([[-1.0, 0.5], [0.2, -2.0]])
    d = design_of(A, np.array([[1.0, 0.0]]), np.zeros((2, 1)), np.array([1.0, 1.0]), B=np.array([[1.0], [0.5]]))
    a, b = BracketObserver(d), BracketObserver(d)
    a.apply(0.0, np.array([1.0]))
    b.apply(0.0, np.array([1.0]), u_k=np.array([0.0]))  # the scenario's input is 0 too: the same
    assert a.estimate(1.0).upper.tolist() == b.estimate(1.0).upper.tolist()
    b.apply(1.0, np.array([1.0]), u_k=np.array([2.0]))
    a.apply(1.0, np.array([1.0]))
    assert np.all(b.estimate(2.0).lower >= a.estimate(2.0).lower) and np.any(
        b.estimate(2.0).upper > a.estimate(2.0).upper
    )
    assert not b.bulk_ok and a.bulk_ok
    with pytest.raises(ValueError, match="transmitted input"):
        b.apply(2.0, np.array([1.0]), u_k=np.array([-1.0]))


def test_the_observer_flags_a_bracket_that_leaves_the_declared_range() -> None:
    """lower > x_max proves the state left its range; upper > x_max only leaves it unverified."""
    _, design = _academic_interval(0.0)
    obs = BracketObserver(design)
    mon = obs.assumptions
    mon.check_bracket(1.0, np.array([0.0, 0.0]), np.array([25.0, 1.0]))
    assert [f.name for f in mon.unverified] == ["state range x_max[0]"] and mon.guaranteed
    mon.check_bracket(2.0, np.array([21.0, 0.0]), np.array([25.0, 1.0]))
    assert [(f.name, f.t) for f in mon.failed] == [("state range x_max[0]", 2.0)] and not mon.guaranteed


def test_a_snapshot_keeps_what_the_observer_saw_fail() -> None:
    _, design = _academic_interval(0.0, v_abs=0.01)
    obs = BracketObserver(design)
    obs.apply(0.0, np.array([3.0]))
    obs.apply(0.5, np.array([0.2]))  # far below what the bracket allows: an empty intersection
    assert [f.name for f in obs.assumptions.failed] == ["noise, disturbance or model bound"]
    back = BracketObserver.restored(design, obs.snapshot())
    assert back.assumptions.failures == obs.assumptions.failures
    assert back.estimate(1.0).to_dict() == obs.estimate(1.0).to_dict()
    assert "assumptions" not in BracketObserver(_academic_interval(0.0)[1]).snapshot()


def test_only_exact_designs_under_the_scenario_input_are_offered_to_the_batch_engine() -> None:
    from sim_helpers import example1

    exact = BracketObserver(example1())
    assert exact.constant_input
    exact.apply(0.0, np.array([1.0]), u_k=np.zeros(0))
    assert not exact.constant_input and not exact.bulk_ok  # a transmitted input: sample by sample
    assert not BracketObserver(_academic_interval(0.1)[1]).constant_input


def test_the_proven_band_is_the_band_widened_by_noise_and_margin_and_nothing_else() -> None:
    from etpo.shared.event_law import drive_edges

    bounds, design = _academic_interval(0.0)
    law, C, y = design.law, design.system.C, [2.0]
    plain = ProvenBand(law, bounds, C, np.array([1.0]))
    np.testing.assert_allclose(plain.edges(y), drive_edges(law, y), rtol=1e-14)
    assert plain.edges(y)[0] >= drive_edges(law, y)[0] and plain.edges(y)[1] <= drive_edges(law, y)[1]
    noisy, _ = _academic_interval(0.0, v_abs=0.05, period=0.1)
    band = ProvenBand(law, noisy, C, np.array([1.0]))
    up, lo = drive_edges(law, y)
    m = float(band.margin[0])
    assert m > 0
    np.testing.assert_allclose(band.edges(y), [up + 0.05 + m, max(lo - 0.05 - m, 0.0)], rtol=1e-14)
    quiet = ProvenBand(law, _academic_interval(0.0, v_abs=0.05)[0], C, np.array([1.0]))  # exact monitor
    np.testing.assert_allclose(quiet.edges(y), [up + 0.05, lo - 0.05], rtol=1e-14)


def test_readings_and_bands_beyond_the_sensor_range_and_inputs_beyond_the_margin_are_named() -> None:
    bounds, _ = _academic_interval(0.0, v_abs=0.01, period=0.1)
    ranged = replace(bounds, y_min=np.zeros(1), y_max=np.array([5.0]))
    design = interval_design(
        ranged,
        np.array([[1.0, 0.0]]),
        np.zeros((2, 1)),
        EventLawConfig(0.1, 1.1, abs_threshold=0.01),
        np.array([1.0]),
        np.zeros(2),
        np.array([8.0, 8.0]),
        np.array([4.0, 1.0]),
        4.0,
    )
    obs = BracketObserver(design)
    obs.apply(0.0, np.array([4.0]))  # in range, band edge 4.41 below y_max: nothing to say
    assert obs.assumptions.failures == ()
    obs.apply(0.1, np.array([4.8]))  # the band's upper edge 5.29 passes y_max: the state range proves y <= 20
    assert obs.assumptions.failed == ()
    band = ProvenBand(design.law, ranged, design.system.C, np.array([1.0]))
    assert band.edges([4.8])[0] == 20.0 and band.edges([4.0])[0] < 20.0
    obs.apply(0.2, np.array([4.5]), u_k=np.array([3.0]))  # the margin was proven for u <= 1
    assert "input bound u_max[0]" in [f.name for f in obs.assumptions.failed]
    # With no state range declared (exact monitor), nothing bounds y above a saturating band: named.
    unranged = replace(ranged, sample_period=0.0, x_max=None)
    blind = BracketObserver(replace(design, uncertainty=unranged))
    blind.apply(0.0, np.array([4.8]))
    assert [f.name for f in blind.assumptions.failed] == ["sensor range y_max[0]"]
    other = BracketObserver(design)
    other.apply(0.0, np.array([6.0]))  # a reading above the declared range
    assert (
        other.assumptions.failed[0].name == "sensor range y_max[0]"
        and "reading 6" in other.assumptions.failed[0].detail
    )


def test_the_checks_that_sent_nothing_cut_the_bracket_and_a_sensor_that_hides_one_breaks_it() -> None:
    """Sampled monitor at the design's period: every check that sent nothing proves the output in the
    band there, and the observer cuts the bracket to it (much narrower output bracket than the
    propagated one, still valid). A sensor that skips a due transmission makes that cut wrong: the
    bracket breaks (the cut uses the checks, it does not just look narrow)."""
    bounds, design = _academic_interval(0.05, v_abs=0.01, period=H)
    pieces = [Piece(0.0, bounds.A_hi, bounds.B_hi, bounds.w_hi)]
    held = run_switched(design, pieces, h=H, monitor="sampled")
    assert held.violations == 0 and held.failed == [] and held.events > 0
    obs = BracketObserver(design)
    obs.apply(0.0, np.array([3.0]))
    band = ProvenBand(design.law, bounds, design.system.C, np.array([1.0]))
    lo, hi = band.checked([3.0])
    at = obs.estimate(5 * H)  # cut at H, 2H, ..., 5H
    assert lo[0] - 1e-12 <= at.lower[0] and at.upper[0] <= hi[0] + 1e-12
    # The propagated bracket without any cut: a dead time after each event means silence proves nothing
    # (an exact monitor would cut on its own grid, every instant being a silent check).
    uncut = BracketObserver(
        replace(design, uncertainty=replace(bounds, sample_period=0.0)).with_law(min_inter_event=1e-9)
    )
    uncut.apply(0.0, np.array([3.0]))
    assert uncut.estimate(5 * H).upper[0] - uncut.estimate(5 * H).lower[0] > at.upper[0] - at.lower[0]
    # A sensor whose output left the band at the check t = 2H and stayed silent: the cut there
    # excludes that output, which the propagated (uncut) bracket still holds.
    y_true = float(hi[0]) + 0.05
    assert obs.estimate(2 * H).upper[0] < y_true < uncut.estimate(2 * H).upper[0]
