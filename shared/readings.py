"""Timed readings ``(t, y_meas, u)`` and the event law applied to them.

A real sensor does not hand over a trajectory: it produces readings at its own instants. Every
measurement source is an iterable of :class:`Reading`: the simulator sampled every ``h`` seconds
(:func:`simulated_readings`), a recorded file (:func:`record_readings`), or a live Zenoh key
(:mod:`etpo.sensor_service.live`). :class:`ReadingTrigger` is the event law on readings, the one
implementation the sensor service and ``etpo simulate --replay`` share:

- the first reading is sent (reason ``initial``);
- a reading outside the band of the last *sent* one (:func:`etpo.shared.event_law.band`) is sent
  (``lower``/``upper``; ``late`` if the minimum inter-event time held it back);
- a reading whose input moved more than ``input_band`` from the last sent input is sent
  (``input``; ``late`` if the minimum inter-event time held it back, since the observer assumed the
  old input meanwhile), so the observer never assumes an input it has not received; under a known
  input program, one more than ``input_band`` off the program instead (:mod:`etpo.shared.input_band`).

A live source can deliver anything: a reading with a non-finite value, the wrong number of
outputs or inputs, or a time that does not increase is counted in :class:`ReadingStats` by
reason and skipped, never fatal; a negative output (noise around zero) is clipped to 0 and
counted (clipping keeps ``|y_meas - y| <= v`` for a true ``y >= 0``). A reading below what the
declared noise allows (``y_meas >= -v_abs`` for a true ``y >= 0``; one *at* the sensor's ``y_min`` is
a saturated reading) proves the noise bound wrong, which clipping would hide: it is sent at once,
reason ``assumption``, so the observer withdraws the guarantee at that reading
(:attr:`ReadingStats.below_noise`).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from etpo.shared import laws
from etpo.shared.event_law import (
    REASON_NAMES,
    TRIGGER_ASSUMPTION,
    TRIGGER_DEADBAND,
    TRIGGER_INITIAL,
    TRIGGER_INPUT,
    TRIGGER_LATE,
    TRIGGER_PERIODIC,
    BandLaw,
    Event,
    band,
    violation,
)
from etpo.shared.input_band import off_program, program_of
from etpo.shared.record import Record

if TYPE_CHECKING:
    from etpo.shared.design_file import Design
    from etpo.shared.plant_file import InputSchedule
    from etpo.shared.uncertainty import Uncertainty

__all__ = [
    "BAD_READING_REASONS",
    "Reading",
    "ReadingStats",
    "ReadingTrigger",
    "Readings",
    "reading_guarantee",
    "record_readings",
    "simulated_readings",
]


def reading_guarantee(
    design: Design,
    times: np.ndarray | None,
    *,
    bounds: Uncertainty | None = None,
    has_inputs: bool = True,
    input_band: float = 0.0,
    covered_band: float | None = None,
) -> list[str]:
    """Why the bracket of a design fed with measured readings is not guaranteed by the set-up alone
    (empty: it is, while the observer's monitor sees no failure); the offline replay and the sensor
    service both report it.

    The law is checked at the readings only, so the design must declare a sampled margin
    (``[uncertainty] sample_period`` ``H``) at least the largest gap between two readings, and the
    observer cuts its bracket at every ``t = j H`` (:class:`~etpo.shared.observer.BracketObserver`):
    each of those instants must be a reading.

    Parameters
    ----------
    design : Design
    times : ndarray or None
        The readings' times (``None``: a live source, not known in advance).
    bounds : Uncertainty, optional
        What the plant file declares, if it is not the design's own (an exact design on a plant
        with bounds runs the wrong model).
    has_inputs : bool
        The readings carry the plant's input (else the observer assumes the scenario's).
    input_band, covered_band : float
        The band the transmitted input is held within, and the band the plant file's disturbance
        bound was calibrated for (``etpo fit --input-band``; ``None``: not known). A design that
        declares its own covered band (``[uncertainty] input_band``, part of its id) is checked
        against that one instead: a sensor holding the input wider than the observer's bounds assume
        is not guaranteed.
    """
    from etpo.shared.law_dynamics import intersects

    notes = []
    robust = intersects(design)
    if bounds is not None and bounds.needs_robust_observer and not robust:
        notes.append(
            "the plant declares model, disturbance or noise bounds, and this design runs the exact nominal model"
        )
    declared = design.uncertainty.sample_period if robust and design.uncertainty is not None else 0.0
    if declared == 0.0:
        notes.append(
            "the law is checked at the readings only, and this design has no margin for the time between "
            "(declare [uncertainty] sample_period)"
        )
    elif times is None:
        notes.append(
            f"live readings: their times are not known in advance, the design assumes a check every {declared:g} s "
            f"(at t = j * {declared:g} s)"
        )
    else:
        t = np.asarray(times, dtype=float)
        gap = float(np.max(np.diff(t))) if t.size > 1 else 0.0
        grid = declared * np.arange(math.ceil(t[0] / declared - 1e-9), math.floor(t[-1] / declared + 1e-9) + 1)
        off = grid[np.abs(t[np.clip(np.searchsorted(t, grid), 0, t.size - 1)] - grid) > 1e-9 * np.maximum(1.0, grid)]
        if gap > declared * (1 + 1e-9):
            notes.append(f"readings up to {gap:g} s apart, the design's sampled margin covers gaps of {declared:g} s")
        elif off.size:
            notes.append(
                f"no reading at t = {off[0]:g} s: the design assumes a check at every multiple of {declared:g} s"
            )
    held = design.uncertainty.input_band if design.uncertainty is not None else None
    covered, whose = (covered_band, "the plant file's") if held is None else (held, "the design's")
    if covered is not None and input_band > covered * (1 + 1e-12):
        notes.append(
            f"the input is held up to {input_band:g} off, {whose} disturbance bound covers {covered:g} "
            "(etpo fit --input-band; etpo tune --replay re-declares it)"
        )
    if design.system.m and not has_inputs:
        notes.append("the readings carry no input: the observer assumes the design's scenario input")
    program = program_of(design)
    if program is not None and times is not None and np.size(times):
        # The sensor checks the input against the program at the readings only, and a record's input is held
        # from one reading to the next: a switch between two readings is an error the sensor never sees.
        t = np.asarray(times, dtype=float)
        inside = program.times[(program.times > t[0]) & (program.times <= t[-1])]
        k = np.searchsorted(t, inside)  # the nearest reading is at k or k - 1
        near = np.minimum(np.abs(t[np.minimum(k, t.size - 1)] - inside), np.abs(t[np.maximum(k - 1, 0)] - inside))
        between = inside[near > 1e-9 * np.maximum(1.0, np.abs(inside))]
        if between.size:
            notes.append(
                f"the input program switches at t = {between[0]:g} s, between two readings: the sensor checks the "
                "input against it at the readings only (give the program's switch times on readings)"
            )
    return notes


#: Why a reading was skipped (counted, never fatal).
BAD_READING_REASONS = ("nonfinite", "backwards", "outputs", "inputs", "negative_input")


@dataclass(frozen=True)
class Reading:
    """One reading of the sensor.

    Attributes
    ----------
    t : float
        Plant time in seconds.
    y : (r,) ndarray
        The measured outputs ``y_meas = C x + v``.
    u : (m,) ndarray or None
        The known input measured with it; ``None``: the design's scenario input (a simulator).
    """

    t: float
    y: np.ndarray
    u: np.ndarray | None = None


class Readings(Protocol):
    """A measurement source: readings in time order (a live source may break the order; the
    trigger counts and skips what does)."""

    def __iter__(self) -> Iterator[Reading]: ...


def record_readings(record: Record, *, t0: float | None = None) -> Iterator[Reading]:
    """The rows of a checked record as readings, times shifted so the first is at 0 (or at ``-t0``).

    The input columns are the input measured with each row; a record without input columns gives
    ``u = None`` (the design's scenario input).
    """
    start = float(record.t[0]) if t0 is None else float(t0)
    has_u = record.u.shape[1] > 0
    for i in range(len(record)):
        yield Reading(float(record.t[i]) - start, record.y[i].copy(), record.u[i].copy() if has_u else None)


def simulated_readings(
    trajectory: tuple[np.ndarray, np.ndarray, np.ndarray], *, noise_std: float = 0.0, seed: int = 0
) -> Iterator[Reading]:
    """Readings of a simulated plant on its sampling grid: ``(ts, X, Y)`` of
    :meth:`SampleSource.trajectory <etpo.shared.sensor_core.SampleSource.trajectory>`, with
    optional Gaussian noise clipped at 0; the input is the scenario's (``u = None``)."""
    ts, _, Y = trajectory
    rng = np.random.default_rng(seed)
    for t, y in zip(ts.tolist(), Y, strict=True):
        meas = np.maximum(y + noise_std * rng.standard_normal(y.shape), 0.0) if noise_std > 0 else y.copy()
        yield Reading(float(t), meas)


class BandPredictor(Protocol):
    """A predictive law's band at a time, kept by the events sent (:class:`etpo.shared.predictive.Replica`)."""

    def band(self, t: float) -> tuple[np.ndarray, np.ndarray]: ...

    def sent(self, event: Event) -> None: ...


@dataclass
class ReadingStats:
    """What a trigger saw: readings offered, skipped by reason, clipped, and transmissions by reason."""

    readings: int = 0
    used: int = 0
    clipped: int = 0
    skipped: Counter[str] = field(default_factory=Counter)
    sent: Counter[str] = field(default_factory=Counter)
    #: Plant time of the first skipped reading per reason (for the report).
    first_skipped_at: dict[str, float] = field(default_factory=dict)
    #: Readings below what the declared noise allows (sent as ``assumption``), and the first one's time.
    below_noise: int = 0
    first_below_noise_at: float | None = None

    @property
    def transmissions(self) -> int:
        return sum(self.sent.values())

    def to_dict(self) -> dict[str, Any]:
        return {
            "readings": self.readings,
            "used": self.used,
            "clipped_negative": self.clipped,
            "below_noise": self.below_noise,
            "skipped": dict(self.skipped),
            "first_skipped_at": dict(self.first_skipped_at),
            "transmissions": self.transmissions,
            "by_reason": dict(self.sent),
        }


class ReadingTrigger:
    """The event law on readings (module docstring): :meth:`offer` one reading, get the event to send.

    Parameters
    ----------
    law : BandLaw
        ``alpha``, ``beta``, ``abs_threshold``, ``rule`` and optionally ``min_inter_event``.
    n_outputs : int
        ``r``: a reading with another number of outputs is skipped.
    n_inputs : int
        ``m``: a reading whose input has another length is skipped (``u = None`` is always accepted).
    input_band : float
        An input is sent when some entry moved more than this from the last sent input (0: on any change).
    deadband : float, optional
        The deadband policy instead of the law's band: ``y_k -/+ deadband``, reason ``deadband``, no
        minimum inter-event time (the simulator's ``--policy deadband``).
    predictor : BandPredictor, optional
        A predictive law's replica of the observer (its band at a time).
    program : InputSchedule, optional
        The input program the input band is kept around (:func:`~etpo.shared.input_band.program_of`):
        an input is sent when it is more than ``input_band`` off the program; a sent input that is off
        it ends the program, and the band is kept around the last sent input from then on.
    noise : Uncertainty, optional
        The declared noise and sensor range: a reading below ``-v_abs`` (and not at ``y_min``) is sent
        at once as ``assumption`` (module docstring). ``None``: readings are not checked against it.
    """

    def __init__(
        self,
        law: BandLaw,
        n_outputs: int,
        n_inputs: int,
        *,
        input_band: float = 0.0,
        deadband: float | None = None,
        predictor: BandPredictor | None = None,
        program: InputSchedule | None = None,
        noise: Uncertainty | None = None,
    ) -> None:
        if not math.isfinite(input_band) or input_band < 0:
            raise ValueError(f"input_band must be finite and >= 0, got {input_band}")
        if laws.predictive(law) and predictor is None:
            raise ValueError("a predictive law needs the sensor's replica of the observer (etpo.shared.predictive)")
        #: The band at a time and what was sent (a predictive law's replica); ``None``: the band of the last sample.
        self.predictor = predictor
        self.law = law
        self.r = int(n_outputs)
        self.m = int(n_inputs)
        self.input_band = float(input_band)
        self.deadband = None if deadband is None else float(deadband)
        self.tau = 0.0 if deadband is not None else float(getattr(law, "min_inter_event", 0.0) or 0.0)
        self.stats = ReadingStats()
        self._seq = -1
        self._t_last = -math.inf
        self._t_sent = -math.inf
        self._band: tuple[np.ndarray, np.ndarray] | None = None
        self._u_sent: np.ndarray | None = None
        #: The input program the band is kept around; ``None``: the last sent input (or the program ended).
        self.program = program
        self._late = False
        #: The lowest reading the declared noise allows, and the sensor's bottom (a reading at it is saturated).
        self._floor = None if noise is None else (-np.asarray(noise.v_abs, dtype=float), np.asarray(noise.y_min))
        self._below_noise = False

    @property
    def band(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(lo, hi)``: the band the next readings are checked against (``None`` before the first is sent)."""
        return self._band

    def _skip(self, reason: str, t: float) -> None:
        self.stats.skipped[reason] += 1
        self.stats.first_skipped_at.setdefault(reason, t)

    def check(self, reading: Reading) -> Reading | None:
        """The reading as the law uses it (negative outputs clipped), or ``None`` if it is skipped."""
        self.stats.readings += 1
        t = float(reading.t)
        y = np.asarray(reading.y, dtype=float).ravel()
        u = None if reading.u is None else np.asarray(reading.u, dtype=float).ravel()
        if y.size != self.r:
            self._skip("outputs", t)
            return None
        if u is not None and u.size != self.m:
            self._skip("inputs", t)
            return None
        if not math.isfinite(t) or not np.all(np.isfinite(y)) or (u is not None and not np.all(np.isfinite(u))):
            self._skip("nonfinite", t)
            return None
        if t <= self._t_last:
            self._skip("backwards", t)
            return None
        if u is not None and np.any(u < 0):  # a positive system's input is >= 0: the observer must not hold it
            self._skip("negative_input", t)
            return None
        self._t_last = t
        if self._floor is not None:
            floor, bottom = self._floor
            if np.any((y < floor - 1e-12 * np.maximum(1.0, np.abs(floor))) & (y != bottom)):
                self.stats.below_noise += 1
                if self.stats.first_below_noise_at is None:
                    self.stats.first_below_noise_at = t
                self._below_noise = True  # sent by send(), whatever the band says
        if np.any(y < 0):
            self.stats.clipped += 1
            y = np.maximum(y, 0.0)
        self.stats.used += 1
        return Reading(t, y, u)

    def offer(self, reading: Reading) -> Event | None:
        """Check one reading; the event to transmit, or ``None`` (inside the band, or skipped)."""
        rd = self.check(reading)
        return None if rd is None else self.send(rd)

    def send(self, rd: Reading) -> Event | None:
        """The event for a reading :meth:`check` returned, or ``None`` if the law keeps quiet."""
        reason, output = self._decide(rd)
        if reason is None:
            return None
        self._seq += 1
        self._t_sent = rd.t
        if self.deadband is not None:
            self._band = (rd.y - self.deadband, rd.y + self.deadband)
        else:
            self._band = band(self.law, rd.y) if self.predictor is None else (rd.y, rd.y)
        if rd.u is not None:
            self._u_sent = rd.u
            if self.program is not None and off_program(self.program, self.input_band, rd.t, rd.u):
                self.program = None  # the observer holds this input from here on: so does the band
        self._late = False
        self.stats.sent[REASON_NAMES[reason]] += 1
        event = Event(self._seq, rd.t, rd.y, reason, output, rd.u)
        if self.predictor is not None:
            self.predictor.sent(event)
        return event

    def _decide(self, rd: Reading) -> tuple[int | None, int]:
        if self._below_noise:
            self._below_noise = False
            return TRIGGER_ASSUMPTION, -1
        if self._band is None:
            return TRIGGER_INITIAL, -1
        crossed = violation(rd.y, *(self._band if self.predictor is None else self.predictor.band(rd.t)))
        if not laws.has_band(self.law) and rd.t - self._t_sent >= self.law.period * (1 - 1e-9):
            crossed = TRIGGER_PERIODIC, -1
        moved = rd.u is not None and (
            off_program(self.program, self.input_band, rd.t, rd.u)
            if self.program is not None
            else self._u_sent is None or bool(np.any(np.abs(rd.u - self._u_sent) > self.input_band))
        )
        if crossed is None and not moved and not self._late:
            return None, -1
        if rd.t - self._t_sent < self.tau:
            # Held back by the minimum inter-event time: sent at the first reading after it, as "late" (an
            # input off its band too: the observer assumed the old input meanwhile, even if it came back).
            self._late = self._late or crossed is not None or moved
            return None, -1
        if self._late:
            return TRIGGER_LATE, -1 if crossed is None else crossed[1]
        if crossed is not None:
            return (TRIGGER_DEADBAND, crossed[1]) if self.deadband is not None else crossed
        return TRIGGER_INPUT, -1

    def offer_batch(self, t: np.ndarray, Y: np.ndarray) -> tuple[int, Event] | None:
        """Offer the readings ``(t[i], Y[i])`` (no input) in order, up to the first one the law sends.

        Returns its index and event, or ``None`` if none is sent (all were offered). The same law as
        :meth:`offer` one reading at a time (a batch of one is a batch): only the stretch of readings
        that are plainly inside the band, before anything is pending, is checked at once.
        """
        t = np.asarray(t, dtype=float)
        Y = np.asarray(Y, dtype=float).reshape(len(t), -1)
        start = 0
        if (
            self._band is not None
            and self.predictor is None  # a predictive band moves with the replica's prediction
            and laws.has_band(self.law)  # a periodic trigger fires on time, not on the band
            and not self._late
            and len(t)
            and Y.shape[1] == self.r
            and t[0] > self._t_last
            and np.all(np.isfinite(t))
            and np.all(np.isfinite(Y))
            and np.all(Y >= 0)
            and np.all(np.diff(t) > 0)
        ):
            lo, hi = self._band
            outside = np.flatnonzero(np.any((lo > Y) | (hi < Y), axis=1))
            start = int(outside[0]) if outside.size else len(t)
            if start:  # inside the band, nothing pending: offer() would keep quiet on each
                self.stats.readings += start
                self.stats.used += start
                self._t_last = float(t[start - 1])
        for i in range(start, len(t)):
            ev = self.offer(Reading(float(t[i]), Y[i]))
            if ev is not None:
                return i, ev
        return None

    def events(self, readings: Iterable[Reading]) -> Iterator[Event]:
        """The events of ``readings``, lazily."""
        for rd in readings:
            ev = self.offer(rd)
            if ev is not None:
                yield ev
