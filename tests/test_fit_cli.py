"""``etpo fit RECORD --model two-tank -o PLANT.toml``: the plant file it writes and its calibrated bounds."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from etpo.cli import main as etpo_main
from etpo.design_tool.fit import calibrate, fit_two_tank
from etpo.resources import example_plant
from etpo.shared.errors import InputError
from etpo.shared.plant_file import load_plant_file
from etpo.shared.record import RecordColumns, load_record

RECORD = example_plant("academic.toml").parent / "cascaded_tanks" / "estimation.csv"
TANKS = RecordColumns("t_s", ("y_V",), ("u_V",))


@pytest.fixture(scope="module")
def fitted(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, str]:
    out = tmp_path_factory.mktemp("fit") / "tanks.toml"
    import contextlib
    import io

    o, e = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e):
        assert etpo_main(["fit", str(RECORD), "--model", "two-tank", "-o", str(out), "--input-band", "0.5"]) == 0
    return out, o.getvalue(), e.getvalue()


def test_the_fit_writes_a_plant_file_that_loads_with_its_bounds(fitted) -> None:
    path, _, _ = fitted
    pf = load_plant_file(path, warn=False)
    sysm, unc = pf.system, pf.uncertainty
    assert unc is not None and (sysm.n, sysm.m, sysm.r) == (2, 1, 1)
    assert np.array_equal(sysm.C, [[0.0, 1.0]])
    # The nominal model lies inside its sector interval; both bounds Metzler (checked on load too).
    assert np.all(unc.A_lo <= sysm.A) and np.all(unc.A_hi >= sysm.A)
    assert unc.A_lo[0, 1] == 0.0 and unc.A_lo[1, 0] > 0
    assert unc.y_max.tolist() == [10.0] and unc.v_abs[0] > 0 and np.all(unc.w_lo < 0) and np.all(unc.w_hi > 0)
    # The prior box is the level range the sector model holds on; the bracket starts at its corners.
    lo, hi = unc.x0_lo, unc.x0_hi
    assert np.all(lo > 0) and np.all(hi > lo) and hi[1] >= 10.0
    # A_lo/A_hi are the sector bounds on exactly that box: -A[0, 0] sqrt(h) = k1 at both ends.
    assert -unc.A_hi[0, 0] * np.sqrt(hi[0]) == pytest.approx(-unc.A_lo[0, 0] * np.sqrt(lo[0]))
    assert np.array_equal(pf.scenario.xhat0, unc.x0_hi) and np.array_equal(pf.scenario.xlow0, unc.x0_lo)
    raw = tomllib.loads(path.read_text())
    assert raw["record"] == {"time": "t_s", "outputs": ["y_V"], "inputs": ["u_V"], "input_band": 0.5}
    assert raw["scenario"]["horizon"] == 4092.0


def test_the_fit_reports_its_error_and_progress(fitted) -> None:
    path, out, err = fitted
    assert "RMS of the simulated output" in out and "max residual" in out and f"written to {path}" in out
    assert "fit: 25 simulations, RMS" in err
    header = path.read_text().splitlines()[:7]
    assert any("RMS of the simulated output" in line for line in header)
    assert any("nothing more" in line for line in header)


def test_the_bounds_scale_with_the_safety_factor_and_contain_the_residuals() -> None:
    rec = load_record(RECORD, TANKS)
    fit = fit_two_tank(rec)
    one = calibrate(fit, rec, safety=1.0)
    three = calibrate(fit, rec, safety=3.0)
    assert three.v_abs == pytest.approx(3 * one.v_abs) and one.v_abs == pytest.approx(one.noise_raw)
    assert three.w_hi[1] == pytest.approx(3 * one.w_hi[1]) and three.w_lo[1] == pytest.approx(3 * one.w_lo[1])
    # At safety 1 the lower tank's disturbance bound is exactly the residuals' range.
    assert (one.w_lo[1], one.w_hi[1]) == pytest.approx(one.w2_raw)
    # The overflow may divert the whole pump flow from the upper tank.
    assert one.w_lo[0] == pytest.approx(-fit.k[3] * rec.u.max())
    # An input band widens the disturbance by B times the band.
    banded = calibrate(fit, rec, safety=1.0, input_band=0.5)
    assert banded.w_hi[0] - one.w_hi[0] == pytest.approx(fit.k[3] * 0.5) and banded.w_hi[1] == one.w_hi[1]
    with pytest.raises(InputError, match="safety factor must be a number >= 1"):
        calibrate(fit, rec, safety=0.5)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["-o", "{dir}/p.txt"], "must end in .toml"),
        (["-o", "{dir}/none/p.toml"], "does not exist"),
        (["-o", "{dir}/p.toml", "--safety", "0.5"], "safety factor must be a number >= 1"),
        (["-o", "{dir}/p.toml", "--output-column", "level"], "has no column 'level'"),
        (["-o", "{dir}/p.toml", "--input-band", "-1"], "--input-band must be a finite number >= 0"),
        (["-o", "{dir}/bad name!.toml"], "invalid plant id"),
    ],
)
def test_bad_fit_input_is_one_line_exit_2(tmp_path: Path, capsys, extra: list[str], message: str) -> None:
    code = etpo_main(["fit", str(RECORD), *[a.format(dir=tmp_path) for a in extra]])
    err = capsys.readouterr().err
    assert code == 2 and message in err and err.count("\n") == 1


def test_a_bad_record_is_one_line_exit_2(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,u_V,y_V\n0,1,2\n4,1,2\n2,1,2\n")
    code = etpo_main(["fit", str(bad), "-o", str(tmp_path / "p.toml")])
    err = capsys.readouterr().err
    assert code == 2 and "row 3: time 2 does not increase" in err and err.count("\n") == 1
