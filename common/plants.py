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

Discretisation: exact zero-order hold through the matrix exponential of an augmented linear system
whose extra states are the held inputs (``u_eff``, ``f_dev``, zero derivative) and the anchors (hand and
walls), which move at their held velocities during the step (first-order hold on anchor positions). One
transition matrix is computed per contact mode (free, + wall, - wall, both). A step during which the contact
state changes is split at the crossing instant, found by Newton iteration on the exact solution, so that a
contact never starts or ends with stored spring energy (no energy gain at the switch).

Optional Coulomb friction (the RE-40, off by default) enters as a force held over the step that opposes the
velocity at the start of the step, and sticks (velocity held at zero) while the other forces stay below it.

Decaying states are flushed to zero below 1e-280 in magnitude so no subnormal floats slow the loop.

Compiled (issue 10): :func:`plant_step` / :func:`pea_step` are ``common.jit.kernel`` functions of a packed
parameter array ``P`` (:func:`pack_contact` / :func:`pack_pea`: the per-mode exact-ZOH rows from scipy's expm,
computed once) and a state array ``S`` (:class:`PlantState` is a view of it). scipy's expm cannot run
compiled, so the split step's exp(A tau) at arbitrary tau is :func:`expm_small` (scaling and squaring with the
(13, 13) Pade approximant, explicit loops): on a tick that crosses a wall surface the result differs from the
scipy-based code it replaced by rounding only (<= 1e-15 relative measured on those ticks; the golden traces'
record of what that changes downstream is in the issue note).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.linalg import expm

from common.hysteresis import bouc_wen_advance
from common.jit import kernel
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


# ----------------------------------------------------------------------------------------------------------
# compiled form (issue 10): parameters packed once into a float64 array P, state in a float64 array S
# ----------------------------------------------------------------------------------------------------------

#: P layout of a :class:`ContactPlant` (``pack_contact``): limits, mechanics, walls, then per contact mode
#: ``mode = c1 + 2 c2`` the exact-ZOH rows (20 floats: row x then row v of exp(A dt)) and A itself (100 floats,
#: for the split step's exp(A tau) at arbitrary tau)
(P_UMIN, P_UMAX, P_COUL, P_GAIN, P_STIFF, P_HK, P_HB, P_NW, P_S1, P_S2, P_K1, P_B1, P_K2, P_B2, P_DT) = range(15)
P_ROWS = 16
P_MATS = P_ROWS + 4 * 20
P_SIZE = P_MATS + 4 * _NZ * _NZ
#: S layout of a :class:`PlantState`
S_X, S_V, S_C1, S_C2, S_H, S_UPREV, S_SW = range(7)
S_SIZE = 7
#: P layout of a :class:`PEAPlant` (``pack_pea``): its amplifier limits and Bouc-Wen, then the inner plant
PP_UMIN, PP_UMAX, PP_HYST, PP_ALPHA, PP_BETA, PP_GAMMA = range(6)
PP_INNER = 8
PP_SIZE = PP_INNER + P_SIZE

# Pade (13, 13) coefficients and the scaling threshold theta_13 (Higham 2005, the algorithm scipy's expm uses)
_PADE13 = (64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
           129060195264000.0, 10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0, 40840800.0,
           960960.0, 16380.0, 182.0, 1.0)
_THETA13 = 5.371920351148152


@kernel(allocates=True)
def _matmul(a, b):
    n = a.shape[0]
    c = np.zeros((n, n))
    for i in range(n):
        for k in range(n):
            aik = a[i, k]
            if aik != 0.0:
                for j in range(n):
                    c[i, j] += aik * b[k, j]
    return c


