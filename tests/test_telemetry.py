"""The live dashboard's telemetry: flags, one recording from two processes, drop semantics.

The main test runs the sensor side and the observer side in two separate processes that
``--rerun save`` their own files for the same run id, merges them with ``rerun rrd merge``,
and reads the result with Rerun's own reader (no viewer, no network service).
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from _telemetry_writer import academic_design  # next to this file (pytest puts tests/ on the path)

from etpo.shared.errors import InputError
from etpo.shared.event_law import Event
from etpo.shared.rerun_process import is_rerun_server, start_grpc_server
from etpo.shared.telemetry import (
    NullTelemetry,
    Telemetry,
    add_rerun_arguments,
    open_telemetry,
    parse_rerun_target,
    recording_id_for,
    telemetry_from_args,
)
from etpo.shared.telemetry_layout import entity_paths
from etpo.shared.telemetry_read import list_recordings, merge_recordings, read_recording

WRITER = Path(__file__).with_name("_telemetry_writer.py")
ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run_writers(tmp: Path, run_id: str, targets: dict[str, list[str]]) -> dict[str, dict[str, np.ndarray]]:
    """Run the sensor and the observer writer as two processes at once; their logged data."""
    procs = {
        role: subprocess.Popen(
            [sys.executable, str(WRITER), role, run_id, str(tmp / f"{role}.npz"), *target],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for role, target in targets.items()
    }
    for role, p in procs.items():
        _out, err = p.communicate(timeout=120)
        assert p.returncode == 0, f"{role} writer failed:\n{err}"
        assert "telemetry degraded" not in err, err
    return {role: dict(np.load(tmp / f"{role}.npz")) for role in targets}


def check_recording(path: Path, run_id: str, logged: dict[str, dict[str, np.ndarray]]) -> None:
    """What both processes logged is in the file, as one recording, exactly."""
    assert list_recordings(path) == [("etpo", recording_id_for(run_id))]
    data = read_recording(path)
    design = academic_design()
    paths = entity_paths(design.system)
    sensor, observer = logged["sensor"], logged["observer"]
    horizon = float(sensor["horizon"])
    expected = {
        *paths.truth_x, *paths.truth_y, *paths.band_lo, *paths.band_hi, *paths.event_y,
        *paths.upper, *paths.lower, *paths.mid, *paths.received_y,
        paths.inter_event, paths.sent, paths.periodic, paths.event_log,
        paths.accepted, paths.rejected, paths.status, paths.observer_log,
    }  # fmt: skip
    assert expected <= set(data), f"missing: {sorted(expected - set(data))}"

    # One marker per transmitted sample, on both sides, and the counters agree.
    n_events = sensor["ev_t"].size
    assert n_events > 5
    t_ev, y_ev = data[paths.event_y[0]]
    assert t_ev.size == n_events
    np.testing.assert_allclose(t_ev, sensor["ev_t"], rtol=0, atol=1e-9)  # plant time is stored in ns
    np.testing.assert_array_equal(y_ev, sensor["ev_y"][:, 0])
    assert data[paths.event_log][0].size == n_events
    assert data[paths.received_y[0]][0].size == int(observer["n_received"]) == n_events
    t_sent, sent = data[paths.sent]
    assert sent[-1] == n_events and abs(t_sent[-1] - horizon) < 1e-9  # finish() holds the count to the end
    assert data[paths.periodic][1][-1] == int(horizon / 0.1 + 1e-9) + 1
    t_hi, hi = data[paths.band_hi[0]]
    assert t_hi.size == n_events + 1 and abs(t_hi[-1] - horizon) < 1e-9 and hi[-1] == hi[-2]
    assert data[paths.accepted][1][-1] == n_events
    assert data[paths.inter_event][0].size == n_events - 1
    np.testing.assert_allclose(data[paths.inter_event][1], np.diff(sensor["ev_t"]), atol=1e-9)

    # Dense traces round-trip exactly (values) and to the nanosecond (times).
    t_x, x1 = data[paths.truth_x[0]]
    np.testing.assert_array_equal(x1, sensor["X"][:, 0])
    np.testing.assert_allclose(t_x, sensor["t"], atol=1e-9)
    for i in range(design.system.n):
        t_u, up = data[paths.upper[i]]
        _t_l, lo = data[paths.lower[i]]
        assert t_u[0] == 0.0 and abs(t_u[-1] - horizon) < 1e-9, "estimate does not cover the horizon"
        assert np.all(np.diff(t_u) >= 0)
        np.testing.assert_array_equal(up, observer["upper"][:, i])
        np.testing.assert_array_equal(lo, observer["lower"][:, i])
        # lower <= truth <= upper in what the dashboard shows; truth is on a 1 ms grid and smooth,
        # so linear interpolation is good to ~1e-6 here.
        t_x, x = data[paths.truth_x[i]]
        xi = np.interp(t_u, t_x, x)
        assert np.min(up - xi) > -1e-5
        assert np.min(xi - lo) > -1e-5
    assert list(data[paths.status][1]) == ["guaranteed"]


def test_two_processes_save_and_merge_into_one_recording(tmp_path: Path) -> None:
    run_id = "test-run-merge"
    logged = run_writers(
        tmp_path,
        run_id,
        {role: ["save", str(tmp_path / f"{role}.rrd")] for role in ("sensor", "observer")},
    )
    for role in ("sensor", "observer"):
        assert int(logged[role]["dropped"]) == 0
    merged = merge_recordings([tmp_path / "sensor.rrd", tmp_path / "observer.rrd"], tmp_path / "run.rrd")
    check_recording(merged, run_id, logged)


@pytest.mark.network
def test_two_processes_connect_to_one_grpc_server_that_saves(tmp_path: Path) -> None:
    run_id = "test-run-grpc"
    server = start_grpc_server(free_port(), save=tmp_path / "run.rrd")
    try:
        logged = run_writers(tmp_path, run_id, {key: ["connect", server.grpc_url] for key in ("sensor", "observer")})
    finally:
        server.stop()
    check_recording(tmp_path / "run.rrd", run_id, logged)


# --------------------------------------------------------------------------- never blocks


def _hammer(tel: Telemetry | NullTelemetry, calls: int) -> float:
    """Seconds the caller spent in ``calls`` telemetry calls of every kind."""
    t = np.linspace(0.0, 1.0, 50)
    X = np.ones((50, 2))
    Y = np.ones((50, 1))
    ev = Event(1, 0.5, np.array([1.0]), 1, 0)
    t0 = time.perf_counter()
    for _ in range(calls):
        tel.truth(t, X, Y)
        tel.band(0.5, [0.8], [1.5])
        tel.event(ev, 3)
        tel.estimate(t, X, X, X)
        tel.received(ev, 1, 0)
    return time.perf_counter() - t0


def test_dead_url_does_not_block_and_reports_once(capfd: pytest.CaptureFixture[str]) -> None:
    port = free_port()  # nothing listens there
    tel = open_telemetry(
        parse_rerun_target(["connect", f"rerun+http://127.0.0.1:{port}/proxy"]),
        role="sensor",
        run_id="dead",
        design=academic_design(),
    )
    spent = _hammer(tel, 200)
    t0 = time.perf_counter()
    tel.close()
    closing = time.perf_counter() - t0
    err = capfd.readouterr().err
    assert err.count("telemetry degraded") == 1, err
    assert "no Rerun viewer or server answers" in err
    assert tel.degraded and tel.dropped > 0
    assert spent < 1.0, f"1000 calls took {spent:.3f} s"
    assert closing < 2.0


_SILENT_PEER = """
import socket, sys, time
s = socket.socket(); s.bind(("127.0.0.1", 0)); s.listen(8)
print(s.getsockname()[1], flush=True)
conns = []
while True:
    c, _ = s.accept(); conns.append(c)
