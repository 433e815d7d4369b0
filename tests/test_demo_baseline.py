"""The demo's fair comparison (etpo/demo_baseline.py): the tuned laws it runs, and the accuracy it measures."""

from __future__ import annotations

import numpy as np
import pytest

from etpo.demo import example_design
from etpo.demo_baseline import TUNED, law_for, reached
from etpo.demo_report import build_report, format_report
from etpo.design_tool.accuracy_spec import AccuracySpec
from etpo.design_tool.tune import Simulated, tune
from etpo.shared.sensor_core import SampleSource
from etpo.shared.wire import EstimateMessage, EstimateStatus


@pytest.mark.parametrize("example", sorted(TUNED))
def test_the_stored_best_law_meets_the_declared_accuracy_with_no_more_samples_than_periodic(example: str) -> None:
    paper = example_design(example)
    spec = AccuracySpec.for_system(TUNED[example].accuracy, paper.system)
    sim = Simulated(plant=TUNED[example].plant)
    best = law_for(example, "best", paper)
    assert best.law.kind == TUNED[example].best
    out = sim.run(best)
    assert out.valid and out.violations == 0
    assert spec.met(spec.achieved(out.t, out.upper, out.lower, best.system.C, best.scenario.horizon))
    # The periodic baseline the demo searches: the fewest samples that guarantee the same accuracy.
    periodic = tune(paper, spec, sim, ["periodic"]).winner
    assert periodic is not None and periodic.meets
    assert out.sends <= periodic.sends
    # The stored periodic parameter is that winner, and one sample fewer does not make it.
    assert periodic.sends == sim.run(law_for(example, "periodic", paper)).sends
    horizon = paper.scenario.horizon
    if periodic.sends > 1:
        fewer = 2 * horizon if periodic.sends == 2 else horizon / (periodic.sends - 2)
        out = sim.run(law_for(example, "periodic", paper).with_law(period=fewer))
        assert out.sends == periodic.sends - 1
        assert not (out.valid and spec.met(spec.achieved(out.t, out.upper, out.lower, paper.system.C, horizon)))


def test_the_relative_law_is_the_papers_design_unchanged() -> None:
    paper = example_design("academic")
    assert law_for("academic", "relative", paper) is paper
    assert sum(1 for _ in SampleSource(paper)) == 27  # Table 1's count


def _estimates(design, half: float, status: EstimateStatus = EstimateStatus.GUARANTEED) -> list[EstimateMessage]:
    truth = SampleSource(design)
    out = []
    for k, t in enumerate(np.linspace(0, design.scenario.horizon, 41)):
        x = truth.state_at(t)
        out.append(EstimateMessage(1, k, float(t), status, x + half, np.maximum(x - half, 0.0), x))
    return out


def test_the_reached_accuracy_is_the_published_brackets_and_a_wider_one_fails() -> None:
    design = example_design("academic")
    spec = AccuracySpec.for_system("x1<=0.01@T/2,x2<=0.01@T/2", design.system)
    values, guaranteed = reached(design, spec, _estimates(design, 0.005))
    assert guaranteed and spec.met(values) and values == pytest.approx((0.005, 0.005), rel=1e-6)
    values, guaranteed = reached(design, spec, _estimates(design, 0.02))  # the must-break case
    assert guaranteed and not spec.met(values)
    _, guaranteed = reached(design, spec, _estimates(design, 0.005, EstimateStatus.UNPROVEN))
    assert not guaranteed  # an unproven estimate after the settling time guarantees nothing


def test_the_report_prints_the_equal_accuracy_baseline_and_the_papers_law() -> None:
    design = law_for("academic", "best", example_design("academic"))
    sensor = {"plant_id": "academic", "samples_sent": 2, "final_state": [0.1, 0.1], "horizon": 10.0,
              "payload_bytes": 84, "bytes_per_sample": 42.0, "status_messages": 4, "status_bytes": 232,
              "periodic_equivalent": 11, "period": 1.0, "saving_percent": 81.8}  # fmt: skip
    plant = {"received": {"accepted": 2}, "final": {"midpoint": [0.1, 0.1]}, "ended": True, "status": "ended"}
    comparison = {"accuracy": "x1<=0.01@T/2,x2<=0.01@T/2", "accuracy_reached": "x1 0.0037, x2 0.0084",
                  "accuracy_met": True, "baseline_accuracy": "x1<=0.01@T/2,x2<=0.01@T/2", "periodic_equivalent": 3,
                  "period": 5.0, "paper_law_samples": 27, "paper_law_accuracy": "x1 0.085, x2 0.0084",
                  "paper_law_met": False}  # fmt: skip
    r = build_report(design, "academic", 0.0, sensor, {"plants": {"academic": plant}}, [], comparison)
    assert r["saving_percent"] == pytest.approx(100 * (1 - 2 / 3))
    assert r["periodic_bytes"] == round(3 * 42.0 + 2 * 58)
    assert r["byte_saving_percent"] == pytest.approx(100 * (1 - (84 + 232) / r["periodic_bytes"]))
    text = format_report(r)
    assert "3 samples (one every 5 s)" in text and "for the same guaranteed accuracy" in text
    assert "27 samples, reaches x1 0.085, x2 0.0084 (does not meet it" in text
    assert "law predictive" in text
