"""The node lockstep run as ONE compiled loop (issue 10: >= 200x real time through the node policy).

:func:`run_nodes_fused` returns exactly what :func:`experiments.lockstep.run_nodes` returns (every signal, bit for
bit: ``tests/experiments/test_fused.py``), but the ticks run in :func:`_fused`, one :func:`common.jit.kernel`
loop that, per tick and per node, does what :meth:`link.node.Node.step` / :meth:`~link.node.Node.hold_step` do
with the same kernels on the same arrays: ``node_timing`` / ``node_read`` (the frames of the in-memory transport
are bytes in a preallocated uint8 ring per node, decoded by ``wire_decode`` into the node's inbox rows),
``node_supervise``, the side's step kernel (``master_step_kernel`` / ``slave_step_kernel`` after
``slave_refill_noise_kernel``, or the hold kernel), ``node_write`` into the node's outbox, and the records.

One implementation: the nodes and sides are built by the existing Python classes (:class:`link.node.Node`,
:class:`master.side.MasterSide`, :class:`slave.side.SlaveSide`: they pack the parameters and own the state
arrays), and the kernel only drives their arrays. What is Python in the node stays Python, reached by leaving
the kernel at that tick (a chunked loop): the kernel returns a code with the tick and the node, the driver
runs the node's own Python for it, and the kernel resumes at the same point of the same tick. That happens
only on rare ticks:

* any event bit of ``_EV_PYTHON`` (overload entry record, ``restart_law``, safe-state entry record):
  ``Node._events``;
* ``EV_NEED_ESTOP`` (an accepted peer message changed the (estop flag, epoch) pair, e.g. the peer's first
  message): ``Node._estop_tick`` (the latch) and ``node_supervise`` with its answer;
* ``node_read``'s ``EV_FAULT_EDGE`` / ``EV_GROW`` (a link fault edge: ``link.model._advance_faults``; the queue
  must grow: ``Node._grow``), and more frames than inbox rows (``Node._grow``);
* a ``kill_master`` / ``kill_slave`` fault's edges: the side and node restart as in ``run_nodes``.

``now`` (the frames' send time and the one-way age ring, which no returned signal depends on) is
``time.monotonic()`` at the start plus ``k dt`` instead of the wall clock read each tick.

Not supported: a frame the compiled decoder does not take (never produced by ``node_write``; raises
RuntimeError), a node with an estop channel (``run_nodes`` has none).

Speed (``python -m bench.fused``, 10 s runs, 2-core machine under load, warm cache): the compiled loop takes
0.44-0.47 us per tick for both nodes in a and b (210-230x real time: issue 10's 200x) and 0.54-0.56 us in c,
down from 1.56-1.71 us in the same runs before the changes below. What it took (perf, with the JIT code's
symbols): the kernels run without numba's reference counting (``common.jit``: the NRT_incref/NRT_decref calls
of array views and array arguments were ~40 % of the loop), the small per-tick helpers are inlined (an array
argument is a 7-9 word descriptor copied on the stack at every call), each node's tick is :func:`_node_tick`
inlined on that node's own arrays (choosing arrays per node and tick spilled their descriptors), and the
link's heap sifts with a hole. What is left is roughly a third each: the two sides' laws and plants,
``node_read`` (the link model, receiver and supervision), and the records, the wire and the calls between
them. The whole call (building the sides and nodes in Python
included) adds ~0.35-0.39 us per tick of a 10 s run.
"""

from __future__ import annotations

import time

import numpy as np

from common.environment import trajectory_eval
from common.jit import kernel
from common.plants import S_V, S_X, plant_contact_force
from common.smc import HC_MODE
from link import kernels as K
from master.side import (MP_O_HAND, MP_O_HAND_N, MP_OS_PLANT, MS_F_HAT, MS_U, MS_X_MEAS,
                         master_hold_kernel, master_step_kernel)
from slave.side import (SP_O_WALL, SP_O_WALL_N, SP_OS_LAW, SP_OS_PLANT, SS_F_HAT, SS_U, SS_X_MEAS,
                        slave_hold_kernel, slave_refill_noise_kernel, slave_step_kernel)

#: the records, in run_nodes' order (rows of the kernel's record array)
KEYS = ("t", "x_m", "x_s", "f_m", "f_s", "u_m", "u_s", "mode", "safe_m", "safe_s", "age_m", "age_s",
        "peer_x_m", "peer_f_m", "peer_x_s", "peer_f_s", "overload_m", "overload_s", "f_m_hat", "f_s_hat")
