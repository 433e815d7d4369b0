"""Review 17c: attacks with recorded traffic (no key) on the START rule of review 17b, and on the sealed checkpoint.

Review 17b made a verified START over a *live* session a restart only if its signed ``wall0`` is later than
the live session's. Everywhere else a session could still be replaced by a verified message of an earlier
session: a START while the live session's sensor was briefly gone (a router restart) or after it ended, a
RUNNING before the new session's first sample, a ``seq 0`` sample before it. The replayed session then
cleared the alarm and was followed as ``guaranteed``/``ended``, its recorded END ending ``--until-end`` with 0.
The plant now keeps the signed start time of the latest session it followed: with the key, a session that
began no later never replaces the followed one, and a sample of another session waits (parked) for a status of
its session that began later. Also here: the checkpoint's seal binds the plant id, and a keyed observer restores
no plant it holds no key for.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from stream_helpers import design_fixture, events_fixture
from test_review17b_attacks import KEY, LIVE, OLD, PLANT, _live_plant, _sample

from etpo.benchmarks.inproc import RecordingSession
from etpo.observer_service.checkpoint import load_checkpoint, save_checkpoint
from etpo.observer_service.exits import EXIT_OK, EXIT_STALE, until_end_exit
from etpo.observer_service.service import ITEM_ALIVE, ITEM_SAMPLE, ITEM_STATUS, ObserverService
from etpo.observer_service.state import PlantState
from etpo.shared.design_file import Design
from etpo.shared.errors import InputError
from etpo.shared.event_law import Event
from etpo.shared.keys import PlantKeys
from etpo.shared.shutdown import StopFlag
from etpo.shared.stream_auth import KeyRing, sign
from etpo.shared.telemetry import NullTelemetry
from etpo.shared.wire import SensorState, SensorStatus, encode_sample, encode_sensor_status

_FIXTURES = (design_fixture, events_fixture)

#: A session recorded earlier (its sensor started at wall 900), the live one (1000: test_review17b's), a restart.
NEW = 0x80000003
WALL0 = {OLD: 900.0, LIVE: 1000.0, NEW: 1100.0}
GUARANTEED = ("guaranteed", "ended")


def _status(design: Design, sid: int, state: SensorState, last: int = -1, t: float = 0.0) -> bytes:
    """A signed status of session ``sid``, carrying the wall time its sensor started (``WALL0``)."""
    st = SensorStatus(sid, state, last, t, design.scenario.horizon, 0.0, WALL0[sid], True)
    return sign(KEY, PLANT, encode_sensor_status(design.design_id, st))


def _end(design: Design, sid: int, events: list[Event]) -> bytes:
    return _status(design, sid, SensorState.END, len(events) - 1, design.scenario.horizon)


def _replay(p: PlantState, design: Design, events: list[Event], sid: int = OLD, *, start: bool = True) -> None:
    """The eavesdropper's tape of session ``sid``, verbatim: START, every sample, END."""
    if start:
        p.on_status(_status(design, sid, SensorState.START), 2.0)
    for ev in events:
        p.on_sample(_sample(design, sid, ev), 2.0)
    p.on_status(_end(design, sid, events), 2.0)


def _not_following_the_replay(p: PlantState) -> None:
    s = p.summary()
    assert not (s["session"] == OLD and s["status"] in GUARANTEED), s
    assert until_end_exit({PLANT: s})[0] != EXIT_OK or s["session"] != OLD, s


# -- a replayed START where the live session is not "live" -------------------------------------------


def _new_session_followed_on(p: PlantState, design: Design, events: list[Event]) -> None:
    """The replay changed nothing: ``NEW`` is followed, its samples applied, guaranteed."""
    _not_following_the_replay(p)
    assert p.session_id == NEW
    for ev in events[:4]:
        verdict, _ = p.on_sample(_sample(design, NEW, ev), 1.1)
        assert verdict.reason is None, verdict
    assert p.summary()["status"] == "guaranteed"


def test_a_replayed_start_while_the_live_sensor_is_briefly_gone_displaces_nothing(
    design: Design, events: list[Event]
) -> None:
    """A router restart: the live session's token goes for a moment. A recorded START of an earlier session
    verifies; before, it replaced the live session, cleared nothing to clear, and its replayed samples and END
    were followed as ``ended``/guaranteed (``--until-end`` exit 0) while the real sensor was coming back."""
    p = _live_plant(design, events)
    p.on_alive(False, LIVE, 1.5)
    _replay(p, design, events)
    _not_following_the_replay(p)
    assert p.session_id == LIVE and p.status_rejected.get("session", 0) >= 1
    # The real sensor comes back: its session is followed on, its next sample applied.
    p.on_alive(True, LIVE, 3.0)
    verdict, _ = p.on_sample(_sample(design, LIVE, events[6]), 3.0)
    assert verdict.reason is None and p.summary()["applied"] == 7


