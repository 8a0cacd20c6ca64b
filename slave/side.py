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
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from common.bilateral import PeerSample, SlaveHybridLaw, SlavePositionLaw, TaskLaw
from common.drive import Drive
from common.environment import evaluate
from common.observers import ForceObserver, ObserverState, SpeedObserver, SpeedObserverState
from common.plants import PEAPlant, PlantState, dc_motor, pea_mechanics
from common.sensors import Encoder, NoisySensor
# the parameters live in common/sides.py (shared with the master's process); re-exported here
from common.sides import (PEA_MRC, PEA_PC, PEA_WALL_STIFFNESS, PLANT_KINDS, SlaveParams,  # noqa: F401
                          pea_hybrid, pea_slave)
from common.smc import SMMRC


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


def _mix_seed(run_seed: int, sensor_seed: int) -> int:
    return int(np.random.SeedSequence([int(run_seed), int(sensor_seed)]).generate_state(1)[0])


class SlaveSide:
    """``seed`` (PEA only) is mixed into the strain gauge's and load cell's own seeds."""

    def __init__(self, p: SlaveParams, arch: str, dt_s: float, alpha: float = 1.0, task: TaskLaw | None = None,
                 seed: int = 0):
        self.p = p
        self.arch = arch
        self.dt = dt_s
        self.pea = p.plant_kind == "pea"
        walls = (p.wall.spec(),) if p.wall.enabled else ()
        self.state = PlantState()
        self.u = 0.0
        self.u_in = 0.0       # the law's part of the applied input (PEA: u - u_mr)
        self.u_mr = 0.0
        mass, gain, lo, hi = p.law_plant()
        if self.pea:
            self.plant = PEAPlant(p.pea, dt_s, walls=walls)
            self.sg = NoisySensor(dataclasses.replace(p.strain_gauge, seed=_mix_seed(seed, p.strain_gauge.seed)))
            self.lc = NoisySensor(dataclasses.replace(p.load_cell, seed=_mix_seed(seed, p.load_cell.seed)))
            nominal = pea_mechanics(dataclasses.replace(p.pea, hysteresis=False))   # the desired model (A.2.11)
            self.mrc = SMMRC(p.pea_smmrc, nominal, dt_s) if p.pea_use_smmrc else None
            self.mrc_state = self.mrc.new_state(0.0) if self.mrc is not None else None
            pos_law, hyb_law = p.pea_position_law, p.pea_hybrid
        else:
            mp = p.plant
            self.plant = dc_motor(mp, dt_s, walls=walls)
            self.encoder = Encoder(p.encoder)
            self.observer = ForceObserver(p.observer, mp.inertia_kgm2, mp.viscous_nms_per_rad,
                                          mp.torque_constant_nm_per_a, dt_s)
            self.obs_state = ObserverState()
            pos_law, hyb_law = p.position_law, p.hybrid
        # the velocity limit on the device itself (RE-40): the SMPC's (a, b) or the task law's (c) velocity-capped
        # manifold, acting on the observed velocity (or, without the observer, on the error's rate). Not on the PEA: its SMPC is
        # an integral law on a stiffness-dominated plant (THESIS-NOTES), whose sigma is no velocity error (to
        # move at v it needs sigma ~ 9 v), so a capped sigma stalls it near 0.1x the limit; its tracking is
        # tight enough that the limited reference bounds it (tests/link/test_limits.py).
        v_lim = (p.reference_limits()[2] if p.velocity_limit_device and arch in ("a", "b", "c") and not self.pea
                 else math.inf)
        self.v_cap = v_lim
        self.speed_obs = None
        if v_lim != math.inf and not self.pea and p.speed_observer_rad_s > 0.0:
            self.speed_obs = SpeedObserver(p.plant, p.encoder, p.speed_observer_rad_s, dt_s)
            self.speed_state = SpeedObserverState()
        self.v_hat: float | None = None
        if arch == "a":
            self.law = SlavePositionLaw(pos_law, mass, gain, dt_s, lo, hi, alpha, v_lim)
        elif arch == "b":
            self.law = SlaveHybridLaw(hyb_law, mass, gain, dt_s, lo, hi, p.force_limit, alpha, v_lim)
        elif arch == "c":
            if task is None:
                raise ValueError("architecture c needs the task law")
            self.law = task
        else:
            raise ValueError(f"unknown architecture {arch!r}")
        self.law_state = self.law.new_state()
        self.f_hat = 0.0
        self.x_meas = 0.0
        self.alpha = alpha
        self.force_limit = p.force_limit
        self.seq = 0
        lo, hi, v_max = p.reference_limits()
        self.ref_lo, self.ref_hi, self.ref_step = lo, hi, v_max * dt_s
        # the acceleration limit: the velocity limit reached from rest in velocity_limit_ramp_s
        self.ref_dstep = v_max / p.velocity_limit_ramp_s * dt_s * dt_s if v_max != math.inf else math.inf
        self.ref_step_prev = 0.0
        self.ref_limited = (lo, hi, v_max) != (float("-inf"), float("inf"), float("inf"))
        self.ref_prev: float | None = None   # the reference tracked last tick (slave units)
        self.reference_limited_ticks = 0     # ticks on which a workspace or velocity limit changed it
        # the drive (common/drive.py): its command watchdog, and the law's elapsed ticks between steps
        self.drive = Drive(p.drive, dt_s, None if self.pea else p.plant.torque_constant_nm_per_a,
                           p.plant.current_limit_a if not self.pea else max(map(abs, p.law_plant()[2:])))
        self._restart_from: float | None = None   # set by restart_law: the next step starts afresh from it

    def _limited_peer_position(self, xm: float, x_meas: float) -> float:
        """The master position handed to the law: ``xm`` itself, or the limited reference / alpha."""
        if not self.ref_limited or self.alpha == 0.0:
            return xm
        r = self.alpha * xm
        prev = self.ref_prev if self.ref_prev is not None else x_meas
        r_lim, self.ref_step_prev = limit_reference(r, prev, self.ref_step_prev, self.ref_lo, self.ref_hi,
                                                    self.ref_step, self.ref_dstep)
        self.ref_prev = r_lim
        if r_lim == r:
            return xm
        self.reference_limited_ticks += 1
        return r_lim / self.alpha

    def true_force(self, t: float) -> float:
        """True force on the environment (what the metrics use)."""
        return self.contact_force(t)

    def hold_step(self, tick: int, brake: bool = False) -> None:
        """A tick the loop missed (overrun): the plant moves on as hardware would, with the held command until
        the drive's command watchdog fires, then braking or coasting (common/drive.py); the RE-40's encoder
        and observer keep sampling so the observer's differences stay one tick wide. ``brake``: a tick on
        which the side runs no law (its node's overload safe state): the drive brakes at once."""
        if not self.pea:
            self.x_meas = self.encoder.read(self.state.x)
            self.f_hat = self.observer.step(self.obs_state, self.x_meas, self.u)
            if self.speed_obs is not None:
                self.v_hat = self.speed_obs.step(self.speed_state, self.x_meas, self.u, self.f_hat)
        u = self.drive.brake(self.state.v) if brake else self.drive.stale(self.state.v)
        xw, vw = self.wall_at(tick * self.dt)
        self.u = self.plant.step(self.state, u, 0.0, 0.0, 0.0, xw, vw)
        if self.pea:
            self.u_in = self.u - self.u_mr

    def wall_at(self, t: float) -> tuple[float, float]:
        return evaluate(self.p.wall.position, t)

    def contact_force(self, t: float) -> float:
        """True force on the environment at the current state (N·m for the RE-40, N for the PEA)."""
        xw, vw = self.wall_at(t)
        return self.plant.contact_force(self.state, xw, vw)

    def restart_law(self) -> None:
        """After the overload safe state: the law's next step starts from a fresh state and the input the
        drive applied (bumpless: no stale accumulated command, no old sliding variable)."""
        self.law_state = self.law.new_state()
        self._restart_from = self.u
        self.drive.restarts += 1
        self.drive.last_step_tick = None     # a fresh law: its first step spans one tick, not the safe state
        # the limited reference restarts where the slave is, at rest (not where it was when the law stopped)
        self.ref_prev, self.ref_step_prev = None, 0.0

    def step(self, tick: int, peer: PeerSample | None) -> PeerSample:
        if self.pea:
            return self._step_pea(tick, peer)
        t = tick * self.dt
        x_meas = self.encoder.read(self.state.x)
        f_hat = self.observer.step(self.obs_state, x_meas, self.u)
        if self.speed_obs is not None:
            self.v_hat = self.speed_obs.step(self.speed_state, x_meas, self.u, f_hat)
        xm = self._limited_peer_position(peer.position if peer is not None else 0.0, x_meas)
        # the reference's rate and the observed speed feed the velocity cap; with no limit (v_cap infinite) the
        # laws ignore them and are the thesis laws bit for bit
        r_dot = self.ref_step_prev / self.dt
        n = self.drive.resume(tick)
        u_prev = self._restart_from
        self._restart_from = None
        if self.arch == "a":
            u = self.law.step(self.law_state, x_meas, xm, u_prev, r_dot, self.v_hat, n)
            mode = 0
        elif self.arch == "b":
            u = self.law.step(self.law_state, x_meas, f_hat, xm, u_prev, r_dot, self.v_hat, n)
            mode = self.law_state.mode
        else:
            fm = peer.force if peer is not None else 0.0
            age = tick - peer.sent_tick if peer is not None else 0
            u = self.law.step(self.law_state, [xm, x_meas], [fm, f_hat], u_prev, age, self.v_cap, r_dot,
                              self.v_hat, n)
            mode = 0
        xw, vw = self.wall_at(t)
        self.drive.command(u)
        self.u = self.plant.step(self.state, u, 0.0, 0.0, 0.0, xw, vw)
        self.u_in = self.u
        self.f_hat = f_hat
        self.x_meas = x_meas
        self.seq += 1
        return PeerSample(self.seq, tick, x_meas, 0.0, f_hat, mode)

    def _step_pea(self, tick: int, peer: PeerSample | None) -> PeerSample:
        t = tick * self.dt
        xw, vw = self.wall_at(t)
        # read: strain gauge and load cell of the true state
        x_meas = self.sg.read(self.state.x)
        f_meas = self.lc.read(self.plant.contact_force(self.state, xw, vw))
        # update: the SMMRC from the last step's u_in, then the law with u_in as its applied input
        u_in_prev = self.u_in
        n = self.drive.resume(tick)    # the PEA's laws always resume from the applied u_in
        self._restart_from = None
        if self.mrc is not None:
            self.u_mr = self.mrc.step(self.mrc_state, u_in_prev, x_meas, f_meas)
        xm = self._limited_peer_position(peer.position if peer is not None else 0.0, x_meas)
        if self.arch == "a":
            u_in = self.law.step(self.law_state, x_meas, xm, u_in_prev, n=n)
            mode = 0
        elif self.arch == "b":
            u_in = self.law.step(self.law_state, x_meas, f_meas, xm, u_in_prev, n=n)
            mode = self.law_state.mode
        else:
            fm = peer.force if peer is not None else 0.0
            age = tick - peer.sent_tick if peer is not None else 0
            u_in = self.law.step(self.law_state, [xm, x_meas], [fm, f_meas], u_in_prev, age, n=n)
            mode = 0
        # write: the voltage (clamped by the amplifier); u_in is what it effectively was after the clamp
        self.drive.command(u_in + self.u_mr)
        self.u = self.plant.step(self.state, u_in + self.u_mr, 0.0, 0.0, 0.0, xw, vw)
        self.u_in = self.u - self.u_mr
        self.f_hat = f_meas
        self.x_meas = x_meas
        self.seq += 1
        return PeerSample(self.seq, tick, x_meas, 0.0, f_meas, mode)
