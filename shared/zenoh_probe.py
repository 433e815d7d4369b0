"""Learn why a Zenoh open failed: run the same open once in a child process with Zenoh's log on.

zenoh-python's error for a failed open names no cause; Zenoh logs it (``Unable to connect to
ENDPOINT! CAUSE``). A process can turn Zenoh's log on once and never off again, and that log would
then mix Rust text into the service's own (JSON) log for the rest of its life. So the service never
turns it on: :func:`start_probe` re-runs the open in a child (``python -m etpo.shared.zenoh_probe``,
the configuration on stdin so that passwords stay off the command line) with only that log line
enabled, and :meth:`Probe.result` returns what the child wrote (Zenoh writes its log to stdout).
The child starts in ~0.3 s here; it tries each endpoint once within the open timeout it is given
and exits, and a caller that stops waiting kills it, so it never outlives an attempt. It does not
listen, does not scout, and has its own Zenoh id: it cannot collide with the service.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass

import zenoh

__all__ = ["OPEN_TIMEOUT_KEY", "PROBE_RUST_LOG", "Probe", "ProbeResult", "main", "probe_config", "start_probe"]

#: The one Zenoh log target the child enables: the orchestrator's line per failed endpoint.
PROBE_RUST_LOG = "zenoh::net::runtime::orchestrator=warn"
#: Zenoh's bound [ms] on opening one link (connect and handshake), per endpoint tried (default 10000).
OPEN_TIMEOUT_KEY = "transport/unicast/open_timeout"


@dataclass(frozen=True)
class ProbeResult:
    """What the child saw: whether its open succeeded, and Zenoh's log of the attempt."""

    opened: bool
    log: str


def probe_config(conf: zenoh.Config, open_timeout: float | None = None) -> str:
    """The configuration the child opens, as JSON: ``conf`` trying each connect endpoint once (for
    at most ``open_timeout`` seconds each, if given), without listeners, scouting or a fixed Zenoh id."""
    probe = zenoh.Config.from_json5(str(conf))
    every_mode = {"router": True, "peer": True, "client": True}
    settings: list[tuple[str, object]] = [
        ("id", None),
        ("listen/endpoints", []),
        ("scouting/multicast/enabled", False),
        ("connect/timeout_ms", {"router": 0, "peer": 0, "client": 0}),
        ("connect/exit_on_failure", every_mode),
    ]
    if open_timeout is not None:
        settings.append((OPEN_TIMEOUT_KEY, max(1, round(open_timeout * 1000))))
    for key, value in settings:
        probe.insert_json5(key, json.dumps(value))
    return str(probe)


class Probe:
    """A child process repeating one open (see the module docstring); :func:`start_probe` makes it."""

    def __init__(self, proc: subprocess.Popen[str] | None) -> None:
        self._proc = proc

    def result(self, until: float) -> ProbeResult:
        """Wait for the child until ``until`` (:func:`time.monotonic`); a child that is not done
        by then is killed and gives ``ProbeResult(False, "")``, as does one that could not start."""
        if self._proc is None:
            return ProbeResult(False, "")
        try:
            out, err = self._proc.communicate(timeout=max(0.0, until - time.monotonic()))
        except subprocess.TimeoutExpired:
            self.cancel()
            return ProbeResult(False, "")
        # Zenoh's log goes to the child's stdout; anything on its stderr (a crash) is kept too.
        return ProbeResult(self._proc.returncode == 0, out + err)

    def cancel(self) -> None:
        """Kill the child if it is still running and reap it."""
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            self._proc.communicate()


def start_probe(conf: zenoh.Config, open_timeout: float) -> Probe:
    """Start the child opening ``conf`` once, ``open_timeout`` seconds at most per endpoint.

    A configuration that does not survive the copy, or a child that cannot be run, gives a probe
    whose result is ``ProbeResult(False, "")``: the caller then has only zenoh's own error text.
    """
    env = {**os.environ, "RUST_LOG": PROBE_RUST_LOG, "NO_COLOR": "1"}
    try:
        text = probe_config(conf, open_timeout)
    except zenoh.ZError:
        return Probe(None)
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "etpo.shared.zenoh_probe"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
    except OSError:
        return Probe(None)
    stdin, proc.stdin = proc.stdin, None  # written here, so that communicate() only reads
    assert stdin is not None
    # The child reads all of stdin before it writes anything: this write cannot deadlock.
    with contextlib.suppress(OSError):  # a child that died at once: its stderr says why
        stdin.write(text)
    with contextlib.suppress(OSError):
        stdin.close()
    return Probe(proc)


def main() -> int:
    """The child: read a configuration (JSON) on stdin, open it once with Zenoh's log on (written to
    stdout), close it; exit code 0 if it opened."""
    zenoh.try_init_log_from_env()
    try:
        conf = zenoh.Config.from_json5(sys.stdin.read())
        zenoh.open(conf).close()
    except zenoh.ZError:
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
