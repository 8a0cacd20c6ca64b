"""The slave side: the slave device (RE-40), the environment (a wall, possibly moving), sensors and law.

``SlaveSide.step(tick, peer)`` is one read -> update -> write cycle without I/O (see master/side.py).
Architectures: (a) SMPC tracking ``alpha x_m``; (b) the SMHC reflex with +-``force_limit``; (c) the task law.
"""

from __future__ import annotations

import dataclasses

from common.bilateral import PeerSample, SlaveHybridLaw, SlavePositionLaw, TaskLaw
from common.environment import WallParams, evaluate
from common.observers import ForceObserver, ObserverParams, ObserverState
from common.params import Params, param
from common.plants import DCMotorParams, PlantState, dc_motor
from common.sensors import Encoder, EncoderParams
from common.smc import SMHCParams, SMPCParams, SMPEEParams, SlopeParams

# SMPC gains for the RE-40 with its 2000-count encoder (tuned on the default sweep scenario, see README):
# stiffer for pure position tracking (architecture a); softer inside the hybrid cascade, whose force loop
# runs through the position loop and limit-cycles with the stiffer set.
_PC = SMPCParams(c_per_s=100.0, slope=SlopeParams(d0_per_s=150.0), lam=0.03, deriv_cutoff_rad_s=400.0)
_PC_HYBRID = SMPCParams(c_per_s=60.0, slope=SlopeParams(d0_per_s=100.0), lam=0.03, deriv_cutoff_rad_s=400.0)


@dataclasses.dataclass(frozen=True)
class SlaveParams(Params):
    """Everything on the slave's side."""

    plant: DCMotorParams = param(factory=DCMotorParams, help="the slave device (RE-40, Table A.1)")
    encoder: EncoderParams = param(factory=EncoderParams, help="the slave's encoder")
    observer: ObserverParams = param(factory=ObserverParams, help="external torque observer (3.34-3.35)")
    wall: WallParams = param(factory=WallParams, help="the environment: a unilateral spring-damper wall")
    force_limit: float = param(0.03, unit="N·m", help="the reflex's contact force limit (architecture b)",
                               min=0.0, min_exclusive=True)
    position_law: SMPCParams = param(factory=lambda: _PC, help="SMPC tracking alpha x_m (architecture a)")
    hybrid: SMHCParams = param(factory=lambda: SMHCParams(position=_PC_HYBRID, estimator=SMPEEParams(
        d_per_s=2000.0, stiffness_estimate=200.0, margin_gain=0.2, margin_mode="loaded")), help="the SMHC reflex (architecture b)")


class SlaveSide:
    def __init__(self, p: SlaveParams, arch: str, dt_s: float, alpha: float = 1.0, task: TaskLaw | None = None):
        self.p = p
        self.arch = arch
        self.dt = dt_s
        mp = p.plant
        walls = (p.wall.spec(),) if p.wall.enabled else ()
        self.plant = dc_motor(mp, dt_s, walls=walls)
        self.state = PlantState()
        self.encoder = Encoder(p.encoder)
        self.observer = ForceObserver(p.observer, mp.inertia_kgm2, mp.viscous_nms_per_rad,
                                      mp.torque_constant_nm_per_a, dt_s)
        self.obs_state = ObserverState()
        lim = mp.current_limit_a
        if arch == "a":
            self.law = SlavePositionLaw(p.position_law, mp.inertia_kgm2, mp.torque_constant_nm_per_a, dt_s, -lim,
                                        lim, alpha)
        elif arch == "b":
            self.law = SlaveHybridLaw(p.hybrid, mp.inertia_kgm2, mp.torque_constant_nm_per_a, dt_s, -lim, lim,
                                      p.force_limit, alpha)
        elif arch == "c":
            if task is None:
                raise ValueError("architecture c needs the task law")
            self.law = task
        else:
            raise ValueError(f"unknown architecture {arch!r}")
        self.law_state = self.law.new_state()
        self.u = 0.0
        self.f_hat = 0.0
        self.seq = 0

    def wall_at(self, t: float) -> tuple[float, float]:
        return evaluate(self.p.wall.position, t)

    def contact_force(self, t: float) -> float:
        """True force on the environment at the current state (N·m)."""
        xw, vw = self.wall_at(t)
        return self.plant.contact_force(self.state, xw, vw)

    def step(self, tick: int, peer: PeerSample | None) -> PeerSample:
        t = tick * self.dt
        x_meas = self.encoder.read(self.state.x)
        f_hat = self.observer.step(self.obs_state, x_meas, self.u)
        xm = peer.position if peer is not None else 0.0
        if self.arch == "a":
            u = self.law.step(self.law_state, x_meas, xm)
            mode = 0
        elif self.arch == "b":
            u = self.law.step(self.law_state, x_meas, f_hat, xm)
            mode = self.law_state.mode
        else:
            fm = peer.force if peer is not None else 0.0
            age = tick - peer.sent_tick if peer is not None else 0
            u = self.law.step(self.law_state, [xm, x_meas], [fm, f_hat], None, age)
            mode = 0
        xw, vw = self.wall_at(t)
        self.u = self.plant.step(self.state, u, 0.0, 0.0, 0.0, xw, vw)
        self.f_hat = f_hat
        self.seq += 1
        return PeerSample(self.seq, tick, x_meas, 0.0, f_hat, mode)
