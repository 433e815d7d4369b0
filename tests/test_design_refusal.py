"""A sensor and an observer whose design ids differ refuse each other, each saying so in one line
(issue 17, part 4), with real processes on loopback.

The observer refuses every sample (counted under ``design``, logged once); it answers with one
estimate of status ``waiting`` carrying its own design id, which the sensor's
:class:`~etpo.sensor_service.design_watch.DesignWatch` reads and logs as one line naming both ids.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fault_lab import Lab
from sim_helpers import example1

from etpo.shared.design_file import save_design

pytestmark = [pytest.mark.network]


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[Lab]:
    lab = Lab(tmp_path)
    try:
        yield lab
    finally:
        lab.close()


def test_a_sensor_with_another_design_is_told_so_by_the_observer(lab: Lab) -> None:
    mine, theirs = example1(0.3), example1(0.31)
    assert mine.design_id != theirs.design_id
    save_design(mine, lab.tmp / "observer.toml")
    save_design(theirs, lab.tmp / "sensor.toml")
    obs = lab.observer("observer", lab.tmp / "observer.toml", "--plant-id", "dr")
    sensor = lab.sensor("sensor", lab.tmp / "sensor.toml", "--plant-id", "dr", "--speed", "2", "--linger", "0.5")
    obs.wait_for_line(r"rejected a sample \(design\)", 30)
    line = sensor.wait_for_line("refuses this sensor's samples", 30).string
    assert mine.design_id in line and theirs.design_id in line, line
    assert sensor.wait(60) == 0, sensor.output
    assert obs.stop() == 0, obs.output
    assert sensor.output.count("refuses this sensor's samples") == 1  # one line, not one per sample
    sent = lab.summary("sensor")
    assert sent["observer_refused"] is not None and mine.design_id in sent["observer_refused"]
    seen = lab.summary("observer")
    # Its sensor's token made the plant; every sample was refused (before that, unrouted).
    plant = seen["plants"]["dr"]
    refused = plant["received"].get("design", 0) + seen["unrouted"].get("design", 0)
    assert refused == sent["samples_sent"] and plant["applied"] == 0 and plant["status"] == "waiting"
    assert 1 <= seen["design_notices"] <= 3  # rate-limited: at most one per plant per 5 s


def test_a_sensor_with_the_same_design_hears_nothing_of_the_kind(lab: Lab) -> None:
    """The break case: the same design file on both sides."""
    save_design(example1(0.3), lab.tmp / "design.toml")
    obs = lab.observer("observer", lab.tmp / "design.toml", "--plant-id", "ds")
    sensor = lab.sensor("sensor", lab.tmp / "design.toml", "--plant-id", "ds", "--speed", "2", "--linger", "0.5")
    assert sensor.wait(60) == 0, sensor.output
    assert obs.stop() == 0, obs.output
    sent = lab.summary("sensor")
    assert sent["observer_refused"] is None and sent["observer_seen"] is True
    assert "refuses" not in sensor.output and lab.summary("observer")["design_notices"] == 0
