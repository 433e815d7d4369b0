"""``etpo observer --until-end`` says how the stream ended (issue 17, part 5), without a network.

The service is driven the way its callbacks and main loop drive it (a stand-in session records what
it publishes): a vanished sensor is waited for up to ``grace``; the run ends 0 only at an END that
matches the stream; a final estimate contradicted afterwards is withdrawn by a published estimate
that is not guaranteed. The same scenarios with real processes are in tests/test_honest_exits_net.py.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import msgpack
import pytest
from stream_helpers import design_fixture, events_fixture, sample_message, status_message

import etpo.observer_service.service as service_module
from etpo.benchmarks.inproc import RecordingSession
from etpo.cli import main as etpo_main
from etpo.observer_service.cli import grace_from_args
from etpo.observer_service.exits import EXIT_INCOMPLETE, EXIT_OK, EXIT_STALE, EXIT_STUCK, until_end_exit
from etpo.observer_service.service import ITEM_ALIVE, ITEM_SAMPLE, ITEM_STATUS, ObserverService
from etpo.shared.errors import InputError
from etpo.shared.keys import PlantKeys
from etpo.shared.shutdown import StopFlag
from etpo.shared.telemetry import NullTelemetry
from etpo.shared.wire import EstimateStatus, SensorState

SID = 0x80000001
SHARED_FIXTURES = (design_fixture, events_fixture)
ALIVE = f"etpo/a/sensor/alive/{SID:08x}"


def _service(design, **kw: Any) -> ObserverService:
    svc = ObserverService(
        RecordingSession(),  # type: ignore[arg-type]
        design,
        PlantKeys.for_pattern("etpo/*/y"),
        publish_rate=0.0,
        gap_timeout=kw.pop("gap_timeout", 1.0),
        telemetry=NullTelemetry(),
        stop=StopFlag(),
        until_end=True,
        batched=False,
        **kw,
    )
    svc._serving = True
    return svc


def _feed(svc: ObserverService, design, events, upto: int, now: float) -> None:
    svc.items.handle((ITEM_STATUS, "etpo/a/sensor/status", status_message(design, SensorState.START, SID), now, None))
    svc.items.handle((ITEM_ALIVE, ALIVE, True, now, None))
    for ev in events[: upto + 1]:
        svc.items.handle((ITEM_SAMPLE, "etpo/a/y", sample_message(design, SID, ev), now, None))


def _end(svc: ObserverService, design, last_seq: int, now: float) -> None:
    payload = status_message(design, SensorState.END, SID, last_seq, design.scenario.horizon)
    svc.items.handle((ITEM_STATUS, "etpo/a/sensor/status", payload, now, None))


def _quiet(svc: ObserverService) -> None:
    """No sample for longer than the service's settle time."""
    svc._last_sample = time.monotonic() - 2 * service_module._GONE_GRACE


def _finish(svc: ObserverService) -> dict[str, Any]:
    svc.finished = True  # what run() sets when _done ends the loop
    out = svc.summary()["until_end"]
    assert out is not None
    return out


def _published(svc: ObserverService) -> list[list[Any]]:
    return [msgpack.unpackb(m) for m in svc.session.sent["etpo/a/estimate"]]  # type: ignore[attr-defined]


def test_a_vanished_sensor_is_waited_for_up_to_the_grace(design, events) -> None:
    svc = _service(design, grace=30.0)
    now = time.time()
    _feed(svc, design, events, 5, now - 40)
    svc.items.handle((ITEM_ALIVE, ALIVE, False, now - 5.0, None))  # gone 5 s ago (a router restart)
    _quiet(svc)
    assert not svc._done(now)  # the old service stopped 0.5 s after the token went, as stale
    svc.items.handle((ITEM_ALIVE, ALIVE, True, now, None))  # it is back
    assert not svc._done(now + 60)
    svc.items.handle((ITEM_ALIVE, ALIVE, False, now, None))  # gone for good
    assert not svc._done(now + 29)
    assert svc._done(now + 31)
    out = _finish(svc)
    assert out["code"] == EXIT_STALE and "sensor gone past the grace without its END" in out["why"][0]


def test_an_end_that_matches_the_stream_is_the_only_exit_0(design, events) -> None:
    svc = _service(design)
    now = time.time()
    _feed(svc, design, events, len(events) - 1, now)
    _end(svc, design, events[-1].seq, now)
    svc._last_sample = time.monotonic()
    assert not svc._done(now)  # a contradicting sample may still follow it
    _quiet(svc)
    assert not svc._done(now)  # an unauthenticated END counts once its sensor left (a forged END must not)
    svc.items.handle((ITEM_ALIVE, ALIVE, False, now, None))
    _quiet(svc)
    assert svc._done(now)
    assert _finish(svc) == {"code": EXIT_OK, "why": []}


