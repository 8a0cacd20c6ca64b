"""Chapter 5, scaled: an RE-40 master and a PEA slave (A.4), Figs 5.11-5.15 (force-hybrid) and 5.21-5.22 (task-based).

All three run the lockstep bilateral runner (:mod:`experiments.lockstep`) with a 0 ms link (one tick of latency,
the thesis's single dSpace board) and the PEA slave of :mod:`slave.side` (SMMRC dictating the nominal plant,
strain gauge with 0.1 nm noise, load cell with 2 mN noise). Units: the master in rad and N·m, the slave in m and N,
alpha in m/rad, beta in N·m/N (5.7)-(5.8).

* fig5.11 (Ex 1, Figs 5.11-5.12): alpha = 1e-3 um/rad = 1e-9 m/rad, beta = 1e-4 N·m/N. The operator turns the
  master smoothly 0 -> 25 rad -> 0 twice (a raised cosine, 8 s period); the slave, 25 nm at the top, meets a stiff
  obstacle at 10 nm (K_e = 1e8 N/m, peak 1.5 N) but never its 3 N hybrid limit: the force-hybrid architecture
  reduces to force-position (Section 5.4.1).
* fig5.13 (Ex 2, Figs 5.13-5.15): the same with a 1 N limit and the operator going to 35 rad (35 nm, a 2.5 N
  would-be force): the SMHC holds the force at its limit while the operator pushes further, so master (scaled)
  and slave positions part by up to 15 nm there, as the thesis says.
* fig5.21 (Figs 5.21-5.22): task-based, alpha = 1e-2 um/rad = 1e-8 m/rad, beta = 1e-3 N·m/N. The operator moves
  the master slowly (0.25 rad/s) and holds; the obstacle, 40 nm from the tip, hits the PEA at t = 22 s (it moves
  50 nm in 10 ms, a 10 nm intrusion, 1 N) and moves back at t = 48 s.

Environment choice (the thesis gives none): with the thesis's scalings a nanometre on the slave is a radian on the
master, so the obstacle must be stiff for the slave's forces to be resolvable: K_e = 1e8 N/m (12.5x the PEA's own
stiffness). The stiffness the operator feels, ``alpha beta K_e``, is then 1e-5 N·m/rad (Ex 1-2) and 1e-3 N·m/rad
(task-based), against the hand's own 0.5 N·m/rad: the operator hardly feels the obstacle's stiffness; what is
reflected is its force, 0.1-0.15 mN·m (Ex 1-2) and 1 mN·m (task-based). Reported as ``reflected_stiffness``.

Operator: a smooth intent (raised cosine) in Ex 1-2, because the hand model is a spring-damper on the intent and
a piecewise-linear intent's velocity jumps put b_h dv spikes of tens of mN·m into the master's torque, far above
the 0.1 mN·m felt here. The slow keyframe moves of fig5.21 keep those spikes below 2.5 mN·m for about 1 ms.

Claims (bounds from the project's bilateral issue and chapter 4, not from these runs):

* RMS slave position error ``x_s - alpha x_m`` <= 1 nm with the 0.1 nm strain gauge (the issue's scaled bound);
  in fig5.13 over the samples where the hybrid is in position mode (it is meant to part in force mode).
* fig5.11: the hybrid's force mode never engages (share of force-mode samples <= 0.1 %) and the peak force stays
  below the limit; force tracking ``F_m + beta F_s`` RMS over contact samples <= 30 % of the felt force's RMS
  there (our bound: the master's force is observed from its 2000-count encoder, whose resolution near velocity
  reversals is a few 1e-5 N·m, the size of the felt force; the project's absolute 2 mN·m would be vacuous).
* fig5.13: in steady contact (the operator's scaled position beyond the limit's penetration by 20 %, 50 ms after it
  gets there) the contact force within 2 % of the limit; the peak within 1.1x the limit (as for the RE-40 pair).
* fig5.21: the felt force ``-F_m`` reaches half its steady value within 20 ms of the hit, tracks ``beta F_s``
  within 2 % RMS in the contact, and drops below half of it within 20 ms of the obstacle's retreat (20 ms: well
  inside a human's ~100 ms reaction time; the 90 % rise and 10 % fall times are reported, not claimed: the
  master's force is observed through a 200 rad/s second-order low-pass, whose own 10-90 % rise is ~17 ms).

Measured (seeds 1-5, identical to 3 digits): position RMS 0.07-0.08 nm in all three; fig5.11 force error 22 % of
the felt force (contact); fig5.13 steady deviation 0.17-0.20 %, peak 1.002x, the scaled master 15 nm ahead of the
slave at the top; fig5.21 rise to half 15.9 ms, fall to half 13.1 ms (90 % rise ~71 ms, 10 % fall ~65 ms),
tracking 0.22 %. Not claimed: the SMHC's mode flickers between position and force for ~0.2 s at each entry into
and exit from the limit (the force itself stays smooth); the slave overshoots ~4 nm when the obstacle lets go.
Runs are shorter than the thesis's ~60 s (17 s, 17 s, 50 s; the obstacle's times are the thesis's).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from common.bilateral import TaskParams
from common.environment import HandParams, Trajectory, WallParams, constant, evaluate, keyframes
from common.params import ConfigError, Params, param
from common.smc import MODE_POSITION
from experiments import figures
from experiments.framework import Claim, Experiment, ExperimentResult, register
from experiments.lockstep import metrics, run
from link.scenario import BilateralScenario
from master.side import MasterParams
from slave.side import pea_slave

NM = 1e9   # m -> nm for figures

#: Claim bounds (the project's bilateral issue, chapter 4 / Section 5.4); fixed, not scenario knobs.
POSITION_RMS_BOUND_M = 1e-9
FORCE_MODE_SHARE_BOUND = 1e-3
FELT_FORCE_RATIO_BOUND = 0.3
LIMIT_STEADY_BOUND = 0.02
LIMIT_PEAK_BOUND = 1.1
FELT_RISE_BOUND_S = 0.02
FELT_TRACK_BOUND = 0.02
FELT_FALL_BOUND_S = 0.02

#: The obstacle's stiffness (N/m): see the module docstring.
OBSTACLE_STIFFNESS = 1.0e8

#: Task-based law for the RE-40 -> PEA pair. The position task drives the PEA, so C_x, D_x and lambda_x are the
#: PEA's SMPC gains (experiments/pea_presets.PEA_SMPC: C D = 1.5e10 1/s^2, lambda = 1); with alpha beta = 1e-11
#: the master's row of lambda B_t^-1 sees the position task only through beta b_hat_s / b_hat_m, so it stays the
#: RE-40's force law (D_f = 300 1/s, lambda_f = 0.3, as for the RE-40 pair). The derivative low-pass is the
#: PEA's 3000 rad/s (400 rad/s, the RE-40 pair's, made no difference to the master's force here). No delay
#: softening: the link is 0 ms.
SCALED_TASK = TaskParams(c_per_s=1.5e5, d_x_per_s=1.0e5, d_f_per_s=300.0, lam_x=1.0, lam_f=0.3,
                         deriv_cutoff_rad_s=3000.0, c_delayed_per_s=1.5e5, d_x_delayed_per_s=1.0e5, age_scale_ms=0.0)


def _raised_cosine(top_rad: float, period_s: float, start_s: float = 1.0) -> Trajectory:
    """0 -> top -> 0 every period, starting at rest at ``start_s`` (x = top (1 - cos w t) / 2)."""
    return Trajectory(kind="sine", offset=top_rad / 2, amplitude=top_rad / 2, frequency_hz=1.0 / period_s,
                      phase_rad=-math.pi / 2, start_s=start_s)


def hybrid_scenario(top_rad: float, force_limit: float, duration_s: float, arch: str = "b",
                    virtual_damping_nms_per_rad: float | None = None) -> BilateralScenario:
    """Ex 1/Ex 2: the operator turns the master 0 -> ``top_rad`` -> 0 every 8 s from t = 1 s; the obstacle's
    surface at 10 nm (``alpha top_rad`` - 10 nm of would-be penetration at the top). ``arch`` "c" runs the
    task-based law (SCALED_TASK) on the same motion instead. ``virtual_damping_nms_per_rad``: the master's
    virtual damper (None: the project's default; 0: the thesis's law, which the experiments run)."""
    wall = WallParams(side=1, stiffness=OBSTACLE_STIFFNESS, damping=0.0, position=constant(10e-9))
    hand = HandParams(stiffness=0.5, damping=0.01, intent=_raised_cosine(top_rad, 8.0))
    master = MasterParams(hand=hand) if virtual_damping_nms_per_rad is None else MasterParams(
        hand=hand, virtual_damping_nms_per_rad=virtual_damping_nms_per_rad)
    return BilateralScenario(
        arch=arch, duration_s=duration_s, alpha=1e-9, beta=1e-4, task=SCALED_TASK, master=master,
        slave=pea_slave(wall, force_limit=force_limit), hold_window_s=(4.0, 6.0))


#: The thesis's master law in its experiments: no virtual damper. With the default one (1.35e-4 N·m·s/rad) the
#: damping force at the operator's 0.5 rad/s, ~7e-5 N·m, is larger than this scaled felt force (a few 1e-5 N·m),
#: and fig5.11's force tracking read 941 % instead of <= 30 % (found 2026-12-22: the damper came after the claim).
THESIS_DAMPING = 0.0


def _obstacle(hit_s: float, back_s: float, hold_m: float) -> WallParams:
    """Side +1 obstacle 40 nm beyond the slave's hold position ``hold_m``; after the hit (a 50 nm move in 10 ms)
    its surface is 10 nm inside it (1 N at K_e = 1e8 N/m); it moves back the same way."""
    far, near = hold_m + 40e-9, hold_m - 10e-9
    return WallParams(side=1, stiffness=OBSTACLE_STIFFNESS, damping=0.0, position=keyframes(
        (0.0, hit_s - 0.01, hit_s, back_s, back_s + 0.01), (far, far, near, near, far)))


def task_scenario(hit_s: float = 22.0, back_s: float = 48.0, duration_s: float = 50.0) -> BilateralScenario:
    """The task-based run: slow operator moves, then a hold during which the obstacle hits and retreats."""
    # slow moves (0.25 rad/s): 0 -> 1 rad (1-5 s), -> 2 rad (hit_s - 12 .. hit_s - 8 s, if there is time), hold.
    # The hit must come after the last move (the obstacle is placed relative to the hold position).
    t2 = max(hit_s - 12.0, 6.0)
    ts, vs = [0.0, 1.0, 5.0], [0.0, 0.0, 1.0]
    if t2 + 4.0 < hit_s - 1.0:
        ts += [t2, t2 + 4.0]
        vs += [1.0, 2.0]
    hand = HandParams(stiffness=0.5, damping=0.01, intent=keyframes(ts, vs))
    return BilateralScenario(
        arch="c", duration_s=duration_s, alpha=1e-8, beta=1e-3, master=MasterParams(hand=hand), task=SCALED_TASK,
        slave=pea_slave(_obstacle(hit_s, back_s, 1e-8 * vs[-1]), force_limit=3.0),
        hold_window_s=(hit_s + 0.5, back_s - 0.5))


@dataclasses.dataclass(frozen=True)
class ScaledHybridScenario(Params):
    """Scaled force-hybrid run (Ex 1 / Ex 2) plus the figure windows."""

    bilateral: BilateralScenario = param(factory=lambda: hybrid_scenario(25.0, 3.0, 17.0,
                                                                         virtual_damping_nms_per_rad=THESIS_DAMPING),
                                         help="the bilateral run (RE-40 master, PEA slave)")
    magnify_s: tuple[float, ...] = param((4.0, 6.0), unit="s", help="magnified window (around the first push)")
    steady_margin: float = param(0.2, unit="1", help="steady contact: alpha x_m beyond the limit's penetration by "
                                                     "this fraction of it", min=0.0)
    steady_settle_s: float = param(0.05, unit="s", help="steady contact starts this long after that", min=0.0)


@dataclasses.dataclass(frozen=True)
class ScaledTaskScenario(Params):
    """Scaled task-based run with the moving obstacle."""

    bilateral: BilateralScenario = param(factory=task_scenario, help="the bilateral run (RE-40 master, PEA slave)")
    hit_s: float = param(22.0, unit="s", help="when the obstacle hits the PEA (must match bilateral.slave.wall)")
    back_s: float = param(48.0, unit="s", help="when it moves back (must match bilateral.slave.wall)")
    magnify_s: tuple[float, ...] = param((21.9, 22.3), unit="s", help="magnified window around the hit")

    def check(self) -> None:
        pos = self.bilateral.slave.wall.position
        if pos.kind != "keyframes" or not any(abs(ts - self.hit_s) < 1e-9 for ts in pos.times_s) \
                or not any(abs(ts - self.back_s) < 1e-9 for ts in pos.times_s):
            raise ConfigError("ScaledTaskScenario: hit_s and back_s must be keyframe times of "
                              "bilateral.slave.wall.position (build it with task_scenario())")
        if not self.bilateral.duration_s > self.back_s + 0.1:
            raise ConfigError("ScaledTaskScenario: bilateral.duration_s must extend beyond back_s + 0.1 s")


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x ** 2))) if x.size else math.nan


def _common(b: BilateralScenario, rec: dict) -> tuple[dict, dict, np.ndarray, np.ndarray, np.ndarray]:
    m, units = metrics(b, rec)
    ep = rec["x_s"] - b.alpha * rec["x_m"]
    ef = rec["f_m"] + b.beta * rec["f_s"]
    contact = rec["f_s"] > 1e-6
    m["rms_force_error_contact"] = _rms(ef[contact])
    m["rms_felt_force_contact"] = _rms(b.beta * rec["f_s"][contact])
    m["peak_felt_force"] = float(np.max(np.abs(b.beta * rec["f_s"])))
    m["slave_range"] = float(np.ptp(rec["x_s"]))
    m["strain_gauge_noise"] = b.slave.strain_gauge.noise_std
    units.update(rms_force_error_contact="N·m", rms_felt_force_contact="N·m", peak_felt_force="N·m",
                 slave_range="m", strain_gauge_noise="m")
    return m, units, ep, ef, contact


def _figures(out: Path, base: str, title: str, b: BilateralScenario, rec: dict, ep, ef, magnify) -> list[str]:
    t = rec["t"]
    figs = []
    f = f"{base}_positions.png"
    figures.stacked(out / f, t, [
        {"ylabel": "position [nm]", "series": [("master (scaled) alpha x_m", b.alpha * rec["x_m"] * NM, None),
                                               ("slave x_s", rec["x_s"] * NM, {"linestyle": "--"})],
         "title": f"{title}: master (scaled) and slave positions"},
        {"ylabel": "x_s - alpha x_m [nm]", "series": [("position error", ep * NM, None)]},
    ])
    figs.append(f)
    f = f"{base}_torques.png"
    figures.stacked(out / f, t, [
        {"ylabel": "torque [N·m]", "series": [("master F_m", rec["f_m"], None),
                                              ("slave (scaled) -beta F_s", -b.beta * rec["f_s"], {"linestyle": "--"})],
         "title": f"{title}: master and slave (scaled) external torques"},
        {"ylabel": "F_m + beta F_s [N·m]", "series": [("torque error", ef, None)]},
    ])
    figs.append(f)
    f = f"{base}_magnified.png"
    figures.stacked(out / f, t, [
        {"ylabel": "x_s - alpha x_m [nm]", "series": [("position error", ep * NM, None)],
         "title": f"magnified, {magnify[0]:g} < t < {magnify[1]:g} s"},
        {"ylabel": "torque [N·m]", "series": [("master F_m", rec["f_m"], None),
                                              ("-beta F_s", -b.beta * rec["f_s"], {"linestyle": "--"})]},
        {"ylabel": "F_m + beta F_s [N·m]", "series": [("torque error", ef, None)]},
    ], magnify=(magnify[0], magnify[1]))
    figs.append(f)
    return figs


def _steady_mask(sc: ScaledHybridScenario, rec: dict) -> np.ndarray:
    """Samples where the operator's scaled position is beyond the limit's penetration by the margin, settled."""
    b = sc.bilateral
    wall = b.slave.wall
    xw = wall.position.offset if wall.position.kind == "constant" else math.nan   # a fixed obstacle here
    pen_lim = b.slave.force_limit / wall.stiffness
    beyond = (b.alpha * rec["x_m"] - xw) > (1.0 + sc.steady_margin) * pen_lim
    ns = int(round(sc.steady_settle_s / b.dt_s))
    d = np.diff(np.concatenate([[0], beyond.astype(np.int8), [0]]))
    out = np.zeros_like(beyond)
    for a, e in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)):
        if a + ns < e:
            out[a + ns:e] = True
    return out


def _run_hybrid(sc: ScaledHybridScenario, out: Path, name: str, engaged: bool) -> ExperimentResult:
    b = sc.bilateral
    rec = run(b)
    m, units, ep, ef, contact = _common(b, rec)
    t = rec["t"]
    mode = rec["mode"]
    force_mode = mode != MODE_POSITION
    lim = b.slave.force_limit
    m["force_mode_share"] = float(np.mean(force_mode))
    units["force_mode_share"] = "1"
    ratio = m["rms_force_error_contact"] / m["rms_felt_force_contact"] if contact.any() else math.inf
    m["force_error_over_felt_contact"] = ratio
    units["force_error_over_felt_contact"] = "1"
    claims = []
    if engaged:
        pos = ~force_mode
        m["rms_position_error_position_mode"] = _rms(ep[pos])
        m["max_position_error_force_mode"] = float(np.max(np.abs(ep[force_mode]))) if force_mode.any() else 0.0
        units.update(rms_position_error_position_mode="m", max_position_error_force_mode="m")
        steady = _steady_mask(sc, rec)
        dev = float(np.max(np.abs(rec["f_s"][steady] - lim)) / lim) if steady.any() else math.inf
        m["steady_contact_max_deviation"] = dev
        m["steady_contact_samples"] = int(steady.sum())
        units.update(steady_contact_max_deviation="fraction of the limit", steady_contact_samples="1")
        claims += [
            Claim("slave position tracking in position mode, RMS of x_s - alpha x_m (5.7), 0.1 nm strain gauge",
                  m["rms_position_error_position_mode"], "<=", POSITION_RMS_BOUND_M, "m"),
            Claim("steady contact force within 2 % of the hybrid limit while the operator pushes beyond it "
                  "(largest deviation)", dev, "<=", LIMIT_STEADY_BOUND, "fraction of the limit"),
            Claim("peak slave contact force within 1.1x the limit (the reflex bounds it)",
                  m["peak_slave_force"] / lim, "<=", LIMIT_PEAK_BOUND, "x limit"),
        ]
    else:
        claims += [
            Claim("slave position tracking, RMS of x_s - alpha x_m over the run (5.7), 0.1 nm strain gauge",
                  m["rms_position_error"], "<=", POSITION_RMS_BOUND_M, "m"),
            Claim("unconstrained: the hybrid's force mode never engages (share of samples)",
                  m["force_mode_share"], "<=", FORCE_MODE_SHARE_BOUND, "1"),
            Claim("unconstrained: the peak contact force stays below the hybrid limit",
                  m["peak_slave_force"] / lim, "<=", 1.0, "x limit"),
            Claim("force tracking in contact, RMS(F_m + beta F_s) / RMS(beta F_s) (5.8)", ratio, "<=",
                  FELT_FORCE_RATIO_BOUND, "1"),
        ]
    base = name.replace(".", "_")
    title = "Scaled Ex 2 (hybrid engaged)" if engaged else "Scaled Ex 1 (unconstrained)"
    figs = _figures(out, base, title, b, rec, ep, ef, sc.magnify_s)
    if engaged:
        f = f"{base}_hybrid.png"
        figures.stacked(out / f, t, [
            {"ylabel": "force [N]", "series": [("slave F_s", rec["f_s"], None),
                                                ("hybrid limit", np.full_like(t, lim), {"linestyle": "--"})],
             "title": "hybrid controller on the slave: contact force and its limit"},
            {"ylabel": "F_lim - F_s [N]", "series": [("hybrid force error", lim - rec["f_s"], None)]},
            {"ylabel": "mode", "series": [("0 position, 1 force+", mode, None)]},
        ])
        figs.append(f)
    return ExperimentResult(metrics=m, units=units, claims=claims, figures=figs, notes={
        "link": "0 ms one-way (one tick)", "obstacle_stiffness_n_per_m": b.slave.wall.stiffness,
        "alpha_m_per_rad": b.alpha, "beta_nm_per_n": b.beta})


def run_fig511(sc: ScaledHybridScenario, out: Path) -> ExperimentResult:
    return _run_hybrid(sc, out, "fig5.11", engaged=False)


def run_fig513(sc: ScaledHybridScenario, out: Path) -> ExperimentResult:
    return _run_hybrid(sc, out, "fig5.13", engaged=True)


def felt_force_timing(t: np.ndarray, felt: np.ndarray, steady: float, hit_s: float, back_s: float,
                      f_s: np.ndarray) -> dict:
    """How fast the felt force follows the obstacle, in s (inf when it never happens).

    Contact starts at the first sample with F_s > 0 after ``hit_s`` - 0.1 s and ends at the first sample without
    contact after ``back_s`` - 0.1 s. ``rise_half_s``/``rise_90_s``: from contact until ``felt`` first reaches
    50 %/90 % of ``steady``; ``fall_half_s``/``fall_10_s``: from the end of contact until it first drops below
    50 %/10 % of it.
    """
    contact = f_s > 1e-6
    out = {"rise_half_s": math.inf, "rise_90_s": math.inf, "fall_half_s": math.inf, "fall_10_s": math.inf}
    after = np.flatnonzero(contact & (t >= hit_s - 0.1))
    if not after.size:
        return out
    k0 = after[0]
    for key, frac in (("rise_half_s", 0.5), ("rise_90_s", 0.9)):
        k = np.flatnonzero((t >= t[k0]) & (felt >= frac * steady))
        if k.size:
            out[key] = float(t[k[0]] - t[k0])
    gone = np.flatnonzero(~contact & (t >= back_s - 0.1))
    if gone.size:
        k1 = gone[0]
        for key, frac in (("fall_half_s", 0.5), ("fall_10_s", 0.1)):
            k = np.flatnonzero((t >= t[k1]) & (np.abs(felt) <= frac * steady))
            if k.size:
                out[key] = float(t[k[0]] - t[k1])
    return out


def run_fig521(sc: ScaledTaskScenario, out: Path) -> ExperimentResult:
    b = sc.bilateral
    rec = run(b)
    m, units, ep, ef, contact = _common(b, rec)
    t = rec["t"]
    felt = -rec["f_m"]          # what the master exerts on the hand, sign of the slave's force: -F_m = beta F_s
    hold = (t >= sc.hit_s + 0.5) & (t <= sc.back_s - 0.5) & contact
    steady = float(np.mean(b.beta * rec["f_s"][hold])) if hold.any() else math.nan
    tim = felt_force_timing(t, felt, steady, sc.hit_s, sc.back_s, rec["f_s"])
    track = _rms(ef[hold]) / steady if hold.any() else math.inf
    m.update(felt_force_steady=steady, felt_force_tracking=track, **{f"felt_force_{k}": v for k, v in tim.items()})
    units.update(felt_force_steady="N·m", felt_force_tracking="1", **{f"felt_force_{k}": "s" for k in tim})
    claims = [
        Claim("slave position tracking, RMS of x_s - alpha x_m over the run (5.15), 0.1 nm strain gauge",
              m["rms_position_error"], "<=", POSITION_RMS_BOUND_M, "m"),
        Claim("the operator feels the hit: -F_m reaches half its steady value within 20 ms of contact",
              tim["rise_half_s"], "<=", FELT_RISE_BOUND_S, "s"),
        Claim("in the contact, RMS(F_m + beta F_s) within 2 % of the felt force (5.16)", track, "<=",
              FELT_TRACK_BOUND, "1"),
        Claim("the obstacle's retreat is felt: -F_m below half its steady value within 20 ms of losing contact",
              tim["fall_half_s"], "<=", FELT_FALL_BOUND_S, "s"),
    ]
    figs = _figures(out, "fig5_21", "Task-based scaled", b, rec, ep, ef, sc.magnify_s)
    f = "fig5_21_obstacle.png"
    xw = np.array([_wall_pos(b, ti) for ti in t[::100]])
    figures.stacked(out / f, t[::100], [
        {"ylabel": "position [nm]", "series": [("obstacle surface", xw * NM, None),
                                               ("slave x_s", rec["x_s"][::100] * NM, None)],
         "title": "the moving obstacle (hits at 22 s, moves back at 48 s)"},
        {"ylabel": "force [N]", "series": [("slave F_s", rec["f_s"][::100], None)]},
    ])
    figs.append(f)
    return ExperimentResult(metrics=m, units=units, claims=claims, figures=figs, notes={
        "link": "0 ms one-way (one tick)", "obstacle_stiffness_n_per_m": b.slave.wall.stiffness,
        "alpha_m_per_rad": b.alpha, "beta_nm_per_n": b.beta})


def _wall_pos(b: BilateralScenario, t: float) -> float:
    return evaluate(b.slave.wall.position, float(t))[0]


register(Experiment("fig5.11", "Scaled RE-40 -> PEA force-hybrid, unconstrained (reduces to force-position)",
                    "5.11-5.12", ScaledHybridScenario(), run_fig511))
register(Experiment("fig5.13", "Scaled RE-40 -> PEA force-hybrid, the reflex holds the force limit",
                    "5.13-5.15", ScaledHybridScenario(bilateral=hybrid_scenario(
                        35.0, 1.0, 17.0, virtual_damping_nms_per_rad=THESIS_DAMPING)), run_fig513))
register(Experiment("fig5.21", "Scaled RE-40 -> PEA task-based control with a moving obstacle",
                    "5.21-5.22", ScaledTaskScenario(), run_fig521))
