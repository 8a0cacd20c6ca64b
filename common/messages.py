"""Wire format between the master and slave processes: one small message type per direction.

The master publishes a :class:`MasterMsg` and the slave a :class:`SlaveMsg` every control tick (up to
10 kHz) over Eclipse Zenoh. Both are frozen, slotted dataclasses that validate every field on
construction, so an invalid message cannot be built, sent or returned by :func:`decode`.

Frame layout
------------
A frame is a msgpack **array** (not a map), floats always packed as float64::

    MasterMsg: [1, schema, sender, epoch, seq, sent_tick, send_time_s, position, velocity, force, flags]
    SlaveMsg:  [2, schema, sender, epoch, seq, sent_tick, send_time_s, position, velocity, force,
                force_limit, mode, flags]

The first element is the type tag (:data:`MASTER_TAG`, :data:`SLAVE_TAG`), the second the schema version
(:data:`SCHEMA_VERSION`). With a key, the frame is ``payload + HMAC-SHA256(key, payload)`` (32 bytes,
:data:`MAC_LEN`); the MAC authenticates but does not prevent replay: receivers must still check that
``(epoch, seq)`` moves forward.

Field rules (``FIELD_BOUNDS`` holds the numeric ranges, all inclusive)
----------------------------------------------------------------------
============  =====  ==========================  ===============================================
field         type   range                       meaning
============  =====  ==========================  ===============================================
schema        int    == SCHEMA_VERSION           wire schema version
sender        str    1..64 chars, ``[!-~]``      sender id, visible ASCII, no spaces
epoch         int    [0, 2**63 - 1]              new each time a process starts (time_ns based)
seq           int    [0, 2**63 - 1]              per-epoch message counter
sent_tick     int    [0, 2**63 - 1]              sender's control tick counter
send_time_s   float  [0, 1e10] s                 sender's monotonic clock at send time
position      float  [-1e4, 1e4] rad or m        joint position (q_m on the master, q_s on the slave)
velocity      float  [-1e5, 1e5] rad/s or m/s    joint velocity
force         float  [-1e6, 1e6] N·m or N        master: external force estimate; slave: contact
                                                 force on the environment
force_limit   float  [0, 1e6] N·m or N           slave only: force limit of the force modes
mode          int    0..3 (:class:`SlaveMode`)   slave only: 0 position, 1 force (+ limit),
                                                 2 force (- limit), 3 safe hold
flags         int    [0, 2**16 - 1]              bit field: bit0 estop, bit1 safe_state (others
                                                 reserved, transmitted unchanged)
============  =====  ==========================  ===============================================

Type rules: ``bool`` is never accepted as an int or a float. An int where a float is expected is
accepted and converted to float (exactly, since the bounds are far below 2**53); float32-packed floats
are accepted too. Float fields must be finite. Int fields accept int subclasses (e.g. :class:`SlaveMode`)
and store a plain int; numpy integers must be converted with ``int()`` by the caller (numpy floats are
float subclasses and are accepted). The sender must be an exact ``str``.

Decoding
--------
:func:`decode` runs these checks in order and raises :class:`DecodeError` with the first failing reason
(:data:`REASONS` lists all codes): arguments (``bad_argument``), frame type (``not_bytes``), length
(``too_long`` above :data:`MAX_FRAME_LEN` bytes including the MAC, checked before anything is parsed;
``too_short`` when the payload is shorter than :data:`MIN_PAYLOAD_LEN` bytes or, with a key, the frame is
shorter than ``MIN_PAYLOAD_LEN + MAC_LEN``), MAC (``bad_signature``, checked with :func:`hmac.compare_digest`
before the payload is unpacked), msgpack parse with small length limits (``malformed``: invalid or truncated msgpack,
trailing bytes, bad UTF-8, a limit exceeded, or the top level not an array), type tag
(``field_count`` for an empty array, ``wrong_type_tag``, then ``unexpected_type`` against
``expected_type``), schema (``field_count`` if missing, ``schema_version``), element count
(``field_count``), then the fields in frame order (``field_type``, ``non_finite``, ``out_of_range``,
``bad_sender``). :func:`try_decode` returns ``(msg, None)`` or ``(None, reason)`` and never raises an
``Exception`` (``KeyboardInterrupt``/``SystemExit`` still propagate).

Usage::

    msg = MasterMsg(sender="master", epoch=EPOCH, seq=n, sent_tick=tick, send_time_s=time.monotonic(),
                    position=q_m, velocity=dq_m, force=f_m)          # keyword-only
    frame = encode(msg, key)                  # key: None, or bytes of >= MIN_KEY_LEN (32 recommended)
    reply, reason = try_decode(frame_in, SlaveMsg, key)
    if reply is None:
        rejects.add(reason)                   # a RejectCounter

Fuzzing and benchmark helpers (generators, an independent validity oracle, a codec timer) live in
:mod:`common.messages_fuzz` (``python -m common.messages_fuzz``); nothing here depends on them.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import hmac
from types import MappingProxyType
from typing import Any, Union

import msgpack

__all__ = [
    "SCHEMA_VERSION", "MASTER_TAG", "SLAVE_TAG", "MAX_FRAME_LEN", "MIN_PAYLOAD_LEN", "MAC_LEN",
    "MAX_SENDER_LEN", "MIN_KEY_LEN", "FLAG_ESTOP", "FLAG_SAFE_STATE", "FIELD_BOUNDS", "REASONS",
    "SlaveMode", "MasterMsg", "SlaveMsg", "Message", "MessageError", "DecodeError",
    "encode", "decode", "try_decode", "RejectCounter",
]

SCHEMA_VERSION = 1
"""Wire schema version; bump on any change of the frame layout or field meaning."""

MASTER_TAG = 1
"""Type tag of a :class:`MasterMsg` frame (first array element)."""
SLAVE_TAG = 2
"""Type tag of a :class:`SlaveMsg` frame (first array element)."""

MAX_FRAME_LEN = 512
"""Longest accepted frame in bytes, MAC included; longer frames are rejected before parsing."""
MIN_PAYLOAD_LEN = 13
"""Shortest payload in bytes that can hold a valid message (a MasterMsg with one-char sender and every
number packed as a positive fixint); shorter payloads are rejected as ``too_short``."""
MAC_LEN = 32
"""Length in bytes of the HMAC-SHA256 trailer of a signed frame."""
MAX_SENDER_LEN = 64
"""Longest sender id in characters."""
MIN_KEY_LEN = 16
"""Shortest accepted HMAC key in bytes (32 random bytes recommended). Note that HMAC pads short keys with
zero bytes, so two keys that differ only by trailing zeros authenticate each other: use fixed-length
random keys."""

FLAG_ESTOP = 1 << 0
"""``flags`` bit 0: emergency stop asserted by the sender."""
FLAG_SAFE_STATE = 1 << 1
"""``flags`` bit 1: the sender is in its safe state."""

_U63 = 2**63 - 1

FIELD_BOUNDS: MappingProxyType[str, tuple[Any, Any]] = MappingProxyType({
    "epoch": (0, _U63),
    "seq": (0, _U63),
    "sent_tick": (0, _U63),
    "send_time_s": (0.0, 1e10),        # s
    "position": (-1e4, 1e4),           # rad or m
    "velocity": (-1e5, 1e5),           # rad/s or m/s
    "force": (-1e6, 1e6),              # N·m or N
    "force_limit": (0.0, 1e6),         # N·m or N
    "mode": (0, 3),
    "flags": (0, 2**16 - 1),
})
"""Inclusive ``(min, max)`` of every numeric field, in SI units (see the module docstring)."""

_UNITS = {"send_time_s": "s", "position": "rad or m", "velocity": "rad/s or m/s",
          "force": "N·m or N", "force_limit": "N·m or N"}

REASONS: MappingProxyType[str, str] = MappingProxyType({
    "bad_argument": "expected_type or key passed to decode is invalid (not a message class; key not bytes "
                    "or shorter than MIN_KEY_LEN): a caller bug, not a bad frame",
    "not_bytes": "the frame is not bytes, bytearray or memoryview",
    "too_long": f"the frame is longer than {MAX_FRAME_LEN} bytes",
    "too_short": "the frame is too short to hold a valid message (and MAC)",
    "bad_signature": "the HMAC-SHA256 trailer does not match the key",
    "malformed": "not a single valid msgpack array (bad or truncated msgpack, trailing bytes, "
                 "invalid UTF-8, a length limit exceeded, or a non-array top level)",
    "wrong_type_tag": "the type tag is not MASTER_TAG or SLAVE_TAG (or not an int)",
    "unexpected_type": "a valid type tag, but not the expected message type",
    "schema_version": "the schema version is not SCHEMA_VERSION (or not an int)",
    "field_count": "the array has the wrong number of elements for its type",
    "field_type": "a field has the wrong type (e.g. bool, str, container or float for an int)",
    "non_finite": "a float field is NaN or infinite",
    "out_of_range": "a numeric field is outside its FIELD_BOUNDS range",
    "bad_sender": "the sender is empty, too long, or not visible ASCII",
})
"""Every rejection reason code and its meaning. The set is part of the interface."""


class MessageError(ValueError):
    """A message field is invalid. ``reason`` is one of :data:`REASONS`; the message names the field."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class DecodeError(MessageError):
    """A frame was rejected by :func:`decode`. ``reason`` is one of :data:`REASONS`."""


