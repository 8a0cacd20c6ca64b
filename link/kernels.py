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


@kernel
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


@kernel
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


@kernel
def _h_less(hi, a, b):
    return hi[a, H_REL] < hi[b, H_REL] or (hi[a, H_REL] == hi[b, H_REL] and hi[a, H_ORD] < hi[b, H_ORD])


@kernel
def _h_swap(hi, hf, a, b):
    for c in range(hi.shape[1]):
        t = hi[a, c]
        hi[a, c] = hi[b, c]
        hi[b, c] = t
    for c in range(hf.shape[1]):
        u = hf[a, c]
        hf[a, c] = hf[b, c]
        hf[b, c] = u


@kernel
def _h_push(ls, hi, hf, rel, order, in_i, in_f, m):
    """Queue row ``m`` of the input with release tick ``rel`` (a binary heap on (release, order): the same
    release order as the Python reading's deque, which is sorted, and its heapq list)."""
    j = ls[LK_N]
    hi[j, H_REL] = rel
    hi[j, H_ORD] = order
    for c in range(in_i.shape[1]):
        hi[j, H_PAY + c] = in_i[m, c]
    for c in range(in_f.shape[1]):
        hf[j, c] = in_f[m, c]
    ls[LK_N] = j + 1
    while j > 0:
        p = (j - 1) >> 1
        if _h_less(hi, j, p):
            _h_swap(hi, hf, j, p)
            j = p
        else:
            break


@kernel
def _h_pop(ls, hi, hf, out_i, out_f, o):
    """Move the heap's head into row ``o`` of the output (release, order, payload)."""
    for c in range(hi.shape[1]):
        out_i[o, c] = hi[0, c]
    for c in range(hf.shape[1]):
        out_f[o, c] = hf[0, c]
    n = ls[LK_N] - 1
    ls[LK_N] = n
    if n == 0:
        return
    for c in range(hi.shape[1]):
        hi[0, c] = hi[n, c]
    for c in range(hf.shape[1]):
        hf[0, c] = hf[n, c]
    j = 0
    while True:
        a = 2 * j + 1
        if a >= n:
            break
        b = a + 1
        s = b if (b < n and _h_less(hi, b, a)) else a
        if _h_less(hi, s, j):
            _h_swap(hi, hf, s, j)
            j = s
        else:
            break


@kernel
def lk_ingest(ls, lf, ow, hi, hf, in_i, in_f, n_in, tick, sch):
    """Apply outage, loss, duplication and jitter to the ``n_in`` messages (payload rows of ``in_i``/``in_f``)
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
            if ow[mid, 0] <= tick:
                lo = mid + 1
            else:
                up = mid
        i = lo - 1
        if i >= 0 and tick < ow[i, 1]:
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


@kernel
def lk_release(ls, hi, hf, tick, out_i, out_f):
    """Pop every queued message due at ``tick`` (release tick <= tick) in release order into the rows of
    ``out_i`` (release, order, payload) / ``out_f``; returns how many."""
    n = 0
    while ls[LK_N] > 0 and hi[0, H_REL] <= tick:
        _h_pop(ls, hi, hf, out_i, out_f, n)
        n += 1
    return n


@kernel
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
