"""An observer service without a network: what it asks of a Zenoh session and of a sample.

The observer's per-sample work is measured (``etpo bench latency``) and tested against the
reference path (``tests/test_batch.py``, ``tests/test_observer_timers.py``) in one process:
the service is built on a :class:`RecordingSession`, whose estimate publishers keep what they
would send, its callbacks are handed :class:`CallbackSample` objects, and its main loop's turn
(``ObserverService._step``) drains a :class:`RecordingChannel` in place of the sample channel.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import zenoh

__all__ = ["CallbackSample", "RecordingChannel", "RecordingPublisher", "RecordingSession"]


@dataclass
class RecordingPublisher:
    """Keeps every payload put; with ``stamps``, also the ``time.perf_counter_ns()`` of each put."""

    sent: list[bytes]
    stamps: list[int] | None = None

    def put(self, payload: bytes) -> None:
        if self.stamps is not None:
            self.stamps.append(time.perf_counter_ns())
        self.sent.append(bytes(payload))

    def undeclare(self) -> None:
        pass


class _NoReplies:
    """The reply channel of a query that is over with no reply (``try_recv`` raises as Zenoh's does)."""

    def try_recv(self) -> None:
        raise zenoh.ZError("channel is empty and closed")


@dataclass
class RecordingSession:
    """What the observer service asks of a Zenoh session outside its ``run``: estimate publishers,
    route anchors (subscriptions nothing is delivered to here) and queries (history, progress),
    which no one answers here.

    ``sent`` maps each key to the payloads put on it; ``stamps`` (if given) collects the put
    times of every publisher; ``subscribed`` and ``queries`` the keys and selectors asked.
    """

    sent: dict[str, list[bytes]] = field(default_factory=dict)
    stamps: list[int] | None = None
    subscribed: list[str] = field(default_factory=list)
    queries: list[str] = field(default_factory=list)

    def declare_subscriber(self, key: str, handler: Any, **_: Any) -> RecordingPublisher:
        self.subscribed.append(key)
        return RecordingPublisher([])  # only its ``undeclare`` is used

    def declare_publisher(self, key: str, **_: Any) -> RecordingPublisher:
        return RecordingPublisher(self.sent.setdefault(key, []), self.stamps)

    def get(self, selector: str, handler: Any, **_: Any) -> _NoReplies:
        """A query nobody answers: its reply channel is over at once."""
        self.queries.append(selector)
        return _NoReplies()

    def put(self, key: str, payload: bytes, **_: Any) -> None:
        """A plant not yet vouched for gets no publisher: its estimates are put on the session."""
        self.sent.setdefault(str(key), []).append(bytes(payload))


@dataclass
class CallbackSample:
    """The fields of a ``zenoh.Sample`` the observer's callbacks and main loop read (an
    ``attachment`` is one too: it has ``to_bytes``)."""

    key_expr: str
    data: bytes
    source_info: Any = None
    attachment: Any = None

    @property
    def payload(self) -> CallbackSample:
        return self

    def to_bytes(self) -> bytes:
        return self.data


class RecordingChannel:
    """A stand-in for the observer's sample channel, which is also its wake publisher.

    ``attach(service)`` makes the service's callbacks put their wakes here (behind the samples
    already in it, as Zenoh's session-local delivery does); :meth:`sample` is a sample arriving.
    """

    def __init__(self) -> None:
        self.items: deque[CallbackSample] = deque()

    def attach(self, service: Any) -> RecordingChannel:
        service._wake = self
        return self

    def sample(self, key: str, payload: bytes) -> None:
        self.items.append(CallbackSample(key, payload))

    def put(self, payload: bytes, attachment: bytes | None = None) -> None:
        """The wake publisher's ``put``."""
        self.items.append(CallbackSample("", bytes(payload), attachment=CallbackSample("", attachment or b"")))

    def try_recv(self) -> CallbackSample | None:
        return self.items.popleft() if self.items else None

    def undeclare(self) -> None:
        pass
