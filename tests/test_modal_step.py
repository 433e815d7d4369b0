"""The observer's single-sample chain (``etpo.shared.modal_step``) is the bracket observer, in floats.

A chain of :meth:`ModalBracket.at` / :meth:`ModalBracket.hold` steps must give the bracket that
:meth:`BracketObserver.apply` gives for the same samples (to 1e-12 relative: only the order of
the floating-point operations differs), for real, complex and zero eigenvalues, a known input
and a deadband, and :meth:`BracketObserver.step_to` must leave an observer that reads exactly
like the recorded step (and, to round-off, like one that applied the samples).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from sim_helpers import design_of, example1, positive_designs, three_tank

from etpo.benchmarks.feed import synthetic_events
from etpo.shared.design_file import Design
from etpo.shared.event_law import drive_values
from etpo.shared.modal_step import ModalBracket
from etpo.shared.observer import BracketObserver, flow_for
from etpo.shared.plant_file import InputSchedule


def _cyclic() -> Design:
    """A Metzler ``A - L C`` with a complex pair of eigenvalues (a cycle of three compartments)."""
    A = np.array([[-2.0, 0.0, 1.0], [1.0, -2.0, 0.0], [0.0, 1.0, -2.0]])
    return design_of(A, np.array([[1.0, 0.0, 0.0]]), np.array([[0.5], [0.0], [0.0]]), np.array([1.0, 0.5, 0.2]))


def _with_input() -> Design:
    A = np.array([[-1.0, 0.2], [0.5, -0.7]])
    B = np.array([[1.0], [0.3]])
    sched = InputSchedule.constant(np.array([0.4]), 1)
    return design_of(A, np.array([[0.0, 1.0]]), np.array([[0.2], [0.1]]), np.array([0.3, 0.9]), B=B, inputs=sched)


def _zero_mode() -> Design:
    """``A - L C`` with a zero eigenvalue (a compartment nothing drains): ``phi(s) = s``."""
    A = np.array([[0.0, 0.0], [1.0, -1.0]])
    return design_of(A, np.array([[0.0, 1.0]]), np.zeros((2, 1)), np.array([1.0, 1.0]))


DESIGNS = {
    "three tanks": lambda: three_tank(),
    "example 1": lambda: example1(0.3),
    "example 1, deadband": lambda: example1(0.9, abs_threshold=0.05),
    "complex pair": _cyclic,
    "known input": _with_input,
    "zero eigenvalue": _zero_mode,
}


def _compare(design: Design, count: int, seed: int) -> float:
    """Worst relative difference between the chain and ``apply`` over ``count`` samples."""
    chain = ModalBracket.for_design(design)
    assert chain is not None
    ref = BracketObserver(design)
    chain.reset(ref)
    worst = 0.0
    for ev in synthetic_events(design, count, seed=seed):
        upper, lower, mid, w = chain.at(ev.t)
        est = ref.estimate(ev.t)
        for got, want in ((upper, est.upper), (lower, est.lower), (mid, est.midpoint)):
            scale = np.maximum(np.abs(want), 1e-300)
            worst = max(worst, float(np.max(np.abs(np.asarray(got) - want) / scale)))
        ref.apply(ev.t, ev.y)
        chain.hold(ev.t, w, tuple(float(v) for v in ev.y))
    return worst


@pytest.mark.parametrize("name", sorted(DESIGNS))
def test_the_chain_gives_the_bracket_observer_s_bracket(name: str) -> None:
    design = DESIGNS[name]()
    if name == "complex pair":
        assert np.iscomplexobj(flow_for(design).modal[0])  # type: ignore[index]
    assert _compare(design, 300, seed=4) < 1e-12


@settings(max_examples=25, deadline=None)
@given(positive_designs())
def test_the_chain_holds_for_random_positive_designs(design: Design) -> None:
    if flow_for(design).modal is None:  # no validated modal form: the service's path
        assert ModalBracket.for_design(design) is None
        return
    assert _compare(design, 60, seed=1) < 1e-11


def test_a_varying_input_has_no_chain() -> None:
    A = np.array([[-1.0, 0.2], [0.5, -0.7]])
    sched = InputSchedule(np.array([0.0, 1.0]), np.array([[0.4], [0.1]]))
    design = design_of(A, np.array([[0.0, 1.0]]), np.array([[0.2], [0.1]]), np.ones(2), B=np.ones((2, 1)), inputs=sched)
    assert ModalBracket.for_design(design) is None


def test_step_to_reads_as_the_recorded_step_and_moves_the_version() -> None:
    """After a chain of ``step_to``, reading the observer builds exactly the recorded bracket and
    the held sample's drive values, and a reference propagated with ``apply`` agrees with it."""
    design = three_tank()
    lazy, ref = BracketObserver(design), BracketObserver(design)
    chain = ModalBracket.for_design(design)
    assert chain is not None
    chain.reset(lazy)
    for ev in synthetic_events(design, 40, seed=9):
        upper, lower, _, w = chain.at(ev.t)
        y = tuple(float(v) for v in ev.y)
        before = lazy.version
        lazy.step_to(ev.t, upper, lower, y)
        assert lazy.version > before
        ref.apply(ev.t, ev.y)
        chain.hold(ev.t, w, y)
    assert lazy.samples_applied == ref.samples_applied == 40
    assert lazy.t == ref.t
    assert lazy.finite
    version = lazy.version
    # Reading the state turns the recorded step into arrays without changing it.
    np.testing.assert_array_equal(lazy.bracket, np.array([upper, lower]).T)
    np.testing.assert_array_equal(lazy.y_held, np.array(y))
    up, lo = drive_values(design.law, np.array(y))
    np.testing.assert_array_equal(lazy.drive_up, up)
    np.testing.assert_array_equal(lazy.drive_lo, lo)
    assert lazy.version == version
    np.testing.assert_allclose(lazy.bracket, ref.bracket, rtol=1e-12)
    np.testing.assert_allclose(lazy.forcing(lazy.t), ref.forcing(ref.t), rtol=1e-12)
    later = lazy.t + 3.0
    np.testing.assert_allclose(lazy.estimate(later).upper, ref.estimate(later).upper, rtol=1e-12)
    with pytest.raises(ValueError, match="backwards"):
        lazy.step_to(lazy.t - 1.0, upper, lower, y)


def test_non_finite_coefficients_are_refused() -> None:
    design = three_tank()
    lam, V, Vinv = flow_for(design).modal  # type: ignore[misc]
    bad = V.copy()
    bad[0, 0] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        ModalBracket(design, lam, bad, Vinv)
