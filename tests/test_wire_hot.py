"""The hot path's codec (``etpo.shared.wire_hot``) agrees with the wire format's reference functions.

:class:`SampleReader` may only accept what :func:`decode_sample` accepts, with the same values
(a sample it let through wrongly would skip every check of the service), and must accept the
canonical encoding of every valid sample; :class:`EstimateWriter` must write exactly the bytes
of :func:`encode_estimate`.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from etpo.shared.event_law import REASON_NAMES, Event
from etpo.shared.wire import (
    MAX_MAGNITUDE,
    EstimateMessage,
    EstimateStatus,
    WireError,
    decode_sample,
    encode_estimate,
    encode_sample,
)
from etpo.shared.wire_hot import EstimateWriter, SampleReader, int_bytes

DID = "0123456789abcdef"
#: Sequence numbers and session ids at every boundary of msgpack's integer forms.
INTS = [0, 1, 127, 128, 255, 256, 65_535, 65_536, 2**32 - 1, 2**32, 2**63 - 1]
SESSIONS = [0, 5, 200, 40_000, 2**31 + 7, 2**32 - 1]


@pytest.mark.parametrize("v", [*INTS, 2**64 - 1])
def test_int_bytes_is_msgpack_s_smallest_form(v: int) -> None:
    assert int_bytes(v) == msgpack.packb(v)


@pytest.mark.parametrize("v", [-1, 2**64])
def test_int_bytes_refuses_what_is_not_unsigned_64_bit(v: int) -> None:
    with pytest.raises(ValueError, match="unsigned"):
        int_bytes(v)


def _check(reader: SampleReader, data: bytes, session: int, seq: int, r: int) -> bool:
    """``True`` if the reader accepted ``data``; fails if it accepted what decode_sample would not."""
    got = reader.read(data, seq)
    if got is None:
        return False
    ws = decode_sample(data, design_id=DID, n_outputs=r)  # raises if the reader was wrong
    t, y, reason, output = got
    assert (ws.session, ws.event.seq, ws.event.t, ws.event.reason, ws.event.output) == (session, seq, t, reason, output)
    assert ws.event.y.tolist() == list(y)
    return True


@pytest.mark.parametrize("r", [1, 2, 15])
def test_every_canonical_valid_sample_is_read_with_decode_sample_s_values(r: int) -> None:
    rng = np.random.default_rng(r)
    for session in SESSIONS:
        reader = SampleReader(DID, session, r)
        for seq in INTS:
            y = rng.uniform(0.0, 10.0, r)
            y[0] = 0.0 if seq % 2 else MAX_MAGNITUDE  # both ends of the valid range
            for reason in sorted(REASON_NAMES):
                for output in (-1, r - 1):
                    data = encode_sample(DID, session, Event(seq, float(rng.uniform(0, 1e4)), y, reason, output))
                    assert _check(reader, data, session, seq, r)
                    # Another session's or another sequence number's sample is not this one.
                    assert reader.read(data, seq + 1) is None
                    assert SampleReader(DID, session + 1, r).read(data, seq) is None


def test_mutated_samples_are_read_only_if_decode_sample_agrees() -> None:
    rng = np.random.default_rng(3)
    r, session = 2, 2**31 + 7
    reader = SampleReader(DID, session, r)
    accepted = refused = 0
    for k in range(6000):
        seq = INTS[k % len(INTS)]
        reason, output = int(rng.integers(0, 4)), int(rng.integers(-1, r))
        ev = Event(seq, float(rng.uniform(0, 50)), rng.uniform(0, 3, r), reason, output)
        b = bytearray(encode_sample(DID, session, ev))
        for _ in range(int(rng.integers(1, 3))):
            b[int(rng.integers(0, len(b)))] = int(rng.integers(0, 256))
        if _check(reader, bytes(b), session, seq, r):
            accepted += 1
        else:
            refused += 1
    assert accepted > 0 and refused > 0  # the mutations hit both values and structure


@pytest.mark.parametrize(
    "y, t",
    [([math.nan, 1.0], 1.0), ([1.0, math.nan], 1.0), ([1.0, math.inf], 1.0), ([1.0, -0.5], 1.0),
     ([1.0, 2e100], 1.0), ([1.0, 1.0], math.inf), ([1.0, 1.0], math.nan), ([1.0, 1.0], -1.0)],
)  # fmt: skip
def test_values_decode_sample_refuses_are_refused(y: list[float], t: float) -> None:
    """Written with msgpack directly: the encoder would not produce them."""
    session, seq = 77_777, 12
    data = msgpack.packb([1, bytes.fromhex(DID), session, seq, t, y, 0, -1], use_bin_type=True)
    with pytest.raises(WireError):
        decode_sample(data, design_id=DID, n_outputs=2)
    assert SampleReader(DID, session, 2).read(data, seq) is None


def test_a_sequence_number_beyond_decode_sample_s_range_is_refused() -> None:
    """A gap given up at the top of the range asks for seq 2**63 next, which msgpack can write."""
    session, seq = 77_777, 2**63
    data = msgpack.packb([1, bytes.fromhex(DID), session, seq, 1.0, [0.5], 0, -1], use_bin_type=True)
    with pytest.raises(WireError):
        decode_sample(data, design_id=DID, n_outputs=1)
    assert SampleReader(DID, session, 1).read(data, seq) is None


def test_other_encodings_of_a_valid_sample_take_the_full_path() -> None:
    """float32 values, a non-canonical integer form and trailing bytes are not the canonical layout."""
    session, seq = 77_777, 12
    reader = SampleReader(DID, session, 1)
    as_f32 = msgpack.packb([1, bytes.fromhex(DID), session, seq, 1.0, [0.5], 0, -1], use_single_float=True)
    assert decode_sample(as_f32, design_id=DID, n_outputs=1).event.t == 1.0
    assert reader.read(as_f32, seq) is None
    canonical = encode_sample(DID, session, Event(seq, 1.0, np.array([0.5]), 0))
    assert reader.read(canonical + b"\x00", seq) is None
    assert reader.read(canonical[:-1], seq) is None


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=30, max_size=60))
def test_random_bytes_are_never_read_unless_decode_sample_agrees(data: bytes) -> None:
    reader = SampleReader(DID, 77_777, 1)
    for seq in (0, 12):
        _check(reader, data, 77_777, seq, 1)


@pytest.mark.parametrize("n", [1, 3, 15])
def test_estimate_writer_is_byte_identical_to_encode_estimate(n: int) -> None:
    rng = np.random.default_rng(n)
    for session in SESSIONS:
        writer = EstimateWriter(DID, session, n)
        for seq in INTS:
            up, lo = rng.uniform(0, 5, n), rng.uniform(0, 1, n)
            up[0], lo[0] = 1e300, 0.0
            mid = 0.5 * (up + lo)
            t = float(rng.uniform(0, 1e5))
            for status in EstimateStatus:
                want = encode_estimate(DID, EstimateMessage(session, seq, t, status, up, lo, mid))
                assert writer.write(seq, t, status, up.tolist(), lo.tolist(), mid.tolist()) == want


def test_layouts_beyond_a_fixarray_are_refused() -> None:
    with pytest.raises(ValueError, match=r"1\.\.15 outputs"):
        SampleReader(DID, 1, 16)
    with pytest.raises(ValueError, match=r"1\.\.15 states"):
        EstimateWriter(DID, 1, 16)
