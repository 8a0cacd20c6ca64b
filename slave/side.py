"""The slave side: the slave device (RE-40 or PEA), the environment (a wall, possibly moving), sensors and law.

``SlaveSide.step(tick, peer)`` is one read -> update -> write cycle without I/O (see master/side.py).
Architectures: (a) SMPC tracking ``alpha x_m``; (b) the SMHC reflex with +-``force_limit``; (c) the task law.

Two slave devices (``SlaveParams.plant_kind``):

* ``"re40"`` (default, A.3): the Maxon RE-40 with its 2000-count encoder; the contact torque is estimated by
  the disturbance observer (3.34)-(3.35). Position in rad, force in N·m.
* ``"pea"`` (A.4, the scaled experiments of Sections 5.4.1 and 5.5.5): the piezo stack actuator (A.2.11,
  Table A.2, Bouc-Wen hysteresis) read by its strain gauge (0.1 nm noise by default) and a load cell against
  its tip (force ON the environment, eq. 3.4 sign). Position in m, force in N, input in V. As in Section 4.4
  ("the PEA plant is dictated to behave with its nominal values under SMMRC") the SMMRC (3.51) runs under every
  law: the plant gets ``u = u_in + u_mr`` (3.36), and the law sees ``u_in`` as its applied input (what ``u_in``
  effectively was after the amplifier's clamp) for its anti-windup. The laws invert the nominal plant
  (``m_p``, ``T_em``). The master stays an RE-40, so the scalings carry units: alpha [m/rad], beta [N·m/N].

Reference limits (``SlaveParams.workspace_min_rad/_max_rad, velocity_limit_rad_s`` for the RE-40,
``pea_workspace_min_m/_max_m, pea_velocity_limit_m_s`` for the PEA; unset = none): whatever the master sends,
the position reference the slave's law tracks, ``r = alpha x_m``, goes through :func:`limit_reference` first:
clamped into the workspace, and moving at most at ``velocity_limit`` with an acceleration of at most
``velocity_limit / velocity_limit_ramp_s``, braking in time to stop on the target (a trapezoidal profile). The
limited reference is handed to the law as ``x_m = r / alpha``; when no limit binds, ``x_m`` is passed on
unchanged (bit for bit). The slave itself then stays within the workspace up to its tracking overshoot. The
reference's limit alone let the RE-40 overshoot it (1.25x-1.77x: its position loop limit-cycles on the encoder's
counts), so the RE-40's law also caps its sliding manifold's velocity (architectures a and b: the SMPC's
``v_limit``, in position mode only, the hybrid reflex stays uncapped; c: the task law's position task, in the
slave's own update; ``SlaveParams.velocity_limit_device``), acting on the velocity of
:class:`common.observers.SpeedObserver` (the encoder's filtered difference hides the motion at low speed). The
PEA limits the reference alone.
tests/link/test_limits.py states and checks the bounds.

PEA gains (copied from ``experiments/pea_presets.py`` and ``experiments/ch4.py``, which are tuned on the same
plant, sensors and 1e-4 s period; see their docstrings for the loop-gain arithmetic): the SMPC (3.19)
``C = 1.5e5 1/s, D = 1e5 1/s, lambda = 1``, derivative low-pass 3000 rad/s, used by (a) and inside the SMHC of
(b); the SMMRC ``C = 1e9 1/s, D = 1e5 1/s, |u_mr| <= 60 V``; the SMPEE (4.12) of the SMHC scaled to the wall
stiffness ``K_e`` it was tuned for: ``K_hat = 10 K_e``, ``D_f = 1000 1/s``, margin cap ``k_b = 0.1 / K_e``
(``"loaded"``: inactive while the slave is unloaded). These follow the wall: a scenario with another wall
stiffness should rescale them with :func:`pea_hybrid`.

Compiled (issue 10): the whole step, both devices and every architecture, is :func:`slave_step_kernel` (a
missed tick :func:`slave_hold_kernel`), a ``common.jit.kernel`` of ``side.P`` / ``side.S`` (layouts ``SP_*`` /
``SS_*``; component block offsets in ``P``) that branches on the integer codes packed in ``P``; it is callable
from other compiled code. The wall's position (a time function) is packed into ``P`` and evaluated in the
kernel. The PEA's sensor noise is numpy's block stream kept in ``S``: :meth:`SlaveSide.step` refills a
sensor's block (in Python, every 4096 ticks) before the kernel needs it (:meth:`SlaveSide.refill_noise`; a
compiled driver does the same, or draws with numba's Generator, which gives numpy's stream bit for bit).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from common.bilateral import (PeerSample, SideArrays, SlaveHybridLaw, SlavePositionLaw, TaskLaw, slave_hybrid_step,
                              slave_position_step, task_step)
from common.drive import (DR_CEIL, DR_CEIL_ON, DR_EMF, DR_P_SIZE, DR_S_SIZE, DR_U_CMD, Drive, drive_acted_k,
                          drive_brake, drive_guard, drive_resume, drive_stale, drive_trip_output, restart_law_k)
from common.environment import evaluate, pack_trajectory, trajectory_eval
from common.device import DeviceBoundary
from common.jit import kernel
from common.observers import (FO_P_SIZE, FO_S_SIZE, SO_P_SIZE, SO_S_SIZE, ForceObserver, ObserverState,
                              SpeedObserver, SpeedObserverState, force_observer_step, speed_observer_step)
from common.plants import (P_SIZE, PP_INNER, PP_SIZE, S_SIZE, S_V, S_X, PEAPlant, PlantState, dc_motor,
                           pea_mechanics, pea_step, plant_contact_force, plant_step)
from common.sensors import (NS_BUF, NS_I, NS_P_SIZE, NS_S_SIZE, NS_STD, Encoder, NoisySensor, encoder_count_read,
                            noisy_read)
from common.sensors import _BLOCK as NOISE_BLOCK
# the parameters live in common/sides.py (shared with the master's process); re-exported here
from common.sides import (PEA_MRC, PEA_PC, PEA_WALL_STIFFNESS, PLANT_KINDS, SlaveParams,  # noqa: F401
                          pea_hybrid, pea_slave)
from common.smc import HC_MODE, MODE_POSITION, MF_P_SIZE, MF_S_SIZE, SMMRC, smmrc_step

ARCH_CODES = {"a": 0, "b": 1, "c": 2}


@kernel(forceinline=True)
def limit_reference_k(target, prev, step_prev, lo, hi, max_step, max_dstep):
    """:func:`limit_reference`, compiled."""
    r = lo if target < lo else (hi if target > hi else target)
    d = r - prev
    if max_step == math.inf or (-max_step <= d <= max_step and abs(d - step_prev) <= max_dstep):
        return r, d
    if d == 0.0:                     # on the target: stay (the braking below leaves at most one max_dstep)
        return r, 0.0
    # fastest step from which the reference can still stop at r, decelerating by max_dstep per tick: the
    # distance s + (s - a) + (s - 2a) + ... ~ s^2 / 2a + s / 2 must not exceed |d|
    a = max_dstep
    stop = a * (math.sqrt(0.25 + 2.0 * abs(d) / a) - 0.5)
    want = math.copysign(min(max_step, stop), d)
    dstep = want - step_prev
    dstep = a if dstep > a else (-a if dstep < -a else dstep)
    step = step_prev + dstep
    new = prev + step
    if (r - new) * d <= 0.0:         # it reaches or would pass the target: stop on it
        return r, d
    return new, step


def limit_reference(target: float, prev: float, step_prev: float, lo: float, hi: float, max_step: float,
                    max_dstep: float) -> tuple[float, float]:
    """The position reference the slave tracks this tick (slave units), from the one asked for, and its step.

    ``target`` is clamped into ``[lo, hi]``. Then the reference moves from last tick's ``prev`` (which moved by
    ``step_prev``) by a step of at most ``max_step`` (velocity limit x dt), changing by at most ``max_dstep``
    per tick (acceleration limit x dt^2), and braking in time to stop at the target instead of overshooting
    it: a trapezoidal velocity profile. A reference that jumps or reverses faster than the slave may move is
    thus followed at the velocity limit with bounded acceleration (a rate limit alone made the slave's
    position loop overshoot to 2-3x the limit on each reversal). Returns ``(target, target - prev)`` with the
    same ``target`` float when no limit binds. Pure; ``target`` is finite (decoded messages are).
    """
    r, d = limit_reference_k(float(target), float(prev), float(step_prev), float(lo), float(hi), float(max_step),
                             float(max_dstep))
    return (target if r == target else float(r)), float(d)


def _mix_seed(run_seed: int, sensor_seed: int) -> int:
    return int(np.random.SeedSequence([int(run_seed), int(sensor_seed)]).generate_state(1)[0])


#: P header: codes and constants, then the offsets of the component blocks in P (SP_O_*) and of their states
#: in S (SP_OS_*)
(SP_ARCH, SP_PEA, SP_DT, SP_ALPHA, SP_VCAP, SP_HAS_SPEED, SP_HAS_MRC, SP_REF_LIMITED, SP_REF_LO, SP_REF_HI,
 SP_REF_STEP, SP_REF_DSTEP, SP_ENC_RES, SP_ENC_PHASE,
 SP_O_PLANT, SP_O_OBS, SP_O_SPEED, SP_O_DRIVE, SP_O_WALL, SP_O_WALL_N, SP_O_SG, SP_O_LC, SP_O_MRC, SP_O_LAW,
 SP_OS_PLANT, SP_OS_OBS, SP_OS_SPEED, SP_OS_DRIVE, SP_OS_SG, SP_OS_LC, SP_OS_MRC, SP_OS_LAW,
 SP_OS_LAW_N, SP_EXT) = range(34)
SP_HDR = 34
#: S header: the input applied last tick (u; PEA: u_in its law's part, u_mr the SMMRC's), the last f_hat and
#: x_meas, the sequence number, the restart request of :meth:`SlaveSide.restart_law` (flag, input), the speed
#: observer's last velocity (and whether it is trusted), the limited reference's state and its counter
(SS_U, SS_U_IN, SS_U_MR, SS_F_HAT, SS_X_MEAS, SS_SEQ, SS_RESTART, SS_RESTART_U, SS_V_HAT, SS_HAS_V_HAT,
 SS_REF_PREV, SS_HAS_REF_PREV, SS_REF_STEP_PREV, SS_REF_LIMITED_TICKS, SS_EXT_X, SS_EXT_V) = range(16)
SS_HDR = 16


@kernel(forceinline=True)
def _limited_peer_position(P, S, xm, x_meas):
    """The master position handed to the law: ``xm`` itself, or the limited reference / alpha."""
    alpha = P[SP_ALPHA]
    if P[SP_REF_LIMITED] == 0.0 or alpha == 0.0:
        return xm
    r = alpha * xm
    prev = S[SS_REF_PREV] if S[SS_HAS_REF_PREV] != 0.0 else x_meas
    r_lim, S[SS_REF_STEP_PREV] = limit_reference_k(r, prev, S[SS_REF_STEP_PREV], P[SP_REF_LO], P[SP_REF_HI],
                                                   P[SP_REF_STEP], P[SP_REF_DSTEP])
    S[SS_REF_PREV], S[SS_HAS_REF_PREV] = r_lim, 1.0
    if r_lim == r:
        return xm
    S[SS_REF_LIMITED_TICKS] += 1.0
    return r_lim / alpha


@kernel(forceinline=True)
def slave_device_read(P, S):
    """The device boundary, read (common/device.py): the RE-40's position as its encoder counts it and its
    velocity as its drive sees it (for the drive's braking), from the simulated plant, or (``P[SP_EXT]``, a
    side driven by :class:`common.device.DeviceSide`) the reading the device gave this tick."""
    if P[SP_EXT] != 0.0:
        return S[SS_EXT_X], S[SS_EXT_V]
    ps = int(P[SP_OS_PLANT])
    return encoder_count_read(P[SP_ENC_RES], P[SP_ENC_PHASE], S[ps + S_X]), S[ps + S_V]


@kernel(forceinline=True)
def slave_device_velocity(P, S):
    """The velocity the drive brakes on: the simulated plant's, or the external device's reading."""
    return S[SS_EXT_V] if P[SP_EXT] != 0.0 else S[int(P[SP_OS_PLANT]) + S_V]


@kernel(forceinline=True)
def _sense_re40(P, S):
    """RE-40: encoder, force observer (3.34)-(3.35), and the speed observer if the device's velocity is capped."""
    x_meas, _ = slave_device_read(P, S)
    o, so = int(P[SP_O_OBS]), int(P[SP_OS_OBS])
    f_hat = force_observer_step(P[o:o + FO_P_SIZE], S[so:so + FO_S_SIZE], x_meas, S[SS_U])
    if P[SP_HAS_SPEED] != 0.0:
        o, so = int(P[SP_O_SPEED]), int(P[SP_OS_SPEED])
        v, ok = speed_observer_step(P[o:o + SO_P_SIZE], S[so:so + SO_S_SIZE], x_meas, S[SS_U], f_hat)
        S[SS_V_HAT], S[SS_HAS_V_HAT] = v, (1.0 if ok else 0.0)
    return x_meas, f_hat


