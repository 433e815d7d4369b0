"""The observer service's Zenoh shell: subscriptions, callbacks, the queue, timers, publishers.

What is done with each message is :class:`~etpo.observer_service.items.ItemHandler`'s (pure,
no Zenoh); this module moves messages between Zenoh and it. Callbacks copy the payload and
enqueue it with its arrival time, and the main loop hands the items on, so a slow computation
never stalls the network. One exception keeps the latency low: a sample of a plant already
followed, arriving while the main loop is idle (queue empty, lock free, the previous sample not
within :data:`INLINE_MIN_GAP`), is handled in the callback (``inline``): a hand-off to the main
thread costs about as much as handling the sample. Under load every sample goes through the
queue in arrival order. Subscriptions (their QoS is :mod:`etpo.shared.qos`'s):

- samples and sensor status: AdvancedSubscribers with history (a late or restarted observer
  gets the sensor's cache: its samples, its START or END) and recovery (a lost message is
  fetched again); Zenoh's miss reports give a plant's gap up at once. A plant's new session or
  gap has its sensor's sample cache queried once (:func:`~etpo.shared.qos.query_history`): what
  a sensor that started after the observer subscribed sent too early is found that way;
- the per-session liveliness tokens of the sensors (``history=True``), so the observer knows
  which session's sensor is alive.

With a checkpoint file the observer saves every plant's state every ``checkpoint_every`` wall
seconds (and when it stops) and restores it when it starts, so a restarted observer continues
exactly where it was even when the sensor's cache no longer holds the early samples.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh
from zenoh import ext

from etpo.observer_service.checkpoint import load_checkpoint, save_checkpoint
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
from etpo.observer_service.state import PlantState
from etpo.shared.design_file import Design
from etpo.shared.keys import PlantKeys
from etpo.shared.qos import estimate_publisher, query_history, route_anchor, stream_subscriber
from etpo.shared.shutdown import StopFlag
from etpo.shared.telemetry import NullTelemetry, Telemetry

__all__ = [
    "CAPACITY",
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
#: Longest the main loop sleeps without looking at timers (gap timeouts, real-time grid).
_TICK = 0.02
#: Items handled between two ticks, so a flood cannot starve the timers.
_BATCH = 1000
#: With ``until_end``, wall seconds a vanished sensor's END or STOP may still be on its way.
_GONE_GRACE = 0.5
#: Items the main loop's queue holds at most before the callbacks wait (about 300 bytes each).
QUEUE_MAX = 65_536
#: A sample is handled inline only if the previous one arrived at least this long ago (seconds): a
#: denser stream (over ~10,000 samples/s) is left to the main loop, which batches it. A lone
#: sample's round trip on loopback can be shorter than 250 us, so a larger gap sent such quiet
#: streams through the queue.
INLINE_MIN_GAP = 100e-6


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
        Return once every plant seen has ended its session (or its sensor vanished).
    max_plants : int
        Plants followed at most; messages of further plants are counted under ``capacity``.
    checkpoint : Path, optional
        Checkpoint file: restored at start if it exists, written every ``checkpoint_every``
        wall seconds while something changed, and at the end.
    checkpoint_every : float
    on_finish : callable, optional
        Called with the summary when the main loop ends, before anything is undeclared.
    inline : bool
        Handle a sample in the Zenoh callback when the main loop is idle (see the module notes).
    batched : bool
        Apply in-order samples with the batch engine (the default); ``False``: every sample takes
        the full path (the reference the tests compare with). The engine is also off with
        telemetry (the dashboard wants every sample) and for designs beyond its layouts.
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
        max_plants: int = DEFAULT_MAX_PLANTS,
        checkpoint: Path | None = None,
        checkpoint_every: float = 1.0,
        on_finish: Callable[[dict[str, Any]], None] | None = None,
        inline: bool = True,
        batched: bool = True,
    ) -> None:
        self.session = session
        self.design = design
        self.keys = keys
        self.stop = stop
        self.until_end = until_end
        self.checkpoint = checkpoint
        self.checkpoint_every = float(checkpoint_every)
        self.on_finish = on_finish
        self.inline = bool(inline)
        self.inline_samples = 0
        self.backpressure_waits = 0
        self.checkpoints_written = 0
        self.checkpoint_errors = 0
        self.progress_queries = 0
        self.history_queries = 0
        self.restored: list[str] = []
        plants = None
        if checkpoint is not None:
            plants = load_checkpoint(
                checkpoint, design, keys, publish_rate=publish_rate, gap_timeout=gap_timeout, now=time.time()
            )
            self.restored = sorted(plants)
        #: The item handling, pure (no Zenoh): this service is its outlet.
        self.items = ItemHandler(
            design, self, publish_rate=publish_rate, gap_timeout=gap_timeout, telemetry=telemetry,
            max_plants=max_plants, batched=batched, plants=plants,
        )  # fmt: skip
        self.plants = self.items.plants
        # The main loop takes items off the queue only while it holds the lock, and waits for them
        # on ``_wake``: so "queue empty and lock free" means no older item is on its way (a
        # callback may then handle a sample inline without overtaking one).
        self._queue: queue.SimpleQueue[Item] = queue.SimpleQueue()
        self._wake = threading.Event()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._anchors: list[zenoh.Subscriber] = []
        self._started = 0.0
        self._next_tick = 0.0
        self._next_save = 0.0
        # Held by whoever touches the plants: the main loop, or a callback handling a sample inline.
        self._lock = threading.Lock()
        self._serving = False
        self._last_arrival = 0.0
        self._last_sample = 0.0

    # -- callbacks (Zenoh threads): copy and enqueue (or handle a sample inline, see above) ----
    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        now = time.perf_counter()
        gap, self._last_arrival = now - self._last_arrival, now
        # Read-only lookups (the main loop fills both on first contact): a plant not followed
        # yet, or without its estimate publisher, is main-loop work.
        state = self.items.known(key)
        if state is not None:
            self._last_sample = time.monotonic()
            # Never blocks: a busy main loop (lock taken, or items queued) gets the sample queued,
            # and so does a dense stream, which the main loop handles faster in batches.
            if (
                self.inline
                and gap > INLINE_MIN_GAP
                and state.plant_id in self._publishers
                and self._queue.empty()
                and self._lock.acquire(blocking=False)
            ):
                try:
                    if self._serving:
                        self.inline_samples += 1
                        self.items.handle_sample_now(state, key, payload, sample.source_info, time.time())
                        return
                finally:
                    self._lock.release()
        self._enqueue((ITEM_SAMPLE, key, payload, time.time(), sample.source_info))

    def _on_status(self, sample: zenoh.Sample) -> None:
        self._enqueue((ITEM_STATUS, str(sample.key_expr), sample.payload.to_bytes(), time.time(), None))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        self._enqueue((ITEM_ALIVE, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, time.time(), None))

    def _on_miss(self, miss: ext.Miss) -> None:
        self._enqueue((ITEM_MISS, "", miss.nb, time.time(), miss.source))

    def _on_progress(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            self._enqueue((ITEM_PROGRESS, str(reply.ok.key_expr), reply.ok.payload.to_bytes(), time.time(), None))

    def _on_history(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            s = reply.ok
            self._enqueue((ITEM_RECOVERED, str(s.key_expr), s.payload.to_bytes(), time.time(), s.source_info))

    def _enqueue(self, item: tuple[int, str, Any, float, Any]) -> None:
        """Queue an item for the main loop; with :data:`QUEUE_MAX` waiting, wait for room first.

        Backpressure, not loss: a dropped sample would be a gap the sensor's cache can no longer
        fill (Zenoh delivered it), while a callback that waits holds up Zenoh's receive path, so
        the router and then the sensors' publishers (``CongestionControl.BLOCK``) slow down. This
        happens only when the main loop falls that far behind; ``backpressure_waits`` counts it.
        """
        if self._queue.qsize() >= QUEUE_MAX:
            self.backpressure_waits += 1
            while self._queue.qsize() >= QUEUE_MAX and self._serving and not self.stop.is_set():
                time.sleep(0.001)
        self._queue.put(item)
        if not self._wake.is_set():
            self._wake.set()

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
            query_history(self.session, PlantKeys.for_plant(state.plant_id).samples, self._on_history)
        except zenoh.ZError as exc:  # the session is closing; Zenoh's own recovery still runs
            log.info("cannot query the sample cache of %s: %s", state.plant_id, exc)

    def put(self, state: PlantState, payloads: list[bytes]) -> None:
        """Put estimates of ``state`` on its publisher (the item handler's outlet)."""
        pub = self._publishers.get(state.plant_id)
        if pub is None:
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
                self._anchors.append(route_anchor(self.session, keys.samples))
        return pub

    def _done(self, now: float) -> bool:
        """Every plant ended, or its sensor is gone and nothing has come in for a while.

        A vanished sensor's samples can still be on their way long after its token went:
        Zenoh sends the token's undeclaration ahead of queued data (control traffic has priority),
        so under a backlog the observer learns of the departure first. It stops only once no
        sample has arrived for :data:`_GONE_GRACE` and its queue is empty.
        """
        gone_any = False
        for p in self.plants.values():
            if p.finalized:
                continue
            gone = p.gone_at
            if gone is None or now - gone < _GONE_GRACE:
                return False
            gone_any = True
        if not self.plants:
            return False
        return not gone_any or (self._queue.empty() and time.monotonic() - self._last_sample >= _GONE_GRACE)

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
        samples = stream_subscriber(self.session, k.samples, self._on_sample)
        misses = samples.sample_miss_listener(self._on_miss)
        status = stream_subscriber(self.session, k.status, self._on_status)
        alive = self.session.liveliness().declare_subscriber(k.alive_sessions, self._on_alive, history=True)
        if self.restored:
            log.info("restored %d plant(s) from checkpoint %s", len(self.restored), self.checkpoint)
        log.info("following %s (design %s), estimates on %s, %g grid estimates per plant second",
                 k.samples, self.design.design_id, k.estimate, self.items.publish_rate)  # fmt: skip
        self._next_save = time.monotonic() + self.checkpoint_every
        self._next_tick = 0.0
        try:
            self._serving = True
            while not self.stop.is_set():
                self._wake.wait(_TICK)
                self._wake.clear()  # before draining: an item put after this sets it again
                with self._lock:
                    if self._step():
                        break
            with self._lock:
                self._serving = False
                self.items.flush()
                self._save()
                if self.on_finish is not None:
                    # Before undeclaring: the summary is safe even if the shutdown then gets stuck.
                    self.on_finish(self.summary())
        finally:
            self._serving = False
            # Advanced subscribers before the session (closing with them declared can hang).
            misses.undeclare()
            samples.undeclare()
            status.undeclare()
            alive.undeclare()
            for pub in [*self._publishers.values(), *self._anchors]:
                pub.undeclare()
        return self.summary()

    def _step(self) -> bool:
        """One turn of the main loop (under the lock): the queued items, then the due timers.

        Returns whether the loop is done (``until_end`` and every plant over).
        """
        for _ in range(_BATCH):
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            self.items.handle(item, more=not self._queue.empty())
        else:
            self._wake.set()  # items left: the next turn must not wait
        self.items.flush()
        for state in self.items.take_history_wanted():
            self._ask_history(state)
        now = time.time()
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

    def summary(self) -> dict[str, Any]:
        """Everything the observer saw, per plant (written as JSON by ``--summary``)."""
        return {
            "role": "observer",
            "design_id": self.design.design_id,
            "following": self.keys.samples,
            **self.items.summary(),
            "restored_plants": self.restored,
            "checkpoints_written": self.checkpoints_written,
            "checkpoint_errors": self.checkpoint_errors,
            "progress_queries": self.progress_queries,
            "history_queries": self.history_queries,
            "inline_samples": self.inline_samples,
            "backpressure_waits": self.backpressure_waits,
            "queue_max": QUEUE_MAX,
            "wall_seconds": time.monotonic() - self._started,
        }
