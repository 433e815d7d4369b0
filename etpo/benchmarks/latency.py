"""``etpo bench latency``: from the sensor's publish to the observer's updated estimate.

Processes on loopback: ``etpo router``, ``etpo observer`` (one plant, ``--publish-rate 0``: one
estimate per sample) and the raw echo (:mod:`etpo.benchmarks.echo`), all Zenoh clients of the
router. This process is the sensor: it publishes a sample exactly as the sensor service does
(:mod:`etpo.benchmarks.feed`) and waits for the observer's estimate that applied it, before the
next one. Latency is the time from just before ``put`` to the arrival of that estimate in this
process's callback (``time.perf_counter_ns``), so a measurement is a round trip:

    sample -> router -> observer (decode, validate, propagate, encode) -> router -> here.

The floor is a raw ping-pong over the same router with a payload of the same size, in the same
run, interleaved with the observer's measurements in rounds (so slow phases of a shared machine
hit all paths alike): echoed from the echo's Zenoh callback (the stack itself), and echoed from
its main thread after a queue hand-off (what any service that does its work outside Zenoh's
threads pays); and over the transport the services use, with their QoS
(:mod:`etpo.shared.qos`: the sensor's AdvancedPublisher, the observer's AdvancedSubscriber, echoed
from its callback on a publisher declared as the observer's estimate publishers): the floor of the
observer's default path, where a lone sample is taken from the sample channel by the observer's
main loop blocked in its ``recv``. The observer's added latency is
``etpo - floor`` per percentile, over the plain floor and over the same-QoS floor.

Also reported: the observer's per-sample compute alone, measured in this process on the same
sample stream (:class:`etpo.observer_service.state.PlantState` plus the estimate's encoding), which
tells how much of the added latency is computation.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from etpo.benchmarks.cases import make_case
from etpo.benchmarks.codec import BATCH as CODEC_BATCH
from etpo.benchmarks.codec import codec_costs_us
from etpo.benchmarks.echo import PING, PONG
from etpo.benchmarks.feed import (
    declare_sensor_entities,
    encode_events,
    new_session_id,
    sensor_like_publisher,
    status_payload,
    synthetic_events,
)
from etpo.benchmarks.stats import percentiles
from etpo.observer_service.items import ITEM_SAMPLE, ITEM_STATUS, ItemHandler
from etpo.observer_service.state import PlantState
from etpo.processes import Child, ChildError, etpo_argv, free_port
from etpo.shared.design_file import Design, save_design
from etpo.shared.errors import InputError
from etpo.shared.keys import PlantKeys
from etpo.shared.shutdown import StopFlag
from etpo.shared.telemetry import NullTelemetry
from etpo.shared.wire import SensorState, encode_estimate
from etpo.shared.zenoh_session import config_from_args, open_session

__all__ = ["callback_cost_us", "compute_cost_us", "run_latency"]

PLANT = "bench-latency"
PLANT_BEFORE = "bench-latency-queued"
#: The two observers measured: the default, and every sample by the full path one at a time
#: (the sequential engine, the reference the batch engine is compared with).
_OBSERVERS = ((PLANT, ()), (PLANT_BEFORE, ("--engine", "sequential")))
#: Ping-pong paths over the sensor's AdvancedPublisher (the others use a plain publisher).
_ADVANCED = ("advanced", "same_qos")
_ROUNDS = 10
_WARMUP = 50
_TIMEOUT = 2.0
_SEQ_FIELD = 3

Progress = Callable[[str], None]


class _Waiter:
    """Arrival time of the reply a ping waits for (set in a Zenoh callback, read by the main thread)."""

    def __init__(self, ident: Callable[[bytes], int]) -> None:
        self._ident = ident
        self._want = -1
        self._arrived = 0
        self._event = threading.Event()

    def expect(self, ident: int) -> None:
        self._want = ident
        self._event.clear()

    def __call__(self, sample: zenoh.Sample) -> None:
        now = time.perf_counter_ns()
        try:
            ident = self._ident(sample.payload.to_bytes())
        except (ValueError, TypeError, IndexError, msgpack.UnpackException):
            return
        if ident == self._want:
            self._arrived = now
            self._event.set()

    def wait(self, timeout: float) -> int | None:
        return self._arrived if self._event.wait(timeout) else None


def _estimate_seq(data: bytes) -> int:
    return int(msgpack.unpackb(data)[_SEQ_FIELD])


def _ping_id(data: bytes) -> int:
    return int.from_bytes(data[:8], "little")


def compute_cost_us(design: Design, payloads: list[bytes]) -> list[float]:
    """Per-sample cost [us] of the observer's full path on ``payloads``: ``PlantState.on_sample`` + encoding."""
    state = PlantState(PLANT, design, publish_rate=0.0, gap_timeout=30.0)
    out = []
    for p in payloads:
        t0 = time.perf_counter_ns()
        _, messages = state.on_sample(p, 0.0)
        for m in messages:
            encode_estimate(state.design_id, m)
        out.append((time.perf_counter_ns() - t0) / 1e3)
    return out


