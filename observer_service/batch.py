"""The batch engine: the in-order samples of many plants decoded, propagated and encoded together.

The observer service hands it the sample items that arrived together (one or many: a lone
sample is a batch of one, the same code). Which samples may skip the full path is each plant
state's decision (:meth:`PlantState.in_order <etpo.observer_service.state.PlantState.in_order>`):
the next sequence number of its session, in time order, no grid point or horizon before it, no
status change it could cause. Those samples are

1. decoded with one ``numpy.frombuffer`` per payload length (:class:`~etpo.shared.wire.SampleBatchDecoder`,
   which accepts only what :func:`~etpo.shared.wire.decode_sample` accepts, with the same values);
2. propagated with the design's :class:`~etpo.shared.propagation.BracketDynamics`, all plants in
   one call of its batch entry ``scan`` (each plant's run restarted at its first sample);
3. encoded with one structured array (:class:`~etpo.shared.wire.EstimateBatchEncoder`,
   byte-identical to :func:`~etpo.shared.wire.encode_estimate`) and handed back with the plant
   state's own bookkeeping (:meth:`PlantState.take_in_order
   <etpo.observer_service.state.PlantState.take_in_order>`).

Every other sample goes through the full path, in arrival order, after the samples of its plant
collected before it. Nothing is kept between batches: each batch starts from the plant states.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from etpo.observer_service.state import InOrder, PlantState
from etpo.observer_service.validation import FINGERPRINTS
from etpo.shared.design_file import Design
from etpo.shared.event_law import drive_values
from etpo.shared.law_dynamics import dynamics_for, intersects
from etpo.shared.wire import (
    FIXARRAY_MAX,
    DecodedBatch,
    EstimateBatchEncoder,
    EstimateMessage,
    SampleBatchDecoder,
)

__all__ = ["MAX_BATCH", "BatchEngine"]

#: Samples decoded and propagated together at most (bounds the latency a batch adds).
MAX_BATCH = 4096

#: A queue item of the service: ``(kind, key, payload, arrival wall time, source)``.
Item = tuple[int, str, Any, float, Any]


class Sink(Protocol):
    """Where the engine's estimates go (the observer service)."""

    def put_encoded(self, state: PlantState, payloads: list[bytes], source: Any) -> None:
        """Put estimates of ``state`` already encoded; ``source`` is the publisher of the last
        sample they answer (for Zenoh's miss reports)."""

    def publish(self, state: PlantState, messages: list[EstimateMessage]) -> None:
        """Publish ``messages`` of ``state`` (possibly none) and reschedule its timers."""


@dataclass
class _Run:
    """The samples of one plant in the current batch that continue its in-order window."""

    state: PlantState
    window: InOrder
    items: list[int] = field(default_factory=list)