class SlaveMode(enum.IntEnum):
    """Control mode reported by the slave in :attr:`SlaveMsg.mode`."""

    POSITION = 0
    """position control (tracking the master)"""
    FORCE_POS = 1
    """force control against the + force limit"""
    FORCE_NEG = 2
    """force control against the - force limit"""
    SAFE_HOLD = 3
    """safe hold"""


# ----------------------------------------------------------------------------------------- validation

_SCHEMA, _SENDER, _INT, _FLOAT = range(4)
_HEADER = ("schema", "sender", "epoch", "seq", "sent_tick", "send_time_s")
_KINDS = {"schema": _SCHEMA, "sender": _SENDER, "epoch": _INT, "seq": _INT, "sent_tick": _INT,
          "send_time_s": _FLOAT, "position": _FLOAT, "velocity": _FLOAT, "force": _FLOAT,
          "force_limit": _FLOAT, "mode": _INT, "flags": _INT}


def _spec(cls_name: str, names: tuple[str, ...]) -> tuple[tuple[str, int, Any, Any], ...]:
    rows = []
    for n in names:
        lo, hi = FIELD_BOUNDS.get(n, (None, None))
        rows.append((f"{cls_name}.{n}", _KINDS[n], lo, hi))
    return tuple(rows)


def _err(reason: str, where: str, what: str, value: Any) -> MessageError:
    text = repr(value)
    if len(text) > 80:
        text = text[:77] + "..."
    return MessageError(reason, f"{where}: {what}, got {text}")


