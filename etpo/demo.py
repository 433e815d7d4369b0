"""``etpo demo``: router, sensor and observer as three OS processes on loopback, and a report.

The default example is the three tanks as a real plant (nonlinear, inflow steps, a bounded
disturbance) under the best law for its declared accuracy (``--law best``); ``--example academic
--law relative`` is the paper's Example 1 with its own law (Table 1). The demo writes a design for
the chosen example into ``runs/<run-id>/``, starts ``etpo router``
on a free loopback port, then ``etpo observer --until-end`` (and waits until it is
subscribed), then ``etpo sensor``; it listens to the observer's estimates itself, waits for
both services to finish, stops the router and prints the report:

- samples sent by the sensor and accepted by the observer (they must be equal),
- payload bytes, the guaranteed accuracy the published estimates reached against the example's
  declared one, and the periodic sensor that guarantees the same accuracy (searched offline,
  :mod:`etpo.demo_baseline`) with the savings in samples and bytes, next to the paper's law,
- the estimation error ``|midpoint(T) - x(T)|`` at the horizon,
- whether ``lower <= x(t) <= upper`` held at every estimate the observer published, with the
  true state ``x(t)`` recomputed here from the same design and initial state.

At the start, stderr names the router's endpoint and the ``etpo listen PLANT -e ENDPOINT`` line
that follows the estimates from another shell (the report repeats it as ``router``). While it
runs, stderr shows a progress line (plant time against the horizon and samples received,
from those estimates: :mod:`etpo.demo_progress`), every warning or error line a child writes to
its log, and the address and PID of the viewer ``--rerun spawn|serve`` starts; the report goes
to stdout (``--json``: one object, :mod:`etpo.demo_report`). The demo starts that viewer itself
(the services join it) and stops it when it exits, also on Ctrl-C or an error, unless
``--keep-viewer``; a demo killed with SIGKILL takes it along too (``PR_SET_PDEATHSIG``, as its
services).

SIGINT or SIGTERM stops the children in order (sensor, observer, router: each with SIGTERM,
then SIGKILL after a timeout); a child never outlives the demo.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import zenoh

from etpo.demo_baseline import LAW_CHOICES, TUNED, compare, law_for
from etpo.demo_progress import Progress, is_warning
from etpo.demo_report import build_report, format_report, latest_per_time
from etpo.log_tail import LogTail
from etpo.processes import Child, ChildError, etpo_argv, free_port
from etpo.resources import example_plant
from etpo.shared.cli_values import json_safe
from etpo.shared.design_file import Design, EventLawConfig, save_design
from etpo.shared.errors import InputError
from etpo.shared.keys import PlantKeys, validate_plant_id
from etpo.shared.plant_file import load_plant_file
from etpo.shared.rerun_process import (
    LOOPBACK,
    RerunProcess,
    is_rerun_server,
    port_open,
    reachable_host,
    start_native_viewer,
    start_web_viewer,
)
from etpo.shared.sensor_core import SampleSource
from etpo.shared.shutdown import StopFlag
from etpo.shared.telemetry import RerunTarget, add_rerun_arguments, parse_rerun_target
from etpo.shared.telemetry_read import merge_recordings
from etpo.shared.wire import EstimateMessage, WireError, decode_estimate
from etpo.shared.zenoh_session import config_from_args, open_session, zenoh_error_text

__all__ = ["DESCRIPTION", "EXAMPLES", "DemoExample", "add_arguments", "example_design", "run"]

DESCRIPTION = (
    "Run router, sensor and observer as three processes on loopback and report samples sent and received, "
    "bytes, the periodic baseline, the estimation error and whether the bracket held."
)

_EXAMPLES_DIR = example_plant("academic.toml").parent
#: Wall seconds a demo run lasts at the default speed (horizon / speed).
_DEFAULT_WALL = 10.0
_READY_TIMEOUT = 30.0
#: Seconds between two looks at the children's logs and the estimates while the services run.
_TICK = 0.1


@dataclass(frozen=True)
class DemoExample:
    """A plant file, the paper's event law for it, and the paper's published gain."""

    plant_file: str
    law: EventLawConfig
    L: tuple[tuple[float, ...], ...]


#: The paper's examples with its published gains (Example 1: alpha 0.3; Example 2: alpha 0.5).
EXAMPLES: dict[str, DemoExample] = {
    "academic": DemoExample("academic.toml", EventLawConfig(alpha=0.3, beta=1.5), ((0.9037,), (0.0,))),
    "three-tank": DemoExample("three_tank.toml", EventLawConfig(alpha=0.5, beta=1.5), ((0.0176,), (0.0104,), (0.0,))),
}
GAINS = ("designed", "paper")


#: Examples beyond the paper: the three tanks as a real plant (nonlinear, inflow steps, a bounded
#: disturbance), with the robust interval design of issue 15 (:mod:`etpo.design_tool.robust_example`).
ROBUST_EXAMPLES = ("three-tank-robust",)


def example_design(name: str, gain: str = "designed") -> Design:
    """The design the demo runs for example ``name`` (with the paper's event law).

    ``gain="designed"`` solves Theorem 1 with etpo's design tool and certifies the result;
    ``gain="paper"`` uses the paper's published gain as it is (for Example 2 it fails the
    Metzler condition, so the observer reports its estimate as not guaranteed).

    Raises
    ------
    InputError
        ``gain="paper"`` for an example the paper has no gain for.
    """
    if name in ROBUST_EXAMPLES:
        if gain == "paper":
            raise InputError(f"--gain paper: the paper publishes no gain for {name}; use --gain designed")
        from etpo.design_tool.robust_example import robust_three_tanks

        return robust_three_tanks()
    ex = EXAMPLES[name]
    pf = load_plant_file(_EXAMPLES_DIR / ex.plant_file, warn=False)
    if gain == "paper":
        return Design(pf.system, pf.scenario, ex.law, np.array(ex.L), method="paper")
    from etpo.design_tool.design import design_gain, make_design

    return make_design(pf, ex.law, design_gain(pf.system, ex.law, method="lmi", objective="feasible"))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--example",
        choices=sorted([*EXAMPLES, *ROBUST_EXAMPLES]),
        default="three-tank-robust",
        help="which example to run: the paper's two, or the three tanks as a nonlinear plant with disturbances",
    )
    p.add_argument(
        "--speed",
        type=float,
        default=None,
        metavar="S",
        help=f"plant seconds per wall second (default: horizon / {_DEFAULT_WALL:g}, a {_DEFAULT_WALL:g} s run; "
        "0 = as fast as possible)",
    )
    p.add_argument(
        "--law",
        choices=LAW_CHOICES,
        default="best",
        help="event law: the example's best for its declared accuracy (default; tuned by etpo tune), "
        "relative (the paper's, Table 1), or another law at its tuned parameter",
    )
    p.add_argument(
        "--gain",
        choices=GAINS,
        default="designed",
        help="observer gain: designed and certified by etpo (default) or the paper's published one",
    )
    p.add_argument(
        "--secure",
        action="store_true",
        help="TLS on every link, user/password authentication and access control (a dev CA is made in the run dir)",
    )
    p.add_argument("--run-id", metavar="ID", help="run id (default: random); files go to runs/<run-id>/")
    p.add_argument("--runs-dir", default="runs", metavar="DIR", help="parent directory of the run's files")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object (progress stays on stderr)")
    p.add_argument(
        "--plot", metavar="FILE.png", help="write the true state, the bracket and the sample instants to FILE.png"
    )
    add_rerun_arguments(p, default="save runs/<run-id>.rrd")
    p.add_argument(
        "--keep-viewer",
        action="store_true",
        help="leave the viewer that --rerun spawn|serve started running after the demo (default: stop it)",
    )
    p.epilog = (
        "Without --rerun the demo records both processes into one file, runs/<run-id>.rrd; --rerun off disables it. "
        "Progress, the services' warnings and the viewer's address go to stderr; the report to stdout."
    )


class _EstimateLog:
    """Collects the observer's estimates; the callback (a Zenoh thread) only appends the bytes."""

    def __init__(self, design: Design) -> None:
        self.payloads: list[bytes] = []
        self.messages: list[EstimateMessage] = []
        self._design = design
        self._decoded = 0

    def __call__(self, sample: zenoh.Sample) -> None:
        self.payloads.append(sample.payload.to_bytes())

    def decode_new(self) -> list[EstimateMessage]:
        """Decode what arrived since the last call (malformed messages are skipped); also kept in ``messages``."""
        new, self._decoded = self.payloads[self._decoded : len(self.payloads)], len(self.payloads)
        out = []
        for p in new:
            try:
                out.append(decode_estimate(p, design_id=self._design.design_id, n_states=self._design.system.n))
            except WireError:
                continue
        self.messages.extend(out)
        return out


