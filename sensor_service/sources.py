"""Measured sources for the sensor service: readings put through the event law, as the service iterates them.

:class:`ReadingSource` is what :class:`~etpo.sensor_service.service.SensorRun` publishes when the
sensor measures instead of simulating (``etpo sensor --source replay FILE`` or ``--source zenoh
KEY``): the events of :class:`~etpo.shared.readings.ReadingTrigger` over any iterable of
:class:`~etpo.shared.readings.Reading`, up to the horizon. It offers the few attributes the
service reads of a :class:`~etpo.shared.sensor_core.SampleSource` (policy, horizon, the state at
the end, why the run is not guaranteed) and the reading counts for the summary. Bad readings
are logged once per reason (and every ``_LOG_EVERY``-th after), never fatal.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np

from etpo.shared.design_file import Design
from etpo.shared.event_law import Event
from etpo.shared.input_band import sensor_program
from etpo.shared.law_dynamics import bounds_of
from etpo.shared.predictive import replica_for
from etpo.shared.readings import Reading, ReadingTrigger, reading_guarantee

__all__ = ["ReadingSource"]

log = logging.getLogger("etpo.sensor")

#: After the first bad reading of a reason, one log line per this many more.
_LOG_EVERY = 100


class ReadingSource:
    """The transmissions of measured readings (module docstring).

    Parameters
    ----------
    design : Design
    readings : iterable of Reading
        A record's rows, or a live source (which may block, and ends when stopped).
    horizon : float
        Plant seconds to run; readings after it are not used.
    input_band : float
        Band of the transmitted input (:class:`~etpo.shared.readings.ReadingTrigger`).
    kind : str
        ``"replay"`` or ``"zenoh"``, for the reports.
    extra_counts : callable, optional
        Counts the source keeps itself (a live source's undecodable payloads), merged into
        :meth:`reading_counts`.
    times : ndarray, optional
        The readings' times, when known in advance (a record); ``None``: live.
    has_inputs : bool
        The readings carry the plant's input.
    covered_band : float, optional
        The input band the plant file's disturbance bound covers (:func:`~etpo.shared.readings.reading_guarantee`).
    """

    policy = "event"
    #: The law is checked at the readings, like a sampled monitor.
    monitor = "sampled"
    noise_std = 0.0

    def __init__(
        self,
        design: Design,
        readings: Iterable[Reading],
        *,
        horizon: float,
        input_band: float = 0.0,
        kind: str = "replay",
        extra_counts: Any = None,
        times: np.ndarray | None = None,
        has_inputs: bool = True,
        covered_band: float | None = None,
    ) -> None:
        sysm = design.system
        self.design = design
        self.horizon = float(horizon)
        self.kind = kind
        self.trigger = ReadingTrigger(
            design.law, sysm.r, sysm.m, input_band=input_band, predictor=replica_for(design),
            program=sensor_program(design, input_band), noise=bounds_of(design),
        )  # fmt: skip
        self._readings = readings
        self._extra = extra_counts
        self._last_y: np.ndarray | None = None
        self.times = times
        self.has_inputs = has_inputs
        self.input_band = float(input_band)
        self.covered_band = covered_band

    def __iter__(self) -> Iterator[Event]:
        logged: dict[str, int] = {}
        stats = self.trigger.stats
        for rd in self._readings:
            if math.isfinite(rd.t) and rd.t > self.horizon:
                return  # a non-finite time is not the horizon reached: the trigger counts it ("nonfinite")
            ev = self.trigger.offer(rd)
            for reason, count in stats.skipped.items():
                if count != logged.get(reason, 0) and (reason not in logged or count % _LOG_EVERY == 0):
                    log.warning("bad reading (%s) at t = %g s: skipped; %d so far", reason, rd.t, count)
                    logged[reason] = count
            if ev is not None:
                self._last_y = ev.y
                yield ev

    def state_at(self, t: float) -> np.ndarray:
        """A measured plant's state is unknown: empty (the summary's ``final_state``)."""
        return np.empty(0)

    def guarantee_notes(self) -> list[str]:
        """Why the observer's bracket is not guaranteed by the set-up alone
        (:func:`~etpo.shared.readings.reading_guarantee`, as the offline replay reports it)."""
        return reading_guarantee(
            self.design, self.times, has_inputs=self.has_inputs, input_band=self.input_band,
            covered_band=self.covered_band,
        )  # fmt: skip

    def reading_counts(self) -> dict[str, Any]:
        """The readings seen, used, skipped by reason and clipped (for the summary)."""
        out = self.trigger.stats.to_dict()
        if self._extra is not None:
            for k, v in dict(self._extra()).items():
                out["skipped"][k] = out["skipped"].get(k, 0) + v
        return out
