"""What a reading proves (shared/measurement.py): valid under the declared noise, and shown to break beyond it."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from etpo.shared.measurement import EMPTY_RTOL, intersect, reading_interval

INF = np.array([np.inf])
NO_MIN = np.array([-np.inf])


@st.composite
def cases(draw: st.DrawFn, noise_scale: float = 1.0) -> tuple:
    n = draw(st.integers(1, 4))
    r = draw(st.integers(1, 3))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    C = rng.uniform(0, 2, (r, n)) * (rng.uniform(0, 1, (r, n)) < 0.6)
    x = rng.uniform(0, 5, n)
    lower = np.maximum(x - rng.uniform(0, 3, n), 0.0)
    upper = x + rng.uniform(0, 3, n)
    v_abs = rng.uniform(0, 0.2, r)
    v_rel = rng.uniform(0, 0.1, r)
    y = C @ x
    v = noise_scale * rng.uniform(-1, 1, r) * (v_abs + v_rel * y)
    return C, x, lower, upper, v_abs, v_rel, y + v


@settings(max_examples=400, deadline=None)
@given(cases())
def test_a_reading_inside_the_noise_bound_never_cuts_the_true_state_out(case: tuple) -> None:
    C, x, lower, upper, v_abs, v_rel, y_meas = case
    r = C.shape[0]
    lo, hi = reading_interval(y_meas, v_abs, v_rel, np.full(r, -np.inf), np.full(r, np.inf))
    assert np.all(lo <= C @ x) and np.all(C @ x <= hi)
    cut = intersect(lower, upper, C, lo, hi)
    assert not cut.empty
    assert np.all(cut.lower <= x) and np.all(x <= cut.upper)
    assert np.all(cut.lower >= lower) and np.all(cut.upper <= upper)


def test_noise_beyond_the_declared_bound_breaks_the_guarantee() -> None:
    """The same check with noise 3x the declared bound: it must cut the truth out, or find it empty."""
    broken = 0
    rng = np.random.default_rng(1)
    for _ in range(300):
        x = rng.uniform(0.5, 5, 2)
        C = np.array([[1.0, 0.0]])
        v_abs = np.array([0.1])
        y_meas = C @ x + 3 * 0.1 * rng.choice([-1.0, 1.0])
        lo, hi = reading_interval(y_meas, v_abs, np.zeros(1), NO_MIN, INF)
        cut = intersect(x - 1.0, x + 1.0, C, lo, hi)
        if cut.empty or not (np.all(cut.lower <= x) and np.all(x <= cut.upper)):
            broken += 1
    assert broken == 300


def test_a_one_state_row_pins_that_state_to_the_noise_bound() -> None:
    lo, hi = reading_interval(np.array([2.0]), np.array([0.05]), np.zeros(1), NO_MIN, INF)
    cut = intersect(np.array([0.0, 0.0]), np.array([10.0, 10.0]), np.array([[1.0, 0.0]]), lo, hi)
    assert np.allclose(cut.lower, [1.95, 0.0]) and np.allclose(cut.upper, [2.05, 10.0])


def test_a_general_row_tightens_each_seen_state_from_the_others() -> None:
    # y = x1 + 2 x2 in [4, 4]; x1 in [0, 10], x2 in [0, 10]: x1 <= 4, x2 <= 2, and lower bounds follow.
    cut = intersect(np.zeros(2), np.full(2, 10.0), np.array([[1.0, 2.0]]), np.array([4.0]), np.array([4.0]))
    assert np.allclose(cut.upper, [4.0, 2.0]) and np.allclose(cut.lower, [0.0, 0.0])
    cut = intersect(np.array([3.0, 0.0]), np.full(2, 10.0), np.array([[1.0, 2.0]]), np.array([4.0]), np.array([4.0]))
    assert np.allclose(cut.upper, [4.0, 0.5]) and np.allclose(cut.lower, [3.0, 0.0])


def test_a_saturated_reading_proves_only_one_side() -> None:
    lo, hi = reading_interval(np.array([10.0, 0.0]), np.full(2, 0.1), np.zeros(2), np.zeros(2), np.full(2, 10.0))
    assert hi[0] == np.inf and np.isclose(lo[0], 9.9)
    assert lo[1] == 0.0 and np.isclose(hi[1], 0.1)


def test_a_contradicting_reading_is_reported_not_repaired() -> None:
    cut = intersect(np.array([5.0]), np.array([6.0]), np.array([[1.0]]), np.array([1.0]), np.array([2.0]))
    assert cut.empty and cut.lower.tolist() == [5.0] and cut.upper.tolist() == [6.0]


def test_a_relative_bound_of_one_proves_nothing_and_is_refused() -> None:
    import pytest

    with pytest.raises(ValueError, match="v_rel >= 1"):
        reading_interval(np.array([1.0]), np.zeros(1), np.ones(1), NO_MIN, INF)


def test_edges_crossed_by_round_off_are_kept_and_a_real_gap_is_empty() -> None:
    """A state on the bracket's edge read on the band's edge: the cut edges may cross by the propagation's
    round-off, which proves nothing (kept, in order); a gap beyond ``EMPTY_RTOL`` is evidence (empty)."""
    C = np.array([[1.0, 0.0]])
    lower, upper = np.array([0.5, 0.0]), np.array([1.0, 2.0])
    near = intersect(lower, upper, C, np.array([1.0 + 1e-14]), np.array([2.0]))
    assert not near.empty and near.lower[0] <= near.upper[0] and near.lower[0] <= 1.0 <= near.upper[0] + 1e-13
    far = intersect(lower, upper, C, np.array([1.0 + 100 * EMPTY_RTOL]), np.array([2.0]))
    assert far.empty and np.array_equal(far.upper, upper)
