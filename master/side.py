"""The master side: the operator's hand, the master device (RE-40), its sensors and its bilateral law.

``MasterSide.step(tick, peer)`` is one read -> update -> write cycle without I/O: it takes the newest slave
sample received (or None before the first), measures, runs the law, advances the plant over one tick with
the input it applied and returns the sample to send. The same object runs in lockstep (experiments/lockstep)
and inside a real-time process.

Forces are on each side's environment: the master's environment is the operator's hand, so the force the
operator feels from the device is ``-F_m`` and the bilateral goal is ``F_m = -beta F_s`` (5.8).

Compiled (issue 10): the whole step is :func:`master_step_kernel` (and a missed tick :func:`master_hold_kernel`),
a ``common.jit.kernel`` of the side's parameter array ``side.P`` and state array ``side.S`` (layouts ``MP_*`` /
``MS_*`` below; each component's block offset is in ``P``), callable from other compiled code: a compiled
driver can step the side without Python. The hand's intent (a time function) is packed into ``P``
(:func:`common.environment.pack_trajectory`) and evaluated by the kernel. The component objects (``plant``,
``observer``, ``law``, ``drive``, ...) and their states (``state``, ``obs_state``, ``law_state``) stay
readable: the states are views of ``S``.
"""

from __future__ import annotations

import math

import numpy as np

from common.bilateral import MasterForceLaw, PeerSample, SideArrays, TaskLaw, master_force_step, task_step
from common.drive import (DR_P_SIZE, DR_S_SIZE, DR_U_CMD, Drive, drive_acted_k, drive_brake, drive_guard,
                          drive_resume, drive_stale, drive_trip_output, restart_law_k)
from common.environment import K_CONSTANT, TR_KIND, TR_OFFSET, pack_trajectory, trajectory_eval
from common.params import ConfigError
from common.device import DeviceBoundary
from common.jit import kernel
from common.observers import FO_P_SIZE, FO_S_SIZE, ForceObserver, ObserverState, force_observer_step
from common.plants import P_SIZE, S_SIZE, S_V, S_X, PlantState, dc_motor, plant_step
from common.sensors import Encoder, encoder_count_read
from common.sides import MasterParams  # noqa: F401  (re-exported: the side builds from it)

ARCH_CODES = {"a": 0, "b": 1, "c": 2}

#: P header: architecture code, dt, encoder resolution and phase, then the offsets of the component blocks
#: (plant, observer, law, drive, hand intent trajectory), and the hand's release: the plant without the hand's
#: coupling (the device after the operator lets go) and the release time (s; negative: never)
(MP_ARCH, MP_DT, MP_ENC_RES, MP_ENC_PHASE, MP_O_PLANT, MP_O_OBS, MP_O_LAW, MP_O_DRIVE, MP_O_HAND, MP_O_HAND_N,
 MP_OS_PLANT, MP_OS_OBS, MP_OS_LAW, MP_OS_LAW_N, MP_OS_DRIVE, MP_O_PLANT_FREE, MP_RELEASE_S, MP_B_V,
 MP_V_A, MP_EXT) = range(20)
MP_HDR = 20
#: the velocity estimate behind the virtual damping: the encoder's difference low-passed at this cutoff
VELOCITY_CUTOFF_HZ = 50.0
#: S header: the current applied last tick, the last f_hat and x_meas, the sequence number, and the restart
#: request of :meth:`MasterSide.restart_law` (flag, input), the velocity estimate, and an external device's
#: reading of this tick (position, velocity: common/device.py); then the component states
MS_U, MS_F_HAT, MS_X_MEAS, MS_SEQ, MS_RESTART, MS_RESTART_U, MS_V, MS_X_PREV, MS_EXT_X, MS_EXT_V = range(10)
MS_HDR = 10


@kernel
def master_restart_law_k(P, S):
    """:meth:`MasterSide.restart_law` in the step (see :func:`slave.side.slave_restart_law_k`): the law's state
    afresh, its first step from the input the drive applied, over one tick."""
    restart_law_k(S, int(P[MP_OS_LAW]), int(P[MP_OS_LAW_N]), MS_RESTART, MS_RESTART_U, MS_U, int(P[MP_OS_DRIVE]))


