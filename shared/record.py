"""Measurement records: a time column, output columns and optional input columns, from CSV or Parquet.

A record is what a real sensor produced (a lab log, a gateway's export). It is read once, checked
(times finite and strictly increasing, every named column present and numeric) and held as
arrays, so the fitter and the replay source see the same validated data. A bad record is one
:class:`~etpo.shared.errors.InputError` line naming the file, the column and the row.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from etpo.shared.errors import InputError

__all__ = ["Record", "RecordColumns", "load_record"]


@dataclass(frozen=True)
class RecordColumns:
    """Which columns of a record hold the time, the outputs and the known inputs."""

    time: str = "t_s"
    outputs: tuple[str, ...] = ("y_V",)
    inputs: tuple[str, ...] = ()


@dataclass(frozen=True)
class Record:
    """A validated measurement record.

    Attributes
    ----------
    t : ndarray, shape (N,)
        Sample times in seconds, finite and strictly increasing.
    y : ndarray, shape (N, p)
        Measured outputs (finite).
    u : ndarray, shape (N, m)
        Known inputs, held from each sample to the next (zero-order hold); ``m`` may be 0.
    columns : RecordColumns
        The column names the arrays came from.
    source : str
        Where the record was read from.
    """

    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    columns: RecordColumns
    source: str

    def __len__(self) -> int:
        return int(self.t.size)

    @property
    def period(self) -> float:
        """The median sampling period in seconds."""
        return float(np.median(np.diff(self.t))) if self.t.size > 1 else 0.0


def _unique(names: Sequence[str], path: Path) -> None:
    """Refuse a header that names a column twice: which of the two is meant is not knowable."""
    seen: set[str] = set()
    for name in names:
        if name in seen:
            raise InputError(f"record {str(path)!r} names column {name!r} more than once in its header")
        seen.add(name)


def _read_table(path: Path) -> dict[str, list[object]]:
    if path.suffix.lower() in {".parquet", ".pq"}:
        import pyarrow.parquet as pq

        try:
            _unique(pq.read_schema(path).names, path)
            table = pq.read_table(path)
        except InputError:
            raise
        except Exception as exc:  # pyarrow raises several unrelated types for a bad file
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise InputError(f"record {str(path)!r} is not a readable Parquet file: {first}") from None
        return {name: table.column(name).to_pylist() for name in table.column_names}
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except FileNotFoundError:
        raise InputError(f"record {str(path)!r} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read record {str(path)!r}: {exc}") from None
    rows = [r for r in rows if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise InputError(f"record {str(path)!r} is empty")
    header = [h.strip() for h in rows[0]]
    _unique(header, path)
    data: dict[str, list[object]] = {h: [] for h in header}
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise InputError(f"record {str(path)!r} line {i}: {len(row)} fields, the header has {len(header)}")
        for h, v in zip(header, row, strict=True):
            data[h].append(v)
    return data


def _column(data: dict[str, list[object]], name: str, source: str) -> np.ndarray:
    if name not in data:
        raise InputError(f"record {source!r} has no column {name!r} (columns: {', '.join(data)})")
    values = data[name]
    out = np.empty(len(values))
    for i, v in enumerate(values):
        try:
            out[i] = float(v)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise InputError(f"record {source!r} column {name!r} row {i + 1}: {v!r} is not a number") from None
    return out


def load_record(path: str | Path, columns: RecordColumns | None = None) -> Record:
    """Read and check a record.

    Parameters
    ----------
    path : str or Path
        A ``.csv`` file with a header line (``#`` lines are comments) or a ``.parquet`` file.
    columns : RecordColumns, optional
        The column mapping; default ``t_s`` and ``y_V`` with no inputs.

    Raises
    ------
    InputError
        For a missing file or column, a non-numeric or non-finite value, fewer than two rows,
        or times that are not strictly increasing (the first offending row is named).
    """
    cols = columns or RecordColumns()
    p = Path(path)
    source = str(p)
    data = _read_table(p)
    t = _column(data, cols.time, source)
    if t.size < 2:
        raise InputError(f"record {source!r} has {t.size} rows: at least 2 are needed")
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise InputError(f"record {source!r} column {cols.time!r} row {bad[0] + 1}: time is not finite")
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        k = int(back[0])
        raise InputError(
            f"record {source!r} column {cols.time!r} row {k + 2}: time {t[k + 1]:g} does not increase "
            f"(previous {t[k]:g})"
        )

    def block(names: Sequence[str]) -> np.ndarray:
        arr = np.column_stack([_column(data, n, source) for n in names]) if names else np.zeros((t.size, 0))
        for j, n in enumerate(names):
            nonfinite = np.flatnonzero(~np.isfinite(arr[:, j]))
            if nonfinite.size:
                raise InputError(f"record {source!r} column {n!r} row {nonfinite[0] + 1}: value is not finite")
        return arr

    if not cols.outputs:
        raise InputError("a record needs at least one output column")
    u = block(cols.inputs)
    neg = np.argwhere(u < 0)
    if neg.size:
        i, j = (int(k) for k in neg[0])
        raise InputError(
            f"record {source!r} column {cols.inputs[j]!r} row {i + 1}: input {u[i, j]:g} < 0 (at t = {t[i]:g}): "
            "a positive system's known input is >= 0"
        )
    return Record(t=t, y=block(cols.outputs), u=u, columns=cols, source=source)
