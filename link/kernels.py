"""Compiled kernels of the link and the node's per-tick policy (issue 10): the one implementation of each rule.

The Python classes (:class:`link.receiver.Receiver`, :class:`link.model.Link`, :class:`link.node.Node`) keep
their API, validate and pack their parameters once, hold their state in the preallocated arrays laid out
here, and call these kernels each tick. Every kernel is plain Python over numpy arrays and scalars, compiled
by :func:`common.jit.kernel` (and run as written with ``NUMBA_DISABLE_JIT=1``). State layouts are integer
index constants (``RX_*``, ``LK_*``, ...); an array's slot never changes meaning.

Receiver (:func:`rx_offer`), the rules of :mod:`link.receiver`
    ``rs`` int64[RX_LEN]: session flag, epoch, newest sequence number, its sent tick, the session's first
    sequence number (``floor``), the counters, the retired-epoch ring's count and head, and the parameters
    (``seq_window``, ``retired_epochs_kept``, epoch rule, pinned sender). ``seen`` int64[seq_window]: a ring
    of received sequence numbers, slot ``s % seq_window`` holding ``s`` once ``s`` was received (the bit
    window of the Python reading, without shifting). ``retired`` int64[max(1, retired_epochs_kept)]: the
    ring of retired epochs. The sender's identity is compared by the caller (a string in Python, bytes in
    the node's decoder) and passed in as ``same_sender``.
"""

from __future__ import annotations

import numpy as np

from common.jit import kernel

# ------------------------------------------------------------------------------------------------ receiver

(RX_HAS, RX_EPOCH, RX_NEWEST, RX_SENT, RX_FLOOR, RX_ACC, RX_STALE, RX_DUP, RX_INVALID, RX_WRONG, RX_STALE_EPOCH,
 RX_EPOCH_CHANGES, RX_GAPS, RX_NRET, RX_RETHEAD, RX_WINDOW, RX_KEEP, RX_INCR, RX_PINNED, RX_LEN) = range(20)

#: the receiver's counters in :meth:`link.receiver.Receiver.counters` order, with their slots
RX_COUNTERS = (("accepted", RX_ACC), ("stale", RX_STALE), ("duplicate", RX_DUP), ("invalid", RX_INVALID),
               ("wrong_sender", RX_WRONG), ("stale_epoch", RX_STALE_EPOCH), ("epoch_changes", RX_EPOCH_CHANGES),
               ("gaps", RX_GAPS))


def rx_new(seq_window: int, retired_epochs_kept: int, increases: bool, pinned: bool):
    """Fresh receiver state arrays ``(rs, seen, retired)``."""
    rs = np.zeros(RX_LEN, np.int64)
    rs[RX_WINDOW], rs[RX_KEEP], rs[RX_INCR], rs[RX_PINNED] = seq_window, retired_epochs_kept, increases, pinned
    seen = np.empty(seq_window, np.int64)
    retired = np.zeros(max(1, retired_epochs_kept), np.int64)
    rx_reset(rs, seen)
    return rs, seen, retired


@kernel
def rx_reset(rs, seen):
    """Forget the session and every counter (the parameters stay)."""
    for i in range(RX_WINDOW):
        rs[i] = 0
    n = len(seen)
    for i in range(n):
        seen[i] = i + 1          # residue (i + 1) % n != i: no sequence number is marked received


@kernel(forceinline=True)
def rx_offer(rs, seen, retired, epoch, seq, sent, same_sender):
    """Offer one valid message ``(epoch, seq, sent)``; 1 if accepted (it is now the held one), else 0.

    Self-contained (no calls to other kernels), so that :class:`link.receiver.Receiver` can run its
    uncompiled form on object arrays for integers beyond int64 (never on the wire)."""
    has = rs[RX_HAS]
    if not same_sender and (has != 0 or rs[RX_PINNED] != 0):
        rs[RX_WRONG] += 1
        return 0
    n = len(seen)
    new_session = False
    if has == 0:
        new_session = True
    elif epoch != rs[RX_EPOCH]:
        # a different epoch: a late message of a retired session, an older one (rule "increases"), or new
        nret = rs[RX_NRET]
        keep = rs[RX_KEEP]
        for j in range(nret):
            if retired[j] == epoch:
                rs[RX_STALE_EPOCH] += 1
                return 0
        if rs[RX_INCR] != 0 and epoch < rs[RX_EPOCH]:
            rs[RX_STALE_EPOCH] += 1
            return 0
        if keep > 0:                                   # retire the current epoch (a deque of maxlen keep)
            h = rs[RX_RETHEAD]
            retired[h] = rs[RX_EPOCH]
            rs[RX_RETHEAD] = (h + 1) % keep
            if nret < keep:
                rs[RX_NRET] = nret + 1
        rs[RX_EPOCH_CHANGES] += 1
        new_session = True
    if new_session:
        rs[RX_HAS] = 1
        rs[RX_EPOCH] = epoch
        rs[RX_FLOOR] = seq
        for i in range(n):
            seen[i] = i + 1
    else:
        newest = rs[RX_NEWEST]
        if seq <= newest:
            back = newest - seq
            if back < rs[RX_WINDOW]:
                i = seq % n
                if seen[i] == seq:
                    rs[RX_DUP] += 1
                    return 0
                seen[i] = seq
                if seq >= rs[RX_FLOOR]:
                    rs[RX_GAPS] -= 1               # a late message filled a gap
            rs[RX_STALE] += 1
            return 0
        rs[RX_GAPS] += seq - newest - 1
    rs[RX_NEWEST] = seq
    rs[RX_SENT] = sent
    seen[seq % n] = seq
    rs[RX_ACC] += 1
    return 1


