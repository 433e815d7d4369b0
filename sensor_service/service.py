"""The sensor service: run the plants and their sampling policy, publish each transmission.

One :class:`SensorRun` publishes one plant, or many (``etpo sensor --plants N``), on an open
Zenoh session. For every plant it

1. declares the sample publisher (``zenoh.ext`` AdvancedPublisher, reliable, congestion
   control BLOCK so nothing is dropped silently, a cache of the session's samples for
   observers that join late, sporadic heartbeats so a lost *last* sample is detected), the
   status publisher (cache of 1) and the liveliness tokens (the plant's, and the session's:
   ``etpo/<id>/sensor/alive/<session>``, which tells an observer *which* session is alive);
2. publishes START, then each :class:`~etpo.shared.event_law.Event` of the
   :class:`~etpo.shared.sensor_core.SampleSource` when its plant time is due on the wall clock
   (``wall = start + t / speed``; ``speed = 0`` publishes as fast as the link takes them);
3. publishes END once plant time reaches the horizon (STOP if interrupted), keeps serving its
   cache for ``linger`` seconds, then undeclares everything.

With a stream key (:mod:`etpo.shared.stream_auth`) every sample, status and progress reply
carries its tag. While it waits for the next event the sensor *attests* every ``attest_period``
wall seconds (status ``ATTEST``: it has checked its law up to that plant time): the observer
takes silence as "inside the band" only up to the last attestation, so a frozen sensor cannot
leave estimates standing as guaranteed. A sample attests its own time, so a plant that sent
something within the period sends no attestation.

The transmissions are computed in plant time by the SampleSource alone, so what is sent does
not depend on the speed; only when it is sent does. Several plants share one clock: their
events are merged in plant-time order (:func:`merged_events`) and computed ahead by one
background thread, so a thousand plants cost one thread, not a thousand.
"""

from __future__ import annotations

import heapq
import logging
import math
import queue
import secrets
import threading
import time
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import zenoh

from etpo.sensor_service.range_flag import exit_note, flag_range_exit
from etpo.sensor_service.sent_band import Band, SentBand
from etpo.shared.design_file import Design
from etpo.shared.event_law import REASON_NAMES, TRIGGER_ASSUMPTION, Event
from etpo.shared.keys import PlantKeys
from etpo.shared.plant_hazards import hazard_warnings
from etpo.shared.qos import HEARTBEAT_PERIOD, stream_publisher
from etpo.shared.sensor_core import SampleSource, bracket_guarantee

if TYPE_CHECKING:
    from etpo.sensor_service.sources import ReadingSource
from etpo.shared.shutdown import StopFlag
from etpo.shared.stream_auth import KeyRing, StreamKey, sign
from etpo.shared.telemetry import NullTelemetry, Telemetry
from etpo.shared.wire import SensorState, SensorStatus, encode_sample, encode_sensor_status

__all__ = [
    "HEARTBEAT_PERIOD",
    "Lookahead",
    "PlantSpec",
    "SensorRun",
    "SensorSummary",
    "fleet_summary",
    "merged_events",
    "periodic_count",
    "source_notes",
    "start_warnings",
]

log = logging.getLogger("etpo.sensor")

#: Sporadic heartbeat of the sample publisher [s]: sent only when a sample went out in the last
#: period, so a silent event-based sensor costs no heartbeat traffic.
#: Events computed ahead of their publication time, and how long the sensor waits at start for
#: the lookahead to fill (so the first events are not late at high speeds).
_LOOKAHEAD = 256
_PRIME_SECONDS = 1.0
#: With several plants: events computed ahead per plant, and priming time per plant [s]. Plants
#: of one design often fire together (a common input step): the lookahead must hold such a
#: burst, or the events after the first 256 are computed late, while they are due.
_LOOKAHEAD_PER_PLANT = 4
_PRIME_PER_PLANT = 0.005
#: Wall seconds between the last status message and undeclaring everything.
_DRAIN_SECONDS = 0.2
#: Finest step of the truth trace sent to telemetry [s]; coarser for very long horizons.
_TRUTH_STEP = 1e-3
_TRUTH_MAX_POINTS = 500_000
#: Grid points of a predictive band over the horizon on the dashboard (a static band is held between samples).
_BAND_POINTS = 2000


