"""Plant-id floods cannot lock real plants out, keep memory, or keep a core busy (issue 17, part 6).

Driven without a network, the way the service's callbacks and main loop drive the item handler (a
stand-in session records what is published). The same flood against a real observer process, with
its CPU and memory measured, is in tests/test_plant_flood_net.py.
"""

from __future__ import annotations

import time
from typing import Any

import pytest
from stream_helpers import design_fixture, events_fixture, sample_message, status_message

from etpo.benchmarks.inproc import RecordingSession
from etpo.observer_service.plant_table import EVICT_QUIET, PlantTable
from etpo.observer_service.service import ITEM_ALIVE, ITEM_SAMPLE, ITEM_STATUS, ObserverService
from etpo.shared.keys import PlantKeys
from etpo.shared.shutdown import StopFlag
from etpo.shared.telemetry import NullTelemetry
from etpo.shared.wire import SensorState, SensorStatus, encode_sensor_status

SID = 0x80000001
SHARED_FIXTURES = (design_fixture, events_fixture)
FLOOD = 10_000


def _service(design, **kw: Any) -> ObserverService:
    svc = ObserverService(
        RecordingSession(),  # type: ignore[arg-type]
        design,
        PlantKeys.for_pattern("etpo/*/y"),
        publish_rate=kw.pop("publish_rate", 0.0),
        gap_timeout=1.0,
        telemetry=NullTelemetry(),
        stop=StopFlag(),
        batched=kw.pop("batched", True),
        **kw,
    )
    svc._serving = True
    return svc


def _flood(svc: ObserverService, payloads: list[bytes], now: float, count: int = FLOOD, prefix: str = "flood") -> None:
    """``count`` invented plant ids, each sending ``payloads``, as one burst (a bounded loop)."""
    for i in range(count):
        for payload in payloads:
            svc.items.handle((ITEM_SAMPLE, f"etpo/{prefix}-{i}/y", payload, now, None), more=True)
    svc.items.flush()


def _forged(design, events, n: int) -> list[bytes]:
    """The first ``n`` samples of a session: they decode (the design id is no secret)."""
    return [sample_message(design, 0x1234, ev) for ev in events[:n]]


def _real_plant(svc: ObserverService, design, events, now: float, pid: str = "real") -> dict[str, Any]:
    start = status_message(design, SensorState.START, SID)
    svc.items.handle((ITEM_STATUS, f"etpo/{pid}/sensor/status", start, now, None))
    svc.items.handle((ITEM_ALIVE, f"etpo/{pid}/sensor/alive/{SID:08x}", True, now, None))
    for ev in events:
        svc.items.handle((ITEM_SAMPLE, f"etpo/{pid}/y", sample_message(design, SID, ev), now, None))
    end = status_message(design, SensorState.END, SID, events[-1].seq, design.scenario.horizon)
    svc.items.handle((ITEM_STATUS, f"etpo/{pid}/sensor/status", end, now, None))
    return svc.plants[pid].summary()


@pytest.mark.parametrize("batched", [False, True])
def test_a_one_message_flood_makes_no_plant_and_a_real_plant_is_followed_at_once(design, events, batched) -> None:
    """10,000 invented ids, one forged sample each, against ``max_plants = 100``: held on probation
    (at most 100 at a time), no plant is made; a real plant is followed at once."""
    svc = _service(design, max_plants=100, batched=batched)
    now = time.time()
    _flood(svc, _forged(design, events, 1), now)
    summary = svc.items.summary()
    assert svc.plants == {} and summary["on_probation"] == 100 and summary["probation_dropped"] == FLOOD - 100
    assert summary["unrouted"] == {"probation": FLOOD}  # every message counted: held or dropped
    plant = _real_plant(svc, design, events, now)
    assert (plant["status"], plant["applied"], plant["lost"]) == ("ended", len(events), 0)