# ----------------------------------------------------------------------------------------- random numbers

MT_N, MT_M = 624, 397
MT_LEN = MT_N + 1          # the 624 words of Mersenne Twister state, then the index of the next word


@kernel
def mt_random(mt):
    """CPython's ``random.random()`` on the state ``mt`` (int64[625]: ``random.getstate()[1]``), bit for bit:
    MT19937 (genrand_uint32) and two draws combined into a 53-bit double (genrand_res53)."""
    a = _mt_u32(mt) >> 5
    b = _mt_u32(mt) >> 6
    return (a * 67108864.0 + b) * (1.0 / 9007199254740992.0)


@kernel(forceinline=True)
def _mt_u32(mt):
    i = mt[MT_N]
    if i >= MT_N:
        for kk in range(MT_N):
            y = (mt[kk] & 0x80000000) | (mt[(kk + 1) % MT_N] & 0x7fffffff)
            v = mt[(kk + MT_M) % MT_N] ^ (y >> 1)
            if y & 1:
                v ^= 0x9908b0df
            mt[kk] = v
        i = 0
    y = mt[i]
    mt[MT_N] = i + 1
    y ^= y >> 11
    y ^= (y << 7) & 0x9d2c5680
    y ^= (y << 15) & 0xefc60000
    y ^= y >> 18
    return y & 0xffffffff


# ------------------------------------------------------------------------------------------------ link model

(LK_ORDER, LK_LAST, LK_GEBAD, LK_DLOSS, LK_DOUT, LK_DUPD, LK_N, LK_FNEXT, LK_DELAY, LK_JITEXP, LK_GEON, LK_PLAIN,
 LK_FIFO, LK_NOUT, LK_MT) = range(15)
LK_LEN = LK_MT + MT_LEN
(LF_JIT, LF_LOSS, LF_PGB, LF_PBG, LF_LG, LF_LB, LF_DUP, LF_LEN) = range(8)
TICK_EPS = 1e-9
#: heap row: release tick, order (copies ever scheduled before it), then the payload's int columns
H_REL, H_ORD, H_PAY = 0, 1, 2


@kernel(forceinline=True)
def _key_less(rel_a, ord_a, rel_b, ord_b):
    """The heap's order: release tick, then order."""
    return rel_a < rel_b or (rel_a == rel_b and ord_a < ord_b)


@kernel(forceinline=True)
def _h_less(hi, a, b):
    return _key_less(hi[a, H_REL], hi[a, H_ORD], hi[b, H_REL], hi[b, H_ORD])


@kernel(forceinline=True)
def _h_move(hi, hf, a, b):
    """Row ``a`` into row ``b``."""
    for c in range(hi.shape[1]):
        hi[b, c] = hi[a, c]
    for c in range(hf.shape[1]):
        hf[b, c] = hf[a, c]


@kernel(forceinline=True)
def _h_push(ls, hi, hf, rel, order, in_i, in_f, m):
    """Queue row ``m`` of the input with release tick ``rel`` (a binary heap on (release, order): the same
    release order as the Python reading's deque, which is sorted, and its heapq list). Sift-up by moving
    the parents that sort after the new row down one level, then writing the row into the hole left: the
    rows end where swapping the new row up would leave them, with half the copies."""
    j = ls[LK_N]
    ls[LK_N] = j + 1
    while j > 0:
        p = (j - 1) >> 1
        if _key_less(rel, order, hi[p, H_REL], hi[p, H_ORD]):
            _h_move(hi, hf, p, j)
            j = p
        else:
            break
    hi[j, H_REL] = rel
    hi[j, H_ORD] = order
    for c in range(in_i.shape[1]):
        hi[j, H_PAY + c] = in_i[m, c]
    for c in range(in_f.shape[1]):
        hf[j, c] = in_f[m, c]


@kernel(forceinline=True)
def _h_pop(ls, hi, hf, out_i, out_f, o):
    """Move the heap's head into row ``o`` of the output (release, order, payload). The last row sifts down
    from the root as a hole (the smaller child moves up while it sorts before the last row, which is then
    written into the hole): the rows end where swapping it down would leave them, with half the copies."""
    for c in range(hi.shape[1]):
        out_i[o, c] = hi[0, c]
    for c in range(hf.shape[1]):
        out_f[o, c] = hf[0, c]
    n = ls[LK_N] - 1
    ls[LK_N] = n
    if n == 0:
        return
    rel, order = hi[n, H_REL], hi[n, H_ORD]
    j = 0
    while True:
        a = 2 * j + 1
        if a >= n:
            break
        b = a + 1
        s = b if (b < n and _h_less(hi, b, a)) else a
        if _key_less(hi[s, H_REL], hi[s, H_ORD], rel, order):
            _h_move(hi, hf, s, j)
            j = s
        else:
            break
    _h_move(hi, hf, n, j)


