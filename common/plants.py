"""Plant models: the Maxon RE-40 DC motor (A.1.1, Table A.1) and the PEA stack actuator (A.2.11, Table A.2).

Both are one-degree-of-freedom mechanical systems

    M x'' + c x' + k x = b_u u_eff + f_dev + f_hand + f_wall                              (A.1.1), (A.2.11)

with ``x`` the angle (rad) or tip position (m), ``u_eff`` the effective input (motor current in A; piezo
voltage in V after the hysteresis, see :mod:`common.hysteresis`), ``f_dev`` any other force held over the
step, and two spring-damper couplings that are part of the linear dynamics so that they are stepped exactly:

* the operator's hand, ``f_hand = K_h (x_h - x) + b_h (v_h - v)``, pulling toward the hand's intended
  position ``x_h`` (only on a master; ``K_h = b_h = 0`` elsewhere);
* up to two unilateral walls (eqs. 3.4-3.6), one on each side. A wall at ``x_w`` on side ``s`` (+1: blocks
  motion toward +x, -1: toward -x) is in contact while the penetration ``s (x - x_w)`` is positive. The force
  **on the environment** is then ``F_env = K_e (x - x_w) + b_e (v - v_w)`` (eq. 3.4, the sign convention of
  the whole code base: what the PEA's load cell reads) and the device feels ``-F_env``.

Discretisation: exact zero-order hold through the matrix exponential (scipy) of an augmented linear system
whose extra states are the held inputs (``u_eff``, ``f_dev``, zero derivative) and the anchors (hand and
walls), which move at their held velocities during the step (first-order hold on anchor positions). One
transition matrix is computed per contact mode (free, + wall, - wall, both). A step during which the contact
state changes is split at the crossing instant, found by Newton iteration on the exact solution, so that a
contact never starts or ends with stored spring energy (no energy gain at the switch).

Optional Coulomb friction (the RE-40, off by default) enters as a force held over the step that opposes the
velocity at the start of the step, and sticks (velocity held at zero) while the other forces stay below it.

Decaying states are flushed to zero below 1e-280 in magnitude so no subnormal floats slow the loop.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.linalg import expm

from common.params import ConfigError, Params, param

# indices of the augmented state z
_X, _V, _U, _F, _XH, _VH, _XW1, _VW1, _XW2, _VW2 = range(10)
_NZ = 10
_FLUSH = 1e-280


@dataclasses.dataclass(frozen=True)
class DCMotorParams(Params):
    """Brushed DC motor, eq. (A.1.1) ``J q'' + K_m q' = K_t i + tau_ext``; defaults are the RE-40, Table A.1."""

    inertia_kgm2: float = param(1.351e-5, unit="kg·m²", help="rotor inertia J (Table A.1: 135.1 g·cm²)",
                                min=0.0, min_exclusive=True)
    viscous_nms_per_rad: float = param(2.578e-6, unit="N·m·s/rad",
                                       help="viscous friction K_m (Table A.1: 2.7e-4 mN·m/rpm)", min=0.0)
    torque_constant_nm_per_a: float = param(0.01645, unit="N·m/A", help="torque constant K_t (Table A.1)",
                                            min=0.0, min_exclusive=True)
    current_limit_a: float = param(10.0, unit="A", help="amplifier current limit (ADS 50/10: 10 A)",
                                   min=0.0, min_exclusive=True)
    coulomb_friction_nm: float = param(0.0, unit="N·m", help="Coulomb friction torque (0 = off)", min=0.0)


RE40 = DCMotorParams()