def _range_text(where: str, lo: Any, hi: Any) -> str:
    unit = _UNITS.get(where.rpartition(".")[2])
    return f"must be in [{lo}, {hi}]" + (f" {unit}" if unit else "")


def _check(spec: tuple, out: list) -> list:
    """Validate the list ``out`` (values in frame order) against ``spec`` and return it, converted in place:
    ints become floats where a float is expected, int subclasses become int. Raise :class:`MessageError`."""
    i = 0
    for where, kind, lo, hi in spec:
        v = out[i]
        t = type(v)
        if kind == _FLOAT:
            if t is not float:
                if t is bool:
                    raise _err("field_type", where, "expected a float", v)
                if isinstance(v, int):
                    if not lo <= v <= hi:    # exact int/float comparison; avoids OverflowError below
                        raise _err("out_of_range", where, _range_text(where, lo, hi), v)
                    v = float(v)
                elif isinstance(v, float):
                    v = float(v)
                else:
                    raise _err("field_type", where, "expected a float", v)
                out[i] = v
            if v - v != 0.0:                 # NaN or ±inf
                raise _err("non_finite", where, "must be finite", v)
            if not lo <= v <= hi:
                raise _err("out_of_range", where, _range_text(where, lo, hi), v)
        elif kind == _INT:
            if t is not int:
                if t is bool or not isinstance(v, int):
                    raise _err("field_type", where, "expected an int", v)
                v = out[i] = int(v)
            if not lo <= v <= hi:
                raise _err("out_of_range", where, _range_text(where, lo, hi), v)
        elif kind == _SENDER:
            if t is not str:
                raise _err("field_type", where, "expected a str", v)
            if not (0 < len(v) <= MAX_SENDER_LEN and v.isascii() and v.isprintable() and " " not in v):
                raise _err("bad_sender", where,
                           f"must be 1..{MAX_SENDER_LEN} visible ASCII characters without spaces", v)
        else:  # _SCHEMA
            if t is not int or v != SCHEMA_VERSION:
                raise _err("schema_version", where, f"must be the int {SCHEMA_VERSION}", v)
        i += 1
    return out


