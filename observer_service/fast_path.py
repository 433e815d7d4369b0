"""A batched fast path for the observer service: vectorised decoding, propagation and encoding.

The service handles one payload at a time; about 180 us of Python per sample (measured by
``etpo bench throughput``/``latency``): ``decode_sample`` ~22 us, ``BracketObserver.apply`` ~90 us
(two ``AffineFlow.propagate`` calls and a modal evaluation of ``Phi(s), Gamma(s)`` for every new step
``s``), ``estimate`` ~35 us, ``encode_estimate`` ~12 us, status bookkeeping ~20 us. Here the samples
that arrive together are handled together:

1. :class:`SampleBatchDecoder` reads the canonical msgpack layout of a sample
   (:func:`etpo.shared.wire.encode_sample`: fixed offsets for each length) with one ``numpy.frombuffer``
   per length and validates every field with array comparisons. It accepts a payload only if
   :func:`~etpo.shared.wire.decode_sample` accepts it with the same values; anything else (another
   encoding, a malformed message) goes to the service's own path, which decides and counts it.
   Its checks mirror ``decode_sample``'s: a rule added there must be added here
   (``tests/test_fast_path.py`` fuzzes both and fails otherwise).
2. A sample is *hot* when it is the next sequence number of the plant's current session, in
   time order, with no gap, no grid point due before it, no status change it could cause (see
   :meth:`BatchedObserverService._hot_run`), and the known input is constant. Hot samples of every
   plant are propagated at once by :func:`modal_scan`, from and back to each plant's chain of
   modal states (:class:`~etpo.shared.modal_step.ModalBracket`); the others go through
   :meth:`ObserverService._handle` in arrival order, after the hot ones of the same plant.
3. :class:`EstimateBatchEncoder` writes the estimate messages of all hot samples with one
   structured array, byte-identical to :func:`~etpo.shared.wire.encode_estimate`.

Propagation. Between samples both observers of a plant follow ``z' = F z + g`` with
``F = A - L C`` and a forcing ``g`` held since the previous sample, so for the ``k``-th hot sample

.. math::

    z_k = \\Phi(s_k) z_{k-1} + \\Gamma(s_k) g_{k-1}, \\qquad s_k = t_k - t_{k-1},

with ``Phi, Gamma`` from the modal form ``F = V diag(lambda) V^{-1}`` that
:class:`~etpo.shared.propagation.AffineFlow` validated against ``expm`` to 1e-12. In modal coordinates
the steps are diagonal; all of them are evaluated in one vectorised expression and the
recurrence is composed by a parallel prefix scan (``log2`` of the batch size in elementwise
operations), restarted at each plant's first sample (:func:`modal_scan`). The result equals
the service's sequential propagation up to round-off (tested to 1e-12 relative): the order of
floating-point operations differs, so estimates may differ from the service's in the last bits.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from etpo.observer_service.service import ITEM_SAMPLE, ObserverService
from etpo.observer_service.state import HotWindow, PlantState
from etpo.shared.event_law import REASON_NAMES, drive_values
from etpo.shared.modal_step import ModalBracket
from etpo.shared.observer import BracketObserver, flow_for
from etpo.shared.telemetry import NullTelemetry
from etpo.shared.wire import (
    MAX_MAGNITUDE,
    PROTOCOL_VERSION,
    SEQ_MAX,
    design_id_bytes,
)
from etpo.shared.wire_hot import EstimateWriter, SampleReader, int_bytes

__all__ = [
    "BatchedObserverService",
    "DecodedBatch",
    "EstimateBatchEncoder",
    "SampleBatchDecoder",
    "modal_scan",
]

#: Samples decoded and propagated together at most (bounds the latency a batch adds).
MAX_BATCH = 4096
#: Trigger reasons are the codes 0 .. _MAX_REASON (checked below), so validity is one comparison.
_MAX_REASON = max(REASON_NAMES)
if sorted(REASON_NAMES) != list(range(_MAX_REASON + 1)):
    raise RuntimeError("trigger reason codes are no longer 0..N: SampleBatchDecoder's check must change")
#: Below this many samples a batch is handled sample by sample (:meth:`BatchedObserverService._handle_single`):
#: the vectorised path has a fixed cost of about 0.5 ms (measured).
SMALL_BATCH = 4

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
            if dt.itemsize != base + 1 + extra:  # the layout of shared.wire.encode_sample
                raise RuntimeError(f"sample layout of {dt.itemsize} bytes, expected {base + 1 + extra}")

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
                ok &= (seq >= lower) & (seq <= SEQ_MAX)
            t = a["t"].astype(float)
            y = a["y"]["value"].astype(float)
            ok &= np.isfinite(t) & (t >= 0) & np.all(np.isfinite(y) & (y >= 0), axis=1)
            ok &= (t <= MAX_MAGNITUDE) & np.all(y <= MAX_MAGNITUDE, axis=1)
            reason = a["reason"].astype(np.int64)
            ok &= reason <= _MAX_REASON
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
    """Estimate messages of many samples at once, byte-identical to :func:`etpo.shared.wire.encode_estimate`.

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
        """Extra bytes of ``seq`` over a positive fixint, in msgpack's smallest encoding."""
        return len(int_bytes(seq)) - 1

    def encode(
        self,
        session: np.ndarray,
        seq: np.ndarray,
        t: np.ndarray,
        status: np.ndarray,
        upper: np.ndarray,
        lower: np.ndarray,
    ) -> list[bytes]:
        """One message per row (every ``session`` a uint32 needing 4 bytes: ``>= 2**16``)."""
        mid = 0.5 * (upper + lower)
        out: list[bytes] = [b""] * len(seq)
        lo, hi = (self.seq_form(int(seq.min())), self.seq_form(int(seq.max()))) if len(seq) else (0, 0)
        groups: dict[int, np.ndarray | None]
        if lo == hi:  # the form grows with seq: one form for the whole batch
            groups = {lo: None}
        else:
            forms = np.array([self.seq_form(int(v)) for v in seq])
            groups = {int(k): np.flatnonzero(forms == k) for k in np.unique(forms)}
        for extra, idx in groups.items():
            rows = slice(None) if idx is None else idx
            count = len(seq) if idx is None else len(idx)
            dt = self._dtypes[extra]
            a = np.zeros(count, dtype=dt)
            a["head"] = (0x99, PROTOCOL_VERSION, _BIN8, 8)
            a["design"] = np.frombuffer(self.design, dtype=np.uint8)
            a["session_marker"] = _UINT32
            a["session"] = session[rows]
            marker, _ = _SEQ_FORMS[extra]
            if marker is not None:
                a["seq_marker"] = marker
            a["seq"] = seq[rows]
            a["t_marker"] = _FLOAT64
            a["t"] = t[rows]
            a["status"] = status[rows]
            for name, v in (("upper", upper), ("lower", lower), ("mid", mid)):
                a[f"{name}_head"] = 0x90 | self.n
                a[name]["marker"] = _FLOAT64
                a[name]["value"] = v[rows]
            blob = a.tobytes()
            size = dt.itemsize
            targets = range(count) if idx is None else idx.tolist()
            for j, i in enumerate(targets):
                out[i] = blob[j * size : (j + 1) * size]
        return out