class _Console:
    """The demo's stderr while it runs: the progress line and the children's warnings, in order."""

    def __init__(self, progress: Progress, stream: TextIO | None = None) -> None:
        self.progress = progress
        self.stream = sys.stderr if stream is None else stream
        self.warnings: list[str] = []

    def say(self, text: str) -> None:
        """A line of its own (the in-place progress line, if any, is ended first)."""
        self.stream.write(self.progress.clear() + text + "\n")
        self.stream.flush()

    def child_line(self, name: str, line: str) -> None:
        if not is_warning(line):
            return
        shown = line if line.startswith("etpo ") else f"etpo {name}: {line}"
        self.warnings.append(shown)
        self.say(shown)

    def tick(self, now: float, wall: float, *, final: bool = False) -> None:
        if self.progress.due(now, final=final):
            self.stream.write(self.progress.render(wall))
            self.stream.flush()

    def done(self) -> None:
        self.stream.write(self.progress.clear())
        self.stream.flush()


class _Watch:
    """What the demo's loop looks at: the children's logs (warnings) and the estimates (progress)."""

    def __init__(self, console: _Console, estimates: _EstimateLog, started: float) -> None:
        self.console = console
        self.estimates = estimates
        self.started = started
        self._tails: list[tuple[str, LogTail]] = []

    def follow(self, child: Child) -> Child:
        self._tails.append((child.name, LogTail(child.log_path)))
        return child

    def pump(self, *, final: bool = False) -> None:
        for name, tail in self._tails:
            for line in tail.flush() if final else tail.new_lines():
                self.console.child_line(name, line)
        for msg in self.estimates.decode_new():
            self.console.progress.update(msg)
        now = time.monotonic()
        self.console.tick(now, now - self.started, final=final)

    def wait(self, children: list[Child], budget: float, stop: StopFlag) -> bool:
        """Wait until every child in ``children`` exited with 0; ``False`` if stopped first.

        Raises
        ------
        ChildError
            If one fails or ``budget`` seconds pass first.
        """
        deadline = time.monotonic() + budget
        while True:
            self.pump()
            for child in children:
                rc = child.proc.poll()
                if rc not in (None, 0):
                    raise ChildError(f"{child.name} failed with exit code {rc}: {child.tail()}")
            if all(c.proc.poll() is not None for c in children):
                return True
            if time.monotonic() > deadline:
                late = ", ".join(c.name for c in children if c.proc.poll() is None)
                raise ChildError(f"{late} did not finish within {budget:g} s")
            if stop.wait(_TICK):
                return False


