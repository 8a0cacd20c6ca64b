"""Emergency stop: the command on the wire, the latch each side keeps, and its two channels.

Anyone who can reach a side (its host-local stop socket, or its Zenoh endpoint) can stop both sides (``teleop
estop``, the demo's ``e`` key); only an explicit clear (``teleop estop --clear``, the demo's ``c`` key) releases
them. A stopped side is in its safe state (:mod:`link.node`: the slave holds its position under its force limit,
the master fades the force it renders to zero over ``fade_ms``); after the clear it ramps back in over
``ramp_ms`` (soft start).

Command frame (key ``teleop/<session>/estop``, :func:`estop_key`; or a datagram on a side's local socket)
    A msgpack array ``[3, schema, sender, event_id, command, issued_s, repeat]``, with a key followed by
    ``HMAC-SHA256(key, payload)`` (32 bytes: the layout of :mod:`common.messages`, so the secure profile signs
    it the same way). ``event_id`` (int, ``[1, 2**63 - 1]``) names one stop or clear; the tool takes it from
    ``time.time_ns()`` when the user acts, so a later command has a greater id and supersedes an earlier one.
    ``command`` is :data:`STOP` (1) or :data:`CLEAR` (2). ``issued_s`` is the issuer's ``CLOCK_MONOTONIC``
    when the user acted (s, ``[0, 1e10]``; on one host it gives each side's reaction latency; 0 means "not on
    this clock": a stop file older than the host's boot, and no latency is logged for it). ``repeat``
    counts re-sends of the same event (``[0, 2**31 - 1]``). :func:`decode_estop` checks all of it and raises
    :class:`common.messages.DecodeError` with a reason of :data:`common.messages.REASONS`; bad frames are
    counted by reason, never raised into the loop.

Acknowledgement frame (from a side, same rules and key)
    ``[4, schema, sender, event_id, command, latched, active]``: side ``sender`` (its role) received command
    ``event_id``/``command``; after handling it the side's latch holds event ``latched`` and is stopped
    (``active`` 1) or not (0). The side *applied* the command iff ``latched == event_id`` (a greater ``latched``:
    a later command superseded it). A side acknowledges every command frame it accepts, on the channel it
    came in by: on its local socket to the sender's address, on Zenoh on the estop key (and it forwards a
    peer's acknowledgements once per distinct state, so a tool connected to one side hears both).

The latch (:class:`EstopLatch`, pure: no clock, no I/O; times are passed in)
    * a command whose ``event_id`` is greater than the last one applied is applied (stop latches, clear
      releases); the same or an older id is ignored, so re-sends and late frames change nothing;
    * a peer's state messages carry the estop flag (bit 0 of ``flags``). The flag turning on (or being on in
      the first message of a new peer epoch: a restarted peer meets a stopped one) latches the stop too
      (source ``"peer"``), so a side that missed the command (not running, or not reachable on the estop key)
      cannot run on alone. Flag edges arriving within ``clear_grace_s`` after a clear are ignored: they are
      the peer's last stopped messages still in flight (links with up to 1 s of delay);
    * every change is kept as an event ``{tick, kind, source, event_id, sender, latency_ms}`` for the
      side's summary (``kind`` stop, clear or clear_refused; ``source`` command, peer or file: a stop file, or
      a command its peer made from one, sender ``file:<role>``).

The channels (:class:`Estop`: latch + channels, polled by the loop thread itself)
    * the **host-local channel** (:class:`LocalChannel`): each side process binds a non-blocking ``AF_UNIX``
      datagram socket ``<dir>/<session>.<role>.<pid>.sock`` (``dir``: :func:`local_dir`, ``$TELEOP_ESTOP_DIR``
      or ``/tmp/teleop-estop-<uid>``, mode 0700). The loop drains it in ``poll`` itself (``poll(0)`` on the
      socket: ~1 us when empty) and answers each command on it from the same thread (a non-blocking
      ``sendto``; errors are counted, never raised). No other thread of the side is on this path, so Zenoh's
      runtime threads (SCHED_OTHER) being starved by a loaded machine cannot delay it (issue 9: 30 s over
      Zenoh under load). A directory shared between containers (a volume) makes it work across them too;
    * the **Zenoh channel** (:class:`ZenohKeyChannel`, key ``teleop/<session>/estop`` on the side's own
      session), for tools on other hosts: its subscriber is a native ring drained by ``poll`` (~0.3 us when
      empty).

    * the **stop file** (:class:`StopFile`): ``<dir>/<session>.stop`` in the same directory (:func:`stop_file_path`).
      Creating it stops both sides with no new process anywhere: ``: > <dir>/<session>.stop`` is a shell builtin
      (:func:`stop_command`, printed by ``teleop demo``), so an already open terminal stops a loaded machine as
      fast as its shell gets the CPU (issue 9: a one-shot ``teleop estop`` from an ordinary shell took seconds
      to start). The loop checks it itself on every ``every``-th poll (4: every 2 ms at the default
      ``estop_poll_ms``; a ``faccessat`` of ~2 us, none while stopped). The file is a level, never an edge: a
      side whose latch is released while the file exists latches again (source ``"file"``, event id
      ``max(st_mtime_ns, last id + 1)``, ``issued_s`` from the file's mtime, so the latency counts from when
      the shell wrote it; the kernel's coarse timestamps put the mtime up to a jiffy (~4 ms) early), and a
      clear that arrives while it exists is refused (event ``clear_refused``; the side then issues a stop newer
      than that clear, so a peer that applied the clear stops again). Removing the file does not clear
      anything: only a clear does (``teleop estop --clear`` removes the file first, then sends it). The stop
      goes through the latch and is forwarded like any command (its frame is made and signed by the side,
      sender ``file:<role>``), so the peer stops too even on another host. Only an entry owned by the side's
      own uid or by root counts (the directory is 0700 by default; in a shared one, another user's file is
      ignored and counted, as their datagrams are refused by the socket's mode 0600); any type of entry counts
      (a directory at that path stops too, with a warning: it is still there), its contents are never read.
      A side that starts while the file exists starts stopped and says so (a warning line, ``stop_file
      .present_at_start`` in its summary, the event at its first poll): the file may be a live stop of a
      session that is being restarted, and only a clear can tell the two apart.

    ``poll(tick)`` drains both, applies the commands and returns whether the stop is latched. A side forwards
    every command it newly applies, bytes unchanged (a signature stays valid): on Zenoh (Zenoh peers do not
    route between their neighbours, measured with 1.10: a tool connected to the slave is not heard by the
    master connected to the same slave, so the slave forwards to the master and vice versa; duplicates end the
    echo) and to the other sides of its session on the local directory. While stopped a side re-publishes its
    latched command on Zenoh every ``republish_s`` (a restarted peer learns the event id and can then be
    cleared), and after a clear it re-publishes the clear for ``clear_repeat_s``.
    :func:`open_side_estop` builds a side's :class:`Estop` with both channels and the stop file.

Limitations: the latency figure needs both processes on one host (one ``CLOCK_MONOTONIC``); through a
``teleop-link`` relay (``placement = "relay"``) the estop frames are not relayed, and a side not directly
connected to the tool learns the stop from its peer's flag only (one link delay later). The local channel is
open to the processes that may write into its directory (by default the same user on the host); with a key
(the secure profile) its frames must carry the HMAC like the Zenoh ones. The stop file is not signed: whoever
may write the directory can stop (never clear) the sides through it, the secure profile included.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import math
import os
import socket
import stat
import time
from typing import Any

import msgpack

from common.messages import MAC_LEN, MAX_SENDER_LEN, MIN_KEY_LEN, REASONS, DecodeError

__all__ = ["ESTOP_TAG", "ESTOP_ACK_TAG", "ESTOP_SCHEMA", "STOP", "CLEAR", "EstopCommand", "EstopAck", "EstopLatch",
           "Estop", "ZenohKeyChannel", "LocalChannel", "EstopSender", "encode_estop", "decode_estop",
           "encode_estop_ack", "decode_estop_ack", "try_decode_any", "estop_key", "new_event_id", "local_dir",
           "find_local_sides", "open_side_estop", "StopFile", "stop_file_path", "stop_command", "STOP_SUFFIX",
           "FILE_SENDER_PREFIX"]

ESTOP_TAG = 3
"""Type tag of an estop frame (after MASTER_TAG 1 and SLAVE_TAG 2 of common.messages)."""
ESTOP_ACK_TAG = 4
"""Type tag of a side's acknowledgement of an estop frame."""
ESTOP_SCHEMA = 1
"""Schema version of the estop frame; bump on any change of its layout or meaning."""
STOP = 1
CLEAR = 2
_COMMANDS = {STOP: "stop", CLEAR: "clear"}
MAX_ESTOP_FRAME_LEN = 256
_FIELDS = 7
_U63 = 2**63 - 1
_U31 = 2**31 - 1
SIDE_ROLES = ("master", "slave")
LOCAL_DIR_ENV = "TELEOP_ESTOP_DIR"
"""Environment variable naming the directory of the sides' local stop sockets (default /tmp/teleop-estop-UID)."""
LOCAL_SUFFIX = ".sock"
TOOL_PREFIX = ".tool-"
"""A tool's own (reply) socket in the directory: ``.tool-<pid>-<hex>.sock`` (never a session name: those
cannot start with a dot)."""
STOP_SUFFIX = ".stop"
"""The stop file of a session in the local directory: ``<session>.stop`` (:class:`StopFile`)."""
FILE_SENDER_PREFIX = "file:"
"""Sender of the command a side makes from its stop file (``file:<role>``): its peer labels the event ``file``."""
FILE_EVERY_POLLS = 4
"""The stop file is checked on every 4th poll: every 2 ms at the default ``estop_poll_ms`` (0.5)."""
_MAX_LOCAL_PER_POLL = 16      # datagrams taken per poll (the rest wait for the next poll: a flood cannot hold
                              # the loop; the socket's queue is short, net.unix.max_dgram_qlen, 10 by default)
