"""SIGTERM always ends a service: cleanly (exit 0, summary written) when it can, and within the
guard's grace, with one line on stderr and :data:`~etpo.shared.shutdown.EXIT_STUCK`, when its main
thread is stuck in native code and never looks at the stop flag again (issue 8).

The stuck processes are small children that use the services' own machinery
(:class:`~etpo.shared.shutdown.ShutdownGuard`, :class:`~etpo.shared.shutdown.StopFlag`,
:func:`~etpo.shared.zenoh_session.service_session`) and then block in a call that does not return.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from service_procs import ServiceProcess, etpo_command
from sim_helpers import example1

from etpo.shared.design_file import save_design
from etpo.shared.shutdown import EXIT_STUCK

GRACE = 1.0
#: Allowed beyond the grace for the exit itself (the brief's bound; measured: ~15 ms).
EXIT_SLACK = 1.0

CHILD = r"""
import argparse, os, signal, sys, threading

from etpo.shared.shutdown import ShutdownGuard, StopFlag
from etpo.shared.zenoh_session import config_from_args, service_session


def stuck_call(how):
    if how == "native":
        # Like a Zenoh call waiting on a Rust lock: the signals reach other threads only and the
        # main thread never returns to the interpreter, so its Python handler never runs.
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        r, _w = os.pipe()
        os.read(r, 1)
    else:
        # The handler runs (a lock wait is interruptible) and sets the flag; nobody looks at it.
        lock = threading.Lock()
        lock.acquire()
        lock.acquire()


how, where, arm, grace = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
guard = ShutdownGuard("stuck child", grace=grace)
if where == "zenoh":
    flags = argparse.Namespace(mode="peer", connect=[], listen=[], cfg=None, no_multicast_scouting=True, lease=None)
    scope = service_session(config_from_args(flags), "child's Zenoh session", guard)
else:
    scope = StopFlag()
with guard, scope:
    if arm == "arm":
        guard.arm("closing the Zenoh session")
    print("ready", flush=True)
    stuck_call(how)
