"""Command-line pieces both services share: design and plant id, run id, flag checks, summary file,
logging, and the guarded Zenoh session with telemetry that every service runs in."""

from __future__ import annotations

import argparse
import json
import math
import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from etpo.shared.cli_values import json_safe
from etpo.shared.design_file import Design
from etpo.shared.errors import InputError
from etpo.shared.keys import validate_plant_id
from etpo.shared.logs import add_log_arguments
from etpo.shared.logs import setup_logging as _setup_logging
from etpo.shared.shutdown import ShutdownGuard, StopFlag
from etpo.shared.telemetry import NullTelemetry, Telemetry, add_rerun_arguments, telemetry_from_args
from etpo.shared.zenoh_session import add_zenoh_arguments, connect_retry_from_args, service_session

#: Help of ``--plant-id`` (both services).
PLANT_ID_HELP = "plant id in the key expressions etpo/<ID>/... (default: the design's plant name)"

__all__ = [
    "PLANT_ID_HELP",
    "ServiceRun",
    "add_service_arguments",
    "at_least_one",
    "check_output_path",
    "check_rerun_one_plant",
    "check_summary_path",
    "default_plant_id",
    "non_negative",
    "open_service",
    "resolve_plant_id",
    "resolve_run_id",
    "setup_logging",
    "write_summary",
]


def add_service_arguments(p: argparse.ArgumentParser) -> None:
    """Flags both services share: the design, the run id, the summary, Zenoh, Rerun and the log."""
    p.add_argument("design", help="design file written by `etpo design`")
    p.add_argument("--run-id", metavar="ID", help="run id shared by the processes of one run (one Rerun recording)")
    p.add_argument("--summary", metavar="FILE.json", help="write the end-of-run summary as JSON to FILE")
    add_zenoh_arguments(p)
    add_rerun_arguments(p)
    add_log_arguments(p)


def setup_logging(role: str, args: argparse.Namespace) -> None:
    """The log of ``etpo ROLE`` on stderr as ``--log-level`` and ``--log-format`` say (:mod:`etpo.shared.logs`)."""
    _setup_logging(role, args.log_level, args.log_format)


def default_plant_id(name: str) -> str:
    """The plant id used when ``--plant-id`` is not given: the design's plant name."""
    try:
        return validate_plant_id(name)
    except InputError:
        raise InputError(f"the design's plant name {name!r} is not a valid plant id; pass --plant-id") from None


def resolve_plant_id(plant_id: str | None, design: Design) -> str:
    """The validated ``--plant-id``, or (not given or empty) :func:`default_plant_id` of the design."""
    return validate_plant_id(plant_id) if plant_id else default_plant_id(design.system.name)


def non_negative(value: float, flag: str) -> float:
    """``value`` if it is a finite number ``>= 0``, else an :class:`InputError` naming ``flag``."""
    if not math.isfinite(value) or value < 0:
        raise InputError(f"{flag} must be a finite number >= 0, got {value}")
    return value


def at_least_one(value: int, flag: str) -> int:
    """``value`` if it is ``>= 1``, else an :class:`InputError` naming ``flag``."""
    if value < 1:
        raise InputError(f"{flag} must be at least 1, got {value}")
    return value


def check_rerun_one_plant(args: argparse.Namespace, many: bool, hint: str) -> None:
    """Refuse ``--rerun`` (other than ``off``) when the process serves ``many`` plants; ``hint`` says what to do."""
    if many and args.rerun and args.rerun[0] != "off":
        raise InputError(f"--rerun shows one plant: {hint}")


def check_output_path(path: str | None, flag: str) -> Path | None:
    """Fail before the run, not after it, if the file named by ``flag`` cannot be written there.

    The file is written atomically (beside it, then renamed), so what must work is creating a file
    in its directory: a probe file is created there and removed at once. This catches what a look
    at permission bits cannot, e.g. a read-only file system, where even root cannot write.
    """
    if path is None:
        return None
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{flag} {path!r} is a directory")
    if not p.parent.is_dir():
        raise InputError(f"{flag} {path!r}: directory {str(p.parent)!r} does not exist")
    probe = p.with_name(f".{p.name}.{os.getpid()}.probe")
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        probe.unlink()
    except OSError as exc:
        raise InputError(f"{flag} {path!r}: cannot write in {str(p.parent)!r}: {exc.strerror}") from None
    return p


def check_summary_path(path: str | None) -> Path | None:
    """:func:`check_output_path` for ``--summary``."""
    return check_output_path(path, "--summary")


def write_summary(path: Path | None, data: dict[str, Any]) -> None:
    """Write ``data`` as JSON atomically (a reader never sees half a file)."""
    if path is None:
        return
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(json_safe(data), indent=2, allow_nan=False) + "\n")
        tmp.replace(path)
    except OSError as exc:
        raise InputError(f"cannot write summary {str(path)!r}: {exc.strerror}") from None


def resolve_run_id(run_id: str | None) -> str:
    """The run id given with ``--run-id``, or a fresh random one."""
    if run_id is None:
        return uuid.uuid4().hex[:12]
    if not run_id.strip():
        raise InputError("--run-id must not be empty")
    return run_id


@dataclass
class ServiceRun:
    """What a service's main block gets from :func:`open_service`."""

    session: zenoh.Session
    stop: StopFlag
    telemetry: Telemetry | NullTelemetry
    guard: ShutdownGuard
    run_id: str
    summary_path: Path | None

    def save_summary(self, data: dict[str, Any], then: str | None = None) -> None:
        """Write ``data`` with ``run_id`` to the summary file (if any); then, with ``then``, arm the guard.

        ``then`` names the shutdown phase that follows (e.g. ``"closing the Zenoh session"``). The
        summary goes first so that it is safe even if that phase gets stuck and the guard ends
        the process.
        """
        write_summary(self.summary_path, {**data, "run_id": self.run_id})
        if then is not None:
            self.guard.arm(then)


@contextmanager
def open_service(
    args: argparse.Namespace,
    role: str,
    design: Design,
    *,
    run_id: str,
    conf: zenoh.Config,
    summary_path: Path | None,
) -> Iterator[ServiceRun]:
    """Run a service's main block under a :class:`ShutdownGuard` ``"etpo ROLE"``, with its telemetry
    (:func:`~etpo.shared.telemetry.telemetry_from_args`) and its Zenoh session
    (:func:`~etpo.shared.zenoh_session.service_session`, ``"ROLE's Zenoh session"``, waiting
    ``--connect-retry`` seconds for the router).

    The guard is entered first, so it also covers starting and stopping the telemetry; everything
    is closed in reverse order on the way out.
    """
    retry = connect_retry_from_args(args)
    guard = ShutdownGuard(f"etpo {role}")
    with (
        guard,
        telemetry_from_args(args, role=role, run_id=run_id, design=design) as telemetry,
        service_session(conf, f"{role}'s Zenoh session", guard, retry=retry) as (session, stop),
    ):
        yield ServiceRun(session, stop, telemetry, guard, run_id, summary_path)
