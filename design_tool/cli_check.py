"""``etpo check``: certify a gain computed elsewhere and say exactly which condition fails.

Exit status: 0 certified, 1 not certified, 2 bad input (the dispatcher's one-line error).
"""

from __future__ import annotations

import argparse
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from etpo.design_tool.certificate import Certificate, certify
from etpo.design_tool.cli_common import (
    add_law_arguments,
    dump_json,
    format_gain,
    law_from_args,
    load_plant,
    parse_gain,
    plant_warnings,
    warn_hazards,
)
from etpo.design_tool.interval_certificate import certify_interval
from etpo.shared.design_file import EventLawConfig
from etpo.shared.errors import InputError
from etpo.shared.model import as_matrix
from etpo.shared.plant_file import parse_vector

__all__ = ["DESCRIPTION", "GainInput", "add_arguments", "read_gain_file", "run"]

DESCRIPTION = (
    "Certify an observer gain: L >= 0, A - L C Metzler and Hurwitz, and (with --alpha/--beta) the Theorem 1 "
    "LMI, with the given --P/--Q or with diagonal P, Q constructed in closed form. "
    "Exit 0 certified, 1 not certified, 2 bad input."
)


@dataclass(frozen=True)
class GainInput:
    """A gain to check and what came with it (P, Q diagonals, an event law from a design file)."""

    L: np.ndarray
    P: Any = None
    Q: Any = None
    law: dict[str, Any] | None = None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("plant", metavar="PLANT.toml", help="plant file (see `etpo examples`)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--gain",
        metavar="L",
        help="the gain as L^T: n comma-separated numbers per output, outputs separated by ';' (e.g. '0.9037,0')",
    )
    src.add_argument(
        "--gain-file",
        metavar="FILE",
        help="TOML with L = [[...]] (n rows of r) and optional P, Q diagonals, a design file, or text as --gain",
    )
    add_law_arguments(p, required=False)
    p.add_argument("--P", dest="P", metavar="p1,...,pn", help="diagonal of P for the LMI check")
    p.add_argument("--Q", dest="Q", metavar="q1,...,qn", help="diagonal of Q for the LMI check")
    p.add_argument("--sigma", type=float, default=0.0, help="decay rate to certify (A - L C + sigma I), default 0")
    p.add_argument("--json", action="store_true", help="print one JSON object with key ok")