_UNIX_PATH_MAX = 107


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


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class EstopAck:
    """A side's acknowledgement of one command (see the module docstring). ``applied``: its latch holds that
    very event (a stop it is stopped by, a clear it is released by)."""

    sender: str
    event_id: int
    command: int
    latched: int
    active: int
    schema: int = ESTOP_SCHEMA

    def __post_init__(self) -> None:
        _check_ack_fields([self.schema, self.sender, self.event_id, self.command, self.latched, self.active])

    @property
    def applied(self) -> bool:
        return self.latched == self.event_id

    @property
    def kind(self) -> str:
        return _COMMANDS[self.command]


def _check_ack_fields(v: list) -> None:
    schema, sender, event_id, command, latched, active = v
    if type(schema) is not int or schema != ESTOP_SCHEMA:
        raise DecodeError("schema_version", f"estop ack: schema {schema!r:.40}, expected {ESTOP_SCHEMA}")
    if type(sender) is not str:
        raise DecodeError("field_type", f"estop ack.sender: expected a str, got {type(sender).__name__}")
    if not (0 < len(sender) <= MAX_SENDER_LEN and sender.isascii() and sender.isprintable() and " " not in sender):
        raise DecodeError("bad_sender", f"estop ack.sender: must be 1..{MAX_SENDER_LEN} visible ASCII characters")
    for name, val, lo, hi in (("event_id", event_id, 1, _U63), ("command", command, STOP, CLEAR),
                              ("latched", latched, 0, _U63), ("active", active, 0, 1)):
        if type(val) is not int:
            raise DecodeError("field_type", f"estop ack.{name}: expected an int, got {type(val).__name__}")
        if not lo <= val <= hi:
            raise DecodeError("out_of_range", f"estop ack.{name}: must be in [{lo}, {hi}], got {val}")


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


