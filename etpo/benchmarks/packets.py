"""``etpo bench packets``: samples, bytes on the wire and accuracy per sampling policy, measured.

Three hosts in network namespaces (:class:`~etpo.benchmarks.netlab.NetLab`): ``etpo router`` on
the router host, ``etpo sensor`` on the sensor host, ``etpo observer`` (one per design) and an
estimate recorder on the observer host. The sensor host reaches only the router host, so every
byte the sensor exchanges crosses its veth link, whose interface counters
(``/sys/class/net/IF/statistics``, TCP offloads disabled so each segment counts once) give the
bytes and packets on the wire -- Zenoh's framing, TCP/IP and Ethernet headers, acknowledgements,
session set-up and keep-alives included.

For every case and policy (:mod:`etpo.benchmarks.cases`) one sensor session runs the scenario at
``speed = horizon / wall`` plant seconds per wall second; the counters are read just before the
sensor process is released (it was started earlier and waits with its imports done, see
:mod:`etpo.benchmarks.prewarm`) and just after it exits. Samples received, losses and the
observer's final status come from the observer's summary; the estimation error and the bracket
violations from every estimate it published (recorded on the observer host), against the true
state. The idle overhead (keep-alives of a connected sensor that sends nothing) is measured once,
on a sensor lingering after its last sample.

Offline cross-checks per run (pure, no network): :func:`design_tool.simulation.simulate` with the
same settings (event counts and IAE must agree), and the zero-order-hold Luenberger estimate of the
same transmissions (:func:`etpo.benchmarks.accuracy.zoh_luenberger`).
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from design_tool.simulation import simulate
from etpo.benchmarks.accuracy import Accuracy, point_accuracy, stream_accuracy, zoh_luenberger
from etpo.benchmarks.budget import DeadbandTuning, budget_period, tune_deadband
from etpo.benchmarks.cases import Case, PolicyRun, policy_runs
from etpo.benchmarks.netlab import Counters, NetLab, netns_unavailable_reason, remove_stale
from etpo.benchmarks.recorder import load_recording
from etpo.benchmarks.stats import fit_line
from etpo.processes import Child, ChildError
from shared.design_file import Design, save_design
from shared.errors import InputError
from shared.sensor_core import SampleSource
from shared.shutdown import StopFlag
from shared.wire import WireError, decode_estimate

__all__ = ["CasePlan", "PacketSettings", "RunResult", "plan_case", "run_packets"]

ROUTER_PORT = 7447
#: Dense-grid points per horizon of the observer's published estimates (as simulate()'s default grid).
GRID_POINTS = 2000
_READY = 60.0
_ENDED = 60.0

Progress = Callable[[str], None]


@dataclass(frozen=True)
class PacketSettings:
    """How the packet benchmark runs.

    Attributes
    ----------
    wall : float
        Wall seconds per sensor session; ``speed = horizon / wall``.
    idle_seconds : float
        Window of the idle-overhead measurement.
    linger : float
        Seconds a sensor keeps its session after its last sample (``etpo sensor --linger``).
    """

    wall: float
    idle_seconds: float
    linger: float = 0.5


@dataclass(frozen=True)
class CasePlan:
    """A case with its offline-prepared runs: the event budget and the tuned baselines."""

    case: Case
    budget: int
    deadband: DeadbandTuning
    runs: tuple[PolicyRun, ...]


@dataclass
class RunResult:
    """Everything measured for one policy of one case."""

    case: str
    tag: str
    label: str
    policy: str
    rule: str
    period: float
    deadband: float
    plant_id: str
    speed: float
    samples_sent: int = 0
    samples_received: int = 0
    lost: int = 0
    payload_bytes: int = 0
    status_bytes: int = 0
    wire: Counters = field(default_factory=lambda: Counters(0, 0, 0, 0))
    wall_seconds: float = 0.0
    observer_status: str = "none"
    estimates: int = 0
    accuracy: Accuracy | None = None
    zoh: Accuracy | None = None
    offline: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["wire"] = {**vars(self.wire), "bytes": self.wire.bytes, "packets": self.wire.packets}
        d["accuracy"] = None if self.accuracy is None else self.accuracy.to_dict()
        d["zoh"] = None if self.zoh is None else self.zoh.to_dict()
        return d


def plan_case(case: Case) -> CasePlan:
    """The event budget ``N`` (default rule, ``t0`` included) and the runs tuned to it (pure)."""
    n = sum(1 for _ in SampleSource(case.design))
    tuning = tune_deadband(case.design, n)
    return CasePlan(case, n, tuning, tuple(policy_runs(budget_period(case.horizon, n), tuning.deadband)))


def _plant_id(case: Case, run: PolicyRun) -> str:
    return f"{case.name}-{'p' if run.rule == 'paper' else 'd'}-{run.tag}"


def _design_of(case: Case, run: PolicyRun) -> Design:
    return case.literal if run.rule == "paper" else case.design


class _Lab:
    """The namespaces with a router and the estimate recorder running; every child stopped on close."""

    def __init__(self, workdir: Path, progress: Progress, stop: StopFlag) -> None:
        self.workdir = workdir
        self.progress = progress
        self.stop = stop
        self.children: list[Child] = []
        remove_stale()
        self.net = NetLab()
        try:
            self.sensor_ep = f"tcp/{NetLab.ROUTER_FOR_SENSOR}:{ROUTER_PORT}"
            self.observer_ep = f"tcp/{NetLab.ROUTER_FOR_OBSERVER}:{ROUTER_PORT}"
            router = self.spawn(
                "router",
                "router",
                ["-m", "etpo", "router", "-l", self.sensor_ep, "-l", self.observer_ep, "--no-multicast-scouting"],
            )
            self.ready(router, r"listening on")
            self.recording = workdir / "estimates.msgpack"
            self.recorder = self.spawn(
                "recorder",
                "observer",
                ["-m", "etpo.benchmarks.recorder", "-e", self.observer_ep, "--out", str(self.recording)],
            )
            self.ready(self.recorder, r"^ready")
        except BaseException:
            self.close()
            raise

    def spawn(self, name: str, host: str, python_args: list[str]) -> Child:
        argv = [*self.net.exec_prefix(host), sys.executable, *python_args]
        child = Child(name, argv, self.workdir / f"{name}.log")
        self.children.append(child)
        return child

    def ready(self, child: Child, pattern: str, timeout: float = _READY) -> None:
        if child.wait_for_line(pattern, timeout, self.stop) is None:
            raise KeyboardInterrupt

    def client(self, host: str) -> list[str]:
        ep = self.sensor_ep if host == "sensor" else self.observer_ep
        return ["-m", "client", "-e", ep, "--no-multicast-scouting"]

    def close(self) -> None:
        for child in reversed(self.children):
            child.stop()
        self.children.clear()
        self.net.close()


def _sensor_args(lab: _Lab, design_path: Path, plant_id: str, run: PolicyRun, speed: float, linger: float,
                 summary: Path) -> list[str]:  # fmt: skip
    return [
        "-m", "etpo.benchmarks.prewarm", "sensor", str(design_path), "--plant-id", plant_id,
        "--policy", run.policy, "--period", repr(run.period), "--deadband", repr(run.deadband),
        "--speed", repr(speed), "--linger", repr(linger), *lab.client("sensor"), "--summary", str(summary),
    ]  # fmt: skip


@dataclass
class _Pending:
    run: PolicyRun
    result: RunResult
    child: Child
    summary: Path
    linger: float


def _measure_run(lab: _Lab, p: _Pending, settings: PacketSettings, idle: dict[str, Any] | None) -> None:
    """Release the warm sensor and read the link counters around its session (and the idle rate)."""
    lab.ready(p.child, r"^warm")
    before = lab.net.counters("sensor")
    started = time.monotonic()
    os.kill(p.child.pid, signal.SIGUSR1)
    budget = settings.wall + p.linger + 60.0
    if idle is not None:
        # The observer has applied the END; the sensor lingers, connected and silent.
        lab.ready(lab.recorder, rf"^ended {re.escape(p.result.plant_id)}$", _ENDED + settings.wall)
        time.sleep(1.5)  # past the sporadic heartbeat that follows the last sample
        a = lab.net.counters("sensor")
        time.sleep(settings.idle_seconds)
        b = lab.net.counters("sensor")
        d = b - a
        idle.update(
            seconds=settings.idle_seconds,
            tx_bytes_per_s=d.tx_bytes / settings.idle_seconds,
            rx_bytes_per_s=d.rx_bytes / settings.idle_seconds,
            tx_packets_per_s=d.tx_packets / settings.idle_seconds,
            rx_packets_per_s=d.rx_packets / settings.idle_seconds,
            bytes_per_s=d.bytes / settings.idle_seconds,
        )
    rc = p.child.wait(budget, lab.stop)
    if lab.stop.is_set():
        raise KeyboardInterrupt
    if rc is None:
        raise ChildError(f"sensor {p.result.plant_id} did not finish within {budget:g} s: {p.child.tail()}")
    if rc != 0:
        raise ChildError(f"sensor {p.result.plant_id} failed with exit code {rc}: {p.child.tail()}")
    p.result.wire = lab.net.counters("sensor") - before
    p.result.wall_seconds = time.monotonic() - started
    summary = json.loads(p.summary.read_text())
    p.result.samples_sent = int(summary["samples_sent"])
    p.result.payload_bytes = int(summary["payload_bytes"])
    p.result.status_bytes = int(summary["status_bytes"])


def _run_case(
    lab: _Lab, plan: CasePlan, settings: PacketSettings, measure_idle: bool, idle: dict[str, Any]
) -> list[RunResult]:
    case = plan.case
    work = lab.workdir / case.name
    work.mkdir(exist_ok=True)
    speed = case.horizon / settings.wall
    paths = {"positive": work / "design.toml", "paper": work / "design-literal.toml"}
    save_design(case.design, paths["positive"])
    save_design(case.literal, paths["paper"])
    rate = GRID_POINTS / case.horizon
    observers = {}
    for rule, tag in (("positive", "d"), ("paper", "p")):
        observers[rule] = lab.spawn(
            f"{case.name}-observer-{tag}",
            "observer",
            ["-m", "etpo", "observer", str(paths[rule]), "--plants", f"etpo/{case.name}-{tag}-$*/y",
             "--publish-rate", repr(rate), *lab.client("observer"),
             "--summary", str(work / f"observer-{tag}.json")],
        )  # fmt: skip
    for child in observers.values():
        lab.ready(child, r"following ")

    def prepare(i: int) -> _Pending:
        run = plan.runs[i]
        pid = _plant_id(case, run)
        linger = settings.linger + (settings.idle_seconds + 4.0 if measure_idle and i == 0 else 0.0)
        summary = work / f"{pid}.sensor.json"
        child = lab.spawn(
            f"{pid}-sensor", "sensor", _sensor_args(lab, paths[run.rule], pid, run, speed, linger, summary)
        )
        result = RunResult(case.name, run.tag, run.label, run.policy, run.rule, run.period, run.deadband, pid, speed)
        return _Pending(run, result, child, summary, linger)

    results = []
    nxt = prepare(0)
    for i in range(len(plan.runs)):
        cur = nxt
        if i + 1 < len(plan.runs):
            nxt = prepare(i + 1)  # imports overlap with this run
        lab.progress(f"  {cur.result.plant_id}: {cur.run.label} at speed {speed:g}")
        _measure_run(lab, cur, settings, idle if measure_idle and i == 0 else None)
        results.append(cur.result)
        cur.child.stop()
    for rule, tag in (("positive", "d"), ("paper", "p")):
        observers[rule].stop()
        summary = json.loads((work / f"observer-{tag}.json").read_text())
        for r in results:
            plant = summary["plants"].get(r.plant_id)
            if r.rule == rule and plant is not None:
                r.samples_received = int(plant["received"].get("accepted", 0))
                r.lost = int(plant["lost"])
                r.observer_status = str(plant["status"])
    return results


def _evaluate(plan: CasePlan, results: list[RunResult], recording: dict[str, list[bytes]]) -> None:
    """Accuracy of what the observers published, and the offline cross-checks (pure)."""
    case = plan.case
    by_tag = {r.tag: r for r in plan.runs}
    for res in results:
        run = by_tag[res.tag]
        design = _design_of(case, run)
        messages = []
        for payload in recording.get(f"etpo/{res.plant_id}/estimate", []):
            try:
                messages.append(decode_estimate(payload, design_id=design.design_id, n_states=design.system.n))
            except WireError:
                continue
        res.estimates = len(messages)
        if messages:
            res.accuracy = stream_accuracy(design, messages)
        kw = {"policy": run.policy, "period": run.period, "deadband": run.deadband}
        sim = simulate(design, **kw)
        m = sim.metrics
        res.offline = {
            "transmissions": m.transmissions,
            "iae": m.iae,
            "max_error": m.max_error,
            "bracket_held": m.bracket_held,
            "guaranteed": m.guaranteed,
        }
        zoh = zoh_luenberger(design, sim.events, sim.t)
        res.zoh = point_accuracy(design, sim.t, zoh)


def run_packets(
    plans: list[CasePlan], settings: PacketSettings, *, progress: Progress, workdir: Path | None = None
) -> dict[str, Any]:
    """Run every plan's policies over the lab and return the report (JSON-serialisable).

    Raises
    ------
    InputError
        If network namespaces are not available (bytes on the wire cannot be measured).
    ChildError
        If a process fails or does not get ready.
    """
    reason = netns_unavailable_reason()
    if reason is not None:
        raise InputError(f"bytes on the wire are measured in network namespaces: {reason}")
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="etpo-bench-")
        workdir = Path(tmp.name)
    idle: dict[str, Any] = {}
    all_results: list[tuple[CasePlan, list[RunResult]]] = []
    try:
        with StopFlag() as stop:
            progress("starting the network-namespace lab (router, recorder)")
            lab = _Lab(workdir, progress, stop)
            try:
                offloads = lab.net.offloads_disabled
                for k, plan in enumerate(plans):
                    progress(f"{plan.case.title}: {len(plan.runs)} sensor sessions (budget {plan.budget} samples)")
                    all_results.append((plan, _run_case(lab, plan, settings, k == 0, idle)))
                lab.recorder.stop()
                recording = load_recording(lab.recording)
            finally:
                lab.close()
        progress("evaluating estimates against the true state")
        for plan, results in all_results:
            _evaluate(plan, results, recording)
    finally:
        if tmp is not None:
            tmp.cleanup()
    cases = []
    for plan, results in all_results:
        fit = fit_line([r.samples_sent for r in results], [r.wire.bytes for r in results])
        cases.append(
            {
                "case": plan.case.name,
                "title": plan.case.title,
                "example": plan.case.example,
                "alpha": plan.case.design.law.alpha,
                "beta": plan.case.design.law.beta,
                "design_id": plan.case.design.design_id,
                "L": plan.case.design.L.ravel().tolist(),
                "horizon": plan.case.horizon,
                "speed": results[0].speed if results else math.nan,
                "budget": plan.budget,
                "deadband": asdict(plan.deadband),
                "wire_fit": None if fit is None else fit.to_dict(),
                "rows": [r.to_dict() for r in results],
            }
        )
    return {
        "wire_method": "veth interface counters in network namespaces (sensor host's link, tx + rx)"
        + ("; TSO/GSO/GRO off" if offloads else "; offloads could not be disabled"),
        "settings": asdict(settings),
        "idle": idle,
        "cases": cases,
    }