@kernel(forceinline=True)
def slave_device_write(P, S, u, xw, vw):
    """The device boundary, written: the input to the simulated plant against the wall at ``xw`` (the PEA's
    amplifier clamps it, then its hysteresis); returns the input applied. An external device
    (``P[SP_EXT]``): ``u`` is returned as it is, and :class:`common.device.DeviceSide` writes it to the device
    and stores what the device applied."""
    if P[SP_EXT] != 0.0:
        return u
    return _apply(P, S, u, xw, vw)


@kernel(forceinline=True)
def _apply(P, S, u, xw, vw):
    """Write: the input to the plant (the PEA's amplifier clamps it, then its hysteresis); returns the applied."""
    op, ps = int(P[SP_O_PLANT]), int(P[SP_OS_PLANT])
    if P[SP_PEA] != 0.0:
        return pea_step(P[op:op + PP_SIZE], S[ps:ps + S_SIZE], u, 0.0, 0.0, 0.0, xw, vw, 0.0, 0.0)
    return plant_step(P[op:op + P_SIZE], S[ps:ps + S_SIZE], u, 0.0, 0.0, 0.0, xw, vw, 0.0, 0.0)


@kernel
def slave_restart_law_k(P, S):
    """:meth:`SlaveSide.restart_law` in the step: the law's state afresh (a new law's state is all zeros), its
    first step from the input the drive really applied and over one tick, the limited reference from where
    the slave is, at rest.

    Called by the step itself when the drive's command watchdog acted (braked or coasted) on the ticks the loop
    missed: the law's memory (its last command, sliding variables, filtered derivatives, the reflex's
    estimators) describes a plant input the motor no longer has. Resuming from it (the behaviour before) sent
    the law's old contact current into a slave the brake had just let the wall push back: a 3 ms stall while
    holding the wall at 1.0x its force limit rebounded to 1.12-1.48x (issue 9's campaign, 9 of 16 runs,
    reproduced bit for bit by replaying the runs' recorded missed ticks in lockstep; ``tests/link/test_overload.py``)."""
    restart_law_k(S, int(P[SP_OS_LAW]), int(P[SP_OS_LAW_N]), SS_RESTART, SS_RESTART_U, SS_U, int(P[SP_OS_DRIVE]))
    S[SS_HAS_REF_PREV], S[SS_REF_PREV], S[SS_REF_STEP_PREV] = 0.0, 0.0, 0.0


