"""``etpo bench packets|latency|throughput``: benchmarks on the real transport, with honest baselines.

- ``packets``: per sampling policy, samples sent and received, payload bytes, bytes on the wire
  measured on the sensor's link (network namespaces; without root, TCP payload bytes through a
  loopback relay, ``--wire``), idle overhead, estimation error and bracket violations; Pareto plots
  of error against samples (:mod:`etpo.benchmarks.packets`).
- ``latency``: sensor publish to the observer's estimate, next to a raw Zenoh ping-pong through the
  same router (:mod:`etpo.benchmarks.latency`).
- ``throughput``: many plants through one sensor-side process and one observer process
  (:mod:`etpo.benchmarks.throughput`).
- ``soak``: many plants for a long plant time through one router, checked plant by plant against
  offline runs, with memory growth per process (:mod:`etpo.benchmarks.soak`).
- ``accuracy``: transmissions per event law at equal guaranteed accuracy (searched offline), with wire
  bytes of one level per scenario through the ``packets`` lab (:mod:`etpo.benchmarks.equal_accuracy`).

Offline, in this process (no transport):

- ``design``: design time against plant size, LMI and LP (:mod:`etpo.benchmarks.design_scaling`).
- ``simulate``: wall time of one offline simulation run (:mod:`etpo.benchmarks.simulate_speed`).
- ``telemetry``: what dense Rerun logging costs the caller (:mod:`etpo.benchmarks.telemetry_cost`).

Every subcommand prints a Markdown report on stdout (``--json``: the full report as JSON instead),
progress on stderr, and with ``--report FILE.md`` also writes the Markdown to a file. ``--quick``
is the smoke version CI runs (under a minute each). The exit code is 1 when a benchmark's own
checks fail (soak checks, simulation targets, uncertified designs, dropped telemetry, a bracket
violation or a reading outside the bracket at equal accuracy).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from etpo.benchmarks.machine import command_line, machine_info
from etpo.cli import _version_text  # the one --version text of every etpo command
from etpo.shared.errors import InputError

__all__ = ["DESCRIPTION", "add_arguments", "run"]

DESCRIPTION = (
    "Benchmarks on the real transport: packets and bytes on the wire per sampling policy (with accuracy), "
    "publish-to-estimate latency against a raw Zenoh ping-pong, observer throughput for many plants, a "
    "soak run checked plant by plant, and transmissions and bytes per event law at equal guaranteed accuracy; "
    "offline: design time against plant size, simulation speed and the "
    "cost of telemetry."
)


_T0 = time.monotonic()


def _progress(msg: str) -> None:
    print(f"etpo bench [{time.monotonic() - _T0:6.1f} s]: {msg}", file=sys.stderr, flush=True)


def _positive(value: str) -> float:
    try:
        v = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {value!r}") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {value!r}")
    return v


def _count(value: str) -> int:
    try:
        v = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {value!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value!r}")
    return v


def _counts(value: str) -> list[int]:
    return [_count(v) for v in value.split(",") if v.strip()]


def _nonnegative(value: str) -> float:
    try:
        v = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {value!r}") from None
    if not v >= 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {value!r}")
    return v


def _objectives(value: str) -> list[str]:
    # design_scaling.OBJECTIVES, spelled out: importing it here would load cvxpy for every etpo command.
    names = [v.strip() for v in value.split(",") if v.strip()]
    bad = [n for n in names if n not in ("feasible", "decay")]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"expected feasible, decay or feasible,decay, got {value!r}")
    return names


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="bench", required=True, metavar="{" + ",".join(_RUNNERS) + "}")
    offline = argparse.ArgumentParser(add_help=False)
    # Every benchmark's parser inherits from this one: `etpo bench SUB --version` as on every command.
    offline.add_argument("--version", action="version", version=_version_text(), help="print the version and exit")
    offline.add_argument("--quick", action="store_true", help="the smoke version (under a minute)")
    offline.add_argument("--json", action="store_true", help="print the full report as JSON instead of Markdown")
    offline.add_argument("--report", metavar="FILE.md", help="also write the Markdown report to FILE")
    # The benchmarks that start processes also keep their logs; the offline ones start none.
    common = argparse.ArgumentParser(add_help=False, parents=[offline])
    common.add_argument("--workdir", metavar="DIR", help="keep the processes' logs and files in DIR")

    pk = sub.add_parser("packets", parents=[common], help="samples, bytes on the wire and accuracy per policy")
    pk.add_argument(
        "--wall", type=_positive, metavar="SEC", help="wall seconds per sensor session (default 10, quick 1)"
    )
    pk.add_argument(
        "--idle", type=_positive, metavar="SEC", help="window of the idle-overhead measurement (default 10, quick 2)"
    )
    pk.add_argument(
        "--plot-dir", default="runs/bench", metavar="DIR", help="where the Pareto PNGs go (default runs/bench)"
    )
    pk.add_argument("--no-plot", action="store_true", help="skip the offline sweeps and the Pareto plots")
    pk.add_argument(
        "--wire",
        # packets.WIRE_MODES, spelled out: importing that module here would load numpy for every etpo command.
        choices=("auto", "netns", "loopback"),
        default="auto",
        help="how bytes are counted: veth counters in network namespaces (netns, needs root), TCP payload "
        "through a loopback relay (loopback, no root), or netns when available (auto, default)",
    )

    la = sub.add_parser("latency", parents=[common], help="publish-to-estimate latency against a raw ping-pong")
    la.add_argument("--samples", type=_count, metavar="N", help="round trips per path (default 3000, quick 300)")
    la.add_argument(
        "--cfg",
        metavar="FILE.json5",
        help="a Zenoh configuration every process of the run loads (router, observers, echo, this driver), e.g. "
        "Zenoh's low-latency transport; the floors are measured under it too (default: none, the services' own)",
    )
    la.add_argument(
        "--idle-spin",
        type=float,
        default=0.0,
        metavar="US",
        help="run the observers with --idle-spin US (poll before blocking; default 0, the observer's default)",
    )

    th = sub.add_parser("throughput", parents=[common], help="samples per second through one observer process")
    th.add_argument(
        "--plants", type=_counts, metavar="N,N,...", help="plant counts (default 1,3,10,100,1000; quick 1,3,10,100)"
    )
    th.add_argument(
        "--samples",
        type=_count,
        metavar="N",
        help="samples per measurement of the batched engine (default 200000, quick 20000); the sequential one, "
        "many times slower, gets a fifth of them",
    )
    th.add_argument(
        "--observer",
        choices=("sequential", "batched", "both"),
        default="both",
        help="observer engine (etpo observer --engine): sequential, batched, or both (default)",
    )
    _add_soak(sub, common)
    _add_offline(sub, offline)
    _add_accuracy(sub, offline)


def _add_accuracy(sub: Any, offline: argparse.ArgumentParser) -> None:
    ac = sub.add_parser(
        "accuracy", parents=[offline], help="transmissions and wire bytes per law at equal guaranteed accuracy"
    )
    ac.add_argument(
        "--plot-dir", default="runs/bench", metavar="DIR", help="where the PNG curves go (default runs/bench)"
    )
    ac.add_argument("--no-plot", action="store_true", help="skip the PNG curves")
    ac.add_argument(
        "--wire",
        # packets.WIRE_MODES and off, spelled out (importing packets here would load numpy for every command).
        choices=("auto", "netns", "loopback", "off"),
        help="measure bytes through the packets lab (default auto; --quick: off)",
    )


def _add_soak(sub: Any, common: argparse.ArgumentParser) -> None:
    so = sub.add_parser(
        "soak", parents=[common], help="many plants for a long plant time, checked plant by plant (--workdir: logs)"
    )
    # The defaults are etpo.benchmarks.soak.SoakSettings' (full) and QUICK's (--quick); None means "the default".
    so.add_argument("--plants", type=_count, metavar="N", help="plants in all (default 1000, quick 50)")
    so.add_argument("--horizon", type=_positive, metavar="SEC", help="plant seconds (default 600, quick 60)")
    so.add_argument(
        "--speed", type=_nonnegative, metavar="X", help="plant seconds per wall second, 0: as fast as possible "
        "(default 1, quick 0)"
    )  # fmt: skip
    so.add_argument("--sensors", type=_count, metavar="N", help="sensor processes, they split the plants (default 2)")
    so.add_argument(
        "--observers", type=_count, metavar="N", help="observer processes: 1, or one per sensor (default 2)"
    )
    so.add_argument("--publish-rate", type=_positive, metavar="HZ", help="observer grid estimates per plant second")
    so.add_argument("--cache", type=_count, metavar="N", help="publisher cache per plant (default 200)")
    so.add_argument("--sample-every", type=_positive, metavar="SEC", help="wall seconds between memory samples")
    so.add_argument("--warmup", type=float, metavar="F", help="fraction of the run before memory growth counts")
    so.add_argument("--rss-growth-mb", type=_positive, metavar="MB", help="allowed growth per process after warm-up")
    so.add_argument("--jobs", type=_count, metavar="N", help="worker processes for the offline references (default 2)")


def _add_offline(sub: Any, offline: argparse.ArgumentParser) -> None:
    de = sub.add_parser("design", parents=[offline], help="design time against plant size, LMI and LP (offline)")
    de.add_argument("--lmi", type=_counts, metavar="N,N,...", help="LMI sizes (default 5,10,20,50,100,200)")
    de.add_argument("--lp", type=_counts, metavar="N,N,...", help="LP sizes (default 10,100,1000,2000,5000)")
    de.add_argument(
        "--objectives", type=_objectives, default=["feasible", "decay"], help="feasible,decay (default both)"
    )

    si = sub.add_parser("simulate", parents=[offline], help="wall time of one offline simulation run")
    si.add_argument(
        "--repeat", type=_count, metavar="N", help="timed runs per case after the first (default 5, quick 1)"
    )

    te = sub.add_parser("telemetry", parents=[offline], help="what dense Rerun logging costs the caller (offline)")
    te.add_argument("--horizon", type=_positive, metavar="SEC", help="plant seconds (default 400, quick 40)")
    te.add_argument("--h", type=_positive, default=1e-3, metavar="SEC", help="row spacing (default 0.001)")
    te.add_argument("--chunk", type=_count, default=1000, metavar="N", help="rows per telemetry call (default 1000)")
    te.add_argument("--event-every", type=_positive, default=5.0, metavar="SEC", help="plant seconds between events")


def _check_report(args: argparse.Namespace) -> None:
    """Refuse a ``--report`` that cannot be written before the benchmark runs, not after."""
    if args.report:
        path = Path(args.report)
        if not path.parent.is_dir():
            raise InputError(f"--report {args.report!r}: directory {str(path.parent)!r} does not exist")


def _emit(args: argparse.Namespace, report: dict[str, Any], text: str) -> None:
    if args.report:
        Path(args.report).write_text(text + "\n")
    if args.json:
        print(json.dumps(report, indent=2, allow_nan=True))
    else:
        print(text)


def _workdir(args: argparse.Namespace) -> Path | None:
    if args.workdir is None:
        return None
    p = Path(args.workdir)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--workdir {args.workdir!r}: {exc.strerror}") from None
    return p


def _packets(args: argparse.Namespace, report: dict[str, Any]) -> str:
    from etpo.benchmarks import packets, pareto, tables
    from etpo.benchmarks.cases import make_cases

    wall = args.wall or (1.0 if args.quick else 10.0)
    idle = args.idle or (2.0 if args.quick else 10.0)
    _progress("designing the gains and tuning the equal-budget baselines (offline)")
    plans = [packets.plan_case(c) for c in make_cases(args.quick)]
    report.update(
        packets.run_packets(
            plans,
            packets.PacketSettings(wall=wall, idle_seconds=idle, wire=args.wire),
            progress=_progress,
            workdir=_workdir(args),
        )
    )
    report["pareto"] = {}
    report["pareto_points"] = {}
    if not args.no_plot:
        plot_dir = Path(args.plot_dir)
        base = Path(args.report).parent if args.report else Path.cwd()
        for plan in plans:
            case = plan.case
            # One plot per example, on the design of its first case (the paper's alpha for Example 1).
            if case.example in report["pareto_points"]:
                continue
            _progress(f"offline sweeps for the Pareto plot of {case.title}")
            points = pareto.sweep(case.design, quick=args.quick)
            rows = next(c["rows"] for c in report["cases"] if c["case"] == case.name)
            path = pareto.plot_pareto(points, rows, plot_dir / f"pareto_{case.example}.png", title=case.title)
            report["pareto_points"][case.example] = [p.to_dict() for p in points]
            report["pareto"][case.title] = os.path.relpath(path, base)
    return tables.packets_text(report)


def _latency(args: argparse.Namespace, report: dict[str, Any]) -> str:
    from etpo.benchmarks import latency, tables
    from etpo.observer_service.idle_wait import spin_seconds

    n = args.samples or (300 if args.quick else 3000)
    spin_seconds(args.idle_spin)  # refused here in one line, not in the observers' logs
    report.update(
        latency.run_latency(
            samples=n, progress=_progress, workdir=_workdir(args), cfg=args.cfg, idle_spin_us=args.idle_spin
        )
    )
    return tables.latency_text(report)


def _throughput(args: argparse.Namespace, report: dict[str, Any]) -> str:
    from etpo.benchmarks import tables, throughput

    plants = args.plants or ([1, 3, 10, 100] if args.quick else [1, 3, 10, 100, 1000])
    samples = args.samples or (20_000 if args.quick else 200_000)
    variants = ["sequential", "batched"] if args.observer == "both" else [args.observer]
    report.update(
        throughput.run_throughput(
            plants=plants, samples=samples, variants=variants, progress=_progress, workdir=_workdir(args)
        )
    )
    return tables.throughput_text(report)


def _soak(args: argparse.Namespace, report: dict[str, Any]) -> str:
    from dataclasses import fields, replace

    from etpo.benchmarks import soak, tables

    base = soak.QUICK if args.quick else soak.SoakSettings()
    given = {f.name: getattr(args, f.name) for f in fields(base) if getattr(args, f.name) is not None}
    settings = replace(base, **given)
    out = _workdir(args) or Path(f"runs/soak-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    report.update(soak.run_soak(settings, out, progress=_progress))
    return tables.soak_text(report)


def _design(args: argparse.Namespace, report: dict[str, Any]) -> str:
    from etpo.benchmarks import design_scaling as ds
    from etpo.benchmarks import tables

    lmi = args.lmi or ds.LMI_SIZES
    lp = args.lp or ds.LP_SIZES
    if args.quick:
        lmi = [n for n in lmi if n <= ds.QUICK_LMI_MAX]
        lp = [n for n in lp if n <= ds.QUICK_LP_MAX]
    report.update(ds.run_design_scaling(lmi, lp, args.objectives, progress=_progress))
    return tables.design_scaling_text(report)


def _simulate(args: argparse.Namespace, report: dict[str, Any]) -> str:
    from etpo.benchmarks import simulate_speed, tables

    repeat = args.repeat or (1 if args.quick else 5)
    report.update(simulate_speed.run_simulate_speed(repeat, progress=_progress))
    return tables.simulate_speed_text(report)


def _telemetry(args: argparse.Namespace, report: dict[str, Any]) -> str:
    from etpo.benchmarks import tables, telemetry_cost

    horizon = args.horizon or (40.0 if args.quick else 400.0)
    report.update(telemetry_cost.run_telemetry_cost(horizon, args.h, args.chunk, args.event_every, _progress))
    return tables.telemetry_cost_text(report)


def _accuracy(args: argparse.Namespace, report: dict[str, Any]) -> str:
    from etpo.benchmarks import equal_accuracy, equal_accuracy_report

    wire = args.wire or ("off" if args.quick else "auto")
    report.update(
        equal_accuracy.run_equal_accuracy(quick=args.quick, progress=_progress, wire=None if wire == "off" else wire)
    )
    if not args.no_plot:
        base = Path(args.report).parent if args.report else Path.cwd()
        report["plots"] = equal_accuracy_report.plot_scenarios(report, Path(args.plot_dir), base)
    return equal_accuracy_report.accuracy_text(report)


#: subcommand -> the function that runs it, fills the report and returns its Markdown.
_RUNNERS = {
    "packets": _packets,
    "latency": _latency,
    "throughput": _throughput,
    "soak": _soak,
    "design": _design,
    "simulate": _simulate,
    "telemetry": _telemetry,
    "accuracy": _accuracy,
}


def run(args: argparse.Namespace) -> int:
    # BLAS threads are pinned once, on import of etpo (etpo/__init__.py); children inherit the environment.
    _check_report(args)
    started = time.monotonic()
    report: dict[str, Any] = {
        "benchmark": args.bench,
        "quick": bool(args.quick),
        "command": command_line(),
        "machine": machine_info(),
    }
    text = _RUNNERS[args.bench](args, report)
    report["wall_seconds"] = time.monotonic() - started
    _emit(args, report, text)
    _progress(f"done in {report['wall_seconds']:.1f} s")
    return 0 if report.get("ok", True) else 1
