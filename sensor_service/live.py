"""Live readings from Zenoh: a device or gateway publishes raw readings at its own rate.

``etpo sensor --source zenoh KEYEXPR [--input-key KEY]`` subscribes to ``KEYEXPR`` (the readings)
and ``KEY`` (the known input, held from its arrival on). A reading payload is JSON text (UTF-8):
a number (one output), a list of ``r`` numbers, or an object ``{"t": seconds, "y": [...]}``.
The reading's time is the message's field (``--timestamps message``, the default when the field
is present) or the Zenoh timestamp (``--timestamps zenoh``: set by the publisher, or by the
router, ``timestamping/enabled``), made relative to the first reading so plant time starts at 0.
An input payload is a number or a list of ``m`` numbers. Readings and input are two streams with
no order between them: a reading carries the input that had arrived when the reading did.

Payloads are parsed on the Zenoh thread (cheap) and queued; :class:`ZenohReadings` yields them to
the sensor's event thread. A payload that cannot be parsed is counted (``malformed``), and so is
a reading before the first input when an input key is given (``no_input``: an input that has
not been received must never be assumed); neither stops the service.
"""

from __future__ import annotations

import json
import math
import queue
import threading
from collections import Counter
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import zenoh

from etpo.shared.errors import InputError
from etpo.shared.readings import Reading

__all__ = ["TIMESTAMPS", "ZenohReadings", "parse_input", "parse_reading", "validate_key"]

TIMESTAMPS = ("message", "zenoh")
#: Readings queued between the Zenoh thread and the sensor (the oldest are kept: a sensor must
#: not silently skip readings; beyond this it counts them as ``overflow``).
_QUEUE = 100_000
_POLL = 0.1


def validate_key(key: str, flag: str) -> str:
    """``key`` if it is a valid Zenoh key expression, else :class:`InputError` naming ``flag``."""
    try:
        zenoh.KeyExpr(key)
    except (zenoh.ZError, TypeError, ValueError):
        raise InputError(f"{flag}: {key!r} is not a valid Zenoh key expression") from None
    return key


def _float(v: Any) -> float | None:
    """``float(v)`` of a JSON number; ``None`` for a bool, a non-number, or an integer too big for a float."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    try:
        return float(v)
    except OverflowError:  # JSON integers are unbounded: 400 nines is a malformed reading, not a traceback
        return None


def _numbers(v: Any) -> list[float] | None:
    values = [v] if not isinstance(v, list) else v
    out = [_float(x) for x in values]
    if not out or any(x is None for x in out):
        return None
    return [float(x) for x in out if x is not None]


def parse_reading(payload: bytes, time_field: str = "t") -> tuple[float | None, list[float]] | None:
    """``(t or None, y)`` of a reading payload (module docstring), or ``None`` if it is not one.

    Values are not checked here (NaN, length): the trigger counts those by reason.
    """
    try:
        obj = json.loads(payload.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None
    if isinstance(obj, dict):
        y = _numbers(obj.get("y"))
        t = obj.get(time_field)
        t_s = None if t is None else _float(t)
        if y is None or (t is not None and t_s is None):
            return None
        return t_s, y
    y = _numbers(obj)
    return None if y is None else (None, y)


def parse_input(payload: bytes) -> list[float] | None:
    """The input of an input payload (a number or a list of numbers), or ``None``."""
    try:
        return _numbers(json.loads(payload.decode("utf-8")))
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None


def _zenoh_seconds(sample: zenoh.Sample) -> float | None:
    ts = sample.timestamp
    return None if ts is None else ts.get_time().timestamp()


class ZenohReadings:
    """Readings of a live Zenoh key (module docstring); iterate until ``stopped()`` is true.

    Parameters
    ----------
    session : zenoh.Session
    key : str
        Key expression of the readings.
    input_key : str, optional
        Key of the known input.
    timestamps : {"message", "zenoh"}
    time_field : str
        Name of the time field of an object payload.
    stopped : callable
        Polled while waiting for a reading; ``True`` ends the iteration.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        *,
        input_key: str | None = None,
        timestamps: str = "message",
        time_field: str = "t",
        stopped: Callable[[], bool],
    ) -> None:
        if timestamps not in TIMESTAMPS:
            raise InputError(f"--timestamps must be one of {', '.join(TIMESTAMPS)}, got {timestamps!r}")
        self.timestamps = timestamps
        self.time_field = time_field
        self._stopped = stopped
        self._queue: queue.Queue[Reading] = queue.Queue(maxsize=_QUEUE)
        self._lock = threading.Lock()
        self._u: np.ndarray | None = None
        self._needs_input = input_key is not None
        self._t0: float | None = None
        self.counts: Counter[str] = Counter()
        self._subs = [session.declare_subscriber(validate_key(key, "--source zenoh"), self._on_reading)]
        if input_key is not None:
            self._subs.append(session.declare_subscriber(validate_key(input_key, "--input-key"), self._on_input))

    def _on_input(self, sample: zenoh.Sample) -> None:
        u = parse_input(sample.payload.to_bytes())
        with self._lock:
            if u is None:
                self.counts["malformed_input"] += 1
            else:
                self._u = np.array(u)

    def _on_reading(self, sample: zenoh.Sample) -> None:
        parsed = parse_reading(sample.payload.to_bytes(), self.time_field)
        with self._lock:
            if parsed is None:
                self.counts["malformed"] += 1
                return
            t_msg, y = parsed
            t = _zenoh_seconds(sample) if self.timestamps == "zenoh" or t_msg is None else t_msg
            if t is None:
                self.counts["no_timestamp"] += 1
                return
            if self._needs_input and self._u is None:
                self.counts["no_input"] += 1
                return
            if self._t0 is None and math.isfinite(t):
                self._t0 = t
            reading = Reading(t - (self._t0 or 0.0), np.array(y), None if self._u is None else self._u.copy())
        try:
            self._queue.put_nowait(reading)
        except queue.Full:
            with self._lock:
                self.counts["overflow"] += 1

    def skipped_counts(self) -> dict[str, int]:
        """Payloads counted and dropped before the trigger saw them, by reason."""
        with self._lock:
            return dict(self.counts)

    def __iter__(self) -> Iterator[Reading]:
        while True:
            try:
                yield self._queue.get(timeout=_POLL)
            except queue.Empty:
                if self._stopped():
                    return

    def close(self) -> None:
        """Undeclare the subscribers (idempotent)."""
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()
