"""Issue 17, in one process: stream keys and tags, wire v3, conflicts as alarms, attestations.

The real-process attacks are in tests/test_attacks17.py; here the pure pieces, each with the case
that must break it.
"""

from __future__ import annotations

import logging
import math
import os
import stat
import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest
from stream_helpers import design_fixture, events_fixture, sample_message, status_message

from etpo.observer_service.state import PlantState
from etpo.observer_service.validation import AUTH, CONFLICT, DUPLICATE
from etpo.shared.errors import InputError
from etpo.shared.event_law import Event
from etpo.shared.sensor_core import SampleSource
from etpo.shared.stream_auth import MAC_BYTES, KeyRing, StreamKey, load_key, sign, verify, write_key
from etpo.shared.wire import (
    VERSION,
    EstimateStatus,
    SensorState,
    SensorStatus,
    WireError,
    decode_sample,
    decode_sensor_status,
    encode_sensor_status,
)

_ = (design_fixture, events_fixture)
ETPO = str(Path(sys.executable).with_name("etpo"))
SID = 0x80000001
KEY = StreamKey(bytes(range(32)), "test")
OTHER_KEY = StreamKey(bytes(range(1, 33)), "other")


def _signed(design, ev: Event, key: StreamKey = KEY, plant: str = "p", sid: int = SID) -> bytes:
    return sign(key, plant, sample_message(design, sid, ev))


def _signed_status(design, state: SensorState, last_seq: int = -1, t: float = 0.0, **kw) -> bytes:
    return sign(KEY, "p", status_message(design, state, kw.pop("sid", SID), last_seq, t, **kw))


# -- tags ------------------------------------------------------------------------------------------


def test_a_tag_verifies_only_its_plant_its_key_and_its_bytes(design, events) -> None:
    signed = _signed(design, events[3])
    assert len(signed) == len(sample_message(design, SID, events[3])) + MAC_BYTES
    assert verify(KEY, "p", signed)
    assert not verify(KEY, "q", signed)  # the plant id is bound although it is not in the payload
    assert not verify(OTHER_KEY, "p", signed)
    assert not verify(KEY, "p", sample_message(design, SID, events[3]))  # unsigned
    for i in range(len(signed)):  # any byte changed, tag included
        tampered = bytearray(signed)
        tampered[i] ^= 0x01
        assert not verify(KEY, "p", bytes(tampered)), i
    assert decode_sample(signed, design_id=design.design_id, n_outputs=1).event.seq == 3


def test_a_signed_status_round_trips_and_a_version_2_message_is_refused_by_version(design) -> None:
    st = SensorStatus(SID, SensorState.ATTEST, 4, 2.5, 10.0, 1.0, 1.7e9, True)
    signed = sign(KEY, "p", encode_sensor_status(design.design_id, st))
    assert verify(KEY, "p", signed) and decode_sensor_status(signed, design_id=design.design_id) == st
    v2 = msgpack.packb([2, bytes.fromhex(design.design_id), SID, 3, 1.0, [0.5], 1, 0, []], use_bin_type=True)
    with pytest.raises(WireError) as info:
        decode_sample(v2, design_id=design.design_id, n_outputs=1)
    assert info.value.reason == VERSION


def test_the_key_is_never_in_a_repr_or_a_string() -> None:
    assert bytes(range(32)).hex() not in repr(KEY) + str(KEY) and "secret" not in repr(KEY)


# -- key files -------------------------------------------------------------------------------------


def test_key_files_are_written_0600_and_never_overwritten_unless_forced(tmp_path: Path) -> None:
    p = write_key(tmp_path / "p.key")
    assert stat.S_IMODE(p.stat().st_mode) == 0o600 and len(p.read_bytes()) == 32
    first = p.read_bytes()
    with pytest.raises(InputError, match="exists"):
        write_key(p)
    assert p.read_bytes() == first
    os.chmod(p, 0o644)
    write_key(p, force=True)
    assert stat.S_IMODE(p.stat().st_mode) == 0o600 and p.read_bytes() != first
    assert load_key(p).secret == p.read_bytes()