def test_an_end_with_samples_lost_exits_incomplete(design, events) -> None:
    svc = _service(design, gap_timeout=0.5)
    now = time.time()
    _feed(svc, design, events, 5, now)
    for ev in events[8:]:  # 6 and 7 never come
        svc.items.handle((ITEM_SAMPLE, "etpo/a/y", sample_message(design, SID, ev), now, None))
    _end(svc, design, events[-1].seq, now)
    svc.items.handle((ITEM_ALIVE, ALIVE, False, now, None))  # an unauthenticated END counts once its sensor left
    svc.items.tick(now + 1.0)  # the gap is given up
    _quiet(svc)
    assert svc._done(now + 1.0)
    out = _finish(svc)
    assert out["code"] == EXIT_INCOMPLETE and "ended with 2 sample(s) lost" in out["why"][0], out


def test_a_forged_end_is_withdrawn_by_the_next_real_sample(design, events) -> None:
    """The issue's forged END: ``last_seq = 5`` at sample 5. The plant ends (and publishes an
    ``ended`` final estimate); sample 6 then shows the END was wrong: an estimate that is not
    guaranteed is published at the final time, and the run exits incomplete."""
    svc = _service(design)
    now = time.time()
    _feed(svc, design, events, 5, now)
    _end(svc, design, 5, now)
    final = _published(svc)[-1]
    assert final[5] == EstimateStatus.ENDED
    svc.items.handle((ITEM_SAMPLE, "etpo/a/y", sample_message(design, SID, events[6]), now, None))
    correction = _published(svc)[-1]
    assert correction[5] == EstimateStatus.UNGUARANTEED and correction[4] == final[4]  # the same time, withdrawn
    plant = svc.summary()["plants"]["a"]
    assert plant["status"] == "unguaranteed" and not plant["guaranteed"]
    assert plant["not_guaranteed_because"] == [
        "withdrawn: sample 6 came after the END (last_seq 5)",
        "conflict: seq 6 comes after the session's announced last sample 5",  # and an alarm (issue 17, 2)
    ]
    _quiet(svc)
    out = _finish(svc)
    assert out["code"] == EXIT_INCOMPLETE and "withdrawn" in out["why"][0]


def test_a_second_end_with_another_last_seq_withdraws_the_final_estimate(design, events) -> None:
    svc = _service(design)
    now = time.time()
    _feed(svc, design, events, 5, now)
    _end(svc, design, 5, now)
    _end(svc, design, 5, now)  # the same END again (a cache replay): nothing is withdrawn
    assert svc.summary()["plants"]["a"]["status"] == "ended"
    _end(svc, design, events[-1].seq, now)
    assert _published(svc)[-1][5] not in (EstimateStatus.GUARANTEED, EstimateStatus.ENDED)  # a gap to 26, at once
    svc.items.tick(now + 2.0)  # 6..26 never come: given up
    assert _published(svc)[-1][5] == EstimateStatus.UNGUARANTEED
    assert _finish(svc)["code"] == EXIT_INCOMPLETE


def test_a_requested_stop_is_not_judged() -> None:
    assert until_end_exit({}) == (EXIT_OK, [])
    assert len({EXIT_OK, 2, EXIT_STUCK, EXIT_INCOMPLETE, EXIT_STALE}) == 5  # every code distinct


def test_the_worst_plant_decides_the_code() -> None:
    base = {"ended": True, "not_guaranteed_because": [], "lost": 0, "applied": 27, "sensor_alive": True}
    lossy = {**base, "lost": 3}
    gone = {**base, "ended": False, "sensor_alive": False, "status": "stale"}
    assert until_end_exit({"a": base, "b": lossy})[0] == EXIT_INCOMPLETE
    code, why = until_end_exit({"a": lossy, "b": gone, "c": base})
    assert code == EXIT_STALE and [w.split(":")[0] for w in why] == ["a", "b"]


def test_grace_defaults_to_three_leases_and_needs_until_end() -> None:
    ns = argparse.Namespace
    assert grace_from_args(ns(grace=None, lease=None, until_end=True)) == 30.0
    assert grace_from_args(ns(grace=None, lease=1.0, until_end=True)) == 3.0
    assert grace_from_args(ns(grace=2.5, lease=1.0, until_end=True)) == 2.5
    with pytest.raises(InputError, match="--grace needs --until-end"):
        grace_from_args(ns(grace=2.5, lease=None, until_end=False))
    with pytest.raises(InputError, match="--grace must be a finite number >= 0"):
        grace_from_args(ns(grace=-1.0, lease=None, until_end=True))


def test_bad_grace_is_one_line_and_exit_2(tmp_path, design, capsys) -> None:
    from etpo.shared.design_file import save_design

    path = tmp_path / "d.toml"
    save_design(design, path)
    assert etpo_main(["observer", str(path), "--grace", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--grace needs --until-end" in err[0], err
