"""Chapter-4 PEA experiments (experiments/ch4.py): the claims of thesis Section 4.4, in lockstep.

Each scenario is simulated once (module fixtures) with a shortened duration that still holds a whole contact:
the 0..20 um position sine (period 4 s) enters the wall at 12 um near t = 1.13 s and leaves it near t = 2.87 s,
so 3 s covers free motion, first contact, force mode and the release back to position mode. The bounds are the
thesis's (0.05 um in position mode) and the project's (2 % force tracking, 1 % for the Fig. 4.2 steps, 5 %
first-contact overshoot where the thesis claims none, 1 V of voltage headroom in contact).
"""

import json
import math

import numpy as np
import pytest

from common.smc import MODE_FORCE_POS, MODE_POSITION
from experiments import ch4

DUR_HYBRID_S = 3.0


@pytest.fixture(scope="module")
def fig49():
    sc = ch4.Fig49Scenario(duration_s=DUR_HYBRID_S)
    return sc, ch4.simulate(sc)


@pytest.fixture(scope="module")
def fig415():
    sc = ch4.Fig415Scenario(duration_s=DUR_HYBRID_S, seed=2)
    return sc, ch4.simulate(sc)


@pytest.fixture(scope="module")
def fig421():
    sc = ch4.Fig421Scenario(duration_s=DUR_HYBRID_S, seed=3)
    return sc, ch4.simulate(sc)


def _claims(sc, log):
    metrics, _, claims, _ = ch4.hybrid_metrics(sc, log)
    return metrics, claims


def _contact_cycle_seen(sc, log):
    """The run went position -> force -> position, with the force mode while the tip is on the wall."""
    iv = ch4.force_intervals(log["mode"], sc.dt_s, sc.analysis.transition_window_s)
    assert len(iv) == 1
    a, b = iv[0]
    assert b < log["t"].shape[0] - 1000, "the tip must be released back to position mode within the run"
    assert np.all(log["mode"][:a] == MODE_POSITION) and np.all(log["mode"][b + 300:] == MODE_POSITION)
    # force mode only in contact, and the reference lies beyond the wall there (the wall stops the tip)
    inside = slice(a + 100, b - 100)
    assert np.all(log["f"][inside] > 0.0)
    assert np.all(log["x_ref"][inside] > log["x_wall"][inside])
    assert np.all(log["mode"][inside] != MODE_POSITION)
    # mostly the positive limit; the negative side's estimator/cap may bound the retreat for a few samples at a
    # downward step of a square reference (reported as force_neg_samples_in_positive_contact)
    assert np.mean(log["mode"][inside] == MODE_FORCE_POS) > 0.99


@pytest.mark.parametrize("name", ["fig49", "fig415", "fig421"])
def test_position_mode_error_below_thesis_bound(name, request):
    sc, log = request.getfixturevalue(name)
    _contact_cycle_seen(sc, log)
    err, n = ch4.position_mode_error(log, sc.analysis.transition_window_s)
    assert n > 12000  # position mode before contact (~1.15 s) and after release (~0.1 s)
    assert err <= ch4.POSITION_ERROR_BOUND_UM * 1e-6  # 0.05 um, thesis Section 4.4


@pytest.mark.parametrize("name", ["fig49", "fig421"])
def test_sine_and_triangle_force_tracking_within_2_percent(name, request):
    sc, log = request.getfixturevalue(name)
    iv = ch4.force_intervals(log["mode"], sc.dt_s, sc.analysis.transition_window_s)
    rms, n = ch4.force_rms_error(log, iv, sc.analysis.settle_s)
    assert n > 10000
    assert rms <= 0.02 * abs(sc.force_reference.amplitude)
    # the reference really varies over the settled force-mode samples (not a constant in disguise)
    sel = ch4._settled_mask(log, iv, sc.analysis.settle_s)
    assert np.ptp(log["f_ref"][sel]) > abs(sc.force_reference.amplitude)