@kernel(allocates=True)
def expm_small(m):
    """exp(m) of a small dense matrix: scaling and squaring with the (13, 13) Pade approximant (Higham 2005).
    Written with explicit loops (no BLAS/LAPACK), so the compiled and the uncompiled run agree bit for bit;
    the split step below is its only user (scipy's expm cannot run in compiled code)."""
    n = m.shape[0]
    # balance first (Parlett-Reinsch, radix 2: exact scalings, exp(m) = D exp(D^-1 m D) D^-1): the PEA's
    # augmented matrix has entries from 1 to 1e10, and unbalanced its norm forces ~18 squarings that cost
    # 1e-8 of relative accuracy
    m = m.copy()
    dsc = np.ones(n)
    done = False
    while not done:
        done = True
        for i in range(n):
            c = 0.0
            r = 0.0
            for j in range(n):
                if j != i:
                    c += abs(m[j, i])
                    r += abs(m[i, j])
            if c == 0.0 or r == 0.0:
                continue
            g = r / 2.0
            f = 1.0
            tot = c + r
            while c < g:
                f *= 2.0
                c *= 4.0
            g = r * 2.0
            while c > g:
                f /= 2.0
                c /= 4.0
            if (c + r) / f < 0.95 * tot:
                done = False
                dsc[i] *= f
                for j in range(n):
                    m[i, j] /= f
                for j in range(n):
                    m[j, i] *= f
    norm = 0.0
    for j in range(n):
        col = 0.0
        for i in range(n):
            col += abs(m[i, j])
        norm = max(norm, col)
    s = 0
    if norm > _THETA13:
        s = int(math.ceil(math.log2(norm / _THETA13)))
    a = m * (1.0 / 2.0 ** s)
    b = _PADE13
    a2 = _matmul(a, a)
    a4 = _matmul(a2, a2)
    a6 = _matmul(a4, a2)
    w1 = b[13] * a6 + b[11] * a4 + b[9] * a2
    w2 = b[7] * a6 + b[5] * a4 + b[3] * a2
    z1 = b[12] * a6 + b[10] * a4 + b[8] * a2
    z2 = b[6] * a6 + b[4] * a4 + b[2] * a2
    for i in range(n):
        w2[i, i] += b[1]
        z2[i, i] += b[0]
    u = _matmul(a, _matmul(a6, w1) + w2)
    v = _matmul(a6, z1) + z2
    # solve (v - u) r = (v + u) by Gaussian elimination with partial pivoting
    lhs = v - u
    r = v + u
    for col in range(n):
        piv = col
        big = abs(lhs[col, col])
        for i in range(col + 1, n):
            if abs(lhs[i, col]) > big:
                big, piv = abs(lhs[i, col]), i
        if piv != col:
            for j in range(n):
                lhs[col, j], lhs[piv, j] = lhs[piv, j], lhs[col, j]
                r[col, j], r[piv, j] = r[piv, j], r[col, j]
        d = lhs[col, col]
        for i in range(col + 1, n):
            f = lhs[i, col] / d
            if f != 0.0:
                for j in range(col, n):
                    lhs[i, j] -= f * lhs[col, j]
                for j in range(n):
                    r[i, j] -= f * r[col, j]
    for col in range(n - 1, -1, -1):
        d = lhs[col, col]
        for j in range(n):
            acc = r[col, j]
            for k in range(col + 1, n):
                acc -= lhs[col, k] * r[k, j]
            r[col, j] = acc / d
    for _ in range(s):
        r = _matmul(r, r)
    for i in range(n):
        for j in range(n):
            r[i, j] = r[i, j] * dsc[i] / dsc[j]
    return r


@kernel(allocates=True)
def _advance(p, mode, z, tau):
    """exp(A_mode tau) z (the exact solution of the augmented system over tau)."""
    a = p[P_MATS + mode * 100:P_MATS + (mode + 1) * 100].copy().reshape((_NZ, _NZ))
    e = expm_small(a * tau)
    out = np.zeros(_NZ)
    for i in range(_NZ):
        acc = 0.0
        for j in range(_NZ):
            acc += e[i, j] * z[j]
        out[i] = acc
    return out


@kernel(forceinline=True)
def _pen(p, i, x, xw):
    """Penetration of wall ``i`` (> 0: in contact); -1 for an absent wall."""
    s = p[P_S1 + i]
    return s * (x - xw) if s != 0.0 else -1.0


@kernel(forceinline=True)
def plant_contact_force(p, s, xw1, vw1, xw2, vw2):
    """Force on the environment (eq. 3.4 sign) of the walls the state penetrates (penetration > 0)."""
    f = 0.0
    x, v = s[S_X], s[S_V]
    nw = int(p[P_NW])
    for i in range(nw):
        xw = xw1 if i == 0 else xw2
        vw = vw1 if i == 0 else vw2
        if p[P_S1 + i] * (x - xw) > 0.0:
            f += p[P_K1 + 2 * i] * (x - xw) + p[P_B1 + 2 * i] * (v - vw)
    return f