"""

_CLIENT = """
import sys, time
import numpy as np
from _telemetry_writer import academic_design
from etpo.shared.event_law import Event
from etpo.shared.telemetry import open_telemetry, parse_rerun_target
tel = open_telemetry(parse_rerun_target(["connect", "127.0.0.1:" + sys.argv[1]]), role="observer", run_id="bh",
                     design=academic_design(), flush_timeout=1.0)
t = np.linspace(0, 1, 1000)
t0 = time.perf_counter()
for k in range(30):
    tel.estimate(t + k, np.ones((1000, 2)), np.ones((1000, 2)), np.ones((1000, 2)))
    tel.received(Event(k, float(k), np.array([1.0]), 1, 0), k + 1, 0)
    time.sleep(0.1)
print("calls", time.perf_counter() - t0 - 3.0, flush=True)
t1 = time.perf_counter(); tel.close(); print("close", time.perf_counter() - t1, flush=True)
"""


def test_silent_peer_degrades_once_and_the_process_still_exits(tmp_path: Path) -> None:
    """A peer that accepts TCP but never answers gRPC: Rerun's own exit flush would hang forever."""
    peer = subprocess.Popen([sys.executable, "-c", _SILENT_PEER], stdout=subprocess.PIPE, text=True)
    try:
        assert peer.stdout is not None
        port = peer.stdout.readline().strip()
        t0 = time.monotonic()
        # cwd: `python -c` imports from the current directory, where _telemetry_writer.py is.
        res = subprocess.run(
            [sys.executable, "-c", _CLIENT, port], capture_output=True, text=True, timeout=60, cwd=Path(__file__).parent
        )
        total = time.monotonic() - t0
    finally:
        peer.kill()
        peer.wait()
    assert res.returncode == 0, res.stderr
    assert res.stderr.count("telemetry degraded") == 1, res.stderr
    lines = dict(line.split() for line in res.stdout.splitlines())
    assert float(lines["calls"]) < 0.5, res.stdout  # 60 calls, minus the 3 s the loop sleeps
    assert float(lines["close"]) < 3.0, res.stdout
    assert total < 20.0, f"the process took {total:.1f} s to finish"


