"""The band a sensor's law keeps after each transmission it sent, for the dashboard and the summary.

A static law (``relative``, ``absolute``, ``mixed``) keeps the band of the last reading sent
(:func:`~etpo.shared.event_law.band`), held until the next; a ``predictive`` law keeps a band around
the observer's prediction, which moves between samples, so the sensor runs a
:class:`~etpo.shared.predictive.Replica` fed exactly what it published (in publication order, which
the sources' background lookahead runs ahead of) and reports the replica's band at the sample and on
a grid up to the next one; ``periodic`` (and a non-event policy) keeps none.
"""

from __future__ import annotations

import math

import numpy as np

from etpo.shared import laws
from etpo.shared.design_file import Design
from etpo.shared.event_law import Event, band
from etpo.shared.predictive import replica_for

__all__ = ["Band", "SentBand"]

#: ``(t, lo, hi)``: edges (k, r) in force from each time ``t`` (k,) on.
Band = tuple[np.ndarray, np.ndarray, np.ndarray]


class SentBand:
    """Follow the transmissions of one plant and say the band in force after each.

    Parameters
    ----------
    design : Design
        The design the sensor publishes (its law).
    policy : str
        The source's policy; only ``"event"`` keeps the law's band.
    step : float
        Grid step of a predictive band between samples [s] (plant time ``j * step``).
    """

    def __init__(self, design: Design, policy: str, step: float) -> None:
        self.law = design.law
        self.keeps_band = policy == "event" and laws.has_band(design.law)
        self.replica = replica_for(design) if self.keeps_band else None
        self.step = float(step)
        self._t_last = -math.inf

    def sent(self, ev: Event) -> Band | None:
        """Take the event just published; the band in force from ``ev.t`` on, or ``None`` (no band)."""
        self._t_last = float(ev.t)
        if not self.keeps_band:
            return None
        if self.replica is None:
            lo, hi = band(self.law, ev.y)
        else:
            self.replica.sent(ev)
            lo, hi = self.replica.band(ev.t)
        return np.array([ev.t]), lo[None, :], hi[None, :]

    def until(self, t: float) -> Band | None:
        """A predictive band on the grid after the last event sent, before ``t`` (call it before :meth:`sent`
        of the event at ``t``); ``None`` for a band held from sample to sample, or none."""
        if self.replica is None or not math.isfinite(self._t_last):
            return None
        j0, j1 = math.floor(self._t_last / self.step) + 1, math.ceil(t / self.step) - 1
        ts = [j * self.step for j in range(j0, j1 + 1) if self._t_last < j * self.step < t]
        if not ts:
            return None
        edges = [self.replica.band(s) for s in ts]
        return np.array(ts), np.array([lo for lo, _ in edges]), np.array([hi for _, hi in edges])

    def prediction(self, t: float) -> list[float] | None:
        """The replica's prediction ``yhat(t)`` (``t`` at or after the last event sent); ``None`` unless predictive."""
        return None if self.replica is None else [float(v) for v in self.replica.prediction(t)]