@dataclasses.dataclass(frozen=True)
class PEAParams(Params):
    """Piezo stack actuator, eq. (A.2.11) ``m p'' + c p' + k p = T_em u_p - F_ext``; defaults from Table A.2."""

    mass_kg: float = param(9.24e-4, unit="kg", help="moving mass m_p (Table A.2)", min=0.0, min_exclusive=True)
    damping_ns_per_m: float = param(685.0, unit="N·s/m", help="damping c_p (Table A.2)", min=0.0)
    stiffness_n_per_m: float = param(8.0e6, unit="N/m",
                                     help="stiffness k_p (Table A.2's 'dynamical friction coefficient')",
                                     min=0.0, min_exclusive=True)
    force_constant_n_per_v: float = param(3.9, unit="N/V", help="electromechanical force constant T_em",
                                          min=0.0, min_exclusive=True)
    voltage_min_v: float = param(-20.0, unit="V", help="amplifier output minimum (LE 150/020: -20 V)")
    voltage_max_v: float = param(150.0, unit="V", help="amplifier output maximum (LE 150/020: 150 V)")
    hysteresis: bool = param(True, help="Bouc-Wen voltage hysteresis on (A.2.5-A.2.6 read as u_in = u_h + u_p)")
    hyst_alpha: float = param(0.36, unit="1", help="Bouc-Wen alpha (dh = alpha du - beta |du| h - gamma du |h|)",
                              min=0.0)
    hyst_beta: float = param(0.016, unit="1/V", help="Bouc-Wen beta", min=0.0)
    hyst_gamma: float = param(0.0, unit="1/V", help="Bouc-Wen gamma (|gamma| <= beta keeps it dissipative)")

    def check(self) -> None:
        if not self.voltage_min_v < self.voltage_max_v:
            raise ConfigError(f"PEAParams: voltage_min_v ({self.voltage_min_v}) must be below "
                              f"voltage_max_v ({self.voltage_max_v})")
        if abs(self.hyst_gamma) > self.hyst_beta:
            raise ConfigError("PEAParams.hyst_gamma: |gamma| must not exceed beta (the loop would gain energy)")


PEA = PEAParams()


@dataclasses.dataclass(frozen=True)
class WallSpec(Params):
    """One unilateral spring-damper wall (eq. 3.4). The wall's position comes in as an input each step."""

    side: int = param(1, unit="1", help="+1: blocks motion toward +x; -1: toward -x", min=-1, max=1)
    stiffness: float = param(2.0, unit="N·m/rad or N/m", help="wall stiffness K_e", min=0.0)
    damping: float = param(0.0, unit="N·m·s/rad or N·s/m", help="wall damping b_e", min=0.0)

    def check(self) -> None:
        if self.side not in (-1, 1):
            raise ConfigError(f"WallSpec.side: must be +1 or -1, got {self.side}")


@dataclasses.dataclass(frozen=True)
class Mechanics:
    """Linear 1-DOF mechanics in the form used by :class:`ContactPlant` (built from plant parameters)."""

    mass: float
    damping: float
    stiffness: float
    input_gain: float
    u_min: float
    u_max: float
    coulomb: float = 0.0


def dc_motor_mechanics(p: DCMotorParams) -> Mechanics:
    return Mechanics(p.inertia_kgm2, p.viscous_nms_per_rad, 0.0, p.torque_constant_nm_per_a,
                     -p.current_limit_a, p.current_limit_a, p.coulomb_friction_nm)


def pea_mechanics(p: PEAParams) -> Mechanics:
    return Mechanics(p.mass_kg, p.damping_ns_per_m, p.stiffness_n_per_m, p.force_constant_n_per_v,
                     p.voltage_min_v, p.voltage_max_v, 0.0)


def augmented_matrix(mech: Mechanics, hand_k: float, hand_b: float, walls: tuple[WallSpec, ...],
                     contact: tuple[bool, ...]) -> np.ndarray:
    """Continuous-time matrix A of the augmented state z = [x, v, u, f, x_h, v_h, x_w1, v_w1, x_w2, v_w2]."""
    a = np.zeros((_NZ, _NZ))
    m = mech.mass
    a[_X, _V] = 1.0
    a[_V, _X] = -(mech.stiffness + hand_k) / m
    a[_V, _V] = -(mech.damping + hand_b) / m
    a[_V, _U] = mech.input_gain / m
    a[_V, _F] = 1.0 / m
    a[_V, _XH] = hand_k / m
    a[_V, _VH] = hand_b / m
    a[_XH, _VH] = 1.0
    for i, (w, c) in enumerate(zip(walls, contact)):
        xi, vi = (_XW1, _VW1) if i == 0 else (_XW2, _VW2)
        a[xi, vi] = 1.0
        if c:
            a[_V, _X] -= w.stiffness / m
            a[_V, _V] -= w.damping / m
            a[_V, xi] += w.stiffness / m
            a[_V, vi] += w.damping / m
    return a