@kernel(allocates=True)
def _crossing_time(p, mode, z, horizon, i):
    """Time in (0, horizon] at which wall i's penetration crosses zero under ``mode`` (Newton, bracketed)."""
    sd = p[P_S1 + i]
    xi = _XW1 if i == 0 else _XW2
    vi = xi + 1
    lo, hi = 0.0, horizon
    p_lo = sd * (z[_X] - z[xi])
    tau = horizon * 0.5
    zt = _advance(p, mode, z, hi)
    p_hi = sd * (zt[_X] - zt[xi])
    if p_hi - p_lo != 0.0:
        tau = min(max(horizon * p_lo / (p_lo - p_hi), 0.0), horizon)
    for _ in range(30):
        zt = _advance(p, mode, z, tau)
        pv, dp = sd * (zt[_X] - zt[xi]), sd * (zt[_V] - zt[vi])
        if abs(pv) <= 1e-15 * (abs(z[_X]) + 1e-12):
            break
        if (pv > 0.0) == (p_lo > 0.0):
            lo = tau
        else:
            hi = tau
        t_new = tau - pv / dp if dp != 0.0 else 0.5 * (lo + hi)
        if not (lo < t_new < hi):
            t_new = 0.5 * (lo + hi)
        if abs(t_new - tau) <= 1e-16 * horizon:
            tau = t_new
            break
        tau = t_new
    return tau


@kernel(allocates=True)
def _split_step(p, mode, x, v, u, f_dev, x_h, v_h, xw1, vw1, xw2, vw2):
    """Integrate one step exactly across contact switches (Newton on the penetration's zero crossing);
    returns (x, v, mode)."""
    z = np.array([x, v, u, f_dev, x_h, v_h, xw1, vw1, xw2, vw2])
    remaining = p[P_DT]
    nw = int(p[P_NW])
    for _ in range(4):  # at most a few switches in one step
        z_end = _advance(p, mode, z, remaining)
        e1 = _pen(p, 0, z_end[_X], z_end[_XW1]) > 0.0
        e2 = _pen(p, 1, z_end[_X], z_end[_XW2]) > 0.0
        end_mode = int(e1) + 2 * int(e2)
        if end_mode == mode:
            return z_end[_X], z_end[_V], mode
        # the wall whose state changes first: locate its crossing time within (0, remaining]
        best_tau, best_i = remaining, -1
        for i in range(nw):
            bit = 1 << i
            if (end_mode & bit) == (mode & bit):
                continue
            tau = _crossing_time(p, mode, z, remaining, i)
            if tau < best_tau or best_i < 0:
                best_tau, best_i = tau, i
        z = _advance(p, mode, z, best_tau)
        mode = mode ^ (1 << best_i)
        # place the state exactly on the wall surface so no spring energy is created or lost
        z[_X] = z[_XW1 if best_i == 0 else _XW2]
        remaining -= best_tau
        if remaining <= 0.0:
            return z[_X], z[_V], mode
    z_end = _advance(p, mode, z, remaining)
    return z_end[_X], z_end[_V], mode


@kernel(forceinline=True)
def _friction(p, s, u, f_dev, x_h, v_h, xw1, vw1, xw2, vw2):
    """Coulomb friction force held over the step, and whether the device sticks (Karnopp-style)."""
    fc = p[P_COUL]
    v = s[S_V]
    if v != 0.0:
        return (-fc if v > 0.0 else fc), False
    x = s[S_X]
    f_other = (p[P_GAIN] * u + f_dev + p[P_HK] * (x_h - x) + p[P_HB] * v_h
               - p[P_STIFF] * x - plant_contact_force(p, s, xw1, vw1, xw2, vw2))
    if abs(f_other) <= fc:
        return 0.0, True
    return (-fc if f_other > 0.0 else fc), False


@kernel
def plant_step(p, s, u, f_dev, x_h, v_h, xw1, vw1, xw2, vw2):
    """One exact-ZOH step of (A.1.1)/(A.2.11) with hand and walls (module docstring); returns the applied u."""
    if u > p[P_UMAX]:
        u = p[P_UMAX]
    elif u < p[P_UMIN]:
        u = p[P_UMIN]
    x, v = s[S_X], s[S_V]
    if p[P_COUL] > 0.0:
        f_fric, stuck = _friction(p, s, u, f_dev, x_h, v_h, xw1, vw1, xw2, vw2)
        if stuck:  # static friction balances every other force
            s[S_UPREV] = u
            return u
        f_dev = f_dev + f_fric
    mode = int(s[S_C1]) + 2 * int(s[S_C2])
    # contact state at the start of the step (penetration > 0 means in contact)
    start = int(_pen(p, 0, x, xw1) > 0.0) + 2 * int(_pen(p, 1, x, xw2) > 0.0)
    if start != mode:
        mode = start
        s[S_SW] += 1.0
    o = P_ROWS + 20 * mode
    xn = (p[o] * x + p[o + 1] * v + p[o + 2] * u + p[o + 3] * f_dev + p[o + 4] * x_h + p[o + 5] * v_h
          + p[o + 6] * xw1 + p[o + 7] * vw1 + p[o + 8] * xw2 + p[o + 9] * vw2)
    o += 10
    vn = (p[o] * x + p[o + 1] * v + p[o + 2] * u + p[o + 3] * f_dev + p[o + 4] * x_h + p[o + 5] * v_h
          + p[o + 6] * xw1 + p[o + 7] * vw1 + p[o + 8] * xw2 + p[o + 9] * vw2)
    dt = p[P_DT]
    end = int(_pen(p, 0, xn, xw1 + vw1 * dt) > 0.0) + 2 * int(_pen(p, 1, xn, xw2 + vw2 * dt) > 0.0)
    if end != mode and p[P_NW] > 0.0:
        xn, vn, mode = _split_step(p, mode, x, v, u, f_dev, x_h, v_h, xw1, vw1, xw2, vw2)
        s[S_SW] += 1.0
    if p[P_COUL] > 0.0 and v != 0.0 and (vn > 0.0) != (v > 0.0):
        vn = 0.0  # friction stops the motion within the step; it does not reverse it
    if -_FLUSH < xn < _FLUSH:
        xn = 0.0
    if -_FLUSH < vn < _FLUSH:
        vn = 0.0
    s[S_X], s[S_V] = xn, vn
    s[S_C1], s[S_C2] = float(mode & 1), float(mode >> 1)
    s[S_UPREV] = u
    return u