def test_a_replayed_start_after_an_alarmed_session_ended_does_not_clear_the_alarm(
    design: Design, events: list[Event]
) -> None:
    """The alarm is cleared only by a session that began after the one followed. Before, a second replayed START
    once the alarmed session had ended counted as one that 'interrupts no live session': it cleared the alarm and
    its replayed session ended guaranteed."""
    p = _live_plant(design, events)
    p.on_status(_status(design, OLD, SensorState.START), 1.2)  # the alarm (review 17b)
    assert p.conflict is not None
    for ev in events[6:]:
        p.on_sample(_sample(design, LIVE, ev), 1.3)
    p.on_status(_end(design, LIVE, events), 1.4)
    assert p.summary()["status"] == "unguaranteed"
    _replay(p, design, events)
    _not_following_the_replay(p)
    assert p.conflict is not None and p.session_id == LIVE


def test_a_replayed_running_before_the_first_sample_of_a_new_session_does_not_replace_it(
    design: Design, events: list[Event]
) -> None:
    """Between a restarted sensor's START and its first sample the new session has applied nothing, and any
    status of another session replaced it: a recorded RUNNING did, the real samples were then refused as of a
    replaced session and the replayed ones followed as guaranteed."""
    p = PlantState(PLANT, design, publish_rate=0.0, gap_timeout=30.0, key=KEY)
    p.on_alive(True, NEW, 1.0)
    p.on_status(_status(design, NEW, SensorState.START), 1.0)
    p.on_status(_status(design, OLD, SensorState.RUNNING, 3, events[3].t), 1.0)
    _replay(p, design, events, start=False)
    _new_session_followed_on(p, design, events)


def test_a_replayed_seq_0_sample_before_the_first_sample_of_a_new_session_does_not_replace_it(
    design: Design, events: list[Event]
) -> None:
    """A ``seq 0`` sample of another session replaced a session that had applied nothing (it may have been a stale
    announcement); a recorded one did, and the recorded session's START and END then made it ``ended`` and settled.
    Samples carry no start time: with the key it waits (parked) for a status of its session that began later."""
    p = PlantState(PLANT, design, publish_rate=0.0, gap_timeout=30.0, key=KEY)
    p.on_alive(True, NEW, 1.0)
    p.on_status(_status(design, NEW, SensorState.START), 1.0)
    verdict, _ = p.on_sample(_sample(design, OLD, events[0]), 1.0)
    assert verdict.reason == "session" and p.session_id == NEW
    _replay(p, design, events)
    _new_session_followed_on(p, design, events)


def test_a_restart_whose_start_is_gone_is_taken_up_by_its_later_status(design: Design, events: list[Event]) -> None:
    """The counterpart: across a partition a restarted sensor's START may be gone from its cache (it keeps the
    latest status). Its first samples wait, parked; its later status (same signed start time) takes the session up
    and gives them back, guaranteed."""
    p = _live_plant(design, events)
    p.on_alive(False, LIVE, 1.5)
    for ev in events[:3]:
        verdict, _ = p.on_sample(_sample(design, NEW, ev), 2.0)
        assert verdict.reason == "session"
    p.on_status(_status(design, NEW, SensorState.ATTEST, 2, events[2].t), 2.1)
    s = p.summary()
    assert (s["session"], s["status"], s["applied"], s["unparked"]) == (NEW, "guaranteed", 3, 3), s


def test_a_restart_that_began_later_is_followed_in_every_case(design: Design, events: list[Event]) -> None:
    """The counterpart of the four attacks: a sensor restarted later (its signed ``wall0`` after the followed
    session's) is a clean new session whether the old token is gone, the old session ended, or the old session
    had applied nothing; and the guarantee a review-17b alarm withdrew comes back with it."""
    gone = _live_plant(design, events)
    gone.on_alive(False, LIVE, 1.5)
    ended = _live_plant(design, events)
    ended.on_status(_status(design, OLD, SensorState.START), 1.2)  # an alarm to clear
    for ev in events[6:]:
        ended.on_sample(_sample(design, LIVE, ev), 1.3)
    ended.on_status(_end(design, LIVE, events), 1.4)
    idle = PlantState(PLANT, design, publish_rate=0.0, gap_timeout=30.0, key=KEY)
    idle.on_status(_status(design, LIVE, SensorState.START), 1.0)
    for p in (gone, ended, idle):
        _replay(p, design, events, NEW)
        s = p.summary()
        assert (s["session"], s["status"], s["conflict"]) == (NEW, "ended", None), s
        assert until_end_exit({PLANT: s}) == (EXIT_OK, [])


def test_a_sensor_clock_stepped_back_on_a_restart_is_never_a_false_guarantee(
    design: Design, events: list[Event]
) -> None:
    """A legitimate restart whose clock stepped back (NTP) behind the followed session's start cannot be told from
    a replay: it is not followed, and the plant stays stale (not guaranteed) rather than trust it."""
    p = _live_plant(design, events)
    p.on_alive(False, LIVE, 1.5)
    p.on_alive(True, OLD, 2.0)  # the restarted sensor, its clock 100 s behind
    _replay(p, design, events)
    s = p.summary()
    assert (s["session"], s["status"], s["guaranteed"]) == (LIVE, "stale", False), s
    assert until_end_exit({PLANT: s})[0] == EXIT_STALE


