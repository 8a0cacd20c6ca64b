"""RE-40 experiments (experiments.ch3_re40): lockstep runs asserted against the thesis's bounds.

Bounds come from the thesis text or the task's specification, never from the code's own outputs:
* Fig. 3.21: "the errors never exceed one increment of the incremental encoder" -> 1 count (measured error).
* Figs 3.19-3.20: a one-count square wave; each edge reached within 10 ms (the thesis sees ~7.5 ms through the
  encoder), the true error never above one count.
* Figs 3.5-3.6: the observer's noise band from its own physics (one count transition -> J res w^2, checked
  here against the observer directly), torque tracking within 3 % of the reference amplitude.
* Figs 4.5-4.8: the steady contact torque within 2 % of the limit on both sides, first contact <= 10 %, the
  limit from the controller (current <= 50 % of the amplifier's limit) and a changed limit moves the torque.
"""

import dataclasses
import json
import math

import numpy as np
import pytest

from common.observers import ForceObserver, ObserverParams, ObserverState
from common.plants import RE40
from experiments import ch3_re40 as re
from experiments import framework

COUNT = 2 * math.pi / 2000


# --------------------------------------------------------------------------- position control (3.19-3.21)


@pytest.mark.parametrize("phase", [0.5, 0.0, 0.77])
def test_fig3_21_sine_measured_error_within_one_count(phase):
    sc = dataclasses.replace(re.PositionScenario(), duration_s=2.2,
                             encoder=dataclasses.replace(re.PositionScenario().encoder, phase_counts=phase))
    assert sc.controller.slope.kind == "second_unbounded"  # the adaptive slope of Fig. 3.18b
    d = re.simulate_position(sc)
    sel = d["t"] >= 0.2
    em = np.abs(d["ref"] - d["x_meas"])[sel] / COUNT
    assert em.max() <= 1.0
    # the reference really is a 1 rad sine that the rotor followed (not a trivially small signal)
    assert np.ptp(d["x"]) > 1.9


@pytest.mark.parametrize("phase", [0.5, 0.4, 0.6])
def test_fig3_19_square_edges_reached_and_error_within_one_count(phase):
    base = re._square_scenario()
    sc = dataclasses.replace(base, duration_s=0.6,
                             encoder=dataclasses.replace(base.encoder, phase_counts=phase))
    d = re.simulate_position(sc)
    ref, x = d["ref"], d["x"]
    assert set(np.unique(ref).tolist()) == {0.0, COUNT}
    edges = np.nonzero(np.diff(ref))[0] + 1
    assert len(edges) >= 5
    for j, i0 in enumerate(edges):
        i1 = edges[j + 1] if j + 1 < len(edges) else len(ref)
        within = np.nonzero(np.abs(ref[i0:i1] - x[i0:i1]) < 0.5 * COUNT)[0]
        assert within.size, f"edge {j} never reached"
        assert within[0] * sc.dt_s <= 10e-3
    assert np.max(np.abs(ref - x)) / COUNT <= 1.0 + 1e-9


# --------------------------------------------------------------------------- torque control (3.5-3.6)


def test_observer_band_is_the_one_count_transient():
    """Independent check of the band J res w^2 used by the claims: feed the observer a one-count step at rest."""
    w = 200.0
    dt = 1e-4
    obs = ForceObserver(ObserverParams(cutoff_rad_s=w), RE40.inertia_kgm2, RE40.viscous_nms_per_rad,
                        RE40.torque_constant_nm_per_a, dt)
    st = ObserverState(0.0)
    out = [obs.step(st, 0.0 if k < 50 else COUNT, 0.0) for k in range(400)]
    peak = max(abs(v) for v in out)
    band = RE40.inertia_kgm2 * COUNT * w ** 2
    assert peak == pytest.approx(band, rel=0.05)


