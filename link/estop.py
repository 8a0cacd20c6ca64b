"""Emergency stop: the command on the wire, the latch each side keeps, and its Zenoh channel.

Anyone who can reach a side's Zenoh endpoint can stop both sides (``teleop estop``, the demo's ``e`` key);
only an explicit clear (``teleop estop --clear``, the demo's ``c`` key) releases them. A stopped side is in
its safe state (:mod:`link.node`: the slave holds its position under its force limit, the master fades the
force it renders to zero over ``fade_ms``); after the clear it ramps back in over ``ramp_ms`` (soft start).

Frame (key ``teleop/<session>/estop``, :func:`estop_key`)
    A msgpack array ``[3, schema, sender, event_id, command, issued_s, repeat]``, with a key followed by
    ``HMAC-SHA256(key, payload)`` (32 bytes: the layout of :mod:`common.messages`, so the secure profile signs
    it the same way). ``event_id`` (int, ``[1, 2**63 - 1]``) names one stop or clear; the tool takes it from
    ``time.time_ns()`` when the user acts, so a later command has a greater id and supersedes an earlier one.
    ``command`` is :data:`STOP` (1) or :data:`CLEAR` (2). ``issued_s`` is the issuer's ``CLOCK_MONOTONIC``
    when the user acted (s, ``[0, 1e10]``; on one host it gives each side's reaction latency). ``repeat``
    counts re-sends of the same event (``[0, 2**31 - 1]``). :func:`decode_estop` checks all of it and raises
    :class:`common.messages.DecodeError` with a reason of :data:`common.messages.REASONS`; bad frames are
    counted by reason, never raised into the loop.

The latch (:class:`EstopLatch`, pure: no clock, no I/O; times are passed in)
    * a command whose ``event_id`` is greater than the last one applied is applied (stop latches, clear
      releases); the same or an older id is ignored, so re-sends and late frames change nothing;
    * a peer's state messages carry the estop flag (bit 0 of ``flags``). The flag turning on (or being on in
      the first message of a new peer epoch: a restarted peer meets a stopped one) latches the stop too
      (source ``"peer"``), so a side that missed the command (not running, or not reachable on the estop key)
      cannot run on alone. Flag edges arriving within ``clear_grace_s`` after a clear are ignored: they are
      the peer's last stopped messages still in flight (links with up to 1 s of delay);
    * every change is kept as an event ``{tick, kind, source, event_id, sender, latency_ms}`` for the
      side's summary.

The channel (:class:`Estop`: latch + transport, polled by the loop)
    ``poll(tick)`` drains the frames received since the last poll (a native ring: ~0.3 us when empty), applies
    them and returns whether the stop is latched. A side forwards every command it newly applies, bytes
    unchanged (a signature stays valid), on the same key: Zenoh peers do not route between their neighbours
    (measured with 1.10: a tool connected to the slave is not heard by the master connected to the same
    slave), so the slave forwards to the master and vice versa; duplicates end the echo. While stopped a side
    re-publishes its latched command every ``republish_s`` (a restarted peer learns the event id and can then
    be cleared), and after a clear it re-publishes the clear for ``clear_repeat_s``.

Limitations: the latency figure needs both processes on one host (one ``CLOCK_MONOTONIC``); through a
``teleop-link`` relay (``placement = "relay"``) the estop frames are not relayed, and a side not directly
connected to the tool learns the stop from its peer's flag only (one link delay later).
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import math
import time
from typing import Any

import msgpack

from common.messages import MAC_LEN, MAX_SENDER_LEN, MIN_KEY_LEN, REASONS, DecodeError

__all__ = ["ESTOP_TAG", "ESTOP_SCHEMA", "STOP", "CLEAR", "EstopCommand", "EstopLatch", "Estop", "ZenohKeyChannel",
           "encode_estop", "decode_estop", "estop_key", "new_event_id"]

ESTOP_TAG = 3
"""Type tag of an estop frame (after MASTER_TAG 1 and SLAVE_TAG 2 of common.messages)."""
ESTOP_SCHEMA = 1
"""Schema version of the estop frame; bump on any change of its layout or meaning."""
STOP = 1
CLEAR = 2
_COMMANDS = {STOP: "stop", CLEAR: "clear"}
MAX_ESTOP_FRAME_LEN = 256
_FIELDS = 7
_U63 = 2**63 - 1
_U31 = 2**31 - 1


def estop_key(session: str) -> str:
    """``teleop/<session>/estop``; ``session`` is validated as in :func:`link.transport.keys`."""
    from link.transport import keys
    k = keys(session)                       # raises ConfigError for a bad session name
    return k.master.rsplit("/", 2)[0] + "/estop"


def new_event_id() -> int:
    """A fresh event id: the wall clock in ns (greater than any earlier command's id on a synced host)."""
    return max(1, time.time_ns() & _U63)


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class EstopCommand:
    """One estop command (validated on construction: raises :class:`common.messages.MessageError`)."""

    sender: str
    event_id: int
    command: int
    issued_s: float
    repeat: int = 0
    schema: int = ESTOP_SCHEMA

    def __post_init__(self) -> None:
        _check_fields([self.schema, self.sender, self.event_id, self.command, self.issued_s, self.repeat])

    @property
    def kind(self) -> str:
        return _COMMANDS[self.command]


def _check_fields(v: list) -> None:
    schema, sender, event_id, command, issued_s, repeat = v
    if type(schema) is not int or schema != ESTOP_SCHEMA:
        raise DecodeError("schema_version", f"estop: schema {schema!r:.40}, expected {ESTOP_SCHEMA}")
    if type(sender) is not str:
        raise DecodeError("field_type", f"estop.sender: expected a str, got {type(sender).__name__}")
    if not (0 < len(sender) <= MAX_SENDER_LEN and sender.isascii() and sender.isprintable() and " " not in sender):
        raise DecodeError("bad_sender", f"estop.sender: must be 1..{MAX_SENDER_LEN} visible ASCII characters")
    for name, val, lo, hi in (("event_id", event_id, 1, _U63), ("command", command, STOP, CLEAR),
                              ("repeat", repeat, 0, _U31)):
        if type(val) is not int:
            raise DecodeError("field_type", f"estop.{name}: expected an int, got {type(val).__name__}")
        if not lo <= val <= hi:
            raise DecodeError("out_of_range", f"estop.{name}: must be in [{lo}, {hi}], got {val}")
    if type(issued_s) is not float:
        raise DecodeError("field_type", f"estop.issued_s: expected a float, got {type(issued_s).__name__}")
    if not math.isfinite(issued_s):
        raise DecodeError("non_finite", "estop.issued_s: must be finite")
    if not 0.0 <= issued_s <= 1e10:
        raise DecodeError("out_of_range", f"estop.issued_s: must be in [0, 1e10] s, got {issued_s}")


def _mac(key: bytes, payload: bytes) -> bytes:
    return hmac.new(key, payload, hashlib.sha256).digest()


def _check_key(key: Any) -> None:
    if key is not None and not (type(key) in (bytes, bytearray) and len(key) >= MIN_KEY_LEN):
        raise ValueError(f"estop: the key must be bytes of at least {MIN_KEY_LEN} bytes")


def encode_estop(cmd: EstopCommand, key: bytes | None = None) -> bytes:
    """The frame of ``cmd`` (signed with ``key`` if given). Pure."""
    _check_key(key)
    payload = msgpack.packb([ESTOP_TAG, cmd.schema, cmd.sender, cmd.event_id, cmd.command, float(cmd.issued_s),
                             cmd.repeat])
    return payload if key is None else payload + _mac(bytes(key), payload)


def decode_estop(frame: Any, key: bytes | None = None) -> EstopCommand:
    """Decode and validate one frame; raises :class:`common.messages.DecodeError` (reason in REASONS)."""
    if key is not None and not (type(key) in (bytes, bytearray) and len(key) >= MIN_KEY_LEN):
        raise DecodeError("bad_argument", f"the key must be bytes of length >= {MIN_KEY_LEN}")
    if type(frame) not in (bytes, bytearray, memoryview):
        raise DecodeError("not_bytes", f"frame must be bytes, got {type(frame).__name__}")
    frame = bytes(frame[:MAX_ESTOP_FRAME_LEN + 1])
    if len(frame) > MAX_ESTOP_FRAME_LEN:
        raise DecodeError("too_long", f"estop frame longer than {MAX_ESTOP_FRAME_LEN} bytes")
    min_len = 8 + (MAC_LEN if key is not None else 0)
    if len(frame) < min_len:
        raise DecodeError("too_short", f"estop frame of {len(frame)} bytes is shorter than {min_len}")
    payload = frame
    if key is not None:
        payload = frame[:-MAC_LEN]
        if not hmac.compare_digest(_mac(bytes(key), payload), frame[-MAC_LEN:]):
            raise DecodeError("bad_signature", "HMAC-SHA256 trailer does not match")
    try:
        arr = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True, max_str_len=256,
                              max_bin_len=64, max_array_len=16, max_map_len=16, max_ext_len=64)
    except Exception as e:
        raise DecodeError("malformed", f"not valid msgpack: {type(e).__name__}") from None
    if type(arr) is not list:
        raise DecodeError("malformed", "top level must be an array")
    if not arr:
        raise DecodeError("field_count", "empty array")
    if type(arr[0]) is not int or arr[0] != ESTOP_TAG:
        raise DecodeError("wrong_type_tag", f"type tag {arr[0]!r:.40}, expected {ESTOP_TAG}")
    if len(arr) >= 2 and (type(arr[1]) is not int or arr[1] != ESTOP_SCHEMA):
        raise DecodeError("schema_version", f"estop: schema {arr[1]!r:.40}, expected {ESTOP_SCHEMA}")
    if len(arr) != _FIELDS:
        raise DecodeError("field_count", f"estop: {len(arr)} elements, expected {_FIELDS}")
    _check_fields(arr[1:])
    _, schema, sender, event_id, command, issued_s, repeat = arr
    cmd = object.__new__(EstopCommand)
    for name, val in (("schema", schema), ("sender", sender), ("event_id", event_id), ("command", command),
                      ("issued_s", issued_s), ("repeat", repeat)):
        object.__setattr__(cmd, name, val)
    return cmd