@kernel(forceinline=True)
def lk_ingest(ls, lf, ow, hi, hf, in_i, in_f, n_in, tick, sch):
    """(``ow``: the outage windows' first and end ticks, flat: first0, end0, first1, ...) Apply outage, loss, duplication and jitter to the ``n_in`` messages (payload rows of ``in_i``/``in_f``)
    sent at ``tick`` and queue the survivors (:func:`link.model._ingest`'s rules and random draws, in its
    order). ``sch[m]`` = (order of its first copy or -1 if dropped, copies scheduled). Returns -2 (and changes
    nothing) when the queue could overflow: the caller grows it and calls again; else 0."""
    if ls[LK_N] + 2 * n_in > hi.shape[0]:
        return -2
    nw = ls[LK_NOUT]
    if nw > 0:
        lo = 0
        up = nw
        while lo < up:                              # bisect_right over the window starts
            mid = (lo + up) >> 1
            if ow[2 * mid] <= tick:
                lo = mid + 1
            else:
                up = mid
        i = lo - 1
        if i >= 0 and tick < ow[2 * i + 1]:
            ls[LK_DOUT] += n_in
            for m in range(n_in):
                sch[m, 0] = -1
                sch[m, 1] = 0
            return 0
    release = tick + 1 + ls[LK_DELAY]
    order = ls[LK_ORDER]
    last = ls[LK_LAST]
    fifo = ls[LK_FIFO] != 0
    if ls[LK_PLAIN] != 0:
        if fifo and release < last:
            release = last                          # only after a run-time delay decrease
        for m in range(n_in):
            sch[m, 0] = order
            sch[m, 1] = 1
            _h_push(ls, hi, hf, release, order, in_i, in_f, m)
            order += 1
        if fifo or release > last:
            last = release
        ls[LK_ORDER] = order
        ls[LK_LAST] = last
        return 0
    mt = ls[LK_MT:]
    loss = lf[LF_LOSS]
    dup = lf[LF_DUP]
    jit = lf[LF_JIT]
    jit_exp = ls[LK_JITEXP] != 0
    ge_on = ls[LK_GEON] != 0
    for m in range(n_in):
        sch[m, 0] = -1
        sch[m, 1] = 0
        if ge_on:
            bad = ls[LK_GEBAD] != 0
            lost = mt_random(mt) < (lf[LF_LB] if bad else lf[LF_LG])
            if bad:
                if mt_random(mt) < lf[LF_PBG]:
                    ls[LK_GEBAD] = 0
            elif mt_random(mt) < lf[LF_PGB]:
                ls[LK_GEBAD] = 1
            if lost:
                ls[LK_DLOSS] += 1
                continue
        if loss != 0.0 and mt_random(mt) < loss:
            ls[LK_DLOSS] += 1
            continue
        copies = 1
        if dup != 0.0 and mt_random(mt) < dup:
            copies = 2
            ls[LK_DUPD] += 1
        sch[m, 0] = order
        sch[m, 1] = copies
        while copies:
            copies -= 1
            r = release
            if jit != 0.0:
                if jit_exp:
                    r += int(-jit * np.log(1.0 - mt_random(mt)) + 0.5 + TICK_EPS)
                else:
                    r += int(jit * mt_random(mt) + 0.5 + TICK_EPS)
            if fifo:
                if r < last:
                    r = last
                else:
                    last = r
            elif r > last:
                last = r
            _h_push(ls, hi, hf, r, order, in_i, in_f, m)
            order += 1
    ls[LK_ORDER] = order
    ls[LK_LAST] = last
    return 0


@kernel(forceinline=True)
def lk_release(ls, hi, hf, tick, out_i, out_f):
    """Pop every queued message due at ``tick`` (release tick <= tick) in release order into the rows of
    ``out_i`` (release, order, payload) / ``out_f``; returns how many."""
    n = 0
    while ls[LK_N] > 0 and hi[0, H_REL] <= tick:
        _h_pop(ls, hi, hf, out_i, out_f, n)
        n += 1
    return n


@kernel(forceinline=True)
def lk_step(ls, lf, ow, hi, hf, in_i, in_f, n_in, tick, sch, out_i, out_f):
    """One tick of the link: -1 if a fault edge is due (the caller adopts the parameters in force, then calls
    again), -2 if the queue must grow, else the number of messages released (rows of ``out_i``/``out_f``)."""
    if tick >= ls[LK_FNEXT]:
        return -1
    if n_in > 0:
        if lk_ingest(ls, lf, ow, hi, hf, in_i, in_f, n_in, tick, sch) < 0:
            return -2
    if ls[LK_N] > 0 and hi[0, H_REL] <= tick:
        return lk_release(ls, hi, hf, tick, out_i, out_f)
    return 0


