"""Start a service process, wait for its ready line, and always stop it (tests only)."""

from __future__ import annotations

import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from etpo.processes import etpo_argv, free_port

__all__ = ["STACKS_AFTER", "ServiceProcess", "etpo_command", "free_port"]

#: Seconds after SIGTERM from which a process that has not exited counts as stuck (see :meth:`ServiceProcess.stop`).
STACKS_AFTER = 3.0


# One implementation of "a free port" and "run etpo with this interpreter", shared with the demo.
etpo_command = etpo_argv


class ServiceProcess:
    """A child process whose combined output is collected by a reader thread.

    Parameters
    ----------
    cmd : sequence of str
        The command line.
    name : str
        Used in failure messages.
    env : dict, optional
        Extra environment variables.
    """

    def __init__(self, cmd: Sequence[str], name: str, env: dict[str, str] | None = None) -> None:
        self.name = name
        self.cmd = list(cmd)
        self.lines: list[str] = []
        self._queue: queue.Queue[str | None] = queue.Queue()
        self.proc = subprocess.Popen(
            self.cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env={**os.environ, **(env or {})},
        )
        self._reader = threading.Thread(target=self._read, name=f"{name}-output", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            self._queue.put(line)
        self._queue.put(None)

    @property
    def output(self) -> str:
        return "\n".join(self.lines)

    def wait_for_line(self, pattern: str, timeout: float) -> re.Match[str]:
        """Wait until an output line matches ``pattern``; fail with the output so far if not."""
        regex = re.compile(pattern)
        for line in self.lines:
            if m := regex.search(line):
                return m
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self._queue.get(timeout=left)
            except queue.Empty:
                break
            if line is None:
                raise AssertionError(f"{self.name} exited ({self.proc.wait()}) before {pattern!r}:\n{self.output}")
            if m := regex.search(line):
                return m
        raise AssertionError(f"{self.name}: no line matching {pattern!r} within {timeout} s:\n{self.output}")

    def wait(self, timeout: float) -> int:
        """Wait for a normal exit; fail (after killing it) if it takes longer than ``timeout``."""
        try:
            rc = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"{self.name} did not finish within {timeout} s:\n{self.output}") from None
        self._reader.join(timeout=5)
        return rc

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM, then SIGKILL after ``timeout``; returns the exit code.

        A process still running :data:`STACKS_AFTER` seconds after the SIGTERM (a clean stop
        takes ~0.2 s; the services' guard ends a stuck one after 5 s) has its stacks added to
        :attr:`output`, so a failure shows where it was stuck.
        """
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=min(STACKS_AFTER, timeout))
            except subprocess.TimeoutExpired:
                self.lines.append(self.stacks())
                try:
                    self.proc.wait(timeout=max(0.0, timeout - STACKS_AFTER))
                except subprocess.TimeoutExpired:
                    self.kill()
        self._reader.join(timeout=5)
        return int(self.proc.returncode)

    def stacks(self) -> str:
        """The native and Python stacks of every thread of the (stuck) process, from py-spy when it
        is installed beside this interpreter, so a failure says where the process hung."""
        spy = shutil.which("py-spy", path=str(Path(sys.executable).parent)) or shutil.which("py-spy")
        if spy is None:
            return f"{self.name}: stuck (install py-spy for its stacks)"
        try:
            out = subprocess.run(
                [spy, "dump", "--native", "--pid", str(self.proc.pid)], capture_output=True, text=True, timeout=30
            )
        except (OSError, subprocess.TimeoutExpired) as exc:
            return f"{self.name}: stuck; py-spy failed: {exc}"
        return f"{self.name}: stuck; stacks by py-spy:\n{out.stdout}{out.stderr}"

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
