"""``etpo design``: design a certified observer gain for a plant file, optionally write a design file."""

from __future__ import annotations

import argparse
import sys

from etpo.design_tool.cli_common import (
    add_law_arguments,
    dump_json,
    format_gain,
    law_from_args,
    load_plant,
    plant_warnings,
    warn_hazards,
)
from etpo.design_tool.design import METHODS, OBJECTIVES, DesignResult, design_for_plant, make_design
from etpo.shared.design_file import EventLawConfig, save_design
from etpo.shared.errors import DesignError
from etpo.shared.plant_file import PlantFile

__all__ = ["DESCRIPTION", "add_arguments", "format_result", "run"]

DESCRIPTION = (
    "Design an observer gain L for an event-based positive observer: Theorem 1 of the paper as an LMI "
    "(--method lmi) or a linear copositive LP (--method lp), then certify it independently. "
    "--objective decay maximises the certified decay rate of the estimation error."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("plant", metavar="PLANT.toml", help="plant file (see `etpo examples`)")
    add_law_arguments(p)
    p.add_argument("--method", choices=METHODS, default="lmi", help="lmi (Theorem 1, cvxpy) or lp (HiGHS)")
    p.add_argument("--objective", choices=OBJECTIVES, default="feasible", help="feasible or decay (default feasible)")
    p.add_argument(
        "--max-decay", type=float, default=None, metavar="SIGMA", help="decay search cap, 1/s (default 10 max|A_ii|)"
    )
    p.add_argument("--solver", choices=("CLARABEL", "SCS"), default=None, help="SDP solver for lmi (default by size)")
    p.add_argument("-o", "--output", metavar="DESIGN.toml", help="write the design file here")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the report")
    p.add_argument("-v", "--verbose", action="store_true", help="one line per solver call on stderr")


def format_result(pf: PlantFile, law: EventLawConfig, r: DesignResult) -> str:
    """The human-readable report of a design."""
    s = pf.system
    cert = r.certificate
    yes = {True: "yes", False: "NO", None: "not checked"}
    lines = [
        f"plant {s.name!r}: n = {s.n} states, r = {s.r} output(s); alpha = {law.alpha:g}, beta = {law.beta:g}",
        f"method {r.method}, objective {r.objective}: {r.solver}, status {r.status}, "
        f"{r.solves} solve(s), {r.seconds:.3g} s",
        "gain L:",
        *format_gain(r.L, s.state_names),
    ]
    if r.P is not None and s.n <= 12:
        lines.append("P = diag(" + ", ".join(f"{v:.6g}" for v in r.P) + ")")
    if s.n <= 12:
        lines.append(("Q" if r.P is not None else "q") + " = diag(" + ", ".join(f"{v:.6g}" for v in r.Q) + ")")
    lines += [
        f"lambda (smallest for Theorem 1)      {r.lam:.6g}",
        f"Theorem 2 bound alpha/((alpha+1)|A|) {r.zeno_bound:.6g} s   (|A|_2 = {cert.plant_norm:.6g})",
        f"spectral abscissa of A - L C         {r.spectral_abscissa:.6g}",
        f"certified decay rate                 {r.decay_rate:.6g} 1/s"
        + (f"   (solved at sigma = {r.sigma:.6g})" if r.objective == "decay" else ""),
        "certificate: "
        + ", ".join(f"{k} {yes[v]}" for k, v in cert.checks.items())
        + (f"   (largest LMI eigenvalue {cert.lmi_max_eig:.4g})" if cert.lmi_max_eig is not None else ""),
    ]
    if r.interval is not None:
        lines.append(
            "interval certificate: "
            + ", ".join(f"{k} {yes[v]}" for k, v in r.interval.checks.items())
            + f"   (smallest off-diagonal of A_lo - L C {r.interval.metzler_margin:.4g}, "
            f"spectral abscissa of A_hi - L C {r.interval.spectral_abscissa:.6g})"
        )
    lines += [f"note: {n}" for n in r.notes]
    lines += [f"warning: {w}" for w in plant_warnings(pf)]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    pf = load_plant(args.plant)
    law = law_from_args(args)
    warn_hazards("design", pf.system, pf.scenario, law)
    progress = (lambda msg: print(msg, file=sys.stderr)) if args.verbose else None
    try:
        result = design_for_plant(
            pf,
            law,
            method=args.method,
            objective=args.objective,
            max_decay=args.max_decay,
            solver=args.solver,
            progress=progress,
        )
    except DesignError as exc:
        if args.json:
            dump_json({"feasible": False, "error": str(exc), "method": args.method, "objective": args.objective})
        raise
    out = result.as_dict()
    out["warnings"] = plant_warnings(pf)
    if args.output:
        design = make_design(pf, law, result)
        save_design(design, args.output)
        out["design_id"] = design.design_id
        out["output"] = args.output
    if args.json:
        dump_json(out)
    else:
        print(format_result(pf, law, result))
        if args.output:
            print(f"design {out['design_id']} written to {args.output}")
    return 0
