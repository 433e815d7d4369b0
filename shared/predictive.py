"""The sensor's side of the predictive law: a replica of the observer, and the events it triggers.

The band of a ``predictive`` law (:mod:`etpo.shared.laws`) is centred on the observer's prediction
``yhat(t) = C zeta(t) + e_k`` (:meth:`BracketObserver.prediction
<etpo.shared.observer.BracketObserver.prediction>`; ``zeta`` the point state of the ``model`` predictor
or the bracket's midpoint), a deterministic function of what the sensor transmitted: the point state,
its correction at each sample, the open-loop meet and the cuts at silent checks all run on data both
sides hold. The sensor therefore runs a :class:`Replica`: the same ``BracketObserver`` class, the
same design, fed exactly the events it sent, so its prediction is the observer's bit for bit
(``tests/test_laws_predictive.py`` checks it at every sample).

:func:`predictive_events` is the exact monitor of the simulator (:class:`~etpo.shared.sensor_core.SampleSource`
supplies the plant): the margins ``y - lo(t)`` and ``hi(t) - y`` are scanned on a grid well below
the fastest time constant of plant and bracket, and a sign change is refined with Brent's method.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

import numpy as np
from scipy.optimize import brentq

from etpo.shared import laws
from etpo.shared.errors import InputError
from etpo.shared.event_law import TRIGGER_INITIAL, TRIGGER_LOWER, Event, violation
from etpo.shared.observer import BracketObserver

if TYPE_CHECKING:
    from etpo.shared.design_file import Design
    from etpo.shared.sensor_core import SampleSource

__all__ = ["Replica", "predictive_events", "replica_for"]

#: Scan step of the exact monitor, in units of the fastest time constant of plant and bracket.
_SCAN_FRACTION = 0.01


class Replica:
    """The observer's predictor, run by the sensor on what it transmitted.

    Parameters
    ----------
    design : Design
        The design the observer runs (same law, gain, bounds and scenario).
    """

    def __init__(self, design: Design) -> None:
        if not laws.predictive(design.law):
            raise ValueError(f"a replica is the predictive law's; this design's law is {design.law.kind}")
        self.law = design.law
        self.observer = BracketObserver(design)

    def sent(self, event: Event) -> None:
        """Feed the replica one transmitted event (exactly what the observer receives)."""
        self.observer.apply(event.t, event.y, event.u)

    def prediction(self, t: float) -> np.ndarray:
        """``yhat(t)``, ``t`` at or after the last event sent."""
        return self.observer.prediction(t)

    def band(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)``: the band the law keeps the measured output in at ``t``."""
        return laws.edges(self.law, self.prediction(t))


def replica_for(design: Design) -> Replica | None:
    """The replica a sensor of ``design`` runs for its trigger (``None`` unless the law is predictive)."""
    return Replica(design) if laws.predictive(design.law) else None


def predictive_events(source: SampleSource) -> Iterator[Event]:
    """The transmissions of a predictive sensor on ``source``'s plant under the exact monitor.

    It finds the crossings of the moving band (noiseless). The sampled monitor is not here: it runs
    the sensor's own trigger (:class:`~etpo.shared.readings.ReadingTrigger` with a :class:`Replica`)
    on the readings :class:`~etpo.shared.sensor_core.SampleSource` takes every ``source.h``.

    Raises
    ------
    InputError
        For noise (the exact monitor is noiseless).
    ZenoError
        After ``source.max_events`` events.
    """
    from etpo.shared.sensor_core import ZenoError

    replica = Replica(source.design)
    if source.noise_std > 0:
        raise InputError("the predictive law's exact monitor is noiseless; use --monitor sampled for noise")
    F = replica.observer.dynamics.flow.F
    rate = max(source.plant.rate_scale(), float(np.max(np.abs(np.linalg.eigvals(F)))), 1e-9)
    T = source.horizon
    step = min(_SCAN_FRACTION / rate, T / 200.0)
    ts, _, Y = source.trajectory(step)
    if ts[-1] < T:
        ts, Y = np.append(ts, T), np.vstack([Y, source.output_at(T)])
    ev = Event(0, 0.0, source.output_at(0.0), TRIGGER_INITIAL, -1)
    yield ev
    replica.sent(ev)
    seq, t_k, j = 0, 0.0, 1
    while j < len(ts):
        t = float(ts[j])
        crossed = violation(Y[j], *replica.band(t))
        if crossed is None:
            j += 1
            continue
        reason, i = crossed
        t_e = _root(source, replica, reason, i, max(float(ts[j - 1]), t_k), t)
        seq += 1
        if seq > source.max_events:
            raise ZenoError(f"more than {source.max_events} events before t = {t_e:.6g} s under the predictive law")
        ev = Event(seq, t_e, source.output_at(t_e), reason, i)
        yield ev
        replica.sent(ev)
        t_k = t_e
        while j < len(ts) and ts[j] <= t_e:
            j += 1


def _root(source: SampleSource, replica: Replica, reason: int, i: int, a: float, b: float) -> float:
    """The time in ``(a, b]`` where output ``i`` reaches the band's edge (``b`` if the margin is negative at ``a``)."""

    def margin(t: float) -> float:
        lo, hi = replica.band(t)
        y = source.output_at(t)[i]
        return float(y - lo[i] if reason == TRIGGER_LOWER else hi[i] - y)

    if margin(a) <= 0 or a >= b:
        return b
    return float(brentq(margin, a, b, xtol=1e-13, rtol=1e-15))
