"""Tests of the wire format (common/messages.py).

Valid messages come from Hypothesis strategies over the documented field ranges (boundaries included);
fuzz cases come from common/messages_fuzz.py (driven here by Hypothesis through ``st.randoms()``, and by
``python -m common.messages_fuzz`` outside pytest). Accepted messages are checked against
``messages_fuzz.reference_valid``, which restates the specification instead of reusing the decoder.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import math
import struct
from array import array

import msgpack
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from common import messages as M
from common import messages_fuzz as F
from common.messages import (
    FLAG_ESTOP, FLAG_SAFE_STATE, MAX_FRAME_LEN, REASONS, SCHEMA_VERSION, DecodeError, MasterMsg,
    MessageError, RejectCounter, SlaveMode, SlaveMsg, decode, encode, try_decode,
)

FUZZ = settings(max_examples=1000, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
SOME = settings(max_examples=200, deadline=None, database=None)

KEY_A = bytes(range(32))
KEY_B = bytes(range(1, 33))

# ------------------------------------------------------------------------------------------ strategies


def floats_in(name: str) -> st.SearchStrategy[float]:
    lo, hi = F.REF_BOUNDS[name]
    edges = [lo, hi, math.nextafter(lo, math.inf), math.nextafter(hi, -math.inf), 0.0, -0.0, 5e-324,
             -5e-324, 2.2250738585072014e-308]
    return st.one_of(st.sampled_from([e for e in edges if lo <= e <= hi]),
                     st.floats(lo, hi, allow_nan=False, allow_infinity=False))


def ints_in(name: str) -> st.SearchStrategy[int]:
    lo, hi = F.REF_BOUNDS[name]
    return st.one_of(st.sampled_from([lo, hi, lo + 1, hi - 1]), st.integers(lo, hi))


senders = st.text(st.characters(min_codepoint=0x21, max_codepoint=0x7E), min_size=1, max_size=64)


def _strategy(cls: type) -> st.SearchStrategy:
    kw = {}
    for name, kind in F.REF_LAYOUT[cls]:
        if kind == "sender":
            kw[name] = senders
        elif kind == "int":
            kw[name] = ints_in(name)
        elif kind == "float":
            kw[name] = floats_in(name)
    return st.builds(cls, **kw)


master_msgs = _strategy(MasterMsg)
slave_msgs = _strategy(SlaveMsg)
any_msgs = st.one_of(master_msgs, slave_msgs)
keys = st.one_of(st.none(), st.binary(min_size=16, max_size=100))


def _master(**kw) -> MasterMsg:
    base = dict(sender="master", epoch=1_700_000_000_000_000_000, seq=42, sent_tick=42,
                send_time_s=12.5, position=0.25, velocity=-1.0, force=3.0)
    base.update(kw)
    return MasterMsg(**base)


def _slave(**kw) -> SlaveMsg:
    base = dict(sender="slave-1", epoch=1_700_000_000_000_000_001, seq=7, sent_tick=7, send_time_s=13.0,
                position=0.24, velocity=-0.9, force=-2.0, force_limit=10.0, mode=SlaveMode.POSITION)
    base.update(kw)
    return SlaveMsg(**base)


def _reason(frame, expected_type=None, key=None) -> str | None:
    msg, reason = try_decode(frame, expected_type, key)
    if reason is None:
        assert F.reference_valid(msg)
    return reason


# ------------------------------------------------------------------------------------------ round trip


@FUZZ
@given(msg=any_msgs, key=keys)
def test_round_trip_bit_exact(msg, key):
    assert F.reference_valid(msg)
    frame = encode(msg, key)
    assert len(frame) <= MAX_FRAME_LEN
    # The layout is the documented array with float64 floats (built independently of encode).
    assert frame == F.sign(F.pack(F.raw_fields(msg)), key)
    back = decode(frame, key=key)
    assert F.same_message(back, msg) and back == msg and hash(back) == hash(msg)
    assert F.same_message(decode(frame, type(msg), key), msg)
    assert encode(back, key) == frame
    assert try_decode(frame, type(msg), key) == (back, None)


def _extreme(cls: type, pick: str) -> dict:
    kw = {}
    for name, kind in F.REF_LAYOUT[cls]:
        if kind == "sender":
            kw[name] = "~" * 64 if pick == "hi" else "!"
        elif kind in ("int", "float"):
            lo, hi = F.REF_BOUNDS[name]
            if pick == "near" and kind == "float":
                kw[name] = math.nextafter(hi, -math.inf)
            else:
                kw[name] = hi if pick == "hi" else lo
    return kw


@pytest.mark.parametrize("cls", [MasterMsg, SlaveMsg])
@pytest.mark.parametrize("pick", ["lo", "hi", "near"])
@pytest.mark.parametrize("key", [None, KEY_A])
def test_boundary_messages_round_trip(cls, pick, key):
    msg = cls(**_extreme(cls, pick))
    frame = encode(msg, key)
    assert len(frame) <= MAX_FRAME_LEN
    assert F.same_message(decode(frame, cls, key), msg)


def test_negative_zero_and_subnormals_survive():
    msg = _master(position=-0.0, velocity=5e-324, force=-5e-324)
    back = decode(encode(msg))
    assert math.copysign(1.0, back.position) == -1.0
    assert F.same_message(back, msg)


def test_int_and_float32_in_float_fields_are_accepted():
    arr = F.raw_fields(_master())
    arr[7] = 3                                                # position as int
    msg = decode(F.pack(arr))
    assert type(msg.position) is float and msg.position == 3.0
    single = decode(F.pack(F.raw_fields(_master(position=0.5, velocity=-0.25)), single_float=True))
    assert single.position == 0.5 and single.velocity == -0.25 and type(single.force) is float


def test_frame_size_and_tags():
    m, s = encode(_master()), encode(_slave())
    assert msgpack.unpackb(m)[:2] == [M.MASTER_TAG, SCHEMA_VERSION]
    assert msgpack.unpackb(s)[:2] == [M.SLAVE_TAG, SCHEMA_VERSION]
    assert len(msgpack.unpackb(m)) == 11 and len(msgpack.unpackb(s)) == 13
    assert len(m) < 100 and len(s) < 100


# --------------------------------------------------------------------------------------- construction


@pytest.mark.parametrize("cls", [MasterMsg, SlaveMsg])
def test_constructor_rejects_every_bad_value(cls):
    good = {name: getattr(_master() if cls is MasterMsg else _slave(), name)
            for name, _ in F.REF_LAYOUT[cls]}
    checked = 0
    for name, kind in F.REF_LAYOUT[cls]:
        for value, reasons in F.bad_values(name, kind):
            if reasons == {"malformed"}:                      # a wire-only failure; a dict is a bad type
                reasons = frozenset({"field_type"})
            with pytest.raises(MessageError) as info:
                cls(**{**good, name: value})
            assert info.value.reason in reasons, (name, value, info.value)
            assert name in str(info.value)
            checked += 1
    assert checked > 200


def test_constructor_conversions_and_types():
    s = _slave(position=1, mode=SlaveMode.FORCE_NEG, force_limit=5)
    assert type(s.position) is float and type(s.force_limit) is float
    assert type(s.mode) is int and s.mode == 2
    np = pytest.importorskip("numpy")
    assert type(_master(position=np.float64(0.5)).position) is float
    with pytest.raises(MessageError):
        _master(seq=np.int64(3))                              # documented: convert with int()
    with pytest.raises(TypeError):
        MasterMsg("master", 1, 2, 3, 0.0, 0.0, 0.0, 0.0)      # keyword-only
    with pytest.raises(MessageError) as info:
        _master(schema=2)
    assert info.value.reason == "schema_version"
    with pytest.raises(MessageError) as info:
        _master(position=10**400)                             # too big for a float: still a MessageError
    assert info.value.reason == "out_of_range"


def test_messages_are_frozen_slotted_and_flag_properties():
    m = _master(flags=FLAG_ESTOP)
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.position = 1.0
    assert not hasattr(m, "__dict__")
    assert m.estop and not m.safe_state
    s = _slave(flags=FLAG_SAFE_STATE | (1 << 15))
    assert s.safe_state and not s.estop
    assert decode(encode(s)).flags == FLAG_SAFE_STATE | (1 << 15)
    assert dataclasses.replace(m, seq=43).seq == 43
    with pytest.raises(MessageError):
        dataclasses.replace(m, seq=-1)


def test_encode_rejects_non_messages_and_bad_keys():
    with pytest.raises(TypeError):
        encode(F.raw_fields(_master()))
    with pytest.raises(TypeError):
        encode(_master(), "secret-secret-secret")
    with pytest.raises(ValueError):
        encode(_master(), b"")
    with pytest.raises(ValueError):
        encode(_master(), b"x" * (M.MIN_KEY_LEN - 1))


# ---------------------------------------------------------------------------------- specific rejections


def _frame(cls=MasterMsg, **replace) -> list:
    msg = _master() if cls is MasterMsg else _slave()
    arr = F.raw_fields(msg)
    names = [n for n, _ in F.REF_LAYOUT[cls]]
    for name, value in replace.items():
        arr[1 + names.index(name)] = value
    return arr


SPECIFIC = [
    ("tag True", lambda: [True] + _frame()[1:], "wrong_type_tag"),
    ("tag 1.0", lambda: [1.0] + _frame()[1:], "wrong_type_tag"),
    ("tag 3", lambda: [3] + _frame()[1:], "wrong_type_tag"),
    ("tag str", lambda: ["MasterMsg"] + _frame()[1:], "wrong_type_tag"),
    ("slave tag on master fields", lambda: [M.SLAVE_TAG] + _frame()[1:], "field_count"),
    ("schema True", lambda: _frame(schema=True), "schema_version"),
    ("schema 1.0", lambda: _frame(schema=1.0), "schema_version"),
    ("schema 2", lambda: _frame(schema=2), "schema_version"),
    ("schema 2, other layout", lambda: _frame(schema=2)[:5], "schema_version"),
    ("extra field", lambda: _frame() + [0], "field_count"),
    ("missing field", lambda: _frame()[:-1], "field_count"),
    ("bool for int", lambda: _frame(flags=True), "field_type"),
    ("bool for float", lambda: _frame(position=False), "field_type"),
    ("float for int", lambda: _frame(seq=3.0), "field_type"),
    ("str for float", lambda: _frame(force="1.0"), "field_type"),
    ("nil for float", lambda: _frame(velocity=None), "field_type"),
    ("list for float", lambda: _frame(force=[1.0]), "field_type"),
    ("map for int", lambda: _frame(seq={"a": 1}), "field_type"),
    ("int-keyed map", lambda: _frame(seq={1: 1}), "malformed"),
    ("bin for float", lambda: _frame(position=b"\x00" * 8), "field_type"),
    ("ext for float", lambda: _frame(position=msgpack.ExtType(1, b"x")), "field_type"),
    ("timestamp for int", lambda: _frame(epoch=msgpack.Timestamp(1, 0)), "field_type"),
    ("nan", lambda: _frame(position=math.nan), "non_finite"),
    ("inf", lambda: _frame(velocity=math.inf), "non_finite"),
    ("-inf", lambda: _frame(force=-math.inf), "non_finite"),
    ("huge force", lambda: _frame(force=1e6 * (1 + 2**-52)), "out_of_range"),
    ("1e300", lambda: _frame(position=1e300), "out_of_range"),
    ("huge int for float", lambda: _frame(position=2**64 - 1), "out_of_range"),
    ("negative time", lambda: _frame(send_time_s=-5e-324), "out_of_range"),
    ("negative seq", lambda: _frame(seq=-1), "out_of_range"),
    ("seq 2**63", lambda: _frame(seq=2**63), "out_of_range"),
    ("flags 2**16", lambda: _frame(flags=2**16), "out_of_range"),
    ("mode 4", lambda: _frame(SlaveMsg, mode=4), "out_of_range"),
    ("negative force limit", lambda: _frame(SlaveMsg, force_limit=-1.0), "out_of_range"),
    ("empty sender", lambda: _frame(sender=""), "bad_sender"),
    ("65-char sender", lambda: _frame(sender="a" * 65), "bad_sender"),
    ("sender with space", lambda: _frame(sender="slave 1"), "bad_sender"),
    ("non-ASCII sender", lambda: _frame(sender="sklavé"), "bad_sender"),
    ("control char sender", lambda: _frame(sender="m\x00"), "bad_sender"),
    ("bin sender", lambda: _frame(sender=b"master"), "field_type"),
    ("top-level map", lambda: {"tag": 1, "sender": "master", "pos": 1.0}, "malformed"),
    ("top-level str", lambda: "x" * 30, "malformed"),
]


@pytest.mark.parametrize("what,make,reason", SPECIFIC, ids=[s[0] for s in SPECIFIC])
@pytest.mark.parametrize("key", [None, KEY_A])
def test_specific_rejection(what, make, reason, key):
    frame = F.sign(F.pack(make()), key)
    assert _reason(frame, key=key) == reason
    with pytest.raises(DecodeError) as info:
        decode(frame, key=key)
    assert info.value.reason == reason and isinstance(info.value, ValueError) and str(info.value)


def test_invalid_utf8_and_trailing_bytes_are_malformed():
    good = encode(_master())
    assert _reason(good.replace(b"master", b"mast\xff\xfe")) == "malformed"
    assert _reason(good + b"\x00") == "malformed"
    assert _reason(good + good) == "malformed"


def test_expected_type():
    m, s = encode(_master()), encode(_slave())
    assert type(decode(m, MasterMsg)) is MasterMsg and type(decode(s, SlaveMsg)) is SlaveMsg
    assert _reason(m, SlaveMsg) == "unexpected_type"
    assert _reason(s, MasterMsg) == "unexpected_type"
    for bad in (int, "MasterMsg", object, 1):
        assert _reason(m, bad) == "bad_argument"


def test_try_decode_never_raises_on_odd_inputs():
    class Evil:
        def __len__(self):
            raise RuntimeError("boom")

        def __repr__(self):
            raise RuntimeError("boom")

    released = memoryview(encode(_master()))
    released.release()
    odd = [None, 0, 1.5, "frame", [1, 2], (encode(_master()),), object(), Evil(), released,
           memoryview(array("d", [1.0] * 100)), memoryview(array("d", [1.0] * 3)),
           bytearray(encode(_master())), memoryview(encode(_master())), b"", b"\x00" * 10_000_000,
           b"\xdd\xff\xff\xff\xff" + b"\x00" * 20, b"\x91" * 500, b"\xc1" * 20, b"\xd9\xff" + b"a" * 40]
    for frame in odd:
        for key in (None, KEY_A, b"", Evil()):
            for exp in (None, MasterMsg, Evil()):
                msg, reason = try_decode(frame, exp, key)
                assert (msg is None) != (reason is None)
                assert reason is None or reason in REASONS
                assert msg is None or F.reference_valid(msg)
    assert _reason(b"\x00" * 10_000_000) == "too_long"
    assert _reason(memoryview(array("d", [1.0] * 100))) == "too_long"   # 800 bytes, not 100
    assert _reason(b"\x91" * 500) == "malformed"                         # deep nesting
    assert _reason("frame") == "not_bytes"
    assert _reason(memoryview(encode(_master()))) is None


# ----------------------------------------------------------------------------------------------- fuzz


@FUZZ
@given(rng=st.randoms(use_true_random=False))
def test_fuzz_structured_cases(rng):
    case = F.random_case(rng)
    problem = F.check_case(case)
    assert problem is None, problem


@FUZZ
@given(frame=st.binary(max_size=700), exp=st.sampled_from([None, MasterMsg, SlaveMsg]),
       key=st.sampled_from([None, KEY_A]))
@example(frame=b"", exp=None, key=None)
@example(frame=b"\x00" * 513, exp=None, key=None)
def test_fuzz_random_bytes(frame, exp, key):
    content = frozenset({"bad_signature"}) if key else None
    case = F.FuzzCase("random_bytes", frame, exp, key, reasons=F._frame_level(frame, key, content))
    problem = F.check_case(case)
    assert problem is None, problem


@FUZZ
@given(msg=any_msgs, key=st.sampled_from([None, KEY_A]), data=st.data())
def test_fuzz_one_bad_field(msg, key, data):
    layout = F.REF_LAYOUT[type(msg)]
    i = data.draw(st.integers(0, len(layout) - 1), label="field")
    name, kind = layout[i]
    value, reasons = data.draw(st.sampled_from(F.bad_values(name, kind)), label="value")
    arr = F.raw_fields(msg)
    arr[1 + i] = value
    frame = F.sign(F.pack(arr), key)
    case = F.FuzzCase(f"bad_{name}", frame, None, key, reasons=F._frame_level(frame, key, reasons))
    problem = F.check_case(case)
    assert problem is None, problem


@FUZZ
@given(msg=any_msgs, data=st.data())
def test_fuzz_any_number_in_any_numeric_field(msg, data):
    """Any int (up to +-2**64, msgpack's range) or any float (NaN, inf, subnormal, huge) in one numeric field:
    accepted exactly when the specification's bounds hold (oracle: F.REF_BOUNDS), and then unchanged."""
    layout = F.REF_LAYOUT[type(msg)]
    numeric = [i for i, (_, kind) in enumerate(layout) if kind in ("int", "float")]
    i = data.draw(st.sampled_from(numeric), label="field")
    name, kind = layout[i]
    lo, hi = F.REF_BOUNDS[name]
    value = data.draw(st.one_of(st.integers(-(2**63), 2**64 - 1), st.floats(width=64),
                                st.sampled_from([lo, hi, lo - 1, hi + 1])), label="value")
    arr = F.raw_fields(msg)
    arr[1 + i] = value
    got, reason = try_decode(F.pack(arr), type(msg))
    if kind == "int":
        ok = type(value) is int and lo <= value <= hi
    else:
        ok = (type(value) is int or math.isfinite(value)) and lo <= value <= hi
    if ok:
        assert reason is None, (name, value, reason)
        assert getattr(got, name) == value and F.reference_valid(got)
    else:
        assert got is None, (name, value, got)
        assert reason in ({"field_type"} if kind == "int" and type(value) is float
                          else {"non_finite"} if type(value) is float and not math.isfinite(value)
                          else {"out_of_range"}), (name, value, reason)


@SOME
@given(msg=any_msgs, key=st.sampled_from([None, KEY_A]))
def test_every_prefix_is_rejected(msg, key):
    frame = encode(msg, key)
    allowed = {"too_short", "bad_signature"} if key else {"too_short", "malformed"}
    for k in range(len(frame)):
        reason = _reason(frame[:k], None, key)
        assert reason in allowed, (k, reason)
    assert _reason(frame, None, key) is None


@pytest.mark.parametrize("n", [MAX_FRAME_LEN + 1, 4096, 1 << 20])
def test_oversized_frames_are_rejected_before_parsing(n):
    body = F.pack(F.raw_fields(_master(sender="m" * 64)))
    frame = body + b"\x00" * (n - len(body))
    assert _reason(frame) == "too_long"
    assert _reason(frame, key=KEY_A) == "too_long"
    assert _reason(bytearray(frame)) == "too_long"


def test_run_fuzz_finds_no_failures():
    rep = F.run_fuzz(5000, seed=1)
    assert rep.failures == 0, rep.examples
    assert rep.accepted > 500 and rep.cases - rep.accepted > 2500
    assert set(rep.by_reason) == F.DOCUMENTED_REASONS          # every reason is exercised


def test_fuzz_cases_are_reproducible():
    a = [(c.kind, c.frame if isinstance(c.frame, bytes) else repr(type(c.frame))) for c in F.fuzz_cases(300, 5)]
    b = [(c.kind, c.frame if isinstance(c.frame, bytes) else repr(type(c.frame))) for c in F.fuzz_cases(300, 5)]
    assert a == b and len({k for k, _ in a}) > 20


# ------------------------------------------------------------- the checks can fail (broken decoders)


def _reject_all(frame, expected_type=None, key=None):
    return None, "malformed"


def _accept_all(frame, expected_type=None, key=None):
    """Unpacks and builds a message without any validation."""
    try:
        data = bytes(frame)
        arr = msgpack.unpackb(data[:-32] if key else data, strict_map_key=False)
        cls = MasterMsg if arr[0] == 1 else SlaveMsg
        msg = object.__new__(cls)
        for (name, _), v in zip(F.REF_LAYOUT[cls], arr[1:]):
            object.__setattr__(msg, name, v)
        return msg, None
    except Exception:
        return None, "malformed"


def _ignore_mac(frame, expected_type=None, key=None):
    if key is not None and isinstance(frame, bytes) and len(frame) > 32:
        return try_decode(frame[:-32], expected_type, None)
    return try_decode(frame, expected_type, None)


def _raises(frame, expected_type=None, key=None):
    return decode(frame, expected_type, key), None


@pytest.mark.parametrize("broken", [_reject_all, _accept_all, _ignore_mac, _raises])
def test_fuzz_checks_catch_broken_decoders(broken):
    rep = F.run_fuzz(2000, seed=2, decode_fn=broken)
    assert rep.failures > 20


def test_fuzz_checks_catch_missing_range_checks(monkeypatch):
    real = M._check

    def lenient(spec, out):
        wide = tuple((w, k, -math.inf if lo is not None else None, math.inf if hi is not None else None)
                     for w, k, lo, hi in spec)
        return real(wide, out)
    monkeypatch.setattr(M, "_check", lenient)
    rep = F.run_fuzz(2000, seed=3)
    assert rep.failures > 20
    assert any("accepted" in e for e in rep.examples)


def test_reference_predicate_rejects_invalid_messages():
    for name, value in [("position", math.nan), ("position", 1e4 * 1.5), ("seq", -1), ("sender", ""),
                        ("sender", "a b"), ("flags", True), ("schema", 2), ("send_time_s", 1)]:
        msg = _master()
        object.__setattr__(msg, name, value)
        assert not F.reference_valid(msg), name
    assert F.reference_valid(_master()) and F.reference_valid(_slave())
    assert not F.reference_valid(F.raw_fields(_master()))


# ----------------------------------------------------------------------------------------------- HMAC


@SOME
@given(msg=any_msgs, key=st.binary(min_size=16, max_size=100))
def test_hmac_signs_with_stdlib_hmac_sha256(msg, key):
    frame = encode(msg, key)
    payload, mac = frame[:-32], frame[-32:]
    assert payload == encode(msg)
    assert mac == hmac.new(key, payload, hashlib.sha256).digest()
    assert F.same_message(decode(frame, key=key), msg)
    other = bytes(b ^ 0x80 for b in key)
    assert _reason(frame, key=other) == "bad_signature"


def test_hmac_key_a_verifies_key_b_fails():
    for msg in (_master(), _slave()):
        frame = encode(msg, KEY_A)
        assert decode(frame, key=KEY_A) == msg
        assert decode(frame, key=bytearray(KEY_A)) == msg
        assert _reason(frame, key=KEY_B) == "bad_signature"
        assert _reason(frame) == "malformed"                      # signed, but no key given
        assert _reason(encode(msg), key=KEY_A) == "bad_signature"  # unsigned, key required
        with pytest.raises(DecodeError) as info:
            decode(frame, key=KEY_B)
        assert info.value.reason == "bad_signature"


@pytest.mark.parametrize("msg", [_master(), _slave(sender="s" * 64)])
def test_hmac_every_single_bit_flip_fails(msg):
    frame = encode(msg, KEY_A)
    for bit in range(8 * len(frame)):
        flipped = bytearray(frame)
        flipped[bit // 8] ^= 1 << (bit % 8)
        assert _reason(bytes(flipped), key=KEY_A) == "bad_signature", bit


def test_hmac_short_unsigned_frame_and_bad_keys():
    tiny = F.pack([1, 1, "m", 0, 0, 0, 0, 0, 0, 0, 0])               # valid but only 13 bytes
    assert decode(tiny) == MasterMsg(sender="m", epoch=0, seq=0, sent_tick=0, send_time_s=0.0,
                                     position=0.0, velocity=0.0, force=0.0)
    assert len(tiny) == M.MIN_PAYLOAD_LEN
    assert _reason(tiny[:-1]) == "too_short"
    assert _reason(tiny, key=KEY_A) == "too_short"
    frame = encode(_master(), KEY_A)
    for bad in (b"", b"x" * 15, "k" * 32, 32, [KEY_A]):
        assert _reason(frame, key=bad) == "bad_argument"


def test_hmac_many_keys():
    keys_ = [bytes([i]) * 32 for i in range(40)]
    frames = [encode(_master(seq=i), k) for i, k in enumerate(keys_)]
    for i, (k, f) in enumerate(zip(keys_, frames)):
        assert decode(f, key=k).seq == i
        assert _reason(f, key=keys_[i - 1]) == "bad_signature"


# --------------------------------------------------------------------------------------- reasons, counter


def test_reason_codes_are_the_documented_set():
    assert set(REASONS) == F.DOCUMENTED_REASONS
    for code, text in REASONS.items():
        assert text and code in M.__doc__, code


def test_reject_counter():
    c = RejectCounter()
    assert c.total == 0 and set(c.as_dict()) == set(REASONS) and not any(c.as_dict().values())
    for frame in (b"", b"\x00" * 600, "x", encode(_master()) + b"!", encode(_master())):
        msg, reason = try_decode(frame)
        if reason is not None:
            c.add(reason)
    assert c.total == 4
    assert c["too_short"] == 1 and c["too_long"] == 1 and c["not_bytes"] == 1 and c["malformed"] == 1
    d = c.as_dict()
    d["too_short"] = 99
    assert c["too_short"] == 1
    assert "total=4" in repr(c)
    with pytest.raises(ValueError):
        c.add("no_such_reason")
    c.reset()
    assert c.total == 0 and c["too_short"] == 0


def test_field_bounds_match_the_specification():
    for name, bounds in F.REF_BOUNDS.items():
        assert M.FIELD_BOUNDS[name] == bounds, name
    for name in ("position", "velocity", "force", "force_limit"):
        assert max(abs(b) for b in M.FIELD_BOUNDS[name]) <= 1e6


def test_fast_field_encoders_equal_the_message_encoders():
    """The loop's allocation-free encoders produce exactly the frames of encode(Msg(...))."""
    from common.messages import encode_master_fields, encode_slave_fields
    key = b"k" * 32
    m = MasterMsg(sender="master", epoch=7, seq=9, sent_tick=11, send_time_s=1.5, position=0.25, velocity=-1.0,
                  force=3, flags=2)
    for k in (None, key):
        assert encode_master_fields("master", 7, 9, 11, 1.5, 0.25, -1.0, 3, 2, k) == encode(m, k)
    s = SlaveMsg(sender="slave", epoch=7, seq=9, sent_tick=11, send_time_s=1.5, position=0.25, velocity=-1.0,
                 force=3.0, force_limit=0.03, mode=1, flags=0)
    for k in (None, key):
        assert encode_slave_fields("slave", 7, 9, 11, 1.5, 0.25, -1.0, 3.0, 0.03, 1, 0, k) == encode(s, k)
        assert decode(encode_slave_fields("slave", 7, 9, 11, 1.5, 0.25, -1.0, 3.0, 0.03, 1, 0, k),
                      key=k) == s
