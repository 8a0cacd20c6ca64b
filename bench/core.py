"""The compiled side steps (issue 10): a side's tick from Python, and the side kernels from a compiled loop.

Cases:

* ``side_py_<arch>``: ``MasterSide.step`` and ``SlaveSide.step`` called from Python, as a node calls them, on
  the golden ``arch_<arch>`` scenario (experiments.golden.demo_scenario: the demo's wall, limits and the push
  compressed into 1 s) with each side fed the other's previous sample directly (no link). Each call is timed
  with ``time.perf_counter_ns`` around it; the figures are the median and the mean per call over the run
  (10,000 ticks, through contact), best of ``rounds`` runs (fresh sides each), in us.
* ``side_py_pea``: the same on the golden ``pea_b`` scenario (RE-40 master, PEA slave, 0.85 s).
* ``kernel_loop_<arch>`` / ``kernel_loop_pea``: the same two sides' step kernels
  (``master.side.master_step_kernel`` / ``slave.side.slave_step_kernel`` on ``side.P``, ``side.S``) called
  from one compiled loop (:func:`_loop`), timed around the whole loop; ns per tick for both sides together,
  best of ``rounds`` runs.

``python -m bench.core`` prints the table; ``--cold`` also measures a cold compilation (a fresh
``NUMBA_CACHE_DIR`` in a subprocess) and the warm import (a second subprocess on the same cache).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from common.jit import kernel
from master.side import master_step_kernel
from slave.side import slave_refill_noise_kernel, slave_step_kernel

METHOD = ("side steps from Python: perf_counter_ns around each MasterSide.step / SlaveSide.step call, median and mean "
          "over a 1 s (pea: 0.85 s) golden scenario with the sides fed each other's previous sample, best of "
          "N runs; kernel loops: the side step kernels called from one compiled loop, timed around the loop, "
          "best of N runs")

ARCHS = ("a", "b", "c", "pea")


def names() -> list[str]:
    return [f"side_py_{a}" for a in ARCHS] + [f"kernel_loop_{a}" for a in ARCHS]


def _scenario(arch: str):
    from experiments import golden
    return golden.pea_scenario() if arch == "pea" else golden.demo_scenario(arch)


def build_sides(arch: str):
    """(scenario, master side, slave side) of a bench case, built as the lockstep runner builds them."""
    from link.scenario import task_law
    from master.side import MasterSide
    from slave.side import SlaveSide
    sc = _scenario(arch)
    dt = sc.dt_s
    m = MasterSide(sc.master, sc.arch, dt, sc.beta, task_law(sc, 0) if sc.arch == "c" else None)
    s = SlaveSide(sc.slave, sc.arch, dt, sc.alpha, task_law(sc, 1) if sc.arch == "c" else None, seed=sc.seed)
    return sc, m, s


def time_python_sides(arch: str, rounds: int = 5) -> dict:
    """MasterSide.step and SlaveSide.step per call, us: the median and the mean over a run, best of ``rounds``
    runs (the median is what a call costs; the mean adds the rare contact-switch ticks and any preemption)."""
    res = []
    n = 0
    for _ in range(rounds):
        sc, m, s = build_sides(arch)
        n = int(round(sc.duration_s / sc.dt_s))
        pm = ps = None
        tm = np.zeros(n, dtype=np.int64)
        ts = np.zeros(n, dtype=np.int64)
        clock = time.perf_counter_ns
        for k in range(n):
            t0 = clock()
            out_m = m.step(k, ps)
            t1 = clock()
            out_s = s.step(k, pm)
            t2 = clock()
            tm[k] = t1 - t0
            ts[k] = t2 - t1
            pm, ps = out_m, out_s
        res.append((np.median(tm), tm.mean(), np.median(ts), ts.mean()))
    best = np.array(res).min(axis=0) / 1e3
    return {"case": f"side_py_{arch}", "ticks": n, "rounds": rounds, "master_us": float(best[0]),
            "master_mean_us": float(best[1]), "slave_us": float(best[2]), "slave_mean_us": float(best[3])}


@kernel
def _loop(PM, SM, PS, SS, n, rng_sg, rng_lc):
    """Both sides, each fed the other's previous sample (no link), for ``n`` ticks; returns the sum of x_s."""
    xm = fm = xs = fs = 0.0
    have = False
    acc = 0.0
    for k in range(n):
        slave_refill_noise_kernel(PS, SS, rng_sg, rng_lc)
        age = 1 if have else 0
        xm1, fm1, _ = master_step_kernel(PM, SM, k, xs, fs, age, have)
        xs1, fs1, _ = slave_step_kernel(PS, SS, k, xm, fm, age, have)
        xm, fm, xs, fs = xm1, fm1, xs1, fs1
        have = True
        acc += xs
    return acc


