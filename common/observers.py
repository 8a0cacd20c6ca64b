"""External force observer (3.34)-(3.35): a disturbance observer on the DC motor.

(3.34) solves the motion equation (A.1.1) for the external torque on the device,
``tau_ext = J q'' + K_m q' - K_t i``, and (3.35) low-pass filters it. Differentiating encoder counts twice is
hopeless without the filter, and a first-order filter passes the quantisation spikes; this observer uses a
second-order, critically damped low-pass ``w^2/(s+w)^2`` (two cascaded exact first-order sections; docs/thesis-interpretation.md).

Discrete form: with the current held over each step, the centred second difference of the position satisfies
``J (q_k - 2 q_{k-1} + q_{k-2}) / dt^2 = K_t (i_{k-1} + i_{k-2}) / 2`` exactly for a pure inertia, so all terms
are evaluated at ``k-1``:

    raw_k = J (q_k - 2 q_{k-1} + q_{k-2})/dt^2 + K_m (q_k - q_{k-2})/(2 dt) - K_t (i_{k-1} + i_{k-2})/2

The observer returns the force **on the environment**, ``F_env = -tau_ext`` (the code base's convention).

:class:`SpeedObserver` (beyond the thesis): the RE-40's velocity from its encoder and applied current, for the
slave's velocity limit on the device (slave/side.py).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from common.jit import kernel
from common.params import ConfigError, Params, param
from common.smc import lowpass_coeff


@dataclasses.dataclass(frozen=True)
class ObserverParams(Params):
    """Disturbance-observer external torque estimator (3.34)-(3.35)."""

    cutoff_rad_s: float = param(200.0, unit="rad/s", help="bandwidth w of the second-order low-pass (3.35)",
                                min=0.0, min_exclusive=True)
    inertia_kgm2: float | None = param(None, unit="kg·m²", help="nominal J (default: the plant's)")
    viscous_nms_per_rad: float | None = param(None, unit="N·m·s/rad", help="nominal K_m (default: the plant's)")
    torque_constant_nm_per_a: float | None = param(None, unit="N·m/A", help="nominal K_t (default: the plant's)")


#: P layout of a :class:`ForceObserver` and S layout of an :class:`ObserverState`
FO_J, FO_KM, FO_KT, FO_A, FO_INV_DT2, FO_INV_2DT = range(6)
FO_P_SIZE = 6
FO_Q1, FO_Q2, FO_I1, FO_I2, FO_Y1, FO_Y2, FO_N = range(7)
FO_S_SIZE = 7


@kernel(forceinline=True)
def force_observer_step(p, s, q, i_prev):
    """(3.34) the raw external torque from the motion equation at k-1, (3.35) its second-order low-pass;
    returns the force on the environment ``-tau_ext``."""
    raw = (p[FO_J] * (q - 2.0 * s[FO_Q1] + s[FO_Q2]) * p[FO_INV_DT2] + p[FO_KM] * (q - s[FO_Q2]) * p[FO_INV_2DT]
           - p[FO_KT] * 0.5 * (i_prev + s[FO_I1]))                                           # (3.34)
    if s[FO_N] < 2:  # the second difference needs two past samples
        raw = 0.0
        s[FO_N] += 1.0
    a = p[FO_A]
    y1 = a * s[FO_Y1] + (1.0 - a) * raw                                                      # (3.35)
    y2 = a * s[FO_Y2] + (1.0 - a) * y1
    if -1e-280 < y1 < 1e-280:
        y1 = 0.0
    if -1e-280 < y2 < 1e-280:
        y2 = 0.0
    s[FO_Q2], s[FO_Q1] = s[FO_Q1], q
    s[FO_I2], s[FO_I1] = s[FO_I1], i_prev
    s[FO_Y1], s[FO_Y2] = y1, y2
    return -y2


def _field(i, conv=float):
    return property(lambda self: conv(self.s[i]), lambda self, val: self.s.__setitem__(i, val))


class ObserverState:
    """The observer's past samples and filter states: views of the float64 array ``s`` (``FO_*``)."""

    __slots__ = ("s",)

    def __init__(self, q0: float = 0.0, s: np.ndarray | None = None):
        self.s = np.zeros(FO_S_SIZE) if s is None else s
        self.s[:] = 0.0
        self.s[FO_Q1] = self.s[FO_Q2] = q0

    q1, q2, i1, i2, y1, y2 = (_field(i) for i in range(6))
    n = _field(FO_N, int)


