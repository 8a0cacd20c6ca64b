"""The parameters of each side (master and slave), below both so each process and the lockstep runner share them.

``MasterParams``: the operator's hand, the master device (RE-40), its encoder, observer and force law.
``SlaveParams``: the slave device (RE-40 or PEA), its sensors, its environment (a wall) and its laws, with the
tuned gains. The sides themselves (``master.side.MasterSide``, ``slave.side.SlaveSide``) build from these.

PEA gains (tuned in ``experiments/pea_presets.py`` and ``experiments/ch4.py`` on the same plant, sensors and
1e-4 s period; see their docstrings for the loop-gain arithmetic): the SMPC (3.19) ``C = 1.5e5 1/s,
D = 1e5 1/s, lambda = 1``, derivative low-pass 3000 rad/s, used by (a) and inside the SMHC of (b); the SMMRC
``C = 1e9 1/s, D = 1e5 1/s, |u_mr| <= 60 V``; the SMPEE (4.12) of the SMHC scaled to the wall stiffness
``K_e`` it was tuned for: ``K_hat = 10 K_e``, ``D_f = 1000 1/s``, margin cap ``k_b = 0.1 / K_e`` (``"loaded"``:
inactive while the slave is unloaded). A scenario with another wall stiffness should rescale them with
:func:`pea_hybrid`.
"""

from __future__ import annotations

import dataclasses

from common.drive import DriveParams

#: the master's overspeed trip: the operator sets the master's speed, and the scaled PEA scenario (5.7-5.9)
#: moves it at up to 46 rad/s (its 35 rad stroke at 0.42 Hz); the slave's default (30 rad/s) guards the
#: environment
MASTER_TRIP_SPEED_RAD_S = 100.0
from common.environment import HandParams, WallParams, constant
from common.observers import ObserverParams
from common.params import ConfigError, Params, param
from common.plants import DCMotorParams, PEAParams, pea_mechanics
from common.sensors import EncoderParams, NoisySensorParams
from common.smc import SMFCParams, SMHCParams, SMMRCParams, SMPCParams, SMPEEParams, SlopeParams


#: the master's virtual damping (N·m·s/rad): J / 0.1 s for the RE-40 (1.35e-5 kg m²), so a free master stops
#: with a ~0.1 s time constant instead of coasting for J/c = 5.2 s; on the operator's hand it is 0.06 mN·m at
#: the default approach (0.42 rad/s)
DEFAULT_VIRTUAL_DAMPING = 1.35e-4


