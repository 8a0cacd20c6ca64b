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
   returns, the peer's signals are ramped back in over ``ramp_ms`` (soft start), so nothing jumps. The same
   ramp runs at start (the slave is held where it is until the master's first data, then the reference moves
   from there to the master linearly), after an emergency-stop clear, and when the peer restarts (a new
   epoch) even if the watchdog never expired, and when the data jumps ahead (a long delay ended: the sender's
   tick advanced more than the watchdog limit beyond the ticks elapsed here). The position ramp closes the gap
   between what the side used and the live peer position, at most ``reengage_speed_rad_s`` for the slave, so a
   re-engaging slave does not run into the wall; the peer's own motion passes through;
2b. **emergency stop** (:mod:`link.estop`): every ``estop_poll_ms`` the node polls its estop channel (never
   blocking); a latched stop, or the peer's estop flag turning on, puts the side in its safe state as above
   until an explicit clear. Events (tick, kind, source, latency) go into :meth:`Node.summary`;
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
from link.estop import EstopLatch
from link.model import Link, LinkParams
from link.receiver import Receiver, ReceiverParams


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
    # 0.15 rad/s: touching the demo's wall (2 N·m/rad) at this speed raises the contact force by 10 % of its
    # 30 mN·m limit in 10 ms, the reliability issue's recovery-jump goal (v <= 0.1 F_limit / (K_wall 10 ms))
    reengage_speed_rad_s: float = param(0.15, unit="rad/s",
                                        help="slave: while re-engaging (start, after the safe state, a peer "
                                             "restart, or data jumping ahead when a long delay ends) the gap "
                                             "between the held and the live master position closes no faster "
                                             "than this (master rad/s), nor faster than the ramp_ms ramp; the "
                                             "operator's own motion passes through; 0: the time ramp alone",
                                        min=0.0)
    estop_poll_ms: float = param(0.5, unit="ms", help="how often the loop polls its emergency-stop channel",
                                 min=0.0, min_exclusive=True)
    # overload: the loop watching its own timing (issue 9: safety must not depend on it keeping time)
    overload_window_ms: float = param(100.0, unit="ms", help="window over which the node counts its own missed "
                                                            "ticks", min=0.0, min_exclusive=True)
    overload_enter_fraction: float = param(0.3, unit="", help="missed ticks in the window above which the "
                                                              "side enters its overload safe state (the drive "
                                                              "brakes, no law runs)", min=0.0, max=1.0)
    # measured in lockstep (demo scenario, b): the laws hold the force limit (1.00x) with 10-30 % of ticks missed
    # in runs up to 1 ms (the drive's command timeout), and exceed it (1.25-2.06x) when runs of 2-5 ms come
    # every few tens of ms; an isolated longer overrun is survivable only while it is short
    overload_max_gap_ms: float = param(5.0, unit="ms", help="a single overrun longer than this enters the "
                                                            "overload safe state", min=0.0, min_exclusive=True)
    overload_max_timeouts: int = param(2, unit="", help="more overruns than this longer than the drive's "
                                                        "command timeout within the window enter the overload "
                                                        "safe state", min=0)
    overload_exit_fraction: float = param(0.1, unit="", help="the overload safe state ends once the missed "
                                                              "fraction stays at or below this (and no overrun "
                                                              "exceeds overload_max_gap_ms) for "
                                                              "overload_recover_ms", min=0.0, max=1.0)
    overload_recover_ms: float = param(300.0, unit="ms", help="how long the loop must keep time before the "
                                                              "side leaves its overload safe state (then the "
                                                              "law restarts and the peer ramps in)", min=0.0)
    overload_action: str = param("brake", choices=("brake", "hold"),
                                 help="in the overload safe state: hold (the side's safe state: the slave "
                                      "holds its position under its force limit, the master fades its force; "
                                      "the law runs) or brake (no law runs, the drive brakes; the law "
                                      "restarts afterwards)")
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
                 sender: str | None = None, recorder=None, estop=None):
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
        # a peer's epoch is its start time (ns): a replay of an earlier run's frames (an older epoch) never
        # takes over; a restart after the wall clock stepped back is rejected until this side restarts too
        self.receiver = Receiver(ReceiverParams(epoch_rule="increases"))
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
        # emergency stop: a link.estop.Estop (latch + channel), or just a latch fed by the peer's flag
        self.estop_ctl = estop
        self.estop_latch = estop.latch if estop is not None else EstopLatch()
        self.estop_poll_ticks = max(1, int(round(params.estop_poll_ms * 1e-3 / dt_s)))
        self.estop = False            # the latch's state this tick (sent as the estop flag)
        self.force_safe = False       # set by the process while it shuts down
        self._peer_epoch: int | None = None
        self._reengage = False        # the peer restarted (new epoch) while data stayed fresh: ramp again
        self.reengagements = 0
        self.skip_aheads = 0          # accepted messages whose delay dropped by more than the watchdog limit
        self._prev_sent_tick: int | None = None
        self._prev_arrival: int | None = None
        self._gap0 = 0.0              # re-engagement: used minus live peer position when the ramp started
        self._gap = 0.0               # ... and now (0 once re-engaged)
        self.reengage_step = params.reengage_speed_rad_s * dt_s if role == "slave" else 0.0
        # overload supervisor: a ring of per-tick miss flags over overload_window_ms
        self._win = max(1, int(round(params.overload_window_ms * 1e-3 / dt_s)))
        self._misses = bytearray(self._win)
        self._n_miss = 0
        self._missed_run = 0           # consecutive missed ticks so far
        self._enter_misses = params.overload_enter_fraction * self._win
        self._exit_misses = params.overload_exit_fraction * self._win
        self._max_gap = max(1, int(round(params.overload_max_gap_ms * 1e-3 / dt_s)))
        self._timeout_gap = side.drive.timeout_ticks if hasattr(side, "drive") else self._max_gap
        self._timeouts: list[int] = []          # ticks at which overruns past the drive's timeout ended
        self._recover_ticks = int(round(params.overload_recover_ms * 1e-3 / dt_s))
        self.overload = False
        self._calm_since = 0
        self.overload_entries: list[dict] = []
        self.overload_ticks = 0
        self.safe_reason = "no peer yet"
        self.safe_ticks_by_reason: dict[str, int] = {}

    # -- read --------------------------------------------------------------------------------------------
    def _read(self, k: int) -> None:
        frames = self.transport.drain()
        self.received_frames += len(frames)
        if self.link is not None:
            frames = self.link.step(frames, k)
        now = time.monotonic() if frames else 0.0    # a clock read only on ticks that received something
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
                if msg.epoch != self._peer_epoch:
                    if self._peer_epoch is not None:
                        self._reengage = True
                        self.reengagements += 1
                    self._peer_epoch = msg.epoch
                    self._prev_sent_tick = None
                self.estop_latch.peer_flag(msg.estop, msg.epoch, k, now)
        if self.last_arrival_tick == k:
            # what the side will use now against what it used last: if the sender's tick advanced more than the
            # watchdog limit beyond the ticks elapsed here, the data jumped ahead (a long delay ended and the
            # queued samples arrived together or were skipped): the peer may have moved far, so ramp again
            latest = self.receiver.latest
            if self._prev_sent_tick is not None and \
                    (latest.sent_tick - self._prev_sent_tick) - (k - self._prev_arrival) > self.watchdog_ticks:
                self._reengage = True
                self.skip_aheads += 1
            self._prev_sent_tick, self._prev_arrival = latest.sent_tick, k
        if self.estop_ctl is not None and k % self.estop_poll_ticks == 0:
            self.estop_ctl.poll(k)
        self.estop = self.estop_latch.active

    # -- overload supervisor -----------------------------------------------------------------------------
    def _timing(self, k: int, missed: bool) -> None:
        """Count this tick in the miss window (and in the safe state's time by reason); enter or leave the
        overload safe state."""
        if self.safe:
            r = ("shutdown" if self.force_safe else "emergency stop" if self.estop else "overload" if self.overload
                 else "no peer yet" if self.last_arrival_tick is None else "peer silent")
            self.safe_reason = r
            self.safe_ticks_by_reason[r] = self.safe_ticks_by_reason.get(r, 0) + 1
        i = k % self._win
        m = 1 if missed else 0
        self._n_miss += m - self._misses[i]
        self._misses[i] = m
        if not missed and self._missed_run > self._timeout_gap:
            self._timeouts.append(k)
        self._missed_run = self._missed_run + 1 if missed else 0
        while self._timeouts and k - self._timeouts[0] >= self._win:
            self._timeouts.pop(0)
        if not self.overload:
            if self._n_miss > self._enter_misses or self._missed_run > self._max_gap or \
                    len(self._timeouts) > self.p.overload_max_timeouts:
                self.overload = True
                self._calm_since = k
                self.overload_entries.append({
                    "tick": k, "missed_fraction": self._n_miss / self._win, "gap_ms": self._missed_run * self.dt * 1e3})
        else:
            self.overload_ticks += 1
            if self._n_miss > self._exit_misses or self._missed_run > self._timeout_gap or self._timeouts:
                self._calm_since = k
            elif k - self._calm_since >= self._recover_ticks:
                self.overload = False
                if self.p.overload_action == "brake":
                    self.side.restart_law()

    # -- watchdog and blending ---------------------------------------------------------------------------
    def _peer_for_side(self, k: int) -> PeerSample | None:
        msg = self.receiver.latest
        silent = self.last_arrival_tick is None or k - self.last_arrival_tick > self.watchdog_ticks
        fresh = not (silent or self.estop or self.force_safe or self.overload)
        own_x = self.side.x_meas
        if fresh and self.safe:
            # leave the safe state: ramp from what the side saw to the live peer signals
            self.safe = False
            self.resume_tick = k
            self.blend_from = self.used
            self._reengage = False
            self._gap0 = self._gap = self.blend_from[0] - msg.position
        elif fresh and self._reengage:
            # a new peer epoch (or data jumping ahead) without a silence: re-engage with the same ramp
            self._reengage = False
            self.resume_tick = k
            self.blend_from = self.used
            self._gap0 = self._gap = self.blend_from[0] - msg.position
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
                force = self.blend_from[1] + w * (force - self.blend_from[1])
            if self._gap != 0.0:
                # re-engagement: the gap between what the side saw and the live peer position closes over
                # ramp_ms, and (slave) no faster than reengage_speed; the peer's own motion passes through
                g_time = (1.0 - w) * self._gap0
                step = self.reengage_step
                if step > 0.0:
                    g = self._gap
                    g_rate = g - step if g > step else (g + step if g < -step else 0.0)
                    g = g_time if abs(g_time) >= abs(g_rate) else g_rate
                else:
                    g = g_time
                self._gap = g
                pos = pos + g
        self.used = (pos, force)
        if msg is None and self.safe and self.role == "master":
            return None
        age = (k - self.last_arrival_tick) if self.last_arrival_tick is not None else 0
        sent_tick_local = k - age - self.link_delay_ticks - 1
        mode = getattr(msg, "mode", 0) if msg is not None else 0
        return PeerSample(self.receiver.newest_seq or 0, sent_tick_local, pos, 0.0, force, mode)

    # -- one tick ----------------------------------------------------------------------------------------
    def step(self, k: int) -> None:
        self._timing(k, False)
        self._read(k)
        peer = self._peer_for_side(k)
        if self.overload and self.p.overload_action == "brake":
            # the overload safe state: no law runs, the drive brakes; the side still reports where it is
            self.side.hold_step(k, brake=True)
            out = PeerSample(self.side.seq, k, self.side.x_meas, 0.0, self.side.f_hat, 3)
        else:
            out = self.side.step(k, peer)
        if k % self.p.exchange_every == 0:
            self._write(k, out)
        if self.recorder is not None:
            self.recorder(self, k, out, peer)
        self.tick = k

    def hold_step(self, k: int) -> None:
        """A missed tick: the plant moves on with the held input (the drive's watchdog permitting; braking in
        the overload safe state), nothing is read or sent; the miss counts toward the overload supervisor."""
        self._timing(k, True)
        self.side.hold_step(k, brake=self.overload and self.p.overload_action == "brake")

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
            "safe_ticks_by_reason": dict(self.safe_ticks_by_reason),
            "overload": {"entries": len(self.overload_entries), "ticks": self.overload_ticks,
                         "first": self.overload_entries[:20],
                         "window_ms": self.p.overload_window_ms, "enter_fraction": self.p.overload_enter_fraction,
                         "max_gap_ms": self.p.overload_max_gap_ms, "max_timeouts": self.p.overload_max_timeouts},
            "drive": self.side.drive.summary() if hasattr(self.side, "drive") else None,
            "reengagements_new_epoch": self.reengagements,
            "reengagements_skip_ahead": self.skip_aheads,
            "estop": self.estop_ctl.summary() if self.estop_ctl is not None else self.estop_latch.summary(),
            "reference_limited_ticks": getattr(self.side, "reference_limited_ticks", None),
            "inline_link": self.link.counters() if self.link is not None else None,
        }


def _clamp(v: float, bound: float) -> float:
    """A signal the wire format accepts: finite and within +-bound (a non-finite value is sent as 0)."""
    if v != v or v in (math.inf, -math.inf):
        return 0.0
    return bound if v > bound else (-bound if v < -bound else v)