def encode_estop_ack(ack: EstopAck, key: bytes | None = None) -> bytes:
    """The acknowledgement frame of ``ack`` (signed with ``key`` if given). Pure."""
    _check_key(key)
    payload = msgpack.packb([ESTOP_ACK_TAG, ack.schema, ack.sender, ack.event_id, ack.command, ack.latched,
                             ack.active])
    return payload if key is None else payload + _mac(bytes(key), payload)


def _unpack(frame: Any, key: bytes | None) -> list:
    """Length, signature and msgpack checks common to both frames: the array (not empty), or DecodeError."""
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
    return arr


def _command(arr: list) -> EstopCommand:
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


def _ack(arr: list) -> EstopAck:
    if len(arr) >= 2 and (type(arr[1]) is not int or arr[1] != ESTOP_SCHEMA):
        raise DecodeError("schema_version", f"estop ack: schema {arr[1]!r:.40}, expected {ESTOP_SCHEMA}")
    if len(arr) != _FIELDS:
        raise DecodeError("field_count", f"estop ack: {len(arr)} elements, expected {_FIELDS}")
    _check_ack_fields(arr[1:])
    _, schema, sender, event_id, command, latched, active = arr
    ack = object.__new__(EstopAck)
    for name, val in (("schema", schema), ("sender", sender), ("event_id", event_id), ("command", command),
                      ("latched", latched), ("active", active)):
        object.__setattr__(ack, name, val)
    return ack


def decode_estop(frame: Any, key: bytes | None = None) -> EstopCommand:
    """Decode and validate one command frame; raises :class:`common.messages.DecodeError` (reason in REASONS)."""
    arr = _unpack(frame, key)
    if type(arr[0]) is not int or arr[0] != ESTOP_TAG:
        raise DecodeError("wrong_type_tag", f"type tag {arr[0]!r:.40}, expected {ESTOP_TAG}")
    return _command(arr)


def decode_estop_ack(frame: Any, key: bytes | None = None) -> EstopAck:
    """Decode and validate one acknowledgement frame (DecodeError otherwise)."""
    arr = _unpack(frame, key)
    if type(arr[0]) is not int or arr[0] != ESTOP_ACK_TAG:
        raise DecodeError("wrong_type_tag", f"type tag {arr[0]!r:.40}, expected {ESTOP_ACK_TAG}")
    return _ack(arr)


def try_decode_estop(frame: Any, key: bytes | None = None) -> tuple[EstopCommand | None, str | None]:
    """``(cmd, None)`` or ``(None, reason)``; never raises an Exception."""
    try:
        return decode_estop(frame, key), None
    except DecodeError as e:
        return None, e.reason
    except Exception:
        return None, "malformed"