@dataclasses.dataclass(frozen=True)
class MasterParams(Params):
    """Everything on the master's side."""

    plant: DCMotorParams = param(factory=DCMotorParams, help="the master device (RE-40, Table A.1)")
    encoder: EncoderParams = param(factory=EncoderParams, help="the master's encoder")
    observer: ObserverParams = param(factory=ObserverParams, help="external torque observer (3.34-3.35)")
    hand: HandParams = param(factory=HandParams, help="the operator's hand and what it intends")
    drive: DriveParams = param(factory=lambda: DriveParams(trip_speed_rad_s=MASTER_TRIP_SPEED_RAD_S),
                               help="the master's servo amplifier: command watchdog, overspeed trip "
                                    "(common/drive.py)")
    force_law: SMFCParams = param(factory=lambda: SMFCParams(d_per_s=300.0, damping_estimate=0.5, lam=1.0,
                                                             sigma_dot_cutoff_rad_s=300.0),
                                  help="SMFC tracking -beta F_s (architectures a, b)")
    virtual_damping_nms_per_rad: float = param(
        DEFAULT_VIRTUAL_DAMPING, unit="N·m·s/rad", min=0.0, max=1.0,
        help="architectures a, b: a virtual damper in the rendered force (F_ref = -beta F_s - b_v v_m, v_m the "
             "encoder's velocity low-passed at 50 Hz). Beyond the thesis: with no hand on the device the SMFC's "
             "force estimate no longer depends on the current, so without it a master the operator lets go of "
             "keeps its last current and runs away; 0: the thesis's law")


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
    N·m/rad, N·m for the RE-40; m and N/m, N for the PEA (see :func:`pea_slave` for PEA defaults). The
    workspace and velocity limits (enforced by ``slave.side.limit_reference``) carry their device and unit
    in their names; setting the other device's is an error."""

    plant_kind: str = param("re40", help="the slave device: re40 (A.3) | pea (A.4, scaled experiments)",
                            choices=PLANT_KINDS)
    plant: DCMotorParams = param(factory=DCMotorParams, help="the slave device (RE-40, Table A.1)")
    encoder: EncoderParams = param(factory=EncoderParams, help="the slave's encoder")
    observer: ObserverParams = param(factory=ObserverParams, help="external torque observer (3.34-3.35)")
    wall: WallParams = param(factory=WallParams, help="the environment: a unilateral spring-damper wall")
    drive: DriveParams = param(factory=DriveParams, help="the slave's servo amplifier: command watchdog, "
                                                         "overspeed and travel trips (common/drive.py)")
    force_limit: float = param(0.03, unit="N·m (re40) or N (pea)",
                               help="the reflex's contact force limit (architecture b)", min=0.0, min_exclusive=True)
    position_law: SMPCParams = param(factory=lambda: _PC, help="SMPC tracking alpha x_m (architecture a)")
    hybrid: SMHCParams = param(factory=lambda: SMHCParams(position=_PC_HYBRID, estimator=SMPEEParams(
        d_per_s=2000.0, stiffness_estimate=200.0, margin_gain=0.2, margin_mode="loaded")), help="the SMHC reflex (architecture b)")
    # -- the PEA slave (plant_kind = "pea") --
    pea: PEAParams = param(factory=PEAParams, help="the PEA slave (Table A.2, Bouc-Wen hysteresis on)")
    strain_gauge: NoisySensorParams = param(factory=lambda: NoisySensorParams(noise_std=0.1e-9, seed=11),
                                            help="the PEA's strain gauge (m); 0.1 nm noise (docs/thesis-interpretation.md)")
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
    # -- the slave's own limits on what it is told to track (enforced on the slave, whatever the master
    #    sends; unset = no limit). One set per device, in its units. --
    workspace_min_rad: float | None = param(None, unit="rad", help="re40: lowest position reference the "
                                            "slave tracks (the reference alpha x_m is clamped into the workspace)")
    workspace_max_rad: float | None = param(None, unit="rad", help="re40: highest position reference the slave "
                                            "tracks")
    velocity_limit_rad_s: float | None = param(None, unit="rad/s", help="re40: fastest the tracked position "
                                               "reference may move", min=0.0,
                                               min_exclusive=True)
    pea_workspace_min_m: float | None = param(None, unit="m", help="pea: lowest position reference the slave "
                                              "tracks")
    pea_workspace_max_m: float | None = param(None, unit="m", help="pea: highest position reference the slave "
                                              "tracks")
    pea_velocity_limit_m_s: float | None = param(None, unit="m/s", help="pea: fastest the tracked position "
                                                 "reference may move", min=0.0,
                                                 min_exclusive=True)
    velocity_limit_ramp_s: float = param(0.1, unit="s", help="with a velocity limit: the time the limited "
                                         "reference takes to reach it from rest (its acceleration limit is "
                                         "velocity limit / this)", min=0.0, min_exclusive=True)
    velocity_limit_device: bool = param(True, help="re40 with a velocity limit: the slave's SMPC (a, b) or "
                                        "task law's position task (c) also caps its sliding manifold's "
                                        "velocity (common.smc.SMPC v_limit, common.bilateral.TaskLaw), so the "
                                        "device, not only its reference, stays near the limit (false: the "
                                        "reference alone is limited; the PEA always limits the reference "
                                        "alone)")
    speed_observer_rad_s: float = param(50.0, unit="rad/s", help="re40, with a velocity limit on the device: "
                                        "bandwidth of the velocity observer (common.observers.SpeedObserver) the cap "
                                        "acts on (0 = the encoder's filtered difference instead)", min=0.0)

    def check(self) -> None:
        other = (("pea_workspace_min_m", "pea_workspace_max_m", "pea_velocity_limit_m_s") if self.plant_kind == "re40"
                 else ("workspace_min_rad", "workspace_max_rad", "velocity_limit_rad_s"))
        for name in other:
            if getattr(self, name) is not None:
                raise ConfigError(f"SlaveParams.{name}: a limit of the other device (plant_kind is "
                                  f"{self.plant_kind!r}); set its {self.plant_kind} counterpart instead, or "
                                  f"set plant_kind first (--set overrides apply in order)")
        for lo_name, hi_name in (("workspace_min_rad", "workspace_max_rad"),
                                 ("pea_workspace_min_m", "pea_workspace_max_m")):
            lo, hi = getattr(self, lo_name), getattr(self, hi_name)
            if lo is not None and hi is not None and not lo < hi:
                raise ConfigError(f"SlaveParams.{lo_name} ({lo}) must be below SlaveParams.{hi_name} ({hi})")

    def reference_limits(self) -> tuple[float, float, float]:
        """``(workspace_min, workspace_max, velocity_limit)`` of this device in its units (rad, rad/s for the
        RE-40; m, m/s for the PEA); an unset limit is infinite."""
        inf = float("inf")
        if self.plant_kind == "pea":
            lo, hi, v = self.pea_workspace_min_m, self.pea_workspace_max_m, self.pea_velocity_limit_m_s
        else:
            lo, hi, v = self.workspace_min_rad, self.workspace_max_rad, self.velocity_limit_rad_s
        return (-inf if lo is None else lo, inf if hi is None else hi, inf if v is None else v)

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