def _modal_in(M: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``M @ X[k]`` for every ``k`` of a ``(K, n, c)`` stack."""
    return np.einsum("ij,mjc->mic", M, X)


def modal_scan(
    lam: np.ndarray, w0: np.ndarray, c0: np.ndarray, starts: np.ndarray, steps: np.ndarray, cforcing: np.ndarray
) -> np.ndarray:
    """Modal states after each sample of several runs of ``z' = F z + g`` with piecewise-constant ``g``.

    In modal coordinates ``w = V^{-1} z``, ``c = V^{-1} g`` a step is diagonal,
    ``w_k = e^{lambda s_k} w_{k-1} + phi(s_k) c_{k-1}`` with ``phi(s) = (e^{lambda s} - 1) / lambda``
    (``s`` for ``lambda = 0``), the same formula :class:`~etpo.shared.propagation.AffineFlow` evaluates.
    The recurrence is composed by an inclusive prefix scan of the maps ``w -> a w + c``
    (Hillis-Steele doubling: ``log2 M`` elementwise steps), restarted at each run's first sample
    by ``a = 0``. The states in the original coordinates are ``z_k = V w_k`` (real part).

    Parameters
    ----------
    lam : (n,) ndarray
        Eigenvalues of ``F`` (``AffineFlow.modal``).
    w0, c0 : (P, n, c) ndarray
        Modal state and forcing of each run before its first sample (``c`` columns propagate
        together: the upper and the lower observer).
    starts : (P,) int ndarray
        Index of each run's first sample in the flat arrays below; runs are contiguous, in order.
    steps : (M,) ndarray
        ``s_k = t_k - t_{k-1}`` of each sample (``t_{-1}`` is the run's current time).
    cforcing : (M, n, c) ndarray
        The modal forcing held *after* each sample (used from the next sample on).

    Returns
    -------
    (M, n, c) ndarray
        ``w_k`` for every sample.
    """
    ls = lam[None, :] * steps[:, None]
    small = np.abs(lam) < 1e-12
    phi = np.where(small[None, :], steps[:, None], np.expm1(ls) / np.where(small, 1.0, lam)[None, :])
    a = np.exp(ls)
    prev_c = np.empty_like(cforcing)
    prev_c[1:] = cforcing[:-1]
    prev_c[starts] = c0
    c = phi[:, :, None] * prev_c
    c[starts] += a[starts][:, :, None] * w0
    a[starts] = 0.0  # a run's first sample does not depend on the previous run's states
    a = a[:, :, None]
    d, M = 1, len(steps)
    while d < M:
        c[d:] = a[d:] * c[:-d] + c[d:]
        a[d:] = a[d:] * a[:-d]
        d *= 2
    return c


@dataclass
class _Chain:
    """A plant's single-sample chain: its observer's bracket as a modal chain, and the codec of
    its session; current while the observer's ``version`` is the one recorded here."""

    state: PlantState
    observer: BracketObserver
    version: int
    session: int
    bracket: ModalBracket
    pub: Any
    reader: SampleReader
    writer: EstimateWriter
    #: The publisher this chain's samples came from, as mapped by ``remember_source``.
    source: tuple[str, int] | None = None
    #: The plant's hot window after the chain's last sample, valid while the service's ``epoch``
    #: is ``epoch`` (no other item or tick ran since).
    window: HotWindow | None = None
    epoch: int = -1


@dataclass
class _Run:
    """Hot samples of one plant in the current batch, and the window they continue."""

    state: PlantState
    window: HotWindow
    items: list[int] = field(default_factory=list)


class BatchedObserverService(ObserverService):
    """:class:`~etpo.observer_service.service.ObserverService` with the batched fast path.

    Same constructor, flags, subscriptions, messages and summary. Sample items are collected by
    :meth:`_handle` and handled together by :meth:`_flush` when the queue is empty (the service's
    loop is about to run its timers) or :data:`MAX_BATCH` are waiting; any other item first
    flushes the samples before it, so every plant's items keep their order. The fast path is off
    (the class behaves exactly like its base) when telemetry is enabled (the dashboard wants every
    message), when the known input is not constant, when ``A - L C`` has no validated modal form,
    or when the design has more than 15 states or outputs.

    A plant's state is read and updated only through :meth:`PlantState.hot_window`,
    :meth:`PlantState.commit_hot` and :meth:`BracketObserver.step_to`: which samples may skip the
    service's path is the plant state's decision, not this class's.

    Each hot plant keeps a chain (:class:`_Chain`): its bracket in modal coordinates
    (:class:`~etpo.shared.modal_step.ModalBracket`) and the codec of its session. Batches start from
    and continue the chains; a lone sample is stepped on it (:meth:`_handle_single`), straight
    from Zenoh's callback when nothing else ran since its plant's previous sample
    (:meth:`_express`). Designs with more than 15 states or outputs take the service's path
    throughout (the canonical layouts are msgpack fixarrays). Counters:
    ``fast_samples`` (batched), ``single_samples`` (on a chain, of which ``express_samples`` in
    the callback), ``slow_samples`` (the service's path).

    Under overload (the base loop stops draining after its own batch of items to run the timers)
    up to :data:`MAX_BATCH` samples may still wait while the timers run; a real-time grid point
    computed then is published again, corrected, when they are applied (``overtaken``).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        design = self.design
        sysm = design.system
        # The chain's conditions (a validated modal form, a constant input) are the fast path's;
        # the canonical layouts the batch codec reads and writes are msgpack fixarrays (<= 15).
        small = sysm.n <= 15 and sysm.r <= 15
        quiet = isinstance(self.telemetry, NullTelemetry)
        self._bracket = ModalBracket.for_design(design) if quiet and small else None
        self.fast = self._bracket is not None
        self._modal = flow_for(design).modal
        self._decoder = SampleBatchDecoder(design.design_id, sysm.r)
        self._encoder = EstimateBatchEncoder(design.design_id, sysm.n)
        self._pending: list[tuple[int, str, Any, float, Any]] = []
        self._chains: dict[str, _Chain] = {}
        self.design_id = design.design_id
        self._r = sysm.r
        self.fast_samples = 0
        self.single_samples = 0
        self.express_samples = 0
        self.slow_samples = 0

    # -- batching ---------------------------------------------------------------------------
    def _flush_held(self) -> None:
        # Pending samples never outlive a turn of the main loop: the lock is released after it,
        # and a sample handled inline then must not overtake them.
        if self._pending:
            self._flush_safely()

    def _flush_safely(self) -> None:
        """:meth:`_flush`, and a bug in it is counted, not raised: the main loop (which flushes
        outside ``_handle_safely``) and the item that triggered the flush go on."""
        try:
            self._flush()
        except Exception:
            self._internal_error("a batch of samples")

    def _handle(self, item: tuple[int, str, Any, float, Any]) -> None:
        if self.fast and item[0] == ITEM_SAMPLE:
            self._pending.append(item)
            if len(self._pending) >= MAX_BATCH or self._queue.empty():
                self._flush_safely()
            return
        if self._pending:
            self._flush_safely()
        super()._handle(item)

    def _hot_run(self, key: str) -> _Run | None:
        """The plant's hot window as a run to collect samples in, else None."""
        pid = self.plant_id_of(key)
        state = None if pid is None else self.plants.get(pid)
        window = None if state is None else state.hot_window()
        # A session id msgpack would not write as a uint32 is not byte-identical in the batch encoder.
        if window is None or window.session < 0x10000:
            return None
        return _Run(state, window)  # type: ignore[arg-type]

    def _flush(self) -> None:
        """Handle the pending samples: hot ones of every plant together, the rest one by one.

        A sample that is not hot is handled at once by the service's path, after the hot samples
        of its plant collected so far (so each plant's samples keep their order); the plant's
        next samples may be hot again.
        """
        items, self._pending = self._pending, []
        if len(items) < SMALL_BATCH:
            for item in items:
                try:
                    self._handle_single(item)
                except Exception:  # the next samples must still be handled
                    self._internal_error(item[1])
            return
        dec = self._decoder.decode([it[2] for it in items])
        # Python scalars: element access on numpy arrays costs ~100 ns each.
        ok, sessions, seqs = dec.ok.tolist(), dec.session.tolist(), dec.seq.tolist()
        times, reasons = dec.t.tolist(), dec.reason.tolist()
        runs: dict[str, _Run | None] = {}
        for i, item in enumerate(items):
            key = item[1]
            run = runs[key] if key in runs else runs.setdefault(key, self._hot_run(key))
            if (
                run is not None
                and ok[i]
                and sessions[i] == run.window.session
                and run.window.takes(seqs[i] - len(run.items), times[i], reasons[i], REASON_NAMES[reasons[i]])
                and (not run.items or times[run.items[-1]] <= times[i])
            ):
                run.items.append(i)
                continue
            if run is not None and run.items:
                self._apply_hot([run], dec, items)
            self.slow_samples += 1
            super()._handle(item)
            runs[key] = self._hot_run(key)
        hot = [r for r in runs.values() if r is not None and r.items]
        if hot:
            self._apply_hot(hot, dec, items)

    def _handle_single(self, item: tuple[int, str, Any, float, Any]) -> None:
        """One sample on its own (a quiet stream: the latency case): on the plant's chain if it
        is hot (:meth:`_step_chain`), else the service's full path."""
        run = self._hot_run(item[1])
        if run is not None:
            chain = self._chain(run)
            chain.window = run.window
            if self._step_chain(chain, item[2], item[4]):
                return
        self.slow_samples += 1
        super()._handle(item)

    def _express(self, pid: str, payload: bytes, sample: Any) -> bool:
        # Nothing but express samples ran since the chain's window was computed (the epoch has
        # not moved), so that window is still the plant state's own: no queue item, no lookup.
        chain = self._chains.get(pid)
        if chain is None or chain.epoch != self.epoch or chain.window is None:
            return False
        if not self._step_chain(chain, payload, sample.source_info):
            return False
        self.express_samples += 1
        return True

    def _chain(self, run: _Run) -> _Chain:
        """The plant's chain, started again from its observer if anything else moved that."""
        st, win = run.state, run.window
        obs = win.observer
        chain = self._chains.get(st.plant_id)
        if (
            chain is None
            or chain.state is not st
            or chain.observer is not obs
            or chain.version != obs.version
            or chain.session != win.session
        ):
            # One chain per plant: as bounded as the plants (``max_plants``; never removed).
            bracket = self._bracket.fork()  # type: ignore[union-attr]
            bracket.reset(obs)
            n, r = self.design.system.n, self._r
            chain = self._chains[st.plant_id] = _Chain(
                st, obs, obs.version, win.session, bracket, self.publisher(st),
                SampleReader(self.design_id, win.session, r), EstimateWriter(self.design_id, win.session, n),
            )  # fmt: skip
        return chain

    def _map_source(self, chain: _Chain, source: Any) -> None:
        """Map the chain's publisher to its plant (for Zenoh's miss reports) once, and again if
        the bounded map evicted it: one dict lookup per sample instead of reading the source id."""
        if chain.source is None or self._sources.get(chain.source) != chain.state.plant_id:
            chain.source = self.remember_source(chain.state, source)

    def _step_chain(self, chain: _Chain, payload: bytes, source: Any) -> bool:
        """Apply a hot sample on its plant's chain, estimate first; ``False`` (nothing done) if it
        is not one.

        The sample must be the next of the chain's session in the canonical layout
        (:mod:`etpo.shared.wire_hot`) and inside the chain's window; it is stepped on the modal chain
        (:mod:`etpo.shared.modal_step`) and its estimate published before anything else is done. The
        observer, the chain, the plant state's bookkeeping and the next window follow the ``put``:
        the bracket at ``t_k`` does not depend on ``y(t_k)``, which only drives what follows.
        """
        win = chain.window
        if win is None:
            return False
        seq = win.next_seq
        got = chain.reader.read(payload, seq)
        if got is None:
            return False  # not this session's next sample in the canonical layout
        t, y, reason, _ = got
        if not win.takes(seq, t, reason, REASON_NAMES[reason]):
            return False
        try:
            upper, lower, mid, w = chain.bracket.at(t)
        except (OverflowError, ValueError):
            # math.exp overflows (an unstable A - L C, or an absurd t) where numpy gives inf.
            return False
        # A bound that overflowed (or a sum that did: conservative) is labelled by the full path.
        if not math.isfinite(sum(upper) + sum(lower)):
            return False
        self._changed = True
        st, obs = chain.state, chain.observer
        try:
            chain.pub.put(chain.writer.write(seq, t, win.status, upper, lower, mid))
        finally:  # the sample is applied even if the put failed (a closing session)
            chain.window = None  # until the state below is whole again
            # The observer and the stream take the sample together, before anything that might fail.
            obs.step_to(t, upper, lower, y)
            follow = st.commit_hot(1, t, seq)
            chain.bracket.hold(t, w, y)
            chain.version = obs.version
            self._map_source(chain, source)
            self._publish(st, follow)
            self.single_samples += 1
            chain.window, chain.epoch = st.hot_window(), self.epoch
        return True

    def _apply_hot(self, runs: list[_Run], dec: DecodedBatch, items: list[tuple[int, str, Any, float, Any]]) -> None:
        """Propagate, hold, encode and publish the hot samples of ``runs``; update each plant's state.

        The runs start from their plants' chains (:meth:`_chain`: modal states kept from the last
        batch or sample, or rebuilt from the observer if anything else moved it) and leave them
        at their last sample; the observers take the result lazily (``step_to``). So a plant that
        stays hot costs no array work of its own between batches.
        """
        self._changed = True
        self.epoch += 1
        L = self.design.L
        lam, V, Vinv = self._modal  # type: ignore[misc]
        observers = [r.window.observer for r in runs]
        lengths = np.array([len(r.items) for r in runs])
        ends = np.cumsum(lengths)
        starts = ends - lengths
        P, n = len(runs), self.design.system.n
        order = np.fromiter((i for r in runs for i in r.items), dtype=np.int64, count=int(ends[-1]))
        t = dec.t[order]
        Y = dec.y[order]
        prev_t = np.empty_like(t)
        prev_t[1:] = t[:-1]
        prev_t[starts] = [o.t for o in observers]
        up, lo = drive_values(self.design.law, Y)
        # Forcing held after each sample, columns (upper, lower): B u + L y_drive (constant input),
        # in modal coordinates; before the first, what each chain (or observer) holds now.
        bu = observers[0].input_forcing(0.0)
        CF = _modal_in(Vinv, np.stack([up @ L.T, lo @ L.T], axis=2) + bu[None, :, None])
        chains = [self._chain(r) for r in runs]
        S = np.array([c.bracket.state[1:] for c in chains])  # (P, 4n): wu, wl, cu, cl
        W0 = S[:, : 2 * n].reshape(P, 2, n).transpose(0, 2, 1)
        C0 = S[:, 2 * n :].reshape(P, 2, n).transpose(0, 2, 1)
        W = modal_scan(lam, W0, C0, starts, t - prev_t, CF)
        Z = _modal_in(V, W).real
        if not np.isfinite(Z).all():
            # A bound overflowed: the full path labels the estimate (rare; order is kept per plant).
            for r in runs:
                for i in r.items:
                    self.slow_samples += 1
                    ObserverService._handle(self, items[i])
            return
        upper, lower = Z[:, :, 0], Z[:, :, 1]
        seq = dec.seq[order]
        session = np.repeat([r.window.session for r in runs], lengths)
        status = np.repeat([int(r.window.status) for r in runs], lengths)
        messages = self._encoder.encode(session, seq, t, status, upper, lower)
        e_idx = ends - 1
        last = e_idx.tolist()
        t_last, seq_last = t[e_idx].tolist(), seq[e_idx].tolist()
        u_last, l_last, y_last = upper[e_idx].tolist(), lower[e_idx].tolist(), Y[e_idx].tolist()
        # Each chain's state after its run: (t, wu, wl, cu, cl), from the last sample's rows.
        rows = np.concatenate(
            [W[e_idx].transpose(0, 2, 1).reshape(P, 2 * n), CF[e_idx].transpose(0, 2, 1).reshape(P, 2 * n)], axis=1
        ).tolist()
        for j, r in enumerate(runs):
            st, k, e = r.state, int(lengths[j]), last[j]
            obs = observers[j]
            obs.step_to(t_last[j], u_last[j], l_last[j], tuple(y_last[j]), k)
            chain = chains[j]
            chain.bracket.state = (t_last[j], *rows[j])
            chain.version, chain.window = obs.version, None
            self._map_source(chain, items[r.items[-1]][4])
            # Recorded before the puts: a put that fails (a closing session) leaves the state whole.
            follow = st.commit_hot(k, t_last[j], seq_last[j])
            pub = self.publisher(st)
            for m in messages[e - k + 1 : e + 1]:
                pub.put(m)
            self._publish(st, follow)
        self.fast_samples += int(ends[-1])

    def summary(self) -> dict[str, Any]:
        out = super().summary()
        out["fast_path"] = {
            "enabled": self.fast,
            "fast_samples": self.fast_samples,
            "single_samples": self.single_samples,
            "express_samples": self.express_samples,
            "slow_samples": self.slow_samples,
        }
        return out
