"""The wire format's canonical byte layout, read and written with one ``struct`` call each.

For the observer's single-sample hot path: one plant, one sensor session, the next sequence
number known in advance. msgpack-python writes a sample (:func:`etpo.shared.wire.encode_sample`) as

.. code-block:: text

    0x98 | version | 0xc4 0x08 design(8) | session | seq | 0xcb t(8) | 0x90+r (0xcb y_i(8)) * r | reason | output

(``session`` and ``seq`` in msgpack's smallest integer form, ``reason`` a positive fixint,
``output`` a fixint, ``-1`` as ``0xff``), and an estimate (:func:`etpo.shared.wire.encode_estimate`) as

.. code-block:: text

    0x99 | version | 0xc4 0x08 design(8) | session | seq | 0xcb t(8) | status | 3 x (0x90+n (0xcb v(8)) * n)

Everything up to ``seq`` is known before a sample arrives, so :meth:`SampleReader.read` is one
bytes comparison and one ``struct.unpack_from``. It accepts a payload only when
:func:`~etpo.shared.wire.decode_sample` accepts it with the same values (``tests/test_wire_hot.py``
fuzzes both); anything else -- another session or sequence number, another encoding of the
same values, a malformed message -- returns ``None`` and takes the service's full path, which
decides and counts it. :meth:`EstimateWriter.write` is byte-identical to ``encode_estimate``.
"""

from __future__ import annotations

import math
import struct

from etpo.shared.event_law import REASON_NAMES
from etpo.shared.wire import MAX_MAGNITUDE, PROTOCOL_VERSION, SEQ_MAX, design_id_bytes

__all__ = ["EstimateWriter", "SampleReader", "int_bytes"]

_FLOAT64 = 0xCB
_FIXARRAY = 0x90
#: ``reason`` bytes that are valid trigger reasons (positive fixints).
_REASONS = frozenset(r for r in REASON_NAMES if 0 <= r < 0x80)


_UINT = ((0x100, struct.Struct(">BB"), 0xCC), (0x10000, struct.Struct(">BH"), 0xCD),
         (0x100000000, struct.Struct(">BI"), 0xCE), (0x10000000000000000, struct.Struct(">BQ"), 0xCF))  # fmt: skip


def int_bytes(v: int) -> bytes:
    """msgpack's encoding of the integer ``0 <= v < 2**64`` (its smallest form, as msgpack-python writes it)."""
    if 0 <= v < 0x80:
        return bytes((v,))
    for bound, form, marker in _UINT:
        if 0 <= v < bound:
            return form.pack(marker, v)
    raise ValueError(f"{v} is not an unsigned 64-bit integer")


def _head(marker: int, design_id: str, session: int) -> bytes:
    return bytes([marker, PROTOCOL_VERSION, 0xC4, 8]) + design_id_bytes(design_id) + int_bytes(session)


class SampleReader:
    """Read the samples of one session of one design in the canonical layout.

    Parameters
    ----------
    design_id : str
    session : int
    n_outputs : int
        ``r``, at most 15 (a msgpack fixarray).
    """

    def __init__(self, design_id: str, session: int, n_outputs: int) -> None:
        if not 1 <= n_outputs <= 15:
            raise ValueError(f"the canonical sample layout has 1..15 outputs, got {n_outputs}")
        self.r = n_outputs
        self._head = _head(0x98, design_id, session)
        self._tail = struct.Struct(">Bd" + "B" + "Bd" * n_outputs + "BB")
        self._y_head, self._markers = _FIXARRAY | n_outputs, (_FLOAT64,) * n_outputs
        self._seq = -1
        self._seq_head = b""

    def read(self, data: bytes, seq: int) -> tuple[float, tuple[float, ...], int, int] | None:
        """``(t, y, reason, output)`` of sample ``seq`` of this session, or ``None`` (see the module)."""
        if not 0 <= seq <= SEQ_MAX:
            return None  # decode_sample's range (a gap given up at the top could ask for 2**63)
        if seq != self._seq:
            self._seq, self._seq_head = seq, self._head + int_bytes(seq)
        head = self._seq_head
        k = len(head)
        if len(data) != k + self._tail.size or data[:k] != head:
            return None
        f = self._tail.unpack_from(data, k)
        t, y = f[1], f[4:-2:2]
        reason, output = f[-2], f[-1]
        # min/max miss a NaN that is not first; the sum of values in range is finite, and NaN if any is.
        total = sum(y)
        if (
            f[0] != _FLOAT64
            or not 0.0 <= t < math.inf  # NaN fails every comparison
            or f[2] != self._y_head
            or f[3:-2:2] != self._markers
            or not (min(y) >= 0.0 and max(y) <= MAX_MAGNITUDE and total == total)
            or reason not in _REASONS
        ):
            return None
        if output == 0xFF:
            output = -1
        elif output >= self.r:
            return None
        return t, y, reason, output


class EstimateWriter:
    """Write the estimates of one session of one design, byte-identical to ``encode_estimate``.

    Parameters
    ----------
    design_id : str
    session : int
    n_states : int
        ``n``, at most 15.
    """

    def __init__(self, design_id: str, session: int, n_states: int) -> None:
        if not 1 <= n_states <= 15:
            raise ValueError(f"the canonical estimate layout has 1..15 states, got {n_states}")
        self.n = n_states
        self._head = _head(0x99, design_id, session)
        self._tail = struct.Struct(">BdB" + ("B" + "Bd" * n_states) * 3)
        # The fields to pack, markers in place; write() fills the values in by slice assignment.
        n, vec = n_states, [_FIXARRAY | n_states] + [_FLOAT64, 0.0] * n_states
        self._fields: list[float | int] = [_FLOAT64, 0.0, 0, *vec, *vec, *vec]
        start = 3 + 2  # the first value of the first vector
        self._slots = tuple(slice(start + k * (2 * n + 1), start + k * (2 * n + 1) + 2 * n, 2) for k in range(3))

    def write(self, seq: int, t: float, status: int, upper: list[float], lower: list[float], mid: list[float]) -> bytes:
        """The estimate message of ``seq`` at ``t``: bracket ``[lower, upper]``, midpoint ``mid``.

        ``status`` is an :class:`~etpo.shared.wire.EstimateStatus` (a positive fixint); the vectors
        have ``n`` entries.
        """
        f, (su, sl, sm) = self._fields, self._slots
        f[1], f[2] = t, int(status)
        f[su], f[sl], f[sm] = upper, lower, mid
        return self._head + int_bytes(seq) + self._tail.pack(*f)
