"""Defects found by the second outsider review of issue 15 (real data in, a guaranteed bracket out),
each with the control case that must keep passing. Offline and in-process: the whole file runs in
a few seconds."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from etpo.resources import example_record
from etpo.shared.errors import InputError
from etpo.shared.record import RecordColumns, load_record

RECORD = example_record("cascaded_tanks") / "estimation.csv"
TANKS = RecordColumns("t_s", ("y_V",), ("u_V",))


def _rows() -> tuple[list[str], list[list[str]]]:
    rows = list(csv.reader(RECORD.open(newline="")))
    return rows[0], rows[1:]


# -- a record whose header names a column twice ---------------------------------------------------------------


def test_the_shipped_record_loads_its_1024_readings() -> None:
    """Control for the duplicate-column tests: one reading per row, the columns as the file has them."""
    rec = load_record(RECORD, TANKS)
    assert rec.t.shape == (1024,) and rec.y.shape == (1024, 1) and rec.u.shape == (1024, 1)
    assert rec.y[1, 0] == 5.2154


def test_a_csv_header_that_names_a_column_twice_is_a_one_line_error(tmp_path: Path) -> None:
    """Before: both columns were appended to one list, so ``y_V`` held 2048 values interleaved row by row
    (reading k was row k // 2's) and `etpo simulate --replay` reported a different run, exit 0."""
    header, body = _rows()
    path = tmp_path / "dup.csv"
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([*header, "y_V"])
        w.writerows([[*r, r[2]] for r in body])
    with pytest.raises(InputError, match=r"column 'y_V' more than once") as err:
        load_record(path, TANKS)
    assert "\n" not in str(err.value)


def test_a_parquet_record_that_names_a_column_twice_is_a_one_line_error(tmp_path: Path) -> None:
    """Before: pyarrow's eight-line 'Multiple matches for FieldRef' message was the error text."""
    rec = load_record(RECORD, TANKS)
    path = tmp_path / "dup.parquet"
    y = rec.y[:, 0].tolist()
    pq.write_table(pa.table([rec.t.tolist(), rec.u[:, 0].tolist(), y, y], names=["t_s", "u_V", "y_V", "y_V"]), path)
    with pytest.raises(InputError, match=r"column 'y_V' more than once") as err:
        load_record(path, TANKS)
    assert "\n" not in str(err.value)


def test_an_unreadable_parquet_file_is_one_line(tmp_path: Path) -> None:
    """Whatever pyarrow says about a broken file, the error is one line."""
    path = tmp_path / "broken.parquet"
    path.write_bytes(b"PAR1" + b"\x00" * 64 + b"\nnot\nparquet\n" + b"PAR1")
    with pytest.raises(InputError, match="not a readable Parquet file") as err:
        load_record(path, TANKS)
    assert "\n" not in str(err.value)


def test_a_parquet_record_with_distinct_columns_loads_as_the_csv(tmp_path: Path) -> None:
    """Control: the same columns once each read back as the CSV's."""
    rec = load_record(RECORD, TANKS)
    path = tmp_path / "ok.parquet"
    pq.write_table(pa.table([rec.t, rec.u[:, 0], rec.y[:, 0]], names=["t_s", "u_V", "y_V"]), path)
    back = load_record(path, TANKS)
    np.testing.assert_array_equal(back.y, rec.y)
    np.testing.assert_array_equal(back.u, rec.u)


# -- `etpo fit` on records it cannot fit --------------------------------------------------------------------


def _write_record(path: Path, rows: list[list[str]]) -> Path:
    header, _ = _rows()
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    return path


def _fit(record: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, list[str]]:
    from etpo.cli import main as etpo_main

    code = etpo_main(["fit", str(record), "--model", "two-tank", "-o", str(tmp_path / "p.toml"), *extra])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, [ln for ln in err.splitlines() if "simulations, RMS" not in ln]  # progress lines go to stderr


_, _BODY = _rows()


@pytest.mark.parametrize(
    ("rows", "extra", "message"),
    [
        # Before: a ValueError traceback from the noise calibration's moving average (broadcast / empty max).
        (_BODY[:2], [], "calibrating the noise bound needs an unsaturated reading with 2 readings on each side"),
        (_BODY[:5], [], "calibrating the noise bound needs an unsaturated reading"),
        # Before: a constant record was "saturated" at its only value, every reading: an empty max.
        ([[r[0], "3.0", "5.0"] for r in _BODY[:40]], [], "every reading is at or above the sensor's top y_max = 5"),
        ([[r[0], r[1], "10"] for r in _BODY[:40]], [], "detected as the largest reading: pass --y-max"),
        # Before: least_squares' "Each lower bound must be strictly less than each upper bound".
        ([[r[0], r[1], "0"] for r in _BODY[:40]], ["--y-max", "10"], "every unsaturated reading is <= 0"),
        # Before: --y-max 0 / -1 was an empty max, --y-max nan was silently "no saturation".
        (_BODY[:40], ["--y-max", "0"], "y_max must be a number > 0, got 0.0"),
        (_BODY[:40], ["--y-max", "-1"], "y_max must be a number > 0, got -1.0"),
        (_BODY[:40], ["--y-max", "nan"], "y_max must be a number > 0, got nan"),
    ],
)
def test_a_record_the_fit_cannot_use_is_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], rows: list[list[str]], extra: list[str], message: str
) -> None:
    code, lines = _fit(_write_record(tmp_path / "r.csv", rows), tmp_path, capsys, *extra)
    assert code == 2 and len(lines) == 1 and message in lines[0], lines


