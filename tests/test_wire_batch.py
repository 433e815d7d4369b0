"""The batch codec (``SampleBatchDecoder``, ``EstimateBatchEncoder``) agrees with the wire format's
reference functions, and both follow the one field table.

The decoder may only accept what :func:`decode_sample` accepts, with the same values (a sample it
let through wrongly would skip every check of the service), and must accept the canonical
encoding of every valid sample; the encoder must write exactly the bytes of :func:`encode_estimate`.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from etpo.shared.event_law import REASON_NAMES, Event
from etpo.shared.stream_auth import StreamKey, sign
from etpo.shared.wire import (
    ESTIMATE_FIELDS,
    MAX_MAGNITUDE,
    PROTOCOL_VERSION,
    SAMPLE_FIELDS,
    EstimateBatchEncoder,
    EstimateMessage,
    EstimateStatus,
    SampleBatchDecoder,
    WireError,
    canonical_dtype,
    decode_sample,
    encode_estimate,
    encode_sample,
)

KEY = StreamKey(bytes(32), "test")
DID = "0123456789abcdef"
#: Sequence numbers at every boundary of msgpack's integer forms.
INTS = [0, 1, 127, 128, 255, 256, 65_535, 65_536, 2**32 - 1, 2**32, 2**63 - 1]
#: Sessions the batch codec reads and writes (msgpack's 4-byte form), both ends.
SESSIONS = [65_536, 2**31 + 7, 2**32 - 1]


def _check(dec: SampleBatchDecoder, payloads: list[bytes]) -> np.ndarray:
    """Decode ``payloads``; fails if the batch decoder accepted what decode_sample would not, or
    with other values. Returns ``ok``."""
    out = dec.decode(payloads)
    for j, data in enumerate(payloads):
        if not out.ok[j]:
            continue
        ws = decode_sample(data, design_id=DID, n_outputs=dec.r, n_inputs=dec.m)  # raises if the decoder was wrong
        got = (out.session[j], out.seq[j], out.t[j], out.reason[j], out.output[j])
        assert (ws.session, ws.event.seq, ws.event.t, ws.event.reason, ws.event.output) == got
        assert np.array_equal(ws.event.y, out.y[j])
        assert (ws.event.u is not None) == out.u_given[j]
        if ws.event.u is not None:
            assert np.array_equal(ws.event.u, out.u[j])
    return out.ok


def test_the_tables_are_the_layouts_the_encoders_write() -> None:
    """Every field of the tables, in order, is what msgpack writes (sizes from the table alone)."""
    ev = Event(300, 1.5, np.array([0.25, 2.0]), 0, 1)
    dt, _ = canonical_dtype(SAMPLE_FIELDS, 2, {"session": 4, "seq": 2}, {"u": 0})
    assert dt.itemsize == len(encode_sample(DID, 2**31, ev))
    dt, _ = canonical_dtype(SAMPLE_FIELDS, 2, {"session": 4, "seq": 2}, {"u": 3})
    assert dt.itemsize == len(encode_sample(DID, 2**31, Event(300, 1.5, np.array([0.25, 2.0]), 6, -1, np.ones(3))))
    msg = EstimateMessage(2**31, 5, 1.5, EstimateStatus.GUARANTEED, np.ones(3), np.zeros(3), 0.5 * np.ones(3))
    dt, _ = canonical_dtype(ESTIMATE_FIELDS, 3, {"session": 4, "seq": 0})
    assert dt.itemsize == len(encode_estimate(DID, msg))
    dt, _ = canonical_dtype(SAMPLE_FIELDS, 2, {"session": 4, "seq": 2}, {"u": 0, "mac": 0})
    assert dt.itemsize == len(encode_sample(DID, 2**31, ev))
    dt, _ = canonical_dtype(SAMPLE_FIELDS, 2, {"session": 4, "seq": 2}, {"u": 0, "mac": 16})
    assert dt.itemsize == len(encode_sample(DID, 2**31, ev)) + 16  # signed: the tag's 16 bytes
    names = ["version", "design", "session", "seq", "t", "y", "reason", "output", "u", "mac"]
    assert [n for n, _ in SAMPLE_FIELDS] == names


@pytest.mark.parametrize("r", [1, 2, 15])
def test_every_canonical_valid_sample_is_decoded_with_decode_sample_s_values(r: int) -> None:
    rng = np.random.default_rng(r)
    payloads = []
    for session in SESSIONS:
        for seq in INTS:
            y = rng.uniform(0.0, 10.0, r)
            y[0] = 0.0 if seq % 2 else MAX_MAGNITUDE  # both ends of the valid range
            for reason in sorted(REASON_NAMES):
                for output in (-1, r - 1):
                    payloads.append(
                        encode_sample(DID, session, Event(seq, float(rng.uniform(0, 1e4)), y, reason, output))
                    )
                    payloads.append(sign(KEY, "p", payloads[-1]))  # the signed form: a 16-byte mac
    assert _check(SampleBatchDecoder(DID, r), payloads).all()


def test_mutated_samples_are_decoded_only_if_decode_sample_agrees() -> None:
    rng = np.random.default_rng(3)
    r = 2
    payloads = []
    for k in range(6000):
        seq = INTS[k % len(INTS)]
        reason, output = int(rng.integers(0, 4)), int(rng.integers(-1, r))
        ev = Event(seq, float(rng.uniform(0, 50)), rng.uniform(0, 3, r), reason, output)
        b = bytearray(encode_sample(DID, SESSIONS[k % 3], ev))
        if k % 2:
            b = bytearray(sign(KEY, "p", bytes(b)))
        for _ in range(int(rng.integers(1, 3))):
            b[int(rng.integers(0, len(b)))] = int(rng.integers(0, 256))
        payloads.append(bytes(b))
    ok = _check(SampleBatchDecoder(DID, r), payloads)
    assert 0 < ok.sum() < len(ok)  # the mutations hit both values and structure


@pytest.mark.parametrize("m", [1, 2])
def test_samples_with_and_without_the_input_decode_as_decode_sample_does(m: int) -> None:
    """Both lengths of u (empty: the scenario's input; m entries) in one batch, valid and mutated;
    with m = 1 an 8-byte sequence number and an empty u have the size of a fixint one with u."""
    rng = np.random.default_rng(40 + m)
    dec = SampleBatchDecoder(DID, 1, n_inputs=m)
    valid, mutated = [], []
    for k, seq in enumerate(INTS * 4):
        u = None if k % 2 else rng.uniform(0.0, 5.0, m)
        ev = Event(seq, float(rng.uniform(0, 50)), rng.uniform(0, 3, 1), 6 if u is not None else 1, -1, u)
        b = encode_sample(DID, SESSIONS[k % 3], ev)
        valid.append(b)
        c = bytearray(b)
        c[int(rng.integers(0, len(c)))] = int(rng.integers(0, 256))
        mutated.append(bytes(c))
    assert _check(dec, valid).all()
    ok = _check(dec, mutated)
    assert 0 < ok.sum() < len(ok)
    # A decoder that does not know m takes only the empty input in bulk (the rest: decode_sample).
    plain = SampleBatchDecoder(DID, 1).decode(valid)
    assert plain.ok.tolist() == [k % 2 == 1 for k in range(len(valid))]


@pytest.mark.parametrize(
    "y, t",
    [([math.nan, 1.0], 1.0), ([1.0, math.nan], 1.0), ([1.0, math.inf], 1.0), ([1.0, -0.5], 1.0),
     ([1.0, 2e100], 1.0), ([1.0, 1.0], math.inf), ([1.0, 1.0], math.nan), ([1.0, 1.0], -1.0)],
)  # fmt: skip
def test_values_decode_sample_refuses_are_refused(y: list[float], t: float) -> None:
    """Written with msgpack directly: the encoder would not produce them."""
    data = msgpack.packb([PROTOCOL_VERSION, bytes.fromhex(DID), 77_777, 12, t, y, 0, -1, [], b""], use_bin_type=True)
    with pytest.raises(WireError):
        decode_sample(data, design_id=DID, n_outputs=2)
    assert not SampleBatchDecoder(DID, 2).decode([data]).ok[0]


def test_a_sequence_number_beyond_decode_sample_s_range_is_refused() -> None:
    """A gap given up at the top of the range asks for seq 2**63 next, which msgpack can write."""
    data = msgpack.packb(
        [PROTOCOL_VERSION, bytes.fromhex(DID), 77_777, 2**63, 1.0, [0.5], 0, -1, [], b""], use_bin_type=True
    )
    with pytest.raises(WireError):
        decode_sample(data, design_id=DID, n_outputs=1)
    assert not SampleBatchDecoder(DID, 1).decode([data]).ok[0]


def test_other_encodings_of_a_valid_sample_take_the_full_path() -> None:
    """float32 values, another design, trailing or missing bytes are not the canonical layout."""
    dec = SampleBatchDecoder(DID, 1)
    as_f32 = msgpack.packb(
        [PROTOCOL_VERSION, bytes.fromhex(DID), 77_777, 12, 1.0, [0.5], 0, -1, [], b""], use_single_float=True
    )
    assert decode_sample(as_f32, design_id=DID, n_outputs=1).event.t == 1.0
    canonical = encode_sample(DID, 77_777, Event(12, 1.0, np.array([0.5]), 0))
    other = encode_sample("fedcba9876543210", 77_777, Event(12, 1.0, np.array([0.5]), 0))
    assert dec.decode([canonical]).ok.tolist() == [True]
    assert not dec.decode([as_f32, canonical + b"\x00", canonical[:-1], other]).ok.any()


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=30, max_size=60))
def test_random_bytes_are_never_decoded_unless_decode_sample_agrees(data: bytes) -> None:
    _check(SampleBatchDecoder(DID, 1), [data])


@pytest.mark.parametrize("n", [1, 3, 15])
def test_estimate_encoder_is_byte_identical_to_encode_estimate(n: int) -> None:
    rng = np.random.default_rng(n)
    enc = EstimateBatchEncoder(DID, n)
    for session in SESSIONS:
        k = len(INTS) * len(EstimateStatus)
        seq = np.repeat(INTS, len(EstimateStatus))
        status = np.tile([int(s) for s in EstimateStatus], len(INTS))
        up, lo = rng.uniform(0, 5, (k, n)), rng.uniform(0, 1, (k, n))
        up[:, 0], lo[:, 0] = 1e300, 0.0
        t = rng.uniform(0, 1e5, k)
        auth = np.arange(k) % 2
        got = enc.encode(np.full(k, session), seq, t, status, up, lo, auth)
        for i in range(k):
            msg = EstimateMessage(session, int(seq[i]), float(t[i]), EstimateStatus(int(status[i])), up[i], lo[i],
                                  0.5 * (up[i] + lo[i]), bool(auth[i]))  # fmt: skip
            assert got[i] == encode_estimate(DID, msg)
            z = [*up[i].tolist(), *lo[i].tolist()]
            assert enc.encode_one(session, int(seq[i]), float(t[i]), int(status[i]), z, bool(auth[i])) == got[i]


def test_sessions_outside_the_4_byte_form_are_not_taken() -> None:
    assert not EstimateBatchEncoder.takes_session(65_535) and EstimateBatchEncoder.takes_session(65_536)
    assert not EstimateBatchEncoder.takes_session(2**32)


def test_layouts_beyond_a_fixarray_are_refused() -> None:
    with pytest.raises(ValueError, match=r"1\.\.15 entries"):
        SampleBatchDecoder(DID, 16)
    with pytest.raises(ValueError, match=r"1\.\.15 entries"):
        EstimateBatchEncoder(DID, 16)