def _rngs(s):
    if s.pea:
        return s.sg._rng, s.lc._rng
    return np.random.default_rng(0), np.random.default_rng(1)


def time_kernel_loop(arch: str, rounds: int = 5) -> dict:
    sc, m, s = build_sides(arch)
    n = int(round(sc.duration_s / sc.dt_s))
    _loop(m.P, m.S, s.P, s.S, 10, *_rngs(s))    # compile / load
    best = float("inf")
    for _ in range(rounds):
        sc, m, s = build_sides(arch)
        t0 = time.perf_counter_ns()
        acc = _loop(m.P, m.S, s.P, s.S, n, *_rngs(s))
        best = min(best, (time.perf_counter_ns() - t0) / n)
    # the same run stepped from Python: the compiled loop reproduces it (noise refilled in the kernel)
    sc, m, s = build_sides(arch)
    pm = ps = None
    acc_py = 0.0
    for k in range(n):
        pm, ps = m.step(k, ps), s.step(k, pm)
        acc_py += ps.position
    return {"case": f"kernel_loop_{arch}", "ticks": n, "rounds": rounds, "both_sides_ns_per_tick": best,
            "same_as_python": bool(acc == acc_py)}


def run(selected=None, steps=None, batch=None, do_profile=False) -> list[dict]:
    rows = []
    for name in names():
        if selected and name not in selected:
            continue
        arch = name.rsplit("_", 1)[1]
        rows.append(time_python_sides(arch) if name.startswith("side_py") else time_kernel_loop(arch))
    return rows


def format_table(rows: list[dict]) -> str:
    out = [f"{'case':<18} {'ticks':>6}  figure"]
    for r in rows:
        if "master_us" in r:
            fig = (f"MasterSide.step {r['master_us']:.2f} us (mean {r['master_mean_us']:.2f}), SlaveSide.step "
                   f"{r['slave_us']:.2f} us (mean {r['slave_mean_us']:.2f}); median per call, best of {r['rounds']}")
        elif "both_sides_ns_per_tick" in r:
            fig = (f"both side kernels {r['both_sides_ns_per_tick']:.0f} ns per tick (best of {r['rounds']}); "
                   f"same as the Python-driven run: {r['same_as_python']}")
        else:
            fig = ", ".join(f"{k} {v:.2f} s" for k, v in r.items() if k.endswith("_s"))
        out.append(f"{r['case']:<18} {r.get('ticks', ''):>6}  {fig}")
    return "\n".join(out)


_COLD_SNIPPET = ("import time; t0 = time.perf_counter(); import master.side, slave.side; t1 = time.perf_counter(); "
                 "from bench.core import build_sides; "
                 "[(lambda m, s: (m.step(0, None), s.step(0, None), m.hold_step(1), s.hold_step(1)))(*build_sides(a)[1:]) "
                 "for a in ('a', 'b', 'c', 'pea')]; "
                 "t2 = time.perf_counter(); print(t1 - t0, t2 - t0)")


def time_cold_warm() -> dict:
    """Cold compilation (fresh NUMBA_CACHE_DIR) and warm start-up of the side kernels, in subprocesses: the
    import of both sides, plus building (which compiles or loads the step kernels) and stepping a side of
    every architecture once. Wall time and the child's CPU time (user + system, what a quiet machine would
    see as wall time)."""
    import resource
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        res = {}
        for label in ("cold", "warm"):
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            out = subprocess.run([sys.executable, "-c", _COLD_SNIPPET], cwd=root, env=env, capture_output=True,
                                 text=True, check=True).stdout.split()
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            res[f"{label}_process_s"] = time.perf_counter() - t0
            res[f"{label}_process_cpu_s"] = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
            res[f"{label}_import_s"], res[f"{label}_first_steps_s"] = float(out[0]), float(out[1])
    res["case"] = "cold_warm"
    return res


if __name__ == "__main__":
    import argparse
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", action="append")
    ap.add_argument("--cold", action="store_true", help="also time a cold compilation and a warm start-up")
    a = ap.parse_args()
    rows = run(a.only)
    if a.cold:
        rows.append(time_cold_warm())
    print(format_table(rows))
