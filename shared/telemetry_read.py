"""Reading and merging the ``.rrd`` recordings the dashboard writes (Rerun's own reader).

``read_recording(path)`` returns every temporal series of the recording on the ``plant_time``
timeline as plain arrays, for tests and reports that check the dashboard's data: for example
that ``lower <= truth <= upper`` holds in what the user sees.

Two ways give one recording for a run whose sensor and observer log from separate processes:
both ``--rerun save`` to their own file and :func:`merge_recordings` joins them (what
``rerun rrd merge`` does), or both ``--rerun connect`` to one ``rerun --serve-grpc --save``
server (:func:`etpo.shared.rerun_process.start_grpc_server`). Either way both processes used the
same application and recording id, so the result holds a single recording.
"""

from __future__ import annotations

import os
import subprocess
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from etpo.shared.errors import InputError
from etpo.shared.rerun_process import rerun_executable
from etpo.shared.telemetry_layout import TIMELINE

if TYPE_CHECKING:
    import pyarrow as pa
    from rerun.chunk import RrdReader

__all__ = ["list_recordings", "merge_recordings", "read_recording"]

#: Data components read back, by archetype: the first one an entity has is its values.
_VALUE_COMPONENTS = ("Scalars:scalars", "TextLog:text", "StateChange:state")


def _reader(path: str | Path) -> RrdReader:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"no recording file {str(p)!r}")
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        # A file streamed by a gRPC server has no footer: the reader scans it, which is fine.
        warnings.simplefilter("ignore")
        try:
            return RrdReader(p)
        except Exception as exc:
            raise InputError(f"{str(p)!r} is not a readable Rerun recording ({exc})") from None


def list_recordings(path: str | Path) -> list[tuple[str, str]]:
    """``(application_id, recording_id)`` of every recording (not blueprint) in the file."""
    return [(e.application_id, e.recording_id) for e in _reader(path).recordings()]


def read_recording(
    path: str | Path, *, recording_id: str | None = None, timeline: str = TIMELINE
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every temporal series on ``timeline``: ``{entity_path: (times_s, values)}``, sorted by time.

    Parameters
    ----------
    path : path to an ``.rrd`` file
    recording_id : str, optional
        Which recording to read; required only if the file holds more than one.
    timeline : str
        The time index (plant time, a duration, returned in seconds).

    Returns
    -------
    dict
        ``times_s`` is a float64 array of seconds. ``values`` is float64 for scalar series and
        an object array of strings for text logs and state changes. Rows logged at the same
        time keep the order they were logged in.

    Raises
    ------
    InputError
        If the file is missing or unreadable, or holds several recordings and none was chosen.
    """
    reader = _reader(path)
    stores = reader.recordings()
    if recording_id is not None:
        stores = [s for s in stores if s.recording_id == recording_id]
    if len(stores) != 1:
        ids = ", ".join(s.recording_id for s in reader.recordings()) or "none"
        raise InputError(f"{path}: expected one recording{' ' + recording_id if recording_id else ''}, found: {ids}")
    parts: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        chunks = reader.stream(store=stores[0]).to_chunks()
    for chunk in chunks:
        if chunk.is_static or timeline not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        component = next((c for c in _VALUE_COMPONENTS if c in names), None)
        if component is None:
            continue
        times = batch.column(timeline).cast("int64").to_numpy(zero_copy_only=False)
        column = batch.column(component)
        # The dashboard logs one value per row; a row with none (a clear) or several is skipped.
        lengths = column.value_lengths().fill_null(0).to_numpy(zero_copy_only=False)
        keep = lengths == 1
        flat = column.flatten()
        values = (
            flat.to_numpy(zero_copy_only=False)
            if component.startswith("Scalars")
            else np.array(flat.to_pylist(), dtype=object)
        )
        if not keep.all():
            offsets = np.cumsum(lengths) - lengths
            values = values[offsets[keep]]
            times = times[keep]
        row_ids = _row_ids(batch)
        parts.setdefault(chunk.entity_path, []).append((times, row_ids[keep], values))
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for entity, pieces in parts.items():
        times = np.concatenate([p[0] for p in pieces])
        rows = np.concatenate([p[1] for p in pieces])
        values = np.concatenate([p[2] for p in pieces])
        # Row ids (TUIDs: nanoseconds, counter) order rows logged at the same plant time.
        order = np.lexsort((rows[:, 1], rows[:, 0], times))
        out[entity] = (times[order].astype(float) * 1e-9, values[order])
    return out


def _row_ids(batch: pa.RecordBatch) -> np.ndarray:
    """The chunk's row ids as (nanoseconds, counter) pairs of unsigned 64-bit integers."""
    col = batch.column("rerun.controls.RowId")
    col = getattr(col, "storage", col)  # the TUID extension type wraps fixed-size binary
    raw = np.frombuffer(col.buffers()[1], dtype=np.uint8)[col.offset * 16 : (col.offset + len(col)) * 16]
    return raw.view(">u8").reshape(-1, 2)


def merge_recordings(parts: Sequence[str | Path], output: str | Path, *, timeout: float = 120.0) -> Path:
    """Merge the ``.rrd`` files of one run into ``output`` with ``rerun rrd merge``.

    Files written with the same application and recording id become one recording; their
    blueprints are kept as well.

    Raises
    ------
    InputError
        If an input is missing or the merge fails (the first line of rerun's error).
    """
    inputs = [Path(p) for p in parts]
    for p in inputs:
        if not p.is_file():
            raise InputError(f"cannot merge recordings: no file {str(p)!r}")
    out = Path(output)
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [rerun_executable(), "rrd", "merge", *map(str, inputs), "-o", str(out)]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=_quiet_env())
    except subprocess.TimeoutExpired:
        raise InputError(f"`rerun rrd merge` did not finish within {timeout:g} s") from None
    if res.returncode != 0 or not out.is_file():
        lines = (
            [ln for ln in res.stderr.splitlines() if "ERROR" in ln or "rror" in ln] or res.stderr.splitlines() or ["?"]
        )
        raise InputError(f"`rerun rrd merge` failed (exit {res.returncode}): {lines[-1].strip()}")
    return out


def _quiet_env() -> dict[str, str]:
    return dict(os.environ, RERUN_APP_ONLY="true", RUST_LOG=os.environ.get("RUST_LOG", "warn"))