def new_session_id() -> int:
    """A random sensor session id; top bit set, so it is always a 5-byte msgpack uint32 and every
    sample of a design has the same size."""
    return secrets.randbits(31) | (1 << 31)


def merged_events(sources: Sequence[Iterable[Event]]) -> Iterator[tuple[int, Event]]:
    """``(plant index, event)`` of every source, in plant-time order (ties: lower index first).

    Lazy: one event per source is computed ahead of the merge.
    """

    def tagged(k: int, src: Iterable[Event]) -> Iterator[tuple[float, int, Event]]:
        for ev in src:
            yield ev.t, k, ev

    for _, k, ev in heapq.merge(*(tagged(k, src) for k, src in enumerate(sources))):
        yield k, ev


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
    #: ATTEST messages among ``status_messages`` (their bytes are in ``status_bytes``).
    attestations: int = 0
    authenticated: bool = False
    progress_replies: int = 0
    last_seq: int = -1
    last_t: float = 0.0
    periodic_equivalent: int = 0
    by_reason: dict[str, int] = field(default_factory=dict)
    final_state: list[float] = field(default_factory=list)
    ended: str = "running"
    max_lag_s: float = 0.0
    max_lag_at_t: float = 0.0
    wall_seconds: float = 0.0
    not_certified_because: list[str] = field(default_factory=list)
    #: A measured source's readings: seen, used, skipped by reason, clipped (empty for the simulator).
    readings: dict[str, Any] = field(default_factory=dict)
    #: A predictive law's ``yhat(last_t)`` by the sensor's replica of the observer (``None`` for other laws):
    #: the observer's summary reports its own, which must be the same.
    prediction: list[float] | None = None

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
                f"  status messages      {self.status_messages} ({self.attestations} attestations, "
                f"{self.status_bytes} bytes; stream {'signed' if self.authenticated else 'unauthenticated'})",
                f"  periodic equivalent  {self.periodic_equivalent} (one every {self.period:g} s)",
                f"  saving               {self.saving_percent:.1f} %",
                "  certified            "
                + ("yes" if self.certified else f"no ({'; '.join(self.not_certified_because) or 'see the log'})"),
            ]
            + (
                [
                    f"  readings             {self.readings['readings']} ({self.readings['used']} used, skipped "
                    f"{self.readings['skipped'] or 'none'}, {self.readings['clipped_negative']} clipped at 0)"
                ]
                if self.readings
                else []
            )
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


@dataclass(frozen=True)
class PlantSpec:
    """One plant a sensor process publishes: its id and its plant + policy."""

    plant_id: str
    source: SampleSource | ReadingSource


