"""The sensor service: run the plant and its sampling policy, publish each transmission.

One :class:`SensorRun` publishes one plant on an open Zenoh session:

1. declares the sample publisher (``zenoh.ext`` AdvancedPublisher, reliable, congestion
   control BLOCK so nothing is dropped silently, a cache of the session's samples for
   observers that join late, sporadic heartbeats so a lost *last* sample is detected), the
   status publisher (cache of 1) and the liveliness token;
2. publishes START, then each :class:`~shared.event_law.Event` of the
   :class:`~shared.sensor_core.SampleSource` when its plant time is due on the wall clock
   (``wall = start + t / speed``; ``speed = 0`` publishes as fast as the link takes them);
3. publishes END once plant time reaches the horizon (STOP if interrupted), keeps serving its
   cache for ``linger`` seconds, then undeclares everything.

The transmissions are computed in plant time by the SampleSource alone, so what is sent does
not depend on the speed; only when it is sent does.
"""

from __future__ import annotations

import logging
import math
import queue
import secrets
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import zenoh
from zenoh import ext

from design_tool.simulation import bracket_guarantee
from shared.design_file import Design
from shared.event_law import REASON_NAMES, Event, band
from shared.keys import PlantKeys
from shared.sensor_core import SampleSource
from shared.shutdown import StopFlag
from shared.telemetry import NullTelemetry, Telemetry
from shared.wire import SensorState, SensorStatus, encode_sample, encode_sensor_status

__all__ = ["HEARTBEAT_PERIOD", "Lookahead", "SensorRun", "SensorSummary", "periodic_count"]

log = logging.getLogger("etpo.sensor")

#: Sporadic heartbeat of the sample publisher [s]: sent only when a sample went out in the last
#: period, so a silent event-based sensor costs no heartbeat traffic.
HEARTBEAT_PERIOD = 0.5
#: Events computed ahead of their publication time, and how long the sensor waits at start for
#: the lookahead to fill (so the first events are not late at high speeds).
_LOOKAHEAD = 256
_PRIME_SECONDS = 1.0
#: Wall seconds between the last status message and undeclaring everything.
_DRAIN_SECONDS = 0.2
#: Finest step of the truth trace sent to telemetry [s]; coarser for very long horizons.
_TRUTH_STEP = 1e-3
_TRUTH_MAX_POINTS = 500_000


def periodic_count(horizon: float, period: float, t: float | None = None) -> int:
    """Samples a periodic sensor sends in ``[0, t]`` (default the horizon): at ``0, P, 2P, ...``."""
    end = horizon if t is None else min(t, horizon)
    return math.floor(end / period + 1e-9) + 1


@dataclass
class SensorSummary:
    """What one sensor session sent (written as JSON by ``--summary``)."""

    plant_id: str
    design_id: str
    session: int
    policy: str
    horizon: float
    speed: float
    period: float
    certified: bool
    samples_sent: int = 0
    payload_bytes: int = 0
    status_messages: int = 0
    status_bytes: int = 0
    last_seq: int = -1
    last_t: float = 0.0
    periodic_equivalent: int = 0
    by_reason: dict[str, int] = field(default_factory=dict)
    final_state: list[float] = field(default_factory=list)
    ended: str = "running"
    max_lag_s: float = 0.0
    wall_seconds: float = 0.0
    not_certified_because: list[str] = field(default_factory=list)

    @property
    def saving_percent(self) -> float:
        return 100.0 * (1.0 - self.samples_sent / self.periodic_equivalent) if self.periodic_equivalent else 0.0

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["role"] = "sensor"
        d["saving_percent"] = self.saving_percent
        d["bytes_per_sample"] = self.payload_bytes / self.samples_sent if self.samples_sent else 0.0
        return d

    def report(self) -> str:
        """A few lines for the terminal."""
        per = self.payload_bytes / self.samples_sent if self.samples_sent else 0.0
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(self.by_reason.items()))
        return "\n".join(
            [
                f"sensor {self.plant_id}: session {self.session:08x} {self.ended} at t = {self.last_t:g} s "
                f"(horizon {self.horizon:g} s, policy {self.policy}, speed {self.speed:g})",
                f"  samples sent         {self.samples_sent} ({reasons})",
                f"  payload bytes        {self.payload_bytes} ({per:.1f} per sample)",
                f"  periodic equivalent  {self.periodic_equivalent} (one every {self.period:g} s)",
                f"  saving               {self.saving_percent:.1f} %",
            ]
        )


