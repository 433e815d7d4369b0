"""The observer service's Zenoh shell: subscriptions, the sample channel, timers, publishers.

What is done with each message is :class:`~etpo.observer_service.items.ItemHandler`'s (pure,
no Zenoh); this module moves messages between Zenoh and it. Samples are not handled in a Python
callback: the sample subscriber delivers into a Rust-side FIFO channel (``FifoChannel``), so
Zenoh's receive thread never takes the GIL for a sample, and the main loop, the only thread that
touches the plants, drains that channel in bulk (one batch for the batch engine) and blocks in its
``recv`` (GIL released) when it is empty, so a lone sample is handled at once. The replies of a
history query go into a channel of their own, which the main loop drains after each turn's samples
(a cache can answer with thousands of samples: no Python runs on Zenoh's threads for them). The
rarer messages (status, liveliness, miss reports, progress replies) arrive by callback: each appends its item
to a side queue and puts a *wake* into the same channel (a session-local publisher on a key of the
sample subscription, :func:`~etpo.shared.qos.wake_publisher`), so the main loop takes it exactly
where it arrived among the samples. A ticker thread puts a wake every :data:`_TICK` for the timers
and for a prompt stop (a signal's Python handler runs once ``recv`` returns). Subscriptions
(their QoS is :mod:`etpo.shared.qos`'s):

- samples and sensor status: AdvancedSubscribers with history (a late or restarted observer
  gets the sensor's cache: its samples, its START or END) and recovery (a lost message is
  fetched again); Zenoh's miss reports give a plant's gap up at once. A plant's new session or
  gap has its sensor's sample cache queried once (:func:`~etpo.shared.qos.query_history`): what
  a sensor that started after the observer subscribed sent too early is found that way;
- the per-session liveliness tokens of the sensors (``history=True``), so the observer knows
  which session's sensor is alive.

With ``until_end`` the service returns once every plant's session is over: ended (END or STOP), or
its sensor gone for ``grace`` wall seconds without coming back (a router restart or a short freeze is
waited out), and no sample has arrived for :data:`_GONE_GRACE`. How it ended is in the summary's
``until_end`` (:func:`~etpo.observer_service.exits.until_end_exit`: the exit code of the command).

With a checkpoint file the observer saves every plant's state every ``checkpoint_every`` wall
seconds (and when it stops) and restores it when it starts, so a restarted observer continues
exactly where it was even when the sensor's cache no longer holds the early samples.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh
from zenoh import ext

from etpo.observer_service.batch import MAX_BATCH
from etpo.observer_service.checkpoint import load_checkpoint, save_checkpoint
from etpo.observer_service.exits import until_end_exit
from etpo.observer_service.idle_wait import next_sample
from etpo.observer_service.items import (
    CAPACITY,
    DEFAULT_MAX_PLANTS,
    ITEM_ALIVE,
    ITEM_MISS,
    ITEM_PROGRESS,
    ITEM_RECOVERED,
    ITEM_SAMPLE,
    ITEM_STATUS,
    Item,
    ItemHandler,
)
from etpo.observer_service.plant_table import DEFAULT_IDLE
from etpo.observer_service.state import PlantState
from etpo.shared.design_file import Design
from etpo.shared.heap import return_free_memory
from etpo.shared.keys import PlantKeys
from etpo.shared.qos import estimate_publisher, query_history, route_anchor, stream_subscriber, wake_publisher
from etpo.shared.shutdown import StopFlag
from etpo.shared.stream_auth import KeyRing
from etpo.shared.telemetry import NullTelemetry, Telemetry
from etpo.shared.wire import EstimateMessage, EstimateStatus, encode_estimate

__all__ = [
    "CAPACITY",
    "DEFAULT_GRACE",
    "DEFAULT_IDLE",
    "DEFAULT_MAX_PLANTS",
    "ITEM_ALIVE",
    "ITEM_MISS",
    "ITEM_PROGRESS",
    "ITEM_SAMPLE",
    "ITEM_STATUS",
    "QUEUE_MAX",
    "ObserverService",
]

log = logging.getLogger("etpo.observer")

#: Wall seconds a progress query waits for the sensor's reply.
_PROGRESS_TIMEOUT = 2.0
#: Longest the main loop waits without looking at timers (gap timeouts, real-time grid): the ticker's period.
_TICK = 0.02
#: A sensor whose samples are refused for their design id is told at most this often [s] ...
_NOTICE_EVERY = 5.0
#: ... and all of them at most this many times per second.
_NOTICES_PER_S = 10
#: Items taken without the channel running empty after which freed memory is returned to the OS
#: (the channel's backlog and what handling it allocated: a flood's, not a steady stream's).
_BURST_TRIM = 10_000
#: Items handled between two looks at the timers, so a flood cannot starve them: one batch of the
#: batch engine. A turn of 1,000 held about one sample per plant at 1,000 plants, so the per-plant
#: work (its window, its bookkeeping) was paid once per sample (docs/benchmarks.md).
_BATCH = MAX_BATCH
#: With ``until_end``, wall seconds without any sample before the service returns: a vanished sensor's
#: END or STOP may still be on its way, and a sample contradicting an END just taken may follow it.
_GONE_GRACE = 0.5
#: With ``until_end``, wall seconds a vanished sensor has to come back before its plant counts as stale
#: (the command line's default is three of its ``--lease``).
DEFAULT_GRACE = 30.0
#: Samples the channel holds at most before Zenoh's receive thread waits (backpressure, not loss:
#: the router and then the sensors' publishers, ``CongestionControl.BLOCK``, slow down).
QUEUE_MAX = 65_536
#: Payloads of the wakes (:data:`_TICK_WAKE` from the ticker, :data:`_ITEM_WAKE` for a side item).
_TICK_WAKE, _ITEM_WAKE = b"", b"\x00"


class ObserverService:
    """Observe every plant that ``keys`` selects.

    Parameters
    ----------
    session : zenoh.Session
        Open session; the caller closes it after :meth:`run`.
    design : Design
        Design of the plants (every plant followed by one process shares it).
    keys : PlantKeys
        One plant (``PlantKeys.for_plant``) or a pattern (``PlantKeys.for_pattern``).
    publish_rate : float
        Grid estimates per plant second (0: only on samples and status changes).
    gap_timeout : float
        Wall seconds before missing samples are declared lost.
    telemetry : Telemetry or NullTelemetry
        A dashboard shows one plant: pass NullTelemetry when ``keys`` is a pattern.
    stop : StopFlag
    until_end : bool
        Return once every plant seen has ended its session (or its sensor vanished for ``grace``).
    grace : float
        With ``until_end``, wall seconds to wait for a vanished sensor to come back.
    max_plants : int
        Plants followed at most; a new plant takes the slot of one quiet for a while
        (:mod:`~etpo.observer_service.plant_table`), else its messages are counted under ``capacity``.
    plant_idle : float
        Wall seconds without a valid message after which a plant whose sensor is not alive (and not
        verified) is forgotten.
    checkpoint : Path, optional
        Checkpoint file: restored at start if it exists, written every ``checkpoint_every``
        wall seconds while something changed, and at the end.
    checkpoint_every : float
    on_finish : callable, optional
        Called with the summary when the main loop ends, before anything is undeclared.
    batched : bool
        Apply in-order samples with the batch engine (the default); ``False``: every sample takes
        the full path (the reference the tests compare with). The engine is also off with
        telemetry (the dashboard wants every sample) and for designs beyond its layouts.
    stream_keys : KeyRing, optional
        The plants' stream keys (``--key`` / ``--key-dir``); none: unauthenticated (development).
    idle_spin : float
        Seconds the main loop polls the sample channel before it blocks on it (``--idle-spin``;
        :mod:`~etpo.observer_service.idle_wait`; 0, the default: it blocks at once).
    """

    def __init__(
        self,
        session: zenoh.Session,
        design: Design,
        keys: PlantKeys,
        *,
        publish_rate: float,
        gap_timeout: float,
        telemetry: Telemetry | NullTelemetry,
        stop: StopFlag,
        until_end: bool = False,
        grace: float = DEFAULT_GRACE,
        max_plants: int = DEFAULT_MAX_PLANTS,
        plant_idle: float = DEFAULT_IDLE,
        checkpoint: Path | None = None,
        checkpoint_every: float = 1.0,
        on_finish: Callable[[dict[str, Any]], None] | None = None,
        batched: bool = True,
        stream_keys: KeyRing | None = None,
        idle_spin: float = 0.0,
    ) -> None:
        self.idle_spin = float(idle_spin)
        self.session = session
        self.design = design
        self.keys = keys
        self.stop = stop
        self.until_end = until_end
        self.grace = float(grace)
        #: The main loop returned by itself (``until_end`` and every plant over), not on a stop.
        self.finished = False
        self.checkpoint = checkpoint
        self.checkpoint_every = float(checkpoint_every)
        self.on_finish = on_finish
        self.checkpoints_written = 0
        self.checkpoint_errors = 0
        self.progress_queries = 0
        self.history_queries = 0
        self.restored: list[str] = []
        plants = None
        if checkpoint is not None:
            plants = load_checkpoint(
                checkpoint, design, keys, publish_rate=publish_rate, gap_timeout=gap_timeout, now=time.time(),
                stream_keys=stream_keys,
            )  # fmt: skip
            self.restored = sorted(plants)
        #: The item handling, pure (no Zenoh): this service is its outlet.
        self.items = ItemHandler(
            design, self, publish_rate=publish_rate, gap_timeout=gap_timeout, telemetry=telemetry,
            max_plants=max_plants, batched=batched, plants=plants, keys=stream_keys, plant_idle=plant_idle,
            on_forget=self._drop_plant, now=time.time(), on_design_refused=self._design_notice,
        )  # fmt: skip
        self.plants = self.items.plants
        # Items of the callbacks, each announced by a wake in the sample channel (see the module
        # notes); appended and announced under the lock, so the n-th wake stands for the n-th item.
        self._side: deque[Item] = deque()
        self._side_lock = threading.Lock()
        self._wake: Any = None
        #: Marks this process's wakes (an attachment), so that no remote message is taken for one.
        self._token = os.urandom(8)
        #: The reply channels of the history queries still open (drained by the main loop, see
        #: :meth:`_take_histories`).
        self._histories: list[Any] = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._anchors: dict[str, zenoh.Subscriber] = {}
        self._started = 0.0
        self._next_tick = 0.0
        self._next_save = 0.0
        self._serving = False
        self._idle = True  # the channel was empty when the main loop last looked
        self._last_sample = 0.0
        self._burst = 0  # items taken since the channel was last empty
        self._notices: dict[str, float] = {}  # plant id -> wall time of its last design notice
        self._notice_budget = (0.0, 0)  # (second, notices put in it)
        self.design_notices = 0

    # -- callbacks (Zenoh threads): the rarer messages, copied into side items ------------------
    def _on_status(self, sample: zenoh.Sample) -> None:
        self._enqueue((ITEM_STATUS, str(sample.key_expr), sample.payload.to_bytes(), time.time(), None))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        self._enqueue((ITEM_ALIVE, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, time.time(), None))

    def _on_miss(self, miss: ext.Miss) -> None:
        self._enqueue((ITEM_MISS, "", miss.nb, time.time(), miss.source))

    def _on_progress(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            self._enqueue((ITEM_PROGRESS, str(reply.ok.key_expr), reply.ok.payload.to_bytes(), time.time(), None))

    def _enqueue(self, item: tuple[int, str, Any, float, Any]) -> None:
        """Append a side item and announce it in the sample channel (it may wait while the channel is full)."""
        with self._side_lock:
            self._side.append(item)
            wake = self._wake
            if wake is not None:
                with contextlib.suppress(zenoh.ZError):  # the service is stopping: the item is not wanted
                    wake.put(_ITEM_WAKE, attachment=self._token)

    def _tick_loop(self) -> None:
        """Put a wake every :data:`_TICK` while serving: the main loop's timers and its prompt stop."""
        while self._serving:
            time.sleep(_TICK)
            with self._side_lock:
                if self._wake is not None:
                    self._wake.put(_TICK_WAKE, attachment=self._token)

    def _ask_progress(self, state: PlantState, now: float) -> None:
        """Ask a reconnected sensor what it has sent; the reply arrives as a status message."""
        state.progress_asked(now)
        self.progress_queries += 1
        try:
            self.session.get(PlantKeys.for_plant(state.plant_id).progress, self._on_progress, timeout=_PROGRESS_TIMEOUT)
        except zenoh.ZError as exc:  # the session is closing, or the router is gone again: retried later
            log.info("cannot ask the progress of %s: %s", state.plant_id, exc)

    def _ask_history(self, state: PlantState) -> None:
        """Query the sensor's sample cache of ``state`` (see the module notes); never blocks."""
        self.history_queries += 1
        try:
            self._histories.append(query_history(self.session, PlantKeys.for_plant(state.plant_id).samples))
        except zenoh.ZError as exc:  # the session is closing; Zenoh's own recovery still runs
            log.info("cannot query the sample cache of %s: %s", state.plant_id, exc)

    def put(self, state: PlantState, payloads: list[bytes]) -> None:
        """Put estimates of ``state`` on its publisher (the item handler's outlet). A plant whose sensor's
        token was never seen (and not verified, :meth:`~etpo.observer_service.plant_table.PlantTable.vouched`)
        gets no publisher or route anchor: its estimates are put on the session, with the publisher's
        QoS. Each declaration costs more the more the session holds, so ten thousand forged plants
        would otherwise cost half a minute of CPU."""
        pub = self._publishers.get(state.plant_id)
        if pub is None:
            if not self.items.table.vouched(state.plant_id):
                key = PlantKeys.for_plant(state.plant_id).estimate
                for p in payloads:
                    self.session.put(key, p, congestion_control=zenoh.CongestionControl.DROP)
                return
            pub = self.publisher(state)
        for p in payloads:
            pub.put(p)

    def publisher(self, state: PlantState) -> zenoh.Publisher:
        """The estimate publisher of the plant, declared on first use (from the main loop) with,
        under a pattern, the plant's :func:`~etpo.shared.qos.route_anchor`."""
        pub = self._publishers.get(state.plant_id)
        if pub is None:
            keys = PlantKeys.for_plant(state.plant_id)
            pub = self._publishers[state.plant_id] = estimate_publisher(self.session, keys.estimate)
            if self.keys.is_pattern:
                self._anchors[state.plant_id] = route_anchor(self.session, keys.samples)
        return pub

    def _design_notice(self, plant_id: str, now: float) -> None:
        """Tell the sensor of ``plant_id`` that its samples are refused for their design id: one estimate
        of status ``waiting`` (nothing applied: the initial bracket at t = 0) with this observer's design
        id, on the plant's estimate key (what :class:`~etpo.sensor_service.design_watch.DesignWatch`
        reads). At most once per plant per :data:`_NOTICE_EVERY`, :data:`_NOTICES_PER_S` in all."""
        last = self._notices.get(plant_id)
        if last is not None and now - last < _NOTICE_EVERY:
            return
        second, used = self._notice_budget
        if int(now) != second:
            second, used = int(now), 0
        if used >= _NOTICES_PER_S:
            return
        self._notice_budget = (second, used + 1)
        if len(self._notices) >= 4096:
            self._notices.clear()
        self._notices[plant_id] = now
        sc = self.design.scenario
        msg = EstimateMessage(0, -1, 0.0, EstimateStatus.WAITING, sc.xhat0, sc.xlow0, (sc.xhat0 + sc.xlow0) / 2)
        with contextlib.suppress(zenoh.ZError):
            self.session.put(
                PlantKeys.for_plant(plant_id).estimate,
                encode_estimate(self.design.design_id, msg),
                congestion_control=zenoh.CongestionControl.DROP,
            )
            self.design_notices += 1

    def _drop_plant(self, plant_id: str) -> None:
        """Undeclare the publisher and route anchor of a plant the item handler forgot."""
        for entities in (self._publishers, self._anchors):
            e = entities.pop(plant_id, None)
            if e is not None:
                with contextlib.suppress(zenoh.ZError):  # the session is closing
                    e.undeclare()

    def _done(self, now: float) -> bool:
        """Every plant ended, or its sensor is gone for :attr:`grace`, and nothing has come in for a while.

        A sensor gone for less than the grace may come back (a router restarted, a link restored):
        its plant is waited for. A vanished sensor's samples can still be on their way long after its
        token went: Zenoh sends the token's undeclaration ahead of queued data (control traffic has
        priority), so under a backlog the observer learns of the departure first; and a sample of an
        ended session that contradicts its END withdraws the final estimate. So the service stops only
        once no sample has arrived for :data:`_GONE_GRACE` and its queue is empty.
        """
        if not self.plants:
            return False
        for p in self.plants.values():
            if p.settled:
                continue
            if p.finalized:
                return False  # an unauthenticated END counts once its sensor left (a forged END must not end the run)
            gone = p.gone_at
            if gone is None or now - gone < self.grace:
                return False
        idle = self._idle and not self._side
        return idle and time.monotonic() - self._last_sample >= _GONE_GRACE

    def _save(self) -> None:
        if self.checkpoint is None:
            return
        try:
            save_checkpoint(self.checkpoint, self.design, self.plants)
        except OSError as exc:
            # A full disk must not stop the observer: it keeps observing, without a checkpoint.
            self.checkpoint_errors += 1
            if self.checkpoint_errors == 1:
                log.warning("cannot write checkpoint %s: %s (further failures counted)", self.checkpoint, exc.strerror)
            return
        self.checkpoints_written += 1
        self.items.changed = False

    def run(self) -> dict[str, Any]:
        """Serve until stopped (or, with ``until_end``, until every plant's session is over)."""
        k = self.keys
        self._started = time.monotonic()
        samples = stream_subscriber(self.session, k.samples, zenoh.handlers.FifoChannel(QUEUE_MAX))
        misses = samples.sample_miss_listener(self._on_miss)
        status = stream_subscriber(self.session, k.status, self._on_status)
        alive = self.session.liveliness().declare_subscriber(k.alive_sessions, self._on_alive, history=True)
        with self._side_lock:
            self._wake = wake_publisher(self.session, k.samples)
            for _ in self._side:  # items that came before the wakes could be put
                self._wake.put(_ITEM_WAKE, attachment=self._token)
        ticker = threading.Thread(target=self._tick_loop, name="etpo-observer-ticker", daemon=True)
        if self.restored:
            log.info("restored %d plant(s) from checkpoint %s", len(self.restored), self.checkpoint)
        log.info("following %s (design %s), estimates on %s, %g grid estimates per plant second",
                 k.samples, self.design.design_id, k.estimate, self.items.publish_rate)  # fmt: skip
        self._next_save = time.monotonic() + self.checkpoint_every
        self._next_tick = 0.0
        try:
            self._serving = True
            ticker.start()
            while not self.stop.is_set():
                # Blocks with the GIL released until a sample or a wake comes (at most _TICK).
                if self._step(samples, next_sample(samples, self.idle_spin) if self._idle else None):
                    self.finished = True
                    break
            self._serving = False
            self.items.flush()
            self._save()
            if self.on_finish is not None:
                # Before undeclaring: the summary is safe even if the shutdown then gets stuck.
                self.on_finish(self.summary())
        finally:
            self._serving = False
            if ticker.is_alive():
                ticker.join()
            # Not under the lock: a callback may be waiting in a wake's put on a full channel.
            wake, self._wake = self._wake, None
            # Advanced subscribers before the session (closing with them declared can hang).
            misses.undeclare()
            samples.undeclare()
            status.undeclare()
            alive.undeclare()
            for pub in [wake, *self._publishers.values(), *self._anchors.values()]:
                pub.undeclare()
        return self.summary()

    def _step(self, samples: Any, first: zenoh.Sample | None) -> bool:
        """One turn of the main loop: ``first`` and what else the channel holds (up to
        :data:`_BATCH`), in arrival order, as one batch; then the due timers.

        Returns whether the loop is done (``until_end`` and every plant over).
        """
        now = time.time()
        handle, token = self.items.handle, self._token
        s, taken, sampled = first, 0, False
        self._idle = False
        while taken < _BATCH:
            if s is None:
                s = samples.try_recv()
                if s is None:
                    self._idle = True
                    break
            payload = s.payload.to_bytes()
            taken += 1
            if len(payload) > 1 or s.attachment is None or s.attachment.to_bytes() != token:
                sampled = True
                handle((ITEM_SAMPLE, str(s.key_expr), payload, now, s.source_info), more=True)
            elif payload == _ITEM_WAKE:
                handle(self._side.popleft(), more=True)
            s = None
        if self._histories:
            taken += self._take_histories(handle, _BATCH - taken, now)
        self.items.flush()
        # The turn's bookkeeping after its estimates are out (a lone sample's latency: docs/benchmarks.md).
        if sampled:
            self._last_sample = time.monotonic()
        self._burst += taken
        if self._idle:
            if self._burst >= _BURST_TRIM:
                return_free_memory()  # a backlog this large is gone: give its pages back
            self._burst = 0
        for state in self.items.take_history_wanted():
            self._ask_history(state)
        # Timers at most every _TICK, however fast messages arrive, and only for the plants whose
        # time has come: sweeping every plant at 50 Hz was half of a 1,000-plant observer's CPU.
        if time.monotonic() >= self._next_tick:
            self._next_tick = time.monotonic() + _TICK
            for state in self.items.tick(now):
                self._ask_progress(state, now)
                self.items.schedule(state)
        if self.items.changed and time.monotonic() >= self._next_save:
            self._save()
            self._next_save = time.monotonic() + self.checkpoint_every
        return self.until_end and self._done(now)

    def _take_histories(self, handle: Callable[..., None], budget: int, now: float) -> int:
        """Hand the history replies waiting in the open queries' channels to ``handle`` (at most
        ``budget``, at least one per query so none starves), after the turn's samples: a reply
        fills the gap those samples opened, or is dropped as one the plant has. Closed queries
        are let go. Returns the replies taken."""
        taken, still = 0, []
        for replies in self._histories:
            try:
                while (reply := replies.try_recv()) is not None:
                    if reply.ok is not None:
                        s = reply.ok
                        handle((ITEM_RECOVERED, str(s.key_expr), s.payload.to_bytes(), now, s.source_info), more=True)
                    taken += 1
                    if taken >= budget:
                        break
            except zenoh.ZError:  # the query is over and its channel empty
                continue
            still.append(replies)
        self._histories = still
        return taken

    def outcome(self) -> dict[str, Any] | None:
        """How an ``until_end`` run ended: ``{"code": exit code, "why": [one line per plant not 0]}``;
        ``None`` without ``until_end`` or when stopped (a requested stop exits 0)."""
        if not (self.until_end and self.finished):
            return None
        code, why = until_end_exit({pid: p.summary() for pid, p in self.plants.items()})
        return {"code": code, "why": why}

    def summary(self) -> dict[str, Any]:
        """Everything the observer saw, per plant (written as JSON by ``--summary``)."""
        return {
            "until_end": self.outcome(),
            "role": "observer",
            "design_id": self.design.design_id,
            "following": self.keys.samples,
            **self.items.summary(),
            "restored_plants": self.restored,
            "checkpoints_written": self.checkpoints_written,
            "checkpoint_errors": self.checkpoint_errors,
            "progress_queries": self.progress_queries,
            "history_queries": self.history_queries,
            "design_notices": self.design_notices,
            "queue_max": QUEUE_MAX,
            "wall_seconds": time.monotonic() - self._started,
        }
