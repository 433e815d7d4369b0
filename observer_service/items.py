"""The observer's item handling: queue items in, plant states updated, estimates out; no Zenoh.

The service's Zenoh callbacks turn what arrives into items ``(kind, key, data, arrival wall
time, source)``; :class:`ItemHandler` routes each to the :class:`~etpo.observer_service.state.PlantState`
of its plant (made on its first valid message; :class:`~etpo.observer_service.plant_table.PlantTable`
decides who gets a slot of ``max_plants``, who is forgotten and who gets timer work), hands runs of samples to the batch
engine (:class:`~etpo.observer_service.batch.BatchEngine`, when there is one), maps Zenoh's
publishers to plants for its miss reports, keeps the plants' timers (a heap of due times), and
gives the estimates to an :class:`Outlet` (the service's publishers; a recording one in tests).
It also names the plants whose sensor's cache to query, once per new session or gap. With
stream keys (``--key`` / ``--key-dir``) each plant verifies its messages under its own key, and
a plant id with no key is refused (``auth``): authenticated streams are never mixed with
unauthenticated ones in one observer.
"""

from __future__ import annotations

import heapq
import logging
import math
from collections import Counter
from collections.abc import Callable
from typing import Any, Protocol

from etpo.observer_service.batch import MAX_BATCH, BatchEngine
from etpo.observer_service.plant_table import DEFAULT_IDLE, DORMANT_AFTER, ESTABLISHED_AFTER, PlantTable
from etpo.observer_service.state import PlantState
from etpo.observer_service.validation import AUTH, KEY, RejectLog
from etpo.shared.design_file import Design
from etpo.shared.heap import return_free_memory
from etpo.shared.keys import plant_id_from_key, session_from_alive_key
from etpo.shared.stream_auth import KeyRing
from etpo.shared.telemetry import NullTelemetry, Telemetry
from etpo.shared.wire import DESIGN, EstimateMessage, WireError, decode_sample, decode_sensor_status, encode_estimate

__all__ = [
    "CAPACITY",
    "DEFAULT_MAX_PLANTS",
    "ITEM_ALIVE",
    "ITEM_MISS",
    "ITEM_PROGRESS",
    "ITEM_RECOVERED",
    "ITEM_SAMPLE",
    "ITEM_STATUS",
    "PROBATION",
    "Item",
    "ItemHandler",
    "Outlet",
]

log = logging.getLogger("etpo.observer")

#: Kinds of the items ``(kind, key, data, arrival wall time, source)``; ``ITEM_RECOVERED`` is a
#: sample fetched from the sensor's cache by a history query.
ITEM_SAMPLE, ITEM_STATUS, ITEM_ALIVE, ITEM_MISS, ITEM_PROGRESS, ITEM_RECOVERED = range(6)
Item = tuple[int, str, Any, float, Any]
#: Messages of a plant beyond ``max_plants`` are counted under this reason and dropped.
CAPACITY = "capacity"
#: Valid messages of a plant not yet made (held on probation, or dropped from it) are counted under this.
PROBATION = "probation"
#: The plant table's default size: a fleet's, not an attacker's. Forged plants that pass probation
#: (2 valid messages each, without stream keys) fill at most this many slots, about 6 kB each, and
#: are then refused (``capacity``) or take the slot of the quietest; ``--max-plants`` raises it (a
#: table of 1,000 kept +13 % of memory after such a flood, 10,000 +39-56 %: docs/benchmarks.md).
DEFAULT_MAX_PLANTS = 100
#: Publishers remembered for mapping Zenoh's miss reports to plants, per plant the table holds (a
#: sensor restart adds one).
_SOURCES_PER_PLANT = 4
#: Messages held at most for a plant on probation refused for want of room (the oldest are dropped).
_HELD_MAX = 256
#: Plants forgotten or dropped from probation after which a sweep returns freed memory to the OS.
_TRIM_AFTER = 1000


class Outlet(Protocol):
    """Where a plant's estimates go, already encoded (the service's publishers)."""

    def put(self, state: PlantState, payloads: list[bytes]) -> None: ...


