"""A shared start: the two sides agree on tick 0 over the link, whenever and wherever each process came up.

Before this, the demo gave both processes one ``--start-at`` instant on CLOCK_MONOTONIC, 4 s ahead: under load
they came up 2.7-4 s late and the slave spent the run catching up; sides started by hand on two hosts ran
their own timelines. Now each side says hello on ``teleop/<session>/hello/<role>`` (through a relay:
``hello-raw/<role>``, which ``teleop-link`` forwards unimpaired) every 50 ms, and:

1. **Clock offset.** A hello carries the sender's CLOCK_MONOTONIC at sending (``t_tx``) and echoes the last
   hello it heard from the peer (its ``t_tx`` and how long ago it arrived). A side that hears its own hello
   echoed gets a round trip ``rtt = now - echo_t - dwell`` and the peer clock's offset ``t_tx + rtt/2 - now``
   (exact for a symmetric link; the smallest-rtt sample of the last second is kept). No clock sync between
   hosts is assumed.
2. **Tick 0.** The slave leads: once it has an offset sample it fixes tick 0 ``lead_s`` after now on its own
   clock and announces it in every hello (``t0``). The master converts it into its own clock, refining it with
   the smallest round trip until tick 0 is ``REFINE_UNTIL_S`` away. A side that
   comes up while its peer runs (a restart, a late start) adopts the running side's tick 0 and starts at the
   current tick (:func:`first_tick`), so both count the same ticks.
3. **Errors.** No peer within ``timeout_s``: :class:`HandshakeError` naming the session, the endpoints and (in
   relay placement) the relay. Two peers of the same role answering at once (a second slave on the same
   session): refused, naming both epochs. A running side keeps answering hellos from its loop
   (:meth:`Handshake.poll`, every 10 ms, never blocking), and a running master that hears a second slave
   announce a different tick 0 while its own slave is alive reports the conflict (``conflicts``).

Frame: msgpack ``[4, schema 1, role, epoch, t_tx, echo_epoch, echo_t, echo_dwell, t0, peer_epoch]`` (``t0`` and
the echo fields may be nil). Bad frames are counted by reason, never raised.
"""

from __future__ import annotations

import math
import time

import msgpack

HELLO_TAG = 4
HELLO_SCHEMA = 1
ROLES = ("master", "slave")


#: a side converting its peer's tick 0 (the master) keeps refining it with the smallest round trip seen until
#: tick 0 is this near (the slave announces it lead_s = 1 s ahead: about 14 more round trips at one hello per
#: 50 ms); a tick 0 already past (joining a running peer) is taken at once
REFINE_UNTIL_S = 0.3


class HandshakeError(Exception):
    """The sides could not agree on a start: one line, for the user."""


def hello_keys(session: str, role: str, placement: str) -> tuple[str, str]:
    """(key this side publishes on, key it hears its peer on)."""
    from link.transport import keys
    base = keys(session).master.rsplit("/", 2)[0]
    peer = "slave" if role == "master" else "master"
    pub = f"{base}/hello-raw/{role}" if placement == "relay" else f"{base}/hello/{role}"
    return pub, f"{base}/hello/{peer}"


def encode_hello(role: str, epoch: int, t_tx: float, echo: tuple | None, t0: float | None,
                 peer_epoch: int | None) -> bytes:
    e_ep, e_t, e_dw = echo if echo is not None else (None, None, None)
    return msgpack.packb([HELLO_TAG, HELLO_SCHEMA, role, epoch, t_tx, e_ep, e_t, e_dw, t0, peer_epoch])


def decode_hello(frame) -> dict:
    """The hello's fields, or ValueError naming what is wrong."""
    try:
        v = msgpack.unpackb(bytes(frame), raw=False, strict_map_key=True)
    except Exception:
        raise ValueError("malformed") from None
    if not (isinstance(v, list) and len(v) == 10 and v[0] == HELLO_TAG):
        raise ValueError("wrong_type_tag")
    if v[1] != HELLO_SCHEMA:
        raise ValueError("schema")
    _, _, role, epoch, t_tx, e_ep, e_t, e_dw, t0, peer_epoch = v
    if role not in ROLES or type(epoch) is not int:
        raise ValueError("field")
    for x in (t_tx, e_t, e_dw, t0):
        if x is not None and not (isinstance(x, float) and math.isfinite(x)):
            raise ValueError("non_finite")
    return {"role": role, "epoch": epoch, "t_tx": t_tx, "echo": (e_ep, e_t, e_dw) if e_ep is not None else None,
            "t0": t0, "peer_epoch": peer_epoch}


