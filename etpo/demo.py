"""``etpo demo``: router, sensor and observer as three OS processes on loopback, and a report.

The demo writes a design for the chosen example into ``runs/<run-id>/``, starts ``etpo router``
on a free loopback port, then ``etpo observer --until-end`` (and waits until it is
subscribed), then ``etpo sensor``; it listens to the observer's estimates itself, waits for
both services to finish, stops the router and prints the report:

- samples sent by the sensor and accepted by the observer (they must be equal),
- payload bytes, the periodic baseline's count for the same horizon and the saving,
- the estimation error ``|midpoint(T) - x(T)|`` at the horizon,
- whether ``lower <= x(t) <= upper`` held at every estimate the observer published, with the
  true state ``x(t)`` recomputed here from the same design and initial state.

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
from typing import Any

import numpy as np
import zenoh

from etpo.processes import Child, ChildError, etpo_argv, free_port
from etpo.resources import example_plant
from etpo.shared.design_file import Design, EventLawConfig, save_design
from etpo.shared.errors import InputError
from etpo.shared.keys import PlantKeys, validate_plant_id
from etpo.shared.observer import bracket_tolerance
from etpo.shared.plant_file import load_plant_file
from etpo.shared.sensor_core import SampleSource
from etpo.shared.shutdown import StopFlag
from etpo.shared.telemetry import add_rerun_arguments, parse_rerun_target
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


def example_design(name: str, gain: str = "designed") -> Design:
    """The design the demo runs for example ``name``.

    ``gain="designed"`` solves Theorem 1 with etpo's design tool and certifies the result;
    ``gain="paper"`` uses the paper's published gain as it is (for Example 2 it fails the
    Metzler condition, so the observer reports its estimate as not guaranteed).
    """
    ex = EXAMPLES[name]
    pf = load_plant_file(_EXAMPLES_DIR / ex.plant_file, warn=False)
    if gain == "paper":
        return Design(pf.system, pf.scenario, ex.law, np.array(ex.L), method="paper")
    from etpo.design_tool.design import design_gain, make_design

    return make_design(pf, ex.law, design_gain(pf.system, ex.law, method="lmi", objective="feasible"))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--example", choices=sorted(EXAMPLES), default="academic", help="which paper example to run")
    p.add_argument(
        "--speed",
        type=float,
        default=None,
        metavar="S",
        help=f"plant seconds per wall second (default: horizon / {_DEFAULT_WALL:g}, a {_DEFAULT_WALL:g} s run; "
        "0 = as fast as possible)",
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
    add_rerun_arguments(p)
    p.epilog = (
        "Without --rerun the demo records both processes into one file, runs/<run-id>.rrd; --rerun off disables it."
    )


class _EstimateLog:
    """Collects the observer's estimates; the callback only appends the bytes."""

    def __init__(self) -> None:
        self.payloads: list[bytes] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        self.payloads.append(sample.payload.to_bytes())

    def decoded(self, design: Design) -> list[EstimateMessage]:
        out = []
        for p in list(self.payloads):
            try:
                out.append(decode_estimate(p, design_id=design.design_id, n_states=design.system.n))
            except WireError:
                continue
        return out


def _client_args(endpoint: str, cfg: Path | None = None) -> list[str]:
    return [*(["--cfg", str(cfg)] if cfg else []), "-m", "client", "-e", endpoint, "--no-multicast-scouting"]


def _rerun_args(args: argparse.Namespace, values: list[str], run_dir: Path, role: str) -> list[str]:
    if values[0] == "save":
        return ["--rerun", "save", str(run_dir / f"{role}.rrd")]
    extra = ["--rerun-bind", args.rerun_bind, "--rerun-web-port", str(args.rerun_web_port)]
    return ["--rerun", *values, *extra]


def _bracket(design: Design, estimates: list[EstimateMessage]) -> tuple[bool, float, int]:
    """``(held, min margin, count)`` of ``lower <= x(t) <= upper`` over the estimates.

    Per time the last estimate counts: a real-time estimate that a late sample overtook is
    published again, corrected (see :mod:`etpo.observer_service.state`).
    """
    latest = {m.t: m for m in estimates}
    if not latest:
        return False, math.nan, 0
    truth = SampleSource(design)
    worst = math.inf
    held = True
    for m in latest.values():
        x = truth.state_at(min(m.t, truth.horizon))
        tol = float(bracket_tolerance(x))
        margin = float(min(np.min(m.upper - x), np.min(x - m.lower)))
        worst = min(worst, margin)
        held = held and margin >= -tol
    return held, worst, len(latest)


def _read_json(path: Path, who: str) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ChildError(f"the {who} wrote no summary ({exc})") from None


