"""The observer's plant state under the ``periodic`` law: its samples (reason ``periodic``) keep the
guarantee, since its observer assumes no band between samples; under a law with a band the same
samples withdraw it (the periodic policy does not keep that band)."""

from __future__ import annotations

import pytest
from sim_helpers import example1
from stream_helpers import sample_message, status_message

from etpo.observer_service.state import PlantState
from etpo.shared.design_file import Design
from etpo.shared.event_law import TRIGGER_PERIODIC
from etpo.shared.sensor_core import SampleSource
from etpo.shared.wire import EstimateStatus, SensorState

SID = 0x80000001


def _run(design: Design, sent: Design) -> PlantState:
    """A plant state of ``design`` fed START, then the periodic samples of ``sent``'s sensor."""
    events = list(SampleSource(sent, policy="periodic", period=0.5))
    assert {ev.reason for ev in events[1:]} == {TRIGGER_PERIODIC}
    plant = PlantState("p", design, publish_rate=0.0, gap_timeout=1.0)
    plant.on_status(status_message(design, SensorState.START, SID), 0.0)
    for ev in events:
        verdict, _ = plant.on_sample(sample_message(design, SID, ev), 0.0)
        assert verdict.reason is None, verdict
    return plant


def test_periodic_samples_keep_the_periodic_law_guaranteed() -> None:
    periodic = example1().with_law(kind="periodic", period=0.5)
    plant = _run(periodic, periodic)
    assert plant.status == EstimateStatus.GUARANTEED and plant.summary()["not_guaranteed_because"] == []


@pytest.mark.parametrize("law", [{}, {"kind": "absolute", "abs_threshold": 0.05}], ids=["relative", "absolute"])
def test_periodic_samples_withdraw_a_banded_law_s_guarantee(law: dict) -> None:
    design = example1().with_law(**law)
    plant = _run(design, design)
    assert plant.status == EstimateStatus.UNGUARANTEED
    assert plant.summary()["not_guaranteed_because"][0] == "periodic"
