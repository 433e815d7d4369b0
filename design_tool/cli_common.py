"""Argument parsing and output helpers shared by ``etpo design``, ``etpo check`` and ``etpo sweep``."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

import numpy as np

from etpo.shared.design_file import RULES, EventLawConfig
from etpo.shared.errors import InputError
from etpo.shared.model import PositiveSystem
from etpo.shared.plant_file import PlantFile, Scenario, load_plant_file
from etpo.shared.plant_hazards import hazard_warnings

__all__ = [
    "add_law_arguments",
    "dump_json",
    "format_gain",
    "jsonable",
    "law_from_args",
    "load_plant",
    "parse_float_list",
    "parse_gain",
    "plant_warnings",
    "warn_hazards",
]


def add_law_arguments(p: argparse.ArgumentParser, *, required: bool = True, alpha_list: bool = False) -> None:
    """``--alpha --beta --rule --abs-threshold --min-inter-event`` (the event law)."""
    if alpha_list:
        p.add_argument("--alpha", required=True, metavar="A1,A2,...", help="comma-separated alpha values (> 0)")
    else:
        p.add_argument("--alpha", type=float, required=required, help="event threshold alpha > 0")
    p.add_argument("--beta", type=float, required=required, help="event weight beta > 1")
    p.add_argument("--rule", choices=RULES, default="positive", help="event rule (default: positive)")
    p.add_argument("--abs-threshold", type=float, default=0.0, metavar="D", help="absolute band term delta >= 0")
    p.add_argument(
        "--min-inter-event", type=float, default=0.0, metavar="T", help="minimum inter-event time in seconds (>= 0)"
    )


def law_from_args(args: argparse.Namespace, alpha: float | None = None) -> EventLawConfig:
    """The validated event law from parsed arguments (``alpha`` overrides ``args.alpha``)."""
    return EventLawConfig(
        alpha=args.alpha if alpha is None else alpha,
        beta=args.beta,
        rule=args.rule,
        abs_threshold=args.abs_threshold,
        min_inter_event=args.min_inter_event,
    )


def load_plant(path: str) -> PlantFile:
    """Load and validate a plant file without emitting Python warnings (see :func:`plant_warnings`).

    A file that declares bounds (``[uncertainty]``) gets a robust gain from ``etpo design``
    (:func:`~etpo.design_tool.design.design_robust_gain`) and a design that carries the bounds.
    """
    return load_plant_file(path, warn=False)


def plant_warnings(pf: PlantFile) -> list[str]:
    """The model's findings (unobservable pair, unstable plant), shown in reports, not on stderr.

    stderr carries errors (one line), progress, and the hazard warnings of :func:`warn_hazards`.
    """
    return list(pf.system.report().warnings) if pf.system.n <= 400 else []


def warn_hazards(command: str, system: PositiveSystem, scenario: Scenario, law: EventLawConfig | None) -> list[str]:
    """Print each legal-but-dangerous finding once on stderr (``etpo CMD: warning: ...``) and return them.

    These name a remedy (see :mod:`etpo.shared.plant_hazards`); the model's own findings stay in the report.
    """
    found = hazard_warnings(system, scenario, None if law is None else law.abs_threshold)
    for line in found:
        print(f"etpo {command}: warning: {line}", file=sys.stderr)
    return found


def parse_float_list(text: str, name: str) -> list[float]:
    """``"0.3,0.5,1"`` -> ``[0.3, 0.5, 1.0]``, or :class:`InputError` naming the flag."""
    items = [s.strip() for s in str(text).split(",")]
    try:
        values = [float(s) for s in items if s]
    except ValueError:
        raise InputError(f"{name} must be comma-separated numbers, got {text!r}") from None
    if not values:
        raise InputError(f"{name} needs at least one number")
    return values


def parse_gain(text: str, n: int, r: int, name: str = "--gain") -> np.ndarray:
    """Parse a gain written as ``L^T``: one group of ``n`` numbers per output, groups separated by ``;``.

    ``"l11,l21"`` is the 2 x 1 gain ``[[l11], [l21]]``; ``"l11,l21;l12,l22"`` the 2 x 2 gain.
    """
    groups = [g for g in str(text).strip().strip(";").split(";")]
    rows: list[list[float]] = []
    for g in groups:
        try:
            rows.append([float(s) for s in g.replace(" ", "").split(",") if s != ""])
        except ValueError:
            raise InputError(f"{name} must be numbers separated by ',' and ';', got {text!r}") from None
    shape = f"{len(rows)} group(s) of {', '.join(str(len(x)) for x in rows)} numbers"
    if len(rows) != r or any(len(x) != n for x in rows):
        raise InputError(
            f"{name} has the wrong shape: the plant has {n} states and {r} output(s), so give {r} group(s) of "
            f"{n} numbers (one per state), groups separated by ';'; got {shape}"
        )
    L = np.array(rows, dtype=float).T
    if not np.all(np.isfinite(L)):
        raise InputError(f"{name} must be finite numbers, got {text!r}")
    return L


def format_gain(L: np.ndarray, state_names: tuple[str, ...], limit: int = 12) -> list[str]:
    """One line per state (at most ``limit``; zero rows of long gains are skipped)."""
    rows: range | list[int] = range(L.shape[0])
    if L.shape[0] > limit:
        rows = [i for i in rows if np.any(L[i] != 0)][:limit]
    width = max((len(state_names[i]) for i in rows), default=1)
    lines = [f"  {state_names[i]:<{width}}  " + "  ".join(f"{v:.6g}" for v in L[i]) for i in rows]
    hidden = L.shape[0] - len(lines)
    if hidden > 0:
        lines.append(f"  ... {hidden} more rows ({int(np.count_nonzero(np.any(L != 0, axis=1)))} non-zero in all)")
    return lines


def jsonable(obj: Any) -> Any:
    """Numpy types to Python, non-finite floats to ``None`` (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    return obj


def dump_json(obj: Any) -> None:
    """Print one JSON object on stdout."""
    print(json.dumps(jsonable(obj)))