def callback_cost_us(design: Design, session_id: int, payloads: list[bytes]) -> tuple[list[float], list[float]]:
    """Per-sample cost [us] of the default observer's handling of a lone sample, in one process.

    The observer's item handling (:class:`~etpo.observer_service.items.ItemHandler`, what the
    main loop calls for a sample it took alone from the channel: a batch of one) is handed
    ``payloads`` one by one, its estimates put on an outlet that only notes the time. Returns, per
    sample after the first (which starts the plant), the time from the call to the estimate's
    ``put`` and to the call's return.
    """
    keys = PlantKeys.for_plant(PLANT)
    stamps: list[int] = []

    class _Outlet:
        def put(self, state: Any, payloads: list[bytes]) -> None:
            stamps.append(time.perf_counter_ns())

    items = ItemHandler(design, _Outlet(), publish_rate=0.0, gap_timeout=30.0, telemetry=NullTelemetry())
    items.handle((ITEM_STATUS, keys.status, status_payload(design, session_id, SensorState.START, -1, 0.0, 1e9),
                  time.time(), None))  # fmt: skip
    to_put: list[float] = []
    total: list[float] = []
    for k, p in enumerate(payloads):
        before = len(stamps)
        t0 = time.perf_counter_ns()
        items.handle((ITEM_SAMPLE, keys.samples, p, time.time(), None))  # as the main loop does: then flush
        items.flush()
        t1 = time.perf_counter_ns()
        if k >= 1 and len(stamps) == before + 1:
            to_put.append((stamps[-1] - t0) / 1e3)
            total.append((t1 - t0) / 1e3)
    return to_put, total


