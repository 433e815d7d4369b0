"""The bracket met with the declared state box ``[x_min, x_max]`` (docs/design.md, "Laws"): while the state
stays in the box (a declared assumption of the interval model) the met bracket holds and never leaves the
box; a box narrower than the true range breaks it, and the edge the box replaced is still reported unverified."""

from __future__ import annotations

import numpy as np
import pytest
from robust_helpers import Piece, interval_design, linear_pieces, run_switched

from etpo.design_tool.interval_design import design_interval_gain
from etpo.shared.design_file import EventLawConfig
from etpo.shared.uncertainty import Uncertainty

A_LO = np.array([[-1.3, 2.5], [0.0, -1.2]])
A_HI = np.array([[-0.8, 3.0], [0.0, -0.9]])
C = np.array([[1.0, 0.0]])
X0 = np.array([3.0, 3.5])
H = 0.01


def _design(x_max: np.ndarray):
    """A 2-state interval plant, first state measured, send-on-delta 0.05, prior box [0, 4]^2."""
    b = Uncertainty(
        A_LO,
        A_HI,
        np.array([[0.8], [0.4]]),
        np.array([[1.0], [0.5]]),
        np.zeros(2),
        np.full(2, 0.3),
        np.array([0.0]),
        np.zeros(1),
        np.full(1, -np.inf),
        np.full(1, np.inf),
        x_max=np.asarray(x_max, dtype=float),
    )
    law = EventLawConfig(0.1, 1.1, abs_threshold=0.05, kind="absolute")
    L = design_interval_gain(A_LO, A_HI, C).L
    return b, interval_design(b, C, L, law, np.array([1.0]), np.zeros(2), np.full(2, 4.0), X0, 8.0)


def _pieces(b: Uncertainty) -> list[Piece]:
    return [Piece(0.0, A_LO, b.B_lo, np.zeros(2)), Piece(4.0, A_HI, b.B_hi, b.w_hi)]


def _truth_max(b: Uncertainty) -> np.ndarray:
    prop, x, top = linear_pieces(_pieces(b), np.array([1.0])), X0.copy(), X0.copy()
    for j in range(round(8.0 / H)):
        x = prop(x, j * H, H)
        top = np.maximum(top, x)
    return top


def test_a_box_that_holds_the_state_cuts_the_bracket_and_keeps_it_valid() -> None:
    b, _ = _design(np.full(2, 20.0))
    box = np.array([20.0, 1.05 * _truth_max(b)[1]])  # just above the unmeasured state's true maximum
    _, design = _design(box)
    wide = run_switched(_design(np.full(2, 20.0))[1], _pieces(b), h=H, monitor="exact")
    met = run_switched(design, _pieces(b), h=H, monitor="exact")
    assert wide.violations == 0 and met.violations == 0 and met.failed == []
    obs, free = met.observer, wide.observer
    assert obs is not None and free is not None
    # the prior's upper edge 4 of the unmeasured state is above the box: published at the box
    assert obs.estimate(obs.t).upper[1] <= box[1]
    first = type(obs)(design).estimate(0.0)
    assert first.upper[1] == pytest.approx(box[1]) and type(free)(free.design).estimate(0.0).upper[1] == 4.0
    # the box replaced an edge the data could not bound: the range is still reported unverified there
    assert "state range x_max[1]" in [f.name for f in obs.assumptions.unverified]


def test_a_box_narrower_than_the_true_range_breaks_the_bracket() -> None:
    b, _ = _design(np.full(2, 20.0))
    narrow = np.array([20.0, 0.9 * _truth_max(b)[1]])
    _, design = _design(narrow)
    broken = run_switched(design, _pieces(b), h=H, monitor="exact")
    assert broken.violations > 0 and broken.min_upper < 0
