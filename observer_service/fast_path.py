"""A batched fast path for the observer service: vectorised decoding, propagation and encoding.

The service handles one payload at a time; about 180 us of Python per sample (measured by
``etpo bench throughput``/``latency``): ``decode_sample`` ~22 us, ``BracketObserver.apply`` ~90 us
(two ``AffineFlow.propagate`` calls and a modal evaluation of ``Phi(s), Gamma(s)`` for every new step
``s``), ``estimate`` ~35 us, ``encode_estimate`` ~12 us, status bookkeeping ~20 us. Here the samples
that arrive together are handled together:

1. :class:`SampleBatchDecoder` reads the canonical msgpack layout of a sample
   (:func:`shared.wire.encode_sample`: fixed offsets for each length) with one ``numpy.frombuffer``
   per length and validates every field with array comparisons. It accepts a payload only if
   :func:`~shared.wire.decode_sample` accepts it with the same values; anything else (another
   encoding, a malformed message) goes to the service's own path, which decides and counts it.
2. A sample is *hot* when it is the next sequence number of the plant's current session, in
   time order, with no gap, no grid point due before it, no status change it could cause (see
   :meth:`BatchedObserverService._flush`), and the known input is constant. Hot samples of every
   plant are propagated at once by :func:`propagate_runs`; the others go through
   :meth:`ObserverService._handle` in arrival order, after the hot ones of the same plant.
3. :class:`EstimateBatchEncoder` writes the estimate messages of all hot samples with one
   structured array, byte-identical to :func:`~shared.wire.encode_estimate`.

Propagation. Between samples both observers of a plant follow ``z' = F z + g`` with
``F = A - L C`` and a forcing ``g`` held since the previous sample, so for the ``k``-th hot sample

.. math::

    z_k = \\Phi(s_k) z_{k-1} + \\Gamma(s_k) g_{k-1}, \\qquad s_k = t_k - t_{k-1},

with ``Phi, Gamma`` from the modal form ``F = V diag(lambda) V^{-1}`` that
:class:`~shared.propagation.AffineFlow` validated against ``expm`` to 1e-12. All ``Phi(s_k),
Gamma(s_k)`` are evaluated in one vectorised expression; the recurrence, an affine map per step,
is composed by a parallel prefix scan (``log2`` of the batch size in vectorised matrix products),
restarted at each plant's first sample by a zero transition. The result equals the service's
sequential propagation up to round-off (tested to 1e-12 relative): the order of floating-point
operations differs, so estimates may differ from the service's in the last bits.
"""

from __future__ import annotations

import queue
import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh
from zenoh import ext

from observer_service.service import ObserverService, log
from observer_service.state import _UNCERTIFIED_REASONS, PlantState
from shared.design_file import Design
from shared.event_law import REASON_NAMES, drive_values
from shared.keys import PlantKeys
from shared.propagation import AffineFlow
from shared.shutdown import StopFlag
from shared.telemetry import NullTelemetry, Telemetry
from shared.wire import PROTOCOL_VERSION, design_id_bytes

__all__ = [
    "BatchedObserverService",
    "DecodedBatch",
    "EstimateBatchEncoder",
    "SampleBatchDecoder",
    "propagate_runs",
]

_SAMPLE, _STATUS, _ALIVE, _MISS = range(4)  # queue item kinds of ObserverService
_TICK = 0.02
#: Samples decoded and propagated together at most (bounds the latency a batch adds).
MAX_BATCH = 4096
_SEQ_MAX = 2**63 - 1
_VALID_REASONS = np.array(sorted(REASON_NAMES), dtype=np.int64)

