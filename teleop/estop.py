"""``teleop estop``: stop both sides of a running session at once; ``teleop estop --clear`` releases them.

    teleop estop [--session NAME] [--connect ENDPOINT] [--zenoh-config FILE] [--repeat-s S] [--wait-s S]
                 [--secure DIR] [--local-dir DIR] [--no-local] [--json]
    teleop estop --clear [...]
    teleop estop --console [--session NAME] [...]   # stay armed on this terminal: e stops, c clears
    python -m teleop.estop [...]            # the same without the teleop command line's start-up

A stop must not wait for CPU that the control loops (SCHED_FIFO 80, one per CPU) and other busy processes
leave over (issue 9: 38 s under load over Zenoh). So the tool, first thing, raises itself to SCHED_FIFO
:data:`PRIORITY` (90, above the loops; a warning says so when it may not) and then, with nothing imported but
the standard library's C modules, sends the command as a datagram to every side of the session on this host:
each side process binds ``<dir>/<session>.<role>.<pid>.sock`` (:mod:`link.estop`; ``dir`` is ``--local-dir``,
``$TELEOP_ESTOP_DIR`` or ``/tmp/teleop-estop-<uid>``) and its loop thread polls it itself every 0.5 ms and
answers from the same thread. No Zenoh thread, of the tool or of a side, is on that path.

Zenoh (``teleop/<session>/estop``, reaching a side's endpoint ENDPOINT, default ``tcp/127.0.0.1:7447``) is used
too when a side must be reached elsewhere: when ``--connect`` is given, or when a side of the session is not
found on this host (``--no-local``: Zenoh only). Its thread runs at SCHED_OTHER nice -15 (above ordinary
processes, never above the loops: it imports zenoh and opens a session, too much work to take from the
loops), so the local stop never waits for it.

The frames are those of :mod:`link.estop` (signed with ``hmac.key`` of ``--secure DIR``; over Zenoh with the
operator's TLS identity too). The command is re-sent at 50 Hz for ``--repeat-s`` and, until both sides have
applied it, up to ``--wait-s``. Each side acknowledges it (from its loop thread, on the channel it came by);
the tool prints which sides applied it and how long after it was issued (as soon as both have), so a stop
reported as applied by both sides was applied by both. A stopped side holds (slave) or fades its force out
(master) and stays stopped until a clear, which must be given explicitly; the sides also forward the command
to each other and re-send it among themselves while they stay stopped.

The **stop file** is the other way to stop from a terminal, with no process start at all: ``: > <dir>/<session>
.stop`` (a shell builtin; ``teleop demo`` prints it) in the same directory. Each side's loop checks that file
every 2 ms and latches a stop while it is there (:class:`link.estop.StopFile`); removing it clears nothing.
``--clear`` removes it first and then sends the clear (a clear the sides get while the file is still there is
refused: they stay stopped); it refuses to send the clear, exit 1, when the file cannot be removed (a
directory at that path, no permission), since the sides would stay stopped anyway. A side started while the
file is there starts stopped and says so.

Exit codes: 0 both sides applied it, 1 not both did within ``--wait-s`` (the message says which did), 2 a
usage or configuration error.

This module imports only ``os``, ``sys``, ``time`` and, on use, ``_socket``, ``select`` and ``_struct`` (the
frames are encoded here by hand, byte for byte as :func:`link.estop.encode_estop`; HMAC-SHA256 from the
built-in ``_sha256``), so that ``python -I -S teleop/estop.py`` works as well: everything else (argparse for
``--help``, zenoh, :mod:`link.estop`) is imported only when needed, after the local stop is out.
"""

from __future__ import annotations

import os
import sys
import time

PRIORITY = 90
"""SCHED_FIFO priority of the tool and of the demo's key thread: above the control loops (80)."""
ZENOH_NICE = -15
"""The Zenoh part's thread: SCHED_OTHER at this nice value (ahead of ordinary processes, below the loops)."""
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
STOP, CLEAR = 1, 2
ROLES = ("master", "slave")
LOCAL_DIR_ENV = "TELEOP_ESTOP_DIR"
ESTOP_TAG, ACK_TAG, SCHEMA = 3, 4, 1
MAC_LEN = 32
_U63 = 2**63 - 1
_U31 = 2**31 - 1
_SUFFIX = ".sock"
STOP_SUFFIX = ".stop"
_TOOL_PREFIX = ".tool-"
_NAMES = {STOP: "stop", CLEAR: "clear"}
_SESSION_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-")


class UsageError(Exception):
    """A bad flag or value (exit 2)."""