def _client_args(endpoint: str, cfg: Path | None = None) -> list[str]:
    return [*(["--cfg", str(cfg)] if cfg else []), "-m", "client", "-e", endpoint, "--no-multicast-scouting"]


def _rerun_args(args: argparse.Namespace, values: list[str], run_dir: Path, role: str) -> list[str]:
    if values[0] == "save":
        return ["--rerun", "save", str(run_dir / f"{role}.rrd")]
    extra = ["--rerun-bind", args.rerun_bind, "--rerun-web-port", str(args.rerun_web_port)]
    return ["--rerun", *values, *extra]


def _listen_hint(plant: str, endpoint: str, cfg: Path | None) -> str:
    """Where the demo's router listens, and the ``etpo listen`` line that follows the estimates from another shell."""
    creds = f" --cfg {cfg}" if cfg is not None else ""  # any authenticated user may read estimates
    return f"etpo demo: router on {endpoint}; follow the estimates with: etpo listen {plant} -e {endpoint}{creds}"


def _read_json(path: Path, who: str) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ChildError(f"the {who} wrote no summary ({exc})") from None


def _start_viewer(target: RerunTarget, console: _Console, *, keep: bool) -> RerunProcess | None:
    """Start the viewer ``--rerun spawn|serve`` asks for, so the demo owns it (the services join it).

    ``None`` for the other modes, when a Rerun viewer already listens on the port (someone
    else's: it is left alone), or when it cannot start (then the services report telemetry as
    degraded).

    Raises
    ------
    InputError
        If something that is not a Rerun viewer holds the port.
    """
    if target.mode not in ("spawn", "serve"):
        return None
    what = "web viewer" if target.mode == "serve" else "native viewer"
    host = reachable_host(target.bind) if target.mode == "serve" else LOOPBACK
    if port_open(host, target.port):
        if not is_rerun_server(host, target.port):
            raise InputError(
                f"--rerun {target.mode}: {host}:{target.port} is taken by something that is not a Rerun viewer; "
                "choose another port"
            )
        console.say(f"etpo demo: rerun: logging to the viewer already listening on {host}:{target.port} (left running)")
        return None
    try:
        if target.mode == "serve":
            viewer = start_web_viewer(target.port, target.web_port, bind=target.bind, tied=not keep)
        else:
            viewer = start_native_viewer(target.port, tied=not keep)
    except InputError as exc:
        hint = " (is there a display? try --rerun serve)" if target.mode == "spawn" else ""
        console.say(f"etpo demo: warning: the rerun {what} did not start: {exc}{hint}")
        return None
    where = viewer.web_url or f"{host}:{target.port}"
    console.say(
        f"etpo demo: rerun {what} at {where} (pid {viewer.pid}; "
        f"{'kept after the demo' if keep else 'stopped when the demo ends, unless --keep-viewer'})"
    )
    return viewer