def try_decode_estop(frame: Any, key: bytes | None = None) -> tuple[EstopCommand | None, str | None]:
    """``(cmd, None)`` or ``(None, reason)``; never raises an Exception."""
    try:
        return decode_estop(frame, key), None
    except DecodeError as e:
        return None, e.reason
    except Exception:
        return None, "malformed"


class EstopLatch:
    """A side's emergency-stop state (see the module docstring). Pure: ticks and clock readings come in."""

    __slots__ = ("active", "event_id", "clear_grace_s", "cleared_at_s", "events", "frame", "_peer_flag",
                 "_peer_epoch", "max_events")

    def __init__(self, clear_grace_s: float = 1.0, max_events: int = 1000) -> None:
        if not (clear_grace_s >= 0.0 and math.isfinite(clear_grace_s)):
            raise ValueError(f"clear_grace_s must be a finite number >= 0, got {clear_grace_s!r}")
        self.active = False
        self.event_id = 0                # last command applied (0: none)
        self.clear_grace_s = clear_grace_s
        self.cleared_at_s: float | None = None
        self.events: list[dict] = []
        self.max_events = max_events
        self.frame: bytes | None = None  # the frame of the last command applied (re-published)
        self._peer_flag = False
        self._peer_epoch: int | None = None

    def _event(self, tick: int, kind: str, source: str, event_id: int, sender: str,
               latency_ms: float | None) -> None:
        if len(self.events) < self.max_events:
            self.events.append({"tick": tick, "kind": kind, "source": source, "event_id": event_id,
                                "sender": sender, "latency_ms": latency_ms})

    def offer(self, cmd: EstopCommand, frame: bytes | None, tick: int, now_s: float) -> bool:
        """Apply ``cmd`` if it is newer than the last command applied; True if it was applied."""
        if cmd.event_id <= self.event_id:
            return False
        self.event_id = cmd.event_id
        self.frame = frame
        latency = (now_s - cmd.issued_s) * 1e3
        latency_ms = latency if 0.0 <= latency < 1e7 else None   # another host's clock: meaningless
        if cmd.command == STOP:
            if not self.active:
                self.active = True
                self._event(tick, "stop", "command", cmd.event_id, cmd.sender, latency_ms)
        else:
            if self.active:
                self.active = False
                self.cleared_at_s = now_s
                self._event(tick, "clear", "command", cmd.event_id, cmd.sender, latency_ms)
        return True

    def peer_flag(self, flag: bool, epoch: int, tick: int, now_s: float) -> None:
        """A peer state message was accepted: latch on its estop flag turning on (or on a new epoch)."""
        if epoch != self._peer_epoch:
            self._peer_epoch = epoch
            self._peer_flag = False
        if flag and not self._peer_flag and not self.active:
            in_grace = self.cleared_at_s is not None and now_s - self.cleared_at_s < self.clear_grace_s
            if not in_grace:
                self.active = True
                self._event(tick, "stop", "peer", self.event_id, "peer", None)
        self._peer_flag = flag

    def summary(self) -> dict:
        return {"active": self.active, "event_id": self.event_id or None, "events": list(self.events)}


