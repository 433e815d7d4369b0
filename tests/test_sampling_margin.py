"""The sampled monitor's margin (shared/sampling_margin.py): it holds for every admissible plant, and a
margin for a shorter period than the real one is broken."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from etpo.shared.model import PositiveSystem
from etpo.shared.sampling_margin import sampled_margin
from etpo.shared.uncertainty import Uncertainty

SYSTEM = PositiveSystem.from_dict(
    {"name": "p", "A": [[-1.0, 3.0], [0.0, -1.0]], "B": [[1.0], [0.5]], "C": [[1.0, 0.0]]}
)
BOUNDS = Uncertainty.declare(SYSTEM, {"A_rel": 0.1, "B_rel": 0.1, "w_lo": -0.05, "w_hi": 0.05})
X_MAX = np.array([10.0, 10.0])
U_MAX = np.array([2.0])


def _worst_excursion(seed: int, period: float, extreme: bool = False) -> tuple[float, float]:
    """Largest |y(t) - y(t_j)| over the check periods of a run, for a plant switching inside the bounds
    (``extreme``: held at the bounds that push ``y`` up fastest)."""
    rng = np.random.default_rng(seed)
    x = np.array([0.0, 3.0]) if extreme else rng.uniform(0, 3, 2)
    dt = period / 50
    worst = 0.0
    y_check = float((SYSTEM.C @ x)[0])
    for k in range(2000):
        if k % 50 == 0:
            y_check = float((SYSTEM.C @ x)[0])
        if extreme:
            A, B, w, u = BOUNDS.A_hi, BOUNDS.B_hi, BOUNDS.w_hi, U_MAX
        else:
            A = rng.uniform(BOUNDS.A_lo, BOUNDS.A_hi)
            B = rng.uniform(BOUNDS.B_lo, BOUNDS.B_hi)
            w = rng.choice([BOUNDS.w_lo[0], BOUNDS.w_hi[0]], size=2)
            u = rng.uniform(0, U_MAX)
        x = np.clip(x + dt * (A @ x + B @ u + w), 0, X_MAX)
        worst = max(worst, abs(float((SYSTEM.C @ x)[0]) - y_check))
    return worst, float(np.max(x))


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([0.01, 0.05, 0.2]), st.booleans())
def test_no_admissible_plant_moves_y_further_than_the_margin_between_checks(
    seed: int, period: float, extreme: bool
) -> None:
    worst, _ = _worst_excursion(seed, period, extreme)
    assert worst <= sampled_margin(SYSTEM.C, BOUNDS, X_MAX, U_MAX, period)[0]


def test_a_margin_for_a_ten_times_shorter_period_is_exceeded() -> None:
    """The check can fail: assume the monitor checks 10x more often than it does."""
    period = 0.2
    worst, _ = _worst_excursion(0, period, extreme=True)
    assert worst <= sampled_margin(SYSTEM.C, BOUNDS, X_MAX, U_MAX, period)[0]
    assert worst > sampled_margin(SYSTEM.C, BOUNDS, X_MAX, U_MAX, period / 10)[0]


def test_the_exact_monitor_has_margin_zero_and_bad_periods_are_refused() -> None:
    assert sampled_margin(SYSTEM.C, BOUNDS, X_MAX, U_MAX, 0.0).tolist() == [0.0]
    with pytest.raises(ValueError, match="period must be a finite number"):
        sampled_margin(SYSTEM.C, BOUNDS, X_MAX, U_MAX, -1.0)
    with pytest.raises(ValueError, match="x_max must be finite"):
        sampled_margin(SYSTEM.C, BOUNDS, np.array([np.inf, 1.0]), U_MAX, 0.1)