@kernel
def slave_step_kernel(P, S, tick, peer_position, peer_force, peer_age_ticks, has_peer):
    """One slave tick (read -> update -> write, no I/O); returns ``(x_meas, f_hat, mode)`` (mode: the SMHC's
    ``MODE_*`` in architecture b, else 0). ``peer_*``: the newest master sample (``has_peer`` False before the
    first); ``peer_age_ticks``: this tick minus its send tick."""
    arch = int(P[SP_ARCH])
    pea = P[SP_PEA] != 0.0
    t = tick * P[SP_DT]
    tripped = False
    od = int(P[SP_O_DRIVE])
    o, so = int(P[SP_O_WALL]), int(P[SP_OS_DRIVE])
    wall = P[o:o + int(P[SP_O_WALL_N])]
    drive_s = S[so:so + DR_S_SIZE]
    o, so = int(P[SP_O_LAW]), int(P[SP_OS_LAW])
    law_p, law_s = P[o:], S[so:so + int(P[SP_OS_LAW_N])]
    xw, vw = 0.0, 0.0
    if pea:
        # read: strain gauge and load cell (force on the environment) of the true state
        xw, vw = trajectory_eval(wall, t)
        op, ps = int(P[SP_O_PLANT]), int(P[SP_OS_PLANT])
        plant_s = S[ps:ps + S_SIZE]
        o, so = int(P[SP_O_SG]), int(P[SP_OS_SG])
        x_meas = noisy_read(P[o:o + NS_P_SIZE], S[so:so + NS_S_SIZE], plant_s[S_X])
        f_true = plant_contact_force(P[op + PP_INNER:op + PP_SIZE], plant_s, xw, vw, 0.0, 0.0)
        o, so = int(P[SP_O_LC]), int(P[SP_OS_LC])
        f_hat = noisy_read(P[o:o + NS_P_SIZE], S[so:so + NS_S_SIZE], f_true)
        # update: the SMMRC (3.51) from the last step's u_in, then the law with u_in as its applied input
        u_prev = S[SS_U_IN]
        has_u_prev = True
        n = drive_resume(drive_s, tick)     # the PEA's laws always resume from the applied u_in
        S[SS_RESTART] = 0.0
        if P[SP_HAS_MRC] != 0.0:
            o, so = int(P[SP_O_MRC]), int(P[SP_OS_MRC])
            S[SS_U_MR] = smmrc_step(P[o:o + MF_P_SIZE], S[so:so + MF_S_SIZE], u_prev, x_meas, f_hat)
        v_cap, r_dot, has_v, v_hat = math.inf, 0.0, False, 0.0
    else:
        x_meas, f_hat = _sense_re40(P, S)
        tripped = drive_guard(P[od:od + DR_P_SIZE], drive_s, x_meas, tick)
        if drive_acted_k(P, od, drive_s) and S[SS_RESTART] == 0.0:
            slave_restart_law_k(P, S)     # the drive's watchdog acted while the loop was away
        has_v, v_hat = S[SS_HAS_V_HAT] != 0.0, S[SS_V_HAT]
        n = 0   # set below, after the reference (as the law's inputs are formed in this order)
        v_cap = P[SP_VCAP]
    xm = _limited_peer_position(P, S, peer_position if has_peer else 0.0, x_meas)
    if not pea:
        # the reference's rate and the observed speed feed the velocity cap; with no limit (v_cap infinite)
        # the laws ignore them and are the thesis laws bit for bit
        r_dot = S[SS_REF_STEP_PREV] / P[SP_DT]
        n = drive_resume(drive_s, tick)
        has_u_prev = S[SS_RESTART] != 0.0
        u_prev = S[SS_RESTART_U]
        S[SS_RESTART] = 0.0
    mode = 0
    if arch == 0:
        u = slave_position_step(law_p, law_s, x_meas, xm, has_u_prev, u_prev, r_dot, has_v, v_hat, n)  # (3.19)
    elif arch == 1:
        u = slave_hybrid_step(law_p, law_s, x_meas, f_hat, xm, has_u_prev, u_prev, r_dot, has_v, v_hat, n)
        mode = int(law_s[HC_MODE])
    else:
        fm = peer_force if has_peer else 0.0
        age = peer_age_ticks if has_peer else 0
        n_peers = int(law_p[0])
        xin = law_s[law_s.size - 2 * n_peers:law_s.size - n_peers]
        fin = law_s[law_s.size - n_peers:]
        xin[0], xin[1] = xm, x_meas
        fin[0], fin[1] = fm, f_hat
        u = task_step(law_p, law_s, xin, fin, has_u_prev, u_prev, float(age), v_cap, r_dot, has_v, v_hat, n)
    # write
    if pea:
        u_cmd = u + S[SS_U_MR]
        drive_s[DR_U_CMD] = u_cmd
        S[SS_U] = _apply(P, S, u_cmd, xw, vw)
        S[SS_U_IN] = S[SS_U] - S[SS_U_MR]     # what u_in effectively was after the amplifier's clamp
    else:
        xw, vw = trajectory_eval(wall, t)
        drive_s[DR_U_CMD] = u
        # the reflex in a force mode: a stall may hold no more than the current that holds the limit at rest
        # (law_p[1]: the force limit; common/drive.py, "held-command ceiling")
        drive_s[DR_CEIL] = (law_p[1] / P[od + DR_EMF]
                            if arch == 1 and mode != MODE_POSITION and P[od + DR_CEIL_ON] != 0.0 else 0.0)
        if tripped:     # the drive's overspeed / travel trip latched: it brakes whatever the law commands
            u = drive_trip_output(P[od:od + DR_P_SIZE], slave_device_velocity(P, S))
        S[SS_U] = slave_device_write(P, S, u, xw, vw)
        S[SS_U_IN] = S[SS_U]
    S[SS_F_HAT], S[SS_X_MEAS] = f_hat, x_meas
    S[SS_SEQ] += 1.0
    return x_meas, f_hat, mode


