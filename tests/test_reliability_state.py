"""Reliability of the observer's per-plant state without a network (issue 8).

Sessions switch explicitly and never mix, liveliness is per session, duplicated and reordered
delivery is applied once and in order, lost samples are detected and logged with their times,
a checkpoint restores the state bit-exactly, and an observer serving a pattern follows a
bounded number of plants.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from stream_helpers import design_fixture, events_fixture, offline_estimate, sample_message, status_message

from etpo.benchmarks.inproc import RecordingSession
from etpo.observer_service.checkpoint import load_checkpoint, save_checkpoint
from etpo.observer_service.service import CAPACITY, ObserverService
from etpo.observer_service.state import PARKED_MAX, PlantState
from etpo.observer_service.validation import DUPLICATE, SESSION, SampleStream
from etpo.shared.errors import InputError
from etpo.shared.event_law import TRIGGER_LOWER, Event
from etpo.shared.keys import PlantKeys
from etpo.shared.shutdown import StopFlag
from etpo.shared.telemetry import NullTelemetry
from etpo.shared.wire import EstimateStatus, SensorState

A = 0x80000001
B = 0x80000002
#: The module-scoped fixtures ``design`` and ``events``: pytest collects them from this module's names.
SHARED_FIXTURES = (design_fixture, events_fixture)


def _feed(plant: PlantState, design, evs, sid: int, now: float = 0.0) -> list:
    verdicts = []
    for ev in evs:
        v, _ = plant.on_sample(sample_message(design, sid, ev), now)
        verdicts.append(v.reason)
    return verdicts


def _run(design, events, plant: PlantState, sid: int = A) -> None:
    plant.on_status(status_message(design, SensorState.START, sid), 0.0)
    _feed(plant, design, events, sid)
    plant.on_status(status_message(design, SensorState.END, sid, events[-1].seq, design.scenario.horizon), 0.0)


# -- sessions ---------------------------------------------------------------------------------


def test_a_start_switches_sessions_explicitly_and_the_old_one_never_mixes_in(design, events, caplog) -> None:
    plant = PlantState("p", design, publish_rate=0.0, gap_timeout=1.0)
    plant.on_alive(True, A)
    plant.on_status(status_message(design, SensorState.START, A), 0.0)
    _feed(plant, design, events[:6], A)
    plant.on_alive(False, A, now=5.0)  # the sensor was killed
    assert plant.status == EstimateStatus.STALE
    with caplog.at_level(logging.INFO, logger="etpo.observer"):
        plant.on_alive(True, B, now=6.0)  # the restarted sensor's token comes first ...
        assert plant.status == EstimateStatus.STALE  # ... and does not make session A look alive
        plant.on_status(status_message(design, SensorState.START, B), 6.1)
    assert plant.session_id == B and plant.status == EstimateStatus.WAITING
    switch = plant.switches[-1]
    assert (switch.old, switch.new, switch.why, switch.old_applied, switch.old_live) == (A, B, "start", 6, False)
    assert switch.old_status == "stale"
    assert "sensor session 80000001 (6 samples applied, stale) replaced by 80000002 (start)" in caplog.text
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    # Late messages of the dead session are refused, samples and status alike.
    assert _feed(plant, design, events[6:8], A) == [SESSION, SESSION]
    plant.on_status(status_message(design, SensorState.END, A, 26, 10.0), 7.0)
    assert plant.status_rejected[SESSION] == 1
    _run(design, events, plant, B)
    ref = offline_estimate(design, events, design.scenario.horizon)
    final = plant.summary()["final"]
    assert final["upper"] == list(ref.upper) and final["lower"] == list(ref.lower)  # bit-identical
    assert plant.status == EstimateStatus.ENDED and plant.summary()["applied"] == len(events)


def test_replacing_a_live_session_is_a_warning(design, events, caplog) -> None:
    plant = PlantState("p", design, publish_rate=0.0, gap_timeout=1.0)
    plant.on_alive(True, A)
    plant.on_status(status_message(design, SensorState.START, A), 0.0)
    _feed(plant, design, events[:3], A)
    with caplog.at_level(logging.WARNING, logger="etpo.observer"):
        plant.on_status(status_message(design, SensorState.START, B), 1.0)
    assert plant.switches[-1].old_live
    assert "while its sensor was still alive" in caplog.text and "access control" in caplog.text


def test_a_seq_0_sample_cannot_take_over_a_live_session(design, events) -> None:
    plant = PlantState("p", design, publish_rate=0.0, gap_timeout=1.0)
    plant.on_alive(True, A)
    plant.on_status(status_message(design, SensorState.START, A), 0.0)
    _feed(plant, design, events[:3], A)
    assert _feed(plant, design, events[:1], B) == [SESSION]  # a forged or stray seq 0
    assert plant.session_id == A and plant.counts[SESSION] == 1
    _feed(plant, design, events[3:5], A)
    assert plant.summary()["applied"] == 5
    # Once session A's sensor is gone, a seq 0 alone is enough to follow the new one.
    plant.on_alive(False, A, now=2.0)
    assert _feed(plant, design, events[:1], 0x80000003) == [None]
    assert plant.session_id == 0x80000003 and plant.switches[-1].why == "seq 0"


def test_samples_that_overtake_their_start_are_taken_back(design, events) -> None:
    plant = PlantState("p", design, publish_rate=0.0, gap_timeout=1.0)
    plant.on_alive(True, A)
    plant.on_status(status_message(design, SensorState.START, A), 0.0)
    _feed(plant, design, events[:3], A)
    # Session B's first samples arrive before its START (they travel on another key).
    assert _feed(plant, design, events[:4], B) == [SESSION] * 4
    assert plant.counts[SESSION] == 4
    plant.on_status(status_message(design, SensorState.START, B), 1.0)
    assert plant.counts[SESSION] == 0 and plant.unparked == 4
    assert _feed(plant, design, events[4:], B) == [None] * (len(events) - 4)
    plant.on_status(status_message(design, SensorState.END, B, events[-1].seq, 10.0), 2.0)
    # B's START came while A's sensor was alive, unauthenticated: a conflict (issue 17), not guaranteed.
    assert plant.status == EstimateStatus.UNGUARANTEED and plant.summary()["lost"] == 0
    assert plant.summary()["conflict"].startswith("conflict: START of session 80000002")
    assert plant.counts["accepted"] == 3 + len(events) and plant.counts["conflict"] == 1


def test_samples_held_for_an_unannounced_session_are_bounded(design, events) -> None:
    plant = PlantState("p", design, publish_rate=0.0, gap_timeout=1.0)
    plant.on_status(status_message(design, SensorState.START, A), 0.0)
    _feed(plant, design, events[:1], A)
    for k in range(PARKED_MAX + 50):
        plant.on_sample(sample_message(design, 0x90000000 + k, events[1]), 0.0)
    assert plant._parked_count == PARKED_MAX
    assert plant.counts[SESSION] == PARKED_MAX + 50


# -- duplicates, reordering, losses --------------------------------------------------------------


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_any_reordering_with_duplicates_is_applied_once_in_order(design, events, data) -> None:
    order = data.draw(st.permutations(range(len(events))))
    dups = data.draw(st.lists(st.integers(0, len(events) - 1), max_size=15))
    positions = data.draw(st.lists(st.integers(0, len(events)), min_size=len(dups), max_size=len(dups)))
    delivery = list(order)
    for idx, pos in zip(dups, positions, strict=True):
        delivery.insert(pos, idx)
    plant = PlantState("p", design, publish_rate=0.0, gap_timeout=1e9)
    plant.on_status(status_message(design, SensorState.START, A), 0.0)
    applied: list[int] = []
    for i in delivery:
        v, _ = plant.on_sample(sample_message(design, A, events[i]), 0.0)
        applied.extend(ev.seq for ev in v.released)
    plant.on_status(status_message(design, SensorState.END, A, events[-1].seq, 10.0), 0.0)
    assert applied == list(range(len(events)))
    assert plant.counts["accepted"] == len(events) and plant.counts[DUPLICATE] == len(dups)
    ref = offline_estimate(design, events, 10.0)
    final = plant.summary()["final"]
    assert final["upper"] == list(ref.upper) and final["lower"] == list(ref.lower)
    assert plant.status == EstimateStatus.ENDED


def _ev(seq: int) -> Event:
    return Event(seq, float(seq), np.array([1.0]), TRIGGER_LOWER, 0)


def test_every_gap_is_logged_with_its_times_and_outcome() -> None:
    s = SampleStream(gap_timeout=2.0)
    s.offer(_ev(0), 100.0)
    s.offer(_ev(3), 101.0)  # 1, 2 missing
    s.offer(_ev(1), 101.5)
    s.offer(_ev(2), 101.75)  # recovered
    s.offer(_ev(6), 102.0)  # 4, 5 missing, never come
    s.give_up(104.0)
    first, second = s.gap_log
    assert (first.first, first.missing, first.t_before, first.recovered, first.lost) == (1, 2, 0.0, True, 0)
    assert first.seconds == pytest.approx(0.75)
    assert (second.first, second.missing, second.t_before, second.recovered, second.lost) == (4, 2, 3.0, False, 2)
    assert second.seconds == pytest.approx(2.0)
    assert s.gap_seconds == pytest.approx(2.75) and s.lost == 2


def test_a_zenoh_miss_report_gives_the_gap_up_at_once() -> None:
    s = SampleStream(gap_timeout=60.0)
    s.offer(_ev(0), 0.0)
    s.offer(_ev(2), 1.0)
    assert s.gap_open
    assert [e.seq for e in s.zenoh_miss(1, 1.1)] == [2]
    assert s.lost == 1 and not s.gap_open and s.gap_log[-1].seconds == pytest.approx(0.1)
    # The report can also come before the jump is seen: the next gap is given up when it opens.
    s.zenoh_miss(1, 2.0)
    assert [e.seq for e in s.offer(_ev(4), 2.1)] == [4]
    assert s.lost == 2 and s.zenoh_missed == 2


# -- checkpoints ----------------------------------------------------------------------------------


@pytest.mark.parametrize("cut", [0, 1, 9, 20])
def test_a_checkpoint_restores_the_state_bit_exactly(design, events, cut: int, tmp_path: Path) -> None:
    whole = PlantState("p", design, publish_rate=10.0, gap_timeout=1.0)
    _run(design, events, whole)
    part = PlantState("p", design, publish_rate=10.0, gap_timeout=1.0)
    part.on_status(status_message(design, SensorState.START, A), 0.0)
    _feed(part, design, events[:cut], A)
    _feed(part, design, events[cut + 2 : cut + 4], A)  # a gap is open at the checkpoint
    path = tmp_path / "ck.json"
    save_checkpoint(path, design, {"p": part})
    restored = load_checkpoint(path, design, PlantKeys.for_plant("p"), publish_rate=10.0, gap_timeout=1.0, now=50.0)[
        "p"
    ]
    before, after = json.loads(json.dumps(part.snapshot())), restored.snapshot()
    # Identical, but for the open gap's timer, which restarts with the process, and for the
    # resynchronisation: what the sensor sent after the checkpoint is unknown until it says.
    assert after["session"]["stream"]["gap_log"][-1]["opened"] == 50.0
    assert (before["session"]["resync"], after["session"]["resync"]) == (False, True)
    for snap in (before, after):
        del snap["session"]["stream"]["gap_log"][-1]["opened"]
        del snap["session"]["resync"]
    assert after == before
    assert restored.status == (EstimateStatus.GAP if cut else EstimateStatus.WAITING)
    # The sensor's cache sends everything again after the restart.
    verdicts = _feed(restored, design, events, A, now=50.5)
    restored.on_status(status_message(design, SensorState.END, A, events[-1].seq, 10.0), 50.5)
    assert set(verdicts[:cut]) <= {None}
    assert restored.summary()["replayed"] == cut + 2  # the two that waited in the gap buffer too
    a, b = whole.summary(), restored.summary()
    assert b["final"] == a["final"]
    assert b["received"] == a["received"] == {"accepted": len(events)}  # replays are not rejections
    assert b["status"] == "ended" and b["lost"] == 0


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("{not json", "is not JSON"),
        ('{"format": "something else"}', "is not an etpo observer checkpoint"),
        ('{"format": "etpo-observer-checkpoint", "version": 99}', "has version 99"),
        ('{"format": "etpo-observer-checkpoint", "version": 1, "design_id": "0123456789abcdef"}', "belongs to design"),
    ],
)
def test_a_bad_checkpoint_is_refused_in_one_line(design, tmp_path: Path, content: str, message: str) -> None:
    path = tmp_path / "ck.json"
    path.write_text(content)
    with pytest.raises(InputError, match=message):
        load_checkpoint(path, design, PlantKeys.for_plant("p"), publish_rate=0.0, gap_timeout=1.0, now=0.0)


def test_a_damaged_plant_entry_is_refused(design, events, tmp_path: Path) -> None:
    plant = PlantState("p", design, publish_rate=0.0, gap_timeout=1.0)
    _run(design, events[:5], plant)
    path = tmp_path / "ck.json"
    save_checkpoint(path, design, {"p": plant})
    data = json.loads(path.read_text())
    data["plants"]["p"]["session"]["observer"]["upper"] = [1.0]  # wrong length
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match="is damaged"):
        load_checkpoint(path, design, PlantKeys.for_plant("p"), publish_rate=0.0, gap_timeout=1.0, now=0.0)


# -- bounded plants ---------------------------------------------------------------------------------


def test_a_pattern_observer_follows_at_most_max_plants(design, events) -> None:
    svc = ObserverService(
        RecordingSession(),  # type: ignore[arg-type]
        design,
        PlantKeys.for_pattern("etpo/*/y"),
        publish_rate=0.0,
        gap_timeout=1.0,
        telemetry=NullTelemetry(),
        stop=StopFlag(),
        max_plants=3,
    )
    for k in range(10):  # two valid messages each: a plant is made (issue 17: one message is held on probation)
        for ev in events[:2]:
            svc.items.handle((0, f"etpo/plant-{k}/y", sample_message(design, A, ev), 0.0, None))
    assert sorted(svc.plants) == ["plant-0", "plant-1", "plant-2"]
    assert svc.items.summary()["unrouted"][CAPACITY] == 14  # both messages of each of the 7 refused (held or dropped)
    # Plants already followed keep working.
    svc.items.handle((0, "etpo/plant-1/y", sample_message(design, A, events[2]), 0.0, None))
    assert svc.plants["plant-1"].counts["accepted"] == 3
    assert svc.summary()["unrouted"] == {CAPACITY: 14}


# -- reconnections ------------------------------------------------------------------------------


def _progress(design, sid: int, last_seq: int, t: float) -> bytes:
    return status_message(design, SensorState.RUNNING, sid, last_seq, t)


def test_a_sensor_that_comes_back_is_not_trusted_until_its_progress_is_known(design, events) -> None:
    plant = PlantState("p", design, publish_rate=0.0, gap_timeout=5.0)
    plant.on_alive(True, A)
    plant.on_status(status_message(design, SensorState.START, A), 0.0)
    _feed(plant, design, events[:5], A)
    plant.on_alive(False, A, now=1.0)  # the router restarts: the token goes ...
    assert plant.status == EstimateStatus.STALE and not plant.progress_query_due(1.0)
    plant.on_alive(True, A, now=2.0)  # ... and comes back: did the sensor send anything meanwhile?
    assert plant.status == EstimateStatus.GAP
    assert plant.progress_query_due(2.0)
    plant.progress_asked(2.0)
    assert not plant.progress_query_due(2.5) and plant.progress_query_due(2.0 + 1.0)
    # It did: samples 5..7 went while the router was down; they are recovered from its cache.
    plant.on_status(_progress(design, A, 7, events[7].t), 2.1)
    assert plant.status == EstimateStatus.GAP
    _feed(plant, design, events[5:8], A, now=2.2)
    assert plant.status == EstimateStatus.GUARANTEED
    (gap,) = plant.summary()["gap_log"]
    assert (gap["first"], gap["missing"], gap["recovered"]) == (5, 3, True)
    # Next outage: nothing was sent meanwhile; the progress reply says so at once.
    plant.on_alive(False, A, now=3.0)
    plant.on_alive(True, A, now=3.5)
    plant.on_status(_progress(design, A, 7, events[7].t), 3.6)
    assert plant.status == EstimateStatus.GUARANTEED and len(plant.summary()["gap_log"]) == 1
    # And an in-order sample proves the same without a reply.
    plant.on_alive(False, A, now=4.0)
    plant.on_alive(True, A, now=4.5)
    _feed(plant, design, events[8:9], A, now=4.6)
    assert plant.status == EstimateStatus.GUARANTEED
    assert plant.summary()["sensor_vanished"] == 3
