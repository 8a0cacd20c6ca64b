"""Fuzz-case generators, an independent validity oracle and a codec timer for :mod:`common.messages`.

Used by ``tests/common/test_messages.py`` (driven by Hypothesis through ``st.randoms()``) and by
benchmarks outside pytest::

    python -m common.messages_fuzz                 # 100,000 fuzz cases + encode/decode timing
    python -m common.messages_fuzz -n 1000000 --seed 7 --calls 0

The oracle deliberately does **not** reuse the decoder's tables or checks: the frame layout, bounds and
reason codes are restated here from the specification (the module docstring of
:mod:`common.messages`), so a disagreement between the two shows up as a fuzz failure.

Every generator takes a ``random.Random``-like ``rng`` (``random``, ``randint``, ``choice``,
``getrandbits``, ``randbytes``), so the same code is driven by a seeded ``random.Random`` here and by
Hypothesis in the tests. Only the standard library and msgpack are needed (no Hypothesis at runtime).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import random
import re
import statistics
import struct
import sys
import time
from typing import Any, Callable, Iterator

import msgpack

from common.messages import MasterMsg, SlaveMsg, encode, try_decode

# ------------------------------------------------------------------------- the specification, restated

REF_SCHEMA = 1
REF_MAX_FRAME = 512
REF_MIN_PAYLOAD = 13
REF_MAC_LEN = 32
REF_TAGS = {MasterMsg: 1, SlaveMsg: 2}

#: Frame layout after the type tag: (field name, kind) with kind in "schema", "sender", "int", "float".
REF_LAYOUT: dict[type, tuple[tuple[str, str], ...]] = {
    MasterMsg: (("schema", "schema"), ("sender", "sender"), ("epoch", "int"), ("seq", "int"),
                ("sent_tick", "int"), ("send_time_s", "float"), ("position", "float"),
                ("velocity", "float"), ("force", "float"), ("flags", "int")),
    SlaveMsg: (("schema", "schema"), ("sender", "sender"), ("epoch", "int"), ("seq", "int"),
               ("sent_tick", "int"), ("send_time_s", "float"), ("position", "float"),
               ("velocity", "float"), ("force", "float"), ("force_limit", "float"), ("mode", "int"),
               ("flags", "int")),
}

#: Inclusive bounds of every numeric field.
REF_BOUNDS: dict[str, tuple[Any, Any]] = {
    "epoch": (0, 2**63 - 1), "seq": (0, 2**63 - 1), "sent_tick": (0, 2**63 - 1),
    "send_time_s": (0.0, 1e10), "position": (-1e4, 1e4), "velocity": (-1e5, 1e5),
    "force": (-1e6, 1e6), "force_limit": (0.0, 1e6), "mode": (0, 3), "flags": (0, 65535),
}

#: The documented reason codes.
DOCUMENTED_REASONS = frozenset({
    "bad_argument", "not_bytes", "too_long", "too_short", "bad_signature", "malformed",
    "wrong_type_tag", "unexpected_type", "schema_version", "field_count", "field_type", "non_finite",
    "out_of_range", "bad_sender",
})

_SENDER_RE = re.compile(r"[!-~]{1,64}")


def reference_valid(msg: Any) -> bool:
    """Independent validity predicate for a decoded message (exact types, finiteness, bounds)."""
    layout = REF_LAYOUT.get(type(msg))
    if layout is None:
        return False
    for name, kind in layout:
        v = getattr(msg, name, None)
        if kind == "schema":
            ok = type(v) is int and v == REF_SCHEMA
        elif kind == "sender":
            ok = type(v) is str and _SENDER_RE.fullmatch(v) is not None
        elif kind == "int":
            lo, hi = REF_BOUNDS[name]
            ok = type(v) is int and lo <= v <= hi
        else:
            lo, hi = REF_BOUNDS[name]
            ok = type(v) is float and math.isfinite(v) and lo <= v <= hi
            if name != "send_time_s":       # the general rule for signals
                ok = ok and abs(v) <= 1e6
        if not ok:
            return False
    return True


def same_message(a: Any, b: Any) -> bool:
    """True if ``a`` and ``b`` are the same type with equal fields, floats compared bit for bit."""
    if type(a) is not type(b) or type(a) not in REF_LAYOUT:
        return False
    for name, kind in REF_LAYOUT[type(a)]:
        x, y = getattr(a, name), getattr(b, name)
        if type(x) is not type(y):
            return False
        if kind == "float":
            if struct.pack("<d", x) != struct.pack("<d", y):
                return False
        elif x != y:
            return False
    return True


def raw_fields(msg: Any) -> list:
    """The frame array of ``msg`` built from the restated layout (not via :func:`encode`)."""
    return [REF_TAGS[type(msg)]] + [getattr(msg, name) for name, _ in REF_LAYOUT[type(msg)]]


def pack(arr: Any, single_float: bool = False) -> bytes:
    """msgpack-encode ``arr`` (optionally with floats as float32)."""
    return msgpack.packb(arr, use_bin_type=True, use_single_float=single_float)


def sign(payload: bytes, key: bytes | None) -> bytes:
    """``payload`` with an HMAC-SHA256 trailer if ``key`` is given (stdlib one-shot, not the codec's)."""
    if key is None:
        return payload
    import hmac
    return payload + hmac.digest(key, payload, "sha256")


# ------------------------------------------------------------------------------------- valid messages

def _rand_float_bits(rng: Any) -> float:
    return struct.unpack("<d", rng.getrandbits(64).to_bytes(8, "little"))[0]


def random_float(rng: Any, lo: float, hi: float) -> float:
    """A float in [lo, hi], biased to boundaries, signed zeros, subnormals and odd bit patterns."""
    r = rng.random()
    if r < 0.35:
        specials = [lo, hi, math.nextafter(lo, math.inf), math.nextafter(hi, -math.inf), 0.0, -0.0,
                    5e-324, 2.2250738585072014e-308, 1.0, 0.1, 1 / 3]
        if lo < 0:
            specials += [-5e-324, -1.0, -0.1]
        return rng.choice(specials)
    if r < 0.7:
        for _ in range(4):
            v = _rand_float_bits(rng)
            if math.isfinite(v) and lo <= v <= hi:
                return v
    return rng.uniform(lo, hi)


def random_int(rng: Any, lo: int, hi: int) -> int:
    """An int in [lo, hi], biased to boundaries and msgpack width changes."""
    r = rng.random()
    if r < 0.4:
        specials = [lo, hi, lo + 1, hi - 1, 127, 128, 255, 256, 65535, 65536, 2**31 - 1, 2**32 - 1,
                    2**32, 2**53, 2**62]
        return rng.choice([s for s in specials if lo <= s <= hi])
    if r < 0.7:
        return min(hi, lo + rng.getrandbits(rng.randint(1, 63)))
    return rng.randint(lo, hi)


def random_sender(rng: Any) -> str:
    """A valid sender id: 1..64 visible ASCII characters."""
    r = rng.random()
    if r < 0.3:
        return rng.choice(["master", "slave-1", "m", "~", "!" * 64, "slave_2.local:7447"])
    n = 64 if r < 0.4 else rng.randint(1, 64)
    return "".join(chr(rng.randint(0x21, 0x7E)) for _ in range(n))


def random_message(rng: Any, cls: type | None = None) -> MasterMsg | SlaveMsg:
    """A random valid message (the class chosen at random unless given)."""
    if cls is None:
        cls = rng.choice([MasterMsg, SlaveMsg])
    kw: dict[str, Any] = {}
    for name, kind in REF_LAYOUT[cls]:
        if kind == "schema":
            kw[name] = REF_SCHEMA
        elif kind == "sender":
            kw[name] = random_sender(rng)
        elif kind == "int":
            kw[name] = random_int(rng, *REF_BOUNDS[name])
        else:
            kw[name] = random_float(rng, *REF_BOUNDS[name])
    return cls(**kw)


# ------------------------------------------------------------------------------------------ bad values

_CONTAINERS = [[], [1], [[1.0]], {"a": 1}, {}, b"", b"\x01\x02", msgpack.ExtType(5, b"x"),
               msgpack.Timestamp(0, 0)]   # packed as ext type -1


def bad_values(name: str, kind: str) -> list[tuple[Any, frozenset[str]]]:
    """Replacement values that make field ``name`` invalid, each with the reason(s) it must produce."""
    ft, orr, nf = frozenset({"field_type"}), frozenset({"out_of_range"}), frozenset({"non_finite"})
    out: list[tuple[Any, frozenset[str]]] = [(None, ft), ("1", ft), ("", ft)]
    out += [(c, ft) for c in _CONTAINERS]
    out.append(({1: 2}, frozenset({"malformed"})))       # non-str map key: rejected by strict_map_key
    if kind == "schema":
        return [(v, frozenset({"schema_version"}))
                for v in [0, 2, -1, 255, 2**32, 2**64 - 1, True, False, 1.0, "1", None, [1], {"v": 1}]]
    if kind == "sender":
        out = [(v, ft) for v in [None, 5, 1.5, True, b"master", ["master"], {"a": "b"}]]
        out += [(v, frozenset({"bad_sender"})) for v in
                ["", "a" * 65, "x" * 200, "a b", " ", "tab\t", "nl\n", "\x00", "\x7f", "é", "master\u200b",
                 "日本", "\U0001f600"]]
        return out
    lo, hi = REF_BOUNDS[name]
    if kind == "int":
        out += [(v, ft) for v in [True, False, 1.0, 0.0, 0.5, float(lo), math.nan, math.inf]]
        out += [(v, orr) for v in [lo - 1, hi + 1, -1, -(2**63), 2**64 - 1, hi + 1000]]
        return out
    # float
    out += [(v, ft) for v in [True, False]]
    out += [(v, nf) for v in [math.nan, -math.nan, math.inf, -math.inf]]
    out += [(v, orr) for v in [math.nextafter(hi, math.inf), math.nextafter(lo, -math.inf), hi * 2 + 1,
                               lo - 1.0, 1e300, -1e300, 1.7976931348623157e308,
                               -1.7976931348623157e308, int(hi) + 1, int(lo) - 1, 2**64 - 1, -(2**63)]]
    return out


# ------------------------------------------------------------------------------------------ fuzz cases

@dataclasses.dataclass(frozen=True)
class FuzzCase:
    """One decoder input and what the decoder must do with it.

    ``message`` set: the frame is valid and must decode to exactly this message. ``reasons`` set: the frame
    must be rejected with one of these reasons. Neither: unknown (e.g. random bytes), only the general
    checks apply (no exception, a documented reason, an accepted message passes :func:`reference_valid`).
    """

    kind: str
    frame: Any
    expected_type: Any = None
    key: Any = None
    message: Any = None
    reasons: frozenset[str] | None = None


def _frame_level(frame: Any, key: Any, content: frozenset[str] | None) -> frozenset[str] | None:
    """Reasons expected for ``frame`` given those of its content, applying the length checks that come
    first in the documented check order."""
    n = len(frame)
    if n > REF_MAX_FRAME:
        return frozenset({"too_long"})
    if key is not None:
        if n < REF_MIN_PAYLOAD + REF_MAC_LEN:
            return frozenset({"too_short"})
    elif n < REF_MIN_PAYLOAD:
        return frozenset({"too_short"})
    return content


def _random_key(rng: Any) -> bytes:
    return rng.randbytes(rng.choice([16, 17, 32, 63, 64, 65, 100]))


def _content_case(kind: str, arr: Any, key: Any, reasons: frozenset[str] | None,
                  expected_type: Any = None, message: Any = None, single_float: bool = False) -> FuzzCase:
    frame = sign(pack(arr, single_float), key)
    expected = _frame_level(frame, key, reasons)
    if expected is not reasons:       # a length check fires first: the frame is rejected regardless
        message = None
    return FuzzCase(kind, frame, expected_type, key, message, expected)


def _random_obj(rng: Any, depth: int = 0) -> Any:
    r = rng.random()
    if depth < 4 and r < 0.25:
        return [_random_obj(rng, depth + 1) for _ in range(rng.randint(0, 14))]
    if depth < 4 and r < 0.3:
        return {str(rng.randint(0, 9)): _random_obj(rng, depth + 1) for _ in range(rng.randint(0, 3))}
    return rng.choice([None, True, False, 0, 1, 2, -1, 2**63 - 1, 2**64 - 1, -(2**63), 1.5, math.nan,
                       math.inf, "master", "", b"\x00", rng.random() * 1e7, rng.getrandbits(64)])


def _valid_alt(rng: Any, cls: type, key: Any, expected_type: Any) -> FuzzCase:
    """A valid message packed differently from encode(): ints for integral floats, or float32."""
    kw = {name: getattr(random_message(rng, cls), name) for name, _ in REF_LAYOUT[cls]}
    floats = [name for name, kind in REF_LAYOUT[cls] if kind == "float"]
    single = rng.random() < 0.5
    for name in floats:
        lo, hi = REF_BOUNDS[name]
        if single:  # round to float32, keep in range
            v = struct.unpack("<f", struct.pack("<f", kw[name]))[0]
            kw[name] = v if lo <= v <= hi else 0.0
        elif rng.random() < 0.7:
            kw[name] = float(rng.randint(int(lo), int(hi)))
    msg = cls(**kw)
    arr = raw_fields(msg)
    if not single:
        arr = [int(v) if type(v) is float and v.is_integer() and math.copysign(1.0, v) > 0 else v
               for v in arr]       # not -0.0, which would come back as +0.0
    return _content_case("valid_alt", arr, key, None, expected_type, msg, single_float=single)


def random_case(rng: Any) -> FuzzCase:
    """One random fuzz case (see :class:`FuzzCase`)."""
    cls = rng.choice([MasterMsg, SlaveMsg])
    other = SlaveMsg if cls is MasterMsg else MasterMsg
    key = _random_key(rng) if rng.random() < 0.3 else None
    exp = cls if rng.random() < 0.5 else None
    msg = random_message(rng, cls)
    r = rng.randint(0, 21)

    if r <= 2:                                              # valid, as encoded
        return FuzzCase("valid", encode(msg, key), exp, key, msg)
    if r == 3:                                              # valid, alternative packing
        return _valid_alt(rng, cls, key, exp)
    if r == 4:                                              # valid, other buffer types
        f = encode(msg, key)
        return FuzzCase("valid_buffer", rng.choice([bytearray(f), memoryview(f)]), exp, key, msg)
    if r <= 8:                                              # one field replaced by a bad value
        arr = raw_fields(msg)
        i = rng.randint(1, len(arr) - 1)
        name, kind = REF_LAYOUT[cls][i - 1]
        value, reasons = rng.choice(bad_values(name, kind))
        arr[i] = value
        return _content_case(f"bad_{name}", arr, key, reasons, exp)
    if r == 9:                                              # wrong type tag
        arr = raw_fields(msg)
        choice = rng.randint(0, 2)
        if choice == 0:                                     # the other valid tag
            arr[0] = REF_TAGS[other]
            reasons = frozenset({"unexpected_type"}) if exp is not None else frozenset({"field_count"})
        else:
            arr[0] = rng.choice([0, 3, -1, 255, 2**40, True, False, 1.0, 2.0, "M", None, [1], {"t": 1}])
            reasons = frozenset({"wrong_type_tag"})
        return _content_case("bad_tag", arr, key, reasons, exp)
    if r == 10:                                             # other valid type, expected_type set
        f = encode(random_message(rng, other), key)
        return FuzzCase("unexpected_type", f, cls, key,
                        reasons=_frame_level(f, key, frozenset({"unexpected_type"})))
    if r == 11:                                             # extra or missing elements
        arr = raw_fields(msg)
        if rng.random() < 0.5:
            for _ in range(rng.randint(1, 3)):
                arr.insert(rng.randint(2, len(arr)), _random_obj(rng))
        else:
            for _ in range(rng.randint(1, len(arr) - 2)):
                del arr[rng.randint(2, len(arr) - 1)]
        return _content_case("field_count", arr, key, frozenset({"field_count"}), exp)
    if r == 12:                                             # short arrays
        sub = rng.randint(0, 2)
        if sub == 0:
            arr, reasons = rng.choice([[], [REF_TAGS[cls]], [REF_TAGS[cls], REF_SCHEMA]]), {"field_count"}
        elif sub == 1:
            arr, reasons = [REF_TAGS[cls], REF_SCHEMA, "x" * rng.randint(0, 40)], {"field_count"}
        else:
            arr, reasons = ["x" * rng.randint(0, 40)], {"wrong_type_tag"}
        return _content_case("short_array", arr, key, frozenset(reasons), exp)
    if r == 13:                                             # top level not an array
        obj = rng.choice([{"tag": 1, "sender": "master", "position": 0.0}, "x" * 20, 12345678901234,
                          1.5, None, b"\x00" * 20, msgpack.ExtType(1, b"y" * 20)])
        return _content_case("not_array", obj, key, frozenset({"malformed"}), exp)
    if r == 14:                                             # truncated valid frame
        f = encode(msg, key)
        k = rng.randint(0, len(f) - 1)
        reasons = frozenset({"too_short", "bad_signature"}) if key else frozenset({"too_short", "malformed"})
        return FuzzCase("truncated", f[:k], exp, key, reasons=_frame_level(f[:k], key, reasons))
    if r == 15:                                             # trailing bytes
        f = encode(msg, key) + rng.randbytes(rng.randint(1, 40))
        reasons = frozenset({"bad_signature"}) if key else frozenset({"malformed"})
        return FuzzCase("trailing", f, exp, key, reasons=_frame_level(f, key, reasons))
    if r == 16:                                             # oversized
        f = encode(msg, key)
        f = f + rng.randbytes(rng.randint(REF_MAX_FRAME + 1 - len(f), 4 * REF_MAX_FRAME))
        return FuzzCase("oversized", f, exp, key, reasons=frozenset({"too_long"}))
    if r == 17:                                             # random bytes
        f = rng.randbytes(rng.choice([rng.randint(0, 64), rng.randint(0, 600)]))
        reasons = frozenset({"bad_signature"}) if key else None
        return FuzzCase("random_bytes", f, exp, key, reasons=_frame_level(f, key, reasons))
    if r == 18:                                             # random msgpack structure
        obj = [REF_TAGS[cls], REF_SCHEMA] + [_random_obj(rng) for _ in range(rng.randint(0, 14))] \
            if rng.random() < 0.5 else _random_obj(rng)
        f = sign(pack(obj), key)
        return FuzzCase("random_msgpack", f, exp, key, reasons=_frame_level(f, key, None))
    if r == 19:                                             # one flipped bit
        f = bytearray(encode(msg, key))
        bit = rng.randint(0, 8 * len(f) - 1)
        f[bit // 8] ^= 1 << (bit % 8)
        return FuzzCase("bitflip", bytes(f), exp, key,
                        reasons=frozenset({"bad_signature"}) if key else None)
    if r == 20:                                             # key mismatches
        sub = rng.randint(0, 2)
        k1 = _random_key(rng)
        if sub == 0:                                        # signed with another key
            # (not k1 + b"\0": HMAC zero-pads short keys, so that would verify)
            k2 = bytes(b ^ 1 for b in k1) if rng.random() < 0.5 else _random_key(rng)
            return FuzzCase("wrong_key", encode(msg, k1), exp, k2, reasons=frozenset({"bad_signature"}))
        if sub == 1:                                        # unsigned, key required
            f = encode(msg)
            return FuzzCase("unsigned", f, exp, k1, reasons=frozenset({"bad_signature", "too_short"}))
        f = encode(msg, k1)                                 # signed, no key given
        return FuzzCase("signed_no_key", f, exp, None, reasons=_frame_level(f, None, frozenset({"malformed"})))
    # r == 21: bad arguments and non-bytes frames
    sub = rng.randint(0, 2)
    if sub == 0:
        return FuzzCase("not_bytes", rng.choice(["frame", None, 0, 1.5, [1, 2], (b"x",), object(),
                                                 list(encode(msg))]), exp, key,
                        reasons=frozenset({"not_bytes"}))
    if sub == 1:
        return FuzzCase("bad_expected_type", encode(msg, key),
                        rng.choice([int, object, "MasterMsg", 1, FuzzCase]), key,
                        reasons=frozenset({"bad_argument"}))
    return FuzzCase("bad_key", encode(msg), exp,
                    rng.choice([b"", b"x" * 15, bytearray(b"y" * 3), "k" * 32, 1, bytearray(), [b"k" * 32]]),
                    reasons=frozenset({"bad_argument"}))


def fuzz_cases(n: int, seed: int = 0) -> Iterator[FuzzCase]:
    """``n`` reproducible fuzz cases from a seeded ``random.Random``."""
    rng = random.Random(seed)
    for _ in range(n):
        yield random_case(rng)


# -------------------------------------------------------------------------------------------- checking

DecodeFn = Callable[[Any, Any, Any], tuple[Any, Any]]


def _safe_repr(x: Any, limit: int = 300) -> str:
    try:
        text = repr(x)
    except Exception as e:   # e.g. a half-built message from a broken decoder
        text = f"<{type(x).__name__}: repr failed: {type(e).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def evaluate(case: FuzzCase, decode_fn: DecodeFn = try_decode) -> tuple[str | None, Any, Any]:
    """Run ``decode_fn(frame, expected_type, key)`` (``try_decode``'s signature) on ``case``; return
    ``(problem, msg, reason)`` where ``problem`` describes what went wrong, or is None if the outcome is
    acceptable."""
    label = (f"{case.kind} (frame {_safe_repr(case.frame, 120)}, key={_safe_repr(case.key, 40)}, "
             f"expected={_safe_repr(case.expected_type, 60)})")
    try:
        result = decode_fn(case.frame, case.expected_type, case.key)
    except Exception as e:
        return f"{label}: exception escaped: {type(e).__name__}: {e}", None, None
    if not (type(result) is tuple and len(result) == 2):
        return f"{label}: did not return a (msg, reason) pair: {_safe_repr(result)}", None, None
    msg, reason = result
    if (msg is None) == (reason is None):
        return f"{label}: exactly one of msg and reason must be None, got {_safe_repr(result)}", msg, reason
    if msg is not None:
        if not reference_valid(msg):
            return f"{label}: accepted an invalid message {_safe_repr(msg)}", msg, reason
        if case.reasons is not None:
            return (f"{label}: accepted {_safe_repr(msg)}, must be rejected with one of {sorted(case.reasons)}",
                    msg, reason)
        if case.expected_type is not None and type(msg) is not case.expected_type:
            return (f"{label}: accepted a {type(msg).__name__}, expected {case.expected_type.__name__}",
                    msg, reason)
        if case.message is not None and not same_message(msg, case.message):
            return f"{label}: decoded {_safe_repr(msg)}, expected {_safe_repr(case.message)}", msg, reason
        return None, msg, reason
    if reason not in DOCUMENTED_REASONS:
        return f"{label}: undocumented reason {_safe_repr(reason)}", msg, reason
    if case.message is not None:
        return f"{label}: rejected a valid frame ({reason}) of {_safe_repr(case.message)}", msg, reason
    if case.reasons is not None and reason not in case.reasons:
        return f"{label}: reason {_safe_repr(reason)}, expected one of {sorted(case.reasons)}", msg, reason
    return None, msg, reason


def check_case(case: FuzzCase, decode_fn: DecodeFn = try_decode) -> str | None:
    """The problem found by :func:`evaluate`, or None."""
    return evaluate(case, decode_fn)[0]


@dataclasses.dataclass
class FuzzReport:
    """Outcome of :func:`run_fuzz`."""

    cases: int = 0
    accepted: int = 0
    failures: int = 0
    by_kind: dict[str, int] = dataclasses.field(default_factory=dict)
    by_reason: dict[str, int] = dataclasses.field(default_factory=dict)
    examples: list[str] = dataclasses.field(default_factory=list)   # first few failure descriptions
    seconds: float = 0.0


def run_fuzz(n: int, seed: int = 0, decode_fn: DecodeFn = try_decode, max_examples: int = 10) -> FuzzReport:
    """Generate and check ``n`` cases; failures are counted and the first ``max_examples`` described."""
    rep = FuzzReport()
    t0 = time.perf_counter()
    for case in fuzz_cases(n, seed):
        rep.cases += 1
        rep.by_kind[case.kind] = rep.by_kind.get(case.kind, 0) + 1
        problem, msg, reason = evaluate(case, decode_fn)
        if problem is not None:
            rep.failures += 1
            if len(rep.examples) < max_examples:
                rep.examples.append(problem)
        elif msg is not None:
            rep.accepted += 1
        else:
            rep.by_reason[reason] = rep.by_reason.get(reason, 0) + 1
    rep.seconds = time.perf_counter() - t0
    return rep


# ---------------------------------------------------------------------------------------------- timing

def _typical_messages(rng: random.Random, count: int) -> list:
    epoch = time.time_ns()
    out = []
    for i in range(count):
        t = 1234.5 + i * 1e-4
        common = dict(epoch=epoch, seq=10_000 + i, sent_tick=10_000 + i, send_time_s=t,
                      position=0.3 * math.sin(t), velocity=1.7 * math.cos(t), force=rng.uniform(-5, 5))
        if i % 2:
            out.append(SlaveMsg(sender="slave-1", force_limit=20.0, mode=i % 4, flags=0, **common))
        else:
            out.append(MasterMsg(sender="master", flags=0, **common))
    return out


def _median_ns(fn: Callable[[Any], Any], args: list, calls: int) -> tuple[float, float]:
    """Median and 99th percentile in ns of ``fn(arg)`` over ``calls`` calls, timer overhead subtracted."""
    clock = time.perf_counter_ns
    over = []
    for _ in range(min(calls, 10_000)):
        t0 = clock()
        over.append(clock() - t0)
    overhead = statistics.median(over)
    samples = [0] * calls
    m = len(args)
    for i in range(calls):
        a = args[i % m]
        t0 = clock()
        fn(a)
        samples[i] = clock() - t0
    samples.sort()
    return samples[calls // 2] - overhead, samples[int(calls * 0.99)] - overhead


def time_codec(calls: int = 100_000, seed: int = 0) -> dict[str, tuple[float, float]]:
    """Per-message encode/decode time, ``{name: (median_us, p99_us)}`` over ``calls`` calls each, on a
    cycle of 1,000 realistic messages (half MasterMsg, half SlaveMsg)."""
    from common.messages import decode
    rng = random.Random(seed)
    msgs = _typical_messages(rng, 1000)
    key = b"0123456789abcdef0123456789abcdef"
    frames = [encode(m) for m in msgs]
    signed = [encode(m, key) for m in msgs]
    rows = {
        "encode": (encode, msgs),
        "decode": (decode, frames),
        "try_decode": (try_decode, frames),
        "encode+hmac": (lambda m: encode(m, key), msgs),
        "decode+hmac": (lambda f: decode(f, None, key), signed),
    }
    return {name: tuple(x / 1000 for x in _median_ns(fn, args, calls)) for name, (fn, args) in rows.items()}


def main(argv: list[str] | None = None) -> int:
    """CLI: run the fuzzer and time the codec; exit status 1 on any fuzz failure."""
    ap = argparse.ArgumentParser(prog="python -m common.messages_fuzz", description=__doc__.split("\n")[0])
    ap.add_argument("-n", type=int, default=100_000, help="fuzz cases (default 100000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--calls", type=int, default=100_000, help="timed calls per operation (0: skip timing)")
    args = ap.parse_args(argv)
    rep = run_fuzz(args.n, args.seed)
    print(f"fuzz: {rep.cases} cases in {rep.seconds:.1f} s, {rep.accepted} accepted, "
          f"{rep.cases - rep.accepted - rep.failures} rejected, {rep.failures} failures")
    print("  rejected by reason: " + ", ".join(f"{k}={v}" for k, v in sorted(rep.by_reason.items())))
    print("  cases by kind: " + ", ".join(f"{k}={v}" for k, v in sorted(rep.by_kind.items())))
    for ex in rep.examples:
        print("  FAIL " + ex)
    if args.calls > 0:
        print(f"timing (median / p99 over {args.calls} calls, µs per message):")
        for name, (med, p99) in time_codec(args.calls, args.seed).items():
            print(f"  {name:12s} {med:6.2f} / {p99:6.2f}")
    return 1 if rep.failures else 0


if __name__ == "__main__":
    sys.exit(main())
