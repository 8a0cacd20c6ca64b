"""Transports: how encoded frames leave and enter a node, behind one small protocol.

A node's loop is ``read -> update -> write`` at up to 10 kHz. It sees the network only through a
:class:`Transport`:

* ``publish(frame)`` hands one encoded frame (bytes from :func:`common.messages.encode`) to the transport and
  returns at once; it never waits for the network (Zenoh's congestion control is ``DROP``: when the transmit
  queue stays full for :data:`DROP_WAIT_US` the frame is dropped, not queued behind the loop).
* ``drain()`` returns every frame received since the previous call, oldest first, and never blocks. Frames wait
  in a bounded buffer of ``capacity`` frames; when more pile up (the loop stalled), the **oldest** are dropped
  and counted in ``dropped_overflow`` (newest-wins: :class:`link.receiver.Receiver` only wants the newest
  anyway).
* ``close()`` releases everything; it is idempotent. After it, ``publish`` is a no-op and ``drain`` returns ``[]``.
* Counters: ``sent`` (frames handed to the network), ``received`` (frames that arrived, including those later
  dropped), ``dropped_overflow`` (dropped from the buffer). ``received - dropped_overflow`` frames have been or
  will be returned by ``drain``. ``ZenohTransport`` in its default channel mode counts a frame as received when
  ``drain`` takes it out of Zenoh's ring, and cannot count what that ring drops (see below).

Implementations
    :class:`InMemoryTransport` -- two connected ends in one process (``InMemoryTransport.pair()``); deterministic,
    no threads: a frame published on one end is returned by the other end's next ``drain``. For unit tests of
    node logic.

    :class:`ZenohTransport` -- one Eclipse Zenoh session with one publisher (``pub_key``) and one subscriber
    (``sub_key``). Two receive modes (``receive=``, default ``"channel"``; the environment variable
    ``TELEOP_ZENOH_RECEIVE`` overrides the default, for A/B measurements):

    * ``"channel"``: the subscriber is Zenoh's native ``RingChannel(capacity)``; the Zenoh receive thread stores
      each sample without running Python, and ``drain`` takes the samples out with ``try_recv`` on the loop
      thread. When the loop falls more than ``capacity`` frames behind, the ring drops the oldest itself
      (newest-wins, as below) but does not say how many: ``drain`` then counts ``ring_full`` (drains that found
      the ring full) and the receiver's sequence-number gaps count the messages lost.
    * ``"callback"``: a Python callback on the Zenoh receive thread copies the payload into a lock-protected
      deque (exact ``dropped_overflow``). Every frame then makes a SCHED_OTHER Zenoh thread take the GIL; when
      that thread is preempted while holding it, the SCHED_FIFO loop waits for the GIL (priority inversion).
      Measured with both 10 kHz side processes on one 2-vCPU host (15 s runs, interleaved, machine shared,
      load 2-7): deadline misses 28-38 % per process with callbacks against 0.4-2.9 % with the channel at the
      demo's exchange rate (every 4th tick), 30-37 % against 1.0-3.4 % publishing every tick on an idler
      machine (load 1.6-3); the loop's own drain cost is about 1-2 us per frame either way.

    ``thread_cpus=`` (CPU numbers) pins the Zenoh runtime threads: the session is opened with the calling
    thread restricted to those CPUs, so the threads Zenoh creates inherit the affinity, and the caller gets its
    own back. Zenoh's runtime threads belong to the process and are created by its first session: only that
    session's ``thread_cpus`` has an effect (:func:`common.runtime.clock.cpu_plan` says which CPUs).

Zenoh configuration (:class:`ZenohEndpointConfig`, :func:`build_zenoh_config`)
    Endpoints are always explicit: multicast scouting and gossip are turned off, ``listen`` and ``connect`` list
    the endpoints (``tcp/HOST:PORT``, ``udp/...``, ``tls/...``, ``quic/...``). An empty ``listen`` means *no
    listening socket at all* (``listen/endpoints = []`` is written explicitly: a Zenoh peer without that key
    listens on ``tcp/[::]:0``, every interface on a random port). Key expressions come from :func:`keys`:
    ``teleop/<session>/master/state`` and ``teleop/<session>/slave/state``.

Routers
    Two *peers* whose only connection is a router do not hear each other (Zenoh 1.10, default peer-to-peer
    routing, gossip off: the router expects peers to connect to each other directly). Through a router, run the
    nodes with ``mode = "client"`` (a client and a peer also work). Peer to peer needs no router: one side
    listens, the other connects.

Measured (``python -m link.zenoh_probe``, two processes, loopback, 70-byte frames, 2-vCPU machine shared with
other jobs; ranges over runs): at 10 kHz the round trip is 85-106 us p50 and 0.3-2.2 ms p99 (one way 41-49 us
p50), a publish costs 16-26 us of CPU and a received frame 29-39 us. At 1 kHz the per-frame costs are higher
(publish 22-70 us, receive 40-108 us: threads wake from idle for every frame) and so is the round trip
(99-295 us p50).
"""

