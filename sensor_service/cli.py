"""``etpo sensor DESIGN.toml``: the sensor service's command line (also ``python -m sensor_service``)."""

from __future__ import annotations

import argparse
import math

from sensor_service.fleet import fleet_specs
from sensor_service.service import PlantSpec, SensorRun, fleet_summary
from shared.design_file import load_design
from shared.errors import InputError
from shared.keys import validate_plant_id
from shared.sensor_core import MONITORS, POLICIES, SampleSource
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

__all__ = ["DESCRIPTION", "add_arguments", "run"]

DESCRIPTION = (
    "Run the plant of DESIGN.toml and its event law, and publish each transmission over Zenoh "
    "(reliable, cached for late observers) on etpo/<plant-id>/y."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_service_arguments(p)
    p.add_argument("--plant-id", metavar="ID", help=PLANT_ID_HELP)
    p.add_argument(
        "--plants",
        type=int,
        default=None,
        metavar="N",
        help="host N plants of the design in this process, ids ID-0 ... ID-<N-1> (default: one plant, ID)",
    )
    p.add_argument(
        "--x0-spread",
        type=float,
        default=0.0,
        metavar="S",
        help="with --plants: plant k starts at x0 (1 - S k / (N - 1)), 0 <= S <= 1 (default 0: all alike)",
    )
    g = p.add_argument_group("sensor")
    g.add_argument("--policy", choices=POLICIES, default="event", help="when to transmit (default: event)")
    g.add_argument(
        "--period", type=float, default=1.0, metavar="P", help="period of --policy periodic and of the baseline [s]"
    )
    g.add_argument("--deadband", type=float, default=0.0, metavar="D", help="threshold of --policy deadband")
    g.add_argument("--monitor", choices=MONITORS, default="exact", help="exact event times or checks every --h s")
    g.add_argument("--h", type=float, default=1e-3, metavar="H", help="check interval of --monitor sampled [s]")
    g.add_argument("--plant", choices=("linear", "nonlinear"), default="linear", help="plant simulator")
    g.add_argument(
        "--speed", type=float, default=1.0, metavar="S", help="plant seconds per wall second; 0 = as fast as possible"
    )
    g.add_argument("--horizon", type=float, metavar="T", help="plant seconds to run (default: the design's scenario)")
    g.add_argument("--x0", metavar="X", help="true initial state, comma-separated (default: the scenario's)")
    g.add_argument(
        "--linger",
        type=float,
        default=1.0,
        metavar="SEC",
        help="wall seconds to keep serving the cache after the end (default 1)",
    )
    g.add_argument(
        "--cache", type=int, default=10_000, metavar="N", help="samples kept for late observers (default 10000)"
    )


def _non_negative(value: float, flag: str) -> float:
    if not math.isfinite(value) or value < 0:
        raise InputError(f"{flag} must be a finite number >= 0, got {value}")
    return value


def run(args: argparse.Namespace) -> int:
    setup_logging("sensor")
    speed = _non_negative(args.speed, "--speed")
    linger = _non_negative(args.linger, "--linger")
    if args.cache < 1:
        raise InputError(f"--cache must be at least 1, got {args.cache}")
    summary_path = check_summary_path(args.summary)
    design = load_design(args.design)
    plant_id = validate_plant_id(args.plant_id) if args.plant_id else default_plant_id(design.system.name)
    design = design.with_scenario(design.scenario.with_overrides(x0=args.x0, horizon=args.horizon))
    fleet = args.plants is not None
    if fleet:
        if args.plants < 1:
            raise InputError(f"--plants must be at least 1, got {args.plants}")
        if args.rerun and args.rerun[0] != "off":
            raise InputError("--rerun shows one plant: use it without --plants")
    spread = args.x0_spread
    if not math.isfinite(spread) or not 0.0 <= spread <= 1.0:
        raise InputError(f"--x0-spread must be between 0 and 1, got {spread}")
    if spread and not fleet:
        raise InputError("--x0-spread needs --plants")
    options = {
        "policy": args.policy,
        "period": args.period,
        "deadband": args.deadband,
        "monitor": args.monitor,
        "h": args.h,
        "plant": args.plant,
    }
    if fleet:
        plants = fleet_specs(design, plant_id, args.plants, spread, **options)
    else:
        plants = [PlantSpec(plant_id, SampleSource(design, **options))]
    run_id = resolve_run_id(args.run_id)
    conf = config_from_args(args)
    guard = ShutdownGuard("etpo sensor")
    with (
        guard,
        telemetry_from_args(args, role="sensor", run_id=run_id, design=design) as telemetry,
        service_session(conf, "sensor's Zenoh session", guard) as (session, stop),
    ):
        sensor = SensorRun(
            session,
            design,
            plants=plants,
            speed=speed,
            period=args.period,
            linger=linger,
            cache=args.cache,
            telemetry=telemetry,
            stop=stop,
            plant=args.plant,
        )
        summary = sensor.run()
        data = fleet_summary(sensor.summaries) if fleet else summary.to_dict()
        data["run_id"] = run_id
        # Before the session closes: the summary is safe even if closing gets stuck.
        write_summary(summary_path, data)
        guard.arm("closing the Zenoh session")
    if fleet:
        print(
            f"sensor: {data['plant_count']} plants {'/'.join(data['ended'])}; {data['samples_sent']} samples sent "
            f"({data['payload_bytes']} bytes), periodic equivalent {data['periodic_equivalent']}, "
            f"saving {data['saving_percent']:.1f} %, max lag {data['max_lag_s']:.3f} s",
            flush=True,
        )
    else:
        print(summary.report(), flush=True)
    return 0
