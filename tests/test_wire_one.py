"""The batch codec's batches of one (``SampleBatchDecoder.decode_one``, ``EstimateBatchEncoder.encode_one``:
the lone sample's path) agree with the wire format's reference functions.

``decode_one`` may only accept what :func:`decode_sample` accepts, with the same values, and must
accept every valid sample (any encoding msgpack reads, any session); ``encode_one`` must write
exactly the bytes of :func:`encode_estimate`.
"""

from __future__ import annotations

import random

import msgpack
import numpy as np
import pytest
from fuzzing import mutations, sample_fields

from etpo.shared.event_law import REASON_NAMES, Event
from etpo.shared.wire import (
    MAX_MAGNITUDE,
    PROTOCOL_VERSION,
    EstimateBatchEncoder,
    EstimateMessage,
    EstimateStatus,
    SampleBatchDecoder,
    WireError,
    decode_sample,
    encode_estimate,
    encode_sample,
)

DID = "0123456789abcdef"
INTS = [0, 1, 127, 128, 255, 256, 65_535, 65_536, 2**32 - 1, 2**32, 2**63 - 1]


def _agrees(dec: SampleBatchDecoder, data: bytes) -> bool:
    """``decode_one`` of ``data``; fails if it accepted what decode_sample refuses, or with other
    values. Returns whether it accepted."""
    f = dec.decode_one(data)
    if f is None:
        return False
    ws = decode_sample(data, design_id=DID, n_outputs=dec.r, n_inputs=dec.m)  # raises if decode_one was wrong
    assert f[2:5] == [ws.session, ws.event.seq, ws.event.t]
    assert f[5] == ws.event.y.tolist() and all(type(v) is float for v in f[5])
    assert (f[6], f[7]) == (ws.event.reason, ws.event.output)
    assert f[8] == ([] if ws.event.u is None else ws.event.u.tolist())
    return True


@pytest.mark.parametrize("r", [1, 3])
def test_every_valid_sample_is_decoded_with_decode_sample_s_values(r: int) -> None:
    rng = np.random.default_rng(r)
    dec = SampleBatchDecoder(DID, r)
    for session in (0, 1, 65_535, 65_536, 2**32 - 1):  # any session, unlike the batch layout
        for seq in INTS:
            y = rng.uniform(0.0, 10.0, r)
            y[0] = 0.0 if seq % 2 else MAX_MAGNITUDE
            for reason in sorted(REASON_NAMES):
                data = encode_sample(DID, session, Event(seq, float(rng.uniform(0, 1e4)), y, reason, r - 1))
                assert _agrees(dec, data)


def test_mutated_samples_are_decoded_only_if_decode_sample_agrees() -> None:
    rng = random.Random(14)
    did = bytes.fromhex(DID)
    fields = [sample_fields(did, 2**31 + k, k * 37, 0.25 * k, [0.5 + k]) for k in range(8)]
    base = [msgpack.packb(f, use_bin_type=True) for f in fields]
    dec = SampleBatchDecoder(DID, 1)
    accepted = refused = 0
    for data in mutations(rng, base, fields, 6000):
        if _agrees(dec, data):
            accepted += 1
            continue
        refused += 1
        try:  # refused here: decode_sample refuses it too, or it is a valid sample in another form
            decode_sample(data, design_id=DID, n_outputs=1)
        except WireError:
            continue
    assert accepted > 100 and refused > 1000  # the fuzzer reached both sides


