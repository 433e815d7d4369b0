"""``etpo bench packets``: samples, bytes on the wire and accuracy per sampling policy, measured.

Three hosts in network namespaces (:class:`~etpo.benchmarks.netlab.NetLab`): ``etpo router`` on
the router host, ``etpo sensor`` on the sensor host, ``etpo observer`` (one per design) and an
estimate recorder on the observer host. The sensor host reaches only the router host, so every
byte the sensor exchanges crosses its veth link, whose interface counters
(``/sys/class/net/IF/statistics``, TCP offloads disabled so each segment counts once) give the
bytes and packets on the wire -- Zenoh's framing, TCP/IP and Ethernet headers, acknowledgements,
session set-up and keep-alives included.

Without namespaces (not root, no iproute2; or ``PacketSettings.wire = "loopback"``) the same three
hosts run on 127.0.0.1 (:class:`~etpo.benchmarks.tcp_meter.LoopbackLab`) and the sensor connects
through an in-process counting relay: bytes at the TCP payload level (Zenoh's framing, handshake
and keep-alives, no IP/TCP headers or acknowledgements) and recv() chunks instead of packets. Both
labs share one small interface (:class:`WireLab`), so one code path runs either; the report's
``wire_mode``, ``wire_method`` and ``wire_counts`` say which one measured.

For every case and policy (:mod:`etpo.benchmarks.cases`) one sensor session runs the scenario at
``speed = horizon / wall`` plant seconds per wall second; the counters are read just before the
sensor process is released (it was started earlier and waits with its imports done, see
:mod:`etpo.benchmarks.prewarm`) and just after it exits. Samples received, losses and the
observer's final status come from the observer's summary; the estimation error and the bracket
violations from every estimate it published (recorded on the observer host), against the true
state. The idle overhead (keep-alives of a connected sensor that sends nothing) is measured once,
on a sensor lingering after its last sample.

Offline cross-checks per run (pure, no network): :func:`etpo.design_tool.simulation.simulate` with the
same settings (event counts and IAE must agree), and the zero-order-hold Luenberger estimate of the
same transmissions (:func:`etpo.benchmarks.accuracy.zoh_luenberger`).
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

from etpo.benchmarks.accuracy import Accuracy, point_accuracy, stream_accuracy, zoh_luenberger
from etpo.benchmarks.budget import DeadbandTuning, budget_period, tune_deadband
from etpo.benchmarks.cases import Case, PolicyRun, policy_runs
from etpo.benchmarks.netlab import Counters, NetLab, netns_unavailable_reason, remove_stale
from etpo.benchmarks.recorder import load_recording
from etpo.benchmarks.stats import fit_line
from etpo.benchmarks.tcp_meter import LoopbackLab
from etpo.design_tool.simulation import simulate
from etpo.processes import Child, ChildError
from etpo.shared.design_file import Design, save_design
from etpo.shared.errors import InputError
from etpo.shared.sensor_core import SampleSource
from etpo.shared.shutdown import StopFlag
from etpo.shared.wire import WireError, decode_estimate

__all__ = ["WIRE_MODES", "CasePlan", "PacketSettings", "RunResult", "WireLab", "plan_case", "run_packets"]

#: ``PacketSettings.wire``: namespaces if they can be used, else loopback; or either one, forced.
WIRE_MODES = ("auto", "netns", "loopback")
#: Dense-grid points per horizon of the observer's published estimates (as simulate()'s default grid).
GRID_POINTS = 2000
_READY = 60.0
_ENDED = 60.0
#: Seconds an observer may take to stop cleanly (undeclare, close, write its summary).
_STOP = 30.0

Progress = Callable[[str], None]


class WireLab(Protocol):
    """What the benchmark needs of a lab: where the hosts run and connect, and the sensor's counters.

    Implemented by :class:`~etpo.benchmarks.netlab.NetLab` (veth counters, packets) and
    :class:`~etpo.benchmarks.tcp_meter.LoopbackLab` (relay counters, recv() chunks).
    """

    #: ``"netns"`` or ``"loopback"``.
    wire_mode: str
    #: What the ``*_packets`` fields of :meth:`counters` count: ``"packets"`` or ``"chunks"``.
    count_unit: str

    @property
    def wire_method(self) -> str:
        """One line for the report: what the counters measure."""
        ...

    @property
    def router_listen(self) -> tuple[str, ...]:
        """Endpoints the router listens on."""
        ...

    def endpoint(self, host: str) -> str:
        """The router endpoint a client on ``host`` connects to."""
        ...

    def exec_prefix(self, host: str) -> list[str]:
        """Prefix of a command that runs it on ``host``."""
        ...

    def counters(self, host: str = "sensor") -> Counters:
        """Cumulative counters of the sensor's traffic (tx: sent by the sensor)."""
        ...

    def close(self) -> None:
        """Release everything the lab holds (idempotent)."""
        ...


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
    wire : str
        How bytes are counted (:data:`WIRE_MODES`): ``"netns"`` (veth counters in network
        namespaces, root), ``"loopback"`` (a counting TCP relay on 127.0.0.1, no root) or
        ``"auto"`` (namespaces when available, else loopback).
    """

    wall: float
    idle_seconds: float
    linger: float = 0.5
    wire: str = "auto"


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
    #: Every payload byte the sensor sent: samples, and status messages (START, ATTEST, END).
    payload_bytes: int = 0
    sample_bytes: int = 0
    status_bytes: int = 0
    attestations: int = 0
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


def _design_of(case: Case, run: PolicyRun) -> Design:
    return case.literal if run.rule == "paper" else case.design


def _open_wire(mode: str, progress: Progress) -> WireLab:
    """The lab for ``mode`` (:data:`WIRE_MODES`); ``auto`` falls back to loopback and says why.

    Raises
    ------
    InputError
        If ``mode`` is unknown, or is ``"netns"`` and namespaces are not available.
    """
    if mode not in WIRE_MODES:
        raise InputError(f"wire mode {mode!r}: expected one of {', '.join(WIRE_MODES)}")
    reason = None if mode == "loopback" else netns_unavailable_reason()
    if mode == "netns" and reason is not None:
        raise InputError(f"--wire netns: network namespaces are not available: {reason}")
    if mode == "loopback" or reason is not None:
        if reason is not None:
            progress(f"no network namespaces ({reason}): counting TCP payload through a loopback relay instead")
        progress("starting the loopback lab (relay, router, recorder)")
        return LoopbackLab()
    progress("starting the network-namespace lab (router, recorder)")
    remove_stale()
    return NetLab()


class _Lab:
    """A wire lab with a router and the estimate recorder running; every child and the lab closed on close.

    Takes ownership of ``net`` (closed by :meth:`close`, also when start-up fails).
    """

    def __init__(self, net: WireLab, workdir: Path, progress: Progress, stop: StopFlag) -> None:
        self.net = net
        self.workdir = workdir
        self.progress = progress
        self.stop = stop
        self.children: list[Child] = []
        try:
            self.sensor_ep = net.endpoint("sensor")
            self.observer_ep = net.endpoint("observer")
            listen = [a for ep in net.router_listen for a in ("-l", ep)]
            router = self.spawn("router", "router", ["-m", "etpo", "router", *listen, "--no-multicast-scouting"])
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
        argv = [*self.net.exec_prefix(host), sys.executable, "-P", *python_args]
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


#: Seconds the recorder gets to write its file and close its session after SIGTERM.
_RECORDER_STOP = 30.0


def _stop_recorder(lab: _Lab) -> dict[str, list[bytes]]:
    """Stop the recorder and read what it wrote; a recorder that wrote nothing is a :class:`ChildError`."""
    rc = lab.recorder.stop(timeout=_RECORDER_STOP)
    if not lab.recording.is_file():
        raise ChildError(f"the estimate recorder wrote no recording (exit code {rc}): {lab.recorder.tail()}")
    return load_recording(lab.recording)


@dataclass
class _Session:
    """One sensor process of the benchmark, started early (warm) and measured when its turn comes."""

    plan: CasePlan
    run: PolicyRun
    result: RunResult
    child: Child
    summary: Path
    idle: bool


class _CaseObservers:
    """The two observers of a case (default and literal design), started ahead of the case's turn."""

    def __init__(self, lab: _Lab, plan: CasePlan) -> None:
        case = plan.case
        self.work = lab.workdir / case.name
        self.work.mkdir(exist_ok=True)
        self.paths = {"positive": self.work / "design.toml", "paper": self.work / "design-literal.toml"}
        # Only the designs the plan's runs load (the idle session loads the default one): a law of
        # another kind than relative has no literal rule (etpo bench accuracy runs such plans).
        rules = {"positive", *(run.rule for run in plan.runs)}
        save_design(case.design, self.paths["positive"])
        if "paper" in rules:
            save_design(case.literal, self.paths["paper"])
        rate = GRID_POINTS / case.horizon
        self.children: dict[str, Child] = {}
        for rule, tag in (rt for rt in _RULE_TAGS if rt[0] in rules):
            self.children[rule] = lab.spawn(
                f"{case.name}-observer-{tag}",
                "observer",
                ["-m", "etpo", "observer", str(self.paths[rule]), "--plants", f"etpo/{case.name}-{tag}-$*/y",
                 "--publish-rate", repr(rate), *lab.client("observer"),
                 "--summary", str(self.work / f"observer-{tag}.json")],
            )  # fmt: skip

    def wait_ready(self, lab: _Lab) -> None:
        for child in self.children.values():
            lab.ready(child, r"following ")

    def finish(self, results: list[RunResult], progress: Progress) -> None:
        """Stop both observers and copy what they saw of each run into ``results``.

        An observer that does not stop within :data:`_STOP` seconds is killed; its runs then take
        the samples received from the estimates it published (one per applied sample, numbered).
        """
        for child in self.children.values():
            child.proc.send_signal(signal.SIGTERM)
        for rule, tag in _RULE_TAGS:
            child = self.children.get(rule)
            if child is None:
                continue
            try:
                child.proc.wait(timeout=_STOP)
            except subprocess.TimeoutExpired:
                child.stop()  # a second SIGTERM ends a stuck shutdown (etpo.shared.shutdown)
            path = self.work / f"observer-{tag}.json"
            mine = [r for r in results if r.rule == rule]
            if not path.is_file():
                progress(f"  warning: {child.name} did not stop cleanly within {_STOP:g} s (exit code "
                         f"{child.proc.returncode}); its counts come from its estimates")  # fmt: skip
                for r in mine:
                    r.samples_received, r.observer_status = _FROM_ESTIMATES, "observer killed at stop"
                continue
            summary = json.loads(path.read_text())
            for r in mine:
                plant = summary["plants"].get(r.plant_id)
                if plant is not None:
                    r.samples_received = int(plant["received"].get("accepted", 0))
                    r.lost = int(plant["lost"])
                    r.observer_status = str(plant["status"])


