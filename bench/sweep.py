"""Wall time of the default 81-scenario delay sweep (3 architectures x 9 delays x 3 losses, 10 s each).

How it is measured: ``experiments.sweep.run_sweep`` with 2 worker processes and plots off, timed with
``time.perf_counter`` around the whole call (process-pool start-up included). Goal: <= 10 s on 2 cores.
Only with ``--only sweep`` or a full ``make bench`` (it takes minutes in plain CPython).
"""

from __future__ import annotations

import tempfile
import time

METHOD = "perf_counter around experiments.sweep.run_sweep(81 runs, 10 s each, workers=2, plots off)"


def names() -> list[str]:
    return ["sweep_81"]


def run(selected=None, steps: int = 0, batch: int = 0, do_profile: bool = False) -> list[dict]:
    from link.scenario import BilateralScenario
    from experiments.sweep import DEFAULT_ARCHS, DEFAULT_DELAYS_MS, DEFAULT_LOSSES, run_sweep

    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        recs = run_sweep(BilateralScenario(), DEFAULT_ARCHS, DEFAULT_DELAYS_MS, DEFAULT_LOSSES, workers=2,
                         out_dir=d, progress=False, plots=False)
        wall = time.perf_counter() - t0
    return [{"name": "sweep_81", "runs": len(recs), "wall_s": wall, "goal_s": 10.0,
             "failed": sum(1 for r in recs if r.get("error"))}]


def format_table(rows: list[dict]) -> str:
    r = rows[0]
    return (f"81-scenario sweep, 2 workers: {r['runs']} runs in {r['wall_s']:.1f} s (goal <= {r['goal_s']:.0f} s), "
            f"{r['failed']} failed")