class PlantState:
    """Mutable plant state: position ``x``, velocity ``v`` and which walls are in contact."""

    __slots__ = ("x", "v", "contact", "h", "u_prev_in", "switches")

    def __init__(self, x: float = 0.0, v: float = 0.0, h: float = 0.0):
        self.x = float(x)
        self.v = float(v)
        self.contact = (False, False)
        self.h = float(h)            # hysteresis voltage (PEA only)
        self.u_prev_in = 0.0         # last applied input voltage/current (for the hysteresis jump)
        self.switches = 0            # number of contact switches so far


class ContactPlant:
    """Exact-ZOH stepping of :class:`Mechanics` with a hand coupling and up to two walls.

    ``step(state, u, f_dev, x_h, v_h, x_w1, v_w1, x_w2, v_w2)`` advances ``state`` by ``dt_s`` in place and
    returns the input actually applied (after the limit). Wall positions of absent walls are ignored.
    """

    def __init__(self, mech: Mechanics, dt_s: float, hand_k: float = 0.0, hand_b: float = 0.0,
                 walls: tuple[WallSpec, ...] = ()):
        if not (dt_s > 0 and math.isfinite(dt_s)):
            raise ConfigError(f"dt_s: must be a positive finite time step, got {dt_s!r}")
        if len(walls) > 2:
            raise ConfigError("at most two walls (one per side) are supported")
        if len(walls) == 2 and walls[0].side == walls[1].side:
            raise ConfigError("two walls must be on opposite sides")
        if hand_k < 0 or hand_b < 0 or not (math.isfinite(hand_k) and math.isfinite(hand_b)):
            raise ConfigError("hand stiffness and damping must be finite and >= 0")
        self.mech = mech
        self.dt = float(dt_s)
        self.hand_k = float(hand_k)
        self.hand_b = float(hand_b)
        self.walls = tuple(walls)
        self._sides = tuple(w.side for w in self.walls) + (0,) * (2 - len(self.walls))
        self._mats: dict[tuple[bool, bool], np.ndarray] = {}
        self._rows: dict[tuple[bool, bool], tuple] = {}
        for c1 in (False, True):
            for c2 in (False, True):
                if (c2 and len(self.walls) < 2) or (c1 and len(self.walls) < 1):
                    continue
                key = (c1, c2)
                a = augmented_matrix(mech, self.hand_k, self.hand_b, self.walls, key[:len(self.walls)])
                self._mats[key] = a
                phi = expm(a * self.dt)
                self._rows[key] = (tuple(float(c) for c in phi[_X]), tuple(float(c) for c in phi[_V]))

    # -- helpers -----------------------------------------------------------------------------------------
    def _penetrations(self, x: float, xw1: float, xw2: float) -> tuple[float, float]:
        s1, s2 = self._sides
        return (s1 * (x - xw1) if s1 else -1.0, s2 * (x - xw2) if s2 else -1.0)

    def contact_force(self, state: PlantState, xw1: float = 0.0, vw1: float = 0.0, xw2: float = 0.0,
                      vw2: float = 0.0) -> float:
        """Force on the environment (eq. 3.4 sign) of the walls the state penetrates (penetration > 0)."""
        f = 0.0
        x, v = state.x, state.v
        for w, xw, vw in zip(self.walls, (xw1, xw2), (vw1, vw2)):
            if w.side * (x - xw) > 0.0:
                f += w.stiffness * (x - xw) + w.damping * (v - vw)
        return f

    def _advance(self, key, z: np.ndarray, tau: float) -> np.ndarray:
        return expm(self._mats[key] * tau) @ z

    def step(self, state: PlantState, u: float, f_dev: float = 0.0, x_h: float = 0.0, v_h: float = 0.0,
             xw1: float = 0.0, vw1: float = 0.0, xw2: float = 0.0, vw2: float = 0.0) -> float:
        mech = self.mech
        if u > mech.u_max:
            u = mech.u_max
        elif u < mech.u_min:
            u = mech.u_min
        x, v = state.x, state.v
        if mech.coulomb > 0.0:
            f_fric = self._friction(state, u, f_dev, x_h, v_h, xw1, vw1, xw2, vw2)
            if f_fric is None:  # stuck: static friction balances every other force
                state.u_prev_in = u
                return u
            f_dev = f_dev + f_fric
        key = state.contact
        # contact state at the start of the step (penetration > 0 means in contact)
        p1, p2 = self._penetrations(x, xw1, xw2)
        start_key = (p1 > 0.0, p2 > 0.0)
        if start_key != key:
            key = start_key
            state.switches += 1
        r0, r1 = self._rows[key]
        xn = (r0[0] * x + r0[1] * v + r0[2] * u + r0[3] * f_dev + r0[4] * x_h + r0[5] * v_h
              + r0[6] * xw1 + r0[7] * vw1 + r0[8] * xw2 + r0[9] * vw2)
        vn = (r1[0] * x + r1[1] * v + r1[2] * u + r1[3] * f_dev + r1[4] * x_h + r1[5] * v_h
              + r1[6] * xw1 + r1[7] * vw1 + r1[8] * xw2 + r1[9] * vw2)
        dt = self.dt
        q1, q2 = self._penetrations(xn, xw1 + vw1 * dt, xw2 + vw2 * dt)
        end_key = (q1 > 0.0, q2 > 0.0)
        if end_key != key and self.walls:
            xn, vn, key = self._split_step(key, x, v, u, f_dev, x_h, v_h, xw1, vw1, xw2, vw2)
            state.switches += 1
        if mech.coulomb > 0.0 and v != 0.0 and (vn > 0.0) != (v > 0.0):
            vn = 0.0  # friction stops the motion within the step; it does not reverse it
        if -_FLUSH < xn < _FLUSH:
            xn = 0.0
        if -_FLUSH < vn < _FLUSH:
            vn = 0.0
        state.x, state.v, state.contact = xn, vn, key
        state.u_prev_in = u
        return u

    def _split_step(self, key, x, v, u, f_dev, x_h, v_h, xw1, vw1, xw2, vw2):
        """Integrate one step exactly across contact switches (Newton on the penetration's zero crossing)."""
        z = np.array([x, v, u, f_dev, x_h, v_h, xw1, vw1, xw2, vw2], dtype=float)
        remaining = self.dt
        for _ in range(4):  # at most a few switches in one step
            z_end = self._advance(key, z, remaining)
            pe = self._penetrations(z_end[_X], z_end[_XW1], z_end[_XW2])
            end_key = (pe[0] > 0.0, pe[1] > 0.0)
            if end_key == key:
                return float(z_end[_X]), float(z_end[_V]), key
            # the wall whose state changes first: locate its crossing time within (0, remaining]
            best_tau, best_i = remaining, None
            for i in range(len(self.walls)):
                if end_key[i] == key[i]:
                    continue
                tau = self._crossing_time(key, z, remaining, i)
                if tau < best_tau or best_i is None:
                    best_tau, best_i = tau, i
            z = self._advance(key, z, best_tau)
            k = list(key)
            k[best_i] = not k[best_i]
            key = (k[0], k[1])
            # place the state exactly on the wall surface so no spring energy is created or lost
            xi = _XW1 if best_i == 0 else _XW2
            z[_X] = z[xi]
            remaining -= best_tau
            if remaining <= 0.0:
                return float(z[_X]), float(z[_V]), key
        z_end = self._advance(key, z, remaining)
        return float(z_end[_X]), float(z_end[_V]), key

    def _crossing_time(self, key, z, horizon: float, i: int) -> float:
        """Time in (0, horizon] at which wall i's penetration crosses zero under mode ``key``."""
        s = self._sides[i]
        xi, vi = (_XW1, _VW1) if i == 0 else (_XW2, _VW2)
        a = self._mats[key]

        def pen(tau: float) -> tuple[float, float]:
            zt = expm(a * tau) @ z
            return s * (zt[_X] - zt[xi]), s * (zt[_V] - zt[vi])

        lo, hi = 0.0, horizon
        p_lo = s * (z[_X] - z[xi])
        tau = horizon * 0.5
        p_hi, _ = pen(hi)
        if p_hi - p_lo != 0.0:
            tau = min(max(horizon * p_lo / (p_lo - p_hi), 0.0), horizon)
        for _ in range(30):
            p, dp = pen(tau)
            if abs(p) <= 1e-15 * (abs(z[_X]) + 1e-12):
                break
            if (p > 0.0) == (p_lo > 0.0):
                lo = tau
            else:
                hi = tau
            t_new = tau - p / dp if dp != 0.0 else 0.5 * (lo + hi)
            if not (lo < t_new < hi):
                t_new = 0.5 * (lo + hi)
            if abs(t_new - tau) <= 1e-16 * horizon:
                tau = t_new
                break
            tau = t_new
        return tau

    def _friction(self, state, u, f_dev, x_h, v_h, xw1, vw1, xw2, vw2) -> float | None:
        """Coulomb friction force held over the step; None when the device sticks (Karnopp-style)."""
        fc = self.mech.coulomb
        if state.v != 0.0:
            return -fc if state.v > 0.0 else fc
        mech = self.mech
        f_other = (mech.input_gain * u + f_dev + self.hand_k * (x_h - state.x) + self.hand_b * v_h
                   - mech.stiffness * state.x - self.contact_force(state, xw1, vw1, xw2, vw2))
        if abs(f_other) <= fc:
            return None
        return -fc if f_other > 0.0 else fc