# ------------------------------------------------------------------------------------------------ the node
#
# A node's state: ``ni`` int64 (parameters in ticks, the policy's state, and the receiver's, the inline
# link's, the miss window's and the counters' regions at the offsets in its header), ``nf`` float64 (the
# policy's floats, the held peer message's floats, the link's probabilities, the one-way age ring), and the
# queue arrays ``qi`` / ``qf`` (rows: [0, cap) the link's heap, [cap, 2 cap) what it released this tick,
# [2 cap, 3 cap) the frames decoded this tick, [3 cap, 4 cap) the link's per-message schedule), grown by the
# node when a tick could overflow them. A payload row (a decoded frame) is P_* ints and Q_* floats.
#
# The per-tick node kernels keep the GIL (``nogil=False``): each runs for well under a microsecond, and
# releasing the GIL there would let another Python thread of the process (Zenoh's callbacks, telemetry) take
# it, so that the loop waits up to the interpreter's switch interval (5 ms) to get it back.

(P_REASON, P_EPOCH, P_SEQ, P_SENT, P_MODE, P_FLAGS, P_SLEN, P_SND) = range(8)
P_LEN = P_SND + 8                       # the sender's <= 64 bytes in 8 words
(Q_TIME, Q_POS, Q_VEL, Q_FORCE, Q_LIMIT, Q_LEN) = range(6)
P_OK, P_UNDECODED = -1, -2              # P_REASON: valid; not decoded by the compiled fast path

(N_SLAVE, N_WATCHDOG, N_FADE, N_RAMP, N_EXCH, N_WIN, N_MAXGAP, N_TOGAP, N_RECOVER, N_MAXTO, N_BRAKE, N_HASLINK,
 N_LDELAY, N_EXPECT, N_CAP, N_EPOCH_OWN, N_OSND_LEN,
 N_TICK, N_SEQ, N_SENT, N_FRAMES, N_HAS_ARR, N_ARR, N_SAFE, N_SAFE_SINCE, N_HAS_RESUME, N_RESUME, N_SAFE_ENTRIES,
 N_HAS_HOLD, N_ESTOP, N_FORCE_SAFE, N_HAS_PEPOCH, N_PEPOCH, N_REENG, N_REENGS, N_SKIPS, N_HAS_PREV, N_PREV_SENT,
 N_PREV_ARR, N_NMISS, N_MRUN, N_TO_N, N_TO_HEAD, N_OVERLOAD, N_CALM, N_OV_TICKS, N_SAFE_REASON, N_NAGES,
 N_EST_HAS, N_EST_FLAG, N_EST_EPOCH, N_EST_N, N_PSND_LEN, N_HAS_LATEST, N_LAT,
 ) = range(55)
(N_O_RX, N_O_SEEN, N_O_RET, N_O_LS, N_O_MISS, N_O_TO, N_O_REJ, N_O_SR, N_O_SRF, N_O_EST, N_O_PSND, N_O_OSND,
 N_O_OW, N_O_END) = range(N_LAT + P_LEN, N_LAT + P_LEN + 14)
N_HEADER = N_O_END + 1
EST_MAX = 64                            # estop flag transitions kept per tick (the last one always)
N_REASONS_SAFE = 5                      # shutdown, emergency stop, overload, no peer yet, peer silent

(F_ENTER, F_EXIT, F_RSTEP, F_FLIMIT, F_USED_POS, F_USED_F, F_BF_POS, F_BF_F, F_HOLD, F_GAP0, F_GAP, F_LAT) = range(12)
F_O_LF = F_LAT + Q_LEN
F_O_AGES = F_O_LF + LF_LEN
AGE_RING = 1 << 20

# events a node kernel reports to the Python around it (bits of its first return value)
EV_OV_ENTER, EV_RESTART_LAW, EV_SAFE_ENTER, EV_NEED_ESTOP, EV_BRAKE, EV_PEER_NONE = 1, 2, 4, 8, 16, 32
EV_FAULT_EDGE, EV_GROW, EV_UNDECODED = -1, -2, -3   # nothing done: adopt the link's parameters / grow the
                                                    # queue / decode the frame in Python, then call again


