"""The observer's checkpoint file: every plant's state, saved atomically, restored at start.

The file is JSON (floats written with ``repr``, so they read back bit-exact)::

    {"format": "etpo-observer-checkpoint", "version": 1, "design_id": "...", "written": UNIX_TIME,
     "plants": {"<plant-id>": <PlantState.snapshot()>, ...}}

It is replaced atomically (written beside it, then renamed), so a reader -- the observer
restarted after ``SIGKILL`` -- never sees half a file. A checkpoint of another design, or a
file that is not a checkpoint, is refused with one line: restoring the wrong state would be
worse than restoring none.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import zenoh

from etpo.observer_service.state import PlantState
from etpo.shared.design_file import Design
from etpo.shared.errors import InputError
from etpo.shared.keys import PlantKeys

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "load_checkpoint", "save_checkpoint"]

CHECKPOINT_FORMAT = "etpo-observer-checkpoint"
CHECKPOINT_VERSION = 1


def save_checkpoint(path: Path, design: Design, plants: dict[str, PlantState]) -> None:
    """Write every plant's state to ``path`` atomically.

    Raises
    ------
    OSError
        If the file cannot be written (the caller decides whether that is fatal).
    """
    data = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "design_id": design.design_id,
        "written": time.time(),
        "plants": {pid: p.snapshot() for pid, p in plants.items()},
    }
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(json.dumps(data, allow_nan=False, separators=(",", ":")))
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def load_checkpoint(
    path: Path, design: Design, keys: PlantKeys, *, publish_rate: float, gap_timeout: float, now: float
) -> dict[str, PlantState]:
    """The plants saved in ``path`` that ``keys`` selects (none if the file does not exist yet).

    Raises
    ------
    InputError
        If the file is unreadable, not a checkpoint, of another design or damaged.
    """
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise InputError(f"cannot read checkpoint {str(path)!r}: {exc.strerror}") from None
    except ValueError:
        raise InputError(f"checkpoint {str(path)!r} is not JSON (damaged?); delete it to start afresh") from None
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{str(path)!r} is not an etpo observer checkpoint")
    if data.get("version") != CHECKPOINT_VERSION:
        raise InputError(f"checkpoint {str(path)!r} has version {data.get('version')!r}, expected {CHECKPOINT_VERSION}")
    if data.get("design_id") != design.design_id:
        raise InputError(
            f"checkpoint {str(path)!r} belongs to design {data.get('design_id')}, not {design.design_id}; "
            "use another --checkpoint file"
        )
    selected = zenoh.KeyExpr(keys.samples)
    plants: dict[str, PlantState] = {}
    try:
        for pid, snap in data["plants"].items():
            if not selected.intersects(PlantKeys.for_plant(pid).samples):
                continue
            plants[pid] = PlantState.restore(snap, design, publish_rate=publish_rate, gap_timeout=gap_timeout, now=now)
    except (KeyError, TypeError, ValueError, AttributeError, InputError) as exc:
        raise InputError(f"checkpoint {str(path)!r} is damaged ({type(exc).__name__}: {exc})") from None
    return plants
