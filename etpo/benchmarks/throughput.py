"""``etpo bench throughput``: samples per second through one observer process, for N plants.

Processes on loopback: ``etpo router``; one observer (``etpo observer --plants 'etpo/tp-$*/y'
--publish-rate 0 --until-end``: one estimate per sample, the per-sample work alone) with either
engine: ``--engine sequential`` (one sample at a time, the reference path) or ``--engine batched``
(the default, :mod:`etpo.observer_service.batch`); one load generator (:mod:`etpo.benchmarks.loadgen`) hosting the
N plants' sensors. This process subscribes to every estimate (a Rust-side FIFO: no Python per
message while measuring) and reads them afterwards.

Steady state only: the generator first creates every plant (START and first sample; the
observer builds each plant's state then), and the measurement starts when it is released.
Throughput is ``samples / (t_last - t_start)``: ``t_start`` is when the generator began the steady
stream, ``t_last`` the router's timestamp (HLC, wall clock) on the last estimate of the steady
stream; every sample must have produced its estimate. The observer's CPU (user + system: from
``/proc`` when the stream starts, from ``wait4`` when it exits after the last END) gives the CPU
per sample; memory is its resident set before the stream and its peak (``VmHWM``, which
includes any backlog queued in the observer).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from etpo.benchmarks.cases import make_case
from etpo.benchmarks.stats import ProcessUsage, process_usage
from etpo.processes import Child, ChildError, etpo_argv, free_port
from etpo.shared.design_file import save_design
from etpo.shared.shutdown import StopFlag
from etpo.shared.wire import EstimateStatus
from etpo.shared.zenoh_session import config_from_args, open_session

__all__ = ["run_throughput"]

PREFIX = "tp"
_SEQ, _STATUS = 3, 5
_READY = 120.0
#: The sequential engine handles many times fewer samples per second: it is measured on this share.
SEQUENTIAL_SHARE = 5

Progress = Callable[[str], None]

#: Zenoh closes a transport when a message sent with congestion control BLOCK cannot be queued
#: for ``wait_before_close`` (5 s by default): a flood that keeps the router's queue towards a
#: slower observer full for that long would drop the observer's (and then the generator's)
#: session. The benchmark floods on purpose, so router, observer and generator wait 10 minutes.
#: Estimates are published with congestion control DROP: a put that finds the queue full for
#: ``wait_before_drop`` (1 ms by default) is dropped, and a batch of 4,096 estimates can do that
#: (2,783 of 2,999 arrived in one quick run). The benchmark checks that every sample's estimate
#: arrives, so here a full queue holds the observer (and the router) up to 1 s instead.
FLOOD_CONFIG = (
    "{transport: {link: {tx: {queue: {congestion_control: "
    "{block: {wait_before_close: 600000000}, drop: {wait_before_drop: 1000000}}}}}}}\n"
)


def _wait(cond: Callable[[], bool], timeout: float, stop: StopFlag, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if stop.wait(0.05):
            raise KeyboardInterrupt
        if time.monotonic() > deadline:
            raise ChildError(f"{what} within {timeout:g} s")


def _wait_exit(child: Child, stop: StopFlag, what: str, timeout: float = 600.0) -> ProcessUsage:
    """Reap ``child`` with ``wait4``: its exact CPU time at exit, and its peak resident set.

    The peak is ``VmHWM`` polled from ``/proc`` while it runs: ``ru_maxrss`` would include the
    resident set this (forking) process had when it started the child.
    """
    deadline = time.monotonic() + timeout
    peak = 0
    while True:
        with contextlib.suppress(OSError):  # gone between the poll and the read: wait4 reaps it next
            peak = max(peak, process_usage(child.pid).peak_rss_bytes)
        pid, status, ru = os.wait4(child.pid, os.WNOHANG)
        if pid:
            child.proc.returncode = os.waitstatus_to_exitcode(status)
            return ProcessUsage(ru.ru_utime + ru.ru_stime, 0, peak)
        if stop.wait(0.05):
            raise KeyboardInterrupt
        if time.monotonic() > deadline:
            raise ChildError(what)


def _one(
    workdir: Path, design_path: Path, plants: int, samples: int, variant: str, progress: Progress, stop: StopFlag
) -> dict[str, Any]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    client = ["-m", "client", "-e", endpoint, "--no-multicast-scouting"]
    tag = f"{variant}-{plants}"
    children: list[Child] = []

    def start(name: str, argv: list[str], ready: str) -> Child:
        c = Child(name, argv, workdir / f"{tag}-{name}.log")
        children.append(c)
        if c.wait_for_line(ready, _READY, stop) is None:
            raise KeyboardInterrupt
        return c

    session = None
    cfg = workdir / "zenoh-flood.json5"
    cfg.write_text(FLOOD_CONFIG)
    try:
        start(
            "router", etpo_argv("router", "-l", endpoint, "--no-multicast-scouting", "--cfg", str(cfg)), "listening on"
        )
        pre = [sys.executable, "-m", "etpo.benchmarks.prewarm"]
        observer = start(
            "observer",
            [*pre, "observer", str(design_path), "--engine", variant, "--plants", f"etpo/{PREFIX}-$*/y",
             "--publish-rate", "0", "--gap-timeout", "60", "--until-end", "--max-plants", str(max(plants, 1)),
             "--summary", str(workdir / f"{tag}-observer.json"), "--cfg", str(cfg), *client],
            "^warm",
        )  # fmt: skip
        os.kill(observer.pid, signal.SIGUSR1)
        observer.wait_for_line("following ", _READY, stop)
        flags = argparse.Namespace(mode="client", connect=[endpoint], listen=[], cfg=None, no_multicast_scouting=True)
        session = open_session(config_from_args(flags), "throughput driver's Zenoh session")
        capacity = samples + 20 * plants + 1000
        sub = session.declare_subscriber(f"etpo/{PREFIX}-$*/estimate", zenoh.handlers.FifoChannel(capacity))
        gen = start(
            "loadgen",
            [sys.executable, "-m", "etpo.benchmarks.loadgen", "-e", endpoint, "--design", str(design_path),
             "--prefix", PREFIX, "--plants", str(plants), "--samples", str(samples), "--cfg", str(cfg)],
            "^warm",
        )  # fmt: skip
        # Every plant exists in the observer (its first sample applied) before the clock starts.
        _wait(
            lambda: observer.log_text().count("now following plant") >= plants,
            _READY,
            stop,
            f"the observer did not create its {plants} plants",
        )
        time.sleep(0.5 + plants * 1e-3)
        before = process_usage(observer.pid)
        os.kill(gen.pid, signal.SIGUSR1)
        m = gen.wait_for_line(r"^\{.*\}$", 600.0, stop)
        if m is None:
            raise KeyboardInterrupt
        report = json.loads(m.group(0))
        usage = _wait_exit(observer, stop, f"the {variant} observer did not finish {plants} plants within 600 s")
        if observer.proc.returncode != 0:
            raise ChildError(f"the {variant} observer failed ({observer.proc.returncode}): {observer.tail()}")
        t_last, steady, ended = _read_estimates(sub)
        sub.undeclare()
    finally:
        if session is not None:
            session.close()
        for c in reversed(children):
            c.stop()
    summary = json.loads((workdir / f"{tag}-observer.json").read_text())
    accepted = sum(p["received"].get("accepted", 0) for p in summary["plants"].values())
    window = t_last - report["t_start"]
    n = report["samples"]
    cpu = usage.cpu_seconds - before.cpu_seconds
    return {
        "observer": variant,
        "plants": plants,
        "samples": n,
        "accepted": accepted - plants,  # the first sample of each plant came before the window
        "estimates": steady,
        "ended": ended,
        "window_s": window,
        "send_s": report["t_sent"] - report["t_start"],
        "samples_per_s": n / window if window > 0 else math.nan,
        "cpu_seconds": cpu,
        "cpu_us_per_sample": 1e6 * cpu / n,
        "cpu_share": cpu / window if window > 0 else math.nan,
        "rss_before_bytes": before.rss_bytes,
        "peak_rss_bytes": usage.peak_rss_bytes,
        # The observer finished within 5 % of the time the generator took to send: it kept up.
        "generator_limited": window < 1.05 * (report["t_sent"] - report["t_start"]),
        "batch": summary.get("batch"),
        # Every sample applied and every plant ended; otherwise samples_per_s is not a throughput.
        "complete": accepted - plants == n and ended == plants,
    }


def _read_estimates(sub: Any) -> tuple[float, int, int]:
    """``(router time of the last steady estimate, samples with an estimate, plants ended)`` from the FIFO.

    A sample's estimate carries its sequence number; status changes publish the same number
    again, so samples are counted as distinct ``(plant, seq)`` pairs with ``seq >= 1``.
    """
    t_last, seen, ended = -math.inf, set(), 0
    while (sample := sub.try_recv()) is not None:
        fields = msgpack.unpackb(sample.payload.to_bytes())
        if fields[_STATUS] == EstimateStatus.ENDED:
            ended += 1
            continue
        if fields[_SEQ] >= 1:
            seen.add((str(sample.key_expr), fields[_SEQ]))
            if sample.timestamp is not None:
                t_last = max(t_last, sample.timestamp.get_time().timestamp())
    return t_last, len(seen), ended


def run_throughput(
    *, plants: list[int], samples: int, variants: list[str], progress: Progress, workdir: Path | None = None
) -> dict[str, Any]:
    """One measurement per plant count and observer variant; the report with every row."""
    case = make_case("three_tank", 0.5)
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="etpo-bench-throughput-")
        workdir = Path(tmp.name)
    design_path = workdir / "design.toml"
    save_design(case.design, design_path)
    rows = []
    try:
        with StopFlag() as stop:
            for n in plants:
                for variant in variants:
                    count = samples if variant == "batched" else max(samples // SEQUENTIAL_SHARE, 2 * n)
                    progress(f"{variant} observer, {n} plant(s), {count} samples")
                    row = _one(workdir, design_path, n, count, variant, progress, stop)
                    progress(
                        f"  {row['samples_per_s']:.0f} samples/s, {row['cpu_us_per_sample']:.1f} us CPU per sample, "
                        f"peak RSS {row['peak_rss_bytes'] / 1e6:.0f} MB"
                    )
                    rows.append(row)
    finally:
        if tmp is not None:
            tmp.cleanup()
    target = [r for r in rows if r["plants"] in (1, 3)]
    notes = [
        f"Design: {case.title} (n = {case.design.system.n} states, r = {case.design.system.r} output), "
        f"design {case.design.design_id}; one estimate per sample (--publish-rate 0).",
        "Target: at least 50,000 samples/s through one observer process for n = 3: "
        + ", ".join(f"{r['observer']} {r['samples_per_s']:.0f}/s at {r['plants']} plant(s)" for r in target)
        + ".",
    ]
    broken = [r for r in rows if not r["complete"]]
    if broken:
        notes.append(
            "INCOMPLETE rows (not a throughput: fewer samples applied than sent, or plants not ended): "
            + ", ".join(f"{r['observer']} at {r['plants']} plants ({r['accepted']} of {r['samples']})" for r in broken)
            + ". Under a flood far beyond the observer's rate the router can drop the generator's session "
            "(docs/benchmarks.md)."
        )
    return {"design_id": case.design.design_id, "rows": rows, "notes": notes}
