"""Chapter-4 PEA experiments: the cascaded force controller (Fig. 4.2) and the cascaded hybrid
force/position controller, experiments 1-3 (Figs 4.9-4.26).

Loop (one sample, dt = 1e-4 s, read -> update -> write):

* read: strain gauge ``x_m`` (0.1 nm noise) and load cell ``F_m`` (2 mN noise, force ON the environment,
  eq. 3.4 sign) of the true plant state;
* update: the SMMRC (3.51) dictates the nominal model (A.2.11) to the hysteretic PEA (Section 4.4: "the PEA
  plant is dictated to behave with its nominal values under SMMRC"), ``u = u_in + u_mr`` (3.36); ``u_in``
  comes from :class:`common.smc.SMHC`: two sliding-mode position error estimators (4.12, '+' sign for
  force-on-environment) for the limits ``+F_ref`` and ``-F_ref``, the error selection of Section 4.3 as a
  signed clip, the margin cap ``e <= k_b (F_lim - F_m)`` and the SMPC (3.19);
* write: the voltage to the plant (exact ZOH with contact switching, Bouc-Wen hysteresis, -20..150 V).

Fig. 4.2 (the cascade of Fig. 4.1, SMPEE + SMPC) is the same loop with :class:`CascadedForceController` in
place of the SMHC: the estimator (4.12) alone drives the SMPC (no selection, no position reference, no
negative limit, no margin cap by default); the force reference is a square wave (2 N / 1 N every 0.5 s).

Scenario choices (all knobs, ``teleop scenario keys fig4.9``): position reference ``10 - 10 cos(pi t / 2)`` um
(0..20 um, period 4 s, starting at rest at 0), wall at 12 um with K_e = 2e6 N/m (contact about 1.13-2.87 s in
each period), force reference 2 +- 1 N (sine 0.5 Hz, square 1 Hz, triangle 1 Hz), the negative limit its
mirror, 8 s (two contacts) instead of the thesis's 60-80 s; Fig. 4.2: wall at the rest position, 3 s.
Also reported, not claimed: the share of force-mode samples where the margin cap (not the SMPEE) set the
selected error, and for the square wave the transient after each reference jump inside force mode.

Metrics come from TRUE signals (true position, true contact force); the controllers only see the sensors.
Definitions (all windows are scenario knobs under ``analysis.*``):

* mode: ``SMHC`` state after each step (position / force+ / force-). A *transition* is any sample where the
  mode changes; force-mode *intervals* are runs of force mode, merged across gaps shorter than
  ``analysis.transition_window_s`` (the mode flickers for a few ms around a switch).
* position-mode error: ``max |x_ref - x|`` over position-mode samples more than
  ``analysis.transition_window_s`` after the last transition (thesis Section 4.4: never above 0.05 um).
* force tracking in force mode: samples of a force-mode interval more than ``analysis.settle_s`` after its
  start. Sine/triangle references: RMS of ``F - F_ref`` over these samples, bound 2 % of the reference
  amplitude (the peak deviation from its mean). Square references (and the steps of Fig. 4.2): for every
  constant-reference segment inside force mode, the mean of the true force over the segment without its first
  ``analysis.settle_s``; the worst ``|mean - F_ref| / F_ref`` is bounded by 2 % (Fig. 4.2: ``|mean - F_ref|``
  by 1 % of the step height).
* first-contact overshoot: ``max (F - F_ref) / F_ref`` over the first ``analysis.overshoot_window_s`` after the
  first contact (true F > 0), cut at the first jump of the reference, in percent (negative: the force stays
  below its reference). The thesis claims none; we report it and bound it by 5 %.
* voltage headroom in contact: the smallest distance of the applied voltage from the amplifier limits over
  samples with contact force > 0; >= 1 V means the force is limited by the hybrid controller, not the clamp.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from common.environment import Trajectory, WallParams, constant, evaluate_array
from common.params import ConfigError, Params, param
from common.plants import PEAParams, PEAPlant, PlantState, pea_mechanics
from common.sensors import LOAD_CELL, STRAIN_GAUGE, NoisySensor, NoisySensorParams
from common.smc import (MODE_FORCE_NEG, MODE_FORCE_POS, MODE_POSITION, SMHC, SMMRC, SMPC, SMHCParams, SMMRCParams,
                        SMPCState, SMPEEParams, lowpass_coeff)
from experiments import figures
from experiments.framework import Claim, Experiment, ExperimentResult, register
from experiments.pea_presets import PEA_SMMRC, PEA_SMPC

UM = 1e6  # m -> um for figures

#: Claim bounds (thesis Section 4.4 and the project's issue); fixed, not scenario knobs.
POSITION_ERROR_BOUND_UM = 0.05
FORCE_TRACKING_BOUND_FRAC = 0.02
FORCE_STEP_BOUND_FRAC = 0.01
OVERSHOOT_BOUND_PCT = 5.0
VOLTAGE_HEADROOM_BOUND_V = 1.0

#: Wall stiffness of the default scenarios (a stiff load cell / obstacle).
WALL_STIFFNESS = 2.0e6

#: SMPEE (4.12) of the hybrid experiments, tuned by simulation with the SMPC/SMMRC presets of
#: experiments/pea_presets.py and K_e = 2e6 N/m: K_hat = 10 K_e, D_f = 1000 1/s, sigma_dot low-pass 300 rad/s
#: (keeps a square reference's jumps from kicking free motion into force mode), margin cap k_b = 0.1 / K_e.
#: With the fast preset SMPC (per-step integral gain about 1.2 on the PEA) k_b K_e = 0.4 lifted the tip off
#: the wall for 0.3 ms at a 3 -> 1 N step (seed 2); 0.1-0.3 did not. K_hat = 2e8..2e9 also lifted off / chattered.
#: In force mode the margin cap, not the estimate, sets the selected error about 95-100 % of the time
#: (metric ``force_mode_margin_cap_share``): alone, this estimator tuning oscillates (see PEA_SMPEE_CASCADE).
PEA_SMPEE = SMPEEParams(d_per_s=1000.0, stiffness_estimate=10.0 * WALL_STIFFNESS, sigma_dot_cutoff_rad_s=300.0,
                        margin_gain=0.1 / WALL_STIFFNESS)


#: SMPEE (4.12) for the literal cascade of Fig. 4.1 (Fig. 4.2: no margin cap). Its force-loop gain is
#: K_e / (D_f K_hat dt) = 0.2 (K_hat = 1000 K_e) with a slow integral (D_f = 50 1/s) and no sigma_dot filter:
#: a low-pass on sigma_dot adds phase lag that makes the cascade oscillate (300 rad/s: >100 % overshoot).
#: Step overshoot about 5 % of the step (gain 0.4: 15 %), 10-90 % rise 0.6 ms. Not used in the hybrid: there
#: its unfiltered sigma_dot turns every jump of a square force reference into a position-error kick that
#: flips free motion into force mode.
PEA_SMPEE_CASCADE = SMPEEParams(d_per_s=50.0, stiffness_estimate=1000.0 * WALL_STIFFNESS,
                                sigma_dot_cutoff_rad_s=0.0, margin_gain=0.0)


#: SMMRC (3.51) for the chapter-4 experiments: the chapter-3 preset with a 6x steeper manifold (C_mr 1e9 ->
#: 6e9 1/s; per-step loop gain about 0.5 instead of 0.08). With the preset, the SMMRC is slower than the force
#: loop in contact and the two fight at every jump of a square force reference: 19 % undershoot after each
#: 3 -> 1 N step (0.06 % with the SMMRC off). With 6e9 it is 0.1-0.5 % for K_e = 1e6..5e6 N/m, and the
#: position-mode error is unchanged (1.5 nm).
PEA_SMMRC_CH4 = dataclasses.replace(PEA_SMMRC, c_per_s=6.0e9)


def _hybrid() -> SMHCParams:
    return SMHCParams(position=PEA_SMPC, estimator=PEA_SMPEE)


def _cascade() -> "Ch4Controllers":
    return Ch4Controllers(hybrid=SMHCParams(position=PEA_SMPC, estimator=PEA_SMPEE_CASCADE))


@dataclasses.dataclass(frozen=True)
class Ch4Controllers(Params):
    """The controllers of the chapter-4 PEA experiments."""

    hybrid: SMHCParams = param(factory=_hybrid, help="SMHC: SMPEE (4.12) + selection (4.3) + SMPC (3.19)")
    smmrc: SMMRCParams = param(factory=lambda: PEA_SMMRC_CH4, help="SMMRC (3.51) dictating the nominal model")
    use_smmrc: bool = param(True, help="run the SMMRC (Section 4.4 does); false: the SMHC sees the raw PEA")


@dataclasses.dataclass(frozen=True)
class Ch4Sensors(Params):
    """Strain gauge (position, m) and load cell (force on the environment, N)."""

    strain_gauge: NoisySensorParams = param(factory=lambda: STRAIN_GAUGE, help="built-in strain gauge")
    load_cell: NoisySensorParams = param(factory=lambda: LOAD_CELL, help="load cell against the tip")


@dataclasses.dataclass(frozen=True)
class Ch4Analysis(Params):
    """Windows used by the metrics (see the module docstring)."""

    transition_window_s: float = param(0.02, unit="s", help="excluded after each mode transition", min=0.0)
    settle_s: float = param(0.1, unit="s", help="excluded at the start of force mode / after a reference step",
                            min=0.0)
    overshoot_window_s: float = param(0.3, unit="s", help="window after first contact for the overshoot",
                                      min=0.0, min_exclusive=True)


def _wall(x_um: float) -> WallParams:
    return WallParams(side=1, stiffness=WALL_STIFFNESS, damping=0.0, position=constant(x_um * 1e-6))


def _pos_sine() -> Trajectory:
    # 0 .. 20 um, starting at rest at 0 (x_ref = A (1 - cos w t)), period 4 s
    return Trajectory(kind="sine", offset=10e-6, amplitude=10e-6, frequency_hz=0.25, phase_rad=-math.pi / 2)


def _scenario_fields(force: Trajectory, force_neg: Trajectory, duration: float, wall_um: float = 12.0,
                     position: Trajectory | None = None, controllers=None):
    """Field declarations shared by the scenario classes (each class gets its own defaults)."""
    pos = position if position is not None else _pos_sine()
    return dict(
        plant=param(factory=lambda: PEAParams(), help="the PEA (Table A.2, Bouc-Wen hysteresis on)"),
        controllers=param(factory=controllers or Ch4Controllers, help="SMHC and SMMRC"),
        sensors=param(factory=Ch4Sensors, help="strain gauge and load cell"),
        position_reference=param(factory=lambda: pos, unit="m", help="x_ref (m)"),
        force_reference=param(factory=lambda: force, unit="N",
                              help="F_ref: the positive force reference/limit (must stay > 0)"),
        force_reference_neg=param(factory=lambda: force_neg, unit="N",
                                  help="the negative force limit (must stay < 0; the thesis mirrors F_ref)"),
        wall=param(factory=lambda: _wall(wall_um), help="the obstacle (load cell) the tip pushes against"),
        analysis=param(factory=Ch4Analysis, help="metric windows"),
        duration_s=param(duration, unit="s", help="simulated time", min=0.0, min_exclusive=True),
        dt_s=param(1e-4, unit="s", help="control period (10 kHz)", min=0.0, min_exclusive=True),
        seed=param(1, unit="1", help="noise seed (combined with each sensor's own seed)", min=0),
    )


def _make_scenario(name: str, doc: str, fields: dict) -> type:
    types_ = dict(plant=PEAParams, controllers=Ch4Controllers, sensors=Ch4Sensors,
                  position_reference=Trajectory, force_reference=Trajectory, force_reference_neg=Trajectory,
                  wall=WallParams, analysis=Ch4Analysis, duration_s=float, dt_s=float, seed=int)
    cls = dataclasses.make_dataclass(name, [(k, types_[k], v) for k, v in fields.items()], bases=(Params,),
                                     frozen=True, namespace={"__doc__": doc, "__module__": __name__})
    return cls


_fig42_fields = _scenario_fields(Trajectory(kind="square", offset=1.5, amplitude=0.5, frequency_hz=1.0),
                                 constant(-2.0), 3.0, wall_um=0.0, controllers=_cascade)
del _fig42_fields["position_reference"], _fig42_fields["force_reference_neg"]
Fig42Scenario = _make_scenario(
    "Fig42Scenario", "Fig. 4.2: cascaded force controller (SMPEE + SMPC), force steps against the load cell "
                     "(wall surface at the tip's rest position, so contact starts at once).", _fig42_fields)
Fig49Scenario = _make_scenario(
    "Fig49Scenario", "Experiment 1 (Figs 4.9-4.14): sine position reference, sine force reference/limit.",
    _scenario_fields(Trajectory(kind="sine", offset=2.0, amplitude=1.0, frequency_hz=0.5),
                     Trajectory(kind="sine", offset=-2.0, amplitude=-1.0, frequency_hz=0.5), 8.0))
Fig415Scenario = _make_scenario(
    "Fig415Scenario", "Experiment 2 (Figs 4.15-4.20): sine position reference, square force reference.",
    _scenario_fields(Trajectory(kind="square", offset=2.0, amplitude=1.0, frequency_hz=1.0),
                     Trajectory(kind="square", offset=-2.0, amplitude=-1.0, frequency_hz=1.0), 8.0))
Fig421Scenario = _make_scenario(
    "Fig421Scenario", "Experiment 3 (Figs 4.21-4.26): sine position reference, triangular force reference.",
    _scenario_fields(Trajectory(kind="triangle", offset=2.0, amplitude=1.0, frequency_hz=1.0),
                     Trajectory(kind="triangle", offset=-2.0, amplitude=-1.0, frequency_hz=1.0), 8.0))


# ----------------------------------------------------------------------------------------------------------
# simulation
# ----------------------------------------------------------------------------------------------------------


class CascadeState:
    __slots__ = ("e", "sigma", "dsig", "started", "pc")

    def __init__(self):
        self.e = 0.0
        self.sigma = 0.0
        self.dsig = 0.0
        self.started = False
        self.pc = SMPCState(0.0)


class CascadedForceController:
    """Fig. 4.1: the SMPEE (4.12) alone drives the SMPC (3.19), no selection (one force loop, one side).

    ``e_k = e_{k-1} + [D_f G_f A_hat]^{-1} (sigma_dot + D_f sigma)``, ``sigma = F_ref - F_hat`` (4.3), sign '+'
    for force on the environment, ``[D_f G_f A_hat]^{-1} = 1 / (D_f K_hat)``, ``sigma_dot`` the backward
    difference through the optional low-pass; the same estimator equation as in :class:`common.smc.SMHC`,
    without the selection (4.3). The margin cap ``e <= k_b (F_ref - F_hat)`` applies when ``margin_gain > 0``.
    """

    def __init__(self, p: SMHCParams, mass: float, input_gain: float, dt_s: float, u_min: float, u_max: float):
        self.pc = SMPC(p.position, mass, input_gain, dt_s, u_min, u_max)
        est = p.estimator
        self.inv = 1.0 / (est.d_per_s * est.stiffness_estimate)
        self.d = est.d_per_s
        self.a = lowpass_coeff(est.sigma_dot_cutoff_rad_s, dt_s)
        self.dt = dt_s
        self.kb = est.margin_gain

    def new_state(self) -> CascadeState:
        return CascadeState()

    def step(self, st: CascadeState, f_hat: float, f_ref: float, u_applied_prev: float | None = None) -> float:
        sigma = f_ref - f_hat
        if not st.started:
            st.sigma = sigma
            st.started = True
        dsig = self.a * st.dsig + (1.0 - self.a) * (sigma - st.sigma) / self.dt
        e = st.e + self.inv * (dsig + self.d * sigma)
        if self.kb > 0.0:
            e = min(e, self.kb * sigma)
        st.e, st.sigma, st.dsig = e, sigma, dsig
        return self.pc.step(st.pc, e, u_applied_prev)


def _sensor_seed(run_seed: int, sensor_seed: int) -> int:
    return int(np.random.SeedSequence([int(run_seed), int(sensor_seed)]).generate_state(1)[0])


def simulate(sc, force_only: bool = False) -> dict[str, np.ndarray]:
    """Run the loop of the module docstring for ``sc.duration_s``; returns logged arrays (SI units).

    ``force_only``: Fig. 4.2, no position reference (the SMPEE alone drives the SMPC).
    """
    dt = sc.dt_s
    n = int(round(sc.duration_s / dt))
    t = np.arange(n) * dt
    f_pos, _ = evaluate_array(sc.force_reference, t)
    # Fig. 4.2's scenario has neither a position reference nor a negative limit
    x_ref = evaluate_array(sc.position_reference, t)[0] if hasattr(sc, "position_reference") else np.zeros(n)
    f_neg = evaluate_array(sc.force_reference_neg, t)[0] if hasattr(sc, "force_reference_neg") else -f_pos
    if np.any(f_pos <= 0.0) or np.any(f_neg >= 0.0):
        raise ConfigError("force_reference must stay > 0 and force_reference_neg < 0 over the run")
    walls = (sc.wall.spec(),) if sc.wall.enabled else ()
    xw, vw = evaluate_array(sc.wall.position, t) if walls else (np.zeros(n), np.zeros(n))

    plant = PEAPlant(sc.plant, dt, walls=walls)
    mech = pea_mechanics(sc.plant)
    nominal = pea_mechanics(dataclasses.replace(sc.plant, hysteresis=False))  # the desired model (A.2.11)
    ctl = sc.controllers
    hc = SMHC(ctl.hybrid, nominal.mass, nominal.input_gain, dt, mech.u_min, mech.u_max)
    hs = hc.new_state(0.0)
    cascade = CascadedForceController(ctl.hybrid, nominal.mass, nominal.input_gain, dt, mech.u_min, mech.u_max)
    cst = cascade.new_state()
    mr = SMMRC(ctl.smmrc, nominal, dt) if ctl.use_smmrc else None
    ms = mr.new_state(0.0) if mr is not None else None
    sg_p, lc_p = sc.sensors.strain_gauge, sc.sensors.load_cell
    sg = NoisySensor(dataclasses.replace(sg_p, seed=_sensor_seed(sc.seed, sg_p.seed)))
    lc = NoisySensor(dataclasses.replace(lc_p, seed=_sensor_seed(sc.seed + 7919, lc_p.seed)))

    st = PlantState()
    log = {k: np.empty(n) for k in ("x", "x_m", "f", "f_m", "u", "u_in", "u_mr", "e_sel", "e_est_pos", "e_est_neg")}
    mode = np.empty(n, dtype=np.int8)
    lx, lxm, lf, lfm, lu, luin, lumr, lesel = (log[k] for k in ("x", "x_m", "f", "f_m", "u", "u_in", "u_mr",
                                                                  "e_sel"))
    contact_force, plant_step, sg_read, lc_read = plant.contact_force, plant.step, sg.read, lc.read
    hc_step = hc.step
    lep, len_ = log["e_est_pos"], log["e_est_neg"]
    mr_step = mr.step if mr is not None else None
    xr_l, fp_l, fn_l, xw_l, vw_l = x_ref.tolist(), f_pos.tolist(), f_neg.tolist(), xw.tolist(), vw.tolist()
    u_in_prev = 0.0
    u_mr = 0.0
    prev_applied = None
    for k in range(n):
        # read
        f_true = contact_force(st, xw_l[k], vw_l[k])
        xm = sg_read(st.x)
        fm = lc_read(f_true)
        lx[k] = st.x
        lf[k] = f_true
        lxm[k] = xm
        lfm[k] = fm
        # update
        if mr_step is not None:
            u_mr = mr_step(ms, u_in_prev, xm, fm)
        if force_only:
            u_in = cascade.step(cst, fm, fp_l[k], prev_applied)
        else:
            u_in = hc_step(hs, xr_l[k] - xm, fm, fp_l[k], fn_l[k], prev_applied)
        # write
        u = plant_step(st, u_in + u_mr, 0.0, 0.0, 0.0, xw_l[k], vw_l[k])
        u_in_prev = u - u_mr          # what u_in effectively was after the amplifier's clamp
        prev_applied = u_in_prev      # anti-windup of the SMPC inside the SMHC
        lu[k] = u
        luin[k] = u_in
        lumr[k] = u_mr
        if force_only:
            lesel[k] = lep[k] = cst.e
            len_[k] = math.nan
            mode[k] = MODE_FORCE_POS
        else:
            lesel[k] = hs.e_sel
            lep[k] = hs.e_pos
            len_[k] = hs.e_neg
            mode[k] = hs.mode
    log.update(t=t, x_ref=x_ref, f_ref=f_pos, f_ref_neg=f_neg, x_wall=xw, mode=mode,
               u_min=np.float64(mech.u_min), u_max=np.float64(mech.u_max))
    return log


# ----------------------------------------------------------------------------------------------------------
# analysis
# ----------------------------------------------------------------------------------------------------------


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open index intervals [a, b) where ``mask`` is true."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def force_intervals(mode: np.ndarray, dt: float, merge_gap_s: float) -> list[tuple[int, int]]:
    """Force-mode runs merged across position-mode gaps shorter than ``merge_gap_s``."""
    merged: list[tuple[int, int]] = []
    for a, b in _runs(mode != MODE_POSITION):
        if merged and (a - merged[-1][1]) * dt < merge_gap_s:
            merged[-1] = (merged[-1][0], b)
        else:
            merged.append((a, b))
    return merged


def time_since_transition(mode: np.ndarray, dt: float) -> np.ndarray:
    """Seconds since the last mode change at each sample (inf before the first one)."""
    n = mode.shape[0]
    idx = np.arange(n)
    ch = np.zeros(n, dtype=bool)
    ch[1:] = mode[1:] != mode[:-1]
    last = np.where(ch, idx, -1)
    last = np.maximum.accumulate(last)
    out = (idx - last) * dt
    out[last < 0] = np.inf
    return out


def position_mode_error(log: dict, window_s: float) -> tuple[float, int]:
    """max |x_ref - x| (m, TRUE position) in position mode, ``window_s`` after any transition excluded."""
    dt = float(log["t"][1] - log["t"][0])
    sel = (log["mode"] == MODE_POSITION) & (time_since_transition(log["mode"], dt) >= window_s)
    if not sel.any():
        return math.nan, 0
    return float(np.max(np.abs(log["x_ref"][sel] - log["x"][sel]))), int(sel.sum())


def _settled_mask(log: dict, intervals, settle_s: float) -> np.ndarray:
    dt = float(log["t"][1] - log["t"][0])
    sel = np.zeros(log["t"].shape[0], dtype=bool)
    ns = int(round(settle_s / dt))
    for a, b in intervals:
        if a + ns < b:
            sel[a + ns:b] = True
    return sel


def force_rms_error(log: dict, intervals, settle_s: float) -> tuple[float, int]:
    """RMS of F - F_ref (N, TRUE force) over settled force-mode samples."""
    sel = _settled_mask(log, intervals, settle_s)
    if not sel.any():
        return math.nan, 0
    e = log["f"][sel] - log["f_ref"][sel]
    return float(np.sqrt(np.mean(e ** 2))), int(sel.sum())


def step_segments(log: dict, intervals, settle_s: float) -> list[dict]:
    """Constant-reference segments inside force mode, each without its first ``settle_s``: the mean true force."""
    dt = float(log["t"][1] - log["t"][0])
    fr = log["f_ref"]
    ns = int(round(settle_s / dt))
    out = []
    for a, b in intervals:
        cuts = [a] + (np.flatnonzero(np.diff(fr[a:b]) != 0.0) + a + 1).tolist() + [b]
        for s0, s1 in zip(cuts[:-1], cuts[1:]):
            if s0 + ns + 1 >= s1:
                continue
            seg = slice(s0 + ns, s1)
            ref = float(fr[s0])
            out.append({"t0": float(log["t"][s0 + ns]), "t1": float(log["t"][s1 - 1]), "ref": ref,
                        "mean": float(np.mean(log["f"][seg])), "n": s1 - s0 - ns})
    return out


def step_extremes(log: dict, intervals, settle_s: float, window_s: float) -> tuple[float, float]:
    """Worst transient after reference jumps inside force mode (reported, not claimed), in percent of the new
    reference: undershoot ``(F_ref - min F)/F_ref`` after down steps, overshoot ``(max F - F_ref)/F_ref`` after
    up steps, over ``window_s`` after each jump more than ``settle_s`` into a force-mode interval."""
    dt = float(log["t"][1] - log["t"][0])
    f, fr = log["f"], log["f_ref"]
    ns, nw = int(round(settle_s / dt)), int(round(window_s / dt))
    under, over = [0.0], [0.0]
    for k in (np.flatnonzero(np.abs(np.diff(fr)) > 0.01 * np.max(np.abs(fr))) + 1).tolist():
        if not any(a + ns < k < b - nw for a, b in intervals):
            continue
        w = slice(k, k + nw)
        if fr[k] < fr[k - 1]:
            under.append(float((fr[k] - np.min(f[w])) / fr[k] * 100.0))
        else:
            over.append(float((np.max(f[w]) - fr[k]) / fr[k] * 100.0))
    return max(under), max(over)


def first_contact_overshoot(log: dict, window_s: float) -> float:
    """max (F - F_ref)/F_ref in percent over the first ``window_s`` after the first contact (true F > 0),
    cut at the first jump of the reference, if any (the force cannot follow a jump at once)."""
    contact = np.flatnonzero(log["f"] > 0.0)
    if not contact.size:
        return math.nan
    dt = float(log["t"][1] - log["t"][0])
    a = int(contact[0])
    end = min(log["t"].shape[0], a + int(round(window_s / dt)))
    fr = log["f_ref"]
    # a jump of the reference (square wave) ends the window: the force cannot follow a jump at once
    jumps = np.flatnonzero(np.abs(np.diff(fr[a:end])) > 0.01 * np.max(np.abs(fr))) + a + 1
    if jumps.size:
        end = int(jumps[0])
    w = slice(a, max(end, a + 1))
    return float(np.max((log["f"][w] - fr[w]) / fr[w]) * 100.0)


def _first_contact_peak(log: dict, window_s: float) -> float:
    contact = np.flatnonzero(log["f"] > 0.0)
    if not contact.size:
        return math.nan
    dt = float(log["t"][1] - log["t"][0])
    a = int(contact[0])
    return float(np.max(log["f"][a:a + int(round(window_s / dt))]))


def cap_share(sc, log: dict) -> float:
    """Fraction of force+ samples in which the margin cap (not the SMPEE estimate) set the selected error."""
    kb = sc.controllers.hybrid.estimator.margin_gain
    fm = log["mode"] == MODE_FORCE_POS
    if kb <= 0.0 or not fm.any():
        return 0.0
    fr, fh = log["f_ref"][fm], log["f_m"][fm]
    cap = kb * (fr - fh)
    if getattr(sc.controllers.hybrid.estimator, "margin_mode", "always") == "loaded":
        cap = np.where(fh > 0.0, cap * fr / np.where(fh > 0.0, fh, 1.0), np.inf)
    return float(np.mean(np.abs(log["e_sel"][fm] - cap) <= 1e-12 * np.maximum(np.abs(cap), 1e-12)))


def voltage_headroom(log: dict) -> tuple[float, int]:
    """Smallest distance (V) of the applied voltage from its limits while the tip is in contact."""
    c = log["f"] > 0.0
    if not c.any():
        return math.nan, 0
    u = log["u"][c]
    return float(min(np.min(u - log["u_min"]), np.min(log["u_max"] - u))), int(c.sum())


def reference_amplitude(tr: Trajectory) -> float:
    return abs(tr.amplitude)


def hybrid_metrics(sc, log: dict) -> tuple[dict, dict, list[Claim], dict]:
    """Metrics, units, claims and notes of a hybrid experiment (Figs 4.9, 4.15, 4.21)."""
    an = sc.analysis
    dt = sc.dt_s
    iv = force_intervals(log["mode"], dt, an.transition_window_s)
    pos_err, n_pos = position_mode_error(log, an.transition_window_s)
    os_pct = first_contact_overshoot(log, an.overshoot_window_s)
    head, n_contact = voltage_headroom(log)
    metrics = {
        "position_mode_error_max_um": pos_err * UM,
        "position_mode_samples": n_pos,
        "force_mode_intervals": len(iv),
        "mode_transitions": int(np.count_nonzero(np.diff(log["mode"]))),
        "first_contact_overshoot_pct": os_pct,
        "first_contact_peak_force_n": _first_contact_peak(log, an.overshoot_window_s),
        "force_mode_margin_cap_share": cap_share(sc, log),
        "contact_voltage_headroom_v": head,
        "contact_samples": n_contact,
        "peak_contact_force_n": float(np.max(log["f"])),
        "force_neg_samples_in_positive_contact": int(np.count_nonzero((log["mode"] == MODE_FORCE_NEG)
                                                                      & (log["f"] > 0.0))),
        "voltage_min_v": float(np.min(log["u"])),
        "voltage_max_v": float(np.max(log["u"])),
    }
    units = {"position_mode_error_max_um": "um", "position_mode_samples": "samples",
             "force_mode_intervals": "1", "mode_transitions": "1", "first_contact_overshoot_pct": "%",
             "first_contact_peak_force_n": "N", "force_mode_margin_cap_share": "1",
             "contact_voltage_headroom_v": "V", "contact_samples": "samples",
             "peak_contact_force_n": "N", "force_neg_samples_in_positive_contact": "samples",
             "voltage_min_v": "V", "voltage_max_v": "V"}
    claims = [
        Claim(f"max |true position error| in position mode ({an.transition_window_s * 1e3:g} ms after each "
              f"mode transition excluded), thesis Section 4.4", pos_err * UM, "<=", POSITION_ERROR_BOUND_UM, "um"),
    ]
    if sc.force_reference.kind == "square":
        segs = step_segments(log, iv, an.settle_s)
        worst = max((abs(s["mean"] - s["ref"]) / s["ref"] for s in segs), default=math.nan)
        metrics["settled_segments"] = len(segs)
        metrics["steady_force_error_worst_pct"] = worst * 100.0
        units.update(settled_segments="1", steady_force_error_worst_pct="%")
        claims.append(Claim(f"worst |mean true force - F_ref| / F_ref over {len(segs)} constant-reference "
                            f"force-mode segments (first {an.settle_s * 1e3:g} ms of each excluded)",
                            worst * 100.0, "<=", FORCE_TRACKING_BOUND_FRAC * 100.0, "%"))
        notes_rule = "square: per-segment mean of the true force"
        under, over = step_extremes(log, iv, an.settle_s, 0.03)
        metrics["down_step_undershoot_max_pct"] = under
        metrics["up_step_overshoot_max_pct"] = over
        units.update(down_step_undershoot_max_pct="%", up_step_overshoot_max_pct="%")
    else:
        rms, n_f = force_rms_error(log, iv, an.settle_s)
        amp = reference_amplitude(sc.force_reference)
        metrics["force_mode_rms_error_mn"] = rms * 1e3
        metrics["force_mode_rms_error_pct_of_amplitude"] = rms / amp * 100.0
        metrics["force_mode_settled_samples"] = n_f
        units.update(force_mode_rms_error_mn="mN", force_mode_rms_error_pct_of_amplitude="%",
                     force_mode_settled_samples="samples")
        claims.append(Claim(f"RMS(true force - F_ref) in force mode (first {an.settle_s * 1e3:g} ms of each "
                            f"force-mode interval excluded) / reference amplitude {amp:g} N",
                            rms / amp * 100.0, "<=", FORCE_TRACKING_BOUND_FRAC * 100.0, "%"))
        notes_rule = "sine/triangle: RMS force error relative to the reference amplitude"
    claims.append(Claim(f"first-contact overshoot max (F - F_ref)/F_ref (true force) over the first "
                        f"{an.overshoot_window_s * 1e3:g} ms after first contact (thesis: none)", os_pct, "<=",
                        OVERSHOOT_BOUND_PCT, "%"))
    claims.append(Claim("applied-voltage headroom to the -20..150 V clamp while in contact (force limited by "
                        "the hybrid controller, not the clamp)", head, ">=", VOLTAGE_HEADROOM_BOUND_V, "V"))
    notes = {"force_rule": notes_rule,
             "force_mode_intervals_s": [[round(float(log["t"][a]), 4), round(float(log["t"][b - 1]), 4)]
                                        for a, b in iv]}
    if not iv:
        claims.append(Claim("force-mode intervals (the reference must cross the wall)", 0, ">=", 1, "1"))
    return metrics, units, claims, notes


# ----------------------------------------------------------------------------------------------------------
# figures
# ----------------------------------------------------------------------------------------------------------


def _mode_panel(log):
    return {"ylabel": "mode\n0 pos, 1 F+, 2 F-", "series": [("mode", log["mode"].astype(float),
                                                               {"color": "k", "drawstyle": "steps-post"})]}


def hybrid_figures(out: Path, prefix: str, first_fig: int, log: dict, sc) -> list[str]:
    """Six figures laid out like the thesis's (e.g. 4.9-4.14), each with a mode panel."""
    t = log["t"]
    dt = sc.dt_s
    iv = force_intervals(log["mode"], dt, sc.analysis.transition_window_s)
    e_um = (log["x_ref"] - log["x"]) * UM
    in_force = log["mode"] != MODE_POSITION
    fe = np.where(in_force, log["f_m"] - log["f_ref"], np.nan)            # force error where it is controlled
    fe_true = np.where(in_force, log["f"] - log["f_ref"], np.nan)
    mode = _mode_panel(log)
    names = [f"fig4_{first_fig + i}.png" for i in range(6)]
    n = first_fig
    figures.stacked(out / names[0], t, [
        {"ylabel": "position [um]", "series": [("x_ref", log["x_ref"] * UM, {"color": "k", "linestyle": "--"}),
                                               ("x (true)", log["x"] * UM, None),
                                               ("wall", log["x_wall"] * UM, {"color": "r", "linewidth": 0.8})]},
        {"ylabel": "position error [um]", "series": [("x_ref - x", e_um, None)]}, mode],
        title=f"Fig. 4.{n} ({prefix}): position, position reference; position error")
    # magnified position error in the first position-mode stretch (before first contact / after last release)
    pm_end = t[iv[0][0]] if iv else t[-1]
    figures.stacked(out / names[1], t, [
        {"ylabel": "position error [um]", "series": [("x_ref - x", e_um, None)]}, mode],
        title=f"Fig. 4.{n + 1} ({prefix}): magnified position error, position mode",
        magnify=(0.0, max(float(pm_end) - sc.analysis.transition_window_s, 10 * dt)))
    figures.stacked(out / names[2], t, [
        {"ylabel": "force [N]", "series": [("F_ref", log["f_ref"], {"color": "k", "linestyle": "--"}),
                                           ("F measured", log["f_m"], None)]},
        {"ylabel": "force error [N]", "series": [("F_m - F_ref (force mode)", fe, None)]}, mode],
        title=f"Fig. 4.{n + 2} ({prefix}): measured force, force reference; force error")
    if iv:
        a, b = iv[0]
        w0 = float(t[min(a + int(sc.analysis.settle_s / dt), b - 1)])
        w1 = float(t[b - 1])
    else:
        w0, w1 = 0.0, float(t[-1])
    if not w1 > w0:
        w1 = w0 + 10 * dt
    figures.stacked(out / names[3], t, [
        {"ylabel": "force error [N]", "series": [("F_m - F_ref", fe, None),
                                                 ("F_true - F_ref", fe_true, {"alpha": 0.8})]},
        mode], title=f"Fig. 4.{n + 3} ({prefix}): magnified force error (force mode)", magnify=(w0, w1))
    pos_panel = {"ylabel": "position [um]",
                 "series": [("x_ref", log["x_ref"] * UM, {"color": "k", "linestyle": "--"}),
                            ("x (true)", log["x"] * UM, None),
                            ("wall", log["x_wall"] * UM, {"color": "r", "linewidth": 0.8})]}
    force_panel = {"ylabel": "force [N]", "series": [("F_ref", log["f_ref"], {"color": "k", "linestyle": "--"}),
                                                     ("F (true)", log["f"], None)]}
    for k, (label, idx) in enumerate((("position -> force", iv[0][0] if iv else None),
                                      ("force -> position", iv[0][1] if iv else None))):
        if idx is None or idx >= t.shape[0]:
            idx = t.shape[0] // 2
        tc = float(t[idx])
        figures.stacked(out / names[4 + k], t, [pos_panel, force_panel, mode],
                        title=f"Fig. 4.{n + 4 + k} ({prefix}): transition {label} mode",
                        magnify=(max(tc - 0.08, 0.0), min(tc + 0.08, float(t[-1]))))
    return names