from __future__ import annotations

import atexit
import dataclasses
import ipaddress
import json
import os
import re
import threading
import time
import weakref
from collections import deque
from typing import TYPE_CHECKING, NamedTuple, Protocol, runtime_checkable

from common.params import ConfigError, Params, param

if TYPE_CHECKING:
    import zenoh

__all__ = [
    "DEFAULT_CAPACITY",
    "InMemoryTransport",
    "TeleopKeys",
    "Transport",
    "ZenohEndpointConfig",
    "ZenohTransport",
    "build_zenoh_config",
    "keys",
    "validate_endpoint",
]

#: Default bound of the receive buffer, in frames (0.1 s at 10 kHz).
DEFAULT_CAPACITY = 1024
#: Zenoh transmit queue for the REAL_TIME priority, in batches. Zenoh's default is 2, and with ``express`` every
#: frame is its own batch: a Zenoh tx thread starved for a few hundred microseconds on a busy 2-vCPU machine
#: then dropped 1-2 % of a 1 kHz stream (runs of 2-3 frames). With 16 the same test lost none. 16 is
#: Zenoh's documented maximum.
TX_QUEUE_REAL_TIME = 16
#: How long ``put`` may wait for room in a full queue before dropping (Zenoh's default: 1000 us, i.e. ten
#: 10 kHz ticks). A full 16-frame queue means the link is already behind; drop after one tick instead.
DROP_WAIT_US = 100

_SESSION_RE = re.compile(r"[A-Za-z0-9_-]+")
_ENDPOINT_RE = re.compile(r"(?P<proto>[a-z0-9-]+)/(?P<host>\[[^\]]*\]|[^:/\[\]?#]+):(?P<port>[^?#]*)"
                          r"(?P<rest>[?#].*)?")
_HOSTNAME_RE = re.compile(r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}"
                          r"[A-Za-z0-9])?)*\.?")
#: Endpoint protocols accepted by :func:`validate_endpoint`; tls and quic encrypt the link.
PROTOCOLS = ("tcp", "udp", "tls", "quic")
_SECURE_PROTOCOLS = ("tls", "quic")


# --------------------------------------------------------------------------------------------- key expressions
class TeleopKeys(NamedTuple):
    """The two key expressions of one teleoperation session."""

    master: str  #: what the master publishes and the slave subscribes to
    slave: str   #: what the slave publishes and the master subscribes to


def keys(session: str) -> TeleopKeys:
    """Key expressions ``teleop/<session>/master/state`` and ``teleop/<session>/slave/state``.

    ``session`` must match ``[A-Za-z0-9_-]+`` (no ``/``, wildcards or spaces), else :class:`ConfigError`.
    """
    if not isinstance(session, str) or not _SESSION_RE.fullmatch(session):
        raise ConfigError(f"session name {session!r}: must be one or more of A-Z a-z 0-9 _ -")
    return TeleopKeys(f"teleop/{session}/master/state", f"teleop/{session}/slave/state")


