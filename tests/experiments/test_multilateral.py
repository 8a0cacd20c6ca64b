"""The multilateral lockstep runner: one master (the operator's hand) and N-1 slaves on the task-based law.

Oracles from outside the code under test: the quasi-static force balance of the hand against the walls
(closed form below), the two-peer lockstep runner (architecture "c") for N = 2, and the claim bounds of the
issue. The two 10 s three-peer runs (0 ms and 5 ms) are shared by module-scoped fixtures.
"""

import dataclasses
import math

import numpy as np
import pytest

from common.bilateral import TaskParams
from common.environment import HandParams, WallParams, keyframes
from common.params import ConfigError
from experiments import framework
from experiments.lockstep import run as lockstep_run
from link.scenario import BilateralScenario
from experiments.multilateral import (LinkOverride, MultilateralScenario, SlaveSpec, link_seed, metrics, report,
                                      run)
from link.model import LinkParams

COUNT_RAD = 2 * math.pi / 2000        # one encoder count


def _static_balance(sc: MultilateralScenario) -> tuple[float, list[float]]:
    """Hand at its hold intent against the walls, every slave at the master's position (alpha = 1):
    K_h (x_h - x) = sum_i K_i max(x - w_i, 0), solved by bisection; returns x and each wall's force."""
    kh = sc.hand.stiffness
    xh = max(sc.hand.intent.values)
    walls = [(s.wall.stiffness, s.wall.position.offset) for s in sc.active_slaves]

    def residual(x):
        return kh * (xh - x) - sum(k * max(x - w, 0.0) for k, w in walls)

    lo, hi = 0.0, xh
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if residual(mid) > 0 else (lo, mid)
    x = 0.5 * (lo + hi)
    return x, [k * max(x - w, 0.0) for k, w in walls]


@pytest.fixture(scope="module")
def zero_delay():
    sc = MultilateralScenario()
    return sc, run(sc)


@pytest.fixture(scope="module")
def five_ms():
    sc = MultilateralScenario(link=LinkParams(delay_ms=5.0))
    return sc, run(sc)


def test_claims_hold_at_zero_delay(zero_delay, tmp_path):
    sc, rec = zero_delay
    assert sc.n_peers == 3
    res = report(sc, rec, tmp_path)
    failed = [c.describe() for c in res.claims if not c.passed]
    assert not failed, failed
    m = res.metrics
    for i in (1, 2):
        assert m[f"rms_position_error_{i}"] <= 2e-3
    assert m["rms_force_balance_error"] <= 2e-3
    assert m["hold_balance_ratio"] <= 0.01
    assert m["stable"]
    for f in res.figures:
        assert (tmp_path / f).stat().st_size > 1000, f


def test_operator_feels_the_sum_of_the_contacts(zero_delay):
    """In the hold each wall carries its share of the static balance and the hand holds against their sum."""
    sc, rec = zero_delay
    m, _ = metrics(sc, rec)
    x_eq, f_eq = _static_balance(sc)
    assert 1.0 < x_eq < 1.05 and all(f > 0.02 for f in f_eq)          # the scenario: both slaves touch
    for i, (spec, f) in enumerate(zip(sc.active_slaves, f_eq), start=1):
        # within half an encoder count of penetration of the static answer
        assert m[f"steady_contact_force_{i}"] == pytest.approx(f, abs=0.5 * COUNT_RAD * spec.wall.stiffness)
    assert m["slave_force_sum_hold"] == pytest.approx(sum(f_eq), rel=0.02)
    assert m["operator_force_hold"] == pytest.approx(m["slave_force_sum_hold"], rel=0.01)
    # and it is not just the mean: sample by sample the master's force mirrors the sum over the hold (up to
    # 6 s, when the operator starts to retract and the hand's damping force b_h v_h steps by 4.2 mN·m)
    t = rec["t"]
    hold = (t >= 4.5) & (t < 6.0)
    f = rec["f"]
    assert np.max(np.abs(f[hold, 0] + f[hold, 1] + f[hold, 2])) < 0.01 * np.mean(f[hold, 1] + f[hold, 2])


def test_stable_at_five_ms(five_ms):
    sc, rec = five_ms
    m, _ = metrics(sc, rec)
    assert m["stable"]
    assert m["max_rms_position_error"] <= 10e-3            # measured 6.7 mrad; the two-peer law: 4 mrad
    assert np.max(np.abs(rec["x"][:, 1] - rec["x"][:, 2])) < 0.05   # the slave-slave mode stays put
    assert m["rms_force_balance_error"] <= 4e-3
    _, f_eq = _static_balance(sc)
    for i, (spec, f) in enumerate(zip(sc.active_slaves, f_eq), start=1):
        assert m[f"steady_contact_force_{i}"] == pytest.approx(f, abs=0.5 * COUNT_RAD * spec.wall.stiffness)
        assert m[f"contact_reentries_in_hold_{i}"] == 0
    assert np.max(np.abs(rec["u"][:, 1:])) < 0.9 * sc.slaves[0].plant.current_limit_a   # no saturated split


