"""Clean shutdown on SIGINT and SIGTERM for the long-running services, and a guard that ends the
process when the clean path is stuck.

The first signal only sets a flag (:class:`StopFlag`): the service's main loop notices it,
writes its summary, undeclares its Zenoh entities and closes the session. A second signal means
the clean path is stuck; it is re-delivered with the default action, so the process ends.

That alone is not enough. Python runs a signal handler only when the main thread is back in the
interpreter loop; a main thread blocked inside native code (a Zenoh call waits on a Rust lock,
and zenoh-python keeps the signal pending until the call returns) never runs it, so neither the
flag nor the second signal has any effect, and before :class:`ShutdownGuard` such a process
ignored SIGTERM for good. The guard does not depend on the main thread: the C-level part of
Python's signal handling writes the signal number to a pipe (``signal.set_wakeup_fd``) whatever
the main thread does, and a daemon thread reading that pipe starts the grace period itself.
If the process is still alive ``grace`` seconds after the first SIGINT/SIGTERM (or after
:meth:`ShutdownGuard.arm`), or at a second signal, the guard writes one line to stderr naming
the shutdown phase and where the main thread is, and exits with :data:`EXIT_STUCK`.

While a guard is active, ``kill -USR2 PID`` writes the Python stack of every thread to stderr
(:mod:`faulthandler`, which runs in the signal handler itself, so it works on a stuck process);
the process goes on.
"""

from __future__ import annotations

import contextlib
import faulthandler
import os
import select
import signal
import sys
import threading
import time
from types import FrameType, TracebackType
from typing import Any

__all__ = ["DUMP_SIGNAL", "EXIT_STUCK", "ShutdownGuard", "StopFlag"]

_SIGNALS = (signal.SIGINT, signal.SIGTERM)
#: Exit code of a process the guard ended: the clean shutdown did not finish within the grace.
EXIT_STUCK = 3
#: ``kill -USR2 PID`` dumps the Python stacks of all threads of a guarded process to stderr.
DUMP_SIGNAL = signal.SIGUSR2
#: Written to the guard's pipe by :meth:`ShutdownGuard.arm` (no signal has number 0).
_ARM = 0
#: Innermost frames of the main thread named in the guard's line.
_FRAMES = 3