# ------------------------------------------------------------------------------------------------ endpoints
def validate_endpoint(endpoint: str, where: str = "endpoint") -> tuple[str, str, int]:
    """Check one Zenoh endpoint ``PROTO/HOST:PORT`` and return ``(proto, host, port)``.

    ``PROTO`` is one of :data:`PROTOCOLS`; ``HOST`` an IPv4 address, a bracketed IPv6 address (``[::1]``) or a
    host name; ``PORT`` 1..65535. Zenoh's optional ``?metadata`` / ``#config`` suffix is passed through
    unchecked. Raises :class:`ConfigError` naming the bad value.
    """
    if not isinstance(endpoint, str):
        raise ConfigError(f"{where}: expected a string like tcp/127.0.0.1:7447, got {endpoint!r}")
    m = _ENDPOINT_RE.fullmatch(endpoint)
    if m is None:
        raise ConfigError(f"{where} {endpoint!r}: expected PROTO/HOST:PORT, e.g. tcp/127.0.0.1:7447")
    proto, host, port_text = m["proto"], m["host"], m["port"]
    if proto not in PROTOCOLS:
        raise ConfigError(f"{where} {endpoint!r}: protocol {proto!r} is not one of {', '.join(PROTOCOLS)}")
    if host.startswith("["):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise ConfigError(f"{where} {endpoint!r}: {host} is not an IPv6 address") from None
    elif re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise ConfigError(f"{where} {endpoint!r}: {host!r} is not an IPv4 address") from None
    elif not _HOSTNAME_RE.fullmatch(host):
        raise ConfigError(f"{where} {endpoint!r}: {host!r} is not a host name or address")
    if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        raise ConfigError(f"{where} {endpoint!r}: port {port_text!r} must be an integer in 1..65535")
    return proto, host, int(port_text)


def _is_loopback(host: str) -> bool:
    h = host[1:-1] if host.startswith("[") else host
    if h.lower() in ("localhost", "localhost."):
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


@dataclasses.dataclass(frozen=True)
class ZenohEndpointConfig(Params):
    """Where a node's Zenoh session listens and what it connects to. Scouting is always off."""

    listen: tuple[str, ...] = param((), help="endpoints to accept connections on, e.g. tcp/127.0.0.1:7447; "
                                             "empty: no listening socket")
    connect: tuple[str, ...] = param((), help="endpoints to connect to (the peer's or a router's listen "
                                              "endpoint), e.g. tcp/10.0.0.2:7447")
    config_file: str = param("", help="a Zenoh JSON5 configuration file loaded first; listen, connect, mode "
                                      "and scouting set here override it")
    mode: str = param("peer", choices=("peer", "client"),
                      help="peer: direct peer-to-peer (may also use a router); client: only through a router")

    def check(self) -> None:
        for name in ("listen", "connect"):
            seen = set()
            for i, ep in enumerate(getattr(self, name)):
                validate_endpoint(ep, f"ZenohEndpointConfig.{name}[{i}]")
                if ep in seen:
                    raise ConfigError(f"ZenohEndpointConfig.{name}[{i}]: {ep!r} is listed twice")
                seen.add(ep)
        if self.mode == "client" and self.listen:
            raise ConfigError("ZenohEndpointConfig.listen: a client does not accept connections; "
                              f"remove {self.listen[0]!r} or use mode = \"peer\"")


def _import_zenoh():
    try:
        import zenoh
    except ImportError as exc:  # pragma: no cover - zenoh is a declared dependency
        raise ConfigError("the eclipse-zenoh package is not installed (pip install eclipse-zenoh)") from exc
    return zenoh


