"""Review of issue 17 on today's tree: attacks on paths added after it (a verified START replayed
into a live session, a history reply that contradicts the stream) and the exit code of a run whose
session met a conflict.

A stream key proves who made a message, not when: a START recorded from an earlier session of the
plant verifies as well as the live one. Before this review such a START replaced the live session,
its recorded samples and END were then taken as ``ended``/guaranteed, and ``--until-end`` exited 0
while the real sensor was still sending.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from fault_lab import GUARANTEED, Lab
from stream_helpers import design_fixture, events_fixture

from etpo.observer_service.checkpoint import load_checkpoint, save_checkpoint
from etpo.observer_service.exits import EXIT_INCOMPLETE, EXIT_OK, until_end_exit
from etpo.observer_service.state import PlantState
from etpo.shared.design_file import Design
from etpo.shared.errors import InputError
from etpo.shared.event_law import Event
from etpo.shared.keys import PlantKeys
from etpo.shared.stream_auth import KeyRing, StreamKey, sign, write_key
from etpo.shared.wire import SensorState, SensorStatus, decode_sample, encode_sample, encode_sensor_status

_FIXTURES = (design_fixture, events_fixture)

PLANT = "p1"
OLD, LIVE = 0x80000001, 0x80000002
KEY = StreamKey(b"\x07" * 32, "test")


def _sample(design: Design, sid: int, ev: Event, *, signed: bool = True) -> bytes:
    payload = encode_sample(design.design_id, sid, ev)
    return sign(KEY, PLANT, payload) if signed else payload


def _status(
    design: Design,
    sid: int,
    state: SensorState,
    last: int = -1,
    t: float = 0.0,
    wall0: float = 1000.0,
    *,
    signed: bool = True,
) -> bytes:
    """A status of session ``sid``; ``wall0`` is the wall time its sensor started (under the tag too)."""
    st = SensorStatus(sid, state, last, t, design.scenario.horizon, 0.0, wall0, True)
    payload = encode_sensor_status(design.design_id, st)
    return sign(KEY, PLANT, payload) if signed else payload


def _live_plant(design: Design, events: list[Event], applied: int = 6) -> PlantState:
    """A keyed plant following the live session ``LIVE`` (its token present), ``applied`` samples in."""
    p = PlantState(PLANT, design, publish_rate=0.0, gap_timeout=30.0, key=KEY)
    p.on_alive(True, LIVE, 1.0)
    p.on_status(_status(design, LIVE, SensorState.START), 1.0)
    for ev in events[:applied]:
        p.on_sample(_sample(design, LIVE, ev), 1.0)
    assert (p.summary()["status"], p.session_id) == ("guaranteed", LIVE)
    return p


# -- a verified START replayed into a live session ---------------------------------------------------


def test_a_replayed_verified_start_during_a_live_session_withdraws_the_guarantee(
    design: Design, events: list[Event]
) -> None:
    p = _live_plant(design, events)
    # Recorded from an earlier session (it started before the live one): it verifies, and it is an alarm.
    p.on_status(_status(design, OLD, SensorState.START, wall0=900.0), 1.0)
    for ev in events:
        p.on_sample(_sample(design, OLD, ev), 1.0)
    p.on_status(_status(design, OLD, SensorState.END, len(events) - 1, design.scenario.horizon, wall0=900.0), 1.0)
    s = p.summary()
    assert s["conflict"] is not None and s["conflict"].startswith("conflict: START of session 80000001"), s
    assert not s["guaranteed"] and s["received"].get("conflict") == 1
    # The replay did not displace the live session: its next real sample is applied, not guaranteed.
    assert p.session_id == LIVE
    verdict, out = p.on_sample(_sample(design, LIVE, events[6]), 1.0)
    assert verdict.reason is None and out and not any(m.status in GUARANTEED for m in out)
    p.on_status(_status(design, LIVE, SensorState.END, 6, design.scenario.horizon), 1.0)
    code, why = until_end_exit({PLANT: p.summary()})
    assert code == EXIT_INCOMPLETE and why[0].startswith(f"{PLANT}: conflict: START"), why


def test_a_verified_start_that_began_after_the_live_session_is_a_restart_not_a_conflict(
    design: Design, events: list[Event]
) -> None:
    """The counterpart while the old token still stands (a sensor restarted across a partition): a verified
    START whose signed start time is later than the live session's is a new session, and no alarm."""
    p = _live_plant(design, events)
    fresh = 0x80000003
    p.on_status(_status(design, fresh, SensorState.START, wall0=1100.0), 2.0)
    for ev in events:
        p.on_sample(_sample(design, fresh, ev), 2.0)
    p.on_status(_status(design, fresh, SensorState.END, len(events) - 1, design.scenario.horizon, wall0=1100.0), 2.0)
    s = p.summary()
    assert (s["status"], s["guaranteed"], s["conflict"], s["session"]) == ("ended", True, None, fresh), s
    # Without a key the start time is not proof: the same START over a live session is an alarm.
    q = PlantState(PLANT, design, publish_rate=0.0, gap_timeout=30.0)
    q.on_alive(True, LIVE, 1.0)
    q.on_status(_status(design, LIVE, SensorState.START, signed=False), 1.0)
    for ev in events[:6]:
        q.on_sample(_sample(design, LIVE, ev, signed=False), 1.0)
    assert q.summary()["guaranteed"]
    q.on_status(_status(design, fresh, SensorState.START, wall0=1100.0, signed=False), 2.0)
    assert q.conflict is not None and not q.summary()["guaranteed"]


