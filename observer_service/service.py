"""The observer service: subscribe to samples, keep a bracket observer per plant, publish estimates.

Zenoh callbacks copy the payload and enqueue it (with its arrival time); the main loop does the
work, so a slow computation never stalls the network. Samples are handled by the batch engine
(:class:`~etpo.observer_service.batch.BatchEngine`, a collaborator: the samples of a turn of the
loop together, a lone sample as a batch of one) where their plant allows it, and by the plant
state's full path otherwise. One exception keeps the latency low: a
sample of a plant already followed, arriving while the main loop is idle (its queue empty and
its lock free, the previous sample not within :data:`INLINE_MIN_GAP`), is handled at once in
the callback (``inline``). A hand-off to the main thread
costs about as much as handling the sample (a thread wake-up and a GIL switch, ~100 us here);
handling it in place is bounded work (decode, two small matrix products, a non-blocking ``put``
with ``CongestionControl.DROP``) and never waits: if the main loop holds the lock or has items
queued, the callback enqueues as before, so under load every sample goes through the queue in
arrival order and the network thread is never held for more than one sample. Subscriptions:

- samples: ``zenoh.ext`` AdvancedSubscriber with history (``detect_late_publishers``: an
  observer that starts or restarts late receives the sensor's cache) and recovery (heartbeats:
  a lost sample is fetched from the cache);
- sensor status: AdvancedSubscriber with history, so a late observer learns the session's
  START or END, and recovery, so a status lost in flight (a router restart) comes back;
- the per-session liveliness tokens of the sensors (``history=True``: tokens already alive are
  reported), so the observer knows which session's sensor is alive.

Each plant id gets its own :class:`~etpo.observer_service.state.PlantState` on first contact, so one
process serves one plant (``--plant-id``) or every plant matching a pattern (``--plants``), up
to ``max_plants``: messages of further plants are counted under ``capacity`` and dropped, so a
flood of invented plant ids cannot grow memory without bound.

Zenoh's miss detection reports samples lost for good per publisher; the observer maps each
publisher to its plant from the samples' source and gives that plant's gap up at once.

With a checkpoint file the observer saves every plant's state every ``checkpoint_every`` wall
seconds (and when it stops) and restores it when it starts, so a restarted observer continues
exactly where it was even when the sensor's cache no longer holds the early samples.
"""

from __future__ import annotations

import heapq
import logging
import math
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh
from zenoh import ext

from etpo.observer_service.batch import MAX_BATCH, BatchEngine
from etpo.observer_service.checkpoint import load_checkpoint, save_checkpoint
from etpo.observer_service.state import PlantState
from etpo.observer_service.validation import KEY, RejectLog
from etpo.shared.design_file import Design
from etpo.shared.keys import PlantKeys, plant_id_from_key, session_from_alive_key
from etpo.shared.qos import stream_subscriber
from etpo.shared.shutdown import StopFlag
from etpo.shared.telemetry import NullTelemetry, Telemetry
from etpo.shared.wire import EstimateMessage, encode_estimate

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