def read_gain_file(path: str, n: int, r: int) -> GainInput:
    """Read ``--gain-file``: a TOML table with ``L`` (or a design file), or text in ``--gain`` form."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"gain file {path!r} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read gain file {path!r}: {exc}") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        # Not TOML: the same text form as --gain.
        return GainInput(parse_gain(text, n, r, name=f"gain file {path!r}"))
    table = raw.get("design", raw) if isinstance(raw.get("design"), dict) else raw
    if "L" not in table:
        raise InputError(f"gain file {path!r} has no L entry (give L = [[...], ...] with {n} rows of {r})")
    L_raw = np.asarray(table["L"], dtype=float) if _numeric(table["L"]) else None
    if L_raw is None:
        raise InputError(f"gain file {path!r}: L must be a list of numbers or of rows of numbers")
    if L_raw.ndim == 1 and r == 1:
        L_raw = L_raw.reshape(-1, 1)
    try:
        L = as_matrix(L_raw, f"L in {path!r}", rows=n, cols=r)
    except InputError as exc:
        raise InputError(f"{exc} (the plant has {n} states and {r} output(s))") from None
    cert = table.get("certificate", {}) if isinstance(table.get("certificate"), dict) else {}
    P = table.get("P", cert.get("P"))
    Q = table.get("Q", cert.get("Q")) if P is not None else None
    law = raw.get("event_law") if isinstance(raw.get("event_law"), dict) else None
    return GainInput(L, P, Q, law)


def _numeric(value: Any) -> bool:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return False
    return arr.ndim in (1, 2)


def _law(args: argparse.Namespace, from_file: dict[str, Any] | None) -> EventLawConfig | None:
    if (args.alpha is None) != (args.beta is None):
        raise InputError("give both --alpha and --beta (or neither)")
    if args.alpha is not None:
        return law_from_args(args)
    if from_file is not None:
        return EventLawConfig.from_dict(dict(from_file))
    return None


def format_certificate(cert: Certificate, law: EventLawConfig | None, L: np.ndarray, names: tuple[str, ...]) -> str:
    """The human-readable verdict."""
    yes = {True: "yes", False: "NO", None: "not checked"}
    head = "certified" if cert.ok else "NOT certified"
    law_txt = f" (alpha = {law.alpha:g}, beta = {law.beta:g})" if law is not None else ""
    lines = [f"gain {head}{law_txt}", "gain L:", *format_gain(L, names)]
    abscissa = "n/a" if cert.spectral_abscissa is None else f"{cert.spectral_abscissa:.6g}"
    details = {
        "nonnegative_gain": "",
        "metzler": "",
        "hurwitz": f"spectral abscissa {abscissa} ({cert.hurwitz_method})"
        + (f", required decay {cert.sigma:g}" if cert.sigma else ""),
        "lmi": (
            f"largest eigenvalue {cert.lmi_max_eig:.6g}, P and Q {cert.lmi_source}"
            if cert.lmi_max_eig is not None
            else ("give --alpha and --beta" if law is None else "")
        ),
    }
    for key in ("nonnegative_gain", "metzler", "hurwitz", "lmi"):
        extra = f"   {details[key]}" if details[key] else ""
        lines.append(f"  {key:<17} {yes[cert.checks[key]]}{extra}")
    lines.append(f"  lambda (smallest) {cert.lam:.6g}")
    if cert.zeno_bound is not None:
        lines.append(f"  Theorem 2 bound   {cert.zeno_bound:.6g} s")
    lines += [f"failed: {f}" for f in cert.failures]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    pf = load_plant(args.plant)
    n, r = pf.system.n, pf.system.r
    gain = GainInput(parse_gain(args.gain, n, r)) if args.gain is not None else read_gain_file(args.gain_file, n, r)
    law = _law(args, gain.law)
    warn_hazards("check", pf.system, pf.scenario, law)
    if (args.P is None) != (args.Q is None):
        raise InputError("give both --P and --Q (or neither)")
    P, Q = gain.P, gain.Q
    if args.P is not None:
        P = parse_vector(args.P, "--P", n)
        Q = parse_vector(args.Q, "--Q", n)
    if P is not None and law is None:
        raise InputError("checking the LMI with P and Q needs --alpha and --beta")
    if not np.isfinite(args.sigma) or args.sigma < 0:
        raise InputError(f"--sigma must be a number >= 0, got {args.sigma}")
    cert = certify(pf.system, gain.L, law, P=P, Q=Q, sigma=args.sigma, construct=law is not None)
    bounds = pf.uncertainty
    interval = None
    if bounds is not None and bounds.needs_robust_observer:  # the robust bracket needs the interval checks too
        interval = certify_interval(bounds.A_lo, bounds.A_hi, pf.system.C, gain.L, sigma=args.sigma)
    if args.json:
        out = cert.as_dict()
        out["L"] = gain.L.tolist()
        out["warnings"] = plant_warnings(pf)
        if interval is not None:
            out["interval_certificate"] = interval.as_dict()
        dump_json(out)
    else:
        print(format_certificate(cert, law, gain.L, pf.system.state_names))
        if interval is not None:
            yes = {True: "yes", False: "NO"}
            print("interval certificate: " + ", ".join(f"{k} {yes[v]}" for k, v in interval.checks.items()))
            for f in interval.failures:
                print(f"  failed: {f}")
        for w in plant_warnings(pf):
            print(f"warning: {w}")
    return 0 if cert.ok and (interval is None or interval.ok) else 1