# ----------------------------------------------------------------------------------------------- priority
def raise_priority(priority: int = PRIORITY,
                   cost: str = "the stop competes with every other process for the CPU the control loops "
                               "leave, and a loaded machine can delay it") -> str | None:
    """Put the calling thread under SCHED_FIFO ``priority`` (Linux: ``sched_setscheduler(0)`` is per thread;
    threads it starts inherit it). None when done, else a warning saying why not and what it costs (``cost``)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return None
    except (AttributeError, OSError) as e:
        why = getattr(e, "strerror", None) or str(e) or type(e).__name__
        return (f"cannot run at SCHED_FIFO {priority} ({why}): {cost}; run it as root, with "
                f"CAP_SYS_NICE, or with an rtprio limit of at least {priority} (limits.conf / ulimit -r)")


def current_policy():
    """The calling thread's (policy, priority), to give back with :func:`restore_policy`."""
    try:
        return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    except (AttributeError, OSError):
        return None


def restore_policy(saved) -> None:
    """Back to what :func:`current_policy` saw (a caller in this process, e.g. a test, must not stay at FIFO)."""
    if saved is None:
        return
    try:
        os.sched_setscheduler(0, saved[0], os.sched_param(saved[1]))
    except (AttributeError, OSError):
        pass


def lower_to_nice(nice: int = ZENOH_NICE) -> None:
    """The calling thread back to SCHED_OTHER at ``nice`` (best effort: the Zenoh part's thread)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    try:
        import threading
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except (AttributeError, OSError):
        pass


# ----------------------------------------------------------------------------------- frames (no msgpack)
def _uint(n: int) -> bytes:
    if n < 0x80:
        return bytes((n,))
    if n < 0x100:
        return b"\xcc" + n.to_bytes(1, "big")
    if n < 0x10000:
        return b"\xcd" + n.to_bytes(2, "big")
    if n < 0x100000000:
        return b"\xce" + n.to_bytes(4, "big")
    return b"\xcf" + n.to_bytes(8, "big")


def _str(s: str) -> bytes:
    b = s.encode("ascii")
    n = len(b)
    if n < 32:
        return bytes((0xA0 | n,)) + b
    return b"\xd9" + bytes((n,)) + b


def _sha256(data: bytes) -> bytes:
    try:
        from _sha256 import sha256
    except ImportError:                       # a build without the built-in module
        from hashlib import sha256
    return sha256(data).digest()


def hmac_sha256(key: bytes, msg: bytes) -> bytes:
    """RFC 2104 HMAC with SHA-256 (the built-in hash: no OpenSSL to load); equal to ``hmac.new(key, msg,
    hashlib.sha256).digest()``."""
    key = bytes(key)
    if len(key) > 64:
        key = _sha256(key)
    key = key.ljust(64, b"\0")
    return _sha256(bytes(b ^ 0x5C for b in key) + _sha256(bytes(b ^ 0x36 for b in key) + msg))


def encode_command(sender: str, event_id: int, command: int, issued_s: float, repeat: int = 0,
                   key: bytes | None = None) -> bytes:
    """The command frame, byte for byte as :func:`link.estop.encode_estop` makes it."""
    from _struct import pack
    payload = (b"\x97" + _uint(ESTOP_TAG) + _uint(SCHEMA) + _str(sender) + _uint(event_id) + _uint(command)
               + b"\xcb" + pack(">d", float(issued_s)) + _uint(repeat))
    return payload if key is None else payload + hmac_sha256(key, payload)


def _read_uint(b: bytes, i: int) -> tuple[int, int]:
    t = b[i]
    if t < 0x80:
        return t, i + 1
    n = {0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8}.get(t)
    if n is None:
        raise ValueError("not an unsigned int")
    return int.from_bytes(b[i + 1:i + 1 + n], "big"), i + 1 + n


def decode_ack(frame: bytes, key: bytes | None = None) -> tuple[str, int, int, int, int] | None:
    """A side's acknowledgement ``[4, 1, sender, event_id, command, latched, active]`` (link.estop's
    ``encode_estop_ack``) as ``(sender, event_id, command, latched, active)``; None for anything else (a bad
    signature included)."""
    try:
        if not 8 <= len(frame) <= 256:
            return None
        payload = frame
        if key is not None:
            from _operator import _compare_digest
            payload = frame[:-MAC_LEN]
            if len(frame) < 8 + MAC_LEN or not _compare_digest(hmac_sha256(key, payload), frame[-MAC_LEN:]):
                return None
        if payload[0] != 0x97:
            return None
        tag, i = _read_uint(payload, 1)
        schema, i = _read_uint(payload, i)
        if tag != ACK_TAG or schema != SCHEMA:
            return None
        t = payload[i]
        if 0xA0 <= t <= 0xBF:
            n, i = t & 0x1F, i + 1
        elif t == 0xD9:
            n, i = payload[i + 1], i + 2
        else:
            return None
        sender = payload[i:i + n].decode("ascii")
        i += n
        event_id, i = _read_uint(payload, i)
        command, i = _read_uint(payload, i)
        latched, i = _read_uint(payload, i)
        active, i = _read_uint(payload, i)
        if i != len(payload) or command not in _NAMES or active not in (0, 1) or not sender.isprintable():
            return None
        return sender, event_id, command, latched, active
    except (IndexError, ValueError, UnicodeDecodeError):
        return None


# ----------------------------------------------------------------------------------------- local channel
def local_dir(directory: str | None = None) -> str:
    """As :func:`link.estop.local_dir`: ``directory``, ``$TELEOP_ESTOP_DIR``, else ``/tmp/teleop-estop-<euid>``."""
    if directory:
        return os.fspath(directory)
    return os.environ.get(LOCAL_DIR_ENV) or f"/tmp/teleop-estop-{os.geteuid()}"


def find_sides(session: str, directory: str | None = None) -> list[tuple[str, int, str]]:
    """``(role, pid, path)`` of every side socket of ``session`` in the directory."""
    d = local_dir(directory)
    try:
        names = os.listdir(d)
    except OSError:
        return []
    out = []
    pre = session + "."
    for n in sorted(names):
        if not (n.startswith(pre) and n.endswith(_SUFFIX)):
            continue
        rest = n[len(pre):-len(_SUFFIX)].split(".")
        if len(rest) == 2 and rest[0] in ROLES and rest[1].isdigit():
            out.append((rest[0], int(rest[1]), os.path.join(d, n)))
    return out


def stop_file_path(session: str, directory: str | None = None) -> str:
    """As :func:`link.estop.stop_file_path`: ``<dir>/<session>.stop`` (``session`` checked by the caller)."""
    return os.path.join(local_dir(directory), session + STOP_SUFFIX)


def remove_stop_file(session: str, directory: str | None = None) -> dict:
    """Before a clear: remove the session's stop file (the sides refuse a clear while it is there).
    ``{path, removed, warning, error}``: ``error`` (the clear must not be sent) when something the sides count
    as a stop stays there: a directory, or a file this user may not remove; ``warning`` for another user's
    file, which the sides ignore anyway."""
    import stat
    path = stop_file_path(session, directory)
    out = {"path": path, "removed": False, "warning": None, "error": None}
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return out
    except OSError as e:
        out["error"] = (f"cannot check the stop file {path} ({e.strerror or e}); the sides stay stopped while it is "
                        f"there")
        return out
    ours = st.st_uid in (os.geteuid(), 0)
    if stat.S_ISDIR(st.st_mode):
        if ours:
            out["error"] = (f"{path} is a directory, not a stop file; the sides count it as a stop and refuse "
                            f"a clear while it is there: remove it (rmdir {path}) and clear again")
        else:
            out["warning"] = f"{path} is a directory of uid {st.st_uid}: the sides ignore it (not removed)"
        return out
    try:
        os.unlink(path)
        out["removed"] = True
    except FileNotFoundError:
        pass
    except OSError as e:
        if ours:
            out["error"] = (f"cannot remove the stop file {path} ({e.strerror or e}); the sides stay stopped "
                            f"while it is there")
        else:
            out["warning"] = f"{path} belongs to uid {st.st_uid}: the sides ignore it (not removed: {e.strerror})"
    return out


def check_session(session: str) -> None:
    if not session or not set(session) <= _SESSION_CHARS:
        raise UsageError(f"session name {session!r}: must be one or more of A-Z a-z 0-9 _ -")


class LocalIssue:
    """One command sent to the local side sockets from a reply socket of its own (``<dir>/.tool-<pid>-<hex>
    .sock``): :meth:`send` (again), :meth:`collect` the acknowledgements, :meth:`close`."""

    def __init__(self, targets, directory: str, sender: str, event_id: int, command: int, issued_s: float,
                 key: bytes | None) -> None:
        import _socket
        self._socket = _socket
        self.targets = list(targets)            # (role, pid, path)
        self.sender, self.event_id, self.command, self.issued_s, self.key = sender, event_id, command, issued_s, key
        self.sent = 0
        self.first_sent_ms = None
        self.send_errors: dict[str, str] = {}
        self.acks: dict[str, dict] = {}         # path -> entry
        self.path = None
        self.directory = directory
        self.sock = _socket.socket(_socket.AF_UNIX, _socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        if self.targets:
            self._bind()

    def _bind(self) -> None:
        self.path = os.path.join(self.directory, f"{_TOOL_PREFIX}{os.getpid()}-{os.urandom(4).hex()}{_SUFFIX}")
        old = os.umask(0o177)
        try:
            self.sock.bind(self.path)
        except OSError:
            self.path = None                    # the sides then cannot answer; the stop still goes out
        finally:
            os.umask(old)

    def retarget(self, targets) -> None:
        """New side sockets found since (a side (re)started): they get the re-sends too."""
        known = {t[2] for t in self.targets}
        new = [t for t in targets if t[2] not in known]
        if new and not self.targets and self.path is None:
            self._bind()
        self.targets += new

    def send(self) -> None:
        frame = encode_command(self.sender, self.event_id, self.command, self.issued_s, min(self.sent, _U31),
                               self.key)
        for role, pid, path in self.targets:
            if path in self.acks and self.acks[path]["applied"]:
                continue
            try:
                self.sock.sendto(frame, self._socket.MSG_DONTWAIT, path)
            except ConnectionRefusedError:
                self.send_errors[path] = "nobody bound (a side that ended without removing its socket)"
            except OSError as e:
                self.send_errors[path] = e.strerror or str(e)
        if self.sent == 0:
            self.first_sent_ms = (time.monotonic() - self.issued_s) * 1e3
        self.sent += 1

    def collect(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for acknowledgements (returns at the first datagram)."""
        import select
        if self.path is None:
            time.sleep(max(0.0, timeout_s))
            return
        r, _, _ = select.select([self.sock], [], [], max(0.0, timeout_s))
        if not r:
            return
        now = time.monotonic()
        while True:
            try:
                frame, addr = self.sock.recvfrom(512)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            a = decode_ack(frame, self.key)
            if a is None or a[1] != self.event_id:
                continue
            sender, _eid, _cmd, latched, active = a
            role = next((t[0] for t in self.targets if t[2] == addr), sender)
            applied = latched == self.event_id
            e = self.acks.get(addr)
            if e is None or (applied and not e["applied"]):
                self.acks[addr] = {"role": role, "sender": sender, "ack_ms": (now - self.issued_s) * 1e3,
                                   "applied": applied, "active": bool(active), "latched": latched, "via": "local",
                                   "pid": next((t[1] for t in self.targets if t[2] == addr), None)}

    def close(self) -> None:
        try:
            self.sock.close()
        finally:
            if self.path is not None:
                try:
                    os.unlink(self.path)
                except OSError:
                    pass


