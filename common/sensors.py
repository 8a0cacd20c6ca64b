"""Sensors: incremental encoder (quantised), strain gauge (resolution + noise), load cell (noise).

All noise is Gaussian, drawn from a seeded numpy Generator in blocks so the per-sample cost stays small and a
given seed always yields the same sequence. Units are SI: rad for the encoder, m for the strain gauge, N for the
load cell. The thesis gives no resolution for the strain gauge or load cell (docs/thesis-interpretation.md); the defaults below
are our choice: 0.1 nm strain-gauge noise (what the sub-nanometre steps of Figs 3.14-3.16 need) and a 2 mN
load-cell noise.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from common.jit import kernel
from common.params import Params, param

_BLOCK = 4096


@dataclasses.dataclass(frozen=True)
class EncoderParams(Params):
    """Incremental encoder: 500 lines with 4x decoding = 2000 counts/rev (A.1), one count = 3.1416e-3 rad."""

    counts_per_rev: int = param(2000, unit="counts/rev", help="counts per revolution after decoding", min=1)
    phase_counts: float = param(0.5, unit="counts",
                                help="where the start position lies within a count (0 = on an edge, 0.5 = "
                                     "mid-count: the reading is then the nearest count)", min=0.0, max=1.0)

    @property
    def resolution_rad(self) -> float:
        return 2.0 * math.pi / self.counts_per_rev


@kernel(forceinline=True)
def encoder_count_read(res, phase, x_rad):
    """Quantised angle (rad): the count the encoder shows for true angle ``x_rad``, times the resolution."""
    return np.floor(x_rad / res + phase) * res


def encoder_read(p: EncoderParams, x_rad: float) -> float:
    """Quantised angle (rad): the count the encoder shows for true angle ``x_rad``, times the resolution."""
    return float(encoder_count_read(2.0 * math.pi / p.counts_per_rev, float(p.phase_counts), float(x_rad)))


class Encoder:
    """Encoder as a small object; ``read`` is :func:`encoder_count_read`."""

    __slots__ = ("res", "phase")

    def __init__(self, p: EncoderParams = EncoderParams()):
        self.res = p.resolution_rad
        self.phase = float(p.phase_counts)

    def read(self, x: float) -> float:
        return float(encoder_count_read(self.res, self.phase, float(x)))


@dataclasses.dataclass(frozen=True)
class NoisySensorParams(Params):
    """A sensor with additive Gaussian noise and optional quantisation (resolution 0 = none)."""

    noise_std: float = param(0.0, unit="sensor unit (m or N)", help="standard deviation of additive noise",
                             min=0.0)
    resolution: float = param(0.0, unit="sensor unit (m or N)", help="quantisation step (0 = not quantised)",
                              min=0.0)
    bias: float = param(0.0, unit="sensor unit (m or N)", help="constant offset")
    seed: int = param(1, unit="1", help="noise seed", min=0)


STRAIN_GAUGE = NoisySensorParams(noise_std=0.1e-9, resolution=0.0)
LOAD_CELL = NoisySensorParams(noise_std=2e-3, resolution=0.0)


#: P layout of a noisy sensor (``NoisySensor.P``) and S layout (``NoisySensor.S``: the draw index, then the block)
NS_STD, NS_RES, NS_BIAS = range(3)
NS_P_SIZE = 3
NS_I = 0
NS_BUF = 1
NS_S_SIZE = NS_BUF + _BLOCK


@kernel(forceinline=True)
def noisy_read(p, s, value):
    """One reading: ``value + bias + std n_k`` (n_k the next standard normal of the block in ``s``), quantised
    to the resolution. The block is refilled outside (:meth:`NoisySensor.refill`) before it runs out; an
    exhausted block reads NaN, so a driver that forgets to refill cannot go unnoticed."""
    y = value + p[NS_BIAS]
    std = p[NS_STD]
    if std > 0.0:
        i = int(s[NS_I])
        if i >= _BLOCK:
            return np.nan
        y += std * s[NS_BUF + i]
        s[NS_I] = i + 1
    res = p[NS_RES]
    if res > 0.0:
        y = np.rint(y / res) * res
    return y


class NoisySensor:
    """Strain gauge or load cell: ``read(true_value)`` adds seeded noise, bias and quantisation.

    The noise comes from ``numpy.random.default_rng(seed)`` in blocks of 4096 standard normals kept in the state
    array ``S`` (:func:`noisy_read` consumes them; :meth:`refill` draws the next block in Python when the
    block is used up, so a given seed gives the same stream as before the compiled core). A compiled driver
    may draw the block itself: numba's ``Generator.standard_normal`` reproduces numpy's stream bit for bit
    (measured, numba 0.68, numpy 2.4).
    """

    __slots__ = ("std", "res", "bias", "_rng", "P", "S")

    def __init__(self, p: NoisySensorParams, S: np.ndarray | None = None):
        self.std = p.noise_std
        self.res = p.resolution
        self.bias = p.bias
        self._rng = np.random.default_rng(p.seed)
        self.P = np.array([p.noise_std, p.resolution, p.bias], dtype=float)
        self.S = np.zeros(NS_S_SIZE) if S is None else S
        self.S[NS_I] = _BLOCK

    def needs_refill(self) -> bool:
        return self.std > 0.0 and self.S[NS_I] >= _BLOCK

    def refill(self) -> None:
        """Draw the next block of standard normals (when the block is used up; no-op otherwise)."""
        if self.needs_refill():
            self.S[NS_BUF:] = self._rng.standard_normal(_BLOCK)
            self.S[NS_I] = 0

    def read(self, value: float) -> float:
        self.refill()
        return float(noisy_read(self.P, self.S, float(value)))
