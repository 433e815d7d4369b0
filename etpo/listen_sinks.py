"""Where ``etpo listen`` writes its rows: JSON lines or CSV on a text stream, or a Parquet file.

Every sink takes rows with the keys of :func:`etpo.listen_rows.columns` and is closed exactly
once. Text sinks flush after every row (a reader at the other end of a pipe sees each estimate
as it arrives); the Parquet sink buffers rows and writes a row group every
:data:`PARQUET_BATCH` rows and at close, so a file is complete once ``listen`` has stopped.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol, TextIO

from etpo.listen_rows import csv_line, json_line
from etpo.shared.errors import InputError

__all__ = ["PARQUET_BATCH", "CsvSink", "JsonLinesSink", "ParquetSink", "Sink"]

#: Rows per Parquet row group (and the most a crash can lose).
PARQUET_BATCH = 1024


class Sink(Protocol):
    """Receives rows; ``close`` finishes the output."""

    def write(self, row: dict[str, Any]) -> None: ...

    def close(self) -> None: ...


class JsonLinesSink:
    """One JSON object per line on ``stream``."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream

    def write(self, row: dict[str, Any]) -> None:
        self.stream.write(json_line(row) + "\n")
        self.stream.flush()

    def close(self) -> None:
        self.stream.flush()


class CsvSink:
    """A header line with ``cols``, then one record per row on ``stream``."""

    def __init__(self, stream: TextIO, cols: Sequence[str]) -> None:
        self.stream = stream
        self.cols = list(cols)
        self.stream.write(csv_line(self.cols) + "\n")

    def write(self, row: dict[str, Any]) -> None:
        self.stream.write(csv_line([row[c] for c in self.cols]) + "\n")
        self.stream.flush()

    def close(self) -> None:
        self.stream.flush()


class ParquetSink:
    """A Parquet file at ``path`` with the columns ``cols`` (typed: string, float64, bool, int64).

    Raises
    ------
    InputError
        If the file cannot be created.
    """

    def __init__(self, path: Path, cols: Sequence[str]) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        self._pa = pa
        self.path = path
        self.cols = list(cols)
        types = {
            "plant": pa.string(), "status": pa.string(), "guaranteed": pa.bool_(), "authenticated": pa.bool_(),
            "seq": pa.int64(),
        }  # fmt: skip
        self.schema = pa.schema([(c, types.get(c, pa.float64())) for c in self.cols])
        self._rows: list[dict[str, Any]] = []
        self.rows_written = 0
        try:
            self._writer = pq.ParquetWriter(str(path), self.schema)
        except OSError as exc:
            raise InputError(f"cannot write the Parquet file {str(path)!r}: {exc}") from None

    def write(self, row: dict[str, Any]) -> None:
        self._rows.append(row)
        if len(self._rows) >= PARQUET_BATCH:
            self._flush()

    def _flush(self) -> None:
        if self._rows:
            self._writer.write_table(self._pa.Table.from_pylist(self._rows, schema=self.schema))
            self.rows_written += len(self._rows)
            self._rows = []

    def close(self) -> None:
        self._flush()
        self._writer.close()