def _plot(design: Design, estimates: list[EstimateMessage], path: Path, title: str, plant: str) -> Path:
    """The demo's figure: true state, the published bracket and the sample instants."""
    from etpo.design_tool.plots import demo_figure, save_figure

    latest = latest_per_time(estimates)
    if not latest:
        raise ChildError("no estimates arrived, nothing to plot")
    source = SampleSource(design, plant=plant)
    t_x, X, _ = source.trajectory(source.horizon / 2000)
    bracket = (
        np.array([m.t for m in latest]),
        np.vstack([m.lower for m in latest]),
        np.vstack([m.upper for m in latest]),
        np.vstack([m.midpoint for m in latest]),
    )
    samples = np.array([ev.t for ev in SampleSource(design, plant=plant)])
    return save_figure(demo_figure(design, (t_x, X), bracket, samples, title=title), path)


def run(args: argparse.Namespace) -> int:
    if args.speed is not None and (not math.isfinite(args.speed) or args.speed < 0):
        raise InputError(f"--speed must be a finite number >= 0, got {args.speed}")
    plot_path = None
    if args.plot:
        from etpo.design_tool.plots import check_figure_path

        plot_path = check_figure_path(args.plot)
    run_id = args.run_id or f"demo-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}"
    validate_plant_id(run_id, "run id")  # it names a directory: the same one-chunk rule
    rerun_values = list(args.rerun or ["save", str(Path(args.runs_dir) / f"{run_id}.rrd")])
    target = parse_rerun_target(rerun_values, bind=args.rerun_bind, web_port=args.rerun_web_port)
    paper = example_design(args.example, args.gain)
    design = law_for(args.example, args.law, paper)
    horizon = design.scenario.horizon
    speed = horizon / _DEFAULT_WALL if args.speed is None else float(args.speed)
    run_dir = Path(args.runs_dir) / run_id
    try:
        run_dir.mkdir(parents=True, exist_ok=False)
    except OSError as exc:
        raise InputError(f"cannot create the run directory {str(run_dir)!r}: {exc.strerror}") from None
    design_path = run_dir / "design.toml"
    save_design(design, design_path)
    endpoint = f"{'tls' if args.secure else 'tcp'}/127.0.0.1:{free_port()}"
    started = time.monotonic()
    console = _Console(Progress(horizon, tty=sys.stderr.isatty()))
    estimates = _EstimateLog(design)
    # A Ctrl-C from here on only sets the flag: the viewer, once started, is always released.
    with StopFlag() as stop:
        viewer = _start_viewer(target, console, keep=args.keep_viewer)
        try:
            finished = _run_services(
                args, design, design_path, run_dir, endpoint, speed, rerun_values, console, estimates, stop
            )
        finally:
            console.done()
            viewer_info = _release_viewer(viewer, args.keep_viewer, target, console)
    if not finished:
        console.say("etpo demo: interrupted; every process stopped")
        return 130
    sensor_summary = _read_json(run_dir / "sensor.json", "sensor")
    observer_summary = _read_json(run_dir / "observer.json", "observer")
    console.say("etpo demo: the periodic baseline at the same guaranteed accuracy, and the paper's law (offline)")
    comparison = compare(args.example, design, paper, estimates.messages) if estimates.messages else None
    report = build_report(
        design, args.example, speed, sensor_summary, observer_summary, estimates.messages, comparison,
        simulated=TUNED[args.example].plant,
    )  # fmt: skip
    recording = None
    if target.mode == "save" and target.path is not None:
        parts = [run_dir / f"{role}.rrd" for role in ("sensor", "observer")]
        recording = merge_recordings([p for p in parts if p.is_file()], target.path)
    if plot_path is not None:
        title = f"etpo demo: {args.example} (design {design.design_id}), {report['samples_sent']} samples sent"
        _plot(design, estimates.messages, plot_path, title, TUNED[args.example].plant)
    report.update(
        router=endpoint,
        recording=None if recording is None else str(recording),
        plot=None if plot_path is None else str(plot_path),
        viewer=viewer_info,
        warnings=console.warnings,
        wall_seconds=round(time.monotonic() - started, 3),
        run_dir=str(run_dir),
    )
    if args.json:
        print(json.dumps(json_safe(report)))
    else:
        print(format_report(report))
        print(f"  router                    {endpoint} (stopped)")
        if recording is not None:
            print(f"  recording                 {recording} (open it with: rerun {recording})")
        if plot_path is not None:
            print(f"  plot                      {plot_path}")
        if viewer_info is not None:
            state = f"kept running: stop it with kill {viewer_info['pid']}" if viewer_info["kept"] else "stopped"
            print(f"  viewer                    {viewer_info['url']} (pid {viewer_info['pid']}, {state})")
        if console.warnings:
            print(f"  warnings                  {len(console.warnings)} from the services (shown above)")
        print(f"  wall time                 {report['wall_seconds']:.1f} s; files in {run_dir}/")
    return 0 if report["ok"] else 1


