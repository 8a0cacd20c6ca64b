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