def dc_motor(p: DCMotorParams, dt_s: float, hand_k: float = 0.0, hand_b: float = 0.0,
             walls: tuple[WallSpec, ...] = ()) -> ContactPlant:
    """An RE-40 (or other DC motor) plant with optional operator hand and walls."""
    return ContactPlant(dc_motor_mechanics(p), dt_s, hand_k, hand_b, walls)


class PEAPlant:
    """The PEA: voltage limit -> Bouc-Wen hysteresis (u_p = u_in - h) -> exact-ZOH mechanics (A.2.11)."""

    def __init__(self, p: PEAParams, dt_s: float, walls: tuple[WallSpec, ...] = (), hand_k: float = 0.0,
                 hand_b: float = 0.0):
        from common.hysteresis import BoucWen  # local import keeps the module graph flat
        self.params = p
        self.mech = pea_mechanics(p)
        unclipped = dataclasses.replace(self.mech, u_min=-math.inf, u_max=math.inf)
        self.inner = ContactPlant(unclipped, dt_s, hand_k, hand_b, walls)
        self.hyst = BoucWen(p.hyst_alpha, p.hyst_beta, p.hyst_gamma) if p.hysteresis else None
        self.dt = self.inner.dt
        self.walls = self.inner.walls

    def step(self, state: PlantState, u_in: float, f_dev: float = 0.0, x_h: float = 0.0, v_h: float = 0.0,
             xw1: float = 0.0, vw1: float = 0.0, xw2: float = 0.0, vw2: float = 0.0) -> float:
        mech = self.mech
        if u_in > mech.u_max:
            u_in = mech.u_max
        elif u_in < mech.u_min:
            u_in = mech.u_min
        if self.hyst is not None:
            state.h = self.hyst.advance(state.h, u_in - state.u_prev_in)
        # the limit applies to u_in (above); the inner mechanics see u_p = u_in - h unclipped
        self.inner.step(state, u_in - state.h, f_dev, x_h, v_h, xw1, vw1, xw2, vw2)
        state.u_prev_in = u_in
        return u_in

    def contact_force(self, state: PlantState, xw1: float = 0.0, vw1: float = 0.0, xw2: float = 0.0,
                      vw2: float = 0.0) -> float:
        return self.inner.contact_force(state, xw1, vw1, xw2, vw2)
