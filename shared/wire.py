"""The msgpack wire format of etpo, version 3 (field tables and sizes in docs/protocol.md).

Every message is a msgpack array whose first element is the protocol version, so a reader can
reject a message from another version before looking at anything else. Fields are positional:
names would triple the size of the output sample, and the sample is what the event law saves.

Three messages:

- :func:`encode_sample` -- one transmission of the sensor (key ``etpo/<id>/y``)::

      [version, design_id(8 bytes), session, seq, t, [y_1..y_r], reason, output, [u_1..u_m], mac]

  ``u`` is the known input the sensor measured at ``t`` (held from ``t`` on); an empty array
  means "the design's scenario input" (a simulated plant). Version 2 added it.

  ``mac`` (version 3) is the message's authentication tag under the plant's stream key,
  :data:`~etpo.shared.stream_auth.MAC_BYTES` raw bytes, or empty for a sensor without a key
  (development). The encoders write it empty; :func:`etpo.shared.stream_auth.sign` fills it and
  :func:`~etpo.shared.stream_auth.verify` checks it on the raw bytes. The decoders check only its
  form (0 or ``MAC_BYTES`` bytes): which plant a message belongs to, and its key, are the receiver's.

- :func:`encode_sensor_status` -- the sensor's session start and end (``etpo/<id>/sensor/status``),
  and its progress (``RUNNING``, the reply to a query on ``etpo/<id>/sensor/progress``)::

      [version, design_id, session, state, last_seq, t, horizon, speed, wall0, certified, mac]

  ``ATTEST`` (version 3) is the sensor's periodic attestation: it has checked its event law up to
  plant time ``t`` and sent every event before it (``last_seq``).

- :func:`encode_estimate` -- the observer's estimate (``etpo/<id>/estimate``)::

      [version, design_id, session, seq, t, status, authenticated, [upper], [lower], [midpoint]]

  ``authenticated`` (version 3) is 1 when every message the estimate rests on was verified under
  the plant's stream key, 0 (``unauthenticated``) without one; it is separate from ``status``.

``t`` and every vector entry are float64 (msgpack ``float 64``); integers use msgpack's
smallest encoding. The decoders validate everything and raise :class:`WireError` with a
reason code from :data:`WIRE_REASONS`; they never raise anything else on any input bytes.

The sample and estimate layouts are declared once, as the field tables :data:`SAMPLE_FIELDS`
and :data:`ESTIMATE_FIELDS`. The encoders and the checked decoders follow them, and the batch
codec (:class:`SampleBatchDecoder`, :class:`EstimateBatchEncoder`: one ``numpy`` structured
array for many messages) builds its byte layout from them (:func:`canonical_dtype`); it accepts
only what :func:`decode_sample` accepts, with the same values, and writes what
:func:`encode_estimate` writes, byte for byte (``tests/test_wire_batch.py`` fuzzes both).
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from etpo.shared.event_law import REASON_NAMES, Event
from etpo.shared.stream_auth import MAC_BYTES

__all__ = [
    "DESIGN",
    "ESTIMATE_FIELDS",
    "GARBAGE",
    "LENGTH",
    "MAC_LENGTHS",
    "MAX_MAGNITUDE",
    "NEGATIVE",
    "NONFINITE",
    "OVERSIZE",
    "PROTOCOL_VERSION",
    "RANGE",
    "SAMPLE_FIELDS",
    "SEQ_MAX",
    "SHAPE",
    "TRIGGER",
    "VERSION",
    "WIRE_REASONS",
    "DecodedBatch",
    "EstimateBatchEncoder",
    "EstimateMessage",
    "EstimateStatus",
    "SampleBatchDecoder",
    "SensorState",
    "SensorStatus",
    "WireError",
    "WireSample",
    "canonical_dtype",
    "decode_estimate",
    "decode_sample",
    "decode_sensor_status",
    "design_id_bytes",
    "encode_estimate",
    "encode_sample",
    "encode_sensor_status",
    "estimate_bytes",
    "max_sample_size",
]

PROTOCOL_VERSION = 3

# Rejection reasons of the decoders, in the order they are checked.
OVERSIZE = "oversize"  #: longer than any valid message of this design could be (not unpacked)
GARBAGE = "garbage"  #: not msgpack, or not a msgpack array
VERSION = "version"  #: first element is not PROTOCOL_VERSION
SHAPE = "shape"  #: wrong number of fields, or a field of the wrong type or range
DESIGN = "design"  #: design id differs from the receiver's design
LENGTH = "length"  #: a vector has the wrong number of entries for the design
NONFINITE = "nonfinite"  #: a time or vector entry is NaN or infinite
NEGATIVE = "negative"  #: a time or vector entry is negative (outputs of a positive system are >= 0)
RANGE = "range"  #: an output is above MAX_MAGNITUDE (the observer's arithmetic would overflow)
TRIGGER = "trigger"  #: unknown trigger reason, or output index outside the design's outputs

WIRE_REASONS: tuple[str, ...] = (
    OVERSIZE,
    GARBAGE,
    VERSION,
    SHAPE,
    DESIGN,
    LENGTH,
    NONFINITE,
    NEGATIVE,
    RANGE,
    TRIGGER,
)
#: Largest output a sample may carry: far beyond any physical plant, and small enough that
#: ``beta y L`` and the observer's propagation stay finite in float64. (Times need no bound:
#: the session's horizon bounds them, and a stable flow over a huge time only decays.)
MAX_MAGNITUDE = 1e100

#: The fields of a sample and of an estimate, in wire order, with their msgpack form: ``fixint``
#: (a one-byte integer), ``bin8`` (8 raw bytes), ``uint`` (msgpack's smallest unsigned form),
#: ``float64``, ``floats`` (an array of float64 whose length the design fixes), ``mac`` (``bin8`` of
#: 0 or :data:`MAC_BYTES` raw bytes, always the last field).
SAMPLE_FIELDS: tuple[tuple[str, str], ...] = (
    ("version", "fixint"),
    ("design", "bin8"),
    ("session", "uint"),
    ("seq", "uint"),
    ("t", "float64"),
    ("y", "floats"),
    ("reason", "fixint"),
    ("output", "fixint"),
    ("u", "floats"),
    ("mac", "mac"),
)
ESTIMATE_FIELDS: tuple[tuple[str, str], ...] = (
    ("version", "fixint"),
    ("design", "bin8"),
    ("session", "uint"),
    ("seq", "uint"),
    ("t", "float64"),
    ("status", "fixint"),
    ("auth", "fixint"),
    ("upper", "floats"),
    ("lower", "floats"),
    ("midpoint", "floats"),
)

_SESSION_MAX = 2**32 - 1
#: The largest sequence number (a signed 64-bit integer on every platform).
SEQ_MAX = 2**63 - 1
_DESIGN_ID_BYTES = 8
#: Fixed part of any message (header, version, design id, integers, scalars) is below this.
_OVERHEAD = 96
#: msgpack float64: 1 marker byte + 8 bytes.
_FLOAT_BYTES = 9
_SAMPLE_LEN = len(SAMPLE_FIELDS)
_STATUS_LEN = 11
#: Lengths a ``mac`` field may have: empty (no key) or a tag.
MAC_LENGTHS = (0, MAC_BYTES)


class WireError(ValueError):
    """A message that fails validation; ``reason`` is one of :data:`WIRE_REASONS`."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class SensorState(enum.IntEnum):
    """State carried by a sensor status message."""

    START = 0  #: a sensor session began; samples with this session id follow
    END = 1  #: the session reached its horizon ``t``; ``last_seq`` was the final sample
    STOP = 2  #: the session was stopped (SIGINT/SIGTERM) at plant time ``t``; ``last_seq`` was the final sample
    RUNNING = 3  #: reply to a progress query: the session runs, ``last_seq`` sent so far, ``t`` its time
    ATTEST = 4  #: the sensor checked its law up to plant time ``t`` and sent every event before it (``last_seq``)