def _zenoh_error_detail(exc: Exception) -> str:
    """Zenoh's JSON5 parse error in one line: 'line L, column C: what' (it comes over several lines, with a
    source path inside the zenoh build)."""
    text = re.sub(r"\s+at\s+\S+\.rs:\d+\.?", "", str(exc))        # the source location inside zenoh
    where = re.search(r"-->\s*(\d+):(\d+)", text) or re.search(r"line:\s*(\d+),\s*column:\s*(\d+)", text)
    why = re.search(r"=\s*(.+?)\.?\s*$", text, re.S) or re.search(r'msg:\s*"(.+?)"\s*,\s*location', text, re.S)
    detail = " ".join((why[1] if why else text).split()).replace('\\"', '"')
    return (f"line {where[1]}, column {where[2]}: " if where else "") + detail


def build_zenoh_config(cfg: ZenohEndpointConfig,
                       extra: dict | None = None) -> tuple["zenoh.Config", list[str]]:
    """Build the :class:`zenoh.Config` for ``cfg``; return it with a list of warnings for the caller to print.

    Order: ``cfg.config_file`` (if any) is loaded, then ``mode``, multicast scouting off, gossip off, the
    REAL_TIME transmit queue (:data:`TX_QUEUE_REAL_TIME`), the drop wait (:data:`DROP_WAIT_US`) and the
    endpoints are written over it. ``listen``: the flags if given; otherwise the file's ``listen/endpoints`` if
    it sets a list; otherwise ``[]`` (no listener). ``connect``: the flags if given, otherwise the file's.
    Warnings: a ``tcp``/``udp`` (unencrypted) listener on a non-loopback address (e.g. ``0.0.0.0``); a client
    with nothing to connect to. Raises :class:`ConfigError` for a missing or unparsable file, or an invalid
    endpoint found in the file. ``extra`` maps config paths (``"transport/link/tls/enable_mtls"``) to JSON
    values written last, over everything else (the secure profile uses it).
    """
    zenoh = _import_zenoh()
    if not isinstance(cfg, ZenohEndpointConfig):
        raise ConfigError(f"build_zenoh_config: expected a ZenohEndpointConfig, got {type(cfg).__name__}")
    warnings: list[str] = []
    if cfg.config_file:
        path = cfg.config_file
        if not os.path.isfile(path):
            raise ConfigError(f"zenoh config file {path!r}: no such file")
        try:
            zc = zenoh.Config.from_file(path)
        except Exception as exc:  # zenoh.ZError; the message says where the JSON5 is wrong
            raise ConfigError(f"zenoh config file {path!r}: cannot be loaded: {_zenoh_error_detail(exc)}") from None
    else:
        zc = zenoh.Config()

    def put(key: str, value) -> None:
        try:
            zc.insert_json5(key, json.dumps(value))
        except Exception as exc:
            raise ConfigError(f"zenoh config {key} = {value!r}: rejected by zenoh: {exc}") from None

    def get(key: str):
        try:
            return json.loads(zc.get_json(key))
        except Exception:
            return None

    put("mode", cfg.mode)
    put("scouting/multicast/enabled", False)
    put("scouting/gossip/enabled", False)
    put("transport/link/tx/queue/size/real_time", TX_QUEUE_REAL_TIME)
    put("transport/link/tx/queue/congestion_control/drop/wait_before_drop", DROP_WAIT_US)

    file_listen = get("listen/endpoints") if cfg.config_file else None
    if cfg.listen:
        listen = list(cfg.listen)
    elif isinstance(file_listen, list):
        listen = file_listen
    else:  # unset, or zenoh's per-mode default (tcp/[::]:0 for a peer): no listener at all
        listen = []
    if cfg.mode == "client":
        listen = []
    for i, ep in enumerate(listen):
        validate_endpoint(ep, f"{cfg.config_file or 'zenoh config'}: listen/endpoints[{i}]")
    put("listen/endpoints", listen)

    if cfg.connect:
        connect = list(cfg.connect)
        put("connect/endpoints", connect)
    else:
        file_connect = get("connect/endpoints")
        connect = file_connect if isinstance(file_connect, list) else []
        for i, ep in enumerate(connect):
            validate_endpoint(ep, f"{cfg.config_file or 'zenoh config'}: connect/endpoints[{i}]")
        if not isinstance(file_connect, list):
            put("connect/endpoints", [])

    for ep in listen:
        proto, host, port = validate_endpoint(ep)
        if proto not in _SECURE_PROTOCOLS and not _is_loopback(host):
            what = "every interface" if host in ("0.0.0.0", "[::]") else f"the non-loopback address {host}"
            warnings.append(f"zenoh listens on {ep} ({what}) over unencrypted {proto}: anyone who can reach "
                            f"port {port} can read the state stream and inject frames; use a message key "
                            f"(HMAC), a firewall, a specific interface, or tls/quic")
    if cfg.mode == "client" and not connect:
        warnings.append("zenoh client mode with no connect endpoint and scouting off: it will find no router")
    if cfg.mode == "peer" and not listen and not connect:
        warnings.append("zenoh peer with neither listen nor connect endpoints: it cannot reach anyone")
    for key, value in (extra or {}).items():
        put(key, value)
    return zc, warnings


