"""The wire format: exact round trips, the documented sizes, and one reason per malformation."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from etpo.shared.event_law import TRIGGER_INPUT, TRIGGER_LATE, TRIGGER_LOWER, TRIGGER_UPPER, Event
from etpo.shared.wire import (
    DESIGN,
    GARBAGE,
    LENGTH,
    NEGATIVE,
    NONFINITE,
    OVERSIZE,
    PROTOCOL_VERSION,
    RANGE,
    SHAPE,
    TRIGGER,
    VERSION,
    EstimateMessage,
    EstimateStatus,
    SensorState,
    SensorStatus,
    WireError,
    decode_estimate,
    decode_sample,
    decode_sensor_status,
    design_id_bytes,
    encode_estimate,
    encode_sample,
    encode_sensor_status,
    max_sample_size,
)

DID = "f5c715ffed5f71da"
OTHER = "0123456789abcdef"
SESSION = 0x9ABCDEF0


def _event(seq: int = 3, t: float = 1.25, y=(0.5,), reason: int = TRIGGER_LOWER, output: int = 0) -> Event:
    return Event(seq, t, np.array(y, dtype=float), reason, output)


def _fields(**changes) -> list:
    """The fields of a valid r = 1 sample, with some replaced."""
    f = {
        "version": PROTOCOL_VERSION,
        "design": design_id_bytes(DID),
        "session": SESSION,
        "seq": 3,
        "t": 1.25,
        "y": [0.5],
        "reason": TRIGGER_LOWER,
        "output": 0,
        "u": [],
        "mac": b"",
    }
    f.update(changes)
    return list(f.values())


def _decode(payload: bytes, r: int = 1):
    return decode_sample(payload, design_id=DID, n_outputs=r)


@pytest.mark.parametrize("r", [1, 2, 3, 7])
def test_sample_round_trip_is_exact(r: int) -> None:
    y = np.random.default_rng(r).uniform(0, 10, r)
    ev = Event(41, 3.141592653589793, y, TRIGGER_UPPER, r - 1)
    ws = _decode(encode_sample(DID, SESSION, ev), r)
    assert ws.session == SESSION
    assert (ws.event.seq, ws.event.t, ws.event.reason, ws.event.output) == (41, ev.t, TRIGGER_UPPER, r - 1)
    assert ws.event.y.dtype == np.float64
    assert np.array_equal(ws.event.y, y)  # float64 on the wire: bit-exact


@pytest.mark.parametrize(
    ("r", "seq", "size"),
    [(1, 0, 42), (1, 127, 42), (1, 128, 43), (1, 65535, 44), (1, 65536, 46), (3, 0, 60), (3, 200, 61)],
)
def test_sample_sizes_are_the_documented_ones(r: int, seq: int, size: int) -> None:
    # docs/protocol.md: 33 + 9 r bytes for seq < 128 (51 + 9 r signed), +1 / +2 / +4 for larger sequence numbers.
    payload = encode_sample(DID, SESSION, _event(seq=seq, y=np.ones(r)))
    assert len(payload) == size
    assert len(payload) <= max_sample_size(r, 0)
    # With the input: 9 bytes per entry of u.
    with_u = encode_sample(DID, SESSION, Event(seq, 1.25, np.ones(r), TRIGGER_INPUT, -1, np.array([3.25, 0.0])))
    assert len(with_u) == size + 18 and len(with_u) <= max_sample_size(r, 2)


def test_the_input_round_trips_and_empty_means_the_scenario_s() -> None:
    u = np.array([3.2567, 0.0])
    ws = decode_sample(encode_sample(DID, SESSION, Event(4, 8.0, np.ones(1), TRIGGER_INPUT, -1, u)),
                       design_id=DID, n_outputs=1, n_inputs=2)  # fmt: skip
    assert ws.event.reason == TRIGGER_INPUT and ws.event.reason_name == "input"
    assert np.array_equal(ws.event.u, u) and ws.event.u.dtype == np.float64
    assert _decode(encode_sample(DID, SESSION, _event())).event.u is None


@pytest.mark.parametrize(
    ("u", "n_inputs", "reason"),
    [([1.0], 2, LENGTH), ([1.0] * 16, None, LENGTH), ([math.nan], None, NONFINITE), ([-0.5], 1, NEGATIVE),
     ([2e100], 1, RANGE), (1.0, 1, SHAPE), ([1], 1, SHAPE)],
)  # fmt: skip
def test_a_bad_input_vector_has_its_reason(u, n_inputs, reason: str) -> None:
    data = msgpack.packb(_fields(u=u), use_bin_type=True)
    with pytest.raises(WireError) as info:
        decode_sample(data, design_id=DID, n_outputs=1, n_inputs=n_inputs)
    assert info.value.reason == reason


def test_status_and_estimate_round_trip_and_sizes() -> None:
    st_in = SensorStatus(SESSION, SensorState.END, 26, 10.0, 10.0, 2.5, 1.7e9, True)
    payload = encode_sensor_status(DID, st_in)
    assert len(payload) == 58
    assert decode_sensor_status(payload, design_id=DID) == st_in
    est = EstimateMessage(SESSION, 26, 10.0, EstimateStatus.ENDED, np.array([1.0, 2.0]), np.zeros(2), np.ones(2))
    payload = encode_estimate(DID, est)
    assert len(payload) == 86
    back = decode_estimate(payload, design_id=DID, n_states=2)
    assert (back.session, back.seq, back.t, back.status) == (SESSION, 26, 10.0, EstimateStatus.ENDED)
    assert np.array_equal(back.upper, est.upper) and np.array_equal(back.midpoint, est.midpoint)


def _reason(payload: bytes, r: int = 1) -> str:
    with pytest.raises(WireError) as info:
        _decode(payload, r)
    return info.value.reason


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"", GARBAGE),
        (b"\xc1", GARBAGE),  # the one byte msgpack never uses
        (b"\x93\x01", GARBAGE),  # truncated array
        (msgpack.packb({"seq": 1}), GARBAGE),
        (msgpack.packb(7), GARBAGE),
        (msgpack.packb(_fields()) + b"\x00", GARBAGE),  # trailing bytes
        (msgpack.packb(_fields(version=1), use_bin_type=True), VERSION),  # the version before the input
        (msgpack.packb(_fields(version="1"), use_bin_type=True), VERSION),
        (msgpack.packb(_fields()[:-1], use_bin_type=True), SHAPE),
        (msgpack.packb([*_fields(), 0], use_bin_type=True), SHAPE),
        (msgpack.packb(_fields(seq="3"), use_bin_type=True), SHAPE),
        (msgpack.packb(_fields(seq=True), use_bin_type=True), SHAPE),
        (msgpack.packb(_fields(seq=-1), use_bin_type=True), SHAPE),
        (msgpack.packb(_fields(t=1), use_bin_type=True), SHAPE),  # t must be float64
        (msgpack.packb(_fields(y=0.5), use_bin_type=True), SHAPE),
        (msgpack.packb(_fields(session=2**32), use_bin_type=True), SHAPE),
        (msgpack.packb(_fields(design=b"short"), use_bin_type=True), SHAPE),
        (msgpack.packb(_fields(design=design_id_bytes(OTHER)), use_bin_type=True), DESIGN),
        (msgpack.packb(_fields(y=[0.5, 0.5]), use_bin_type=True), LENGTH),
        (msgpack.packb(_fields(y=[]), use_bin_type=True), LENGTH),
        (msgpack.packb(_fields(t=math.nan), use_bin_type=True), NONFINITE),
        (msgpack.packb(_fields(y=[math.inf]), use_bin_type=True), NONFINITE),
        (msgpack.packb(_fields(y=[-1e-12]), use_bin_type=True), NEGATIVE),
        (msgpack.packb(_fields(t=-0.5), use_bin_type=True), NEGATIVE),
        (msgpack.packb(_fields(reason=99), use_bin_type=True), TRIGGER),
        (msgpack.packb(_fields(output=1), use_bin_type=True), TRIGGER),
        (msgpack.packb(_fields(output=-2), use_bin_type=True), TRIGGER),
        (b"\x00" * (max_sample_size(1) + 1), OVERSIZE),
    ],
)
def test_each_malformation_has_its_reason(payload: bytes, reason: str) -> None:
    assert _reason(payload) == reason


def test_a_valid_late_event_decodes() -> None:
    ws = _decode(encode_sample(DID, SESSION, _event(reason=TRIGGER_LATE)))
    assert ws.event.reason == TRIGGER_LATE


def test_status_rejections() -> None:
    good = encode_sensor_status(DID, SensorStatus(SESSION, SensorState.START, -1, 0.0, 10.0, 1.0, 1.7e9, True))
    with pytest.raises(WireError) as info:
        decode_sensor_status(good, design_id=OTHER)
    assert info.value.reason == DESIGN
    fields = msgpack.unpackb(good)
    fields[9] = 1  # certified must be a real boolean
    with pytest.raises(WireError) as info:
        decode_sensor_status(msgpack.packb(fields, use_bin_type=True))
    assert info.value.reason == SHAPE
    fields[9], fields[3] = True, 7  # unknown state
    with pytest.raises(WireError) as info:
        decode_sensor_status(msgpack.packb(fields, use_bin_type=True))
    assert info.value.reason == SHAPE


def test_encoding_a_bad_design_id_is_a_programming_error() -> None:
    with pytest.raises(ValueError, match="16 hex digits"):
        encode_sample("xyz", SESSION, _event())


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=120))
def test_random_bytes_only_ever_raise_wire_error(data: bytes) -> None:
    try:
        _decode(data)
    except WireError as exc:
        assert exc.reason in {OVERSIZE, GARBAGE, VERSION, SHAPE, DESIGN, LENGTH, NONFINITE, NEGATIVE, TRIGGER}


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 39), st.integers(0, 255))
def test_single_byte_corruption_of_a_valid_sample_is_caught_or_harmless(pos: int, value: int) -> None:
    payload = bytearray(encode_sample(DID, SESSION, _event()))
    payload[pos] = value
    try:
        ws = _decode(bytes(payload))
    except WireError:
        return
    # What still decodes is a well-formed sample of this design: nothing invalid gets through.
    assert ws.event.t >= 0 and math.isfinite(ws.event.t)
    assert np.all(np.isfinite(ws.event.y)) and np.all(ws.event.y >= 0)
    assert ws.event.y.shape == (1,)