def first_tick(t0_local: float, now: float, dt_s: float) -> int:
    """The first tick a side starting at ``now`` runs on the timeline whose tick 0 is at ``t0_local``."""
    return max(0, math.ceil((now - t0_local) / dt_s - 1e-9))


class Handshake:
    """One side's hello exchange over a channel (``publish(bytes)``, ``drain() -> list``)."""

    def __init__(self, role: str, epoch: int, channel, lead_s: float = 1.0, clock=time.monotonic):
        if role not in ROLES:
            raise ValueError(f"role must be master or slave, got {role!r}")
        self.role = role
        self.epoch = epoch
        self.ch = channel
        self.lead_s = lead_s
        self.clock = clock
        self.t0: float | None = None            # tick 0 on this side's clock, once agreed
        self.peer_epoch: int | None = None
        self.offset: float | None = None        # peer clock - own clock (s)
        self.rtt: float | None = None
        self.round_trips = 0                    # echoes of our hellos heard (offset samples)
        self._best_at = -math.inf               # when the kept (smallest-rtt) sample arrived
        self._adopted = False                   # t0 converted from the peer's (refined until wait returns it)
        self._committed = False                 # wait() returned t0: it no longer moves
        self._last_peer: dict | None = None     # the last peer hello and when it arrived
        self._last_rx = -math.inf
        self._last_tx = -math.inf
        self._others: dict[int, float] = {}     # peer epochs heard, and when last
        self.rejects: dict[str, int] = {}
        self.conflicts: list[dict] = []
        self.hellos_heard = 0

    # -- one exchange step ------------------------------------------------------------------------------
    def _receive(self, now: float) -> None:
        for f in self.ch.drain():
            try:
                h = decode_hello(f)
            except ValueError as e:
                self.rejects[str(e)] = self.rejects.get(str(e), 0) + 1
                continue
            if h["role"] == self.role:
                continue                          # our own role (our own hello, or a twin on our key)
            self.hellos_heard += 1
            self._others[h["epoch"]] = now
            echo = h["echo"]
            if echo is not None and echo[0] == self.epoch and echo[1] is not None:
                rtt = now - echo[1] - echo[2]
                if rtt >= 0.0:
                    self.round_trips += 1
                    # the smallest round trip of the last second: its offset error is at most rtt / 2 (a first
                    # exchange through a relay that is still starting took 40 ms, and the master, converting the
                    # slave's tick 0 with it, started 20-24 ms off; tests/link/test_relay.py)
                    if self.rtt is None or rtt <= self.rtt or now - self._best_at > 1.0:
                        self.rtt = rtt
                        self.offset = h["t_tx"] + 0.5 * rtt - now
                        self._best_at = now
            if self.peer_epoch is None or h["epoch"] == self.peer_epoch:
                self._last_peer, self._last_rx = h, now
                if self.peer_epoch is None:
                    self.peer_epoch = h["epoch"]
            elif now - self._last_rx > 1.0:
                # our peer has been silent for a second: a restarted peer (new epoch) takes its place
                self._last_peer, self._last_rx, self.peer_epoch = h, now, h["epoch"]
                self.offset = self.rtt = None
            elif h["t0"] is not None and self.t0 is not None:
                self.conflicts.append({"epoch": h["epoch"], "paired_with": self.peer_epoch, "at_s": now})

    def _send(self, now: float) -> None:
        p = self._last_peer
        echo = (p["epoch"], p["t_tx"], now - self._last_rx) if p is not None else None
        self.ch.publish(encode_hello(self.role, self.epoch, now, echo, self.t0, self.peer_epoch))
        self._last_tx = now

    def twins(self, now: float) -> list[int]:
        """Peer epochs other than ours heard in the last second (a second side of the peer's role)."""
        return [e for e, t in self._others.items() if e != self.peer_epoch and now - t < 1.0]

    def step(self, now: float | None = None) -> None:
        now = self.clock() if now is None else now
        self._receive(now)
        p = self._last_peer
        if p is not None and (self.t0 is None or (self._adopted and not self._committed)):
            if p["t0"] is not None and self.offset is not None and p.get("peer_epoch") in (None, self.epoch):
                self.t0 = p["t0"] - self.offset       # the peer's tick 0 (its clock) on ours, with the best offset
                self._adopted = True
            elif self.role == "slave" and self.offset is not None and p["t0"] is None:
                self.t0 = now + self.lead_s          # the leader fixes tick 0
        if now - self._last_tx >= 0.05:
            self._send(now)

    def wait(self, timeout_s: float, where: str, stop=None) -> float:
        """Block (sleeping 5 ms steps) until tick 0 is agreed; returns it on this side's clock."""
        t_end = self.clock() + timeout_s
        since = None
        while True:
            now = self.clock()
            self.step(now)
            twins = self.twins(now)
            if twins:
                peer = "slave" if self.role == "master" else "master"
                raise HandshakeError(f"two {peer}s answer on this session (epochs {self.peer_epoch} and "
                                     f"{twins[0]}): stop one, or give each pair its own --session")
            p = self._last_peer
            elsewhere = (p is not None and p.get("peer_epoch") not in (None, self.epoch) and p["t0"] is not None
                         and now - self._last_rx < 0.2)
            if not elsewhere:
                since = None
            elif since is None:
                since = now
            elif now - since > 2.0:      # the peer has not noticed in 2 s that its old partner is gone: refuse
                other = "slave" if self.role == "slave" else "master"
                raise HandshakeError(f"the {p['role']} on this session is already paired with another {other} "
                                     f"(epoch {p['peer_epoch']}): stop that one first, or use another --session")
            if self.final(now):
                self._committed = True
                self._send(now)
                return self.t0
            if stop is not None and stop.is_set():
                raise HandshakeError("interrupted before the peer was heard")
            if now >= t_end:
                peer = "slave" if self.role == "master" else "master"
                heard = "heard nothing" if self.hellos_heard == 0 else \
                    f"heard {self.hellos_heard} hellos but no round trip completed"
                raise HandshakeError(f"no {peer} answered within {timeout_s:g} s ({heard}) {where}")
            time.sleep(0.005)

    def final(self, now: float) -> bool:
        """Whether tick 0 is settled: our own (the slave leads), or a converted one that is either in the past
        (joining a running peer) or nearer than ``REFINE_UNTIL_S``; until then the conversion is refined with
        the smallest round trip seen (the process waits for tick 0 anyway, so this costs no time)."""
        return self.t0 is not None and (not self._adopted or self.t0 - now <= REFINE_UNTIL_S)

    def poll(self, now: float | None = None) -> None:
        """From the running loop: answer a (re)starting peer; cheap when nothing arrived."""
        now = self.clock() if now is None else now
        rx_before = self._last_rx
        self._receive(now)
        if self._last_rx != rx_before or now - self._last_rx < 1.0:
            if now - self._last_tx >= 0.05:
                self._send(now)

    def summary(self) -> dict:
        return {"peer_epoch": self.peer_epoch, "offset_s": self.offset, "rtt_ms": None if self.rtt is None
                else self.rtt * 1e3, "hellos_heard": self.hellos_heard, "rejected": dict(self.rejects),
                "conflicts": self.conflicts[:10], "conflict_count": len(self.conflicts)}