# ------------------------------------------------------------------------------------------------- key
def read_key(secure: str) -> tuple[bytes | None, str | None]:
    """``hmac.key`` of the secure directory ``secure`` (checked as link.secure checks it), or (None, warning)
    when the operator has none. Raises UsageError for a key that must not be used."""
    import stat
    d = os.path.expanduser(secure)
    if not os.path.isdir(d):
        raise UsageError(f"--secure {secure!r}: no such directory (make it with 'teleop pki init {secure}')")
    p = os.path.join(d, "hmac.key")
    try:
        st = os.stat(p)
    except FileNotFoundError:
        return None, (f"no message key {p!r}: the commands go out unsigned and secure sides drop them (copy "
                      f"hmac.key to this operator's directory)")
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise UsageError(f"secure profile: message key {p!r}: mode {oct(st.st_mode & 0o777)[2:]} lets other "
                         f"users read it; run 'chmod 600 {p}'")
    if st.st_uid != os.geteuid():
        raise UsageError(f"secure profile: message key {p!r}: owned by uid {st.st_uid}, not by this user")
    with open(p, "rb") as f:
        key = f.read()
    if len(key) != 32:
        raise UsageError(f"secure profile: message key {p!r}: {len(key)} bytes, expected exactly 32")
    return key, None