class EstimateStatus(enum.IntEnum):
    """What an estimate can be trusted for (the first that applies, in this order, wins)."""

    WAITING = 0  #: no sample applied yet
    GAP = 1  #: sequence numbers are missing; waiting for their recovery, not guaranteed
    STALE = 2  #: the sensor vanished without ending its session; not guaranteed past the last sample
    UNGUARANTEED = 3  #: a sample was lost for good or arrived late: lower <= x <= upper is not proven
    ENDED = 4  #: the sensor ended its session; the estimate at the horizon is final and guaranteed
    GUARANTEED = 5  #: every sample so far applied in order: lower <= x <= upper holds
    UNPROVEN = 6  #: as GUARANTEED up to the sensor's last attestation; this later time is predicted, not proven

    @property
    def label(self) -> str:
        return self.name.lower()


@dataclass(frozen=True)
class WireSample:
    """A decoded output sample: the sensor session it belongs to and the event itself."""

    session: int
    event: Event


@dataclass(frozen=True)
class SensorStatus:
    """A decoded sensor status message.

    Attributes
    ----------
    session : int
    state : SensorState
    last_seq : int
        Sequence number of the last sample sent so far (``-1`` before the first).
    t : float
        Plant time of the message: 0 at START, the horizon reached at END.
    horizon : float
        Plant-time horizon of the session.
    speed : float
        Plant seconds per wall second, ``0`` for as fast as possible.
    wall0 : float
        Wall-clock time (Unix seconds) at which plant time 0 began; meaningful only if ``speed > 0``.
    certified : bool
        The sensor's settings keep the band the observer assumes (event policy, positive rule,
        exact monitor, noiseless linear plant, valid gain, ``xlow0 <= x0 <= xhat0``), so a
        complete stream guarantees ``lower <= x <= upper``.
    """

    session: int
    state: SensorState
    last_seq: int
    t: float
    horizon: float
    speed: float
    wall0: float
    certified: bool


