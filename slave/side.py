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

import numpy as np

from common.bilateral import PeerSample, SlaveHybridLaw, SlavePositionLaw, TaskLaw
from common.environment import WallParams, constant, evaluate
from common.observers import ForceObserver, ObserverParams, ObserverState
from common.params import Params, param
from common.plants import DCMotorParams, PEAParams, PEAPlant, PlantState, dc_motor, pea_mechanics
from common.sensors import Encoder, EncoderParams, NoisySensor, NoisySensorParams
from common.smc import SMHCParams, SMMRC, SMMRCParams, SMPCParams, SMPEEParams, SlopeParams

PLANT_KINDS = ("re40", "pea")

# SMPC gains for the RE-40 with its 2000-count encoder (tuned on the default sweep scenario, see README):
# stiffer for pure position tracking (architecture a); softer inside the hybrid cascade, whose force loop
# runs through the position loop and limit-cycles with the stiffer set.
_PC = SMPCParams(c_per_s=100.0, slope=SlopeParams(d0_per_s=150.0), lam=0.03, deriv_cutoff_rad_s=400.0)
_PC_HYBRID = SMPCParams(c_per_s=60.0, slope=SlopeParams(d0_per_s=100.0), lam=0.03, deriv_cutoff_rad_s=400.0)

#: Wall stiffness the PEA hybrid defaults are scaled for (N/m): a stiff load cell / sample, 12.5x the PEA's own
#: 8e6 N/m, so that nanometre motions give forces the load cell resolves (the scaled experiments move the tip
#: by tens of nm; see experiments/ch5_scaled.py).
PEA_WALL_STIFFNESS = 1.0e8

#: SMPC (3.19) for the PEA (= experiments/pea_presets.PEA_SMPC).
PEA_PC = SMPCParams(c_per_s=1.5e5, slope=SlopeParams(kind="none", d0_per_s=1.0e5), lam=1.0,
                    deriv_cutoff_rad_s=3000.0)

#: SMMRC (3.51) dictating the nominal model (A.2.11) to the hysteretic PEA (= pea_presets.PEA_SMMRC).
PEA_MRC = SMMRCParams(c_per_s=1.0e9, d_per_s=1.0e5, lam=1.0, deriv_cutoff_rad_s=3000.0,
                      use_contact_force=True, limit_v=60.0)


def pea_hybrid(wall_stiffness: float = PEA_WALL_STIFFNESS, margin_mode: str = "loaded") -> SMHCParams:
    """The PEA's SMHC (chapter 4's tuning, experiments/ch4.PEA_SMPEE) scaled to the wall stiffness (N/m)."""
    return SMHCParams(position=PEA_PC, estimator=SMPEEParams(
        d_per_s=1000.0, stiffness_estimate=10.0 * wall_stiffness, sigma_dot_cutoff_rad_s=300.0,
        margin_gain=0.1 / wall_stiffness, margin_mode=margin_mode))