def _release_viewer(
    viewer: RerunProcess | None, keep: bool, target: RerunTarget, console: _Console
) -> dict[str, Any] | None:
    """Stop the viewer the demo started (unless ``keep``); what the report says about it."""
    if viewer is None:
        return None
    url = viewer.web_url or viewer.grpc_url
    if keep:
        console.say(f"etpo demo: the rerun viewer keeps running at {url}: stop it with kill {viewer.pid}")
    else:
        viewer.stop()
    return {"mode": target.mode, "url": url, "pid": viewer.pid, "kept": keep}


def _run_services(
    args: argparse.Namespace,
    design: Design,
    design_path: Path,
    run_dir: Path,
    endpoint: str,
    speed: float,
    rerun_values: list[str],
    console: _Console,
    estimates: _EstimateLog,
    stop: StopFlag,
) -> bool:
    """Router, observer, sensor; wait for both services to finish. ``False`` if interrupted.

    Every child is stopped on the way out, in reverse order, whatever happens.
    """
    pid = PlantKeys.for_plant(design.system.name)
    cfg: dict[str, Path | None] = {"router": None, "sensor": None, "observer": None}
    if args.secure:
        from etpo.shared.secure import secure_configs

        cfg.update(secure_configs(run_dir / "pki", plants=[design.system.name]))
    common = ["--run-id", run_dir.name]  # the run directory is named for the run id
    children: list[Child] = []
    watch = _Watch(console, estimates, time.monotonic())
    session = None
    try:
        router_cfg = ["--cfg", str(cfg["router"])] if cfg["router"] else []
        router_argv = etpo_argv("router", *router_cfg, "-l", endpoint, "--no-multicast-scouting")
        router = watch.follow(Child("router", router_argv, run_dir / "router.log"))
        children.append(router)
        if router.wait_for_line(r"listening on", _READY_TIMEOUT, stop) is None:
            return False
        console.say(_listen_hint(design.system.name, endpoint, cfg["observer"]))
        observer_argv = etpo_argv(
            "observer",
            str(design_path),
            *_client_args(endpoint, cfg["observer"]),
            *common,
            "--until-end",
            "--summary",
            str(run_dir / "observer.json"),
            *_rerun_args(args, rerun_values, run_dir, "observer"),
        )
        observer = watch.follow(Child("observer", observer_argv, run_dir / "observer.log"))
        children.append(observer)
        if observer.wait_for_line(r"following ", _READY_TIMEOUT, stop) is None:
            return False
        # Any authenticated user may read estimates; the observer's credentials serve the demo.
        flags = argparse.Namespace(
            mode="client",
            connect=[endpoint],
            listen=[],
            cfg=str(cfg["observer"]) if cfg["observer"] else None,
            no_multicast_scouting=True,
        )
        session = open_session(config_from_args(flags), "demo's Zenoh session")
        sub = session.declare_subscriber(pid.estimate, estimates)
        sensor_argv = etpo_argv(
            "sensor",
            str(design_path),
            *_client_args(endpoint, cfg["sensor"]),
            *common,
            "--speed",
            repr(speed),
            "--plant",
            TUNED[args.example].plant,
            "--summary",
            str(run_dir / "sensor.json"),
            *_rerun_args(args, rerun_values, run_dir, "sensor"),
        )
        sensor = watch.follow(Child("sensor", sensor_argv, run_dir / "sensor.log"))
        children.append(sensor)
        horizon = design.scenario.horizon
        budget = (horizon / speed if speed > 0 else 0.0) + 60.0
        if not watch.wait([sensor, observer], budget, stop):
            return False
        sub.undeclare()
        return True
    except zenoh.ZError as exc:
        raise ChildError(f"demo: {zenoh_error_text(exc)}") from None
    finally:
        if session is not None:
            session.close()
        for child in reversed(children):
            child.stop()
        watch.pump(final=True)