#: what :func:`run_nodes_fused` (and :func:`experiments.lockstep.run_nodes`) return: the recorded signals, then the
#: drives' trips (per tick, derived after the run: :func:`experiments.lockstep.trip_trace`)
RECORDED_KEYS = KEYS + ("trip_m", "trip_s")
(R_T, R_XM, R_XS, R_FM, R_FS, R_UM, R_US, R_MODE, R_SM, R_SS, R_AM, R_AS, R_PXM, R_PFM, R_PXS, R_PFS, R_OM,
 R_OS, R_FMH, R_FSH) = range(len(KEYS))

#: what the kernel returns (its first value): done with the chunk, or the node's Python must run at that tick
DONE, PY_READ, PY_EVENTS, PY_HOLD_EVENTS, PY_GROW_INBOX, BAD_FRAME, INBOX_FULL = range(7)
_CODE_NAMES = ("done", "py_read", "py_events", "py_hold_events", "py_grow_inbox", "bad_frame", "inbox_full")
#: where a node's tick resumes: from its start (redone: nothing changed yet), after the read and supervision
#: (the peer sample in ``r_i`` / ``r_f``), after a missed tick's timing
PH_START, PH_AFTER_READ, PH_AFTER_TIMING = 0, 1, 2
_EV_PYTHON = K.EV_OV_ENTER | K.EV_RESTART_LAW | K.EV_SAFE_ENTER    # as link.node._EV_PYTHON
_EMPTY = np.zeros(0, np.uint8)


@kernel(forceinline=True)
def _node_tick(slave, phase, k, now, dt, latch, ni, nf, qi, qf, P, S, miss, exch, plant_o, traj, hand_kb, alpha, cp,
               mode_off, rngs, ibuf, ilen, icount, obuf, olen, r_i, r_f, rec):
    """A node's tick ``k`` (the slave's if ``slave``, else the master's) from ``phase``: DONE, or the code of what
    the node's Python must do before the tick resumes. Inlined into :func:`_fused` once per node, on that node's
    own arrays: choosing a node's arrays at run time cost more than the node's policy itself (the arrays'
    descriptors copied and spilled each tick)."""
    j = 1 if slave else 0
    hk, hb, release_s = hand_kb         # the hand's stiffness, damping and release time (negative: never)
    rng_sg, rng_lc = rngs
    own_x_slot = SS_X_MEAS if slave else MS_X_MEAS
    t = k * dt
    ps = S[plant_o:]
    if phase == PH_START:
        # true signals at the start of the tick
        if slave:
            rec[R_XS, k] = ps[S_X]
            xw, vw = trajectory_eval(traj, t)
            rec[R_FS, k] = plant_contact_force(cp, ps, xw, vw, 0.0, 0.0)
        else:
            rec[R_XM, k] = ps[S_X]
            xh, vh = trajectory_eval(traj, t)
            if release_s >= 0.0 and t >= release_s:
                rec[R_FM, k] = 0.0              # the operator let go (MasterSide.hand_force_on_device)
            else:
                rec[R_FM, k] = -(hk * (xh - ps[S_X]) + hb * (vh - ps[S_V]))
        if miss[k]:
            ev = K.node_timing(ni, nf, k, True)
            if ev != 0:
                r_i[j, 0] = ev
                return PY_HOLD_EVENTS
            phase = PH_AFTER_TIMING
        else:
            n_in = icount[j]
            cap = ni[K.N_CAP]
            if n_in > cap:
                return PY_GROW_INBOX
            base = 2 * cap
            for i in range(n_in):
                if K.wire_decode(ibuf[j, i, :ilen[j, i]], ni[K.N_EXPECT], qi[base + i, K.H_PAY:],
                                 qf[base + i]) != K.P_OK:
                    return BAD_FRAME
            r = K.node_read(ni, nf, qi, qf, _EMPTY, n_in, k, now, latch[j] != 0, False, S[own_x_slot], alpha)
            if r[0] < 0:
                r_i[j, 0] = r[0]
                return PY_READ
            icount[j] = 0                              # drained
            r_i[j, 0], r_i[j, 1], r_i[j, 2], r_i[j, 3] = r[0], r[1], r[2], r[5]
            r_f[j, 0], r_f[j, 1] = r[3], r[4]
            if r[0] & (K.EV_NEED_ESTOP | _EV_PYTHON):
                return PY_EVENTS
            phase = PH_AFTER_READ
    if phase == PH_AFTER_TIMING:
        brake = ni[K.N_OVERLOAD] != 0 and ni[K.N_BRAKE] != 0
        if slave:
            slave_hold_kernel(P, S, k, brake)
        else:
            master_hold_kernel(P, S, k, brake)
        olen[j] = 0
    else:
        ev = r_i[j, 0]
        if ev & K.EV_BRAKE:
            if slave:
                slave_hold_kernel(P, S, k, True)
            else:
                master_hold_kernel(P, S, k, True)
            x_out = S[SS_X_MEAS] if slave else S[MS_X_MEAS]
            f_out = S[SS_F_HAT] if slave else S[MS_F_HAT]
            mode = 3
        else:
            has = (ev & K.EV_PEER_NONE) == 0
            pos = r_f[j, 0] if has else 0.0
            force = r_f[j, 1] if has else 0.0
            age = k - r_i[j, 2] if has else 0
            if slave:
                slave_refill_noise_kernel(P, S, rng_sg, rng_lc)
                x_out, f_out, mode = slave_step_kernel(P, S, k, pos, force, age, has)
            else:
                x_out, f_out, mode = master_step_kernel(P, S, k, pos, force, age, has)
        if k % exch == 0:
            olen[j] = K.node_write(ni, nf, obuf[j], k, now, x_out, 0.0, f_out, mode)
        else:
            olen[j] = 0
    # the records after the step
    safe = ni[K.N_SAFE] != 0
    age_rec = float(k - ni[K.N_ARR]) if ni[K.N_HAS_ARR] != 0 else -1.0
    if slave:
        rec[R_US, k] = S[SS_U]
        rec[R_FSH, k] = S[SS_F_HAT]
        rec[R_OS, k] = 1.0 if ni[K.N_OVERLOAD] != 0 else 0.0
        rec[R_MODE, k] = 3.0 if safe else (float(int(S[mode_off])) if mode_off >= 0 else 0.0)
        rec[R_SS, k] = 1.0 if safe else 0.0
        rec[R_AS, k] = age_rec
        rec[R_PXS, k], rec[R_PFS, k] = nf[K.F_USED_POS], nf[K.F_USED_F]
    else:
        rec[R_UM, k] = S[MS_U]
        rec[R_FMH, k] = S[MS_F_HAT]
        rec[R_OM, k] = 1.0 if ni[K.N_OVERLOAD] != 0 else 0.0
        rec[R_SM, k] = 1.0 if safe else 0.0
        rec[R_AM, k] = age_rec
        rec[R_PXM, k], rec[R_PFM, k] = nf[K.F_USED_POS], nf[K.F_USED_F]
    return DONE


