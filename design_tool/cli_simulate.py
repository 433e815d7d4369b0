"""``etpo simulate DESIGN.toml``: sensor and observer of a design in one process, no network.

Prints a short report (or, with ``--json``, one JSON object) of the run made by
:func:`etpo.design_tool.simulation.simulate`: the triggered events (the transmission at ``t0`` not
counted), the minimum inter-event time next to Theorem 2's bound, the bracket margins
``min(upper - x)`` and ``min(x - lower)`` and whether the theory guarantees them, and the
point-estimate error. ``--rule``, ``--abs-threshold`` and ``--min-inter-event`` override the
design's event law for this run only.

``--replay FILE`` replays a measured record instead of simulating
(:mod:`etpo.design_tool.replay`): readings -> event law -> observer, the bracket checked against
every reading (``output_coverage``); the record's columns come from ``--plant-file``'s
``[record]`` table or the column flags.

Exit status: 0 when the bracket held and the theory guarantees it, 1 when it broke or is not
guaranteed (``guaranteed: false``), 2 bad input.
"""

from __future__ import annotations

import argparse
import json

from etpo.design_tool.cli_common import warn_hazards
from etpo.design_tool.simulation import SimulationResult, simulate
from etpo.shared.cli_values import json_safe, source_options
from etpo.shared.design_file import RULES, Design, load_design
from etpo.shared.errors import InputError
from etpo.shared.laws import KINDS, PREDICTORS, WIDTHS
from etpo.shared.readings_cli import add_record_arguments
from etpo.shared.sensor_core import MONITORS, POLICIES

__all__ = ["DESCRIPTION", "add_arguments", "format_report", "run"]

DESCRIPTION = (
    "Run the sensor (event law) and the bracket observer of DESIGN.toml in one process, without a network, "
    "and report events, inter-event times, bracket margins and errors. "
    "Exit 0 bracket held and guaranteed, 1 bracket broken or not guaranteed, 2 bad input."
)

