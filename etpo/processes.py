"""Child processes of ``etpo demo``: started after the parent's setup, always stopped, never orphaned.

Each child runs in its own session (a Ctrl-C in the terminal reaches only the parent, which
stops the children in order) and gets ``PR_SET_PDEATHSIG`` (on Linux,
:mod:`etpo.shared.parent_death`), so even a parent
killed with SIGKILL takes its children with it. Output goes to a log file, which is also
where readiness lines are looked for.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from etpo.shared.errors import EtpoError
from etpo.shared.parent_death import die_with_parent
from etpo.shared.shutdown import StopFlag

__all__ = ["Child", "ChildError", "etpo_argv", "free_port"]

_POLL = 0.05


class ChildError(EtpoError):
    """A child process failed to start or to get ready; the message names it and quotes its log."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago (the router binds it right after)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def etpo_argv(*args: str) -> list[str]:
    """``python -P -m etpo ARGS`` with this interpreter (the same installation runs the children).

    ``-P``: the working directory is not put on ``sys.path``, so run from a checkout the children
    import the installed ``etpo`` as the parent does, not the checkout's ``etpo/`` folder (which
    lacks ``etpo.shared``: the package-dir mapping exists only in an installation).
    """
    return [sys.executable, "-P", "-m", "etpo", *args]


class Child:
    """One child process with its output in ``log_path``.

    Parameters
    ----------
    name : str
        Used in messages ("router", "sensor", "observer").
    argv : sequence of str
    log_path : Path
    """

    def __init__(self, name: str, argv: Sequence[str], log_path: Path) -> None:
        self.name = name
        self.argv = list(argv)
        self.log_path = log_path
        with open(log_path, "wb") as log:
            self.proc = subprocess.Popen(
                self.argv,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                preexec_fn=die_with_parent,
                # No env=: the child inherits this environment, BLAS threads pinned (etpo/__init__.py).
            )

    @property
    def pid(self) -> int:
        return self.proc.pid

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def tail(self, n: int = 5) -> str:
        lines = [ln for ln in self.log_text().splitlines() if ln.strip()]
        return " | ".join(lines[-n:]) or "(no output)"

    def wait_for_line(self, pattern: str, timeout: float, stop: StopFlag) -> re.Match[str] | None:
        """Wait until a log line matches ``pattern``; ``None`` if stopped first.

        Raises
        ------
        ChildError
            If the process exits or ``timeout`` passes before the line appears.
        """
        regex = re.compile(pattern, re.MULTILINE)
        deadline = time.monotonic() + timeout
        while True:
            m = regex.search(self.log_text())
            if m:
                return m
            if self.proc.poll() is not None:
                code = self.proc.returncode
                raise ChildError(f"{self.name} exited with code {code} before it was ready: {self.tail()}")
            if time.monotonic() > deadline:
                raise ChildError(f"{self.name} was not ready within {timeout:g} s: {self.tail()}")
            if stop.wait(_POLL):
                return None

    def wait(self, timeout: float, stop: StopFlag) -> int | None:
        """Wait for the exit code; ``None`` if ``timeout`` passes or ``stop`` is set first."""
        deadline = time.monotonic() + timeout
        while self.proc.poll() is None:
            if time.monotonic() > deadline or stop.wait(_POLL):
                return None
        return self.proc.returncode

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM (a clean shutdown), then SIGKILL after ``timeout``; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=timeout)
        return int(self.proc.returncode)