def _init_check(self: Any, spec: tuple, names: tuple[str, ...]) -> None:
    """``__post_init__`` body: validate the fields in place (frozen-safe)."""
    vals = _check(spec, [getattr(self, n) for n in names])
    for n, v in zip(names, vals):
        object.__setattr__(self, n, v)


# ------------------------------------------------------------------------------------------- messages

@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class MasterMsg:
    """Master -> slave, once per master tick. Keyword-only; validated on construction
    (raises :class:`MessageError`)."""

    sender: str
    """sender id, 1..64 visible ASCII characters, e.g. ``"master"``"""
    epoch: int
    """process incarnation, [0, 2**63 - 1]; new each time the sender starts"""
    seq: int
    """message sequence number within the epoch, [0, 2**63 - 1]"""
    sent_tick: int
    """sender's control tick counter, [0, 2**63 - 1]"""
    send_time_s: float
    """sender's monotonic clock at send time, s, [0, 1e10]"""
    position: float
    """master position q_m, rad or m, [-1e4, 1e4]"""
    velocity: float
    """master velocity, rad/s or m/s, [-1e5, 1e5]"""
    force: float
    """master external force estimate, N·m or N, [-1e6, 1e6]"""
    flags: int = 0
    """bit field, [0, 2**16 - 1]: :data:`FLAG_ESTOP`, :data:`FLAG_SAFE_STATE`"""
    schema: int = SCHEMA_VERSION
    """wire schema version; must equal :data:`SCHEMA_VERSION`"""

    def __post_init__(self) -> None:
        _init_check(self, _MASTER_SPEC, _MASTER_NAMES)

    @property
    def estop(self) -> bool:
        """True when the estop bit is set."""
        return bool(self.flags & FLAG_ESTOP)

    @property
    def safe_state(self) -> bool:
        """True when the safe_state bit is set."""
        return bool(self.flags & FLAG_SAFE_STATE)


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class SlaveMsg:
    """Slave -> master, once per slave tick. Keyword-only; validated on construction
    (raises :class:`MessageError`)."""

    sender: str
    """sender id, 1..64 visible ASCII characters, e.g. ``"slave-1"``"""
    epoch: int
    """process incarnation, [0, 2**63 - 1]; new each time the sender starts"""
    seq: int
    """message sequence number within the epoch, [0, 2**63 - 1]"""
    sent_tick: int
    """sender's control tick counter, [0, 2**63 - 1]"""
    send_time_s: float
    """sender's monotonic clock at send time, s, [0, 1e10]"""
    position: float
    """slave position q_s, rad or m, [-1e4, 1e4]"""
    velocity: float
    """slave velocity, rad/s or m/s, [-1e5, 1e5]"""
    force: float
    """slave contact force on the environment, N·m or N, [-1e6, 1e6]"""
    force_limit: float
    """force limit used by the force modes, N·m or N, [0, 1e6]"""
    mode: int
    """control mode, 0..3, see :class:`SlaveMode`"""
    flags: int = 0
    """bit field, [0, 2**16 - 1]: :data:`FLAG_ESTOP`, :data:`FLAG_SAFE_STATE`"""
    schema: int = SCHEMA_VERSION
    """wire schema version; must equal :data:`SCHEMA_VERSION`"""

    def __post_init__(self) -> None:
        _init_check(self, _SLAVE_SPEC, _SLAVE_NAMES)

    @property
    def estop(self) -> bool:
        """True when the estop bit is set."""
        return bool(self.flags & FLAG_ESTOP)

    @property
    def safe_state(self) -> bool:
        """True when the safe_state bit is set."""
        return bool(self.flags & FLAG_SAFE_STATE)


Message = Union[MasterMsg, SlaveMsg]

# Field names in frame order (after the type tag).
_MASTER_NAMES = _HEADER + ("position", "velocity", "force", "flags")
_SLAVE_NAMES = _HEADER + ("position", "velocity", "force", "force_limit", "mode", "flags")
_MASTER_SPEC = _spec("MasterMsg", _MASTER_NAMES)
_SLAVE_SPEC = _spec("SlaveMsg", _SLAVE_NAMES)
assert set(_MASTER_NAMES) == {f.name for f in dataclasses.fields(MasterMsg)}
assert set(_SLAVE_NAMES) == {f.name for f in dataclasses.fields(SlaveMsg)}

