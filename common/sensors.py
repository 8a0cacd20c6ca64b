"""Sensors: incremental encoder (quantised), strain gauge (resolution + noise), load cell (noise).

All noise is Gaussian, drawn from a seeded numpy Generator in blocks so the per-sample cost stays small and a
given seed always yields the same sequence. Units are SI: rad for the encoder, m for the strain gauge, N for the
load cell. The thesis gives no resolution for the strain gauge or load cell (THESIS-NOTES); the defaults below
are our choice: 0.1 nm strain-gauge noise (what the sub-nanometre steps of Figs 3.14-3.16 need) and a 2 mN
load-cell noise.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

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


def encoder_read(p: EncoderParams, x_rad: float) -> float:
    """Quantised angle (rad): the count the encoder shows for true angle ``x_rad``, times the resolution."""
    res = 2.0 * math.pi / p.counts_per_rev
    return math.floor(x_rad / res + p.phase_counts) * res


class Encoder:
    """Encoder as a small object with a fast ``read``."""

    __slots__ = ("res", "phase")

    def __init__(self, p: EncoderParams = EncoderParams()):
        self.res = p.resolution_rad
        self.phase = p.phase_counts

    def read(self, x: float) -> float:
        res = self.res
        return math.floor(x / res + self.phase) * res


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


class NoisySensor:
    """Strain gauge or load cell: ``read(true_value)`` adds seeded noise, bias and quantisation."""

    __slots__ = ("std", "res", "bias", "_rng", "_buf", "_i")

    def __init__(self, p: NoisySensorParams):
        self.std = p.noise_std
        self.res = p.resolution
        self.bias = p.bias
        self._rng = np.random.default_rng(p.seed)
        self._buf: list[float] = []
        self._i = _BLOCK

    def read(self, value: float) -> float:
        y = value + self.bias
        if self.std > 0.0:
            i = self._i
            if i >= _BLOCK:
                self._buf = self._rng.standard_normal(_BLOCK).tolist()
                i = 0
            y += self.std * self._buf[i]
            self._i = i + 1
        if self.res > 0.0:
            y = round(y / self.res) * self.res
        return y