@pytest.mark.parametrize("batched", [False, True])
def test_a_real_plant_is_followed_after_a_flood_that_fills_the_table(design, events, batched: bool) -> None:
    """10,000 invented ids with two forged samples each (enough to be made) against ``max_plants =
    100``: the table fills, and the flood cannot take the slot of a plant heard from lately. A real
    plant that starts a few seconds later takes a quiet flood plant's slot."""
    svc = _service(design, max_plants=100, batched=batched)
    now = time.time()
    _flood(svc, _forged(design, events, 2), now)
    assert len(svc.plants) == 100 and svc.items.summary()["unrouted"]["capacity"] == 2 * (FLOOD - 100)
    plant = _real_plant(svc, design, events, now + EVICT_QUIET + 0.5)
    assert (plant["status"], plant["applied"], plant["lost"]) == ("ended", len(events), 0)
    summary = svc.items.summary()
    assert summary["evicted"] == 1 and len(svc.plants) == 100
    assert list(svc._publishers) == ["real"]  # only the plant whose sensor's token was seen has a publisher


def test_without_quiet_plants_the_table_stays_full(design, events) -> None:
    """The break case: a plant heard from within the last 2 s keeps its slot; the newcomer is refused."""
    svc = _service(design, max_plants=100)
    now = time.time()
    _flood(svc, _forged(design, events, 2), now)
    for ev in events[:2]:
        svc.items.handle((ITEM_SAMPLE, "etpo/real/y", sample_message(design, SID, ev), now + 1.0, None))
    assert "real" not in svc.plants and svc.items.summary()["evicted"] == 0


def test_a_garbage_flood_makes_no_plant(design, events) -> None:
    svc = _service(design, max_plants=100)
    now = time.time()
    _flood(svc, [b"\x93\x01\x02\x03"], now)  # not a sample
    _flood(svc, [sample_message(design.with_law(alpha=0.31), SID, events[0])], now, prefix="other")  # another design
    assert svc.plants == {} and sum(svc.items.unrouted.values()) == 2 * FLOOD
    assert svc.items.summary()["on_probation"] == 0
    plant = _real_plant(svc, design, events, now)  # followed at once: no slot was taken
    assert plant["status"] == "ended"


def test_flooded_plants_are_forgotten(design, events) -> None:
    svc = _service(design, plant_idle=10.0, max_plants=FLOOD + 1)
    now = time.time()
    _real_plant(svc, design, events, now, pid="kept")  # its sensor's token stays: never forgotten
    _flood(svc, _forged(design, events, 2), now)
    _flood(svc, _forged(design, events, 1), now, prefix="once")
    # No token: no publisher or route anchor declared for them (their estimates went out on the session).
    assert len(svc.plants) == FLOOD + 1 and list(svc._publishers) == ["kept"]
    assert len(svc.session.sent) == FLOOD + 1  # type: ignore[attr-defined]
    assert svc.items.summary()["on_probation"] == FLOOD
    svc.items.tick(now + 5.0)
    assert len(svc.plants) == FLOOD + 1  # not yet idle
    svc.items.tick(now + 10.5)
    assert list(svc.plants) == ["kept"] and list(svc._publishers) == ["kept"] and not svc._anchors.keys() - {"kept"}
    summary = svc.items.summary()
    assert summary["forgotten"] == FLOOD and summary["on_probation"] == 0
    assert len(svc.items._due) <= 1 and len(svc.items.table) == 1


