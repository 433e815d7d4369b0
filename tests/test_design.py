"""Gain design and the independent certificate: the paper's examples, its claims, random plants."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, note, settings
from hypothesis import strategies as st

from etpo.design_tool.certificate import Tolerances, certify, copositive_vector, theorem1_matrix
from etpo.design_tool.design import design_gain, make_design
from etpo.design_tool.lmi import LmiProblem
from etpo.design_tool.structure import decay_upper_bound, gain_structure, polish_gain
from etpo.shared.design_file import EventLawConfig, load_design, save_design
from etpo.shared.errors import DesignError, ModelError
from etpo.shared.model import PositiveSystem
from etpo.shared.plant_file import load_plant_file

ROOT = Path(__file__).resolve().parents[1]
A1 = np.array([[-1.0, 3.0], [0.0, -1.0]])
C1 = np.array([[1.0, 0.0]])
PAPER_L = np.array([[0.9037], [0.0]])
PAPER_P = np.array([0.3655, 1.1736])
PAPER_Q = np.array([0.4056, 0.9079])
LAW = EventLawConfig(0.3, 1.5)


@pytest.fixture(scope="module")
def example1() -> PositiveSystem:
    return PositiveSystem(A1, C1, name="academic")


def _recertify(system: PositiveSystem, law: EventLawConfig, r) -> bool:
    """Certify a design result again from its matrices alone (not from the result's certificate)."""
    if r.P is not None:
        return certify(system, r.L, law, P=r.P, Q=r.Q, W=r.W, sigma=r.sigma).ok
    return certify(system, r.L, law, sigma=r.sigma).ok


# -- Example 1 --------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["lmi", "lp"])
@pytest.mark.parametrize("objective", ["feasible", "decay"])
def test_example1_designs_pass_the_certificate(example1: PositiveSystem, method: str, objective: str) -> None:
    r = design_gain(example1, LAW, method=method, objective=objective)
    assert r.feasible and r.certificate.ok and _recertify(example1, LAW, r)
    assert r.certificate.checks["lmi"] is (True if method == "lmi" else None)
    assert np.all(r.L >= 0) and r.L[1, 0] == 0.0  # L_21 is structurally zero (A_21 = 0)
    assert r.lam == pytest.approx(max(0.0, float(np.max(-np.diag(A1 - r.L @ C1)))))
    assert r.zeno_bound == pytest.approx(0.0699, abs=5e-5)
    assert r.decay_rate == pytest.approx(1.0, abs=1e-6)  # x2 decays at rate 1 whatever the gain
    assert r.solver.split()[0] in ("CLARABEL", "SCS", "HiGHS") and r.status == "optimal"


def test_the_paper_solution_for_example1_satisfies_theorem1(example1: PositiveSystem) -> None:
    cert = certify(example1, PAPER_L, LAW, P=PAPER_P, Q=PAPER_Q)
    assert cert.ok and cert.lmi_source == "given"
    assert cert.lmi_max_eig == pytest.approx(-0.0332, abs=1e-4)
    assert cert.lam == pytest.approx(1.9037)
    assert cert.zeno_bound == pytest.approx(0.0699, abs=5e-5)


def test_any_lambda_above_the_minimum_satisfies_the_metzler_condition() -> None:
    Q, W = np.diag(PAPER_Q), np.diag(PAPER_Q) @ PAPER_L
    for lam in (1.9037, 2.6341, 10.0):  # 2.6341 is Table 1's value for alpha = 0.3
        assert np.all(Q @ A1 - W @ C1 + lam * Q >= -1e-12)
    assert np.any(Q @ A1 - W @ C1 + 1.9 * Q < 0)


def test_zero_gain_satisfies_theorem1_for_a_metzler_hurwitz_plant(example1: PositiveSystem) -> None:
    cert = certify(example1, np.zeros((2, 1)), LAW, construct=True)
    assert cert.ok and cert.checks["lmi"] and cert.lmi_source == "constructed"


@pytest.mark.parametrize(("alpha", "beta"), [(0.3, 1.5), (10.0, 10.0), (100.0, 3.0)])
def test_theorem1_feasibility_does_not_depend_on_alpha_and_beta(
    example1: PositiveSystem, alpha: float, beta: float
) -> None:
    law = EventLawConfig(alpha, beta)
    assert certify(example1, PAPER_L, law, construct=True).ok
    assert design_gain(example1, law, method="lmi").certificate.ok


def test_theorem1_with_w_positive_has_no_solution_for_example1(example1: PositiveSystem) -> None:
    s = gain_structure(A1, C1)
    assert list(zip(s.rows.tolist(), s.cols.tolist(), strict=True)) == [(0, 0)]  # only L_11 may be non-zero
    cert = certify(example1, [[0.9037], [1e-3]], LAW)
    assert cert.failures == ["A - L C is not Metzler: entry [1,0] = -0.001 < -1e-09"]


@pytest.mark.parametrize(("alpha", "bound"), [(0.3, 0.0699), (0.5, 0.1009), (0.9, 0.1434), (1.0, 0.1514)])
def test_table1_bound_is_alpha_over_alpha_plus_one_times_the_norm_of_a(
    example1: PositiveSystem, alpha: float, bound: float
) -> None:
    cert = certify(example1, PAPER_L, EventLawConfig(alpha, 1.5))
    assert cert.plant_norm == pytest.approx(3.3028, abs=5e-5)
    assert round(cert.zeno_bound, 4) == bound


def test_the_lmi_matrix_is_the_paper_block_matrix() -> None:
    gamma = LAW.gamma
    W = np.diag(PAPER_Q) @ PAPER_L
    P, Q = np.diag(PAPER_P), np.diag(PAPER_Q)
    paper = np.block(
        [[P @ A1 + A1.T @ P, gamma * C1.T @ W.T], [gamma * W @ C1, Q @ A1 + A1.T @ Q - W @ C1 - C1.T @ W.T]]
    )
    assert np.allclose(theorem1_matrix(A1, C1, gamma, PAPER_P, PAPER_Q, W), paper)


# -- certificate messages -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "check", "needle"),
    [
        ({"L": [[-0.2], [0.0]]}, "nonnegative_gain", "L has a negative entry: L[0,0] = -0.2"),
        ({"L": [[0.5], [0.3]]}, "metzler", "A - L C is not Metzler: entry [1,0] = -0.3 < -1e-09"),
        ({"L": [[0.5], [0.0]], "sigma": 1.0}, "hurwitz", "A - L C + 1 I is not Hurwitz"),
        ({"L": PAPER_L, "P": [1.0, 1.0], "Q": [1.0, 1.0]}, "lmi", "the Theorem 1 LMI is not negative definite"),
        ({"L": PAPER_L, "P": [1.0, -1.0], "Q": PAPER_Q}, "lmi", "P is not positive definite: P[1,1] = -1"),
        ({"L": PAPER_L, "P": PAPER_P, "Q": PAPER_Q, "W": [[0.5], [0.0]]}, "lmi", "W is not Q L: W[0,0] = 0.5"),
    ],
)
def test_failures_name_the_offending_entry(example1: PositiveSystem, kwargs: dict, check: str, needle: str) -> None:
    kw = dict(kwargs)
    cert = certify(example1, kw.pop("L"), LAW, **kw)
    assert not cert.ok and cert.checks[check] is False
    assert any(f.startswith(needle) for f in cert.failures), cert.failures