@kernel
def slave_hold_kernel(P, S, tick, brake):
    """A missed tick (:meth:`SlaveSide.hold_step`): the RE-40's sensors keep sampling, the drive holds, brakes
    or coasts, the plant moves on."""
    pea = P[SP_PEA] != 0.0
    o, so = int(P[SP_O_DRIVE]), int(P[SP_OS_DRIVE])
    drive_p, drive_s = P[o:o + DR_P_SIZE], S[so:so + DR_S_SIZE]
    tripped = False
    if not pea:
        x_meas, f_hat = _sense_re40(P, S)
        S[SS_X_MEAS], S[SS_F_HAT] = x_meas, f_hat
        tripped = drive_guard(drive_p, drive_s, x_meas, tick)
    v = slave_device_velocity(P, S)
    if tripped:     # latched: dynamic braking, and none of the watchdog's bookkeeping (its counters are its own)
        u = drive_trip_output(drive_p, v)
    else:
        u = drive_brake(drive_p, drive_s, v) if brake else drive_stale(drive_p, drive_s, v)
    o = int(P[SP_O_WALL])
    xw, vw = trajectory_eval(P[o:o + int(P[SP_O_WALL_N])], tick * P[SP_DT])
    S[SS_U] = slave_device_write(P, S, u, xw, vw)
    if pea:
        S[SS_U_IN] = S[SS_U] - S[SS_U_MR]


