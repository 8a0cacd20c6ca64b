"""The live view's line simplification (common/runtime/simplify.py): the plot drawn from the kept samples is
within the tolerance of the full-rate one at every tick. Oracle: numpy's own linear interpolation between the
kept samples, compared with every sample."""

from __future__ import annotations

import numpy as np
import pytest

from common.runtime.simplify import simplify


def _max_error(x, y, keep):
    fin = np.isfinite(y)
    xs, ys = x[keep & fin], y[keep & fin]
    return float(np.max(np.abs(np.interp(x[fin], xs, ys) - y[fin]))) if fin.any() else 0.0


def _signals(n=20_000, seed=3):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 1e-4
    return {
        "random walk": np.cumsum(rng.normal(0, 1e-4, n)),
        "sine": np.sin(2 * np.pi * 0.7 * t),
        "noise": rng.normal(0, 1.0, n),
        "steps": np.repeat(rng.integers(0, 4, n // 100), 100).astype(float),
        "sawtooth": (np.arange(n) % 4) * 0.1,
        "encoder": np.round(np.sin(2 * np.pi * 0.3 * t) / 3.14e-3) * 3.14e-3,
    }


@pytest.mark.parametrize("rel", [0.0, 1e-4, 1e-3, 1e-2])
@pytest.mark.parametrize("name", list(_signals()))
def test_lines_between_kept_samples_are_within_tol_of_every_sample(name, rel):
    y = _signals()[name]
    x = np.arange(y.size, dtype=float)
    tol = rel * float(np.ptp(y))
    keep = simplify(x, y, tol)
    assert keep[0] and keep[-1]
    assert _max_error(x, y, keep) <= tol * (1 + 1e-9) + 1e-12, name


def test_it_thins_what_a_plot_does_not_need_and_keeps_steps():
    s = _signals()
    x = np.arange(s["steps"].size, dtype=float)
    # piecewise constant (steps, the encoder): at most the two sides of each change, plus the ends
    for name in ("steps", "encoder"):
        changes = int(np.count_nonzero(np.diff(s[name])))
        keep = simplify(x, s[name], 0.0)
        assert keep.sum() <= 2 * changes + 2, (name, keep.sum(), changes)
    # piecewise linear (the data age's sawtooth, one reset every 4 ticks): its breakpoints, half the samples
    assert simplify(x, s["sawtooth"], 1e-9).mean() <= 0.51      # (1e-9: 3 x 0.1 is not 0.3 in floats)
    # smooth: a sine at a tenth of a pixel of a 1000-pixel plot
    assert simplify(x, s["sine"], 1e-4 * 2.0).mean() <= 0.02
    # a step: both of its sides are kept, so the plot does not turn it into a ramp
    y = np.r_[np.zeros(50), np.ones(50)]
    keep = simplify(np.arange(100.0), y, 0.0)
    assert keep[49] and keep[50] and keep.sum() == 4
    # white noise at a tolerance far below it cannot be thinned
    assert simplify(x, s["noise"], 1e-6).mean() > 0.99


def test_uneven_ticks_and_non_finite_samples():
    """The sender decimates when it is behind (ticks 0, 3, 6, ...) and a killed side's samples are NaN: the
    abscissa is the tick, and a non-finite sample is kept with its neighbours."""
    x = np.r_[np.arange(0, 300, 3), np.arange(300, 400)].astype(float)
    y = 0.01 * x
    y[150] = np.nan
    keep = simplify(x, y, 1e-9)
    assert keep[149] and keep[150] and keep[151]
    assert keep.sum() <= 8                       # a straight line, broken once by the NaN
    assert _max_error(x, y, keep) <= 1e-9 + 1e-12
    with pytest.raises(ValueError, match="tol"):
        simplify(x, y, -1.0)


def test_the_naive_swinging_door_breaks_the_bound():
    """The constructed failing case: closing a segment at the last sample inside the door (its own slope not
    checked against the door) reaches twice the tolerance on a random walk; this implementation does not."""
    y = _signals()["random walk"]
    x = np.arange(y.size, dtype=float)
    tol = 1e-4 * float(np.ptp(y))

    def naive(y, tol):
        keep = np.zeros(y.size, bool)
        keep[0] = keep[-1] = True
        a, lo, hi, i = 0, -np.inf, np.inf, 1
        while i < y.size:
            d = i - a
            nlo, nhi = max(lo, (y[i] - tol - y[a]) / d), min(hi, (y[i] + tol - y[a]) / d)
            if nlo > nhi:
                a = i - 1
                keep[a] = True
                lo, hi = -np.inf, np.inf
                continue
            lo, hi, i = nlo, nhi, i + 1
        return keep
    assert _max_error(x, y, naive(y, tol)) > 1.2 * tol
    assert _max_error(x, y, simplify(x, y, tol)) <= tol * (1 + 1e-9)
