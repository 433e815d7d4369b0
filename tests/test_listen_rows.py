"""`etpo listen`'s rows, formats, plant patterns and decoder, without a network."""

from __future__ import annotations

import csv
import io
import json

import msgpack
import numpy as np
import pyarrow.parquet as pq
import pytest

from etpo.listen_rows import EstimateDecoder, columns, csv_line, estimate_row, json_line, plant_keys
from etpo.listen_sinks import PARQUET_BATCH, CsvSink, JsonLinesSink, ParquetSink
from etpo.shared.errors import InputError
from etpo.shared.wire import PROTOCOL_VERSION, EstimateMessage, EstimateStatus, encode_estimate

DESIGN_ID = "0123456789abcdef"
OTHER_ID = "fedcba9876543210"


def _msg(t: float = 1.25, seq: int = 4, status: EstimateStatus = EstimateStatus.GUARANTEED, n: int = 2):
    up = np.arange(1, n + 1) + 0.1
    lo = np.arange(n) * 0.5
    return EstimateMessage(7, seq, t, status, up, lo, (up + lo) / 2)


def test_columns_name_each_bound_after_its_state() -> None:
    assert columns(["H1", "H2"]) == [
        "plant", "t", "status", "guaranteed", "authenticated",
        "H1_lower", "H1_upper", "H1_midpoint", "H2_lower", "H2_upper", "H2_midpoint",
        "seq",
    ]  # fmt: skip


def test_a_row_carries_every_value_of_the_estimate() -> None:
    m = _msg()
    row = estimate_row("tank-1", m, ["a", "b"])
    assert list(row) == columns(["a", "b"])
    assert (row["plant"], row["t"], row["status"], row["guaranteed"], row["seq"]) == (
        "tank-1",
        1.25,
        "guaranteed",
        True,
        4,
    )
    assert (row["b_lower"], row["b_upper"], row["b_midpoint"]) == (m.lower[1], m.upper[1], m.midpoint[1])
    with pytest.raises(ValueError, match="3 states"):
        estimate_row("p", _msg(n=3), ["a", "b"])


@pytest.mark.parametrize(
    ("status", "guaranteed"),
    [
        (EstimateStatus.GUARANTEED, True),
        (EstimateStatus.ENDED, True),
        (EstimateStatus.GAP, False),
        (EstimateStatus.STALE, False),
        (EstimateStatus.UNGUARANTEED, False),
        (EstimateStatus.UNPROVEN, False),
        (EstimateStatus.WAITING, False),
    ],
)
def test_only_guaranteed_and_ended_estimates_are_flagged_guaranteed(status: EstimateStatus, guaranteed: bool) -> None:
    assert estimate_row("p", _msg(status=status), ["a", "b"])["guaranteed"] is guaranteed


def test_json_lines_and_csv_keep_every_digit() -> None:
    row = estimate_row("p", _msg(t=0.1 + 0.2), ["a", "b"])
    assert json.loads(json_line(row)) == row
    assert "\n" not in json_line(row)
    back = next(csv.reader(io.StringIO(csv_line(list(row.values())))))
    assert float(back[1]) == 0.1 + 0.2 and back[3] == "true"
    assert csv_line(["a,b", 'q"uote', False]) == '"a,b","q""uote",false'


def test_plant_ids_and_patterns_become_estimate_keys() -> None:
    assert plant_keys("academic").estimate == "etpo/academic/estimate"
    assert plant_keys("*").estimate == "etpo/*/estimate"
    assert plant_keys("tank-*").estimate == "etpo/tank-$*/estimate"  # shell-style star inside a name
    assert plant_keys("tank-$*").estimate == "etpo/tank-$*/estimate"
    for bad in ("a/b", "**", "tank?", ""):
        with pytest.raises(InputError, match="invalid plant id or pattern"):
            plant_keys(bad)


def test_the_decoder_drops_and_counts_malformed_estimates_and_keeps_going() -> None:
    dec = EstimateDecoder()
    good = encode_estimate(DESIGN_ID, _msg())
    assert dec.row("etpo/p/estimate", b"\xc1garbage")[0] is None
    assert dec.row("etpo/p/estimate", msgpack.packb([PROTOCOL_VERSION, 2, 3]))[0] is None
    row, err = dec.row("etpo/p/estimate", good)
    assert err is None and row is not None and row["x1_upper"] == pytest.approx(1.1)
    assert dec.state_names == ("x1", "x2")  # the model's default names  # fixed by the first valid estimate
    assert dec.row("etpo/p/estimate", encode_estimate(DESIGN_ID, _msg(n=3)))[1].reason == "length"
    assert dec.row("not/a/plant key", good)[1].reason == "key"
    assert (dec.decoded, dec.dropped_total) == (1, 4)
    assert dec.dropped == {"garbage": 1, "shape": 1, "length": 1, "key": 1}


def test_a_design_names_the_states_and_rejects_other_designs() -> None:
    dec = EstimateDecoder(DESIGN_ID, ["H1", "H2"])
    assert dec.row("etpo/p/estimate", encode_estimate(DESIGN_ID, _msg()))[0]["H2_midpoint"] == pytest.approx(1.3)
    _, err = dec.row("etpo/p/estimate", encode_estimate(OTHER_ID, _msg()))
    assert err is not None and err.reason == "design"


def test_the_three_sinks_hold_the_same_rows(tmp_path) -> None:
    cols = columns(["a", "b"])
    rows = [estimate_row("p", _msg(t=0.5 * k, seq=k), ["a", "b"]) for k in range(PARQUET_BATCH + 3)]
    js, cs = io.StringIO(), io.StringIO()
    sinks = [JsonLinesSink(js), CsvSink(cs, cols), ParquetSink(tmp_path / "e.parquet", cols)]
    for r in rows:
        for s in sinks:
            s.write(r)
    for s in sinks:
        s.close()
    assert [json.loads(line) for line in js.getvalue().splitlines()] == rows
    parsed = list(csv.DictReader(io.StringIO(cs.getvalue())))
    assert [float(r["t"]) for r in parsed] == [r["t"] for r in rows] and list(parsed[0]) == cols
    table = pq.read_table(tmp_path / "e.parquet")
    assert table.column_names == cols and table.num_rows == len(rows)
    assert table.to_pylist() == rows  # typed: bool, int64 and float64 come back as they went in


def test_authenticated_and_guaranteed_are_separate_columns() -> None:
    """Issue 17: a guaranteed bracket of an unauthenticated stream is never shown as authenticated,
    and an authenticated but unproven one never as guaranteed."""
    from dataclasses import replace

    plain = estimate_row("p", _msg(), ["a", "b"])
    assert (plain["guaranteed"], plain["authenticated"]) == (True, False)
    signed = estimate_row("p", replace(_msg(), status=EstimateStatus.UNPROVEN, authenticated=True), ["a", "b"])
    assert (signed["status"], signed["guaranteed"], signed["authenticated"]) == ("unproven", False, True)
