"""The paper's Example 2 built from Table 2: linearisation, units, and the paper's own matrices."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from etpo.design_tool.certificate import certify
from etpo.shared.design_file import EventLawConfig
from etpo.shared.errors import ModelError
from etpo.shared.model import metzler_violations
from etpo.shared.plant_file import load_plant_file, parse_plant, read_toml
from etpo.shared.three_tank import TankParameters, closed_loop_matrix, linearise, nonlinear_rhs, numerical_jacobian

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "three_tank.toml"


@pytest.fixture(scope="module")
def tank() -> TankParameters:
    pf = load_plant_file(EXAMPLE, warn=False)
    assert pf.tank is not None
    return pf.tank


def test_table2_is_converted_to_si_units(tank: TankParameters) -> None:
    got = (tank.a, tank.w, tank.R, tank.H2max, tank.H10, tank.C1, tank.Q0)
    assert got == pytest.approx((0.25, 0.035, 0.364, 0.35, 0.1425, 1.0057e-4, 3.7958e-5))
    beta = tank.cross_sections(tank.H0)
    assert beta[0] == pytest.approx(0.25 * 0.035)
    assert beta[1] == pytest.approx(0.035 * (0.10 + 0.348 * 0.1007 / 0.35))
    assert beta[2] == pytest.approx(0.035 * np.sqrt(0.364**2 - (0.35 - 0.15) ** 2))


def test_linearisation_matches_a_numerical_jacobian_of_the_nonlinear_model(tank: TankParameters) -> None:
    A, B, _ = linearise(tank)
    J, Bq = numerical_jacobian(tank, tank.H0, tank.Q0)
    assert np.max(np.abs(A - J)) <= 1e-8 * np.max(np.abs(A))
    assert np.max(np.abs(B - Bq)) <= 1e-6 * np.max(np.abs(B))


def test_linearisation_has_the_paper_structure(tank: TankParameters) -> None:
    A, B, _ = linearise(tank)
    # Lower bidiagonal: each tank drains into the next one.
    assert np.all(np.triu(A, 1) == 0) and A[2, 0] == 0
    assert np.all(np.diag(A) < 0) and A[1, 0] > 0 and A[2, 1] > 0
    assert not metzler_violations(A)
    assert B[:, 0].tolist() == pytest.approx([1.0 / (tank.a * tank.w), 0.0, 0.0])
    # The paper's formula (without d beta / dH) agrees to Table 2's rounding.
    q = tank.outflows(tank.H0)
    beta = tank.cross_sections(tank.H0)
    paper_diag = -0.5 * q / tank.H0 / beta
    assert np.diag(A) == pytest.approx(paper_diag, rel=1e-3)


def test_linear_model_equilibrium_is_the_operating_point(tank: TankParameters) -> None:
    A, B, u0 = linearise(tank)
    H_eq = -np.linalg.solve(A, B[:, 0] * u0)
    # Rows 2 and 3 of the affine term (Table 2's rounding) are dropped: 0.03 % shift.
    assert np.max(np.abs(H_eq - tank.H0) / tank.H0) < 5e-4
    # The nonlinear model is nearly balanced at (H0, Q0): residual rates below 1e-6 m/s.
    assert np.max(np.abs(nonlinear_rhs(tank, tank.H0, tank.Q0))) < 1e-6


def test_the_default_input_holds_the_linear_model_at_h0() -> None:
    pf = load_plant_file(EXAMPLE, warn=False)
    A, B, u0 = linearise(pf.tank)
    assert pf.scenario.input.at(0.0).tolist() == pytest.approx([u0])
    assert np.allclose(pf.system.dense_A(), A) and np.allclose(pf.system.B, B)


def test_the_middle_tank_sensor_leaves_tank3_unobservable() -> None:
    pf = load_plant_file(EXAMPLE, warn=False)
    rep = pf.system.report()
    # Tank 3 is downstream of the sensor on tank 2: its level never reaches y (Assumption 1 fails).
    assert rep.observable is False and rep.detectable is True
    assert pf.system.C.tolist() == [[0.0, 1.0, 0.0]]


def test_the_paper_feedback_makes_the_closed_loop_non_metzler(tank: TankParameters) -> None:
    Acl = closed_loop_matrix(tank)
    bad = metzler_violations(Acl)
    assert [(i, j) for i, j, _ in bad] == [(0, 1), (0, 2)]
    assert bad[0][2] == pytest.approx(-0.0087, abs=5e-5)


def test_the_paper_three_tank_gain_breaks_the_metzler_condition() -> None:
    pf = load_plant_file(EXAMPLE, warn=False)
    cert = certify(pf.system, [[0.0176], [0.0104], [0.0]], EventLawConfig(0.5, 1.5))
    assert not cert.ok and cert.checks["metzler"] is False
    assert cert.failures[0].startswith("A - L C is not Metzler: entry [0,1] = -0.0176")


def test_geometry_units_can_be_overridden() -> None:
    raw = read_toml(EXAMPLE)
    table = dict(raw["three_tank"])
    table["a"] = 0.25
    table["units"] = {"a": "m"}
    converted = parse_plant({**raw, "three_tank": table}, warn=False)
    base = load_plant_file(EXAMPLE, warn=False)
    assert np.allclose(converted.system.dense_A(), base.system.dense_A())


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"C1": -1.0}, "three_tank.C1 must be positive"),
        ({"alpha2": 1.5}, "three_tank.alpha2 must lie in (0, 1]"),
        ({"H20": 0.5}, "three_tank.H20 = 0.5 m is outside the tank"),
        ({"R": 30.0}, "must be at least H3max"),
        ({"w": "wide"}, "three_tank.w must be a number"),
        ({"K": [1.0, 2.0]}, "three_tank.K must have 3 entries"),
        ({"units": {"a": "inch"}}, "three_tank.units.a = 'inch'"),
    ],
)
def test_bad_physical_parameters_are_rejected(change: dict, needle: str) -> None:
    table = {**read_toml(EXAMPLE)["three_tank"], **change}
    with pytest.raises(ModelError) as info:
        TankParameters.from_table(table)
    assert needle in str(info.value)


def test_a_missing_parameter_is_named() -> None:
    table = dict(read_toml(EXAMPLE)["three_tank"])
    del table["H30"]
    with pytest.raises(ModelError, match="missing 'H30'"):
        TankParameters.from_table(table)


def _paper_tank() -> TankParameters:
    from etpo.resources import example_plant
    from etpo.shared.plant_file import load_plant_file

    pf = load_plant_file(example_plant("three_tank.toml"), warn=False)
    assert pf.tank is not None
    return pf.tank


def test_the_sector_bounds_enclose_the_nonlinear_tanks_on_the_level_box() -> None:
    """The comparison argument's premise: A_lo H + B Q <= f(H, Q) <= A_hi H + B Q on the box."""
    from etpo.shared.three_tank import sector_bounds

    p = _paper_tank()
    lo, hi = p.H0 * 0.5, np.minimum(p.H0 * 1.6, [1.0, p.H2max, p.H3max])
    A_lo, A_hi, B = sector_bounds(p, lo, hi)
    off = ~np.eye(3, dtype=bool)
    assert np.all(A_lo <= A_hi) and np.all(A_lo[off] >= 0) and np.all(A_hi[off] >= 0)
    rng = np.random.default_rng(7)
    corners = np.array([[lo[i] if (k >> i) & 1 else hi[i] for i in range(3)] for k in range(8)])
    for H in [*corners, *rng.uniform(lo, hi, size=(2000, 3))]:
        Q = rng.uniform(0.0, 2 * p.Q0)
        f = nonlinear_rhs(p, H, Q)
        tol = 1e-12 * np.abs(f).max()
        assert np.all(A_lo @ H + B[:, 0] * Q <= f + tol) and np.all(f <= A_hi @ H + B[:, 0] * Q + tol)


def test_outside_the_level_box_the_sector_bounds_can_fail() -> None:
    """The bound is only claimed on the box: below it the outflow's slope leaves the sector."""
    from etpo.shared.three_tank import sector_bounds

    p = _paper_tank()
    lo, hi = p.H0 * 0.8, p.H0 * 1.2
    A_lo, _, _ = sector_bounds(p, lo, hi)
    H = p.H0 * 0.05  # far below the box: s_1 = C1 H1^(-1/2) is much larger than at lo
    f = nonlinear_rhs(p, H, 0.0)
    assert np.any(f < A_lo @ H - 1e-12)
    with pytest.raises(ModelError, match="0 < H_lo < H_hi"):
        sector_bounds(p, np.zeros(3), hi)
    with pytest.raises(ModelError, match="above the tank's height"):
        sector_bounds(p, lo, np.array([0.2, p.H2max * 2, 0.2]))
