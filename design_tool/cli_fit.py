"""``etpo fit RECORD --model two-tank -o PLANT.toml``: a plant file with declared bounds from a measured record.

Fits the two-tank mass-balance model and the unknown initial levels
(:func:`~etpo.design_tool.fit.fit_two_tank`, free-run least squares, one-sided residuals at the
sensor's saturation), calibrates the bounds (:func:`~etpo.design_tool.fit.calibrate`: sector
intervals over the operating range, disturbance and noise bounds from the residuals times
``--safety``) and writes them as a plant file: ``[plant]`` (the nominal model at the operating
point), ``[scenario]``, ``[uncertainty]``, ``[predictor]`` (the tangent model at the operating point, the
``predictive`` law's centre under ``predictor = "declared"``) and ``[record]`` (the column mapping). Prints the fit
(RMS of the simulated output, largest residual) and progress lines while the solver runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from etpo.design_tool.fit import SAFETY, TwoTankBounds, TwoTankFit, calibrate, check_safety, fit_two_tank
from etpo.shared.errors import InputError
from etpo.shared.keys import validate_plant_id
from etpo.shared.plant_file import parse_plant
from etpo.shared.plant_schema import UncertaintyTable
from etpo.shared.record import Record, RecordColumns, load_record

__all__ = ["DESCRIPTION", "MODELS", "add_arguments", "plant_document", "run"]

DESCRIPTION = (
    "Fit a model to a measured record (CSV or Parquet) and write a plant file with the nominal model, "
    "model intervals, disturbance and noise bounds calibrated from the residuals, the sensor's range, "
    "a prior box of the initial state and the record's column mapping."
)

MODELS = ("two-tank",)
#: Print a progress line every this many model simulations.
_PROGRESS_EVERY = 25


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("record", help="the measured record: .csv (header line) or .parquet")
    p.add_argument("--model", choices=MODELS, default="two-tank", help="model structure to fit (default two-tank)")
    p.add_argument("-o", "--output", required=True, metavar="PLANT.toml", help="plant file to write")
    p.add_argument(
        "--safety",
        type=float,
        default=SAFETY,
        metavar="F",
        help=f"factor on every bound calibrated from the residuals, >= 1 (default {SAFETY:g})",
    )
    p.add_argument("--time-column", default="t_s", metavar="NAME", help="column of the times (default t_s)")
    p.add_argument("--output-column", default="y_V", metavar="NAME", help="column of the measured level (default y_V)")
    p.add_argument("--input-column", default="u_V", metavar="NAME", help="column of the pump input (default u_V)")
    p.add_argument(
        "--input-band",
        type=float,
        default=0.0,
        metavar="B",
        help="the sensor sends the input when it moves more than B; its error enters the disturbance bound",
    )
    p.add_argument(
        "--input-program",
        action="store_true",
        help="the record's input is a program the observer knows too (a designed excitation): the plant file's "
        'scenario input is the record\'s, and the input band is kept around it (input_reference = "program")',
    )
    p.add_argument("--y-max", type=float, metavar="V", help="the sensor's upper limit (default: detected)")
    p.add_argument("--name", metavar="ID", help="plant id (default: the output file's name)")


def plant_document(
    fit: TwoTankFit, bounds: TwoTankBounds, record: Record, *, name: str, input_band: float, program: bool = False
) -> dict[str, Any]:
    """The plant file of a fit, as a TOML-ready dict (keys the robust observer reads are added when
    the schema has them: ``sample_period``, ``x_max``); with ``program`` the scenario's input is the
    record's own (times from its first reading), the program the input band is kept around."""
    unc: dict[str, Any] = {
        "A_lo": bounds.A_lo.tolist(),
        "A_hi": bounds.A_hi.tolist(),
        "w_lo": bounds.w_lo.tolist(),
        "w_hi": bounds.w_hi.tolist(),
        "v_abs": [bounds.v_abs],
        "x0_lo": bounds.x0_lo.tolist(),
        "x0_hi": bounds.x0_hi.tolist(),
    }
    if np.isfinite(fit.y_max):
        unc["y_max"] = [fit.y_max]
    fields = UncertaintyTable.model_fields
    if "sample_period" in fields:
        unc["sample_period"] = record.period
    if "x_max" in fields:
        unc["x_max"] = bounds.x_hi.tolist()
    # The held input's band w covers is part of the bounds (and of the design id): the sensor holds the
    # input within it, `etpo tune --replay` re-declares w for other bands (etpo.shared.input_band).
    unc["input_band"] = float(input_band)
    if program:
        unc["input_reference"] = "program"
    span = float(record.t[-1] - record.t[0])
    x0 = np.clip(np.array(fit.x0), bounds.x0_lo, bounds.x0_hi)
    return {
        "plant": {
            "name": name,
            "A": bounds.A.tolist(),
            "B": bounds.B.tolist(),
            "C": bounds.C.tolist(),
            "state_names": ["x1_upper", "x2_lower"],
            "output_names": [record.columns.outputs[0]],
            "input_names": [record.columns.inputs[0]],
        },
        # The largest input of the record: the observer's sampled margin covers inputs up to the
        # scenario's (every replayed sample carries its own input, held from its time on).
        # With a program, the record's input itself (zero-order hold between readings, as recorded).
        "scenario": {
            "x0": x0.tolist(),
            "horizon": span,
            "input": {"times": (record.t - record.t[0]).tolist(), "values": record.u[:, :1].tolist()}
            if program
            else [float(np.max(record.u[:, 0]))],
        },
        "uncertainty": unc,
        # The tangent model at the operating point: the predictive law's centre under predictor = "declared".
        "predictor": {"J": bounds.J.tolist(), "B": bounds.B.tolist(), "c": bounds.c.tolist()},
        "record": {
            "time": record.columns.time,
            "outputs": list(record.columns.outputs),
            "inputs": list(record.columns.inputs),
            "input_band": float(input_band),
        },
    }