class Lookahead:
    """Iterate ``events`` computed by a background thread, up to ``depth`` ahead of the consumer.

    The event law's root finding takes milliseconds per event; computing ahead while the
    publisher waits for the wall clock keeps publications on time at high speeds. An exception
    raised by the source is re-raised in the consumer.
    """

    def __init__(self, events: Iterator[Event] | Any, depth: int = _LOOKAHEAD) -> None:
        self._queue: queue.Queue[Event | BaseException | None] = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(iter(events),), name="sensor-lookahead", daemon=True)
        self._thread.start()

    def _run(self, events: Iterator[Event]) -> None:
        item: Event | BaseException | None
        try:
            for item in events:
                if not self._put(item):
                    return
            item = None
        except Exception as exc:  # handed to the consumer, who reports it
            item = exc
        self._put(item)

    def _put(self, item: Event | BaseException | None) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def prime(self, timeout: float) -> None:
        """Wait until the lookahead is full, the source is exhausted, or ``timeout`` passes."""
        deadline = time.monotonic() + timeout
        while not self._queue.full() and self._thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.01)

    def __iter__(self) -> Iterator[Event]:
        while True:
            item = self._queue.get()
            if item is None:
                return
            if isinstance(item, BaseException):
                raise item
            yield item

    def close(self) -> None:
        """Stop computing ahead (idempotent)."""
        self._stop.set()
        self._thread.join(timeout=5)