@kernel
def master_plant_offset(P, t):
    """Where the plant's parameters start at time ``t``: the device held by the hand, or after the operator let
    go (``release_s``) the same device free of the hand's spring and damper."""
    r = P[MP_RELEASE_S]
    return int(P[MP_O_PLANT_FREE]) if r >= 0.0 and t >= r else int(P[MP_O_PLANT])


@kernel(forceinline=True)
def master_device_read(P, S):
    """The device boundary, read (common/device.py): the master's position as its encoder counts it, from the
    simulated plant, or (``P[MP_EXT]``, a side driven by :class:`common.device.DeviceSide`) the reading the
    device gave this tick."""
    if P[MP_EXT] != 0.0:
        return S[MS_EXT_X]
    return encoder_count_read(P[MP_ENC_RES], P[MP_ENC_PHASE], S[int(P[MP_OS_PLANT]) + S_X])


@kernel(forceinline=True)
def master_device_velocity(P, S):
    """The velocity the drive brakes on: the simulated plant's, or the external device's reading."""
    return S[MS_EXT_V] if P[MP_EXT] != 0.0 else S[int(P[MP_OS_PLANT]) + S_V]


@kernel(forceinline=True)
def master_device_write(P, S, tick, u):
    """The device boundary, written: the current ``u`` to the simulated plant, which moves against the
    operator's hand (its intent at this tick's time); returns the current applied. An external device
    (``P[MP_EXT]``): ``u`` is returned as it is, and :class:`common.device.DeviceSide` writes it to the device
    and stores what the device applied."""
    if P[MP_EXT] != 0.0:
        return u
    t = tick * P[MP_DT]
    op, ps = master_plant_offset(P, t), int(P[MP_OS_PLANT])
    o = int(P[MP_O_HAND])
    xh, vh = trajectory_eval(P[o:o + int(P[MP_O_HAND_N])], t)
    return plant_step(P[op:op + P_SIZE], S[ps:ps + S_SIZE], u, 0.0, xh, vh, 0.0, 0.0, 0.0, 0.0)


@kernel
def master_velocity(P, S, x_meas):
    """The device's velocity from its encoder, low-passed (:data:`VELOCITY_CUTOFF_HZ`), updated every tick
    (stepped or missed); the first tick starts it at rest."""
    if S[MS_SEQ] == 0.0 and S[MS_V] == 0.0 and S[MS_X_PREV] == 0.0:
        S[MS_X_PREV] = x_meas
    a = P[MP_V_A]
    S[MS_V] = a * S[MS_V] + (1.0 - a) * (x_meas - S[MS_X_PREV]) / P[MP_DT]
    S[MS_X_PREV] = x_meas
    return S[MS_V]