class ForceObserver:
    """``step(state, q_measured, i_applied_prev) -> F_env_hat`` (the compiled :func:`force_observer_step`).

    ``i_applied_prev`` is the current that was applied over the step that just ended (``i_{k-1}``).
    """

    __slots__ = ("J", "Km", "Kt", "dt", "a", "inv_dt2", "inv_2dt", "P")

    def __init__(self, p: ObserverParams, inertia_kgm2: float, viscous_nms_per_rad: float,
                 torque_constant_nm_per_a: float, dt_s: float):
        self.J = p.inertia_kgm2 if p.inertia_kgm2 is not None else inertia_kgm2
        self.Km = p.viscous_nms_per_rad if p.viscous_nms_per_rad is not None else viscous_nms_per_rad
        self.Kt = p.torque_constant_nm_per_a if p.torque_constant_nm_per_a is not None else torque_constant_nm_per_a
        if not (self.J > 0 and self.Kt > 0 and self.Km >= 0 and dt_s > 0):
            raise ConfigError("ForceObserver: J and K_t must be > 0, K_m >= 0, dt > 0")
        self.dt = dt_s
        self.a = math.exp(-p.cutoff_rad_s * dt_s)
        self.inv_dt2 = 1.0 / (dt_s * dt_s)
        self.inv_2dt = 0.5 / dt_s
        self.P = np.array([self.J, self.Km, self.Kt, self.a, self.inv_dt2, self.inv_2dt], dtype=float)

    def step(self, st: ObserverState, q: float, i_prev: float) -> float:
        return force_observer_step(self.P, st.s, float(q), float(i_prev))


# ----------------------------------------------------------------------------------------------------------
# the RE-40's velocity, for a velocity limit on the device (slave.side; beyond the thesis)
# ----------------------------------------------------------------------------------------------------------


#: P layout of a :class:`SpeedObserver` and S layout of a :class:`SpeedObserverState`
(SO_KT, SO_A01, SO_A11, SO_B0, SO_B1, SO_L0, SO_L1, SO_L2, SO_FC, SO_VEPS, SO_HALF_DEAD, SO_CENTRE, SO_RESET,
 SO_HOLD_TICKS, SO_A_ENC, SO_INV_DT) = range(16)
SO_P_SIZE = 16
SO_X, SO_V, SO_D, SO_Y_PREV, SO_V_ENC, SO_HOLD, SO_STARTED, SO_RESETS = range(8)
SO_S_SIZE = 8


class SpeedObserverState:
    """Views of the float64 array ``s`` (``SO_*``)."""

    __slots__ = ("s",)

    def __init__(self, s: np.ndarray | None = None):
        self.s = np.zeros(SO_S_SIZE) if s is None else s
        self.s[:] = 0.0

    x, v, d, y_prev, v_enc = (_field(i) for i in range(5))
    hold = _field(SO_HOLD, int)
    started = _field(SO_STARTED, bool)
    resets = _field(SO_RESETS, int)


@kernel(forceinline=True)
def speed_observer_step(p, s, x_meas, i_prev, f_env):
    """The Luenberger observer of :class:`SpeedObserver`; returns ``(v, trusted)``."""
    y = x_meas + p[SO_CENTRE]
    if s[SO_STARTED] == 0.0:
        s[SO_X], s[SO_V], s[SO_D], s[SO_Y_PREV], s[SO_V_ENC] = y, 0.0, -f_env, y, 0.0
        s[SO_HOLD], s[SO_STARTED] = p[SO_HOLD_TICKS], 1.0
        return 0.0, False
    a = p[SO_A_ENC]
    s[SO_V_ENC] = a * s[SO_V_ENC] + (1.0 - a) * (y - s[SO_Y_PREV]) * p[SO_INV_DT]
    s[SO_Y_PREV] = y
    v = s[SO_V]
    tau = p[SO_KT] * i_prev + s[SO_D]
    fc = p[SO_FC]
    if fc > 0.0:
        sv = v / p[SO_VEPS]
        tau -= fc * (1.0 if sv > 1.0 else (-1.0 if sv < -1.0 else sv))
    xp = s[SO_X] + p[SO_A01] * v + p[SO_B0] * tau
    vp = p[SO_A11] * v + p[SO_B1] * tau
    nu = y - xp
    rd = p[SO_RESET]
    if nu > rd or nu < -rd:   # the model missed a torque: restart from the encoder
        s[SO_X], s[SO_V], s[SO_D] = y, s[SO_V_ENC], -f_env
        s[SO_HOLD] = p[SO_HOLD_TICKS]
        s[SO_RESETS] += 1.0
        return 0.0, False
    h = p[SO_HALF_DEAD]
    nu = nu - h if nu > h else (nu + h if nu < -h else 0.0)
    s[SO_X] = xp + p[SO_L0] * nu
    s[SO_V] = vp + p[SO_L1] * nu
    s[SO_D] = s[SO_D] + p[SO_L2] * nu
    if s[SO_HOLD] > 0.0:
        s[SO_HOLD] -= 1.0
        return 0.0, False
    return s[SO_V], True


