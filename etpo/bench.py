"""``etpo bench packets|latency|throughput``: benchmarks on the real transport, with honest baselines.

- ``packets``: per sampling policy, samples sent and received, payload bytes, bytes on the wire
  measured on the sensor's link (network namespaces; without root, TCP payload bytes through a
  loopback relay, ``--wire``), idle overhead, estimation error and bracket violations; Pareto plots
  of error against samples (:mod:`etpo.benchmarks.packets`).
- ``latency``: sensor publish to the observer's estimate, next to a raw Zenoh ping-pong through the
  same router (:mod:`etpo.benchmarks.latency`).
- ``throughput``: many plants through one sensor-side process and one observer process
  (:mod:`etpo.benchmarks.throughput`).

Every subcommand prints a Markdown report on stdout (``--json``: the full report as JSON instead),
progress on stderr, and with ``--report FILE.md`` also writes the Markdown to a file. ``--quick``
is the smoke version CI runs (under a minute each).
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
from etpo.shared.errors import InputError

__all__ = ["DESCRIPTION", "add_arguments", "run"]

DESCRIPTION = (
    "Benchmarks on the real transport: packets and bytes on the wire per sampling policy (with accuracy), "
    "publish-to-estimate latency against a raw Zenoh ping-pong, and observer throughput for many plants."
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


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="bench", required=True, metavar="{packets,latency,throughput}")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--quick", action="store_true", help="the smoke version (under a minute)")
    common.add_argument("--json", action="store_true", help="print the full report as JSON instead of Markdown")
    common.add_argument("--report", metavar="FILE.md", help="also write the Markdown report to FILE")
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


def _emit(args: argparse.Namespace, report: dict[str, Any], text: str) -> None:
    if args.report:
        path = Path(args.report)
        if not path.parent.is_dir():
            raise InputError(f"--report {args.report!r}: directory {str(path.parent)!r} does not exist")
        path.write_text(text + "\n")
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

    n = args.samples or (300 if args.quick else 3000)
    report.update(latency.run_latency(samples=n, progress=_progress, workdir=_workdir(args)))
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


def run(args: argparse.Namespace) -> int:
    # Matrices here are at most 8 x 8: multi-threaded BLAS only adds contention (docs/benchmarks.md).
    # Set before numpy is imported, so this process and every child it starts inherit it.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    started = time.monotonic()
    report: dict[str, Any] = {
        "benchmark": args.bench,
        "quick": bool(args.quick),
        "command": command_line(),
        "machine": machine_info(),
    }
    text = {"packets": _packets, "latency": _latency, "throughput": _throughput}[args.bench](args, report)
    report["wall_seconds"] = time.monotonic() - started
    _emit(args, report, text)
    _progress(f"done in {report['wall_seconds']:.1f} s")
    return 0
