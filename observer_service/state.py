"""Per-plant observer state: the bracket observer of the current sensor session and its status.

:class:`PlantState` is pure (no Zenoh, no clock of its own): the service feeds it payloads,
sensor status messages and liveliness changes with the wall time they arrived, and publishes
the :class:`~etpo.shared.wire.EstimateMessage` values it returns. One observer process keeps one
``PlantState`` per plant id it follows.

Estimates are produced

- at every applied sample ``t_k`` (after holding the new sample),
- on the plant-time grid ``t = j / rate`` (``rate`` from ``--publish-rate``): grid points
  before ``t_k`` are produced just before sample ``k`` is applied, so at ``--speed 0`` the grid
  is filled in order as samples arrive; at a finite speed the START message's clock mapping
  ``t = (wall - wall0) * speed`` also produces the grid points whose time has passed, lagging
  :data:`REALTIME_LAG` wall seconds behind so that a sample in flight is rarely overtaken.
  Such real-time grid estimates assume that no sample is on its way; when one arrives for a
  time the grid has already passed (a slow link, a late sensor), the grid points after it are
  computed and published again with the sample applied, and ``overtaken`` counts the event.
  The last estimate published for a time is the right one;
- whenever the status changes (gap, stale, ...), at the observer's current time;
- once at the end of the session (END or STOP), at its final time, with status ``ended``.

Sessions. Every sample and status names its sensor session; one ``PlantState`` follows one
session at a time and never mixes two: the observer, the sequence numbers, the grid and the
liveliness all belong to the session (:class:`_Session`) and are replaced with it. A new
session replaces the current one only

- on first contact (no session yet),
- on its START (a sensor sends START before its first sample; START is cached, so a late
  observer gets it too), or any status when the current session has applied nothing,
- on its ``seq = 0`` sample once the current session is over: ended, or its sensor gone.

With the plant's key a session is dated: every status carries its sensor's start time ``wall0`` under the
tag, and a session that began no later than the latest one followed (a recorded earlier session, or a sensor
clock stepped back) replaces nothing, live or not; a session that began later replaces the one followed by any
of its statuses, and its samples wait (parked) for one.

A sample of an unannounced session while the current one is live is refused (``session``)
but held (at most :data:`PARKED_MAX`): if that session's START follows -- it travels on
another key and can be overtaken -- the held samples are taken back and applied. Each switch
is logged and kept in :attr:`PlantState.switches`; replacing a session whose sensor was still
alive is logged as a warning (two sensors on one plant id, or forged messages: restricting who
may publish is the access control's job, see ``deploy/zenoh/router-secure.json5``). Samples
and status of replaced sessions are refused.

Authentication, conflicts, attestations (docs/protocol.md). With the plant's stream key every
sample and status must carry a valid tag (:mod:`etpo.shared.stream_auth`), or it is counted
under ``auth`` and dropped; without one the plant runs unauthenticated (development), and
every estimate says so in its own field. A *conflict* -- a sequence number received again with
other content, a sample after the announced last one, an END below what was received, a START
of another session while the current one is live (verified or not: a replayed START verifies) --
is counted, logged once, and withdraws the plant's guarantee (``not_guaranteed_because``) until a
new session starts whose START verified under the key and began after the latest session followed; the status
change is published at once, so a final estimate a forged END made is withdrawn when the real
stream contradicts it (``--until-end`` waits, without a key, for the ended sensor's token to go:
:attr:`PlantState.settled`, and exits 4 for a session that ended after a conflict). Silence is
evidence only up to what the sensor attests: every sample, ATTEST (sent every
``--attest-period`` while nothing else goes out), RUNNING, END and STOP says the sensor checked
its law up to its plant time; estimates later than that plus the law's check period are
``unproven``, and published again with the current status once an attestation covers them.

Reconnections. When the current session's sensor vanishes (its per-session token goes: a
router restart, a cut link) and comes back, the samples it sent meanwhile may be sitting in
its cache, not yet recovered: silence no longer means "nothing happened". The status stays
``gap`` until the sensor's progress reply (``RUNNING`` with its last sequence number, asked
by the service on ``etpo/<id>/sensor/progress``) shows what is missing, or an in-order sample
arrives; the missing samples then close the gap as they are recovered (or are lost).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import asdict, dataclass, field
from typing import Any, NamedTuple

from etpo.observer_service.exits import CONFLICTED, WITHDRAWN
from etpo.observer_service.validation import AUTH, CONFLICT, HORIZON, SESSION, SampleStream, StreamError
from etpo.shared import laws
from etpo.shared.design_file import Design
from etpo.shared.event_law import (
    REASON_NAMES,
    TRIGGER_ASSUMPTION,
    TRIGGER_DEADBAND,
    TRIGGER_LATE,
    TRIGGER_PERIODIC,
    Event,
)
from etpo.shared.observer import BracketObserver, Estimate
from etpo.shared.stream_auth import StreamKey, verify
from etpo.shared.wire import (
    EstimateMessage,
    EstimateStatus,
    SensorState,
    SensorStatus,
    WireError,
    WireSample,
    decode_sample,
    decode_sensor_status,
)

__all__ = [
    "PARKED_MAX",
    "PROGRESS_RETRY",
    "REALTIME_LAG",
    "SNAPSHOT_VERSION",
    "SWITCH_LOG_SIZE",
    "UNCERTIFIED_REASONS",
    "InOrder",
    "PlantState",
    "SessionSwitch",
    "Verdict",
    "uncertified_reasons",
]

log = logging.getLogger("etpo.observer")

#: Wall seconds the real-time grid stays behind the sensor's clock.
REALTIME_LAG = 0.1
#: Trigger reasons whose sample does not certify that y stayed in the band until then: the
#: periodic and deadband policies do not keep the event law's band, and LATE means y left it
#: during the minimum inter-event time.
UNCERTIFIED_REASONS = frozenset({TRIGGER_PERIODIC, TRIGGER_DEADBAND, TRIGGER_LATE, TRIGGER_ASSUMPTION})
#: What a sample can leave uncertified under a law without a band (``periodic``): its observer assumes no band
#: between samples (the open-loop interval model), only the held input within its input band, so a failed
#: declared assumption does, and a ``late`` sample (an input departure the minimum inter-event time held back).
_BANDLESS_UNCERTIFIED = frozenset({TRIGGER_LATE, TRIGGER_ASSUMPTION})

#: Listed in ``not_guaranteed_because`` when the sensor's status says its settings are not certified.
_NOT_CERTIFIED = "sensor not certified"
#: Listed in ``not_guaranteed_because`` when the propagated bracket stopped being finite.
_NONFINITE = "non-finite estimate"


def uncertified_reasons(design: Design) -> frozenset[int]:
    """The trigger reasons whose sample withdraws the guarantee under ``design``'s law
    (:data:`UNCERTIFIED_REASONS`; under the ``periodic`` law, a failed assumption or a late sample)."""
    return UNCERTIFIED_REASONS if laws.has_band(design.law) else _BANDLESS_UNCERTIFIED


#: Statuses an attestation limits (later estimates are UNPROVEN instead).
_PROVEN = (EstimateStatus.GUARANTEED, EstimateStatus.ENDED)
#: Plant-time round-off allowed between an estimate's time and the attested time.
_ATTEST_TOL = 1e-9
#: Session switches kept in :attr:`PlantState.switches` (the count covers all of them).
SWITCH_LOG_SIZE = 16
#: Replaced session ids remembered (their late messages are refused) and liveliness reports
#: kept for sessions that are not (yet) the current one.
_RETIRED_MAX = 64
_ALIVE_OTHER_MAX = 16
#: Samples of not-yet-announced sessions held for their START (all such sessions together): a
#: restarted sensor's first samples can overtake its START (they travel on another key).
PARKED_MAX = 256
#: Sensor absences kept per session (the count covers all of them).
_OUTAGE_LOG_SIZE = 16
#: Samples applied from history queries remembered until their live copy comes (see on_recovered).
_RECOVERED_MAX = 4096
#: Wall seconds between progress queries while a reconnected sensor has not answered.
PROGRESS_RETRY = 1.0
#: Version of :meth:`PlantState.snapshot`'s layout.
SNAPSHOT_VERSION = 1
#: The plant's counters a snapshot keeps as they are.
_SNAPSHOT_COUNTS = ("sessions", "estimates_published", "overtaken", "zenoh_missed")
_tuple_new = tuple.__new__


class InOrder(NamedTuple):
    """Where a plant's next samples may be applied in bulk (:mod:`etpo.observer_service.batch`).

    A sample may be applied in bulk when doing so changes nothing but the bracket, the sequence
    number and the counters: it has the next sequence number ``next_seq`` of session ``session``,
    a time in ``[t_from, t_max]`` (no real-time grid point and no horizon before it), and a
    trigger reason that adds nothing to ``uncertified``. Its estimate then carries ``status``.
    ``t``, ``q`` and ``c`` are the observer's time, bracket and held forcing (in its dynamics'
    coordinates, :attr:`BracketObserver.state <etpo.shared.observer.BracketObserver.state>`),
    from which the samples are propagated; hand the result to :meth:`PlantState.take_in_order` before anything
    else touches the plant (a window is a view of the plant's state at one moment, not a copy
    kept in step).
    """

    session: int
    next_seq: int
    t_from: float
    t_max: float
    status: EstimateStatus
    uncertified: tuple[str, ...]
    t: float
    q: list[Any]
    c: list[Any]
    #: The plant's :func:`uncertified_reasons`.
    uncertifying: frozenset[int]

    def takes(self, seq: int, t: float, reason: int) -> bool:
        """Sample ``seq`` at ``t`` may be applied in bulk (given the samples before it were)."""
        return (
            seq == self.next_seq
            and self.t_from <= t <= self.t_max
            and not (reason in self.uncertifying and REASON_NAMES.get(reason) not in self.uncertified)
        )


@dataclass(frozen=True)
class Verdict:
    """What happened to one payload: ``accepted`` events released, or a rejection ``reason``."""

    released: tuple[Event, ...] = ()
    reason: str | None = None
    detail: str = ""


@dataclass(frozen=True)
class SessionSwitch:
    """One replacement of the sensor session an observer follows.

    Attributes
    ----------
    old, new : int or None
        Session ids (``old`` is ``None`` on first contact).
    why : str
        ``"first contact"``, ``"start"`` (the new session's START), ``"status"`` (a status of
        the new session while the old one had applied nothing) or ``"seq 0"`` (its first
        sample, once the old session was over).
    wall : float
        Wall time of the switch.
    old_applied : int
        Samples the old session had applied.
    old_status : str
        The old session's status just before the switch.
    old_live : bool
        The old session's sensor was still alive and had not ended (a warning).
    """

    old: int | None
    new: int
    why: str
    wall: float
    old_applied: int = 0
    old_status: str = "waiting"
    old_live: bool = False


@dataclass
class _Session:
    """Everything that belongs to one sensor session and is thrown away with it."""

    id: int
    observer: BracketObserver
    stream: SampleStream
    start: SensorStatus | None = None
    end: SensorStatus | None = None
    uncertified: list[str] = field(default_factory=list)
    applied_seq: int = -1
    next_grid: int = 0
    finalized: bool = False
    final: Estimate | None = None
    #: The session's liveliness token: present (True), gone (False), not heard of (None).
    alive: bool | None = None
    gone_at: float | None = None
    vanished: int = 0
    #: The sensor came back after vanishing: what it sent meanwhile is unknown until its
    #: progress reply (or an in-order sample) says; wall time the progress was last asked.
    resync: bool = False
    progress_asked: float | None = None
    #: ``[gone, back]`` wall times of the sensor's absences (``back`` is ``None`` while gone).
    outages: list[list[float | None]] = field(default_factory=list)
    #: Plant time up to which the sensor attested checking its law (samples, ATTEST, END, ...).
    attested: float = float("-inf")
    #: First grid index published ``unproven`` and not yet published again (``None``: none).
    unproven_grid: int | None = None


class PlantState:
    """The observer of one plant across sensor sessions.

    Parameters
    ----------
    plant_id : str
    design : Design
        The design every sample of this plant must match (id and dimensions).
    publish_rate : float
        Grid estimates per plant second; 0 disables the grid.
    gap_timeout : float
        Wall seconds before a gap in sequence numbers is declared a loss.
    key : StreamKey, optional
        The plant's stream key: every sample and status must verify under it (``None``:
        unauthenticated, development).
    attest_limit : bool
        Estimates later than the sensor's last attestation are ``unproven`` (the default). ``False``
        takes silence as checked, as version 2 did: only the tests' control case turns it off.
    """

    def __init__(
        self,
        plant_id: str,
        design: Design,
        *,
        publish_rate: float,
        gap_timeout: float,
        key: StreamKey | None = None,
        attest_limit: bool = True,
    ) -> None:
        self.plant_id = plant_id
        self.key = key
        #: Every message is verified under the plant's key (the estimates' ``authenticated`` field).
        self.authenticated = key is not None
        self.attest_limit = attest_limit
        #: Why the guarantee is withdrawn after a conflict (``None``: no conflict since the last
        #: authenticated session start); logged once per conflict kind.
        self.conflict: str | None = None
        self._conflicts_logged: set[str] = set()
        #: The start time (``wall0``) of the latest session followed, signed under the key: there, a session that
        #: began no later is a replay (or its sensor's clock stepped back) and never replaces the one followed.
        self._wall0_floor = -math.inf
        self._older_logged = False
        self.design = design
        self.design_id = design.design_id
        self.uncertifying = uncertified_reasons(design)
        self.r = design.system.r
        self.grid_step = 1.0 / publish_rate if publish_rate > 0 else None
        self.gap_timeout = gap_timeout
        self.counts: Counter[str] = Counter()
        self.status_rejected: Counter[str] = Counter()
        self.sessions = 0
        self.switches: list[SessionSwitch] = []
        self.estimates_published = 0
        self.overtaken = 0
        self.zenoh_missed = 0
        self._retired: dict[int, None] = {}  # insertion-ordered set, oldest first
        self._alive_other: dict[int, bool] = {}
        self._alive_default: bool | None = None
        self._parked: dict[int, list[Event]] = {}
        self._parked_count = 0
        self.unparked = 0
        self._backlog: list[Event] = []
        self._s: _Session | None = None
        self._last_status: EstimateStatus | None = None

    # -- sessions ---------------------------------------------------------------------------
    def _is_finished(self, s: _Session) -> bool:
        return s.finalized or s.end is not None

    def _is_over(self, s: _Session) -> bool:
        """The session will send nothing more: it ended, or its sensor is gone."""
        return self._is_finished(s) or s.alive is False

    def _new_session(self, session: int, why: str, now: float, *, fresh: bool = True) -> _Session:
        old = self._s
        record = SessionSwitch(None, session, why, now)
        if old is not None:
            self._retired[old.id] = None
            while len(self._retired) > _RETIRED_MAX:
                del self._retired[next(iter(self._retired))]
            record = SessionSwitch(
                old.id,
                session,
                why,
                now,
                old_applied=old.observer.samples_applied,
                old_status=self.status.label,
                old_live=old.alive is True and not self._is_over(old),
            )
        new = self._s = _Session(session, BracketObserver(self.design), SampleStream(self.gap_timeout))
        if self.authenticated and why == "start" and fresh:
            # A new session whose START verified under the key, while no live session contradicts it
            # (a verified START is not a fresh one: an earlier session's, replayed, verifies too).
            self.conflict = None
        if self.conflict is not None:
            new.uncertified.append(self.conflict)
        if self.attest_limit:
            new.observer.checked_until = -math.inf  # nothing attested yet
        new.alive = self._alive_other.pop(session, self._alive_default)
        self.sessions += 1
        self.switches.append(record)
        del self.switches[:-SWITCH_LOG_SIZE]
        self._log_switch(record)
        self._unpark(new, now)
        return new

    def _park(self, ws: WireSample) -> None:
        if self._parked_count < PARKED_MAX:
            self._parked.setdefault(ws.session, []).append(ws.event)
            self._parked_count += 1

    def _unpark(self, s: _Session, now: float) -> None:
        """Take back the samples of ``s`` refused before it was announced (into the backlog)."""
        held = self._parked.pop(s.id, [])
        self._parked_count -= len(held)
        for ev in sorted(held, key=lambda e: e.seq):
            try:
                self._backlog.extend(s.stream.offer(ev, now))
            except StreamError:
                continue  # a duplicate among them: it stays counted as refused
            self.counts[SESSION] -= 1
            self.counts["accepted"] += 1
            self.unparked += 1
        if held:
            log.info(
                "plant %s: took back %d sample(s) of session %08x that came before it was announced",
                self.plant_id,
                len(held),
                s.id,
            )

    def _take_backlog(self) -> list[Event]:
        out, self._backlog = self._backlog, []
        return out

    def _log_switch(self, r: SessionSwitch) -> None:
        if r.old is None:
            log.info("plant %s: following sensor session %08x (%s)", self.plant_id, r.new, r.why)
            return
        text = (
            f"plant {self.plant_id}: sensor session {r.old:08x} ({r.old_applied} samples applied, "
            f"{r.old_status}) replaced by {r.new:08x} ({r.why})"
        )
        if r.old_live:
            log.warning(
                "%s while its sensor was still alive: two sensors publish this plant id, or someone "
                "forged its messages (restrict publishing with the access control)",
                text,
            )
        else:
            log.info("%s", text)

    def _session_for_sample(self, ws: WireSample, now: float) -> _Session:
        s = self._s
        if ws.session in self._retired:
            raise StreamError(SESSION, f"session {ws.session:08x} was replaced by a newer one")
        if s is None:
            return self._new_session(ws.session, "first contact", now)
        if ws.session != s.id:
            # With the key and a followed session's start known, only a verified status of a session that began
            # later replaces it (samples carry no start time): the sample waits for one, parked.
            dated = self.authenticated and math.isfinite(self._wall0_floor)
            if ws.event.seq == 0 and (self._is_over(s) or s.observer.samples_applied == 0) and not dated:
                return self._new_session(ws.session, "seq 0", now)
            self._park(ws)
            raise StreamError(
                SESSION, f"sample of unannounced session {ws.session:08x} while session {s.id:08x} is live"
            )
        announced = s.start or s.end
        if announced is not None and ws.event.t > announced.horizon:
            raise StreamError(HORIZON, f"t = {ws.event.t:.9g} s is after the session's horizon {announced.horizon:g} s")
        return s

    @property
    def session_id(self) -> int | None:
        return None if self._s is None else self._s.id

    @property
    def alive(self) -> bool | None:
        """The current session's sensor: alive, gone, or not heard of (``None``)."""
        return self._alive_default if self._s is None else self._s.alive

    @property
    def gone_at(self) -> float | None:
        """Wall time the current session's sensor went (``None`` if it did not)."""
        return None if self._s is None or self._s.alive is not False else self._s.gone_at

    @property
    def finalized(self) -> bool:
        return self._s is not None and self._s.finalized

    @property
    def settled(self) -> bool:
        """The session finished and nothing can still contradict it: its END verified under the key,
        or (unauthenticated) its sensor's token is gone, so a forged END is not taken for the end."""
        s = self._s
        return s is not None and s.finalized and (self.authenticated or s.alive is not True)

    @property
    def status(self) -> EstimateStatus:
        """The estimate's status now (see :class:`~etpo.shared.wire.EstimateStatus` for the order)."""
        s = self._s
        if s is None or s.observer.samples_applied == 0:
            return EstimateStatus.WAITING
        if s.stream.gap_open or s.resync:
            return EstimateStatus.GAP
        if s.alive is False and not s.finalized:
            return EstimateStatus.STALE
        if s.uncertified or s.stream.lost:
            return EstimateStatus.UNGUARANTEED
        if s.start is None and s.end is None:
            # The session's START (its settings, horizon, certificate) has not arrived: its key is not the
            # samples', so Zenoh may deliver it after them. Not guaranteed, and waiting for it, as for a gap.
            return EstimateStatus.GAP
        return EstimateStatus.ENDED if s.finalized else EstimateStatus.GUARANTEED

    # -- authentication and conflicts ---------------------------------------------------------
    def verifies(self, payload: bytes) -> bool:
        """``payload`` carries a valid tag of this plant (always true without a key)."""
        return self.key is None or verify(self.key, self.plant_id, payload)

    def _check_tag(self, payload: bytes, what: str) -> None:
        if not self.verifies(payload):
            raise StreamError(AUTH, f"the {what}'s tag does not verify under the plant's stream key")

    def _alarm(self, s: _Session | None, why: str) -> None:
        """A conflict: count it, log it once, withdraw the guarantee until an authenticated START."""
        self.counts[CONFLICT] += 1
        note = f"{CONFLICTED}: {why}"
        kind = why.split(" ", 1)[0]
        if kind not in self._conflicts_logged:
            self._conflicts_logged.add(kind)
            log.warning(
                "plant %s: %s; its guarantee is withdrawn until a new authenticated session starts "
                "(a forged or second sensor; further conflicts counted)",
                self.plant_id,
                note,
            )
        if self.conflict is None:
            self.conflict = note
        if s is not None and not any(u.startswith(f"{CONFLICTED}:") for u in s.uncertified):
            s.uncertified.append(note)
        if s is not None and s.end is not None:
            self._withdraw(s, note)  # a final estimate already published does not stand either

    # -- inputs -----------------------------------------------------------------------------
    def on_sample(self, payload: bytes, now: float) -> tuple[Verdict, list[EstimateMessage]]:
        """Decode, validate and apply one sample payload that arrived at wall time ``now``."""
        try:
            self._check_tag(payload, "sample")
            ws = decode_sample(payload, design_id=self.design_id, n_outputs=self.r)
            s = self._session_for_sample(ws, now)
            if s.end is not None and ws.event.seq > s.end.last_seq:
                self._withdraw(s, f"sample {ws.event.seq} came after the END (last_seq {s.end.last_seq})")
            replays = s.stream.replayed
            released = s.stream.offer(ws.event, now, hash(payload))
        except WireError as exc:
            if exc.reason == CONFLICT:
                self._alarm(self._s, exc.detail)
            else:
                self.counts[exc.reason] += 1
            s = self._s
            backlog = self._take_backlog()
            out = self._status_change() if s is None or not backlog else self._apply(s, backlog)
            return Verdict(tuple(backlog), reason=exc.reason, detail=exc.detail), out
        released = self._take_backlog() + released
        if s.resync and released and not s.stream.gap_open:
            s.resync = False  # an in-order sample: nothing before it is missing
        if s.stream.replayed == replays:
            self.counts["accepted"] += 1
        out = self._apply(s, released)
        return Verdict(tuple(released)), out

    def on_recovered(self, payload: bytes, now: float) -> tuple[Verdict, list[EstimateMessage]] | None:
        """A sample a history query fetched: taken as a live one unless the plant has it, or it is
        malformed or of a replaced session (``None``: dropped unseen, as its live copy was counted).
        A reply of a sample the plant has with other content that verifies is a conflict, as its live copy
        would be: anyone may answer a query."""
        try:
            ws = decode_sample(payload, design_id=self.design_id, n_outputs=self.r)
        except WireError:
            return None
        s = self._s
        if ws.session in self._retired:
            return None
        if s is not None and ws.session == s.id and s.stream.has(ws.event.seq):
            contradicts = self.verifies(payload) and s.stream.conflicts(ws.event.seq, hash(payload))
            if not contradicts:
                return None
        verdict, out = self.on_sample(payload, now)
        if verdict.reason is None and self._s is not None:
            recovered = self._s.stream.recovered
            if len(recovered) >= _RECOVERED_MAX:  # their live copies never came: holes Zenoh did not fill
                recovered.clear()
            recovered.add(ws.event.seq)
        return verdict, out

    @property
    def gaps(self) -> int:
        """Gaps opened in the current session's stream."""
        return 0 if self._s is None else self._s.stream.gaps

    def on_status(self, payload: bytes, now: float) -> list[EstimateMessage]:
        """A sensor status message (START, ATTEST, RUNNING, END or STOP)."""
        try:
            self._check_tag(payload, "sensor status")
            st = decode_sensor_status(payload, design_id=self.design_id)
            if st.session in self._retired:
                raise StreamError(SESSION, f"status of replaced session {st.session:08x}")
        except WireError as exc:
            self.status_rejected[exc.reason] += 1
            return []
        s = self._s
        if s is None:
            s = self._new_session(st.session, "first contact", now)
        elif st.session != s.id:
            # A tag proves who made a status, not when: a recorded one of an earlier session verifies. With the
            # key, a session whose sensor started (signed ``wall0``) no later than the latest session followed
            # never replaces the one followed, live or not (a replay, or a sensor clock stepped back).
            later = st.wall0 > self._wall0_floor  # (a NaN start time is not later)
            older = self.authenticated and not later
            newer = self.authenticated and later and math.isfinite(self._wall0_floor)
            if st.state == SensorState.START:
                # Over a live session only a verified START that began after it is a restart; any other is an
                # alarm, and a verified one does not displace the live session.
                live = s.alive is True and not self._is_over(s) and bool(s.observer.samples_applied)
                restart = self.authenticated and s.start is not None and not older
                if live and not restart:
                    self._alarm(s, f"START of session {st.session:08x} while session {s.id:08x} is live")
                    if self.authenticated:
                        return self._status_change()
                elif older:
                    return self._refuse_older(st, s)
                s = self._new_session(st.session, "start", now, fresh=not live or restart)
            elif (s.observer.samples_applied == 0 and not older) or newer:
                # (a restarted sensor's START may be gone from its cache after a partition: its later statuses
                # carry the same signed start time)
                s = self._new_session(st.session, "status", now)
            else:
                self.status_rejected[SESSION] += 1
                return []
        if st.wall0 > self._wall0_floor:
            self._wall0_floor = st.wall0  # the followed session's start time (proof of it only under the key)
        if not st.certified and _NOT_CERTIFIED not in s.uncertified:
            s.uncertified.append(_NOT_CERTIFIED)
        released = self._take_backlog()
        if st.state == SensorState.START:
            s.start = st
        elif st.state in (SensorState.RUNNING, SensorState.ATTEST):
            if s.start is None:
                s.start = st  # it carries START's settings (a late observer may get it first from the cache)
            released += s.stream.expect_at_least(st.last_seq, now)
            if s.end is None:
                self._attest(s, st.t)
            s.resync = False
        else:
            if s.end is not None and (s.end.last_seq, s.end.state) != (st.last_seq, st.state):
                self._alarm(s, f"a second end of session {s.id:08x} (last_seq {st.last_seq}, was {s.end.last_seq})")
                return self._status_change()
            if st.last_seq < s.stream.highest:
                self._alarm(s, f"END with last_seq {st.last_seq} below the received seq {s.stream.highest}")
                return self._status_change()
            s.end = st
            released += s.stream.expect_last(st.last_seq, now)
            s.resync = False
        out = self._apply_only(s, released)
        return self._finish(s, out + self._reprove(s, self._proven_until(s), inclusive=True))

    def _refuse_older(self, st: SensorStatus, s: _Session) -> list[EstimateMessage]:
        """A verified START of a session that began no later than the latest followed: refused, logged once."""
        self.status_rejected[SESSION] += 1
        if not self._older_logged:
            self._older_logged = True
            log.warning(
                "plant %s: START of session %08x began (wall0 %.6f) no later than the session followed (%08x): a "
                "replayed earlier session, or a sensor clock stepped back; not followed (further ones counted)",
                self.plant_id,
                st.session,
                st.wall0,
                s.id,
            )
        return []

    # -- attestations -------------------------------------------------------------------------
    def _attest(self, s: _Session, t: float) -> None:
        """The sensor checked its law up to plant time ``t`` (the check-time cuts may use it)."""
        if t > s.attested:
            s.attested = t
            s.observer.checked_until = t if self.attest_limit else math.inf

    def _proven_until(self, s: _Session) -> float:
        """The latest plant time an estimate may be guaranteed at: the last attestation (exact
        monitor), or one check period past the last check it covers (a sampled monitor's check at
        ``t_j`` proves the widened band on ``[t_j, t_j + h]``, the law's declared margin)."""
        if not self.attest_limit:
            return math.inf
        h = s.observer.sensor_check_period  # not the exact monitor's cut grid: its margin is 0
        if h <= 0 or not math.isfinite(s.attested):
            return s.attested
        return (math.floor(s.attested / h + 1e-9) + 1) * h

    def _unattested(self, s: _Session, t: float) -> bool:
        """``t`` is past what the sensor's attestations prove (:meth:`_proven_until`)."""
        return t > self._proven_until(s) + _ATTEST_TOL * max(1.0, abs(t))

    def _reprove(self, s: _Session, t_until: float, *, inclusive: bool) -> list[EstimateMessage]:
        """Publish again, with the status they now have, the grid estimates published ``unproven``
        up to ``t_until`` (the latest attestation now covers them)."""
        first = s.unproven_grid
        if first is None or self.grid_step is None:
            return []
        resume = s.next_grid
        s.unproven_grid, s.next_grid = None, first
        limit = min(t_until, (resume - 1) * self.grid_step)
        out = self._grid(s, limit, inclusive=inclusive or limit < t_until)
        if s.next_grid < resume and s.unproven_grid is None:
            s.unproven_grid = s.next_grid  # still beyond the attestation
        s.next_grid = resume
        return out

    def _withdraw(self, s: _Session, why: str) -> None:
        """The session's END did not match its stream: its guarantee (and a final estimate already
        published as ``ended``) is withdrawn. The caller's status change publishes the correction, an
        estimate at the session's time with status ``unguaranteed``; the reason is kept, once, in
        ``not_guaranteed_because`` as ``withdrawn: ...`` (:data:`~etpo.observer_service.exits.WITHDRAWN`)."""
        if any(w.startswith(WITHDRAWN) for w in s.uncertified):
            return
        s.uncertified.append(f"{WITHDRAWN}: {why}")
        log.warning("plant %s: %s: the final estimate is withdrawn (not guaranteed)", self.plant_id, why)

    def on_alive(self, alive: bool, session: int | None = None, now: float = 0.0) -> list[EstimateMessage]:
        """A sensor's liveliness token appeared (``True``) or disappeared.

        ``session`` names the session whose token it is (the per-session token); ``None`` means
        the current session (or the next one, if there is none yet).
        """
        s = self._s
        if session is None:
            self._alive_default = alive
        if s is not None and (session is None or session == s.id):
            if s.alive is not False and not alive:
                s.gone_at = now
                s.vanished += 1
                s.outages.append([now, None])
                del s.outages[:-_OUTAGE_LOG_SIZE]
            elif s.alive is False and alive:
                if s.outages and s.outages[-1][1] is None:
                    s.outages[-1][1] = now
                if not self._is_finished(s):
                    s.resync, s.progress_asked = True, None
            s.alive = alive
        elif session is not None and session not in self._retired:
            self._alive_other[session] = alive
            while len(self._alive_other) > _ALIVE_OTHER_MAX:
                del self._alive_other[next(iter(self._alive_other))]
        return self._status_change()

    # -- bulk application (the batch engine) ------------------------------------------------
    def in_order(self) -> InOrder | None:
        """The window of samples that may be applied in bulk (see :class:`InOrder`), ``None`` if
        the next sample needs the full path: no session or nothing applied yet, a gap, a resync,
        parked or backlogged samples, an announced end, a status change still to publish, a
        known input that switches, or a bound that overflowed."""
        s = self._s
        if s is None:
            return None
        stream, obs = s.stream, s.observer
        if (
            s.finalized
            or s.end is not None
            or s.resync
            or stream.gap_since is not None  # a gap is open
            or stream.pending
            or stream.expected_last is not None
            or self._backlog
            or not obs.samples_applied
            or not obs.constant_input
            or s.unproven_grid is not None  # grid estimates to publish again first
            or _NONFINITE in s.uncertified  # a bound that overflowed stays so: the full path labels it
        ):
            return None
        status = self.status
        if status != self._last_status:
            return None
        t_max = math.inf if s.start is None else s.start.horizon
        if self.grid_step is not None:
            if (s.next_grid - 1) * self.grid_step > obs.t:
                return None
            t_max = min(t_max, s.next_grid * self.grid_step)
        t = obs.t
        q, c = obs.state
        last_t = stream.last_t
        # tuple.__new__ is what InOrder(...) calls, without its Python-level __new__ (a lone sample's path).
        return _tuple_new(InOrder, (s.id, stream.next_seq, t if t > last_t else last_t, t_max, status,
                                    tuple(s.uncertified), t, q, c, self.uncertifying))  # fmt: skip

    def take_in_order(
        self,
        window: InOrder,
        count: int,
        t_last: float,
        seq_last: int,
        q: list[Any],
        y: list[float],
        c: list[Any] | None = None,
        prints: list[int] | None = None,
    ) -> list[EstimateMessage]:
        """Record ``count`` samples of ``window`` applied in bulk, whose estimates the caller
        publishes: the last, at ``t_last`` with ``seq_last``, left the state ``q``, held ``y``
        and the forcing ``c`` (default: computed here, :meth:`BracketObserver.held_forcing
        <etpo.shared.observer.BracketObserver.held_forcing>`; :meth:`BracketObserver.take
        <etpo.shared.observer.BracketObserver.take>`); ``prints`` are the samples' payload
        fingerprints (``hash``, in order: conflicts are told from copies by them). The caller
        applies finite brackets only (the batch engine hands one that overflowed to the full path,
        which labels it). Returns the status change this may cause."""
        s = self._s
        if s is None or s.id != window.session or s.stream.next_seq != window.next_seq:
            raise RuntimeError("take_in_order with a window the plant has moved past")
        s.observer.take(t_last, q, y, s.observer.held_forcing(y) if c is None else c, count)
        s.stream.advance(count, t_last, prints)
        self._attest(s, t_last)
        s.applied_seq = seq_last
        self.counts["accepted"] += count
        self.estimates_published += count
        return self._status_change()

    def tick_due(self) -> float:
        """Wall time (``time.time()``) from which :meth:`tick` may have something to do: a gap to
        give up, a progress query to repeat, a real-time grid point to publish, a status change to
        announce; ``inf`` if nothing until the next message. The service ticks a plant only then.
        """
        s = self._s
        if s is None:
            return math.inf
        if self.status != self._last_status:
            return -math.inf
        due = math.inf
        if s.stream.gap_since is not None:
            due = s.stream.gap_since + s.stream.gap_timeout
        if s.resync and s.alive is True:
            due = min(due, -math.inf if s.progress_asked is None else s.progress_asked + PROGRESS_RETRY)
        st = s.start
        if st is not None and self.grid_step is not None and self._realtime(s, st):
            g = s.next_grid * self.grid_step
            if g <= st.horizon:
                # tick publishes g once its clock (now - wall0 - REALTIME_LAG) * speed reaches it.
                due = min(due, st.wall0 + REALTIME_LAG + g / st.speed)
        return due

    @staticmethod
    def _realtime(s: _Session, st: SensorStatus) -> bool:
        """The real-time grid runs: a finite speed, nothing missing, the sensor not gone."""
        return (
            st.speed > 0
            and not s.finalized
            and not s.stream.gap_open
            and not s.resync
            and s.alive is not False
            and bool(s.observer.samples_applied)
        )

    def progress_query_due(self, now: float) -> bool:
        """A reconnected sensor's progress should be asked now (the service asks, then calls
        :meth:`progress_asked`; the reply comes back through :meth:`on_status`)."""
        s = self._s
        return (
            s is not None
            and s.resync
            and s.alive is True
            and (s.progress_asked is None or now - s.progress_asked >= PROGRESS_RETRY)
        )

    def progress_asked(self, now: float) -> None:
        if self._s is not None:
            self._s.progress_asked = now

    def on_miss(self, count: int, now: float) -> list[EstimateMessage]:
        """Zenoh reports ``count`` samples of this plant's publisher lost for good."""
        self.zenoh_missed += count
        s = self._s
        if s is None:
            return []
        return self._apply(s, s.stream.zenoh_miss(count, now))

    def tick(self, now: float) -> list[EstimateMessage]:
        """Time passed: give up timed-out gaps, publish the real-time grid, finish the session."""
        s = self._s
        if s is None:
            return []
        out = self._apply(s, s.stream.give_up(now)) if s.stream.gap_open else []
        st = s.start
        if st is not None and self._realtime(s, st):
            t_clock = min((now - st.wall0 - REALTIME_LAG) * st.speed, st.horizon)
            out.extend(self._grid(s, t_clock, inclusive=True))
        return out + self._status_change()

    # -- estimates --------------------------------------------------------------------------
    def _message(self, s: _Session, est: Estimate) -> EstimateMessage:
        self.estimates_published += 1
        status = self._last_status = self.status
        if status in _PROVEN and self._unattested(s, est.t) and not s.observer.guaranteed_without_attestation:
            status = EstimateStatus.UNPROVEN  # silence after the last attestation proves nothing
        return EstimateMessage(
            s.id, s.applied_seq, est.t, status, est.upper, est.lower, est.midpoint, self.authenticated
        )

    def _grid(self, s: _Session, t_until: float, *, inclusive: bool) -> list[EstimateMessage]:
        if self.grid_step is None:
            return []
        out = []
        obs = s.observer
        while True:
            g = s.next_grid * self.grid_step
            if g > t_until or (g == t_until and not inclusive):
                break
            s.next_grid += 1
            if g >= obs.t:
                out.append(m := self._message(s, obs.estimate(g)))
                if (
                    m.status in (EstimateStatus.UNPROVEN, *_PROVEN)
                    and self._unattested(s, g)
                    and (s.unproven_grid is None)
                ):
                    # Unproven, or guaranteed by the open-loop bracket alone: published again, tighter,
                    # once an attestation covers it.
                    s.unproven_grid = s.next_grid - 1
        return out

    def _apply(self, s: _Session, released: list[Event]) -> list[EstimateMessage]:
        return self._finish(s, self._apply_only(s, released))

    def _apply_only(self, s: _Session, released: list[Event]) -> list[EstimateMessage]:
        out: list[EstimateMessage] = []
        for ev in released:
            self._attest(s, ev.t)  # a sample says the law was checked up to it
            out.extend(self._reprove(s, ev.t, inclusive=False))
            out.extend(self._grid(s, ev.t, inclusive=False))
            s.observer.apply(ev.t, ev.y, ev.u)
            if self.grid_step is not None and (s.next_grid - 1) * self.grid_step > ev.t:
                # The real-time grid ran past this sample: publish those points again, corrected.
                self.overtaken += 1
                s.next_grid = math.floor(ev.t / self.grid_step) + 1
                if s.unproven_grid is not None and s.unproven_grid >= s.next_grid:
                    s.unproven_grid = None  # published again from here anyway
            s.applied_seq = ev.seq
            if ev.reason in self.uncertifying and ev.reason_name not in s.uncertified:
                s.uncertified.append(ev.reason_name)
            # Checked after every step: a bound that overflowed is no bound.
            if _NONFINITE not in s.uncertified and not s.observer.finite:
                s.uncertified.append(_NONFINITE)
            # A declared assumption the robust observer proved wrong ends the guarantee, by name.
            for f in s.observer.assumptions.failed:
                why = f"assumption: {f.name} at t={f.t:g}"
                if why not in s.uncertified:
                    s.uncertified.append(why)
            out.append(self._message(s, s.observer.estimate()))
        return out

    def _finish(self, s: _Session, out: list[EstimateMessage]) -> list[EstimateMessage]:
        end = s.end
        if end is not None and not s.finalized and s.stream.complete and s.observer.samples_applied:
            self._attest(s, end.t)
            out.extend(self._reprove(s, end.t, inclusive=True))
            out.extend(self._grid(s, end.t, inclusive=False))
            s.observer.advance(max(end.t, s.observer.t))
            s.finalized = True
            s.final = s.observer.estimate()
            out.append(self._message(s, s.final))
        return out + self._status_change()

    def _status_change(self) -> list[EstimateMessage]:
        s = self._s
        if s is None or self.status == self._last_status:
            return []
        return [self._message(s, s.observer.estimate())]

    # -- summary ----------------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        """The plant's part of the observer summary."""
        s = self._s
        status = self.status
        est = None if s is None else (s.final or s.observer.estimate())
        rejected = {k: v for k, v in sorted(self.counts.items()) if k != "accepted"}
        received = {"accepted": self.counts["accepted"], **rejected}
        return {
            "plant_id": self.plant_id,
            "session": self.session_id,
            "sessions": self.sessions,
            "status": status.label,
            "guaranteed": status in (EstimateStatus.GUARANTEED, EstimateStatus.ENDED),
            "ended": self.finalized,
            "sensor_alive": self.alive,
            "received": received,
            "rejected_total": sum(rejected.values()),
            "status_rejected": dict(self.status_rejected),
            "applied": 0 if s is None else s.observer.samples_applied,
            "last_seq": None if s is None else s.applied_seq,
            "lost": 0 if s is None else s.stream.lost,
            "gaps": 0 if s is None else s.stream.gaps,
            "not_guaranteed_because": [] if s is None else list(s.uncertified),
            "authenticated": self.authenticated,
            "conflict": self.conflict,
            "attested_until": None if s is None or not math.isfinite(s.attested) else s.attested,
            "estimates_published": self.estimates_published,
            "overtaken": self.overtaken,
            "replayed": 0 if s is None else s.stream.replayed,
            "unparked": self.unparked,
            "zenoh_missed": self.zenoh_missed,
            "sensor_vanished": 0 if s is None else s.vanished,
            "outages": [] if s is None else [list(o) for o in s.outages],
            "gap_seconds": 0.0 if s is None else s.stream.gap_seconds,
            "gap_log": [] if s is None else [g.to_dict() for g in s.stream.gap_log],
            "switches": [asdict(w) for w in self.switches],
            "final": None if est is None else est.to_dict(),
            "prediction": None if s is None else _prediction(s.observer),
        }

    # -- checkpoints ------------------------------------------------------------------------
    def snapshot(self) -> dict[str, Any]:
        """Everything needed to continue after a restart, as JSON-able data (see :meth:`restore`).

        Liveliness is left out on purpose: a restarted observer learns it afresh from Zenoh.
        """
        s = self._s
        session = None
        if s is not None:
            session = {
                "id": s.id,
                "start": None if s.start is None else _status_dict(s.start),
                "end": None if s.end is None else _status_dict(s.end),
                "uncertified": list(s.uncertified),
                "applied_seq": s.applied_seq,
                "grid_step": self.grid_step,
                "next_grid": s.next_grid,
                "finalized": s.finalized,
                "final": None if s.final is None else s.final.to_dict(),
                "vanished": s.vanished,
                "outages": [list(o) for o in s.outages],
                "resync": s.resync,
                "stream": s.stream.snapshot(),
                "observer": s.observer.snapshot(),
            }
        return {
            "version": SNAPSHOT_VERSION,
            "plant_id": self.plant_id,
            "design_id": self.design_id,
            "counts": dict(self.counts),
            "status_rejected": dict(self.status_rejected),
            **{k: getattr(self, k) for k in _SNAPSHOT_COUNTS},
            "switches": [asdict(w) for w in self.switches],
            "retired": list(self._retired),
            "conflict": self.conflict,
            "wall0_floor": self._wall0_floor if math.isfinite(self._wall0_floor) else None,
            "session": session,
        }

    @classmethod
    def restore(
        cls, data: dict[str, Any], design: Design, *, publish_rate: float, gap_timeout: float, now: float
    ) -> PlantState:
        """The plant state of :meth:`snapshot`, continuing exactly where it stopped.

        The bracket observer is rebuilt at its last time from its upper and lower estimates and
        the held sample (propagating over zero time is the identity, so the state is bit-exact).

        Raises
        ------
        KeyError, TypeError, ValueError
            If ``data`` is not a snapshot of this layout and design (the caller reports it).
        """
        if data["version"] != SNAPSHOT_VERSION:
            raise ValueError(f"snapshot layout {data['version']!r}, expected {SNAPSHOT_VERSION}")
        if data["design_id"] != design.design_id:
            raise ValueError(f"snapshot of design {data['design_id']}, not {design.design_id}")
        p = cls(str(data["plant_id"]), design, publish_rate=publish_rate, gap_timeout=gap_timeout)
        p.counts = Counter({str(k): int(v) for k, v in data["counts"].items()})
        p.status_rejected = Counter({str(k): int(v) for k, v in data["status_rejected"].items()})
        for k in _SNAPSHOT_COUNTS:
            setattr(p, k, int(data[k]))
        p.switches = [SessionSwitch(**w) for w in data["switches"]]
        p._retired = dict.fromkeys(int(v) for v in data["retired"])
        conflict = data.get("conflict")  # a withdrawal survives a restart (absent in older snapshots)
        p.conflict = None if conflict is None else str(conflict)
        floor = data.get("wall0_floor")  # absent in older snapshots: the restored session's start, below
        p._wall0_floor = -math.inf if floor is None else float(floor)
        d = data["session"]
        if d is not None:
            obs = BracketObserver.restored(design, d["observer"])
            n = design.system.n
            ses = _Session(int(d["id"]), obs, SampleStream.restore(d["stream"], now))
            ses.start = None if d["start"] is None else _status(d["start"])
            ses.end = None if d["end"] is None else _status(d["end"])
            for st in (ses.start, ses.end):
                if st is not None and floor is None:
                    p._wall0_floor = max(p._wall0_floor, st.wall0)
            ses.uncertified = [str(v) for v in d["uncertified"]]
            ses.applied_seq = int(d["applied_seq"])
            ses.finalized = bool(d["finalized"])
            ses.final = None if d["final"] is None else Estimate.from_dict(d["final"], n)
            ses.vanished = int(d["vanished"])
            ses.outages = [[float(a), None if b is None else float(b)] for a, b in d["outages"]]
            # What the sensor sent after the checkpoint is unknown until it says (or a sample shows).
            ses.resync = not (ses.finalized or ses.end is not None)
            ses.next_grid = int(d["next_grid"])
            ses.attested = obs.t  # the checkpointed bracket was reached on evidence
            obs.checked_until = obs.t
            if p.grid_step is not None and d["grid_step"] != p.grid_step:
                ses.next_grid = math.floor(obs.t / p.grid_step) + 1
            ses.stream.gap_timeout = gap_timeout
            p._s = ses
        return p


def _prediction(observer: BracketObserver) -> list[float] | None:
    """A predictive law's ``yhat`` at the observer's time, the centre of the sensor's band (the sensor's
    summary reports its replica's, which must be the same); ``None`` for other laws or before a sample."""
    if not laws.predictive(observer.design.law) or not observer.samples_applied:
        return None
    return [float(v) for v in observer.prediction()]


def _status_dict(st: SensorStatus) -> dict[str, Any]:
    d = asdict(st)
    d["state"] = int(st.state)
    return d


def _status(d: dict[str, Any]) -> SensorStatus:
    ids = (int(d["session"]), SensorState(int(d["state"])), int(d["last_seq"]))
    return SensorStatus(*ids, *(float(d[k]) for k in ("t", "horizon", "speed", "wall0")), bool(d["certified"]))
