"""The Zenoh quality of service of etpo's sample and status streams, in one place.

The sensor declares its publishers and the observer its subscribers with these settings, and so
do the benchmarks that stand in for either (``etpo.benchmarks.feed``, ``etpo.benchmarks.echo``),
so that what is measured is what runs:

- publishers: ``AdvancedPublisher`` with congestion control BLOCK (nothing dropped under a slow
  subscriber), reliable, a cache (late joiners and recovery) and miss detection with sporadic
  heartbeats (it numbers the samples -- HLC timestamps would add ~24 bytes per message -- and
  lets a subscriber recover a lost last sample), and publisher detection;
- subscribers: ``AdvancedSubscriber`` with history (a late or restarted observer gets the cache)
  and recovery by heartbeat. Not ``detect_late_publishers``, whose cost is per sample (about
  100 us in a bare receiver at 1,000 publishers, docs/benchmarks.md): instead the observer
  queries one plant's sample cache (:func:`query_history`, replies into a channel its main loop
  drains) when the plant has a new session or gap;
- the observer's estimate publisher: a plain publisher, reliable, congestion control DROP (an
  estimate is superseded by the next one; a slow consumer must not stall the observer);
- for an observer of a pattern, a route anchor per plant (:func:`route_anchor`);
- the observer's wakes into its own sample channel: a session-local publisher (:func:`wake_publisher`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import zenoh
from zenoh import ext

__all__ = [
    "HEARTBEAT_PERIOD",
    "HISTORY_REPLIES",
    "HISTORY_TIMEOUT",
    "estimate_publisher",
    "query_history",
    "route_anchor",
    "stream_publisher",
    "stream_subscriber",
    "wake_key",
    "wake_publisher",
]

#: Seconds between the sporadic heartbeats of a sensor's publishers (miss detection).
HEARTBEAT_PERIOD = 0.5
#: Seconds a history query waits for the caches' replies.
HISTORY_TIMEOUT = 5.0
#: Replies a history query's channel holds before the caches' replies wait (the main loop drains it).
HISTORY_REPLIES = 4096


def stream_publisher(session: zenoh.Session, key: str, *, cache: int) -> Any:
    """A sensor-side AdvancedPublisher on ``key`` keeping the last ``cache`` messages."""
    return ext.declare_advanced_publisher(
        session,
        key,
        cache=ext.CacheConfig(max_samples=cache),
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
        sample_miss_detection=ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=HEARTBEAT_PERIOD),
        publisher_detection=True,
    )


def stream_subscriber(session: zenoh.Session, key: str, handler: Callable[[zenoh.Sample], None] | Any) -> Any:
    """An observer-side AdvancedSubscriber on ``key`` delivering to ``handler`` (a callback, or a
    channel such as ``zenoh.handlers.FifoChannel(n)``); undeclare it before closing the session."""
    return ext.declare_advanced_subscriber(
        session,
        key,
        handler,
        history=ext.HistoryConfig(),
        recovery=ext.RecoveryConfig(heartbeat=True),
    )


def estimate_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """An observer-side publisher of estimates on ``key``."""
    return session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.DROP, reliability=zenoh.Reliability.RELIABLE
    )


def query_history(session: zenoh.Session, key: str) -> Any:
    """Ask every AdvancedPublisher cache on ``key`` for what it holds; returns at once with the
    replies' channel (Rust-side, :data:`HISTORY_REPLIES` deep: no Python runs on Zenoh's threads
    for a reply). Its ``try_recv`` gives a reply, ``None`` while the query is open and nothing
    is waiting, and raises ``zenoh.ZError`` once the query is over and every reply was taken.

    A cache answers on ``<key>/@adv/...`` with replies on ``key`` (carrying their source info), so
    the query accepts replies on any key, from every cache, unconsolidated. A full channel makes
    the caches' replies wait: a cache in another session waits for the main loop to drain it, but
    one held by ``session`` itself answers inside this call, which then blocks for good beyond
    :data:`HISTORY_REPLIES` samples (no etpo service shares its session with a sensor's cache).
    """
    return session.get(
        f"{key}/@adv/**",
        zenoh.handlers.FifoChannel(HISTORY_REPLIES),
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        accept_replies=zenoh.ReplyKeyExpr.ANY,
        timeout=HISTORY_TIMEOUT,
    )


def route_anchor(session: zenoh.Session, key: str) -> zenoh.Subscriber:
    """A subscription of one exact key that keeps nothing (a ring of one, never read, no Python).

    Zenoh 1.10 caches the route of incoming data only on a resource that a subscription of the
    session declares. A sample that only a pattern subscription matches has its route computed
    again on every message, against every resource of the session (each plant's estimate
    publisher and liveliness tokens): at 1,000 plants that was most of an observer's CPU
    (docs/benchmarks.md). Declared once per plant, this makes the route cached. Undeclare it
    before closing the session.
    """
    return session.declare_subscriber(key, zenoh.handlers.RingChannel(1))


def wake_key(pattern: str) -> str:
    """A key that the key expression ``pattern`` matches (``*`` and ``**`` -> ``_``, ``$*`` -> nothing).

    Raises
    ------
    ValueError
        No such key was found for ``pattern``.
    """
    key = "/".join("_" if c in ("*", "**") else c.replace("$*", "") or "_" for c in pattern.split("/"))
    if not zenoh.KeyExpr(pattern).includes(zenoh.KeyExpr(key)):
        raise ValueError(f"no wake key for {pattern!r}")
    return key


def wake_publisher(session: zenoh.Session, pattern: str) -> zenoh.Publisher:
    """A publisher on :func:`wake_key` of ``pattern`` whose puts only this session's subscribers get.

    The observer puts on it to wake its main loop blocked in the ``recv`` of the sample channel of
    its subscription on ``pattern``: Zenoh delivers a session-local put into that channel during
    the ``put``, behind every sample already in it, and never sends it to the network. Undeclare
    it before closing the session.
    """
    return session.declare_publisher(wake_key(pattern), allowed_destination=zenoh.Locality.SESSION_LOCAL)