@dataclass(frozen=True)
class EstimateMessage:
    """A decoded estimate: the bracket ``lower <= x(t) <= upper`` and what it is worth."""

    session: int
    seq: int
    t: float
    status: EstimateStatus
    upper: np.ndarray
    lower: np.ndarray
    midpoint: np.ndarray
    #: Every message the estimate rests on was verified under the plant's key (separate from ``status``).
    authenticated: bool = False


@functools.lru_cache(maxsize=64)
def design_id_bytes(design_id: str) -> bytes:
    """The 8 raw bytes of a 16-hex-digit design id (its wire form)."""
    try:
        raw = bytes.fromhex(design_id)
    except (ValueError, TypeError):
        raw = b""
    if len(raw) != _DESIGN_ID_BYTES:
        raise ValueError(f"a design id is {2 * _DESIGN_ID_BYTES} hex digits, got {design_id!r}")
    return raw


def _floats(v: Any) -> list[float]:
    if type(v) is list and all(type(x) is float for x in v):
        return v  # already what msgpack writes (the observer's plain-float bracket)
    return np.asarray(v, dtype=float).ravel().tolist()


#: One packer for every message (``msgpack.packb`` builds one, with its buffer, per call). Its
#: ``pack`` of the plain values here runs no Python code, so under the GIL no two calls interleave.
_PACKER = msgpack.Packer(use_bin_type=True)


def _pack(fields: list[Any]) -> bytes:
    return _PACKER.pack(fields)


def encode_sample(design_id: str, session: int, event: Event) -> bytes:
    """Encode one sensor transmission (``event.y`` as float64)."""
    return _pack(
        [
            PROTOCOL_VERSION,
            design_id_bytes(design_id),
            int(session),
            int(event.seq),
            float(event.t),
            _floats(event.y),
            int(event.reason),
            int(event.output),
            [] if event.u is None else _floats(event.u),
            b"",
        ]
    )


def encode_sensor_status(design_id: str, status: SensorStatus) -> bytes:
    """Encode a sensor status (START or END of a session)."""
    return _pack(
        [
            PROTOCOL_VERSION,
            design_id_bytes(design_id),
            int(status.session),
            int(status.state),
            int(status.last_seq),
            float(status.t),
            float(status.horizon),
            float(status.speed),
            float(status.wall0),
            bool(status.certified),
            b"",
        ]
    )


def encode_estimate(design_id: str, msg: EstimateMessage) -> bytes:
    """Encode an estimate of the observer."""
    return estimate_bytes(
        design_id, msg.session, msg.seq, msg.t, msg.status, msg.upper, msg.lower, msg.midpoint,
        authenticated=msg.authenticated,
    )  # fmt: skip


def estimate_bytes(
    design_id: str, session: int, seq: int, t: float, status: int, upper: Any, lower: Any, midpoint: Any,
    *, authenticated: bool = False,
) -> bytes:  # fmt: skip
    """:func:`encode_estimate` of the fields themselves (vectors as arrays or lists of floats),
    without building an :class:`EstimateMessage` first."""
    return _estimate_message(
        design_id_bytes(design_id), int(session), int(seq), float(t), int(status), int(bool(authenticated)),
        _floats(upper), _floats(lower), _floats(midpoint),
    )  # fmt: skip


def _estimate_message(
    design: bytes, session: int, seq: int, t: float, status: int, auth: int, upper: list[float], lower: list[float],
    midpoint: list[float],
) -> bytes:  # fmt: skip
    """The estimate's msgpack array, in :data:`ESTIMATE_FIELDS` order, of values of the exact types
    msgpack writes as the layout says (ints, a float, lists of floats)."""
    return _PACKER.pack([PROTOCOL_VERSION, design, session, seq, t, status, auth, upper, lower, midpoint])


def max_sample_size(n_outputs: int, n_inputs: int | None = None) -> int:
    """An upper bound on the encoded size of a valid sample with ``n_outputs`` outputs and
    ``n_inputs`` inputs (``None``: any number up to :data:`FIXARRAY_MAX`)."""
    return _OVERHEAD + _FLOAT_BYTES * (n_outputs + (FIXARRAY_MAX if n_inputs is None else n_inputs))


def _check_mac(v: Any) -> None:
    if type(v) is not bytes or len(v) not in MAC_LENGTHS:
        raise WireError(SHAPE, f"mac must be {MAC_BYTES} raw bytes or empty")