@kernel
def master_step_kernel(P, S, tick, peer_position, peer_force, peer_age_ticks, has_peer):
    """One master tick (read -> update -> write, no I/O); returns ``(x_meas, f_hat, mode)`` (mode 0).

    ``peer_*``: the newest slave sample (``has_peer`` False before the first); ``peer_age_ticks``: this tick
    minus its send tick."""
    o, so = int(P[MP_O_OBS]), int(P[MP_OS_OBS])
    obs_p, obs_s = P[o:o + FO_P_SIZE], S[so:so + FO_S_SIZE]
    o = int(P[MP_OS_DRIVE])
    drive_s = S[o:o + DR_S_SIZE]
    o, nl = int(P[MP_O_LAW]), int(P[MP_OS_LAW])
    law_p, law_s = P[o:], S[nl:nl + int(P[MP_OS_LAW_N])]
    # read: the encoder, and the observer (3.34)-(3.35) with the current applied over the last tick
    x_meas = master_device_read(P, S)
    f_hat = force_observer_step(obs_p, obs_s, x_meas, S[MS_U])
    v_meas = master_velocity(P, S, x_meas)
    od = int(P[MP_O_DRIVE])
    tripped = drive_guard(P[od:od + DR_P_SIZE], drive_s, x_meas, tick)
    # update: ticks since the law's last step, and the input it resumes from (its own unless restarted: after
    # the overload safe state, or when the drive's watchdog acted on the ticks the loop missed)
    if drive_acted_k(P, int(P[MP_O_DRIVE]), drive_s) and S[MS_RESTART] == 0.0:
        master_restart_law_k(P, S)
    n = drive_resume(drive_s, tick)
    has_u_prev = S[MS_RESTART] != 0.0
    u_prev = S[MS_RESTART_U]
    S[MS_RESTART] = 0.0
    if int(P[MP_ARCH]) == 2:
        xs, fs = (peer_position, peer_force) if has_peer else (0.0, 0.0)
        age = peer_age_ticks if has_peer else 0
        n_peers = int(law_p[0])
        xin = law_s[law_s.size - 2 * n_peers:law_s.size - n_peers]
        fin = law_s[law_s.size - n_peers:]
        xin[0], xin[1] = x_meas, xs
        fin[0], fin[1] = f_hat, fs
        u = task_step(law_p, law_s, xin, fin, has_u_prev, u_prev, float(age), math.inf, 0.0, False, 0.0, n)
    else:
        fs = peer_force if has_peer else 0.0
        u = master_force_step(law_p, law_s, f_hat, fs, has_u_prev, u_prev, n,      # SMFC (3.32)
                              P[MP_B_V] * v_meas)
    # write: the current to the device (simulated: the plant, which moves against the operator's hand)
    drive_s[DR_U_CMD] = u
    if tripped:     # the drive's overspeed trip latched: it brakes whatever the law commands
        u = drive_trip_output(P[od:od + DR_P_SIZE], master_device_velocity(P, S))
    S[MS_U] = master_device_write(P, S, tick, u)
    S[MS_F_HAT], S[MS_X_MEAS] = f_hat, x_meas
    S[MS_SEQ] += 1.0
    return x_meas, f_hat, 0


@kernel
def master_hold_kernel(P, S, tick, brake):
    """A missed tick (:meth:`MasterSide.hold_step`): sensors keep sampling, the drive holds, brakes or coasts."""
    o, so = int(P[MP_O_OBS]), int(P[MP_OS_OBS])
    o2 = int(P[MP_O_DRIVE])
    ds = int(P[MP_OS_DRIVE])
    drive_p, drive_s = P[o2:o2 + DR_P_SIZE], S[ds:ds + DR_S_SIZE]
    x_meas = master_device_read(P, S)
    S[MS_X_MEAS] = x_meas
    master_velocity(P, S, x_meas)
    S[MS_F_HAT] = force_observer_step(P[o:o + FO_P_SIZE], S[so:so + FO_S_SIZE], x_meas, S[MS_U])
    tripped = drive_guard(drive_p, drive_s, x_meas, tick)
    v = master_device_velocity(P, S)
    if tripped:     # latched: dynamic braking, and none of the watchdog's bookkeeping (its counters are its own)
        u = drive_trip_output(drive_p, v)
    elif brake:
        u = drive_brake(drive_p, drive_s, v)
    else:
        u = drive_stale(drive_p, drive_s, v)
    S[MS_U] = master_device_write(P, S, tick, u)


def _view(i, conv=float):
    return property(lambda self: conv(self.S[i]), lambda self, val: self.S.__setitem__(i, val))


