"""The observer's per-plant logic without a network: ordering, gaps, sessions, status, results."""

from __future__ import annotations

import numpy as np
import pytest
from stream_helpers import design_fixture, events_fixture, offline_estimate, sample_message, status_message

from etpo.observer_service.state import PlantState
from etpo.observer_service.validation import BACKWARDS, CONFLICT, DUPLICATE, LATE, MAX_PENDING, SESSION, SampleStream
from etpo.shared.event_law import TRIGGER_LATE, TRIGGER_LOWER, Event
from etpo.shared.wire import (
    DESIGN,
    EstimateStatus,
    SensorState,
    SensorStatus,
    encode_sample,
    encode_sensor_status,
)

SID = 0x80000001
NEW_SID = 0x80000002
#: The module-scoped fixtures ``design`` and ``events``: pytest collects them from this module's names.
SHARED_FIXTURES = (design_fixture, events_fixture)


def _ev(seq: int, t: float) -> Event:
    return Event(seq, t, np.array([1.0]), TRIGGER_LOWER, 0)


def _status(design, state: SensorState, last_seq: int = -1, t: float = 0.0, *, sid: int = SID, certified=True):
    return status_message(design, state, sid, last_seq, t, certified=certified)


def _feed(plant: PlantState, design, events: list[Event], sid: int = SID, now: float = 0.0) -> list:
    out = []
    for ev in events:
        verdict, msgs = plant.on_sample(sample_message(design, sid, ev), now)
        assert verdict.reason is None, verdict
        out.extend(msgs)
    return out


# -- SampleStream -------------------------------------------------------------------------------


def test_in_order_samples_are_released_at_once() -> None:
    s = SampleStream(gap_timeout=1.0)
    assert [e.seq for e in s.offer(_ev(0, 0.0), 0.0)] == [0]
    assert [e.seq for e in s.offer(_ev(1, 0.5), 0.0)] == [1]
    assert not s.gap_open and s.gaps == 0


def test_a_gap_holds_later_samples_until_it_is_filled() -> None:
    s = SampleStream(gap_timeout=1.0)
    s.offer(_ev(0, 0.0), 0.0)
    assert s.offer(_ev(3, 3.0), 0.1) == []
    assert s.offer(_ev(2, 2.0), 0.2) == []
    assert s.gap_open and s.gaps == 1
    assert [e.seq for e in s.offer(_ev(1, 1.0), 0.3)] == [1, 2, 3]
    assert not s.gap_open and s.lost == 0


def test_a_gap_not_filled_in_time_is_a_counted_loss() -> None:
    s = SampleStream(gap_timeout=1.0)
    s.offer(_ev(0, 0.0), 0.0)
    s.offer(_ev(4, 4.0), 10.0)
    assert s.give_up(10.5) == []  # not yet
    assert [e.seq for e in s.give_up(11.0)] == [4]
    assert s.lost == 3 and not s.gap_open
    with pytest.raises(Exception) as info:
        s.offer(_ev(2, 2.0), 12.0)
    assert info.value.reason == LATE


@pytest.mark.parametrize(
    ("seq", "t", "reason"),
    [(1, 1.0, DUPLICATE), (0, 0.0, DUPLICATE), (5, 5.5, DUPLICATE), (3, 0.5, BACKWARDS), (4, 6.0, BACKWARDS)],
)
def test_duplicates_and_time_going_backwards_are_rejected(seq: int, t: float, reason: str) -> None:
    s = SampleStream(gap_timeout=1.0)
    for ev in (_ev(0, 0.0), _ev(1, 1.0), _ev(5, 5.5)):
        s.offer(ev, 0.0)
    with pytest.raises(Exception) as info:
        s.offer(_ev(seq, t), 0.0)
    assert info.value.reason == reason


def test_a_missing_tail_is_detected_from_the_announced_last_sample() -> None:
    s = SampleStream(gap_timeout=1.0)
    s.offer(_ev(0, 0.0), 0.0)
    s.expect_last(2, 0.0)
    assert s.gap_open and not s.complete
    s.give_up(1.0)
    assert s.lost == 2 and s.complete
    with pytest.raises(Exception) as info:
        s.offer(_ev(3, 3.0), 1.0)
    assert info.value.reason == CONFLICT  # a sample after the announced last one is an alarm (issue 17)


def test_a_flood_of_future_sequence_numbers_is_bounded() -> None:
    s = SampleStream(gap_timeout=60.0)
    s.offer(_ev(0, 0.0), 0.0)
    released = []
    for k in range(MAX_PENDING + 1):
        released += s.offer(_ev(10 + k, 10.0 + k), 0.0)
    assert len(s.pending) == 0 and s.lost == 9 and len(released) == MAX_PENDING + 1


# -- PlantState ---------------------------------------------------------------------------------


