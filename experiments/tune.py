"""``teleop tune``: gains that hold over the scenario space, found by a search that writes what it tried and why
it chose (issue 11, part 3).

A tune is one sweep (:func:`experiments.sweep.run_sweep`, so the local pool or ``--cluster``, the journal and
``--resume`` all apply) whose grid is the *space* (delays, losses, and ``--vary`` dimensions such as the
operator's hand, the wall, missed ticks) times the *candidates* (every combination of the ``--param`` values;
the scenario's own value of each parameter is always added, so the current default is judged beside them). Each
candidate is then scored over the whole space, and the candidates are ranked by, in order:

1. the runs that fail: not ``stable`` under the whole-run verdict (experiments/verdict.py), a run that raised,
   or, in the force-hybrid reflex (b), the only architecture with a slave force limit, a peak slave force over
   ``max_peak_ratio`` (1.1) times that limit;
2. the worst position tracking error over the space (``max_position_error``, rad): how far the slave strays
   anywhere;
3. the median RMS tracking error, then the median approach drag (what the operator feels in free motion).

The folder holds ``tune.json`` (every candidate with its scores and its failing runs), ``tune.md`` (the ranking
as a table, the default and the chosen rows marked, why the chosen one won, and the runs where it still fails)
and ``sweep/`` (the sweep's own folder: every run's metrics). Seeds are per grid point, so the same command gives
the same ranking (``tests/experiments/test_tune.py``).
"""

from __future__ import annotations

import json
import math
import statistics
from typing import Sequence

from common.config import ConfigError

#: a run's peak slave force may be at most this times its force limit (issue 11's goal for b)
MAX_PEAK_RATIO = 1.1


def with_default(base, params: Sequence[tuple[str, Sequence[str]]]) -> list[tuple[str, tuple[str, ...]]]:
    """``params`` with the base scenario's own value of each key added (first) where it is not listed."""
    from experiments.sweep import value_of

    out = []
    for key, vals in params:
        cur = _get(base, key)
        listed = [value_of(v) for v in vals]
        vals = tuple(vals) if any(_equal(cur, v) for v in listed) else (repr(cur),) + tuple(vals)
        out.append((key, vals))
    return out


def _get(base, key: str):
    obj = base
    for part in key.split("."):
        if not hasattr(obj, part):
            raise ConfigError(f"--param {key}: not a key of the scenario (see 'teleop sweep --keys')")
        obj = getattr(obj, part)
    if isinstance(obj, bool) or not isinstance(obj, (int, float)):
        raise ConfigError(f"--param {key}: a tune searches numbers; {key} is {type(obj).__name__}")
    return obj


def _equal(a, b) -> bool:
    try:
        return float(a) == float(b)
    except (TypeError, ValueError):
        return False


def _fails(r: dict, ratio: float) -> str | None:
    """Why run ``r`` fails the tune's bar (None: it passes)."""
    if r.get("error"):
        return f"error: {r['error']}"
    if not r.get("stable"):
        return "not stable"
    lim, peak = r.get("force_limit"), r.get("peak_slave_force")
    if r.get("arch") == "b" and lim and peak is not None and peak > ratio * lim:
        return f"peak slave force {peak / lim:.2f}x the limit"
    return None


def _median(xs):
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return statistics.median(xs) if xs else math.nan


def score(recs: list[dict], param_keys: Sequence[str], space_keys: Sequence[str],
          ratio: float = MAX_PEAK_RATIO) -> list[dict]:
    """One entry per candidate (its parameter values), ranked (``rank`` 1 = chosen)."""
    groups: dict[tuple, list[dict]] = {}
    for r in recs:
        groups.setdefault(tuple(r[k] for k in param_keys), []).append(r)
    out = []
    for vals, rs in groups.items():
        failing = []
        for r in rs:
            why = _fails(r, ratio)
            if why is not None:
                failing.append({"delay_ms": r["delay_ms"], "loss": r["loss"],
                                **{k: r[k] for k in space_keys}, "why": why})
        errs = [r.get("max_position_error") for r in rs]
        out.append({
            "params": dict(zip(param_keys, vals)), "runs": len(rs), "failing": len(failing),
            "max_position_error": max((e for e in errs if e is not None and math.isfinite(e)), default=math.inf),
            "median_rms_position_error": _median(r.get("rms_position_error") for r in rs),
            "median_drag_approach": _median(r.get("drag_approach") for r in rs),
            "worst_peak_ratio": max((r["peak_slave_force"] / r["force_limit"] for r in rs
                                     if r.get("arch") == "b" and r.get("force_limit")
                                     and r.get("peak_slave_force") is not None), default=None),
            "failing_runs": failing,
        })

    def key(c):
        return (c["failing"], c["max_position_error"], c["median_rms_position_error"], c["median_drag_approach"])

    out.sort(key=key)
    for i, c in enumerate(out, 1):
        c["rank"] = i
    return out