# --- decoding -------------------------------------------------------------------------------------


def _unpack(data: bytes | bytearray | memoryview, limit: int, n_fields: int, what: str) -> list[Any]:
    if len(data) > limit:
        raise WireError(OVERSIZE, f"{what} of {len(data)} bytes exceeds the {limit}-byte limit")
    try:
        # Limits bound the work an adversarial payload can cause (it is at most `limit` bytes anyway).
        obj = msgpack.unpackb(
            bytes(data), raw=False, use_list=True, strict_map_key=True, max_bin_len=limit, max_str_len=limit
        )
    except (ValueError, msgpack.UnpackException) as exc:
        raise WireError(GARBAGE, f"{what} is not msgpack ({type(exc).__name__})") from None
    if not isinstance(obj, list) or not obj:
        raise WireError(GARBAGE, f"{what} is not a msgpack array")
    if not _is_int(obj[0]) or obj[0] != PROTOCOL_VERSION:
        raise WireError(VERSION, f"{what} has protocol version {obj[0]!r}, expected {PROTOCOL_VERSION}")
    if len(obj) != n_fields:
        raise WireError(SHAPE, f"{what} has {len(obj)} fields, expected {n_fields}")
    return obj


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _int_field(v: Any, name: str, lo: int, hi: int) -> int:
    if not _is_int(v) or not lo <= v <= hi:
        raise WireError(SHAPE, f"{name} must be an integer in [{lo}, {hi}], got {v!r}")
    return v


def _float_field(v: Any, name: str) -> float:
    if not isinstance(v, float):
        raise WireError(SHAPE, f"{name} must be a float64, got {type(v).__name__}")
    return v


def _check_design(v: Any, expected: bytes | None) -> None:
    if not isinstance(v, bytes) or len(v) != _DESIGN_ID_BYTES:
        raise WireError(SHAPE, f"design id must be {_DESIGN_ID_BYTES} bytes")
    if expected is not None and v != expected:
        raise WireError(DESIGN, f"design id {v.hex()} differs from this design's {expected.hex()}")


def _vector(v: Any, name: str, n: int | None) -> list[float]:
    if not isinstance(v, list) or not all(isinstance(x, float) for x in v):
        raise WireError(SHAPE, f"{name} must be an array of float64")
    if n is not None and len(v) != n:
        raise WireError(LENGTH, f"{name} has {len(v)} entries, expected {n}")
    return v


def _finite_nonneg(values: Sequence[float], name: str) -> None:
    if not all(math.isfinite(x) for x in values):
        raise WireError(NONFINITE, f"{name} is not finite")
    if any(x < 0 for x in values):
        raise WireError(NEGATIVE, f"{name} is negative")


def _expected_id(design_id: str | None) -> bytes | None:
    return None if design_id is None else design_id_bytes(design_id)


def _bounded_floats(values: list[Any]) -> bool:
    """Every entry a float in ``[0, MAX_MAGNITUDE]`` (NaN fails). A loop, not ``all()`` of a generator,
    which costs three times as much for the one or two entries of a sample."""
    for v in values:  # noqa: SIM110 (the generator is what this avoids)
        if not (type(v) is float and 0.0 <= v <= MAX_MAGNITUDE):
            return False
    return True


def _plainly_valid_sample(f: list[Any], expected: bytes | None, n: int, m: int | None = None) -> bool:
    """All of :func:`decode_sample`'s checks at once, for the usual case of a valid sample.

    ``True`` implies that every check below it passes (exact types, as msgpack returns them);
    ``False`` only sends the sample through the checks one by one, which name the problem. One
    expression instead of a dozen calls: this runs for every sample an observer receives.
    """
    _, design, session, seq, t, y, reason, output, u, mac = f
    return (
        type(design) is bytes
        and (design == expected if expected is not None else len(design) == _DESIGN_ID_BYTES)
        and type(session) is int
        and 0 <= session <= _SESSION_MAX
        and type(seq) is int
        and 0 <= seq <= SEQ_MAX
        and type(t) is float
        and 0.0 <= t < math.inf  # NaN fails every comparison
        and type(y) is list
        and len(y) == n
        and _bounded_floats(y)
        and type(reason) is int
        and reason in REASON_NAMES
        and type(output) is int
        and -1 <= output < n
        and type(u) is list  # empty (the scenario's input), or m entries (any count <= 15 if m is None)
        and (not u or (len(u) == m if m is not None else len(u) <= FIXARRAY_MAX))
        and _bounded_floats(u)
        and type(mac) is bytes
        and len(mac) in MAC_LENGTHS
    )