@dataclasses.dataclass(frozen=True)
class SlaveParams(Params):
    """Everything on the slave's side. The ``wall`` and ``force_limit`` are in the slave's units: rad and
    N·m/rad, N·m for the RE-40; m and N/m, N for the PEA (see :func:`pea_slave` for PEA defaults)."""

    plant_kind: str = param("re40", help="the slave device: re40 (A.3) | pea (A.4, scaled experiments)",
                            choices=PLANT_KINDS)
    plant: DCMotorParams = param(factory=DCMotorParams, help="the slave device (RE-40, Table A.1)")
    encoder: EncoderParams = param(factory=EncoderParams, help="the slave's encoder")
    observer: ObserverParams = param(factory=ObserverParams, help="external torque observer (3.34-3.35)")
    wall: WallParams = param(factory=WallParams, help="the environment: a unilateral spring-damper wall")
    force_limit: float = param(0.03, unit="N·m (re40) or N (pea)",
                               help="the reflex's contact force limit (architecture b)", min=0.0, min_exclusive=True)
    position_law: SMPCParams = param(factory=lambda: _PC, help="SMPC tracking alpha x_m (architecture a)")
    hybrid: SMHCParams = param(factory=lambda: SMHCParams(position=_PC_HYBRID, estimator=SMPEEParams(
        d_per_s=2000.0, stiffness_estimate=200.0, margin_gain=0.2, margin_mode="loaded")), help="the SMHC reflex (architecture b)")
    # -- the PEA slave (plant_kind = "pea") --
    pea: PEAParams = param(factory=PEAParams, help="the PEA slave (Table A.2, Bouc-Wen hysteresis on)")
    strain_gauge: NoisySensorParams = param(factory=lambda: NoisySensorParams(noise_std=0.1e-9, seed=11),
                                            help="the PEA's strain gauge (m); 0.1 nm noise (THESIS-NOTES)")
    load_cell: NoisySensorParams = param(factory=lambda: NoisySensorParams(noise_std=2e-3, seed=12),
                                         help="the load cell against the PEA's tip (N, force on the environment)")
    pea_smmrc: SMMRCParams = param(factory=lambda: PEA_MRC, help="SMMRC (3.51) dictating the nominal PEA")
    pea_use_smmrc: bool = param(True, help="run the SMMRC under the PEA's law (Section 4.4 does)")
    pea_position_law: SMPCParams = param(factory=lambda: PEA_PC, help="PEA SMPC tracking alpha x_m (a)")
    pea_hybrid: SMHCParams = param(factory=pea_hybrid,
                                   help="PEA SMHC reflex (b); its estimator is scaled to PEA_WALL_STIFFNESS")
    pea_task_damping_estimate: float = param(5.0, unit="N·s/m",
                                             help="b_hat of the PEA's environment in B_t's force row (c)",
                                             min=0.0, min_exclusive=True)

    def law_plant(self) -> tuple[float, float, float, float]:
        """What the laws invert and clip to: ``(mass, input_gain, u_min, u_max)`` of the nominal slave."""
        if self.plant_kind == "pea":
            mech = pea_mechanics(self.pea)
            return mech.mass, mech.input_gain, mech.u_min, mech.u_max
        mp = self.plant
        return mp.inertia_kgm2, mp.torque_constant_nm_per_a, -mp.current_limit_a, mp.current_limit_a


def pea_slave(wall: WallParams | None = None, force_limit: float = 1.0, **kw) -> SlaveParams:
    """A PEA slave with its defaults; the hybrid estimator is rescaled to ``wall``'s stiffness."""
    if wall is None:
        wall = WallParams(side=1, stiffness=PEA_WALL_STIFFNESS, damping=0.0, position=constant(10e-9))
    kw.setdefault("pea_hybrid", pea_hybrid(wall.stiffness if wall.stiffness > 0 else PEA_WALL_STIFFNESS))
    return SlaveParams(plant_kind="pea", wall=wall, force_limit=force_limit, **kw)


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
        if arch == "a":
            self.law = SlavePositionLaw(pos_law, mass, gain, dt_s, lo, hi, alpha)
        elif arch == "b":
            self.law = SlaveHybridLaw(hyb_law, mass, gain, dt_s, lo, hi, p.force_limit, alpha)
        elif arch == "c":
            if task is None:
                raise ValueError("architecture c needs the task law")
            self.law = task
        else:
            raise ValueError(f"unknown architecture {arch!r}")
        self.law_state = self.law.new_state()
        self.f_hat = 0.0
        self.seq = 0

    def wall_at(self, t: float) -> tuple[float, float]:
        return evaluate(self.p.wall.position, t)

    def contact_force(self, t: float) -> float:
        """True force on the environment at the current state (N·m for the RE-40, N for the PEA)."""
        xw, vw = self.wall_at(t)
        return self.plant.contact_force(self.state, xw, vw)

    def step(self, tick: int, peer: PeerSample | None) -> PeerSample:
        if self.pea:
            return self._step_pea(tick, peer)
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
        self.u_in = self.u
        self.f_hat = f_hat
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
        if self.mrc is not None:
            self.u_mr = self.mrc.step(self.mrc_state, u_in_prev, x_meas, f_meas)
        xm = peer.position if peer is not None else 0.0
        if self.arch == "a":
            u_in = self.law.step(self.law_state, x_meas, xm, u_in_prev)
            mode = 0
        elif self.arch == "b":
            u_in = self.law.step(self.law_state, x_meas, f_meas, xm, u_in_prev)
            mode = self.law_state.mode
        else:
            fm = peer.force if peer is not None else 0.0
            age = tick - peer.sent_tick if peer is not None else 0
            u_in = self.law.step(self.law_state, [xm, x_meas], [fm, f_meas], u_in_prev, age)
            mode = 0
        # write: the voltage (clamped by the amplifier); u_in is what it effectively was after the clamp
        self.u = self.plant.step(self.state, u_in + self.u_mr, 0.0, 0.0, 0.0, xw, vw)
        self.u_in = self.u - self.u_mr
        self.f_hat = f_meas
        self.seq += 1
        return PeerSample(self.seq, tick, x_meas, 0.0, f_meas, mode)
