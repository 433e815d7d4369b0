"""Per-plant stream keys: key files, and the HMAC-SHA256 tag every sample and sensor status carries.

A plant's sensor and its observers share one 32-byte secret (``etpo keys new PLANT-ID``). Every
sample and status message ends with a ``mac`` field (wire version 3, :mod:`etpo.shared.wire`):
the first :data:`MAC_BYTES` bytes of HMAC-SHA256 over a domain tag, the plant id (the key
expression's plant id is not in the payload, so it is bound here) and every byte of the message
before the ``mac`` field (version, design id, session, sequence number, time, values, ...).
Checking a tag needs no decoding: the tag is the message's last field, in msgpack's canonical
``bin8`` form, so :func:`verify` works on the raw payload and the decoders stay as they were.

HMAC rather than Ed25519 (docs/protocol.md, "Authentication"): the observer verifies every
sample on its hot path (1 us against 50 us here, docs/benchmarks.md) and a 16-byte tag is a
quarter of a 64-byte signature on a link whose bytes the event law saves.

The key is never on the wire, in a log line or in a ``repr``: :class:`StreamKey` hides it.
"""

from __future__ import annotations

import argparse
import hmac
import os
import secrets
import stat
from dataclasses import dataclass, field
from pathlib import Path

from etpo.shared.errors import InputError

__all__ = [
    "KEY_BYTES",
    "KEY_SUFFIX",
    "MAC_BYTES",
    "MAC_FIELD_BYTES",
    "KeyRing",
    "StreamKey",
    "add_key_arguments",
    "key_path",
    "load_key",
    "seal",
    "sign",
    "unseal",
    "verify",
    "write_key",
]

#: Length of a stream key (HMAC-SHA256's block-size-independent recommendation: the hash's output).
KEY_BYTES = 32
#: Length of the tag on the wire: HMAC-SHA256 truncated to 128 bits (as RFC 4868's HMAC-SHA-256-128).
MAC_BYTES = 16
#: The tag's msgpack encoding: ``bin8`` marker, length, tag.
MAC_FIELD_BYTES = 2 + MAC_BYTES
#: File name of a plant's key in a ``--key-dir`` directory: ``<plant-id>.key``.
KEY_SUFFIX = ".key"
_BIN8 = 0xC4
#: Domain separation: an etpo v3 stream tag, never valid for anything else made with the key.
_DOMAIN = b"etpo-stream-v3\x00"
#: ... and a seal of a plant's saved state (the observer's checkpoint), never valid as a stream tag.
_SEAL_DOMAIN = b"etpo-checkpoint-v1\x00"


@dataclass(frozen=True)
class StreamKey:
    """A plant's secret; its ``repr`` and ``str`` never show the bytes."""

    secret: bytes = field(repr=False)
    source: str = "?"

    def __post_init__(self) -> None:
        if len(self.secret) != KEY_BYTES:
            raise InputError(f"a stream key is {KEY_BYTES} bytes, {self.source} has {len(self.secret)}")

    def __str__(self) -> str:
        return f"stream key from {self.source}"


def _tag(key: StreamKey, plant_id: str, signed: bytes | memoryview, domain: bytes = _DOMAIN) -> bytes:
    msg = b"".join((domain, plant_id.encode(), b"\x00", signed))
    return hmac.digest(key.secret, msg, "sha256")[:MAC_BYTES]


def sign(key: StreamKey, plant_id: str, unsigned: bytes) -> bytes:
    """The message ``unsigned`` (ending with an empty ``mac`` field, as the encoders write it
    without a key) with its tag in that field."""
    if len(unsigned) < 2 or unsigned[-2] != _BIN8 or unsigned[-1] != 0:
        raise ValueError("sign takes a message whose last field is an empty mac")
    body = unsigned[:-2]
    return body + bytes((_BIN8, MAC_BYTES)) + _tag(key, plant_id, body)


def verify(key: StreamKey, plant_id: str, payload: bytes) -> bool:
    """Whether ``payload`` ends with a valid tag of ``plant_id`` under ``key`` (constant time)."""
    n = len(payload)
    if n <= MAC_FIELD_BYTES or payload[n - MAC_FIELD_BYTES] != _BIN8 or payload[n - MAC_FIELD_BYTES + 1] != MAC_BYTES:
        return False
    body = memoryview(payload)[: n - MAC_FIELD_BYTES]
    return hmac.compare_digest(_tag(key, plant_id, body), payload[n - MAC_BYTES :])


def seal(key: StreamKey, plant_id: str, data: bytes) -> str:
    """A hex tag of ``data``, a plant's saved state, under its stream key (another domain than the
    stream's: a seal is never a valid message tag, nor the reverse)."""
    return _tag(key, plant_id, data, _SEAL_DOMAIN).hex()


