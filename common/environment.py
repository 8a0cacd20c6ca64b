"""Environment and operator: reference trajectories, moving walls, the operator's hand.

* :class:`Trajectory` describes a signal of time (position or force reference, a wall's position, the hand's
  intended position): constant, step, sine, square, triangle or piecewise-linear keyframes.
  :func:`evaluate` returns value and time derivative at ``t``; :func:`evaluate_array` does it for an array.
* The wall itself (unilateral spring-damper, eqs. 3.4-3.6) is stepped inside the plant (see
  :mod:`common.plants`) so that contact is integrated exactly; :class:`WallParams` says where it is and how it
  moves (a moving obstacle is a wall whose position follows a trajectory).
* Compiled sides evaluate walls and the hand's intent themselves: :func:`pack_trajectory` packs a trajectory
  (kind code, constants, keyframes) into a float64 array, :func:`trajectory_eval` is the one implementation
  (``evaluate`` calls it).
* :class:`HandParams`: the operator's hand as a spring-damper pulling the master toward the hand's intended
  trajectory, ``f_hand = K_h (x_h - x) + b_h (v_h - v)``; also stepped exactly inside the master's plant.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from common.jit import kernel
from common.params import ConfigError, Params, param

KINDS = ("constant", "step", "sine", "square", "triangle", "keyframes")


@dataclasses.dataclass(frozen=True)
class Trajectory(Params):
    """A scalar signal of time. Units are those of the quantity it drives (rad, m, N·m or N)."""

    kind: str = param("constant", help="constant | step | sine | square | triangle | keyframes", choices=KINDS)
    offset: float = param(0.0, unit="signal unit", help="value added to the waveform")
    amplitude: float = param(0.0, unit="signal unit",
                             help="step height, sine/square/triangle amplitude (peak, not peak-to-peak)")
    frequency_hz: float = param(1.0, unit="Hz", help="sine/square/triangle frequency", min=0.0, min_exclusive=True)
    phase_rad: float = param(0.0, unit="rad", help="sine phase; square/triangle phase as a fraction x 2 pi")
    start_s: float = param(0.0, unit="s", help="time at which a step happens / a periodic waveform starts")
    times_s: tuple[float, ...] = param((), unit="s", help="keyframe times (increasing)")
    values: tuple[float, ...] = param((), unit="signal unit", help="keyframe values (piecewise-linear)")

    def check(self) -> None:
        if self.kind == "keyframes":
            if len(self.times_s) < 1 or len(self.times_s) != len(self.values):
                raise ConfigError("Trajectory: keyframes need equally many times_s and values (at least one)")
            if any(b <= a for a, b in zip(self.times_s, self.times_s[1:])):
                raise ConfigError("Trajectory.times_s: keyframe times must be strictly increasing")


#: packed trajectory (:func:`pack_trajectory`): kind code, the waveform's constants, the keyframe count, then
#: the keyframe times and values
TR_KIND, TR_OFFSET, TR_AMP, TR_FREQ, TR_PHASE, TR_START, TR_NK = range(7)
TR_KEYS = 7
K_CONSTANT, K_STEP, K_SINE, K_SQUARE, K_TRIANGLE, K_KEYFRAMES = range(6)


def pack_trajectory(tr: Trajectory) -> np.ndarray:
    """The trajectory as a float64 array the compiled :func:`trajectory_eval` reads."""
    nk = len(tr.times_s)
    out = np.zeros(TR_KEYS + 2 * nk)
    out[:TR_KEYS] = (KINDS.index(tr.kind), tr.offset, tr.amplitude, tr.frequency_hz, tr.phase_rad, tr.start_s, nk)
    out[TR_KEYS:TR_KEYS + nk] = tr.times_s
    out[TR_KEYS + nk:] = tr.values
    return out


@kernel(forceinline=True)
def trajectory_eval(tr, t):
    """Value and time derivative of the packed trajectory ``tr`` at time ``t`` (s)."""
    k = int(tr[TR_KIND])
    off, amp = tr[TR_OFFSET], tr[TR_AMP]
    if k == K_CONSTANT:
        return off, 0.0
    if k == K_STEP:
        return (off + amp if t >= tr[TR_START] else off), 0.0
    if k == K_KEYFRAMES:
        nk = int(tr[TR_NK])
        ts = tr[TR_KEYS:TR_KEYS + nk]
        vs = tr[TR_KEYS + nk:TR_KEYS + 2 * nk]
        if t <= ts[0]:
            return vs[0] + off, 0.0
        if t >= ts[nk - 1]:
            return vs[nk - 1] + off, 0.0
        lo, hi = 0, nk          # bisect_right(ts, t) - 1
        while lo < hi:
            mid = (lo + hi) // 2
            if t < ts[mid]:
                hi = mid
            else:
                lo = mid + 1
        i = lo - 1
        slope = (vs[i + 1] - vs[i]) / (ts[i + 1] - ts[i])
        return off + vs[i] + slope * (t - ts[i]), slope
    phase = tr[TR_PHASE]
    if t < tr[TR_START]:
        base = 0.0 if k != K_SINE else math.sin(phase)
        return off + amp * base, 0.0
    tt = t - tr[TR_START]
    f = tr[TR_FREQ]
    w = 2.0 * math.pi * f
    if k == K_SINE:
        return off + amp * math.sin(w * tt + phase), amp * w * math.cos(w * tt + phase)
    frac = (tt * f + phase / (2.0 * math.pi)) % 1.0
    if k == K_SQUARE:
        return off + (amp if frac < 0.5 else -amp), 0.0
    # triangle: starts at 0 rising to +A at 1/4, -A at 3/4
    if frac < 0.25:
        return off + amp * 4.0 * frac, 4.0 * amp * f
    if frac < 0.75:
        return off + amp * (2.0 - 4.0 * frac), -4.0 * amp * f
    return off + amp * (4.0 * frac - 4.0), 4.0 * amp * f


@functools.lru_cache(maxsize=256)
def _packed(tr: Trajectory) -> np.ndarray:
    return pack_trajectory(tr)


def evaluate(tr: Trajectory, t: float) -> tuple[float, float]:
    """Value and time derivative of the trajectory at time ``t`` (s): :func:`trajectory_eval`."""
    x, v = trajectory_eval(_packed(tr), float(t))
    return float(x), float(v)


def evaluate_array(tr: Trajectory, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised :func:`evaluate` (same definition, element by element for the general kinds)."""
    t = np.asarray(t, dtype=float)
    if tr.kind == "sine":
        w = 2.0 * math.pi * tr.frequency_hz
        tt = t - tr.start_s
        x = tr.offset + tr.amplitude * np.sin(w * tt + tr.phase_rad)
        v = tr.amplitude * w * np.cos(w * tt + tr.phase_rad)
        before = t < tr.start_s
        x[before] = tr.offset + tr.amplitude * math.sin(tr.phase_rad)
        v[before] = 0.0
        return x, v
    out = np.array([evaluate(tr, float(ti)) for ti in t]).reshape(-1, 2)
    return out[:, 0].copy(), out[:, 1].copy()