# ------------------------------------------------------------------------------------------------ issuing
def issue(session: str, command: int, *, key: bytes | None = None, directory: str | None = None,
          connect=(), use_local: bool = True, zenoh: str = "auto", secure: str | None = None,
          zenoh_config: str = "", repeat_s: float = 2.0, wait_s: float = 3.0, rate_hz: float = 50.0,
          sender: str | None = None, zenoh_sender=None, on_both=None, event_id: int | None = None,
          issued_s: float | None = None) -> dict:
    """Send ``command`` to both sides of ``session`` and wait for their acknowledgements (see the module
    docstring). ``zenoh``: "auto" (only when a side is not found locally), "always" or "never", to ``connect``
    (default :data:`DEFAULT_ENDPOINT`); ``zenoh_sender``: an open :class:`link.estop.EstopSender` to use instead
    of opening one;
    ``on_both(result)``: called once, as soon as both sides applied it. Returns the result (``both``,
    ``sides`` by role with ``ack_ms`` after ``issued_s``, ``warnings``...)."""
    issued = time.monotonic() if issued_s is None else issued_s
    event_id = max(1, time.time_ns() & _U63) if event_id is None else event_id
    sender = sender or f"estop-{os.getpid()}"
    directory = local_dir(directory)
    sf = remove_stop_file(session, directory) if command == CLEAR else None
    targets = find_sides(session, directory) if use_local and not (sf and sf["error"]) else []
    li = LocalIssue(targets, directory, sender, event_id, command, issued, key)
    if sf and sf["error"]:                      # the sides would refuse it: say why instead of sending it
        li.close()
        return _result(session, command, event_id, issued, {}, li, set(), targets, [], {}, False, directory, sf)
    li.send()                                   # the local stop is out: everything else comes after
    t_sent = time.monotonic()
    found = {t[0] for t in targets}
    if found:
        # block at once (select) until the sides found here answer, a few ms at most: this thread runs above
        # the loops, so until it blocks the loop sharing its CPU cannot run (and apply the stop)
        first = t_sent + 0.005
        while time.monotonic() < first and not {e["role"] for e in li.acks.values() if e["applied"]} >= found:
            li.collect(first - time.monotonic())
    want_zenoh = zenoh == "always" or (zenoh == "auto" and not found >= set(ROLES))
    sides: dict[str, dict] = {}
    warnings: list[str] = [sf["warning"]] if sf and sf["warning"] else []
    zres: dict = {}
    import threading
    lock = threading.Lock()
    done = threading.Event()

    def on_zenoh_ack(role, e):
        with lock:
            cur = sides.get(role)
            if cur is None or (e["applied"] and not cur["applied"]):
                sides[role] = dict(e, via="zenoh")

    zt = None
    if want_zenoh:
        def zenoh_part():
            lower_to_nice()
            try:
                zres.update(_zenoh_send(session, command, connect or (DEFAULT_ENDPOINT,), key, secure, zenoh_config,
                                        repeat_s, wait_s, rate_hz, sender, event_id, issued, on_zenoh_ack, done,
                                        zenoh_sender))
            except Exception as e:        # a configuration zenoh refused, a bad endpoint...
                zres["error"] = f"{type(e).__name__}: {e}" if not getattr(e, "usage", False) else str(e)
                zres["usage"] = bool(getattr(e, "usage", False))
        zt = threading.Thread(target=zenoh_part, name="estop-zenoh", daemon=True)
        zt.start()

    period = 1.0 / rate_hz
    end = issued + max(repeat_s, 0.0)
    give_up = issued + max(wait_s, repeat_s)
    next_send = t_sent + period
    told = False
    while True:
        now = time.monotonic()
        li.collect(min(max(0.0, next_send - now), max(0.0, give_up - now)))
        with lock:
            for e in li.acks.values():
                cur = sides.get(e["role"])
                if cur is None or (e["applied"] and not cur["applied"]) or (
                        e["applied"] == cur["applied"] and cur["via"] != "local" and e["ack_ms"] <= cur["ack_ms"]):
                    sides[e["role"]] = dict(e)
            both = all(r in sides and sides[r]["applied"] for r in ROLES)
        if both and not told:
            told = True
            if on_both is not None:
                on_both(_result(session, command, event_id, issued, sides, li, found, targets, warnings, zres,
                                want_zenoh, directory, sf))
        now = time.monotonic()
        if (now >= end and both) or now >= give_up or (zres.get("error") and not li.targets):
            break
        if now >= next_send:
            next_send += period
            if now < end or not both:
                if use_local:
                    li.retarget(find_sides(session, directory))   # a side (re)started since
                li.send()
    done.set()
    li.close()
    if zt is not None:
        zt.join(timeout=0.5 if both else 5.0)
    with lock:
        return _result(session, command, event_id, issued, sides, li, found, targets, warnings, zres, want_zenoh,
                       directory, sf)