@kernel(allocates=True)
def slave_refill_noise_kernel(P, S, rng_strain_gauge, rng_load_cell):
    """PEA: draw a sensor's next block of standard normals when its block is used up, from the sensor's own
    ``numpy.random.Generator`` (``side.sg._rng``, ``side.lc._rng``) passed in: what :meth:`SlaveSide.refill_noise`
    does in Python, for a compiled driver (numba's ``Generator.standard_normal`` gives numpy's stream bit for
    bit). Call it before :func:`slave_step_kernel`; a no-op for the RE-40."""
    if P[SP_PEA] == 0.0:
        return
    for which in range(2):
        o = int(P[SP_O_SG]) if which == 0 else int(P[SP_O_LC])
        so = int(P[SP_OS_SG]) if which == 0 else int(P[SP_OS_LC])
        if P[o + NS_STD] > 0.0 and S[so + NS_I] >= NOISE_BLOCK:
            if which == 0:
                S[so + NS_BUF:so + NS_BUF + NOISE_BLOCK] = rng_strain_gauge.standard_normal(NOISE_BLOCK)
            else:
                S[so + NS_BUF:so + NS_BUF + NOISE_BLOCK] = rng_load_cell.standard_normal(NOISE_BLOCK)
            S[so + NS_I] = 0.0


