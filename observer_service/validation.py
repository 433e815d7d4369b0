"""Validation of the sample stream: per-reason counters and the sequence-number logic.

A message is rejected, counted under one reason and dropped; the observer never dies from one.
The decoder (:func:`shared.wire.decode_sample`) rejects what is malformed on its own
(:data:`shared.wire.WIRE_REASONS`); :class:`SampleStream` rejects what is malformed only
relative to what came before:

``duplicate``  a sequence number already applied or already waiting
``late``       a sequence number given up as lost (it arrived after its gap timed out)
``backwards``  plant time going back relative to a neighbouring sequence number
``session``    a session id that was replaced (or never announced and not starting at 0)
``horizon``    a time after the session's announced horizon
``key``        a key expression that names no plant (counted by the service)

Sequence numbers make loss visible: a jump opens a *gap*; later samples wait in a buffer
until the missing ones arrive (Zenoh's recovery from the sensor's cache usually fills it) and
are then released in order. A gap still open after ``gap_timeout`` seconds is given up: the
missing numbers are counted as lost, the waiting samples are released, and the estimate is no
longer guaranteed for the rest of that sensor session.
"""

from __future__ import annotations

import bisect
import logging
from dataclasses import dataclass, field

from shared.event_law import Event
from shared.wire import WIRE_REASONS, WireError

__all__ = [
    "BACKWARDS",
    "DUPLICATE",
    "HORIZON",
    "KEY",
    "LATE",
    "REJECT_REASONS",
    "SESSION",
    "RejectLog",
    "SampleStream",
    "StreamError",
]

DUPLICATE = "duplicate"
LATE = "late"
BACKWARDS = "backwards"
SESSION = "session"
HORIZON = "horizon"
KEY = "key"

#: Every reason a sample can be rejected for, wire-level first.
REJECT_REASONS: tuple[str, ...] = (*WIRE_REASONS, SESSION, HORIZON, DUPLICATE, LATE, BACKWARDS, KEY)

#: Samples that may wait in a gap's buffer; beyond it the gap is given up at once, so a flood
#: of far-future sequence numbers cannot grow memory without bound.
MAX_PENDING = 10_000


class StreamError(WireError):
    """A sample refused by :class:`SampleStream` (``reason``: one of the stream reasons above)."""


class RejectLog:
    """Logs the first rejection of each reason (one line), counts all of them silently."""

    def __init__(self, logger: logging.Logger) -> None:
        self._log = logger
        self._seen: set[str] = set()

    def note(self, reason: str, where: str, detail: str) -> None:
        if reason not in self._seen:
            self._seen.add(reason)
            self._log.warning(
                "rejected a sample (%s) on %s: %s [further %r rejections counted, not logged]",
                reason,
                where,
                detail,
                reason,
            )


@dataclass
class SampleStream:
    """The ordered stream of one sensor session's samples.

    Attributes
    ----------
    gap_timeout : float
        Wall seconds a gap may stay open before the missing samples are declared lost.
    next_seq : int
        The sequence number the observer needs next.
    lost : int
        Sequence numbers given up so far.
    gaps : int
        Gaps opened so far (recovered or not).
    """

    gap_timeout: float
    next_seq: int = 0
    last_t: float = float("-inf")
    lost: int = 0
    gaps: int = 0
    pending: dict[int, Event] = field(default_factory=dict)
    _order: list[int] = field(default_factory=list)  # sorted keys of `pending`
    gap_since: float | None = None
    expected_last: int | None = None
    _skipped: list[tuple[int, int]] = field(default_factory=list)

    @property
    def gap_open(self) -> bool:
        return self.gap_since is not None

    @property
    def complete(self) -> bool:
        """Every sample up to the announced last one has been released."""
        return self.expected_last is not None and self.next_seq > self.expected_last and not self.pending

    def _was_skipped(self, seq: int) -> bool:
        i = bisect.bisect_right(self._skipped, (seq, float("inf"))) - 1
        return i >= 0 and self._skipped[i][0] <= seq < self._skipped[i][1]

    def _check_order(self, ev: Event) -> None:
        i = bisect.bisect_left(self._order, ev.seq)
        t_before = self.pending[self._order[i - 1]].t if i > 0 else self.last_t
        t_after = self.pending[self._order[i]].t if i < len(self._order) else float("inf")
        if not t_before <= ev.t <= t_after:
            raise StreamError(BACKWARDS, f"seq {ev.seq} at t = {ev.t:.9g} s is out of order with its neighbours")

    def _open_gap(self, now: float) -> None:
        if self.gap_since is None:
            self.gap_since = now
            self.gaps += 1

    def _drain(self, out: list[Event]) -> None:
        while self.next_seq in self.pending:
            ev = self.pending.pop(self.next_seq)
            del self._order[0]
            out.append(ev)
            self.last_t = ev.t
            self.next_seq += 1
        tail_missing = self.expected_last is not None and self.next_seq <= self.expected_last
        if not self.pending and not tail_missing:
            self.gap_since = None

    def offer(self, ev: Event, now: float) -> list[Event]:
        """Take one decoded sample; return the samples now released in order (maybe none).

        Raises
        ------
        StreamError
            For a duplicate, a late (given-up) sample or one whose time is out of order.
        """
        if ev.seq < self.next_seq:
            reason = LATE if self._was_skipped(ev.seq) else DUPLICATE
            raise StreamError(reason, f"seq {ev.seq} < next expected {self.next_seq}")
        if ev.seq in self.pending:
            raise StreamError(DUPLICATE, f"seq {ev.seq} is already waiting in the gap buffer")
        if self.expected_last is not None and ev.seq > self.expected_last:
            raise StreamError(
                SESSION, f"seq {ev.seq} comes after the session's announced last sample {self.expected_last}"
            )
        self._check_order(ev)
        self.pending[ev.seq] = ev
        bisect.insort(self._order, ev.seq)
        out: list[Event] = []
        if ev.seq == self.next_seq:
            self._drain(out)
        else:
            self._open_gap(now)
            if len(self.pending) > MAX_PENDING:
                out.extend(self.give_up(now, force=True))
        return out

    def expect_last(self, last_seq: int, now: float) -> None:
        """The sensor announced its final sequence number; a missing tail opens a gap."""
        self.expected_last = last_seq
        if self.next_seq <= last_seq:
            self._open_gap(now)

    def give_up(self, now: float, *, force: bool = False) -> list[Event]:
        """After ``gap_timeout`` (or ``force``), declare the missing samples lost; return those released."""
        if self.gap_since is None or (not force and now - self.gap_since < self.gap_timeout):
            return []
        out: list[Event] = []
        while True:
            if self.pending:
                first = self._order[0]
            elif self.expected_last is not None and self.next_seq <= self.expected_last:
                first = self.expected_last + 1
            else:
                break
            if first > self.next_seq:
                self._skipped.append((self.next_seq, first))
                self.lost += first - self.next_seq
                self.next_seq = first
            self._drain(out)
        self.gap_since = None
        return out