# msgpack markers of the canonical encoding (msgpack-python, use_bin_type=True).
_BIN8, _FLOAT64, _UINT8, _UINT16, _UINT32, _UINT64 = 0xC4, 0xCB, 0xCC, 0xCD, 0xCE, 0xCF
#: Bytes after the marker of a sequence number, per extra length of the payload over the fixint form.
_SEQ_FORMS: dict[int, tuple[int | None, str]] = {0: (None, "u1"), 1: (_UINT8, "u1"), 2: (_UINT16, ">u2"),
                                                 4: (_UINT32, ">u4"), 8: (_UINT64, ">u8")}  # fmt: skip


def _seq_fields(extra: int) -> list[tuple[str, str]]:
    marker, value = _SEQ_FORMS[extra]
    return ([("seq_marker", "u1")] if marker is not None else []) + [("seq", value)]


@dataclass
class DecodedBatch:
    """Fields of a batch of sample payloads; ``ok[i]`` says whether payload ``i`` was decoded here."""

    ok: np.ndarray
    session: np.ndarray
    seq: np.ndarray
    t: np.ndarray
    y: np.ndarray
    reason: np.ndarray
    output: np.ndarray


class SampleBatchDecoder:
    """Decode many sample payloads of one design at once (the canonical encoding only).

    Parameters
    ----------
    design_id : str
    n_outputs : int
        ``r``, at most 15 (a msgpack fixarray).
    """

    def __init__(self, design_id: str, n_outputs: int) -> None:
        self.design = design_id_bytes(design_id)
        self.r = int(n_outputs)
        self._dtypes: dict[int, tuple[int, np.dtype]] = {}
        if self.r > 15:
            return  # y would need an array16 header: every payload takes the service's path
        base = 30 + 9 * self.r - 1  # the fixint form without the seq byte
        for extra in _SEQ_FORMS:
            fields: list[Any] = [("head", "u1", (4,)), ("design", "u1", (8,)), ("session_marker", "u1")]
            fields += [("session", ">u4"), *_seq_fields(extra), ("t_marker", "u1"), ("t", ">f8"), ("y_head", "u1")]
            fields += [("y", [("marker", "u1"), ("value", ">f8")], (self.r,)), ("reason", "u1"), ("output", "u1")]
            dt = np.dtype(fields)
            self._dtypes[dt.itemsize] = (extra, dt)
            assert dt.itemsize == base + 1 + extra, (dt.itemsize, base, extra)

    def decode(self, payloads: Sequence[bytes]) -> DecodedBatch:
        m, r = len(payloads), self.r
        out = DecodedBatch(
            np.zeros(m, bool), np.zeros(m, np.int64), np.zeros(m, np.int64), np.zeros(m),
            np.zeros((m, r)), np.zeros(m, np.int64), np.zeros(m, np.int64),
        )  # fmt: skip
        groups: defaultdict[int, list[int]] = defaultdict(list)
        for i, p in enumerate(payloads):
            if len(p) in self._dtypes:
                groups[len(p)].append(i)
        head = np.array([0x98, PROTOCOL_VERSION, _BIN8, 8], dtype=np.uint8)
        design = np.frombuffer(self.design, dtype=np.uint8)
        for length, idx in groups.items():
            extra, dt = self._dtypes[length]
            a = np.frombuffer(b"".join(payloads[i] for i in idx), dtype=dt)
            seq = a["seq"].astype(np.uint64)
            ok = np.all(a["head"] == head, axis=1) & np.all(a["design"] == design, axis=1)
            ok &= a["session_marker"] == _UINT32
            ok &= (a["t_marker"] == _FLOAT64) & (a["y_head"] == 0x90 | r)
            ok &= np.all(a["y"]["marker"] == _FLOAT64, axis=1)
            marker, _ = _SEQ_FORMS[extra]
            if marker is None:
                ok &= seq < 0x80
            else:
                ok &= a["seq_marker"] == marker
                # Only the smallest form is canonical (msgpack packs 200 as uint8, not uint16).
                lower = {1: 0x80, 2: 0x100, 4: 0x10000, 8: 0x100000000}[extra]
                ok &= (seq >= lower) & (seq <= _SEQ_MAX)
            t = a["t"].astype(float)
            y = a["y"]["value"].astype(float)
            ok &= np.isfinite(t) & (t >= 0) & np.all(np.isfinite(y) & (y >= 0), axis=1)
            reason = a["reason"].astype(np.int64)
            ok &= np.isin(reason, _VALID_REASONS)
            output = a["output"].astype(np.int64)
            output = np.where(output == 0xFF, -1, output)  # negative fixint -1
            ok &= output < r
            ii = np.asarray(idx)
            out.ok[ii] = ok
            out.session[ii] = a["session"]
            out.seq[ii] = seq.astype(np.int64)
            out.t[ii] = t
            out.y[ii] = y
            out.reason[ii] = reason
            out.output[ii] = output
        return out