# Slot setters, used by the decoder to fill a message whose fields it has already validated (bypassing the
# frozen __setattr__ and a second validation in __post_init__). Straight-line code: ~2x faster than a loop.
_new = object.__new__
(_m_schema, _m_sender, _m_epoch, _m_seq, _m_tick, _m_time, _m_pos, _m_vel, _m_force,
 _m_flags) = (MasterMsg.__dict__[n].__set__ for n in _MASTER_NAMES)
(_s_schema, _s_sender, _s_epoch, _s_seq, _s_tick, _s_time, _s_pos, _s_vel, _s_force, _s_limit, _s_mode,
 _s_flags) = (SlaveMsg.__dict__[n].__set__ for n in _SLAVE_NAMES)


def _build_master(v: list) -> MasterMsg:
    """A MasterMsg from validated values in frame order (index 0 = schema)."""
    m = _new(MasterMsg)
    _m_schema(m, v[0]); _m_sender(m, v[1]); _m_epoch(m, v[2]); _m_seq(m, v[3]); _m_tick(m, v[4])
    _m_time(m, v[5]); _m_pos(m, v[6]); _m_vel(m, v[7]); _m_force(m, v[8]); _m_flags(m, v[9])
    return m


def _build_slave(v: list) -> SlaveMsg:
    """A SlaveMsg from validated values in frame order (index 0 = schema)."""
    m = _new(SlaveMsg)
    _s_schema(m, v[0]); _s_sender(m, v[1]); _s_epoch(m, v[2]); _s_seq(m, v[3]); _s_tick(m, v[4])
    _s_time(m, v[5]); _s_pos(m, v[6]); _s_vel(m, v[7]); _s_force(m, v[8]); _s_limit(m, v[9])
    _s_mode(m, v[10]); _s_flags(m, v[11])
    return m


# Decoder table: tag -> (class, array length including the tag, spec of elements 1.., builder).
_BY_TAG = {
    MASTER_TAG: (MasterMsg, 1 + len(_MASTER_NAMES), _MASTER_SPEC, _build_master),
    SLAVE_TAG: (SlaveMsg, 1 + len(_SLAVE_NAMES), _SLAVE_SPEC, _build_slave),
}
_TAG_OF = {MasterMsg: MASTER_TAG, SlaveMsg: SLAVE_TAG}

# ------------------------------------------------------------------------------------------- encoding

_packb = msgpack.packb

# Keyed HMAC-SHA256 objects, one per key seen: copying a keyed object is ~1.5x faster than hmac.digest(),
# which re-derives the key pads every call. Bounded; cleared when full. Holds key material in memory
# for the life of the process (as any caller holding the key does).
_KEYED: dict[bytes, Any] = {}
_MAX_KEYS = 16


def _mac(key: bytes | bytearray, payload: bytes) -> bytes:
    """HMAC-SHA256(key, payload), 32 bytes."""
    if type(key) is not bytes:
        key = bytes(key)
    base = _KEYED.get(key)
    if base is None:
        if len(_KEYED) >= _MAX_KEYS:
            _KEYED.clear()
        base = _KEYED[key] = hmac.new(key, digestmod=hashlib.sha256)
    h = base.copy()
    h.update(payload)
    return h.digest()


def _check_key(key: Any) -> bool:
    return type(key) in (bytes, bytearray) and len(key) >= MIN_KEY_LEN


