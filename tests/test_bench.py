"""``etpo bench --quick``: the benchmarks run end to end and produce sane numbers (no timing thresholds).

The packet benchmark is the expensive one (about a minute: network namespaces, a dozen sensor
sessions); it runs once for the module and every check reads its report.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from etpo.benchmarks.netlab import netns_unavailable_reason

pytestmark = [pytest.mark.network, pytest.mark.slow]

_NETNS = netns_unavailable_reason()


def _bench(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "etpo", "bench", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def _json(*args: str) -> dict[str, Any]:
    proc = _bench(*args, "--json")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout)


@pytest.fixture(scope="module")
def packets(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    if _NETNS is not None:
        pytest.skip(f"bytes on the wire need network namespaces: {_NETNS}")
    plots = tmp_path_factory.mktemp("plots")
    return _json("packets", "--quick", "--idle", "3", "--plot-dir", str(plots)), plots


def _rows(report: dict[str, Any], example: str) -> dict[str, dict[str, Any]]:
    case = next(c for c in report["cases"] if c["example"] == example)
    return {r["tag"]: r for r in case["rows"]}


def test_every_session_arrives_whole_and_costs_more_on_the_wire_than_its_payload(packets) -> None:
    report, _ = packets
    assert {c["example"] for c in report["cases"]} == {"academic", "three_tank"}
    for case in report["cases"]:
        for r in case["rows"]:
            assert r["samples_sent"] > 0, r["plant_id"]
            assert r["samples_received"] == r["samples_sent"] and r["lost"] == 0, r["plant_id"]
            # One output: 39 bytes while seq < 128, up to 41 below 65536 (docs/protocol.md).
            assert 39 * r["samples_sent"] <= r["payload_bytes"] <= 41 * r["samples_sent"], r["plant_id"]
            wire = r["wire"]
            assert wire["tx_bytes"] >= r["payload_bytes"] + r["status_bytes"], r["plant_id"]
            assert wire["packets"] > r["samples_sent"] / 10, r["plant_id"]
    idle = report["idle"]
    assert idle["seconds"] == 3 and idle["bytes_per_s"] > 0  # keep-alives every lease / 4 = 2.5 s


def test_budgets_are_equal_and_event_based_sends_less_than_periodic_at_a_tenth_of_a_second(packets) -> None:
    report, _ = packets
    for case in report["cases"]:
        rows = {r["tag"]: r for r in case["rows"]}
        n = rows["event"]["samples_sent"]
        assert case["budget"] == n
        assert rows["periodic-budget"]["samples_sent"] == n
        assert case["deadband"]["transmissions"] == rows["deadband-budget"]["samples_sent"]
        assert abs(rows["deadband-budget"]["samples_sent"] - n) <= 1
        assert rows["periodic-1s"]["samples_sent"] == math.floor(case["horizon"]) + 1
    ex1 = _rows(report, "academic")
    assert ex1["event"]["samples_sent"] < ex1["periodic-0.1s"]["samples_sent"]
    assert ex1["event"]["wire"]["bytes"] < ex1["periodic-0.1s"]["wire"]["bytes"]


def test_networked_errors_match_the_offline_run_and_only_the_certified_law_keeps_the_bracket(packets) -> None:
    report, _ = packets
    for case in report["cases"]:
        for r in case["rows"]:
            acc, off = r["accuracy"], r["offline"]
            assert acc["t_first"] == 0.0 and acc["t_last"] == pytest.approx(case["horizon"])
            assert acc["iae"] == pytest.approx(off["iae"], rel=1e-3), r["plant_id"]
            assert acc["max_error"] == pytest.approx(off["max_error"], rel=1e-6), r["plant_id"]
            assert r["zoh"]["iae"] > 0
        rows = {r["tag"]: r for r in case["rows"]}
        assert rows["event"]["accuracy"]["violations"] == 0 and rows["event"]["observer_status"] == "ended"
    # Example 1 at 1 s: the held drives fall far behind y, and the bracket breaks.
    assert _rows(report, "academic")["periodic-1s"]["accuracy"]["violations"] > 0


def test_a_pareto_plot_per_example(packets) -> None:
    report, plots = packets
    for example in ("academic", "three_tank"):
        png = plots / f"pareto_{example}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        curves = {p["curve"] for p in report["pareto_points"][example]}
        assert curves == {"event", "event-literal", "periodic", "deadband"}


def test_latency_quick_reports_every_path() -> None:
    report = _json("latency", "--quick", "--samples", "60")
    paths = {p["path"]: p for p in report["paths"]}
    assert set(paths) == {"callback", "thread", "advanced", "etpo", "queued"}
    for p in paths.values():
        assert p["count"] == 60
        assert 0 < p["min"] <= p["p50"] <= p["p90"] <= p["p99"] <= p["max"]
    assert report["observer_compute_us"]["count"] > 60
    # The default observer handled the quiet stream in Zenoh's callback, on the single-sample path;
    # the comparison observer never did.
    taken = report["observer_paths"]
    assert taken["bench-latency"]["inline_samples"] >= 60 and taken["bench-latency"]["single_samples"] >= 60
    assert taken["bench-latency-queued"]["inline_samples"] == 0


def test_throughput_quick_processes_every_sample_of_every_plant() -> None:
    report = _json("throughput", "--quick", "--plants", "1,10", "--samples", "3000")
    assert {(r["observer"], r["plants"]) for r in report["rows"]} == {
        (v, n) for v in ("sequential", "batched") for n in (1, 10)
    }
    for r in report["rows"]:
        assert r["accepted"] == r["samples"] == r["estimates"], r
        assert r["ended"] == r["plants"]
        assert r["samples_per_s"] > 0 and r["cpu_us_per_sample"] > 0
        assert r["peak_rss_bytes"] >= r["rss_before_bytes"] > 0
        if r["observer"] == "batched":
            assert r["fast_path"]["enabled"] and r["fast_path"]["fast_samples"] > 0


@pytest.mark.parametrize(
    "args",
    [("packets", "--wall", "-1"), ("throughput", "--plants", "0"), ("latency", "--samples", "x"), ("nosuch",)],
)
def test_bad_flags_are_one_line_and_exit_code_2(args: tuple[str, ...]) -> None:
    proc = _bench(*args, timeout=60)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
