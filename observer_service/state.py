"""Per-plant observer state: the bracket observer of the current sensor session and its status.

:class:`PlantState` is pure (no Zenoh, no clock of its own): the service feeds it payloads,
sensor status messages and liveliness changes with the wall time they arrived, and publishes
the :class:`~shared.wire.EstimateMessage` values it returns. One observer process keeps one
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
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from observer_service.validation import HORIZON, SESSION, SampleStream, StreamError
from shared.design_file import Design
from shared.event_law import TRIGGER_DEADBAND, TRIGGER_LATE, TRIGGER_PERIODIC, Event
from shared.observer import BracketObserver, Estimate
from shared.wire import (
    EstimateMessage,
    EstimateStatus,
    SensorState,
    SensorStatus,
    WireError,
    WireSample,
    decode_sample,
    decode_sensor_status,
)

__all__ = ["REALTIME_LAG", "PlantState", "Verdict"]

#: Wall seconds the real-time grid stays behind the sensor's clock.
REALTIME_LAG = 0.1
#: Trigger reasons whose sample does not certify that y stayed in the band until then: the
#: periodic and deadband policies do not keep the event law's band, and LATE means y left it
#: during the minimum inter-event time.
_UNCERTIFIED_REASONS = frozenset({TRIGGER_PERIODIC, TRIGGER_DEADBAND, TRIGGER_LATE})
#: Listed in ``not_guaranteed_because`` when the sensor's status says its settings are not certified.
_NOT_CERTIFIED = "sensor not certified"


@dataclass(frozen=True)
class Verdict:
    """What happened to one payload: ``accepted`` events released, or a rejection ``reason``."""

    released: tuple[Event, ...] = ()
    reason: str | None = None
    detail: str = ""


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
    """

    def __init__(self, plant_id: str, design: Design, *, publish_rate: float, gap_timeout: float) -> None:
        self.plant_id = plant_id
        self.design = design
        self.design_id = design.design_id
        self.r = design.system.r
        self.grid_step = 1.0 / publish_rate if publish_rate > 0 else None
        self.gap_timeout = gap_timeout
        self.alive: bool | None = None
        self.counts: Counter[str] = Counter()
        self.status_rejected: Counter[str] = Counter()
        self.sessions = 0
        self.estimates_published = 0
        self.overtaken = 0
        self._retired: set[int] = set()
        self._s: _Session | None = None
        self._last_status: EstimateStatus | None = None

    # -- sessions ---------------------------------------------------------------------------
    def _new_session(self, session: int) -> _Session:
        if self._s is not None:
            self._retired.add(self._s.id)
        self._s = _Session(session, BracketObserver(self.design), SampleStream(self.gap_timeout))
        self.sessions += 1
        return self._s

    def _session_for_sample(self, ws: WireSample) -> _Session:
        s = self._s
        if ws.session in self._retired:
            raise StreamError(SESSION, f"session {ws.session:08x} was replaced by a newer one")
        if s is None or (ws.session != s.id and ws.event.seq == 0):
            return self._new_session(ws.session)
        if ws.session != s.id:
            raise StreamError(SESSION, f"session {ws.session:08x} is not the current one ({s.id:08x})")
        announced = s.start or s.end
        if announced is not None and ws.event.t > announced.horizon:
            raise StreamError(HORIZON, f"t = {ws.event.t:.9g} s is after the session's horizon {announced.horizon:g} s")
        return s

    @property
    def session_id(self) -> int | None:
        return None if self._s is None else self._s.id

    @property
    def finalized(self) -> bool:
        return self._s is not None and self._s.finalized

    @property
    def status(self) -> EstimateStatus:
        """The estimate's status now (see :class:`~shared.wire.EstimateStatus` for the order)."""
        s = self._s
        if s is None or s.observer.samples_applied == 0:
            return EstimateStatus.WAITING
        if s.stream.gap_open:
            return EstimateStatus.GAP
        if self.alive is False and not s.finalized:
            return EstimateStatus.STALE
        if s.uncertified or s.stream.lost or (s.start is None and s.end is None):
            return EstimateStatus.UNGUARANTEED
        return EstimateStatus.ENDED if s.finalized else EstimateStatus.GUARANTEED

    # -- inputs -----------------------------------------------------------------------------
    def on_sample(self, payload: bytes, now: float) -> tuple[Verdict, list[EstimateMessage]]:
        """Decode, validate and apply one sample payload that arrived at wall time ``now``."""
        try:
            ws = decode_sample(payload, design_id=self.design_id, n_outputs=self.r)
            s = self._session_for_sample(ws)
            released = s.stream.offer(ws.event, now)
        except WireError as exc:
            self.counts[exc.reason] += 1
            return Verdict(reason=exc.reason, detail=exc.detail), self._status_change()
        self.counts["accepted"] += 1
        out = self._apply(s, released)
        return Verdict(tuple(released)), out

    def on_status(self, payload: bytes, now: float) -> list[EstimateMessage]:
        """A sensor status message (START, END or STOP)."""
        try:
            st = decode_sensor_status(payload, design_id=self.design_id)
            if st.session in self._retired:
                raise StreamError(SESSION, f"status of replaced session {st.session:08x}")
        except WireError as exc:
            self.status_rejected[exc.reason] += 1
            return []
        s = self._s
        if (
            s is None
            or (st.session != s.id and st.state == SensorState.START)
            or (st.session != s.id and s.observer.samples_applied == 0)
        ):
            s = self._new_session(st.session)
        elif st.session != s.id:
            self.status_rejected[SESSION] += 1
            return []
        if not st.certified and _NOT_CERTIFIED not in s.uncertified:
            s.uncertified.append(_NOT_CERTIFIED)
        if st.state == SensorState.START:
            s.start = st
        else:
            s.end = st
            s.stream.expect_last(st.last_seq, now)
        return self._finish(s, [])

    def on_alive(self, alive: bool) -> list[EstimateMessage]:
        """The sensor's liveliness token appeared (``True``) or disappeared."""
        self.alive = alive
        return self._status_change()

    def tick(self, now: float) -> list[EstimateMessage]:
        """Time passed: give up timed-out gaps, publish the real-time grid, finish the session."""
        s = self._s
        if s is None:
            return []
        out = self._apply(s, s.stream.give_up(now)) if s.stream.gap_open else []
        st = s.start
        if (
            st is not None
            and st.speed > 0
            and not s.finalized
            and not s.stream.gap_open
            and self.alive is not False
            and s.observer.samples_applied
        ):
            t_clock = min((now - st.wall0 - REALTIME_LAG) * st.speed, st.horizon)
            out.extend(self._grid(s, t_clock, inclusive=True))
        return out + self._status_change()

    # -- estimates --------------------------------------------------------------------------
    def _message(self, s: _Session, est: Estimate) -> EstimateMessage:
        self.estimates_published += 1
        self._last_status = self.status
        return EstimateMessage(s.id, s.applied_seq, est.t, self._last_status, est.upper, est.lower, est.midpoint)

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
                out.append(self._message(s, obs.estimate(g)))
        return out

    def _apply(self, s: _Session, released: list[Event]) -> list[EstimateMessage]:
        out: list[EstimateMessage] = []
        for ev in released:
            out.extend(self._grid(s, ev.t, inclusive=False))
            s.observer.apply(ev.t, ev.y)
            if self.grid_step is not None and (s.next_grid - 1) * self.grid_step > ev.t:
                # The real-time grid ran past this sample: publish those points again, corrected.
                self.overtaken += 1
                s.next_grid = math.floor(ev.t / self.grid_step) + 1
            s.applied_seq = ev.seq
            if ev.reason in _UNCERTIFIED_REASONS and ev.reason_name not in s.uncertified:
                s.uncertified.append(ev.reason_name)
            out.append(self._message(s, s.observer.estimate()))
        return self._finish(s, out)

    def _finish(self, s: _Session, out: list[EstimateMessage]) -> list[EstimateMessage]:
        end = s.end
        if end is not None and not s.finalized and s.stream.complete and s.observer.samples_applied:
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
            "estimates_published": self.estimates_published,
            "overtaken": self.overtaken,
            "final": None
            if est is None
            else {
                "t": float(est.t),
                "upper": _floats(est.upper),
                "lower": _floats(est.lower),
                "midpoint": _floats(est.midpoint),
            },
        }


def _floats(v: np.ndarray) -> list[float]:
    return [float(x) for x in v]
