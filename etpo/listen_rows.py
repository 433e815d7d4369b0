"""Rows of ``etpo listen``: one flat record per estimate, and its JSON-line and CSV forms (pure).

A row holds the plant id, the plant time, the status, whether ``lower <= x <= upper`` is
guaranteed, whether the stream was authenticated (a column of its own: never read one from the
other), each state's lower bound, upper bound and midpoint named after the state
(``x1_lower, x1_upper, x1_midpoint, ...``; ``x1..xn``, the model's default names, without a design), and the sequence
number of the last sample the observer applied. The same columns serve JSON lines, CSV and
Parquet, so the three are interchangeable. :class:`EstimateDecoder` decodes with
:func:`etpo.shared.wire.decode_estimate` and counts what it has to drop.
"""

from __future__ import annotations

import csv
import io
import json
import re
from collections.abc import Sequence
from typing import Any

from etpo.shared.errors import InputError
from etpo.shared.keys import PLANT_ID_RE, PlantKeys, plant_id_from_key
from etpo.shared.model import default_names
from etpo.shared.wire import EstimateMessage, EstimateStatus, WireError, decode_estimate

__all__ = [
    "BOUNDS",
    "GUARANTEED",
    "EstimateDecoder",
    "columns",
    "csv_line",
    "default_state_names",
    "estimate_row",
    "json_line",
    "plant_keys",
]

#: The statuses under which ``lower <= x <= upper`` is guaranteed (see :class:`EstimateStatus`).
GUARANTEED = frozenset({EstimateStatus.GUARANTEED, EstimateStatus.ENDED})
#: Per state, in this order.
BOUNDS = ("lower", "upper", "midpoint")


def default_state_names(n: int) -> tuple[str, ...]:
    """``x1 .. xn``: the state names when no design is given (the model's defaults, 1-based)."""
    return default_names("x", n)


def columns(state_names: Sequence[str]) -> list[str]:
    """Column names: ``plant, t, status, guaranteed, authenticated``, ``<state>_<bound>`` per state, ``seq``."""
    return [
        "plant", "t", "status", "guaranteed", "authenticated", *(f"{s}_{b}" for s in state_names for b in BOUNDS),
        "seq",
    ]  # fmt: skip


def estimate_row(plant: str, msg: EstimateMessage, state_names: Sequence[str]) -> dict[str, Any]:
    """One estimate as a row with the keys of :func:`columns` (plain Python values).

    Raises
    ------
    ValueError
        If the estimate has another number of states than ``state_names``.
    """
    if len(msg.upper) != len(state_names):
        raise ValueError(f"estimate has {len(msg.upper)} states, expected {len(state_names)}")
    row: dict[str, Any] = {
        "plant": plant,
        "t": float(msg.t),
        "status": msg.status.label,
        "guaranteed": msg.status in GUARANTEED,
        # Separate from the status: a guaranteed bracket of an unauthenticated stream is still unauthenticated.
        "authenticated": bool(msg.authenticated),
    }
    for i, name in enumerate(state_names):
        row[f"{name}_lower"] = float(msg.lower[i])
        row[f"{name}_upper"] = float(msg.upper[i])
        row[f"{name}_midpoint"] = float(msg.midpoint[i])
    row["seq"] = int(msg.seq)
    return row


def json_line(row: dict[str, Any]) -> str:
    """The row as one line of JSON (no newline); floats keep every digit (``repr``)."""
    return json.dumps(row, separators=(",", ":"))


def csv_line(values: Sequence[Any]) -> str:
    """One CSV record (no newline): fields quoted only where needed, floats at full precision, booleans
    as ``true``/``false`` (as in the JSON lines)."""
    buf = io.StringIO()
    csv.writer(buf, lineterminator="").writerow([_csv_field(v) for v in values])
    return buf.getvalue()


def _csv_field(v: Any) -> Any:
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v) if isinstance(v, float) else v


def plant_keys(text: str) -> PlantKeys:
    """The keys ``etpo listen`` follows: a plant id, or a one-chunk pattern.

    A pattern may use Zenoh's ``*`` (every plant) and ``$*`` (part of a chunk), or a shell-style
    ``*`` inside a name (``plant-*`` means ``plant-$*``).

    Raises
    ------
    InputError
        If ``text`` is neither a plant id nor a valid one-chunk pattern.
    """
    if PLANT_ID_RE.fullmatch(text):
        return PlantKeys.for_plant(text)
    chunk = text if text == "*" else re.sub(r"(?<!\$)\*", "$*", text)
    try:
        return PlantKeys.for_pattern(f"etpo/{chunk}/y")
    except InputError:
        raise InputError(
            f"invalid plant id or pattern {text!r}: give a plant id, '*' for every plant, or a name with '*' "
            "in it such as 'tank-*' (no '/')"
        ) from None


class EstimateDecoder:
    """Turns ``(key, payload)`` into rows; a message that does not decode is counted by reason and dropped.

    Parameters
    ----------
    design_id : str or None
        Accept only estimates of this design (``None``: any).
    state_names : sequence of str or None
        Names of the states; ``None`` takes ``x1..xn`` with ``n`` from the first valid
        estimate, after which every estimate must have ``n`` states (one set of columns per run).
    """

    def __init__(self, design_id: str | None = None, state_names: Sequence[str] | None = None) -> None:
        self.design_id = design_id
        self.state_names: tuple[str, ...] | None = None if state_names is None else tuple(state_names)
        self.dropped: dict[str, int] = {}
        self.decoded = 0

    @property
    def dropped_total(self) -> int:
        return sum(self.dropped.values())

    def row(self, key: str, payload: bytes) -> tuple[dict[str, Any] | None, WireError | None]:
        """``(row, None)`` for a valid estimate, ``(None, error)`` for a dropped one."""
        plant = plant_id_from_key(key)
        if plant is None:
            return None, self._drop(WireError("key", f"{key!r} is not an etpo plant key"))
        n = None if self.state_names is None else len(self.state_names)
        try:
            msg = decode_estimate(payload, design_id=self.design_id, n_states=n)
        except WireError as exc:
            return None, self._drop(exc)
        if self.state_names is None:
            self.state_names = default_state_names(len(msg.upper))
        self.decoded += 1
        return estimate_row(plant, msg, self.state_names), None

    def _drop(self, exc: WireError) -> WireError:
        self.dropped[exc.reason] = self.dropped.get(exc.reason, 0) + 1
        return exc