def unseal(key: StreamKey, plant_id: str, data: bytes, tag: object) -> bool:
    """Whether ``tag`` is :func:`seal`'s tag of ``data`` under ``key`` (constant time)."""
    if not isinstance(tag, str):
        return False
    try:
        given = bytes.fromhex(tag)
    except ValueError:
        return False
    return hmac.compare_digest(_tag(key, plant_id, data, _SEAL_DOMAIN), given)


# --- key files -----------------------------------------------------------------------------------


def key_path(directory: str | Path, plant_id: str) -> Path:
    """Where ``--key-dir DIR`` keeps the key of ``plant_id``."""
    from etpo.shared.keys import validate_plant_id  # (imports zenoh, which the wire codec does not need)

    return Path(directory) / f"{validate_plant_id(plant_id)}{KEY_SUFFIX}"


def write_key(path: str | Path, *, force: bool = False) -> Path:
    """Write a new random key to ``path`` (mode 0600); refuse an existing file unless ``force``."""
    p = Path(path)
    if not p.parent.is_dir():
        raise InputError(f"cannot write {p}: {p.parent} is not a directory")
    if p.exists() and not force:
        raise InputError(f"{p} exists: refusing to overwrite a key (use --force to replace it)")
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    try:
        fd = os.open(p, flags, 0o600)
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), 0o600)  # an existing file replaced with --force keeps no wider mode
            f.write(secrets.token_bytes(KEY_BYTES))
    except FileExistsError:
        raise InputError(f"{p} exists: refusing to overwrite a key (use --force to replace it)") from None
    except OSError as exc:
        raise InputError(f"cannot write {p}: {exc.strerror}") from None
    return p


def load_key(path: str | Path) -> StreamKey:
    """Read a key file; refuse one that the group or others may read or write, or of the wrong size."""
    p = Path(path)
    try:
        st = p.stat()
        if not stat.S_ISREG(st.st_mode):
            raise InputError(f"key {p} is not a regular file")
        if st.st_mode & 0o077:
            raise InputError(f"key {p} is readable by others (mode {stat.S_IMODE(st.st_mode):04o}): chmod 600 {p}")
        secret = p.read_bytes()
    except FileNotFoundError:
        raise InputError(f"key {p} does not exist (make one with: etpo keys new PLANT-ID --out {p})") from None
    except OSError as exc:
        raise InputError(f"cannot read key {p}: {exc.strerror}") from None
    return StreamKey(secret, str(p))


@dataclass
class KeyRing:
    """The keys a service holds: one for every plant (``--key FILE``), or one per plant id
    (``--key-dir DIR``, ``<plant-id>.key`` each, read at start), or none (development)."""

    default: StreamKey | None = None
    by_plant: dict[str, StreamKey] = field(default_factory=dict)
    directory: str | None = None

    @classmethod
    def from_flags(cls, key: str | None, key_dir: str | None) -> KeyRing:
        """The ring of ``--key`` / ``--key-dir`` (at most one of them)."""
        if key is not None and key_dir is not None:
            raise InputError("give --key FILE or --key-dir DIR, not both")
        if key is not None:
            return cls(default=load_key(key))
        if key_dir is None:
            return cls()
        d = Path(key_dir)
        if not d.is_dir():
            raise InputError(f"--key-dir {d} is not a directory")
        ring = cls(directory=str(d))
        for f in sorted(d.glob(f"*{KEY_SUFFIX}")):
            ring.by_plant[f.name[: -len(KEY_SUFFIX)]] = load_key(f)
        if not ring.by_plant:
            raise InputError(f"--key-dir {d} holds no <plant-id>{KEY_SUFFIX} file")
        return ring

    @property
    def enabled(self) -> bool:
        """Streams are authenticated: a plant without a key is refused, not followed unauthenticated."""
        return self.default is not None or bool(self.by_plant)

    def key_for(self, plant_id: str) -> StreamKey | None:
        return self.by_plant.get(plant_id, self.default)

    def require(self, plant_id: str) -> StreamKey | None:
        """The key of ``plant_id`` for a sensor: ``None`` without keys, a one-line error if the ring
        has keys but none for this plant."""
        k = self.key_for(plant_id)
        if k is None and self.enabled:
            raise InputError(f"--key-dir {self.directory} has no key for plant {plant_id} ({plant_id}{KEY_SUFFIX})")
        return k


def add_key_arguments(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """``--key FILE`` and ``--key-dir DIR``, the same on the sensor and the observer."""
    p.add_argument(
        "--key",
        metavar="FILE",
        help="the plant's stream key (etpo keys new): sign (sensor) or verify (observer) every sample and status "
        "with it; without a key or --key-dir the stream is unauthenticated (development only)",
    )
    p.add_argument(
        "--key-dir",
        metavar="DIR",
        help=f"a directory of stream keys, one <plant-id>{KEY_SUFFIX} per plant (a fleet, or an observer of many "
        "plants; a plant with no key there is refused)",
    )