class SpeedObserver:
    """The RE-40 slave's velocity from its encoder and the applied current:
    ``step(state, x_meas, i_prev, f_env) -> v`` or None while the estimate is not trusted.

    Differencing encoder counts hides most of the motion at low speed (at 0.5 rad/s one count passes every
    6 ms; the SMPC's filtered error derivative then read 0.1 rad/s while the rotor turned at 1.15 rad/s), so a
    velocity limit on the device needs a better estimate. A Luenberger observer of the nominal motor (A.1.1)
    ``J v' = K_t i - K_m v - F_c sgn(v) + d`` with a constant-disturbance state ``d``, stepped with the current
    applied over the last step and corrected by the count the encoder shows (the centre of its cell).
    Innovations within a quarter count of the centre are not evidence of a model error (the angle may be
    anywhere in the cell) and are ignored (dead band). The error dynamics ``(I - L C) A`` have a triple pole
    at ``exp(-bandwidth dt)`` (Ackermann).

    The rotor's inertia is tiny (1.4e-5 kg m^2), so an unknown torque the model lacks (a wall: 0.03 N m is
    2200 rad/s^2) throws a slow observer's velocity off by rad/s within milliseconds. Such a model error shows
    as the prediction leaving the encoder's cell: when the innovation exceeds ``reset_counts`` counts the
    observer restarts from the encoder (its cell centre, its filtered difference, and ``d`` from the force
    observer's ``f_env``) and returns None (not trusted) for ``hold_s``; the caller then falls back to the
    encoder's velocity. Pure: no clock, I/O or global.
    """

    __slots__ = ("kt", "a01", "a11", "b0", "b1", "l0", "l1", "l2", "fc", "v_eps", "half_dead", "centre",
                 "reset_dist", "hold_ticks", "a_enc", "inv_dt", "P")

    def __init__(self, mp, encoder, bandwidth_rad_s: float, dt_s: float, reset_counts: float = 0.75,
                 hold_s: float = 0.01, enc_cutoff_rad_s: float = 400.0):
        J, km, kt = mp.inertia_kgm2, mp.viscous_nms_per_rad, mp.torque_constant_nm_per_a
        A = np.array([[1.0, dt_s, dt_s * dt_s / (2.0 * J)], [0.0, 1.0 - km * dt_s / J, dt_s / J], [0.0, 0.0, 1.0]])
        self.kt = kt
        self.a01, self.a11 = dt_s, 1.0 - km * dt_s / J
        self.b0, self.b1 = dt_s * dt_s / (2.0 * J), dt_s / J      # per unit torque (input and disturbance)
        p = math.exp(-bandwidth_rad_s * dt_s)
        ca = np.array([1.0, 0.0, 0.0]) @ A
        obs = np.vstack([ca, ca @ A, ca @ A @ A])
        phi = np.linalg.matrix_power(A - p * np.eye(3), 3)
        self.l0, self.l1, self.l2 = (float(g) for g in phi @ np.linalg.solve(obs, np.array([0.0, 0.0, 1.0])))
        self.fc = mp.coulomb_friction_nm
        self.v_eps = 0.01                                             # rad/s: the friction's sign blends here
        res = encoder.resolution_rad
        self.half_dead = 0.25 * res
        self.centre = (0.5 - encoder.phase_counts) * res              # reading -> centre of its cell
        self.reset_dist = reset_counts * res
        self.hold_ticks = max(1, int(round(hold_s / dt_s)))
        self.a_enc = lowpass_coeff(enc_cutoff_rad_s, dt_s)
        self.inv_dt = 1.0 / dt_s
        self.P = np.array([self.kt, self.a01, self.a11, self.b0, self.b1, self.l0, self.l1, self.l2, self.fc,
                           self.v_eps, self.half_dead, self.centre, self.reset_dist, self.hold_ticks, self.a_enc,
                           self.inv_dt], dtype=float)

    def step(self, st: SpeedObserverState, x_meas: float, i_prev: float, f_env: float = 0.0) -> float | None:
        v, ok = speed_observer_step(self.P, st.s, float(x_meas), float(i_prev), float(f_env))
        return float(v) if ok else None