# -- the sealed checkpoint -----------------------------------------------------------------------------


def test_a_sealed_state_spliced_under_another_plant_id_is_refused(
    design: Design, events: list[Event], tmp_path: Path
) -> None:
    """One key for every plant (``--key``): plant ``p1``'s sealed state and seal copied under ``p2`` do not verify
    (the seal binds the plant id), while the file as written restores both."""
    p = _live_plant(design, events)
    q = PlantState("p2", design, publish_rate=0.0, gap_timeout=30.0, key=KEY)
    path = tmp_path / "ck.json"
    save_checkpoint(path, design, {PLANT: p, "p2": q})
    ring, keys = KeyRing(default=KEY), PlantKeys.for_pattern("etpo/*/y")
    kw = {"publish_rate": 0.0, "gap_timeout": 30.0, "now": 2.0}
    assert sorted(load_checkpoint(path, design, keys, stream_keys=ring, **kw)) == [PLANT, "p2"]
    data = json.loads(path.read_text())
    data["plants"]["p2"], data["seals"]["p2"] = data["plants"][PLANT], data["seals"][PLANT]
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match="the state of plant p2 is not sealed"):
        load_checkpoint(path, design, keys, stream_keys=ring, **kw)


def test_a_key_dir_observer_does_not_restore_a_plant_it_holds_no_key_for(
    design: Design, events: list[Event], tmp_path: Path
) -> None:
    """With ``--key-dir`` a plant without a key file is never followed (it takes no slot); a keyless plant's state
    needs no seal, so one added to the checkpoint file was restored and followed, unauthenticated, from whatever
    the file said. It is left out now; the keyed plant beside it restores."""
    p = _live_plant(design, events)
    intruder = PlantState("px", design, publish_rate=0.0, gap_timeout=30.0)
    intruder.on_status(sign_free_status(design), 1.0)
    for ev in events[:6]:
        intruder.on_sample(encode_sample(design.design_id, LIVE, ev), 1.0)
    path = tmp_path / "ck.json"
    save_checkpoint(path, design, {PLANT: p, "px": intruder})
    kw = {"publish_rate": 0.0, "gap_timeout": 30.0, "now": 2.0}
    ring = KeyRing(by_plant={PLANT: KEY}, directory=str(tmp_path))
    restored = load_checkpoint(path, design, PlantKeys.for_pattern("etpo/*/y"), stream_keys=ring, **kw)
    assert sorted(restored) == [PLANT]
    # Without keys at all (development) every plant is restored, unauthenticated.
    assert sorted(load_checkpoint(path, design, PlantKeys.for_pattern("etpo/*/y"), **kw)) == [PLANT, "px"]


def sign_free_status(design: Design) -> bytes:
    """An unsigned START of ``LIVE`` (a keyless plant's)."""
    st = SensorStatus(LIVE, SensorState.START, -1, 0.0, design.scenario.horizon, 0.0, WALL0[LIVE], True)
    return encode_sensor_status(design.design_id, st)


# -- the batch engine takes the same rule ----------------------------------------------------------------------


@pytest.mark.parametrize("engine", ["batched", "sequential"])
def test_the_service_with_either_engine_refuses_a_replayed_session(
    design: Design, events: list[Event], engine: str
) -> None:
    """Through the observer service's item handler (no network), samples handed in bursts as the main loop does:
    a new session's START, a replayed RUNNING and ``seq 0`` sample of an earlier session, the replay's samples and
    END, then the new session's samples. The new session is followed and guaranteed; the replay is not."""
    svc = ObserverService(
        RecordingSession(),  # type: ignore[arg-type]
        design,
        PlantKeys.for_plant(PLANT),
        publish_rate=0.0,
        gap_timeout=30.0,
        telemetry=NullTelemetry(),
        stop=StopFlag(),
        batched=engine == "batched",
        stream_keys=KeyRing(default=KEY),
    )
    svc._serving = True
    status, ys = f"etpo/{PLANT}/sensor/status", f"etpo/{PLANT}/y"
    items = svc.items
    items.handle((ITEM_ALIVE, PlantKeys.for_plant(PLANT).alive_session(NEW), True, 1.0, None))
    items.handle((ITEM_STATUS, status, _status(design, NEW, SensorState.START), 1.0, None))
    items.handle((ITEM_STATUS, status, _status(design, OLD, SensorState.RUNNING, 3, events[3].t), 1.0, None))
    for ev in events:
        items.handle((ITEM_SAMPLE, ys, _sample(design, OLD, ev), 1.0, None), more=True)
    items.flush()
    items.handle((ITEM_STATUS, status, _end(design, OLD, events), 1.0, None))
    for ev in events:
        items.handle((ITEM_SAMPLE, ys, _sample(design, NEW, ev), 1.1, None), more=True)
    items.flush()
    items.handle((ITEM_STATUS, status, _end(design, NEW, events), 1.2, None))
    s = svc.plants[PLANT].summary()
    assert (s["session"], s["status"], s["applied"], s["conflict"]) == (NEW, "ended", len(events), None), s