#: ``samples_received`` placeholder: count the applied samples in the recorded estimates instead.
_FROM_ESTIMATES = -1
_RULE_TAGS = (("positive", "d"), ("paper", "p"))


def _start_session(lab: _Lab, obs: _CaseObservers, plan: CasePlan, run: PolicyRun, settings: PacketSettings,
                   idle: bool) -> _Session:  # fmt: skip
    case = plan.case
    pid = f"{case.name}-{'p' if run.rule == 'paper' else 'd'}-{run.tag}"
    speed = case.horizon / settings.wall
    # The idle session lingers through the idle window (it is cut short with SIGTERM after it).
    linger = settings.linger + (settings.idle_seconds + 30.0 if idle else 0.0)
    summary = obs.work / f"{pid}.sensor.json"
    args = [
        "-m", "etpo.benchmarks.prewarm", "sensor", str(obs.paths[run.rule]), "--plant-id", pid,
        "--policy", run.policy, "--period", repr(run.period), "--deadband", repr(run.deadband),
        "--speed", repr(speed), "--linger", repr(linger), *lab.client("sensor"), "--summary", str(summary),
    ]  # fmt: skip
    child = lab.spawn(f"{pid}-sensor", "sensor", args)
    result = RunResult(case.name, run.tag, run.label, run.policy, run.rule, run.period, run.deadband, pid, speed)
    return _Session(plan, run, result, child, summary, idle)