def test_unstable_error_dynamics_fail_hurwitz() -> None:
    s = PositiveSystem([[0.5, 0.0], [1.0, -1.0]], [[0.0, 1.0]], warn=False)
    cert = certify(s, [[0.0], [0.0]], LAW, construct=True)
    assert cert.checks["hurwitz"] is False and cert.checks["lmi"] is False
    assert any("A is not Hurwitz" in f for f in cert.failures)


@pytest.mark.parametrize(
    ("L", "kwargs", "needle"),
    [
        ([[1.0, 0.0]], {}, "L must have 2 rows"),
        ([[1.0], [0.0], [0.0]], {}, "L must have 2 rows, got shape 3x1"),
        ([[np.nan], [0.0]], {}, "is not a finite number"),
        (PAPER_L, {"P": PAPER_P}, "give both P and Q"),
        (PAPER_L, {"sigma": -1.0}, "sigma must be"),
        (PAPER_L, {"P": [[1.0, 0.1], [0.0, 1.0]], "Q": PAPER_Q}, "P must be diagonal"),
    ],
)
def test_malformed_certificate_input_is_a_model_error(example1: PositiveSystem, L, kwargs: dict, needle: str) -> None:
    with pytest.raises(ModelError) as info:
        certify(example1, L, LAW, **kwargs)
    assert needle in str(info.value)