class EstimateBatchEncoder:
    """Estimate messages of many samples at once, byte-identical to :func:`shared.wire.encode_estimate`.

    Parameters
    ----------
    design_id : str
    n_states : int
        ``n``, at most 15.
    """

    def __init__(self, design_id: str, n_states: int) -> None:
        self.design = design_id_bytes(design_id)
        self.n = int(n_states)
        vec = [("marker", "u1"), ("value", ">f8")]
        self._dtypes: dict[int, np.dtype] = {}
        for extra in _SEQ_FORMS:
            fields: list[Any] = [("head", "u1", (4,)), ("design", "u1", (8,)), ("session_marker", "u1")]
            fields += [("session", ">u4"), *_seq_fields(extra), ("t_marker", "u1"), ("t", ">f8"), ("status", "u1")]
            for name in ("upper", "lower", "mid"):
                fields += [(f"{name}_head", "u1"), (name, vec, (self.n,))]
            self._dtypes[extra] = np.dtype(fields)

    @staticmethod
    def seq_form(seq: int) -> int:
        """Extra bytes of ``seq`` over a positive fixint in msgpack's smallest encoding."""
        return 0 if seq < 0x80 else 1 if seq < 0x100 else 2 if seq < 0x10000 else 4 if seq < 0x100000000 else 8

    def encode(
        self, session: int, seq: np.ndarray, t: np.ndarray, status: int, upper: np.ndarray, lower: np.ndarray
    ) -> list[bytes]:
        """One message per row; ``session`` must be a uint32 needing 4 bytes (``>= 2**16``)."""
        mid = 0.5 * (upper + lower)
        forms = np.array([self.seq_form(int(s)) for s in (seq[0], seq[-1])])
        out: list[bytes] = [b""] * len(seq)
        if forms[0] == forms[1]:
            groups = {int(forms[0]): np.arange(len(seq))}
        else:
            f = np.array([self.seq_form(int(s)) for s in seq])
            groups = {int(k): np.flatnonzero(f == k) for k in np.unique(f)}
        for extra, idx in groups.items():
            dt = self._dtypes[extra]
            a = np.zeros(len(idx), dtype=dt)
            a["head"] = (0x99, PROTOCOL_VERSION, _BIN8, 8)
            a["design"] = np.frombuffer(self.design, dtype=np.uint8)
            a["session_marker"] = _UINT32
            a["session"] = session
            marker, _ = _SEQ_FORMS[extra]
            if marker is not None:
                a["seq_marker"] = marker
            a["seq"] = seq[idx]
            a["t_marker"] = _FLOAT64
            a["t"] = t[idx]
            a["status"] = status
            for name, v in (("upper", upper), ("lower", lower), ("mid", mid)):
                a[f"{name}_head"] = 0x90 | self.n
                a[name]["marker"] = _FLOAT64
                a[name]["value"] = v[idx]
            blob = a.tobytes()
            size = dt.itemsize
            for j, i in enumerate(idx):
                out[i] = blob[j * size : (j + 1) * size]
        return out