@kernel(nogil=False, forceinline=True)
def node_timing(ni, nf, k, missed):
    """The overload supervisor (``Node._timing``): count this tick in the miss window and in the safe
    state's time by reason; enter or leave the overload safe state. Returns EV_* bits."""
    ev = 0
    if ni[N_SAFE] != 0:
        r = (0 if ni[N_FORCE_SAFE] != 0 else 1 if ni[N_ESTOP] != 0 else 2 if ni[N_OVERLOAD] != 0
             else 3 if ni[N_HAS_ARR] == 0 else 4)
        ni[N_SAFE_REASON] = r
        o = ni[N_O_SR] + r
        if ni[o] == 0:
            ni[ni[N_O_SRF] + r] = k                 # first tick with this reason: the summary's dict order
        ni[o] += 1
    win = ni[N_WIN]
    i = k % win
    m = 1 if missed else 0
    mo = ni[N_O_MISS]
    ni[N_NMISS] += m - ni[mo + i]
    ni[mo + i] = m
    to = ni[N_O_TO]
    cap = win + 1
    if not missed and ni[N_MRUN] > ni[N_TOGAP]:
        ni[to + (ni[N_TO_HEAD] + ni[N_TO_N]) % cap] = k
        ni[N_TO_N] += 1
    ni[N_MRUN] = ni[N_MRUN] + 1 if missed else 0
    while ni[N_TO_N] > 0 and k - ni[to + ni[N_TO_HEAD]] >= win:
        ni[N_TO_HEAD] = (ni[N_TO_HEAD] + 1) % cap
        ni[N_TO_N] -= 1
    if ni[N_OVERLOAD] == 0:
        if ni[N_NMISS] > nf[F_ENTER] or ni[N_MRUN] > ni[N_MAXGAP] or ni[N_TO_N] > ni[N_MAXTO]:
            ni[N_OVERLOAD] = 1
            ni[N_CALM] = k
            ev |= EV_OV_ENTER
    else:
        ni[N_OV_TICKS] += 1
        if ni[N_NMISS] > nf[F_EXIT] or ni[N_MRUN] > ni[N_TOGAP] or ni[N_TO_N] > 0:
            ni[N_CALM] = k
        elif k - ni[N_CALM] >= ni[N_RECOVER]:
            ni[N_OVERLOAD] = 0
            if ni[N_BRAKE] != 0:
                ev |= EV_RESTART_LAW
    return ev


@kernel(forceinline=True)
def _same_sender(ni, row):
    n = ni[N_PSND_LEN]
    if n == 0 or row[P_SLEN] != n:
        return False
    o = ni[N_O_PSND]
    for w in range(8):
        if row[P_SND + w] != ni[o + w]:
            return False
    return True


@kernel(forceinline=True)
def _offer_rows(ni, nf, ri, rf, n, k, now):
    """Offer ``n`` released payload rows to the receiver in order (rejected frames counted by reason) and keep
    the policy's bookkeeping of accepted ones (``Node._read``)."""
    rs = ni[ni[N_O_RX]:ni[N_O_RX] + RX_LEN]
    seen = ni[ni[N_O_SEEN]:ni[N_O_RET]]
    ret = ni[ni[N_O_RET]:ni[N_O_LS]]
    for j in range(n):
        row = ri[j]
        reason = row[P_REASON]
        if reason >= 0:
            ni[ni[N_O_REJ] + reason] += 1
            continue
        epoch = row[P_EPOCH]
        first = rs[RX_HAS] == 0
        if rx_offer(rs, seen, ret, epoch, row[P_SEQ], row[P_SENT], _same_sender(ni, row)) == 0:
            continue
        if first:
            ni[N_PSND_LEN] = row[P_SLEN]
            for w in range(8):
                ni[ni[N_O_PSND] + w] = row[P_SND + w]
        for c in range(P_LEN):
            ni[N_LAT + c] = row[c]
        for c in range(Q_LEN):
            nf[F_LAT + c] = rf[j, c]
        ni[N_HAS_LATEST] = 1
        ni[N_HAS_ARR] = 1
        ni[N_ARR] = k
        age = now - rf[j, Q_TIME]
        if age >= 0.0:
            nf[F_O_AGES + ni[N_NAGES] % AGE_RING] = age
            ni[N_NAGES] += 1
        if ni[N_HAS_PEPOCH] == 0 or epoch != ni[N_PEPOCH]:
            if ni[N_HAS_PEPOCH] != 0:
                ni[N_REENG] = 1
                ni[N_REENGS] += 1
            ni[N_HAS_PEPOCH] = 1
            ni[N_PEPOCH] = epoch
            ni[N_HAS_PREV] = 0
        flag = 1 if (row[P_FLAGS] & 1) != 0 else 0
        if ni[N_EST_HAS] == 0 or flag != ni[N_EST_FLAG] or epoch != ni[N_EST_EPOCH]:
            # the estop latch changes only when (flag, epoch) differs from the last it was given
            ni[N_EST_HAS] = 1
            ni[N_EST_FLAG] = flag
            ni[N_EST_EPOCH] = epoch
            e = ni[N_EST_N]
            slot = e if e < EST_MAX else EST_MAX - 1
            ni[ni[N_O_EST] + 2 * slot] = flag
            ni[ni[N_O_EST] + 2 * slot + 1] = epoch
            ni[N_EST_N] = e + 1