class Estop:
    """The latch plus its channel (``publish(frame)``, ``drain() -> list[bytes]``), polled by the node loop.

    ``republish_s``: while stopped, re-send the latched command this often; ``clear_repeat_s``: after a clear,
    keep re-sending it this long; ``key``: HMAC key the frames must carry (None: unsigned)."""

    def __init__(self, channel, key: bytes | None = None, republish_s: float = 0.05, clear_repeat_s: float = 2.0,
                 clear_grace_s: float = 1.0) -> None:
        _check_key(key)
        for name, v in (("republish_s", republish_s), ("clear_repeat_s", clear_repeat_s)):
            if not (v > 0.0 and math.isfinite(v)):
                raise ValueError(f"Estop {name} must be a positive number of seconds, got {v!r}")
        self.channel = channel
        self.key = key
        self.latch = EstopLatch(clear_grace_s)
        self.republish_s = republish_s
        self.clear_repeat_s = clear_repeat_s
        self.rejects = dict.fromkeys(REASONS, 0)
        self.frames = 0
        self.forwarded = 0
        self._last_pub_s = -math.inf
        self._applied_at_s = -math.inf

    @property
    def active(self) -> bool:
        return self.latch.active

    def poll(self, tick: int, now_s: float | None = None) -> bool:
        """Apply the frames received since the last poll, forward and re-publish; True while stopped."""
        frames = self.channel.drain()
        if frames:
            now_s = time.monotonic() if now_s is None else now_s
            for f in frames:
                self.frames += 1
                cmd, reason = try_decode_estop(f, self.key)
                if cmd is None:
                    self.rejects[reason] = self.rejects.get(reason, 0) + 1
                    continue
                if self.latch.offer(cmd, bytes(f), tick, now_s):
                    self._applied_at_s = now_s
                    self._publish(self.latch.frame, now_s)     # forward to the neighbours
                    self.forwarded += 1
        if self.latch.frame is not None:
            now_s = time.monotonic() if now_s is None else now_s
            if now_s - self._last_pub_s >= self.republish_s and (
                    self.latch.active or now_s - self._applied_at_s < self.clear_repeat_s):
                self._publish(self.latch.frame, now_s)
        return self.latch.active

    def _publish(self, frame: bytes, now_s: float) -> None:
        self._last_pub_s = now_s
        try:
            self.channel.publish(frame)
        except Exception:       # a network error must not stop the loop; the re-sends retry
            pass

    def summary(self) -> dict:
        out = self.latch.summary()
        out.update({"frames_received": self.frames, "forwarded": self.forwarded,
                    "rejected_by_reason": {k: v for k, v in self.rejects.items() if v}})
        return out


