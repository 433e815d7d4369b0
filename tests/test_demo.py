"""`etpo demo` as a user runs it: the default recording, the secure mode, the paper's gain, what it
shows while it runs (progress, the services' warnings), --json, --plot, and the viewer it starts."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import psutil
import pytest
from service_procs import etpo_command, free_port

from etpo.demo_report import REPORT_KEYS, RUN_KEYS
from etpo.shared.rerun_process import port_open
from etpo.shared.telemetry_read import read_recording

pytestmark = pytest.mark.network


def _example(extra: tuple[str, ...]) -> list[str]:
    """These tests look at Example 1's run (two states, 10 s) unless they name an example."""
    return [] if "--example" in extra else ["--example", "academic"]


def _demo(tmp_path: Path, run_id: str, *extra: str) -> subprocess.CompletedProcess[str]:
    res = subprocess.run(
        etpo_command("demo", "--speed", "0", "--runs-dir", str(tmp_path), "--run-id", run_id, *_example(extra), *extra),
        capture_output=True,
        text=True,
        timeout=150,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    return res


def _sent(tmp_path: Path, run_id: str) -> int:
    return int(json.loads((tmp_path / run_id / "sensor.json").read_text())["samples_sent"])


def test_the_demo_records_one_file_that_shows_the_whole_run(tmp_path: Path) -> None:
    res = _demo(tmp_path, "rec")
    rrd = tmp_path / "rec.rrd"
    assert f"rerun {rrd}" in res.stdout  # the command to open it is printed
    data = read_recording(rrd)
    for path in (
        "/plant/x/x1",
        "/plant/x/x2",
        "/plant/y/y1",
        "/events/y/y1",
        "/observer/upper/x1",
        "/observer/lower/x2",
        "/observer/mid/x1",
    ):
        assert path in data, f"{path} missing from the recording: {sorted(data)}"
    sent = _sent(tmp_path, "rec")
    assert len(data["/events/y/y1"][0]) == sent  # one marker per sample sent
    t_up, _ = data["/observer/upper/x1"]
    assert t_up.min() <= 1e-9 and t_up.max() >= 10.0 - 1e-9  # covers the horizon
    # The bracket in the recorded data itself, at the times where truth and estimate coincide.
    for i in (1, 2):
        t_x, x = data[f"/plant/x/x{i}"]
        t_e, up = data[f"/observer/upper/x{i}"]
        _, lo = data[f"/observer/lower/x{i}"]
        j = np.clip(np.searchsorted(t_x, t_e), 0, len(t_x) - 1)
        same = np.abs(t_x[j] - t_e) < 1e-9
        assert same.sum() >= 50, "too few common instants to check the bracket"
        assert np.all(up[same] >= x[j[same]] - 1e-12) and np.all(lo[same] <= x[j[same]] + 1e-12)


def test_the_secure_demo_runs_end_to_end_with_the_same_counts(tmp_path: Path) -> None:
    plain = _demo(tmp_path, "plain", "--rerun", "off")
    secure = _demo(tmp_path, "secure", "--secure", "--rerun", "off")
    assert _sent(tmp_path, "plain") == _sent(tmp_path, "secure") > 0
    for res in (plain, secure):
        assert "(equal)" in res.stdout and "held at all" in res.stdout
    assert (tmp_path / "secure" / "pki").is_dir()


def test_the_papers_three_tank_gain_is_reported_as_not_guaranteed(tmp_path: Path) -> None:
    res = _demo(tmp_path, "paper", "--example", "three-tank", "--gain", "paper", "--rerun", "off")
    assert "not guaranteed" in res.stdout and "Metzler" in res.stdout, res.stdout


# -- what the demo shows while it runs, --json, --plot, the viewer it starts ---------------------------

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PROGRESS = re.compile(r"^etpo demo: plant t = ([0-9.e+-]+) / 10 s \(\d+ %\), (\d+) samples received")


@dataclass
class TimedRun:
    """A demo run with the arrival time (monotonic) of every stderr line."""

    rc: int
    stdout: str
    stderr: list[tuple[float, str]]
    ended: float
    runs_dir: Path

    def lines(self) -> list[str]:
        return [line for _, line in self.stderr]


def _timed_demo(
    tmp_path: Path,
    run_id: str,
    *extra: str,
    env: dict[str, str] | None = None,
    on_line: Callable[[subprocess.Popen[str], str], None] | None = None,
) -> TimedRun:
    """Run the demo, timestamping each stderr line as it arrives (``on_line`` sees each one at once)."""
    proc = subprocess.Popen(
        etpo_command("demo", "--runs-dir", str(tmp_path), "--run-id", run_id, *_example(extra), *extra),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,
    )
    out: list[str] = []
    reader = threading.Thread(target=lambda: out.append(proc.stdout.read()), daemon=True)
    reader.start()
    err: list[tuple[float, str]] = []
    try:
        for line in proc.stderr:
            err.append((time.monotonic(), line.rstrip("\n")))
            if on_line is not None:
                on_line(proc, line)
        rc = proc.wait(timeout=150)
    finally:
        if proc.poll() is None:
            proc.kill()
    ended = time.monotonic()
    reader.join(10)
    return TimedRun(rc, "".join(out), err, ended, tmp_path)


def _viewer_ports() -> list[str]:
    grpc, web = free_port(), free_port()
    return ["--rerun", "serve", str(grpc), "--rerun-web-port", str(web)]


def _gone(pid: int, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if psutil.Process(pid).status() == psutil.STATUS_ZOMBIE:
                return True
        except psutil.NoSuchProcess:
            return True
        time.sleep(0.1)
    return False


@pytest.fixture(scope="module")
def slow_run(tmp_path_factory: pytest.TempPathFactory) -> TimedRun:
    """8 s of wall time, with --rerun spawn and no display: the services warn that telemetry is degraded."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    tmp = tmp_path_factory.mktemp("slow")
    return _timed_demo(tmp, "slow", "--speed", "1.25", "--rerun", "spawn", str(free_port()), env=env)


def test_progress_lines_appear_while_the_demo_runs(slow_run: TimedRun) -> None:
    assert slow_run.rc == 0, slow_run.stdout + "\n".join(slow_run.lines())
    progress = [(at, m) for at, line in slow_run.stderr if (m := PROGRESS.match(line))]
    during = [(at, float(m.group(1))) for at, m in progress if 0 < float(m.group(1)) < 10]
    assert during, f"no progress line in the middle of the run: {slow_run.lines()}"
    assert during[0][0] < slow_run.ended - 2.0  # shown while it ran, not at the end
    times = [float(m.group(1)) for _, m in progress]
    assert times == sorted(times) and times[-1] == 10.0
    assert int(progress[-1][1].group(2)) == _sent(slow_run.runs_dir, "slow")


def test_the_services_warnings_are_shown_as_they_happen(slow_run: TimedRun) -> None:
    warned = [(at, line) for at, line in slow_run.stderr if "telemetry degraded" in line]
    assert {line.split(":")[0] for _, line in warned} == {"etpo observer", "etpo sensor"}, slow_run.lines()
    assert all("needs a display" in line for _, line in warned)
    assert warned[0][0] < slow_run.ended - 2.0
    # The demo's own word on the viewer it could not start, and nothing but warnings from the children.
    assert any(
        line.startswith("etpo demo: warning: the rerun native viewer did not start") for line in slow_run.lines()
    )
    assert not any("following" in line or "publishing" in line for line in slow_run.lines())
    assert "warnings                  2 from the services" in slow_run.stdout


def test_json_report_plot_and_the_viewer_is_stopped_at_exit(tmp_path: Path) -> None:
    png = tmp_path / "demo.png"
    run = _timed_demo(tmp_path, "js", "--speed", "0", "--json", "--plot", str(png), *_viewer_ports())
    assert run.rc == 0, run.stdout + "\n".join(run.lines())
    report = json.loads(run.stdout)  # stdout is the one object; progress went to stderr
    assert list(report) == [*REPORT_KEYS, *RUN_KEYS]
    assert report["ok"] is True and report["samples_sent"] == report["samples_received"] == _sent(tmp_path, "js")
    assert report["plot"] == str(png) and png.read_bytes()[:8] == PNG_MAGIC
    viewer = report["viewer"]
    assert viewer["mode"] == "serve" and viewer["kept"] is False and viewer["url"].startswith("http://127.0.0.1:")
    assert f"pid {viewer['pid']}" in "\n".join(run.lines())  # shown when it started
    assert _gone(viewer["pid"], timeout=1.0), "the viewer outlived the demo"


def test_keep_viewer_leaves_it_running(tmp_path: Path) -> None:
    run = _timed_demo(tmp_path, "keep", "--speed", "0", *_viewer_ports(), "--keep-viewer")
    pid = None
    try:
        assert run.rc == 0, run.stdout + "\n".join(run.lines())
        m = re.search(r"viewer +(\S+) \(pid (\d+), kept running: stop it with kill (\d+)\)", run.stdout)
        assert m, run.stdout
        pid = int(m.group(2))
        assert not _gone(pid, timeout=1.0), "--keep-viewer did not keep the viewer"
        assert port_open("127.0.0.1", int(m.group(1).split(":")[2].split("/")[0]))
    finally:
        if pid is not None and psutil.pid_exists(pid):
            psutil.Process(pid).kill()
    assert _gone(pid)


def test_ctrl_c_stops_the_viewer_too(tmp_path: Path) -> None:
    sent = []

    def interrupt(proc: subprocess.Popen[str], line: str) -> None:
        m = PROGRESS.match(line)
        if m and float(m.group(1)) > 0 and not sent:
            proc.send_signal(signal.SIGINT)
            sent.append(True)

    run = _timed_demo(tmp_path, "int", "--speed", "1", *_viewer_ports(), on_line=interrupt)
    assert sent and run.rc == 130, run.stdout + "\n".join(run.lines())
    (pid,) = {int(m.group(1)) for line in run.lines() if (m := re.search(r"web viewer at \S+ \(pid (\d+)", line))}
    assert _gone(pid, timeout=1.0), "the viewer outlived an interrupted demo"
    assert "interrupted; every process stopped" in run.lines()[-1]


_HINT = re.compile(r"^etpo demo: router on (\S+); follow the estimates with: (etpo listen academic -e (\S+))$")


def test_etpo_listen_with_the_printed_endpoint_receives_the_demos_estimates(tmp_path: Path) -> None:
    listeners: list[subprocess.Popen[str]] = []
    hints: list[str] = []

    def listen(proc: subprocess.Popen[str], line: str) -> None:
        m = _HINT.match(line.rstrip("\n"))
        if m and not listeners:
            hints.append(m.group(1))
            argv = m.group(2).split()  # the printed line, run as it is
            assert argv[:2] == ["etpo", "listen"] and m.group(3) == m.group(1)
            listeners.append(
                subprocess.Popen(
                    [*etpo_command(*argv[1:]), "--count", "5", "--duration", "30"],
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                )
            )

    run = _timed_demo(tmp_path, "hint", "--speed", "1.5", "--json", "--rerun", "off", on_line=listen)
    assert run.rc == 0, run.stdout + "\n".join(run.lines())
    assert listeners, f"no listen line on stderr: {run.lines()}"
    out, err = listeners[0].communicate(timeout=60)
    rows = [json.loads(line) for line in out.splitlines()]
    assert len(rows) == 5 and {r["plant"] for r in rows} == {"academic"}, err
    assert json.loads(run.stdout)["router"] == hints[0]
    assert hints[0].startswith("tcp/127.0.0.1:")


def test_a_sigkilled_demo_takes_its_viewer_and_services_along(tmp_path: Path) -> None:
    viewer: list[int] = []
    children: list[int] = []

    def kill(proc: subprocess.Popen[str], line: str) -> None:
        if m := re.search(r"web viewer at \S+ \(pid (\d+)", line):
            viewer.append(int(m.group(1)))
        m = PROGRESS.match(line)
        if m and float(m.group(1)) > 0 and viewer and not children:
            children.extend(c.pid for c in psutil.Process(proc.pid).children())
            proc.kill()  # SIGKILL: no cleanup code of the demo runs

    run = _timed_demo(tmp_path, "kill9", "--speed", "1", *_viewer_ports(), on_line=kill)
    assert run.rc == -signal.SIGKILL and viewer and children, run.stdout + "\n".join(run.lines())
    assert viewer[0] in children  # the demo started it (not a viewer someone else left running)
    assert _gone(viewer[0], timeout=5.0), "the viewer outlived a SIGKILLed demo"
    assert all(_gone(pid, timeout=10.0) for pid in children)


def test_a_port_held_by_something_else_than_rerun_is_refused_with_one_line(tmp_path: Path) -> None:
    with socket.socket() as stranger:  # accepts connections, never answers: not a Rerun viewer
        stranger.bind(("127.0.0.1", 0))
        stranger.listen(8)
        port = stranger.getsockname()[1]
        res = subprocess.run(
            etpo_command("demo", "--runs-dir", str(tmp_path), "--run-id", "taken", "--rerun", "serve", str(port)),
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert res.returncode == 2, res.stdout + res.stderr
    assert res.stderr.splitlines()[-1] == (
        f"etpo demo: error: --rerun serve: 127.0.0.1:{port} is taken by something that is not a Rerun viewer; "
        "choose another port"
    )
    assert not (tmp_path / "taken" / "router.log").exists()  # refused before any service started


def test_the_default_demo_is_the_nonlinear_three_tanks_and_beats_periodic_at_the_same_guaranteed_accuracy(
    tmp_path: Path,
) -> None:
    """``etpo demo``: the best law on the three tanks as a real plant, against the periodic sensor that
    guarantees the same accuracy (searched offline), with the bracket held at every estimate (real time,
    4 s: at --speed 0 the END may overtake samples and the estimates meanwhile are not guaranteed)."""
    res = subprocess.run(
        etpo_command("demo", "--speed", "100", "--runs-dir", str(tmp_path), "--run-id", "dflt", "--json",
                     "--rerun", "off"),
        capture_output=True, text=True, timeout=150,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    r = json.loads(res.stdout)
    assert r["example"] == "three-tank-robust" and r["law"].startswith("predictive")
    assert r["ok"] and r["bracket_held"] and r["accuracy_met"] and r["observer_status"] == "ended"
    assert r["samples_sent"] == r["samples_received"] and r["samples_sent"] * 10 < r["periodic_equivalent"]
    assert r["byte_saving_percent"] > 90 and not r["paper_law_met"]