# ----------------------------------------------------------------------------------------------------------
# experiments
# ----------------------------------------------------------------------------------------------------------


def _hybrid_run(prefix: str, first_fig: int):
    def run(sc, out: Path) -> ExperimentResult:
        log = simulate(sc)
        metrics, units, claims, notes = hybrid_metrics(sc, log)
        figs = hybrid_figures(Path(out), prefix, first_fig, log, sc)
        notes["loop"] = ("SMMRC (3.51) dictating the nominal model; SMHC: SMPEE (4.12) + signed-clip selection "
                         "(4.3) + margin cap + SMPC (3.19); metrics from true signals")
        return ExperimentResult(metrics=metrics, units=units, claims=claims, figures=figs, notes=notes)
    run.__name__ = f"run_{prefix.replace(' ', '_').lower()}"
    return run


def fig42_metrics(sc, log: dict) -> tuple[dict, dict, list[Claim]]:
    """Steady-state force error per step segment of the square force reference (Fig. 4.2)."""
    an = sc.analysis
    dt = sc.dt_s
    n = log["t"].shape[0]
    # the whole run is force mode; segments after the first reference change are the "steps"
    iv = [(0, n)]
    segs = step_segments(log, iv, an.settle_s)
    fr = sc.force_reference
    step = 2.0 * abs(fr.amplitude) if fr.kind == "square" else abs(fr.amplitude)
    errs = [abs(s["mean"] - s["ref"]) for s in segs[1:]] or [math.nan]
    worst = max(errs)
    # overshoot on each step, relative to the step height
    fref = log["f_ref"]
    cuts = (np.flatnonzero(np.diff(fref) != 0.0) + 1).tolist()
    ovs = []
    for c in cuts:
        w = slice(c, min(n, c + int(round(an.settle_s / dt))))
        d = fref[c] - fref[c - 1]
        ovs.append(float(np.max((log["f"][w] - fref[w]) * np.sign(d))) / abs(d) * 100.0)
    # rise time 10-90 % of the first step
    rise = math.nan
    if cuts:
        c = cuts[0]
        f0, f1 = fref[c - 1], fref[c]
        seg = (log["f"][c:] - f0) / (f1 - f0)
        i10 = np.flatnonzero(seg >= 0.1)
        i90 = np.flatnonzero(seg >= 0.9)
        if i10.size and i90.size:
            rise = round((i90[0] - i10[0]) * dt, 9)
    first_os = first_contact_overshoot(log, an.overshoot_window_s)
    head, _ = voltage_headroom(log)
    metrics = {"steady_force_error_worst_mn": worst * 1e3, "step_height_n": step,
               "steady_force_error_worst_pct_of_step": worst / step * 100.0, "step_segments": len(segs) - 1,
               "step_overshoot_max_pct_of_step": max(ovs) if ovs else math.nan,
               "step_rise_time_10_90_ms": rise * 1e3, "first_contact_overshoot_pct": first_os,
               "contact_voltage_headroom_v": head}
    units = {"steady_force_error_worst_mn": "mN", "step_height_n": "N", "steady_force_error_worst_pct_of_step": "%",
             "step_segments": "1", "step_overshoot_max_pct_of_step": "%", "step_rise_time_10_90_ms": "ms",
             "first_contact_overshoot_pct": "%", "contact_voltage_headroom_v": "V"}
    claims = [Claim(f"worst |mean true force - F_ref| over {len(segs) - 1} reference steps (first "
                    f"{an.settle_s * 1e3:g} ms of each excluded) / step height {step:g} N",
                    worst / step * 100.0, "<=", FORCE_STEP_BOUND_FRAC * 100.0, "%"),
              Claim("applied-voltage headroom to the -20..150 V clamp while in contact", head, ">=",
                    VOLTAGE_HEADROOM_BOUND_V, "V")]
    return metrics, units, claims