def decode_sample(
    data: bytes | bytearray | memoryview, *, design_id: str, n_outputs: int, n_inputs: int | None = None
) -> WireSample:
    """Decode and validate one output sample for the design ``design_id`` with ``n_outputs`` outputs.

    ``u`` must be empty (the scenario's input) or have ``n_inputs`` entries (``None``: any number
    up to :data:`FIXARRAY_MAX`); the decoded :attr:`Event.u <etpo.shared.event_law.Event.u>` is
    ``None`` for an empty one.

    Raises
    ------
    WireError
        With ``reason`` one of :data:`WIRE_REASONS`, checked in that order.
    """
    f = _unpack(data, max_sample_size(n_outputs, n_inputs), len(SAMPLE_FIELDS), "sample")
    expected = _expected_id(design_id)
    if _plainly_valid_sample(f, expected, n_outputs, n_inputs):
        return WireSample(f[2], Event(f[3], f[4], np.array(f[5], dtype=float), f[6], f[7], _held_input(f[8])))
    return _checked_sample(f, expected, n_outputs, n_inputs)


def _held_input(u: list[float]) -> np.ndarray | None:
    return np.array(u, dtype=float) if u else None


def _checked_sample(f: list[Any], expected: bytes | None, n_outputs: int, n_inputs: int | None) -> WireSample:
    # Something is off: the checks one by one, to name the first problem.
    _check_design(f[1], expected)
    session = _int_field(f[2], "session", 0, _SESSION_MAX)
    seq = _int_field(f[3], "seq", 0, SEQ_MAX)
    t = _float_field(f[4], "t")
    y = _vector(f[5], "y", n_outputs)
    reason = _int_field(f[6], "reason", -(2**31), 2**31)
    output = _int_field(f[7], "output", -(2**31), 2**31)
    u = _vector(f[8], "u", None)
    _check_mac(f[9])
    if u and (len(u) > FIXARRAY_MAX if n_inputs is None else len(u) != n_inputs):
        want = f"0 or {n_inputs}" if n_inputs is not None else f"at most {FIXARRAY_MAX}"
        raise WireError(LENGTH, f"u has {len(u)} entries, expected {want}")
    _finite_nonneg([t], "t")
    _finite_nonneg(y, "y")
    _finite_nonneg(u, "u")
    if any(v > MAX_MAGNITUDE for v in (*y, *u)):
        raise WireError(RANGE, f"y or u above {MAX_MAGNITUDE:g}")
    if reason not in REASON_NAMES:
        raise WireError(TRIGGER, f"unknown trigger reason {reason}")
    if not -1 <= output < n_outputs:
        raise WireError(TRIGGER, f"output index {output} outside [-1, {n_outputs})")
    return WireSample(session, Event(seq, t, np.array(y, dtype=float), reason, output, _held_input(u)))


def decode_sensor_status(data: bytes | bytearray | memoryview, *, design_id: str | None = None) -> SensorStatus:
    """Decode and validate a sensor status message (``design_id=None`` accepts any design)."""
    f = _unpack(data, _OVERHEAD, _STATUS_LEN, "sensor status")
    _check_design(f[1], _expected_id(design_id))
    session = _int_field(f[2], "session", 0, _SESSION_MAX)
    state = _int_field(f[3], "state", 0, max(SensorState))
    last_seq = _int_field(f[4], "last_seq", -1, SEQ_MAX)
    t, horizon, speed, wall0 = (
        _float_field(f[i], name) for i, name in ((5, "t"), (6, "horizon"), (7, "speed"), (8, "wall0"))
    )
    if not isinstance(f[9], bool):
        raise WireError(SHAPE, f"certified must be a boolean, got {f[9]!r}")
    _check_mac(f[10])
    _finite_nonneg([t, horizon, speed, wall0], "sensor status times")
    return SensorStatus(session, SensorState(state), last_seq, t, horizon, speed, wall0, f[9])


def decode_estimate(
    data: bytes | bytearray | memoryview, *, design_id: str | None = None, n_states: int | None = None
) -> EstimateMessage:
    """Decode and validate an estimate (``None`` for ``design_id``/``n_states`` accepts any)."""
    limit = 1 << 24 if n_states is None else _OVERHEAD + 3 * (_FLOAT_BYTES * n_states + 5)
    f = _unpack(data, limit, len(ESTIMATE_FIELDS), "estimate")
    _check_design(f[1], _expected_id(design_id))
    session = _int_field(f[2], "session", 0, _SESSION_MAX)
    seq = _int_field(f[3], "seq", -1, SEQ_MAX)
    t = _float_field(f[4], "t")
    status = _int_field(f[5], "status", 0, max(EstimateStatus))
    auth = _int_field(f[6], "authenticated", 0, 1)
    upper = _vector(f[7], "upper", n_states)
    lower = _vector(f[8], "lower", len(upper))
    mid = _vector(f[9], "midpoint", len(upper))
    _finite_nonneg([t], "t")
    # Bounds are finite but not checked for sign: round-off may leave a lower bound at -1e-17.
    if not all(math.isfinite(x) for x in (*upper, *lower, *mid)):
        raise WireError(NONFINITE, "estimate vector is not finite")
    return EstimateMessage(
        session, seq, t, EstimateStatus(status), np.array(upper), np.array(lower), np.array(mid), bool(auth)
    )