def test_full_queue_drops_and_keeps_what_was_queued(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    design = academic_design()
    out = tmp_path / "q.rrd"
    tel = Telemetry(
        parse_rerun_target(["save", str(out)]),
        role="sensor",
        run_id="queue",
        design=design,
        queue_size=4,
        batch_interval=30.0,  # the worker sleeps: the queue fills
    )
    time.sleep(0.5)  # let the worker open the file and go to sleep
    for k in range(10):
        tel.truth([float(k)], [[k, k]], [[k]])
    tel.close()
    err = capfd.readouterr().err
    assert err.count("telemetry degraded") == 1 and "not keeping up" in err, err
    assert tel.dropped == 6
    t, x = read_recording(out)[entity_paths(design.system).truth_x[0]]
    np.testing.assert_array_equal(t, [0.0, 1.0, 2.0, 3.0])
    np.testing.assert_array_equal(x, [0.0, 1.0, 2.0, 3.0])


def test_spawn_without_a_display_degrades_at_once(
    monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    tel = open_telemetry(
        parse_rerun_target(["spawn", str(free_port())]), role="sensor", run_id="nd", design=academic_design()
    )
    assert _hammer(tel, 20) < 0.5
    tel.close()
    err = capfd.readouterr().err
    assert err.count("telemetry degraded") == 1 and "needs a display" in err, err


def test_null_telemetry_accepts_every_call() -> None:
    tel = open_telemetry(parse_rerun_target(None), role="sensor", run_id="off", design=academic_design())
    assert isinstance(tel, NullTelemetry)
    _hammer(tel, 3)
    tel.status(0.0, "gap")
    tel.close()
    assert not tel.degraded and tel.dropped == 0


def test_wrong_shapes_are_a_caller_bug(tmp_path: Path) -> None:
    tel = open_telemetry(parse_rerun_target(["save", str(tmp_path / "s.rrd")]), role="sensor", run_id="s",
                         design=academic_design())  # fmt: skip
    try:
        with pytest.raises(ValueError, match=r"X must have shape \(3, 2\)"):
            tel.truth([0.0, 1.0, 2.0], np.ones((3, 3)), np.ones((3, 1)))
        with pytest.raises(ValueError, match="upper"):
            tel.estimate(0.0, [1.0, 2.0, 3.0], [0, 0], [0, 0])
    finally:
        tel.close()


# ------------------------------------------------------------------------------ the flags


@pytest.mark.parametrize(
    ("values", "mode", "detail"),
    [
        (None, "off", None),
        (["off"], "off", None),
        (["spawn"], "spawn", 9876),
        (["spawn", "9999"], "spawn", 9999),
        (["serve"], "serve", 9876),
        (["connect", "rerun+http://10.0.0.2:9876/proxy"], "connect", "rerun+http://10.0.0.2:9876/proxy"),
        (["connect", "rerun+https://viewer.example:8443/proxy"], "connect", "rerun+https://viewer.example:8443/proxy"),
        (["serve", "1024"], "serve", 1024),
        (["connect", "10.0.0.2:9877"], "connect", "rerun+http://10.0.0.2:9877/proxy"),
        (["connect", "9877"], "connect", "rerun+http://127.0.0.1:9877/proxy"),
        (["save", "runs/a.rrd"], "save", Path("runs/a.rrd")),
    ],
)
def test_rerun_flag_values(values: list[str] | None, mode: str, detail: object) -> None:
    target = parse_rerun_target(values)
    assert target.mode == mode
    if mode in ("spawn", "serve"):
        assert target.port == detail
    elif mode == "connect":
        assert target.url == detail
    elif mode == "save":
        assert target.path == detail


@pytest.mark.parametrize(
    ("values", "message"),
    [
        (["spwan"], "unknown --rerun mode 'spwan'"),
        (["connect"], "--rerun connect takes a URL, got none"),
        (["connect", "http://127.0.0.1:9090"], "not a web page"),
        (["connect", "rerun+http://127.0.0.1/proxy"], "needs a host and a port"),
        (["connect", "ftp://h:1"], "scheme"),
        (["connect", "host:99999"], "port number"),
        (["save"], "takes a FILE.rrd, got none"),
        (["save", "out.txt"], "must end in .rrd"),
        (["save", "a.rrd", "b.rrd"], "put --rerun after the positional arguments"),
        (["spawn", "design.toml"], "takes at most a PORT, got 'design.toml' (put --rerun after the positional"),
        (["spawn", "70000"], "port number 1-65535"),
        (["serve", "1", "2"], "at most a PORT"),
        (["off", "x"], "takes no argument"),
        # Rerun's URL parser replaces a scheme's default port with 9876: the viewer would be on 80,
        # the services log to 9876. Below 1024 the port is privileged anyway.
        (["serve", "80"], "--rerun serve PORT must be 1024-65535, got 80"),
        (["spawn", "1023"], "--rerun spawn PORT must be 1024-65535, got 1023"),
        (["connect", "rerun+http://10.0.0.2:80/proxy"], "Rerun replaces port 80 in a rerun+http URL"),
        (["connect", "10.0.0.2:80"], "Rerun replaces port 80 in a rerun+http URL"),
        (["connect", "rerun+https://viewer.example:443/proxy"], "Rerun replaces port 443 in a rerun+https URL"),
    ],
)
def test_bad_rerun_flag_values_are_one_line(values: list[str], message: str) -> None:
    with pytest.raises(InputError, match=None) as info:
        parse_rerun_target(values)
    text = str(info.value)
    assert message in text and "\n" not in text


def test_bad_bind_and_port_clash() -> None:
    with pytest.raises(InputError, match="--rerun-bind"):
        parse_rerun_target(["serve"], bind="localhost:1")
    with pytest.raises(InputError, match="both 9090"):
        parse_rerun_target(["serve", "9090"], web_port=9090)


def test_parser_rejects_bad_mode_with_one_usage_line() -> None:
    from etpo.cli import OneLineParser

    parser = OneLineParser(prog="etpo sensor")
    parser.add_argument("design")
    add_rerun_arguments(parser)
    ok = parser.parse_args(["d.toml", "--rerun", "save", "x.rrd", "--rerun-bind", "0.0.0.0"])
    target = parse_rerun_target(ok.rerun, bind=ok.rerun_bind, web_port=ok.rerun_web_port)
    assert (target.mode, target.path, target.bind) == ("save", Path("x.rrd"), "0.0.0.0")
    res = subprocess.run(
        [sys.executable, "-m", "etpo", "sensor", "d.toml", "--rerun", "teleport"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown --rerun mode 'teleport'" in lines[0], res.stderr


def test_telemetry_from_args_validates_a_hand_made_namespace(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="unknown --rerun mode"):
        telemetry_from_args(argparse.Namespace(rerun=["nope"]), role="sensor", run_id="r", design=academic_design())
    tel = telemetry_from_args(argparse.Namespace(), role="sensor", run_id="r", design=academic_design())
    assert isinstance(tel, NullTelemetry)


def test_recording_id_depends_on_the_run_only() -> None:
    a = recording_id_for("run-1")
    assert a == recording_id_for("run-1") != recording_id_for("run-2")
    res = subprocess.run(
        [sys.executable, "-c", "from etpo.shared.telemetry import recording_id_for; print(recording_id_for('run-1'))"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert res.stdout.strip() == a  # the same in another process (no hash randomisation)
    with pytest.raises(InputError):
        recording_id_for("")


def test_read_recording_refuses_missing_and_foreign_files(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no recording file"):
        read_recording(tmp_path / "nope.rrd")
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(b"not a recording")
    with pytest.raises(InputError):
        read_recording(bad)
    with pytest.raises(InputError, match="no file"):
        merge_recordings([bad, tmp_path / "missing.rrd"], tmp_path / "out.rrd")


# --------------------------------------------------------------------------- serve (web)


@pytest.mark.network
def test_serve_from_two_processes_at_once_starts_one_loopback_web_viewer(capfd: pytest.CaptureFixture[str]) -> None:
    """Sensor and observer both say ``serve`` at the same moment: one starts it, the other joins."""
    grpc_port, web_port = free_port(), free_port()
    target = parse_rerun_target(["serve", str(grpc_port)], web_port=web_port)
    design = academic_design()
    tels = [open_telemetry(target, role=role, run_id="serve", design=design) for role in ("sensor", "observer")]
    pids: list[int] = []
    try:
        for tel in tels:
            _hammer(tel, 5)
        for tel in tels:
            tel.close()
        err = capfd.readouterr().err
        started = [line for line in err.splitlines() if line.startswith("rerun: web viewer at")]
        pids = [int(line.split("(pid ")[1].split(";")[0]) for line in started]
        assert "telemetry degraded" not in err, err
        assert len(started) == 1 and err.count("joining the web viewer already listening") == 1, err
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=5) as resp:
            assert resp.status == 200 and b"<html" in resp.read(4096).lower()
        listening = subprocess.run(["ss", "-ltnH"], capture_output=True, text=True).stdout
        for port in (grpc_port, web_port):
            local = [ln.split()[3] for ln in listening.splitlines()]
            assert {a.rsplit(":", 1)[0] for a in local if a.endswith(f":{port}")} == {"127.0.0.1"}, (port, local)
    finally:
        for pid in pids:
            subprocess.run(["kill", str(pid)], check=False)


def test_worker_thread_is_a_daemon_and_ends_on_close(tmp_path: Path) -> None:
    before = {t.name for t in threading.enumerate()}
    tel = open_telemetry(parse_rerun_target(["save", str(tmp_path / "w.rrd")]), role="sensor", run_id="w",
                         design=academic_design())  # fmt: skip
    assert isinstance(tel, Telemetry)
    names = {t.name for t in threading.enumerate()} - before
    assert "telemetry-sensor" in names
    tel.close()
    assert "telemetry-sensor" not in {t.name for t in threading.enumerate()}


# --------------------------------------------------------------------------- a stranger on the port


class _Stranger:
    """A loopback listener that is not Rerun: ``silent`` accepts and never answers, else plain HTTP."""

    def __init__(self, silent: bool) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.port = int(self.sock.getsockname()[1])
        self._silent = silent
        self._conns: list[socket.socket] = []
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self._conns.append(conn)
            if not self._silent:
                conn.recv(4096)
                conn.sendall(b"HTTP/1.1 200 OK\r\nContent-Length: 2\r\nConnection: close\r\n\r\nok")
                conn.close()

    def close(self) -> None:
        self.sock.close()
        for c in self._conns:
            c.close()


@pytest.mark.network
def test_is_rerun_server_tells_a_rerun_server_from_an_http_server_and_a_silent_socket() -> None:
    server = start_grpc_server(free_port())
    strangers = [_Stranger(silent=False), _Stranger(silent=True)]
    try:
        assert is_rerun_server("127.0.0.1", int(server.grpc_url.split(":")[2].split("/")[0]))
        started = time.monotonic()
        assert [is_rerun_server("127.0.0.1", s.port, timeout=1.0) for s in strangers] == [False, False]
        assert time.monotonic() - started < 3.0  # the silent one costs the timeout, no more
    finally:
        server.stop()
        for s in strangers:
            s.close()


@pytest.mark.network
def test_a_service_does_not_log_to_a_stranger_on_the_serve_port() -> None:
    stranger = _Stranger(silent=False)
    try:
        target = parse_rerun_target(["serve", str(stranger.port)], web_port=free_port())
        tel = open_telemetry(target, role="sensor", run_id="stranger", design=academic_design())
        _hammer(tel, 3)
        tel.close()
        assert tel.degraded and "is taken by something that is not a Rerun web viewer" in str(tel.degraded_reason)
    finally:
        stranger.close()


@pytest.mark.network
def test_close_does_not_wait_long_for_a_peer_that_never_confirmed_a_flush() -> None:
    """A socket that accepts and never answers (like a viewer on a port Rerun rewrote): close is brief."""
    stranger = _Stranger(silent=True)
    try:
        target = parse_rerun_target(["connect", str(stranger.port)])
        tel = open_telemetry(target, role="observer", run_id="mute", design=academic_design())
        _hammer(tel, 5)
        started = time.monotonic()
        tel.close(timeout=5.0)
        took = time.monotonic() - started
        assert took < 2.5, f"close took {took:.1f} s of its 5 s"
        assert tel.degraded, "the lost end of the recording is reported"
    finally:
        stranger.close()
