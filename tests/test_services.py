"""The sensor and observer services as real processes on loopback, through a real Zenoh router.

Every result is compared with the offline reference (:class:`SampleSource` and
:class:`BracketObserver` in this process): the network must deliver exactly the samples the
event law produced, and the observer must end exactly where the offline one ends.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import msgpack
import numpy as np
import psutil
import pytest
import zenoh
from service_procs import ServiceProcess, etpo_command, free_port

from etpo.cli import main as etpo_main
from etpo.demo import example_design
from etpo.shared.design_file import Design, save_design
from etpo.shared.observer import BracketObserver
from etpo.shared.sensor_core import SampleSource
from etpo.shared.stream_auth import write_key
from etpo.shared.wire import PROTOCOL_VERSION, EstimateStatus, decode_estimate, decode_sample, design_id_bytes
from etpo.shared.zenoh_session import config_from_args, open_session

pytestmark = [pytest.mark.network]

FINAL_TOL = 1e-9


@pytest.fixture(scope="module")
def design() -> Design:
    return example_design("academic")


@pytest.fixture(scope="module")
def design_path(design: Design, tmp_path_factory: pytest.TempPathFactory) -> str:
    path = tmp_path_factory.mktemp("design") / "academic.toml"
    save_design(design, path)
    return str(path)


@pytest.fixture
def router(procs: Callable[..., ServiceProcess]) -> str:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs("router", "router", "-l", endpoint, "--no-multicast-scouting").wait_for_line("listening on", 30)
    return endpoint


def _client(endpoint: str) -> list[str]:
    return ["-m", "client", "-e", endpoint, "--no-multicast-scouting"]


def _session(endpoint: str) -> zenoh.Session:
    flags = argparse.Namespace(mode="client", connect=[endpoint], listen=[], cfg=None, no_multicast_scouting=True)
    return open_session(config_from_args(flags), "test session")


def _offline(design: Design, x0: str | None = None) -> tuple[int, BracketObserver]:
    d = design.with_scenario(design.scenario.with_overrides(x0=x0))
    events = list(SampleSource(d))
    obs = BracketObserver(d)
    for ev in events:
        obs.apply(ev.t, ev.y)
    obs.advance(d.scenario.horizon)
    return len(events), obs


def _assert_matches_offline(plant: dict, count: int, ref: BracketObserver) -> None:
    assert plant["received"]["accepted"] == count
    assert (plant["lost"], plant["status"], plant["ended"]) == (0, "ended", True)
    est = ref.estimate()
    final = plant["final"]
    assert final["t"] == pytest.approx(est.t, abs=1e-12)
    np.testing.assert_allclose(final["upper"], est.upper, rtol=0, atol=FINAL_TOL)
    np.testing.assert_allclose(final["lower"], est.lower, rtol=0, atol=FINAL_TOL)


def _observer(procs, name: str, endpoint: str, design_path: str, summary: Path, *extra: str) -> ServiceProcess:
    p = procs(name, "observer", design_path, *_client(endpoint), "--summary", str(summary), *extra)
    p.wait_for_line("following ", 30)
    return p


def _sensor(procs, name: str, endpoint: str, design_path: str, summary: Path, *extra: str) -> ServiceProcess:
    return procs(name, "sensor", design_path, *_client(endpoint), "--summary", str(summary), *extra)


def _load(path: Path) -> dict:
    return json.loads(path.read_text())


# -- the demo ------------------------------------------------------------------------------------


def test_demo_end_to_end_matches_offline(design: Design, tmp_path: Path) -> None:
    count, ref = _offline(design)
    res = subprocess.run(
        etpo_command(
            "demo",
            "--example",
            "academic",
            "--law",
            "relative",
            "--speed",
            "5",
            "--runs-dir",
            str(tmp_path),
            "--run-id",
            "e2e",
        ),
        capture_output=True,
        text=True,
        timeout=90,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"samples sent / received   {count} / {count}  (equal)" in res.stdout
    assert "held at all" in res.stdout
    sensor = _load(tmp_path / "e2e" / "sensor.json")
    observer = _load(tmp_path / "e2e" / "observer.json")
    assert sensor["samples_sent"] == count and sensor["ended"] == "ended"
    assert sensor["payload_bytes"] == 42 * count  # r = 1: 42 bytes per unsigned sample (docs/protocol.md, version 3)
    _assert_matches_offline(observer["plants"]["academic"], count, ref)


def test_demo_stops_every_process_on_sigterm(tmp_path: Path) -> None:
    demo = subprocess.Popen(
        etpo_command("demo", "--speed", "1", "--runs-dir", str(tmp_path), "--run-id", "term"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        log = tmp_path / "term" / "sensor.log"
        deadline = time.monotonic() + 60
        while not (log.is_file() and "publishing" in log.read_text()):
            assert demo.poll() is None and time.monotonic() < deadline, "the demo never started its sensor"
            time.sleep(0.1)
        children = psutil.Process(demo.pid).children(recursive=True)
        assert len(children) >= 3  # router, observer, sensor
        demo.send_signal(signal.SIGTERM)
        _, err = demo.communicate(timeout=30)
        assert demo.returncode == 130
        assert "interrupted; every process stopped" in err
        _, alive = psutil.wait_procs(children, timeout=5)
        assert not alive, f"orphans left behind: {alive}"
    finally:
        if demo.poll() is None:
            demo.kill()


# -- late joiners --------------------------------------------------------------------------------


def test_late_observers_recover_the_missed_samples(procs, router: str, design: Design, design_path: str, tmp_path):
    count, ref = _offline(design)
    # Signed: an authenticated END ends --until-end at once (without a key it waits for the sensor to leave).
    key = ["--key", str(write_key(tmp_path / "academic.key"))]
    early = _observer(procs, "early", router, design_path, tmp_path / "early.json", "--until-end", *key)
    sensor = _sensor(procs, "sensor", router, design_path, tmp_path / "s.json", "--speed", "4", "--linger", "8", *key)
    sensor.wait_for_line("publishing", 30)
    time.sleep(1.0)  # mid-run: about a third of the samples are out
    mid = _observer(procs, "mid", router, design_path, tmp_path / "mid.json", "--until-end", *key)
    assert early.wait(30) == 0  # the early observer saw END: the session is over
    after = _observer(procs, "after", router, design_path, tmp_path / "after.json", "--until-end", *key)
    assert mid.wait(30) == 0
    assert after.wait(30) == 0
    finals = []
    for name in ("early", "mid", "after"):
        plant = _load(tmp_path / f"{name}.json")["plants"]["academic"]
        _assert_matches_offline(plant, count, ref)
        finals.append(plant["final"])
    assert finals[0] == finals[1] == finals[2]  # bit-identical, not just close
    assert sensor.wait(30) == 0
    assert _load(tmp_path / "s.json")["samples_sent"] == count


# -- liveliness ----------------------------------------------------------------------------------


def test_killing_the_sensor_marks_the_estimate_stale_within_2_s(procs, router: str, design, design_path, tmp_path):
    arrivals: queue.Queue[tuple[float, bytes]] = queue.Queue()
    session = _session(router)
    sub = session.declare_subscriber(
        "etpo/academic/estimate", lambda s: arrivals.put((time.monotonic(), s.payload.to_bytes()))
    )
    try:
        observer = _observer(procs, "observer", router, design_path, tmp_path / "o.json")
        sensor = _sensor(procs, "sensor", router, design_path, tmp_path / "s.json", "--speed", "1")

        def next_status(timeout: float) -> tuple[float, EstimateStatus]:
            t, payload = arrivals.get(timeout=timeout)
            return t, decode_estimate(payload, design_id=design.design_id, n_states=2).status

        deadline = time.monotonic() + 30
        guaranteed = 0
        while guaranteed < 5:
            assert time.monotonic() < deadline, f"no guaranteed estimates:\n{observer.output}\n{sensor.output}"
            guaranteed += next_status(30)[1] == EstimateStatus.GUARANTEED
        killed = time.monotonic()
        sensor.kill()
        while True:
            t, status = next_status(5)
            if status == EstimateStatus.STALE:
                break
        assert t - killed < 2.0
        assert observer.stop() == 0
    finally:
        sub.undeclare()
        session.close()
    plant = _load(tmp_path / "o.json")["plants"]["academic"]
    assert (plant["status"], plant["sensor_alive"], plant["guaranteed"]) == ("stale", False, False)


def test_a_sensor_stopped_by_sigterm_ends_its_session_cleanly(procs, router: str, design, design_path, tmp_path):
    observer = _observer(procs, "observer", router, design_path, tmp_path / "o.json", "--until-end")
    sensor = _sensor(procs, "sensor", router, design_path, tmp_path / "s.json", "--speed", "2")
    sensor.wait_for_line("publishing", 30)
    time.sleep(1.5)
    assert sensor.stop() == 0
    assert observer.wait(30) == 0
    sent = _load(tmp_path / "s.json")
    assert sent["ended"] == "stopped" and 0 < sent["last_t"] < design.scenario.horizon
    plant = _load(tmp_path / "o.json")["plants"]["academic"]
    assert (plant["status"], plant["received"]["accepted"]) == ("ended", sent["samples_sent"])
    # The final estimate is the offline one at the time the sensor stopped watching.
    events = [ev for ev in SampleSource(design) if ev.seq <= sent["last_seq"]]
    ref = BracketObserver(design)
    for ev in events:
        ref.apply(ev.t, ev.y)
    est = ref.estimate(sent["last_t"])
    assert plant["final"]["t"] == sent["last_t"]
    np.testing.assert_allclose(plant["final"]["upper"], est.upper, rtol=0, atol=FINAL_TOL)


# -- malformed messages --------------------------------------------------------------------------


def test_malformed_payloads_are_counted_by_reason_and_the_stream_survives(
    procs, router: str, design: Design, design_path: str, tmp_path: Path
) -> None:
    count, ref = _offline(design)
    seen: queue.Queue[bytes] = queue.Queue()
    session = _session(router)
    spy = session.declare_subscriber("etpo/academic/y", lambda s: seen.put(s.payload.to_bytes()))
    attacker = session.declare_publisher(
        "etpo/academic/y", congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
    )
    try:
        observer = _observer(procs, "observer", router, design_path, tmp_path / "o.json", "--until-end")
        sensor = _sensor(procs, "sensor", router, design_path, tmp_path / "s.json", "--speed", "2")
        real = [seen.get(timeout=30) for _ in range(4)]  # the observer has applied these by now
        time.sleep(0.3)
        first = decode_sample(real[-1], design_id=design.design_id, n_outputs=1)
        sid, did = first.session, design_id_bytes(design.design_id)

        def fields(**kw) -> bytes:
            f = {"v": PROTOCOL_VERSION, "d": did, "s": sid, "seq": 100_000, "t": 1.0, "y": [0.5], "r": 1, "o": 0}
            f["u"] = []
            f["mac"] = b""
            f.update(kw)
            return msgpack.packb(list(f.values()), use_bin_type=True)

        bad = {
            "garbage": b"\x00\xffnot msgpack at all",
            "version": fields(v=1),
            "shape": fields(t="later"),
            "design": fields(d=design_id_bytes("0123456789abcdef")),
            "length": fields(y=[0.5, 0.5]),
            "nonfinite": fields(y=[math.nan]),
            "negative": fields(y=[-0.5]),
            "trigger": fields(r=42),
            "oversize": b"\x00" * 4096,
            "backwards": fields(t=0.0),  # a future seq stamped before the last applied sample
            "duplicate": real[1],  # an exact replay
            "session": fields(s=sid ^ 1, seq=5),  # a session nobody announced
            "horizon": fields(t=1e300),  # far beyond the horizon START announced
        }
        for payload in bad.values():
            attacker.put(payload)
        assert observer.wait(60) == 0, observer.output
        assert sensor.wait(30) == 0
    finally:
        attacker.undeclare()
        spy.undeclare()
        session.close()
    plant = _load(tmp_path / "o.json")["plants"]["academic"]
    received = plant["received"]
    assert {k: v for k, v in received.items() if k != "accepted"} == dict.fromkeys(bad, 1)
    _assert_matches_offline(plant, count, ref)
    assert "further" in observer.output  # each reason logged once, then only counted
    assert observer.output.count("rejected a sample (length)") == 1


# -- many plants ---------------------------------------------------------------------------------


def test_two_plants_on_one_router_do_not_mix(procs, router: str, design: Design, design_path: str, tmp_path: Path):
    x0_b = "0.6,0.9"
    count_a, ref_a = _offline(design)
    count_b, ref_b = _offline(design, x0=x0_b)
    one = _observer(procs, "one", router, design_path, tmp_path / "one.json", "--plant-id", "tank-a", "--until-end")
    fleet = _observer(procs, "fleet", router, design_path, tmp_path / "fleet.json", "--plants", "etpo/*/y")
    a = _sensor(procs, "a", router, design_path, tmp_path / "a.json", "--plant-id", "tank-a", "--speed", "0")
    b = _sensor(
        procs, "b", router, design_path, tmp_path / "b.json", "--plant-id", "tank-b", "--speed", "0", "--x0", x0_b
    )
    assert a.wait(60) == 0 and b.wait(60) == 0
    assert one.wait(30) == 0
    assert fleet.stop() == 0  # SIGTERM: a clean stop still writes the summary
    only = _load(tmp_path / "one.json")["plants"]
    assert list(only) == ["tank-a"]
    _assert_matches_offline(only["tank-a"], count_a, ref_a)
    assert only["tank-a"]["rejected_total"] == 0
    both = _load(tmp_path / "fleet.json")["plants"]
    assert sorted(both) == ["tank-a", "tank-b"]
    _assert_matches_offline(both["tank-a"], count_a, ref_a)
    _assert_matches_offline(both["tank-b"], count_b, ref_b)
    assert both["tank-a"]["final"] != both["tank-b"]["final"]


# -- bad command lines ---------------------------------------------------------------------------

#: One attempt to connect: these tests check the message, not the wait (tests/test_boot_order.py does).
_ONCE = ("--connect-retry", "0")


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["sensor", "{design}", *_ONCE, "-m", "client", "-e", "tcp/127.0.0.1:{port}"], "cannot open the sensor's"),
        (["observer", "{design}", *_ONCE, "-m", "client", "-e", "tcp/127.0.0.1:{port}"], "connection refused"),
        (["observer", "{design}", *_ONCE, "-e", "tcp/127.0.0.1:{port}"], "cannot open the observer's Zenoh"),  # peer
        (["sensor", "{design}", "--connect-retry", "nan"], "--connect-retry must be between 0 and"),
        (["observer", "{design}", "-e", "nonsense"], "is not an endpoint"),
        (["sensor", "/no/such/design.toml"], "does not exist"),
        (["observer", "/no/such/design.toml"], "does not exist"),
        (["sensor", "{design}", "--plant-id", "a/b"], "invalid plant id 'a/b'"),
        (["observer", "{design}", "--plants", "etpo/**/y"], "invalid plant pattern"),
        (["observer", "{design}", "--plant-id", "x*"], "invalid plant id"),
        (["sensor", "{design}", "--speed", "-1"], "--speed must be"),
        (["sensor", "{design}", "--summary", "/no/such/dir/s.json"], "does not exist"),
        (["observer", "{design}", "--cfg", "/no/such.json5"], "does not exist"),
        (["router", "-l", "tcp/256.0.0.1:1"], "cannot open the router"),
    ],
)
def test_bad_command_lines_are_one_line_and_exit_2(argv, message, design_path: str, capsys) -> None:
    args = [a.format(design=design_path, port=free_port()) for a in argv]
    rc = etpo_main(args)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and message in err[0] and "Traceback" not in err[0], err


def test_the_installed_command_reports_an_unreachable_router_in_one_line(design_path: str) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    res = subprocess.run(
        [sys.executable, "-m", "etpo.sensor_service", design_path, "-m", "client", "-e", endpoint, *_ONCE],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2
    assert res.stderr == (
        f"etpo sensor: error: cannot open the sensor's Zenoh session: the router at {endpoint}: connection refused\n"
    )