def test_a_short_record_with_unsaturated_readings_is_fitted(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Control for the cases above: the first 40 readings of the record (their largest taken as the top) fit."""
    code, lines = _fit(_write_record(tmp_path / "r.csv", _BODY[:40]), tmp_path, capsys)
    assert code == 0, lines
    assert (tmp_path / "p.toml").exists()


# -- a record whose first reading contradicts the bounds: the sensor refuses what the offline replay refuses --


def _first_reading(tmp_path: Path, y0: str) -> Path:
    _, body = _rows()
    return _write_record(tmp_path / f"first_{y0}.csv", [[body[0][0], body[0][1], y0], *body[1:]])


@pytest.mark.parametrize(
    ("y0", "message"),
    [
        ("40", "y[0] = 40 is outside the sensor's declared range [-inf, 10]"),
        ("0", "y[0] = 0 (true output in [0, 0.54076] by the noise bound) is outside what the initial bracket allows"),
    ],
)
def test_the_sensor_refuses_a_record_whose_first_reading_contradicts_the_bounds(
    tanks: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], y0: str, message: str
) -> None:
    """Before: `etpo simulate --replay` refused the record (exit 2), while `etpo sensor --source replay`
    published it, 93 samples, and its summary said ``certified: yes``."""
    from etpo.cli import main as etpo_main

    plant, design = tanks
    record = _first_reading(tmp_path, y0)
    assert etpo_main(["simulate", str(design), "--replay", str(record), "--plant-file", str(plant)]) == 2
    assert message in capsys.readouterr().err
    code = etpo_main([
        "sensor", str(design), "-m", "peer", "--no-multicast-scouting", "-l", "tcp/127.0.0.1:0",
        "--source", "replay", str(record), "--plant-file", str(plant), "--speed", "0",
    ])  # fmt: skip
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(err) == 1 and message in err[0], err


# -- the exact monitor on a sensor that saturates ----------------------------------------------------------


def _saturating_tanks(**overrides: object):
    """The nonlinear three tanks, a general row ``C = [0.2, 0, 1]`` (0.168 at the start) read by a sensor
    whose range is [0.06, 0.15]: the output starts above the sensor's top."""
    import tomllib

    from etpo.design_tool.design import design_for_plant, make_design
    from etpo.resources import example_plant
    from etpo.shared.design_file import EventLawConfig
    from etpo.shared.plant_file import parse_plant

    raw = tomllib.loads(example_plant("three_tank_interval.toml").read_text())
    raw["plant"]["C"] = [[0.2, 0.0, 1.0]]
    raw["uncertainty"].update(y_max=[0.15], y_min=[0.06], **overrides)
    law = EventLawConfig(0.1, 1.1)
    pf = parse_plant(raw, "tanks.toml", warn=False)
    return make_design(pf, law, design_for_plant(pf, law))


def test_the_exact_monitor_sees_only_the_band_edges_inside_the_sensor_range() -> None:
    """Before: the exact monitor compared the true output (0.168) with the band of the saturated reading
    (0.15 * 1.1 = 0.165) and re-fired at once, forever: ``ZenoError`` (`etpo simulate` exit 2, "more than
    100000 events before t = 1e-07 s"). A sensor reading 0.15 for every y >= 0.15 sends nothing there."""
    from etpo.design_tool.simulation import simulate

    m = simulate(_saturating_tanks(), plant="nonlinear").metrics
    assert m.guaranteed and m.bracket_held and m.failed_assumptions == ()
    assert m.min_upper_margin >= 0 and m.min_lower_margin >= 0


def test_the_saturating_sensor_s_guarantee_breaks_when_the_levels_leave_the_box() -> None:
    """The must-break case for the test above: twice the inflow from t = 100 s fills the tanks above the
    declared level box, which the run names (the saturated sensor does not hide it)."""
    from etpo.design_tool.simulation import simulate
    from etpo.shared.plant_file import InputSchedule

    d = _saturating_tanks()
    q0 = float(d.scenario.input.at(0.0)[0])
    sc = d.scenario
    step = InputSchedule(np.array([0.0, 100.0]), np.array([[q0], [2.0 * q0]]))
    m = simulate(d.with_scenario(type(sc)(sc.x0, sc.xhat0, sc.xlow0, sc.horizon, step)), plant="nonlinear").metrics
    assert not m.guaranteed
    assert any(f.name.startswith("state range x_max[") and f.t > 100.0 for f in m.failed_assumptions)
