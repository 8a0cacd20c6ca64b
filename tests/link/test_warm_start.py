"""A real-time side loads no compiled code inside its loop: everything a tick calls is loaded before tick 0.

Found on 2026-12-22: in every demo run the slave's first tick took 5-6 ms (the recorder's true contact force
loaded two cached kernels at their first call) right after a 55-60 ms garbage collection done after the wait
for tick 0; the sides started 460-630 ticks late and the slave went into its overload safe state (an overrun
over 5 ms). ``link.process._warm_process_paths`` now calls those paths before the start.

The check runs in a fresh interpreter (in this one, other tests have loaded every kernel already): it builds
the sides and nodes as the processes do, warms them as the process does, then counts every load of compiled
code (numba's ``Dispatcher._compile_for_args``: a compile or an on-disk cache load) while lockstep runs call
what a process's loop calls per tick (node step and held step, the recorder's true forces, a restarted
master's placement), through contact with the wall. The negative control, without the process's warm-up,
must see loads, or the check could not fail.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

SCRIPT = r"""
import dataclasses, json, sys
import common
from common.config import apply_overrides
from experiments.lockstep import node_pair, run_nodes, miss_pattern
from link import process
from link.scenario import BilateralScenario
import numba.core.dispatcher as D

warm = sys.argv[1] == "warm"
sc = apply_overrides(BilateralScenario(), ["duration_s=4.0"])
n, down, new_master, new_slave = node_pair(sc)
class _T:                      # a transport that drops everything: only the build matters here
    def publish(self, *a, **k): pass
    def drain(self): return []
    def pending(self): return 0
m, _ = new_master(_T())
s, _ = new_slave(_T())
if warm:
    process._warm_process_paths(m)
    process._warm_process_paths(s)
loads = []
orig = D.Dispatcher._compile_for_args
def spy(self, *a, **k):
    loads.append(self.py_func.__qualname__)
    return orig(self, *a, **k)
D.Dispatcher._compile_for_args = spy
# what the loop calls: node.step / hold_step (misses), the recorder's true forces, a restarted master's place_at
from link.scenario import Fault
faulty = dataclasses.replace(sc, faults=(Fault(kind="kill_master", at_s=1.0, duration_s=0.2),))
rec = run_nodes(faulty, miss_pattern(n, 0.05, (1, 30), seed=1), miss_pattern(n, 0.05, (1, 30), seed=2))
contact = bool((rec["f_s"] > 0).any())
m.true_force(0.5); s.true_force(0.5); m.place_at(10)
print(json.dumps({"loads": loads, "contact": contact}))
"""


@pytest.mark.skipif(os.environ.get("NUMBA_DISABLE_JIT") == "1", reason="nothing is compiled with the JIT off")
def test_nothing_is_loaded_inside_the_loop_after_the_process_warm_up():
    def run(mode: str) -> dict:
        r = subprocess.run([sys.executable, "-c", SCRIPT, mode], cwd=ROOT, capture_output=True, text=True,
                           timeout=300, env=dict(os.environ, PYTHONPATH=ROOT))
        assert r.returncode == 0, r.stderr[-3000:]
        return json.loads(r.stdout.strip().splitlines()[-1])

    warmed = run("warm")
    assert warmed["contact"], "the run must reach the wall (the contact force's kernels)"
    assert warmed["loads"] == [], f"compiled code loaded inside the loop: {warmed['loads']}"
    cold = run("cold")                       # negative control: the same without the process's warm-up
    assert cold["loads"], "without the warm-up some kernel must load at its first call, or this test sees nothing"
