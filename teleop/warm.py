"""``python -m teleop.warm``: compile (or load from the on-disk cache) every compiled kernel once, up front.

The simulation core is compiled with numba (common/jit.py) and cached on disk next to the sources. On a fresh
checkout nothing is cached: the first process to build a side compiles its kernels, about 100 s of wall time
(52 s of CPU) on a loaded 2-core machine. Processes that start together on a cold cache (the demo's master and
slave, a test suite's parallel runs, compose's containers) would each compile for that long and miss their
start or health-check deadlines. So `make setup` (and with it `make demo` and `make test`) and the Docker image
build run this once: it runs a few ticks of every path the runtime has (the three architectures and the PEA
slave through the node policy and through the plain lockstep runner, a multilateral run, missed ticks) so
each kernel is compiled and written to the cache, and says what it does and how long it took. With a warm
cache it takes a few seconds (loading). ``--quiet`` prints only the final line.
"""

from __future__ import annotations

import argparse
import sys
import time


def warm(stream=sys.stderr, quiet: bool = False) -> float:
    """Compile/load every kernel by running a few ticks of each path; returns the seconds it took."""
    from common.jit import JIT_DISABLED, announce

    t0 = time.monotonic()
    if not quiet:
        announce("this checkout", stream=stream)
    from experiments import golden, lockstep, multilateral

    short = 0.003          # 30 ticks: enough to reach every branch's compilation (kernels compile per signature)
    for arch in ("a", "b", "c"):
        sc = golden.demo_scenario(arch, duration_s=short)
        lockstep.run_nodes(sc)
        lockstep.run(sc)
    pea = golden.pea_scenario(duration_s=short)
    lockstep.run_nodes(pea)
    lockstep.run(pea)
    multilateral.run(golden.multilateral_scenario(duration_s=short))
    sc = golden.demo_scenario("b", duration_s=short)
    n = int(round(sc.duration_s / sc.dt_s))
    lockstep.run_nodes(sc, miss_master=lockstep.miss_pattern(n, 0.3, (1, 3), seed=1),
                       miss_slave=lockstep.miss_pattern(n, 0.3, (1, 3), seed=2))
    from experiments.fused import run_nodes_fused      # the fused lockstep driver (one compiled loop)
    run_nodes_fused(sc)
    import numpy as np
    from common.runtime.simplify import simplify       # the Rerun sender's line simplification
    simplify(np.arange(5.0), np.array([0.0, 1.0, np.nan, 1.0, 0.0]), 0.0)
    dt = time.monotonic() - t0
    # the one line even with --quiet: how long the compile (or the cache load) took
    what = "ran uncompiled (NUMBA_DISABLE_JIT=1)" if JIT_DISABLED else "compiled simulation core ready"
    print(f"teleop: {what} in {dt:.1f} s", file=stream, flush=True)
    return dt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m teleop.warm", description=__doc__.split("\n")[0])
    ap.add_argument("--quiet", action="store_true", help="print only the final line")
    a = ap.parse_args(argv)
    warm(quiet=a.quiet)
    return 0


if __name__ == "__main__":
    sys.exit(main())