@kernel(nogil=False, forceinline=True)
def node_supervise(ni, nf, k, estop, own_x, alpha):
    """The watchdog, safe state, soft-start blend and re-engagement (``Node._peer_for_side``): what the side's
    law sees of its peer. Returns (EV_* bits, seq, sent tick on this node's clock, position, force, mode);
    EV_PEER_NONE: no peer sample (the master before any data, in its safe state)."""
    ev = 0
    ni[N_ESTOP] = 1 if estop else 0
    has_msg = ni[N_HAS_LATEST] != 0
    silent = ni[N_HAS_ARR] == 0 or k - ni[N_ARR] > ni[N_WATCHDOG]
    fresh = not (silent or estop or ni[N_FORCE_SAFE] != 0 or ni[N_OVERLOAD] != 0)
    slave = ni[N_SLAVE] != 0
    msg_pos = nf[F_LAT + Q_POS]
    msg_force = nf[F_LAT + Q_FORCE]
    if fresh and ni[N_SAFE] != 0:
        # leave the safe state: ramp from what the side saw to the live peer signals
        ni[N_SAFE] = 0
        ni[N_HAS_RESUME] = 1
        ni[N_RESUME] = k
        nf[F_BF_POS] = nf[F_USED_POS]
        nf[F_BF_F] = nf[F_USED_F]
        ni[N_REENG] = 0
        nf[F_GAP0] = nf[F_BF_POS] - msg_pos
        nf[F_GAP] = nf[F_GAP0]
    elif fresh and ni[N_REENG] != 0:
        # a new peer epoch (or data jumping ahead) without a silence: re-engage with the same ramp
        ni[N_REENG] = 0
        ni[N_HAS_RESUME] = 1
        ni[N_RESUME] = k
        nf[F_BF_POS] = nf[F_USED_POS]
        nf[F_BF_F] = nf[F_USED_F]
        nf[F_GAP0] = nf[F_BF_POS] - msg_pos
        nf[F_GAP] = nf[F_GAP0]
    elif not fresh and ni[N_SAFE] == 0:
        ni[N_SAFE] = 1
        ni[N_SAFE_SINCE] = k
        ni[N_SAFE_ENTRIES] += 1
        ev |= EV_SAFE_ENTER
        ni[N_HAS_HOLD] = 1
        nf[F_HOLD] = own_x
        nf[F_BF_POS] = nf[F_USED_POS]
        nf[F_BF_F] = nf[F_USED_F]
    if ni[N_SAFE] != 0:
        if slave:
            # hold the slave where it is, under its force limit: peer position = own position / alpha
            hold = (nf[F_HOLD] if ni[N_HAS_HOLD] != 0 else own_x) / alpha
            pos = hold
            force = 0.0
        else:
            w = min(1.0, (k - ni[N_SAFE_SINCE]) / ni[N_FADE])
            pos = nf[F_BF_POS]
            force = (1.0 - w) * nf[F_BF_F]
    else:
        pos = msg_pos
        force = msg_force
        w = min(1.0, (k - ni[N_RESUME]) / ni[N_RAMP]) if ni[N_HAS_RESUME] != 0 else 1.0
        if w < 1.0:
            force = nf[F_BF_F] + w * (force - nf[F_BF_F])
        if nf[F_GAP] != 0.0:
            # re-engagement: the gap between what the side saw and the live peer position closes over
            # ramp_ms, and (slave) no faster than reengage_speed; the peer's own motion passes through
            g_time = (1.0 - w) * nf[F_GAP0]
            step = nf[F_RSTEP]
            if step > 0.0:
                g = nf[F_GAP]
                g_rate = g - step if g > step else (g + step if g < -step else 0.0)
                g = g_time if abs(g_time) >= abs(g_rate) else g_rate
            else:
                g = g_time
            nf[F_GAP] = g
            pos = pos + g
    nf[F_USED_POS] = pos
    nf[F_USED_F] = force
    if not has_msg and ni[N_SAFE] != 0 and not slave:
        ev |= EV_PEER_NONE
    age = (k - ni[N_ARR]) if ni[N_HAS_ARR] != 0 else 0
    sent_local = k - age - ni[N_LDELAY] - 1
    rs0 = ni[N_O_RX]
    seq = ni[rs0 + RX_NEWEST] if ni[rs0 + RX_HAS] != 0 else 0
    mode = ni[N_LAT + P_MODE] if has_msg else 0
    if ni[N_OVERLOAD] != 0 and ni[N_BRAKE] != 0:
        ev |= EV_BRAKE
    return ev, seq, sent_local, pos, force, mode