def run_fig42(sc, out: Path) -> ExperimentResult:
    log = simulate(sc, force_only=True)
    metrics, units, claims = fig42_metrics(sc, log)
    t = log["t"]
    out = Path(out)
    figures.stacked(out / "fig4_2.png", t, [
        {"ylabel": "force [N]", "series": [("F_ref", log["f_ref"], {"color": "k", "linestyle": "--"}),
                                           ("F measured", log["f_m"], None)]},
        {"ylabel": "force error [N]", "series": [("F_m - F_ref", log["f_m"] - log["f_ref"], None)]},
        {"ylabel": "position [um]", "series": [("x (true)", log["x"] * UM, None),
                                               ("wall", log["x_wall"] * UM, {"color": "r"})]},
        {"ylabel": "voltage [V]", "series": [("u applied", log["u"], None)]}],
        title="Fig. 4.2: PEA cascaded force controller (SMPEE + SMPC), load cell")
    cuts = np.flatnonzero(np.diff(log["f_ref"]) != 0.0)
    tc = float(t[cuts[0] + 1]) if cuts.size else 0.0
    figures.stacked(out / "fig4_2_step.png", t, [
        {"ylabel": "force [N]", "series": [("F_ref", log["f_ref"], {"color": "k", "linestyle": "--"}),
                                           ("F (true)", log["f"], None), ("F measured", log["f_m"], {"alpha": 0.5})]}],
        title="Fig. 4.2: magnified first reference step", magnify=(max(tc - 0.01, 0.0), tc + 0.06))
    return ExperimentResult(metrics=metrics, units=units, claims=claims, figures=["fig4_2.png", "fig4_2_step.png"],
                            notes={"loop": "Fig. 4.1 cascade: SMPEE (4.12) + margin cap -> SMPC (3.19), SMMRC on; "
                                           "no position reference (the estimator is always selected)"})


register(Experiment("fig4.2", "PEA cascaded force controller (SMPEE + SMPC)", "4.2", Fig42Scenario(), run_fig42,
                    description="Force steps against the load cell with the cascade of Fig. 4.1."))
register(Experiment("fig4.9", "PEA hybrid experiment 1: sine position and sine force reference", "4.9-4.14",
                    Fig49Scenario(), _hybrid_run("experiment 1", 9)))
register(Experiment("fig4.15", "PEA hybrid experiment 2: square-wave force reference", "4.15-4.20",
                    Fig415Scenario(), _hybrid_run("experiment 2", 15)))
register(Experiment("fig4.21", "PEA hybrid experiment 3: triangular force reference", "4.21-4.26",
                    Fig421Scenario(), _hybrid_run("experiment 3", 21)))
