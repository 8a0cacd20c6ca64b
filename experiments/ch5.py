"""Chapter 5 with two RE-40s: the force-hybrid architecture (Figs 5.4-5.10) and task-based control (5.18-5.20).

Both run the lockstep bilateral runner (:mod:`experiments.lockstep`) on an unscaled RE-40 pair (A.3) with a
0 ms link (the thesis ran both sides on one dSpace board: one tick of latency). The operator pushes the master
so that the slave meets a 2 N·m/rad wall at 1 rad twice, holding each time, then retracts:

* fig5.4: the slave runs the cascaded hybrid SMHC with +-30 mN·m torque references (the reflex, Section 5.4),
  the master the SMFC tracking -F_s. In free motion the pair is transparent (position and torque track); in
  contact the slave holds its torque at the limit while the operator, feeling that torque, pushes further:
  the master-slave position error grows there by design (the thesis's Section 5.4.1 remarks on it).
* fig5.18: both sides run the task-based law (5.43) on sigma_x, sigma_f; no force limit.

What the thesis only shows as figures is turned into claims: free-motion position tracking and the torque
error F_m + F_s (5.16) within 2 mrad / 2 mN·m RMS (the project's bilateral bounds at 0 ms); for the hybrid, the
steady contact torque within 2 % of the limit and the peak within 1.1x of it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from common.environment import HandParams, WallParams, constant, keyframes
from common.params import Params, param
from experiments import figures
from experiments.framework import Claim, Experiment, ExperimentResult, register
from experiments.lockstep import metrics, run
from link.scenario import BilateralScenario
from master.side import MasterParams
from slave.side import SlaveParams


def _two_pushes() -> HandParams:
    return HandParams(stiffness=0.5, damping=0.01, intent=keyframes(
        (0.0, 1.0, 4.0, 6.0, 8.0, 9.0, 12.0, 14.0, 17.0, 18.0),
        (0.0, 0.0, 1.2, 1.2, 0.5, 0.5, 1.3, 1.3, 0.0, 0.0)))


def _scenario(arch: str) -> BilateralScenario:
    return BilateralScenario(
        arch=arch, duration_s=18.0, hold_window_s=(4.5, 6.0),
        # the thesis's master law (no virtual damper: experiments.ch5_scaled.THESIS_DAMPING)
        master=MasterParams(hand=_two_pushes(), virtual_damping_nms_per_rad=0.0),
        slave=SlaveParams(wall=WallParams(side=1, stiffness=2.0, damping=0.002, position=constant(1.0)),
                          force_limit=0.03))


@dataclasses.dataclass(frozen=True)
class Ch5Scenario(Params):
    """A chapter-5 RE-40 pair experiment: the bilateral scenario plus the analysis windows."""

    bilateral: BilateralScenario = param(factory=lambda: _scenario("b"), help="the bilateral run")
    second_hold_s: tuple[float, ...] = param((12.5, 14.0), unit="s", help="(start, end) of the second hold")
    magnify_position_s: tuple[float, ...] = param((9.0, 12.0), unit="s", help="magnified position error window")
    magnify_force_s: tuple[float, ...] = param((5.0, 7.0), unit="s", help="magnified torque error window")


def _analyse(sc: Ch5Scenario, out: Path, name: str, title: str, hybrid: bool) -> ExperimentResult:
    b = sc.bilateral
    rec = run(b)
    m, units = metrics(b, rec)
    t = rec["t"]
    ep = rec["x_s"] - b.alpha * rec["x_m"]
    ef = rec["f_m"] + b.beta * rec["f_s"]
    contact = rec["f_s"] > 1e-6
    free = ~contact
    # free motion, away from the contact transitions (50 ms either side)
    near = np.convolve(contact.astype(float), np.ones(1001), mode="same") > 0
    free_far = free & ~near
    rms_free = float(np.sqrt(np.mean(ep[free_far] ** 2)))
    rms_ef = float(np.sqrt(np.mean(ef ** 2)))
    m["rms_position_error_free_motion"] = rms_free
    units["rms_position_error_free_motion"] = "rad"
    claims = [
        Claim("free-motion position tracking, RMS of x_s - x_m away from contact transitions (5.1)",
              rms_free, "<=", 2e-3, "rad"),
        Claim("torque tracking, RMS of F_m + F_s over the run (5.2, 5.16)", rms_ef, "<=", 2e-3, "N·m"),
    ]
    lim = b.slave.force_limit
    if hybrid:
        holds = []
        for h0, h1 in (b.hold_window_s, sc.second_hold_s):
            w = (t >= h0) & (t <= h1) & contact
            holds.append(float(np.mean(rec["f_s"][w])) if w.any() else 0.0)
        dev = max(abs(h - lim) / lim for h in holds)
        m["steady_contact_force_holds"] = holds
        units["steady_contact_force_holds"] = "N·m"
        claims += [
            Claim("steady slave contact torque within 2 % of the hybrid limit in both holds (Section 5.4)",
                  dev, "<=", 0.02, "fraction of the limit"),
            Claim("peak slave contact torque within 1.1x the limit (the reflex bounds it)",
                  m["peak_slave_force"] / lim, "<=", 1.1, "x limit"),
        ]
        mode = rec["mode"]
        m["mode_fraction"] = {"position": float(np.mean(mode == 0)), "force+": float(np.mean(mode == 1)),
                              "force-": float(np.mean(mode == 2))}
    figs = []
    base = name.replace(".", "_")
    f1 = f"{base}_positions.png"
    figures.stacked(out / f1, t, [
        {"ylabel": "position [rad]", "series": [("master x_m", rec["x_m"], None), ("slave x_s", rec["x_s"], None)],
         "title": f"{title}: master and slave positions"},
        {"ylabel": "x_s - x_m [rad]", "series": [("position error", ep, None)]},
    ])
    figs.append(f1)
    f2 = f"{base}_position_error_magnified.png"
    figures.magnified(out / f2, t, [("x_s - x_m", ep)], sc.magnify_position_s[0], sc.magnify_position_s[1],
                      "position error [rad]", f"magnified position error, {sc.magnify_position_s[0]:g} < t < "
                      f"{sc.magnify_position_s[1]:g} s")
    figs.append(f2)
    f3 = f"{base}_torques.png"
    figures.stacked(out / f3, t, [
        {"ylabel": "torque [N·m]", "series": [("master F_m", rec["f_m"], None), ("slave -F_s", -rec["f_s"], None)],
         "title": f"{title}: master and slave external torques"},
        {"ylabel": "F_m + F_s [N·m]", "series": [("torque error", ef, None)]},
    ])
    figs.append(f3)
    f4 = f"{base}_torque_error_magnified.png"
    figures.magnified(out / f4, t, [("F_m + F_s", ef)], sc.magnify_force_s[0], sc.magnify_force_s[1],
                      "torque error [N·m]", f"magnified torque error, {sc.magnify_force_s[0]:g} < t < "
                      f"{sc.magnify_force_s[1]:g} s")
    figs.append(f4)
    if hybrid:
        f5 = f"{base}_hybrid.png"
        figures.stacked(out / f5, t, [
            {"ylabel": "torque [N·m]", "series": [("slave F_s", rec["f_s"], None),
                                                   ("+limit", np.full_like(t, lim), {"linestyle": "--"}),
                                                   ("-limit", np.full_like(t, -lim), {"linestyle": "--"})],
             "title": "hybrid controller on the slave: torque and its references"},
            {"ylabel": "error [N·m]", "series": [("+limit - F_s", lim - rec["f_s"], None),
                                                 ("-limit - F_s", -lim - rec["f_s"], None)]},
            {"ylabel": "mode", "series": [("0 position, 1 force+, 2 force-", rec["mode"], None)]},
        ])
        figs.append(f5)
    return ExperimentResult(metrics=m, units=units, claims=claims, figures=figs,
                            notes={"link": "0 ms one-way (one tick), as on the thesis's single dSpace board"})


def run_fig54(sc: Ch5Scenario, out: Path) -> ExperimentResult:
    return _analyse(sc, out, "fig5.4", "Two RE-40s, force-hybrid", hybrid=True)


def run_fig518(sc: Ch5Scenario, out: Path) -> ExperimentResult:
    return _analyse(sc, out, "fig5.18", "Two RE-40s, task-based", hybrid=False)


register(Experiment("fig5.4", "Two RE-40s, force-hybrid architecture with the slave reflex (Section 5.4)",
                    "5.4-5.10", Ch5Scenario(), run_fig54))
register(Experiment("fig5.18", "Two RE-40s, task-based decentralised bilateral control (Section 5.5)",
                    "5.18-5.20", Ch5Scenario(bilateral=_scenario("c"), magnify_position_s=(16.0, 18.0)),
                    run_fig518))
