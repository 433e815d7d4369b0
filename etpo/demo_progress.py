"""What ``etpo demo`` shows while it runs: a progress line and the children's warnings (pure, no I/O).

The progress numbers come from the observer's estimates, which the demo already subscribes to:
an estimate carries the plant time ``t`` and the sequence number of the last sample the
observer applied, so ``seq + 1`` samples have arrived. On a terminal the line is redrawn in
place about once a second; into a pipe or file a plain line is written every few seconds.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from etpo.shared.wire import EstimateMessage

__all__ = ["PLAIN_INTERVAL", "TTY_INTERVAL", "Progress", "is_warning"]

#: Seconds between redraws of the progress line on a terminal.
TTY_INTERVAL = 1.0
#: Seconds between progress lines when stderr is not a terminal.
PLAIN_INTERVAL = 3.0

#: A child's line worth showing at once: the services' ``etpo ROLE: warning: ...`` and
#: ``error:`` lines, telemetry's ``telemetry degraded: ...`` and Python tracebacks ...
_WARNING = re.compile(
    r"^etpo [\w-]+: (warning|error)\b|\btelemetry degraded\b|^Traceback \(most recent call last\)", re.IGNORECASE
)
#: ... and Rust log lines (rerun, zenoh) at WARN or ERROR: capitals only, not the words in a sentence.
_RUST_LEVEL = re.compile(r"\b(WARN|ERROR)\b")


def is_warning(line: str) -> bool:
    """Whether a line a child wrote is a warning or an error (shown on the terminal as it happens)."""
    return _WARNING.search(line) is not None or _RUST_LEVEL.search(line) is not None


@dataclass
class Progress:
    """The run's progress as the estimates tell it, and when to show it next.

    Parameters
    ----------
    horizon : float
        Plant-time horizon of the run.
    tty : bool
        Whether the line is redrawn in place (``\\r``) or written as plain lines.
    """

    horizon: float
    tty: bool
    t: float = 0.0
    samples: int = 0
    status: str = "waiting"
    estimates: int = 0
    _next: float = -math.inf
    _width: int = 0
    _shown: tuple[float, int, str] | None = None

    @property
    def interval(self) -> float:
        return TTY_INTERVAL if self.tty else PLAIN_INTERVAL

    def update(self, msg: EstimateMessage) -> None:
        """Take in one estimate (any order: time and sample count only move forward)."""
        self.estimates += 1
        if msg.t >= self.t:
            self.t = float(msg.t)
            self.status = msg.status.label
        self.samples = max(self.samples, int(msg.seq) + 1)

    def line(self, wall: float) -> str:
        """``plant t = 4.2 / 10 s (42 %), 11 samples received, status guaranteed, 4.3 s wall``."""
        pct = 100.0 * self.t / self.horizon if self.horizon > 0 else 100.0
        return (
            f"etpo demo: plant t = {self.t:.4g} / {self.horizon:g} s ({pct:.0f} %), "
            f"{self.samples} samples received, status {self.status}, {wall:.1f} s wall"
        )

    def _state(self) -> tuple[float, int, str]:
        return (self.t, self.samples, self.status)

    def due(self, now: float, *, final: bool = False) -> bool:
        """Whether a line is due at monotonic time ``now`` (then the next one is an interval later).

        ``final``: the run is over; a line is due if it would say something the last one did not.
        """
        if final:
            return self._state() != self._shown
        if now < self._next:
            return False
        self._next = now + self.interval
        return True

    def render(self, wall: float) -> str:
        """The text to write: on a terminal ``\\r`` + the line padded over the previous one, else a line."""
        text = self.line(wall)
        self._shown = self._state()
        if not self.tty:
            return text + "\n"
        pad = max(0, self._width - len(text))
        self._width = len(text)
        return "\r" + text + " " * pad

    def clear(self) -> str:
        """What ends the in-place line before other output (a newline on a terminal, else nothing)."""
        if self.tty and self._width:
            self._width = 0
            return "\n"
        return ""