def test_a_verified_start_after_the_live_session_is_over_is_a_clean_new_session(
    design: Design, events: list[Event]
) -> None:
    """The counterpart: a sensor restarted after its old session's token went is no conflict."""
    p = _live_plant(design, events)
    p.on_alive(False, LIVE, 2.0)  # the old sensor is gone
    p.on_alive(True, OLD, 2.5)
    p.on_status(_status(design, OLD, SensorState.START, wall0=1100.0), 3.0)  # it started after the old one
    for ev in events:
        p.on_sample(_sample(design, OLD, ev), 3.0)
    p.on_status(_status(design, OLD, SensorState.END, len(events) - 1, design.scenario.horizon, wall0=1100.0), 3.0)
    s = p.summary()
    assert (s["status"], s["guaranteed"], s["conflict"], s["session"]) == ("ended", True, None, OLD), s
    assert until_end_exit({PLANT: s}) == (EXIT_OK, [])


def test_an_authenticated_start_that_raised_the_alarm_does_not_clear_it(design: Design, events: list[Event]) -> None:
    """The guarantee comes back only with an authenticated START that interrupts no live session."""
    p = _live_plant(design, events)
    p.on_status(_status(design, OLD, SensorState.START, wall0=900.0), 1.0)
    assert p.conflict is not None
    p.on_alive(True, OLD, 1.5)
    for ev in events[:4]:
        p.on_sample(_sample(design, OLD, ev), 1.5)
    assert not p.summary()["guaranteed"]
    p.on_alive(False, OLD, 2.0)
    fresh = 0x80000003
    p.on_status(_status(design, fresh, SensorState.START, wall0=1100.0), 2.5)
    for ev in events[:4]:
        p.on_sample(_sample(design, fresh, ev), 2.5)
    assert (p.conflict, p.summary()["guaranteed"]) == (None, True)


# -- a history reply that contradicts the stream -----------------------------------------------------


def test_a_history_reply_with_other_content_for_a_held_sample_is_a_conflict(
    design: Design, events: list[Event]
) -> None:
    p = _live_plant(design, events)
    real = events[3]
    forged = Event(real.seq, real.t, np.array([50.0]), real.reason, real.output)
    assert p.on_recovered(_sample(design, LIVE, real), 1.0) is None  # a copy of what the plant has: dropped
    taken = p.on_recovered(_sample(design, LIVE, forged), 1.0)
    assert taken is not None and taken[0].reason == "conflict"
    s = p.summary()
    assert not s["guaranteed"] and s["conflict"].startswith("conflict: seq 3"), s


def test_a_history_reply_that_does_not_verify_is_dropped_without_an_alarm(design: Design, events: list[Event]) -> None:
    """The counterpart: a forger without the key cannot withdraw the guarantee through a reply."""
    p = _live_plant(design, events)
    real = events[3]
    forged = Event(real.seq, real.t, np.array([50.0]), real.reason, real.output)
    assert p.on_recovered(encode_sample(design.design_id, LIVE, forged), 1.0) is None
    assert (p.conflict, p.summary()["guaranteed"]) == (None, True)


# -- the replayed session, end to end ----------------------------------------------------------------