def try_decode_any(frame: Any, key: bytes | None = None) -> tuple[EstopCommand | EstopAck | None, str | None]:
    """A command or an acknowledgement: ``(msg, None)`` or ``(None, reason)``; never raises an Exception."""
    try:
        arr = _unpack(frame, key)
        tag = arr[0]
        if type(tag) is int and tag == ESTOP_TAG:
            return _command(arr), None
        if type(tag) is int and tag == ESTOP_ACK_TAG:
            return _ack(arr), None
        raise DecodeError("wrong_type_tag", f"type tag {tag!r:.40}, expected {ESTOP_TAG} or {ESTOP_ACK_TAG}")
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
        """Apply ``cmd`` if it is newer than the last command applied; True if it was applied. An issue time of
        0 is "not on this clock" (a stop file older than the boot): its event logs no latency."""
        if cmd.event_id <= self.event_id:
            return False
        self.event_id = cmd.event_id
        self.frame = frame
        latency = (now_s - cmd.issued_s) * 1e3
        latency_ms = latency if cmd.issued_s > 0.0 and 0.0 <= latency < 1e7 else None   # another host's clock: meaningless
        if cmd.command == STOP:
            if not self.active:
                self.active = True
                source = "file" if cmd.sender.startswith(FILE_SENDER_PREFIX) else "command"
                self._event(tick, "stop", source, cmd.event_id, cmd.sender, latency_ms)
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
    """The latch plus its channels, polled by the node loop (see the module docstring).

    ``channel``: the Zenoh channel (``publish(frame)``, ``drain() -> list[bytes]``) or None; ``local``: a
    :class:`LocalChannel` (``recv() -> [(frame, address)]``, ``reply(address, frame)``, ``send_peers(frame)``)
    or None; ``name``: this side's role, the sender of its acknowledgements (None: it sends none);
    ``republish_s``: while stopped, re-send the latched command this often (Zenoh); ``clear_repeat_s``: after a
    clear, keep re-sending it this long; ``key``: HMAC key the frames must carry (None: unsigned);
    ``stopfile``: a :class:`StopFile` (``present() -> stat_result | None``, ``every``) or None."""

    def __init__(self, channel, key: bytes | None = None, republish_s: float = 0.05, clear_repeat_s: float = 2.0,
                 clear_grace_s: float = 1.0, local=None, name: str | None = None, stopfile=None) -> None:
        _check_key(key)
        for n, v in (("republish_s", republish_s), ("clear_repeat_s", clear_repeat_s)):
            if not (v > 0.0 and math.isfinite(v)):
                raise ValueError(f"Estop {n} must be a positive number of seconds, got {v!r}")
        if name is not None and not (0 < len(name) <= MAX_SENDER_LEN and name.isascii() and name.isprintable()
                                     and " " not in name):
            raise ValueError(f"Estop name must be 1..{MAX_SENDER_LEN} visible ASCII characters, got {name!r}")
        self.channel = channel
        self.local = local
        self.name = name
        self.key = key
        self.latch = EstopLatch(clear_grace_s)
        self.republish_s = republish_s
        self.clear_repeat_s = clear_repeat_s
        self.rejects = dict.fromkeys(REASONS, 0)
        self.frames = 0
        self.local_frames = 0
        self.forwarded = 0
        self.acks_sent = 0
        self.acks_received = 0
        self.acks_forwarded = 0
        self.warnings: list[str] = []
        self._fwd_acks: dict[str, tuple] = {}
        self._last_pub_s = -math.inf
        self._applied_at_s = -math.inf
        self.stopfile = stopfile
        self._file_every = max(1, int(getattr(stopfile, "every", 1)))
        self._file_count = self._file_every - 1     # the first poll checks the file (a stale one: tick 0)
        self.file_stops = 0
        self.clears_refused = 0
        self._refused_id = 0

    @property
    def active(self) -> bool:
        return self.latch.active

    def poll(self, tick: int, now_s: float | None = None) -> bool:
        """Apply the frames received since the last poll (local channel first), forward, acknowledge and
        re-publish; True while stopped. Never raises for anything a frame or a channel does."""
        local = self.local
        if local is not None:
            items = local.recv()
            if items:
                now_s = time.monotonic() if now_s is None else now_s
                for f, addr in items:
                    self.local_frames += 1
                    self._frame(f, tick, now_s, addr)
        frames = self.channel.drain() if self.channel is not None else ()
        if frames:
            now_s = time.monotonic() if now_s is None else now_s
            for f in frames:
                self._frame(f, tick, now_s, None)
        if self.stopfile is not None:
            self._file_count += 1
            if self._file_count >= self._file_every:
                self._file_count = 0
                if not self.latch.active:              # nothing to check while stopped: a clear checks it
                    st = self.stopfile.present()
                    if st is not None:
                        now_s = time.monotonic() if now_s is None else now_s
                        self._file_stop(st, tick, now_s)
        if self.latch.frame is not None and self.channel is not None:
            now_s = time.monotonic() if now_s is None else now_s
            if now_s - self._last_pub_s >= self.republish_s and (
                    self.latch.active or now_s - self._applied_at_s < self.clear_repeat_s):
                self._publish(self.latch.frame, now_s)
        return self.latch.active

    def _frame(self, f, tick: int, now_s: float, addr) -> None:
        """One frame from the local socket (``addr``: the sender's address, "" if unnamed) or Zenoh (None)."""
        self.frames += 1
        msg, reason = try_decode_any(f, self.key)
        if msg is None:
            self.rejects[reason] = self.rejects.get(reason, 0) + 1
            return
        if type(msg) is EstopAck:
            self.acks_received += 1
            if addr is None and msg.sender != self.name:
                self._forward_ack(msg, f, now_s)
            return
        if msg.command == CLEAR and self.stopfile is not None and msg.event_id > self.latch.event_id:
            st = self.stopfile.present()
            if st is not None:                         # the stop file is there: a clear cannot release it
                if msg.event_id != self._refused_id:
                    self._refused_id = msg.event_id
                    self.clears_refused += 1
                    self.latch._event(tick, "clear_refused", "file", msg.event_id, msg.sender, None)
                    self._file_stop(st, tick, now_s, after=msg.event_id)   # newer than the clear: the peer
                self._ack(msg, addr)                                        # stops again if it applied it
                return
        self._apply(msg, bytes(f), tick, now_s)
        self._ack(msg, addr)

    def _apply(self, msg: EstopCommand, frame: bytes, tick: int, now_s: float) -> None:
        """Offer ``msg`` to the latch; forward it when it was applied."""
        if self.latch.offer(msg, frame, tick, now_s):
            self._applied_at_s = now_s
            self.forwarded += 1
            if self.channel is not None:
                self._publish(self.latch.frame, now_s)     # forward to the Zenoh neighbours
            if self.local is not None:
                self.local.send_peers(self.latch.frame)   # and to the other sides on this host

    def _file_stop(self, st, tick: int, now_s: float, after: int = 0) -> None:
        """Latch the stop the stop file asks for (``st``: its lstat), as a command of this side's own making
        (sender ``file:<role>``, signed with the key), forwarded like any other; ``after``: an event id it
        must supersede (a refused clear)."""
        try:
            age_s = max(0.0, (time.time_ns() - st.st_mtime_ns) * 1e-9)   # mtime: the wall clock
            # a file older than this clock's origin (the host booted since it was written) cannot be placed
            # on it: the stop is sent as issued at 0 ("not on this clock"), and no latency is logged for it
            issued = min(max(0.0, now_s - age_s), 1e10) if not after else min(now_s, 1e10)
            eid = min(max(int(st.st_mtime_ns), self.latch.event_id + 1, after + 1, 1), _U63)
            cmd = EstopCommand(sender=FILE_SENDER_PREFIX + (self.name or "side"), event_id=eid, command=STOP,
                               issued_s=float(issued))
            frame = encode_estop(cmd, self.key)
        except Exception:       # cannot happen for a valid name; the loop must not die of it
            return
        self.file_stops += 1
        self._apply(cmd, frame, tick, now_s)

    def _ack(self, msg: EstopCommand, addr) -> None:
        """Tell the sender (``addr``: local socket address, None: Zenoh) what this side now holds."""
        if self.name is None or (addr is not None and (not addr or self.local.is_side(addr))):
            return      # no name, an unnamed local sender, or a peer side's forward: nobody to tell
        try:
            ack = encode_estop_ack(EstopAck(sender=self.name, event_id=msg.event_id, command=msg.command,
                                            latched=self.latch.event_id, active=int(self.latch.active)), self.key)
        except Exception:
            return
        self.acks_sent += 1
        if addr is None:
            try:
                self.channel.publish(ack)
            except Exception:
                pass
        else:
            self.local.reply(addr, ack)

    def _forward_ack(self, ack: EstopAck, frame, now_s: float) -> None:
        """A peer's acknowledgement heard on Zenoh: pass it on once per distinct state (the tool may be
        connected to this side only)."""
        state = (ack.event_id, ack.latched, ack.active)
        if self._fwd_acks.get(ack.sender) == state or self.channel is None:
            return
        if len(self._fwd_acks) >= 8:
            self._fwd_acks.clear()
        self._fwd_acks[ack.sender] = state
        self.acks_forwarded += 1
        try:
            self.channel.publish(bytes(frame))
        except Exception:
            pass

    def _publish(self, frame: bytes, now_s: float) -> None:
        self._last_pub_s = now_s
        try:
            self.channel.publish(frame)
        except Exception:       # a network error must not stop the loop; the re-sends retry
            pass

    def summary(self) -> dict:
        out = self.latch.summary()
        out.update({"frames_received": self.frames, "forwarded": self.forwarded, "acks_sent": self.acks_sent,
                    "acks_received": self.acks_received, "acks_forwarded": self.acks_forwarded,
                    "rejected_by_reason": {k: v for k, v in self.rejects.items() if v},
                    "local": self.local.summary() if self.local is not None else None,
                    "stop_file": (dict(self.stopfile.summary(), stops=self.file_stops,
                                       clears_refused=self.clears_refused)
                                  if self.stopfile is not None else None)})
        if self.local is not None:
            out["local"]["frames"] = self.local_frames
        return out

    def close(self) -> None:
        """Remove the local socket and undeclare the Zenoh channel (the session stays open). Idempotent."""
        for ch in (self.local, self.channel):
            if ch is not None and hasattr(ch, "close"):
                try:
                    ch.close()
                except Exception:
                    pass