def constant(value: float) -> Trajectory:
    return Trajectory(kind="constant", offset=value)


def keyframes(times_s, values) -> Trajectory:
    return Trajectory(kind="keyframes", times_s=tuple(times_s), values=tuple(values))


@dataclasses.dataclass(frozen=True)
class WallParams(Params):
    """A unilateral spring-damper wall (eq. 3.4) whose surface position follows ``position``."""

    enabled: bool = param(True, help="whether this wall exists")
    side: int = param(1, unit="1", help="+1: the wall blocks motion toward +x; -1: toward -x", min=-1, max=1)
    stiffness: float = param(2.0, unit="N·m/rad or N/m", help="wall stiffness K_e", min=0.0)
    damping: float = param(0.002, unit="N·m·s/rad or N·s/m", help="wall damping b_e", min=0.0)
    position: Trajectory = param(factory=lambda: constant(1.0), unit="rad or m",
                                 help="surface position over time (a moving obstacle)")

    def check(self) -> None:
        if self.side not in (-1, 1):
            raise ConfigError(f"WallParams.side: must be +1 or -1, got {self.side}")

    def spec(self):
        from common.plants import WallSpec
        return WallSpec(side=self.side, stiffness=self.stiffness, damping=self.damping)


@dataclasses.dataclass(frozen=True)
class HandParams(Params):
    """The operator's hand: a spring-damper pulling the master toward the intended trajectory."""

    stiffness: float = param(0.5, unit="N·m/rad or N/m", help="hand stiffness K_h", min=0.0)
    damping: float = param(0.01, unit="N·m·s/rad or N·s/m", help="hand damping b_h", min=0.0)
    intent: Trajectory = param(factory=lambda: constant(0.0), unit="rad or m",
                               help="where the operator means to move the master")
    release_s: float | None = param(None, unit="s", min=0.0,
                                    help="time at which the operator lets go of the master: from then on the hand "
                                         "exerts no force (the classic haptic stability test); none: never")