# -- design failures ----------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["lmi", "lp"])
def test_an_unstable_plant_is_refused_with_the_reason(method: str) -> None:
    s = PositiveSystem([[0.2, 0.0], [1.0, -1.0]], [[1.0, 0.0]], warn=False)
    with pytest.raises(DesignError, match="not Hurwitz"):
        design_gain(s, LAW, method=method)


def test_the_lmi_solver_itself_reports_an_unstable_plant_as_infeasible() -> None:
    A = np.array([[0.2, 0.0], [1.0, -1.0]])
    step = LmiProblem(A, C1, LAW.gamma, gain_structure(A, C1)).solve(0.0)
    assert not step.usable and "infeasible" in step.status


def test_a_failed_certificate_is_never_a_design(example1: PositiveSystem) -> None:
    impossible = Tolerances(hurwitz=100.0)  # demands a decay margin no gain can give
    with pytest.raises(DesignError) as info:
        design_gain(example1, LAW, method="lp", tol=impossible)
    assert "certificate failed" in str(info.value) and "not Hurwitz" in str(info.value)


def test_unknown_method_and_objective_are_input_errors(example1: PositiveSystem) -> None:
    with pytest.raises(Exception, match="method must be one of lmi, lp"):
        design_gain(example1, LAW, method="bmi")
    with pytest.raises(Exception, match="objective must be one of"):
        design_gain(example1, LAW, objective="fast")


def test_the_lmi_refuses_very_large_plants() -> None:
    n = 401
    A = sp.diags_array([np.full(n, -1.0)], offsets=[0], format="csr")
    s = PositiveSystem(A, np.eye(1, n), warn=False)
    with pytest.raises(DesignError, match="use --method lp"):
        design_gain(s, LAW, method="lmi")


# -- decay --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["lmi", "lp"])
def test_decay_reaches_the_structural_limit_with_a_small_gain(method: str) -> None:
    # x2 measured; L_1 may reach 1 (= A_12), which decouples x1 (rate 2); L_2 then speeds up x2.
    s = PositiveSystem([[-2.0, 1.0], [1.0, -1.0]], [[0.0, 1.0]])
    assert decay_upper_bound(s.A, s.C, gain_structure(s.A, s.C)) == pytest.approx(2.0)
    feasible = design_gain(s, LAW, method=method)
    fast = design_gain(s, LAW, method=method, objective="decay")
    assert fast.decay_rate >= 2.0 * (1 - 2e-3) and fast.decay_rate > feasible.decay_rate + 0.4
    assert _recertify(s, LAW, fast) and fast.sigma > 0
    assert fast.L[0, 0] == pytest.approx(1.0, abs=1e-3) and fast.L[1, 0] < 10.0
    assert any("structural limit" in n for n in fast.notes)


