"""The band a live sensor shows its dashboard (sensor_service/sent_band.py), through the real
:class:`SensorRun` on a local Zenoh session: a static law's band of the last sample, held; a predictive
law's band of the sensor's replica (fed what was published, so it is the observer's), at each sample
and on a grid up to the next, with the true output inside it everywhere; none for ``periodic``.
A predictive sensor used to stop at its first sample here."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import zenoh

from etpo.demo import example_design
from etpo.sensor_service.service import SensorRun
from etpo.shared.design_file import Design
from etpo.shared.event_law import band
from etpo.shared.predictive import Replica
from etpo.shared.sensor_core import SampleSource
from etpo.shared.shutdown import StopFlag

HORIZON = 4.0
LAWS = {
    "relative": {},
    "mixed": {"kind": "mixed", "abs_threshold": 0.02, "rel": 0.1},
    "predictive-model": {"kind": "predictive", "abs_threshold": 0.05},
    "predictive-midpoint": {"kind": "predictive", "abs_threshold": 0.05, "predictor": "midpoint"},
    "periodic": {"kind": "periodic", "period": 0.5},
}


class BandLog:
    """A dashboard that keeps the band rows it is sent, ``(t, lo, hi)``, and ignores the rest."""

    def __init__(self) -> None:
        self.rows: list[tuple[float, np.ndarray, np.ndarray]] = []
        self.calls = 0

    def band(self, t: Any, lo: Any, hi: Any) -> None:
        self.calls += 1
        for row in zip(np.atleast_1d(t), np.atleast_2d(lo), np.atleast_2d(hi), strict=True):
            self.rows.append((float(row[0]), row[1], row[2]))

    def truth(self, *args: Any) -> None:
        pass

    def event(self, *args: Any) -> None:
        pass

    def finish(self, *args: Any) -> None:
        pass


@pytest.fixture(scope="module")
def session() -> Iterator[zenoh.Session]:
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    with zenoh.open(conf) as s:
        yield s


def _run(session: zenoh.Session, design: Design, plant: str) -> tuple[BandLog, SensorRun]:
    tel = BandLog()
    run = SensorRun(
        session, design, plant_id=plant, source=SampleSource(design), speed=0.0, period=0.5, linger=0.0,
        cache=16, telemetry=tel, stop=StopFlag(),  # type: ignore[arg-type]
    )  # fmt: skip
    run.run()
    return tel, run


def _expected(design: Design, ts: list[float]) -> list[tuple[np.ndarray, np.ndarray]]:
    """The band the law keeps at each time of ``ts`` (ascending), from the offline events."""
    events, k = list(SampleSource(design)), -1
    replica = Replica(design) if design.law.kind == "predictive" else None
    out = []
    for t in ts:
        while k + 1 < len(events) and events[k + 1].t <= t:
            k += 1
            if replica is not None:
                replica.sent(events[k])
        out.append(band(design.law, events[k].y) if replica is None else replica.band(t))
    return out


@pytest.mark.parametrize("which", sorted(LAWS))
def test_the_sensor_shows_the_band_its_law_keeps(session: zenoh.Session, which: str) -> None:
    design = example_design("academic").with_law(**LAWS[which])
    design = design.with_scenario(design.scenario.with_overrides(horizon=HORIZON))
    tel, run = _run(session, design, f"band-{which}")
    events = list(SampleSource(design))
    s = run.summary
    assert s.ended == "ended" and s.samples_sent == len(events)
    predictive = design.law.kind == "predictive"
    assert (s.prediction is not None) == predictive
    if which == "periodic":
        assert tel.rows == []
        return
    ts = [t for t, _, _ in tel.rows]
    assert ts == sorted(ts) and {ev.t for ev in events} <= set(ts)
    for (t, lo, hi), (lo_w, hi_w) in zip(tel.rows, _expected(design, ts), strict=True):
        np.testing.assert_allclose(lo, lo_w, rtol=1e-12, atol=1e-12, err_msg=f"t = {t}")
        np.testing.assert_allclose(hi, hi_w, rtol=1e-12, atol=1e-12, err_msg=f"t = {t}")
    source = SampleSource(design)
    outside = [
        t
        for t, lo, hi in tel.rows
        if np.any(source.output_at(t) < lo - 1e-9) or np.any(source.output_at(t) > hi + 1e-9)
    ]
    assert not outside
    if not predictive:
        assert ts == [ev.t for ev in events]  # held from sample to sample
        return
    # The grid reaches the end, and the band moved: held at the last sample, the output would leave it.
    assert ts[-1] > HORIZON - 2 * HORIZON / 2000
    d = design.law.abs_threshold
    held = [next(ev.y for ev in reversed(events) if ev.t <= t) for t in ts]  # the last sample's band, held
    assert any(np.any(np.abs(source.output_at(t) - y_k) > d + 1e-9) for t, y_k in zip(ts, held, strict=True))
