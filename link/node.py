"""The node runner: one side (master or slave) as a read -> update -> write loop over a transport.

A :class:`Node` owns a side object (``master.side.MasterSide`` or ``slave.side.SlaveSide``: anything with
``step(tick, peer) -> PeerSample``, ``hold_step(tick)`` and the attributes used in :meth:`Node.record`), a
transport (``publish(frame)``, ``drain() -> list[bytes]``), a clock (``wait() -> ticks elapsed``), and
optionally the inline link model that impairs what this node receives. Each tick:

1. **read**: drain the transport; each frame goes through the inline link (if any: its delay counts in this
   node's ticks), then :func:`common.messages.try_decode` (rejects are counted by reason, never raised), then
   the :class:`link.receiver.Receiver` (newest by sequence number, stale and duplicates dropped, epochs);
2. **watchdog**: if the last accepted peer message arrived longer ago than ``watchdog_ms`` *on this node's own
   clock* (no clock sync between hosts needed), the node is in its safe state: the slave holds its position
   under its force limit (its law sees the peer at the slave's own position and no force), the master fades
   the force it renders to zero over ``fade_ms`` (its law sees the peer's force ramp to 0). When fresh data
   returns, the peer's signals are ramped back in over ``ramp_ms`` (soft start), so nothing jumps;
3. **update**: the side's pure step with the (possibly blended) peer sample;
4. **write**: encode and publish this side's message every ``exchange_every`` ticks;
5. telemetry goes into a preallocated recorder (if any).

After an overrun (the clock reports more than one elapsed tick) the missed ticks are integrated with the held
input (``side.hold_step``), as a real plant would move, and the control resumes at the current tick.

The peer's ``sent_tick`` is in the peer's own tick count; the node re-expresses the age of the data on its
own clock as ticks since arrival plus the inline delay plus one tick, which is what the task law needs.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time

import numpy as np

from common.bilateral import PeerSample
from common.messages import (MasterMsg, RejectCounter, SlaveMsg, encode_master_fields, encode_slave_fields,
                             try_decode)
from common.params import Params, param
from link.model import Link, LinkParams
from link.receiver import Receiver


@dataclasses.dataclass(frozen=True)
class NodeParams(Params):
    """Runtime behaviour of a node (both sides)."""

    watchdog_ms: float = param(50.0, unit="ms", help="peer silence after which the side enters its safe state",
                               min=0.0, min_exclusive=True)
    fade_ms: float = param(100.0, unit="ms", help="master: ramp of the rendered force to zero in the safe state",
                           min=0.0)
    ramp_ms: float = param(500.0, unit="ms", help="soft start: ramp of the peer's signals back in after the "
                                                 "safe state (and at start)", min=0.0)
    exchange_every: int = param(1, unit="ticks", help="publish every N ticks (the relay on 2 cores needs > 1)",
                                min=1)
    placement: str = param("inline", help="inline: impair what each node receives, inside the node; relay: "
                                          "a separate teleop-link process impairs (nodes then apply none)",
                           choices=("inline", "relay"))


_AGE_RING = 1 << 20      # the last ~100 s of one-way ages at 10 kHz (8 MB)


def _epoch() -> int:
    return time.time_ns() & ((1 << 62) - 1)


class Node:
    """One side's loop. ``role`` is "master" or "slave"; ``link_in`` the inline impairment of received data."""

    def __init__(self, role: str, side, params: NodeParams, transport, dt_s: float,
                 link_in: LinkParams | None = None, seed: int = 0, key: bytes | None = None,
                 sender: str | None = None, recorder=None):
        if role not in ("master", "slave"):
            raise ValueError(f"role must be master or slave, got {role!r}")
        self.role = role
        self.side = side
        self.p = params
        self.transport = transport
        self.dt = dt_s
        self.key = key
        self.sender = sender or role
        self.epoch = _epoch()
        self.expect = SlaveMsg if role == "master" else MasterMsg
        self.link = Link(link_in, seed=seed) if (link_in is not None and params.placement == "inline") else None
        self.link_delay_ticks = link_in.delay_ticks if self.link is not None else 0
        self.receiver = Receiver()
        self.rejects = RejectCounter()
        self.recorder = recorder
        self.seq = 0
        self.tick = 0
        self.sent = 0
        self.received_frames = 0
        self.last_arrival_tick: int | None = None
        self.watchdog_ticks = max(1, int(round(params.watchdog_ms * 1e-3 / dt_s)))
        self.fade_ticks = max(1, int(round(params.fade_ms * 1e-3 / dt_s)))
        self.ramp_ticks = max(1, int(round(params.ramp_ms * 1e-3 / dt_s)))
        self.safe = True              # no peer yet: start in the safe state, ramp in on first data
        self.safe_since = 0
        self.resume_tick: int | None = None
        self.safe_entries = 0
        self.safe_entry_ticks: list[int] = []
        self.hold_position: float | None = None
        self.last_peer: PeerSample | None = None
        self.blend_from = (0.0, 0.0)  # peer (position, force) the side saw when the ramp started
        self.used = (0.0, 0.0)
        # one-way ages (s) of accepted messages (same-host clocks): a preallocated ring, no growth in the loop
        self._ages = np.empty(_AGE_RING)
        self._n_ages = 0
        self.force_limit = float(min(max(getattr(side, "force_limit", 0.0), 0.0), 1e6))
        self.estop = False            # latched when a peer message carries the estop flag
        self.force_safe = False       # set by the process while it shuts down

    # -- read --------------------------------------------------------------------------------------------
    def _read(self, k: int) -> None:
        frames = self.transport.drain()
        self.received_frames += len(frames)
        if self.link is not None:
            frames = self.link.step(frames, k)
        now = time.monotonic()
        for f in frames:
            msg, reason = try_decode(f, self.expect, self.key)
            if msg is None:
                self.rejects.add(reason)
                continue
            if self.receiver.offer(msg):
                self.last_arrival_tick = k
                age = now - msg.send_time_s
                if age >= 0.0:
                    self._ages[self._n_ages % _AGE_RING] = age
                    self._n_ages += 1
                if msg.estop:
                    self.estop = True

    # -- watchdog and blending ---------------------------------------------------------------------------
    def _peer_for_side(self, k: int) -> PeerSample | None:
        msg = self.receiver.latest
        fresh = (self.last_arrival_tick is not None and k - self.last_arrival_tick <= self.watchdog_ticks
                 and not self.estop and not self.force_safe)
        own_x = self.side.x_meas
        if fresh and self.safe:
            # leave the safe state: ramp from what the side saw to the live peer signals
            self.safe = False
            self.resume_tick = k
            self.blend_from = self.used
        elif not fresh and not self.safe:
            self.safe = True
            self.safe_since = k
            self.safe_entries += 1
            self.safe_entry_ticks.append(k)
            self.hold_position = own_x
            self.blend_from = self.used
        alpha = getattr(self.side, "alpha", 1.0)
        if self.safe:
            if self.role == "slave":
                # hold the slave where it is, under its force limit: peer position = own position / alpha
                hold = (self.hold_position if self.hold_position is not None else own_x) / alpha
                pos, force = hold, 0.0
            else:
                w = min(1.0, (k - self.safe_since) / self.fade_ticks)
                pos = self.blend_from[0]
                force = (1.0 - w) * self.blend_from[1]
        else:
            pos, force = msg.position, msg.force
            w = min(1.0, (k - self.resume_tick) / self.ramp_ticks) if self.resume_tick is not None else 1.0
            if w < 1.0:
                pos = self.blend_from[0] + w * (pos - self.blend_from[0])
                force = self.blend_from[1] + w * (force - self.blend_from[1])
        self.used = (pos, force)
        if msg is None and self.safe and self.role == "master":
            return None
        age = (k - self.last_arrival_tick) if self.last_arrival_tick is not None else 0
        sent_tick_local = k - age - self.link_delay_ticks - 1
        mode = getattr(msg, "mode", 0) if msg is not None else 0
        return PeerSample(self.receiver.newest_seq or 0, sent_tick_local, pos, 0.0, force, mode)

    # -- one tick ----------------------------------------------------------------------------------------
    def step(self, k: int) -> None:
        self._read(k)
        peer = self._peer_for_side(k)
        out = self.side.step(k, peer)
        if k % self.p.exchange_every == 0:
            self._write(k, out)
        if self.recorder is not None:
            self.recorder(self, k, out, peer)
        self.tick = k

    def hold_step(self, k: int) -> None:
        """A missed tick: the plant moves on with the held input, nothing is read or sent."""
        self.side.hold_step(k)

    def _write(self, k: int, out: PeerSample) -> None:
        self.seq += 1
        flags = (1 if self.estop else 0) | (2 if self.safe else 0)
        if self.role == "master":
            frame = encode_master_fields(self.sender, self.epoch, self.seq, k, time.monotonic(),
                                         _clamp(out.position, 1e4), _clamp(out.velocity, 1e5),
                                         _clamp(out.force, 1e6), flags, self.key)
        else:
            frame = encode_slave_fields(self.sender, self.epoch, self.seq, k, time.monotonic(),
                                        _clamp(out.position, 1e4), _clamp(out.velocity, 1e5),
                                        _clamp(out.force, 1e6), self.force_limit, 3 if self.safe else int(out.mode),
                                        flags, self.key)
        self.transport.publish(frame)
        self.sent += 1

    # -- reporting ---------------------------------------------------------------------------------------
    def summary(self) -> dict:
        ages = np.sort(self._ages[:min(self._n_ages, _AGE_RING)])

        def q(p):
            return float(ages[min(len(ages) - 1, int(p * len(ages)))]) if len(ages) else None

        r = self.receiver.counters()
        return {
            "role": self.role, "pid": os.getpid(), "epoch": self.epoch, "ticks": self.tick + 1,
            "messages_sent": self.sent, "messages_received": r["accepted"], "frames_received": self.received_frames,
            "messages_rejected": self.rejects.total, "rejected_by_reason": {k: v for k, v in self.rejects.as_dict().items() if v},
            "messages_lost": r["gaps"], "receiver": r,
            "one_way_age_ms": {"p50": None if q(0.5) is None else 1e3 * q(0.5),
                               "p99": None if q(0.99) is None else 1e3 * q(0.99)},
            "safe_state_entries": self.safe_entries,
            "inline_link": self.link.counters() if self.link is not None else None,
        }


def _clamp(v: float, bound: float) -> float:
    """A signal the wire format accepts: finite and within +-bound (a non-finite value is sent as 0)."""
    if v != v or v in (math.inf, -math.inf):
        return 0.0
    return bound if v > bound else (-bound if v < -bound else v)
