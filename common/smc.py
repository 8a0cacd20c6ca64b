"""The discrete-time sliding-mode family: ``u_k = u_{k-1} +- [G B]^{-1} (sigma_dot + D sigma)``.

Every law here is a compiled step (``common.jit.kernel``) ``<law>_step(p, s, inputs...)`` of a parameter array
``p`` packed once from the validated parameters (layout constants ``<LAW>_*``) and a state array ``s`` it
updates in place: no clock, I/O or global. A small class per law keeps the Python API: its constructor packs
``P``, its ``step(state, ...)`` calls the kernel on ``state.s`` (the state objects' attributes are views of it). Each keeps
``u_{k-1}`` equal to the input actually applied (its output is clipped to the actuator's range before it is
stored; a caller that clips further passes the applied value back with ``u_applied_prev``), so saturation never
winds the law up (anti-windup) and a switch of what drives a law never makes its next step jump.

Implemented (thesis equation numbers):

* :class:`SMPC` position control (3.19), ``sigma = C e + e_dot`` (3.8)-(3.9) with ``e = x_ref - x`` (3.7),
  ``u_k = u_{k-1} + lambda [G_x B]^{-1} (sigma_dot + D sigma)``. ``K_x`` cancels between sigma and
  ``[G_x B]^{-1}`` and is not a parameter (docs/thesis-interpretation.md); ``lambda`` scales ``[G_x B]^{-1} = M / b_u``.
  ``sigma_dot`` is the backward difference, as in the workable reading of (2.20)-(2.21); the error derivative
  is low-pass filtered (first order, ``deriv_cutoff_rad_s``) because differencing encoder counts spikes.
  Optionally (beyond the thesis, off by default) a velocity-capped manifold bounds the device's speed.
* :func:`slope` the adaptive manifold slope (3.54): ``none``, ``first`` ``D0 + D1/(1+D2|e|)``, ``second``
  ``D0 - D1/(1+D2|e|)`` (Fig. 3.18a) and ``second_unbounded`` ``D0 + D1|e|`` (Fig. 3.18b).
* :class:`SMFC` force control (3.32), ``sigma_f = F_ref - F`` (3.20)-(3.21) with ``F`` the force on the
  environment. ``[G_f A_ext B]^{-1} = M / (b_ext b_u)`` contains only the environment's damping, which is
  unknown and singular for a pure spring (docs/thesis-interpretation.md); ``damping_estimate`` acts as the gain.
* :class:`SMDisturbanceCompensator` (2.33), the second sigma of Section 2.4, ``sigma_dis = e_hat_dot +
  C e_hat`` with ``e_hat = p - p_hat`` the error from the nominal linear model (2.23), so that on the manifold
  the plant behaves as the nominal model (2.36). The plant receives ``u - u_dis``.
* :class:`SMMRC` model reference control (3.51) with the sign the derivation (3.46)-(3.47) implies (``-``;
  the printed ``+`` runs the piezo to its rail) and ``e_mr`` read as the state error between the plant and the
  desired model run in parallel from ``u_in`` (the acceleration-level (3.37) is meaningless for the PEA's fast
  pole at 10 kHz). ``u = u_in + u_mr`` (3.36).
* :class:`SMHC` the cascaded hybrid force/position controller of chapter 4: two sliding-mode position error
  estimators (4.12, sign '+' for force-on-environment) for the positive and negative force limits, the error
  selection of Section 4.3 made safe (a signed clip of the actual position error between the two estimates,
  instead of the literal 'smaller magnitude' rule that keeps pushing when the signs differ), a cap of the
  position error by the remaining force margin, ``e <= k_b (F_lim - F_hat)``, that removes most of the first
  contact overshoot, bumpless resets of an estimator while it is not selected, and the SMPC (3.19) driving the
  plant with the selected error.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from common.jit import kernel
from common.params import ConfigError, Params, param
from common.plants import P_SIZE as PLANT_P_SIZE
from common.plants import S_SIZE as PLANT_S_SIZE
from common.plants import S_X as PLANT_S_X
from common.plants import ContactPlant, PlantState, plant_step

SLOPE_KINDS = ("none", "first", "second", "second_unbounded")


@dataclasses.dataclass(frozen=True)
class SlopeParams(Params):
    """Sliding-manifold slope D, constant or adapted to the error magnitude (3.54, Figs 3.17-3.18)."""

    kind: str = param("none", help="none | first | second | second_unbounded (eq. 3.54)", choices=SLOPE_KINDS)
    d0_per_s: float = param(100.0, unit="1/s", help="D0: the slope (kind none) or its base value", min=0.0)
    d1: float = param(0.0, unit="1/s (first/second), 1/(s·unit) (second_unbounded)", help="D1", min=0.0)
    d2: float = param(0.0, unit="1/unit of e", help="D2 (first/second kinds)", min=0.0)

    def check(self) -> None:
        if self.kind == "second" and self.d1 > self.d0_per_s:
            raise ConfigError("SlopeParams: for kind 'second', d1 must not exceed d0_per_s (D must stay >= 0)")


SLOPE_CODES = {k: i for i, k in enumerate(SLOPE_KINDS)}


@kernel(forceinline=True)
def slope_d(kind, d0, d1, d2, e_abs):
    """D for error magnitude ``e_abs`` (eq. 3.54); ``kind`` the index in :data:`SLOPE_KINDS`."""
    if kind == 0:
        return d0
    if kind == 1:
        return d0 + d1 / (1.0 + d2 * e_abs)
    if kind == 2:
        return d0 - d1 / (1.0 + d2 * e_abs)
    return d0 + d1 * e_abs


def slope(p: SlopeParams, e_abs: float) -> float:
    """D for error magnitude ``e_abs`` (eq. 3.54)."""
    return float(slope_d(SLOPE_CODES[p.kind], p.d0_per_s, p.d1, p.d2, float(e_abs)))


def lowpass_coeff(cutoff_rad_s: float, dt_s: float) -> float:
    """Pole of the exact discretisation of a first-order low-pass ``w/(s+w)`` (0 = no filtering)."""
    if cutoff_rad_s <= 0.0:
        return 0.0
    return math.exp(-cutoff_rad_s * dt_s)


def _field(i, conv=float):
    return property(lambda self: conv(self.s[i]), lambda self, val: self.s.__setitem__(i, val))


def _new(size, s):
    if s is None:
        return np.zeros(size)
    s[:] = 0.0
    return s


# ----------------------------------------------------------------------------------------------------------
# SMPC (3.19)
# ----------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SMPCParams(Params):
    """Sliding-mode position controller (3.19)."""

    c_per_s: float = param(60.0, unit="1/s", help="C_x: manifold sigma = C e + e_dot (3.9)", min=0.0)
    slope: SlopeParams = param(factory=SlopeParams, help="D_x, constant or adaptive (3.54)")
    lam: float = param(0.05, unit="1", help="lambda: scale on [G_x B]^{-1} (docs/thesis-interpretation.md)", min=0.0,
                       min_exclusive=True)
    deriv_cutoff_rad_s: float = param(1500.0, unit="rad/s",
                                      help="low-pass on the error derivative (0 = raw backward difference)",
                                      min=0.0)


#: SMPC P and S layouts
(PC_GAIN, PC_C, PC_A, PC_DT, PC_UMIN, PC_UMAX, PC_SLOPE, PC_D0, PC_D1, PC_D2, PC_VLIM) = range(11)
PC_P_SIZE = 11
PC_U, PC_SIGMA, PC_E, PC_DE, PC_STARTED, PC_CAPPED = range(6)
PC_S_SIZE = 6


class SMPCState:
    """``u, sigma, e, de, started, capped``: views of the float64 array ``s`` (``PC_*``)."""

    __slots__ = ("s",)

    def __init__(self, u0: float = 0.0, s: np.ndarray | None = None):
        self.s = _new(PC_S_SIZE, s)
        self.s[PC_U] = u0

    u, sigma, e, de = (_field(i) for i in range(4))
    started = _field(PC_STARTED, bool)
    capped = _field(PC_CAPPED, int)       # with a velocity limit: +1 / -1 while it bounds sigma, else 0


@kernel
def smpc_reset(p, s, e, u):
    """Bumpless (re)start: take ``e`` as the current error and ``u`` as the applied input."""
    s[PC_U] = u
    s[PC_E] = e
    s[PC_DE] = 0.0
    s[PC_SIGMA] = p[PC_C] * e
    s[PC_STARTED] = 1.0


@kernel
def smpc_step(p, s, e, has_u_prev, u_prev, r_dot, has_v, v, cap, n):
    """(3.19) ``u_k = u_{k-1} + lambda [G_x B]^{-1} (sigma_dot + D sigma)``, ``sigma = C e + e_dot`` (3.9), over
    ``n`` ticks since the last step (:meth:`SMPC.step`); ``has_u_prev``/``has_v``: whether ``u_prev``/``v``
    are given (else the law's own last command / ``r_dot - e_dot``)."""
    first = s[PC_STARTED] == 0.0
    if first:
        smpc_reset(p, s, e, u_prev if has_u_prev else s[PC_U])
    dt = p[PC_DT]
    raw = (e - s[PC_E]) / (dt * n)
    a = p[PC_A] if n == 1 else p[PC_A] ** float(n)
    de = a * s[PC_DE] + (1.0 - a) * raw
    sigma = p[PC_C] * e + de                                                     # (3.9)
    vl = p[PC_VLIM]
    if vl != math.inf and cap:
        v_dev = v if has_v else r_dot - de
        if sigma > vl - v_dev:
            sigma, s[PC_CAPPED] = vl - v_dev, 1.0
        elif sigma < -vl - v_dev:
            sigma, s[PC_CAPPED] = -vl - v_dev, -1.0
        else:
            s[PC_CAPPED] = 0.0
        if first:
            s[PC_SIGMA] = sigma     # bumpless start on the capped manifold
    elif vl != math.inf:
        s[PC_CAPPED] = 0.0
    d = slope_d(int(p[PC_SLOPE]), p[PC_D0], p[PC_D1], p[PC_D2], abs(e))          # (3.54)
    up = u_prev if has_u_prev else s[PC_U]
    u = up + p[PC_GAIN] * ((sigma - s[PC_SIGMA]) / dt + n * d * sigma)           # (3.19)
    if u > p[PC_UMAX]:
        u = p[PC_UMAX]
    elif u < p[PC_UMIN]:
        u = p[PC_UMIN]
    s[PC_U], s[PC_E], s[PC_DE], s[PC_SIGMA] = u, e, de, sigma
    return u


class SMPC:
    """``step(state, e, u_applied_prev=None, r_dot=0, v=None) -> u`` with ``e = x_ref - x_measured``.

    Velocity-capped manifold (``v_limit``, beyond the thesis; off by default, and then the law is (3.19)
    bit for bit). On ``sigma = C e + e_dot = 0`` the device moves at ``x_dot = r_dot + C e``, which exceeds
    any velocity limit when the error is large. With ``v_limit`` finite, sigma is clipped to
    ``[-v_limit - v, v_limit - v]``, ``v`` the device's velocity: the manifold never asks the device to move
    faster than ``v_limit``. With ``v = x_dot = r_dot - e_dot`` this is ``sigma = clamp(r_dot + C e, +-v_limit)
    - x_dot``, a manifold whose desired velocity is capped (``r_dot`` the reference's rate); a caller with a
    better velocity estimate than the error's filtered difference (an encoder's counts hide most of the
    motion at low speed) passes it as ``v``. The clip is continuous at its edges, acts on sigma before the
    increment, and leaves the stored ``u`` the applied input, so it neither kicks nor winds up.
    ``state.capped`` tells whether the clip bound this step (+1 / -1 / 0).
    """

    __slots__ = ("p", "gain", "c", "a", "dt", "u_min", "u_max", "slope_p", "const_d", "v_limit", "P")

    def __init__(self, p: SMPCParams, mass: float, input_gain: float, dt_s: float, u_min: float, u_max: float,
                 v_limit: float = math.inf):
        if not (mass > 0 and input_gain > 0 and dt_s > 0 and u_min < u_max):
            raise ConfigError("SMPC: mass, input gain and dt must be > 0 and u_min < u_max")
        if not v_limit > 0.0:
            raise ConfigError(f"SMPC: v_limit must be > 0 (math.inf = no limit), got {v_limit!r}")
        self.v_limit = v_limit
        self.p = p
        self.gain = p.lam * mass / input_gain          # lambda [G_x B]^{-1}, B = [0; b_u / M]
        self.c = p.c_per_s
        self.a = lowpass_coeff(p.deriv_cutoff_rad_s, dt_s)
        self.dt = dt_s
        self.u_min, self.u_max = u_min, u_max
        self.slope_p = p.slope
        self.const_d = p.slope.d0_per_s if p.slope.kind == "none" else None
        sl = p.slope
        self.P = np.array([self.gain, self.c, self.a, dt_s, u_min, u_max, SLOPE_CODES[sl.kind], sl.d0_per_s, sl.d1,
                           sl.d2, v_limit], dtype=float)

    def reset(self, state: SMPCState, e: float, u: float) -> None:
        """Bumpless (re)start: take ``e`` as the current error and ``u`` as the applied input."""
        smpc_reset(self.P, state.s, float(e), float(u))

    def step(self, state: SMPCState, e: float, u_applied_prev: float | None = None, r_dot: float = 0.0,
             v: float | None = None, cap: bool = True, n: int = 1) -> float:
        """``n``: ticks since this law's last step (1 normally; more after the loop missed ticks): the error's
        derivative is taken over the real time elapsed and its low-pass advances by ``n`` ticks, and the
        reaching term ``D sigma`` integrates over that time, so a late step sees no derivative spike.
        ``n = 1`` is the thesis law bit for bit."""
        return float(smpc_step(self.P, state.s, float(e), u_applied_prev is not None,
                               0.0 if u_applied_prev is None else float(u_applied_prev), float(r_dot),
                               v is not None, 0.0 if v is None else float(v), bool(cap), int(n)))


# ----------------------------------------------------------------------------------------------------------
# SMFC (3.32)
# ----------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SMFCParams(Params):
    """Sliding-mode force controller (3.32)."""

    d_per_s: float = param(300.0, unit="1/s", help="D_f: manifold slope (3.24)", min=0.0)
    damping_estimate: float = param(1.0, unit="N·m·s/rad or N·s/m",
                                    help="b_ext estimate in [G_f A_ext B]^{-1} = M/(b_ext b_u); acts as 1/gain",
                                    min=0.0, min_exclusive=True)
    lam: float = param(1.0, unit="1", help="scale on [G_f A_ext B]^{-1}", min=0.0, min_exclusive=True)
    sigma_dot_cutoff_rad_s: float = param(0.0, unit="rad/s",
                                          help="low-pass on the force error derivative (0 = none)", min=0.0)


#: SMFC P and S layouts
FC_GAIN, FC_D, FC_A, FC_DT, FC_UMIN, FC_UMAX = range(6)
FC_P_SIZE = 6
FC_U, FC_SIGMA, FC_DSIG, FC_STARTED = range(4)
FC_S_SIZE = 4


class SMFCState:
    """``u, sigma, dsig, started``: views of the float64 array ``s`` (``FC_*``)."""

    __slots__ = ("s",)

    def __init__(self, u0: float = 0.0, s: np.ndarray | None = None):
        self.s = _new(FC_S_SIZE, s)
        self.s[FC_U] = u0

    u, sigma, dsig = (_field(i) for i in range(3))
    started = _field(FC_STARTED, bool)


@kernel
def smfc_step(p, s, f_ref, f, has_u_prev, u_prev, n):
    """(3.32) ``u_k = u_{k-1} + lambda [G_f A_ext B]^{-1} (sigma_dot + D_f sigma)``, ``sigma_f = F_ref - F``
    (3.20)-(3.21), over ``n`` ticks since the last step."""
    sigma = f_ref - f
    if s[FC_STARTED] == 0.0:
        s[FC_SIGMA] = sigma
        s[FC_STARTED] = 1.0
    a = p[FC_A] if n == 1 else p[FC_A] ** float(n)
    dsig = a * s[FC_DSIG] + (1.0 - a) * (sigma - s[FC_SIGMA]) / (p[FC_DT] * n)
    up = u_prev if has_u_prev else s[FC_U]
    u = up + p[FC_GAIN] * (n * dsig + n * p[FC_D] * sigma)                       # (3.32)
    if u > p[FC_UMAX]:
        u = p[FC_UMAX]
    elif u < p[FC_UMIN]:
        u = p[FC_UMIN]
    s[FC_U], s[FC_SIGMA], s[FC_DSIG] = u, sigma, dsig
    return u


class SMFC:
    """``step(state, f_ref, f_measured, u_applied_prev=None) -> u``; forces are on the environment."""

    __slots__ = ("gain", "d", "a", "dt", "u_min", "u_max", "P")

    def __init__(self, p: SMFCParams, mass: float, input_gain: float, dt_s: float, u_min: float, u_max: float):
        if not (mass > 0 and input_gain > 0 and dt_s > 0 and u_min < u_max):
            raise ConfigError("SMFC: mass, input gain and dt must be > 0 and u_min < u_max")
        self.gain = p.lam * mass / (p.damping_estimate * input_gain)
        self.d = p.d_per_s
        self.a = lowpass_coeff(p.sigma_dot_cutoff_rad_s, dt_s)
        self.dt = dt_s
        self.u_min, self.u_max = u_min, u_max
        self.P = np.array([self.gain, self.d, self.a, dt_s, u_min, u_max], dtype=float)

    def step(self, state: SMFCState, f_ref: float, f: float, u_applied_prev: float | None = None,
             n: int = 1) -> float:
        """``n``: ticks since the last step (see :meth:`SMPC.step`); 1 is (3.32) bit for bit."""
        return float(smfc_step(self.P, state.s, float(f_ref), float(f), u_applied_prev is not None,
                               0.0 if u_applied_prev is None else float(u_applied_prev), int(n)))


# ----------------------------------------------------------------------------------------------------------
# Disturbance compensation (2.33) and SMMRC (3.51): both follow a nominal model stepped exactly
# ----------------------------------------------------------------------------------------------------------

#: P and S layouts shared by the disturbance compensator and the SMMRC: constants, then the nominal model's
#: plant P (:mod:`common.plants`); state, then the model's plant state
MF_GAIN, MF_C, MF_D, MF_A, MF_DT, MF_LIMIT, MF_USE_F, MF_SIGN = range(8)
MF_MODEL = 8
MF_P_SIZE = MF_MODEL + PLANT_P_SIZE
MF_U, MF_SIGMA, MF_E, MF_DE, MF_STARTED = range(5)
MF_S_MODEL = 5
MF_S_SIZE = MF_S_MODEL + PLANT_S_SIZE


@kernel
def model_following_step(p, s, u_model, x, f_model):
    """One step of a sliding-mode model-following law: advance the nominal model with ``u_model`` and
    ``f_model`` over the step that just ended, ``e = x - x_model``, ``sigma = C e + e_dot``, and
    ``u_k = u_{k-1} + sign lambda [D G B]^{-1} (sigma_dot + D sigma)``, clipped to +-limit. With sign +1 this is
    the disturbance compensator (2.33); with sign -1 the SMMRC (3.51) with the sign (3.46)-(3.47) imply."""
    ms = s[MF_S_MODEL:]
    plant_step(p[MF_MODEL:], ms, u_model, f_model, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    e = x - ms[PLANT_S_X]
    if s[MF_STARTED] == 0.0:
        s[MF_E] = e
        s[MF_STARTED] = 1.0
    a = p[MF_A]
    dt = p[MF_DT]
    de = a * s[MF_DE] + (1.0 - a) * (e - s[MF_E]) / dt
    if p[MF_SIGN] > 0.0:
        sigma = de + p[MF_C] * e                                                  # (2.33)
        u = s[MF_U] + p[MF_GAIN] * ((sigma - s[MF_SIGMA]) / dt + p[MF_D] * sigma)
    else:
        sigma = p[MF_C] * e + de
        u = s[MF_U] - p[MF_GAIN] * ((sigma - s[MF_SIGMA]) / dt + p[MF_D] * sigma)  # (3.51), '-'
    lim = p[MF_LIMIT]
    if u > lim:
        u = lim
    elif u < -lim:
        u = -lim
    s[MF_U], s[MF_E], s[MF_DE], s[MF_SIGMA] = u, e, de, sigma
    return u


@kernel
def smmrc_step(p, s, u_in_prev, x, f_env):
    """(3.51): the SMMRC's ``u_mr`` (the plant gets ``u_in + u_mr``, 3.36)."""
    return model_following_step(p, s, u_in_prev, x, -f_env if p[MF_USE_F] != 0.0 else 0.0)


def _pack_model_following(gain, c, d, a, dt, limit, use_f, sign, model: ContactPlant) -> np.ndarray:
    out = np.zeros(MF_P_SIZE)
    out[:MF_MODEL] = (gain, c, d, a, dt, limit, use_f, sign)
    out[MF_MODEL:] = model.P
    return out


class _ModelFollowingState:
    __slots__ = ("s", "model")

    def __init__(self, x0: float = 0.0, s: np.ndarray | None = None):
        self.s = _new(MF_S_SIZE, s)
        self.model = PlantState(x0, 0.0, s=self.s[MF_S_MODEL:])

    sigma, e, de = (_field(i) for i in (MF_SIGMA, MF_E, MF_DE))
    started = _field(MF_STARTED, bool)


@dataclasses.dataclass(frozen=True)
class DisturbanceCompParams(Params):
    """Sliding-mode disturbance compensator (2.33) with sigma_dis = e_dot + C e, e = p - p_nominal."""

    c_per_s: float = param(200.0, unit="1/s", help="C_dis", min=0.0)
    d_per_s: float = param(200.0, unit="1/s", help="D_dis", min=0.0, min_exclusive=True)
    lam: float = param(0.05, unit="1", help="scale on [D_dis G_dis B]^{-1}, B = K_fn / M", min=0.0,
                       min_exclusive=True)
    deriv_cutoff_rad_s: float = param(1500.0, unit="rad/s", help="low-pass on the error derivative", min=0.0)
    limit: float = param(1.0, unit="A or V", help="|u_dis| bound (a fraction of the actuator range)", min=0.0)


class DisturbanceCompState(_ModelFollowingState):
    """``u_dis, sigma, e, de, started`` and the nominal ``model`` (a :class:`common.plants.PlantState`)."""

    __slots__ = ()
    u_dis = _field(MF_U)


class SMDisturbanceCompensator:
    """``step(state, u_cmd, x_measured, f_env_measured=0) -> u_dis``; apply ``u_cmd - u_dis`` to the plant.

    The nominal model (2.23) is stepped exactly (:class:`common.plants.ContactPlant` without walls) with the
    commanded input and the measured contact force, so the compensator learns only the deviation of the real
    plant from its nominal model (friction, parameter error): on the manifold (2.34)-(2.36) hold.
    """

    def __init__(self, p: DisturbanceCompParams, nominal, dt_s: float):
        self.p = p
        self.nominal = ContactPlant(dataclasses.replace(nominal, coulomb=0.0, u_min=-math.inf, u_max=math.inf),
                                    dt_s)
        self.gain = p.lam * nominal.mass / (p.d_per_s * nominal.input_gain)  # lambda [D G B]^{-1}
        self.c, self.d = p.c_per_s, p.d_per_s
        self.a = lowpass_coeff(p.deriv_cutoff_rad_s, dt_s)
        self.dt = dt_s
        self.limit = p.limit
        self.P = _pack_model_following(self.gain, self.c, self.d, self.a, dt_s, self.limit, 1.0, 1.0, self.nominal)

    def new_state(self, x0: float = 0.0) -> DisturbanceCompState:
        return DisturbanceCompState(x0)

    def step(self, state: DisturbanceCompState, u_cmd_prev: float, x: float, f_env: float = 0.0) -> float:
        """``u_cmd_prev``: the command applied over the last step (before subtracting u_dis)."""
        return float(model_following_step(self.P, state.s, float(u_cmd_prev), float(x), -float(f_env)))


@dataclasses.dataclass(frozen=True)
class SMMRCParams(Params):
    """Sliding-mode model reference controller (3.51); the desired model is the nominal plant (A.2.11)."""

    c_per_s: float = param(3.0e4, unit="1/s", help="C_mr: sigma_mr = C e_p + e_v, e = x_plant - x_model",
                           min=0.0)
    d_per_s: float = param(3.0e3, unit="1/s", help="D_mr", min=0.0, min_exclusive=True)
    lam: float = param(1.0, unit="1", help="scale on [D_mr G_mr B]^{-1}", min=0.0, min_exclusive=True)
    deriv_cutoff_rad_s: float = param(3000.0, unit="rad/s", help="low-pass on the error derivative", min=0.0)
    use_contact_force: bool = param(True, help="drive the desired model with the measured contact force, so "
                                               "the SMMRC removes hysteresis and model error but not contact "
                                               "(false: (3.37) literally, contact is cancelled too)")
    limit_v: float = param(60.0, unit="V", help="|u_mr| bound", min=0.0)


class SMMRCState(_ModelFollowingState):
    """``u_mr, sigma, e, de, started`` and the desired ``model`` (a :class:`common.plants.PlantState`)."""

    __slots__ = ()
    u_mr = _field(MF_U)


class SMMRC:
    """``step(state, u_in_prev, x_measured, f_env_measured=0) -> u_mr``; the plant gets ``u_in + u_mr``."""

    def __init__(self, p: SMMRCParams, desired, dt_s: float):
        self.p = p
        self.model = ContactPlant(dataclasses.replace(desired, u_min=-math.inf, u_max=math.inf), dt_s)
        self.gain = p.lam * desired.mass / (p.d_per_s * desired.input_gain)
        self.c, self.d = p.c_per_s, p.d_per_s
        self.a = lowpass_coeff(p.deriv_cutoff_rad_s, dt_s)
        self.dt = dt_s
        self.limit = p.limit_v
        self.use_f = p.use_contact_force
        self.P = _pack_model_following(self.gain, self.c, self.d, self.a, dt_s, self.limit, float(self.use_f),
                                       -1.0, self.model)

    def new_state(self, x0: float = 0.0, s: np.ndarray | None = None) -> SMMRCState:
        return SMMRCState(x0, s)

    def step(self, state: SMMRCState, u_in_prev: float, x: float, f_env: float = 0.0) -> float:
        return float(smmrc_step(self.P, state.s, float(u_in_prev), float(x), float(f_env)))

    def model_position(self, state: SMMRCState) -> float:
        return state.model.x


def inverse_static_model(stiffness: float, input_gain: float, x_ref: float) -> float:
    """Open-loop input of Fig. 3.9: the desired model's static inverse, ``u_in = k x_ref / b_u``."""
    return stiffness * x_ref / input_gain


# ----------------------------------------------------------------------------------------------------------
# SMHC: cascaded hybrid force/position control (4.12, 4.3)
# ----------------------------------------------------------------------------------------------------------

MODE_POSITION, MODE_FORCE_POS, MODE_FORCE_NEG, MODE_HOLD = 0, 1, 2, 3
MODE_NAMES = {MODE_POSITION: "position", MODE_FORCE_POS: "force+", MODE_FORCE_NEG: "force-",
              MODE_HOLD: "hold"}


@dataclasses.dataclass(frozen=True)
class SMPEEParams(Params):
    """Sliding-mode position error estimator (4.12) and the error selection (4.3)."""

    d_per_s: float = param(2000.0, unit="1/s", help="D_f of the estimator's manifold (4.6)", min=0.0,
                           min_exclusive=True)
    stiffness_estimate: float = param(100.0, unit="N·m/rad or N/m",
                                      help="K_hat in [D_f G_f A_hat]^{-1}; must be much larger than the wall's "
                                           "stiffness (docs/thesis-interpretation.md)", min=0.0, min_exclusive=True)
    sigma_dot_cutoff_rad_s: float = param(300.0, unit="rad/s", help="low-pass on the force error derivative",
                                          min=0.0)
    margin_gain: float = param(0.2, unit="rad/(N·m) or m/N",
                               help="k_b: cap |e| <= k_b (F_lim - |F_hat|) on the side of each limit "
                                    "(0 = off); k_b K_e about 0.4 removes first-contact overshoot", min=0.0)
    margin_mode: str = param("always", help="always: e <= k_b (F_lim - F_hat) everywhere (it also caps the "
                                            "error in free space, where it removes the SMPC's damping); "
                                            "loaded: e <= k_b (F_lim - F_hat) F_lim / F_hat, the same near the "
                                            "limit but inactive while the side is unloaded",
                             choices=("always", "loaded"))


@dataclasses.dataclass(frozen=True)
class SMHCParams(Params):
    """Cascaded hybrid controller: SMPEE (4.12) + selection (4.3) + SMPC (3.19)."""

    position: SMPCParams = param(factory=SMPCParams, help="the SMPC that drives the plant")
    estimator: SMPEEParams = param(factory=SMPEEParams, help="the position error estimator")


#: SMHC P and S layouts: the estimator's constants, then the inner SMPC's P; the estimator's state, then the
#: inner SMPC's state
HC_INV, HC_D, HC_A, HC_DT, HC_KB, HC_LOADED = range(6)
HC_PC = 6
HC_P_SIZE = HC_PC + PC_P_SIZE
HC_E_POS, HC_E_NEG, HC_SIG_POS, HC_SIG_NEG, HC_DSIG_POS, HC_DSIG_NEG, HC_MODE, HC_E_SEL, HC_STARTED = range(9)
HC_S_PC = 9
HC_S_SIZE = HC_S_PC + PC_S_SIZE


class SMHCState:
    """The estimators' state and the selection (``mode``, ``e_sel``), and the inner SMPC's state ``pc``: views
    of the float64 array ``s`` (``HC_*``)."""

    __slots__ = ("s", "pc")

    def __init__(self, u0: float = 0.0, s: np.ndarray | None = None):
        self.s = _new(HC_S_SIZE, s)
        self.pc = SMPCState(u0, s=self.s[HC_S_PC:])

    e_pos, e_neg, sig_pos, sig_neg, dsig_pos, dsig_neg = (_field(i) for i in range(6))
    mode = _field(HC_MODE, int)
    e_sel = _field(HC_E_SEL)
    started = _field(HC_STARTED, bool)


@kernel
def smhc_step(p, s, e_p, f_hat, f_lim_pos, f_lim_neg, has_u_prev, u_prev, r_dot, has_v, v, n):
    """The cascade of chapter 4 (:class:`SMHC`): the estimators (4.12), the selection (4.3) made safe, the
    margin cap, then the SMPC (3.19) on the selected error; the mode is left in ``s[HC_MODE]``."""
    sp = f_lim_pos - f_hat
    sn = f_lim_neg - f_hat
    if s[HC_STARTED] == 0.0:
        s[HC_E_POS] = e_p
        s[HC_E_NEG] = e_p
        s[HC_SIG_POS], s[HC_SIG_NEG] = sp, sn
        s[HC_STARTED] = 1.0
    a, dt, d, inv = p[HC_A], p[HC_DT], p[HC_D], p[HC_INV]
    if n != 1:
        a, dt, inv = a ** float(n), dt * n, inv * n
    dsp = a * s[HC_DSIG_POS] + (1.0 - a) * (sp - s[HC_SIG_POS]) / dt
    dsn = a * s[HC_DSIG_NEG] + (1.0 - a) * (sn - s[HC_SIG_NEG]) / dt
    # (4.12) with '+': force on the environment grows with the position error. An estimator that was not in
    # charge last step starts from the actual error of this step (it follows e_p while not selected), so
    # a fast-growing error in free space is never mistaken for a force limit.
    mode_prev = int(s[HC_MODE])
    ep = (s[HC_E_POS] if mode_prev == MODE_FORCE_POS else e_p) + inv * (dsp + d * sp)         # (4.12)
    en = (s[HC_E_NEG] if mode_prev == MODE_FORCE_NEG else e_p) + inv * (dsn + d * sn)
    # Section 4.3 made safe: a signed clip of the actual error between the two estimates
    e = e_p
    mode = MODE_POSITION
    if e > ep:
        e, mode = ep, MODE_FORCE_POS
    elif e < en:
        e, mode = en, MODE_FORCE_NEG
    kb = p[HC_KB]
    if kb > 0.0:
        if p[HC_LOADED] != 0.0:
            cap_hi = kb * (f_lim_pos - f_hat) * (f_lim_pos / f_hat) if f_hat > 0.0 else math.inf
            cap_lo = kb * (f_lim_neg - f_hat) * (f_lim_neg / f_hat) if f_hat < 0.0 else -math.inf
        else:
            cap_hi = kb * (f_lim_pos - f_hat)
            cap_lo = kb * (f_lim_neg - f_hat)
        if e > cap_hi:
            e, mode = cap_hi, MODE_FORCE_POS
        elif e < cap_lo:
            e, mode = cap_lo, MODE_FORCE_NEG
    # bumpless transfer: an estimator that is not in charge follows the actual error
    if mode != MODE_FORCE_POS:
        ep = max(e_p, e)
    if mode != MODE_FORCE_NEG:
        en = min(e_p, e)
    s[HC_E_POS], s[HC_E_NEG] = ep, en
    s[HC_SIG_POS], s[HC_SIG_NEG], s[HC_DSIG_POS], s[HC_DSIG_NEG] = sp, sn, dsp, dsn
    s[HC_MODE] = mode
    s[HC_E_SEL] = e
    # the velocity cap (if any) acts in position mode only: in a force mode the SMPC tracks an estimated
    # error whose rate is not the reference's, and the reflex must be free to retreat as fast as the
    # environment pushes (a capped retreat lets the contact force rise)
    return smpc_step(p[HC_PC:], s[HC_S_PC:], e, has_u_prev, u_prev, r_dot, has_v, v, mode == MODE_POSITION, n)


class SMHC:
    """``step(state, e_p, f_hat, f_lim_pos, f_lim_neg, u_applied_prev=None) -> u``.

    ``e_p = x_ref - x_measured`` is the actual position error, ``f_hat`` the measured or observed force on the
    environment, ``f_lim_pos > 0 > f_lim_neg`` the force references/limits (Section 4.3 uses +-F_lim). The
    selected error and the mode (``MODE_*``) are left in the state. ``v_limit``, ``r_dot``, ``v``: the inner
    SMPC's velocity-capped manifold (see :class:`SMPC`; off by default), applied to the selected error.
    """

    def __init__(self, p: SMHCParams, mass: float, input_gain: float, dt_s: float, u_min: float, u_max: float,
                 v_limit: float = math.inf):
        self.pc = SMPC(p.position, mass, input_gain, dt_s, u_min, u_max, v_limit)
        est = p.estimator
        self.inv = 1.0 / (est.d_per_s * est.stiffness_estimate)  # [D_f G_f A_hat]^{-1}, position part
        self.d = est.d_per_s
        self.a = lowpass_coeff(est.sigma_dot_cutoff_rad_s, dt_s)
        self.dt = dt_s
        self.kb = est.margin_gain
        self.loaded_only = est.margin_mode == "loaded"
        self.P = np.concatenate([[self.inv, self.d, self.a, dt_s, self.kb, float(self.loaded_only)], self.pc.P])

    def new_state(self, u0: float = 0.0, s: np.ndarray | None = None) -> SMHCState:
        return SMHCState(u0, s)

    def step(self, st: SMHCState, e_p: float, f_hat: float, f_lim_pos: float, f_lim_neg: float,
             u_applied_prev: float | None = None, r_dot: float = 0.0, v: float | None = None,
             n: int = 1) -> float:
        """``n``: ticks since the last step (see :meth:`SMPC.step`): the force errors' derivatives and the
        estimators' integration (4.12) use the real elapsed time; 1 is the cascade bit for bit."""
        return float(smhc_step(self.P, st.s, float(e_p), float(f_hat), float(f_lim_pos), float(f_lim_neg),
                               u_applied_prev is not None, 0.0 if u_applied_prev is None else float(u_applied_prev),
                               float(r_dot), v is not None, 0.0 if v is None else float(v), int(n)))
