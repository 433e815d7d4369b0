"""Command-line options of a recorded source, shared by ``etpo sensor --source replay`` and
``etpo simulate --replay``: which columns hold the time, outputs and inputs, and the input band.

The mapping comes from the flags, else from the ``[record]`` table of ``--plant-file``, else the
defaults of :class:`~etpo.shared.record.RecordColumns`. ``--plant-file`` also gives the declared
``[uncertainty]`` (noise bound, sensor range) the replay judges its coverage with.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from etpo.shared.errors import InputError
from etpo.shared.input_band import reband
from etpo.shared.plant_file import PlantFile, load_plant_file
from etpo.shared.plant_schema import RecordTable
from etpo.shared.record import Record, RecordColumns, load_record

if TYPE_CHECKING:
    from etpo.shared.design_file import Design

__all__ = ["RecordSetup", "add_record_arguments", "check_same_bounds", "input_band", "record_setup"]


@dataclass(frozen=True)
class RecordSetup:
    """A loaded record with its mapping, and the plant file it came with (if any)."""

    record: Record
    input_band: float
    plant_file: PlantFile | None
    #: The input band the plant file's disturbance bound was calibrated for (its ``[record]`` table's
    #: ``input_band``; ``None``: the plant file has no such table, or there is none).
    covered_band: float | None = None


def add_record_arguments(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """``--plant-file``, ``--time-column``, ``--output-columns``, ``--input-columns``, ``--input-band``."""
    p.add_argument(
        "--plant-file",
        metavar="PLANT.toml",
        help="plant file whose [record] table maps the record's columns and whose [uncertainty] bounds the noise",
    )
    p.add_argument("--time-column", metavar="NAME", help="record column of the times (default: [record] or t_s)")
    p.add_argument("--output-columns", metavar="A,B", help="record columns of the outputs, comma-separated")
    p.add_argument("--input-columns", metavar="A,B", help="record columns of the inputs (empty: the scenario's)")
    p.add_argument(
        "--input-band",
        type=float,
        metavar="B",
        help="send the input when it moves more than B from the last sent value (default: [record] or 0)",
    )


def _names(text: str | None) -> tuple[str, ...] | None:
    if text is None:
        return None
    return tuple(n.strip() for n in text.split(",") if n.strip())


def _plant_and_table(args: argparse.Namespace) -> tuple[PlantFile | None, RecordTable]:
    plant_file = load_plant_file(args.plant_file, warn=False) if getattr(args, "plant_file", None) else None
    table = RecordTable()
    if plant_file is not None and "record" in plant_file.raw:
        table = RecordTable.model_validate(plant_file.raw["record"])
    return plant_file, table


def input_band(args: argparse.Namespace, table: RecordTable | None = None, design: Design | None = None) -> float:
    """``--input-band``, else the band ``design``'s bounds cover (``[uncertainty] input_band``: the
    sensor keeps what the observer assumes), else the ``[record]`` table's (of ``--plant-file``), else 0.

    Raises
    ------
    InputError
        If the band is negative or not finite.
    """
    held = None if design is None or design.uncertainty is None else design.uncertainty.input_band
    if args.input_band is None and held is not None:
        return float(held)
    if table is None:
        table = _plant_and_table(args)[1]
    band = table.input_band if args.input_band is None else float(args.input_band)
    if not band >= 0 or band == float("inf"):
        raise InputError(f"--input-band must be a finite number >= 0, got {args.input_band}")
    return band


def check_same_bounds(design: Design, plant_file: PlantFile) -> None:
    """Refuse a ``--plant-file`` whose declared bounds are not the ones hashed into ``design``.

    The guarantee, and the coverage judged with the noise bound, are the design's: a plant file
    with other bounds would judge the run by assumptions the observer does not make. A design whose
    bounds were re-declared for another input band (``etpo tune --replay``) is compared with the
    plant file's bounds re-declared for the same band (:func:`etpo.shared.input_band.reband`).

    Raises
    ------
    InputError
        Naming the first ``[uncertainty]`` key that differs (one line).
    """
    ours = {} if design.uncertainty is None else design.uncertainty.to_dict()
    bounds = plant_file.uncertainty
    held = None if design.uncertainty is None else design.uncertainty.input_band
    if bounds is not None and held is not None and bounds.input_band != held:
        bounds = reband(bounds, held)  # a design tuned to another input band: the same bounds re-declared for it
    theirs = {} if bounds is None else bounds.to_dict()
    for key in [*ours, *(k for k in theirs if k not in ours)]:
        a, b = ours.get(key), theirs.get(key)
        same = a is not None and b is not None and np.shape(a) == np.shape(b)
        if same and (isinstance(a, str) or isinstance(b, str)):
            same = a == b  # input_reference
        elif same:
            same = np.allclose(np.asarray(a, float), np.asarray(b, float), rtol=1e-12, atol=0, equal_nan=True)
        if not same:
            raise InputError(
                f"--plant-file {plant_file.source}: uncertainty.{key} differs from the design's "
                f"({b if b is not None else 'absent'} vs {a if a is not None else 'absent'}): make the design from "
                "this plant file, or pass the one it was made from"
            )


def record_setup(path: str, args: argparse.Namespace, design: Design | None = None) -> RecordSetup:
    """Load the record at ``path`` with the mapping of ``args`` (see the module docstring); with
    ``design``, a ``--plant-file`` must declare the design's bounds (:func:`check_same_bounds`), and
    without ``--input-band`` the input band is the one the design's bounds cover
    (``[uncertainty] input_band``), if it declares one.

    Raises
    ------
    InputError
        A bad plant file, record, column or input band, or bounds other than the design's (one line).
    """
    plant_file, table = _plant_and_table(args)
    if design is not None and plant_file is not None:
        check_same_bounds(design, plant_file)
    outputs = _names(args.output_columns)
    inputs = _names(args.input_columns)
    columns = RecordColumns(
        args.time_column or table.time,
        outputs if outputs is not None else tuple(table.outputs),
        inputs if inputs is not None else tuple(table.inputs),
    )
    covered = table.input_band if plant_file is not None and "record" in plant_file.raw else None
    return RecordSetup(load_record(path, columns), input_band(args, table, design), plant_file, covered)