@kernel(nogil=False)
def node_read(ni, nf, qi, qf, frame, n_in, k, now, estop, poll_due, own_x, alpha):
    """One tick's read and supervision (``Node.step`` up to the side's step): the overload supervisor, the
    ``n_in`` frames decoded into the inbox rows (``frame``, if not empty, is the only one, still to be
    decoded here) through the inline link (if any) into the receiver, the skip-ahead check, then, unless the
    estop latch must see this tick first (``EV_NEED_ESTOP``: the caller polls and feeds it, then calls
    :func:`node_supervise`), the supervision. Returns :func:`node_supervise`'s tuple (EV_FAULT_EDGE /
    EV_GROW / EV_UNDECODED first: nothing done, call again)."""
    cap = ni[N_CAP]
    has_link = ni[N_HASLINK] != 0
    ls = ni[ni[N_O_LS]:ni[N_O_LS] + LK_LEN]
    if has_link:
        if k >= ls[LK_FNEXT]:
            return EV_FAULT_EDGE, 0, 0, 0.0, 0.0, 0
        if ls[LK_N] + 2 * n_in > cap:
            return EV_GROW, 0, 0, 0.0, 0.0, 0
    ii = qi[2 * cap:3 * cap, H_PAY:]
    iff = qf[2 * cap:3 * cap]
    if len(frame) > 0 and wire_decode(frame, ni[N_EXPECT], ii[0], iff[0]) != P_OK:
        return EV_UNDECODED, 0, 0, 0.0, 0.0, 0
    ev = node_timing(ni, nf, k, False)
    ni[N_FRAMES] += n_in
    ni[N_EST_N] = 0
    if has_link:
        lf = nf[F_O_LF:F_O_LF + LF_LEN]
        oi = qi[cap:2 * cap]
        of = qf[cap:2 * cap]
        ow = ni[ni[N_O_OW]:ni[N_O_END]]
        n = lk_step(ls, lf, ow, qi[:cap], qf[:cap], ii, iff, n_in, k, qi[3 * cap:4 * cap, :2], oi, of)
        _offer_rows(ni, nf, oi[:, H_PAY:], of, n, k, now)
    else:
        _offer_rows(ni, nf, ii, iff, n_in, k, now)
    if ni[N_HAS_ARR] != 0 and ni[N_ARR] == k:
        # what the side will use now against what it used last: if the sender's tick advanced more than the
        # watchdog limit beyond the ticks elapsed here, the data jumped ahead: ramp again
        sent = ni[ni[N_O_RX] + RX_SENT]
        if ni[N_HAS_PREV] != 0 and (sent - ni[N_PREV_SENT]) - (k - ni[N_PREV_ARR]) > ni[N_WATCHDOG]:
            ni[N_REENG] = 1
            ni[N_SKIPS] += 1
        ni[N_HAS_PREV] = 1
        ni[N_PREV_SENT] = sent
        ni[N_PREV_ARR] = k
    ni[N_TICK] = k
    if poll_due or ni[N_EST_N] > 0:
        return ev | EV_NEED_ESTOP, 0, 0, 0.0, 0.0, 0
    r = node_supervise(ni, nf, k, estop, own_x, alpha)
    return ev | r[0], r[1], r[2], r[3], r[4], r[5]


# ------------------------------------------------------------------------------------- the wire, fast path
#
# The frames a node sends (common.messages.encode_*_fields: msgpack, floats as float64) have one layout; the
# compiled encoder writes exactly msgpack's bytes for it, and the compiled decoder accepts exactly the frames
# in that layout whose every field common.messages.decode would accept, with the same values. Anything else
# (another msgpack encoding of the same values, a field out of range, garbage, a signed frame) is left to
# common.messages.try_decode, the reference decoder, which then gives the reason: the reasons are its own.

MSG_MIN_PAYLOAD, MSG_MAX_FRAME = 13, 512
_LO_TIME, _HI_TIME, _B_POS, _B_VEL, _B_FORCE, _B_LIMIT = 0.0, 1e10, 1e4, 1e5, 1e6, 1e6


@kernel(forceinline=True)
def _rd_uint(frame, p, n):
    """A msgpack unsigned int (fixint or uint8..uint64 <= 2**63 - 1) at ``p``: (value, next p) or (-1, -1)."""
    if p >= n:
        return -1, -1
    c = frame[p]
    if c <= 0x7f:
        return np.int64(c), p + 1
    if c == 0xcc:
        w = 1
    elif c == 0xcd:
        w = 2
    elif c == 0xce:
        w = 4
    elif c == 0xcf:
        w = 8
    else:
        return -1, -1
    if p + 1 + w > n:
        return -1, -1
    if w == 8 and frame[p + 1] >= 0x80:
        return -1, -1                             # above 2**63 - 1: out_of_range for every int field
    v = np.int64(0)
    for i in range(w):
        v = (v << 8) | np.int64(frame[p + 1 + i])
    return v, p + 1 + w


@kernel(forceinline=True)
def _rd_f64(frame, p, n):
    """A msgpack float64 at ``p``: (value, next p) or (0.0, -1)."""
    if p + 9 > n or frame[p] != 0xcb:
        return 0.0, -1
    u = np.uint64(0)
    for i in range(8):
        u = (u << np.uint64(8)) | np.uint64(frame[p + 1 + i])
    return np.uint64(u).view(np.float64), p + 9