class ZenohKeyChannel:
    """Publisher and subscriber on one key of an open Zenoh session (the side's own session).

    The subscriber is Zenoh's native ``RingChannel(capacity)`` (the newest ``capacity`` frames): Zenoh's threads
    never run Python for it, so a flood on the estop key cannot hold the GIL against the loop (see
    link/transport.py); ``drain`` takes the frames out with ``try_recv`` on the caller's thread. It hears only other sessions (``allowed_origin=REMOTE``: no echo of its own puts).
    ``block``: congestion control BLOCK (a tool) instead of DROP (a control loop, which must never wait).
    ``close`` undeclares both (the session stays open: its owner closes it)."""

    def __init__(self, session, key_expr: str, capacity: int = 256, block: bool = False) -> None:
        import zenoh
        self._cap = int(capacity)
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        try:        # to other sessions only: its matching status then says whether a side is there
            self._pub = session.declare_publisher(key_expr, congestion_control=cc, priority=zenoh.Priority.REAL_TIME,
                                                  express=True, allowed_destination=zenoh.Locality.REMOTE)
        except TypeError:
            self._pub = session.declare_publisher(key_expr, congestion_control=cc,
                                                  priority=zenoh.Priority.REAL_TIME, express=True)
        ring = zenoh.handlers.RingChannel(self._cap)
        try:
            self._sub = session.declare_subscriber(key_expr, ring, allowed_origin=zenoh.Locality.REMOTE)
        except TypeError:       # a binding without allowed_origin: own puts come back and are ignored
            self._sub = session.declare_subscriber(key_expr, zenoh.handlers.RingChannel(self._cap))
        self._recv = self._sub.handler.try_recv
        self.key_expr = key_expr

    def matched(self) -> bool:
        """True when some subscriber elsewhere matches the key (a side is there to hear)."""
        try:
            return bool(self._pub.matching_status.matching)
        except Exception:
            return False

    def publish(self, frame: bytes) -> None:
        self._pub.put(frame)

    def drain(self) -> list[bytes]:
        out = []
        s = self._recv()
        while s is not None:
            out.append(s.payload.to_bytes())
            if len(out) >= self._cap:
                break
            s = self._recv()
        return out

    def close(self) -> None:
        for obj in (self._sub, self._pub):
            try:
                obj.undeclare()
            except Exception:
                pass


