"""The observer service's scheduling without a network: timers on a heap, the sample channel
drained in bulk with the callbacks' items in arrival order, and ``--until-end`` with a vanished
sensor; and, with a real Zenoh session, the wakes that end the channel's ``recv``.

A stand-in session records the estimates the service publishes; everything else is the service's
own code, driven the way its Zenoh callbacks and main loop drive it.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, replace
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh
from stream_helpers import design_fixture, events_fixture, sample_message, status_message

import etpo.observer_service.service as service_module
from etpo.benchmarks.inproc import CallbackSample, RecordingChannel, RecordingSession
from etpo.observer_service.service import ITEM_ALIVE, ITEM_SAMPLE, ITEM_STATUS, ObserverService
from etpo.observer_service.state import REALTIME_LAG, PlantState
from etpo.shared.event_law import TRIGGER_LOWER, Event
from etpo.shared.keys import PlantKeys
from etpo.shared.qos import wake_key
from etpo.shared.shutdown import StopFlag
from etpo.shared.telemetry import NullTelemetry
from etpo.shared.wire import EstimateStatus, SensorState, SensorStatus, encode_sensor_status

SID = 0x80000001
SHARED_FIXTURES = (design_fixture, events_fixture)


def _service(design, batched: bool = False, **kw: Any) -> ObserverService:
    svc = ObserverService(
        RecordingSession(),  # type: ignore[arg-type]
        design,
        PlantKeys.for_pattern("etpo/*/y"),
        publish_rate=kw.pop("publish_rate", 0.0),
        gap_timeout=kw.pop("gap_timeout", 1.0),
        telemetry=NullTelemetry(),
        stop=StopFlag(),
        batched=batched,
        **kw,
    )
    svc._serving = True  # what run() sets once its subscriptions are declared
    return svc


def _start(design, speed: float = 0.0, wall0: float = 0.0) -> bytes:
    st = SensorStatus(SID, SensorState.START, -1, 0.0, design.scenario.horizon, speed, wall0, True)
    return encode_sensor_status(design.design_id, st)


def _drain(svc: ObserverService, channel: RecordingChannel) -> None:
    """What the main loop does after its ``recv`` returned (``recv`` is the first ``try_recv`` here)."""
    while channel.items:
        svc._step(channel, None)


# -- PlantState.tick_due ------------------------------------------------------------------------


def test_a_plant_needs_no_tick_until_something_is_due(design, events: list[Event]) -> None:
    p = PlantState("a", design, publish_rate=10.0, gap_timeout=2.0)
    assert p.tick_due() == np.inf
    p.on_status(status_message(design, SensorState.START, SID), 0.0)
    for ev in events[:3]:
        p.on_sample(sample_message(design, SID, ev), 5.0)
    assert p.tick_due() == np.inf  # speed 0: no real-time grid, no gap


def test_a_gap_is_due_when_its_timeout_ends_and_not_before(design, events: list[Event]) -> None:
    p = PlantState("a", design, publish_rate=0.0, gap_timeout=2.0)
    p.on_status(status_message(design, SensorState.START, SID), 0.0)
    p.on_sample(sample_message(design, SID, events[0]), 100.0)
    p.on_sample(sample_message(design, SID, events[2]), 100.5)  # events[1] missing
    assert p.tick_due() == pytest.approx(102.5)
    p.tick(102.4)
    assert p.summary()["lost"] == 0 and p.tick_due() == pytest.approx(102.5)
    p.tick(102.5)
    assert p.summary()["lost"] == 1 and p.tick_due() == np.inf


def test_the_real_time_grid_is_due_at_each_point_mapped_to_wall_time(design, events: list[Event]) -> None:
    wall0, rate = 1000.0, 4.0
    p = PlantState("a", design, publish_rate=rate, gap_timeout=2.0)
    p.on_status(_start(design, speed=1.0, wall0=wall0), wall0)
    p.on_sample(sample_message(design, SID, events[0]), wall0)
    # grid point j (plant time j / rate) is due once the sensor's clock, REALTIME_LAG behind, reaches it
    for j in range(3):
        due = p.tick_due()
        assert due == pytest.approx(wall0 + REALTIME_LAG + j / rate)
        assert p.tick(due - 1e-3) == []
        assert [m.t for m in p.tick(due)] == pytest.approx([j / rate])


# -- the service's timer heap -------------------------------------------------------------------


def test_only_the_plants_whose_timer_is_due_are_ticked(design, events: list[Event]) -> None:
    svc = _service(design, gap_timeout=2.0)
    now = time.time()
    start = status_message(design, SensorState.START, SID)
    for pid in ("quiet", "gappy"):
        svc.items.handle((ITEM_STATUS, f"etpo/{pid}/sensor/status", start, now, None))
    svc.items.handle((ITEM_SAMPLE, "etpo/quiet/y", sample_message(design, SID, events[0]), now, None))
    svc.items.handle((ITEM_SAMPLE, "etpo/gappy/y", sample_message(design, SID, events[0]), now, None))
    svc.items.handle((ITEM_SAMPLE, "etpo/gappy/y", sample_message(design, SID, events[2]), now, None))
    assert svc.items.due_plants(now + 1.0) == []
    due = svc.items.due_plants(now + 2.5)
    assert [p.plant_id for p in due] == ["gappy"]
    assert svc.items.due_plants(now + 2.6) == []  # taken off the heap until rescheduled
    svc.items.publish(due[0], due[0].tick(now + 2.5))
    assert svc.plants["gappy"].summary()["lost"] == 1 and svc.plants["quiet"].summary()["lost"] == 0


# -- the sample channel ---------------------------------------------------------------------


@pytest.mark.parametrize("batched", [False, True])
def test_the_samples_in_the_channel_are_handled_together_in_one_turn(design, events: list[Event], batched) -> None:
    svc = _service(design, batched)
    ch = RecordingChannel().attach(svc)
    svc._on_status(CallbackSample("etpo/a/sensor/status", status_message(design, SensorState.START, SID)))
    for ev in events[:5]:
        ch.sample("etpo/a/y", sample_message(design, SID, ev))
    svc._step(ch, ch.try_recv())  # the first one as ``recv`` returned it
    assert not ch.items and svc._idle and not svc._side
    assert svc.plants["a"].summary()["applied"] == 5
    assert len(svc.session.sent["etpo/a/estimate"]) >= 5  # type: ignore[attr-defined]
    if batched:  # the first makes the plant (full path); the other four are one run of the batch engine
        assert svc.items.batch is not None and svc.items.batch.bulk_samples == 4


def test_a_turn_takes_at_most_a_batch_and_then_does_not_wait(design, events: list[Event], monkeypatch) -> None:
    monkeypatch.setattr(service_module, "_BATCH", 2)
    svc = _service(design, batched=True)
    ch = RecordingChannel().attach(svc)
    for ev in events[:3]:
        ch.sample("etpo/a/y", sample_message(design, SID, ev))
    svc._step(ch, None)
    assert len(ch.items) == 1 and not svc._idle  # the next turn must not block in ``recv``
    svc._step(ch, None)
    assert not ch.items and svc._idle


@pytest.mark.parametrize("wake_first", [False, True])
def test_a_callbacks_item_is_handled_where_it_arrived_among_the_samples(
    design, events: list[Event], wake_first: bool
) -> None:
    """The sensor's END arrives after its last samples: handled after them, no gap opens. Handled
    before them (``wake_first``: what taking the callbacks' items ahead of the channel would do),
    the END announces samples not yet seen, and a gap that never was is counted."""
    svc = _service(design, batched=True)
    ch = RecordingChannel().attach(svc)
    svc._on_status(CallbackSample("etpo/a/sensor/status", status_message(design, SensorState.START, SID)))
    ch.sample("etpo/a/y", sample_message(design, SID, events[0]))
    _drain(svc, ch)
    end = status_message(design, SensorState.END, SID, last_seq=events[2].seq)
    if wake_first:
        svc._on_status(CallbackSample("etpo/a/sensor/status", end))
    for ev in events[1:3]:
        ch.sample("etpo/a/y", sample_message(design, SID, ev))
    if not wake_first:
        svc._on_status(CallbackSample("etpo/a/sensor/status", end))  # Zenoh's thread: after the samples
    _drain(svc, ch)
    summary = svc.plants["a"].summary()
    assert summary["applied"] == 3 and summary["ended"]
    assert summary["gaps"] == (1 if wake_first else 0)


def test_a_message_that_only_looks_like_a_wake_is_a_sample(design) -> None:
    svc = _service(design)
    ch = RecordingChannel().attach(svc)
    ch.items.append(CallbackSample("etpo/a/y", b"\x00", attachment=CallbackSample("", b"not the token")))
    ch.items.append(CallbackSample("etpo/a/y", b""))  # no attachment
    _drain(svc, ch)
    # Rejected as samples; an unknown plant whose messages are all invalid is not made (issue 17: floods).
    assert not svc._side and sum(svc.items.unrouted.values()) == 2 and "a" not in svc.plants


def test_wake_keys_are_matched_by_their_pattern() -> None:
    for pattern in ("etpo/a/y", "etpo/*/y", "etpo/tp-$*/y", "etpo/**/y"):
        assert zenoh.KeyExpr(pattern).includes(zenoh.KeyExpr(wake_key(pattern)))
    assert wake_key("etpo/tp-$*/y") == "etpo/tp-/y"


def test_the_main_loop_blocked_in_recv_stops_promptly(design) -> None:
    """A real session: the main loop waits in the channel's ``recv`` (nothing is published); a stop,
    which a signal handler sets only once ``recv`` returns, is seen within about one tick."""
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    session = zenoh.open(conf)
    try:
        stop = StopFlag()
        svc = ObserverService(session, design, PlantKeys.for_pattern("etpo/*/y"), publish_rate=0.0,
                              gap_timeout=1.0, telemetry=NullTelemetry(), stop=stop)  # fmt: skip
        out: dict[str, Any] = {}
        runner = threading.Thread(target=lambda: out.update(svc.run()))
        runner.start()
        time.sleep(0.3)
        assert runner.is_alive() and svc._serving
        t0 = time.monotonic()
        stop.set()
        runner.join(timeout=2.0)
        assert not runner.is_alive() and time.monotonic() - t0 < 5 * service_module._TICK
        assert out["role"] == "observer" and out["plants"] == {}
    finally:
        session.close()


# -- --until-end with a vanished sensor -----------------------------------------------------------


def test_until_end_waits_for_a_vanished_sensors_samples_still_arriving(design, events: list[Event]) -> None:
    svc = _service(design, until_end=True, grace=1.0)  # gone 5 s ago: past the grace (tests/test_honest_exits.py)
    now = time.time()
    svc.items.handle((ITEM_STATUS, "etpo/a/sensor/status", status_message(design, SensorState.START, SID), now, None))
    svc.items.handle((ITEM_SAMPLE, "etpo/a/y", sample_message(design, SID, events[0]), now, None))
    svc.items.handle((ITEM_ALIVE, f"etpo/a/sensor/alive/{SID:08x}", False, now - 5.0, None))
    assert svc.plants["a"].gone_at is not None
    svc._last_sample = time.monotonic()  # a sample of it arrived just now
    assert not svc._done(now)
    svc._last_sample = time.monotonic() - 2 * service_module._GONE_GRACE
    assert svc._done(now)


@dataclass
class _SourceId:
    zid: str
    eid: int


@dataclass
class _Source:
    source_id: _SourceId


def test_samples_applied_in_bulk_map_their_publisher_for_zenohs_miss_reports(design, events: list[Event]) -> None:
    svc = _service(design, batched=True)
    svc.items.handle((ITEM_STATUS, "etpo/a/sensor/status", status_message(design, SensorState.START, SID), 0.0, None))
    svc.items.handle((ITEM_SAMPLE, "etpo/a/y", sample_message(design, SID, events[0]), 0.0, None))
    assert svc.items._sources == {}
    svc.items.handle(
        (ITEM_SAMPLE, "etpo/a/y", sample_message(design, SID, events[1]), 0.0, _Source(_SourceId("z1", 7)))
    )
    assert svc.items.batch is not None and svc.items.batch.bulk_samples == 1
    assert svc.items._sources == {("z1", 7): "a"}


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning", "ignore:overflow:RuntimeWarning")
@pytest.mark.parametrize("batched", [False, True])
def test_an_overflowing_bound_is_never_published_as_guaranteed(design, batched: bool) -> None:
    """A gain and an output so large that ``L y`` overflows: every engine labels that estimate."""
    big = replace(design, L=design.L * 1e280)
    svc = _service(big, batched)
    svc.items.handle((ITEM_STATUS, "etpo/a/sensor/status", status_message(big, SensorState.START, SID), 0.0, None))
    for seq, (t, y) in enumerate([(0.0, 1.0), (0.1, 1e100), (0.2, 1.0), (0.3, 1.0)]):
        ev = Event(seq, t, np.array([y]), TRIGGER_LOWER, 0)
        svc.items.handle((ITEM_SAMPLE, "etpo/a/y", sample_message(big, SID, ev), 0.0, None))
    fields = [msgpack.unpackb(m) for m in svc.session.sent["etpo/a/estimate"]]  # type: ignore[attr-defined]
    for f in fields:
        finite = np.isfinite(f[7]).all() and np.isfinite(f[8]).all()
        assert finite or f[5] != EstimateStatus.GUARANTEED, f
    assert any(not np.isfinite(f[7]).all() for f in fields)  # the overflow did happen