# --- the batch codec, built from the field tables --------------------------------------------------

#: msgpack markers of the canonical encoding (msgpack-python, ``use_bin_type=True``).
_FIXARRAY, _BIN8, _FLOAT64 = 0x90, 0xC4, 0xCB
#: Marker of an unsigned integer by the bytes after it (0: a positive fixint, no marker).
_UINT_MARKERS = {1: 0xCC, 2: 0xCD, 4: 0xCE, 8: 0xCF}
#: Vectors and arrays up to this length have msgpack's one-byte fixarray header.
FIXARRAY_MAX = 15
#: The batch codec writes and reads sessions in their 4-byte form (msgpack's for ``>= 2**16``).
_SESSION_BYTES = 4


def _uint_bytes(v: int) -> int:
    """Bytes after the marker of ``0 <= v < 2**64`` in msgpack's smallest form (0: a fixint)."""
    return 0 if v < 0x80 else next(k for k in (1, 2, 4, 8) if v < 1 << (8 * k))


def canonical_dtype(
    fields: tuple[tuple[str, str], ...],
    length: int,
    uint_bytes: dict[str, int],
    lengths: dict[str, int] | None = None,
) -> tuple[np.dtype, dict[str, int]]:
    """The byte layout of a message of ``fields`` as msgpack writes it, as a numpy structured dtype.

    ``length`` is the length of every ``floats`` field not named in ``lengths`` (which may also
    give 0: an empty array, its header alone; for a ``mac`` field it gives 0, the
    default, as the encoders write it, or :data:`MAC_BYTES`, signed); ``uint_bytes`` the bytes after the marker
    of each ``uint`` field. Returns the dtype and the constant bytes it must hold (markers and
    headers, by field name): the layout declared once in :data:`SAMPLE_FIELDS` /
    :data:`ESTIMATE_FIELDS`, read by :class:`SampleBatchDecoder` and written by
    :class:`EstimateBatchEncoder`.
    """
    sizes = lengths or {}
    if not 1 <= length <= FIXARRAY_MAX or not all(0 <= v <= FIXARRAY_MAX for k, v in sizes.items() if k != "mac"):
        raise ValueError(f"the canonical layout has vectors of 1..{FIXARRAY_MAX} entries, got {length}, {sizes}")
    parts: list[Any] = [("array", "u1")]
    const = {"array": _FIXARRAY | len(fields)}
    for name, form in fields:
        if form == "fixint":
            parts.append((name, "u1"))
        elif form == "bin8":
            parts += [(f"{name}_marker", "u1"), (f"{name}_len", "u1"), (name, "u1", (_DESIGN_ID_BYTES,))]
            const[f"{name}_marker"], const[f"{name}_len"] = _BIN8, _DESIGN_ID_BYTES
        elif form == "uint":
            k = uint_bytes[name]
            if k:
                parts += [(f"{name}_marker", "u1"), (name, f">u{k}")]
                const[f"{name}_marker"] = _UINT_MARKERS[k]
            else:
                parts.append((name, "u1"))
        elif form == "float64":
            parts += [(f"{name}_marker", "u1"), (name, ">f8")]
            const[f"{name}_marker"] = _FLOAT64
        elif form == "mac":
            k = sizes.get(name, 0)
            if k not in MAC_LENGTHS:
                raise ValueError(f"a mac has {MAC_LENGTHS} bytes, got {k}")
            parts += [(f"{name}_marker", "u1"), (f"{name}_len", "u1")]
            if k:
                parts.append((name, "u1", (k,)))
            const[f"{name}_marker"], const[f"{name}_len"] = _BIN8, k
        elif form == "floats":
            k = sizes.get(name, length)
            parts.append((f"{name}_head", "u1"))
            if k:
                parts.append((name, [("marker", "u1"), ("value", ">f8")], (k,)))
            const[f"{name}_head"] = _FIXARRAY | k
        else:
            raise ValueError(f"unknown field form {form!r}")
    return np.dtype(parts), const


@dataclass
class DecodedBatch:
    """Fields of a batch of sample payloads; ``ok[i]`` says whether payload ``i`` was decoded here.

    ``u`` has the design's ``m`` columns; ``u_given[i]`` is false for a sample whose ``u`` was
    empty (the scenario's input; its row of ``u`` is zeros).
    """

    ok: np.ndarray
    session: np.ndarray
    seq: np.ndarray
    t: np.ndarray
    y: np.ndarray
    reason: np.ndarray
    output: np.ndarray
    u: np.ndarray
    u_given: np.ndarray


