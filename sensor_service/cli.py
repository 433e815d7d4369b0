"""``etpo sensor DESIGN.toml``: the sensor service's command line (also ``python -m etpo.sensor_service``).

``--source`` says where the readings come from: ``sim`` (the design's plant, simulated; the
default), ``replay FILE`` (a measured record, played at ``--speed``, 0 = as fast as possible) or
``zenoh KEYEXPR`` (a device's raw readings, live; the input on ``--input-key``). A measured
source runs the event law on its readings (:mod:`etpo.shared.readings`).
"""

from __future__ import annotations

import argparse
import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from etpo.sensor_service.design_watch import DesignWatch
from etpo.sensor_service.fleet import fleet_specs
from etpo.sensor_service.service import PlantSpec, SensorRun, fleet_summary, start_warnings
from etpo.shared import service_cli
from etpo.shared.cli_values import source_options
from etpo.shared.design_file import Design, load_design
from etpo.shared.errors import InputError
from etpo.shared.first_reading import check_first_reading
from etpo.shared.keys import PlantKeys
from etpo.shared.logs import set_plant
from etpo.shared.readings import record_readings
from etpo.shared.readings_cli import add_record_arguments, input_band, record_setup
from etpo.shared.sensor_core import MONITORS, POLICIES, SampleSource
from etpo.shared.stream_auth import KeyRing, add_key_arguments
from etpo.shared.zenoh_session import config_from_args

if TYPE_CHECKING:
    from etpo.sensor_service.live import ZenohReadings

log = logging.getLogger("etpo.sensor")

__all__ = ["DESCRIPTION", "add_arguments", "run"]

DESCRIPTION = (
    "Run the plant of DESIGN.toml (or replay a measured record, or read a live Zenoh key) through its event law, "
    "and publish each transmission over Zenoh (reliable, cached for late observers) on etpo/<plant-id>/y."
)