#: Flags that override the design's event law for one run (argparse ``dest`` = ``EventLawConfig`` field).
_LAW_FLAGS = ("rule", "abs_threshold", "min_inter_event", "kind", "rel", "width", "predictor", "open_loop")
#: The simulator's flags (dest, default): a replay has its own readings, so it refuses them.
_SIMULATOR_FLAGS = (
    ("horizon", None), ("x0", None), ("xhat0", None), ("policy", "event"), ("monitor", "exact"),
    ("plant", "linear"), ("noise", 0.0), ("grid", None),
)  # fmt: skip
#: The record flags (they need --replay).
_RECORD_FLAGS = ("plant_file", "time_column", "output_columns", "input_columns", "input_band")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("design", help="design file written by `etpo design` or `etpo check`")
    p.add_argument("--horizon", type=float, metavar="T", help="seconds of plant time (default: the design's scenario)")
    p.add_argument("--x0", metavar="X", help="true initial state, comma-separated (default: the scenario's)")
    p.add_argument("--xhat0", metavar="X", help="initial upper estimate, comma-separated (default: the scenario's)")
    p.add_argument("--rule", choices=RULES, help="event-law rule: positive (default law) or paper (the literal law)")
    p.add_argument("--abs-threshold", type=float, metavar="D", help="absolute band term delta (noise/zero guard)")
    p.add_argument("--min-inter-event", type=float, metavar="T", help="minimum inter-event time in seconds")
    p.add_argument(
        "--law",
        dest="kind",
        choices=KINDS,
        help="event law (docs/event_law.md): relative (the paper's), absolute, mixed, predictive or periodic "
        "(at --period); the band's delta is --abs-threshold",
    )
    p.add_argument("--rel", type=float, metavar="R", help="relative half-width of --law mixed")
    p.add_argument("--width", choices=WIDTHS, help="band around the prediction of --law predictive")
    p.add_argument(
        "--predictor",
        choices=PREDICTORS,
        help="centre of the --law predictive band: nominal (a point state running the nominal model, the default), "
        "model (the same with the disturbance bounds' midpoint), declared (the same running the design's "
        "[predictor] model, e.g. etpo fit's tangent) or midpoint (the bracket's midpoint)",
    )
    p.add_argument(
        "--open-loop",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="meet the driven bracket with the open-loop interval bracket at samples and checks "
        "(default: on for every law but relative)",
    )
    p.add_argument("--policy", choices=POLICIES, default="event", help="when the sensor sends (default: event)")
    p.add_argument("--period", type=float, default=1.0, metavar="P", help="period of --policy periodic [s]")
    p.add_argument("--deadband", type=float, default=0.0, metavar="D", help="threshold of --policy deadband")
    p.add_argument("--monitor", choices=MONITORS, default="exact", help="exact event times or checks every --h s")
    p.add_argument("--h", type=float, default=1e-3, metavar="H", help="check interval of --monitor sampled [s]")
    p.add_argument("--plant", choices=("linear", "nonlinear"), default="linear", help="plant simulator")
    p.add_argument("--noise", type=float, default=0.0, metavar="STD", help="measurement noise std (sampled monitor)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="seed of the noise")
    p.add_argument(
        "--clip-noise", action="store_true", help="clip the noise to the design's declared bound (a bounded sensor)"
    )
    p.add_argument("--grid", type=float, metavar="DT", help="step of the dense trace [s] (default horizon/2000)")
    p.add_argument("--max-events", type=int, default=100_000, metavar="N", help="stop a run with more events")
    p.add_argument(
        "--settle",
        type=float,
        metavar="T",
        help="settling time of late_half_width, the largest half-width per state from T on [s] (default: half the run)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the report")
    p.add_argument("--plot", metavar="FILE.png", help="write states, estimates and inter-event times to FILE.png")
    g = p.add_argument_group("replay of a measured record (instead of the simulator)")
    g.add_argument("--replay", metavar="FILE", help="replay this record (.csv or .parquet) through law and observer")
    add_record_arguments(g)


def run(args: argparse.Namespace) -> int:
    from etpo.design_tool.plots import check_figure_path

    plot_path = check_figure_path(args.plot) if args.plot else None
    design = load_design(args.design)
    overrides = {k: getattr(args, k) for k in _LAW_FLAGS if getattr(args, k) is not None}
    if args.kind is not None:  # another law: its own parameters, the others back to their defaults
        overrides = {
            "rel": 0.0,
            "width": "absolute",
            "period": 0.0,
            "predictor": "nominal",
            "open_loop": None,
            **overrides,
        }
        if args.kind == "periodic":
            overrides["period"] = args.period
    if overrides:
        design = design.with_law(**overrides)
    if args.replay is not None:
        _no_simulator_flags(args)
        return _run_replay(design, args, plot_path)
    given = [k for k in _RECORD_FLAGS if getattr(args, k) is not None]
    if given:
        raise InputError(f"--{given[0].replace('_', '-')} is for a record: it needs --replay FILE")
    scenario = design.scenario.with_overrides(x0=args.x0, xhat0=args.xhat0, horizon=args.horizon)
    warn_hazards("simulate", design.system, scenario, design.law)
    result = simulate(
        design,
        **source_options(args),
        noise_std=args.noise,
        seed=args.seed,
        x0=args.x0,
        xhat0=args.xhat0,
        horizon=args.horizon,
        grid=args.grid,
        max_events=args.max_events,
        clip_noise=args.clip_noise,
        settle=args.settle,
    )
    if plot_path is not None:
        from etpo.design_tool.plots import save_figure, simulation_figure

        save_figure(simulation_figure(result), plot_path)
    if args.json:
        print(json.dumps(json_safe(result.summary()), indent=None))
    else:
        print(format_report(result))
        if plot_path is not None:
            print(f"plot written to {plot_path}")
    return 0 if result.metrics.guaranteed and result.metrics.bracket_held else 1


def format_report(result: SimulationResult) -> str:
    """The human-readable report of one run."""
    m, s, d = result.metrics, result.settings, result.design
    law = d.law
    reasons = ", ".join(f"{k} {v}" for k, v in sorted(m.reasons.items()) if k != "initial") or "none"
    guards = []
    if law.abs_threshold > 0:
        guards.append(f"abs_threshold {law.abs_threshold:g}")
    if law.min_inter_event > 0:
        guards.append(f"min_inter_event {law.min_inter_event:g} s")
    lines = [
        f"design {d.design_id}: plant {d.system.name!r}, alpha {law.alpha:g}, beta {law.beta:g}, rule {law.rule}"
        + (f", {', '.join(guards)}" if guards else ""),
        *([f"law:      {law.summary}"] if law.kind != "relative" else []),
        f"run: policy {s.policy}, monitor {s.monitor}"
        + (f" (h = {s.h:g} s)" if s.monitor == "sampled" else "")
        + f", plant {s.plant}, horizon {s.horizon:g} s"
        + (f", noise std {s.noise_std:g} (seed {s.seed})" if s.noise_std > 0 else ""),
        f"events:   {m.events} triggered ({m.transmissions} transmissions with t0); by reason: {reasons}",
    ]
    if m.min_inter_event_time is not None:
        bound = f" (Theorem 2 bound {m.zeno_bound:.6g} s)" if m.zeno_bound is not None else ""
        lines.append(f"min IET:  {m.min_inter_event_time:.6g} s{bound}")
    status = "held" if m.bracket_held else "BROKEN"
    lines.append(
        f"bracket:  {status}, min(upper - x) = {m.min_upper_margin:.3e}, min(x - lower) = {m.min_lower_margin:.3e}"
        + ("  [guaranteed]" if m.guaranteed else "  [not guaranteed]")
    )
    lines.extend(f"  - {note}" for note in m.guarantee_notes)
    lines.extend(f"  - assumption failed at t = {f.t:.6g} s: {f.name} ({f.detail})" for f in m.failed_assumptions)
    lines.extend(f"  - unverified from t = {f.t:.6g} s: {f.name} ({f.detail})" for f in m.unverified_assumptions)
    lines.append(
        f"midpoint error: final {m.final_error:.3e}, max {m.max_error:.3e}, IAE {m.iae:.3e}; "
        f"final bracket width {m.final_width:.3e}"
    )
    late = ", ".join(f"{v:.3e}" for v in m.late_half_width)
    lines.append(f"late:     largest half-width per state from t = {m.late_from:g} s: [{late}]")
    return "\n".join(lines)


def _no_simulator_flags(args: argparse.Namespace) -> None:
    for dest, default in _SIMULATOR_FLAGS:
        if getattr(args, dest) != default:
            raise InputError(f"--{dest.replace('_', '-')} is for the simulator: a --replay runs the record's readings")


def _run_replay(design: Design, args: argparse.Namespace, plot_path: object) -> int:
    from etpo.design_tool.replay import replay
    from etpo.shared.readings import record_readings
    from etpo.shared.readings_cli import record_setup

    setup = record_setup(args.replay, args, design)
    unc = setup.plant_file.uncertainty if setup.plant_file is not None else None
    result = replay(
        design, list(record_readings(setup.record)), period=setup.record.period, uncertainty=unc,
        input_band=setup.input_band, covered_band=setup.covered_band,
    )  # fmt: skip
    if plot_path is not None:
        from etpo.design_tool.plots import save_figure
        from etpo.design_tool.replay_plot import replay_figure

        save_figure(replay_figure(result), plot_path)  # type: ignore[arg-type]
    summary = result.summary(settle=args.settle)
    if args.json:
        print(json.dumps(json_safe(summary), indent=None))
    else:
        print(format_replay_report(summary))
        if plot_path is not None:
            print(f"plot written to {plot_path}")
    return 0 if result.guaranteed and result.output_coverage == 1.0 else 1


def format_replay_report(s: dict) -> str:
    """The human-readable report of one replay (its ``--json`` summary)."""
    law = s["law"]
    lines = [
        f"design {s['design_id']}: alpha {law['alpha']:g}, beta {law['beta']:g}, rule {law['rule']}",
        *([f"law:      {law['summary']}"] if "summary" in law else []),
        f"readings: {s['samples']} ({s['readings']['used']} used, skipped {s['readings']['skipped'] or 'none'})",
        f"sent:     {s['transmissions']} of {s['periodic_equivalent']} periodic "
        f"({100 * s['transmission_fraction']:.1f} %); by reason: "
        + ", ".join(f"{k} {v}" for k, v in sorted(s["by_reason"].items())),
        f"coverage: {s['output_coverage']:.4f} of the readings inside the output bracket "
        f"({s['uncovered']} outside, {s['saturated']} saturated)",
        f"width:    output bracket median {s['output_bracket_width']['median']:.4g}, "
        f"max {s['output_bracket_width']['max']:.4g}",
        f"late:     largest half-width from t = {s['late_from']:g} s: outputs "
        f"[{', '.join(f'{v:.4g}' for v in s['late_output_half_width'])}], states "
        f"[{', '.join(f'{v:.4g}' for v in s['late_half_width'])}]",
        "bracket:  " + ("[guaranteed]" if s["guaranteed"] else "[not guaranteed]"),
    ]
    lines += [f"  - {note}" for note in s["not_guaranteed_because"]]
    lines += [f"  - failed: {f['name']} from t = {f['t']:g} s" + (f" ({f['count']} readings)" if "count" in f else "")
              for f in s["failed_assumptions"]]  # fmt: skip
    lines += [f"  - unverified from t = {f['t']:g} s: {f['name']} ({f['detail']})" for f in s["unverified_assumptions"]]
    return "\n".join(lines)