#: Trigger reasons are the codes 0 .. _MAX_REASON, so a valid reason is one comparison.
_MAX_REASON = max(REASON_NAMES)
if sorted(REASON_NAMES) != list(range(_MAX_REASON + 1)):
    raise RuntimeError("trigger reason codes are no longer 0..N: SampleBatchDecoder's check must change")


class SampleBatchDecoder:
    """Decode many sample payloads of one design at once (the canonical layout; sessions >= 2**16).

    A payload is decoded here only if :func:`decode_sample` accepts it with the same values;
    anything else has ``ok`` false and is left to :func:`decode_sample`, which names the problem.

    Parameters
    ----------
    design_id : str
    n_outputs : int
        ``r``, at most :data:`FIXARRAY_MAX`.
    n_inputs : int, optional
        ``m``: samples carry an empty ``u`` or ``m`` entries (``None``: the batch path takes only
        empty ones, and :meth:`decode_one` any count up to :data:`FIXARRAY_MAX`, as
        :func:`decode_sample` does).
    """

    def __init__(self, design_id: str, n_outputs: int, n_inputs: int | None = None) -> None:
        self._expected = design_id_bytes(design_id)
        self.design = np.frombuffer(self._expected, dtype=np.uint8)
        self.r = int(n_outputs)
        self.m = n_inputs
        self._limit = max_sample_size(self.r, n_inputs)
        #: (dtype, constant bytes, u entries) by payload length; one per form of the sequence number
        #: and length of u (two of them can have the same size: each is tried).
        self._layouts: dict[int, list[tuple[np.dtype, dict[str, int], int]]] = {}
        for mu in sorted({0, n_inputs or 0}):
            for k in (0, 1, 2, 4, 8):
                for mac in MAC_LENGTHS:
                    uints = {"session": _SESSION_BYTES, "seq": k}
                    dt, const = canonical_dtype(SAMPLE_FIELDS, self.r, uints, {"u": mu, "mac": mac})
                    self._layouts.setdefault(dt.itemsize, []).append((dt, const, mu))

    def decode_one(self, data: bytes) -> list[Any] | None:
        """A batch of one, without numpy (the latency case: any valid sample, not only the canonical
        layout): the fields in :data:`SAMPLE_FIELDS` order (``y`` a list of floats) when one
        expression shows the sample valid -- only what :func:`decode_sample` accepts, with its
        values; ``None`` otherwise (:func:`decode_sample` then decides, and names the problem)."""
        if len(data) > self._limit:
            return None
        try:
            # unpackb's own limits are len(data), at most this design's (decode_sample's _unpack).
            f = msgpack.unpackb(data)
        except (ValueError, msgpack.UnpackException):
            return None
        if (
            type(f) is list
            and len(f) == _SAMPLE_LEN
            and type(f[0]) is int
            and f[0] == PROTOCOL_VERSION
            and _plainly_valid_sample(f, self._expected, self.r, self.m)
        ):
            return f
        return None

    def decode(self, payloads: Sequence[bytes]) -> DecodedBatch:
        m, r, mu = len(payloads), self.r, self.m or 0
        out = DecodedBatch(
            np.zeros(m, bool), np.zeros(m, np.int64), np.zeros(m, np.int64), np.zeros(m),
            np.zeros((m, r)), np.zeros(m, np.int64), np.zeros(m, np.int64), np.zeros((m, mu)), np.zeros(m, bool),
        )  # fmt: skip
        groups: dict[int, list[int]] = {}
        for i, p in enumerate(payloads):
            if len(p) in self._layouts:
                groups.setdefault(len(p), []).append(i)
        for length, idx in groups.items():
            blob = b"".join(payloads[i] for i in idx)
            for dt, const, size_u in self._layouts[length]:
                self._decode_layout(out, np.asarray(idx), np.frombuffer(blob, dtype=dt), const, size_u)
        return out

    def _decode_layout(
        self, out: DecodedBatch, ii: np.ndarray, a: np.ndarray, const: dict[str, int], size_u: int
    ) -> None:
        """Decode the rows ``ii`` as one layout; rows another layout already decoded stay."""
        r = self.r
        ok = a["version"] == PROTOCOL_VERSION
        for name, value in const.items():
            ok &= a[name] == value
        ok &= np.all(a["design"] == self.design, axis=1)
        ok &= np.all(a["y"]["marker"] == _FLOAT64, axis=1)
        seq = a["seq"].astype(np.uint64)
        ok &= seq < 0x80 if "seq_marker" not in const else seq <= SEQ_MAX
        t = a["t"].astype(float)
        y = a["y"]["value"].astype(float)
        # NaN fails every comparison; t needs no upper bound, as in decode_sample.
        ok &= (t >= 0) & (t < math.inf) & np.all((y >= 0) & (y <= MAX_MAGNITUDE), axis=1)
        reason = a["reason"].astype(np.int64)
        ok &= reason <= _MAX_REASON
        output = a["output"].astype(np.int64)
        output = np.where(output == 0xFF, -1, output)  # the negative fixint -1
        ok &= output < r
        if size_u:
            u = a["u"]["value"].astype(float)
            ok &= np.all(a["u"]["marker"] == _FLOAT64, axis=1) & np.all((u >= 0) & (u <= MAX_MAGNITUDE), axis=1)
        ok &= ~out.ok[ii]
        rows = ii[ok]
        out.ok[rows] = True
        out.session[rows] = a["session"][ok]
        out.seq[rows] = seq.astype(np.int64)[ok]
        out.t[rows] = t[ok]
        out.y[rows] = y[ok]
        out.reason[rows] = reason[ok]
        out.output[rows] = output[ok]
        if size_u:
            out.u[rows] = u[ok]
            out.u_given[rows] = True