@pytest.mark.parametrize(("mode", "ok"), [(0o600, True), (0o400, True), (0o644, False), (0o640, False), (0o602, False)])
def test_a_key_readable_by_others_is_refused(tmp_path: Path, mode: int, ok: bool) -> None:
    p = write_key(tmp_path / "p.key")
    os.chmod(p, mode)
    if ok:
        assert len(load_key(p).secret) == 32
    else:
        with pytest.raises(InputError, match="readable by others"):
            load_key(p)


def test_a_key_of_the_wrong_size_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "short.key"
    p.write_bytes(b"x" * 16)
    os.chmod(p, 0o600)
    with pytest.raises(InputError, match="32 bytes"):
        load_key(p)


def test_a_key_dir_holds_one_key_per_plant_and_refuses_the_others(tmp_path: Path) -> None:
    write_key(tmp_path / "a.key")
    write_key(tmp_path / "b.key")
    ring = KeyRing.from_flags(None, str(tmp_path))
    assert ring.enabled and ring.key_for("a") != ring.key_for("b") and ring.key_for("c") is None
    with pytest.raises(InputError, match="no key for plant c"):
        ring.require("c")
    assert not KeyRing.from_flags(None, None).enabled and KeyRing().require("c") is None


def _etpo(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([ETPO, *args], capture_output=True, text=True, timeout=60, cwd=cwd)


def test_etpo_keys_new_writes_0600_and_refuses_in_one_line(tmp_path: Path) -> None:
    ok = _etpo("keys", "new", "tank-1", cwd=tmp_path)
    assert ok.returncode == 0, ok.stderr
    assert stat.S_IMODE((tmp_path / "tank-1.key").stat().st_mode) == 0o600
    again = _etpo("keys", "new", "tank-1", cwd=tmp_path)
    bad_id = _etpo("keys", "new", "a/b", cwd=tmp_path)
    no_dir = _etpo("keys", "new", "x", "--out", str(tmp_path / "nowhere" / "x.key"), cwd=tmp_path)
    for p, text in ((again, "refusing to overwrite"), (bad_id, "invalid plant id"), (no_dir, "not a directory")):
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert p.returncode == 2 and len(lines) == 1 and text in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert _etpo("keys", "new", "tank-1", "--force", cwd=tmp_path).returncode == 0


def test_a_service_refuses_an_open_key_file_in_one_line(tmp_path: Path) -> None:
    from etpo.demo import example_design
    from etpo.shared.design_file import save_design

    save_design(example_design("academic"), tmp_path / "d.toml")
    key = write_key(tmp_path / "academic.key")
    os.chmod(key, 0o644)
    for role in ("sensor", "observer"):
        p = _etpo(role, str(tmp_path / "d.toml"), "--key", str(key), cwd=tmp_path)
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert p.returncode == 2 and len(lines) == 1 and "readable by others" in p.stderr, (role, p.stderr)
    os.chmod(key, 0o600)
    bad = [("--key", str(key), "--key-dir", str(tmp_path), "not both"), ("--attest-period", "-1", "--attest-period")]
    for *flags, text in bad:
        p = _etpo("sensor", str(tmp_path / "d.toml"), *flags, cwd=tmp_path)
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert p.returncode == 2 and len(lines) == 1 and text in p.stderr, (flags, p.stderr)


# -- authenticated plants --------------------------------------------------------------------------


def _keyed(design, **kw) -> PlantState:
    return PlantState("p", design, publish_rate=0.0, gap_timeout=1.0, key=KEY, **kw)


def test_with_a_key_unsigned_or_wrongly_signed_messages_are_counted_auth_and_dropped(design, events) -> None:
    plant = _keyed(design)
    plant.on_status(_signed_status(design, SensorState.START), 0.0)
    for ev in events[:3]:
        assert plant.on_sample(_signed(design, ev), 0.0)[0].reason is None
    forged = Event(3, events[2].t + 0.01, np.array([50.0]), 1, 0)
    assert plant.on_sample(sample_message(design, SID, forged), 0.0)[0].reason == AUTH
    assert plant.on_sample(_signed(design, forged, OTHER_KEY), 0.0)[0].reason == AUTH
    assert plant.on_sample(_signed(design, forged, plant="q"), 0.0)[0].reason == AUTH  # another plant's tag
    plant.on_status(status_message(design, SensorState.END, SID, 3, 10.0), 0.0)  # an unsigned END
    assert plant.status_rejected[AUTH] == 1 and plant.counts[AUTH] == 3
    for ev in events[3:]:
        assert plant.on_sample(_signed(design, ev), 0.0)[0].reason is None
    out = plant.on_status(_signed_status(design, SensorState.END, events[-1].seq, 10.0), 0.0)
    assert plant.status == EstimateStatus.ENDED and out[-1].authenticated and plant.summary()["authenticated"]


def test_without_a_key_estimates_say_unauthenticated(design, events) -> None:
    plant = PlantState("p", design, publish_rate=0.0, gap_timeout=1.0)
    plant.on_status(status_message(design, SensorState.START, SID), 0.0)
    _, out = plant.on_sample(_signed(design, events[0]), 0.0)  # a signed sample it cannot verify
    assert out and not any(m.authenticated for m in out) and out[-1].status == EstimateStatus.GUARANTEED


# -- conflicts -------------------------------------------------------------------------------------


def test_the_same_seq_with_other_content_is_a_conflict_not_a_duplicate(design, events, caplog) -> None:
    plant = PlantState("p", design, publish_rate=0.0, gap_timeout=1.0)
    plant.on_status(status_message(design, SensorState.START, SID), 0.0)
    forged = Event(4, events[3].t + 1e-3, np.array([50.0]), events[4].reason, events[4].output)
    for ev in events[:4]:
        plant.on_sample(sample_message(design, SID, ev), 0.0)
    assert plant.on_sample(sample_message(design, SID, forged), 0.0)[0].reason is None  # taken first
    assert plant.status == EstimateStatus.GUARANTEED
    with caplog.at_level(logging.WARNING, logger="etpo.observer"):
        verdict, out = plant.on_sample(sample_message(design, SID, events[4]), 0.0)  # the real one
        plant.on_sample(sample_message(design, SID, events[4]), 0.0)
    assert verdict.reason == CONFLICT and plant.counts[CONFLICT] == 2
    assert plant.status == EstimateStatus.UNGUARANTEED and out[-1].status == EstimateStatus.UNGUARANTEED
    assert caplog.text.count("guarantee is withdrawn") == 1
    assert plant.summary()["not_guaranteed_because"][0].startswith("conflict: seq 4")
    # A copy of what was taken is a duplicate, as before.
    assert plant.on_sample(sample_message(design, SID, events[2]), 0.0)[0].reason == DUPLICATE


def test_conflicts_of_samples_applied_in_bulk_are_seen(design, events) -> None:
    from etpo.observer_service.batch import BatchEngine
    from etpo.observer_service.items import ITEM_SAMPLE, ITEM_STATUS, ItemHandler
    from etpo.shared.telemetry import NullTelemetry

    class Out:
        def put(self, state, payloads) -> None:
            pass

    items = ItemHandler(design, Out(), publish_rate=0.0, gap_timeout=1.0, telemetry=NullTelemetry())
    assert isinstance(items.batch, BatchEngine)
    items.handle((ITEM_STATUS, "etpo/p/sensor/status", status_message(design, SensorState.START, SID), 0.0, None))
    for ev in events[:10]:
        items.handle((ITEM_SAMPLE, "etpo/p/y", sample_message(design, SID, ev), 0.0, None), more=True)
    items.flush()
    assert items.batch.bulk_samples >= 8
    other = Event(6, events[6].t, events[6].y + 1.0, events[6].reason, events[6].output)
    items.handle((ITEM_SAMPLE, "etpo/p/y", sample_message(design, SID, other), 0.0, None))
    items.handle((ITEM_SAMPLE, "etpo/p/y", sample_message(design, SID, events[7]), 0.0, None))  # a copy
    plant = items.plants["p"]
    assert plant.counts[CONFLICT] == 1 and plant.counts[DUPLICATE] == 1
    assert plant.status == EstimateStatus.UNGUARANTEED


def test_an_end_below_what_was_received_and_a_second_end_are_conflicts(design, events) -> None:
    plant = PlantState("p", design, publish_rate=0.0, gap_timeout=1.0)
    plant.on_status(status_message(design, SensorState.START, SID), 0.0)
    for ev in events[:8]:
        plant.on_sample(sample_message(design, SID, ev), 0.0)
    plant.on_status(status_message(design, SensorState.END, SID, 5, 10.0), 0.0)
    assert plant.counts[CONFLICT] == 1 and not plant.finalized and plant.status == EstimateStatus.UNGUARANTEED
    fresh = PlantState("p", design, publish_rate=0.0, gap_timeout=1.0)
    fresh.on_status(status_message(design, SensorState.START, SID), 0.0)
    for ev in events[:6]:
        fresh.on_sample(sample_message(design, SID, ev), 0.0)
    out = fresh.on_status(status_message(design, SensorState.END, SID, 5, 10.0), 0.0)  # fits: taken
    assert fresh.finalized and out[-1].status == EstimateStatus.ENDED
    verdict, out = fresh.on_sample(sample_message(design, SID, events[6]), 0.0)  # the real stream goes on
    assert verdict.reason == CONFLICT and fresh.status == EstimateStatus.UNGUARANTEED
    assert out and out[-1].status == EstimateStatus.UNGUARANTEED and out[-1].t == 10.0  # the final is withdrawn
    fresh.on_status(status_message(design, SensorState.END, SID, events[-1].seq, 10.0), 0.0)
    assert fresh.counts[CONFLICT] == 2


def test_a_start_over_a_live_session_is_a_conflict_with_a_key_too(design, events) -> None:
    """A tag proves who made a START, not when: a recorded START of an earlier session verifies
    (tests/test_review17b_attacks.py replays one end to end)."""
    plain = PlantState("p", design, publish_rate=0.0, gap_timeout=1.0)
    keyed = _keyed(design)
    for plant in (plain, keyed):
        plant.on_alive(True, SID)
        plant.on_status(_signed_status(design, SensorState.START), 0.0)
        for ev in events[:3]:
            plant.on_sample(_signed(design, ev), 0.0)
        plant.on_status(_signed_status(design, SensorState.START, sid=SID + 1), 1.0)
    assert plain.counts[CONFLICT] == 1 and plain.conflict is not None
    assert keyed.counts[CONFLICT] == 1 and keyed.conflict is not None and not keyed.summary()["guaranteed"]


# -- attestations ----------------------------------------------------------------------------------


def _realtime_plant(design, *, attest_limit: bool = True) -> PlantState:
    plant = PlantState("p", design, publish_rate=10.0, gap_timeout=1.0, attest_limit=attest_limit)
    st = SensorStatus(SID, SensorState.START, -1, 0.0, design.scenario.horizon, 1.0, 1000.0, True)
    plant.on_status(encode_sensor_status(design.design_id, st), 1000.0)
    return plant


def _broken(msgs, design) -> list[tuple[float, float]]:
    """``(t, worst margin)`` of the guaranteed estimates that do not contain the true state."""
    src = SampleSource(design)
    out = []
    for m in msgs:
        if m.status in (EstimateStatus.GUARANTEED, EstimateStatus.ENDED):
            x = src.state_at(m.t)
            margin = float(min(np.min(m.upper - x), np.min(x - m.lower)))
            if margin < -1e-9 * max(1.0, float(np.max(np.abs(x)))):
                out.append((m.t, margin))
    return out


def _frozen(design, events, *, attest_limit: bool) -> list:
    """The sensor sends its first samples, then freezes: the observer's real-time grid runs on."""
    plant = _realtime_plant(design, attest_limit=attest_limit)
    k = 4
    msgs = []
    for ev in events[:k]:
        msgs += plant.on_sample(sample_message(design, SID, ev), 1000.0 + ev.t)[1]
    wall = 1000.0 + events[k - 1].t
    while wall < 1000.0 + events[k + 6].t:  # several events the frozen sensor never sent
        wall += 0.05
        msgs += plant.tick(wall)
    return msgs


def test_a_frozen_sensor_leaves_no_broken_guaranteed_estimate_and_without_the_limit_it_does(design, events) -> None:
    limited = _frozen(design, events, attest_limit=True)
    control = _frozen(design, events, attest_limit=False)
    assert not _broken(limited, design)
    assert any(m.status == EstimateStatus.UNPROVEN for m in limited)
    assert _broken(control, design), "the control must break: silence taken as checked"


def test_an_attestation_republishes_the_unproven_grid_as_guaranteed(design, events) -> None:
    plant = _realtime_plant(design)
    for ev in events[:3]:
        plant.on_sample(sample_message(design, SID, ev), 1000.0 + ev.t)
    t_last = events[2].t
    out = plant.tick(1000.0 + t_last + 0.5 + 0.1)  # the grid ran 0.5 s past the last sample, unattested
    unproven = [m.t for m in out if m.status == EstimateStatus.UNPROVEN]
    assert unproven and min(unproven) > t_last
    st = SensorStatus(SID, SensorState.ATTEST, events[2].seq, t_last + 0.5, design.scenario.horizon, 1.0, 1000.0, True)
    again = plant.on_status(encode_sensor_status(design.design_id, st), 1000.0 + t_last + 0.6)
    assert {m.t for m in again if m.status == EstimateStatus.GUARANTEED} >= {t for t in unproven if t <= t_last + 0.5}
    assert not _broken(out + again, design)
    assert plant.summary()["attested_until"] == pytest.approx(t_last + 0.5)


def test_the_check_time_cuts_stop_at_the_attestation(tanks: tuple[Path, Path]) -> None:
    """A sampled monitor (the cascaded tanks, checked every sample period): the cuts at silent
    check times are taken only up to ``checked_until``; with no limit they are all taken."""
    from etpo.shared.design_file import load_design
    from etpo.shared.observer import BracketObserver

    design = load_design(tanks[1])
    with_cuts, limited = BracketObserver(design), BracketObserver(design)
    h = with_cuts.check_period
    assert h > 0 and math.isinf(with_cuts.checked_until)
    y0 = np.full(design.system.r, 5.0)
    for obs in (with_cuts, limited):
        obs.apply(0.0, y0)
    limited.checked_until = 0.0
    t = 40 * h
    cut, uncut = with_cuts.estimate(t), limited.estimate(t)
    assert np.all(cut.upper <= uncut.upper + 1e-12) and np.any(cut.upper < uncut.upper - 1e-9)
    limited.checked_until = t  # attested later: the same cuts as without a limit
    np.testing.assert_array_equal(limited.estimate(t).upper, cut.upper)


def test_a_withdrawal_survives_a_checkpoint_and_a_key_is_never_in_one(design, events) -> None:
    import json

    plant = _keyed(design)
    plant.on_status(_signed_status(design, SensorState.START), 0.0)
    for ev in events[:4]:
        plant.on_sample(_signed(design, ev), 0.0)
    plant.on_status(_signed_status(design, SensorState.END, 1, 10.0), 0.0)  # below what was received
    data = plant.snapshot()
    assert data["conflict"] is not None and KEY.secret.hex() not in json.dumps(data)
    back = PlantState.restore(data, design, publish_rate=0.0, gap_timeout=1.0, now=1.0)
    assert back.conflict == plant.conflict and back.status != EstimateStatus.GUARANTEED  # gap: it resyncs first
    assert any(u.startswith("conflict:") for u in back.summary()["not_guaranteed_because"])