class SensorRun:
    """Publish the transmissions of one plant on ``session``.

    Parameters
    ----------
    session : zenoh.Session
        Open session; the caller closes it after :meth:`run`.
    design : Design
        The design; its scenario must already carry the run's overrides (x0, horizon).
    plant_id : str
    source : SampleSource
        The plant and its policy (built from ``design``).
    speed : float
        Plant seconds per wall second; 0 = as fast as possible.
    period : float
        Period of the periodic baseline the summary compares with.
    linger : float
        Wall seconds to keep the cache and the token after END (late joiners, in-flight tail).
    cache : int
        Samples kept by the publisher cache (the history a late observer can recover).
    telemetry : Telemetry or NullTelemetry
    stop : StopFlag
    plant : str
        ``"linear"`` or ``"nonlinear"``, as given to the source (for the guarantee).
    """

    def __init__(
        self,
        session: zenoh.Session,
        design: Design,
        *,
        plant_id: str,
        source: SampleSource,
        speed: float,
        period: float,
        linger: float,
        cache: int,
        telemetry: Telemetry | NullTelemetry,
        stop: StopFlag,
        plant: str = "linear",
    ) -> None:
        self.session = session
        self.design = design
        self.keys = PlantKeys.for_plant(plant_id)
        self.source = source
        self.speed = float(speed)
        self.linger = float(linger)
        self.cache = int(cache)
        self.telemetry = telemetry
        self.stop = stop
        # Top bit set: always a 5-byte msgpack uint32, so every sample of a design has the same size.
        self.session_id = secrets.randbits(31) | (1 << 31)
        notes = bracket_guarantee(
            design, policy=source.policy, monitor=source.monitor, plant=plant, noise_std=source.noise_std
        )
        self.summary = SensorSummary(
            plant_id=plant_id,
            design_id=design.design_id,
            session=self.session_id,
            policy=source.policy,
            horizon=source.horizon,
            speed=self.speed,
            period=float(period),
            certified=not notes,
            periodic_equivalent=periodic_count(source.horizon, period),
            not_certified_because=notes,
        )
        self._reasons: Counter[str] = Counter()
        self._wall0 = 0.0
        self._mono0 = 0.0
        self._truth: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._truth_sent = 0
        self._unsent_t = math.inf  # time of the event that was waiting when the run was stopped

    # -- clock ------------------------------------------------------------------------------
    def _plant_now(self) -> float:
        """Plant time reached on the wall clock (the last event's time at speed 0)."""
        if self.speed == 0:
            return self.summary.last_t
        return min((time.monotonic() - self._mono0) * self.speed, self.source.horizon)

    def _wait_until(self, t: float) -> bool:
        """Sleep until plant time ``t`` is due; ``False`` if stopped meanwhile."""
        if self.speed > 0:
            delay = self._mono0 + t / self.speed - time.monotonic()
            if delay > 0 and self.stop.wait(delay):
                return False
            self.summary.max_lag_s = max(self.summary.max_lag_s, -delay)
        return not self.stop.is_set()

    # -- telemetry --------------------------------------------------------------------------
    def _send_truth_until(self, t: float) -> None:
        if self._truth is None:
            return
        ts, X, Y = self._truth
        j = int(np.searchsorted(ts, t, side="right"))
        if j > self._truth_sent:
            sl = slice(self._truth_sent, j)
            self.telemetry.truth(ts[sl], X[sl], Y[sl])
            self._truth_sent = j

    # -- publishing -------------------------------------------------------------------------
    def _status(self, state: SensorState, t: float) -> SensorStatus:
        return SensorStatus(
            session=self.session_id,
            state=state,
            last_seq=self.summary.last_seq,
            t=float(t),
            horizon=self.source.horizon,
            speed=self.speed,
            wall0=self._wall0,
            certified=self.summary.certified,
        )

    def _put_status(self, pub: Any, state: SensorState, t: float) -> None:
        payload = encode_sensor_status(self.design.design_id, self._status(state, t))
        pub.put(payload)
        self.summary.status_messages += 1
        self.summary.status_bytes += len(payload)

    def run(self) -> SensorSummary:
        """Publish the whole session (or until stopped); returns the summary."""
        s = self.summary
        if not isinstance(self.telemetry, NullTelemetry):
            T = self.source.horizon
            self._truth = self.source.trajectory(max(_TRUTH_STEP, T / _TRUTH_MAX_POINTS))
        # Miss detection on both publishers: it numbers the samples (the alternative, HLC
        # timestamps, would add ~24 bytes to every message) and lets a subscriber recover a lost
        # last sample from the heartbeat.
        common = {
            "congestion_control": zenoh.CongestionControl.BLOCK,
            "reliability": zenoh.Reliability.RELIABLE,
            "sample_miss_detection": ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=HEARTBEAT_PERIOD),
            "publisher_detection": True,
        }
        samples = ext.declare_advanced_publisher(
            self.session, self.keys.samples, cache=ext.CacheConfig(max_samples=self.cache), **common
        )
        status = ext.declare_advanced_publisher(
            self.session, self.keys.status, cache=ext.CacheConfig(max_samples=1), **common
        )
        token = self.session.liveliness().declare_token(self.keys.alive)
        started = time.monotonic()
        events = Lookahead(self.source)
        try:
            events.prime(_PRIME_SECONDS)
            self._wall0, self._mono0 = time.time(), time.monotonic()
            self._put_status(status, SensorState.START, 0.0)
            log.info(
                "publishing %s on %s (design %s, session %08x, policy %s, horizon %g s, speed %g)",
                s.plant_id,
                self.keys.samples,
                s.design_id,
                self.session_id,
                s.policy,
                s.horizon,
                self.speed,
            )
            completed = self._publish_events(samples, events)
            events.close()  # the source is the main thread's alone from here on
            if completed and self._wait_until(self.source.horizon):
                s.last_t, s.ended = self.source.horizon, "ended"
                self._put_status(status, SensorState.END, s.last_t)
            else:
                # Up to where silence still means "no event": never past the event that went unsent.
                s.last_t, s.ended = max(min(self._plant_now(), self._unsent_t), s.last_t), "stopped"
                self._put_status(status, SensorState.STOP, s.last_t)
            self._send_truth_until(s.last_t)
            s.final_state = [float(v) for v in self.source.state_at(s.last_t)]
            if s.ended == "ended":
                self.stop.wait(self.linger)
            # Zenoh has no flush: closing right after a put can lose it in flight, and the token
            # must go only after END/STOP, or an observer would call the session stale.
            time.sleep(_DRAIN_SECONDS)
        finally:
            events.close()
            s.wall_seconds = time.monotonic() - started
            token.undeclare()
            status.undeclare()
            samples.undeclare()
        s.by_reason = dict(self._reasons)
        return s

    def _publish_events(self, pub: Any, events: Lookahead) -> bool:
        """Publish every event when due; ``False`` if stopped before the last one."""
        s = self.summary
        law = self.design.law
        for ev in events:
            if not self._wait_until(ev.t):
                self._unsent_t = ev.t
                return False
            self._send_truth_until(ev.t)
            payload = encode_sample(s.design_id, self.session_id, ev)
            pub.put(payload)
            s.samples_sent += 1
            s.payload_bytes += len(payload)
            s.last_seq, s.last_t = ev.seq, ev.t
            self._reasons[REASON_NAMES.get(ev.reason, str(ev.reason))] += 1
            if self.source.policy == "event":
                lo, hi = band(law, ev.y)
                self.telemetry.band(ev.t, lo, hi)
            self.telemetry.event(ev, periodic_count(self.source.horizon, s.period, ev.t))
        return True