def _result(session, command, event_id, issued, sides, li, found, targets, warnings, zres, want_zenoh, directory,
            stop_file=None):
    return {"command": _NAMES[command], "session": session, "event_id": event_id, "issued_s": issued,
            "sent_ms": li.first_sent_ms,
            "both": all(r in sides and sides[r]["applied"] for r in ROLES),
            "acknowledged": any(e["applied"] for e in sides.values()),
            "sides": {r: dict(e) for r, e in sides.items()},
            "local": {"dir": directory, "found": [{"role": r, "pid": p} for r, p, _ in li.targets], "sent": li.sent,
                      "errors": dict(li.send_errors)},
            "zenoh": ({k: v for k, v in zres.items() if k != "sides"} if want_zenoh else None),
            "stop_file": stop_file, "warnings": list(warnings)}


def _ensure_path() -> None:
    """Run as ``python -I -S teleop/estop.py``: make the repository and its site-packages importable."""
    if "site" not in sys.modules:
        import site
        site.main()
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if root not in sys.path:
        sys.path.append(root)


def _zenoh_send(session, command, connect, key, secure, zenoh_config, repeat_s, wait_s, rate_hz, sender, event_id,
                issued, on_ack, done, zenoh_sender) -> dict:
    """The Zenoh part (its own thread): open a session to ``connect`` and send the same command there."""
    _ensure_path()
    from link.estop import EstopSender
    opened = zenoh_sender is None
    t0 = time.monotonic()
    if opened:
        from link.transport import validate_endpoint
        extra = None
        try:
            for ep in connect:
                validate_endpoint(ep, "--connect")
            if secure:
                from link.secure import load
                extra, zkey = load(secure, "operator", session, (), tuple(connect))
                key = zkey if zkey is not None else key
        except Exception as e:
            e.usage = True
            raise
        zenoh_sender = EstopSender(session, tuple(connect), zenoh_config, key=key, sender=sender, extra_config=extra)
    try:
        res = zenoh_sender.send(command, repeat_s=repeat_s, rate_hz=rate_hz, wait_s=wait_s, stop_event=done,
                                event_id=event_id, issued_s=issued, on_ack=on_ack)
    finally:
        if opened:
            zenoh_sender.close()
    return {"endpoints": list(connect), "open_ms": (time.monotonic() - t0) * 1e3, "sent": res["sent"],
            "connect_ms": res["connect_ms"], "echo_ms": res["echo_ms"], "sides": res["sides"],
            "warnings": list(getattr(zenoh_sender, "warnings", []))}