class EstopSender:
    """Issues stop/clear commands on one session's estop key from a Zenoh session of its own (``teleop
    estop``, the demo's keys). Connects to ``connect`` (default: the slave's default listen endpoint)."""

    def __init__(self, session: str = "default", connect=("tcp/127.0.0.1:7447",), zenoh_config: str = "",
                 key: bytes | None = None, sender: str | None = None, extra_config: dict | None = None) -> None:
        import os

        import zenoh

        from link.transport import ZenohEndpointConfig, build_zenoh_config
        _check_key(key)
        self.key_expr = estop_key(session)
        self.key = key
        self.sender = sender or f"estop-{os.getpid()}"
        cfg, self.warnings = build_zenoh_config(ZenohEndpointConfig(listen=(), connect=tuple(connect),
                                                                    config_file=zenoh_config), extra_config)
        self._session = zenoh.open(cfg)
        self.channel = ZenohKeyChannel(self._session, self.key_expr, block=True)

    def send(self, command: int, repeat_s: float = 2.0, rate_hz: float = 50.0, wait_s: float = 3.0,
             stop_event=None) -> dict:
        """Issue one command and re-send it at ``rate_hz`` for ``repeat_s``; wait up to ``wait_s`` for a side
        to forward it back (the acknowledgement: a side applied it). Returns what happened."""
        if command not in _COMMANDS:
            raise ValueError(f"command must be STOP or CLEAR, got {command!r}")
        # a fresh session needs its connection and the sides' subscriptions first (Zenoh drops a put that
        # matches no known subscriber): wait for a match, up to wait_s (a TLS handshake takes ~0.1-1 s)
        t0 = time.monotonic()
        while not self.channel.matched() and time.monotonic() - t0 < wait_s:
            if stop_event is not None and stop_event.is_set():
                break
            time.sleep(0.002)
        matched_ms = (time.monotonic() - t0) * 1e3 if self.channel.matched() else None
        event_id = new_event_id()
        issued = time.monotonic()
        period = 1.0 / rate_hz
        n = 0
        ack_ms = None
        end = issued + max(repeat_s, 0.0)
        give_up = issued + max(wait_s, repeat_s)
        next_send = issued
        while True:
            now = time.monotonic()
            if (now < end and now >= next_send) or n == 0:
                next_send += period
                cmd = EstopCommand(sender=self.sender, event_id=event_id, command=command, issued_s=issued,
                                   repeat=min(n, _U31))
                try:
                    self.channel.publish(encode_estop(cmd, self.key))
                    n += 1
                except Exception:
                    pass
            for f in self.channel.drain():
                c, _ = try_decode_estop(f, self.key)
                if c is not None and c.event_id == event_id and ack_ms is None:
                    ack_ms = (time.monotonic() - issued) * 1e3
            if (now >= end and ack_ms is not None) or now >= give_up or (stop_event is not None and
                                                                           stop_event.is_set()):
                break
            time.sleep(min(period, 0.001))      # poll the acknowledgement every ms, send at rate_hz
        return {"command": _COMMANDS[command], "event_id": event_id, "sent": n, "acknowledged": ack_ms is not None,
                "ack_ms": ack_ms, "connect_ms": matched_ms}

    def close(self) -> None:
        self.channel.close()
        try:
            self._session.close()
        except Exception:
            pass