def _measure(lab: _Lab, s: _Session, settings: PacketSettings) -> dict[str, float]:
    """Release the warm sensor and read the link counters around its session.

    For the idle session, the counters over ``idle_seconds`` of its linger (connected, silent,
    after the heartbeat that follows the last sample) are the result; it is then stopped.
    """
    lab.ready(s.child, r"^warm")
    before = lab.net.counters("sensor")
    started = time.monotonic()
    os.kill(s.child.pid, signal.SIGUSR1)
    idle: dict[str, float] = {}
    if s.idle:
        lab.ready(lab.recorder, rf"^ended {re.escape(s.result.plant_id)}$", _ENDED + settings.wall)
        time.sleep(1.5)  # past the sporadic heartbeat (0.5 s) that follows the last sample
        a = lab.net.counters("sensor")
        time.sleep(settings.idle_seconds)
        d = lab.net.counters("sensor") - a
        w = settings.idle_seconds
        idle = {
            "seconds": w,
            "tx_bytes_per_s": d.tx_bytes / w,
            "rx_bytes_per_s": d.rx_bytes / w,
            "tx_packets_per_s": d.tx_packets / w,
            "rx_packets_per_s": d.rx_packets / w,
            "bytes_per_s": d.bytes / w,
        }
        s.child.stop()
    budget = settings.wall + settings.linger + 60.0
    rc = s.child.wait(budget, lab.stop)
    if lab.stop.is_set():
        raise KeyboardInterrupt
    if rc is None:
        raise ChildError(f"sensor {s.result.plant_id} did not finish within {budget:g} s: {s.child.tail()}")
    if rc != 0:
        raise ChildError(f"sensor {s.result.plant_id} failed with exit code {rc}: {s.child.tail()}")
    s.result.wire = lab.net.counters("sensor") - before
    s.result.wall_seconds = time.monotonic() - started
    summary = json.loads(s.summary.read_text())
    s.result.samples_sent = int(summary["samples_sent"])
    # Attestations are the price of "silence is checked" (issue 17): they count, with every status message.
    s.result.sample_bytes = int(summary["payload_bytes"])
    s.result.status_bytes = int(summary["status_bytes"])
    s.result.attestations = int(summary.get("attestations", 0))
    s.result.payload_bytes = s.result.sample_bytes + s.result.status_bytes
    return idle