"""


def _stuck_child(how: str, where: str = "plain", arm: bool = False) -> subprocess.Popen[str]:
    p = subprocess.Popen(
        [sys.executable, "-c", CHILD, how, where, "arm" if arm else "-", str(GRACE)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert p.stdout is not None
    line = p.stdout.readline()
    if line != "ready\n":
        p.kill()
        raise AssertionError(f"child not ready: {line!r} {p.communicate()}")
    return p


def _end(p: subprocess.Popen[str], t0: float, bound: float) -> tuple[int, float, list[str]]:
    """Exit code, seconds since ``t0`` and stderr lines of ``p``, which must end within ``bound`` s."""
    try:
        rc = p.wait(timeout=bound + 5)
    except subprocess.TimeoutExpired:
        p.kill()
        raise AssertionError(f"the guard did not end the child within {bound + 5} s: {p.communicate()}") from None
    elapsed = time.monotonic() - t0
    _, err = p.communicate()
    return rc, elapsed, err.splitlines()


@pytest.mark.parametrize("how", ["native", "lock"])
def test_sigterm_ends_a_process_stuck_in_native_code_within_the_grace(how: str) -> None:
    p = _stuck_child(how)
    time.sleep(0.2)  # stuck, not merely started
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    rc, elapsed, err = _end(p, t0, GRACE + EXIT_SLACK)
    assert rc == EXIT_STUCK, (rc, err)
    assert GRACE - 0.05 <= elapsed <= GRACE + EXIT_SLACK, elapsed
    assert len(err) == 1, err
    line = err[0]
    assert line.startswith("stuck child: still running 1 s after SIGTERM (running; main thread at <string>:")
    assert "stuck_call" in line and line.endswith("exiting uncleanly"), line


@pytest.mark.network
def test_a_service_session_stuck_in_native_code_still_ends_on_sigterm() -> None:
    """The same through :func:`service_session` with a real Zenoh session open (its threads get the signal)."""
    p = _stuck_child("native", where="zenoh")
    time.sleep(0.2)
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    rc, elapsed, err = _end(p, t0, GRACE + EXIT_SLACK)
    assert (rc, len(err)) == (EXIT_STUCK, 1), (rc, err)
    assert elapsed <= GRACE + EXIT_SLACK, elapsed
    assert "still running 1 s after SIGTERM" in err[0] and "stuck_call" in err[0], err


def test_a_second_signal_ends_a_stuck_process_at_once() -> None:
    p = _stuck_child("native")
    p.send_signal(signal.SIGINT)
    time.sleep(0.2)
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    rc, elapsed, err = _end(p, t0, 0.5)
    assert (rc, len(err)) == (EXIT_STUCK, 1), (rc, err)
    assert elapsed < 0.5, elapsed
    assert "SIGTERM received again after SIGINT" in err[0], err


def test_one_signal_during_an_armed_shutdown_does_not_cut_it_short() -> None:
    """A supervisor's single SIGTERM while a finished service undeclares (armed) is not "again":
    the grace that arm() started runs on, and only its end (or a second signal) ends the process."""
    p = _stuck_child("native", arm=True)
    t0 = time.monotonic()
    time.sleep(0.2)
    p.send_signal(signal.SIGTERM)
    rc, elapsed, err = _end(p, t0, GRACE + EXIT_SLACK)
    assert (rc, len(err)) == (EXIT_STUCK, 1), (rc, err)
    assert elapsed >= GRACE - 0.1, elapsed
    assert "still running 1 s after arm()" in err[0], err


def test_a_shutdown_stuck_without_any_signal_ends_after_the_grace() -> None:
    """``arm()`` (an observer run with ``--until-end`` that finished by itself) starts the same grace."""
    p = _stuck_child("native", arm=True)
    t0 = time.monotonic()  # armed just before "ready"
    rc, elapsed, err = _end(p, t0, GRACE + EXIT_SLACK)
    assert (rc, len(err)) == (EXIT_STUCK, 1), (rc, err)
    assert elapsed <= GRACE + EXIT_SLACK, elapsed
    assert "still running 1 s after arm() (closing the Zenoh session; main thread at" in err[0], err


def test_sigusr2_dumps_every_thread_of_a_stuck_process_and_it_goes_on() -> None:
    p = _stuck_child("native")
    time.sleep(0.2)
    p.send_signal(signal.SIGUSR2)
    time.sleep(0.3)
    assert p.poll() is None, "SIGUSR2 must not end the process"
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    rc, _, err = _end(p, t0, GRACE + EXIT_SLACK)
    assert rc == EXIT_STUCK
    text = "\n".join(err)
    # The main thread where it is stuck, and the guard's own thread waiting for signals.
    assert "Current thread" in text and "in stuck_call" in text and "shutdown.py" in text, text
    assert err[-1].startswith("stuck child: still running"), err


@pytest.mark.network
@pytest.mark.parametrize("role", ["observer", "sensor"])
def test_the_clean_path_still_exits_0_and_writes_the_summary(role: str, tmp_path: Path) -> None:
    design = tmp_path / "design.toml"
    save_design(example1(0.3), design)
    summary = tmp_path / "summary.json"
    extra = ["--speed", "1", "--horizon", "1000"] if role == "sensor" else []
    p = ServiceProcess(
        etpo_command(role, str(design), "--no-multicast-scouting", "--summary", str(summary), *extra), role
    )
    try:
        p.wait_for_line("following " if role == "observer" else "publishing ", 30)
        time.sleep(0.3)
        t0 = time.monotonic()
        rc = p.stop(timeout=10)
        elapsed = time.monotonic() - t0
    finally:
        p.kill()
    assert rc == 0, p.output
    assert elapsed < 3.0, elapsed  # well inside the 5 s grace: the guard never had to act
    assert "uncleanly" not in p.output and "Traceback" not in p.output, p.output
    assert json.loads(summary.read_text())["role"] == role