# ---------------------------------------------------------------------------------------- the local channel
def local_dir(directory: str | os.PathLike | None = None) -> str:
    """The directory of the local stop sockets: ``directory``, else ``$TELEOP_ESTOP_DIR``, else
    ``/tmp/teleop-estop-<euid>``. (teleop/estop.py has the same rule without importing this module.)"""
    if directory:
        return os.fspath(directory)
    return os.environ.get(LOCAL_DIR_ENV) or f"/tmp/teleop-estop-{os.geteuid()}"


def _side_name(session: str, role: str, pid: int) -> str:
    return f"{session}.{role}.{pid}{LOCAL_SUFFIX}"


def _parse_side_name(name: str, session: str) -> tuple[str, int] | None:
    """``(role, pid)`` if ``name`` is a side socket of ``session``."""
    if not (name.startswith(session + ".") and name.endswith(LOCAL_SUFFIX)):
        return None
    rest = name[len(session) + 1:-len(LOCAL_SUFFIX)].split(".")
    if len(rest) != 2 or rest[0] not in SIDE_ROLES or not rest[1].isdigit():
        return None
    return rest[0], int(rest[1])


def find_local_sides(session: str, directory: str | os.PathLike | None = None) -> list[tuple[str, int, str]]:
    """``(role, pid, path)`` of every side socket of ``session`` in the directory (stale ones included)."""
    d = local_dir(directory)
    try:
        names = os.listdir(d)
    except OSError:
        return []
    out = []
    for n in sorted(names):
        rp = _parse_side_name(n, session)
        if rp is not None:
            out.append((rp[0], rp[1], os.path.join(d, n)))
    return out