#: The extra session whose linger gives the idle overhead (not a row of any table).
IDLE_RUN = PolicyRun("idle", "idle overhead", "event")


def _run_all(lab: _Lab, plans: list[CasePlan], settings: PacketSettings) -> tuple[list[list[RunResult]], dict]:
    """Every session of every plan, one after the other; the next one is always started (warm) early."""
    order = [(k, IDLE_RUN) for k in range(min(1, len(plans)))]
    order += [(k, run) for k, plan in enumerate(plans) for run in plan.runs]
    observers: dict[int, _CaseObservers] = {}
    results: list[list[RunResult]] = [[] for _ in plans]
    idle: dict[str, float] = {}
    ready: set[int] = set()

    def observers_of(k: int) -> _CaseObservers:
        if k not in observers:
            observers[k] = _CaseObservers(lab, plans[k])
        return observers[k]

    def start(i: int) -> _Session:
        k, run = order[i]
        return _start_session(lab, observers_of(k), plans[k], run, settings, run is IDLE_RUN)

    nxt = start(0)
    for i in range(len(order)):
        cur = nxt
        k = order[i][0]
        if k + 1 < len(plans):
            observers_of(k + 1)  # the next case's observers start while this case runs
        if k not in ready:
            lab.progress(
                f"{plans[k].case.title}: {len(plans[k].runs)} sensor sessions (budget {plans[k].budget} samples)"
            )
            observers[k].wait_ready(lab)
            ready.add(k)
        if i + 1 < len(order):
            nxt = start(i + 1)
        if cur.idle:
            lab.progress(f"  idle overhead: a {settings.idle_seconds:g} s window of a lingering sensor")
        else:
            lab.progress(f"  {cur.result.plant_id}: {cur.run.label} at speed {cur.result.speed:g}")
        idle = _measure(lab, cur, settings) or idle
        if not cur.idle:
            results[k].append(cur.result)
        last_of_case = i + 1 == len(order) or order[i + 1][0] != k
        if last_of_case:
            observers.pop(k).finish(results[k], lab.progress)
    return results, idle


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
        if res.samples_received == _FROM_ESTIMATES:
            res.samples_received = len({m.seq for m in messages if m.seq >= 0})
            res.lost = res.samples_sent - res.samples_received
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

    The lab is chosen by ``settings.wire`` (see :class:`PacketSettings`); the report's
    ``wire_mode``, ``wire_method`` and ``wire_counts`` (``"packets"`` or ``"chunks"``: what the
    ``*_packets`` fields of every ``wire`` and of ``idle`` count) say which one measured.

    Raises
    ------
    InputError
        If ``settings.wire`` is unknown, or is ``"netns"`` and namespaces are not available.
    ChildError
        If a process fails or does not get ready.
    """
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="etpo-bench-")
        workdir = Path(tmp.name)
    all_results: list[tuple[CasePlan, list[RunResult]]] = []
    try:
        with StopFlag() as stop:
            lab = _Lab(_open_wire(settings.wire, progress), workdir, progress, stop)
            try:
                wire = {"wire_mode": lab.net.wire_mode, "wire_method": lab.net.wire_method,
                        "wire_counts": lab.net.count_unit}  # fmt: skip
                per_plan, idle = _run_all(lab, plans, settings)
                all_results = list(zip(plans, per_plan, strict=True))
                recording = _stop_recorder(lab)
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
        **wire,
        "settings": asdict(settings),
        "idle": idle,
        "cases": cases,
    }
