"""A 1,050-run sweep on this machine's local pool and on a local Dask cluster (and on Ray, where installed):
wall time, the cluster's start-up, and whether the records equal the pool's.

How it is measured: the grid is 3 architectures x 10 one-way delays (0-1000 ms) x 5 losses (0-50 %) x 7 operator
hand stiffnesses (0.05-2 N·m/rad), 10 s each. ``pool``: ``run_sweep(workers=2)``. ``dask``: a real local cluster
(``experiments.cluster.LocalCluster``: a ``dask scheduler`` process and a nanny with 2 one-thread worker
processes), its start-up timed apart, then ``run_sweep(cluster=ADDRESS)`` timed with ``time.perf_counter``
(worker checks and compiled-core loading included). ``ray`` (only where ``ray`` imports; not a dependency: it
was the other candidate, measured for docs/sweep.md): ``ray.init(num_cpus=2)`` timed as start-up, then one
remote task per run (``experiments.sweep.run_point``) with the base scenario put once. Records are compared
with the pool's apart from ``wall_time_s``. It takes a few minutes (``make bench ARGS="--only cluster"``).
"""

from __future__ import annotations

import time

METHOD = ("perf_counter around a 1,050-run sweep (10 s runs): local pool (2 workers), a local Dask cluster "
          "(scheduler + 2 one-thread workers; start-up timed apart) and Ray where installed; records compared")

GRID = dict(archs=["a", "b", "c"], delays_ms=[0, 1, 5, 10, 20, 50, 100, 200, 500, 1000],
            losses=[0, 0.1, 0.2, 0.3, 0.5],
            vary=[("master.hand.stiffness", ("0.05", "0.1", "0.2", "0.5", "1", "1.5", "2"))])


def names() -> list[str]:
    return ["cluster_pool", "cluster_dask", "cluster_ray"]


def _strip(recs):
    return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in recs]


def _rss_mb(pids) -> float:
    """Resident memory of these processes and their children (MB), from /proc."""
    import os

    seen, total = set(), 0
    todo = list(pids)
    while todo:
        pid = todo.pop()
        if pid in seen:
            continue
        seen.add(pid)
        try:
            with open(f"/proc/{pid}/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        total += int(line.split()[1])
            for t in os.listdir(f"/proc/{pid}/task"):
                with open(f"/proc/{pid}/task/{t}/children") as f:
                    todo += [int(c) for c in f.read().split()]
        except OSError:
            continue
    return total / 1024


def _ray(base, pts) -> tuple[float, float, list, float]:
    import ray

    from experiments import sweep

    t0 = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    startup = time.perf_counter() - t0
    try:
        remote = ray.remote(num_cpus=1)(sweep.run_point)
        t1 = time.perf_counter()
        ref = ray.put(base)
        tasks = [(i, a, d, x, c, s) for i, (a, d, x, c, s) in enumerate(pts)]
        futs = [remote.remote(ref, t) for t in tasks]
        results = {}
        pending = futs
        while pending:
            ready, pending = ray.wait(pending, num_returns=min(16, len(pending)))
            for i, rec, units in ray.get(ready):
                results[i] = (rec, units)
        wall = time.perf_counter() - t1
        import psutil  # ray depends on it

        mem = sum(p.memory_info().rss for p in psutil.process_iter()
                  if "ray" in " ".join(p.cmdline() or [])) / 2**20
    finally:
        ray.shutdown()
    recs, _, _ = sweep._records(base, pts, results)
    return startup, wall, recs, mem


def run(selected=None, steps: int = 0, batch: int = 0, do_profile: bool = False) -> list[dict]:
    import tempfile

    from experiments import sweep
    from experiments.cluster import LocalCluster
    from link.scenario import BilateralScenario

    want = set(selected or names())
    base = BilateralScenario()
    pts = sweep.check_grid(base, GRID["archs"], GRID["delays_ms"], GRID["losses"], GRID["vary"])
    rows = []
    t0 = time.perf_counter()
    pool = sweep.run_sweep(base, GRID["archs"], GRID["delays_ms"], GRID["losses"], workers=2, progress=False,
                           plots=False, vary=GRID["vary"])
    pool_s = time.perf_counter() - t0
    if "cluster_pool" in want:
        rows.append({"name": "cluster_pool", "runs": len(pool), "startup_s": 0.0, "wall_s": pool_s,
                     "equal_to_pool": True, "failed": sum(1 for r in pool if r.get("error")), "rss_mb": None})
    if "cluster_dask" in want:
        with tempfile.TemporaryDirectory() as d, LocalCluster(n_workers=2, directory=d) as c:
            t1 = time.perf_counter()
            recs = sweep.run_sweep(base, GRID["archs"], GRID["delays_ms"], GRID["losses"], progress=False,
                                   plots=False, vary=GRID["vary"], cluster=c.address)
            wall = time.perf_counter() - t1
            rss = _rss_mb(c.pids())
        rows.append({"name": "cluster_dask", "runs": len(recs), "startup_s": c.startup_s, "wall_s": wall,
                     "equal_to_pool": _strip(recs) == _strip(pool),
                     "failed": sum(1 for r in recs if r.get("error")), "rss_mb": rss})
    if "cluster_ray" in want:
        try:
            import ray  # noqa: F401
        except ImportError:
            rows.append({"name": "cluster_ray", "skipped": "ray is not installed (pip install ray)"})
        else:
            startup, wall, recs, mem = _ray(base, pts)
            rows.append({"name": "cluster_ray", "runs": len(recs), "startup_s": startup, "wall_s": wall,
                         "equal_to_pool": _strip(recs) == _strip(pool),
                         "failed": sum(1 for r in recs if r.get("error")), "rss_mb": mem})
    return rows


def format_table(rows: list[dict]) -> str:
    lines = [f"{'engine':<14}{'runs':>6}{'start-up s':>12}{'sweep s':>10}{'runs/s':>8}{'equal':>7}{'RSS MB':>8}"]
    for r in rows:
        if "skipped" in r:
            lines.append(f"{r['name']:<14}  skipped: {r['skipped']}")
            continue
        rss = f"{r['rss_mb']:.0f}" if r.get("rss_mb") else "-"
        lines.append(f"{r['name']:<14}{r['runs']:>6}{r['startup_s']:>12.1f}{r['wall_s']:>10.1f}"
                     f"{r['runs'] / r['wall_s']:>8.1f}{str(r['equal_to_pool']):>7}{rss:>8}")
    return "\n".join(lines)
