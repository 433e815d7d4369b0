"""Issue 17's attacks on the stream, with real processes on loopback: a forged sample, a forged
END, a forged START, and a sensor frozen under the default lease.

Each attack runs without a key (the development mode: the forgery is caught as a *conflict* when
the real stream contradicts it, and the guarantee is withdrawn) and with the plant's stream key
(the forgery is counted ``auth`` and dropped; the real stream stays guaranteed). In every case no
estimate marked guaranteed may miss the true state, except -- without a key -- between a forged
sample and the real one that exposes it (counted and printed: a key is what closes that window).
The frozen-sensor case's control (silence taken as checked) is in tests/test_stream_auth.py,
in one process, where the attestation limit can be switched off.
"""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest
from fault_lab import GUARANTEED, Lab

from etpo.demo import example_design
from etpo.shared.design_file import Design
from etpo.shared.event_law import Event
from etpo.shared.keys import PlantKeys
from etpo.shared.sensor_core import SampleSource
from etpo.shared.stream_auth import write_key
from etpo.shared.wire import EstimateStatus, SensorState, SensorStatus, encode_sample, encode_sensor_status

pytestmark = [pytest.mark.network]

TOL = 1e-9


@pytest.fixture(scope="module")
def design() -> Design:
    return example_design("academic")


@pytest.fixture(scope="module")
def events(design: Design) -> list[Event]:
    return list(SampleSource(design))


def _key_args(lab: Lab, plant: str, keyed: bool) -> list[str]:
    return ["--key", str(write_key(lab.tmp / f"{plant}.key"))] if keyed else []


def _broken(ests, design: Design, session: int, after_wall: float = -np.inf) -> list[tuple[float, float]]:
    """``(t, worst margin)`` of the estimates of ``session`` marked guaranteed (arriving after
    ``after_wall``) that do not contain the true state."""
    src = SampleSource(design)
    out = []
    for w, m in ests:
        if m.session != session or m.status not in GUARANTEED or w <= after_wall:
            continue
        x = src.state_at(m.t)
        margin = float(min(np.min(m.upper - x), np.min(x - m.lower)))
        if margin < -TOL * max(1.0, float(np.max(np.abs(x)))):
            out.append((m.t, margin))
    return out


