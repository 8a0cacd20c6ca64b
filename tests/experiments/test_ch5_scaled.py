"""Scaled bilateral control, RE-40 master -> PEA slave (Sections 5.4.1 and 5.5.5, Figs 5.11-5.15, 5.21-5.22).

Bounds come from the project's bilateral issue (scaled RE-40 -> PEA: <= 1 nm RMS slave position error with a
0.1 nm strain gauge), from Section 5.4 / chapter 4 (the reflex holds the contact force at its limit: within 2 %
in steady contact, peak within 1.1x) and from what "the operator feels the obstacle" must mean at a human's
time scale (the felt force follows the hit and the retreat within 20 ms, and tracks beta F_s within 2 %).
The runs are shortened versions of the registered experiments (one push instead of two; the obstacle hits at
7 s instead of 22 s); every assertion keeps its meaning: the slave moves tens of nm, the operator pushes the
slave's would-be force to 2.5x the limit, the obstacle hits a holding slave.
"""

import math

import numpy as np
import pytest

from experiments import ch5_scaled as c5
from experiments.lockstep import metrics, run


@pytest.mark.parametrize("arch", ["b", "c"])
def test_scaled_position_tracking_within_1nm(arch):
    sc = c5.hybrid_scenario(25.0, 3.0, 9.0, arch=arch)          # 0 -> 25 rad -> 0 (0 -> 25 nm -> 0)
    assert sc.alpha == pytest.approx(1e-9) and sc.beta == pytest.approx(1e-4)    # the thesis's Ex 1 scalings
    assert sc.slave.plant_kind == "pea"
    assert sc.slave.strain_gauge.noise_std == pytest.approx(0.1e-9)             # the 0.1 nm sensor
    rec = run(sc)
    m, units = metrics(sc, rec)
    assert units["rms_position_error"] == "m"
    assert m["stable"]
    assert np.ptp(rec["x_s"]) >= 20e-9                # it really moves tens of nanometres
    assert m["peak_slave_force"] >= 1.0               # and pushes into the obstacle (1.5 N at the top)
    assert m["rms_position_error"] <= 1e-9            # the issue: <= 1 nm RMS
    # the felt force is the scaled slave force (5.8), in contact on average
    contact = rec["f_s"] > 0.5
    assert np.mean(-rec["f_m"][contact]) == pytest.approx(sc.beta * np.mean(rec["f_s"][contact]), rel=0.1)


def test_hybrid_reflex_holds_the_force_limit():
    sc = c5.hybrid_scenario(35.0, 1.0, 9.0)           # would-be 2.5 N at the top against a 1 N limit
    lim = sc.slave.force_limit
    k_e = sc.slave.wall.stiffness
    x_w = sc.slave.wall.position.offset
    rec = run(sc)
    beyond = sc.alpha * rec["x_m"] - x_w
    assert np.max(beyond) * k_e >= 2.0 * lim           # the operator pushes far beyond the limit
    # steady contact: the operator's scaled position beyond the limit's penetration by 20 %, 50 ms after that
    mask = beyond > 1.2 * lim / k_e
    idx = np.flatnonzero(mask)
    assert idx.size > 0 and np.all(np.diff(idx) == 1)  # one push
    steady = idx[500:]
    assert steady.size > 10_000                        # > 1 s of steady contact
    f = rec["f_s"][steady]
    assert np.max(np.abs(f - lim)) <= 0.02 * lim       # within 2 % of the limit
    assert np.max(rec["f_s"]) <= 1.1 * lim             # peak within 1.1x
    # the reflex, not the amplifier, bounds the force; master and slave part by design in force mode
    assert np.max(rec["u_s"]) < sc.slave.pea.voltage_max_v - 10.0
    ep = np.abs(rec["x_s"] - sc.alpha * rec["x_m"])
    assert np.max(ep[steady]) >= 5e-9


def test_moving_obstacle_is_felt():
    hit, back = 7.0, 10.0
    sc = c5.ScaledTaskScenario(bilateral=c5.task_scenario(hit, back, 11.0), hit_s=hit, back_s=back,
                               magnify_s=(6.9, 7.3))
    b = sc.bilateral
    assert b.arch == "c" and b.alpha == pytest.approx(1e-8) and b.beta == pytest.approx(1e-3)
    rec = run(b)
    t, felt, fs = rec["t"], -rec["f_m"], rec["f_s"]
    m, _ = metrics(b, rec)
    assert m["stable"]
    assert m["rms_position_error"] <= 1e-9
    hold = (t >= hit + 0.5) & (t <= back - 0.5)
    steady = np.mean(b.beta * fs[hold])
    assert steady >= 5e-4                              # a 10 nm intrusion into 1e8 N/m: 1 N, 1 mN·m felt
    before = (t >= hit - 1.0) & (t < hit - 0.02)
    assert np.max(np.abs(felt[before])) <= 0.1 * steady   # nothing is felt before the hit
    tim = c5.felt_force_timing(t, felt, steady, hit, back, fs)
    assert tim["rise_half_s"] <= 0.02
    assert tim["fall_half_s"] <= 0.02
    ef = rec["f_m"][hold] + b.beta * fs[hold]
    assert math.sqrt(np.mean(ef ** 2)) <= 0.02 * steady


def test_the_thesis_experiments_run_the_thesis_master_law():
    """Every chapter-5 experiment whose master renders force (a, b) runs the thesis's SMFC, without the
    project's virtual damper (a later addition for a released master): with it, fig5.11's force tracking read
    941 % of the felt force against its <= 30 % claim (the damping force at the operator's speed is larger
    than this scaled felt force)."""
    from experiments import framework
    framework.load_all()
    seen = []
    for name, exp in framework._registry.items():
        sc = getattr(exp.default_scenario, "bilateral", exp.default_scenario)
        if not name.startswith("fig5.") or getattr(sc, "arch", None) not in ("a", "b"):
            continue
        seen.append(name)
        assert sc.master.virtual_damping_nms_per_rad == 0.0, name
    assert {"fig5.11", "fig5.13"} <= set(seen), seen
