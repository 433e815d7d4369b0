"""``etpo tune DESIGN --accuracy SPEC``: the event law and parameter with the fewest transmissions for an accuracy.

For every law of ``--laws`` the search of :func:`etpo.design_tool.tune.tune` runs the design's
scenario (simulated; ``--scenario FILE`` takes another file's ``[scenario]`` table, ``--plant``,
``--monitor`` and ``--h`` set the simulator) or replays a measured record (``--replay FILE`` with
the record flags of ``etpo simulate``). It prints the winner and the runner-up (law, parameter,
transmissions, achieved guaranteed accuracy), one progress line per evaluated point on stderr,
writes the winner's design to ``--out`` (default ``DESIGN-tuned.toml``; a new design id) and with
``--plot FILE.png`` draws transmissions against accuracy per law. On a record whose design declares
the input band its bounds cover, the band is searched too (``--input-bands``, default the declared band
times 1, 2, 4, 8 and the input's whole range), for every law; the report names the band each law chose,
and the tuned design carries its bounds re-declared for it.

Exit status: 0 a law meets SPEC, 1 none does, 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from pathlib import Path

from etpo.design_tool.accuracy_spec import AccuracySpec
from etpo.design_tool.tune import (
    FAMILIES,
    MIXED_REL,
    Point,
    Recorded,
    Scenario,
    Simulated,
    TuneResult,
    default_bands,
    tune,
)
from etpo.shared.cli_values import json_safe
from etpo.shared.design_file import Design, load_design, save_design
from etpo.shared.errors import InputError
from etpo.shared.plant_file import Scenario as PlantScenario
from etpo.shared.readings_cli import add_record_arguments
from etpo.shared.sensor_core import MONITORS

__all__ = ["DESCRIPTION", "add_arguments", "format_point", "run"]

DESCRIPTION = (
    "Search each event law's parameter for the fewest transmissions that meet a guaranteed accuracy "
    "(e.g. --accuracy x1<=0.01,x2<=0.02@T/2) on the design's scenario or a measured record; report the "
    "winner and the runner-up and write the tuned design. Exit 0 found, 1 no law meets it, 2 bad input."
)

_SIMULATOR_FLAGS = (("scenario", None), ("plant", "linear"), ("monitor", "exact"), ("h", 1e-3))
_RECORD_FLAGS = ("plant_file", "time_column", "output_columns", "input_columns", "input_band")


def _laws(text: str) -> list[str]:
    names = [v.strip() for v in text.split(",") if v.strip()]
    bad = [n for n in names if n not in FAMILIES]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"expected some of {','.join(FAMILIES)}, got {text!r}")
    return names


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("design", help="design file written by `etpo design` or `etpo check`")
    p.add_argument(
        "--accuracy",
        required=True,
        metavar="SPEC",
        help="what must hold, e.g. x1<=0.01,x2<=0.02@T/2 or y1<=1.5@100 or mean:x1<=0.005: the largest guaranteed "
        "half-width of a state's or output's bracket after a settling time (s, T or T/k; an item without one takes "
        "the last item's)",
    )
    p.add_argument(
        "--laws",
        type=_laws,
        default=list(FAMILIES),
        metavar="L1,L2",
        help=f"laws to search (default {','.join(FAMILIES)})",
    )
    p.add_argument(
        "--mixed-rel",
        type=float,
        default=MIXED_REL,
        metavar="R",
        help=f"the mixed law's relative half-width while its delta is searched (default {MIXED_REL:g})",
    )
    p.add_argument("--out", metavar="TUNED.toml", help="where the winner's design goes (default DESIGN-tuned.toml)")
    p.add_argument("--plot", metavar="FILE.png", help="draw transmissions against accuracy per law")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the report")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    g = p.add_argument_group("simulated scenario (default: the design's own)")
    g.add_argument(
        "--scenario", metavar="FILE.toml", help="take the [scenario] table of this file (plant or design file)"
    )
    g.add_argument("--plant", choices=("linear", "nonlinear"), default="linear", help="plant simulator")
    g.add_argument("--monitor", choices=MONITORS, default="exact", help="exact event times or checks every --h s")
    g.add_argument("--h", type=float, default=1e-3, metavar="H", help="check interval of --monitor sampled [s]")
    r = p.add_argument_group("replay of a measured record (instead of the simulator)")
    r.add_argument("--replay", metavar="FILE", help="tune on this record (.csv or .parquet)")
    r.add_argument(
        "--input-bands",
        metavar="auto|declared|B1,B2",
        default="auto",
        help="held-input bands searched with each law's parameter: auto (the declared band x 1, 2, 4, 8 and the "
        "input's whole range), declared (the design's own), or a list (default auto)",
    )
    add_record_arguments(r)


def run(args: argparse.Namespace) -> int:
    from etpo.design_tool.plots import check_figure_path

    plot_path = check_figure_path(args.plot) if args.plot else None
    out = Path(args.out) if args.out else Path(args.design).with_name(Path(args.design).stem + "-tuned.toml")
    if not (out.parent if str(out.parent) else Path(".")).is_dir():
        raise InputError(f"--out {str(out)!r}: directory {str(out.parent)!r} does not exist")
    if not args.mixed_rel > 0 or args.mixed_rel == float("inf"):
        raise InputError(f"--mixed-rel must be a positive number, got {args.mixed_rel}")
    design = load_design(args.design)
    spec = AccuracySpec.for_system(args.accuracy, design.system)
    design, scenario = _scenario(design, args)

    def progress(msg: str) -> None:
        if not args.quiet:
            print(f"etpo tune: {msg}", file=sys.stderr, flush=True)

    bands = _bands(design, scenario, args)
    result = tune(design, spec, scenario, args.laws, progress, mixed_rel=args.mixed_rel, bands=bands)
    if result.tuned is not None:
        save_design(result.tuned, out)
    if plot_path is not None:
        from etpo.design_tool.plots import save_figure
        from etpo.design_tool.tune_plot import tune_figure

        save_figure(tune_figure(result), plot_path)
    if args.json:
        report = {**result.to_dict(), "out": str(out) if result.tuned is not None else None}
        print(json.dumps(json_safe(report)))
    else:
        print(format_report(result, out if result.tuned is not None else None, plot_path))
    return 0 if result.winner is not None else 1


def _scenario(design: Design, args: argparse.Namespace) -> tuple[Design, Scenario]:
    if args.replay is None:
        given = [k for k in _RECORD_FLAGS if getattr(args, k) is not None]
        if given:
            raise InputError(f"--{given[0].replace('_', '-')} is for a record: it needs --replay FILE")
        if args.scenario is not None:
            design = design.with_scenario(_scenario_table(design, args.scenario))
        if not args.h > 0:
            raise InputError(f"--h must be > 0 s, got {args.h}")
        return design, Simulated(plant=args.plant, monitor=args.monitor, h=args.h, label="simulated scenario")
    for dest, default in _SIMULATOR_FLAGS:
        if getattr(args, dest) != default:
            raise InputError(f"--{dest} is for the simulator: a --replay runs the record's readings")
    from etpo.shared.readings_cli import record_setup

    return design, Recorded.from_setup(record_setup(args.replay, args, design), f"record {args.replay}")


def _bands(design: Design, scenario: Scenario, args: argparse.Namespace) -> tuple[float, ...] | None:
    """``--input-bands`` as the bands to search (``None``: the design's own)."""
    text = args.input_bands.strip()
    if not isinstance(scenario, Recorded):
        if text != "auto":
            raise InputError("--input-bands is for a record: it needs --replay FILE")
        return None
    held = None if design.uncertainty is None else design.uncertainty.input_band
    if held is not None and args.input_band is not None:
        raise InputError(
            f"--input-band: the design's bounds cover an input band of {held:g} (its id), the sensor keeps that one; "
            "to try others use --input-bands"
        )
    if text == "declared":
        return None
    if text == "auto":
        return default_bands(design, scenario)
    try:
        bands = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise InputError(f"--input-bands: expected auto, declared or numbers B1,B2, got {text!r}") from None
    if not bands or not all(b >= 0 and b != float("inf") for b in bands):
        raise InputError(f"--input-bands: every band must be a finite number >= 0, got {text!r}")
    if design.uncertainty is None:
        raise InputError("--input-bands: the design declares no [uncertainty] bounds to hold the input in")
    return bands


def _scenario_table(design: Design, path: str) -> PlantScenario:
    try:
        raw = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise InputError(f"--scenario {path!r}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"--scenario {path!r}: not TOML ({exc})") from None
    if "scenario" not in raw:
        raise InputError(f"--scenario {path!r}: no [scenario] table")
    try:
        sc = PlantScenario.parse(raw["scenario"], design.system)
    except InputError as exc:
        raise InputError(f"--scenario {path!r}: {exc}") from None
    own = design.scenario
    xhat0 = sc.xhat0 if "xhat0" in raw["scenario"] else own.xhat0
    xlow0 = sc.xlow0 if "xlow0" in raw["scenario"] else own.xlow0
    return type(sc)(sc.x0, xhat0, xlow0, sc.horizon, sc.input)


def format_point(p: Point, result: TuneResult) -> str:
    """``predictive delta 0.0088, input band 2: 183 sends, x1 0.01999 (<= 0.02), x2 ...``."""
    reqs = result.spec.requirements
    ach = ", ".join(f"{q.label} {a:.4g} (<= {q.bound:g})" for q, a in zip(reqs, p.achieved, strict=True))
    band = "" if p.input_band is None else f", input band {p.input_band:.4g}"
    return f"{p.kind} {p.param} {p.value:.4g}{band}: {p.sends} sends, {ach}"


def format_report(result: TuneResult, out: Path | None, plot: Path | None) -> str:
    """The human-readable report."""
    lines = [f"accuracy {result.spec.text} on the {result.scenario}"]
    for name, label in (("winner", result.winner), ("runner-up", result.runner_up)):
        if label is not None:
            lines.append(f"{name + ':':<11}{format_point(label, result)}")
    for kind, lr in result.laws.items():
        if lr.best is not None and lr.best.input_band is not None:
            lines.append(f"{'':<11}{kind}: {lr.best.sends} sends at input band {lr.best.input_band:.4g}")
        if lr.best is None:
            closest = min(lr.points, key=lambda p: result.spec.worst_ratio(p.achieved), default=None)
            extra = "" if closest is None else f"; closest {format_point(closest, result)}"
            lines.append(f"{'':<11}{kind}: no parameter met the accuracy ({len(lr.points)} tried{extra})")
        elif not lr.verified:
            lines.append(f"{'':<11}{kind}: its best point did not reproduce when run again")
    if result.winner is None:
        lines.append("no law met the accuracy: ask for less, or a longer settling time")
    if out is not None and result.tuned is not None:
        lines.append(f"tuned design {result.tuned.design_id} ({result.tuned.law.summary}) written to {out}")
    if plot is not None:
        lines.append(f"plot written to {plot}")
    return "\n".join(lines)
