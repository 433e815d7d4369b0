"""Helpers of the fault tests: processes on loopback, an estimate recorder, offline references."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from service_procs import ServiceProcess, etpo_command, free_port

from etpo.shared.design_file import Design
from etpo.shared.event_law import Event
from etpo.shared.observer import BracketObserver
from etpo.shared.sensor_core import SampleSource
from etpo.shared.wire import EstimateMessage, EstimateStatus, WireError, decode_estimate, decode_sample
from etpo.shared.zenoh_session import config_from_args, open_session

__all__ = [
    "FAST_RETRY_JSON5",
    "GUARANTEED",
    "Lab",
    "Offline",
    "Recorder",
    "offline",
    "prewarmed",
    "release",
    "status_changes",
]

#: Clients reconnect every 0.1-0.5 s instead of Zenoh's 1-4 s back-off, so an outage of a
#: second is not followed by seconds of waiting (tune ``connect/retry`` the same way in production).
FAST_RETRY_JSON5 = "{connect: {retry: {period_init_ms: 100, period_max_ms: 500, period_increase_factor: 2}}}"
GUARANTEED = (EstimateStatus.GUARANTEED, EstimateStatus.ENDED)


@dataclass
class Offline:
    """What the sensor sends and where the observer ends, computed in this process."""

    events: list[Event]
    final: BracketObserver

    def estimate_after(self, seq: int, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(upper, lower)`` at ``t`` of an observer that applied samples ``0..seq``."""
        obs = BracketObserver(self.final.design)
        for ev in self.events[: seq + 1]:
            obs.apply(ev.t, ev.y)
        est = obs.estimate(t)
        return est.upper, est.lower


def offline(design: Design, x0: np.ndarray | None = None) -> Offline:
    d = design if x0 is None else design.with_scenario(design.scenario.with_overrides(x0=x0))
    events = list(SampleSource(d))
    obs = BracketObserver(d)
    for ev in events:
        obs.apply(ev.t, ev.y)
    obs.advance(d.scenario.horizon)
    return Offline(events, obs)


class Recorder:
    """Every estimate and sample published under ``etpo/**``, with its wall arrival time.

    The callback only appends; decoding happens when the test reads.
    """

    def __init__(self, session: zenoh.Session) -> None:
        self._lock = threading.Lock()
        self.estimates: list[tuple[float, str, bytes]] = []
        self.samples: list[tuple[float, str, bytes]] = []
        self._subs = [
            session.declare_subscriber("etpo/*/estimate", self._keep(self.estimates)),
            session.declare_subscriber("etpo/*/y", self._keep(self.samples)),
        ]

    def _keep(self, into: list) -> Callable[[zenoh.Sample], None]:
        def cb(sample: zenoh.Sample) -> None:
            with self._lock:
                into.append((time.time(), str(sample.key_expr), sample.payload.to_bytes()))

        return cb

    def _decoded(self, seen: list, key: str, decode: Callable[[bytes], Any]) -> list[tuple[float, Any]]:
        """``(wall, decode(payload))`` of what was seen on ``key``; payloads that do not decode are skipped."""
        with self._lock:
            items = [(w, p) for w, k, p in seen if k == key]
        out = []
        for w, p in items:
            try:
                out.append((w, decode(p)))
            except WireError:
                continue
        return out

    def estimates_of(self, plant: str, design: Design) -> list[tuple[float, EstimateMessage]]:
        return self._decoded(
            self.estimates,
            f"etpo/{plant}/estimate",
            lambda p: decode_estimate(p, design_id=design.design_id, n_states=design.system.n),
        )

    def sample_sessions(self, plant: str, design: Design) -> list[tuple[float, int, int]]:
        """``(wall, session, seq)`` of the samples seen on the plant's key."""
        decoded = self._decoded(
            self.samples,
            f"etpo/{plant}/y",
            lambda p: decode_sample(p, design_id=design.design_id, n_outputs=design.system.r),
        )
        return [(w, ws.session, ws.event.seq) for w, ws in decoded]

    def wait_for(self, plant: str, design: Design, pred: Callable[[EstimateMessage], bool], timeout: float) -> float:
        """Wall time of the first estimate of ``plant`` satisfying ``pred`` (waits for it)."""
        deadline = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < deadline:
            ests = self.estimates_of(plant, design)
            for w, m in ests[seen:]:
                if pred(m):
                    return w
            seen = len(ests)
            time.sleep(0.02)
        raise AssertionError(f"no estimate of {plant} as expected within {timeout} s")

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def prewarmed(args: Sequence[str], name: str) -> ServiceProcess:
    """``etpo ARGS`` started with its imports done, waiting for :func:`release` (see
    :mod:`etpo.benchmarks.prewarm`): a restart then takes the time of a restart, not of an import."""
    p = ServiceProcess([sys.executable, "-m", "etpo.benchmarks.prewarm", *args], name)
    p.wait_for_line("^warm", 60)
    return p