# ------------------------------------------------------------------------------------------- reporting
def report(res: dict, wait_s: float) -> tuple[int, str]:
    """Exit code and the message for ``res``."""
    what = res["command"]
    sides = res["sides"]
    sf = res.get("stop_file") or {}
    if sf.get("error"):
        return 1, f"teleop estop: clear NOT sent: {sf['error']}"
    parts = []
    for r in ROLES:
        e = sides.get(r)
        if e is not None and e["applied"]:
            parts.append(f"{r} {e['ack_ms']:.1f} ms ({'local socket' if e['via'] == 'local' else 'Zenoh'})")
    if res["both"]:
        removed = f"; stop file {sf['path']} removed" if sf.get("removed") else ""
        return 0, (f"teleop estop: {what} (event {res['event_id']}) applied by both sides: {', '.join(parts)} after "
                   f"it was issued{removed}; each side's summary.json lists its reaction (estop.events)")
    missing = []
    for r in ROLES:
        e = sides.get(r)
        if e is not None and e["applied"]:
            continue
        if e is not None and what == "clear" and e.get("active"):
            missing.append(f"{r} refused the clear and stays stopped: its stop file "
                           f"({sf.get('path') or 'SESSION.stop'}) is there again, or a newer stop came")
            continue
        if e is not None:
            missing.append(f"{r} answered but holds a later event ({e['latched']}): a newer command superseded it")
            continue
        where = []
        if not any(f["role"] == r for f in res["local"]["found"]):
            where.append(f"no {r} socket of session {res['session']!r} in {res['local']['dir']}")
        else:
            where.append(f"its socket in {res['local']['dir']} did not answer")
        z = res.get("zenoh")
        if z is None:
            where.append("Zenoh not tried")
        elif z.get("error"):
            where.append(f"Zenoh failed: {z['error']}")
        elif z.get("echo_ms") is not None:
            where.append(f"over Zenoh a side forwarded the command back after {z['echo_ms']:.0f} ms (so some side "
                         f"applied it) but sent no acknowledgement: an older side, which one is unknown")
        else:
            where.append(f"no acknowledgement over Zenoh from {', '.join(z.get('endpoints', []))}")
        missing.append(f"{r}: none ({'; '.join(where)})")
    got = f"applied by {', '.join(parts)}; " if parts else ""
    return 1, (f"teleop estop: {what} (event {res['event_id']}) NOT applied by both sides within {wait_s:g} s: {got}"
               f"{'; '.join(missing)}")


# ----------------------------------------------------------------------------------------- command line
_FLAGS_WITH_VALUE = {"--session": "session", "--connect": "connect", "--zenoh-config": "zenoh_config",
                     "--repeat-s": "repeat_s", "--wait-s": "wait_s", "--secure": "secure", "--local-dir": "local_dir"}
_FLAGS = {"--clear": "clear", "--no-local": "no_local", "--json": "json", "--console": "console"}


class Options:
    def __init__(self) -> None:
        self.session = "default"
        self.connect: list[str] = []
        self.zenoh_config = ""
        self.repeat_s = 2.0
        self.wait_s = 3.0
        self.secure = None
        self.local_dir = None
        self.clear = False
        self.no_local = False
        self.json = False
        self.console = False