#: Kinds of the queue items ``(kind, key, data, arrival wall time, source)``.
ITEM_SAMPLE, ITEM_STATUS, ITEM_ALIVE, ITEM_MISS, ITEM_PROGRESS = range(5)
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
#: denser stream (over ~4,000 samples/s) is left to the main loop, which batches it.
INLINE_MIN_GAP = 250e-6
#: Messages of a plant beyond ``max_plants`` are counted under this reason and dropped.
CAPACITY = "capacity"
DEFAULT_MAX_PLANTS = 10_000
#: Publishers remembered for mapping Zenoh's miss reports to plants (a sensor restart adds one).
_SOURCES_MAX = 4 * DEFAULT_MAX_PLANTS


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
        self.publish_rate = publish_rate
        self.gap_timeout = gap_timeout
        self.telemetry = telemetry
        self.stop = stop
        self.until_end = until_end
        self.max_plants = int(max_plants)
        self.checkpoint = checkpoint
        self.checkpoint_every = float(checkpoint_every)
        self.on_finish = on_finish
        self.inline = bool(inline)
        quiet = isinstance(telemetry, NullTelemetry)
        #: The batch engine (``None``: every sample takes the full path).
        self.batch = BatchEngine.for_design(design) if batched and quiet else None
        self._pending: list[tuple[int, str, Any, float, Any]] = []
        self.inline_samples = 0
        self.backpressure_waits = 0
        self.checkpoints_written = 0
        self.checkpoint_errors = 0
        self.internal_errors = 0
        self.progress_queries = 0
        self.progress_replies = 0
        self.plants: dict[str, PlantState] = {}
        self.restored: list[str] = []
        if checkpoint is not None:
            self.plants = load_checkpoint(
                checkpoint, design, keys, publish_rate=publish_rate, gap_timeout=gap_timeout, now=time.time()
            )
            self.restored = sorted(self.plants)
        self.unrouted: Counter[str] = Counter()
        self.zenoh_misses = 0
        self.unmapped_misses = 0
        # The main loop takes items off the queue only while it holds the lock, and waits for them
        # on ``_wake``: so "queue empty and lock free" means no older item is on its way (a
        # callback may then handle a sample inline without overtaking one).
        self._queue: queue.SimpleQueue[tuple[int, str, Any, float, Any]] = queue.SimpleQueue()
        self._wake = threading.Event()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._sources: dict[tuple[str, int], str] = {}
        self._pids: dict[str, str | None] = {}
        # Timers: a heap of (wall time, plant id) with the latest due time per plant; an entry
        # that no longer matches its plant's due time is stale and skipped when popped.
        self._timers: list[tuple[float, str]] = []
        self._due: dict[str, float] = {}
        self._rejects = RejectLog(log)
        self._started = 0.0
        self._changed = False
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
        pid = self._pids.get(key)
        if pid is not None and pid in self.plants:
            self._last_sample = time.monotonic()
            # Never blocks: a busy main loop (lock taken, or items queued) gets the sample queued,
            # and so does a dense stream, which the main loop handles faster in batches.
            if (
                self.inline
                and gap > INLINE_MIN_GAP
                and pid in self._publishers
                and self._queue.empty()
                and self._handle_inline(pid, key, payload, sample)
            ):
                return
        self._enqueue((ITEM_SAMPLE, key, payload, time.time(), sample.source_info))

    def _handle_inline(self, pid: str, key: str, payload: bytes, sample: zenoh.Sample) -> bool:
        """Handle the sample in the callback if the lock is free; ``False``: queue it instead."""
        if not self._lock.acquire(blocking=False):
            return False
        try:
            if not self._serving:
                return False
            self.inline_samples += 1
            if self.batch is not None:  # nothing is pending: the main loop is between turns
                try:
                    if self.batch.apply_one(key, payload, sample.source_info, self._followed, self):
                        self._changed = True
                        return True
                except Exception:
                    self._internal_error(key)  # the sample is dropped, and counted
                    return True
            self._handle_safely((ITEM_SAMPLE, key, payload, time.time(), sample.source_info))
            return True
        finally:
            self._lock.release()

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

    def plant_id_of(self, key: str) -> str | None:
        """:func:`~etpo.shared.keys.plant_id_from_key`, remembered (every sample asks; the parse is a regex)."""
        pid = self._pids.get(key)
        if pid is None and key not in self._pids:
            if len(self._pids) >= 4 * self.max_plants:
                self._pids.clear()  # invented keys must not grow it without bound
            pid = self._pids[key] = plant_id_from_key(key)
        return pid

    # -- main loop --------------------------------------------------------------------------
    def _plant(self, key: str) -> PlantState | None:
        """The state of the plant ``key`` belongs to (made on first contact), ``None`` if refused."""
        pid = self.plant_id_of(key)
        if pid is None:
            self.unrouted[KEY] += 1
            self._rejects.note(KEY, key, "the key names no valid plant id")
            return None
        state = self.plants.get(pid)
        if state is None:
            if len(self.plants) >= self.max_plants:
                self.unrouted[CAPACITY] += 1
                self._rejects.note(CAPACITY, key, f"already following {self.max_plants} plants (--max-plants)")
                return None
            state = PlantState(pid, self.design, publish_rate=self.publish_rate, gap_timeout=self.gap_timeout)
            self.plants[pid] = state
            log.info("now following plant %s", pid)
        return state

    def _handle(self, item: tuple[int, str, Any, float, Any]) -> None:
        """One queue item: a sample joins the batch (handled when the queue is empty or the batch
        full), anything else first lets the batch before it be handled, so every plant's items
        keep their order."""
        if self.batch is not None and item[0] == ITEM_SAMPLE:
            self._pending.append(item)
            if len(self._pending) >= MAX_BATCH or self._queue.empty():
                self._flush_batch()
            return
        self._flush_batch()
        self._handle_item(item)

    def _flush_batch(self) -> None:
        """Hand the pending samples to the batch engine; a bug in it is counted, not raised (the
        main loop, and the item that triggered the flush, go on). Pending samples never outlive
        a turn of the main loop: a sample handled inline after it must not overtake them."""
        if not self._pending:
            return
        items, self._pending = self._pending, []
        self._changed = True
        try:
            self.batch.apply(items, self._followed, self._handle_item, self)  # type: ignore[union-attr]
        except Exception:
            self._internal_error("a batch of samples")

    def _followed(self, key: str) -> PlantState | None:
        """The plant ``key`` belongs to if it is already followed (else the full path makes it)."""
        pid = self.plant_id_of(key)
        return None if pid is None else self.plants.get(pid)

    def put_encoded(self, state: PlantState, payloads: list[bytes], source: Any) -> None:
        """Put estimates of ``state`` encoded elsewhere (the batch engine's :class:`Outlet
        <etpo.observer_service.batch.Outlet>`), and map the publisher of their samples."""
        pub = self.publisher(state)
        for p in payloads:
            pub.put(p)
        self.remember_source(state, source)

    def _handle_item(self, item: tuple[int, str, Any, float, Any]) -> None:
        """The full path of one item."""
        kind, key, data, now, source = item
        self._changed = True
        if kind == ITEM_MISS:
            self._handle_miss(int(data), now, source)
            return
        if kind == ITEM_ALIVE:
            session = session_from_alive_key(key)
            if session is None:
                self.unrouted[KEY] += 1
                self._rejects.note(KEY, key, "not a per-session liveliness key")
                return
        state = self._plant(key)
        if state is None:
            return
        if kind == ITEM_SAMPLE:
            verdict, out = state.on_sample(data, now)
            if verdict.reason is not None:
                self._rejects.note(verdict.reason, key, verdict.detail)
            else:
                self.remember_source(state, source)
            for ev in verdict.released:
                accepted = state.counts["accepted"]
                self.telemetry.received(ev, accepted, sum(state.counts.values()) - accepted)
        elif kind in (ITEM_STATUS, ITEM_PROGRESS):
            out = state.on_status(data, now)
            if kind == ITEM_PROGRESS:
                self.progress_replies += 1
        else:
            current = session == state.session_id
            out = state.on_alive(bool(data), session, now)
            log.info(
                "sensor of %s (session %08x%s) %s",
                state.plant_id,
                session,
                "" if current else ", not the one followed",
                "is alive" if data else "disappeared",
            )
        self.publish(state, out)

    def _ask_progress(self, state: PlantState, now: float) -> None:
        """Ask a reconnected sensor what it has sent; the reply arrives as a status message."""
        state.progress_asked(now)
        self.progress_queries += 1
        try:
            self.session.get(PlantKeys.for_plant(state.plant_id).progress, self._on_progress, timeout=_PROGRESS_TIMEOUT)
        except zenoh.ZError as exc:  # the session is closing, or the router is gone again: retried later
            log.info("cannot ask the progress of %s: %s", state.plant_id, exc)

    def _handle_safely(self, item: tuple[int, str, Any, float, Any]) -> None:
        """:meth:`_handle`, and a last line of defence: a bug met by one message is logged with
        its traceback once and counted, and the observer goes on with the next message."""
        try:
            self._handle(item)
        except Exception:
            self._internal_error(item[1])

    def _internal_error(self, key: str) -> None:
        """Count a bug met by a message (in an ``except`` block); log the first with its traceback."""
        self.internal_errors += 1
        if self.internal_errors == 1:
            log.exception("internal error on a message for %s (further ones counted)", key)

    def _handle_miss(self, count: int, now: float, source: Any) -> None:
        self.zenoh_misses += count
        pid = None if source is None else self._sources.get((str(source.zid), int(source.eid)))
        state = None if pid is None else self.plants.get(pid)
        if state is None:
            self.unmapped_misses += count
            log.warning("zenoh reports %d sample(s) lost for good from a publisher of no known plant", count)
            return
        log.warning(
            "zenoh reports %d sample(s) of %s lost for good (no longer in the sensor's cache)", count, state.plant_id
        )
        self.publish(state, state.on_miss(count, now))

    def remember_source(self, state: PlantState, source: Any) -> tuple[str, int] | None:
        """Map the publisher of an accepted sample to its plant (for Zenoh's miss reports);
        returns the publisher's id, ``None`` if the sample carries none."""
        if source is None or source.source_id is None:
            return None
        sid = (str(source.source_id.zid), int(source.source_id.eid))
        if sid not in self._sources:
            self._sources[sid] = state.plant_id
            if len(self._sources) > _SOURCES_MAX:
                del self._sources[next(iter(self._sources))]
        return sid

    def publisher(self, state: PlantState) -> zenoh.Publisher:
        """The estimate publisher of the plant (declared on first use, from the main loop)."""
        pub = self._publishers.get(state.plant_id)
        if pub is None:
            # DROP: an estimate is superseded by the next one; a slow consumer must not stall the observer.
            pub = self.session.declare_publisher(
                PlantKeys.for_plant(state.plant_id).estimate,
                congestion_control=zenoh.CongestionControl.DROP,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._publishers[state.plant_id] = pub
        return pub

    def _schedule(self, state: PlantState) -> None:
        """Put the plant's next tick on the timer heap (after anything that may have moved it)."""
        pid = state.plant_id
        due = state.tick_due()
        if self._due.get(pid) == due:
            return
        self._due[pid] = due
        if due < math.inf:
            heapq.heappush(self._timers, (due, pid))
            if len(self._timers) > 4 * len(self.plants) + 1024:
                # Stale entries pile up only under constant rescheduling: rebuild from the truth.
                self._timers = [(d, p) for p, d in self._due.items() if d < math.inf]
                heapq.heapify(self._timers)

    def _due_plants(self, now: float) -> list[PlantState]:
        """The plants whose tick is due at wall time ``now``, taken off the heap."""
        out = []
        while self._timers and self._timers[0][0] <= now:
            due, pid = heapq.heappop(self._timers)
            if self._due.get(pid) == due:
                del self._due[pid]
                out.append(self.plants[pid])
        return out

    def publish(self, state: PlantState, messages: list[EstimateMessage]) -> None:
        """Encode and put ``messages`` of ``state`` and reschedule its timers (after anything
        that may have moved it)."""
        self._schedule(state)
        if not messages:
            return
        pub = self.publisher(state)
        for m in messages:
            pub.put(encode_estimate(state.design_id, m))
            self.telemetry.estimate(m.t, m.upper, m.lower, m.midpoint)
            self.telemetry.status(m.t, m.status.label)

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
        self._changed = False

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
            for state in self.plants.values():
                self._schedule(state)
        log.info(
            "following %s (design %s), estimates on %s, %g grid estimates per plant second",
            k.samples,
            self.design.design_id,
            k.estimate,
            self.publish_rate,
        )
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
                self._flush_batch()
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
            for pub in self._publishers.values():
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
            self._handle_safely(item)
        else:
            self._wake.set()  # items left: the next turn must not wait
        self._flush_batch()
        now = time.time()
        # Timers at most every _TICK, however fast messages arrive, and only for the plants whose
        # time has come: sweeping every plant at 50 Hz was half of a 1,000-plant observer's CPU.
        if time.monotonic() >= self._next_tick:
            self._next_tick = time.monotonic() + _TICK
            for state in self._due_plants(now):
                self.publish(state, state.tick(now))
                if state.progress_query_due(now):
                    self._ask_progress(state, now)
                    self._schedule(state)
        if self._changed and time.monotonic() >= self._next_save:
            self._save()
            self._next_save = time.monotonic() + self.checkpoint_every
        return self.until_end and self._done(now)

    def summary(self) -> dict[str, Any]:
        """Everything the observer saw, per plant (written as JSON by ``--summary``)."""
        return {
            "role": "observer",
            "design_id": self.design.design_id,
            "following": self.keys.samples,
            "plants": {pid: st.summary() for pid, st in sorted(self.plants.items())},
            "unrouted": dict(self.unrouted),
            "max_plants": self.max_plants,
            "zenoh_misses": self.zenoh_misses,
            "unmapped_misses": self.unmapped_misses,
            "restored_plants": self.restored,
            "checkpoints_written": self.checkpoints_written,
            "checkpoint_errors": self.checkpoint_errors,
            "internal_errors": self.internal_errors,
            "progress_queries": self.progress_queries,
            "progress_replies": self.progress_replies,
            "inline_samples": self.inline_samples,
            "batch": None if self.batch is None else self.batch.summary(),
            "backpressure_waits": self.backpressure_waits,
            "queue_max": QUEUE_MAX,
            "wall_seconds": time.monotonic() - self._started,
        }