@kernel
def wire_decode(frame, expect_tag, ri, rf):
    """Decode one unsigned frame of the node's layout into the payload row ``ri`` / ``rf``; P_OK if every field
    is valid (``common.messages.decode`` would accept it with these values), else P_UNDECODED (nothing
    claimed: the reference decoder decides)."""
    n = len(frame)
    if n < MSG_MIN_PAYLOAD or n > MSG_MAX_FRAME:
        return P_UNDECODED
    slave = expect_tag == 2
    if frame[0] != (0x9d if slave else 0x9b) or frame[1] != expect_tag or frame[2] != 0x01:
        return P_UNDECODED
    c = frame[3]
    if 0xa1 <= c <= 0xbf:
        ln = np.int64(c & 0x1f)
        p = 4
    elif c == 0xd9:
        ln = np.int64(frame[4])
        p = 5
    else:
        return P_UNDECODED
    if ln < 1 or ln > 64 or p + ln > n:
        return P_UNDECODED
    for w in range(8):
        ri[P_SND + w] = 0
    for i in range(ln):
        b = frame[p + i]
        if b < 0x21 or b > 0x7e:
            return P_UNDECODED                    # space, control, non-ASCII: bad_sender or malformed there
        ri[P_SND + i // 8] |= np.int64(b) << (8 * (i % 8))
    ri[P_SLEN] = ln
    p += ln
    epoch, p = _rd_uint(frame, p, n)
    if p < 0:
        return P_UNDECODED
    seq, p = _rd_uint(frame, p, n)
    if p < 0:
        return P_UNDECODED
    sent, p = _rd_uint(frame, p, n)
    if p < 0:
        return P_UNDECODED
    t, p = _rd_f64(frame, p, n)
    if p < 0 or not (t - t == 0.0 and _LO_TIME <= t <= _HI_TIME):
        return P_UNDECODED
    x, p = _rd_f64(frame, p, n)
    if p < 0 or not (x - x == 0.0 and -_B_POS <= x <= _B_POS):
        return P_UNDECODED
    v, p = _rd_f64(frame, p, n)
    if p < 0 or not (v - v == 0.0 and -_B_VEL <= v <= _B_VEL):
        return P_UNDECODED
    f, p = _rd_f64(frame, p, n)
    if p < 0 or not (f - f == 0.0 and -_B_FORCE <= f <= _B_FORCE):
        return P_UNDECODED
    lim = 0.0
    mode = np.int64(0)
    if slave:
        lim, p = _rd_f64(frame, p, n)
        if p < 0 or not (lim - lim == 0.0 and 0.0 <= lim <= _B_LIMIT):
            return P_UNDECODED
        mode, p = _rd_uint(frame, p, n)
        if p < 0 or mode > 3:
            return P_UNDECODED
    flags, p = _rd_uint(frame, p, n)
    if p < 0 or flags > 65535 or p != n:
        return P_UNDECODED
    ri[P_REASON] = P_OK
    ri[P_EPOCH] = epoch
    ri[P_SEQ] = seq
    ri[P_SENT] = sent
    ri[P_MODE] = mode
    ri[P_FLAGS] = flags
    rf[Q_TIME] = t
    rf[Q_POS] = x
    rf[Q_VEL] = v
    rf[Q_FORCE] = f
    rf[Q_LIMIT] = lim
    return P_OK


@kernel(forceinline=True)
def _wr_uint(buf, p, v):
    """msgpack's shortest encoding of the int ``v`` >= 0 (as msgpack.packb writes a Python int)."""
    if v <= 0x7f:
        buf[p] = v
        return p + 1
    if v <= 0xff:
        buf[p] = 0xcc
        w = 1
    elif v <= 0xffff:
        buf[p] = 0xcd
        w = 2
    elif v <= 0xffffffff:
        buf[p] = 0xce
        w = 4
    else:
        buf[p] = 0xcf
        w = 8
    for i in range(w):
        buf[p + w - i] = (v >> (8 * i)) & 0xff
    return p + 1 + w


@kernel(forceinline=True)
def _wr_f64(buf, p, x):
    u = np.float64(x).view(np.uint64)
    buf[p] = 0xcb
    for i in range(8):
        buf[p + 8 - i] = (u >> np.uint64(8 * i)) & np.uint64(0xff)
    return p + 9


@kernel(forceinline=True)
def _clamp(v, bound):
    """A signal the wire format accepts: finite and within +-bound (a non-finite value is sent as 0)."""
    if v != v or v == np.inf or v == -np.inf:
        return 0.0
    return bound if v > bound else (-bound if v < -bound else v)


@kernel(nogil=False)
def node_write(ni, nf, buf, k, now, pos, vel, force, mode):
    """This side's message of tick ``k`` (``Node._write``): the next sequence number, the estop and safe-state
    flags, the clamped signals, into ``buf`` as the bytes ``common.messages.encode_*_fields`` makes (unsigned);
    returns the frame's length."""
    ni[N_SEQ] += 1
    ni[N_SENT] += 1
    slave = ni[N_SLAVE] != 0
    safe = ni[N_SAFE] != 0
    flags = (1 if ni[N_ESTOP] != 0 else 0) | (2 if safe else 0)
    buf[0] = 0x9d if slave else 0x9b
    buf[1] = 2 if slave else 1
    buf[2] = 1
    ln = ni[N_OSND_LEN]
    if ln <= 31:
        buf[3] = 0xa0 | ln
        p = 4
    else:
        buf[3] = 0xd9
        buf[4] = ln
        p = 5
    o = ni[N_O_OSND]
    for i in range(ln):
        buf[p + i] = ni[o + i]
    p += ln
    p = _wr_uint(buf, p, ni[N_EPOCH_OWN])
    p = _wr_uint(buf, p, ni[N_SEQ])
    p = _wr_uint(buf, p, k)
    p = _wr_f64(buf, p, now)
    p = _wr_f64(buf, p, _clamp(pos, 1e4))
    p = _wr_f64(buf, p, _clamp(vel, 1e5))
    p = _wr_f64(buf, p, _clamp(force, 1e6))
    if slave:
        p = _wr_f64(buf, p, nf[F_FLIMIT])
        p = _wr_uint(buf, p, 3 if safe else mode)
    p = _wr_uint(buf, p, flags)
    return p