SOURCES = ("sim", "replay", "zenoh")
#: The default ``--attest-period`` is the Zenoh lease divided by this (1 s with the default 10 s lease).
ATTESTS_PER_LEASE = 10.0
#: Zenoh's default lease [s], when ``--lease`` is not given.
_DEFAULT_LEASE = 10.0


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
    g.add_argument(
        "--source",
        nargs="+",
        default=["sim"],
        metavar="KIND",
        help="sim (default) | replay FILE (a .csv/.parquet record) | zenoh [KEYEXPR] (live readings; "
        "default key etpo/<plant-id>/raw/y)",
    )
    g.add_argument("--policy", choices=POLICIES, default="event", help="when to transmit (default: event)")
    g.add_argument(
        "--period",
        type=float,
        default=None,
        metavar="P",
        help="period of --policy periodic and of the baseline [s] (default 1; a replay: the record's)",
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
    g.add_argument(
        "--attest-period",
        type=float,
        default=None,
        metavar="SEC",
        help="while nothing else is sent, attest every SEC wall seconds the plant time the law was checked up to; "
        f"the observer guarantees nothing past the last attestation (default: the lease / {ATTESTS_PER_LEASE:g}; "
        "0 = never)",
    )
    add_key_arguments(p.add_argument_group("stream authentication"))
    r = p.add_argument_group("measured sources (--source replay | zenoh)")
    add_record_arguments(r)
    r.add_argument("--input-key", metavar="KEY", help="zenoh: key of the known input (default etpo/<plant-id>/raw/u)")
    r.add_argument(
        "--no-input",
        action="store_true",
        help="zenoh: no input key; the observer uses the design's scenario input",
    )
    r.add_argument(
        "--timestamps",
        choices=("message", "zenoh"),
        default="message",
        help="zenoh: time of a reading from its message's field (default) or from the Zenoh timestamp",
    )
    r.add_argument("--time-field", default="t", metavar="NAME", help="zenoh: the message's time field (default t)")


def _source_kind(args: argparse.Namespace) -> tuple[str, str | None]:
    kind, *rest = args.source
    if kind not in SOURCES:
        raise InputError(f"--source must be one of {', '.join(SOURCES)}, got {kind!r}")
    if len(rest) > 1 or (kind == "sim" and rest):
        raise InputError(f"--source {kind} takes {'no argument' if kind == 'sim' else 'one argument'}, got {rest}")
    if kind == "replay" and not rest:
        raise InputError("--source replay needs the record: --source replay FILE")
    return kind, (rest[0] if rest else None)


#: The simulator's flags (dest, default): a measured source has its own readings, so it refuses them.
_SIMULATOR_FLAGS = (
    ("policy", "event"), ("deadband", 0.0), ("monitor", "exact"), ("h", 1e-3), ("plant", "linear"), ("x0", None),
)  # fmt: skip


def _no_simulator_flags(kind: str, args: argparse.Namespace) -> None:
    for dest, default in _SIMULATOR_FLAGS:
        if getattr(args, dest) != default:
            raise InputError(f"--{dest} is for the simulator: --source {kind} sends its readings through the event law")


@dataclass(frozen=True)
class _LivePlan:
    """What a live source subscribes to, checked before the session opens."""

    key: str
    input_key: str | None
    input_band: float


def _live_plan(design: Design, plant_id: str, key: str | None, args: argparse.Namespace) -> _LivePlan:
    from etpo.sensor_service.live import validate_key

    keys = PlantKeys.for_plant(plant_id)
    input_key = None if args.no_input or design.system.m == 0 else (args.input_key or keys.raw_input)
    if input_key is None and design.system.m:
        log.warning("no input key: the observer assumes the design's scenario input")
    return _LivePlan(
        validate_key(key or keys.raw_readings, "--source zenoh"),
        None if input_key is None else validate_key(input_key, "--input-key"),
        input_band(args, design=design),
    )


def baseline_period(design: Design, kind: str, period: float | None) -> float:
    """The period of the "periodic equivalent" the summary compares with: ``--period``, else (a live
    source) the design's declared ``sample_period``, else 1 s (a replay sets the record's first)."""
    if period is not None:
        return float(period)
    if kind == "zenoh" and design.uncertainty is not None and design.uncertainty.sample_period > 0:
        return float(design.uncertainty.sample_period)  # a live sensor's own period is the one the design declares
    return 1.0


def _live_spec(
    svc: service_cli.ServiceRun, design: Design, plant_id: str, plan: _LivePlan, args: argparse.Namespace
) -> tuple[ZenohReadings, PlantSpec]:
    """The live readings (to close after the run) and the plant they feed."""
    from etpo.sensor_service.live import ZenohReadings
    from etpo.sensor_service.sources import ReadingSource

    live = ZenohReadings(
        svc.session, plan.key, input_key=plan.input_key, timestamps=args.timestamps, time_field=args.time_field,
        stopped=svc.stop.is_set,
    )  # fmt: skip
    source = ReadingSource(
        design, live, horizon=design.scenario.horizon, input_band=plan.input_band, kind="zenoh",
        extra_counts=live.skipped_counts,
    )  # fmt: skip
    for line in start_warnings(design, source, args.plant):
        log.warning("%s", line)
    log.info("reading %s%s", plan.key, f" (input on {plan.input_key})" if plan.input_key else "")
    return live, PlantSpec(plant_id, source)


def _replay_spec(design: Design, plant_id: str, path: str, args: argparse.Namespace) -> PlantSpec:
    from etpo.sensor_service.sources import ReadingSource

    setup = record_setup(path, args, design)
    readings = list(record_readings(setup.record))
    if setup.record.u.shape[1] not in (0, design.system.m):
        raise InputError(
            f"the record has {setup.record.u.shape[1]} input column(s), the design's plant has {design.system.m}"
        )
    first = readings[0]
    check_first_reading(design, None, first.t, first.y)  # the record `etpo simulate --replay` refuses, refused
    horizon = args.horizon if args.horizon is not None else readings[-1].t
    if args.period is None:
        args.period = setup.record.period
    source = ReadingSource(
        design, readings, horizon=horizon, input_band=setup.input_band, times=setup.record.t - setup.record.t[0],
        has_inputs=setup.record.u.shape[1] > 0, covered_band=setup.covered_band,
    )  # fmt: skip
    return PlantSpec(plant_id, source)


def run(args: argparse.Namespace) -> int:
    service_cli.setup_logging("sensor", args)
    speed = service_cli.non_negative(args.speed, "--speed")
    linger = service_cli.non_negative(args.linger, "--linger")
    cache = service_cli.at_least_one(args.cache, "--cache")
    lease = _DEFAULT_LEASE if getattr(args, "lease", None) is None else float(args.lease)
    attest_period = lease / ATTESTS_PER_LEASE if args.attest_period is None else args.attest_period
    attest_period = service_cli.non_negative(attest_period, "--attest-period")
    stream_keys = KeyRing.from_flags(args.key, args.key_dir)
    summary_path = service_cli.check_summary_path(args.summary)
    design = load_design(args.design)
    plant_id = service_cli.resolve_plant_id(args.plant_id, design)
    set_plant(plant_id if args.plants is None else f"{plant_id}-*")
    design = design.with_scenario(design.scenario.with_overrides(x0=args.x0, horizon=args.horizon))
    fleet = args.plants is not None
    kind, arg = _source_kind(args)
    if kind != "sim" and (fleet or getattr(args, "rerun", None)):
        raise InputError(f"--source {kind} runs one measured plant: use it without --plants and without the dashboard")
    if fleet:
        service_cli.at_least_one(args.plants, "--plants")
    service_cli.check_rerun_one_plant(args, fleet, "use it without --plants")
    spread = args.x0_spread
    if not math.isfinite(spread) or not 0.0 <= spread <= 1.0:
        raise InputError(f"--x0-spread must be between 0 and 1, got {spread}")
    if spread and not fleet:
        raise InputError("--x0-spread needs --plants")
    if kind != "sim":
        _no_simulator_flags(kind, args)
    plants: list[PlantSpec] = []
    live_plan = None
    if kind == "replay":
        plants = [_replay_spec(design, plant_id, str(arg), args)]  # the record's period is the baseline's
    args.period = baseline_period(design, kind, args.period)
    if kind == "zenoh":
        if speed != 1.0:
            log.warning("--speed is ignored for a live source: readings are sent as they arrive")
        speed = 0.0
        live_plan = _live_plan(design, plant_id, arg, args)
    elif kind == "sim":
        options = source_options(args)
        if fleet:
            plants = fleet_specs(design, plant_id, args.plants, spread, **options)
        else:
            plants = [PlantSpec(plant_id, SampleSource(design, **options))]
    if plants:
        for line in start_warnings(design, plants[0].source, args.plant):
            log.warning("%s", line)
        for spec in plants:
            stream_keys.require(spec.plant_id)  # a missing key is a one-line error before anything opens
    run_id = service_cli.resolve_run_id(args.run_id)
    conf = config_from_args(args)
    with service_cli.open_service(args, "sensor", design, run_id=run_id, conf=conf, summary_path=summary_path) as svc:
        live = None
        if live_plan is not None:
            live, spec = _live_spec(svc, design, plant_id, live_plan, args)
            plants = [spec]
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
            keys=stream_keys,
            attest_period=attest_period,
        )
        # One plant: say so if its observer refuses the samples for their design id (the observer's side).
        watch = None if fleet else DesignWatch(svc.session, PlantKeys.for_plant(plant_id).estimate, design.design_id)
        try:
            summary = sensor.run()
        finally:
            if live is not None:
                live.close()
            if watch is not None:
                watch.close()
        data = fleet_summary(sensor.summaries) if watch is None else {**summary.to_dict(), **watch.summary()}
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
