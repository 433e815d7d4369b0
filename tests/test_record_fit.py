"""Measurement records (shared/record.py) and the two-tank fit (design_tool/fit.py) on the real record."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from etpo.design_tool.fit import fit_two_tank, simulate_two_tank
from etpo.resources import example_plant
from etpo.shared.errors import InputError
from etpo.shared.record import Record, RecordColumns, load_record

RECORD = example_plant("academic.toml").parent / "cascaded_tanks" / "estimation.csv"
TANKS = RecordColumns("t_s", ("y_V",), ("u_V",))


def test_the_shipped_record_keeps_its_attribution_and_loads() -> None:
    readme = (RECORD.parent / "README.md").read_text()
    assert "CC BY-SA 4.0" in readme and "Schoukens" in readme
    rec = load_record(RECORD, TANKS)
    assert len(rec) == 1024 and rec.period == 4.0 and rec.y.shape == (1024, 1) and rec.u.shape == (1024, 1)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("t_s,u_V,y_V\n0,1,2\n4,1,2\n4,1,2\n", "row 3: time 4 does not increase"),
        ("t_s,u_V,y_V\n0,1,2\nnan,1,2\n", "row 2: time is not finite"),
        ("t_s,u_V,y_V\n0,1,2\n4,1,x\n", "column 'y_V' row 2: 'x' is not a number"),
        ("t_s,u_V,level\n0,1,2\n4,1,2\n", "has no column 'y_V'"),
        ("t_s,u_V,y_V\n0,1,2\n", "at least 2 are needed"),
        ("t_s,u_V,y_V\n0,1,2\n4,1\n", "line 3: 2 fields"),
        ("t_s,u_V,y_V\n0,1,2\n4,inf,2\n", "column 'u_V' row 2: value is not finite"),
    ],
)
def test_a_bad_record_is_one_line_naming_the_row(tmp_path: Path, text: str, message: str) -> None:
    p = tmp_path / "r.csv"
    p.write_text(text)
    with pytest.raises(InputError, match=message) as exc:
        load_record(p, TANKS)
    assert "\n" not in str(exc.value)


def test_a_missing_record_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="does not exist"):
        load_record(tmp_path / "none.csv")


def test_parquet_and_csv_give_the_same_record(tmp_path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    rec = load_record(RECORD, TANKS)
    pq.write_table(pa.table({"t_s": rec.t, "u_V": rec.u[:, 0], "y_V": rec.y[:, 0]}), tmp_path / "r.parquet")
    again = load_record(tmp_path / "r.parquet", TANKS)
    assert np.array_equal(again.t, rec.t) and np.array_equal(again.y, rec.y) and np.array_equal(again.u, rec.u)


def test_the_fit_recovers_a_known_two_tank_model() -> None:
    t = np.arange(300) * 4.0
    u = 3.0 + 2.0 * np.sin(t / 150.0)
    truth = simulate_two_tank((0.05, 0.06, 0.07, 0.04), (4.0, 5.0), 30.0, t, u)
    rec = Record(t, truth[:, 1:2], u[:, None], TANKS, "synthetic")
    fit = fit_two_tank(rec)
    assert fit.rms < 1e-3
    # Only y = x2 is measured, so x1 is known up to scale (x1 -> c x1 maps k1, k2, k4 to
    # k1 sqrt(c), k2 / sqrt(c), c k4): the invariants are what the record determines.
    k1, k2, k3, k4 = fit.k
    assert np.allclose([k1 * k2, k4 * k2**2, k3, fit.x0[1]], [0.05 * 0.06, 0.04 * 0.06**2, 0.07, 5.0], rtol=0.01)


def test_the_fit_on_the_real_record_reports_its_error_and_a_metzler_interval_model() -> None:
    calls: list[int] = []
    fit = fit_two_tank(load_record(RECORD, TANKS), progress=lambda n, rms: calls.append(n))
    assert fit.y_max == 10.0 and int(fit.saturated.sum()) == 47
    # A free-run two-tank model without overflow routing: about 0.5 V RMS on this record.
    assert 0.3 < fit.rms < 0.7 and calls and calls[-1] >= fit.nfev
    A_lo, A_hi = fit.interval_model((1.0, 2.5), (13.0, 10.5))
    off = ~np.eye(2, dtype=bool)
    assert np.all(A_lo <= A_hi) and np.all(A_lo[off] >= 0) and np.all(A_hi[off] >= 0)
    with pytest.raises(InputError, match="0 < lo < hi"):
        fit.interval_model((0.0, 1.0), (2.0, 2.0))
