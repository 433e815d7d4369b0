"""Cost of the wire codec per message, each form built from ``etpo.shared.wire``'s field tables.

Measured in one process on the latency benchmark's sample stream (``etpo bench latency`` reports
it): the checked decoder (:func:`~etpo.shared.wire.decode_sample`), the one-message encoder
(:func:`~etpo.shared.wire.encode_estimate`), the batch decoder and encoder
(:class:`~etpo.shared.wire.SampleBatchDecoder`, :class:`~etpo.shared.wire.EstimateBatchEncoder`)
on batches of :data:`BATCH` messages, per message, and their batches of one (``decode_one``,
``encode_one``: the lone sample's path).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from etpo.shared.design_file import Design
from etpo.shared.wire import (
    EstimateBatchEncoder,
    EstimateMessage,
    EstimateStatus,
    SampleBatchDecoder,
    decode_sample,
    encode_estimate,
)

__all__ = ["BATCH", "codec_costs_us"]

#: Messages per call of the batch codec.
BATCH = 4096


def _per_message_us(fn: Callable[[], Any], count: int, repeat: int = 3) -> float:
    """Best of ``repeat`` timings of ``fn`` (which handles ``count`` messages), per message."""
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return 1e6 * best / count


def codec_costs_us(design: Design, session: int, payloads: list[bytes]) -> dict[str, float]:
    """Per-message cost [us] of each decoder and encoder on ``payloads`` (samples of ``session``)."""
    did, r, n = design.design_id, design.system.r, design.system.n
    batch = (payloads * (BATCH // len(payloads) + 1))[:BATCH]
    dec, enc = SampleBatchDecoder(did, r), EstimateBatchEncoder(did, n)
    rng = np.random.default_rng(0)
    up, lo = rng.uniform(0, 1, (BATCH, n)), rng.uniform(0, 1, (BATCH, n))
    seq, t = np.arange(BATCH), np.linspace(0.0, 100.0, BATCH)
    status = np.full(BATCH, int(EstimateStatus.GUARANTEED))
    sessions = np.full(BATCH, session)
    mid = 0.5 * (up + lo)
    rows = [(k, float(t[k]), [*up[k].tolist(), *lo[k].tolist()]) for k in range(BATCH)]
    msgs = [
        EstimateMessage(session, k, float(t[k]), EstimateStatus.GUARANTEED, up[k], lo[k], mid[k]) for k in range(BATCH)
    ]
    return {
        "decode_checked": _per_message_us(lambda: [decode_sample(p, design_id=did, n_outputs=r) for p in batch], BATCH),
        "decode_fast": _per_message_us(lambda: [dec.decode_one(p) for p in batch], BATCH),
        "decode_batch": _per_message_us(lambda: dec.decode(batch), BATCH),
        "encode_one": _per_message_us(lambda: [encode_estimate(did, m) for m in msgs], BATCH),
        "encode_batch": _per_message_us(lambda: enc.encode(sessions, seq, t, status, up, lo), BATCH),
        "encode_fast": _per_message_us(lambda: [enc.encode_one(session, k, tk, 5, zk) for k, tk, zk in rows], BATCH),
        "sample_bytes": float(np.mean([len(p) for p in payloads])),
    }