# ------------------------------------------------------------------------------------------------ protocol
@runtime_checkable
class Transport(Protocol):
    """What a node loop needs from the network. See the module docstring for the semantics."""

    sent: int
    received: int
    dropped_overflow: int

    def publish(self, frame: bytes) -> None: ...

    def drain(self) -> list[bytes]: ...

    def close(self) -> None: ...


class _Inbox:
    """Bounded, lock-protected FIFO of received frames; full -> drop the oldest and count."""

    __slots__ = ("_dq", "_lock", "capacity", "received", "dropped_overflow")

    def __init__(self, capacity: int) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ConfigError(f"transport capacity: must be an integer >= 1 frames, got {capacity!r}")
        self.capacity = capacity
        self._dq: deque = deque(maxlen=capacity)
        self._lock = threading.Lock()
        self.received = 0
        self.dropped_overflow = 0

    def push(self, frame: bytes) -> None:
        with self._lock:
            if len(self._dq) == self.capacity:
                self.dropped_overflow += 1  # deque(maxlen) discards the oldest on append
            self._dq.append(frame)
            self.received += 1

    def drain(self) -> list[bytes]:
        if not self._dq:  # len() of a deque is atomic; a frame arriving now is taken next time
            return []
        with self._lock:
            out = list(self._dq)
            self._dq.clear()
        return out

    def pending(self) -> int:
        return len(self._dq)


# ------------------------------------------------------------------------------------------------ in memory
class InMemoryTransport:
    """One end of an in-process, lossless, zero-delay link. Make two connected ends with :meth:`pair`.

    Deterministic and thread-free: ``publish`` on one end appends to the other end's inbox (bounded to
    ``capacity``, oldest dropped), ``drain`` empties this end's inbox. Put a :class:`link.model.Link` in front
    of it to impair the link. Frames must be ``bytes`` (as produced by ``encode``); anything else raises
    ``TypeError``, which catches a node that forgot to encode.
    """

    def __init__(self, capacity: int = DEFAULT_CAPACITY, name: str = "") -> None:
        self._inbox = _Inbox(capacity)
        self._peer: InMemoryTransport | None = None
        self._closed = False
        self.name = name
        self.sent = 0

    @classmethod
    def pair(cls, capacity: int = DEFAULT_CAPACITY) -> tuple["InMemoryTransport", "InMemoryTransport"]:
        """Two connected ends ``(a, b)``: what ``a`` publishes ``b`` drains, and the other way round."""
        a, b = cls(capacity, "a"), cls(capacity, "b")
        a._peer, b._peer = b, a
        return a, b

    @property
    def received(self) -> int:
        return self._inbox.received

    @property
    def dropped_overflow(self) -> int:
        return self._inbox.dropped_overflow

    @property
    def pending(self) -> int:
        """Frames waiting for the next :meth:`drain`."""
        return self._inbox.pending()

    @property
    def closed(self) -> bool:
        return self._closed

    def publish(self, frame: bytes) -> None:
        if not isinstance(frame, (bytes, bytearray, memoryview)):
            raise TypeError(f"publish: expected bytes, got {type(frame).__name__}")
        if self._closed:
            return
        self.sent += 1
        peer = self._peer
        if peer is not None and not peer._closed:
            peer._inbox.push(bytes(frame))

    def drain(self) -> list[bytes]:
        if self._closed:
            return []
        return self._inbox.drain()

    def close(self) -> None:
        self._closed = True
        self._inbox.drain()

    def __enter__(self) -> "InMemoryTransport":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ------------------------------------------------------------------------------------------------ zenoh