class HelloChannel:
    """The hello keys on an open Zenoh session: publish on ``pub_key``, hear ``sub_key`` through Zenoh's native
    ring (no Python on Zenoh's threads; ``drain`` on the caller's thread), DROP congestion control."""

    def __init__(self, session, pub_key: str, sub_key: str, capacity: int = 64) -> None:
        import zenoh
        self._pub = session.declare_publisher(pub_key, congestion_control=zenoh.CongestionControl.DROP,
                                              priority=zenoh.Priority.REAL_TIME, express=True)
        self._sub = session.declare_subscriber(sub_key, zenoh.handlers.RingChannel(capacity))
        self._recv = self._sub.handler.try_recv
        self._cap = capacity

    def publish(self, frame: bytes) -> None:
        try:
            self._pub.put(frame)
        except Exception:      # a closed or congested session: the next hello tries again
            pass

    def drain(self) -> list[bytes]:
        out = []
        s = self._recv()
        while s is not None and len(out) < self._cap:
            out.append(s.payload.to_bytes())
            s = self._recv()
        return out

    def close(self) -> None:
        for obj in (self._sub, self._pub):
            try:
                obj.undeclare()
            except Exception:
                pass


def alive_key(session: str, role: str) -> str:
    """``teleop/<session>/alive/<role>``: the Zenoh liveliness token a running side (or the relay, role
    ``link``) declares; ``python -m link.health`` looks for it."""
    from link.transport import keys
    return keys(session).master.rsplit("/", 2)[0] + f"/alive/{role}"


def declare_alive(session, key: str):
    """Declare the liveliness token ``key`` on an open session; None (never raising) where it fails."""
    try:
        return session.liveliness().declare_token(key)
    except Exception:
        return None


def relay_presence(session, session_name: str, timeout_s: float = 1.0) -> str:
    """Whether the relay's liveliness token is reachable from this side, in words (for the relay checks)."""
    key = alive_key(session_name, "link")
    try:
        replies = list(session.liveliness().get(key, timeout=timeout_s))
    except Exception as e:
        return f"could not ask for the relay ({e})"
    if any(getattr(r, "ok", None) is not None for r in replies):
        return "the relay is up"
    return f"no relay seen from this side (no {key} token)"
