"""``etpo observer DESIGN.toml``: the observer service's command line (also ``python -m observer_service``)."""

from __future__ import annotations

import argparse
import math

from observer_service.checkpoint import check_checkpoint_path
from observer_service.fast_path import BatchedObserverService
from observer_service.service import DEFAULT_MAX_PLANTS, ObserverService
from shared.design_file import load_design
from shared.errors import InputError
from shared.keys import PlantKeys
from shared.service_cli import (
    PLANT_ID_HELP,
    add_service_arguments,
    check_summary_path,
    default_plant_id,
    resolve_run_id,
    setup_logging,
    write_summary,
)
from shared.shutdown import ShutdownGuard
from shared.telemetry import telemetry_from_args
from shared.zenoh_session import config_from_args, service_session

__all__ = ["DESCRIPTION", "add_arguments", "format_report", "run"]

DESCRIPTION = (
    "Subscribe to the samples of one plant (or of every plant matching a pattern), validate every message, "
    "propagate the upper and lower estimates exactly and publish them on etpo/<plant-id>/estimate."
)


#: ``--engine``: both take the same arguments and publish the same messages (to round-off).
ENGINES: dict[str, type[ObserverService]] = {"batched": BatchedObserverService, "sequential": ObserverService}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_service_arguments(p)
    which = p.add_mutually_exclusive_group()
    which.add_argument("--plant-id", metavar="ID", help=PLANT_ID_HELP)
    which.add_argument(
        "--plants",
        metavar="PATTERN",
        help="follow every plant whose sample key matches PATTERN, e.g. 'etpo/*/y' or 'etpo/line1-$*/y'",
    )
    g = p.add_argument_group("observer")
    g.add_argument(
        "--publish-rate",
        type=float,
        default=10.0,
        metavar="HZ",
        help="estimates per plant second between samples (default 10; 0 = only on samples and status changes)",
    )
    g.add_argument(
        "--gap-timeout",
        type=float,
        default=2.0,
        metavar="SEC",
        help="wall seconds to wait for missing samples before declaring them lost (default 2)",
    )
    g.add_argument(
        "--until-end",
        action="store_true",
        help="exit once every plant followed has ended its session (or its sensor vanished)",
    )
    g.add_argument(
        "--max-plants",
        type=int,
        default=DEFAULT_MAX_PLANTS,
        metavar="N",
        help=f"follow at most N plants; messages of more are counted under 'capacity' (default {DEFAULT_MAX_PLANTS})",
    )
    g.add_argument(
        "--checkpoint",
        metavar="FILE.json",
        help="save every plant's state to FILE (atomically) and restore it from there at start",
    )
    g.add_argument(
        "--checkpoint-every",
        type=float,
        default=1.0,
        metavar="SEC",
        help="wall seconds between checkpoint writes while something changes (default 1)",
    )
    g.add_argument(
        "--engine",
        choices=ENGINES,
        default="batched",
        help="batched (default): samples that arrive together are decoded, propagated and encoded "
        "together (observer_service/fast_path.py); sequential: one at a time (the reference path)",
    )
    g.add_argument(
        "--no-inline",
        dest="inline",
        action="store_false",
        help="never handle a sample in Zenoh's callback, even when idle (costs a thread hand-off per sample)",
    )


def _positive_or_zero(value: float, flag: str) -> float:
    if not math.isfinite(value) or value < 0:
        raise InputError(f"{flag} must be a finite number >= 0, got {value}")
    return value


def format_report(summary: dict) -> str:
    """A few lines per plant for the terminal."""
    lines = []
    for pid, p in summary["plants"].items():
        received = ", ".join(f"{k} {v}" for k, v in p["received"].items())
        final = p["final"]
        lines.append(f"observer {pid}: {p['status']} ({received}; lost {p['lost']}, gaps {p['gaps']})")
        if final is not None:
            lines.append(f"  t = {final['t']:g} s  lower {final['lower']}  upper {final['upper']}")
    if not summary["plants"]:
        lines.append(f"observer: no plant seen on {summary['following']}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    setup_logging("observer")
    rate = _positive_or_zero(args.publish_rate, "--publish-rate")
    gap_timeout = _positive_or_zero(args.gap_timeout, "--gap-timeout")
    every = _positive_or_zero(args.checkpoint_every, "--checkpoint-every")
    if args.max_plants < 1:
        raise InputError(f"--max-plants must be at least 1, got {args.max_plants}")
    summary_path = check_summary_path(args.summary)
    checkpoint = check_checkpoint_path(args.checkpoint)
    design = load_design(args.design)
    if args.plants:
        keys = PlantKeys.for_pattern(args.plants)
    else:
        keys = PlantKeys.for_plant(args.plant_id or default_plant_id(design.system.name))
    run_id = resolve_run_id(args.run_id)
    conf = config_from_args(args)
    if keys.is_pattern and args.rerun and args.rerun[0] != "off":
        raise InputError("--rerun shows one plant: use it with --plant-id, not --plants")
    guard = ShutdownGuard("etpo observer")

    def finish(summary: dict) -> None:
        # The summary is safe first; from here the shutdown has its grace even without a signal (--until-end).
        write_summary(summary_path, {**summary, "run_id": run_id})
        guard.arm("undeclaring the Zenoh subscriptions")

    with (
        guard,
        telemetry_from_args(args, role="observer", run_id=run_id, design=design) as telemetry,
        service_session(conf, "observer's Zenoh session", guard) as (session, stop),
    ):
        service = ENGINES[args.engine](
            session,
            design,
            keys,
            publish_rate=rate,
            gap_timeout=gap_timeout,
            telemetry=telemetry,
            stop=stop,
            until_end=args.until_end,
            max_plants=args.max_plants,
            checkpoint=checkpoint,
            checkpoint_every=every,
            on_finish=finish,
            inline=args.inline,
        )
        summary = service.run()
    summary["run_id"] = run_id
    write_summary(summary_path, summary)
    print(format_report(summary), flush=True)
    return 0