@kernel
def _fused(k0, j0, phase0, k_end, up, now0, dt, latch,
           ni_m, nf_m, qi_m, qf_m, P_m, S_m, miss_m, exch_m, plant_m, hk, hb, release_s, hand,
           ni_s, nf_s, qi_s, qf_s, P_s, S_s, miss_s, exch_s, plant_s, alpha_s, wall, cp_s, mode_off, rng_sg, rng_lc,
           ibuf, ilen, icount, obuf, olen, r_i, r_f, rec):
    """Ticks ``[k0, k_end)`` of both nodes, from node ``j0``'s ``phase0`` at ``k0``; returns (code, tick, node):
    DONE at ``k_end``, else where the node's Python must run before resuming there."""
    cap_in = ibuf.shape[1]
    j = j0
    phase = phase0
    for k in range(k0, k_end):
        now = now0 + k * dt
        if j == 0:
            rec[R_T, k] = k * dt
            if up[0] != 0:
                code = _node_tick(False, phase, k, now, dt, latch, ni_m, nf_m, qi_m, qf_m, P_m, S_m, miss_m,
                                  exch_m, plant_m, hand, (hk, hb, release_s), 1.0, cp_s, -1, (rng_sg, rng_lc),
                                  ibuf, ilen, icount, obuf, olen, r_i, r_f, rec)
                if code != DONE:
                    return code, k, 0
            phase = PH_START
        if up[1] != 0:
            code = _node_tick(True, phase, k, now, dt, latch, ni_s, nf_s, qi_s, qf_s, P_s, S_s, miss_s,
                              exch_s, plant_s, wall, (0.0, 0.0, -1.0), alpha_s, cp_s, mode_off, (rng_sg, rng_lc),
                              ibuf, ilen, icount, obuf, olen, r_i, r_f, rec)
            if code != DONE:
                return code, k, 1
        phase = PH_START
        j = 0
        # what one side published reaches the other's next read, if that side is running
        for src in range(2):
            dst = 1 - src
            if up[src] != 0 and olen[src] > 0 and up[dst] != 0:
                c = icount[dst]
                if c >= cap_in:
                    return INBOX_FULL, k, dst
                n = olen[src]
                for i in range(n):
                    ibuf[dst, c, i] = obuf[src, i]
                ilen[dst, c] = n
                icount[dst] = c + 1
            olen[src] = 0
        for i in range(2):
            if up[i] == 0:
                icount[i] = 0
    return DONE, k_end, 0