@pytest.mark.parametrize(
    "fields",
    [
        [PROTOCOL_VERSION, bytes.fromhex(DID), 7, 3, -1.0, [1.0], 1, 0, [], b""],  # negative time
        [PROTOCOL_VERSION, bytes.fromhex(DID), 7, 3, 1.0, [float("nan")], 1, 0, [], b""],  # NaN output
        [PROTOCOL_VERSION, bytes.fromhex(DID), 7, 3, 1.0, [2 * MAX_MAGNITUDE], 1, 0, [], b""],  # output out of range
        [PROTOCOL_VERSION, bytes.fromhex(DID), 7, 3, 1.0, [1.0], 99, 0, [], b""],  # unknown reason
        [PROTOCOL_VERSION, bytes.fromhex(DID), 7, 3, 1.0, [1.0], 1, 1, [], b""],  # output index outside the design
        [1, bytes.fromhex(DID), 7, 3, 1.0, [1.0], 1, 0, []],  # version 1 (before the input field)
        [1, bytes.fromhex(DID), 7, 3, 1.0, [1.0], 1, 0],  # a version 1 sample as it was
        [2, bytes.fromhex(DID), 7, 3, 1.0, [1.0], 1, 0, []],  # a version 2 sample as it was (no mac)
        [2, bytes.fromhex(DID), 7, 3, 1.0, [1.0], 1, 0, [], b""],  # version 2 with a v3 field count
        [PROTOCOL_VERSION, bytes.fromhex(DID), 7, 3, 1.0, [1.0], 1, 0, [], b"x" * 15],  # a mac of 15 bytes
        [PROTOCOL_VERSION, bytes.fromhex(DID), 7, 3, 1.0, [1.0], 1, 0, [], "mac"],  # a mac that is a string
        [True, bytes.fromhex(DID), 7, 3, 1.0, [1.0], 1, 0, []],  # a boolean version
        [PROTOCOL_VERSION, bytes.fromhex(DID), 7, 3, 1.0, [1.0], 1, 0, b""],  # no input field
        [PROTOCOL_VERSION, bytes.fromhex(DID), 7, 3, 1.0, [1.0], 1, 0, [-1.0], b""],  # a negative input
        [PROTOCOL_VERSION, bytes.fromhex(DID), 7, 3, 1.0, [1.0], 1, 0, [1.0] * 16, b""],  # too many inputs
        [PROTOCOL_VERSION, bytes.fromhex("fedcba9876543210"), 7, 3, 1.0, [1.0], 1, 0, [], b""],  # another design
        [PROTOCOL_VERSION, bytes.fromhex(DID), 7, 3, 1, [1.0], 1, 0, [], b""],  # an integer time
        [PROTOCOL_VERSION, bytes.fromhex(DID), 7, 3, 1.0, [1.0, 2.0], 1, 0, [], b""],  # two outputs for one
    ],
)
def test_samples_decode_sample_refuses_are_refused(fields: list) -> None:
    data = msgpack.packb(fields, use_bin_type=True)
    with pytest.raises(WireError):
        decode_sample(data, design_id=DID, n_outputs=1)
    assert SampleBatchDecoder(DID, 1).decode_one(data) is None


def test_an_oversized_sample_is_not_unpacked() -> None:
    data = msgpack.packb(sample_fields(bytes.fromhex(DID), 7, 3, 1.0, [1.0]), use_bin_type=True) + bytes(500)
    assert SampleBatchDecoder(DID, 1).decode_one(data) is None


@pytest.mark.parametrize("n", [1, 3, 15])
def test_estimate_batch_of_one_is_byte_identical_to_encode_estimate(n: int) -> None:
    rng = np.random.default_rng(n)
    enc = EstimateBatchEncoder(DID, n)
    for session in (0, 200, 70_000, 2**32 - 1):
        for seq in INTS:
            up, lo = rng.uniform(0, 5, n), rng.uniform(0, 1, n)
            t = float(rng.uniform(0, 1e3))
            for status in EstimateStatus:
                msg = EstimateMessage(session, seq, t, status, up, lo, 0.5 * (up + lo))
                assert enc.encode_one(session, seq, t, status, [*up.tolist(), *lo.tolist()]) == encode_estimate(
                    DID, msg
                )


def test_decode_one_takes_the_input_only_as_decode_sample_does() -> None:
    rng = np.random.default_rng(15)
    with_m, any_m = SampleBatchDecoder(DID, 1, n_inputs=2), SampleBatchDecoder(DID, 1)
    for k in range(200):
        u = None if k % 3 == 0 else rng.uniform(0.0, 4.0, 1 + k % 3)  # lengths 0, 2 and 1
        data = encode_sample(DID, 2**31 + k, Event(k, 0.5 * k, rng.uniform(0, 2, 1), 6, -1, u))
        # decode_sample with n_inputs=2 refuses u of length 1; decode_one must then refuse it too.
        assert _agrees(with_m, data) == (u is None or len(u) == 2)
        assert _agrees(any_m, data)
