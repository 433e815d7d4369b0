"""``etpo observer DESIGN.toml``: the observer service's command line (also ``python -m etpo.observer_service``)."""

from __future__ import annotations

import argparse
import sys

from etpo.observer_service.exits import EXIT_OK
from etpo.observer_service.idle_wait import spin_seconds
from etpo.observer_service.plant_table import DEFAULT_IDLE
from etpo.observer_service.service import DEFAULT_MAX_PLANTS, ObserverService
from etpo.shared import service_cli
from etpo.shared.design_file import load_design
from etpo.shared.errors import InputError
from etpo.shared.keys import PlantKeys
from etpo.shared.logs import set_plant
from etpo.shared.stream_auth import KeyRing, add_key_arguments
from etpo.shared.zenoh_session import config_from_args

__all__ = ["DESCRIPTION", "add_arguments", "format_report", "grace_from_args", "run"]

DESCRIPTION = (
    "Subscribe to the samples of one plant (or of every plant matching a pattern), validate every message, "
    "propagate the upper and lower estimates exactly and publish them on etpo/<plant-id>/estimate."
)


#: ``--engine``: with or without the batch engine; both publish the same messages (to round-off).
ENGINES: dict[str, bool] = {"batched": True, "sequential": False}


def add_arguments(p: argparse.ArgumentParser) -> None:
    service_cli.add_service_arguments(p)
    which = p.add_mutually_exclusive_group()
    which.add_argument("--plant-id", metavar="ID", help=service_cli.PLANT_ID_HELP)
    which.add_argument(
        "--plants",
        metavar="PATTERN",
        help="follow every plant whose sample key matches PATTERN, e.g. 'etpo/*/y' or 'etpo/line1-$*/y'",
    )
    g = p.add_argument_group("observer")
    for flag, kw in _OPTIONS:
        g.add_argument(flag, **kw)
    add_key_arguments(p.add_argument_group("stream authentication"))  # --key FILE | --key-dir DIR (issue 17)


_MAX = DEFAULT_MAX_PLANTS
#: ``--grace`` defaults to this many Zenoh leases (``--lease``, default :data:`_LEASE` s): a sensor
#: frozen or cut off for less than that comes back, one gone for longer is declared stale.
_GRACE_LEASES, _LEASE = 3, 10.0
#: The observer's own options: flag, then ``add_argument``'s keywords.
_OPTIONS: tuple[tuple[str, dict], ...] = (
    ("--publish-rate", dict(type=float, default=10.0, metavar="HZ", help="estimates per plant second between samples "
                            "(default 10; 0 = only on samples and status changes)")),
    ("--gap-timeout", dict(type=float, default=2.0, metavar="SEC", help="wall seconds to wait for missing samples "
                           "before declaring them lost (default 2)")),
    ("--until-end", dict(action="store_true", help="exit once every plant followed has ended its session, or its "
                         "sensor vanished for --grace: 0 only if every sample up to the END was applied, else 4 "
                         "(incomplete) or 5 (stale); see docs/deploy.md")),
    ("--grace", dict(type=float, default=None, metavar="SEC", help="with --until-end: wall seconds a vanished sensor "
                     f"may take to come back (default {_GRACE_LEASES} x --lease, i.e. {_GRACE_LEASES * _LEASE:g})")),
    ("--max-plants", dict(type=int, default=_MAX, metavar="N", help=f"follow at most N plants (default {_MAX}); a new "
                          "plant takes the slot of one that sent nothing valid for 2 s, else its messages are counted "
                          "under 'capacity'")),
    ("--plant-idle", dict(type=float, default=DEFAULT_IDLE, metavar="SEC", help="forget a plant that sent nothing "
                          f"valid for SEC wall seconds and whose sensor is not alive (default {DEFAULT_IDLE:g})")),
    ("--checkpoint", dict(metavar="FILE.json", help="save every plant's state to FILE (atomically) and restore it "
                          "from there at start")),
    ("--checkpoint-every", dict(type=float, default=1.0, metavar="SEC", help="wall seconds between checkpoint writes "
                                "while something changes (default 1)")),
    ("--idle-spin", dict(type=float, default=0.0, metavar="US", help="poll for the next sample for US microseconds "
                         "before blocking (default 0: block at once); lowers a lone sample's latency where idle CPUs "
                         "are slow to wake (VMs), at the cost of up to one core while samples come that close")),
    ("--engine", dict(choices=ENGINES, default="batched", help="batched (default): samples that arrive together are "
                      "decoded, propagated and encoded together (observer_service/batch.py); sequential: one at a "
                      "time (the reference path)")),
)  # fmt: skip


