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

Compiled (issue 10): the policy of steps 1-5 is :mod:`link.kernels` (``node_read``: the overload supervisor,
the inline link, the receiver and the read bookkeeping; ``node_supervise``: watchdog, safe state, ramps and
re-engagement; ``node_write``: the frame's bytes; ``wire_decode``: the frames in the layout this node sends)
over the state arrays ``ni`` / ``nf`` / ``qi`` / ``qf`` whose layout that module gives. What stays Python is
what must: the transport, the bytes at the boundary, the HMAC, frames outside the fast layout (decoded by
:func:`common.messages.try_decode`, which names the reject reasons), the estop channel and latch, the side's
step, the recorder and the summary. A later compiled driver calls the side's kernel between ``node_read``
(or ``node_supervise``) and ``node_write`` with the same arrays.

After an overrun (the clock reports more than one elapsed tick) the missed ticks are integrated with the held
input (``side.hold_step``), as a real plant would move, and the control resumes at the current tick.

The peer's ``sent_tick`` is in the peer's own tick count; the node re-expresses the age of the data on its
own clock as ticks since arrival, plus the inline link's hold (its delay and the one tick its model adds), plus
one tick of transport, which is what the task law needs: the data's true age wherever the sides share tick 0.
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np

from common.bilateral import PeerSample
from common.jit import announce
from common.messages import (MAC_LEN, MAX_FRAME_LEN, MIN_KEY_LEN, MIN_PAYLOAD_LEN, REASONS, MasterMsg,
                             RejectCounter, SlaveMsg, _compare, _mac, try_decode)
from common.params import Params, param
from link import kernels as K
from link.estop import EstopLatch
from link.model import LinkParams, LinkState, _advance_faults, init_state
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
    # measured in lockstep (demo scenario, b, the fused driver, the drive holding a stale command up to its 5 ms
    # timeout): random runs of 1-5 ms missed ticks at 2-10 % of all ticks peaked at 1.000-1.027x the force
    # limit; at 20 % the supervisor held the slave in its overload safe state 90-98 % of the run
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


_AGE_RING = K.AGE_RING   # the last ~100 s of one-way ages at 10 kHz (8 MB)
_SAFE_REASONS = ("shutdown", "emergency stop", "overload", "no peer yet", "peer silent")
_REASON_INDEX = {r: i for i, r in enumerate(REASONS)}
_Q0 = 64                  # initial queue rows (grown when a tick could overflow them)
_PAY_W = K.H_PAY + K.P_LEN
_NO_FRAME = b""
_EV_PYTHON = K.EV_OV_ENTER | K.EV_RESTART_LAW | K.EV_SAFE_ENTER     # events the Python around the kernels acts on


def _epoch() -> int:
    return time.time_ns() & ((1 << 62) - 1)


def _sender_words(b: bytes) -> list[int]:
    """A sender's bytes as the payload row's 8 little-endian words (as :func:`link.kernels.wire_decode`)."""
    b = b.ljust(64, b"\0")
    return [int.from_bytes(b[8 * w:8 * w + 8], "little") for w in range(8)]


def decode_frame(frame, expected_type, key, ri: np.ndarray, rf: np.ndarray) -> None:
    """Decode one frame into the payload row ``ri`` / ``rf`` (``P_REASON``: ``P_OK`` or the reject reason's
    index in :data:`common.messages.REASONS`), as :func:`common.messages.try_decode` decides: frames in the
    layout nodes send go through the compiled :func:`link.kernels.wire_decode` (after the length and HMAC
    checks in Python when signed), everything else through ``try_decode`` itself, which names the reason."""
    if type(frame) is bytes:
        tag = 1 if expected_type is MasterMsg else 2
        if key is None:
            if K.wire_decode(frame, tag, ri, rf) == K.P_OK:
                return
        elif (type(key) in (bytes, bytearray) and len(key) >= MIN_KEY_LEN
              and MIN_PAYLOAD_LEN + MAC_LEN <= len(frame) <= MAX_FRAME_LEN):
            payload = frame[:-MAC_LEN]
            if _compare(_mac(key, payload), frame[-MAC_LEN:]) and K.wire_decode(payload, tag, ri, rf) == K.P_OK:
                return
    msg, reason = try_decode(frame, expected_type, key)
    if msg is None:
        ri[K.P_REASON] = _REASON_INDEX[reason]
        return
    snd = msg.sender.encode()
    ri[K.P_REASON] = K.P_OK
    ri[K.P_EPOCH], ri[K.P_SEQ], ri[K.P_SENT] = msg.epoch, msg.seq, msg.sent_tick
    ri[K.P_MODE] = getattr(msg, "mode", 0)
    ri[K.P_FLAGS] = msg.flags
    ri[K.P_SLEN] = len(snd)
    ri[K.P_SND:K.P_SND + 8] = _sender_words(snd)
    rf[K.Q_TIME], rf[K.Q_POS], rf[K.Q_VEL], rf[K.Q_FORCE] = msg.send_time_s, msg.position, msg.velocity, msg.force
    rf[K.Q_LIMIT] = getattr(msg, "force_limit", 0.0)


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
        self._tag = 2 if role == "master" else 1
        self.recorder = recorder
        has_link = link_in is not None and params.placement == "inline"
        self.watchdog_ticks = max(1, int(round(params.watchdog_ms * 1e-3 / dt_s)))
        self.fade_ticks = max(1, int(round(params.fade_ms * 1e-3 / dt_s)))
        self.ramp_ticks = max(1, int(round(params.ramp_ms * 1e-3 / dt_s)))
        self.estop_poll_ticks = max(1, int(round(params.estop_poll_ms * 1e-3 / dt_s)))
        win = max(1, int(round(params.overload_window_ms * 1e-3 / dt_s)))
        max_gap = max(1, int(round(params.overload_max_gap_ms * 1e-3 / dt_s)))
        timeout_gap = side.drive.timeout_ticks if hasattr(side, "drive") else max_gap
        # a peer's epoch is its start time (ns): a replay of an earlier run's frames (an older epoch) never
        # takes over; a restart after the wall clock stepped back is rejected until this side restarts too
        rp = ReceiverParams(epoch_rule="increases")
        own = self.sender.encode()
        # ---- the int state: header, then the regions at the offsets it records
        sizes = [(K.N_O_RX, K.RX_LEN), (K.N_O_SEEN, rp.seq_window), (K.N_O_RET, max(1, rp.retired_epochs_kept)),
                 (K.N_O_LS, K.LK_LEN), (K.N_O_MISS, win), (K.N_O_TO, win + 1), (K.N_O_REJ, len(REASONS)),
                 (K.N_O_SR, K.N_REASONS_SAFE), (K.N_O_SRF, K.N_REASONS_SAFE), (K.N_O_EST, 2 * K.EST_MAX),
                 (K.N_O_PSND, 8), (K.N_O_OSND, max(1, len(own))),
                 (K.N_O_OW, 2 * len(link_in.outage_ticks) if has_link else 0)]
        off = K.N_HEADER
        offsets = {}
        for slot, n in sizes:
            offsets[slot] = off
            off += n
        ni = self.ni = np.zeros(off, np.int64)
        for slot, o in offsets.items():
            ni[slot] = o
        ni[K.N_O_END] = off
        nf = self.nf = np.zeros(K.F_O_AGES + _AGE_RING)
        ni[K.N_SLAVE] = role == "slave"
        ni[K.N_WATCHDOG], ni[K.N_FADE], ni[K.N_RAMP] = self.watchdog_ticks, self.fade_ticks, self.ramp_ticks
        ni[K.N_EXCH], ni[K.N_WIN], ni[K.N_MAXGAP], ni[K.N_TOGAP] = params.exchange_every, win, max_gap, timeout_gap
        ni[K.N_RECOVER] = int(round(params.overload_recover_ms * 1e-3 / dt_s))
        ni[K.N_MAXTO] = params.overload_max_timeouts
        ni[K.N_BRAKE] = params.overload_action == "brake"
        ni[K.N_HASLINK] = has_link
        ni[K.N_EXPECT] = self._tag
        ni[K.N_EPOCH_OWN] = self.epoch
        ni[K.N_OSND_LEN] = len(own)
        ni[offsets[K.N_O_OSND]:offsets[K.N_O_OSND] + len(own)] = list(own)
        ni[K.N_SAFE] = 1              # no peer yet: start in the safe state, ramp in on first data
        ni[K.N_SAFE_REASON] = 3
        nf[K.F_ENTER] = params.overload_enter_fraction * win
        nf[K.F_EXIT] = params.overload_exit_fraction * win
        nf[K.F_RSTEP] = params.reengage_speed_rad_s * dt_s if role == "slave" else 0.0
        self.force_limit = float(min(max(getattr(side, "force_limit", 0.0), 0.0), 1e6))
        nf[K.F_FLIMIT] = self.force_limit
        self._win = win
        # ---- the receiver and the inline link, over views of that state
        o_rx, o_seen, o_ret, o_ls = (offsets[K.N_O_RX], offsets[K.N_O_SEEN], offsets[K.N_O_RET],
                                     offsets[K.N_O_LS])
        self.receiver = Receiver.over(rp, ni[o_rx:o_rx + K.RX_LEN], ni[o_seen:o_ret], ni[o_ret:o_ls])
        self._lstate: LinkState | None = None
        if has_link:
            self._lstate = init_state(link_in, seed=seed, n_int=K.P_LEN, n_float=K.Q_LEN,
                                      ls=ni[o_ls:o_ls + K.LK_LEN], lf=nf[K.F_O_LF:K.F_O_LF + K.LF_LEN])
        # the inline link model holds a frame for its delay plus one tick (a 0 ms link delivers what it is fed at
        # tick j at j + 1: link.model), and that tick is part of the data's age too
        self.link_delay_ticks = link_in.delay_ticks + 1 if has_link else 0
        ni[K.N_LDELAY] = self.link_delay_ticks
        if has_link:                           # the outage windows, in the node's state (a node's link is fixed)
            o = offsets[K.N_O_OW]
            ni[o:off] = self._lstate.ow[:off - o]
            self._lstate.ow = ni[o:off]
        self._alloc(_Q0)
        self._buf = np.zeros(K.MSG_MAX_FRAME, np.uint8)
        self._mv = memoryview(self._buf)
        # emergency stop: a link.estop.Estop (latch + channel), or just a latch fed by the peer's flag
        self.estop_ctl = estop
        self.estop_latch = estop.latch if estop is not None else EstopLatch()
        self.safe_entry_ticks: list[int] = []
        self.overload_entries: list[dict] = []
        self._warm()

    def _warm(self) -> None:
        """Call every kernel the loop calls once, on copies of this node's state, so that a real-time process
        loads (or, on a fresh checkout, compiles) the compiled code here, before its start time, never in its
        loop (issue 10, item 3). The copies have the state's dtypes and layouts, hence the loop's signatures."""
        announce("a node (link model, receiver, policy, wire)")
        ni, nf, qi, qf = self.ni.copy(), self.nf.copy(), self.qi.copy(), self.qf.copy()
        buf = np.zeros(K.MSG_MAX_FRAME, np.uint8)
        frame = memoryview(buf)[:K.node_write(ni, nf, buf, 0, 0.0, 0.0, 0.0, 0.0, 0)].tobytes()
        K.node_read(ni, nf, qi, qf, _NO_FRAME, 0, 0, 0.0, False, False, 0.0, 1.0)
        K.node_read(ni, nf, qi, qf, frame, 1, 1, 0.0, False, False, 0.0, 1.0)
        K.node_supervise(ni, nf, 1, False, 0.0, 1.0)
        K.node_timing(ni, nf, 2, True)
        cap = int(ni[K.N_CAP])
        K.wire_decode(frame, self._tag, qi[2 * cap, K.H_PAY:], qf[2 * cap])
        o = int(ni[K.N_O_LS])
        K.mt_random(ni[o:o + K.LK_LEN][K.LK_MT:])      # a burst-loss window's first draw (at a fault edge)

    # -- state arrays ------------------------------------------------------------------------------------
    def _alloc(self, cap: int) -> None:
        """Queue arrays of ``cap`` rows per region (the link's heap kept)."""
        old = getattr(self, "qi", None)
        qi = np.zeros((4 * cap, _PAY_W), np.int64)
        qf = np.zeros((4 * cap, K.Q_LEN))
        if old is not None:
            c0 = int(self.ni[K.N_CAP])
            n = int(self.ni[self.ni[K.N_O_LS] + K.LK_N])
            qi[:n] = old[:n]
            qf[:n] = self.qf[:n]
        self.qi, self.qf = qi, qf
        self.ni[K.N_CAP] = cap
        if self._lstate is not None:           # the link state's views of the node's queue
            s = self._lstate
            s.hi, s.hf = qi[:cap], qf[:cap]

    def _grow(self, need: int) -> None:
        cap = int(self.ni[K.N_CAP])
        while cap < need:
            cap *= 2
        self._alloc(cap)

    # -- read --------------------------------------------------------------------------------------------
    def _decode(self, frames: list) -> None:
        """Decode this tick's frames into the inbox rows: the compiled fast path for the layout nodes send,
        :func:`common.messages.try_decode` (reasons and all) for everything else."""
        n = len(frames)
        cap = int(self.ni[K.N_CAP])
        if n > cap:
            self._grow(n)
            cap = int(self.ni[K.N_CAP])
        qi, qf = self.qi, self.qf
        base = 2 * cap
        for j, f in enumerate(frames):
            decode_frame(f, self.expect, self.key, qi[base + j, K.H_PAY:], qf[base + j])

    def _estop_tick(self, k: int, now: float) -> bool:
        """The latch sees this tick's accepted peer flags (the changes only), then the channel is polled."""
        ni = self.ni
        n = int(ni[K.N_EST_N])
        if n:
            o = int(ni[K.N_O_EST])
            latch = self.estop_latch
            for e in range(min(n, K.EST_MAX)):
                latch.peer_flag(bool(ni[o + 2 * e]), int(ni[o + 2 * e + 1]), k, now)
        if self.estop_ctl is not None and k % self.estop_poll_ticks == 0:
            self.estop_ctl.poll(k)
        return self.estop_latch.active

    def _events(self, ev: int, k: int) -> None:
        if ev & K.EV_OV_ENTER:
            ni = self.ni
            n_miss, run = int(ni[K.N_NMISS]), int(ni[K.N_MRUN])
            self.overload_entries.append({"tick": k, "missed_fraction": n_miss / self._win,
                                          "gap_ms": run * self.dt * 1e3})
        if ev & K.EV_RESTART_LAW:
            self.side.restart_law()
        if ev & K.EV_SAFE_ENTER:
            self.safe_entry_ticks.append(k)

    # -- one tick ----------------------------------------------------------------------------------------
    def step(self, k: int) -> None:
        frames = self.transport.drain()
        n = len(frames)
        frame = _NO_FRAME
        if n == 1 and self.key is None and type(frames[0]) is bytes:
            frame = frames[0]            # decoded by node_read itself (the fast path), else by _decode below
        elif n:
            self._decode(frames)
        side = self.side
        now = time.monotonic()
        poll = self.estop_ctl is not None and k % self.estop_poll_ticks == 0
        alpha = getattr(side, "alpha", 1.0)
        r = K.node_read(self.ni, self.nf, self.qi, self.qf, frame, n, k, now, self.estop_latch.active,
                        poll, side.x_meas, alpha)
        while r[0] < 0:
            if r[0] == K.EV_FAULT_EDGE:
                _advance_faults(self._lstate, k)
            elif r[0] == K.EV_GROW:
                self._grow(int(self.ni[self.ni[K.N_O_LS] + K.LK_N]) + 2 * n)
                if frame is _NO_FRAME:
                    self._decode(frames)
            else:
                frame = _NO_FRAME
                self._decode(frames)
            r = K.node_read(self.ni, self.nf, self.qi, self.qf, frame, n, k, now,
                            self.estop_latch.active, poll, side.x_meas, alpha)
        ev = r[0]
        if ev & K.EV_NEED_ESTOP:
            self._events(ev, k)
            r = K.node_supervise(self.ni, self.nf, k, self._estop_tick(k, now), side.x_meas, alpha)
            ev = r[0]
        if ev & _EV_PYTHON:
            self._events(ev, k)
        peer = None if ev & K.EV_PEER_NONE else PeerSample(r[1], r[2], r[3], 0.0, r[4], r[5])
        if ev & K.EV_BRAKE:
            # the overload safe state: no law runs, the drive brakes; the side still reports where it is
            side.hold_step(k, brake=True)
            out = PeerSample(side.seq, k, side.x_meas, 0.0, side.f_hat, 3)
        else:
            out = side.step(k, peer)
        if k % self.p.exchange_every == 0:
            n = K.node_write(self.ni, self.nf, self._buf, k, time.monotonic(), out.position, out.velocity,
                             out.force, int(out.mode))
            frame = self._mv[:n].tobytes()
            if self.key is not None:
                frame += _mac(self.key, frame)
            self.transport.publish(frame)
        if self.recorder is not None:
            self.recorder(self, k, out, peer)

    def hold_step(self, k: int) -> None:
        """A missed tick: the plant moves on with the held input (the drive's watchdog permitting; braking in
        the overload safe state), nothing is read or sent; the miss counts toward the overload supervisor."""
        ev = K.node_timing(self.ni, self.nf, k, True)
        if ev:
            self._events(ev, k)
        self.side.hold_step(k, brake=self.overload and self.p.overload_action == "brake")

    # -- the state, by name ------------------------------------------------------------------------------
    def _flag(slot: int, doc: str) -> property:          # noqa: N805  (a helper of the class body)
        return property(lambda self: bool(self.ni[slot]), doc=doc)

    def _int(slot: int, doc: str) -> property:           # noqa: N805
        return property(lambda self: int(self.ni[slot]), doc=doc)

    def _opt(has: int, slot: int, doc: str) -> property:  # noqa: N805
        return property(lambda self: int(self.ni[slot]) if self.ni[has] else None, doc=doc)

    safe = _flag(K.N_SAFE, "in the safe state this tick")
    overload = _flag(K.N_OVERLOAD, "in the overload safe state")
    estop = _flag(K.N_ESTOP, "the estop latch's state this tick (sent as the estop flag)")
    tick = _int(K.N_TICK, "the last tick stepped")
    seq = _int(K.N_SEQ, "the last sequence number sent")
    sent = _int(K.N_SENT, "messages published")
    received_frames = _int(K.N_FRAMES, "frames drained from the transport")
    safe_since = _int(K.N_SAFE_SINCE, "tick the safe state was last entered")
    safe_entries = _int(K.N_SAFE_ENTRIES, "safe-state entries after the first data")
    reengagements = _int(K.N_REENGS, "re-engagements on a new peer epoch")
    skip_aheads = _int(K.N_SKIPS, "accepted messages whose delay dropped by more than the watchdog limit")
    overload_ticks = _int(K.N_OV_TICKS, "ticks in the overload safe state")
    last_arrival_tick = _opt(K.N_HAS_ARR, K.N_ARR, "tick the last peer message was accepted (None: never)")
    resume_tick = _opt(K.N_HAS_RESUME, K.N_RESUME, "tick the last ramp started (None: never)")
    del _flag, _int, _opt

    @property
    def force_safe(self) -> bool:
        """Set by the process while it shuts down: the side goes to its safe state."""
        return bool(self.ni[K.N_FORCE_SAFE])

    @force_safe.setter
    def force_safe(self, value: bool) -> None:
        self.ni[K.N_FORCE_SAFE] = bool(value)

    @property
    def used(self) -> tuple[float, float]:
        """The peer (position, force) the side's law used this tick."""
        return float(self.nf[K.F_USED_POS]), float(self.nf[K.F_USED_F])

    @property
    def blend_from(self) -> tuple[float, float]:
        """The peer (position, force) the side saw when the last ramp or fade started."""
        return float(self.nf[K.F_BF_POS]), float(self.nf[K.F_BF_F])

    @property
    def hold_position(self) -> float | None:
        """The slave's own position when it last entered the safe state (None: never)."""
        return float(self.nf[K.F_HOLD]) if self.ni[K.N_HAS_HOLD] else None

    @property
    def _gap(self) -> float:
        return float(self.nf[K.F_GAP])

    @property
    def _reengage(self) -> bool:
        return bool(self.ni[K.N_REENG])

    @property
    def safe_reason(self) -> str:
        return _SAFE_REASONS[int(self.ni[K.N_SAFE_REASON])]

    @property
    def safe_ticks_by_reason(self) -> dict[str, int]:
        """Ticks spent in the safe state by reason, in the order the reasons first occurred."""
        ni = self.ni
        o, f = int(ni[K.N_O_SR]), int(ni[K.N_O_SRF])
        seen = [(int(ni[f + i]), i) for i in range(K.N_REASONS_SAFE) if ni[o + i]]
        return {_SAFE_REASONS[i]: int(ni[o + i]) for _, i in sorted(seen)}

    @property
    def rejects(self) -> RejectCounter:
        """Rejected frames by reason (a fresh :class:`common.messages.RejectCounter` of the counts)."""
        rc = RejectCounter()
        o = int(self.ni[K.N_O_REJ])
        for i, reason in enumerate(REASONS):
            for _ in range(int(self.ni[o + i])):
                rc.add(reason)
        return rc

    @property
    def link(self):
        """The inline link's state (:class:`link.model.LinkState`; None without one)."""
        return self._lstate

    # -- reporting ---------------------------------------------------------------------------------------
    def summary(self) -> dict:
        n_ages = int(self.ni[K.N_NAGES])
        ages = np.sort(self.nf[K.F_O_AGES:K.F_O_AGES + min(n_ages, _AGE_RING)])

        def q(p):
            return float(ages[min(len(ages) - 1, int(p * len(ages)))]) if len(ages) else None

        r = self.receiver.counters()
        rej = self.rejects
        return {
            "role": self.role, "pid": os.getpid(), "epoch": self.epoch, "ticks": self.tick + 1,
            "messages_sent": self.sent, "messages_received": r["accepted"], "frames_received": self.received_frames,
            "messages_rejected": rej.total, "rejected_by_reason": {k: v for k, v in rej.as_dict().items() if v},
            "messages_lost": r["gaps"], "receiver": r,
            "one_way_age_ms": {"p50": None if q(0.5) is None else 1e3 * q(0.5),
                               "p99": None if q(0.99) is None else 1e3 * q(0.99)},
            "safe_state_entries": self.safe_entries,
            "safe_ticks_by_reason": self.safe_ticks_by_reason,
            "overload": {"entries": len(self.overload_entries), "ticks": self.overload_ticks,
                         "first": self.overload_entries[:20],
                         "window_ms": self.p.overload_window_ms, "enter_fraction": self.p.overload_enter_fraction,
                         "max_gap_ms": self.p.overload_max_gap_ms, "max_timeouts": self.p.overload_max_timeouts},
            "drive": self.side.drive.summary() if hasattr(self.side, "drive") else None,
            "reengagements_new_epoch": self.reengagements,
            "reengagements_skip_ahead": self.skip_aheads,
            "estop": self.estop_ctl.summary() if self.estop_ctl is not None else self.estop_latch.summary(),
            "reference_limited_ticks": getattr(self.side, "reference_limited_ticks", None),
            "inline_link": self._lstate.counters() if self._lstate is not None else None,
        }
