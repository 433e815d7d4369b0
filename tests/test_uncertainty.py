"""The plant file's ``[uncertainty]`` section (shared/uncertainty.py, shared/plant_schema.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w

from etpo.cli import main
from etpo.shared.errors import InputError, ModelError
from etpo.shared.plant_file import load_plant_file, parse_plant
from etpo.shared.uncertainty import Uncertainty

PLANT: dict[str, Any] = {
    "plant": {"name": "academic", "A": [[-1.0, 3.0], [0.0, -1.0]], "C": [[1.0, 0.0]]},
    "scenario": {"x0": [1.2, 1.8], "xhat0": [2.0, 2.5]},
}


def _with(**unc: Any) -> dict[str, Any]:
    doc = {k: dict(v) for k, v in PLANT.items()}
    doc["uncertainty"] = unc
    return doc


def test_without_the_section_the_plant_is_exact() -> None:
    pf = parse_plant(PLANT)
    assert pf.uncertainty is None
    exact = Uncertainty.exact(pf.system)
    assert exact.is_exact and not exact.needs_robust_observer


def test_a_relative_interval_keeps_both_bounds_metzler_and_contains_the_model() -> None:
    pf = parse_plant(_with(A_rel=0.05, w_hi=0.01, v_abs=0.02, y_max=10.0))
    u = pf.uncertainty
    assert u is not None and u.needs_robust_observer and not u.is_exact
    assert np.allclose(u.A_lo, [[-1.05, 2.85], [0.0, -1.05]]) and np.allclose(u.A_hi, [[-0.95, 3.15], [0.0, -0.95]])
    assert np.array_equal(u.w_hi, [0.01, 0.01]) and np.array_equal(u.v_abs, [0.02])
    assert u.saturated(np.array([10.0]))[1].all() and not u.saturated(np.array([9.9]))[1].any()
    assert np.allclose(u.noise_bound(np.array([3.0])), [0.02])


def test_the_prior_box_is_where_the_bracket_starts() -> None:
    doc = _with(x0_lo=[0.0, 0.0], x0_hi=[5.0, 6.0])
    del doc["scenario"]["xhat0"]
    pf = parse_plant(doc)
    assert pf.uncertainty is not None and not pf.uncertainty.needs_robust_observer
    assert np.array_equal(pf.scenario.xlow0, [0.0, 0.0]) and np.array_equal(pf.scenario.xhat0, [5.0, 6.0])


@pytest.mark.parametrize(
    ("unc", "message"),
    [
        ({"A_lo": [[-0.9, 3.0], [0.0, -1.0]]}, r"A_lo > A at \[0, 0\]"),
        ({"A_hi": [[-1.0, 2.0], [0.0, -1.0]]}, r"A_hi < A at \[0, 1\]"),
        ({"A_lo": [[-1.0, 3.0], [-0.1, -1.0]]}, r"uncertainty.A_lo is not Metzler: entry \[1, 0\]"),
        ({"A_lo": [[-1.0, 3.0]]}, r"uncertainty.A_lo must be 2 x 2"),
        ({"w_lo": 0.1, "w_hi": 0.0}, r"uncertainty.w_lo\[0\] = 0.1 is not below uncertainty.w_hi\[0\]"),
        ({"y_min": 5.0, "y_max": 5.0}, r"uncertainty.y_min\[0\] = 5 is not below"),
        ({"v_abs": -0.1}, r"uncertainty.v_abs must be finite and >= 0"),
        ({"v_rel": [0.1, 0.2]}, r"uncertainty.v_rel must have 1 entries"),
        ({"x0_lo": [0.0, 0.0]}, r"give both x0_lo and x0_hi"),
        ({"x0_lo": [1.0, 0.0], "x0_hi": [0.5, 3.0]}, r"uncertainty.x0_lo\[0\] = 1 is not below"),
    ],
)
def test_an_inconsistent_declaration_names_the_key_and_the_entry(unc: dict[str, Any], message: str) -> None:
    with pytest.raises(ModelError, match=message) as exc:
        parse_plant(_with(**unc))
    assert "\n" not in str(exc.value)


def test_a_misspelt_uncertainty_key_suggests_the_right_one() -> None:
    with pytest.raises(InputError, match=r"unknown key 'uncertainty.w_high' \(did you mean 'w_hi'\?\)"):
        parse_plant(_with(w_high=0.1))


def test_an_explicit_start_that_contradicts_the_prior_box_is_refused() -> None:
    with pytest.raises(InputError, match=r"scenario.xhat0 = \[2.0, 2.5\] differs from uncertainty.x0_hi"):
        parse_plant(_with(x0_lo=[0.0, 0.0], x0_hi=[5.0, 6.0]))


def test_the_true_start_must_lie_in_the_prior_box() -> None:
    doc = _with(x0_lo=[0.0, 0.0], x0_hi=[1.0, 1.0])
    del doc["scenario"]["xhat0"]
    with pytest.raises(InputError, match="the upper estimate starts below the state"):
        parse_plant(doc)


def test_a_declared_disturbance_becomes_a_robust_design_that_carries_it(tmp_path: Path, capsys: Any) -> None:
    """A declared disturbance must never become a design that claims the nominal guarantee: the
    design carries the bounds (and hashes them), and its observer runs them."""
    from etpo.shared.design_file import load_design
    from etpo.shared.law_dynamics import dynamics_for, intersects

    plant = tmp_path / "p.toml"
    plant.write_text(tomli_w.dumps(_with(w_hi=0.01)))
    assert main(["design", str(plant), "--alpha", "0.3", "--beta", "1.5", "-o", str(tmp_path / "d.toml")]) == 0
    assert "A_hi - L C Hurwitz yes" in capsys.readouterr().out
    d = load_design(tmp_path / "d.toml")
    assert d.uncertainty is not None and d.uncertainty.w_hi.tolist() == [0.01, 0.01] and intersects(d)
    assert d.certificate["interval"]["checks"]["A_lo - L C Metzler"]
    assert dynamics_for(d).input_forcing(np.zeros(0)) != [0.0] * 4  # the disturbance bound forces the upper half
    nominal = tmp_path / "n.toml"
    nominal.write_text(tomli_w.dumps(PLANT))
    assert main(["design", str(nominal), "--alpha", "0.3", "--beta", "1.5", "-o", str(tmp_path / "e.toml")]) == 0
    assert load_design(tmp_path / "e.toml").design_id != d.design_id  # the bounds are part of the identity
    # The prior box alone is the nominal observer started at the box: designable.
    box = _with(x0_lo=[0.0, 0.0], x0_hi=[5.0, 6.0])
    del box["scenario"]["xhat0"]
    plant.write_text(tomli_w.dumps(box))
    assert main(["design", str(plant), "--alpha", "0.3", "--beta", "1.5", "-o", str(tmp_path / "d.toml")]) == 0
    assert load_plant_file(plant).scenario.xhat0.tolist() == [5.0, 6.0]
