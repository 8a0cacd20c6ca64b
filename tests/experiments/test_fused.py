"""experiments.fused.run_nodes_fused (issue 10: the node lockstep as one compiled loop) against its oracle,
experiments.lockstep.run_nodes: every returned signal equal bit for bit (NaN where run_nodes has NaN), on the
golden scenarios (short runs) and on cases that take the loop's every way back to the node's Python: the
miss injection of golden ``miss_b`` (overload entry, restart_law, safe-state entries), kills (a node restarts),
link faults (fault edges), a lossy jittery link, the PEA slave and ``exchange_every`` 2."""

import dataclasses

import numpy as np
import pytest

from experiments import golden
from experiments.fused import RECORDED_KEYS, run_nodes_fused
from experiments.lockstep import run_nodes
from link.model import LinkParams
from link.scenario import Fault


def _assert_same(ref: dict, got: dict) -> None:
    assert list(got) == list(ref) == list(RECORDED_KEYS)
    for k in ref:
        a, b = ref[k], got[k]
        assert a.shape == b.shape and a.dtype == b.dtype, k
        same = (a == b) | (np.isnan(a) & np.isnan(b))
        if not same.all():
            i = int(np.flatnonzero(~same)[0])
            pytest.fail(f"{k}: first difference at tick {i}: run_nodes {a[i]!r}, fused {b[i]!r}")


def _lossy(sc):
    link = LinkParams(delay_ms=3.0, jitter_ms=1.0, loss_prob=0.05, duplicate_prob=0.02)
    return sc.replace(to_slave=link, to_master=link, node=dataclasses.replace(sc.node, exchange_every=2))


CASES = {
    "arch_a": lambda: (golden.demo_scenario("a", duration_s=0.6), {}),
    "arch_b": lambda: (golden.demo_scenario("b", duration_s=0.6), {}),
    "arch_c": lambda: (golden.demo_scenario("c", duration_s=0.6), {}),
    "pea_b": lambda: (golden.pea_scenario(0.5), {}),
    "kill_slave": lambda: (golden.fault_scenario(Fault(kind="kill_slave", at_s=golden.FAULT_AT_S, duration_s=0.2)),
                           {}),
    "kill_master": lambda: (golden.fault_scenario(Fault(kind="kill_master", at_s=0.3, duration_s=0.2),
                                                  duration_s=0.8), {}),
    "outage_both": lambda: (golden.fault_scenario(Fault(kind="outage", at_s=golden.FAULT_AT_S, duration_s=0.1,
                                                        direction="both")), {}),
    "lossy_c_exchange2": lambda: (_lossy(golden.demo_scenario("c", duration_s=0.5)), {}),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_fused_equals_run_nodes(case):
    sc, kw = CASES[case]()
    _assert_same(run_nodes(sc, **kw), run_nodes_fused(sc, **kw))


def test_fused_equals_run_nodes_miss_b():
    """golden miss_b (1.25 s: the slave's overload safe state, its end and restart_law at ~1.12 s), both sides
    missing ticks in runs: the overload supervisor's Python events run at the ticks they come."""
    sc = golden.demo_scenario("b", duration_s=golden.MISS_RUN_S)
    miss_m, miss_s = golden.miss_b_patterns(int(round(sc.duration_s / sc.dt_s)))
    ref = run_nodes(sc, miss_master=miss_m, miss_slave=miss_s)
    stats = {}
    got = run_nodes_fused(sc, miss_master=miss_m, miss_slave=miss_s, stats=stats)
    _assert_same(ref, got)
    # the case does reach the overload safe state and leave it (the law restarts), through the Python events
    ov = ref["overload_s"]
    assert ov.max() == 1.0 and ov[-1] == 0.0
    assert stats["returns"].get("py_hold_events", 0) + stats["returns"].get("py_events", 0) >= 2


def test_fused_miss_length_checked():
    sc = golden.demo_scenario("a", duration_s=0.1)
    with pytest.raises(ValueError):
        run_nodes_fused(sc, miss_master=np.zeros(10, bool))
