"""Learn why a Zenoh open failed: run the same open once in a child process with Zenoh's log on.

zenoh-python's error for a failed open names no cause; Zenoh logs it (``Unable to connect to
ENDPOINT! CAUSE``). A process can turn Zenoh's log on once and never off again, and that log would
then mix Rust text into the service's own (JSON) log for the rest of its life. So the service never
turns it on: :func:`probe_open` re-runs the open in a child (``python -m etpo.shared.zenoh_probe``,
the configuration on stdin so that passwords stay off the command line) with only that log line
enabled, and returns what the child wrote (Zenoh writes its log to stdout). A child costs ~50 ms
here and runs only after a failed open; it tries once and exits, so it never outlives an attempt.
It does not listen, does not scout, and has its own Zenoh id: it cannot collide with the service.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass

import zenoh

__all__ = ["PROBE_RUST_LOG", "ProbeResult", "main", "probe_config", "probe_open"]

#: The one Zenoh log target the child enables: the orchestrator's line per failed endpoint.
PROBE_RUST_LOG = "zenoh::net::runtime::orchestrator=warn"
# Above Zenoh's open_timeout (10 s by default), which bounds an attempt on a silent endpoint.
_PROBE_TIMEOUT_S = 30.0


@dataclass(frozen=True)
class ProbeResult:
    """What the child saw: whether its open succeeded, and Zenoh's log of the attempt."""

    opened: bool
    log: str


def probe_config(conf: zenoh.Config) -> str:
    """The configuration the child opens, as JSON: ``conf`` trying each connect endpoint once,
    without listeners, scouting or a fixed Zenoh id."""
    probe = zenoh.Config.from_json5(str(conf))
    every_mode = {"router": True, "peer": True, "client": True}
    for key, value in (
        ("id", None),
        ("listen/endpoints", []),
        ("scouting/multicast/enabled", False),
        ("connect/timeout_ms", {"router": 0, "peer": 0, "client": 0}),
        ("connect/exit_on_failure", every_mode),
    ):
        probe.insert_json5(key, json.dumps(value))
    return str(probe)


def probe_open(conf: zenoh.Config, timeout: float = _PROBE_TIMEOUT_S) -> ProbeResult:
    """Open ``conf`` once in a child process with Zenoh's connect log on; see the module docstring.

    A configuration that does not survive the copy, or a child that cannot be run or does not
    finish in ``timeout``, gives ``ProbeResult(False, "")``: the caller then has only zenoh's own
    error text.
    """
    env = {**os.environ, "RUST_LOG": PROBE_RUST_LOG, "NO_COLOR": "1"}
    try:
        text = probe_config(conf)
    except zenoh.ZError:
        return ProbeResult(False, "")
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "etpo.shared.zenoh_probe"],
            input=text,
            capture_output=True,
            text=True,
            env=env,
            timeout=timeout,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return ProbeResult(False, "")
    # Zenoh's log goes to the child's stdout; anything on its stderr (a crash) is kept too.
    return ProbeResult(proc.returncode == 0, proc.stdout + proc.stderr)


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