def test_two_peers_reproduce_the_lockstep_runner():
    """N = 2 through this runner is the two-peer runner's architecture c under delay and loss: bit for bit until
    the operator moves (1 s), then within 1e-7 of each signal's peak.

    Not bit for bit throughout since the two-peer runner is the node policy (experiments.lockstep): before the
    slave's first master sample its node holds it in place (a sample at its own position, force 0) where this
    runner gives the task law no sample. That changes the law's state in its last bits at ticks 0-1 and, once
    the peers move, the runs part by <= 3e-8 of the peak (measured: f_s 3.0e-8, x_s 1.7e-9, the rest <= 1e-13).
    A real difference in a law, plant or link gives 1e-4 or more."""
    lp = LinkParams(delay_ms=5.0, loss_prob=0.1)
    b = BilateralScenario(arch="c", duration_s=4.5, to_slave=lp, to_master=lp, seed=3)
    slave = SlaveSpec(wall=b.slave.wall, damping_estimate=b.task_damping_estimate)
    sc = MultilateralScenario(n_slaves=1, slaves=(slave,),
                              hand=b.master.hand, master_damping_estimate=b.task_damping_estimate, task=b.task,
                              link=lp, duration_s=4.5, seed=3)
    ref, got = lockstep_run(b), run(sc)
    assert np.max(ref["f_s"]) > 0.02                       # the run reaches the wall
    still = int(round(1.0 / b.dt_s))                       # the hand's intent starts moving at 1 s
    for name, col, i in (("x_m", "x", 0), ("x_s", "x", 1), ("f_m", "f", 0), ("f_s", "f", 1),
                         ("u_m", "u", 0), ("u_s", "u", 1), ("f_m_hat", "f_hat", 0), ("f_s_hat", "f_hat", 1)):
        r, g = ref[name], got[col][:, i]
        assert np.array_equal(r[:still], g[:still]), name
        assert np.max(np.abs(r - g)) <= 1e-7 * np.max(np.abs(r)), name


def test_same_seed_bit_identical_other_seed_differs():
    lp = LinkParams(delay_ms=2.0, jitter_ms=1.0, loss_prob=0.1)
    sc = MultilateralScenario(link=lp, duration_s=1.5)
    r1, r2 = run(sc), run(sc)
    for k in r1:
        assert np.array_equal(r1[k], r2[k]), k
    r3 = run(sc.replace(seed=7))
    assert not np.array_equal(r1["age"], r3["age"])


def test_three_slaves_track_in_free_motion():
    """N = 4 (the law is written for any N): a third, wall-less slave follows too."""
    hand = HandParams(stiffness=0.5, damping=0.01, intent=keyframes((0.0, 0.2, 1.2, 2.0), (0.0, 0.0, 0.4, 0.4)))
    slaves = MultilateralScenario().slaves + (SlaveSpec(wall=WallParams(enabled=False), alpha=0.5),)
    sc = MultilateralScenario(n_slaves=3, slaves=slaves, hand=hand, duration_s=2.0, hold_window_s=(1.5, 2.0))
    rec = run(sc)
    m, _ = metrics(sc, rec)
    assert rec["x"].shape[1] == 4
    assert m["stable"]
    assert rec["x"][-1, 0] > 0.35
    for i in (1, 2, 3):
        assert m[f"rms_position_error_{i}"] <= 2e-3
    assert rec["x"][-1, 3] == pytest.approx(0.5 * rec["x"][-1, 0], abs=2 * COUNT_RAD)   # scaled alpha_3


def test_scenario_validation_and_link_seeds():
    with pytest.raises(ConfigError):
        MultilateralScenario(n_slaves=3)                       # only two slaves given
    with pytest.raises(ConfigError):
        MultilateralScenario(link_overrides=(LinkOverride(src=0, dst=3),))
    with pytest.raises(ConfigError):
        LinkOverride(src=1, dst=1)
    # per-direction parameters reach their link
    sc = MultilateralScenario(link_overrides=(LinkOverride(src=2, dst=0, link=LinkParams(delay_ms=7.0)),))
    assert sc.link_params(2, 0).delay_ms == 7.0 and sc.link_params(0, 2).delay_ms == 0.0
    # two peers: the lockstep runner's seeds; more peers: one distinct seed per directed link
    assert (link_seed(4, 2, 0, 1), link_seed(4, 2, 1, 0)) == (8, 9)
    seeds = {link_seed(1, 3, i, j) for i in range(3) for j in range(3) if i != j}
    assert len(seeds) == 6


def test_registered():
    exp = framework.get("multilateral")
    assert exp.title == "Multilateral: one master, two slaves touching different walls"
    assert isinstance(exp.default_scenario, MultilateralScenario)
    assert exp.default_scenario.task == TaskParams(c_delayed_per_s=40.0, d_x_delayed_per_s=60.0)


def test_release_is_refused_not_ignored():
    """The multilateral runner has its own hand model, without the release: setting it is an error naming the
    key, never a silently ignored setting."""
    sc = MultilateralScenario()
    with pytest.raises(ConfigError, match="hand.release_s"):
        dataclasses.replace(sc, hand=dataclasses.replace(sc.hand, release_s=3.0))