class BatchEngine:
    """Applies the in-order samples of a batch of items in bulk (see the module notes).

    Parameters
    ----------
    design : Design
        Every plant the engine sees follows it. Use :meth:`for_design`, which says whether the
        design fits the canonical layouts at all.

    Attributes
    ----------
    bulk_samples, full_samples : int
        Samples applied in bulk, and samples handed to the full path.
    """

    def __init__(self, design: Design) -> None:
        sysm = design.system
        self.n, self.r = sysm.n, sysm.r
        self.design_id = design.design_id
        self.law = design.law
        self.dynamics = dynamics_for(design)
        self._eu = np.array(self.dynamics.input_forcing(design.scenario.input.at(0.0)))
        self._decoder = SampleBatchDecoder(design.design_id, sysm.r)
        self.encoder = EstimateBatchEncoder(design.design_id, sysm.n)
        self.bulk_samples = 0
        self.full_samples = 0

    @classmethod
    def for_design(cls, design: Design) -> BatchEngine | None:
        """An engine for ``design``, ``None`` if its vectors do not fit msgpack's fixarray layout, or if
        its observer intersects at every sample (declared bounds: each goes through ``apply``)."""
        if design.system.n > FIXARRAY_MAX or design.system.r > FIXARRAY_MAX or intersects(design):
            return None
        return cls(design)

    def _run(self, state: PlantState | None) -> _Run | None:
        window = None if state is None else state.in_order()
        if window is None or not self.encoder.takes_session(window.session):
            return None
        return _Run(state, window)  # type: ignore[arg-type]

    def apply(
        self,
        items: Sequence[Item],
        plant_of: Callable[[str], PlantState | None],
        full_path: Callable[[Item], None],
        out: Sink,
    ) -> None:
        """Handle the sample ``items`` in order: in bulk where the plant allows it, else by
        ``full_path`` (after the bulk samples of the same plant collected before it).

        ``plant_of`` gives the followed plant of a key (``None``: not followed yet, full path).
        """
        if len(items) == 1:
            state = plant_of(items[0][1])
            if state is not None and self.apply_one(state, items[0][2], items[0][4], out):
                return
        dec = self._decoder.decode([it[2] for it in items])
        # Python scalars: element access on numpy arrays costs ~100 ns each.
        ok, sessions, seqs = dec.ok.tolist(), dec.session.tolist(), dec.seq.tolist()
        times, reasons, given = dec.t.tolist(), dec.reason.tolist(), dec.u_given.tolist()
        runs: dict[str, _Run | None] = {}
        for i, item in enumerate(items):
            key = item[1]
            run = runs[key] if key in runs else runs.setdefault(key, self._run(plant_of(key)))
            if (
                run is not None
                and ok[i]
                and not given[i]  # a sample that carries its input changes the held forcing: the full path
                and sessions[i] == run.window.session
                and run.window.takes(seqs[i] - len(run.items), times[i], reasons[i])
                and (not run.items or times[run.items[-1]] <= times[i])
                and run.state.verifies(item[2])  # with a key: a tag that does not verify takes the full path (auth)
            ):
                run.items.append(i)
                continue
            if run is not None and run.items:
                self._apply_runs([run], dec, items, full_path, out)
            self.full_samples += 1
            full_path(item)
            runs[key] = self._run(plant_of(key))
        ready = [r for r in runs.values() if r is not None and r.items]
        if ready:
            self._apply_runs(ready, dec, items, full_path, out)

    def apply_one(self, state: PlantState, payload: bytes, source: Any, out: Sink) -> bool:
        """A batch of one (a quiet stream: the latency case) of the followed plant ``state``,
        estimate first: the bracket at ``t_k`` does not depend on ``y(t_k)``, so it is propagated
        (the scalar entry of the same dynamics), encoded and put before the sample is held and
        recorded. ``False``: nothing was done (not an in-order sample, or a bound overflowed); the
        caller takes the full path.
        """
        window = state.in_order()
        if window is None:
            return False
        f = self._decoder.decode_one(payload)
        if f is None or f[2] != window.session or f[8] or not window.takes(f[3], f[4], f[6]):
            return False  # a sample that carries its input changes the held forcing: the full path
        if not state.verifies(payload):
            return False  # the full path counts it (auth)
        session, seq, t, y = f[2:6]
        dyn = self.dynamics
        q = dyn.step(window.q, window.c, t - window.t)
        z = dyn.bracket(q)
        if not all(map(math.isfinite, z)):
            return False
        try:
            msg = self.encoder.encode_one(session, seq, t, window.status, z, state.authenticated)
            out.put_encoded(state, [msg], source)
        finally:  # the sample is applied even if the put failed (a closing session)
            out.publish(state, state.take_in_order(window, 1, t, seq, q, y, prints=[hash(payload)]))
            self.bulk_samples += 1
        return True

    def _apply_runs(
        self, runs: list[_Run], dec: DecodedBatch, items: Sequence[Item], full_path: Callable[[Item], None], out: Sink
    ) -> None:
        """Propagate, encode and send the samples of ``runs``; hand each plant its new state."""
        if len(runs) == 1:  # one plant (a quiet stream, or a dense one): no run bookkeeping
            (run,) = runs
            first, count = run.items[0], len(run.items)
            # Contiguous rows (the usual case) are a slice, not a gather.
            order: Any = slice(first, first + count) if run.items[-1] == first + count - 1 else run.items
            t, Y = dec.t[order], dec.y[order]
            steps = np.diff(t, prepend=run.window.t)
            C = self.dynamics.drive_forcing(*drive_values(self.law, Y)) + self._eu
            Q = self.dynamics.scan(np.array([run.window.q]), np.array([run.window.c]), steps, C)
            lengths, last = [count], slice(count - 1, count)
        else:
            lengths = [len(r.items) for r in runs]
            ends = np.cumsum(lengths)
            starts = ends - lengths
            last = ends - 1
            order = np.fromiter((i for r in runs for i in r.items), dtype=np.int64, count=int(ends[-1]))
            t, Y = dec.t[order], dec.y[order]
            prev_t = np.empty_like(t)
            prev_t[1:] = t[:-1]
            prev_t[starts] = [r.window.t for r in runs]
            C = self.dynamics.drive_forcing(*drive_values(self.law, Y)) + self._eu
            q0, c0 = np.array([r.window.q for r in runs]), np.array([r.window.c for r in runs])
            Q = self.dynamics.scan(q0, c0, t - prev_t, C, starts)
        Z = self.dynamics.brackets(Q)
        if not np.isfinite(Z).all():
            # A bound overflowed: the full path labels the estimate (rare; order is kept per plant).
            for r in runs:
                for i in r.items:
                    self.full_samples += 1
                    full_path(items[i])
            return
        n = self.n
        seq = dec.seq[order]
        session = np.repeat(np.array([r.window.session for r in runs], dtype=np.int64), lengths)
        status = np.repeat(np.array([int(r.window.status) for r in runs], dtype=np.int64), lengths)
        auth = np.repeat(np.array([int(r.state.authenticated) for r in runs], dtype=np.int64), lengths)
        messages = self.encoder.encode(session, seq, t, status, Z[:, :n], Z[:, n:], auth)
        # Small arrays of the runs' last rows: an observer must not keep a whole batch alive.
        q_last, y_last, c_last = Q[last].tolist(), Y[last].tolist(), C[last].tolist()
        t_last, seq_last = t[last].tolist(), seq[last].tolist()
        e = 0
        for j, r in enumerate(runs):
            k = lengths[j]
            # Recorded before the puts: a put that fails (a closing session) leaves the state whole.
            prints = [hash(items[i][2]) for i in r.items[-FINGERPRINTS:]]
            follow = r.state.take_in_order(
                r.window, k, t_last[j], seq_last[j], q_last[j], y_last[j], c_last[j], prints=prints
            )
            out.put_encoded(r.state, messages[e : e + k], items[r.items[-1]][4])
            out.publish(r.state, follow)
            e += k
        self.bulk_samples += e

    def summary(self) -> dict[str, Any]:
        return {"bulk_samples": self.bulk_samples, "full_samples": self.full_samples}