def run_latency(
    *,
    samples: int,
    progress: Progress,
    workdir: Path | None = None,
    cfg: str | None = None,
    idle_spin_us: float = 0.0,
) -> dict[str, Any]:
    """Measure the three paths ``samples`` times each (plus warm-up) and return the report; ``cfg``: a Zenoh
    configuration file every process loads (``--cfg``; the floors run under it too); ``idle_spin_us``: the
    observers' ``--idle-spin`` (the floors' echo does not spin)."""
    if cfg is not None and not Path(cfg).is_file():
        raise InputError(f"--cfg {cfg!r}: no such file")
    cfg_path = None if cfg is None else str(Path(cfg).resolve())
    zcfg = [] if cfg_path is None else ["--cfg", cfg_path]
    case = make_case("three_tank", 0.5)
    design = case.design
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="etpo-bench-latency-")
        workdir = Path(tmp.name)
    design_path = workdir / "design.toml"
    save_design(design, design_path)
    total = samples + _WARMUP
    events = synthetic_events(design, total + 1)
    session_id = new_session_id()
    payloads = encode_events(design, session_id, events)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    client = ["-m", "client", "-e", endpoint, "--no-multicast-scouting", *zcfg]
    children: list[Child] = []
    lat: dict[str, list[float]] = {}
    try:
        with StopFlag() as stop:

            def child(name: str, argv: list[str], ready: str) -> Child:
                c = Child(name, argv, workdir / f"{name}.log")
                children.append(c)
                if c.wait_for_line(ready, 60.0, stop) is None:
                    raise KeyboardInterrupt
                return c

            progress("starting router, observer and raw echo on loopback")
            child("router", etpo_argv("router", "-l", endpoint, "--no-multicast-scouting", *zcfg), "listening on")
            for plant, flags in _OBSERVERS:
                pre = [sys.executable, "-m", "etpo.benchmarks.prewarm"]
                obs = child(
                    f"observer-{plant}",
                    [*pre, "observer", str(design_path), "--plant-id", plant, "--publish-rate", "0",
                     "--gap-timeout", "30", "--summary", str(workdir / f"observer-{plant}.json"), *flags, *client,
                     *(["--idle-spin", f"{idle_spin_us:g}"] if idle_spin_us else [])],
                    "^warm",
                )  # fmt: skip
                os.kill(obs.pid, signal.SIGUSR1)
                if obs.wait_for_line("following ", 60.0, stop) is None:
                    raise KeyboardInterrupt
            child("echo", [sys.executable, "-m", "etpo.benchmarks.echo", "-e", endpoint, *zcfg], "^ready")
            flags = argparse.Namespace(
                mode="client", connect=[endpoint], listen=[], cfg=cfg_path, no_multicast_scouting=True
            )
            session = open_session(config_from_args(flags), "latency driver's Zenoh session")
            try:
                lat = _measure(session, design, session_id, payloads, samples, progress, stop)
            finally:
                session.close()
    finally:
        for c in reversed(children):
            c.stop()
        paths_taken = {plant: _paths_taken(workdir / f"observer-{plant}.json") for plant, _ in _OBSERVERS}
        if tmp is not None:
            tmp.cleanup()
    progress("measuring the observer's per-sample compute in this process")
    compute = percentiles(compute_cost_us(design, payloads))
    to_put, callback_total = callback_cost_us(design, session_id, payloads)
    cb_put, cb_total = percentiles(to_put), percentiles(callback_total)
    codec = codec_costs_us(design, session_id, payloads)
    stats = {k: percentiles(v) for k, v in lat.items()}
    labels = {
        "callback": "raw Zenoh ping-pong, echo in the callback (floor)",
        "thread": "raw Zenoh ping-pong, echo after a thread hand-off",
        "advanced": "as above, over the sensor's AdvancedPublisher and the observer's AdvancedSubscriber",
        "same_qos": "the services' QoS, echo in the AdvancedSubscriber's callback (same-QoS floor)",
        "etpo": "etpo: sample publish -> observer's estimate (default: batch engine)",
        "queued": "etpo --engine sequential (every sample by the full path)",
    }
    order = ("callback", "thread", "advanced", "same_qos", "etpo", "queued")
    paths = [{"path": k, "label": labels[k], **stats[k].to_dict()} for k in order]
    floor, handoff, adv, qos = stats["callback"], stats["thread"], stats["advanced"], stats["same_qos"]
    etpo, queued = stats["etpo"], stats["queued"]

    def over(a: Any, b: Any) -> dict[str, float]:
        return {q: getattr(a, q) - getattr(b, q) for q in ("p50", "p90", "p99")}

    added, added_qos, added_queued = over(etpo, floor), over(etpo, qos), over(queued, floor)
    lines = [
        f"etpo adds {added['p50']:.0f} us at p50 ({added['p90']:.0f} at p90, {added['p99']:.0f} at p99) to the raw "
        f"round trip; ratio etpo / floor at p50 = {etpo.p50 / floor.p50:.2f} (target: under 100 us added at p50: "
        f"{'met' if added['p50'] < 100 else 'NOT met'}).",
        f"Over the same-QoS floor (the services' publishers and subscribers, echoed in the callback, "
        f"{qos.p50 - floor.p50:.0f} us over the plain floor at p50), the observer's own work adds "
        f"{added_qos['p50']:.0f} us at p50 ({added_qos['p90']:.0f} at p90, {added_qos['p99']:.0f} at p99).",
        f"For comparison, at p50: a raw thread hand-off costs {handoff.p50 - floor.p50:.0f} us over the floor; the "
        f"advanced publisher and subscriber (with a hand-off) {adv.p50 - floor.p50:.0f} us. The default observer's "
        f"callback on a quiet stream, measured in one process without a network: {cb_put.p50:.0f} us from its "
        f"entry to the estimate's put ({cb_put.p90:.0f} at p90), {cb_total.p50:.0f} us with the bookkeeping after "
        f"the put; the full per-sample path (decode, validate, propagate, encode) alone: {compute.p50:.0f} us "
        f"({compute.p90:.0f} at p90).",
        f"The wire codec per message (etpo.benchmarks.codec; samples of {codec['sample_bytes']:.0f} bytes): "
        f"checked decoder {codec['decode_checked']:.2f} us, batch of one {codec['decode_fast']:.2f} us, batch "
        f"decoder {codec['decode_batch']:.2f} us; estimate encoder {codec['encode_one']:.2f} us, batch of one "
        f"{codec['encode_fast']:.2f} us, batch encoder {codec['encode_batch']:.2f} us (batches of {CODEC_BATCH}).",
        f"Every sample by the full path (--engine sequential): {added_queued['p50']:.0f} us added at p50 "
        f"({added_queued['p90']:.0f} at p90, {added_queued['p99']:.0f} at p99).",
    ]
    out: dict[str, Any] = {
        "design_id": design.design_id,
        "plant": case.title,
        "samples": samples,
        "paths": paths,
        "added_us": added,
        "added_over_same_qos_us": added_qos,
        "added_queued_us": added_queued,
        "ratio_p50": etpo.p50 / floor.p50,
        "observer_compute_us": compute.to_dict(),
        "callback_to_put_us": cb_put.to_dict(),
        "callback_total_us": cb_total.to_dict(),
        "codec_us": codec,
        "target_added_p50_us": 100.0,
        "target_met": added["p50"] < 100,
        "overhead_lines": lines,
        # How the default observer handled the samples (in bulk or by the full path).
        "observer_paths": paths_taken,
        # The Zenoh configuration every process loaded (None: the services' own): its text, for the record.
        "zenoh_cfg": None if cfg is None else {"path": str(cfg), "text": Path(cfg).read_text()},
        "observer_idle_spin_us": float(idle_spin_us),
    }
    return out


