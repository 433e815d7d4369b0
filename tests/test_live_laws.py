"""Every event law of etpo.shared.laws through the live services, with real processes on loopback.

For each law (relative, absolute, mixed, predictive with either predictor, periodic) and for the
sampled monitor with a declared ``sample_period``, an ``etpo sensor`` at speed 0 publishes to an
``etpo observer --until-end``: both end, the counts agree (sent = received = applied, the offline
source's count), the observer ends guaranteed, and every estimate it published (whatever its status:
at speed 0 the END may overtake the samples, and the observer says ``gap`` until they are in)
contains the true state, recomputed here. Under the predictive law the sensor's replica and the
observer predict the same ``yhat`` at the end (each summary reports its own). The bracket check's
control: the same estimates against the truth of another initial state are broken.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace

import numpy as np
import pytest
from fault_lab import GUARANTEED, Lab

from etpo.demo import example_design
from etpo.shared.design_file import Design, save_design
from etpo.shared.sensor_core import SampleSource
from etpo.shared.uncertainty import Uncertainty
from etpo.shared.wire import EstimateMessage, EstimateStatus

pytestmark = [pytest.mark.network]

HORIZON = 4.0
#: Check period of the sampled cases [s] (the design's ``sample_period`` and the sensor's ``--h``).
CHECK = 0.01
#: Each case: the law's overrides, and whether the sensor runs the sampled monitor at ``CHECK``.
CASES = {
    "relative": ({}, False),
    "absolute": ({"kind": "absolute", "abs_threshold": 0.05}, False),
    "mixed": ({"kind": "mixed", "abs_threshold": 0.02, "rel": 0.1}, False),
    "predictive-model": ({"kind": "predictive", "abs_threshold": 0.05}, False),
    "predictive-midpoint": ({"kind": "predictive", "abs_threshold": 0.05, "predictor": "midpoint"}, False),
    "periodic": ({"kind": "periodic", "period": 0.5}, False),
    "relative-sampled": ({}, True),
    "predictive-sampled": ({"kind": "predictive", "abs_threshold": 0.05}, True),
}


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    lab = Lab(tmp_path_factory.mktemp("live-laws"))
    try:
        yield lab
    finally:
        lab.close()


def _design(law: dict, sampled: bool) -> Design:
    d = example_design("academic").with_law(**law)
    d = d.with_scenario(d.scenario.with_overrides(horizon=HORIZON))
    if sampled:
        exact = Uncertainty.exact(d.system)
        d = replace(d, uncertainty=replace(exact, sample_period=CHECK, x_max=np.full(d.system.n, 100.0)))
    return d


def _source(design: Design, sampled: bool) -> SampleSource:
    return SampleSource(design, monitor="sampled", h=CHECK) if sampled else SampleSource(design)


def broken(ests: list[tuple[float, EstimateMessage]], source: SampleSource) -> list[tuple[float, float]]:
    """``(t, worst margin)`` of the estimates that miss ``source``'s true state."""
    out = []
    for _, m in ests:
        x = source.state_at(m.t)
        margin = float(min(np.min(m.upper - x), np.min(x - m.lower)))
        if margin < -1e-9 * max(1.0, float(np.max(np.abs(x)))):
            out.append((m.t, margin))
    return out


@pytest.mark.parametrize("case", sorted(CASES))
def test_each_law_runs_live_and_its_guaranteed_estimates_hold(lab: Lab, case: str) -> None:
    law, sampled = CASES[case]
    design = _design(law, sampled)
    path = lab.tmp / f"{case}.toml"
    save_design(design, path)
    plant = case
    monitor = ["--monitor", "sampled", "--h", str(CHECK)] if sampled else []
    obs = lab.observer(f"obs-{case}", path, "--plant-id", plant, "--until-end")
    sensor = lab.sensor(f"sensor-{case}", path, "--plant-id", plant, "--speed", "0", "--linger", "0.5", *monitor)
    assert sensor.wait(60) == 0, sensor.output
    assert obs.wait(30) == 0, obs.output
    s = lab.summary(f"sensor-{case}")
    p = lab.summary(f"obs-{case}")["plants"][plant]
    source = _source(design, sampled)
    sent = len(list(_source(design, sampled)))
    assert (s["ended"], s["certified"], s["samples_sent"]) == ("ended", True, sent), s
    assert (p["status"], p["guaranteed"], p["applied"], p["received"]) == ("ended", True, sent, {"accepted": sent}), p
    ests = lab.recorder.estimates_of(plant, design)
    assert len(ests) > sent and ests[-1][1].status == EstimateStatus.ENDED
    assert sum(m.status in GUARANTEED for _, m in ests) >= 2
    assert not broken(ests, source)
    # Control: the same check finds the estimates broken against another plant's truth.
    other = design.with_scenario(design.scenario.with_overrides(x0=3.0 * design.scenario.x0 + 1.0))
    assert broken(ests, _source(other, sampled))
    if law.get("kind") == "predictive":
        assert s["prediction"] is not None and p["prediction"] is not None
        np.testing.assert_allclose(p["prediction"], s["prediction"], rtol=1e-12, atol=1e-12)
    else:
        assert s["prediction"] is None and p["prediction"] is None
