"""The observer's history query: samples a sensor cached but that never reached the observer.

The observer does not use Zenoh's late-publisher detection (its cost is per sample; see
docs/benchmarks.md). A plant with a new session or a new gap gets its sensor's sample cache
queried once, and what the replies bring that the plant still needs is applied as if it had
arrived live. These tests check the stream logic without a network (a reply of a sample the
plant has is dropped unseen, a live copy of a recovered sample is no duplicate, a real duplicate
still is) and the whole path through a router, with the early samples held only in a cache.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
import zenoh
from service_procs import ServiceProcess, free_port
from stream_helpers import (
    design_fixture,
    events_fixture,
    offline_estimate,
    recorded_observer,
    sample_message,
    status_message,
)
from zenoh import ext

import etpo.observer_service.service as service_module
from etpo.benchmarks.inproc import CallbackSample, RecordingChannel, RecordingSession
from etpo.observer_service.items import ITEM_ALIVE, ITEM_RECOVERED, ITEM_SAMPLE, ITEM_STATUS, ItemHandler
from etpo.shared.design_file import save_design
from etpo.shared.keys import PlantKeys
from etpo.shared.qos import stream_publisher
from etpo.shared.telemetry import NullTelemetry
from etpo.shared.wire import SensorState
from etpo.shared.zenoh_session import config_from_args, open_session

SID = 0x80000011
KEY = PlantKeys.for_plant("academic")
#: The module-scoped fixtures ``design`` and ``events``: pytest collects them from this module's names.
SHARED_FIXTURES = (design_fixture, events_fixture)


class _Outlet:
    def __init__(self) -> None:
        self.count = 0

    def put(self, state: object, payloads: list[bytes]) -> None:
        self.count += len(payloads)


def _handler(design, *, batched: bool) -> ItemHandler:
    return ItemHandler(
        design, _Outlet(), publish_rate=0.0, gap_timeout=30.0, telemetry=NullTelemetry(), batched=batched
    )


@pytest.mark.parametrize("batched", [True, False])
def test_a_gap_asks_for_history_and_the_replies_fill_it_without_counting_twice(design, events, batched) -> None:
    items = _handler(design, batched=batched)
    # The sensor's token: a plant whose sensor is alive is established at once (issue 17: floods).
    items.handle((ITEM_ALIVE, KEY.alive_session(SID), True, 0.0, None))
    items.handle((ITEM_STATUS, KEY.status, status_message(design, SensorState.START, SID), 0.0, None))
    assert [s.plant_id for s in items.take_history_wanted()] == ["academic"]  # a new session
    assert items.take_history_wanted() == []  # once per event, not per message
    early, live = events[:5], events[5:]
    for ev in live[:3]:
        items.handle((ITEM_SAMPLE, KEY.samples, sample_message(design, SID, ev), 0.0, None))
    plant = items.plants["academic"]
    assert plant.summary()["applied"] == 0 and plant.gaps == 1
    assert [s.plant_id for s in items.take_history_wanted()] == ["academic"]  # a new gap
    # The cache holds everything so far: the early samples fill the gap, the others are known.
    for ev in events[:8]:
        items.handle((ITEM_RECOVERED, KEY.samples, sample_message(design, SID, ev), 0.0, None))
    # The live copy of a recovered sample (Zenoh's own recovery) is no duplicate ...
    items.handle((ITEM_SAMPLE, KEY.samples, sample_message(design, SID, early[2]), 0.0, None))
    for ev in live[3:]:
        items.handle((ITEM_SAMPLE, KEY.samples, sample_message(design, SID, ev), 0.0, None))
    # ... but a sample delivered twice live still is one.
    items.handle((ITEM_SAMPLE, KEY.samples, sample_message(design, SID, live[3]), 0.0, None))
    items.flush()
    s = plant.summary()
    assert s["received"] == {"accepted": len(events), "duplicate": 1}
    assert (s["applied"], s["lost"], s["gaps"], s["replayed"]) == (len(events), 0, 1, 1)
    assert items.recovered == len(early)
    assert items.take_history_wanted() == []
    ref = offline_estimate(design, events, events[-1].t)
    np.testing.assert_allclose(s["final"]["upper"], ref.upper, rtol=1e-12)
    np.testing.assert_allclose(s["final"]["lower"], ref.lower, rtol=1e-12)


def test_without_the_replies_the_gap_is_lost_at_its_timeout(design, events) -> None:
    # The case that must break: nothing fills the early samples, so they are lost and counted.
    items = ItemHandler(design, _Outlet(), publish_rate=0.0, gap_timeout=1.0, telemetry=NullTelemetry())
    items.handle((ITEM_STATUS, KEY.status, status_message(design, SensorState.START, SID), 0.0, None))
    for ev in events[5:]:
        items.handle((ITEM_SAMPLE, KEY.samples, sample_message(design, SID, ev), 0.0, None))
    items.flush()
    items.tick(5.0)
    s = items.plants["academic"].summary()
    assert (s["lost"], s["status"]) == (5, "unguaranteed")


def test_replies_of_a_replaced_session_or_garbage_are_dropped_unseen(design, events) -> None:
    items = _handler(design, batched=True)
    old = 0x80000012
    items.handle((ITEM_STATUS, KEY.status, status_message(design, SensorState.START, old), 0.0, None))
    items.handle((ITEM_STATUS, KEY.status, status_message(design, SensorState.START, SID), 0.0, None))
    items.handle((ITEM_RECOVERED, KEY.samples, sample_message(design, old, events[0]), 0.0, None))
    items.handle((ITEM_RECOVERED, KEY.samples, b"\x93garbage", 0.0, None))
    s = items.plants["academic"].summary()
    assert s["received"] == {"accepted": 0} and items.recovered == 0


class _Replies:
    """A history query's reply channel as Zenoh's: replies, ``None`` while open and empty, then closed."""

    def __init__(self, payloads: list[bytes]) -> None:
        self.waiting = [_Reply(CallbackSample(KEY.samples, p)) for p in payloads]
        self.open = True

    def try_recv(self) -> _Reply | None:
        if self.waiting:
            return self.waiting.pop(0)
        if self.open:
            return None
        raise zenoh.ZError("channel is empty and closed")


@dataclass
class _Reply:
    ok: CallbackSample | None


class _AnsweringSession(RecordingSession):
    """A session whose history queries are answered by the channels in ``answers``, in order."""

    def __init__(self, answers: list[_Replies]) -> None:
        super().__init__()
        self.answers = answers

    def get(self, selector: str, handler: object, **_: object) -> _Replies:
        self.queries.append(selector)
        return self.answers.pop(0)


@pytest.mark.parametrize("batched", [True, False])
def test_the_main_loop_drains_the_replies_channel_after_its_samples_and_lets_it_go_when_over(
    design, events, batched, monkeypatch
) -> None:
    """No callback: the turn after the query takes the replies from their channel; a closed, empty
    channel is let go; a turn takes at most its batch of replies (at least one per open query)."""
    early, live = events[:5], events[5:]
    replies = _Replies([sample_message(design, SID, ev) for ev in early[:2]])
    svc = recorded_observer(design, _AnsweringSession([replies]), batched=batched)
    channel = RecordingChannel().attach(svc)
    svc.items.handle((ITEM_ALIVE, KEY.alive_session(SID), True, 0.0, None))
    svc.items.handle((ITEM_STATUS, KEY.status, status_message(design, SensorState.START, SID), 0.0, None))
    for ev in live[:3]:
        channel.sample(KEY.samples, sample_message(design, SID, ev))
    svc._step(channel, None)  # the samples open a gap; the turn asks the sensor's cache
    plant = svc.plants["academic"]
    assert svc.history_queries == 1 and len(svc._histories) == 1 and plant.summary()["applied"] == 0
    monkeypatch.setattr(service_module, "_BATCH", 1)
    svc._step(channel, None)  # one reply per turn at this batch size
    assert len(replies.waiting) == 1 and plant.summary()["received"] == {"accepted": 4}
    replies.waiting += [_Reply(CallbackSample(KEY.samples, sample_message(design, SID, ev))) for ev in early[2:]]
    replies.open = False
    for _ in range(4):  # the four replies waiting, one per turn
        svc._step(channel, None)
    assert len(svc._histories) == 1  # not seen closed yet
    svc._step(channel, None)
    assert svc._histories == []  # over and empty: let go
    s = plant.summary()
    assert (s["applied"], s["gaps"], s["lost"]) == (8, 1, 0) and svc.items.recovered == len(early)


# -- through a router ------------------------------------------------------------------------------


def test_samples_that_only_a_cache_holds_reach_a_running_observer(
    procs: Callable[..., ServiceProcess], design, events, tmp_path
) -> None:
    """A sensor's first samples are cached but never delivered (a publisher restricted to its own
    session stands for the route that did not exist yet); the later ones are delivered live."""
    design_path = tmp_path / "academic.toml"
    save_design(design, design_path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs("router", "router", "-l", endpoint, "--no-multicast-scouting").wait_for_line("listening on", 30)
    client = ["-m", "client", "-e", endpoint, "--no-multicast-scouting"]
    summary = tmp_path / "o.json"
    observer = procs(
        "observer", "observer", str(design_path), *client, "--until-end", "--gap-timeout", "3",
        "--summary", str(summary),
    )  # fmt: skip
    observer.wait_for_line("following ", 30)
    flags = argparse.Namespace(mode="client", connect=[endpoint], listen=[], cfg=None, no_multicast_scouting=True)
    session = open_session(config_from_args(flags), "test session")
    k = 5
    try:
        cached_only = ext.declare_advanced_publisher(
            session, KEY.samples, cache=ext.CacheConfig(max_samples=100),
            allowed_destination=zenoh.Locality.SESSION_LOCAL, sample_miss_detection=ext.MissDetectionConfig(),
        )  # fmt: skip
        for ev in events[:k]:
            cached_only.put(sample_message(design, SID, ev))
        status = stream_publisher(session, KEY.status, cache=1)
        token = session.liveliness().declare_token(KEY.alive_session(SID))
        time.sleep(0.3)
        status.put(status_message(design, SensorState.START, SID))
        samples = stream_publisher(session, KEY.samples, cache=100)
        time.sleep(0.3)
        for ev in events[k:]:
            samples.put(sample_message(design, SID, ev))
        status.put(status_message(design, SensorState.END, SID, events[-1].seq, design.scenario.horizon))
        time.sleep(0.3)
        token.undeclare()  # the sensor leaves after its END, as a real one does after --linger (an
        # unauthenticated END ends --until-end only then, issue 17)
        assert observer.wait(30) == 0, observer.output
        for p in (samples, status, cached_only):
            p.undeclare()
    finally:
        session.close()
    doc = json.loads(summary.read_text())
    plant = doc["plants"]["academic"]
    assert plant["received"] == {"accepted": len(events)}
    assert (plant["lost"], plant["status"], plant["ended"]) == (0, "ended", True)
    assert doc["recovered_by_query"] == k and doc["history_queries"] >= 1
    ref = offline_estimate(design, events, design.scenario.horizon)
    np.testing.assert_allclose(plant["final"]["upper"], ref.upper, rtol=0, atol=1e-9)
    np.testing.assert_allclose(plant["final"]["lower"], ref.lower, rtol=0, atol=1e-9)
