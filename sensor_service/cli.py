"""``etpo sensor DESIGN.toml``: the sensor service's command line (also ``python -m etpo.sensor_service``)."""

from __future__ import annotations

import argparse
import logging
import math

from etpo.sensor_service.fleet import fleet_specs
from etpo.sensor_service.service import PlantSpec, SensorRun, fleet_summary, start_warnings
from etpo.shared import service_cli
from etpo.shared.cli_values import source_options
from etpo.shared.design_file import load_design
from etpo.shared.errors import InputError
from etpo.shared.logs import set_plant
from etpo.shared.sensor_core import MONITORS, POLICIES, SampleSource
from etpo.shared.zenoh_session import config_from_args

log = logging.getLogger("etpo.sensor")

__all__ = ["DESCRIPTION", "add_arguments", "run"]

DESCRIPTION = (
    "Run the plant of DESIGN.toml and its event law, and publish each transmission over Zenoh "
    "(reliable, cached for late observers) on etpo/<plant-id>/y."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    service_cli.add_service_arguments(p)
    p.add_argument("--plant-id", metavar="ID", help=service_cli.PLANT_ID_HELP)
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


def run(args: argparse.Namespace) -> int:
    service_cli.setup_logging("sensor", args)
    speed = service_cli.non_negative(args.speed, "--speed")
    linger = service_cli.non_negative(args.linger, "--linger")
    cache = service_cli.at_least_one(args.cache, "--cache")
    summary_path = service_cli.check_summary_path(args.summary)
    design = load_design(args.design)
    plant_id = service_cli.resolve_plant_id(args.plant_id, design)
    set_plant(plant_id if args.plants is None else f"{plant_id}-*")
    design = design.with_scenario(design.scenario.with_overrides(x0=args.x0, horizon=args.horizon))
    fleet = args.plants is not None
    if fleet:
        service_cli.at_least_one(args.plants, "--plants")
    service_cli.check_rerun_one_plant(args, fleet, "use it without --plants")
    spread = args.x0_spread
    if not math.isfinite(spread) or not 0.0 <= spread <= 1.0:
        raise InputError(f"--x0-spread must be between 0 and 1, got {spread}")
    if spread and not fleet:
        raise InputError("--x0-spread needs --plants")
    options = source_options(args)
    if fleet:
        plants = fleet_specs(design, plant_id, args.plants, spread, **options)
    else:
        plants = [PlantSpec(plant_id, SampleSource(design, **options))]
    for line in start_warnings(design, plants[0].source, args.plant):
        log.warning("%s", line)
    run_id = service_cli.resolve_run_id(args.run_id)
    conf = config_from_args(args)
    with service_cli.open_service(args, "sensor", design, run_id=run_id, conf=conf, summary_path=summary_path) as svc:
        sensor = SensorRun(
            svc.session,
            design,
            plants=plants,
            speed=speed,
            period=args.period,
            linger=linger,
            cache=cache,
            telemetry=svc.telemetry,
            stop=svc.stop,
            plant=args.plant,
        )
        summary = sensor.run()
        data = fleet_summary(sensor.summaries) if fleet else summary.to_dict()
        # Before the session closes: the summary is safe even if closing gets stuck.
        svc.save_summary(data, then="closing the Zenoh session")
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