def test_the_final_estimate_equals_the_offline_observer(design, events) -> None:
    plant = PlantState("academic", design, publish_rate=10.0, gap_timeout=1.0)
    plant.on_status(_status(design, SensorState.START), 0.0)
    assert plant.status == EstimateStatus.WAITING
    msgs = _feed(plant, design, events)
    assert plant.status == EstimateStatus.GUARANTEED
    T = design.scenario.horizon
    msgs += plant.on_status(_status(design, SensorState.END, events[-1].seq, T), 0.0)
    assert plant.status == EstimateStatus.ENDED and plant.finalized
    ref = offline_estimate(design, events, T)
    final = msgs[-1]
    assert final.t == T and final.status == EstimateStatus.ENDED
    np.testing.assert_allclose(final.upper, ref.upper, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(final.lower, ref.lower, rtol=1e-12, atol=1e-15)
    # Every grid point 0, 0.1, ..., < T is published once, in time order, next to the samples.
    ts = [m.t for m in msgs]
    assert ts == sorted(ts)
    grid = {round(10 * t, 9) for t in ts}
    assert all(j in grid for j in range(int(10 * T)))
    # Grid estimates match the offline observer at their times (the held sample is the right one).
    for m in msgs[::17]:
        ref_t = offline_estimate(design, [e for e in events if e.t <= m.t], m.t)
        np.testing.assert_allclose(m.upper, ref_t.upper, rtol=1e-12, atol=1e-15)


def test_reordered_and_duplicated_delivery_gives_the_same_result(design, events) -> None:
    plant = PlantState("academic", design, publish_rate=0.0, gap_timeout=100.0)
    plant.on_status(_status(design, SensorState.START), 0.0)
    order = [events[0], *events[1:][::-1]]  # everything after seq 0 arrives backwards
    for ev in order:
        plant.on_sample(sample_message(design, SID, ev), 0.0)
    v, _ = plant.on_sample(sample_message(design, SID, events[3]), 0.0)
    assert v.reason == DUPLICATE
    assert plant.counts["accepted"] == len(events) and plant.counts[DUPLICATE] == 1
    T = events[-1].t
    plant.on_status(_status(design, SensorState.END, events[-1].seq, T), 0.0)
    ref = offline_estimate(design, events, T)
    np.testing.assert_allclose(plant.summary()["final"]["upper"], ref.upper, rtol=1e-12)
    assert plant.status == EstimateStatus.ENDED


def test_status_follows_gaps_losses_and_liveliness(design, events) -> None:
    plant = PlantState("p", design, publish_rate=0.0, gap_timeout=1.0)
    plant.on_alive(True)
    plant.on_status(_status(design, SensorState.START), 0.0)
    _feed(plant, design, events[:3])
    assert plant.status == EstimateStatus.GUARANTEED
    msgs = _feed(plant, design, events[4:6], now=5.0)
    assert plant.status == EstimateStatus.GAP
    assert msgs and msgs[-1].status == EstimateStatus.GAP  # a status change is published at once
    assert plant.tick(5.5) == []
    after = plant.tick(6.0)  # the gap times out: samples 4, 5 are applied, 3 is lost
    assert [m.seq for m in after[:2]] == [4, 5]
    assert plant.status == EstimateStatus.UNGUARANTEED
    stale = plant.on_alive(False)
    assert plant.status == EstimateStatus.STALE and stale[-1].status == EstimateStatus.STALE
    s = plant.summary()
    assert (s["lost"], s["gaps"], s["guaranteed"], s["sensor_alive"]) == (1, 1, False, False)


def test_uncertified_sensors_and_late_events_are_not_guaranteed(design, events) -> None:
    plant = PlantState("p", design, publish_rate=0.0, gap_timeout=1.0)
    plant.on_status(_status(design, SensorState.START, certified=False), 0.0)
    _feed(plant, design, events[:2])
    assert plant.status == EstimateStatus.UNGUARANTEED
    plant2 = PlantState("p", design, publish_rate=0.0, gap_timeout=1.0)
    plant2.on_status(_status(design, SensorState.START), 0.0)
    late = Event(1, events[1].t, events[1].y, TRIGGER_LATE, 0)
    _feed(plant2, design, [events[0], late])
    assert plant2.status == EstimateStatus.UNGUARANTEED
    assert plant2.summary()["not_guaranteed_because"] == ["late"]


def test_a_new_session_resets_and_the_old_one_is_refused(design, events) -> None:
    plant = PlantState("p", design, publish_rate=0.0, gap_timeout=1.0)
    plant.on_status(_status(design, SensorState.START), 0.0)
    _feed(plant, design, events[:5])
    plant.on_status(_status(design, SensorState.START, sid=NEW_SID), 1.0)
    assert plant.session_id == NEW_SID and plant.status == EstimateStatus.WAITING
    v, _ = plant.on_sample(sample_message(design, SID, events[5]), 1.0)
    assert v.reason == SESSION
    _feed(plant, design, events[:2], sid=NEW_SID)
    assert plant.summary()["applied"] == 2 and plant.sessions == 2


def test_samples_of_another_design_are_counted_and_dropped(design, events) -> None:
    plant = PlantState("p", design, publish_rate=0.0, gap_timeout=1.0)
    v, _ = plant.on_sample(encode_sample("0123456789abcdef", SID, events[0]), 0.0)
    assert v.reason == DESIGN and plant.counts[DESIGN] == 1 and plant.status == EstimateStatus.WAITING


def test_a_sample_that_the_real_time_grid_overtook_gets_the_grid_republished(design, events) -> None:
    plant = PlantState("p", design, publish_rate=10.0, gap_timeout=1.0)
    plant.on_alive(True)
    st = SensorStatus(SID, SensorState.START, -1, 0.0, design.scenario.horizon, 1.0, 1000.0, True)
    plant.on_status(encode_sensor_status(design.design_id, st), 1000.0)
    msgs = _feed(plant, design, events[:3], now=1000.0)
    late = events[3]
    # The wall clock says plant time is 0.5 s past the next sample, which has not arrived yet.
    msgs += plant.tick(1000.0 + late.t + 0.5 + 0.1)
    assert max(m.t for m in msgs) > late.t
    msgs += _feed(plant, design, [late], now=1000.0 + late.t + 0.7)
    msgs += plant.tick(1000.0 + late.t + 0.7)
    assert plant.overtaken == 1
    latest = {m.t: m for m in msgs}  # the last estimate published for each time is the valid one
    for t, m in latest.items():
        ref = offline_estimate(design, [e for e in events[:4] if e.t <= t], t)
        np.testing.assert_allclose(m.upper, ref.upper, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(m.lower, ref.lower, rtol=1e-12, atol=1e-15)
