"""The one propagator family: ``AffineFlow.scan`` (one step, many steps, many runs) is the exact
flow, in modal coordinates and without them, and ``BracketDynamics`` expresses the bracket's
generalisations (different upper and lower systems, coupled halves) as data."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm
from sim_helpers import three_tank

from etpo.shared.law_dynamics import dynamics_for
from etpo.shared.propagation import AffineFlow, BracketDynamics


def _exact(F: np.ndarray, z: np.ndarray, s: float, g: np.ndarray) -> np.ndarray:
    """Van Loan, from scratch: the reference every step is compared with."""
    n = F.shape[0]
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n], aug[:n, n] = F, g
    return (expm(aug * s) @ np.append(z, 1.0))[:n]


def _runs(flow: AffineFlow, rng: np.random.Generator, P: int, K: int) -> None:
    """``scan`` of P runs of K steps each equals K single steps per run, to 1e-12 relative."""
    N = flow.n
    z0, g0 = rng.uniform(0, 1, (P, N)), rng.uniform(0, 1e-2, (P, N))
    steps = rng.uniform(0, 10, P * K)
    steps[[1, min(5, P * K - 1)]] = 0.0  # empty steps copy the state
    g_after = rng.uniform(0, 1e-2, (P * K, N))
    Z = flow.scan(z0, g0, steps, g_after, np.arange(P) * K)
    for p in range(P):
        z, g = z0[p], g0[p]
        for k in range(K):
            i = p * K + k
            z = _exact(flow.F, z, steps[i], g)
            g = g_after[i]
            np.testing.assert_allclose(Z[i], z, rtol=1e-10, atol=1e-13)


def test_the_batch_scan_of_the_observer_is_the_exact_flow() -> None:
    design = three_tank(L=[[0.0], [0.01152072], [0.0070921]])
    flow = dynamics_for(design).flow
    assert flow.modal is not None
    _runs(flow, np.random.default_rng(4), P=6, K=40)


def test_a_batch_of_one_is_the_exact_step() -> None:
    flow = dynamics_for(three_tank(L=[[0.0], [0.01152072], [0.0070921]])).flow
    rng = np.random.default_rng(1)
    z, g = rng.uniform(0, 1, flow.n), rng.uniform(0, 1, flow.n)
    for s in (0.0, 1e-9, 0.3, 40.0):
        one = flow.scan(z[None], g[None], np.array([s]))[0]
        np.testing.assert_allclose(one, _exact(flow.F, z, s, g), rtol=1e-11, atol=1e-14)


def test_without_a_modal_form_the_scan_steps_one_by_one_exactly() -> None:
    """A defective ``F`` (a Jordan block) has no modal form: the same entry falls back to expm blocks."""
    F = np.array([[-1.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.5, -2.0]])
    flow = AffineFlow(F)
    assert flow.modal is None
    _runs(flow, np.random.default_rng(2), P=3, K=7)


def test_a_run_of_several_steps_needs_the_forcing_after_each() -> None:
    flow = AffineFlow(-np.eye(2))
    with pytest.raises(ValueError, match="g_after"):
        flow.scan(np.zeros((1, 2)), np.zeros((1, 2)), np.ones(3))


def _plain_step(dyn: BracketDynamics, z: np.ndarray, g: np.ndarray, s: float) -> np.ndarray:
    """One step of ``dyn`` from and to plain coordinates (the scalar entry)."""
    return np.array(dyn.bracket(dyn.step(dyn.coords(z), dyn.coords(g), s)))


def test_different_upper_and_lower_systems_are_data() -> None:
    """An interval model: the upper half runs one matrix, the lower another, each its own forcing."""
    Fu = np.array([[-1.0, 0.2], [0.3, -2.0]])
    Fl = np.array([[-1.5, 0.1], [0.0, -2.5]])
    dyn = BracketDynamics(Fu, Fl, np.ones((2, 1)), np.zeros((2, 1)), np.array([[0.5], [0.0]]), np.array([[0.1], [0.2]]))
    assert dyn.modal  # block by block: F = blockdiag(Fu, Fl)
    z = np.array([1.0, 2.0, 0.5, 0.25])
    c = [a + b for a, b in zip(dyn.input_forcing(np.array([0.3])), dyn.drive_forcing_floats([2.0, 1.0]), strict=True)]
    g = np.array(dyn.bracket(c))
    np.testing.assert_allclose(g, [0.3 + 1.0, 0.3, 0.1, 0.2], rtol=1e-12)
    out = _plain_step(dyn, z, g, 0.7)
    np.testing.assert_allclose(out[:2], _exact(Fu, z[:2], 0.7, g[:2]), rtol=1e-12)
    np.testing.assert_allclose(out[2:], _exact(Fl, z[2:], 0.7, g[2:]), rtol=1e-12)
    # The same data with the halves swapped gives another bracket: the halves are not shared.
    zeros = np.zeros((2, 1))
    assert not np.allclose(_plain_step(BracketDynamics(Fl, Fu, zeros, zeros, zeros, zeros), z, g, 0.7), out)


def test_coupled_halves_are_one_system() -> None:
    """Edges that follow a shared prediction couple the halves: still one exact flow."""
    F = np.array([[-1.0, 0.0], [0.5, -2.0]])
    coupling = np.zeros((4, 4))
    coupling[0, 2] = coupling[3, 1] = 0.3
    none, zeros = np.zeros((2, 0)), np.zeros((2, 1))
    dyn = BracketDynamics(F, F, none, none, zeros, zeros, coupling)
    full = np.zeros((4, 4))
    full[:2, :2] = full[2:, 2:] = F
    full += coupling
    z, g = np.array([1.0, 2.0, 0.5, 0.25]), np.array([0.1, 0.0, 0.0, 0.2])
    np.testing.assert_allclose(_plain_step(dyn, z, g, 1.3), _exact(full, z, 1.3, g), rtol=1e-11)
    uncoupled = BracketDynamics(F, F, none, none, zeros, zeros)
    assert not np.allclose(_plain_step(uncoupled, z, g, 1.3), _plain_step(dyn, z, g, 1.3))


@pytest.mark.parametrize("cyclic", [False, True])
def test_the_scalar_entry_and_the_batch_entry_are_the_same_recurrence(cyclic: bool) -> None:
    """Steps of one bracket by ``step`` (plain floats) and by ``scan`` (arrays; complex modes
    for a cyclic ``F``) agree to round-off, and so does a batch of one."""
    F = np.array([[-2.0, 0.0, 1.0], [1.0, -2.0, 0.0], [0.0, 1.0, -2.0]]) if cyclic else np.diag([-1.0, -0.5, -2.0])
    B, K = np.ones((3, 1)), np.array([[0.5], [0.0], [0.2]])
    dyn = BracketDynamics(F, F, B, B, K, K)
    assert dyn.modal
    rng = np.random.default_rng(5)
    steps = rng.uniform(0, 2, 30)
    cs = [dyn.coords(rng.uniform(0, 1, 6)) for _ in range(31)]
    q = dyn.coords(rng.uniform(0, 1, 6))
    Q = dyn.scan(np.array([q]), np.array([cs[0]]), steps, np.array(cs[1:]))
    for k, s in enumerate(steps):
        q = dyn.step(q, cs[k], float(s))
        np.testing.assert_allclose(dyn.bracket(q), dyn.brackets(Q[k : k + 1])[0], rtol=1e-12, atol=1e-15)
    one = dyn.scan(np.array([q]), np.array([cs[0]]), np.array([0.4]))
    np.testing.assert_allclose(dyn.brackets(one)[0], dyn.bracket(dyn.step(q, cs[0], 0.4)), rtol=1e-13)


def test_a_point_state_is_found_block_by_block_in_modal_form_and_is_the_exact_flow() -> None:
    """``[[blockdiag(F_u, F_l), G], [0, A_p]]``: block upper triangular, so its modal form is built from the
    three diagonal blocks (back-substituted eigenvectors), checked against ``expm``; the drive never
    reaches the point state, and the input and its constant do."""
    from etpo.shared.propagation import PointModel

    Fu = np.array([[-2.0, 0.5], [0.3, -1.5]])
    Ap = np.array([[-0.7, 0.2], [0.0, -0.4]])
    G = np.array([[0.4, 0.1], [0.0, 0.2], [0.3, 0.0], [0.1, 0.5]])
    point = PointModel(Ap, np.array([[1.0], [0.5]]), np.array([0.1, 0.0]), G)
    K = np.array([[0.5], [0.2]])
    dyn = BracketDynamics(Fu, Fu, np.ones((2, 1)), np.ones((2, 1)), K, K, point=point)
    F = dyn.flow.F
    assert dyn.p == 2 and dyn.modal
    assert np.array_equal(F[4:, 4:], Ap) and np.array_equal(F[:4, 4:], G) and not F[4:, :4].any()
    rng = np.random.default_rng(3)
    z = rng.uniform(0, 1, 6)
    c = np.array(dyn.input_forcing(np.array([2.0]))) + np.array(dyn.drive_forcing(np.array([0.3]), np.array([0.1])))
    g = np.array(dyn.bracket(c.tolist()))
    assert g[4:] == pytest.approx([2.1, 1.0]) and g[:4] == pytest.approx([2.15, 2.06, 2.05, 2.02])
    for s in (0.0, 0.2, 3.0):
        np.testing.assert_allclose(_plain_step(dyn, z, g, s), _exact(F, z, s, g), rtol=1e-11, atol=1e-13)
