"""Validation of the sample stream: per-reason counters and the sequence-number logic.

A message is rejected, counted under one reason and dropped; the observer never dies from one.
The decoder (:func:`etpo.shared.wire.decode_sample`) rejects what is malformed on its own
(:data:`etpo.shared.wire.WIRE_REASONS`); :class:`SampleStream` rejects what is malformed only
relative to what came before:

``duplicate``  a sequence number already applied or already waiting
``late``       a sequence number given up as lost (it arrived after its gap timed out)
``backwards``  plant time going back relative to a neighbouring sequence number
``session``    a session id that was replaced (or never announced and not starting at 0)
``horizon``    a time after the session's announced horizon
``key``        a key expression that names no plant (counted by the service)
``auth``       a message whose tag does not verify under the plant's stream key (counted by the plant)
``conflict``   a sequence number already received with other content, a sample after the announced
               last one, an END below what was received, or a START during a live session from a
               source that was not verified: an alarm, not a duplicate (the plant's guarantee is withdrawn)

Conflicts are told from duplicates by a fingerprint of each sample's payload, kept for the last
:data:`FINGERPRINTS` sequence numbers (a copy from the sensor's cache or a history query is the
same payload; a forged sample that took a number first is not the real one).

Sequence numbers make loss visible: a jump opens a *gap*; later samples wait in a buffer
until the missing ones arrive (Zenoh's recovery from the sensor's cache usually fills it) and
are then released in order. A gap still open after ``gap_timeout`` seconds is given up: the
missing numbers are counted as lost, the waiting samples are released, and the estimate is no
longer guaranteed for the rest of that sensor session. When Zenoh itself reports the samples
missing for good (its miss detection: they are no longer in the sensor's cache), the gap is
given up at once instead of after the timeout. Every gap is kept in a short log
(:class:`GapRecord`): when it opened and closed, which samples it covered, whether they came back.

A stream restored from a checkpoint remembers where it was: samples below that point, which
the sensor's cache sends again after a restart, are *replays* -- counted, not applied, and not
a rejection; so is the live copy of a sample the observer's history query already brought
(:meth:`SampleStream.has` says whether a reply is still needed).
"""

from __future__ import annotations

import bisect
import logging
import math
from array import array
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from etpo.shared.event_law import Event
from etpo.shared.wire import WIRE_REASONS, WireError