def _why(best: dict, default: dict | None, second: dict | None) -> str:
    def f(c):
        return (f"{c['failing']} failing of {c['runs']} runs, worst position error "
                f"{1e3 * c['max_position_error']:.1f} mrad, median RMS {1e3 * c['median_rms_position_error']:.2f} "
                f"mrad, median approach drag {1e3 * c['median_drag_approach']:.2f} mN·m")
    text = f"chosen: {f(best)}"
    if default is best:
        text = f"the default stays: {f(best)}"
    elif default is not None:
        text += f"; the default: {f(default)}"
    if second is not None:
        tie = ("fewer failing runs" if best["failing"] < second["failing"] else
               "a smaller worst position error" if best["max_position_error"] < second["max_position_error"] else
               "a smaller median RMS error" if best["median_rms_position_error"] < second["median_rms_position_error"]
               else "a smaller median approach drag")
        text += f"; it beats the runner-up on {tie}"
    return text


def tune(base, arch: str, params: Sequence[tuple[str, Sequence[str]]], delays_ms: Sequence[float],
         losses: Sequence[float], space: Sequence[tuple[str, Sequence[str]]] = (), *, out_dir, workers=None,
         cluster: str | None = None, progress: bool = True, max_peak_ratio: float = MAX_PEAK_RATIO) -> dict:
    """Run the search (module docstring) and write its folder; returns what ``tune.json`` holds."""
    from experiments import sweep
    from experiments.framework import _prepare_out_dir

    if not params:
        raise ConfigError("tune: give at least one --param KEY=V1,V2,...")
    if not (math.isfinite(max_peak_ratio) and max_peak_ratio >= 1.0):
        raise ConfigError(f"--max-peak-ratio: must be a number >= 1, got {max_peak_ratio!r}")
    space_keys = [k for k, _ in space]
    clash = [k for k, _ in params if k in space_keys]
    if clash:
        raise ConfigError(f"tune: {', '.join(clash)} is both a --param and a --vary dimension")
    params = with_default(base, params)
    out = _prepare_out_dir(out_dir, "tune")
    vary = list(space) + list(params)
    sweep.check_grid(base, [arch], delays_ms, losses, vary)
    (out / PLAN_FILE).write_text(json.dumps({
        "arch": arch, "params": [[k, list(v)] for k, v in params], "space": [[k, list(v)] for k, v in space],
        "max_peak_ratio": max_peak_ratio}, indent=1) + "\n")
    recs = sweep.run_sweep(base, [arch], delays_ms, losses, workers=workers, out_dir=out / "sweep",
                           progress=progress, plots=False, vary=vary, cluster=cluster)
    return _finish(out, base, arch, params, space, delays_ms, losses, recs, max_peak_ratio)


#: the tune's own plan beside its sweep's (what ``--resume`` needs to score the runs again)
PLAN_FILE = "tune-plan.json"


