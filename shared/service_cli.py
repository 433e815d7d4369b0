"""Command-line pieces both services share: design and plant id, run id, summary file, logging."""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import uuid
from pathlib import Path
from typing import Any

from shared.errors import InputError
from shared.keys import validate_plant_id
from shared.telemetry import add_rerun_arguments
from shared.zenoh_session import add_zenoh_arguments

#: Help of ``--plant-id`` (both services).
PLANT_ID_HELP = "plant id in the key expressions etpo/<ID>/... (default: the design's plant name)"

__all__ = [
    "PLANT_ID_HELP",
    "add_service_arguments",
    "check_summary_path",
    "default_plant_id",
    "resolve_run_id",
    "setup_logging",
    "write_summary",
]


def add_service_arguments(p: argparse.ArgumentParser) -> None:
    """Flags both services share: the design, the run id, the summary, Zenoh and Rerun."""
    p.add_argument("design", help="design file written by `etpo design`")
    p.add_argument("--run-id", metavar="ID", help="run id shared by the processes of one run (one Rerun recording)")
    p.add_argument("--summary", metavar="FILE.json", help="write the end-of-run summary as JSON to FILE")
    add_zenoh_arguments(p)
    add_rerun_arguments(p)


def setup_logging(role: str) -> None:
    """One line per message on stderr, ``etpo ROLE: ...``."""
    logging.basicConfig(level=logging.INFO, format=f"etpo {role}: %(message)s", stream=sys.stderr, force=True)


def default_plant_id(name: str) -> str:
    """The plant id used when ``--plant-id`` is not given: the design's plant name."""
    try:
        return validate_plant_id(name)
    except InputError:
        raise InputError(f"the design's plant name {name!r} is not a valid plant id; pass --plant-id") from None


def check_summary_path(path: str | None) -> Path | None:
    """Fail before the run, not after it, if the summary cannot be written."""
    if path is None:
        return None
    p = Path(path)
    if p.is_dir():
        raise InputError(f"--summary {path!r} is a directory")
    if not p.parent.is_dir():
        raise InputError(f"--summary {path!r}: directory {str(p.parent)!r} does not exist")
    return p


def write_summary(path: Path | None, data: dict[str, Any]) -> None:
    """Write ``data`` as JSON atomically (a reader never sees half a file)."""
    if path is None:
        return
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(_finite(data), indent=2, allow_nan=False) + "\n")
        tmp.replace(path)
    except OSError as exc:
        raise InputError(f"cannot write summary {str(path)!r}: {exc.strerror}") from None


def _finite(obj: Any) -> Any:
    """JSON has no NaN or infinity: such floats become ``null``."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def resolve_run_id(run_id: str | None) -> str:
    """The run id given with ``--run-id``, or a fresh random one."""
    if run_id is None:
        return uuid.uuid4().hex[:12]
    if not run_id.strip():
        raise InputError("--run-id must not be empty")
    return run_id
