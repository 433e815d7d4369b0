"""Designs with declared bounds: the robust gain and its certificate, the design file that carries the
bounds, the exact reduction, and what a run may claim (sensor_core.bracket_guarantee)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w

from etpo.cli import main
from etpo.design_tool.design import design_for_plant, make_design
from etpo.design_tool.interval_design import design_interval_gain
from etpo.design_tool.simulation import simulate
from etpo.shared.design_file import EventLawConfig, load_design, save_design
from etpo.shared.errors import DesignError
from etpo.shared.observer import BracketObserver
from etpo.shared.plant_file import InputSchedule, parse_plant
from etpo.shared.sensor_core import bracket_guarantee

PLANT: dict[str, Any] = {
    "plant": {"name": "academic", "A": [[-1.0, 3.0], [0.0, -1.0]], "C": [[1.0, 0.0]], "B": [[1.0], [0.5]]},
    "scenario": {"x0": [1.2, 1.8], "xhat0": [2.0, 2.5], "input": 1.0},
}
LAW = EventLawConfig(0.3, 1.5)


def _doc(**unc: Any) -> dict[str, Any]:
    doc = {k: dict(v) for k, v in PLANT.items()}
    if unc:
        doc["uncertainty"] = unc
    return doc


def _design(**unc: Any):
    pf = parse_plant(_doc(**unc))
    return make_design(pf, LAW, design_for_plant(pf, LAW, method="lp"))


def test_all_default_bounds_are_the_exact_design_bit_for_bit() -> None:
    """An [uncertainty] section with every default is no section: same id, same estimates, no bounds."""
    exact, defaults = _design(), _design(w_lo=0.0, w_hi=0.0, v_abs=0.0, A_rel=0.0)
    assert defaults.uncertainty is None and exact.design_id == defaults.design_id
    a, b = BracketObserver(exact), BracketObserver(defaults)
    for t, y in ((0.0, 1.2), (0.4, 1.0), (1.3, 0.7)):
        a.apply(t, np.array([y]))
        b.apply(t, np.array([y]))
    assert a.estimate(2.0).to_dict() == b.estimate(2.0).to_dict()


def test_the_design_file_carries_and_hashes_the_bounds(tmp_path: Path) -> None:
    d = _design(A_rel=0.1, w_hi=[0.01, 0.02], v_abs=0.01, sample_period=0.01, x_max=[10.0, 10.0])
    path = tmp_path / "d.toml"
    save_design(d, path)
    back = load_design(path)
    assert back.design_id == d.design_id and back.uncertainty is not None
    assert back.uncertainty.to_dict() == d.uncertainty.to_dict()
    assert back.uncertainty.sample_period == 0.01 and back.uncertainty.x_max.tolist() == [10.0, 10.0]
    assert back.certificate["interval"]["checks"] == {
        "L >= 0": True,
        "A_lo - L C Metzler": True,
        "A_hi - L C Hurwitz": True,
    }
    other = _design(A_rel=0.1, w_hi=[0.01, 0.03], v_abs=0.01, sample_period=0.01, x_max=[10.0, 10.0])
    assert other.design_id != d.design_id
    # The sampled margin's input bound (the scenario's largest input) is part of the identity too.
    bigger = InputSchedule.constant(d.scenario.input.values.max(axis=0) + 1.0, d.system.m)
    assert d.with_scenario(replace(d.scenario, input=bigger)).design_id != d.design_id


def test_a_sampled_monitor_without_a_state_range_is_one_line(tmp_path: Path, capsys: Any) -> None:
    plant = tmp_path / "p.toml"
    plant.write_text(tomli_w.dumps(_doc(sample_period=0.01)))
    assert main(["design", str(plant), "--alpha", "0.3", "--beta", "1.5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sample_period = 0.01 s needs a finite x_max" in err[0]


def test_check_names_the_interval_matrix_and_entry_that_fail(tmp_path: Path, capsys: Any) -> None:
    """A gain the nominal model accepts but the interval's lower bound does not (A_lo[1,0] = 0)."""
    doc = _doc(A_lo=[[-1.2, 2.0], [0.0, -1.2]], A_hi=[[-0.8, 3.5], [0.0, -0.8]])
    doc["plant"]["C"] = [[0.0, 1.0]]
    plant = tmp_path / "p.toml"
    plant.write_text(tomli_w.dumps(doc))
    assert main(["check", str(plant), "--gain", "2.5,0.5", "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] and not out["interval_certificate"]["ok"]  # nominal A - L C is Metzler, A_lo - L C is not
    assert out["interval_certificate"]["failures"] == ["A_lo - L C is not Metzler: entry [0,1] = -0.5 < -1e-09"]
    assert main(["check", str(plant), "--gain", "1.5,0.5", "--json"]) == 0


def test_what_a_run_of_a_robust_design_may_claim() -> None:
    sampled = _design(v_abs=0.01, sample_period=0.01, x_max=[10.0, 10.0])
    exact = _design()
    kw: dict[str, Any] = {"policy": "event", "plant": "linear"}
    # The sampled monitor is covered by a declared margin for a period >= h, never without one.
    assert bracket_guarantee(sampled, monitor="sampled", noise_std=0.0, h=0.01, **kw) == []
    assert bracket_guarantee(sampled, monitor="sampled", noise_std=0.0, h=0.005, **kw) == []  # checks every 0.01 too
    # Checks every 0.003 s miss the observer's cuts at multiples of 0.01 s.
    assert "must be a check" in bracket_guarantee(sampled, monitor="sampled", noise_std=0.0, h=0.003, **kw)[0]
    assert "sample_period" in bracket_guarantee(sampled, monitor="sampled", noise_std=0.0, h=0.02, **kw)[0]
    assert "sampled monitor" in bracket_guarantee(exact, monitor="sampled", noise_std=0.0, h=0.01, **kw)[0]
    # Noise is covered only when it is clipped to the declared bound.
    assert "unbounded" in bracket_guarantee(sampled, monitor="sampled", noise_std=0.005, h=0.01, **kw)[0]
    assert bracket_guarantee(sampled, monitor="sampled", noise_std=0.005, h=0.01, clip_noise=True, **kw) == []
    # A plant that is not the three tanks' interval model is not covered when nonlinear.
    assert bracket_guarantee(sampled, monitor="exact", noise_std=0.0, policy="event", plant="nonlinear")


def test_a_clipped_noisy_sampled_run_of_a_robust_design_holds_and_is_guaranteed() -> None:
    d = _design(v_abs=0.02, v_rel=0.01, sample_period=0.01, x_max=[10.0, 10.0])
    m = simulate(d, monitor="sampled", h=0.01, noise_std=0.05, clip_noise=True, seed=3).metrics
    assert m.guaranteed and m.bracket_held and m.failed_assumptions == () and m.events > 0
    m2 = simulate(d, monitor="sampled", h=0.01, noise_std=0.05, seed=3).metrics  # Gaussian: not claimed
    assert not m2.guaranteed


def test_the_lmi_path_designs_interval_gains_too() -> None:
    """Theorem 1's SDP on A_hi with its Metzler rows on A_lo: certified by the same interval checks; a
    gain the nominal LMI would give is not assumed (A_lo's entry bounds it)."""
    doc = _doc(A_lo=[[-1.2, 0.5], [0.2, -1.2]], A_hi=[[-0.8, 1.5], [0.3, -0.9]])
    doc["plant"]["A"] = [[-1.0, 1.2], [0.25, -1.0]]
    pf = parse_plant(doc, warn=False)
    for objective in ("feasible", "decay"):
        r = design_for_plant(pf, LAW, method="lmi", objective=objective)
        assert r.method == "lmi" and r.interval is not None and r.interval.ok
        assert r.L[1, 0] <= 0.2 + 1e-9  # (A_lo - L C)[1, 0] = 0.2 - L[1, 0] must stay >= 0
    nominal = design_for_plant(
        parse_plant({**doc, "uncertainty": {}}, warn=False), LAW, method="lmi", objective="decay"
    )
    assert nominal.interval is None


def test_the_sensor_service_certifies_a_robust_sampled_run_with_its_h_and_clipping() -> None:
    """The sensor's certificate (``source_notes``) passes the source's ``h`` and ``clip_noise`` to
    ``bracket_guarantee``: a sampled monitor at the design's period with noise clipped to its bound is
    certified; a check period the margin does not cover, or unclipped noise, is not."""
    from etpo.sensor_service.service import source_notes
    from etpo.shared.sensor_core import SampleSource

    d = _design(v_abs=0.05, sample_period=0.01, x_max=[10.0, 10.0])
    ok = SampleSource(d, monitor="sampled", h=0.01, noise_std=0.01, clip_noise=True)
    assert source_notes(d, ok, "linear") == []
    slow = SampleSource(d, monitor="sampled", h=0.02)
    assert "sample_period = 0.01" in source_notes(d, slow, "linear")[0]
    loud = SampleSource(d, monitor="sampled", h=0.01, noise_std=0.01)
    assert "unbounded" in source_notes(d, loud, "linear")[0]


def test_the_observer_drives_with_the_band_the_sensor_checks() -> None:
    """One band on both sides: after the trigger sends ``y_k``, the band it checks the next readings
    against is the one the observer's proven band starts from (then widened by noise and margin)."""
    from etpo.shared.proven_band import ProvenBand
    from etpo.shared.readings import Reading, ReadingTrigger

    d = _design(v_abs=0.05, sample_period=0.01, x_max=[10.0, 10.0])
    band = ProvenBand(d.law, d.uncertainty, d.system.C, np.array([1.0]))
    for y in (0.0, 0.3, 2.5, 7.0):
        trigger = ReadingTrigger(d.law, 1, d.system.m)
        trigger.offer(Reading(0.0, np.array([y])))
        lo, hi = trigger.band
        b_hi, b_lo = band.band_edges([y])
        np.testing.assert_array_equal(b_hi, hi)
        np.testing.assert_array_equal(b_lo, np.maximum(lo, 0.0))
        up, down = band.edges([y])
        assert up >= hi[0] + 0.05 and down <= max(lo[0] - 0.05, 0.0)


def test_an_infeasible_interval_design_names_the_matrix_and_the_check_that_fail() -> None:
    """No gain exists when ``A_hi``'s unstable state is not measured: the error says which matrix fails
    which check with no gain, beyond the solver's status; a measured unstable state gets a gain."""
    A_lo = np.array([[-1.0, 0.0], [0.5, 0.1]])
    A_hi = np.array([[-0.9, 0.0], [0.6, 0.2]])
    for method in ("lp", "lmi"):
        with pytest.raises(DesignError, match=r"with L = 0: A_hi - L C is not Hurwitz .*spectral abscissa 0\.2"):
            design_interval_gain(A_lo, A_hi, np.array([[1.0, 0.0]]), method=method, gamma=0.1)
    d = design_interval_gain(A_lo, A_hi, np.array([[0.0, 1.0]]))  # the unstable state measured
    assert d.certificate.ok and d.L[1, 0] > 0.2
