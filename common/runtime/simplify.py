"""Fewer points for the live view, within a stated error: the Rerun stream's line simplification.

The tick log (``*.ticklog``, ``records.npz``) keeps every tick at full precision: it is the record of truth.
What goes to Rerun is for a person looking at plots, and 12 channels at 10 kHz were 2.7 MB/s per side (41 MB
for a 15 s demo). Most of it is redundant for a line plot: flags and the encoder are piecewise constant, the
peer data and the data age piecewise linear between arrivals, and the smooth signals are straight lines to a
small fraction of their range over many ticks. :func:`simplify` keeps the fewest samples such that the
straight lines between kept samples pass within ``tol`` of every sample (a greedy "swinging door" in one pass:
a segment from a kept sample is extended to the next sample while the line to it passes within ``tol`` of
every sample it spans), so the
plot drawn from the kept samples differs from the full-rate plot by at most ``tol`` at every tick. Steps stay
steps (their two sides are kept), a non-finite sample is kept with its neighbours. The recorder sets ``tol``
per channel as a fraction of the channel's range seen so far (:data:`common.runtime.recorder.SIMPLIFY_REL`).
"""

from __future__ import annotations

import numpy as np

from common.jit import kernel


@kernel(allocates=True)
def simplify_keep(x, y, tol):
    """Which samples ``(x[i], y[i])`` to keep (``x`` strictly increasing) so that linear interpolation between
    kept ones is within ``tol`` of every sample; the first and last are kept, and every non-finite sample with
    its neighbours."""
    n = y.size
    keep = np.zeros(n, np.bool_)
    if n == 0:
        return keep
    keep[0] = True
    keep[n - 1] = True
    for i in range(n):
        if not np.isfinite(y[i]):
            keep[i] = True
            if i > 0:
                keep[i - 1] = True
            if i + 1 < n:
                keep[i + 1] = True
    a = 0
    while a < n - 1:
        if keep[a + 1] and not np.isfinite(y[a + 1]):
            a += 1
            continue
        if not np.isfinite(y[a]):
            a += 1
            continue
        lo, hi = -np.inf, np.inf
        last = a + 1
        j = a + 1
        while j < n:
            if not np.isfinite(y[j]):
                break
            d = x[j] - x[a]
            s = (y[j] - y[a]) / d
            if not (lo <= s <= hi):
                break               # the segment a -> j would pass farther than tol from a sample between
            last = j
            lo = max(lo, (y[j] - tol - y[a]) / d)
            hi = min(hi, (y[j] + tol - y[a]) / d)
            if keep[j] and j > a + 1:
                break
            j += 1
        keep[last] = True
        a = last
    return keep


def simplify(x: np.ndarray, y: np.ndarray, tol: float) -> np.ndarray:
    """Boolean mask of the samples to keep (:func:`simplify_keep`)."""
    if not (tol >= 0.0 and np.isfinite(tol)):
        raise ValueError(f"simplify: tol must be a finite number >= 0, got {tol!r}")
    return simplify_keep(np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(y, dtype=np.float64),
                         float(tol))
