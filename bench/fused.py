"""The node lockstep as one compiled loop (issue 10: >= 200x real time for a 10 s bilateral run through the
node policy): experiments.fused.run_nodes_fused against experiments.lockstep.run_nodes.

For a, b, c (golden ``demo_scenario(arch, duration_s=10)``): the whole ``run_nodes_fused`` call (building the
sides and nodes included) and the compiled loop alone (``stats["loop_s"]``), best of ``rounds`` on a warm cache,
as x real time and us per tick (both nodes); ``run_nodes`` the same (best of ``ref_rounds``). ``--cold``: the
cold compilation of the fused kernel: a subprocess on a fresh ``NUMBA_CACHE_DIR`` builds the sides and nodes
(compiling every kernel they warm), then times the first ``run_nodes_fused`` call of a 1-tick run, whose
time is the fused kernel's own compilation (its callees' signatures are compiled by then, except the frame as
a uint8 array).

``python -m bench.fused [--rounds N] [--ref-rounds N] [--cold]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

RUN_S = 10.0


def measure(arch: str, rounds: int = 3, ref_rounds: int = 1, duration_s: float = RUN_S) -> dict:
    import numpy as np

    from experiments import golden
    from experiments.fused import run_nodes_fused
    from experiments.lockstep import run_nodes
    sc = golden.demo_scenario(arch, duration_s=duration_s)
    n = int(round(sc.duration_s / sc.dt_s))
    run_nodes_fused(golden.demo_scenario(arch, duration_s=0.01))       # warm (load the cache)
    best_call = best_loop = float("inf")
    got = None
    for _ in range(rounds):
        st = {}
        t0 = time.perf_counter()
        got = run_nodes_fused(sc, stats=st)
        best_call = min(best_call, time.perf_counter() - t0)
        best_loop = min(best_loop, st["loop_s"])
    best_ref = float("inf")
    ref = None
    for _ in range(ref_rounds):
        t0 = time.perf_counter()
        ref = run_nodes(sc)
        best_ref = min(best_ref, time.perf_counter() - t0)
    same = all(np.array_equal(ref[k], got[k], equal_nan=True) for k in ref)
    return {"arch": arch, "ticks": n, "sim_s": duration_s,
            "fused_call_s": best_call, "fused_call_x_rt": duration_s / best_call, "fused_call_us_tick": 1e6 * best_call / n,
            "fused_loop_s": best_loop, "fused_loop_x_rt": duration_s / best_loop, "fused_loop_us_tick": 1e6 * best_loop / n,
            "run_nodes_s": best_ref, "run_nodes_x_rt": duration_s / best_ref, "run_nodes_us_tick": 1e6 * best_ref / n,
            "speedup_call": best_ref / best_call, "same_as_run_nodes": bool(same)}


_COLD = r"""
import time, json
t0 = time.perf_counter()
from experiments import golden
from experiments.fused import run_nodes_fused
from experiments.lockstep import run_nodes
sc = golden.demo_scenario("b", duration_s=1e-4)
run_nodes(sc)                       # every kernel the nodes and sides use, compiled cold
t1 = time.perf_counter()
run_nodes_fused(sc)                 # + the fused kernel
t2 = time.perf_counter()
print(json.dumps({"stack_cold_s": t1 - t0, "fused_kernel_cold_s": t2 - t1}))
"""


def cold() -> dict:
    with tempfile.TemporaryDirectory() as d:
        env = dict(os.environ, NUMBA_CACHE_DIR=d)
        out = subprocess.run([sys.executable, "-c", _COLD], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--ref-rounds", type=int, default=1)
    ap.add_argument("--archs", default="abc")
    ap.add_argument("--cold", action="store_true")
    a = ap.parse_args(argv)
    for arch in a.archs:
        print(json.dumps(measure(arch, a.rounds, a.ref_rounds)), flush=True)
    if a.cold:
        print(json.dumps(cold()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