class EstimateBatchEncoder:
    """Estimate messages of many samples at once, byte-identical to :func:`encode_estimate`.

    Parameters
    ----------
    design_id : str
    n_states : int
        ``n``, at most :data:`FIXARRAY_MAX`.
    """

    def __init__(self, design_id: str, n_states: int) -> None:
        self._design = design_id_bytes(design_id)
        self.design = np.frombuffer(self._design, dtype=np.uint8)
        self.n = int(n_states)
        self._layouts = {
            k: canonical_dtype(ESTIMATE_FIELDS, self.n, {"session": _SESSION_BYTES, "seq": k}) for k in (0, 1, 2, 4, 8)
        }

    @staticmethod
    def takes_session(session: int) -> bool:
        """``session`` is written in the 4-byte form this encoder uses (msgpack's for it)."""
        return 0x10000 <= session <= _SESSION_MAX

    def encode_one(
        self, session: int, seq: int, t: float, status: int, bracket: list[float], authenticated: bool = False
    ) -> bytes:
        """A batch of one, without numpy (any session, any ``seq``): the estimate of ``bracket``
        (``[upper; lower]``, ``2 n`` floats) as :func:`encode_estimate` writes it."""
        n = self.n
        upper, lower = bracket[:n], bracket[n:]
        mid = []  # a plain loop: for n floats it costs half of list(map(...)) (a lone sample's path)
        for a, b in zip(upper, lower, strict=False):  # as map() did: the shorter sets the length
            mid.append(0.5 * (a + b))
        return _estimate_message(self._design, session, seq, t, int(status), int(authenticated), upper, lower, mid)

    def encode(
        self,
        session: np.ndarray,
        seq: np.ndarray,
        t: np.ndarray,
        status: np.ndarray,
        upper: np.ndarray,
        lower: np.ndarray,
        authenticated: np.ndarray | bool = False,
    ) -> list[bytes]:
        """One message per row (every ``session`` one that :meth:`takes_session`; ``authenticated``
        per row or for all)."""
        mid = 0.5 * (upper + lower)
        out: list[bytes] = [b""] * len(seq)
        if not len(seq):
            return out
        forms = [_uint_bytes(v) for v in (int(seq.min()), int(seq.max()))]
        groups: dict[int, np.ndarray | None]
        if forms[0] == forms[1]:  # the form grows with seq: one form for the whole batch
            groups = {forms[0]: None}
        else:
            each = np.array([_uint_bytes(int(v)) for v in seq])
            groups = {int(k): np.flatnonzero(each == k) for k in np.unique(each)}
        for k, idx in groups.items():
            rows = slice(None) if idx is None else idx
            dt, const = self._layouts[k]
            a = np.zeros(len(seq) if idx is None else len(idx), dtype=dt)
            for name, value in const.items():
                a[name] = value
            a["version"] = PROTOCOL_VERSION
            a["design"] = self.design
            a["session"], a["seq"], a["t"], a["status"] = session[rows], seq[rows], t[rows], status[rows]
            a["auth"] = authenticated if np.ndim(authenticated) == 0 else np.asarray(authenticated)[rows]
            for name, v in (("upper", upper), ("lower", lower), ("midpoint", mid)):
                a[name]["marker"] = _FLOAT64
                a[name]["value"] = v[rows]
            blob, size = a.tobytes(), dt.itemsize
            targets = range(len(a)) if idx is None else idx.tolist()
            for j, i in enumerate(targets):
                out[i] = blob[j * size : (j + 1) * size]
        return out