def format_report(summary: dict) -> str:
    """A few lines per plant for the terminal."""
    lines = []
    for pid, p in summary["plants"].items():
        received = ", ".join(f"{k} {v}" for k, v in p["received"].items())
        final = p["final"]
        why = p.get("not_guaranteed_because") or []
        because = (
            f": not guaranteed because {why[0]}" + (f" (+{len(why) - 1} more)" if len(why) > 1 else "") if why else ""
        )
        auth = "authenticated" if p.get("authenticated") else "unauthenticated"
        lines.append(f"observer {pid}: {p['status']}{because} ({received}; lost {p['lost']}, gaps {p['gaps']}), {auth}")
        if final is not None:
            lines.append(f"  t = {final['t']:g} s  lower {final['lower']}  upper {final['upper']}")
    if not summary["plants"]:
        lines.append(f"observer: no plant seen on {summary['following']}")
    return "\n".join(lines)


def grace_from_args(args: argparse.Namespace) -> float:
    """``--grace``, checked, or its default: :data:`_GRACE_LEASES` leases."""
    if args.grace is None:
        return _GRACE_LEASES * (args.lease if args.lease is not None else _LEASE)
    if not args.until_end:
        raise InputError("--grace needs --until-end")
    return service_cli.non_negative(args.grace, "--grace")


def run(args: argparse.Namespace) -> int:
    service_cli.setup_logging("observer", args)
    rate = service_cli.non_negative(args.publish_rate, "--publish-rate")
    gap_timeout = service_cli.non_negative(args.gap_timeout, "--gap-timeout")
    every = service_cli.non_negative(args.checkpoint_every, "--checkpoint-every")
    max_plants = service_cli.at_least_one(args.max_plants, "--max-plants")
    grace = grace_from_args(args)
    plant_idle = service_cli.non_negative(args.plant_idle, "--plant-idle")
    idle_spin = spin_seconds(args.idle_spin)
    summary_path = service_cli.check_summary_path(args.summary)
    checkpoint = service_cli.check_output_path(args.checkpoint, "--checkpoint")
    design = load_design(args.design)
    stream_keys = KeyRing.from_flags(args.key, args.key_dir)
    if args.plants:
        keys = PlantKeys.for_pattern(args.plants)
    else:
        keys = PlantKeys.for_plant(service_cli.resolve_plant_id(args.plant_id, design))
    set_plant(keys.plant)
    run_id = service_cli.resolve_run_id(args.run_id)
    conf = config_from_args(args)
    service_cli.check_rerun_one_plant(args, keys.is_pattern, "use it with --plant-id, not --plants")
    with service_cli.open_service(args, "observer", design, run_id=run_id, conf=conf, summary_path=summary_path) as svc:

        def finish(summary: dict) -> None:
            # The summary is safe first; from here the shutdown has its grace even without a signal (--until-end).
            svc.save_summary(summary, then="undeclaring the Zenoh subscriptions")

        service = ObserverService(
            svc.session, design, keys, publish_rate=rate, gap_timeout=gap_timeout, telemetry=svc.telemetry,
            stop=svc.stop, until_end=args.until_end, grace=grace, max_plants=max_plants, plant_idle=plant_idle,
            checkpoint=checkpoint, checkpoint_every=every, on_finish=finish, batched=ENGINES[args.engine],
            stream_keys=stream_keys, idle_spin=idle_spin,
        )  # fmt: skip
        summary = service.run()
    svc.save_summary(summary)
    print(format_report(summary), flush=True)
    outcome = summary["until_end"]
    if outcome is None or outcome["code"] == EXIT_OK:
        return EXIT_OK
    why = outcome["why"]
    more = f" (+{len(why) - 1} more)" if len(why) > 1 else ""
    print(f"etpo observer: exit {outcome['code']}: {why[0]}{more}", file=sys.stderr, flush=True)
    return int(outcome["code"])