def parse_fast(argv: list[str]) -> Options | None:
    """The flags without argparse (its import is several ms at FIFO priority); None to let argparse handle
    the command line (--help, anything unknown or malformed)."""
    o = Options()
    i = 0
    while i < len(argv):
        a = argv[i]
        name, eq, val = a.partition("=")
        if name in _FLAGS_WITH_VALUE:
            if not eq:
                if i + 1 >= len(argv) or argv[i + 1].startswith("--"):
                    return None
                val = argv[i + 1]
                i += 1
            attr = _FLAGS_WITH_VALUE[name]
            if attr == "connect":
                o.connect.append(val)
            elif attr in ("repeat_s", "wait_s"):
                try:
                    setattr(o, attr, float(val))
                except ValueError:
                    return None
            else:
                setattr(o, attr, val)
        elif a in _FLAGS:
            setattr(o, _FLAGS[a], True)
        else:
            return None
        i += 1
    return o


def _check(o) -> None:
    check_session(o.session)
    for name in ("repeat_s", "wait_s"):
        v = getattr(o, name)
        if not (v == v and 0.0 <= v <= 600.0):
            raise UsageError(f"--{name.replace('_', '-')}: must be between 0 and 600 s, got {v!r}")
    for ep in o.connect:
        proto, sep, rest = ep.partition("/")
        if not sep or not proto or ":" not in rest:
            raise UsageError(f"--connect {ep!r}: expected PROTO/HOST:PORT, e.g. tcp/127.0.0.1:7447")