#: How a ZenohTransport receives: "channel" (Zenoh's native ring, polled by drain on the loop thread; default)
#: or "callback" (a Python callback on Zenoh's receive thread appends to the inbox). See ZenohTransport.
RECEIVE_MODES = ("channel", "callback")
DEFAULT_RECEIVE = "channel"
#: Environment variable that overrides the default receive mode (for A/B measurements: bench/realtime.py).
RECEIVE_ENV = "TELEOP_ZENOH_RECEIVE"


def _cpu_set(cpus) -> tuple[frozenset[int] | None, list[str]]:
    """Validate ``thread_cpus``: None, or CPU numbers this process may run on; returns (set or None, warnings)."""
    if cpus is None:
        return None, []
    try:
        want = frozenset(int(c) for c in cpus)
    except (TypeError, ValueError):
        raise ConfigError(f"ZenohTransport thread_cpus: expected CPU numbers, got {cpus!r}") from None
    if not hasattr(os, "sched_getaffinity"):
        return None, ["zenoh threads: CPU affinity not available on this platform; not pinned"]
    allowed = os.sched_getaffinity(0)
    use = want & allowed
    if not use:
        return None, [f"zenoh threads: CPUs {sorted(want)} not among this process's {sorted(allowed)}; not pinned"]
    return frozenset(use), []


#: nice value of the Zenoh runtime threads of a pinned (real-time) session: they share their CPUs with the peer
#: side's SCHED_FIFO loop and whatever else runs there, and at nice 0 the load harness's 3 busy workers per CPU
#: starved them (beside the harness and a viewer, through the relay: 1,101 of 12,127 delivered frames reached
#: the slave's node). Nice is per thread on Linux and inherited at thread creation, like the affinity.
ZENOH_NICE = -10


def _open_on(zenoh, zconf, cpus, warnings: list | None = None):
    """``zenoh.open`` with the calling thread restricted to ``cpus`` (and at :data:`ZENOH_NICE`) meanwhile: the
    Zenoh runtime threads it creates inherit that affinity and weight; the calling thread gets its own back
    afterwards. Lowering the nice value needs CAP_SYS_NICE; without it a warning is added to ``warnings``."""
    if cpus is None:
        return zenoh.open(zconf)
    before = os.sched_getaffinity(0)
    nice_before = os.getpriority(os.PRIO_PROCESS, 0)      # who = 0: the calling thread (Linux)
    os.sched_setaffinity(0, cpus)
    try:
        os.setpriority(os.PRIO_PROCESS, 0, ZENOH_NICE)
    except OSError as e:
        nice_before = None
        if warnings is not None:
            warnings.append(f"zenoh threads: cannot set nice {ZENOH_NICE} ({e.strerror}); they run at nice "
                            f"{os.getpriority(os.PRIO_PROCESS, 0)} and a busy host may starve them")
    try:
        return zenoh.open(zconf)
    finally:
        os.sched_setaffinity(0, before)
        if nice_before is not None:
            os.setpriority(os.PRIO_PROCESS, 0, nice_before)