@kernel
def pea_step(p, s, u_in, f_dev, x_h, v_h, xw1, vw1, xw2, vw2):
    """The PEA: voltage limit -> Bouc-Wen hysteresis (u_p = u_in - h) -> exact-ZOH mechanics (A.2.11)."""
    if u_in > p[PP_UMAX]:
        u_in = p[PP_UMAX]
    elif u_in < p[PP_UMIN]:
        u_in = p[PP_UMIN]
    if p[PP_HYST] != 0.0:
        s[S_H] = bouc_wen_advance(p[PP_ALPHA], p[PP_BETA], p[PP_GAMMA], s[S_H], u_in - s[S_UPREV])
    # the limit applies to u_in (above); the inner mechanics see u_p = u_in - h unclipped
    plant_step(p[PP_INNER:], s, u_in - s[S_H], f_dev, x_h, v_h, xw1, vw1, xw2, vw2)
    s[S_UPREV] = u_in
    return u_in


def pack_contact(mech: Mechanics, dt_s: float, hand_k: float, hand_b: float, walls) -> np.ndarray:
    """P of a :class:`ContactPlant`; the exact-ZOH rows come from scipy's expm, once, here."""
    p = np.zeros(P_SIZE)
    p[P_UMIN], p[P_UMAX], p[P_COUL] = mech.u_min, mech.u_max, mech.coulomb
    p[P_GAIN], p[P_STIFF], p[P_HK], p[P_HB] = mech.input_gain, mech.stiffness, hand_k, hand_b
    p[P_NW], p[P_DT] = len(walls), dt_s
    for i, w in enumerate(walls):
        p[P_S1 + i], p[P_K1 + 2 * i], p[P_B1 + 2 * i] = w.side, w.stiffness, w.damping
    for c1 in (False, True):
        for c2 in (False, True):
            if (c2 and len(walls) < 2) or (c1 and len(walls) < 1):
                continue
            mode = int(c1) + 2 * int(c2)
            a = augmented_matrix(mech, hand_k, hand_b, tuple(walls), (c1, c2)[:len(walls)])
            phi = expm(a * dt_s)
            p[P_ROWS + 20 * mode:P_ROWS + 20 * mode + 10] = phi[_X]
            p[P_ROWS + 20 * mode + 10:P_ROWS + 20 * mode + 20] = phi[_V]
            p[P_MATS + 100 * mode:P_MATS + 100 * (mode + 1)] = a.ravel()
    return p


class PlantState:
    """Mutable plant state: position ``x``, velocity ``v`` and which walls are in contact; attributes are views
    of the float64 array ``s`` (layout ``S_*``), which the compiled steps update in place."""

    __slots__ = ("s",)

    def __init__(self, x: float = 0.0, v: float = 0.0, h: float = 0.0, s: np.ndarray | None = None):
        self.s = np.zeros(S_SIZE) if s is None else s
        self.s[:] = 0.0
        self.s[S_X], self.s[S_V], self.s[S_H] = x, v, h

    def _get(i):
        return property(lambda self: float(self.s[i]), lambda self, val: self.s.__setitem__(i, val))

    x = _get(S_X)
    v = _get(S_V)
    h = _get(S_H)                # hysteresis voltage (PEA only)
    u_prev_in = _get(S_UPREV)    # last applied input voltage/current (for the hysteresis jump)
    del _get

    @property
    def contact(self) -> tuple[bool, bool]:
        return bool(self.s[S_C1]), bool(self.s[S_C2])

    @contact.setter
    def contact(self, c) -> None:
        c = tuple(c) + (False,) * (2 - len(c))
        self.s[S_C1], self.s[S_C2] = float(bool(c[0])), float(bool(c[1]))

    @property
    def switches(self) -> int:
        """Number of contact switches so far."""
        return int(self.s[S_SW])

    @switches.setter
    def switches(self, n: int) -> None:
        self.s[S_SW] = n