def console(o, warnings: list[str]) -> int:
    """``--console``: an armed emergency-stop console on this terminal (``e`` stops both sides, ``c`` clears;
    Ctrl-C or Ctrl-D ends it): :class:`teleop.keys.KeyControl`, whose key thread runs at SCHED_FIFO 90 and
    sends each key press as this tool sends a command (local sockets; Zenoh too, for a side not found here,
    only with ``--connect``). Started ahead of time it needs no process start-up when it matters: on a loaded
    machine the fastest way to stop from another terminal."""
    _ensure_path()
    from teleop.keys import KeyControl
    for w in warnings:
        print(f"teleop estop: warning: {w}", file=sys.stderr)
    kc = KeyControl.open(o.session, (o.connect or [DEFAULT_ENDPOINT])[0], o.secure, stdin=sys.stdin,
                         quiet=o.json, directory=o.local_dir, zenoh_fallback=bool(o.connect),
                         name="teleop estop", json_lines=o.json, use_local=not o.no_local)
    if kc is None:
        print("teleop: error: --console needs a terminal on stdin", file=sys.stderr)
        return 2
    if o.json:
        import json
        print(json.dumps({"ready": True, "session": o.session, "reader_warning": kc.reader_warning}), flush=True)
    else:
        print(f"teleop estop: console for session {o.session!r} (sockets in {local_dir(o.local_dir)}); Ctrl-C or "
              f"Ctrl-D ends it", flush=True)
    try:
        while kc._reader is not None and kc._reader.is_alive():
            kc._reader.join(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        kc.close()
    return 0


def execute(o, t_start: float, warnings: list[str]) -> int:
    """Issue the command of options ``o`` (priority already raised); print; the exit code."""
    try:
        _check(o)
        if getattr(o, "console", False):
            return console(o, warnings)
        key = None
        if o.secure:
            key, w = read_key(o.secure)
            if w:
                warnings.append(w)
    except UsageError as e:
        print(f"teleop: error: {e}", file=sys.stderr)
        return 2
    printed = []

    def on_both(r):
        if not o.json:
            printed.append(report(r, o.wait_s)[1])
            print(printed[-1], flush=True)

    res = issue(o.session, CLEAR if o.clear else STOP, key=key, directory=o.local_dir, connect=tuple(o.connect),
                use_local=not o.no_local, zenoh="always" if (o.no_local or o.connect) else "auto", secure=o.secure,
                zenoh_config=o.zenoh_config, repeat_s=o.repeat_s, wait_s=o.wait_s, on_both=on_both,
                issued_s=t_start)
    z = res.get("zenoh") or {}
    if z.get("usage"):
        print(f"teleop: error: {z['error']}", file=sys.stderr)
        return 2
    warnings = warnings + res["warnings"] + list(z.get("warnings", []))
    for w in warnings:
        print(f"teleop estop: warning: {w}", file=sys.stderr)
    code, msg = report(res, o.wait_s)
    res["warnings"] = warnings
    res["t_start"] = t_start
    if o.json:
        import json
        print(json.dumps(res), flush=True)
    elif not printed:
        print(msg, file=sys.stdout if code == 0 else sys.stderr, flush=True)
    return code


def main(argv: list[str] | None = None, exit_hard: bool = False) -> int:
    """``python -m teleop.estop`` / the ``teleop estop`` fast path: raise the priority, then parse and send.
    ``exit_hard``: this is the process's last act (its own program): if a Zenoh session is still closing,
    flush and ``os._exit`` rather than wait for it."""
    t_start = time.monotonic()
    saved = current_policy()
    w = raise_priority()
    try:
        return _main(argv, t_start, [w] if w else [], exit_hard)
    finally:
        restore_policy(saved)


def _main(argv, t_start: float, warnings: list[str], exit_hard: bool) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    o = parse_fast(argv)
    if o is None:                               # --help or a flag the fast parser does not know: argparse
        import argparse
        p = argparse.ArgumentParser(prog="teleop estop", description=__doc__.split("\n\n")[0],
                                    formatter_class=argparse.RawDescriptionHelpFormatter)
        _add_arguments(p)
        try:
            o = p.parse_args(argv)
        except SystemExit as e:
            return e.code if isinstance(e.code, int) else 2
    code = execute(o, t_start, warnings)
    import threading
    if exit_hard and any(t.name == "estop-zenoh" and t.is_alive() for t in threading.enumerate()):
        sys.stdout.flush()                      # a Zenoh session still closing: do not wait for it at exit
        sys.stderr.flush()
        os._exit(code)
    return code


# ------------------------------------------------------------------------------ the teleop command line
def _add_arguments(p) -> None:
    p.add_argument("--clear", action="store_true", help="release a stop (removes the session's stop file first; "
                                                         "both sides ramp back in)")
    p.add_argument("--session", default="default", help="session name of the running sides (default: default)")
    p.add_argument("--connect", metavar="ENDPOINT", action="append", default=[],
                   help=f"Zenoh endpoint of a side to reach (repeatable); given, the command goes over Zenoh too "
                        f"(sides on other hosts, containers without a shared --local-dir); default: Zenoh to "
                        f"{DEFAULT_ENDPOINT} only when a side is not found on this host")
    p.add_argument("--zenoh-config", metavar="FILE", default="", help="a Zenoh JSON5 config file, loaded first")
    p.add_argument("--repeat-s", metavar="S", type=float, default=2.0,
                   help="keep re-sending the command this long, s (default 2)")
    p.add_argument("--wait-s", metavar="S", type=float, default=3.0,
                   help="wait this long for both sides' acknowledgements, s (default 3)")
    p.add_argument("--secure", metavar="DIR", default=None,
                   help="the secure profile ('teleop pki init DIR'): sign the command with its hmac.key (the "
                        "sides drop unsigned commands) and reach Zenoh over mutual TLS as the operator")
    p.add_argument("--local-dir", metavar="DIR", default=None,
                   help=f"directory of the sides' local stop sockets (default ${LOCAL_DIR_ENV} or "
                        f"/tmp/teleop-estop-UID; with containers, a volume they share with this host)")
    p.add_argument("--no-local", action="store_true", help="Zenoh only (do not use the local sockets)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object (--console: one "
                                                       "per key press)")
    p.add_argument("--console", action="store_true",
                   help="stay on this terminal as an armed e-stop console: e stops both sides, c clears "
                        "(the key thread at SCHED_FIFO 90, no start-up when it matters; Ctrl-C ends it)")


def add_command(sub) -> None:
    p = sub.add_parser(
        "estop", help="emergency stop of a running session (--clear releases it)",
        description="Emergency stop: the slave holds its position under its force limit and the master fades "
                    "the force it renders to zero, within milliseconds, and both stay stopped until "
                    "'teleop estop --clear'. Runs at SCHED_FIFO 90 (above the control loops) and reaches the "
                    "sides on this host through their local stop sockets, others over Zenoh. Prints which "
                    "sides applied it and how fast; exit 0 only when both did.",
        epilog="Examples:\n  teleop estop --session demo1234\n  teleop estop --clear --session demo1234\n"
               "  teleop estop --connect tcp/10.0.0.2:7447\n"
               "  chrt -f 90 python -m teleop.estop --session demo1234   (a loaded machine)\n"
               "  : > /tmp/teleop-estop-$UID/demo1234.stop   (bash builtins: no process start at all; "
               "teleop demo prints it)")
    _add_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    """The handler of ``teleop estop`` (the teleop command line has parsed the flags already)."""
    t_start = time.monotonic()
    saved = current_policy()
    w = raise_priority()
    try:
        return execute(args, t_start, [w] if w else [])
    finally:
        restore_policy(saved)


if __name__ == "__main__":
    sys.exit(main(exit_hard=True))