def _header(fit: TwoTankFit, bounds: TwoTankBounds, record: Record) -> str:
    k1, k2, k3, k4 = fit.k
    return "\n".join(
        [
            f"# Written by `etpo fit {record.source} --model two-tank --safety {bounds.safety:g}`.",
            "# Two-tank mass balance x1' = -k1 sqrt(x1) + k4 u, x2' = k2 sqrt(x1) - k3 sqrt(x2), y = x2:",
            f"#   k = [{k1:.6g}, {k2:.6g}, {k3:.6g}, {k4:.6g}], x0 = [{fit.x0[0]:.6g}, {fit.x0[1]:.6g}], "
            f"overflow at x1 = {fit.x1_max:.6g}",
            f"# Fit: RMS of the simulated output {fit.rms:.4g}, largest residual {fit.max_abs_residual:.4g} "
            f"({int((~fit.saturated).sum())} unsaturated readings, {int(fit.saturated.sum())} saturated)",
            f"# Nominal A: the sector matrix at the operating point x = [{bounds.x_op[0]:.4g}, {bounds.x_op[1]:.4g}]; "
            f"A_lo/A_hi over levels [{bounds.x_lo[0]:.4g}, {bounds.x_hi[0]:.4g}] x [{bounds.x_lo[1]:.4g}, "
            f"{bounds.x_hi[1]:.4g}]",
            "# [predictor]: the tangent x' = J x + B u + c at the same point (the predictive law's centre under "
            'predictor = "declared")',
            f"# Bounds = safety {bounds.safety:g} x residuals: lower-tank equation error in "
            f"[{bounds.w2_raw[0]:.4g}, {bounds.w2_raw[1]:.4g}], noise {bounds.noise_raw:.4g} "
            "(docs/real_data.md: they hold on data like this record's, nothing more)",
            "",
        ]
    )


def run(args: argparse.Namespace) -> int:
    out = Path(args.output)
    if out.suffix != ".toml":
        raise InputError(f"output {str(out)!r} must end in .toml")
    if not (out.parent if str(out.parent) else Path(".")).is_dir():
        raise InputError(f"output {str(out)!r}: directory {str(out.parent)!r} does not exist")
    name = validate_plant_id(args.name or out.stem.replace(" ", "_"))
    if not np.isfinite(args.input_band) or args.input_band < 0:
        raise InputError(f"--input-band must be a finite number >= 0, got {args.input_band}")
    check_safety(args.safety)
    record = load_record(args.record, RecordColumns(args.time_column, (args.output_column,), (args.input_column,)))

    simulations = [0]

    def progress(calls: int, rms: float) -> None:
        simulations[0] = calls
        if calls % _PROGRESS_EVERY == 0:
            print(f"fit: {calls} simulations, RMS {rms:.4g}", file=sys.stderr, flush=True)

    fit = fit_two_tank(record, y_max=args.y_max, progress=progress)
    bounds = calibrate(fit, record, safety=args.safety, input_band=args.input_band)
    doc = plant_document(fit, bounds, record, name=name, input_band=args.input_band, program=args.input_program)
    parse_plant(doc, str(out), warn=False)  # what is written must load: never a file that `etpo design` refuses
    tmp = out.with_name(out.name + ".tmp")
    try:
        tmp.write_text(_header(fit, bounds, record) + tomli_w.dumps(doc))
        tmp.replace(out)
    except OSError as exc:
        raise InputError(f"cannot write {str(out)!r}: {exc.strerror}") from None
    k1, k2, k3, k4 = fit.k
    print(f"fit: {simulations[0]} simulations ({fit.nfev} solver steps); k = [{k1:.4g}, {k2:.4g}, {k3:.4g}, "
          f"{k4:.4g}], x0 = [{fit.x0[0]:.4g}, {fit.x0[1]:.4g}]")  # fmt: skip
    print(
        f"fit: RMS of the simulated output {fit.rms:.4g}, max residual {fit.max_abs_residual:.4g} "
        f"({int(fit.saturated.sum())} saturated readings at y_max = {fit.y_max:g}, one-sided)"
    )
    print(
        f"bounds (safety {bounds.safety:g}): w_lo = {np.round(bounds.w_lo, 5).tolist()}, "
        f"w_hi = {np.round(bounds.w_hi, 5).tolist()}, v_abs = {bounds.v_abs:.4g}"
    )
    print(f"plant file written to {out}")
    return 0