def _longest_run(miss: np.ndarray) -> int:
    """The longest run of consecutive True values (0 for none), without a Python loop over the ticks (that
    loop took 30 ms of a 10 s run's 150, twice per run)."""
    m = np.asarray(miss, bool)
    if not m.any():
        return 0
    edges = np.flatnonzero(np.diff(np.concatenate(([0], m.view(np.int8), [0]))))   # run starts, ends alternate
    return int(np.max(edges[1::2] - edges[::2]))


def run_nodes_fused(sc, miss_master: np.ndarray | None = None, miss_slave: np.ndarray | None = None, *,
                    stats: dict | None = None) -> dict[str, np.ndarray]:
    """:func:`experiments.lockstep.run_nodes`, bit for bit, as one compiled loop (see the module's docstring).

    ``stats`` (a dict, optional) receives ``loop_s`` (seconds inside the compiled loop), ``setup_s`` (building
    the sides and nodes), ``kernel_calls`` and the count of each return code (``returns``: how often the
    node's Python ran)."""
    from experiments.lockstep import _Loopback, node_pair
    from link.model import _advance_faults

    dt = sc.dt_s
    n, down, new_master, new_slave = node_pair(sc)

    for name, miss in (("miss_master", miss_master), ("miss_slave", miss_slave)):
        if miss is not None and len(miss) < n:
            raise ValueError(f"{name}: {len(miss)} ticks for a run of {n}")
    no_miss = np.zeros(n, bool)
    miss_m = no_miss if miss_master is None else np.ascontiguousarray(np.asarray(miss_master, bool))
    miss_s = no_miss if miss_slave is None else np.ascontiguousarray(np.asarray(miss_slave, bool))
    if len(miss_m) < n + 1:       # the kernel reads miss[k] for k < n only; keep a bool array either way
        miss_m = np.concatenate([miss_m, np.zeros(1, bool)])
    if len(miss_s) < n + 1:
        miss_s = np.concatenate([miss_s, np.zeros(1, bool)])

    t_setup = time.perf_counter()
    loop_s = 0.0
    calls = 0
    returns: dict[str, int] = {}
    tm, ts = _Loopback(), _Loopback()
    nodes = [None, None]
    sides = [None, None]
    sides[0], nodes[0] = new_master(tm)
    sides[1], nodes[1] = new_slave(ts)
    for nd in nodes:
        if nd.estop_ctl is not None or nd.key is not None:
            raise NotImplementedError("run_nodes_fused: a node with an estop channel or a key")
    rec = np.full((len(KEYS), n), np.nan)
    # the in-memory transport: a node's inbox holds what the peer published since its last read (one frame a
    # tick at most, so a missed run plus two)
    cap_in = max(_longest_run(miss_m), _longest_run(miss_s)) + 2
    ibuf = np.zeros((2, cap_in, K.MSG_MAX_FRAME), np.uint8)
    ilen = np.zeros((2, cap_in), np.int64)
    icount = np.zeros(2, np.int64)
    obuf = np.zeros((2, K.MSG_MAX_FRAME), np.uint8)
    olen = np.zeros(2, np.int64)
    r_i = np.zeros((2, 4), np.int64)
    r_f = np.zeros((2, 2))
    latch = np.zeros(2, np.int64)
    up = np.ones(2, np.int64)
    alpha_s = float(getattr(sides[1], "alpha", 1.0))
    now0 = time.monotonic()

    def side_args():
        m, s = sides
        hand = m.P[int(m.P[MP_O_HAND]):int(m.P[MP_O_HAND]) + int(m.P[MP_O_HAND_N])]
        wall = s.P[int(s.P[SP_O_WALL]):int(s.P[SP_O_WALL]) + int(s.P[SP_O_WALL_N])]
        cp = s.plant.inner.P if s.pea else s.plant.P
        mode_off = int(s.P[SP_OS_LAW]) + HC_MODE if hasattr(s.law_state, "mode") else -1
        if s.pea:
            rng_sg, rng_lc = s.sg._rng, s.lc._rng
        else:
            rng_sg, rng_lc = np.random.default_rng(0), np.random.default_rng(1)    # unused (RE-40)
        return (hand, wall, cp, mode_off, rng_sg, rng_lc, int(m.P[MP_OS_PLANT]), int(s.P[SP_OS_PLANT]))

    sargs = side_args()
    hk, hb = float(sc.master.hand.stiffness), float(sc.master.hand.damping)
    release_s = -1.0 if sc.master.hand.release_s is None else float(sc.master.hand.release_s)
    events = sorted({k for w in down.values() for ab in w for k in ab if 0 <= k < n})
    k, j, phase = 0, 0, PH_START
    setup_s = time.perf_counter() - t_setup
    while k < n:
        k_end = n
        if events and events[0] <= k:
            if j == 0 and phase == PH_START and events[0] == k:
                events.pop(0)
                m_now = not any(a <= k < b for a, b in down["master"])
                s_now = not any(a <= k < b for a, b in down["slave"])
                if m_now and not up[0]:
                    icount[0] = 0
                    sides[0], nodes[0] = new_master(tm)
                    sides[0].place_at(k)
                    latch[0] = 0
                if s_now and not up[1]:
                    icount[1] = 0
                    sides[1], nodes[1] = new_slave(ts)
                    latch[1] = 0
                up[0], up[1] = m_now, s_now
                sargs = side_args()
            else:
                events.pop(0)
        if events:
            k_end = min(n, events[0])
        (hand, wall, cp, mode_off, rng_sg, rng_lc, plant_m, plant_s) = sargs
        nm, ns = nodes
        m, s = sides
        t_call = time.perf_counter()
        code, k, j = _fused(k, j, phase, k_end, up, now0, dt, latch,
                            nm.ni, nm.nf, nm.qi, nm.qf, m.P, m.S, miss_m, int(nm.p.exchange_every), plant_m, hk, hb, release_s,
                            hand,
                            ns.ni, ns.nf, ns.qi, ns.qf, s.P, s.S, miss_s, int(ns.p.exchange_every), plant_s, alpha_s,
                            wall, cp, mode_off, rng_sg, rng_lc,
                            ibuf, ilen, icount, obuf, olen, r_i, r_f, rec)
        loop_s += time.perf_counter() - t_call
        calls += 1
        k, j = int(k), int(j)
        cname = _CODE_NAMES[code]
        returns[cname] = returns.get(cname, 0) + 1
        if code == DONE:
            phase = PH_START
            continue
        node, side = nodes[j], sides[j]
        now = now0 + k * dt
        if code == PY_READ:
            ev = int(r_i[j, 0])
            if ev == K.EV_FAULT_EDGE:
                _advance_faults(node._lstate, k)
            elif ev == K.EV_GROW:
                node._grow(int(node.ni[node.ni[K.N_O_LS] + K.LK_N]) + 2 * int(icount[j]))
            else:
                raise RuntimeError(f"run_nodes_fused: node_read returned {ev} at tick {k}")
            phase = PH_START                           # nothing was done: the tick starts again
        elif code == PY_GROW_INBOX:
            node._grow(int(icount[j]))
            phase = PH_START
        elif code == PY_HOLD_EVENTS:
            node._events(int(r_i[j, 0]), k)
            phase = PH_AFTER_TIMING
        elif code == PY_EVENTS:
            ev = int(r_i[j, 0])
            if ev & K.EV_NEED_ESTOP:
                node._events(ev, k)
                r = K.node_supervise(node.ni, node.nf, k, node._estop_tick(k, now), side.x_meas,
                                     getattr(side, "alpha", 1.0))
                ev = int(r[0])
                r_i[j, 0], r_i[j, 1], r_i[j, 2], r_i[j, 3] = r[0], r[1], r[2], r[5]
                r_f[j, 0], r_f[j, 1] = r[3], r[4]
            if ev & _EV_PYTHON:
                node._events(ev, k)
            latch[j] = bool(node.estop_latch.active)
            phase = PH_AFTER_READ
        elif code == INBOX_FULL:
            raise RuntimeError(f"run_nodes_fused: inbox of node {j} full at tick {k}")
        else:
            raise RuntimeError(f"run_nodes_fused: a frame the compiled decoder does not take at tick {k}")
    if stats is not None:
        stats.update(loop_s=loop_s, setup_s=setup_s, kernel_calls=calls, returns=returns, ticks=n)
    from experiments.lockstep import trip_trace
    out = {key: rec[i] for i, key in enumerate(KEYS)}
    out["trip_m"], out["trip_s"] = trip_trace(sides[0], n), trip_trace(sides[1], n)
    return out