def release(p: ServiceProcess) -> None:
    p.proc.send_signal(signal.SIGUSR1)


class Lab:
    """A router on a fixed loopback port, the processes of one test, and a recorder session.

    Everything started here is stopped at :meth:`close`, whatever happened.
    """

    def __init__(self, tmp: Path, *, retry: bool = True) -> None:
        self.tmp = tmp
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.procs: list[ServiceProcess] = []
        self.cfg = tmp / "fast-retry.json5"
        self.cfg.write_text(FAST_RETRY_JSON5)
        self.retry = retry
        self.router = self.start_router()
        flags = argparse.Namespace(
            mode="client",
            connect=[self.endpoint],
            listen=[],
            cfg=str(self.cfg) if retry else None,
            no_multicast_scouting=True,
        )
        self.session = open_session(config_from_args(flags), "test session")
        self.recorder = Recorder(self.session)

    def client(self, endpoint: str | None = None) -> list[str]:
        cfg = ["--cfg", str(self.cfg)] if self.retry else []
        return ["-m", "client", "-e", endpoint or self.endpoint, "--no-multicast-scouting", *cfg]

    def spawn(self, cmd: Sequence[str], name: str) -> ServiceProcess:
        p = ServiceProcess(cmd, name)
        self.procs.append(p)
        return p

    def etpo(self, name: str, *args: str) -> ServiceProcess:
        return self.spawn(etpo_command(*args), name)

    def start_router(self) -> ServiceProcess:
        r = self.etpo("router", "router", "-l", self.endpoint, "--no-multicast-scouting")
        r.wait_for_line("listening on", 30)
        return r

    def observer(self, name: str, design: Path, *args: str, summary: bool = True) -> ServiceProcess:
        extra = ["--summary", str(self.summary_path(name))] if summary else []
        p = self.etpo(name, "observer", str(design), *self.client(), *extra, *args)
        p.wait_for_line("following ", 30)
        return p

    def sensor(
        self, name: str, design: Path, *args: str, endpoint: str | None = None, warm: bool = False
    ) -> ServiceProcess:
        """``etpo sensor``; with ``warm`` it is :func:`prewarmed` and waits for :func:`release`."""
        argv = ["sensor", str(design), *self.client(endpoint), "--summary", str(self.summary_path(name)), *args]
        if not warm:
            return self.etpo(name, *argv)
        p = prewarmed(argv, name)
        self.procs.append(p)
        return p

    def summary_path(self, name: str) -> Path:
        return self.tmp / f"{name}.json"

    def summary(self, name: str) -> dict:
        return json.loads(self.summary_path(name).read_text())

    def close(self) -> None:
        try:
            self.recorder.close()
            self.session.close()
        finally:
            for p in reversed(self.procs):
                p.stop(timeout=10)


def status_changes(ests: list[tuple[float, EstimateMessage]]) -> list[tuple[float, float, str]]:
    """``(wall, t, status)`` at every change of status."""
    out: list[tuple[float, float, str]] = []
    for w, m in ests:
        if not out or out[-1][2] != m.status.label:
            out.append((w, m.t, m.status.label))
    return out
