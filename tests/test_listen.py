"""`etpo listen` against real services on loopback: router, observer, sensor, and listeners.

One run feeds four listeners at once (JSON lines without a design, CSV and Parquet with it,
``--count``); a garbage message and an estimate of another design are published on the same key
before the sensor starts, and every listener must count them and go on.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from service_procs import ServiceProcess, etpo_command, free_port

from etpo.demo import example_design
from etpo.listen_rows import columns
from etpo.shared.design_file import save_design
from etpo.shared.wire import EstimateMessage, EstimateStatus, encode_estimate
from etpo.shared.zenoh_session import config_from_args, open_session

pytestmark = [pytest.mark.network]

CLIENT = ("-m", "client", "--no-multicast-scouting")


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict]:
    tmp = tmp_path_factory.mktemp("listen")
    design = example_design("academic")
    design_path = tmp / "design.toml"
    save_design(design, design_path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    started: list[ServiceProcess] = []

    def start(name: str, *args: str) -> ServiceProcess:
        p = ServiceProcess(etpo_command(*args), name)
        started.append(p)
        return p

    def listen(name: str, *args: str) -> ServiceProcess:
        p = start(name, "listen", "academic", *CLIENT, "-e", endpoint, *args)
        p.wait_for_line("listening on etpo/academic/estimate", 30)
        return p

    try:
        start("router", "router", "-l", endpoint, "--no-multicast-scouting").wait_for_line("listening on", 30)
        observer_summary = tmp / "observer.json"
        start("observer", "observer", str(design_path), *CLIENT, "-e", endpoint, "--until-end", "--summary",
              str(observer_summary)).wait_for_line("following ", 30)  # fmt: skip
        jsonl = listen("json", "--until-end")
        csv_p = listen("csv", "--until-end", "--format", "csv", "--design", str(design_path))
        parquet = tmp / "estimates.parquet"
        pq_p = listen("parquet", "--until-end", "--parquet", str(parquet), "--design", str(design_path))
        counted = listen("count", "--count", "5")
        # Two bad messages on the estimate key: garbage, and a valid estimate of another design.
        flags = argparse.Namespace(mode="client", connect=[endpoint], listen=[], cfg=None, no_multicast_scouting=True)
        session = open_session(config_from_args(flags), "test session")
        try:
            z = np.zeros(design.system.n)
            other = EstimateMessage(1, 0, 0.0, EstimateStatus.GUARANTEED, z + 1, z, z + 0.5)
            session.put("etpo/academic/estimate", b"\xc1 not msgpack")
            session.put("etpo/academic/estimate", encode_estimate("fedcba9876543210", other))
            time.sleep(0.5)
        finally:
            session.close()
        sensor = start("sensor", "sensor", str(design_path), *CLIENT, "-e", endpoint, "--speed", "0")
        assert sensor.wait(60) == 0, sensor.output
        for p in (jsonl, csv_p, pq_p, counted):
            assert p.wait(60) == 0, p.output
        yield {
            "design": design,
            "observer": json.loads(observer_summary.read_text()) if observer_summary.exists() else None,
            "json": jsonl,
            "csv": csv_p,
            "parquet": (pq_p, parquet),
            "count": counted,
        }
    finally:
        for p in reversed(started):
            p.stop(timeout=10)


def _stdout_rows(p: ServiceProcess) -> list[str]:
    return [line for line in p.lines if not line.startswith("etpo listen:")]


def _observer_json(run: dict) -> list[dict]:
    """The JSON listener's rows after the first, the other design's estimate it took as data (no --design)."""
    rows = [json.loads(line) for line in _stdout_rows(run["json"])]
    assert (rows[0]["seq"], rows[0]["x1_upper"], rows[0]["x1_midpoint"]) == (0, 1.0, 0.5)
    return rows[1:]


def test_json_lines_hold_every_estimate_until_the_end(run: dict) -> None:
    rows = _observer_json(run)
    assert len(rows) > 20
    assert list(rows[0]) == columns(["x1", "x2"])  # no design: the model's default names x1..xn
    assert {r["plant"] for r in rows} == {"academic"}
    assert rows[-1]["status"] == "ended" and rows[-1]["guaranteed"] is True
    assert rows[-1]["t"] == pytest.approx(run["design"].scenario.horizon)
    assert all(r["x1_lower"] <= r["x1_midpoint"] <= r["x1_upper"] for r in rows)


def test_csv_names_the_columns_after_the_design_and_matches_the_json(run: dict) -> None:
    text = "\n".join(_stdout_rows(run["csv"]))
    rows = list(csv.DictReader(io.StringIO(text)))
    names = run["design"].system.state_names
    assert list(rows[0]) == columns(names)
    as_json = _observer_json(run)
    assert len(rows) == len(as_json)
    last, last_json = rows[-1], as_json[-1]
    assert float(last[f"{names[1]}_upper"]) == last_json["x2_upper"]  # every digit survives CSV
    assert (last["status"], last["guaranteed"], int(last["seq"])) == ("ended", "true", last_json["seq"])


def test_parquet_holds_the_same_rows_typed(run: dict) -> None:
    p, path = run["parquet"]
    table = pq.read_table(path)
    names = run["design"].system.state_names
    assert table.column_names == columns(names)
    assert str(table.schema.field("guaranteed").type) == "bool" and str(table.schema.field("seq").type) == "int64"
    as_json = _observer_json(run)
    assert table.num_rows == len(as_json)
    assert table.column("t").to_pylist() == [r["t"] for r in as_json]
    assert f"written to {path}" in p.output


def test_every_listener_counted_the_malformed_messages_and_went_on(run: dict) -> None:
    for name in ("json", "csv", "parquet"):
        out = run[name][0].output if name == "parquet" else run[name].output
        summary = out.splitlines()[-1]
        assert "every plant ended its session" in summary, out
        # Without a design the other design's estimate is valid data; with one it is dropped.
        expected = "1 malformed dropped (garbage 1)" if name == "json" else "2 malformed dropped (design 1, garbage 1)"
        assert expected in summary, summary
        assert out.count("warning: dropped a malformed estimate") == (1 if name == "json" else 2)


def test_count_stops_after_n_estimates(run: dict) -> None:
    rows = _stdout_rows(run["count"])
    assert len(rows) == 5, run["count"].output
    assert "--count 5 reached: 5 estimates" in run["count"].output


def test_duration_and_sigterm_stop_it_cleanly(tmp_path: Path) -> None:
    alone = ("-m", "peer", "--no-multicast-scouting")
    t0 = time.monotonic()
    timed = ServiceProcess(etpo_command("listen", "*", *alone, "--duration", "0.5"), "timed")
    assert timed.wait(30) == 0, timed.output
    assert "--duration 0.5 s reached: 0 estimates from 0 plant(s)" in timed.output
    assert time.monotonic() - t0 < 25
    term = ServiceProcess(etpo_command("listen", "tank-*", *alone), "term")
    try:
        term.wait_for_line(r"listening on etpo/tank-\$\*/estimate", 30)
        term.proc.send_signal(signal.SIGTERM)
        assert term.wait(15) == 0, term.output
        assert "stopped by SIGTERM: 0 estimates" in term.output
    finally:
        term.stop()
