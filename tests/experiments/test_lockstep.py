"""The lockstep bilateral runner on the default sweep scenario (unscaled RE-40 pair, 2 N·m/rad wall at 1 rad,
the operator pushing in, holding and retracting, 30 mN·m slave force limit).

These are the first of the bilateral issue's checks; the tighter position bounds and the full delay sweep come
with that issue.
"""

import numpy as np
import pytest

from experiments.lockstep import metrics, run
from link.scenario import BilateralScenario
from link.model import LinkParams


def scenario(arch, delay_ms=0.0, loss=0.0, **kw):
    return BilateralScenario(arch=arch, to_slave=LinkParams(delay_ms=delay_ms, loss_prob=loss),
                             to_master=LinkParams(delay_ms=delay_ms, loss_prob=loss), **kw)


@pytest.fixture(scope="module")
def runs():
    out = {}
    for key in (("a", 0.0), ("b", 0.0), ("b", 20.0), ("c", 0.0)):
        sc = scenario(*key)
        out[key] = (sc, run(sc))
    return out


def test_force_position_transparent_at_zero_delay(runs):
    sc, rec = runs[("a", 0.0)]
    m, _ = metrics(sc, rec)
    assert m["stable"]
    assert m["rms_force_error"] <= 2e-3          # issue: <= 2 mN·m at 0 ms
    assert m["steady_contact_force"] > 2 * sc.slave.force_limit   # no reflex: the wall force is not limited


@pytest.mark.parametrize("delay_ms", [0.0, 20.0])
def test_reflex_bounds_contact_force(runs, delay_ms):
    sc, rec = runs[("b", delay_ms)]
    m, _ = metrics(sc, rec)
    assert m["stable"]
    assert m["peak_slave_force"] <= 1.7 * sc.slave.force_limit          # the bilateral issue's floor
    # the bound comes from the reflex, not from the actuator: the current limit is far above the limit
    limit_current = sc.slave.force_limit / sc.slave.plant.torque_constant_nm_per_a
    assert sc.slave.plant.current_limit_a > 4 * limit_current
    assert np.max(np.abs(rec["u_s"])) < 0.5 * sc.slave.plant.current_limit_a
    # the operator feels the limited force: in the hold, F_m ~ -F_s
    hold = (rec["t"] > 4.5) & (rec["t"] < 6.0)
    assert np.mean(rec["f_m"][hold]) == pytest.approx(-np.mean(rec["f_s"][hold]), rel=0.05)


def test_task_based_stable_and_transparent(runs):
    sc, rec = runs[("c", 0.0)]
    m, _ = metrics(sc, rec)
    assert m["stable"]
    assert m["rms_force_error"] <= 2e-3


def test_same_seed_bit_identical():
    sc = scenario("b", delay_ms=5.0, loss=0.1, duration_s=2.0)
    r1, r2 = run(sc), run(sc)
    for k in r1:
        assert np.array_equal(r1[k], r2[k]), k
    r3 = run(scenario("b", delay_ms=5.0, loss=0.1, duration_s=2.0, seed=7))
    assert not np.array_equal(r1["age_s"], r3["age_s"])     # a different seed loses other messages