class _Channel:
    """One plant's publishers, liveliness tokens and summary."""

    def __init__(self, run: SensorRun, spec: PlantSpec, notes: list[str]) -> None:
        self.keys = PlantKeys.for_plant(spec.plant_id)
        self.plant_id = spec.plant_id
        self._key: StreamKey | None = run.stream_keys.require(spec.plant_id)
        #: Monotonic time the plant last said something that attests (a sample, a status).
        self.last_word = 0.0
        self.source = spec.source
        self.session_id = new_session_id()
        self.design_id = run.design.design_id
        self.summary = SensorSummary(
            plant_id=spec.plant_id,
            design_id=self.design_id,
            session=self.session_id,
            policy=spec.source.policy,
            horizon=spec.source.horizon,
            speed=run.speed,
            period=run.period,
            certified=not notes,
            periodic_equivalent=periodic_count(spec.source.horizon, run.period),
            not_certified_because=list(notes),
            authenticated=self._key is not None,
        )
        self.reasons: Counter[str] = Counter()
        #: The band the law keeps after each published event (a predictive law's replica runs here).
        self.band = SentBand(run.design, spec.source.policy, step=spec.source.horizon / _BAND_POINTS)
        # A simulated truth leaving the declared state range is flagged when its time comes (range_flag).
        self.range_exit = spec.source.range_exit() if isinstance(spec.source, SampleSource) else None
        self.wall0 = 0.0
        self.ended_as: SensorState | None = None
        self._entities: list[Any] = []
        self._samples: Any = None
        self._status: Any = None

    def declare(self, session: zenoh.Session, cache: int) -> None:
        # The streams' QoS (miss detection, cache, BLOCK) is etpo.shared.qos's.
        self._samples = stream_publisher(session, self.keys.samples, cache=cache)
        self._entities.append(self._samples)
        self._status = stream_publisher(session, self.keys.status, cache=1)
        self._entities.append(self._status)
        self._entities.append(session.declare_queryable(self.keys.progress, self._answer_progress))
        liveliness = session.liveliness()
        self._entities.append(liveliness.declare_token(self.keys.alive))
        self._entities.append(liveliness.declare_token(self.keys.alive_session(self.session_id)))

    def _encode_status(self, state: SensorState, t: float) -> bytes:
        s = self.summary
        status = SensorStatus(
            session=self.session_id,
            state=state,
            last_seq=s.last_seq,
            t=float(t),
            horizon=self.source.horizon,
            speed=s.speed,
            wall0=self.wall0,
            certified=s.certified,
        )
        return self._signed(encode_sensor_status(self.design_id, status))

    def _signed(self, payload: bytes) -> bytes:
        return payload if self._key is None else sign(self._key, self.plant_id, payload)

    def put_status(self, state: SensorState, t: float) -> None:
        payload = self._encode_status(state, t)
        self._status.put(payload)
        self.last_word = time.monotonic()
        self.summary.status_messages += 1
        self.summary.status_bytes += len(payload)
        if state == SensorState.ATTEST:
            self.summary.attestations += 1
        elif state in (SensorState.END, SensorState.STOP):
            self.ended_as = state

    def _answer_progress(self, query: zenoh.Query) -> None:
        """Zenoh thread: what this session has sent so far (asked by an observer that reconnected)."""
        state = self.ended_as or SensorState.RUNNING
        query.reply(self.keys.progress, self._encode_status(state, self.summary.last_t))
        self.summary.progress_replies += 1

    def events(self) -> Iterable[Event]:
        """The source's transmissions, with the ``assumption`` sample where the truth leaves the declared range."""
        if isinstance(self.source, SampleSource):
            return flag_range_exit(self.source, self.source, self.range_exit)
        return self.source

    def publish(self, ev: Event) -> Band | None:
        """Publish ``ev``; the band the law keeps from ``ev.t`` on (``None``: none, :class:`SentBand`)."""
        s = self.summary
        if ev.reason == TRIGGER_ASSUMPTION and self.range_exit is not None:
            # From here on the run is not certified: the END status says so, and the summary names it.
            note = exit_note(self.range_exit)
            log.warning("%s: %s: estimates from now on are not guaranteed", self.keys.samples, note)
            s.certified = False
            s.not_certified_because.append(note)
        payload = self._signed(encode_sample(self.design_id, self.session_id, ev))
        self._samples.put(payload)
        self.last_word = time.monotonic()
        s.samples_sent += 1
        s.payload_bytes += len(payload)
        s.last_seq, s.last_t = ev.seq, ev.t
        self.reasons[REASON_NAMES.get(ev.reason, str(ev.reason))] += 1
        return self.band.sent(ev)

    def undeclare(self) -> None:
        """Tokens first (an observer must see END before the sensor goes), then the publishers."""
        for entity in reversed(self._entities):
            entity.undeclare()
        self._entities.clear()