def test_decay_stops_at_the_cap_when_every_state_can_be_sped_up() -> None:
    s = PositiveSystem([[-1.0, 0.5], [0.5, -1.0]], np.eye(2))
    r = design_gain(s, LAW, method="lp", objective="decay", max_decay=5.0)
    assert r.decay_rate >= 5.0 * (1 - 2e-3) and any("cap" in n for n in r.notes)


def test_example2_decay_is_limited_by_tank3() -> None:
    pf = load_plant_file(ROOT / "examples" / "three_tank.toml", warn=False)
    A = pf.system.dense_A()
    assert decay_upper_bound(A, pf.system.C, gain_structure(A, pf.system.C)) == pytest.approx(-A[2, 2])
    r = design_gain(pf.system, EventLawConfig(0.5, 1.5), method="lp", objective="decay")
    assert r.decay_rate == pytest.approx(-A[2, 2], rel=1e-6) and r.certificate.ok


# -- structure and polishing ------------------------------------------------------------------------


def test_polish_projects_onto_admissible_gains() -> None:
    A = np.array([[-1.0, 0.0, 0.0], [1.0, -2.0, 0.0], [0.0, 2.0, -3.0]])
    C = np.array([[0.0, 1.0, 0.0]])
    s = gain_structure(A, C)
    L = polish_gain(A, C, np.array([[0.5], [7.0], [3.0]]), s)
    assert L[:, 0].tolist() == [0.0, 7.0, 2.0]  # L_1 structurally zero, L_3 capped at A_32 = 2
    assert polish_gain(A, C, np.array([[0.0], [-1e-10], [1e-12]]), s)[:, 0].tolist() == [0.0, 0.0, 0.0]


def test_sparse_and_dense_structures_agree() -> None:
    rng = np.random.default_rng(7)
    A = (rng.random((30, 30)) < 0.15) * rng.random((30, 30))
    np.fill_diagonal(A, -5.0)
    C = (rng.random((4, 30)) < 0.1) * 1.0
    C[:, 0] += 1.0
    a, b = gain_structure(A, C), gain_structure(sp.csr_array(A), C)
    assert np.array_equal(a.rows, b.rows) and np.array_equal(a.cols, b.cols)
    assert np.array_equal(a.pair_i, b.pair_i) and (a.G != b.G).nnz == 0


# -- large sparse plants -------------------------------------------------------------------------------


def _chain(n: int, sensors: int) -> PositiveSystem:
    """A compartment chain with back-flow and evenly spaced single-state sensors."""
    A = sp.diags_array([np.full(n - 1, 0.4), np.full(n, -1.0), np.full(n - 1, 0.3)], offsets=[-1, 0, 1], format="csr")
    C = np.zeros((sensors, n))
    C[np.arange(sensors), np.linspace(0, n - 1, sensors).astype(int)] = 1.0
    return PositiveSystem(A, C, warn=False)


def test_large_sparse_lp_design_is_certified_by_a_copositive_function() -> None:
    s = _chain(600, 6)
    r = design_gain(s, LAW, method="lp")
    assert r.certificate.ok and r.certificate.hurwitz_method == "copositive"
    true_rate = -float(np.max(np.linalg.eigvals(s.dense_A() - r.L @ s.C).real))
    # A proven lower bound: conservative by under 2 % on this slowly mixing chain (docs/design.md).
    assert 0.98 * true_rate <= r.decay_rate <= true_rate + 1e-9


def test_copositive_check_rejects_a_large_unstable_plant() -> None:
    n = 500
    A = sp.diags_array([np.full(n - 1, 1.0), np.full(n, -1.0), np.full(n - 1, 1.0)], offsets=[-1, 0, 1], format="csr")
    s = PositiveSystem(A, np.eye(1, n), warn=False)  # spectral abscissa -1 + 2 cos(pi/(n+1)) > 0
    cert = certify(s, np.zeros((n, 1)), LAW)
    assert cert.checks["hurwitz"] is False and "not Hurwitz" in cert.failures[0]
    assert copositive_vector(A) is None