class _Tape:
    """Raw payloads of one plant's samples and status, in arrival order (what an eavesdropper keeps)."""

    def __init__(self, lab: Lab, plant: str) -> None:
        self.lock = threading.Lock()
        self.items: list[tuple[str, bytes]] = []
        k = PlantKeys.for_plant(plant)
        self.keys = (k.samples, k.status)
        self.subs = [lab.session.declare_subscriber(key, self._keep) for key in self.keys]

    def _keep(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


@pytest.mark.network
def test_a_recorded_earlier_session_replayed_under_until_end_does_not_exit_0(
    lab: Lab, design: Design, events: list[Event]
) -> None:
    plant = "rp"
    d = lab.tmp / "design.toml"
    key = ["--key", str(write_key(lab.tmp / f"{plant}.key"))]
    tape = _Tape(lab, plant)
    try:
        first = lab.sensor("earlier", d, "--plant-id", plant, "--speed", "0", "--linger", "0", *key)
        assert first.wait(60) == 0, first.output
        time.sleep(0.3)
    finally:
        tape.close()
    status_key = PlantKeys.for_plant(plant).status
    recorded = list(tape.items)
    assert sum(k == status_key for k, _ in recorded) >= 2 and len(recorded) > len(events)
    obs = lab.observer("observer", d, "--plant-id", plant, "--until-end", *key)
    sensor = lab.sensor("sensor", d, "--plant-id", plant, "--speed", "2", *key)
    pubs = {k: lab.session.declare_publisher(k) for k in {k for k, _ in recorded}}
    try:
        lab.recorder.wait_for(plant, design, lambda m: m.seq >= 4, 30)
        replayed_at = time.time()
        for k, payload in recorded:  # START, every sample, END of the earlier session, verbatim
            pubs[k].put(payload)
        rc = obs.wait(30)
        still_sending = sensor.proc.poll() is None
    finally:
        for p in pubs.values():
            p.undeclare()
    p = lab.summary("observer")["plants"][plant]
    assert still_sending, "the live sensor ended before the replay could matter"
    assert rc != 0, f"--until-end exited 0 on a replayed session: {p['status']}, guaranteed {p['guaranteed']}"
    assert rc == EXIT_INCOMPLETE and p["conflict"].startswith("conflict: START"), (rc, p)
    old = decode_sample(next(b for k, b in recorded if k != status_key), design_id=design.design_id, n_outputs=1)
    of_replay = [m for w, m in lab.recorder.estimates_of(plant, design) if w > replayed_at and m.session == old.session]
    assert not of_replay, of_replay[:3]  # the replay displaced nothing: none of its samples was followed


# -- an edited checkpoint ------------------------------------------------------------------------------


def test_an_edited_checkpoint_of_a_keyed_plant_is_refused_and_a_sealed_one_restores(
    design: Design, events: list[Event], tmp_path: Path
) -> None:
    """A checkpoint is sealed per keyed plant: clearing a conflict in the file no longer brings back
    ``guaranteed``; the file as written restores, and an observer without keys reads it unauthenticated."""
    p = _live_plant(design, events)
    p.on_status(_status(design, OLD, SensorState.START, wall0=900.0), 1.0)  # an alarm the file records
    path = tmp_path / "ck.json"
    save_checkpoint(path, design, {PLANT: p})
    ring, keys = KeyRing(default=KEY), PlantKeys.for_plant(PLANT)
    kw = {"publish_rate": 0.0, "gap_timeout": 30.0, "now": 2.0}
    restored = load_checkpoint(path, design, keys, stream_keys=ring, **kw)[PLANT]
    assert restored.conflict == p.conflict and restored.summary()["final"] == p.summary()["final"]
    assert not restored.summary()["guaranteed"]
    data = json.loads(path.read_text())
    snap = data["plants"][PLANT]
    snap["conflict"], snap["session"]["uncertified"] = None, []  # the forger's edit
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match=f"the state of plant {PLANT} is not sealed under its stream key"):
        load_checkpoint(path, design, keys, stream_keys=ring, **kw)
    del data["seals"]  # a file written without the key (or its seals removed)
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match="not sealed"):
        load_checkpoint(path, design, keys, stream_keys=ring, **kw)
    # Without keys nothing is authenticated: the edited state loads, and says so.
    plain = load_checkpoint(path, design, keys, **kw)[PLANT]
    assert plain.conflict is None and not plain.authenticated
