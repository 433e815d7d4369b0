"""The nonlinear three tanks under the robust bracket: the interval model from sector bounds over a
declared level box (examples/three_tank_interval.toml), held and guaranteed, also under an inflow
step and a disturbance inside its bounds -- and withdrawn, by name, when the levels leave the box."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w
from robust_helpers import run_switched
from scipy.integrate import solve_ivp

from etpo.cli import main
from etpo.design_tool.design import design_for_plant, make_design
from etpo.design_tool.simulation import simulate
from etpo.resources import example_plant
from etpo.shared.design_file import Design, EventLawConfig, load_design
from etpo.shared.plant_file import InputSchedule, parse_plant
from etpo.shared.three_tank import TankParameters, nonlinear_rhs, secant_model, sector_bounds

EXAMPLE = example_plant("three_tank_interval.toml")
LAW = EventLawConfig(0.1, 1.1)


def _raw() -> dict[str, Any]:
    return tomllib.loads(EXAMPLE.read_text())


def _design(raw: dict[str, Any] | None = None, law: EventLawConfig = LAW) -> Design:
    pf = parse_plant(_raw() if raw is None else raw, "three_tank_interval.toml", warn=False)
    return make_design(pf, law, design_for_plant(pf, law))


def _with_inflow(design: Design, factor: float, at: float = 100.0) -> Design:
    q0 = float(design.scenario.input.at(0.0)[0])
    step = InputSchedule(np.array([0.0, at]), np.array([[q0], [factor * q0]]))
    sc = design.scenario
    return design.with_scenario(type(sc)(sc.x0, sc.xhat0, sc.xlow0, sc.horizon, step))


def test_the_cli_designs_and_simulates_the_nonlinear_tanks_guaranteed(tmp_path: Path, capsys: Any) -> None:
    """`etpo design <it> -o d.toml && etpo simulate d.toml --plant nonlinear --json`: guaranteed, held."""
    out = tmp_path / "d.toml"
    assert main(["design", str(EXAMPLE), "--alpha", "0.1", "--beta", "1.1", "-o", str(out)]) == 0
    d = load_design(out)
    assert d.uncertainty is not None and d.certificate["interval"]["ok"]
    capsys.readouterr()
    assert main(["simulate", str(out), "--plant", "nonlinear", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["guaranteed"] and s["bracket_held"] and s["failed_assumptions"] == [] and s["guarantee_notes"] == []
    assert s["min_upper_margin"] >= 0 and s["min_lower_margin"] >= 0


def test_the_interval_model_is_the_sector_bounds_around_the_secant_model() -> None:
    raw = _raw()
    p = TankParameters.from_table(raw["three_tank"])
    lo, hi = (np.array(raw["uncertainty"][k]) for k in ("x_min", "x_max"))
    A_lo, A_hi, _ = sector_bounds(p, lo, hi)
    d = _design(raw)
    assert d.uncertainty is not None
    np.testing.assert_array_equal(d.uncertainty.A_lo, A_lo)
    np.testing.assert_array_equal(d.uncertainty.A_hi, A_hi)
    A, B = secant_model(p, p.H0)
    np.testing.assert_allclose(d.system.A, A, rtol=1e-15)
    assert d.scenario.input.at(0.0)[0] == p.Q0  # the input is the pump flow itself
    # The secant model's equilibrium is the tanks' own (to Table 2's rounding, 1e-6 m/s).
    assert np.max(np.abs(A @ p.H0 + B[:, 0] * p.Q0 - nonlinear_rhs(p, p.H0, p.Q0))) < 1e-15


@pytest.mark.parametrize("monitor", ["exact", "sampled"])
def test_an_inflow_step_inside_the_box_stays_guaranteed(monitor: str) -> None:
    d = _with_inflow(_design(), 1.15)
    r = simulate(d, plant="nonlinear", monitor=monitor, h=0.05)
    m = r.metrics
    notes_ok = m.guarantee_notes == () if monitor == "exact" else len(m.guarantee_notes) == 1
    assert m.bracket_held and notes_ok and m.failed_assumptions == ()
    assert np.max(r.x) < 0.25 and r.x[-1, 0] > 1.2 * r.x[0, 0]  # the levels rose, and stayed in the box


def test_a_big_inflow_step_leaves_the_box_and_withdraws_the_guarantee() -> None:
    """Twice the inflow fills the tanks above the declared x_max: the run names the tank and the time."""
    d = _with_inflow(_design(), 2.0)
    m = simulate(d, plant="nonlinear").metrics
    assert not m.guaranteed
    names = [f.name for f in m.failed_assumptions]
    assert any(n.startswith("state range x_max[") for n in names)
    assert all(f.t > 100.0 for f in m.failed_assumptions)  # not before the step


def test_a_disturbance_inside_its_bounds_is_covered_on_the_nonlinear_tanks() -> None:
    """Leaks and inflows w(t) inside declared bounds (switching every 40 s, extremes included),
    bounded sensor noise, and the sampled monitor at its declared period: zero violations."""
    raw = _raw()
    raw["uncertainty"].update(
        w_lo=[-2e-5, -2e-5, -2e-5], w_hi=[2e-5, 2e-5, 2e-5], v_abs=1e-3, v_rel=0.01, sample_period=0.5
    )
    d = _design(raw)
    p = TankParameters.from_table(raw["three_tank"])
    rng = np.random.default_rng(7)
    ws = [rng.choice([-2e-5, 2e-5, 0.0], 3) for _ in range(11)]
    Q = float(d.scenario.input.at(0.0)[0])

    def propagate(x: np.ndarray, t: float, s: float) -> np.ndarray:
        w = ws[min(int(t // 40.0), 10)]
        sol = solve_ivp(lambda _t, H: nonlinear_rhs(p, H, Q) + w, (0.0, s), x, rtol=1e-10, atol=1e-13)
        return sol.y[:, -1]

    def noise(y: np.ndarray) -> np.ndarray:
        b = 1e-3 + 0.01 * y
        return rng.choice([-1.0, 1.0, 0.3], y.shape) * b

    res = run_switched(d, propagate, h=0.5, monitor="sampled", noise=noise, sub=1)
    assert res.x_min > 0.05 and res.x_max < 0.25  # the run stayed in the box
    assert res.violations == 0 and res.failed == [] and res.events > 0
    # An inflow into the unmeasured first tank 50x beyond its declared bound (1e-3 m/s): the level
    # rises above what the upper edge's model allows, inside the box, and the bracket breaks.
    ws[:] = [np.array([1e-3, 0.0, 0.0])] * 11
    beyond = run_switched(d, propagate, h=0.5, monitor="sampled", noise=noise, sub=1)
    assert beyond.x_max < 0.25 and (beyond.violations > 0 or beyond.failed)


def test_a_three_tank_box_below_the_operating_point_is_one_line(tmp_path: Path, capsys: Any) -> None:
    raw = _raw()
    raw["uncertainty"]["x_max"] = [0.12, 0.2, 0.25]  # H10 = 0.1425 is outside: the secant model is not in it
    plant = tmp_path / "p.toml"
    plant.write_text(tomli_w.dumps(raw))
    assert main(["design", str(plant), "--alpha", "0.1", "--beta", "1.1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "must contain the nominal model" in err[0]


@pytest.mark.parametrize(
    ("box", "message"),
    [
        ({"x_min": [0.05, 0.05]}, "uncertainty.x_min must be a number or 3 numbers"),
        ({"x_max": [0.3, 0.5, 0.3]}, "the level box's H2 = 0.5 m is above the tank's height 0.35 m"),
        ({"x_min": 0.0}, "the level box needs 0 < H_lo < H_hi"),
    ],
)
def test_a_bad_level_box_is_one_line(tmp_path: Path, capsys: Any, box: dict[str, Any], message: str) -> None:
    raw = _raw()
    raw["uncertainty"].update(box)
    plant = tmp_path / "p.toml"
    plant.write_text(tomli_w.dumps(raw))
    assert main(["design", str(plant), "--alpha", "0.1", "--beta", "1.1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and str(plant) in err[0]
