"""``etpo bench --quick``: the benchmarks run end to end and produce sane numbers (no timing thresholds).

The packet benchmark is the expensive one (about a minute: network namespaces, a dozen sensor
sessions); it runs once for the module and every check reads its report. Its loopback variant
(no root: a counting TCP relay, :mod:`etpo.benchmarks.tcp_meter`) runs once more, without plots.
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pytest

from etpo.benchmarks import packets as packets_module
from etpo.benchmarks.netlab import netns_unavailable_reason
from etpo.benchmarks.tcp_meter import CountingRelay, LoopbackLab
from etpo.resources import deploy_config
from etpo.shared.errors import InputError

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
    return _json("packets", "--quick", "--wire", "netns", "--idle", "3", "--plot-dir", str(plots)), plots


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
            # One output: 42 bytes while seq < 128, up to 44 below 65536 (docs/protocol.md, v3 unsigned).
            assert 42 * r["samples_sent"] <= r["sample_bytes"] <= 44 * r["samples_sent"], r["plant_id"]
            # The payload counted is every message the sensor sent: samples, START, END and attestations.
            assert r["payload_bytes"] == r["sample_bytes"] + r["status_bytes"] and r["attestations"] >= 0
            wire = r["wire"]
            assert wire["tx_bytes"] >= r["payload_bytes"], r["plant_id"]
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


def test_packets_without_namespaces_count_tcp_payload_through_a_loopback_relay(tmp_path: Path) -> None:
    md = tmp_path / "packets.md"
    # --idle 3: a silent session sends a keep-alive every lease / 4 = 2.5 s.
    report = _json("packets", "--quick", "--wire", "loopback", "--idle", "3", "--no-plot", "--report", str(md))
    assert report["wire_mode"] == "loopback" and report["wire_counts"] == "chunks"
    assert "relay" in report["wire_method"] and "no IP/TCP headers" in report["wire_method"]
    assert {c["example"] for c in report["cases"]} == {"academic", "three_tank"}
    for case in report["cases"]:
        for r in case["rows"]:
            assert r["samples_sent"] > 0, r["plant_id"]
            assert r["samples_received"] == r["samples_sent"] and r["lost"] == 0, r["plant_id"]
            wire = r["wire"]
            # Every payload byte crosses the relay, inside Zenoh's framing; the router answers too.
            assert wire["bytes"] > r["payload_bytes"], r["plant_id"]
            assert wire["tx_bytes"] > r["payload_bytes"], r["plant_id"]
            assert wire["rx_bytes"] > 0 and wire["rx_packets"] > 0, r["plant_id"]
    idle = report["idle"]
    assert idle["seconds"] == 3 and idle["bytes_per_s"] > 0
    text = md.read_text()
    assert "relay chunks" in text and "wire packets" not in text and "on the wire" not in text


def _upstream(reply: bytes) -> tuple[socket.socket, threading.Thread]:
    """A one-connection server that reads until EOF, then answers ``reply`` and closes."""
    server = socket.create_server(("127.0.0.1", 0))
    server.settimeout(10)

    def serve() -> None:
        conn, _ = server.accept()
        with conn:
            conn.settimeout(10)
            while conn.recv(4096):
                pass
            conn.sendall(reply)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    return server, thread


def test_counting_relay_counts_every_payload_byte_both_ways_and_closes_its_threads() -> None:
    server, served = _upstream(b"r" * 3000)
    before = threading.active_count()
    with server, CountingRelay(server.getsockname()[:2], max_connections=1) as relay:
        client = socket.create_connection(relay.address, timeout=10)
        extra = socket.create_connection(relay.address, timeout=10)  # over max_connections: closed at once
        # Checked while the first connection is surely live: once that one is done, a later
        # connection would be relayed (to an upstream that serves one).
        assert extra.recv(1) == b""
        client.sendall(b"t" * 70000)  # more than one read of the relay
        client.shutdown(socket.SHUT_WR)
        got = b""
        while chunk := client.recv(65536):
            got += chunk
        assert got == b"r" * 3000
        c = relay.counters()
        assert (c.tx_bytes, c.rx_bytes) == (70000, 3000)
        assert 2 <= c.tx_packets <= 70000 and 1 <= c.rx_packets <= 3000
        assert relay.accepted == 1 and relay.refused == 1
        client.close()
        extra.close()
    served.join(10)
    assert threading.active_count() <= before  # acceptor and pumps joined
    relay.close()  # idempotent


def test_auto_falls_back_to_the_loopback_relay_and_netns_says_why_not(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(packets_module, "netns_unavailable_reason", lambda: "network namespaces need root")
    said: list[str] = []
    lab = packets_module._open_wire("auto", said.append)
    try:
        assert isinstance(lab, LoopbackLab)
        assert lab.endpoint("sensor") != lab.endpoint("observer")
        assert lab.endpoint("observer") in lab.router_listen and lab.endpoint("sensor") not in lab.router_listen
    finally:
        lab.close()
    assert any("need root" in s for s in said)
    with pytest.raises(InputError, match="need root"):
        packets_module._open_wire("netns", said.append)


@pytest.mark.parametrize("cfg", [None, "lowlatency.json5"])
def test_latency_quick_reports_every_path(cfg: str | None) -> None:
    """Also under the shipped low-latency Zenoh configuration, which every process of the run loads: the
    services work on that transport, and the report records the configuration."""
    extra = () if cfg is None else ("--cfg", str(deploy_config(cfg)))
    report = _json("latency", "--quick", "--samples", "60", *extra)
    assert (report["zenoh_cfg"] is None) == (cfg is None)
    if cfg is not None:
        assert "lowlatency: true" in report["zenoh_cfg"]["text"]
    paths = {p["path"]: p for p in report["paths"]}
    assert set(paths) == {"callback", "thread", "advanced", "same_qos", "etpo", "queued"}
    for p in paths.values():
        assert p["count"] == 60
        assert 0 < p["min"] <= p["p50"] <= p["p90"] <= p["p99"] <= p["max"]
    assert report["observer_compute_us"]["count"] > 60
    # The default observer handled the quiet stream as batches of one; the sequential one never did.
    taken = report["observer_paths"]
    assert taken["bench-latency"]["bulk_samples"] >= 60
    assert taken["bench-latency-queued"].get("bulk_samples", 0) == 0


def test_throughput_quick_processes_every_sample_of_every_plant() -> None:
    report = _json("throughput", "--quick", "--plants", "1,10", "--samples", "3000")
    assert {(r["observer"], r["plants"]) for r in report["rows"]} == {
        (v, n) for v in ("sequential", "batched") for n in (1, 10)
    }
    for r in report["rows"]:
        assert r["accepted"] == r["samples"] == r["estimates"], r
        assert r["complete"]
        assert r["ended"] == r["plants"]
        assert r["samples_per_s"] > 0 and r["cpu_us_per_sample"] > 0
        assert r["peak_rss_bytes"] >= r["rss_before_bytes"] > 0
        if r["observer"] == "batched":
            assert r["batch"] is not None and r["batch"]["bulk_samples"] > 0


@pytest.mark.parametrize(
    "args",
    [
        ("packets", "--wall", "-1"),
        ("packets", "--wire", "nosuch"),
        ("throughput", "--plants", "0"),
        ("latency", "--samples", "x"),
        ("latency", "--cfg", "/nonexistent/zenoh.json5"),
        ("nosuch",),
    ],
)
def test_bad_flags_are_one_line_and_exit_code_2(args: tuple[str, ...]) -> None:
    proc = _bench(*args, timeout=60)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