def _prepare_dir(d: str, default: bool) -> None:
    try:
        os.makedirs(d, mode=0o700, exist_ok=True)
    except OSError as e:
        raise OSError(f"cannot create {d}: {e.strerror or e}") from None
    st = os.lstat(d)
    if not stat.S_ISDIR(st.st_mode):
        raise OSError(f"{d} is not a directory")
    if default and (st.st_uid != os.geteuid() or st.st_mode & 0o077):
        raise OSError(f"{d} must belong to uid {os.geteuid()} with mode 0700 (it has uid {st.st_uid}, mode "
                      f"{oct(st.st_mode & 0o777)[2:]}); remove it or set {LOCAL_DIR_ENV}")


def _is_stale(path: str) -> bool:
    """Nobody is bound to the socket file ``path`` (a side killed without removing it)."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        s.connect(path)
        return False
    except ConnectionRefusedError:
        return True
    except OSError:
        return False
    finally:
        s.close()


class LocalChannel:
    """A side's host-local stop socket: a bound, non-blocking ``AF_UNIX`` datagram socket
    ``<dir>/<session>.<role>.<pid>.sock`` (mode 0600), read and answered by the loop thread itself.

    ``recv()`` returns the waiting datagrams with their senders' addresses (up to 16 per call; ~1 us when
    none: a ``poll(0)`` on the socket); ``reply(addr, frame)`` and ``send_peers(frame)`` send without blocking
    and count failures instead of raising. ``close()`` removes the socket file. Raises OSError (or
    ConfigError for a bad session name) when the socket cannot be made."""

    def __init__(self, session: str, role: str, directory: str | os.PathLike | None = None) -> None:
        import select
        estop_key(session)                   # validates the session name
        if role not in SIDE_ROLES:
            raise ValueError(f"role must be one of {', '.join(SIDE_ROLES)}, got {role!r}")
        self.session, self.role = session, role
        self.dir = local_dir(directory)
        default = not directory and not os.environ.get(LOCAL_DIR_ENV)
        self.path = os.path.join(self.dir, _side_name(session, role, os.getpid()))
        if len(os.fsencode(self.path)) > _UNIX_PATH_MAX:
            raise OSError(f"socket path {self.path!r} is longer than {_UNIX_PATH_MAX} bytes")
        _prepare_dir(self.dir, default)
        for r, _pid, p in find_local_sides(session, self.dir):      # a killed earlier side's file
            if r == role and (p == self.path or _is_stale(p)):
                try:
                    os.unlink(p)
                except OSError:
                    pass
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            old = os.umask(0o177)
            try:
                self._sock.bind(self.path)
            finally:
                os.umask(old)
            self._sock.setblocking(False)
        except OSError:
            self._sock.close()
            raise
        self._poller = select.poll()
        self._poller.register(self._sock.fileno(), select.POLLIN)
        self._poll = self._poller.poll
        self._recvfrom = self._sock.recvfrom
        self._sendto = self._sock.sendto
        self._peers: list[str] = []
        self.received = 0
        self.replies = 0
        self.send_errors = 0
        self.recv_errors = 0
        self.peer_sends = 0
        self._closed = False

    def recv(self) -> list:
        if not self._poll(0):
            return ()
        out = []
        rf = self._recvfrom
        try:
            while len(out) < _MAX_LOCAL_PER_POLL:
                f, addr = rf(MAX_ESTOP_FRAME_LEN + 1)
                out.append((f, addr if isinstance(addr, str) else ""))
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self.recv_errors += 1     # none expected on a datagram socket: counted, never raised
        self.received += len(out)
        return out

    def is_side(self, addr: str) -> bool:
        """True when ``addr`` is a side socket of this session: its forward needs no acknowledgement."""
        return _parse_side_name(os.path.basename(addr), self.session) is not None

    def reply(self, addr: str, frame: bytes) -> bool:
        try:
            self._sendto(frame, socket.MSG_DONTWAIT, self._local_addr(addr))
            self.replies += 1
            return True
        except OSError:
            self.send_errors += 1
            return False

    def _local_addr(self, addr: str) -> str:
        """The sender's socket as this process sees it. A sender that shares the directory through another mount
        (the host's `teleop estop` writing into a compose side's /estop) gives its own path, which does not
        exist here; the same name in this side's directory is that socket (only names in this directory are
        tried, so a reply never goes anywhere else)."""
        if not addr or os.path.dirname(addr) == self.dir or os.path.exists(addr):
            return addr
        mine = os.path.join(self.dir, os.path.basename(addr))
        return mine if os.path.exists(mine) else addr

    def send_peers(self, frame: bytes) -> int:
        """Send ``frame`` to every other side socket of the session in the directory; the number reached."""
        n = 0
        for _role, _pid, p in find_local_sides(self.session, self.dir):
            if p == self.path:
                continue
            try:
                self._sendto(frame, socket.MSG_DONTWAIT, p)
                n += 1
            except OSError:
                self.send_errors += 1
        self.peer_sends += n
        return n

    def summary(self) -> dict:
        return {"path": self.path, "received": self.received, "replies": self.replies,
                "peer_sends": self.peer_sends, "send_errors": self.send_errors, "recv_errors": self.recv_errors}

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._sock.close()
        finally:
            try:
                os.unlink(self.path)
            except OSError:
                pass


def stop_file_path(session: str, directory: str | os.PathLike | None = None) -> str:
    """``<dir>/<session>.stop``: the session's stop file (``dir`` as :func:`local_dir`; the session name is
    validated, so the name cannot leave the directory)."""
    estop_key(session)
    return os.path.join(local_dir(directory), session + STOP_SUFFIX)


def stop_command(session: str, directory: str | os.PathLike | None = None) -> str:
    """The shell command that stops both sides of ``session`` with no process start: ``: > PATH`` (``:`` and
    the redirection are builtins of every POSIX shell; PATH quoted for it)."""
    import shlex
    return ": > " + shlex.quote(stop_file_path(session, directory))


def _ago(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.1f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


class StopFile:
    """The session's stop file ``<dir>/<session>.stop`` (see the module docstring), checked by the loop.

    ``present()``: the entry's ``lstat`` if it is there and counts as a stop (owned by this process's euid or
    by root), else None; never raises. Its cost: one ``faccessat`` (~2 us) when the file is absent, an
    ``lstat`` more when it is there. ``every``: :class:`Estop` calls it on every ``every``-th poll.
    ``warnings``: what was found at start (the file already there, an entry that is not a regular file,
    another user's file, a directory others may write). Raises OSError (ConfigError: a bad session name) when
    the directory cannot be used."""

    def __init__(self, session: str, directory: str | os.PathLike | None = None,
                 every: int = FILE_EVERY_POLLS) -> None:
        self.path = stop_file_path(session, directory)
        self.session = session
        self.dir = os.path.dirname(self.path)
        if not (isinstance(every, int) and every >= 1):
            raise ValueError(f"StopFile every must be an int >= 1, got {every!r}")
        self.every = every
        _prepare_dir(self.dir, not directory and not os.environ.get(LOCAL_DIR_ENV))
        self._uids = (os.geteuid(), 0)
        self._access = os.access
        self._lstat = os.lstat
        self.checks = 0
        self.seen = 0
        self.foreign = 0
        self.errors = 0
        self.last_problem: str | None = None
        self.warnings: list[str] = []
        self.present_at_start = False
        st = os.stat(self.dir)
        if st.st_mode & 0o022:
            self.warnings.append(f"the stop-file directory {self.dir} is writable by other users (mode "
                                 f"{oct(st.st_mode & 0o7777)[2:]}): a file another user puts at {self.path} is "
                                 f"ignored, and with it there ': >' of this user cannot stop through it (the "
                                 f"file keeps its owner); use a directory of mode 0700")
        clear = f"'teleop estop --clear --session {session}' removes it and releases both sides"
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        except OSError as e:
            self.warnings.append(f"cannot check the stop file {self.path} ({e.strerror or e}): stops through it "
                                 f"may not be seen")
            return
        if st.st_uid not in self._uids:
            self.warnings.append(f"{self.path} belongs to uid {st.st_uid}: ignored (only uid {os.geteuid()} or root "
                                 f"may stop this side through it); remove it, or ': >' of this user cannot stop "
                                 f"through it")
            return
        self.present_at_start = True
        age = _ago(max(0.0, time.time() - st.st_mtime))
        what = ("a directory, not a file, but it still counts" if stat.S_ISDIR(st.st_mode) else
                "not a regular file, but it still counts" if not stat.S_ISREG(st.st_mode) else "there")
        how = (f"remove it (rmdir {self.path}), then clear with 'teleop estop --clear --session {session}'"
               if stat.S_ISDIR(st.st_mode) else clear)
        self.warnings.append(f"the emergency-stop file {self.path} is {what} (written {age} ago, maybe by an "
                             f"earlier run): this side starts STOPPED and stays stopped until a clear; {how}")

    def present(self):
        """The stop file's lstat when it is there and counts, else None (never raises)."""
        self.checks += 1
        if not self._access(self.path, os.F_OK, follow_symlinks=False):
            return None
        try:
            st = self._lstat(self.path)
        except OSError as e:             # removed in between, or the directory changed: not a stop now
            if not isinstance(e, FileNotFoundError):
                self.errors += 1
                self.last_problem = f"cannot check {self.path}: {e.strerror or e}"
            return None
        if st.st_uid not in self._uids:
            self.foreign += 1
            self.last_problem = f"{self.path} belongs to uid {st.st_uid}: ignored"
            return None
        self.seen += 1
        return st

    def summary(self) -> dict:
        return {"path": self.path, "every_polls": self.every, "present_at_start": self.present_at_start,
                "checks": self.checks, "seen": self.seen, "foreign_ignored": self.foreign, "errors": self.errors,
                "last_problem": self.last_problem}


def open_side_estop(session: str, role: str, zenoh_session, key: bytes | None = None,
                    directory: str | os.PathLike | None = None) -> Estop:
    """A side process's :class:`Estop`: the Zenoh channel on ``teleop/<session>/estop`` of its own session
    (``zenoh_session``; None: none), its local socket (see :class:`LocalChannel`) and the session's stop file
    (:class:`StopFile`), acknowledging as ``role``. A local socket or stop file that cannot be used is a
    warning (``estop.warnings``), not an error: the side then hears stops over the rest. A stop file already
    there is a warning too: the side starts stopped. Call ``estop.close()`` when the side ends (removes the
    socket file; never the stop file)."""
    import atexit
    channel = ZenohKeyChannel(zenoh_session, estop_key(session)) if zenoh_session is not None else None
    warnings = []
    try:
        local = LocalChannel(session, role, directory)
    except (OSError, ValueError) as e:
        local = None
        warnings.append(f"no host-local emergency-stop socket ({e}): stops reach this side over Zenoh only, "
                        f"which a loaded machine can delay by seconds")
    try:
        stopfile = StopFile(session, directory)
        warnings += stopfile.warnings
    except (OSError, ValueError) as e:
        stopfile = None
        warnings.append(f"no emergency-stop file ({e}): ': > {local_dir(directory)}/{session}{STOP_SUFFIX}' does "
                        f"not stop this side")
    est = Estop(channel, key=key, local=local, name=role, stopfile=stopfile)
    est.warnings = warnings
    if local is not None:
        atexit.register(local.close)
    return est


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
             stop_event=None, event_id: int | None = None, issued_s: float | None = None, on_ack=None,
             expect=SIDE_ROLES) -> dict:
        """Issue one command and re-send it at ``rate_hz`` for ``repeat_s``; wait up to ``wait_s`` for the
        sides' acknowledgements (a side's ack frame; from sides without them, its forward of the command
        back). ``event_id``/``issued_s``: the command's (default: now); ``on_ack(role, entry)`` is called for
        each side's first acknowledgement. Returns what happened: ``acknowledged`` (some side applied it),
        ``both`` (every role of ``expect`` applied it), ``sides`` ({role: {ack_ms, applied, active, latched}})."""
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
        event_id = new_event_id() if event_id is None else event_id
        issued = time.monotonic() if issued_s is None else issued_s
        period = 1.0 / rate_hz
        n = 0
        echo_ms = None
        sides: dict[str, dict] = {}
        start = time.monotonic()
        end = start + max(repeat_s, 0.0)
        give_up = start + max(wait_s, repeat_s)
        next_send = start
        while True:
            now = time.monotonic()
            if (now < end and now >= next_send) or n == 0 or (now >= next_send and not self._all(sides, expect)):
                next_send += period
                cmd = EstopCommand(sender=self.sender, event_id=event_id, command=command, issued_s=issued,
                                   repeat=min(n, _U31))
                try:
                    self.channel.publish(encode_estop(cmd, self.key))
                    n += 1
                except Exception:
                    pass
            for f in self.channel.drain():
                m, _ = try_decode_any(f, self.key)
                if m is None or m.event_id != event_id:
                    continue
                if type(m) is EstopAck:
                    e = sides.get(m.sender)
                    if e is None or (m.applied and not e["applied"]):
                        e = sides[m.sender] = {"ack_ms": (time.monotonic() - issued) * 1e3, "applied": m.applied,
                                               "active": bool(m.active), "latched": m.latched, "via": "zenoh"}
                        if on_ack is not None:
                            on_ack(m.sender, e)
                elif echo_ms is None:
                    echo_ms = (time.monotonic() - issued) * 1e3
            if (now >= end and self._all(sides, expect)) or now >= give_up or (stop_event is not None and
                                                                               stop_event.is_set()):
                break
            time.sleep(min(period, 0.001))      # poll the acknowledgements every ms, send at rate_hz
        applied = [e["ack_ms"] for e in sides.values() if e["applied"]]
        ack_ms = min(applied) if applied else echo_ms
        return {"command": _COMMANDS[command], "event_id": event_id, "issued_s": issued, "sent": n,
                "acknowledged": ack_ms is not None, "ack_ms": ack_ms, "connect_ms": matched_ms,
                "both": self._all(sides, expect), "sides": sides, "echo_ms": echo_ms}

    @staticmethod
    def _all(sides: dict, expect) -> bool:
        return all(r in sides and sides[r]["applied"] for r in expect)

    def close(self) -> None:
        self.channel.close()
        try:
            self._session.close()
        except Exception:
            pass