def test_square_force_steady_within_2_percent(fig415):
    sc, log = fig415
    iv = ch4.force_intervals(log["mode"], sc.dt_s, sc.analysis.transition_window_s)
    segs = ch4.step_segments(log, iv, sc.analysis.settle_s)
    assert len(segs) >= 3
    assert {round(s["ref"], 6) for s in segs} == {1.0, 3.0}  # both levels of the square wave held
    for s in segs:
        assert abs(s["mean"] - s["ref"]) <= 0.02 * s["ref"], s


@pytest.mark.parametrize("name", ["fig49", "fig415", "fig421"])
def test_first_contact_overshoot_and_voltage_headroom(name, request):
    sc, log = request.getfixturevalue(name)
    iv = ch4.force_intervals(log["mode"], sc.dt_s, sc.analysis.transition_window_s)
    os_pct = ch4.first_contact_overshoot(log, sc.analysis.overshoot_window_s)
    assert math.isfinite(os_pct) and os_pct <= ch4.OVERSHOOT_BOUND_PCT
    head, n = ch4.voltage_headroom(log)
    assert n > 10000
    lo, hi = sc.plant.voltage_min_v, sc.plant.voltage_max_v
    contact = log["f"] > 0
    assert np.all(log["u"][contact] > lo + 1.0) and np.all(log["u"][contact] < hi - 1.0)
    assert head >= 1.0
    # the peak force stays at the hybrid limit, far below what the position reference would press
    k_e = sc.wall.stiffness
    would = k_e * np.max(log["x_ref"] - log["x_wall"])
    assert np.max(log["f"]) <= 1.05 * np.max(log["f_ref"]) < 0.5 * would


def test_claims_of_the_experiment_match(fig49):
    sc, log = fig49
    _, claims = _claims(sc, log)
    assert len(claims) == 4 and all(c.passed for c in claims), [c.describe() for c in claims]


def test_fig42_cascaded_force_steps_within_1_percent(tmp_path):
    sc = ch4.Fig42Scenario(duration_s=1.6, seed=4)
    log = ch4.simulate(sc, force_only=True)
    n = log["t"].shape[0]
    segs = ch4.step_segments(log, [(0, n)], sc.analysis.settle_s)
    assert len(segs) == 3  # 2 N, 1 N, 2 N (the last 0.1 s is shorter than the settling window)
    step = 2 * abs(sc.force_reference.amplitude)
    for s in segs[1:]:
        assert abs(s["mean"] - s["ref"]) <= 0.01 * step, s
    metrics, _, claims = ch4.fig42_metrics(sc, log)
    assert all(c.passed for c in claims), [c.describe() for c in claims]
    assert metrics["step_rise_time_10_90_ms"] < 50.0


def test_time_since_transition_and_intervals_on_a_synthetic_mode_trace():
    mode = np.array([0, 0, 1, 1, 0, 1, 1, 1, 0, 0], dtype=np.int8)
    since = ch4.time_since_transition(mode, 0.5)
    assert np.isinf(since[0]) and np.isinf(since[1])
    assert since.tolist()[2:] == [0.0, 0.5, 0.0, 0.0, 0.5, 1.0, 0.0, 0.5]
    # the one-sample gap (0.5 s) merges under a 1 s window, not under a 0.5 s one
    assert ch4.force_intervals(mode, 0.5, 1.0) == [(2, 8)]
    assert ch4.force_intervals(mode, 0.5, 0.5) == [(2, 4), (5, 8)]


def test_registered_experiment_writes_summary_and_figures(tmp_path):
    from experiments import framework
    framework.run_experiment("fig4.2", tmp_path / "run", overrides=["duration_s=1.2"])
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["experiment"] == "fig4.2"
    for name in ("fig4_2.png", "fig4_2_step.png"):
        assert (tmp_path / "run" / name).stat().st_size > 10_000
    assert all(c["pass"] for c in summary["claims"]), summary["claims"]
