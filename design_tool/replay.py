"""Offline replay of measured readings: readings -> event law -> events -> bracket observer -> estimates.

``etpo simulate DESIGN --replay FILE`` runs here, in one process, the same pieces the services
run over the network: :class:`~etpo.shared.readings.ReadingTrigger` decides what the sensor
sends, and :class:`~etpo.shared.observer.BracketObserver` holds each transmitted sample and its
input from ``t_k`` on. The bracket is evaluated at *every* reading, sent or not, and compared
with what that reading proves about the output (:func:`~etpo.shared.measurement.reading_interval`
of the declared noise bound and sensor range): ``output_coverage`` is the fraction of readings
whose interval meets ``[C lower, C upper]``. A real plant's state is unknown, so this is the
only check of the bracket the data allows.

Each sample goes to the observer with the input it was read with (``apply(t_k, y_k, u_k)``, held
from ``t_k`` on). What the observer's :class:`~etpo.shared.assumptions.AssumptionMonitor` records
is the replay's honest status: a *proven* failure (``obs.assumptions.failed``) withdraws the
guarantee, an *unverified* one (``obs.assumptions.unverified``) is reported and keeps it.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np

from etpo.shared.design_file import Design
from etpo.shared.errors import InputError
from etpo.shared.event_law import TRIGGER_LATE, Event
from etpo.shared.first_reading import check_first_reading
from etpo.shared.input_band import sensor_program
from etpo.shared.measurement import reading_interval
from etpo.shared.observer import BracketObserver
from etpo.shared.predictive import replica_for
from etpo.shared.readings import Reading, ReadingStats, ReadingTrigger, reading_guarantee
from etpo.shared.uncertainty import Uncertainty

__all__ = ["ReplayResult", "replay"]


@dataclass
class ReplayResult:
    """One offline replay.

    Attributes
    ----------
    design : Design
    t, y : (N,), (N, r) ndarray
        The readings the law used (skipped ones left out).
    u : (N, m) ndarray
        Their inputs (the scenario's where a reading had none).
    upper, lower : (N, n) ndarray
        The bracket at every reading (after applying the sample sent at it, if any).
    y_lo, y_hi : (N, r) ndarray
        What each reading proves about the true output (noise bound and sensor range).
    events : list of Event
        What the sensor sent.
    stats : ReadingStats
    uncertainty : Uncertainty
        The bounds the coverage was judged with.
    notes : list of str
        Why the run is not guaranteed by construction (empty: nothing in its set-up breaks it).
    observer_failures : list of dict
        Assumptions the observer's monitor proved to fail (``{name, t, detail}``).
    observer_unverified : list of dict
        Assumptions it could no longer verify (``{name, t, detail}``; the guarantee stands on them).
    period : float
        The record's sampling period.
    """

    design: Design
    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    upper: np.ndarray
    lower: np.ndarray
    y_lo: np.ndarray
    y_hi: np.ndarray
    events: list[Event]
    stats: ReadingStats
    uncertainty: Uncertainty
    notes: list[str]
    observer_failures: list[dict[str, Any]]
    observer_unverified: list[dict[str, Any]]
    period: float

    @property
    def C(self) -> np.ndarray:
        return self.design.system.C

    @property
    def out_lower(self) -> np.ndarray:
        """``C lower`` at every reading."""
        return self.lower @ self.C.T

    @property
    def out_upper(self) -> np.ndarray:
        """``C upper`` at every reading."""
        return self.upper @ self.C.T

    @property
    def covered(self) -> np.ndarray:
        """Per reading: its interval meets the bracket on every output."""
        return np.all((self.y_hi >= self.out_lower) & (self.y_lo <= self.out_upper), axis=1)

    @property
    def saturated(self) -> np.ndarray:
        top, bottom = self.uncertainty.saturated(self.y)
        return np.any(top | bottom, axis=1)

    @property
    def output_coverage(self) -> float:
        return float(np.mean(self.covered)) if self.t.size else 0.0

    @property
    def periodic_equivalent(self) -> int:
        """What a periodic sensor at the record's period sends over the same span."""
        return int(np.floor((self.t[-1] - self.t[0]) / self.period + 1e-9)) + 1 if self.t.size else 0

    def failed_assumptions(self) -> list[dict[str, Any]]:
        """``[{name, t, count}]``: what did not hold, first time and how often (the observer's own
        reports first, then the readings' checks)."""
        out = [dict(f) for f in self.observer_failures]
        for name, mask in (("output_coverage", ~self.covered), ("saturated_reading", self.saturated)):
            if np.any(mask):
                out.append({"name": name, "t": float(self.t[np.argmax(mask)]), "count": int(mask.sum())})
        if self.stats.below_noise:  # (sent as `assumption`: the observer service withdraws it there too)
            out.append({"name": "noise bound v_abs (a reading below -v_abs)", "t": self.stats.first_below_noise_at,
                        "count": self.stats.below_noise})  # fmt: skip
        late = [ev.t for ev in self.events if ev.reason == TRIGGER_LATE]
        if late:
            out.append({"name": "min_inter_event", "t": float(late[0]), "count": len(late)})
        return out

    @property
    def guaranteed(self) -> bool:
        return not self.notes and not any(f["name"] != "saturated_reading" for f in self.failed_assumptions())

    def summary(self, settle: float | None = None) -> dict[str, Any]:
        """The ``--json`` report (``settle``: the settling time of ``late_half_width``, default half the record)."""
        from etpo.design_tool.simulation import late_half_width

        width = self.out_upper - self.out_lower
        late_from = float(0.5 * (self.t[0] + self.t[-1])) if settle is None else float(settle)
        law = self.design.law
        return {
            "design_id": self.design.design_id,
            "samples": int(self.t.size),
            "transmissions": len(self.events),
            "periodic_equivalent": self.periodic_equivalent,
            "transmission_fraction": len(self.events) / self.periodic_equivalent if self.periodic_equivalent else 0.0,
            "by_reason": dict(Counter(ev.reason_name for ev in self.events)),
            "output_coverage": self.output_coverage,
            "uncovered": int((~self.covered).sum()),
            "saturated": int(self.saturated.sum()),
            "guaranteed": self.guaranteed,
            "failed_assumptions": self.failed_assumptions(),
            "unverified_assumptions": [dict(f) for f in self.observer_unverified],
            "not_guaranteed_because": list(self.notes),
            "law": {
                "alpha": law.alpha,
                "beta": law.beta,
                "abs_threshold": law.abs_threshold,
                "rule": law.rule,
                **({"kind": law.kind, "summary": law.summary} if law.kind != "relative" else {}),
            },
            "output_bracket_width": {
                "median": float(np.median(width)),
                "max": float(np.max(width)),
                "final": [float(v) for v in width[-1]],
            },
            "late_half_width": list(late_half_width(self.t, self.upper, self.lower, late_from)),
            "late_output_half_width": list(late_half_width(self.t, self.out_upper, self.out_lower, late_from)),
            "late_from": late_from,
            "final": {"t": float(self.t[-1]), "upper": self.upper[-1].tolist(), "lower": self.lower[-1].tolist()},
            "readings": self.stats.to_dict(),
        }


def replay(
    design: Design,
    readings: list[Reading],
    *,
    period: float,
    uncertainty: Uncertainty | None = None,
    input_band: float | None = None,
    covered_band: float | None = None,
) -> ReplayResult:
    """Run the event law and the observer over ``readings`` (see the module docstring).

    Parameters
    ----------
    design : Design
        Plant, gain, law and the scenario's initial bracket (``xhat0``, ``xlow0``: for a real
        plant, the prior box of ``[uncertainty]``).
    readings : list of Reading
        In time order, starting at ``t = 0`` (:func:`~etpo.shared.readings.record_readings`).
    period : float
        The record's sampling period (for the periodic baseline).
    uncertainty : Uncertainty, optional
        The declared noise bound and sensor range the coverage is judged with (default: the
        design's own, else exactly known).
    input_band : float, optional
        Band of the transmitted input (:class:`~etpo.shared.readings.ReadingTrigger`); default the
        band the design's bounds cover (``[uncertainty] input_band``), else 0.
    covered_band : float, optional
        The input band the declared disturbance bound covers (the plant file's ``[record]``).

    Raises
    ------
    InputError
        If the readings' inputs do not match the plant's input count, no reading is usable, or
        the first reading is impossible for every state of the initial bracket (the prior box or
        the noise bound contradicts the data).
    """
    sysm = design.system
    unc = uncertainty or getattr(design, "uncertainty", None) or Uncertainty.exact(sysm)
    with_u = [rd for rd in readings if rd.u is not None]
    if with_u and np.asarray(with_u[0].u).size != sysm.m:
        raise InputError(
            f"the readings carry {np.asarray(with_u[0].u).size} input(s), the design's plant has {sysm.m}: "
            "map the record's input columns to the plant's inputs"
        )
    if input_band is None:
        held = None if design.uncertainty is None else design.uncertainty.input_band
        input_band = 0.0 if held is None else held
    trigger = ReadingTrigger(
        design.law, sysm.r, sysm.m, input_band=input_band, predictor=replica_for(design),
        program=sensor_program(design, input_band), noise=unc,
    )  # fmt: skip
    used: list[Reading] = []
    sent: list[Event | None] = []
    for rd in readings:
        checked = trigger.check(rd)
        if checked is None:
            continue
        used.append(checked)
        sent.append(trigger.send(checked))
    if not used:
        raise InputError("no usable reading in the record")
    events = [ev for ev in sent if ev is not None]
    obs = BracketObserver(design)
    N, n = len(used), sysm.n
    upper, lower = np.empty((N, n)), np.empty((N, n))
    for i, (rd, ev) in enumerate(zip(used, sent, strict=True)):
        if ev is not None:
            obs.apply(ev.t, ev.y, ev.u)
        est = obs.estimate(rd.t)
        upper[i], lower[i] = est.upper, est.lower
    t = np.array([rd.t for rd in used])
    y = np.array([rd.y for rd in used])
    u = np.array([design.scenario.input.at(rd.t) if rd.u is None else rd.u for rd in used]).reshape(N, sysm.m)
    y_lo, y_hi = reading_interval(y, unc.v_abs, unc.v_rel, unc.y_min, unc.y_max)
    check_first_reading(design, unc, float(t[0]), y[0])
    notes = reading_guarantee(
        design, np.array([rd.t for rd in used]), bounds=unc, has_inputs=bool(with_u), input_band=input_band,
        covered_band=covered_band,
    )  # fmt: skip
    mon = obs.assumptions
    failed, unverified = [f.to_dict() for f in mon.failed], [f.to_dict() for f in mon.unverified]
    return ReplayResult(
        design, t, y, u, upper, lower, y_lo, y_hi, events, trigger.stats, unc, notes, failed, unverified, period
    )