@pytest.mark.parametrize("which", ["fig3.5", "fig3.6"])
def test_force_control_on_observed_torque(which):
    sc = framework.get(which).default_scenario
    d = re.simulate_force(sc)
    m = re.force_metrics(sc, d)
    band = RE40.inertia_kgm2 * COUNT * sc.observer.cutoff_rad_s ** 2
    assert m["settled_fraction"] > 0.5
    assert m["observed_minus_true_rms_nm"] <= 0.5 * band
    assert m["observed_minus_true_max_nm"] <= 2.0 * band
    assert m["tracking_error_rms_nm"] <= 0.03 * np.max(np.abs(d["ref"]))
    # the rotor really pressed on the obstacle: the true torque reached the reference's level
    assert np.max(d["f_true"]) >= 0.9 * np.max(d["ref"])
    if which == "fig3.6":
        assert np.ptp(d["x_wall"]) >= 0.3  # the obstacle moved


# --------------------------------------------------------------------------- hybrid control (4.5-4.8)


@pytest.fixture(scope="module")
def hybrid_short():
    sc = dataclasses.replace(framework.get("fig4.5").default_scenario, duration_s=4.5)
    return sc, re.run_sine_hybrid(sc)


def test_hybrid_steady_contact_torque_within_two_percent(hybrid_short):
    sc, d = hybrid_short
    m = re.hybrid_steady(sc, d)
    assert m["steady_pos_samples"] > 2000 and m["steady_neg_samples"] > 2000
    assert m["steady_pos_worst_window_mean_rel_dev"] <= 0.02
    assert m["steady_neg_worst_window_mean_rel_dev"] <= 0.02
    # instantaneously the torque stays within the observer's one-count band of the limit
    band = RE40.inertia_kgm2 * COUNT * sc.observer.cutoff_rad_s ** 2
    assert m["steady_pos_max_rel_dev"] * sc.force_limit <= 2 * band
    assert m["steady_neg_max_rel_dev"] * sc.force_limit <= 2 * band
    # no crash anywhere in the run: the torque never far beyond the limit
    assert np.max(np.abs(d["f_true"])) <= 1.10 * sc.force_limit


def test_hybrid_limit_is_not_an_actuator_clamp(hybrid_short):
    sc, d = hybrid_short
    contact = d["f_true"] != 0.0
    assert contact.any()
    assert np.max(np.abs(d["u"][contact])) <= 0.5 * sc.plant.current_limit_a
    in_force = np.isin(d["mode"][contact], [1, 2])
    assert in_force.mean() >= 0.9


def test_hybrid_first_contact_overshoot():
    sc = framework.get("fig4.5").default_scenario
    r = re.approach_overshoot(sc, 1.0, 2.0, 0.03)
    assert r["overshoot"] <= 0.10
    assert r["final_rel"] == pytest.approx(1.0, abs=0.02)


@pytest.mark.parametrize("f_lim", [0.02, 0.04])
def test_hybrid_changed_limit_moves_the_steady_force(f_lim):
    sc = dataclasses.replace(framework.get("fig4.5").default_scenario, duration_s=4.5)
    d = re.run_sine_hybrid(sc, f_lim=f_lim)
    m = re.hybrid_steady(sc, d)
    assert m["steady_pos_samples"] > 1000 and m["steady_neg_samples"] > 1000
    assert m["steady_pos_worst_window_mean_rel_dev"] <= 0.02
    assert m["steady_neg_worst_window_mean_rel_dev"] <= 0.02
    band = RE40.inertia_kgm2 * COUNT * sc.observer.cutoff_rad_s ** 2
    assert m["steady_pos_max_rel_dev"] * f_lim <= 2 * band
    assert m["steady_neg_max_rel_dev"] * f_lim <= 2 * band


# --------------------------------------------------------------------------- framework wiring


def test_registered_and_runs_through_the_framework(tmp_path):
    names = {e.name for e in framework.all_experiments()}
    assert {"fig3.5", "fig3.6", "fig3.19", "fig3.21", "fig4.5"} <= names
    summary = framework.run_experiment("fig3.19", out_dir=tmp_path, overrides=["duration_s=0.5"])
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["experiment"] == "fig3.19"
    assert on_disk["scenario"]["duration_s"] == 0.5
    for f in summary["figures"]:
        assert (tmp_path / f).exists() and f.endswith(".png")
    assert len(summary["claims"]) == 2
