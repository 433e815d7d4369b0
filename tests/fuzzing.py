"""Payload generators for the fuzz tests: random, structured and mutated msgpack messages.

A *mutation* starts from a valid message and breaks it the way a faulty link or a hostile
publisher would: bit flips, bytes inserted, deleted or overwritten, truncation, a field
replaced by a value of another type, splicing two messages, appended garbage. Everything is
driven by a :class:`random.Random`, so a failing case is reproduced from its seed.
"""

from __future__ import annotations

import math
import random
import struct
from collections.abc import Iterator
from typing import Any

import msgpack

from etpo.shared.wire import PROTOCOL_VERSION

__all__ = ["mutate", "mutations", "random_value", "sample_fields"]

_SPECIAL_FLOATS = (0.0, -0.0, 1e-310, 1e308, -1.0, math.inf, -math.inf, math.nan, 2.5, 1e300)
_SPECIAL_INTS = (0, 1, -1, 127, 128, 255, 256, 2**31, 2**32 - 1, 2**32, 2**63 - 1, -(2**63), 2**64 - 1)


def random_value(rng: random.Random, depth: int = 0) -> Any:
    """A random msgpack-able value: scalars of every type, nested arrays and maps."""
    kind = rng.randrange(10 if depth < 3 else 7)
    if kind == 0:
        return None
    if kind == 1:
        return rng.random() < 0.5
    if kind == 2:
        return rng.choice(_SPECIAL_INTS) if rng.random() < 0.5 else rng.randint(-(2**40), 2**40)
    if kind == 3:
        return rng.choice(_SPECIAL_FLOATS) if rng.random() < 0.5 else rng.uniform(-1e6, 1e6)
    if kind == 4:
        return "".join(chr(rng.randrange(32, 0x2FF)) for _ in range(rng.randrange(12)))
    if kind == 5:
        return rng.randbytes(rng.choice((0, 1, 7, 8, 9, 16)))
    if kind == 6:
        return msgpack.ExtType(rng.randrange(128), rng.randbytes(rng.randrange(6)))
    if kind in (7, 8):
        return [random_value(rng, depth + 1) for _ in range(rng.randrange(10))]
    return {str(rng.randrange(100)): random_value(rng, depth + 1) for _ in range(rng.randrange(4))}


def sample_fields(design_id: bytes, session: int, seq: int, t: float, y: list[float]) -> list[Any]:
    """The fields of a valid sample of the current version (see :mod:`etpo.shared.wire`), no input."""
    return [PROTOCOL_VERSION, design_id, session, seq, t, list(y), 1, 0, [], b""]


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def mutate(rng: random.Random, data: bytes, fields: list[Any], other: bytes) -> bytes:
    """One mutation of the message ``data`` (whose fields are ``fields``); ``other`` is for splicing."""
    op = rng.randrange(11)
    b = bytearray(data)
    if op == 0 and b:  # flip 1-4 bits
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
        return bytes(b)
    if op == 1 and b:  # overwrite bytes with interesting values
        for _ in range(rng.randint(1, 3)):
            b[rng.randrange(len(b))] = rng.choice((0x00, 0xFF, 0x7F, 0x80, 0xC0, 0xC1, 0xCB, 0xDC, 0xDD, 0x9F))
        return bytes(b)
    if op == 2:  # insert bytes
        i = rng.randrange(len(b) + 1)
        return bytes(b[:i] + rng.randbytes(rng.randint(1, 8)) + b[i:])
    if op == 3 and b:  # delete a slice
        i = rng.randrange(len(b))
        return bytes(b[:i] + b[i + rng.randint(1, 8) :])
    if op == 4:  # truncate
        return bytes(b[: rng.randrange(len(b) + 1)])
    if op == 5:  # one field replaced by any value
        f = list(fields)
        f[rng.randrange(len(f))] = random_value(rng)
        return _pack(f)
    if op == 6:  # a field dropped or one added
        f = list(fields)
        if f and rng.random() < 0.5:
            del f[rng.randrange(len(f))]
        else:
            f.insert(rng.randrange(len(f) + 1), random_value(rng))
        return _pack(f)
    if op == 7:  # numbers at their edges
        f = list(fields)
        i = rng.randrange(len(f))
        f[i] = rng.choice(_SPECIAL_FLOATS) if isinstance(f[i], float) else rng.choice(_SPECIAL_INTS)
        if isinstance(f[5], list) and f[5] and rng.random() < 0.5:
            f[5] = [rng.choice(_SPECIAL_FLOATS) for _ in f[5]]
        return _pack(f)
    if op == 8:  # splice two messages
        i, j = rng.randrange(len(b) + 1), rng.randrange(len(other) + 1)
        return bytes(b[:i] + other[j:])
    if op == 9:  # trailing garbage, or a second message glued on
        return bytes(b) + (other if rng.random() < 0.5 else rng.randbytes(rng.randint(1, 5)))
    # a float field re-encoded as float 32, or an int as a float (type confusion)
    f = list(fields)
    out = bytearray(_pack(f))
    k = out.find(b"\xcb")
    if k >= 0 and k + 9 <= len(out):
        (v,) = struct.unpack(">d", out[k + 1 : k + 9])
        out[k : k + 9] = b"\xca" + struct.pack(">f", v if math.isfinite(v) and abs(v) < 3e38 else 0.0)
    return bytes(out)


def mutations(rng: random.Random, base: list[bytes], fields: list[list[Any]], n: int) -> Iterator[bytes]:
    """``n`` payloads: mostly mutations of the valid ``base`` messages, some random values and bytes."""
    for _ in range(n):
        r = rng.random()
        if r < 0.08:
            yield rng.randbytes(rng.randrange(64))
        elif r < 0.16:
            yield _pack(random_value(rng))
        else:
            i = rng.randrange(len(base))
            yield mutate(rng, base[i], fields[i], base[rng.randrange(len(base))])
