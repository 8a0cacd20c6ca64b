"""Chapter-3 PEA experiments in lockstep: the claims of figs 3.1, 3.2-3.4 and 3.10-3.16 against the thesis bounds.

Bounds come from the thesis / the experiment brief (10 nm RMS tracking, within 10 % of the hysteresis-free
plant, 1 % steady-state force error, settling within 20 % of a step), never from this code's own outputs.
The runs use the experiments' default durations (they take well under a second each); runs through the
framework are shortened where the claim stays meaningful (the settled windows still span 45 ms / 0.2 s).
"""

import dataclasses
import json

import numpy as np
import pytest

from common.environment import Trajectory
from common.params import ConfigError
from experiments import ch3_pea as ch3
from experiments import framework


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


# ----------------------------------------------------------------------------------------------------------
# fig3.1 position control
# ----------------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module", params=[1, 3])
def position_runs(request):
    # the default 2.5 s: the metric window t >= 0.5 s covers two full periods of the 1 Hz sine
    sc = ch3.PositionScenario(seed=request.param)
    runs = {"smpc": ch3.simulate_position(sc, use_smmrc=False),
            "smpc_smmrc": ch3.simulate_position(sc, use_smmrc=True),
            "smpc_smmrc_nohyst": ch3.simulate_position(sc, use_smmrc=True, hysteresis=False)}
    return sc, runs, ch3.position_metrics(sc, runs)


def test_fig3_1_smpc_smmrc_rms_below_10nm(position_runs):
    sc, runs, met = position_runs
    d = runs["smpc_smmrc"]
    m = d["t"] >= sc.transient_s
    rms = _rms(d["x_ref"][m] - d["x"][m])          # recomputed from the TRUE position
    assert rms == pytest.approx(met["rms_error_smpc_smmrc_m"])
    assert rms <= 10e-9
    assert np.all(np.isfinite(d["x"]))


def test_fig3_1_smmrc_removes_hysteresis(position_runs):
    _, _, met = position_runs
    assert met["rms_error_smpc_smmrc_m"] / met["rms_error_smpc_smmrc_nohyst_m"] <= 1.10


def test_fig3_1_smpc_alone_measurably_worse(position_runs):
    _, _, met = position_runs
    assert met["rms_error_smpc_m"] / met["rms_error_smpc_smmrc_m"] >= 1.2


@pytest.mark.parametrize("plant_change", [{"stiffness_n_per_m": 7.2e6}, {"force_constant_n_per_v": 4.29},
                                          {"hyst_alpha": 0.5, "hyst_beta": 0.02}])
def test_fig3_1_claims_hold_with_plant_model_mismatch(plant_change):
    """The controllers know only Table A.2 (``nominal``); the simulated plant differs by 10 % or more."""
    sc = ch3.PositionScenario(plant=ch3.PEAParams(**plant_change), duration_s=1.5)
    runs = {"smpc": ch3.simulate_position(sc, use_smmrc=False),
            "smpc_smmrc": ch3.simulate_position(sc, use_smmrc=True)}
    met = ch3.position_metrics(sc, runs)
    assert met["rms_error_smpc_smmrc_m"] <= 10e-9
    assert met["rms_error_smpc_m"] / met["rms_error_smpc_smmrc_m"] >= 1.2


def test_fig3_1_weak_smpc_fails_the_10nm_bound():
    """The 10 nm claim discriminates: a third of the tuned C_x misses it (integral control lags the sine)."""
    sc0 = ch3.PositionScenario(duration_s=1.5)
    sc = dataclasses.replace(sc0, smpc=dataclasses.replace(sc0.smpc, c_per_s=sc0.smpc.c_per_s / 3.0))
    met = ch3.position_metrics(sc, {"smpc_smmrc": ch3.simulate_position(sc, use_smmrc=True)})
    assert met["rms_error_smpc_smmrc_m"] > 10e-9


def test_fig3_1_reference_is_the_thesis_sine():
    ref = ch3.PositionScenario().reference
    t = np.linspace(0.0, 2.0, 20001)
    from common.environment import evaluate_array
    x, _ = evaluate_array(ref, t)
    assert x.max() - x.min() == pytest.approx(40e-6, rel=1e-6)   # 40 um peak to peak
    assert ref.frequency_hz == 1.0


def test_fig3_1_strain_gauge_noise_feeds_the_controller(position_runs):
    _, runs, _ = position_runs
    d = runs["smpc_smmrc"]
    noise = d["x_meas"] - d["x"]
    assert np.std(noise) == pytest.approx(0.1e-9, rel=0.05)  # the 0.1 nm strain gauge


# ----------------------------------------------------------------------------------------------------------
# fig3.2 / fig3.4 force control
# ----------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("stiffness", [1e6, 2e6, 5e6])
def test_fig3_2_steady_state_force_error_below_1_percent(stiffness):
    sc0 = ch3.ForceScenario(seed=2)
    sc = dataclasses.replace(sc0, wall=dataclasses.replace(sc0.wall, stiffness=stiffness))
    d = ch3.simulate_force(sc)
    m = d["t"] >= sc.settle_s
    step = sc.reference.amplitude
    assert np.mean(np.abs(d["f_ref"][m] - d["f"][m])) <= 0.01 * step
    # the force is the load cell's: F = K_e (x - x_wall) in contact (the wall is at 0 and undamped at rest)
    assert np.mean(d["f"][m]) == pytest.approx(stiffness * np.mean(d["x"][m]), rel=1e-3)
    # the controller sees the noisy load cell, the metric uses the true force
    assert np.std(d["f_meas"][m] - d["f"][m]) == pytest.approx(2e-3, rel=0.15)


