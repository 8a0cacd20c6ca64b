"""Lockstep speed: simulated seconds per wall second for one full bilateral scenario, per architecture.

How it is measured: ``experiments.lockstep.run`` on the default sweep scenario (unscaled RE-40 pair, 2 N·m/rad
wall at 1 rad, push-hold-retract, 10 s simulated, 0 ms link), timed with ``time.perf_counter`` around the whole
run (metrics excluded), best of ``repeats`` runs in this process. The goal is >= 100x real time.
"""

from __future__ import annotations

import time

from experiments.lockstep import run as run_bilateral
from link.scenario import BilateralScenario

METHOD = ("perf_counter around experiments.lockstep.run of the default 10 s sweep scenario, best of 2 runs, "
          "one process")
_CASES = ("lockstep_a", "lockstep_b", "lockstep_c")


def names() -> list[str]:
    return list(_CASES)


def run(selected=None, steps: int = 0, batch: int = 0, do_profile: bool = False) -> list[dict]:
    rows = []
    for name in _CASES:
        if selected and name not in selected and "lockstep" not in selected:
            continue
        sc = BilateralScenario(arch=name[-1])
        best = float("inf")
        for _ in range(2):
            t0 = time.perf_counter()
            run_bilateral(sc)
            best = min(best, time.perf_counter() - t0)
        rows.append({"name": name, "simulated_s": sc.duration_s, "wall_s": best,
                     "real_time_factor": sc.duration_s / best, "us_per_tick": best / (sc.duration_s / sc.dt_s) * 1e6,
                     "goal_real_time_factor": 100.0})
    return rows


def format_table(rows: list[dict]) -> str:
    lines = ["lockstep speed (default sweep scenario, 10 s simulated)",
             f"{'case':<12} {'wall s':>8} {'x real time':>12} {'us/tick':>9}  goal"]
    for r in rows:
        lines.append(f"{r['name']:<12} {r['wall_s']:>8.2f} {r['real_time_factor']:>12.1f} {r['us_per_tick']:>9.1f}"
                     f"  >= {r['goal_real_time_factor']:.0f}x")
    return "\n".join(lines)