class ItemHandler:
    """Handle the items of every plant one observer follows.

    Parameters
    ----------
    design : Design
    outlet : Outlet
    publish_rate, gap_timeout : float
        As :class:`~etpo.observer_service.state.PlantState` takes them.
    telemetry : Telemetry or NullTelemetry
    max_plants : int
    batched : bool
        Apply in-order samples with the batch engine (off with telemetry, which wants every
        sample, and for designs beyond the engine's layouts).
    plants : dict, optional
        Plant states to continue (a checkpoint).
    keys : KeyRing, optional
        The plants' stream keys (none: every plant unauthenticated).
    attest_limit : bool
        As :class:`~etpo.observer_service.state.PlantState` takes it (only the tests' control turns it off).
    plant_idle : float
        Wall seconds without a valid message after which an unverified plant whose sensor is not
        alive is forgotten (:class:`~etpo.observer_service.plant_table.PlantTable`).
    on_forget : callable, optional
        Called with the id of a plant evicted or forgotten (the service undeclares its publisher).
    now : float
        Wall time the restored ``plants`` count as last heard from.
    on_design_refused : callable, optional
        Called with the plant id and wall time of a sample refused for its design id (the service
        tells the sensor, :mod:`etpo.sensor_service.design_watch`).
    """

    def __init__(
        self,
        design: Design,
        outlet: Outlet,
        *,
        publish_rate: float,
        gap_timeout: float,
        telemetry: Telemetry | NullTelemetry,
        max_plants: int = DEFAULT_MAX_PLANTS,
        batched: bool = True,
        plants: dict[str, PlantState] | None = None,
        keys: KeyRing | None = None,
        attest_limit: bool = True,
        plant_idle: float = DEFAULT_IDLE,
        on_forget: Callable[[str], None] | None = None,
        now: float = 0.0,
        on_design_refused: Callable[[str, float], None] | None = None,
    ) -> None:
        self.keys = KeyRing() if keys is None else keys
        self.attest_limit = attest_limit
        self.design = design
        self.outlet = outlet
        self.publish_rate = publish_rate
        self.gap_timeout = gap_timeout
        self.telemetry = telemetry
        self.max_plants = int(max_plants)
        #: The batch engine (``None``: every sample takes the full path).
        self.batch = BatchEngine.for_design(design) if batched and isinstance(telemetry, NullTelemetry) else None
        self.plants: dict[str, PlantState] = {} if plants is None else plants
        self.table = PlantTable(
            self.max_plants, self._sensor_alive, idle=plant_idle, dormant=gap_timeout + DORMANT_AFTER
        )
        for pid in self.plants:
            self.table.add(pid, now)
        self.on_forget = on_forget
        self.on_design_refused = on_design_refused
        #: Timer turns skipped for dormant plants (no valid message lately, sensor not alive).
        self.dormant_skips = 0
        self.unrouted: Counter[str] = Counter()
        self.zenoh_misses = 0
        self.unmapped_misses = 0
        self.internal_errors = 0
        self.progress_replies = 0
        #: Samples a history query brought that the plant still needed.
        self.recovered = 0
        self._history: dict[str, None] = {}
        #: Plants on probation: the valid messages of a plant not yet made, oldest plant first.
        self._probation: dict[str, list[Item]] = {}
        #: Plants on probation that were established but found the table full (retried at each message).
        self._refused: set[str] = set()
        #: Plants dropped from probation: pushed out by newer ones, or idle.
        self.probation_dropped = 0
        #: Plants forgotten or dropped from probation since freed memory was last returned to the OS.
        self._freed = 0
        #: Something changed since :meth:`saved` (the checkpoint's cue).
        self.changed = False
        self._pending: list[Item] = []
        #: Arrival time of the batch the engine is applying (what its samples touch the table with).
        self._pending_now: float | None = None
        self._sources: dict[tuple[str, int], str] = {}
        #: Per plant, the session and publisher last mapped by the batch engine's samples: the publisher
        #: of one session's in-order samples is mapped once, not read out of every sample again.
        self._mapped: dict[str, tuple[int | None, tuple[str, int]]] = {}
        self._pids: dict[str, str] = {}
        # Timers: a heap of (wall time, plant id) with the latest due time per plant; an entry
        # that no longer matches its plant's due time is stale and skipped when popped.
        self._timers: list[tuple[float, str]] = []
        self._due: dict[str, float] = {}
        self._rejects = RejectLog(log)
        for state in self.plants.values():
            self._keyed(state)
            self.schedule(state)

    # -- items ------------------------------------------------------------------------------
    def handle(self, item: Item, *, more: bool = False) -> None:
        """One item, and a last line of defence: a bug met by it is logged once and counted.

        A sample joins the batch, handled once ``more`` says nothing else is waiting (or the
        batch is full); anything else first lets the batch before it be handled, so every
        plant's items keep their order.
        """
        try:
            if self.batch is not None and item[0] == ITEM_SAMPLE:
                self._pending.append(item)
                if not more or len(self._pending) >= MAX_BATCH:
                    self.flush()
                return
            self.flush()
            self._full_path(item)
        except Exception:
            self._internal_error(item[1])

    def flush(self) -> None:
        """Hand the pending samples to the batch engine; a bug in it is counted, not raised.
        Call it at the end of every turn: a sample handled later must not overtake them."""
        if not self._pending:
            return
        items, self._pending = self._pending, []
        self._pending_now = items[-1][3]
        self.changed = True
        try:
            self.batch.apply(items, self.followed, self._full_path, self)  # type: ignore[union-attr]
        except Exception:
            self._internal_error("a batch of samples")

    def _full_path(self, item: Item) -> None:
        kind, key, data, now, source = item
        self.changed = True
        if kind == ITEM_MISS:
            self._handle_miss(int(data), now, source)
            return
        if kind == ITEM_ALIVE:
            session = session_from_alive_key(key)
            if session is None:
                self.unrouted[KEY] += 1
                self._rejects.note(KEY, key, "not a per-session liveliness key")
                return
        state = self._plant(item)
        if state is None:
            return
        before = (state.sessions, state.gaps)
        rejected = sum(state.status_rejected.values())
        if kind in (ITEM_SAMPLE, ITEM_RECOVERED):
            taken = state.on_sample(data, now) if kind == ITEM_SAMPLE else state.on_recovered(data, now)
            if taken is None:
                return
            self.recovered += kind == ITEM_RECOVERED
            verdict, out = taken
            if verdict.reason is not None:
                self._rejects.note(verdict.reason, key, verdict.detail)
                if verdict.reason == DESIGN and self.on_design_refused is not None:
                    self.on_design_refused(state.plant_id, now)
            else:
                self.table.touch(state.plant_id, now)
                if state.authenticated:  # its tag verified under the plant's key: evicted last
                    self.table.set_verified(state.plant_id)
                self.remember_source(state, source)
            for ev in verdict.released:
                accepted = state.counts["accepted"]
                self.telemetry.received(ev, accepted, sum(state.counts.values()) - accepted)
        elif kind in (ITEM_STATUS, ITEM_PROGRESS):
            out = state.on_status(data, now)
            if sum(state.status_rejected.values()) == rejected:
                self.table.touch(state.plant_id, now)
            if kind == ITEM_PROGRESS:
                self.progress_replies += 1
        else:
            current = session == state.session_id
            out = state.on_alive(bool(data), session, now)
            if data:
                self.table.touch(state.plant_id, now)
            log.info("sensor of %s (session %08x%s) %s", state.plant_id, session,
                     "" if current else ", not the one followed", "is alive" if data else "disappeared")  # fmt: skip
        if (state.sessions, state.gaps) != before and self.table.vouched(state.plant_id):
            # Only a plant something speaks for (its sensor's token, or verified) is worth a query of
            # its sensor's cache: forged plants would mean a query (and a thread) each.
            self._history[state.plant_id] = None
        self.publish(state, out)

    def take_history_wanted(self) -> list[PlantState]:
        """The plants with a new session or gap since the last call, whose sensor's cache the service
        then queries; the replies come back as ``ITEM_RECOVERED`` items (docs/protocol.md)."""
        pids, self._history = self._history, {}
        return [self.plants[p] for p in pids if p in self.plants]

    def _internal_error(self, key: str) -> None:
        """Count a bug met by a message (in an ``except`` block); log the first with its traceback."""
        self.internal_errors += 1
        if self.internal_errors == 1:
            log.exception("internal error on a message for %s (further ones counted)", key)

    # -- plants -----------------------------------------------------------------------------
    def plant_id_of(self, key: str) -> str | None:
        """:func:`~etpo.shared.keys.plant_id_from_key`, remembered for the keys of followed plants (every
        sample asks; the parse is a regex). The keys of a flood of invented ids are parsed, not kept."""
        pid = self._pids.get(key)
        if pid is None:
            pid = plant_id_from_key(key)
            if pid is not None and pid in self.plants:
                if len(self._pids) >= 4 * self.max_plants:
                    self._pids.clear()  # a plant's keys are few; forgotten plants' must not pile up
                self._pids[key] = pid
        return pid

    def followed(self, key: str) -> PlantState | None:
        """The plant ``key`` belongs to if it is already followed (the full path makes new ones)."""
        pid = self.plant_id_of(key)
        return None if pid is None else self.plants.get(pid)

    def _plant(self, item: Item) -> PlantState | None:
        """The state of the plant ``item`` belongs to; ``None`` if there is none (yet).

        A plant is made only once it is established: its sensor's token appeared, or it sent
        :data:`ESTABLISHED_AFTER` valid messages (an invalid message of an unknown plant is counted
        under ``unrouted``). Until then its valid messages are held on probation (a few hundred
        bytes, no timers, no Zenoh declarations, no cache query), then handled in order when it is
        made, so nothing is lost; a one-message flood of invented ids costs little and leaves
        nothing. A full table makes room by evicting a quiet plant (:meth:`PlantTable.victim`).
        """
        kind, key, data, now, _ = item
        pid = self.plant_id_of(key)
        if pid is None:
            self.unrouted[KEY] += 1
            self._rejects.note(KEY, key, "the key names no valid plant id")
            return None
        state = self.plants.get(pid)
        if state is not None:
            return state
        if self.keys.enabled and self.keys.key_for(pid) is None:
            # Before probation and eviction: a plant the observer holds no key for never takes a slot.
            self.unrouted[AUTH] += 1
            self._rejects.note(AUTH, key, f"no stream key for plant {pid} in --key-dir")
            return None
        if not self._valid_first(kind, key, data, now):
            return None
        held = self._probation.pop(pid, None)
        if held is None:
            if len(self._probation) >= self.max_plants:
                self._drop_from_probation(next(iter(self._probation)))  # the oldest newcomer goes
            held = []
        held.append(item)
        if not (kind == ITEM_ALIVE or len(held) >= ESTABLISHED_AFTER):
            self._probation[pid] = held  # reinserted: the table is ordered by the latest message
            return None
        if self._admit(pid, key, now) is None:
            # No room yet: kept (bounded), retried at its next message, so a real plant that arrives
            # right after a flood is followed from its first message once a slot frees up.
            self._refused.add(pid)
            if len(held) > _HELD_MAX:
                self.unrouted[CAPACITY] += len(held) - _HELD_MAX
                held = held[-_HELD_MAX:]
            self._probation[pid] = held
        else:
            self._refused.discard(pid)
            for it in held:  # the plant exists now: the normal path, in arrival order
                try:
                    self._full_path(it)
                except Exception:
                    self._internal_error(it[1])
        return None

    def _admit(self, pid: str, key: str, now: float) -> PlantState | None:
        """Make the state of plant ``pid`` (established), evicting a quiet plant if the table is full."""
        if self.table.full():
            victim = self.table.victim(now)
            if victim is None:
                self._rejects.note(CAPACITY, key, f"already following {self.max_plants} plants (--max-plants)")
                return None
            self.table.evicted += 1
            self.forget(victim)
            if self.table.evicted == 1:
                log.warning("plant table full (--max-plants %d): %s, quiet longest, makes room for %s "
                            "(further evictions counted)", self.max_plants, victim, pid)  # fmt: skip
        state = self._new_plant(pid)
        self.plants[pid] = state
        self.table.add(pid, now)
        log.info("now following plant %s", pid)
        return state

    def _new_plant(self, pid: str) -> PlantState:
        """A new plant's state with its stream key (:meth:`_plant` refused a plant without one)."""
        stream_key = self.keys.key_for(pid)
        return PlantState(
            pid, self.design, publish_rate=self.publish_rate, gap_timeout=self.gap_timeout, key=stream_key,
            attest_limit=self.attest_limit,
        )  # fmt: skip

    def _keyed(self, state: PlantState) -> None:
        """Give a plant restored from a checkpoint its stream key (keys are never in a checkpoint)."""
        state.key = self.keys.key_for(state.plant_id)
        state.authenticated = state.key is not None

    def _valid_first(self, kind: int, key: str, data: Any, item_now: float) -> bool:
        """Whether the first message of an unknown plant is worth a plant: it decodes for this design
        (a sample or status) or is its sensor's token appearing. Counted under ``unrouted`` if not."""
        if kind == ITEM_ALIVE:
            return bool(data)
        if kind == ITEM_MISS:
            return False
        try:
            if kind in (ITEM_SAMPLE, ITEM_RECOVERED):
                decode_sample(data, design_id=self.design.design_id, n_outputs=self.design.system.r)
            else:
                decode_sensor_status(data, design_id=self.design.design_id)
        except WireError as exc:
            if kind != ITEM_RECOVERED:
                self.unrouted[exc.reason] += 1
                self._rejects.note(exc.reason, key, exc.detail)
                pid = plant_id_from_key(key)
                if exc.reason == DESIGN and self.on_design_refused is not None and pid is not None:
                    self.on_design_refused(pid, item_now)
            return False
        return True

    def _sensor_alive(self, pid: str) -> bool:
        state = self.plants.get(pid)
        return state is not None and state.alive is True

    def forget(self, pid: str) -> None:
        """Drop plant ``pid`` altogether: its state, timers and (``on_forget``) its publisher."""
        if self.plants.pop(pid, None) is None:
            return
        self.table.remove(pid)
        self._due.pop(pid, None)
        self._history.pop(pid, None)
        self._mapped.pop(pid, None)
        if self.on_forget is not None:
            self.on_forget(pid)

    def _drop_from_probation(self, pid: str) -> None:
        """Drop a plant on probation; its held messages are counted under :data:`PROBATION` (or
        :data:`CAPACITY` if it was refused for want of room)."""
        self.unrouted[CAPACITY if pid in self._refused else PROBATION] += len(self._probation.pop(pid))
        self._refused.discard(pid)
        self.probation_dropped += 1
        self._freed += 1

    def sweep(self, now: float) -> list[str]:
        """At most every second (:meth:`PlantTable.to_forget`): forget the idle plants, drop the plants
        on probation idle as long, and return freed memory to the OS after a flood's worth; returns
        the ids of the plants forgotten."""
        gone = self.table.to_forget(now)
        if gone is None:
            return []
        for p in [p for p, held in self._probation.items() if now - held[-1][3] >= self.table.idle]:
            self._drop_from_probation(p)
        for pid in gone:
            self.forget(pid)
        self.table.forgotten += len(gone)
        self._freed += len(gone)
        if self._freed >= _TRIM_AFTER:
            self._freed = 0
            return_free_memory()  # a flood's worth freed: give the pages back
        if gone:
            log.info("forgot %d plant(s) with nothing valid for %g s and no live sensor (%s%s)", len(gone),
                     self.table.idle, gone[0], ", ..." if len(gone) > 1 else "")  # fmt: skip
        return gone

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
        gid = source.source_id
        sid = (str(gid.zid), int(gid.eid))
        if sid not in self._sources:
            self._sources[sid] = state.plant_id
            if len(self._sources) > _SOURCES_PER_PLANT * self.max_plants:
                del self._sources[next(iter(self._sources))]
        return sid

    # -- estimates (also the batch engine's outlet) -----------------------------------------
    def put_encoded(self, state: PlantState, payloads: list[bytes], source: Any) -> None:
        """Put estimates of ``state`` encoded elsewhere (the batch engine, one per sample applied), and
        map the publisher of the samples they answer."""
        self.outlet.put(state, payloads)
        if self._pending_now is not None:
            self.table.touch(state.plant_id, self._pending_now)
        mapped = self._mapped.get(state.plant_id)
        if mapped is None or mapped[0] != state.session_id or mapped[1] not in self._sources:
            sid = self.remember_source(state, source)
            if sid is not None:
                self._mapped[state.plant_id] = (state.session_id, sid)

    def publish(self, state: PlantState, messages: list[EstimateMessage]) -> None:
        """Encode and put ``messages`` of ``state`` and reschedule its timers (after anything
        that may have moved it)."""
        self.schedule(state)
        if not messages:
            return
        self.outlet.put(state, [encode_estimate(state.design_id, m) for m in messages])
        for m in messages:
            self.telemetry.estimate(m.t, m.upper, m.lower, m.midpoint)
            self.telemetry.status(m.t, m.status.label)
            self.telemetry.stream(m.t, m.authenticated)

    # -- timers -----------------------------------------------------------------------------
    def schedule(self, state: PlantState) -> None:
        """Put the plant's next tick on the timer heap."""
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

    def due_plants(self, now: float) -> list[PlantState]:
        """The plants whose tick is due at wall time ``now``, taken off the heap. A dormant plant
        (:meth:`PlantTable.dormant_now`) is taken off without a tick: its next message schedules it."""
        out = []
        while self._timers and self._timers[0][0] <= now:
            due, pid = heapq.heappop(self._timers)
            if self._due.get(pid) == due:
                del self._due[pid]
                if self.table.dormant_now(pid, now):
                    self._due[pid] = math.inf  # as if nothing were due until its next message
                    self.dormant_skips += 1
                    continue
                out.append(self.plants[pid])
        return out

    def tick(self, now: float) -> list[PlantState]:
        """Run the due plants' timers; returns those whose sensor's progress should be asked now
        (ask, then call :meth:`PlantState.progress_asked` and :meth:`schedule`)."""
        ask = []
        self.sweep(now)
        for state in self.due_plants(now):
            self.publish(state, state.tick(now))
            if state.progress_query_due(now):
                ask.append(state)
        return ask

    def _unrouted_now(self) -> dict[str, int]:
        """Messages no plant counts, by reason; those still held on probation under :data:`PROBATION`, or
        :data:`CAPACITY` for a plant refused for want of room."""
        out = Counter(self.unrouted)
        for pid, held in self._probation.items():
            out[CAPACITY if pid in self._refused else PROBATION] += len(held)
        return {k: v for k, v in out.items() if v}

    def summary(self) -> dict[str, Any]:
        """The plants' part of the observer's summary."""
        return {
            "plants": {pid: st.summary() for pid, st in sorted(self.plants.items())},
            "unrouted": self._unrouted_now(),
            "max_plants": self.max_plants,
            **self.table.summary(),
            "on_probation": len(self._probation),
            "probation_dropped": self.probation_dropped,
            "dormant_skips": self.dormant_skips,
            "zenoh_misses": self.zenoh_misses,
            "unmapped_misses": self.unmapped_misses,
            "internal_errors": self.internal_errors,
            "progress_replies": self.progress_replies,
            "recovered_by_query": self.recovered,
            "batch": None if self.batch is None else self.batch.summary(),
        }