def encode(msg: Message, key: bytes | None = None) -> bytes:
    """Encode ``msg`` as a frame (see the module docstring); with ``key`` (bytes, at least
    :data:`MIN_KEY_LEN` long), append HMAC-SHA256(key, payload). Pure: no clock, no visible state (keyed
    HMAC objects are cached). Raises ``TypeError`` for a non-message or a key that is not bytes and
    ``ValueError`` for a short key. The message is trusted to be valid (it validated itself on
    construction)."""
    t = type(msg)
    if t is MasterMsg:
        payload = _packb([MASTER_TAG, msg.schema, msg.sender, msg.epoch, msg.seq, msg.sent_tick,
                          msg.send_time_s, msg.position, msg.velocity, msg.force, msg.flags])
    elif t is SlaveMsg:
        payload = _packb([SLAVE_TAG, msg.schema, msg.sender, msg.epoch, msg.seq, msg.sent_tick,
                          msg.send_time_s, msg.position, msg.velocity, msg.force, msg.force_limit,
                          msg.mode, msg.flags])
    else:
        raise TypeError(f"encode: expected MasterMsg or SlaveMsg, got {t.__name__}")
    if key is None:
        return payload
    if not _check_key(key):
        if type(key) in (bytes, bytearray):
            raise ValueError(f"encode: the key must be at least {MIN_KEY_LEN} bytes, got {len(key)}")
        raise TypeError(f"encode: the key must be bytes, got {type(key).__name__}")
    return payload + _mac(key, payload)


def encode_master_fields(sender: str, epoch: int, seq: int, sent_tick: int, send_time_s: float, position: float,
                         velocity: float, force: float, flags: int = 0, key: bytes | None = None) -> bytes:
    """The frame :func:`encode` makes of ``MasterMsg(...)`` with these fields, without building the message.

    For the sender's own 10 kHz loop, whose fields come from its own state: constructing (and so validating)
    a message costs ~10 us there. The caller guarantees what the constructor would check (finite floats in
    range, ints in range, a valid sender); receivers validate every frame anyway. A test checks that the bytes
    equal ``encode(MasterMsg(...))``.
    """
    payload = _packb([MASTER_TAG, SCHEMA_VERSION, sender, epoch, seq, sent_tick, float(send_time_s),
                      float(position), float(velocity), float(force), flags])
    return payload if key is None else payload + _mac(key, payload)


def encode_slave_fields(sender: str, epoch: int, seq: int, sent_tick: int, send_time_s: float, position: float,
                        velocity: float, force: float, force_limit: float, mode: int, flags: int = 0,
                        key: bytes | None = None) -> bytes:
    """As :func:`encode_master_fields`, for ``SlaveMsg``."""
    payload = _packb([SLAVE_TAG, SCHEMA_VERSION, sender, epoch, seq, sent_tick, float(send_time_s),
                      float(position), float(velocity), float(force), float(force_limit), mode, flags])
    return payload if key is None else payload + _mac(key, payload)


# ------------------------------------------------------------------------------------------- decoding

_unpackb = msgpack.unpackb
# unpackb limits (passed as explicit keywords below, which is faster than **kwargs): max_str_len is above
# MAX_SENDER_LEN so that a long sender is reported as bad_sender; the others are just small.
_MAX_STR, _MAX_BIN, _MAX_ARRAY, _MAX_MAP, _MAX_EXT = 256, 64, 64, 16, 64
_compare = hmac.compare_digest