class MasterSide(DeviceBoundary):
    def __init__(self, p: MasterParams, arch: str, dt_s: float, beta: float = 1.0,
                 task: TaskLaw | None = None):
        self._args = (p, arch, dt_s, beta, task)     # rebuilt(): the same side afresh
        self.p = p
        self.arch = arch
        self.dt = dt_s
        mp = p.plant
        self.plant = dc_motor(mp, dt_s, p.hand.stiffness, p.hand.damping)
        self.plant_free = dc_motor(mp, dt_s)        # after the operator lets go (p.hand.release_s)
        self.encoder = Encoder(p.encoder)
        self.observer = ForceObserver(p.observer, mp.inertia_kgm2, mp.viscous_nms_per_rad,
                                      mp.torque_constant_nm_per_a, dt_s)
        if arch in ("a", "b"):
            self.law = MasterForceLaw(p.force_law, mp.inertia_kgm2, mp.torque_constant_nm_per_a, dt_s,
                                      -mp.current_limit_a, mp.current_limit_a, beta)
        elif arch == "c":
            if task is None:
                raise ValueError("architecture c needs the task law")
            self.law = task
        else:
            raise ValueError(f"unknown architecture {arch!r}")
        law_size = self.law.new_state().s.size
        arr = SideArrays(MP_HDR, {"plant": S_SIZE, "obs": FO_S_SIZE, "law": law_size, "drive": DR_S_SIZE}, MS_HDR)
        self.S = arr.S
        self.state = PlantState(s=arr.state("plant"))
        self.obs_state = ObserverState(s=arr.state("obs"))
        self._law_s = arr.state("law")
        self.law_state = self.law.new_state(s=self._law_s)
        if self._law_s.any():
            raise ValueError(f"{type(self.law).__name__}: a new law state must be all zeros (restart_law_k "
                             f"restarts a law by zeroing its block)")
        # the drive (common/drive.py): its command watchdog, and the law's elapsed ticks between steps
        self.drive = Drive(p.drive, dt_s, mp.torque_constant_nm_per_a, mp.current_limit_a, S=arr.state("drive"))
        hand = pack_trajectory(p.hand.intent)
        self.P = arr.build_p({
            MP_ARCH: ARCH_CODES[arch], MP_DT: dt_s, MP_ENC_RES: self.encoder.res, MP_ENC_PHASE: self.encoder.phase,
            MP_O_PLANT: arr.param(self.plant.P), MP_O_OBS: arr.param(self.observer.P),
            MP_O_DRIVE: arr.param(self.drive.P), MP_O_HAND: arr.param(hand), MP_O_HAND_N: hand.size,
            MP_O_PLANT_FREE: arr.param(self.plant_free.P),
            MP_RELEASE_S: -1.0 if p.hand.release_s is None else float(p.hand.release_s),
            MP_B_V: p.virtual_damping_nms_per_rad if arch in ("a", "b") else 0.0,
            MP_V_A: math.exp(-2.0 * math.pi * VELOCITY_CUTOFF_HZ * dt_s),
            MP_O_LAW: arr.param(self.law.P),      # last: the law's block runs to the end of P
            MP_OS_PLANT: arr.s_offset("plant"), MP_OS_OBS: arr.s_offset("obs"), MP_OS_LAW: arr.s_offset("law"),
            MP_OS_LAW_N: law_size, MP_OS_DRIVE: arr.s_offset("drive")})
        # the hand's packed intent inside P: what the step reads each tick, and what a live operator writes
        # (set_hand_anchor); hand_force_on_device reads it too, so the recorded force is the one the plant felt
        o = int(self.P[MP_O_HAND])
        self._hand = self.P[o:o + hand.size]
        # compile (cold cache) or load the step kernels now, on a copy of the state, never inside a loop
        master_step_kernel(self.P, self.S.copy(), 0, 0.0, 0.0, 0, False)
        master_hold_kernel(self.P, self.S.copy(), 0, False)

    @property
    def hand_anchor(self) -> float:
        """Where the hand holds the master now (a constant intent's value: the live operator's anchor)."""
        return float(self._hand[TR_OFFSET])

    def set_hand_anchor(self, x: float) -> None:
        """Move the hand's anchor (rad) for a person at the controls (:mod:`teleop.operator`): the next tick's
        hand force pulls the device toward it. Only for a constant intent (``master.hand.intent.kind =
        "constant"``): a scripted waveform is not overridden."""
        if int(self._hand[TR_KIND]) != K_CONSTANT:
            raise ConfigError("a live operator needs master.hand.intent.kind = \"constant\" (the anchor it moves); "
                              f"this scenario's intent is {self.p.hand.intent.kind!r}")
        x = float(x)
        if not math.isfinite(x):
            raise ConfigError(f"hand anchor: must be a finite number of rad, got {x!r}")
        self._hand[TR_OFFSET] = x

    u = _view(MS_U)            # the current the motor got last tick
    f_hat = _view(MS_F_HAT)
    x_meas = _view(MS_X_MEAS)
    seq = _view(MS_SEQ, int)

    #: the device boundary (common.device.DeviceBoundary)
    DEVICE_SLOTS = (MP_EXT, MS_EXT_X, MS_EXT_V, (MS_U,))
    position_unit = "rad"

    @property
    def current_limit_a(self) -> float:
        """The most current the law and the drive command (A): the plant's amplifier limit."""
        return float(self.p.plant.current_limit_a)

    def device_reading(self) -> tuple[float, float]:
        """The simulated device read (:class:`common.device.SimulatedDevice`): the encoder's position (rad) and
        the plant's velocity (rad/s)."""
        return float(master_device_read(self.P, self.S)), float(master_device_velocity(self.P, self.S))

    def device_apply(self, tick: int, u: float) -> float:
        """The simulated device written: the current ``u`` (A) to the plant against the hand over one tick;
        returns the current applied."""
        return float(master_device_write(self.P, self.S, int(tick), float(u)))

    def hand_force_on_device(self, t: float) -> float:
        """True force of the hand on the device (N·m): what the operator pushes with (0 once it let go)."""
        h = self.p.hand
        if h.release_s is not None and t >= h.release_s:
            return 0.0
        xh, vh = trajectory_eval(self._hand, float(t))
        return h.stiffness * (xh - self.state.x) + h.damping * (vh - self.state.v)

    def true_force(self, t: float) -> float:
        """True force of the master on its environment (the hand), N·m: the operator feels its opposite."""
        return -self.hand_force_on_device(t)

    def place_at(self, tick: int) -> None:
        """Put the simulated device where the operator's hand holds it at ``tick``, at rest relative to it.

        A process that starts (or restarts) mid-run would otherwise begin with its simulated device at 0,
        away from the hand: the first ticks would then render the hand's spring as a large force and command
        the slave from 0. A real master device is wherever the operator's hand has it, so the simulation
        starts there, with the encoder and observer seeded at that position (no derivative kick)."""
        xh, vh = trajectory_eval(self._hand, tick * self.dt)
        self.state.x, self.state.v = float(xh), float(vh)
        self.x_meas = self.encoder.read(self.state.x)
        self.S[MS_X_PREV], self.S[MS_V] = self.x_meas, 0.0
        self.obs_state = ObserverState(self.x_meas, s=self.obs_state.s)
        self.f_hat = 0.0

    def hold_step(self, tick: int, brake: bool = False) -> None:
        """A tick the loop missed (overrun): the plant moves on as hardware would, with the held current until
        the drive's command watchdog fires, then braking or coasting (common/drive.py); the encoder and
        observer keep sampling so the observer's differences stay one tick wide. ``brake``: a tick on which
        the side runs no law (its node's overload safe state): the drive brakes at once."""
        master_hold_kernel(self.P, self.S, int(tick), bool(brake))

    def restart_law(self) -> None:
        """After the overload safe state (and, from the step itself, after the drive's watchdog acted): the
        law's next step starts from a fresh state and the input the drive applied (bumpless: no stale
        accumulated command, no old sliding variable)."""
        master_restart_law_k(self.P, self.S)

    def step(self, tick: int, peer: PeerSample | None) -> PeerSample:
        if peer is None:
            x_meas, f_hat, _ = master_step_kernel(self.P, self.S, int(tick), 0.0, 0.0, 0, False)
        else:
            x_meas, f_hat, _ = master_step_kernel(self.P, self.S, int(tick), float(peer.position), float(peer.force),
                                                  int(tick - peer.sent_tick), True)
        return PeerSample(int(self.S[MS_SEQ]), tick, float(x_meas), 0.0, float(f_hat))