def test_forged_starts_get_no_timer_work_once_quiet(design, events) -> None:
    """1,000 invented plants, each with a forged START (real-time, horizon 1e9) and a sample: their
    real-time grid runs while they are fresh, then stops; a plant whose sensor is alive keeps it (a table
    larger than the default, so that all 1,000 are made)."""
    svc = _service(design, publish_rate=10.0, max_plants=2_000)
    now = time.time()
    st = SensorStatus(0x1234, SensorState.START, -1, 0.0, 1e9, 1.0, now, True)
    start = encode_sensor_status(design.design_id, st)
    for i in range(1000):
        svc.items.handle((ITEM_STATUS, f"etpo/fake-{i}/sensor/status", start, now, None))
        svc.items.handle((ITEM_SAMPLE, f"etpo/fake-{i}/y", sample_message(design, 0x1234, events[0]), now, None))
    real = SensorStatus(SID, SensorState.START, -1, 0.0, 1e9, 1.0, now, True)
    svc.items.handle((ITEM_STATUS, "etpo/real/sensor/status", encode_sensor_status(design.design_id, real), now, None))
    svc.items.handle((ITEM_ALIVE, f"etpo/real/sensor/alive/{SID:08x}", True, now, None))
    svc.items.handle((ITEM_SAMPLE, "etpo/real/y", sample_message(design, SID, events[0]), now, None))

    def published(pid: str) -> int:
        return len(svc.session.sent.get(f"etpo/{pid}/estimate", []))  # type: ignore[attr-defined]

    def run(t0: float, t1: float) -> None:
        t = t0
        while t < t1:  # the service's timer turns, 50 per second
            svc.items.tick(t)
            t += 0.02

    run(now, now + 3.0)
    assert published("fake-7") > 20  # fresh: the grid runs (a forged START looks like a real one)
    before = {pid: published(pid) for pid in ("fake-7", "real")}
    run(now + 6.5, now + 16.5)  # quiet beyond gap timeout + 5 s: dormant
    assert published("fake-7") <= before["fake-7"] + 1
    assert published("real") >= before["real"] + 90  # alive: its grid goes on (10 per second)
    assert svc.items.summary()["dormant_skips"] >= 1000


def test_the_eviction_order_is_unverified_then_not_alive_then_quietest() -> None:
    alive = {"a": False, "b": True, "c": False, "d": False}
    t = PlantTable(4, lambda p: alive[p])
    for pid, last in (("a", 10.0), ("b", 0.0), ("c", 5.0), ("d", 0.0)):
        t.add(pid, last)
    t.set_verified("d")
    assert t.victim(20.0) == "c"  # unverified, not alive, quiet longest of those (a: since 10, c: since 5)
    t.remove("c")
    t.remove("a")
    assert t.victim(20.0) == "b"  # alive but unverified goes before verified
    t.remove("b")
    assert t.victim(20.0) == "d"  # verified: last
    t.touch("d", 19.0)
    assert t.victim(20.0) is None and t.victim(20.5) is None  # heard from within EVICT_QUIET
    assert t.victim(19.0 + EVICT_QUIET) == "d"


def test_a_plant_refused_for_room_is_followed_from_its_first_message_once_a_slot_frees(design, events) -> None:
    """A real plant that starts right after the flood filled the table is refused (every flood plant
    was heard from within 2 s) but kept on probation; at its first message after that, a quiet flood
    plant's slot is free, and all it sent is applied in order: nothing lost."""
    svc = _service(design, max_plants=100)
    now = time.time()
    _flood(svc, _forged(design, events, 2), now)
    start = status_message(design, SensorState.START, SID)
    svc.items.handle((ITEM_STATUS, "etpo/real/sensor/status", start, now + 0.5, None))
    svc.items.handle((ITEM_ALIVE, f"etpo/real/sensor/alive/{SID:08x}", True, now + 0.5, None))
    for ev in events[:5]:
        svc.items.handle((ITEM_SAMPLE, "etpo/real/y", sample_message(design, SID, ev), now + 1.0, None))
    assert "real" not in svc.plants and svc.items.summary()["unrouted"]["capacity"] >= 7  # held, refused
    for ev in events[5:]:
        svc.items.handle((ITEM_SAMPLE, "etpo/real/y", sample_message(design, SID, ev), now + EVICT_QUIET + 0.5, None))
    end = status_message(design, SensorState.END, SID, events[-1].seq, design.scenario.horizon)
    svc.items.handle((ITEM_STATUS, "etpo/real/sensor/status", end, now + EVICT_QUIET + 0.5, None))
    plant = svc.plants["real"].summary()
    assert (plant["status"], plant["applied"], plant["lost"]) == ("ended", len(events), 0)
    assert plant["received"] == {"accepted": len(events)}
