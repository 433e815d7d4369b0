"""``etpo sweep``: one certified design per alpha, tabulated (the paper's Table 1, and more columns).

:func:`sweep_rows` is the reusable part: other commands add columns (event counts from the
simulator) through its ``extra`` callable.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

from etpo.design_tool.cli_common import add_law_arguments, dump_json, load_plant, parse_float_list, plant_warnings
from etpo.design_tool.design import METHODS, OBJECTIVES, design_for_plant, make_design
from etpo.design_tool.simulation import event_columns
from etpo.shared.design_file import Design, EventLawConfig
from etpo.shared.errors import DesignError, InputError
from etpo.shared.plant_file import PlantFile

__all__ = ["DESCRIPTION", "add_arguments", "format_table", "run", "sweep_rows"]

DESCRIPTION = (
    "Design a certified gain for each alpha and tabulate lambda, the Theorem 2 bound and the certified "
    "decay rate (progress on stderr)."
)


def sweep_rows(
    plant_file: PlantFile,
    alphas: Sequence[float],
    beta: float,
    method: str = "lmi",
    objective: str = "feasible",
    extra: Callable[[Design], dict[str, Any]] | None = None,
    *,
    rule: str = "positive",
    abs_threshold: float = 0.0,
    min_inter_event: float = 0.0,
    max_decay: float | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """One row per ``alpha``: the certified design's numbers, plus ``extra(design)`` columns.

    Every ``alpha`` is validated (with ``beta``) before the first solve, so bad input fails fast
    with :class:`~etpo.shared.errors.InputError`. A design that fails gives a row with
    ``feasible = False`` and ``error``; the others still run.

    Row keys: ``alpha, beta, feasible, lambda, zeno_bound, decay_rate, sigma, spectral_abscissa,
    L, solver, status, seconds, design_id`` (and ``error`` for failed rows).
    """
    laws = [
        EventLawConfig(
            alpha=float(a), beta=float(beta), rule=rule, abs_threshold=abs_threshold, min_inter_event=min_inter_event
        )
        for a in alphas
    ]
    if not laws:
        raise InputError("give at least one alpha")
    rows: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    for k, law in enumerate(laws, 1):
        if progress is not None:
            progress(f"[{k}/{len(laws)}] alpha = {law.alpha:g}: designing ({method}, {objective})")
        row: dict[str, Any] = {"alpha": law.alpha, "beta": law.beta}
        try:
            result = design_for_plant(plant_file, law, method=method, objective=objective, max_decay=max_decay)
        except DesignError as exc:
            row.update(feasible=False, error=str(exc))
            rows.append(row)
            if progress is not None:
                progress(f"[{k}/{len(laws)}] alpha = {law.alpha:g}: failed: {exc}")
            continue
        design = make_design(plant_file, law, result)
        row.update(
            feasible=True,
            **{"lambda": result.lam},
            zeno_bound=result.zeno_bound,
            decay_rate=result.decay_rate,
            sigma=result.sigma,
            spectral_abscissa=result.spectral_abscissa,
            L=result.L.tolist(),
            solver=result.solver,
            status=result.status,
            seconds=result.seconds,
            design_id=design.design_id,
        )
        if extra is not None:
            row.update(extra(design))
        rows.append(row)
        if progress is not None:
            progress(
                f"[{k}/{len(laws)}] alpha = {law.alpha:g}: done in {result.seconds:.2f} s "
                f"(total {time.perf_counter() - t_start:.1f} s)"
            )
    return rows


def _cell(v: Any) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        flat = [x for row in v for x in (row if isinstance(row, list) else [row])]
        shown = ", ".join(f"{x:.4g}" for x in flat[:4])
        return f"[{shown}{', ...' if len(flat) > 4 else ''}]"
    return str(v)


def format_table(rows: list[dict[str, Any]]) -> str:
    """Rows as an aligned text table; failed rows show their error."""
    base = ["alpha", "lambda", "zeno_bound", "decay_rate", "spectral_abscissa", "L", "seconds"]
    skip = {"beta", "feasible", "sigma", "solver", "status", "design_id", "error", *base}
    extra_cols = [k for r in rows for k in r if k not in skip]
    cols = base + list(dict.fromkeys(extra_cols))
    titles = {"zeno_bound": "Thm2 bound [s]", "decay_rate": "decay [1/s]", "spectral_abscissa": "abscissa"}
    table = [[titles.get(c, c) for c in cols]]
    for r in rows:
        if not r.get("feasible", False):
            table.append([_cell(r["alpha"]), f"failed: {r.get('error', '')}"])
            continue
        table.append([_cell(r.get(c, "")) for c in cols])
    widths = [max(len(row[i]) for row in table if i < len(row) and len(row) == len(cols)) for i in range(len(cols))]
    out = []
    for row in table:
        if len(row) != len(cols):
            out.append(f"{row[0]:<{widths[0]}}  {row[1]}")
        else:
            out.append("  ".join(f"{c:<{w}}" for c, w in zip(row, widths, strict=True)).rstrip())
    return "\n".join(out)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("plant", metavar="PLANT.toml", help="plant file (see `etpo examples`)")
    add_law_arguments(p, alpha_list=True)
    p.add_argument("--method", choices=METHODS, default="lmi")
    p.add_argument("--objective", choices=OBJECTIVES, default="feasible")
    p.add_argument("--max-decay", type=float, default=None, metavar="SIGMA", help="cap of the decay search, 1/s")
    p.add_argument("--json", action="store_true", help="print one JSON object {plant, method, objective, rows}")
    p.add_argument(
        "--plot",
        metavar="FILE.png",
        help="write the Theorem 2 bound, decay rate and event count against alpha to FILE.png (.svg, .pdf too)",
    )
    p.add_argument(
        "--no-simulate",
        action="store_true",
        help="skip the exact simulation of each design's scenario (the events, min_iet, bracket columns)",
    )


def run(args: argparse.Namespace) -> int:
    from etpo.design_tool.plots import check_figure_path

    plot_path = check_figure_path(args.plot) if args.plot else None
    pf = load_plant(args.plant)
    alphas = parse_float_list(args.alpha, "--alpha")

    def progress(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    rows = sweep_rows(
        pf,
        alphas,
        args.beta,
        args.method,
        args.objective,
        rule=args.rule,
        abs_threshold=args.abs_threshold,
        min_inter_event=args.min_inter_event,
        max_decay=args.max_decay,
        progress=progress,
        extra=None if args.no_simulate else event_columns,
    )
    failed = [r for r in rows if not r["feasible"]]
    if len(failed) == len(rows):
        raise DesignError(f"no alpha gave a design: {failed[0]['error']}")
    if plot_path is not None:
        from etpo.design_tool.plots import save_figure, sweep_figure

        title = f"{pf.system.name}: beta = {args.beta:g}, {args.method} ({args.objective})"
        save_figure(sweep_figure(rows, title=title), plot_path)
        progress(f"plot written to {plot_path}")
    if args.json:
        dump_json(
            {
                "plant": pf.system.name,
                "method": args.method,
                "objective": args.objective,
                "rows": rows,
                "warnings": plant_warnings(pf),
            }
        )
    else:
        print(format_table(rows))
        for w in plant_warnings(pf):
            print(f"warning: {w}")
    return 1 if failed else 0