class StopFlag:
    """A flag set by SIGINT/SIGTERM (or :meth:`set`), usable as a context manager.

    Inside the ``with`` block the handlers are installed (main thread only); on exit the
    previous ones are restored.
    """

    def __init__(self) -> None:
        self._event = threading.Event()
        self._previous: dict[int, Any] = {}
        self.signal_name: str | None = None

    def __enter__(self) -> StopFlag:
        if threading.current_thread() is threading.main_thread():
            for sig in _SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self._event.is_set():
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        self.signal_name = signal.Signals(signum).name
        self._event.set()

    def set(self) -> None:
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the flag is set or ``timeout`` seconds pass; ``True`` if it is set."""
        return self._event.wait(timeout)


class ShutdownGuard:
    """Ends the process if it is still running ``grace`` seconds after SIGINT/SIGTERM or
    :meth:`arm`, or at a second signal, whatever its main thread is doing.

    A context manager (enter it in the main thread, before the :class:`StopFlag`): inside it,
    every SIGINT/SIGTERM that has a Python handler also reaches the guard's thread through
    ``signal.set_wakeup_fd``. The clean path stays first: the signal still sets the flag, and a
    service that finishes within the grace never notices the guard. Leaving the block disarms
    the guard and restores the previous wakeup fd.

    Parameters
    ----------
    what : str
        Names the process in the line written when the guard ends it, e.g. ``"etpo observer"``.
    grace : float
        Seconds the clean shutdown may take.
    code : int
        Exit code of a process the guard ends.

    Attributes
    ----------
    phase : str
        What the process is doing, named in the guard's line; the service updates it
        (``"running"``, ``"closing the Zenoh session"``, ...).
    """

    def __init__(self, what: str, grace: float = 5.0, code: int = EXIT_STUCK) -> None:
        self.what, self.grace, self.code = what, float(grace), int(code)
        self.phase = "running"
        self._pipe: tuple[int, int] | None = None
        self._previous_fd = -1
        self._thread: threading.Thread | None = None
        self._dumping = False
        self._backstop = False

    def __enter__(self) -> ShutdownGuard:
        r, w = os.pipe()
        os.set_blocking(w, False)  # required by set_wakeup_fd; a signal handler must never block
        self._pipe = (r, w)
        if threading.current_thread() is threading.main_thread():
            self._previous_fd = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
            with contextlib.suppress(ValueError, OSError, AttributeError):  # no usable stderr
                faulthandler.register(DUMP_SIGNAL, all_threads=True, chain=False)
                self._dumping = True
        self._thread = threading.Thread(target=self._watch, args=(r,), name="shutdown-guard", daemon=True)
        self._thread.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._pipe is None:
            return
        r, w = self._pipe
        if threading.current_thread() is threading.main_thread():
            signal.set_wakeup_fd(self._previous_fd)
        if self._dumping:
            faulthandler.unregister(DUMP_SIGNAL)
            self._dumping = False
        os.close(w)  # end of file: the thread returns
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if self._backstop:
            faulthandler.cancel_dump_traceback_later()
            self._backstop = False
        os.close(r)
        self._pipe = self._thread = None

    def arm(self, phase: str | None = None) -> None:
        """Start the grace period now (the service is shutting down without a signal)."""
        if phase is not None:
            self.phase = phase
        if self._pipe is not None:
            with contextlib.suppress(BlockingIOError):  # the pipe is full of signals: armed already
                os.write(self._pipe[1], bytes([_ARM]))

    def _watch(self, r: int) -> None:
        deadline: float | None = None
        reason = ""
        signals = 0  # real signals seen: only a second one means "stop now" (arm() is not a signal)
        poll = select.poll()
        poll.register(r, select.POLLIN)
        while True:
            timeout = None if deadline is None else max(0.0, deadline - time.monotonic()) * 1000.0
            if not poll.poll(timeout):
                self._expire(f"still running {self.grace:g} s after {reason}")
            try:
                data = os.read(r, 64)
            except OSError:
                return
            if not data:
                return
            if self._previous_fd >= 0:  # someone else's wakeup fd: they still get their signals
                with contextlib.suppress(OSError):
                    os.write(self._previous_fd, data)
            for number in data:
                if number != _ARM and number not in _SIGNALS:
                    continue
                name = "arm()" if number == _ARM else signal.Signals(number).name
                if number != _ARM:
                    signals += 1
                if deadline is None:
                    deadline, reason = time.monotonic() + self.grace, name
                    # If this thread cannot run at the deadline (the GIL held by a stuck native
                    # call), faulthandler's own C thread dumps every stack and exits 1 a second later.
                    with contextlib.suppress(ValueError, OSError, AttributeError):  # no usable stderr
                        faulthandler.dump_traceback_later(self.grace + 1.0, exit=True)
                        self._backstop = True
                elif number != _ARM and signals >= 2:
                    self._expire(f"{name} received again after {reason}")

    def _expire(self, why: str) -> None:
        line = f"{self.what}: {why} ({self.phase}; main thread at {_main_thread_at()}); exiting uncleanly\n"
        with contextlib.suppress(OSError, ValueError):
            # Never block here: a main thread stuck writing to a full stderr pipe must not keep us alive.
            fd = os.open("/proc/self/fd/2", os.O_WRONLY | os.O_NONBLOCK | os.O_APPEND)
            try:
                os.write(fd, line.encode(errors="replace"))
            finally:
                os.close(fd)
        os._exit(self.code)


def _main_thread_at() -> str:
    """The innermost frames of the main thread, ``file:line function``, innermost first."""
    frame = sys._current_frames().get(threading.main_thread().ident or -1)
    where = []
    while frame is not None and len(where) < _FRAMES:
        code = frame.f_code
        where.append(f"{os.path.basename(code.co_filename)}:{frame.f_lineno} {code.co_name}")
        frame = frame.f_back
    return " < ".join(where) or "unknown"