def _modal_matrices(lam: np.ndarray, V: np.ndarray, Vinv: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``Phi(s_k), Gamma(s_k)`` for every ``s_k`` (the formula of ``shared.propagation._modal_eval``)."""
    ls = lam[None, :] * s[:, None]
    small = np.abs(lam) < 1e-12
    phi = np.where(small[None, :], s[:, None], np.expm1(ls) / np.where(small, 1.0, lam)[None, :])
    Phi = np.einsum("ij,kj,jl->kil", V, np.exp(ls), Vinv).real
    Gamma = np.einsum("ij,kj,jl->kil", V, phi, Vinv).real
    zero = s == 0  # the service copies the state for an empty step
    Phi[zero] = np.eye(V.shape[0])
    Gamma[zero] = 0.0
    return Phi, Gamma


def propagate_runs(
    modal: tuple[np.ndarray, np.ndarray, np.ndarray],
    z0: np.ndarray,
    g0: np.ndarray,
    starts: np.ndarray,
    steps: np.ndarray,
    forcing: np.ndarray,
) -> np.ndarray:
    """States after each sample of several runs of ``z' = F z + g`` with piecewise-constant ``g``.

    Parameters
    ----------
    modal : (lambda, V, V^{-1})
        Modal form of ``F`` (``AffineFlow._modal``).
    z0, g0 : (P, n, c) ndarray
        State and forcing of each run before its first sample (``c`` columns propagate together:
        the upper and the lower observer).
    starts : (P,) int ndarray
        Index of each run's first sample in the flat arrays below; runs are contiguous, in order.
    steps : (M,) ndarray
        ``s_k = t_k - t_{k-1}`` of each sample (``t_{-1}`` is the run's current time).
    forcing : (M, n, c) ndarray
        The forcing held *after* each sample (used from the next sample on).

    Returns
    -------
    (M, n, c) ndarray
        ``z_k`` for every sample.
    """
    lam, V, Vinv = modal
    Phi, Gamma = _modal_matrices(lam, V, Vinv, steps)
    M = len(steps)
    prev_g = np.empty_like(forcing)
    prev_g[1:] = forcing[:-1]
    prev_g[starts] = g0
    c = Gamma @ prev_g
    A = Phi.copy()
    c[starts] += Phi[starts] @ z0
    A[starts] = 0.0  # a run's first sample does not depend on the previous run's states
    d = 1
    while d < M:
        # Inclusive scan of the affine maps x -> A_k x + c_k (Hillis-Steele doubling).
        c[d:] = A[d:] @ c[:-d] + c[d:]
        A[d:] = A[d:] @ A[:-d]
        d *= 2
    return c


@dataclass
class _Run:
    """Hot samples of one plant in the current batch, and the plant's state they continue."""

    state: PlantState
    session: int
    next_seq: int
    last_t: float
    grid_next: float
    items: list[int] = field(default_factory=list)


class BatchedObserverService(ObserverService):
    """:class:`~observer_service.service.ObserverService` with the batched fast path.

    Same constructor, flags, subscriptions, messages and summary. Samples drained from the queue
    together are handled by :meth:`_flush`; every other item first flushes the samples before it,
    then goes through the service's own :meth:`_handle`. The fast path is off (the class behaves
    exactly like its base) when telemetry is enabled (the dashboard wants every message), when the
    known input is not constant, or when ``A - L C`` has no validated modal form.
    """

    def __init__(
        self,
        session: zenoh.Session,
        design: Design,
        keys: Any,
        *,
        publish_rate: float,
        gap_timeout: float,
        telemetry: Telemetry | NullTelemetry,
        stop: StopFlag,
        until_end: bool = False,
    ) -> None:
        super().__init__(
            session, design, keys, publish_rate=publish_rate, gap_timeout=gap_timeout, telemetry=telemetry,
            stop=stop, until_end=until_end,
        )  # fmt: skip
        sysm = design.system
        modal = AffineFlow(sysm.dense_A() - design.L @ sysm.C)._modal
        constant_input = len(design.scenario.input.times) == 1
        self.fast = isinstance(telemetry, NullTelemetry) and constant_input and modal is not None
        self._modal = modal
        self._decoder = SampleBatchDecoder(design.design_id, sysm.r)
        self._encoder = EstimateBatchEncoder(design.design_id, sysm.n)
        bu = sysm.B @ design.scenario.input.at(0.0) if sysm.B.shape[1] else np.zeros(sysm.n)
        self._bu = bu
        self._pending: list[tuple[int, str, Any, float]] = []
        self.fast_samples = 0
        self.slow_samples = 0

    # -- batching ---------------------------------------------------------------------------
    def _handle(self, item: tuple[int, str, Any, float]) -> None:
        if self.fast and item[0] == _SAMPLE:
            self._pending.append(item)
            if len(self._pending) >= MAX_BATCH:
                self._flush()
            return
        self._flush()
        super()._handle(item)

    def _hot_run(self, key: str) -> _Run | None:
        """The plant's state if its next samples may take the fast path, else None."""
        state = self._plant(key, create=False)
        if state is None:
            return None
        s = state._s
        if (
            s is None
            or s.id < 0x10000  # a session id msgpack would not write as uint32: not byte-identical here
            or s.finalized
            or s.end is not None
            or s.stream.gap_open
            or s.stream.pending
            or s.observer.samples_applied == 0
            or state._last_status != state.status
        ):
            return None
        grid_next = np.inf if state.grid_step is None else s.next_grid * state.grid_step
        if state.grid_step is not None and (s.next_grid - 1) * state.grid_step > s.observer.t:
            return None
        return _Run(state, s.id, s.stream.next_seq, max(s.stream.last_t, s.observer.t), grid_next)

    def _flush(self) -> None:
        """Handle the pending samples: hot ones of every plant together, the rest one by one."""
        items, self._pending = self._pending, []
        if not items:
            return
        dec = self._decoder.decode([it[2] for it in items])
        runs: dict[str, _Run | None] = {}
        slow: list[int] = []
        for i, (_, key, _, _) in enumerate(items):
            run = runs[key] if key in runs else runs.setdefault(key, self._hot_run(key))
            t = float(dec.t[i])
            hot = (
                run is not None
                and dec.ok[i]
                and dec.session[i] == run.session
                and dec.seq[i] == run.next_seq
                and run.last_t <= t <= run.grid_next
                and not (int(dec.reason[i]) in _UNCERTIFIED_REASONS
                         and REASON_NAMES[int(dec.reason[i])] not in run.state._s.uncertified)  # type: ignore[union-attr]
            )  # fmt: skip
            if not hot:
                # This sample and every later one of the plant keep their order on the slow path.
                runs[key] = None
                slow.append(i)
                continue
            run.items.append(i)  # type: ignore[union-attr]
            run.next_seq += 1  # type: ignore[union-attr]
            run.last_t = t  # type: ignore[union-attr]
        hot_runs = [r for r in runs.values() if r is not None and r.items]
        if hot_runs:
            self._apply_hot(hot_runs, dec)
        for i in slow:
            self.slow_samples += 1
            super()._handle(items[i])

    def _apply_hot(self, runs: list[_Run], dec: DecodedBatch) -> None:
        law = self.design.law
        L = self.design.L
        n = self.design.system.n
        order = np.concatenate([np.asarray(r.items) for r in runs])
        lengths = np.array([len(r.items) for r in runs])
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        t = dec.t[order]
        Y = dec.y[order]
        prev_t = np.empty_like(t)
        prev_t[1:] = t[:-1]
        prev_t[starts] = [r.state._s.observer.t for r in runs]  # type: ignore[union-attr]
        up, lo = drive_values(law, Y)
        # Forcing after each sample, columns (upper, lower): B u + L y_drive.
        forcing = np.stack([up @ L.T, lo @ L.T], axis=2) + self._bu[None, :, None]
        z0 = np.empty((len(runs), n, 2))
        g0 = np.empty((len(runs), n, 2))
        for j, r in enumerate(runs):
            obs = r.state._s.observer  # type: ignore[union-attr]
            z0[j, :, 0], z0[j, :, 1] = obs._z[:n], obs._z[n:]
            g0[j, :, 0], g0[j, :, 1] = obs._forcing(obs.t)
        Z = propagate_runs(self._modal, z0, g0, starts, t - prev_t, forcing)  # type: ignore[arg-type]
        seq = dec.seq[order]
        for j, r in enumerate(runs):
            a, b = starts[j], starts[j] + lengths[j]
            st, s = r.state, r.state._s
            obs = s.observer  # type: ignore[union-attr]
            k = b - a
            last = b - 1
            obs._z = np.concatenate([Z[last, :, 0], Z[last, :, 1]])
            obs.t = float(t[last])
            obs.y_held = Y[last].copy()
            obs._drive_up, obs._drive_lo = up[last].copy(), lo[last].copy()
            obs.samples_applied += k
            s.stream.next_seq += k  # type: ignore[union-attr]
            s.stream.last_t = float(t[last])  # type: ignore[union-attr]
            s.applied_seq = int(seq[last])  # type: ignore[union-attr]
            st.counts["accepted"] += k
            st.estimates_published += k
            messages = self._encoder.encode(
                s.id,
                seq[a:b],
                t[a:b],
                int(st._last_status),
                Z[a:b, :, 0],
                Z[a:b, :, 1],  # type: ignore[union-attr, arg-type]
            )
            pub = self._estimate_publisher(st)
            for m in messages:
                pub.put(m)
            self.fast_samples += k

    def _estimate_publisher(self, state: PlantState) -> zenoh.Publisher:
        pub = self._publishers.get(state.plant_id)
        if pub is None:
            pub = self.session.declare_publisher(
                PlantKeys.for_plant(state.plant_id).estimate,
                congestion_control=zenoh.CongestionControl.DROP,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._publishers[state.plant_id] = pub
        return pub

    # -- main loop --------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        """:meth:`ObserverService.run` with one change: the queue is drained in batches and flushed
        before the timers run (marked below); subscriptions and shutdown are the same."""
        if not self.fast:
            return super().run()
        k = self.keys
        self._started = time.monotonic()
        history = ext.HistoryConfig(detect_late_publishers=True)
        samples = ext.declare_advanced_subscriber(
            self.session, k.samples, self._on_sample, history=history, recovery=ext.RecoveryConfig(heartbeat=True)
        )
        misses = samples.sample_miss_listener(self._on_miss)
        status = ext.declare_advanced_subscriber(
            self.session, k.status, self._on_status, history=ext.HistoryConfig(detect_late_publishers=True)
        )
        alive = self.session.liveliness().declare_subscriber(k.alive, self._on_alive, history=True)
        log.info(
            "following %s (design %s), estimates on %s, %g grid estimates per plant second (batched fast path)",
            k.samples,
            self.design.design_id,
            k.estimate,
            self.publish_rate,
        )
        try:
            while not self.stop.is_set():
                try:
                    item = self._queue.get(timeout=_TICK)
                except queue.Empty:
                    item = None
                # Changed: drain what is queued (up to MAX_BATCH), then flush the batch.
                handled = 0
                while item is not None:
                    self._handle(item)
                    handled += 1
                    if handled >= MAX_BATCH:
                        break
                    try:
                        item = self._queue.get_nowait()
                    except queue.Empty:
                        item = None
                self._flush()
                now = time.time()
                for state in self.plants.values():
                    self._publish(state, state.tick(now))
                if self.until_end and self._done():
                    break
        finally:
            misses.undeclare()
            samples.undeclare()
            status.undeclare()
            alive.undeclare()
            for pub in self._publishers.values():
                pub.undeclare()
        out = self.summary()
        out["fast_path"] = {"fast_samples": self.fast_samples, "slow_samples": self.slow_samples}
        return out