def _paths_taken(summary: Path) -> dict[str, Any] | None:
    """The counters in an observer's summary that say which path its samples took."""
    try:
        data = json.loads(summary.read_text())
    except (OSError, ValueError):
        return None
    return dict(data.get("batch") or {})


def _measure(
    session: zenoh.Session,
    design: Design,
    session_id: int,
    payloads: list[bytes],
    samples: int,
    progress: Progress,
    stop: StopFlag,
) -> dict[str, list[float]]:
    ents = {
        "etpo": declare_sensor_entities(session, PLANT, session_id, cache=len(payloads)),
        "queued": declare_sensor_entities(session, PLANT_BEFORE, session_id, cache=len(payloads)),
    }
    waiters = {
        "callback": _Waiter(_ping_id),
        "thread": _Waiter(_ping_id),
        "advanced": _Waiter(_ping_id),
        "same_qos": _Waiter(_ping_id),
        "etpo": _Waiter(_estimate_seq),
        "queued": _Waiter(_estimate_seq),
    }
    pubs = {m: session.declare_publisher(PING + m) for m in ("callback", "thread")}
    for m in _ADVANCED:
        pubs[m] = sensor_like_publisher(session, PING + m, cache=len(payloads))
    subs = [session.declare_subscriber(PONG + m, waiters[m]) for m in ("callback", "thread", *_ADVANCED)]
    subs.append(session.declare_subscriber(f"etpo/{PLANT}/estimate", waiters["etpo"]))
    subs.append(session.declare_subscriber(f"etpo/{PLANT_BEFORE}/estimate", waiters["queued"]))
    size = len(payloads[0])
    lat: dict[str, list[float]] = {k: [] for k in waiters}
    next_seq = {"etpo": 0, "queued": 0}
    counter = 0
    try:
        time.sleep(1.0)  # declarations reach the router and the observer's history query completes
        for e in ents.values():
            e.status.put(status_payload(design, session_id, SensorState.START, -1, 0.0, 1e9))

        def once(path: str) -> float:
            nonlocal next_seq, counter
            w = waiters[path]
            if path in ents:
                ident = next_seq[path]
                data, pub = payloads[ident], ents[path].samples
                next_seq[path] += 1
            else:
                counter += 1
                ident, data, pub = counter, counter.to_bytes(8, "little") + bytes(size - 8), pubs[path]
            w.expect(ident)
            t0 = time.perf_counter_ns()
            pub.put(data)
            t1 = w.wait(_TIMEOUT)
            if t1 is None:
                raise ChildError(f"no reply on the {path} path within {_TIMEOUT:g} s (message {ident})")
            return (t1 - t0) / 1e3

        for path in lat:
            for _ in range(_WARMUP):
                once(path)
        per_round = max(1, samples // _ROUNDS)
        done = 0
        while done < samples and not stop.is_set():
            n = min(per_round, samples - done)
            for path in lat:
                lat[path].extend(once(path) for _ in range(n))
            done += n
            progress(f"  {done}/{samples} round trips per path")
        if stop.is_set():
            raise KeyboardInterrupt
    finally:
        for s in subs:
            s.undeclare()
        for p in pubs.values():
            p.undeclare()
        for e in ents.values():
            e.undeclare()
    return lat
