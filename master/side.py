"""The master side: the operator's hand, the master device (RE-40), its sensors and its bilateral law.

``MasterSide.step(tick, peer)`` is one read -> update -> write cycle without I/O: it takes the newest slave
sample received (or None before the first), measures, runs the law, advances the plant over one tick with
the input it applied and returns the sample to send. The same object runs in lockstep (experiments/lockstep)
and, later, inside a real-time process.

Forces are on each side's environment: the master's environment is the operator's hand, so the force the
operator feels from the device is ``-F_m`` and the bilateral goal is ``F_m = -beta F_s`` (5.8).
"""

from __future__ import annotations

from common.bilateral import MasterForceLaw, PeerSample, TaskLaw
from common.drive import Drive
from common.environment import evaluate
from common.observers import ForceObserver, ObserverState
from common.sides import MasterParams  # noqa: F401  (re-exported: the side builds from it)
from common.plants import PlantState, dc_motor
from common.sensors import Encoder


class MasterSide:
    def __init__(self, p: MasterParams, arch: str, dt_s: float, beta: float = 1.0,
                 task: TaskLaw | None = None):
        self.p = p
        self.arch = arch
        self.dt = dt_s
        mp = p.plant
        self.plant = dc_motor(mp, dt_s, p.hand.stiffness, p.hand.damping)
        self.state = PlantState()
        self.encoder = Encoder(p.encoder)
        self.observer = ForceObserver(p.observer, mp.inertia_kgm2, mp.viscous_nms_per_rad,
                                      mp.torque_constant_nm_per_a, dt_s)
        self.obs_state = ObserverState()
        if arch in ("a", "b"):
            self.law = MasterForceLaw(p.force_law, mp.inertia_kgm2, mp.torque_constant_nm_per_a, dt_s,
                                      -mp.current_limit_a, mp.current_limit_a, beta)
        elif arch == "c":
            if task is None:
                raise ValueError("architecture c needs the task law")
            self.law = task
        else:
            raise ValueError(f"unknown architecture {arch!r}")
        self.law_state = self.law.new_state()
        self.u = 0.0          # the current the motor got last tick
        # the drive (common/drive.py): its command watchdog, and the law's elapsed ticks between steps
        self.drive = Drive(p.drive, dt_s, mp.torque_constant_nm_per_a, mp.current_limit_a)
        self._restart_from: float | None = None   # set by restart_law: the next step starts afresh from it
        self.f_hat = 0.0
        self.x_meas = 0.0
        self.seq = 0

    def hand_force_on_device(self, t: float) -> float:
        """True force of the hand on the device (N·m): what the operator pushes with."""
        h = self.p.hand
        xh, vh = evaluate(h.intent, t)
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
        xh, vh = evaluate(self.p.hand.intent, tick * self.dt)
        self.state.x, self.state.v = float(xh), float(vh)
        self.x_meas = self.encoder.read(self.state.x)
        self.obs_state = ObserverState(self.x_meas)
        self.f_hat = 0.0

    def hold_step(self, tick: int, brake: bool = False) -> None:
        """A tick the loop missed (overrun): the plant moves on as hardware would, with the held current until
        the drive's command watchdog fires, then braking or coasting (common/drive.py); the encoder and
        observer keep sampling so the observer's differences stay one tick wide. ``brake``: a tick on which
        the side runs no law (its node's overload safe state): the drive brakes at once."""
        self.x_meas = self.encoder.read(self.state.x)
        self.f_hat = self.observer.step(self.obs_state, self.x_meas, self.u)
        u = self.drive.brake(self.state.v) if brake else self.drive.stale(self.state.v)
        xh, vh = evaluate(self.p.hand.intent, tick * self.dt)
        self.u = self.plant.step(self.state, u, 0.0, xh, vh)

    def restart_law(self) -> None:
        """After the overload safe state: the law's next step starts from a fresh state and the input the
        drive applied (bumpless: no stale accumulated command, no old sliding variable)."""
        self.law_state = self.law.new_state()
        self._restart_from = self.u
        self.drive.restarts += 1
        self.drive.last_step_tick = None     # a fresh law: its first step spans one tick, not the safe state

    def step(self, tick: int, peer: PeerSample | None) -> PeerSample:
        t = tick * self.dt
        x_meas = self.encoder.read(self.state.x)
        f_hat = self.observer.step(self.obs_state, x_meas, self.u)
        # ticks since the law's last step (its derivatives use the real elapsed time), and the input it resumes
        # from: None (its own last command: the thesis law bit for bit) unless restart_law() was called
        n = self.drive.resume(tick)
        u_prev = self._restart_from
        self._restart_from = None
        if self.arch == "c":
            xs, fs = (peer.position, peer.force) if peer is not None else (0.0, 0.0)
            age = tick - peer.sent_tick if peer is not None else 0
            u = self.law.step(self.law_state, [x_meas, xs], [f_hat, fs], u_prev, age, n=n)
        else:
            fs = peer.force if peer is not None else 0.0
            u = self.law.step(self.law_state, f_hat, fs, u_prev, n)
        xh, vh = evaluate(self.p.hand.intent, t)
        self.drive.command(u)
        self.u = self.plant.step(self.state, u, 0.0, xh, vh)
        self.f_hat, self.x_meas = f_hat, x_meas
        self.seq += 1
        return PeerSample(self.seq, tick, x_meas, 0.0, f_hat)