def source_notes(design: Design, source: SampleSource | ReadingSource, plant: str) -> list[str]:
    """Why the observer's bracket will not be guaranteed for this source (empty: it will be):
    :func:`~etpo.shared.sensor_core.bracket_guarantee` of the simulator, or what a measured
    source's readings leave open (:meth:`ReadingSource.guarantee_notes`)."""
    if isinstance(source, SampleSource):
        return bracket_guarantee(
            design, policy=source.policy, monitor=source.monitor, plant=plant, noise_std=source.noise_std,
            h=source.h, clip_noise=source.clip_noise,
        )  # fmt: skip
    return source.guarantee_notes()


def start_warnings(design: Design, source: SampleSource | ReadingSource, plant: str) -> list[str]:
    """What an operator must hear before the sensor starts: why the observer's bracket will not be
    guaranteed (:func:`source_notes`) and legal-but-dangerous settings
    such as a Zeno cascade (:func:`~etpo.shared.plant_hazards.hazard_warnings`)."""
    notes = source_notes(design, source, plant)
    found = [f"the observer's bracket is not guaranteed for this run: {'; '.join(notes)}"] if notes else []
    return found + hazard_warnings(design.system, design.scenario, design.law.abs_threshold, structure=False)


class SensorRun:
    """Publish the transmissions of one plant, or of several, on ``session``.

    Parameters
    ----------
    session : zenoh.Session
        Open session; the caller closes it after :meth:`run`.
    design : Design
        The design; its scenario must already carry the run's overrides (x0, horizon).
    plant_id : str, optional
    source : SampleSource or ReadingSource, optional
        The plant and its policy (built from ``design``), or measured readings, for one plant.
    plants : sequence of PlantSpec, optional
        Several plants of ``design`` instead (ids and sources; the sources share the horizon).
    speed : float
        Plant seconds per wall second; 0 = as fast as possible.
    period : float
        Period of the periodic baseline the summary compares with.
    linger : float
        Wall seconds to keep the cache and the token after END (late joiners, in-flight tail).
    cache : int
        Samples kept by each publisher cache (the history a late observer can recover).
    telemetry : Telemetry or NullTelemetry
        A dashboard shows one plant: pass NullTelemetry with several.
    stop : StopFlag
    plant : str
        ``"linear"`` or ``"nonlinear"``, as given to the sources (for the guarantee).
    keys : KeyRing, optional
        The plants' stream keys (none: unauthenticated, development).
    attest_period : float
        Wall seconds of silence after which a plant attests the plant time it has checked its law
        up to (0: never; the observer then guarantees nothing past the last sample).
    """

    def __init__(
        self,
        session: zenoh.Session,
        design: Design,
        *,
        plant_id: str | None = None,
        source: SampleSource | ReadingSource | None = None,
        plants: Sequence[PlantSpec] = (),
        speed: float,
        period: float,
        linger: float,
        cache: int,
        telemetry: Telemetry | NullTelemetry,
        stop: StopFlag,
        plant: str = "linear",
        keys: KeyRing | None = None,
        attest_period: float = 0.0,
    ) -> None:
        specs = list(plants)
        self.stream_keys = KeyRing() if keys is None else keys
        self.attest_period = float(attest_period)
        if plant_id is not None and source is not None:
            specs.insert(0, PlantSpec(plant_id, source))
        if not specs:
            raise ValueError("SensorRun needs plant_id and source, or plants")
        if len({p.source.horizon for p in specs}) != 1:
            raise ValueError("the plants of one sensor process share their horizon")
        self.session = session
        self.design = design
        self.speed = float(speed)
        self.period = float(period)
        self.linger = float(linger)
        self.cache = int(cache)
        self.telemetry = telemetry
        self.stop = stop
        self.horizon = specs[0].source.horizon
        notes = source_notes(design, specs[0].source, plant)
        self.channels = [_Channel(self, spec, notes) for spec in specs]
        #: One plant and a dashboard: the truth and the band are sent to it.
        self._dashboard = len(self.channels) == 1 and not isinstance(telemetry, NullTelemetry)
        self._wall0 = 0.0
        self._mono0 = 0.0
        self._last_t = 0.0
        self._max_lag = 0.0
        self._max_lag_t = 0.0
        self._truth: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._truth_sent = 0
        self._unsent_t = math.inf  # time of the event that was waiting when the run was stopped

    # -- compatibility: the single-plant view ------------------------------------------------
    @property
    def summary(self) -> SensorSummary:
        """The first (or only) plant's summary."""
        return self.channels[0].summary

    @property
    def session_id(self) -> int:
        return self.channels[0].session_id

    @property
    def keys(self) -> PlantKeys:
        return self.channels[0].keys

    @property
    def source(self) -> SampleSource | ReadingSource:
        return self.channels[0].source

    @property
    def summaries(self) -> list[SensorSummary]:
        return [c.summary for c in self.channels]

    # -- clock ------------------------------------------------------------------------------
    def _plant_now(self) -> float:
        """Plant time reached on the wall clock (the last event's time at speed 0)."""
        if self.speed == 0:
            return self._last_t
        return min((time.monotonic() - self._mono0) * self.speed, self.horizon)

    def _wait_until(self, t: float) -> bool:
        """Sleep until plant time ``t`` is due, attesting meanwhile; ``False`` if stopped meanwhile."""
        if self.speed > 0:
            period = self.attest_period
            while (delay := self._mono0 + t / self.speed - time.monotonic()) > 0:
                step = delay
                if period > 0:
                    step = min(delay, min(c.last_word for c in self.channels) + period - time.monotonic())
                if step > 0 and self.stop.wait(step):
                    return False
                if period > 0:
                    self._attest(t, time.monotonic() - period)
            if -delay > self._max_lag:
                self._max_lag, self._max_lag_t = -delay, t
        return not self.stop.is_set()

    def _attest(self, t_next: float, quiet_since: float) -> None:
        """Every plant silent since ``quiet_since`` (monotonic) attests the plant time now: no event
        is due before ``t_next`` (events are published in plant-time order), and none was missed."""
        t = min(self._plant_now(), t_next)
        for c in self.channels:
            if c.last_word <= quiet_since:
                c.put_status(SensorState.ATTEST, t)

    # -- telemetry (one plant) --------------------------------------------------------------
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
    def run(self) -> SensorSummary:
        """Publish the whole session (or until stopped); returns the first plant's summary
        (all of them are in :attr:`summaries`)."""
        if not isinstance(self.telemetry, NullTelemetry) and isinstance(self.source, SampleSource):
            self._truth = self.source.trajectory(max(_TRUTH_STEP, self.horizon / _TRUTH_MAX_POINTS))
        started = time.monotonic()
        declared: list[_Channel] = []
        sources = [c.events() for c in self.channels]
        n = len(sources)
        events = Lookahead(
            merged_events(sources) if n > 1 else ((0, ev) for ev in sources[0]),
            depth=max(_LOOKAHEAD, _LOOKAHEAD_PER_PLANT * n),
        )
        try:
            for c in self.channels:
                c.declare(self.session, self.cache)
                declared.append(c)
            events.prime(max(_PRIME_SECONDS, _PRIME_PER_PLANT * n))
            self._wall0, self._mono0 = time.time(), time.monotonic()
            for c in self.channels:
                c.wall0 = self._wall0
                c.put_status(SensorState.START, 0.0)
            first = self.channels[0].summary
            log.info(
                "publishing %s on %s (design %s, session %08x, policy %s, horizon %g s, speed %g, %s)",
                first.plant_id if len(self.channels) == 1 else f"{len(self.channels)} plants",
                self.keys.samples if len(self.channels) == 1 else f"etpo/{first.plant_id}/y ...",
                first.design_id,
                self.session_id,
                first.policy,
                self.horizon,
                self.speed,
                "signed" if first.authenticated else "unauthenticated: no --key, development only",
            )
            completed = self._publish_events(events)
            events.close()  # the sources are the main thread's alone from here on
            if completed and self._wait_until(self.horizon):
                self._end(SensorState.END, self.horizon, "ended")
            else:
                # Up to where silence still means "no event": never past the event that went unsent
                # (events are merged in time order, so no plant had an unsent event before it).
                self._end(SensorState.STOP, min(self._plant_now(), self._unsent_t), "stopped")
            if self.summary.ended == "ended":
                self.stop.wait(self.linger)
            # Zenoh has no flush: closing right after a put can lose it in flight, and the tokens
            # must go only after END/STOP, or an observer would call the session stale.
            time.sleep(_DRAIN_SECONDS)
        finally:
            events.close()
            wall = time.monotonic() - started
            for c in reversed(declared):
                c.undeclare()
            for c in self.channels:
                c.summary.wall_seconds = wall
                c.summary.max_lag_s = self._max_lag
                c.summary.max_lag_at_t = self._max_lag_t
                c.summary.by_reason = dict(c.reasons)
                counts = getattr(c.source, "reading_counts", None)
                if counts is not None:
                    c.summary.readings = counts()
        return self.summary

    def _end(self, state: SensorState, t_stop: float, ended: str) -> None:
        for c in self.channels:
            s = c.summary
            s.last_t, s.ended = (self.horizon if state == SensorState.END else max(t_stop, s.last_t)), ended
            c.put_status(state, s.last_t)
            s.final_state = [float(v) for v in c.source.state_at(s.last_t)]
            s.prediction = c.band.prediction(s.last_t) if s.samples_sent else None
        self._send_truth_until(self.summary.last_t)
        if self._dashboard:
            self._send_band(self.channels[0].band.until(self.summary.last_t))
        # Held series (band, packet counters) are step plots that end at their last point: extend
        # them to where the run stopped, or the dashboard shows them ending at the last event.
        self.telemetry.finish(self.summary.last_t, periodic_count(self.horizon, self.period, self.summary.last_t))

    def _send_band(self, kept: Band | None) -> None:
        if kept is not None:
            self.telemetry.band(*kept)

    def _publish_events(self, events: Lookahead) -> bool:
        """Publish every event when due; ``False`` if stopped before the last one."""
        single = len(self.channels) == 1
        for k, ev in events:
            if not self._wait_until(ev.t):
                self._unsent_t = ev.t
                return False
            c = self.channels[k]
            if single:
                self._send_truth_until(ev.t)
            if self._dashboard:  # a predictive band's grid is computed only to be shown
                self._send_band(c.band.until(ev.t))
            kept = c.publish(ev)
            self._last_t = ev.t
            if single:
                self._send_band(kept)
                self.telemetry.event(ev, periodic_count(self.horizon, self.period, ev.t))
        return True


def fleet_summary(summaries: Sequence[SensorSummary]) -> dict[str, Any]:
    """The JSON summary of a sensor process with several plants: totals, and each plant's."""
    sent = sum(s.samples_sent for s in summaries)
    periodic = sum(s.periodic_equivalent for s in summaries)
    payload = sum(s.payload_bytes for s in summaries)
    return {
        "role": "sensor",
        "plant_count": len(summaries),
        "samples_sent": sent,
        "payload_bytes": payload,
        "status_messages": sum(s.status_messages for s in summaries),
        "status_bytes": sum(s.status_bytes for s in summaries),
        "attestations": sum(s.attestations for s in summaries),
        "periodic_equivalent": periodic,
        "saving_percent": 100.0 * (1.0 - sent / periodic) if periodic else 0.0,
        "bytes_per_sample": payload / sent if sent else 0.0,
        "ended": sorted({s.ended for s in summaries}),
        "max_lag_s": max((s.max_lag_s for s in summaries), default=0.0),
        "wall_seconds": max((s.wall_seconds for s in summaries), default=0.0),
        "plants": {s.plant_id: s.to_dict() for s in summaries},
    }
