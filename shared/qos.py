"""The Zenoh quality of service of etpo's sample and status streams, in one place.

The sensor declares its publishers and the observer its subscribers with these settings, and so
do the benchmarks that stand in for either (``etpo.benchmarks.feed``, ``etpo.benchmarks.echo``),
so that what is measured is what runs:

- publishers: ``AdvancedPublisher`` with congestion control BLOCK (nothing dropped under a slow
  subscriber), reliable, a cache (late joiners and recovery) and miss detection with sporadic
  heartbeats (it numbers the samples -- HLC timestamps would add ~24 bytes per message -- and
  lets a subscriber recover a lost last sample), and publisher detection;
- subscribers: ``AdvancedSubscriber`` with history (``detect_late_publishers``: a late or
  restarted observer gets the cache) and recovery by heartbeat.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import zenoh
from zenoh import ext

__all__ = ["HEARTBEAT_PERIOD", "stream_publisher", "stream_subscriber"]

#: Seconds between the sporadic heartbeats of a sensor's publishers (miss detection).
HEARTBEAT_PERIOD = 0.5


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


def stream_subscriber(session: zenoh.Session, key: str, callback: Callable[[zenoh.Sample], None]) -> Any:
    """An observer-side AdvancedSubscriber on ``key`` (undeclare it before closing the session)."""
    return ext.declare_advanced_subscriber(
        session,
        key,
        callback,
        history=ext.HistoryConfig(detect_late_publishers=True),
        recovery=ext.RecoveryConfig(heartbeat=True),
    )
