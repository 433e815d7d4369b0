"""Every Zenoh key expression etpo uses, in one place.

One plant owns these keys under ``etpo/<plant-id>/``::

    etpo/<plant-id>/y                         output samples (sensor -> observer), AdvancedPublisher with cache
    etpo/<plant-id>/sensor/status             sensor session start/end (sensor -> observer), cached, 1 sample
    etpo/<plant-id>/sensor/alive              liveliness token held by the sensor while it runs
    etpo/<plant-id>/sensor/alive/<session>    the same, per sensor session (8 hex digits)
    etpo/<plant-id>/sensor/progress           queryable: the sensor's session and last sequence number
    etpo/<plant-id>/estimate                  the observer's estimate (observer -> anyone)
    etpo/<plant-id>/raw/y                     raw readings of a device or gateway (device -> sensor), JSON;
                                              the default of `etpo sensor --source zenoh`
    etpo/<plant-id>/raw/u                     the plant's known input as the device measures it (device -> sensor)

Zenoh merges tokens on one key (it reports the key gone only when the last holder is), so the
plain token says "some sensor of this plant runs"; the per-session token tells the observer
*which* session is alive, so a restarted sensor never makes its dead predecessor look alive,
and a session that reconnects after a router restart is recognised as the same one.

A plant id is exactly one key chunk, so the plant a key belongs to is always the second chunk
and a one-chunk wildcard (``etpo/*/y``) selects plants without ever matching a status,
liveliness or estimate key. Several observers split a fleet by pattern (``etpo/line1-$*/y``).
The raw keys have four chunks, so ``etpo/*/y`` never matches them either: an observer never
mistakes a device's raw reading for a sensor's sample.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import zenoh

from etpo.shared.errors import InputError

__all__ = [
    "PLANT_ID_RE",
    "PREFIX",
    "PlantKeys",
    "plant_id_from_key",
    "session_from_alive_key",
    "validate_plant_id",
]

PREFIX = "etpo"

#: A plant id: 1-64 characters, letters, digits, ``_ . -``, starting with a letter or digit.
#: Key-expression syntax (``/ * $ ? #``) is excluded so an id is always one literal chunk.
PLANT_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")

_SAMPLE_SUFFIX = "y"
_STATUS_SUFFIX = "sensor/status"
_ALIVE_SUFFIX = "sensor/alive"
_PROGRESS_SUFFIX = "sensor/progress"
_ESTIMATE_SUFFIX = "estimate"
_RAW_READINGS_SUFFIX = "raw/y"
_RAW_INPUT_SUFFIX = "raw/u"


def validate_plant_id(plant_id: str, what: str = "plant id") -> str:
    """Return ``plant_id`` if it is a valid plant id, else raise :class:`InputError`."""
    if not isinstance(plant_id, str) or not PLANT_ID_RE.fullmatch(plant_id):
        raise InputError(
            f"invalid {what} {plant_id!r}: use 1-64 letters, digits, '_', '.', '-' "
            "(starting with a letter or digit; no '/', '*', '$', '?', '#')"
        )
    return plant_id


def _validate_chunk_pattern(chunk: str, source: str) -> str:
    """A one-chunk plant pattern: a plant id, ``*``, or a chunk with ``$*`` sub-chunk wildcards."""
    if chunk == "*":
        return chunk
    literal = chunk.replace("$*", "")
    if "/" in chunk or "**" in chunk or (literal and not re.fullmatch(r"[A-Za-z0-9_.-]*", literal)):
        raise InputError(
            f"invalid plant pattern {source!r}: the plant part must be one chunk, such as '*', "
            "'tank-$*' or a plant id (use 'etpo/*/y' to follow every plant)"
        )
    try:
        zenoh.KeyExpr(f"{PREFIX}/{chunk}/{_SAMPLE_SUFFIX}")
    except zenoh.ZError:
        raise InputError(f"invalid plant pattern {source!r}: not a valid Zenoh key expression") from None
    return chunk


@dataclass(frozen=True)
class PlantKeys:
    """The key expressions of one plant, or of every plant matching a one-chunk pattern.

    Attributes
    ----------
    plant : str
        A plant id (``for_plant``) or a one-chunk pattern such as ``*`` (``for_pattern``).
    """

    plant: str

    @classmethod
    def for_plant(cls, plant_id: str) -> PlantKeys:
        """Keys of the plant ``plant_id`` (validated)."""
        return cls(validate_plant_id(plant_id))

    @classmethod
    def for_pattern(cls, pattern: str) -> PlantKeys:
        """Keys of every plant whose sample key matches ``pattern`` (``etpo/<chunk>/y``).

        Raises
        ------
        InputError
            If ``pattern`` is not of the form ``etpo/<one chunk>/y``.
        """
        parts = pattern.split("/")
        if len(parts) != 3 or parts[0] != PREFIX or parts[2] != _SAMPLE_SUFFIX:
            raise InputError(
                f"invalid plant pattern {pattern!r}: expected {PREFIX}/<plant-pattern>/{_SAMPLE_SUFFIX}, "
                f"e.g. '{PREFIX}/*/{_SAMPLE_SUFFIX}'"
            )
        return cls(_validate_chunk_pattern(parts[1], pattern))

    @property
    def is_pattern(self) -> bool:
        return PLANT_ID_RE.fullmatch(self.plant) is None

    def _key(self, suffix: str) -> str:
        return f"{PREFIX}/{self.plant}/{suffix}"

    @property
    def samples(self) -> str:
        return self._key(_SAMPLE_SUFFIX)

    @property
    def status(self) -> str:
        return self._key(_STATUS_SUFFIX)

    @property
    def alive(self) -> str:
        return self._key(_ALIVE_SUFFIX)

    def alive_session(self, session: int) -> str:
        """The liveliness token of one sensor session (a plant id only, not a pattern)."""
        return self._key(f"{_ALIVE_SUFFIX}/{session:08x}")

    @property
    def alive_sessions(self) -> str:
        """The per-session liveliness tokens of the plant(s), ``etpo/<plant>/sensor/alive/*``."""
        return self._key(f"{_ALIVE_SUFFIX}/*")

    @property
    def progress(self) -> str:
        """The sensor's progress queryable (what it has sent so far), asked after a reconnection."""
        return self._key(_PROGRESS_SUFFIX)

    @property
    def estimate(self) -> str:
        return self._key(_ESTIMATE_SUFFIX)

    @property
    def raw_readings(self) -> str:
        """Where a device publishes the plant's raw readings (``etpo sensor --source zenoh``'s default)."""
        return self._key(_RAW_READINGS_SUFFIX)

    @property
    def raw_input(self) -> str:
        """Where a device publishes the plant's known input (``--input-key``'s default)."""
        return self._key(_RAW_INPUT_SUFFIX)


def plant_id_from_key(key: str) -> str | None:
    """The plant id of a concrete etpo key (``etpo/<id>/...``), or ``None`` if it is not one."""
    parts = str(key).split("/", 2)
    if len(parts) < 3 or parts[0] != PREFIX or not PLANT_ID_RE.fullmatch(parts[1]):
        return None
    return parts[1]


_SESSION_CHUNK = re.compile(r"[0-9a-f]{8}")


def session_from_alive_key(key: str) -> int | None:
    """The session id of a per-session liveliness key (``etpo/<id>/sensor/alive/<8 hex>``), else ``None``."""
    parts = str(key).split("/")
    if len(parts) != 5 or "/".join(parts[2:4]) != _ALIVE_SUFFIX or not _SESSION_CHUNK.fullmatch(parts[4]):
        return None
    return int(parts[4], 16)