def _report(
    design: Design, example: str, speed: float, sensor: dict[str, Any], observer: dict[str, Any], estimates: list
) -> tuple[str, bool]:
    plant = observer["plants"].get(sensor["plant_id"], {})
    sent = int(sensor["samples_sent"])
    received = int(plant.get("received", {}).get("accepted", 0))
    final = plant.get("final")
    x_T = np.array(sensor["final_state"])
    held, margin, count = _bracket(design, estimates)
    lines = [
        f"etpo demo: {example} (design {design.design_id}, alpha {design.law.alpha:g}, beta {design.law.beta:g}), "
        f"horizon {sensor['horizon']:g} s at speed {speed:g}",
        f"  samples sent / received   {sent} / {received}  ({'equal' if sent == received else 'DIFFERENT'})",
        f"  payload bytes             {sensor['payload_bytes']} ({sensor['bytes_per_sample']:.1f} per sample); "
        f"{sensor['status_messages']} status messages, {sensor['status_bytes']} bytes",
        f"  periodic baseline         {sensor['periodic_equivalent']} samples (one every {sensor['period']:g} s)",
        f"  saving                    {sensor['saving_percent']:.1f} %",
    ]
    ok = sent == received and final is not None and plant.get("ended", False)
    if final is not None:
        mid = np.array(final["midpoint"])
        err = float(np.linalg.norm(mid - x_T))
        rel = err / max(float(np.linalg.norm(x_T)), 1e-300)
        lines.append(f"  estimation error at T     |midpoint - x| = {err:.3e} (relative {rel:.3e})")
    lines.append(
        f"  lower <= x <= upper       {'held' if held else 'BROKEN'} at all {count} estimate times "
        f"(min margin {margin:.3e}; {plant.get('overtaken', 0)} late samples made the grid re-publish)"
    )
    reasons = [r for r in plant.get("not_guaranteed_because", []) if r != "sensor not certified"]
    why = "; ".join([*sensor.get("not_certified_because", []), *reasons])
    status = plant.get("status", "none")
    lines.append(f"  observer status           {status}" + (f" (not guaranteed: {why})" if why else ""))
    return "\n".join(lines), ok and held


def run(args: argparse.Namespace) -> int:
    if args.speed is not None and (not math.isfinite(args.speed) or args.speed < 0):
        raise InputError(f"--speed must be a finite number >= 0, got {args.speed}")
    run_id = args.run_id or f"demo-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}"
    validate_plant_id(run_id, "run id")  # it names a directory: the same one-chunk rule
    rerun_values = list(args.rerun or ["save", str(Path(args.runs_dir) / f"{run_id}.rrd")])
    target = parse_rerun_target(rerun_values, bind=args.rerun_bind, web_port=args.rerun_web_port)
    design = example_design(args.example, args.gain)
    horizon = design.scenario.horizon
    speed = horizon / _DEFAULT_WALL if args.speed is None else float(args.speed)
    run_dir = Path(args.runs_dir) / run_id
    try:
        run_dir.mkdir(parents=True, exist_ok=False)
    except OSError as exc:
        raise InputError(f"cannot create the run directory {str(run_dir)!r}: {exc.strerror}") from None
    design_path = run_dir / "design.toml"
    save_design(design, design_path)
    pid = PlantKeys.for_plant(design.system.name)
    port = free_port()
    cfg: dict[str, Path | None] = {"router": None, "sensor": None, "observer": None}
    if args.secure:
        from etpo.shared.secure import secure_configs

        cfg.update(secure_configs(run_dir / "pki", plant=design.system.name))
    endpoint = f"{'tls' if args.secure else 'tcp'}/127.0.0.1:{port}"
    common = ["--run-id", run_id]
    children: list[Child] = []
    started = time.monotonic()
    estimates = _EstimateLog()
    session = None
    with StopFlag() as stop:
        try:
            router = Child(
                "router",
                etpo_argv(
                    "router",
                    *(["--cfg", str(cfg["router"])] if cfg["router"] else []),
                    "-l",
                    endpoint,
                    "--no-multicast-scouting",
                ),
                run_dir / "router.log",
            )
            children.append(router)
            if router.wait_for_line(r"listening on", _READY_TIMEOUT, stop) is None:
                return _interrupted(children)
            observer = Child(
                "observer",
                etpo_argv(
                    "observer",
                    str(design_path),
                    *_client_args(endpoint, cfg["observer"]),
                    *common,
                    "--until-end",
                    "--summary",
                    str(run_dir / "observer.json"),
                    *_rerun_args(args, rerun_values, run_dir, "observer"),
                ),
                run_dir / "observer.log",
            )
            children.append(observer)
            if observer.wait_for_line(r"following ", _READY_TIMEOUT, stop) is None:
                return _interrupted(children)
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
            sensor = Child(
                "sensor",
                etpo_argv(
                    "sensor",
                    str(design_path),
                    *_client_args(endpoint, cfg["sensor"]),
                    *common,
                    "--speed",
                    repr(speed),
                    "--summary",
                    str(run_dir / "sensor.json"),
                    *_rerun_args(args, rerun_values, run_dir, "sensor"),
                ),
                run_dir / "sensor.log",
            )
            children.append(sensor)
            budget = (horizon / speed if speed > 0 else 0.0) + 60.0
            for child in (sensor, observer):
                rc = child.wait(budget, stop)
                if stop.is_set():
                    return _interrupted(children)
                if rc is None:
                    raise ChildError(f"{child.name} did not finish within {budget:g} s: {child.tail()}")
                if rc != 0:
                    raise ChildError(f"{child.name} failed with exit code {rc}: {child.tail()}")
            sub.undeclare()
        except zenoh.ZError as exc:
            raise ChildError(f"demo: {zenoh_error_text(exc)}") from None
        finally:
            if session is not None:
                session.close()
            for child in reversed(children):
                child.stop()
    sensor_summary = _read_json(run_dir / "sensor.json", "sensor")
    observer_summary = _read_json(run_dir / "observer.json", "observer")
    text, ok = _report(design, args.example, speed, sensor_summary, observer_summary, estimates.decoded(design))
    print(text)
    if target.mode == "save" and target.path is not None:
        parts = [run_dir / f"{role}.rrd" for role in ("sensor", "observer")]
        merged = merge_recordings([p for p in parts if p.is_file()], target.path)
        print(f"  recording                 {merged} (open it with: rerun {merged})")
    print(f"  wall time                 {time.monotonic() - started:.1f} s; files in {run_dir}/")
    return 0 if ok else 1


def _interrupted(children: list[Child]) -> int:
    for child in reversed(children):
        child.stop()
    print("etpo demo: interrupted; every process stopped", file=sys.stderr)
    return 130
