"""``etpo observer --until-end`` under faults, with real processes on loopback (issue 17, part 5).

A transient outage used to end ``--until-end`` with exit 0 and status ``stale``: the router killed
and restarted 1.5 s later, or a sensor frozen past its 1 s lease. Now the observer waits ``--grace``
for the sensor to come back, ends 0 only with every sample applied, and otherwise exits with the
code that says what happened (docs/deploy.md).
"""

from __future__ import annotations

import signal
import time

import pytest
from fault_lab import GUARANTEED, Lab, offline
from sim_helpers import example1

from etpo.observer_service.exits import EXIT_OK, EXIT_STALE
from etpo.shared.design_file import Design
from etpo.shared.wire import EstimateStatus

pytestmark = [pytest.mark.network]

TOL = 1e-9


@pytest.fixture(scope="module")
def design() -> Design:
    return example1(0.3)


def _guaranteed_estimates_contain_the_truth(lab: Lab, plant: str, design: Design) -> int:
    """Every estimate marked guaranteed is the offline observer's after the samples it names (so it
    brackets the true state); returns how many were checked."""
    ref = offline(design)
    checked = 0
    for _, m in lab.recorder.estimates_of(plant, design):
        if m.status in GUARANTEED:
            up, lo = ref.estimate_after(m.seq, m.t)
            assert abs(m.upper - up).max() <= TOL and abs(m.lower - lo).max() <= TOL, m
            checked += 1
    return checked


def test_a_router_restarted_1_5_s_later_is_waited_for_and_the_run_ends_0(lab: Lab, design: Design) -> None:
    d = lab.tmp / "design.toml"
    obs = lab.observer("observer", d, "--plant-id", "h1", "--until-end")  # default grace: 3 leases, 30 s
    sensor = lab.sensor("sensor", d, "--plant-id", "h1", "--speed", "1.5", "--linger", "3")
    lab.recorder.wait_for("h1", design, lambda m: m.seq >= 5 and m.status == EstimateStatus.GUARANTEED, 30)
    lab.router.kill()
    time.sleep(1.5)
    lab.router = lab.start_router()
    assert sensor.wait(60) == 0, sensor.output
    assert obs.wait(60) == EXIT_OK, obs.output  # before the fix: 0 at once, as stale with a few samples
    plant = lab.summary("observer")["plants"]["h1"]
    sent = lab.summary("sensor")["samples_sent"]
    assert plant["sensor_vanished"] >= 1  # the outage was seen
    assert (plant["status"], plant["lost"], plant["received"]["accepted"]) == ("ended", 0, sent)
    assert lab.summary("observer")["until_end"] == {"code": EXIT_OK, "why": []}
    assert _guaranteed_estimates_contain_the_truth(lab, "h1", design) > 0
    print(f"\nrouter SIGKILL, restarted 1.5 s later: observer --until-end exit 0 with {sent}/{sent} samples")


def test_a_router_that_does_not_come_back_ends_the_run_stale(lab: Lab, design: Design) -> None:
    d = lab.tmp / "design.toml"
    obs = lab.observer("observer", d, "--plant-id", "h2", "--until-end", "--grace", "2")
    lab.sensor("sensor", d, "--plant-id", "h2", "--speed", "1.5", "--linger", "3")
    lab.recorder.wait_for("h2", design, lambda m: m.seq >= 5 and m.status == EstimateStatus.GUARANTEED, 30)
    killed = time.monotonic()
    lab.router.kill()
    assert obs.wait(30) == EXIT_STALE, obs.output
    waited = time.monotonic() - killed
    assert 2.0 <= waited < 8.0, waited  # the grace, then at once
    out = lab.summary("observer")
    assert out["until_end"]["code"] == EXIT_STALE and out["plants"]["h2"]["status"] == "stale"
    assert "exit 5: h2: sensor gone past the grace without its END" in obs.output
    print(f"\nrouter SIGKILL for good: observer --until-end --grace 2 exit 5 after {waited:.2f} s")


def test_a_sensor_frozen_past_the_grace_ends_the_run_stale(lab: Lab, design: Design) -> None:
    d = lab.tmp / "design.toml"
    obs = lab.observer("observer", d, "--plant-id", "h3", "--until-end", "--grace", "2")
    sensor = lab.sensor("sensor", d, "--plant-id", "h3", "--speed", "1", "--lease", "1", "--linger", "1")
    lab.recorder.wait_for("h3", design, lambda m: m.seq >= 5 and m.status == EstimateStatus.GUARANTEED, 30)
    frozen = time.monotonic()
    sensor.proc.send_signal(signal.SIGSTOP)
    try:
        assert obs.wait(30) == EXIT_STALE, obs.output  # before the fix: 0, as stale
        waited = time.monotonic() - frozen
    finally:
        sensor.proc.send_signal(signal.SIGCONT)
    assert 2.5 <= waited < 8.0, waited  # the 1 s lease, then the 2 s grace
    plant = lab.summary("observer")["plants"]["h3"]
    assert plant["status"] == "stale" and not plant["guaranteed"]
    print(f"\nsensor SIGSTOP, lease 1 s: observer --until-end --grace 2 exit 5 after {waited:.2f} s")


def test_a_sensor_frozen_within_the_grace_is_waited_for(lab: Lab, design: Design) -> None:
    """The break case of the one above: thawed inside the grace, the run ends 0 with every sample."""
    d = lab.tmp / "design.toml"
    obs = lab.observer("observer", d, "--plant-id", "h4", "--until-end", "--grace", "6")
    sensor = lab.sensor("sensor", d, "--plant-id", "h4", "--speed", "2", "--lease", "1", "--linger", "1")
    lab.recorder.wait_for("h4", design, lambda m: m.seq >= 5 and m.status == EstimateStatus.GUARANTEED, 30)
    sensor.proc.send_signal(signal.SIGSTOP)
    try:
        lab.recorder.wait_for("h4", design, lambda m: m.status == EstimateStatus.STALE, 10)
        time.sleep(1.0)
    finally:
        sensor.proc.send_signal(signal.SIGCONT)
    assert sensor.wait(60) == 0, sensor.output
    assert obs.wait(60) == EXIT_OK, obs.output
    plant = lab.summary("observer")["plants"]["h4"]
    assert (plant["status"], plant["lost"]) == ("ended", 0)
    assert plant["received"]["accepted"] == lab.summary("sensor")["samples_sent"]