def test_fig3_4_sine_force_rms_error_below_2_percent():
    sc = dataclasses.replace(ch3.FIG3_4_DEFAULT, seed=4)
    d = ch3.simulate_force(sc)
    m = d["t"] >= sc.settle_s
    amp = sc.reference.amplitude
    assert _rms(d["f_ref"][m] - d["f"][m]) <= 0.02 * amp
    assert np.min(d["f"][m]) > 0.0   # stays in contact with the load cell


def test_fig3_2_rejects_a_sine_reference():
    with pytest.raises(ConfigError):
        ch3.run_fig3_2(ch3.FIG3_4_DEFAULT, None)


# ----------------------------------------------------------------------------------------------------------
# fig3.10-3.16 SMMRC open-loop steps
# ----------------------------------------------------------------------------------------------------------

def _step_scenario(step_m, seed=1, **kw):
    return ch3.OpenLoopStepScenario(reference=Trajectory(kind="step", offset=10e-6, amplitude=step_m, start_s=0.3),
                                    seed=seed, **kw)


@pytest.mark.parametrize("step_m", [1e-6, 5e-9, 1e-9, 0.5e-9])
@pytest.mark.parametrize("seed", [1, 4, 9])
def test_open_loop_step_settles_within_20_percent(step_m, seed):
    sc = _step_scenario(step_m, seed)
    d = ch3.simulate_open_loop(sc, use_smmrc=True)
    t, x = d["t"], d["x"]                              # TRUE plant position
    m = t >= sc.reference.start_s + sc.settling_s
    target = 10e-6 + step_m
    assert abs(np.mean(x[m]) - target) <= 0.2 * step_m
    assert np.max(np.abs(x[m] - target)) <= 0.2 * step_m
    # the plant follows the desired (nominal linear) model
    assert _rms(x[m] - d["x_model"][m]) <= 0.1 * step_m


@pytest.mark.parametrize("step_m", [1e-6, 0.5e-9])
def test_open_loop_without_smmrc_misses_the_step(step_m):
    """Hysteresis makes the open-loop plant miss: the thesis's 15-20 % hysteresis, so at least 10 % here."""
    sc = _step_scenario(step_m)
    d = ch3.simulate_open_loop(sc, use_smmrc=False)
    met = ch3.open_loop_metrics(sc, ch3.simulate_open_loop(sc, use_smmrc=True), d)
    assert met["open_loop_step_miss_fraction"] >= 0.1
    assert met["settled_mean_error_fraction"] <= 0.2


@pytest.mark.parametrize("plant_change", [{"stiffness_n_per_m": 8.8e6}, {"force_constant_n_per_v": 3.51}])
def test_open_loop_step_settles_with_plant_model_mismatch(plant_change):
    sc = _step_scenario(1e-9, plant=ch3.PEAParams(**plant_change))
    met = ch3.open_loop_metrics(sc, ch3.simulate_open_loop(sc, use_smmrc=True))
    assert met["settled_mean_error_fraction"] <= 0.2
    assert met["settled_max_deviation_fraction"] <= 0.2


def test_open_loop_without_hysteresis_the_inverse_model_is_exact():
    """Oracle: with no hysteresis the plant IS the model, so k x / T_em = u_in gives x = x_ref at rest."""
    sc = _step_scenario(1e-6, plant=ch3.PEAParams(hysteresis=False))
    d = ch3.simulate_open_loop(sc, use_smmrc=False)
    m = d["t"] >= 0.31
    assert np.max(np.abs(d["x"][m] - (10e-6 + 1e-6))) <= 1e-12


def test_open_loop_weak_smmrc_fails_the_settling_claim():
    """The settling claim discriminates: an SMMRC with a thousandth of the gain cannot remove the hysteresis."""
    sc0 = _step_scenario(5e-9)
    sc = dataclasses.replace(sc0, smmrc=dataclasses.replace(sc0.smmrc, c_per_s=sc0.smmrc.c_per_s * 1e-3))
    d = ch3.simulate_open_loop(sc, use_smmrc=True)
    met = ch3.open_loop_metrics(sc, d)
    assert met["settled_max_deviation_fraction"] > 0.2


# ----------------------------------------------------------------------------------------------------------
# through the framework (teleop experiment run ...)
# ----------------------------------------------------------------------------------------------------------

def test_registered_experiments():
    names = {e.name for e in framework.all_experiments()}
    assert {"fig3.1", "fig3.2", "fig3.4", "fig3.10", "fig3.14", "fig3.15", "fig3.16"} <= names


@pytest.mark.parametrize("name,overrides", [("fig3.16", ["duration_s=0.35"]),
                                            ("fig3.2", ["duration_s=0.8"])])
def test_run_experiment_writes_summary_and_figures(tmp_path, name, overrides):
    summary = framework.run_experiment(name, out_dir=tmp_path, overrides=overrides)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["claims"] == summary["claims"]
    assert summary["claims"] and summary["all_claims_pass"]
    for f in summary["figures"]:
        assert f.endswith(".png") and (tmp_path / f).stat().st_size > 1000