def _wait_sample(lab: Lab, plant: str, design: Design, seq: int, timeout: float = 30) -> tuple[float, int]:
    """``(wall, session)`` of the first sample ``seq`` of ``plant`` seen on the wire."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for w, sid, s in lab.recorder.sample_sessions(plant, design):
            if s == seq:
                return w, sid
        time.sleep(0.005)
    raise AssertionError(f"no sample {seq} of {plant} within {timeout} s")


def _quiet_gap(events: list[Event], lo: int = 3, hi: int = 15) -> int:
    """The sample after which the sensor is silent longest (the forger's best window)."""
    return max(range(lo, hi), key=lambda k: events[k + 1].t - events[k].t)


def _publisher(lab: Lab, key: str):
    return lab.session.declare_publisher(key)


# -- a forged sample --------------------------------------------------------------------------------


@pytest.mark.parametrize("keyed", [False, True], ids=["no-key", "key"])
def test_a_forged_next_sample(lab: Lab, design: Design, events: list[Event], keyed: bool) -> None:
    plant = f"fs{int(keyed)}"
    d, key = lab.tmp / "design.toml", _key_args(lab, plant, keyed)
    k = _quiet_gap(events)
    obs = lab.observer("observer", d, "--plant-id", plant, *key)
    sensor = lab.sensor("sensor", d, "--plant-id", plant, "--speed", "1", *key)
    forger = _publisher(lab, PlantKeys.for_plant(plant).samples)
    try:
        _, sid = _wait_sample(lab, plant, design, k)
        nxt = events[k + 1]
        forged = Event(k + 1, events[k].t + 0.01, np.array([50.0]), nxt.reason, nxt.output)
        forger.put(encode_sample(design.design_id, sid, forged))
        real_wall, _ = _wait_sample(lab, plant, design, k + 1)
        while sum(1 for _, s, q in lab.recorder.sample_sessions(plant, design) if q == k + 1) < 2:
            time.sleep(0.01)  # the forged copy and the real one have both been seen
        assert sensor.wait(60) == 0, sensor.output
        time.sleep(0.5)
    finally:
        forger.undeclare()
    obs.stop()
    p = lab.summary("observer")["plants"][plant]
    ests = lab.recorder.estimates_of(plant, design)
    real_wall = max(w for w, s, q in lab.recorder.sample_sessions(plant, design) if q == k + 1)
    if keyed:
        assert p["received"].get("auth") == 1 and "conflict" not in p["received"], p["received"]
        assert (p["status"], p["guaranteed"], p["applied"], p["authenticated"]) == ("ended", True, len(events), True)
        assert not _broken(ests, design, sid) and all(m.authenticated for _, m in ests)
        return
    # Without a key the forged sample was taken first; the real one raised the conflict alarm.
    assert p["received"].get("conflict", 0) >= 1 and not p["guaranteed"], p
    assert p["not_guaranteed_because"][0].startswith("conflict: seq"), p["not_guaranteed_because"]
    assert p["conflict"] is not None and not p["authenticated"]
    late = [m for w, m in ests if w > real_wall + 0.3 and m.session == sid]
    assert late and not any(m.status in GUARANTEED for m in late)  # withdrawn for good
    assert not any(m.authenticated for _, m in ests)
    window = _broken(ests, design, sid)
    print(f"forged sample without a key: {len(window)} broken estimates marked guaranteed before the real one came")


# -- a forged END -----------------------------------------------------------------------------------


@pytest.mark.parametrize("keyed", [False, True], ids=["no-key", "key"])
def test_a_forged_end_does_not_end_the_run(lab: Lab, design: Design, events: list[Event], keyed: bool) -> None:
    plant = f"fe{int(keyed)}"
    d, key = lab.tmp / "design.toml", _key_args(lab, plant, keyed)
    k = 5
    obs = lab.observer("observer", d, "--plant-id", plant, "--until-end", *key)
    sensor = lab.sensor("sensor", d, "--plant-id", plant, "--speed", "2", *key)
    forger = _publisher(lab, PlantKeys.for_plant(plant).status)
    try:
        _, sid = _wait_sample(lab, plant, design, k)
        T = design.scenario.horizon
        end = SensorStatus(sid, SensorState.END, k, T, T, 2.0, 0.0, True)
        forger.put(encode_sensor_status(design.design_id, end))
        _wait_sample(lab, plant, design, k + 4)
        assert obs.proc.poll() is None, f"--until-end stopped on the forged END:\n{obs.output}"
        assert sensor.wait(60) == 0, sensor.output
        rc = obs.wait(30)
    finally:
        forger.undeclare()
    p = lab.summary("observer")["plants"][plant]
    ests = [(w, m) for w, m in lab.recorder.estimates_of(plant, design) if m.session == sid]
    if keyed:
        assert rc == 0 and lab.summary("observer")["plants"][plant]["status_rejected"].get("auth") == 1
        assert (p["status"], p["guaranteed"], p["applied"]) == ("ended", True, len(events))
        assert not _broken(ests, design, sid)
        return
    assert not (rc == 0 and p["guaranteed"]), (rc, p["status"])
    assert p["received"].get("conflict", 0) >= 1 and not p["guaranteed"], p
    # The final estimate the forged END made was withdrawn: the last word for the session is not a guarantee.
    assert ests and ests[-1][1].status not in GUARANTEED


# -- a forged START ---------------------------------------------------------------------------------


@pytest.mark.parametrize("keyed", [False, True], ids=["no-key", "key"])
def test_a_forged_start_during_a_live_session(lab: Lab, design: Design, events: list[Event], keyed: bool) -> None:
    plant = f"ft{int(keyed)}"
    d, key = lab.tmp / "design.toml", _key_args(lab, plant, keyed)
    obs = lab.observer("observer", d, "--plant-id", plant, *key)
    sensor = lab.sensor("sensor", d, "--plant-id", plant, "--speed", "2", *key)
    forger = _publisher(lab, PlantKeys.for_plant(plant).status)
    try:
        _, sid = _wait_sample(lab, plant, design, 4)
        T = design.scenario.horizon
        forged_at = time.time()
        forger.put(encode_sensor_status(design.design_id, SensorStatus(sid ^ 1, SensorState.START, -1, 0.0, T, 2.0,
                                                                       time.time(), True)))  # fmt: skip
        assert sensor.wait(60) == 0, sensor.output
        time.sleep(0.5)
    finally:
        forger.undeclare()
    obs.stop()
    p = lab.summary("observer")["plants"][plant]
    ests = lab.recorder.estimates_of(plant, design)
    if keyed:
        assert p["status_rejected"].get("auth") == 1 and p["sessions"] == 1
        assert (p["status"], p["guaranteed"], p["applied"]) == ("ended", True, len(events))
        assert not _broken(ests, design, sid)
        return
    assert p["received"].get("conflict", 0) >= 1 and p["conflict"].startswith("conflict: START"), p
    assert not any(m.status in GUARANTEED for w, m in ests if w > forged_at + 0.3)


# -- a frozen sensor --------------------------------------------------------------------------------


def test_a_frozen_sensor_under_the_default_lease_leaves_no_broken_guarantee(lab: Lab, design: Design, events) -> None:
    plant = "fz"
    d = lab.tmp / "design.toml"
    lab.observer("observer", d, "--plant-id", plant)
    sensor = lab.sensor("sensor", d, "--plant-id", plant, "--speed", "1")
    _, sid = _wait_sample(lab, plant, design, 4)
    sensor.proc.send_signal(signal.SIGSTOP)
    frozen = time.time()
    try:
        time.sleep(4.0)  # the default 10 s lease: the observer still sees the sensor alive
    finally:
        sensor.proc.send_signal(signal.SIGKILL)
        sensor.proc.wait(10)
    ests = lab.recorder.estimates_of(plant, design)
    after = [m for w, m in ests if w > frozen + 1.5 and m.session == sid]
    assert after, "the real-time grid published nothing while the sensor was frozen"
    assert any(m.status == EstimateStatus.UNPROVEN for m in after)
    assert not any(m.status in GUARANTEED for m in after)
    assert not _broken(ests, design, sid)