class ContactPlant:
    """Exact-ZOH stepping of :class:`Mechanics` with a hand coupling and up to two walls.

    ``step(state, u, f_dev, x_h, v_h, x_w1, v_w1, x_w2, v_w2)`` advances ``state`` by ``dt_s`` in place and
    returns the input actually applied (after the limit). Wall positions of absent walls are ignored. The step
    is the compiled :func:`plant_step` on ``self.P`` (:func:`pack_contact`) and ``state.s``.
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
        self.P = pack_contact(mech, self.dt, self.hand_k, self.hand_b, self.walls)

    def contact_force(self, state: PlantState, xw1: float = 0.0, vw1: float = 0.0, xw2: float = 0.0,
                      vw2: float = 0.0) -> float:
        """Force on the environment (eq. 3.4 sign) of the walls the state penetrates (penetration > 0)."""
        return plant_contact_force(self.P, state.s, float(xw1), float(vw1), float(xw2), float(vw2))

    def step(self, state: PlantState, u: float, f_dev: float = 0.0, x_h: float = 0.0, v_h: float = 0.0,
             xw1: float = 0.0, vw1: float = 0.0, xw2: float = 0.0, vw2: float = 0.0) -> float:
        return plant_step(self.P, state.s, float(u), float(f_dev), float(x_h), float(v_h), float(xw1),
                          float(vw1), float(xw2), float(vw2))


def dc_motor(p: DCMotorParams, dt_s: float, hand_k: float = 0.0, hand_b: float = 0.0,
             walls: tuple[WallSpec, ...] = ()) -> ContactPlant:
    """An RE-40 (or other DC motor) plant with optional operator hand and walls."""
    return ContactPlant(dc_motor_mechanics(p), dt_s, hand_k, hand_b, walls)


def pack_pea(p: PEAParams, inner_P: np.ndarray) -> np.ndarray:
    """P of a :class:`PEAPlant`: amplifier limits, Bouc-Wen constants, then the inner plant's P."""
    out = np.zeros(PP_SIZE)
    out[PP_UMIN], out[PP_UMAX] = p.voltage_min_v, p.voltage_max_v
    out[PP_HYST] = 1.0 if p.hysteresis else 0.0
    out[PP_ALPHA], out[PP_BETA], out[PP_GAMMA] = p.hyst_alpha, p.hyst_beta, p.hyst_gamma
    out[PP_INNER:] = inner_P
    return out


class PEAPlant:
    """The PEA: voltage limit -> Bouc-Wen hysteresis (u_p = u_in - h) -> exact-ZOH mechanics (A.2.11);
    the compiled :func:`pea_step` on ``self.P`` (:func:`pack_pea`)."""

    def __init__(self, p: PEAParams, dt_s: float, walls: tuple[WallSpec, ...] = (), hand_k: float = 0.0,
                 hand_b: float = 0.0):
        from common.hysteresis import BoucWen
        self.params = p
        self.mech = pea_mechanics(p)
        unclipped = dataclasses.replace(self.mech, u_min=-math.inf, u_max=math.inf)
        self.inner = ContactPlant(unclipped, dt_s, hand_k, hand_b, walls)
        self.hyst = BoucWen(p.hyst_alpha, p.hyst_beta, p.hyst_gamma) if p.hysteresis else None
        self.dt = self.inner.dt
        self.walls = self.inner.walls
        self.P = pack_pea(p, self.inner.P)

    def step(self, state: PlantState, u_in: float, f_dev: float = 0.0, x_h: float = 0.0, v_h: float = 0.0,
             xw1: float = 0.0, vw1: float = 0.0, xw2: float = 0.0, vw2: float = 0.0) -> float:
        return pea_step(self.P, state.s, float(u_in), float(f_dev), float(x_h), float(v_h), float(xw1),
                        float(vw1), float(xw2), float(vw2))

    def contact_force(self, state: PlantState, xw1: float = 0.0, vw1: float = 0.0, xw2: float = 0.0,
                      vw2: float = 0.0) -> float:
        return self.inner.contact_force(state, xw1, vw1, xw2, vw2)
