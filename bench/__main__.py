"""``python -m bench`` (``make bench``): run every benchmark module, print tables, write runs/bench/latest.json.

Benchmark modules are the package's other modules (``bench/steps.py``, later ``bench/lockstep.py`` ...), found
automatically. A module provides::

    METHOD: str                                  # how it measures, one sentence (goes into the JSON)
    names() -> list[str]                         # its case names
    run(selected, steps, batch, do_profile) -> list[dict]   # one row per case (JSON-serialisable)
    format_table(rows) -> str

``--only NAME`` (repeatable) selects a module (all its cases) or a single case by name. ``--load FACTOR`` runs them
beside the load harness (teleop/load.py: FACTOR busy workers per CPU) and records the load it measured.
"""

from __future__ import annotations

import os

# Small-matrix LAPACK/BLAS calls (scipy's expm inside a contact-switch step) are ~500x slower with OpenBLAS's
# thread pool on a loaded machine (measured: 8 ms vs 15 us per 10x10 expm). A 10 kHz process must run them
# single-threaded; so does the bench, unless the caller set these explicitly. Must precede numpy's import.
_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
for _v in _THREAD_VARS:
    os.environ.setdefault(_v, "1")

import argparse
import datetime
import importlib
import json
import pkgutil
import platform
import sys
from pathlib import Path

import bench


def discover() -> dict:
    mods = {}
    for info in sorted(pkgutil.iter_modules(bench.__path__), key=lambda i: i.name):
        if info.name.startswith("_"):
            continue
        mod = importlib.import_module(f"bench.{info.name}")
        if all(hasattr(mod, a) for a in ("names", "run", "format_table")):
            mods[info.name] = mod
    return mods


def select(mods: dict, only: list[str] | None) -> dict[str, list[str] | None]:
    """Module name -> the cases to run (None: all)."""
    if not only:
        return {m: None for m in mods}
    plan: dict[str, list[str] | None] = {}
    for name in only:
        if name in mods:
            plan[name] = None
            continue
        owners = [m for m, mod in mods.items() if name in mod.names()]
        if not owners:
            known = sorted(set(mods) | {c for mod in mods.values() for c in mod.names()})
            raise SystemExit(f"bench: unknown --only {name!r}; known: {', '.join(known)}")
        for m in owners:
            if plan.get(m, []) is not None:
                plan.setdefault(m, []).append(name)
    return plan


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", action="append", metavar="NAME",
                    help="run only this module or case (repeatable)")
    ap.add_argument("--steps", type=int, default=200_000, help="timed steps per case (default 200000)")
    ap.add_argument("--batch", type=int, default=100, help="steps per timed batch (default 100)")
    ap.add_argument("--profile", action="store_true",
                    help="also print a cProfile of every case (always done when a floor is missed)")
    ap.add_argument("--out", default="runs/bench/latest.json", help="JSON output path")
    ap.add_argument("--list", action="store_true", help="list modules and cases, then exit")
    ap.add_argument("--load", type=float, default=None, metavar="FACTOR",
                    help="run the benchmarks beside the load harness (teleop/load.py): FACTOR busy workers per CPU "
                         "(3: a run queue of about 3x the CPU count) from before the first benchmark to after the "
                         "last (at most an hour); the load it measured goes into the JSON as 'load_harness'. "
                         "Default: off")
    args = ap.parse_args(argv)
    if args.steps < 1 or args.batch < 1:
        ap.error("--steps and --batch must be >= 1")
    harness = None
    if args.load is not None:
        from teleop.load import MAX_DURATION_S, LoadError, LoadHarness

        try:
            harness = LoadHarness(args.load, duration_s=MAX_DURATION_S)
        except LoadError as e:
            ap.error(f"--load: {str(e).partition(': ')[2] or e}")

    mods = discover()
    if args.list:
        for m, mod in mods.items():
            print(f"{m}: {', '.join(mod.names())}")
        return 0
    plan = select(mods, args.only)
    load = os.getloadavg()
    threads = {v: os.environ.get(v) for v in _THREAD_VARS}
    print(f"CPython {platform.python_version()} on {platform.machine()}, {os.cpu_count()} CPUs, "
          f"load average {load[0]:.2f} (a loaded machine inflates p99/max: preemption), "
          f"BLAS threads {threads['OPENBLAS_NUM_THREADS']}")
    results = {}
    missed = []
    load_report = None
    if harness is not None:
        harness.start()
        print(f"beside the load harness: {harness.procs} busy workers ({harness.factor:g} per CPU), "
              f"ended after the last benchmark")
    try:
        for m, cases in plan.items():
            mod = mods[m]
            print(f"\n== {m}: {getattr(mod, 'METHOD', '')}")
            rows = mod.run(cases, steps=args.steps, batch=args.batch, do_profile=args.profile)
            print(mod.format_table(rows))
            results[m] = {"method": getattr(mod, "METHOD", ""), "rows": rows}
            missed += [f"{m}.{r['name']}" for r in rows if r.get("meets_floor") is False]
    finally:
        if harness is not None:
            from teleop.load import summary_lines

            still_loaded = harness.running
            load_report = harness.stop()
            print("\n" + "\n".join(summary_lines(load_report)))
            if not still_loaded:
                print("warning: the harness's workers reached their bound before the benchmarks ended; the last "
                      "benchmarks ran unloaded")
    doc = {
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "python": sys.version.split()[0], "implementation": platform.python_implementation(),
        "machine": platform.machine(), "platform": platform.platform(),
        "argv": sys.argv[1:] if argv is None else argv, "steps": args.steps, "batch": args.batch,
        "cpu_count": os.cpu_count(), "loadavg_start": list(load), "loadavg_end": list(os.getloadavg()),
        "blas_threads_env": threads, "load_harness": load_report,
        "results": results, "floors_missed": missed,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"\nwrote {out}" + (f"; floors missed: {', '.join(missed)}" if missed else "; all floors met"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