def resume(out_dir, workers=None, cluster: str | None = None, progress: bool = True) -> dict:
    """Go on with an interrupted tune in ``out_dir``: its sweep resumed (:func:`experiments.sweep.resume_sweep`),
    then scored as :func:`tune` does."""
    from pathlib import Path

    from experiments import sweep

    out = Path(out_dir)
    try:
        plan = json.loads((out / PLAN_FILE).read_text())
        arch, mpr = plan["arch"], float(plan["max_peak_ratio"])
        params = [(k, tuple(v)) for k, v in plan["params"]]
        space = [(k, tuple(v)) for k, v in plan["space"]]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"--resume {out}: not a tune folder ({PLAN_FILE}: {e})") from None
    recs, warnings = sweep.resume_sweep(out / "sweep", workers=workers, progress=progress, plots=False,
                                        cluster=cluster)
    splan = json.loads((out / "sweep" / sweep.PLAN_FILE).read_text())
    base, _, _, _ = sweep.read_resume(out / "sweep")
    return _finish(out, base, arch, params, space, splan["delays_ms"], splan["losses"], recs, mpr)


def _finish(out, base, arch, params, space, delays_ms, losses, recs, max_peak_ratio) -> dict:
    from experiments import sweep

    space_keys = [k for k, _ in space]
    pkeys = [k for k, _ in params]
    ranked = score(recs, pkeys, space_keys, max_peak_ratio)
    default_vals = {k: sweep.value_of(repr(_get(base, k))) for k in pkeys}
    default = next((c for c in ranked if all(_equal(c["params"][k], v) for k, v in default_vals.items())), None)
    best = ranked[0]
    doc = {
        "arch": arch, "delays_ms": [float(d) for d in delays_ms], "losses": [float(x) for x in losses],
        "space": [{"key": k, "values": [sweep.value_of(v) for v in vals]} for k, vals in space],
        "params": [{"key": k, "values": [sweep.value_of(v) for v in vals]} for k, vals in params],
        "max_peak_ratio": max_peak_ratio, "runs": len(recs), "candidates": ranked,
        "default": default["params"] if default else None, "chosen": best["params"],
        "why": _why(best, default, ranked[1] if len(ranked) > 1 else None),
        "set": [f"{k}={v!r}" for k, v in best["params"].items()],
    }
    from experiments.framework import to_jsonable

    (out / "tune.json").write_text(json.dumps(to_jsonable(doc), indent=1, allow_nan=False) + "\n")
    (out / "tune.md").write_text(report_md(doc))
    return doc


def report_md(doc: dict) -> str:
    pk = [p["key"] for p in doc["params"]]
    lines = [f"# Tune of architecture {doc['arch']}", "",
             f"{doc['runs']} runs: every candidate over one-way delays {doc['delays_ms']} ms x losses "
             f"{doc['losses']}" + "".join(f" x {s['key']} {s['values']}" for s in doc["space"]) + ".",
             f"A run fails if it is not stable or raised" + (f", or peaked above {doc['max_peak_ratio']:g}x the slave's force "
                                                            f"limit" if doc["arch"] == "b" else "") + ".",
             "", "**" + doc["why"] + ".**", "",
             "| rank | " + " | ".join(pk) + " | failing | worst position error (mrad) | median RMS (mrad) | "
             "median approach drag (mN·m) | |", "|" + "---|" * (len(pk) + 6)]
    for c in doc["candidates"]:
        mark = ("chosen" if c["rank"] == 1 else "") + (" default" if doc["default"] == c["params"] else "")
        lines.append(f"| {c['rank']} | " + " | ".join(f"{c['params'][k]:g}" for k in pk)
                     + f" | {c['failing']}/{c['runs']} | {_m(c['max_position_error'])} | "
                       f"{_m(c['median_rms_position_error'], 2)} | {_m(c['median_drag_approach'], 2)} | "
                       f"{mark.strip()} |")
    best = doc["candidates"][0]
    lines += ["", "Set it with: " + " ".join(f"`--set {s}`" for s in doc["set"]), ""]
    if best["failing_runs"]:
        lines += [f"Where the chosen candidate still fails ({len(best['failing_runs'])} runs):", ""]
        for f in best["failing_runs"][:40]:
            where = ", ".join(f"{k} {v}" for k, v in f.items() if k != "why")
            lines.append(f"* {where}: {f['why']}")
        lines.append("")
    return "\n".join(lines)


def _m(v, nd=1):
    return "inf" if v is None or not math.isfinite(v) else f"{1e3 * v:.{nd}f}"