__all__ = [
    "AUTH",
    "BACKWARDS",
    "CONFLICT",
    "DUPLICATE",
    "FINGERPRINTS",
    "GAP_LOG_SIZE",
    "HORIZON",
    "KEY",
    "LATE",
    "REJECT_REASONS",
    "SESSION",
    "GapRecord",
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
AUTH = "auth"
CONFLICT = "conflict"

#: Every reason a sample can be rejected for, wire-level first.
REJECT_REASONS: tuple[str, ...] = (*WIRE_REASONS, SESSION, HORIZON, DUPLICATE, LATE, BACKWARDS, KEY, AUTH, CONFLICT)

#: Samples that may wait in a gap's buffer; beyond it the gap is given up at once, so a flood
#: of far-future sequence numbers cannot grow memory without bound.
MAX_PENDING = 10_000
#: Gaps kept in a stream's log (the oldest are dropped; the totals count them all).
GAP_LOG_SIZE = 64
#: Sequence numbers whose payload fingerprint a stream keeps (a ring: 16 bytes each).
FINGERPRINTS = 256


@dataclass
class GapRecord:
    """One gap in the sequence numbers of a session.

    Attributes
    ----------
    first : int
        First missing sequence number.
    missing : int
        Sequence numbers missing when the gap opened (at least 1; more may join while it is open).
    t_before : float
        Plant time of the last sample released before the gap (``-inf`` if none): the estimate
        published until the gap opened assumed that nothing happened after it.
    opened, closed : float
        Wall times the gap was noticed and closed (``nan`` while open).
    recovered : bool or None
        ``True`` if every missing sample arrived, ``False`` if some were given up, ``None`` while open.
    lost : int
        Sequence numbers given up when the gap closed.
    """

    first: int
    missing: int
    t_before: float
    opened: float
    closed: float = math.nan
    recovered: bool | None = None
    lost: int = 0

    @property
    def seconds(self) -> float:
        """Wall seconds the gap was open (``nan`` while open)."""
        return self.closed - self.opened

    def to_dict(self) -> dict[str, Any]:
        """JSON-able (non-finite times become ``None``), with ``seconds``; read by :meth:`from_dict`."""
        d = asdict(self)
        d["seconds"] = self.seconds
        return {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GapRecord:
        return cls(
            first=_int(d["first"]),
            missing=_int(d["missing"]),
            t_before=float("-inf") if d["t_before"] is None else float(d["t_before"]),
            opened=float(d["opened"]),
            closed=math.nan if d["closed"] is None else float(d["closed"]),
            recovered=None if d["recovered"] is None else bool(d["recovered"]),
            lost=_int(d["lost"]),
        )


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
            self._log.warning("rejected a sample (%s) on %s: %s [further %r rejections counted, not logged]",
                              reason, where, detail, reason)  # fmt: skip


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
    #: Highest sequence number the sensor said it had sent (progress replies): not final.
    known_last: int = -1
    _skipped: list[tuple[int, int]] = field(default_factory=list)
    #: Sequence numbers below this were applied before a restart (see :meth:`restore`).
    restored_below: int = 0
    replayed: int = 0
    #: Sequence numbers applied from a history query whose live copy may still come (not saved).
    recovered: set[int] = field(default_factory=set)
    gap_log: list[GapRecord] = field(default_factory=list)
    gap_seconds: float = 0.0
    zenoh_missed: int = 0
    _miss_reported: bool = False
    _lost_at_open: int = 0
    _restored_pending: set[int] = field(default_factory=set)
    #: Fingerprint ring (made on first use): slot ``seq % FINGERPRINTS`` holds ``(seq, hash)``.
    _print_seq: array | None = None
    _print_hash: array | None = None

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

    def _first_present(self) -> int | None:
        """The first sequence number after the gap: the first waiting, or one past a missing
        announced tail; ``None`` if nothing is missing."""
        if self._order:
            return self._order[0]
        return self._tail_target() + 1 if self._tail_missing() else None

    def _open_gap(self, now: float) -> None:
        if self.gap_since is None:
            self.gap_since = now
            self.gaps += 1
            first_present = self._first_present()
            first_present = self.next_seq + 1 if first_present is None else first_present
            self.gap_log.append(GapRecord(self.next_seq, first_present - self.next_seq, self.last_t, now))
            del self.gap_log[:-GAP_LOG_SIZE]
            self._lost_at_open = self.lost

    def _close_gap(self, now: float) -> None:
        if self.gap_since is not None:
            lost = self.lost - self._lost_at_open
            if self.gap_log:
                rec = self.gap_log[-1]
                rec.closed, rec.recovered, rec.lost = now, lost == 0, lost
            self.gap_seconds += now - self.gap_since
        self.gap_since = None

    def _drain(self, out: list[Event], now: float) -> None:
        while self.next_seq in self.pending:
            ev = self.pending.pop(self.next_seq)
            del self._order[0]
            out.append(ev)
            self.last_t = ev.t
            self.next_seq += 1
        if not self.pending and not self._tail_missing():
            self._close_gap(now)

    def has(self, seq: int) -> bool:
        """Whether sample ``seq`` was applied, given up, or is waiting (a history reply of it is not needed)."""
        return seq < self.next_seq or seq in self.pending

    def advance(self, count: int, t_last: float, prints: list[int] | None = None) -> None:
        """``count`` in-order samples, the last at ``t_last``, were applied without :meth:`offer`
        (the batched fast path; only when no gap is open and nothing is pending); ``prints`` are
        the fingerprints of their payloads, in order (the last :data:`FINGERPRINTS` are kept)."""
        if self.pending or self.gap_open:
            raise RuntimeError("advance with a gap open or samples pending")
        if prints:
            first = self.next_seq + int(count) - len(prints)
            for j in range(max(0, len(prints) - FINGERPRINTS), len(prints)):
                self._remember(first + j, prints[j])
        self.next_seq += int(count)
        self.last_t = float(t_last)

    def _remember(self, seq: int, fingerprint: int) -> None:
        if self._print_seq is None:
            self._print_seq = array("q", [-1]) * FINGERPRINTS
            self._print_hash = array("q", [0]) * FINGERPRINTS
        i = seq % FINGERPRINTS
        self._print_seq[i] = seq
        self._print_hash[i] = fingerprint  # type: ignore[index]

    def conflicts(self, seq: int, fingerprint: int) -> bool:
        """Sample ``seq``, which the stream :meth:`has`, was received with another payload than the one
        fingerprinted ``fingerprint`` (a history reply that contradicts the stream)."""
        return self.has(seq) and self._differs(seq, fingerprint)

    def _differs(self, seq: int, fingerprint: int | None) -> bool:
        """Sample ``seq`` was received before with another payload (``False`` if it cannot be told)."""
        if fingerprint is None or self._print_seq is None:
            return False
        i = seq % FINGERPRINTS
        return self._print_seq[i] == seq and self._print_hash[i] != fingerprint  # type: ignore[index]

    @property
    def highest(self) -> int:
        """The highest sequence number received (applied or waiting), ``-1`` if none."""
        return max(self.next_seq - 1, self._order[-1] if self._order else -1)

    def offer(self, ev: Event, now: float, fingerprint: int | None = None) -> list[Event]:
        """Take one decoded sample; return the samples now released in order (maybe none).

        ``fingerprint`` (a hash of its payload) tells a copy of a received sample from another
        sample with the same number (a conflict).

        Raises
        ------
        StreamError
            For a duplicate, a conflict, a late (given-up) sample or one whose time is out of order.
        """
        if self._differs(ev.seq, fingerprint) and (ev.seq < self.next_seq or ev.seq in self.pending):
            raise StreamError(CONFLICT, f"seq {ev.seq} was received before with other content")
        if ev.seq in self.recovered and self.has(ev.seq):  # the live copy of a history reply
            self.recovered.discard(ev.seq)
            self.replayed += 1
            return []
        if ev.seq < self.next_seq:
            if self._was_skipped(ev.seq):
                raise StreamError(LATE, f"seq {ev.seq} was given up as lost before it arrived")
            if ev.seq < self.restored_below or ev.seq in self._restored_pending:
                # The sensor's cache sending again what the checkpoint holds.
                self._restored_pending.discard(ev.seq)
                self.replayed += 1
                return []
            raise StreamError(DUPLICATE, f"seq {ev.seq} < next expected {self.next_seq}")
        if ev.seq in self.pending:
            if ev.seq in self._restored_pending:
                self._restored_pending.discard(ev.seq)
                self.replayed += 1
                return []
            raise StreamError(DUPLICATE, f"seq {ev.seq} is already waiting in the gap buffer")
        if self.expected_last is not None and ev.seq > self.expected_last:
            raise StreamError(
                CONFLICT, f"seq {ev.seq} comes after the session's announced last sample {self.expected_last}"
            )
        self._check_order(ev)
        if fingerprint is not None:
            self._remember(ev.seq, fingerprint)
        self.pending[ev.seq] = ev
        bisect.insort(self._order, ev.seq)
        out: list[Event] = []
        if ev.seq == self.next_seq:
            self._drain(out, now)
        else:
            self._open_gap(now)
            if len(self.pending) > MAX_PENDING or self._miss_reported:
                out.extend(self.give_up(now, force=True))
        return out

    def expect_last(self, last_seq: int, now: float) -> list[Event]:
        """The sensor announced its final sequence number; a missing tail opens a gap.

        Returns the samples released if Zenoh already reported the tail lost (usually none).
        """
        self.expected_last = last_seq
        if self.next_seq <= last_seq:
            self._open_gap(now)
            if self._miss_reported:
                return self.give_up(now, force=True)
        return []

    def expect_at_least(self, last_seq: int, now: float) -> list[Event]:
        """The sensor says it has sent up to ``last_seq`` so far (a progress reply): samples up to
        there that have not arrived are missing, and open a gap until they are recovered.

        Returns the samples released if Zenoh already reported them lost (usually none).
        """
        self.known_last = max(self.known_last, last_seq)
        if self.next_seq <= last_seq:
            self._open_gap(now)
            if self._miss_reported:
                return self.give_up(now, force=True)
        return []

    def _tail_target(self) -> int:
        return self.known_last if self.expected_last is None else max(self.expected_last, self.known_last)

    def _tail_missing(self) -> bool:
        """Samples the sensor said it sent, after the last one that arrived, are still missing."""
        return self.next_seq <= self._tail_target()

    def zenoh_miss(self, count: int, now: float) -> list[Event]:
        """Zenoh reports ``count`` samples of this stream lost for good: give the gap up now.

        If the jump has not been seen yet (the report can come first), the next gap is given
        up as soon as it opens. Returns the samples released.
        """
        self.zenoh_missed += count
        self._miss_reported = True
        return self.give_up(now, force=True) if self.gap_open else []

    def give_up(self, now: float, *, force: bool = False) -> list[Event]:
        """After ``gap_timeout`` (or ``force``), declare the missing samples lost; return those released."""
        if self.gap_since is None or (not force and now - self.gap_since < self.gap_timeout):
            return []
        out: list[Event] = []
        while (first := self._first_present()) is not None:
            if first > self.next_seq:
                self._skipped.append((self.next_seq, first))
                self.lost += first - self.next_seq
                self.next_seq = first
            self._drain(out, now)
        self._close_gap(now)
        self._miss_reported = False
        return out

    # -- checkpoints --------------------------------------------------------------------------
    def snapshot(self) -> dict[str, Any]:
        """The stream as JSON-able data (waiting samples included); see :meth:`restore`."""
        return {
            "gap_timeout": self.gap_timeout,
            "next_seq": self.next_seq,
            "last_t": self.last_t if math.isfinite(self.last_t) else None,
            "lost": self.lost,
            "gaps": self.gaps,
            "expected_last": self.expected_last,
            "known_last": self.known_last,
            "skipped": [list(r) for r in self._skipped],
            "pending": [[e.seq, e.t, [float(v) for v in e.y], e.reason, e.output] for e in self.pending.values()],
            "gap_seconds": self.gap_seconds,
            "gap_log": [r.to_dict() for r in self.gap_log],
            "replayed": self.replayed,
            "zenoh_missed": self.zenoh_missed,
        }

    @classmethod
    def restore(cls, data: dict[str, Any], now: float) -> SampleStream:
        """The stream of :meth:`snapshot`; an open gap's timer restarts at ``now``.

        Raises
        ------
        KeyError, TypeError, ValueError
            If ``data`` is not what :meth:`snapshot` writes (the caller reports it).
        """
        s = cls(float(data["gap_timeout"]))
        s.next_seq = s.restored_below = _int(data["next_seq"])
        s.last_t = float("-inf") if data["last_t"] is None else float(data["last_t"])
        s.lost, s.gaps = _int(data["lost"]), _int(data["gaps"])
        s.expected_last = None if data["expected_last"] is None else _int(data["expected_last"])
        s._skipped = [(_int(a), _int(b)) for a, b in data["skipped"]]
        for seq, t, y, reason, output in data["pending"]:
            ev = Event(_int(seq), float(t), np.array(y, dtype=float), _int(reason), _int(output))
            s.pending[ev.seq] = ev
        s._order = sorted(s.pending)
        s._restored_pending = set(s.pending)
        s.gap_seconds = float(data["gap_seconds"])
        s.gap_log = [GapRecord.from_dict(r) for r in data["gap_log"]]
        s.replayed, s.zenoh_missed = _int(data["replayed"]), _int(data["zenoh_missed"])
        s.known_last = _int(data["known_last"])
        if s.pending or s._tail_missing():
            s.gap_since = now
            s._lost_at_open = s.lost
            if s.gap_log and s.gap_log[-1].recovered is None:
                s.gap_log[-1].opened = now
        return s


def _int(v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise TypeError(f"expected an integer, got {v!r}")
    return v