def decode(frame: Any, expected_type: type | None = None, key: bytes | None = None) -> Message:
    """Decode and validate one frame. ``expected_type`` (``MasterMsg``/``SlaveMsg``) rejects the other
    type as ``unexpected_type``; ``key`` (bytes, >= :data:`MIN_KEY_LEN`) requires and verifies the HMAC trailer.
    Raises :class:`DecodeError` (reason in :data:`REASONS`) and nothing else for any frame."""
    if expected_type is not None and expected_type is not MasterMsg and expected_type is not SlaveMsg:
        raise DecodeError("bad_argument", f"expected_type must be MasterMsg, SlaveMsg or None, "
                                          f"got a {type(expected_type).__name__}")
    if key is not None and not _check_key(key):
        raise DecodeError("bad_argument", f"the key must be bytes of length >= {MIN_KEY_LEN}")
    t = type(frame)
    if t is not bytes:
        if t is bytearray:
            pass
        elif t is memoryview:
            if frame.nbytes > MAX_FRAME_LEN:
                raise DecodeError("too_long", f"frame of {frame.nbytes} bytes exceeds {MAX_FRAME_LEN}")
            frame = frame.tobytes()
        else:
            raise DecodeError("not_bytes", f"frame must be bytes, got {t.__name__}")
    n = len(frame)
    if n > MAX_FRAME_LEN:
        raise DecodeError("too_long", f"frame of {n} bytes exceeds {MAX_FRAME_LEN}")
    if key is not None:
        if n < MIN_PAYLOAD_LEN + MAC_LEN:
            raise DecodeError("too_short", f"signed frame of {n} bytes is shorter than "
                                           f"{MIN_PAYLOAD_LEN + MAC_LEN}")
        payload = frame[:-MAC_LEN]
        if not _compare(_mac(key, payload), frame[-MAC_LEN:]):
            raise DecodeError("bad_signature", "HMAC-SHA256 trailer does not match")
    else:
        if n < MIN_PAYLOAD_LEN:
            raise DecodeError("too_short", f"frame of {n} bytes is shorter than {MIN_PAYLOAD_LEN}")
        payload = frame
    try:
        arr = _unpackb(payload, raw=False, strict_map_key=True, use_list=True, max_str_len=_MAX_STR,
                       max_bin_len=_MAX_BIN, max_array_len=_MAX_ARRAY, max_map_len=_MAX_MAP,
                       max_ext_len=_MAX_EXT)
    except Exception as e:   # msgpack.ExtraData/FormatError/StackError, ValueError, UnicodeDecodeError, ...
        raise DecodeError("malformed", f"not valid msgpack: {type(e).__name__}: {e}") from None
    if type(arr) is not list:
        raise DecodeError("malformed", f"top level must be an array, got {type(arr).__name__}")
    if not arr:
        raise DecodeError("field_count", "empty array")
    tag = arr[0]
    entry = _BY_TAG.get(tag) if type(tag) is int else None
    if entry is None:
        raise DecodeError("wrong_type_tag", f"unknown type tag {tag!r:.40}")
    cls, length, spec, build = entry
    if expected_type is not None and cls is not expected_type:
        raise DecodeError("unexpected_type", f"got {cls.__name__}, expected {expected_type.__name__}")
    if len(arr) < 2:
        raise DecodeError("field_count", f"{cls.__name__}: no schema version")
    schema = arr[1]
    if type(schema) is not int or schema != SCHEMA_VERSION:
        raise DecodeError("schema_version", f"{cls.__name__}: schema {schema!r:.40}, "
                                            f"expected {SCHEMA_VERSION}")
    if len(arr) != length:
        raise DecodeError("field_count", f"{cls.__name__}: {len(arr)} elements, expected {length}")
    try:
        vals = _check(spec, arr[1:])
    except MessageError as e:
        raise DecodeError(e.reason, str(e)) from None
    return build(vals)


def try_decode(frame: Any, expected_type: type | None = None,
               key: bytes | None = None) -> tuple[Message | None, str | None]:
    """Like :func:`decode` but return ``(msg, None)`` or ``(None, reason)``; never raises an
    ``Exception``. An unforeseen internal error is reported as ``malformed``."""
    try:
        return decode(frame, expected_type, key), None
    except DecodeError as e:
        return None, e.reason
    except Exception:   # defensive: decode is meant to raise only DecodeError
        return None, "malformed"


# ------------------------------------------------------------------------------------------- counting

class RejectCounter:
    """Counts rejected frames by reason (single-threaded use). ``add(reason)`` after a failed
    :func:`try_decode`; ``total`` is the sum; ``as_dict()`` maps every reason in :data:`REASONS` (in that
    order, zeros included) to its count."""

    __slots__ = ("_counts", "_total")

    def __init__(self) -> None:
        self._counts = dict.fromkeys(REASONS, 0)
        self._total = 0

    def add(self, reason: str) -> None:
        """Count one rejection; ``reason`` must be one of :data:`REASONS` (else ``ValueError``)."""
        if reason not in self._counts:
            raise ValueError(f"unknown reject reason {reason!r}")
        self._counts[reason] += 1
        self._total += 1

    def __getitem__(self, reason: str) -> int:
        return self._counts[reason]

    @property
    def total(self) -> int:
        """Number of rejections counted."""
        return self._total

    def as_dict(self) -> dict[str, int]:
        """A copy of the counts, every reason included."""
        return dict(self._counts)

    def reset(self) -> None:
        """Zero all counts."""
        for k in self._counts:
            self._counts[k] = 0
        self._total = 0

    def __repr__(self) -> str:
        nz = ", ".join(f"{k}={v}" for k, v in self._counts.items() if v)
        return f"RejectCounter(total={self._total}{', ' if nz else ''}{nz})"