def test_copositive_check_rejects_a_large_non_metzler_error_matrix() -> None:
    s = _chain(450, 2)
    L = np.zeros((450, 2))
    L[1, 0] = 1.0  # (A - L C)[1, 0] = 0.4 - 1 < 0
    cert = certify(s, L, LAW)
    assert cert.checks["metzler"] is False and cert.checks["hurwitz"] is False


# -- design files ----------------------------------------------------------------------------------------


def test_make_design_round_trips_through_a_design_file(tmp_path: Path) -> None:
    pf = load_plant_file(ROOT / "examples" / "academic.toml")
    r = design_gain(pf.system, LAW, method="lmi")
    design = make_design(pf, LAW, r)
    save_design(design, tmp_path / "d.toml")
    back = load_design(tmp_path / "d.toml")
    assert back.design_id == design.design_id and np.allclose(back.L, r.L)
    assert back.method == "lmi" and back.certificate["checks"]["lmi"] is True
    assert certify(back.system, back.L, back.law, P=back.certificate["P"], Q=back.certificate["Q"]).ok


# -- random plants (hypothesis) -------------------------------------------------------------------------


@st.composite
def metzler_hurwitz_plants(draw: st.DrawFn) -> tuple[PositiveSystem, EventLawConfig]:
    """Sparse Metzler Hurwitz plants: diagonally dominant, then a diagonal similarity (breaks dominance)."""
    n = draw(st.integers(2, 6))
    r = draw(st.integers(1, min(3, n)))
    density = draw(st.sampled_from([0.2, 0.4, 0.7]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    off = (rng.random((n, n)) < density) * rng.uniform(0.1, 2.0, (n, n))
    np.fill_diagonal(off, 0.0)
    A = off - np.diag(off.sum(axis=1) + rng.uniform(0.05, 1.0, n))
    d = rng.uniform(0.3, 3.0, n)
    A = (d[:, None] * A) / d[None, :]
    C = (rng.random((r, n)) < 0.4) * rng.uniform(0.5, 2.0, (r, n))
    for k in range(r):
        if not C[k].any():
            C[k, rng.integers(n)] = 1.0
    alpha = draw(st.sampled_from([0.1, 0.5, 2.0]))
    beta = draw(st.sampled_from([1.1, 1.5, 4.0]))
    return PositiveSystem(A, C, warn=False), EventLawConfig(alpha, beta)


_RANDOM = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@_RANDOM
@given(metzler_hurwitz_plants())
def test_every_design_on_random_plants_passes_the_certificate_and_lp_finds_one_when_lmi_does(case) -> None:
    system, law = case
    note(f"A = {system.dense_A().tolist()}, C = {system.C.tolist()}")
    lmi = design_gain(system, law, method="lmi")  # Theorem 1 is feasible for every Metzler Hurwitz A
    assert _recertify(system, law, lmi)
    lp = design_gain(system, law, method="lp")
    assert _recertify(system, law, lp)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(metzler_hurwitz_plants())
def test_lmi_and_lp_reach_the_same_best_decay_rate(case) -> None:
    system, law = case
    lmi = design_gain(system, law, method="lmi", objective="decay")
    lp = design_gain(system, law, method="lp", objective="decay")
    assert _recertify(system, law, lmi) and _recertify(system, law, lp)
    # Both problems are feasible at sigma iff some admissible L makes A - L C + sigma I Metzler Hurwitz,
    # so they share the supremum; each stops within its bracket (LP 1e-3, LMI 1e-2 relative).
    if any("cap" in n for n in (*lmi.notes, *lp.notes)):
        return  # every state can be sped up: both stop at the cap (possibly past it), nothing to compare
    assert lp.decay_rate >= lmi.decay_rate * (1 - 2e-3)
    assert lmi.decay_rate >= lp.decay_rate * (1 - 2e-2)