def _view(i, conv=float):
    return property(lambda self: conv(self.S[i]), lambda self, val: self.S.__setitem__(i, val))


class SlaveSide(DeviceBoundary):
    """``seed`` (PEA only) is mixed into the strain gauge's and load cell's own seeds."""

    def __init__(self, p: SlaveParams, arch: str, dt_s: float, alpha: float = 1.0, task: TaskLaw | None = None,
                 seed: int = 0):
        self._args = (p, arch, dt_s, alpha, task, seed)     # rebuilt(): the same side afresh
        self.p = p
        self.arch = arch
        self.dt = dt_s
        self.pea = p.plant_kind == "pea"
        walls = (p.wall.spec(),) if p.wall.enabled else ()
        mass, gain, lo, hi = p.law_plant()
        if arch not in ARCH_CODES:
            raise ValueError(f"unknown architecture {arch!r}")
        # the velocity limit on the device itself (RE-40): the SMPC's (a, b) or the task law's (c) velocity-capped
        # manifold, acting on the observed velocity (or, without the observer, on the error's rate). Not on the PEA: its SMPC is
        # an integral law on a stiffness-dominated plant (docs/thesis-interpretation.md), whose sigma is no velocity error (to
        # move at v it needs sigma ~ 9 v), so a capped sigma stalls it near 0.1x the limit; its tracking is
        # tight enough that the limited reference bounds it (tests/link/test_limits.py).
        v_lim = (p.reference_limits()[2] if p.velocity_limit_device and arch in ("a", "b", "c") and not self.pea
                 else math.inf)
        self.v_cap = v_lim
        pos_law, hyb_law = (p.pea_position_law, p.pea_hybrid) if self.pea else (p.position_law, p.hybrid)
        if arch == "a":
            self.law = SlavePositionLaw(pos_law, mass, gain, dt_s, lo, hi, alpha, v_lim)
        elif arch == "b":
            self.law = SlaveHybridLaw(hyb_law, mass, gain, dt_s, lo, hi, p.force_limit, alpha, v_lim)
        else:
            if task is None:
                raise ValueError("architecture c needs the task law")
            self.law = task
        use_speed = v_lim != math.inf and not self.pea and p.speed_observer_rad_s > 0.0
        use_mrc = self.pea and p.pea_use_smmrc
        law_size = self.law.new_state().s.size
        sizes = {"plant": S_SIZE, "law": law_size, "drive": DR_S_SIZE}
        if self.pea:
            sizes.update(sg=NS_S_SIZE, lc=NS_S_SIZE, mrc=MF_S_SIZE if use_mrc else 0)
        else:
            sizes.update(obs=FO_S_SIZE, speed=SO_S_SIZE if use_speed else 0)
        arr = SideArrays(SP_HDR, sizes, SS_HDR)
        self.S = arr.S
        self.state = PlantState(s=arr.state("plant"))
        self.mrc = self.mrc_state = None
        self.speed_obs = self.speed_state = None
        header = {SP_ARCH: ARCH_CODES[arch], SP_PEA: float(self.pea), SP_DT: dt_s, SP_ALPHA: alpha, SP_VCAP: v_lim,
                  SP_HAS_SPEED: float(use_speed), SP_HAS_MRC: float(use_mrc)}
        if self.pea:
            self.plant = PEAPlant(p.pea, dt_s, walls=walls)
            self.sg = NoisySensor(dataclasses.replace(p.strain_gauge, seed=_mix_seed(seed, p.strain_gauge.seed)),
                                  S=arr.state("sg"))
            self.lc = NoisySensor(dataclasses.replace(p.load_cell, seed=_mix_seed(seed, p.load_cell.seed)),
                                  S=arr.state("lc"))
            header.update({SP_O_SG: arr.param(self.sg.P), SP_O_LC: arr.param(self.lc.P),
                           SP_OS_SG: arr.s_offset("sg"), SP_OS_LC: arr.s_offset("lc")})
            if use_mrc:
                nominal = pea_mechanics(dataclasses.replace(p.pea, hysteresis=False))   # the desired model (A.2.11)
                self.mrc = SMMRC(p.pea_smmrc, nominal, dt_s)
                self.mrc_state = self.mrc.new_state(0.0, s=arr.state("mrc"))
                header.update({SP_O_MRC: arr.param(self.mrc.P), SP_OS_MRC: arr.s_offset("mrc")})
        else:
            mp = p.plant
            self.plant = dc_motor(mp, dt_s, walls=walls)
            self.encoder = Encoder(p.encoder)
            self.observer = ForceObserver(p.observer, mp.inertia_kgm2, mp.viscous_nms_per_rad,
                                          mp.torque_constant_nm_per_a, dt_s)
            self.obs_state = ObserverState(s=arr.state("obs"))
            header.update({SP_ENC_RES: self.encoder.res, SP_ENC_PHASE: self.encoder.phase,
                           SP_O_OBS: arr.param(self.observer.P), SP_OS_OBS: arr.s_offset("obs")})
            if use_speed:
                self.speed_obs = SpeedObserver(p.plant, p.encoder, p.speed_observer_rad_s, dt_s)
                self.speed_state = SpeedObserverState(s=arr.state("speed"))
                header.update({SP_O_SPEED: arr.param(self.speed_obs.P), SP_OS_SPEED: arr.s_offset("speed")})
        self._law_s = arr.state("law")
        self.law_state = self.law.new_state(s=self._law_s)
        if self._law_s.any():
            raise ValueError(f"{type(self.law).__name__}: a new law state must be all zeros (restart_law_k "
                             f"restarts a law by zeroing its block)")
        self.alpha = alpha
        self.force_limit = p.force_limit
        lo, hi, v_max = p.reference_limits()
        self.ref_lo, self.ref_hi, self.ref_step = lo, hi, v_max * dt_s
        # the acceleration limit: the velocity limit reached from rest in velocity_limit_ramp_s
        self.ref_dstep = v_max / p.velocity_limit_ramp_s * dt_s * dt_s if v_max != math.inf else math.inf
        self.ref_limited = (lo, hi, v_max) != (float("-inf"), float("inf"), float("inf"))
        # the drive (common/drive.py): its command watchdog, and the law's elapsed ticks between steps
        self.drive = Drive(p.drive, dt_s, None if self.pea else p.plant.torque_constant_nm_per_a,
                           p.plant.current_limit_a if not self.pea else max(map(abs, p.law_plant()[2:])),
                           S=arr.state("drive"), workspace=(p.workspace_min_rad, p.workspace_max_rad))
        wall = pack_trajectory(p.wall.position)
        header.update({SP_REF_LIMITED: float(self.ref_limited), SP_REF_LO: lo, SP_REF_HI: hi,
                       SP_REF_STEP: self.ref_step, SP_REF_DSTEP: self.ref_dstep,
                       SP_O_PLANT: arr.param(self.plant.P), SP_O_DRIVE: arr.param(self.drive.P),
                       SP_O_WALL: arr.param(wall), SP_O_WALL_N: wall.size,
                       SP_OS_PLANT: arr.s_offset("plant"), SP_OS_DRIVE: arr.s_offset("drive"),
                       SP_OS_LAW: arr.s_offset("law"), SP_OS_LAW_N: law_size})
        header[SP_O_LAW] = arr.param(self.law.P)      # last: the law's block runs to the end of P
        self.P = arr.build_p(header)
        # compile (cold cache) or load the step kernels now, on a copy of the state, never inside a loop
        slave_step_kernel(self.P, self.S.copy(), 0, 0.0, 0.0, 0, False)
        slave_hold_kernel(self.P, self.S.copy(), 0, False)

    u = _view(SS_U)
    u_in = _view(SS_U_IN)       # the law's part of the applied input (PEA: u - u_mr)
    u_mr = _view(SS_U_MR)
    f_hat = _view(SS_F_HAT)
    x_meas = _view(SS_X_MEAS)
    seq = _view(SS_SEQ, int)
    ref_step_prev = _view(SS_REF_STEP_PREV)
    reference_limited_ticks = _view(SS_REF_LIMITED_TICKS, int)   # ticks on which a workspace or velocity limit changed it

    @property
    def v_hat(self) -> float | None:
        """The speed observer's last velocity, None while not trusted (or without the observer)."""
        return float(self.S[SS_V_HAT]) if self.S[SS_HAS_V_HAT] != 0.0 else None

    @property
    def ref_prev(self) -> float | None:
        """The reference tracked last tick (slave units), None before the first."""
        return float(self.S[SS_REF_PREV]) if self.S[SS_HAS_REF_PREV] != 0.0 else None

    @ref_prev.setter
    def ref_prev(self, r: float | None) -> None:
        self.S[SS_HAS_REF_PREV] = 0.0 if r is None else 1.0
        self.S[SS_REF_PREV] = 0.0 if r is None else r

    #: the device boundary (common.device.DeviceBoundary)
    DEVICE_SLOTS = (SP_EXT, SS_EXT_X, SS_EXT_V, (SS_U, SS_U_IN))

    @property
    def position_unit(self) -> str:
        return "m" if self.pea else "rad"

    @property
    def current_limit_a(self) -> float:
        """The most current the law and the drive command (A): the RE-40's amplifier limit (PEA: none)."""
        return float(self.p.plant.current_limit_a) if not self.pea else math.nan

    def device_reading(self) -> tuple[float, float]:
        """The simulated device read (:class:`common.device.SimulatedDevice`): the encoder's position (rad) and
        the plant's velocity (rad/s)."""
        x, v = slave_device_read(self.P, self.S)
        return float(x), float(v)

    def device_apply(self, tick: int, u: float) -> float:
        """The simulated device written: the current ``u`` (A) to the plant against the wall over one tick;
        returns the current applied."""
        o = int(self.P[SP_O_WALL])
        xw, vw = trajectory_eval(self.P[o:o + int(self.P[SP_O_WALL_N])], int(tick) * self.P[SP_DT])
        return float(_apply(self.P, self.S, float(u), xw, vw))

    def true_force(self, t: float) -> float:
        """True force on the environment (what the metrics use)."""
        return self.contact_force(t)

    def hold_step(self, tick: int, brake: bool = False) -> None:
        """A tick the loop missed (overrun): the plant moves on as hardware would, with the held command until
        the drive's command watchdog fires, then braking or coasting (common/drive.py); the RE-40's encoder
        and observer keep sampling so the observer's differences stay one tick wide. ``brake``: a tick on
        which the side runs no law (its node's overload safe state): the drive brakes at once."""
        slave_hold_kernel(self.P, self.S, int(tick), bool(brake))

    def wall_at(self, t: float) -> tuple[float, float]:
        return evaluate(self.p.wall.position, t)

    def contact_force(self, t: float) -> float:
        """True force on the environment at the current state (N·m for the RE-40, N for the PEA)."""
        xw, vw = self.wall_at(t)
        return self.plant.contact_force(self.state, xw, vw)

    def restart_law(self) -> None:
        """After the overload safe state (and, from the step itself, after the drive's watchdog acted): the
        law's next step starts from a fresh state and the input the drive applied (bumpless: no stale
        accumulated command, no old sliding variable); the limited reference restarts where the slave is, at
        rest (:func:`slave_restart_law_k`)."""
        slave_restart_law_k(self.P, self.S)

    def refill_noise(self) -> None:
        """PEA: draw the sensors' next noise blocks when used up (before a step; every 4096 ticks)."""
        if self.pea:
            self.sg.refill()
            self.lc.refill()

    def step(self, tick: int, peer: PeerSample | None) -> PeerSample:
        if self.pea:
            self.refill_noise()
        if peer is None:
            x_meas, f_hat, mode = slave_step_kernel(self.P, self.S, int(tick), 0.0, 0.0, 0, False)
        else:
            x_meas, f_hat, mode = slave_step_kernel(self.P, self.S, int(tick), float(peer.position),
                                                    float(peer.force), int(tick - peer.sent_tick), True)
        return PeerSample(int(self.S[SS_SEQ]), tick, float(x_meas), 0.0, float(f_hat), int(mode))
