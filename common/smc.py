"""The discrete-time sliding-mode family: ``u_k = u_{k-1} +- [G B]^{-1} (sigma_dot + D sigma)``.

Every law here is a small class whose constructor turns validated parameters into constants and whose
``step(state, ...)`` is a pure update of an explicit ``__slots__`` state: no clock, I/O or global. Each keeps
``u_{k-1}`` equal to the input actually applied (its output is clipped to the actuator's range before it is
stored; a caller that clips further passes the applied value back with ``u_applied_prev``), so saturation never
winds the law up (anti-windup) and a switch of what drives a law never makes its next step jump.

Implemented (thesis equation numbers):

* :class:`SMPC` position control (3.19), ``sigma = C e + e_dot`` (3.8)-(3.9) with ``e = x_ref - x`` (3.7),
  ``u_k = u_{k-1} + lambda [G_x B]^{-1} (sigma_dot + D sigma)``. ``K_x`` cancels between sigma and
  ``[G_x B]^{-1}`` and is not a parameter (THESIS-NOTES); ``lambda`` scales ``[G_x B]^{-1} = M / b_u``.
  ``sigma_dot`` is the backward difference, as in the workable reading of (2.20)-(2.21); the error derivative
  is low-pass filtered (first order, ``deriv_cutoff_rad_s``) because differencing encoder counts spikes.
  Optionally (beyond the thesis, off by default) a velocity-capped manifold bounds the device's speed.
* :func:`slope` the adaptive manifold slope (3.54): ``none``, ``first`` ``D0 + D1/(1+D2|e|)``, ``second``
  ``D0 - D1/(1+D2|e|)`` (Fig. 3.18a) and ``second_unbounded`` ``D0 + D1|e|`` (Fig. 3.18b).
* :class:`SMFC` force control (3.32), ``sigma_f = F_ref - F`` (3.20)-(3.21) with ``F`` the force on the
  environment. ``[G_f A_ext B]^{-1} = M / (b_ext b_u)`` contains only the environment's damping, which is
  unknown and singular for a pure spring (THESIS-NOTES); ``damping_estimate`` acts as the gain.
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

from common.params import ConfigError, Params, param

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


def slope(p: SlopeParams, e_abs: float) -> float:
    """D for error magnitude ``e_abs`` (eq. 3.54)."""
    k = p.kind
    if k == "none":
        return p.d0_per_s
    if k == "first":
        return p.d0_per_s + p.d1 / (1.0 + p.d2 * e_abs)
    if k == "second":
        return p.d0_per_s - p.d1 / (1.0 + p.d2 * e_abs)
    return p.d0_per_s + p.d1 * e_abs


def lowpass_coeff(cutoff_rad_s: float, dt_s: float) -> float:
    """Pole of the exact discretisation of a first-order low-pass ``w/(s+w)`` (0 = no filtering)."""
    if cutoff_rad_s <= 0.0:
        return 0.0
    return math.exp(-cutoff_rad_s * dt_s)


# ----------------------------------------------------------------------------------------------------------
# SMPC (3.19)
# ----------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SMPCParams(Params):
    """Sliding-mode position controller (3.19)."""

    c_per_s: float = param(60.0, unit="1/s", help="C_x: manifold sigma = C e + e_dot (3.9)", min=0.0)
    slope: SlopeParams = param(factory=SlopeParams, help="D_x, constant or adaptive (3.54)")
    lam: float = param(0.05, unit="1", help="lambda: scale on [G_x B]^{-1} (THESIS-NOTES)", min=0.0,
                       min_exclusive=True)
    deriv_cutoff_rad_s: float = param(1500.0, unit="rad/s",
                                      help="low-pass on the error derivative (0 = raw backward difference)",
                                      min=0.0)


class SMPCState:
    __slots__ = ("u", "sigma", "e", "de", "started", "capped")

    def __init__(self, u0: float = 0.0):
        self.u = u0
        self.sigma = 0.0
        self.e = 0.0
        self.de = 0.0
        self.started = False
        self.capped = 0          # with a velocity limit: +1 / -1 while it bounds sigma, else 0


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

    __slots__ = ("p", "gain", "c", "a", "dt", "u_min", "u_max", "slope_p", "const_d", "v_limit")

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

    def reset(self, state: SMPCState, e: float, u: float) -> None:
        """Bumpless (re)start: take ``e`` as the current error and ``u`` as the applied input."""
        state.u = u
        state.e = e
        state.de = 0.0
        state.sigma = self.c * e
        state.started = True

    def step(self, state: SMPCState, e: float, u_applied_prev: float | None = None, r_dot: float = 0.0,
             v: float | None = None, cap: bool = True, n: int = 1) -> float:
        """``n``: ticks since this law's last step (1 normally; more after the loop missed ticks): the error's
        derivative is taken over the real time elapsed and its low-pass advances by ``n`` ticks, and the
        reaching term ``D sigma`` integrates over that time, so a late step sees no derivative spike.
        ``n = 1`` is the thesis law bit for bit."""
        first = not state.started
        if first:
            self.reset(state, e, state.u if u_applied_prev is None else u_applied_prev)
        raw = (e - state.e) / (self.dt * n)
        a = self.a if n == 1 else self.a ** n
        de = a * state.de + (1.0 - a) * raw
        sigma = self.c * e + de
        vl = self.v_limit
        if vl != math.inf and cap:
            v_dev = r_dot - de if v is None else v
            if sigma > vl - v_dev:
                sigma, state.capped = vl - v_dev, 1
            elif sigma < -vl - v_dev:
                sigma, state.capped = -vl - v_dev, -1
            else:
                state.capped = 0
            if first:
                state.sigma = sigma     # bumpless start on the capped manifold
        elif vl != math.inf:
            state.capped = 0
        d = self.const_d if self.const_d is not None else slope(self.slope_p, abs(e))
        u_prev = state.u if u_applied_prev is None else u_applied_prev
        u = u_prev + self.gain * ((sigma - state.sigma) / self.dt + n * d * sigma)
        if u > self.u_max:
            u = self.u_max
        elif u < self.u_min:
            u = self.u_min
        state.u, state.e, state.de, state.sigma = u, e, de, sigma
        return u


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


class SMFCState:
    __slots__ = ("u", "sigma", "dsig", "started")

    def __init__(self, u0: float = 0.0):
        self.u = u0
        self.sigma = 0.0
        self.dsig = 0.0
        self.started = False


class SMFC:
    """``step(state, f_ref, f_measured, u_applied_prev=None) -> u``; forces are on the environment."""

    __slots__ = ("gain", "d", "a", "dt", "u_min", "u_max")

    def __init__(self, p: SMFCParams, mass: float, input_gain: float, dt_s: float, u_min: float, u_max: float):
        if not (mass > 0 and input_gain > 0 and dt_s > 0 and u_min < u_max):
            raise ConfigError("SMFC: mass, input gain and dt must be > 0 and u_min < u_max")
        self.gain = p.lam * mass / (p.damping_estimate * input_gain)
        self.d = p.d_per_s
        self.a = lowpass_coeff(p.sigma_dot_cutoff_rad_s, dt_s)
        self.dt = dt_s
        self.u_min, self.u_max = u_min, u_max

    def step(self, state: SMFCState, f_ref: float, f: float, u_applied_prev: float | None = None,
             n: int = 1) -> float:
        """``n``: ticks since the last step (see :meth:`SMPC.step`); 1 is (3.32) bit for bit."""
        sigma = f_ref - f
        if not state.started:
            state.sigma = sigma
            state.started = True
        a = self.a if n == 1 else self.a ** n
        dsig = a * state.dsig + (1.0 - a) * (sigma - state.sigma) / (self.dt * n)
        u_prev = state.u if u_applied_prev is None else u_applied_prev
        u = u_prev + self.gain * (n * dsig + n * self.d * sigma)
        if u > self.u_max:
            u = self.u_max
        elif u < self.u_min:
            u = self.u_min
        state.u, state.sigma, state.dsig = u, sigma, dsig
        return u


# ----------------------------------------------------------------------------------------------------------
# Disturbance compensation (2.33)
# ----------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DisturbanceCompParams(Params):
    """Sliding-mode disturbance compensator (2.33) with sigma_dis = e_dot + C e, e = p - p_nominal."""

    c_per_s: float = param(200.0, unit="1/s", help="C_dis", min=0.0)
    d_per_s: float = param(200.0, unit="1/s", help="D_dis", min=0.0, min_exclusive=True)
    lam: float = param(0.05, unit="1", help="scale on [D_dis G_dis B]^{-1}, B = K_fn / M", min=0.0,
                       min_exclusive=True)
    deriv_cutoff_rad_s: float = param(1500.0, unit="rad/s", help="low-pass on the error derivative", min=0.0)
    limit: float = param(1.0, unit="A or V", help="|u_dis| bound (a fraction of the actuator range)", min=0.0)


class DisturbanceCompState:
    __slots__ = ("u_dis", "sigma", "e", "de", "model", "started")

    def __init__(self):
        self.u_dis = 0.0
        self.sigma = 0.0
        self.e = 0.0
        self.de = 0.0
        self.model = None
        self.started = False


class SMDisturbanceCompensator:
    """``step(state, u_cmd, x_measured, f_env_measured=0) -> u_dis``; apply ``u_cmd - u_dis`` to the plant.

    The nominal model (2.23) is stepped exactly (:class:`common.plants.ContactPlant` without walls) with the
    commanded input and the measured contact force, so the compensator learns only the deviation of the real
    plant from its nominal model (friction, parameter error): on the manifold (2.34)-(2.36) hold.
    """

    def __init__(self, p: DisturbanceCompParams, nominal, dt_s: float):
        from common.plants import ContactPlant, PlantState  # nominal Mechanics -> exact nominal model
        self.p = p
        self.nominal = ContactPlant(dataclasses.replace(nominal, coulomb=0.0, u_min=-math.inf, u_max=math.inf),
                                    dt_s)
        self._state_cls = PlantState
        self.gain = p.lam * nominal.mass / (p.d_per_s * nominal.input_gain)  # lambda [D G B]^{-1}
        self.c, self.d = p.c_per_s, p.d_per_s
        self.a = lowpass_coeff(p.deriv_cutoff_rad_s, dt_s)
        self.dt = dt_s
        self.limit = p.limit

    def new_state(self, x0: float = 0.0) -> DisturbanceCompState:
        s = DisturbanceCompState()
        s.model = self._state_cls(x0, 0.0)
        return s

    def step(self, state: DisturbanceCompState, u_cmd_prev: float, x: float, f_env: float = 0.0) -> float:
        """``u_cmd_prev``: the command applied over the last step (before subtracting u_dis)."""
        # advance the nominal model over the step that just ended
        self.nominal.step(state.model, u_cmd_prev, -f_env)
        e = x - state.model.x
        if not state.started:
            state.e = e
            state.started = True
        a = self.a
        de = a * state.de + (1.0 - a) * (e - state.e) / self.dt
        sigma = de + self.c * e
        u = state.u_dis + self.gain * ((sigma - state.sigma) / self.dt + self.d * sigma)
        lim = self.limit
        if u > lim:
            u = lim
        elif u < -lim:
            u = -lim
        state.u_dis, state.e, state.de, state.sigma = u, e, de, sigma
        return u


# ----------------------------------------------------------------------------------------------------------
# SMMRC (3.51)
# ----------------------------------------------------------------------------------------------------------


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


class SMMRCState:
    __slots__ = ("u_mr", "sigma", "e", "de", "model", "started")

    def __init__(self):
        self.u_mr = 0.0
        self.sigma = 0.0
        self.e = 0.0
        self.de = 0.0
        self.model = None
        self.started = False


class SMMRC:
    """``step(state, u_in_prev, x_measured, f_env_measured=0) -> u_mr``; the plant gets ``u_in + u_mr``."""

    def __init__(self, p: SMMRCParams, desired, dt_s: float):
        from common.plants import ContactPlant, PlantState
        self.p = p
        self.model = ContactPlant(dataclasses.replace(desired, u_min=-math.inf, u_max=math.inf), dt_s)
        self._state_cls = PlantState
        self.gain = p.lam * desired.mass / (p.d_per_s * desired.input_gain)
        self.c, self.d = p.c_per_s, p.d_per_s
        self.a = lowpass_coeff(p.deriv_cutoff_rad_s, dt_s)
        self.dt = dt_s
        self.limit = p.limit_v
        self.use_f = p.use_contact_force

    def new_state(self, x0: float = 0.0) -> SMMRCState:
        s = SMMRCState()
        s.model = self._state_cls(x0, 0.0)
        return s

    def step(self, state: SMMRCState, u_in_prev: float, x: float, f_env: float = 0.0) -> float:
        self.model.step(state.model, u_in_prev, -f_env if self.use_f else 0.0)
        e = x - state.model.x
        if not state.started:
            state.e = e
            state.started = True
        a = self.a
        de = a * state.de + (1.0 - a) * (e - state.e) / self.dt
        sigma = self.c * e + de
        u = state.u_mr - self.gain * ((sigma - state.sigma) / self.dt + self.d * sigma)
        lim = self.limit
        if u > lim:
            u = lim
        elif u < -lim:
            u = -lim
        state.u_mr, state.e, state.de, state.sigma = u, e, de, sigma
        return u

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
                                           "stiffness (THESIS-NOTES)", min=0.0, min_exclusive=True)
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


class SMHCState:
    __slots__ = ("pc", "e_pos", "e_neg", "sig_pos", "sig_neg", "dsig_pos", "dsig_neg", "mode", "e_sel",
                 "started")

    def __init__(self, u0: float = 0.0):
        self.pc = SMPCState(u0)
        self.e_pos = 0.0
        self.e_neg = 0.0
        self.sig_pos = 0.0
        self.sig_neg = 0.0
        self.dsig_pos = 0.0
        self.dsig_neg = 0.0
        self.mode = MODE_POSITION
        self.e_sel = 0.0
        self.started = False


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

    def new_state(self, u0: float = 0.0) -> SMHCState:
        return SMHCState(u0)

    def step(self, st: SMHCState, e_p: float, f_hat: float, f_lim_pos: float, f_lim_neg: float,
             u_applied_prev: float | None = None, r_dot: float = 0.0, v: float | None = None,
             n: int = 1) -> float:
        """``n``: ticks since the last step (see :meth:`SMPC.step`): the force errors' derivatives and the
        estimators' integration (4.12) use the real elapsed time; 1 is the cascade bit for bit."""
        sp = f_lim_pos - f_hat
        sn = f_lim_neg - f_hat
        if not st.started:
            st.e_pos = st.e_neg = e_p
            st.sig_pos, st.sig_neg = sp, sn
            st.started = True
        a, dt, d, inv = self.a, self.dt, self.d, self.inv
        if n != 1:
            a, dt, inv = a ** n, dt * n, inv * n
        dsp = a * st.dsig_pos + (1.0 - a) * (sp - st.sig_pos) / dt
        dsn = a * st.dsig_neg + (1.0 - a) * (sn - st.sig_neg) / dt
        # (4.12) with '+': force on the environment grows with the position error. An estimator that was not in
        # charge last step starts from the actual error of this step (it follows e_p while not selected), so
        # a fast-growing error in free space is never mistaken for a force limit.
        ep = (st.e_pos if st.mode == MODE_FORCE_POS else e_p) + inv * (dsp + d * sp)
        en = (st.e_neg if st.mode == MODE_FORCE_NEG else e_p) + inv * (dsn + d * sn)
        # Section 4.3 made safe: a signed clip of the actual error between the two estimates
        e = e_p
        mode = MODE_POSITION
        if e > ep:
            e, mode = ep, MODE_FORCE_POS
        elif e < en:
            e, mode = en, MODE_FORCE_NEG
        kb = self.kb
        if kb > 0.0:
            if self.loaded_only:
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
        st.e_pos, st.e_neg = ep, en
        st.sig_pos, st.sig_neg, st.dsig_pos, st.dsig_neg = sp, sn, dsp, dsn
        st.mode = mode
        st.e_sel = e
        # the velocity cap (if any) acts in position mode only: in a force mode the SMPC tracks an estimated
        # error whose rate is not the reference's, and the reflex must be free to retreat as fast as the
        # environment pushes (a capped retreat lets the contact force rise)
        return self.pc.step(st.pc, e, u_applied_prev, r_dot, v, mode == MODE_POSITION, n)
