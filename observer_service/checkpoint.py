"""The observer's checkpoint file: every plant's state, saved atomically, restored at start.

The file is JSON (floats written with ``repr``, so they read back bit-exact)::

    {"format": "etpo-observer-checkpoint", "version": 1, "design_id": "...", "written": UNIX_TIME,
     "plants": {"<plant-id>": <PlantState.snapshot()>, ...}, "seals": {"<plant-id>": "<hex>", ...}}

A plant with a stream key has its snapshot sealed under that key (:func:`etpo.shared.stream_auth.seal`
over the snapshot's canonical JSON): a keyed observer refuses a checkpoint whose keyed plant's state
does not verify, so an edited file cannot bring back ``guaranteed`` or clear a withdrawal, and leaves out a
plant it holds no key for. A seal proves who wrote a state, not when: an older file put back restores an older state.

It is replaced atomically (written beside it, then renamed), so a reader -- the observer
restarted after ``SIGKILL`` -- never sees half a file. A checkpoint of another design, or a
file that is not a checkpoint, is refused with one line: restoring the wrong state would be
worse than restoring none.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

import zenoh

from etpo.observer_service.state import PlantState
from etpo.shared.design_file import Design
from etpo.shared.errors import InputError
from etpo.shared.keys import PlantKeys
from etpo.shared.stream_auth import KeyRing, seal, unseal

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "load_checkpoint", "save_checkpoint"]

log = logging.getLogger("etpo.observer")

CHECKPOINT_FORMAT = "etpo-observer-checkpoint"
CHECKPOINT_VERSION = 1


def _canonical(snapshot: dict[str, object]) -> bytes:
    """The bytes a seal covers: the snapshot as JSON with sorted keys (floats by ``repr``, so a
    snapshot read back from the file gives the same bytes)."""
    return json.dumps(snapshot, allow_nan=False, sort_keys=True, separators=(",", ":")).encode()


def save_checkpoint(path: Path, design: Design, plants: dict[str, PlantState]) -> None:
    """Write every plant's state to ``path`` atomically, each keyed plant's sealed under its key.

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
    data["seals"] = {
        pid: seal(p.key, pid, _canonical(data["plants"][pid])) for pid, p in plants.items() if p.key is not None
    }
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(json.dumps(data, allow_nan=False, separators=(",", ":")))
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def load_checkpoint(
    path: Path,
    design: Design,
    keys: PlantKeys,
    *,
    publish_rate: float,
    gap_timeout: float,
    now: float,
    stream_keys: KeyRing | None = None,
) -> dict[str, PlantState]:
    """The plants saved in ``path`` that ``keys`` selects (none if the file does not exist yet).

    A plant that has a key in ``stream_keys`` is restored only if its state's seal verifies under it; with keys,
    a plant without one is left out (logged).

    Raises
    ------
    InputError
        If the file is unreadable, not a checkpoint, of another design or damaged, or a keyed plant's
        state is not sealed under its key (edited, or written without it).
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
    ring = KeyRing() if stream_keys is None else stream_keys
    try:
        snaps = {pid: v for pid, v in data["plants"].items() if selected.intersects(PlantKeys.for_plant(pid).samples)}
        seals = dict(data.get("seals", {}))
    except (KeyError, TypeError, ValueError, AttributeError, InputError) as exc:
        raise InputError(f"checkpoint {str(path)!r} is damaged ({type(exc).__name__}: {exc})") from None
    if ring.enabled:
        # A keyed observer follows no plant it holds no key for (its plant table refuses one): nor from the file,
        # where a keyless plant's state needs no seal.
        for pid in [pid for pid in snaps if ring.key_for(pid) is None]:
            del snaps[pid]
            log.warning("checkpoint %s: plant %s is not restored (no stream key for it)", path, pid)
    for pid, snap in snaps.items():
        key = ring.key_for(pid)
        if key is not None and not unseal(key, pid, _canonical(snap), seals.get(pid)):
            raise InputError(
                f"checkpoint {str(path)!r}: the state of plant {pid} is not sealed under its stream key "
                "(edited, or written without the key); delete the file to start afresh"
            )
    plants: dict[str, PlantState] = {}
    try:
        for pid, snap in snaps.items():
            plants[pid] = PlantState.restore(snap, design, publish_rate=publish_rate, gap_timeout=gap_timeout, now=now)
    except (KeyError, TypeError, ValueError, AttributeError, InputError) as exc:
        raise InputError(f"checkpoint {str(path)!r} is damaged ({type(exc).__name__}: {exc})") from None
    return plants