_OPEN: "weakref.WeakSet[ZenohTransport]" = weakref.WeakSet()


@atexit.register
def _close_open_transports() -> None:
    # A session left open at interpreter exit keeps receiving on Zenoh threads, whose callbacks then try to
    # take the GIL of a finalised interpreter (a Rust panic on stderr, sometimes a hang): close them first.
    for t in list(_OPEN):
        t.close()


class ZenohTransport:
    """A :class:`Transport` over one Eclipse Zenoh session: publish on ``pub_key``, receive on ``sub_key``.

    The publisher uses congestion control ``DROP`` (``put`` never waits for the network), priority
    ``REAL_TIME`` and ``express=True`` (each frame is sent at once instead of waiting to be batched).
    ``receive="channel"`` (default): Zenoh's native ring of ``capacity`` samples, emptied by :meth:`drain`
    (no Python runs on Zenoh's threads); ``receive="callback"``: a callback directly on the Zenoh receive thread
    (``indirect=False``: no extra Python thread hop) copies the payload into the bounded inbox. See the module
    docstring for the trade-off and the measurements, and for ``thread_cpus``.

    ``publish`` counts a Zenoh error in ``publish_errors`` (keeping ``last_error``) instead of raising, so a
    transient network fault cannot stop a 10 kHz loop; the peer's staleness watchdog sees the silence.
    Opening the session can take some milliseconds and connecting is asynchronous: use
    :meth:`wait_matched` before relying on the first frames arriving. Transports still open at interpreter
    exit are closed by an ``atexit`` hook (see :func:`_close_open_transports`).
    """

    def __init__(self, config: ZenohEndpointConfig, pub_key: str, sub_key: str, *,
                 capacity: int = DEFAULT_CAPACITY, extra_config: dict | None = None,
                 receive: str | None = None, thread_cpus=None) -> None:
        zenoh = _import_zenoh()
        receive = os.environ.get(RECEIVE_ENV, DEFAULT_RECEIVE) if receive is None else receive
        if receive not in RECEIVE_MODES:
            raise ConfigError(f"ZenohTransport receive={receive!r} (or ${RECEIVE_ENV}): expected one of "
                              f"{', '.join(RECEIVE_MODES)}")
        self.receive = receive
        self._inbox = _Inbox(capacity)
        self._cap = capacity
        self._ring = None
        self.ring_full = 0
        self._closed = False
        self._close_lock = threading.Lock()
        self.sent = 0
        self.publish_errors = 0
        self.last_error = ""
        self.pub_key, self.sub_key = pub_key, sub_key
        for what, k in (("pub_key", pub_key), ("sub_key", sub_key)):
            try:
                zenoh.KeyExpr(k)
            except Exception:
                raise ConfigError(f"ZenohTransport {what} {k!r}: not a valid zenoh key expression") from None
        zconf, self.warnings = build_zenoh_config(config, extra_config)
        self.config = config
        cpus, w = _cpu_set(thread_cpus)
        self.warnings = self.warnings + w
        self.thread_cpus = cpus
        self._session = _open_on(zenoh, zconf, cpus, self.warnings)
        try:
            self._pub = self._session.declare_publisher(
                pub_key,
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.REAL_TIME,
                express=True,
            )
            if receive == "channel":
                # Zenoh's native ring: the Zenoh receive thread stores the sample without touching Python (no
                # GIL); drain() takes the samples out on the loop thread
                self._sub = self._session.declare_subscriber(sub_key, zenoh.handlers.RingChannel(capacity))
                self._ring = self._sub.handler.try_recv
            else:
                push = self._inbox.push

                def on_sample(sample) -> None:  # runs on a Zenoh thread: copy and append, nothing else
                    push(sample.payload.to_bytes())

                try:
                    handler = zenoh.handlers.Callback(on_sample, indirect=False)
                except TypeError:  # a binding without the (unstable) indirect flag
                    handler = on_sample
                self._sub = self._session.declare_subscriber(sub_key, handler)
            _OPEN.add(self)
        except BaseException:
            self._closed = True
            self._session.close()
            raise

    # counters ---------------------------------------------------------------------------------------------
    @property
    def received(self) -> int:
        return self._inbox.received

    @property
    def dropped_overflow(self) -> int:
        return self._inbox.dropped_overflow

    @property
    def pending(self) -> int:
        """Frames waiting for the next :meth:`drain` (channel mode: moves them out of Zenoh's ring first, so
        call it from the thread that drains)."""
        if not self._closed:
            self._pull()
        return self._inbox.pending()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def zenoh_id(self) -> str:
        """This session's Zenoh id (hex string)."""
        return str(self._session.zid())

    # transport --------------------------------------------------------------------------------------------
    def publish(self, frame: bytes) -> None:
        if self._closed:
            return
        try:
            self._pub.put(frame)
        except Exception as exc:  # zenoh.ZError
            self.publish_errors += 1
            self.last_error = str(exc)
            return
        self.sent += 1

    def drain(self) -> list[bytes]:
        if self._closed:
            return []
        ring = self._ring
        inbox = self._inbox
        if ring is None or inbox.pending():
            self._pull()
            return inbox.drain()
        # the common case, inlined: nothing stashed by `pending`, take the ring's samples straight into a list
        s = ring()
        if s is None:
            return []
        out = [s.payload.to_bytes()]
        limit = self._cap
        while len(out) < limit:
            s = ring()
            if s is None:
                break
            out.append(s.payload.to_bytes())
        else:
            self.ring_full += 1
        inbox.received += len(out)
        return out

    def _pull(self) -> None:
        """Channel mode: move every sample waiting in Zenoh's ring into the inbox (loop thread only)."""
        ring = self._ring
        if ring is None:
            return
        push = self._inbox.push
        n = 0
        s = ring()
        while s is not None:
            push(s.payload.to_bytes())
            n += 1
            if n == self._cap:
                self.ring_full += 1
                break
            s = ring()

    def counters(self) -> dict:
        """The counters as one dict (for a summary): receive mode, sent, received, dropped_overflow, ring_full,
        publish_errors, last_error."""
        return {"receive": self.receive, "sent": self.sent, "received": self.received,
                "dropped_overflow": self.dropped_overflow, "ring_full": self.ring_full,
                "publish_errors": self.publish_errors, "last_error": self.last_error}

    # connection state -------------------------------------------------------------------------------------
    def peers(self) -> list[str]:
        """Zenoh ids of the peers and routers this session is connected to."""
        if self._closed:
            return []
        info = self._session.info
        return [str(z) for z in info.peers_zid()] + [str(z) for z in info.routers_zid()]

    def matched(self) -> bool:
        """True when at least one subscriber somewhere matches ``pub_key``."""
        if self._closed:
            return False
        return bool(self._pub.matching_status.matching)

    def wait_matched(self, timeout_s: float = 5.0, poll_s: float = 0.005) -> bool:
        """Wait (blocking; not for the control loop) until a subscriber matches ``pub_key``; False on timeout."""
        deadline = time.monotonic() + timeout_s
        while not self.matched():
            if time.monotonic() >= deadline:
                return False
            time.sleep(poll_s)
        return True

    def close(self) -> None:
        """Undeclare the subscriber and publisher and close the session. Safe to call more than once."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
            for obj in (self._sub, self._pub):
                try:
                    obj.undeclare()
                except Exception:
                    pass
            try:
                self._session.close()
            except Exception:
                pass
            self._inbox.drain()

    def __enter__(self) -> "ZenohTransport":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # best effort; close() explicitly
        try:
            if not self._closed:
                self.close()
        except Exception:
            pass
