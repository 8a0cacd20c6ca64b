"""``teleop faults --out DIR``: the fault catalogue of the reliability issue, measured against its goals.

Every case runs the *hold* scenario (:func:`hold_scenario`): the demo scenario (architecture b, force-hybrid
reflex, slave force limit 0.03 N·m, wall at 1 rad, 20 ms one-way delay and 1 % loss each way, both sides
publishing every 4th tick) with the operator pushing the slave into the wall by 3.5 s and holding there to the
end, so that every fault strikes while the slave presses on its environment at its force limit, the case
where a fault can hurt. One fault per case, from the scenario's ``[[faults]]`` list:

* lockstep (:func:`experiments.lockstep.run_nodes`: the processes' node loop with its watchdog, safe state and
  soft start, deterministic, in one process): link outages of 0.1, 1 and 5 s towards the slave, towards the
  master and both ways; Gilbert-Elliott burst loss with a 25 % and a 50 % mean; jitter of 20 ms with
  reordering; duplication of half the messages; extra one-way delays of 100, 300 and 1000 ms both ways and
  1000 ms each way alone; all from 4 s, in the contact hold. Then a 1 s outage, 50 % burst loss, jitter,
  duplication and 300/1000 ms delays across the slave's first contact ("at impact", from 2 s), and the master
  and the slave killed and restarted as lockstep emulations. A run lasts until 3 s after its fault ends (8 s
  at least);
* real processes (:mod:`experiments.fault_procs`, two or three OS processes over Zenoh, ``--procs``): the
  master SIGKILLed and restarted, the slave SIGKILLed and restarted, the relay SIGKILLed and restarted (sides
  with ``node.placement = "relay"``), the veth link between the sides' network namespaces cut and restored
  (skipped, with the reason, where namespaces cannot be made), and a 1 s outage both ways through the
  processes' inline link (the same fault timeline as lockstep). The fault starts at 4.5 s, lasts 1 s; runs
  last 11 s.

Figures per case (:func:`evaluate`, from the true signals of the records; both sides' records of a process
run share one tick grid):

``peak_slave_force_ratio``
    the largest ``|F_s|`` from the fault's start to the end of the run, over the slave's force limit;
``safe_delay_ms`` / ``expiry_to_safe_ms``
    for each side that entered its safe state during the fault: the largest time from the last fresh peer
    message to the safe state, and from the watchdog's expiry (last fresh message + ``node.watchdog_ms``) to
    the safe state (one tick, 0.1 ms, when the loop runs every tick);
``recovery_jump_slave`` / ``recovery_jump_felt``
    the largest change of the slave's contact force / of the force the operator feels within any
    ``JUMP_WINDOW_S`` (10 ms) of the recovery window, over the limit. The recovery window runs from the first
    safe-state exit after the fault's start (the fault's end if there is none) to ``node.ramp_ms`` + 1 s after
    the fault's end or the last safe-state exit, whichever is later. ``fault_free_jump_*``: the same figure of
    the fault-free run in the same window (an ordinary first contact), ``recovery_jump_added`` the larger
    excess over it, which the goal is judged on;
``resume_tracking_s``
    from the fault's end until the run is back on the fault-free run of the same scenario (lockstep, no
    faults) for good: slave and master position within ``RESUME_POSITION_RAD`` (10 mrad) and slave and felt
    force within ``RESUME_FORCE_FRACTION`` (10 %) of the limit, to the end of the run. ``None``: not back by
    the end of the run.

Goals (the issue's): slave force <= 1.1 x its limit (1.7 x is the floor), safe state within the watchdog limit
+ 5 ms of the last fresh data, no recovery jump above 10 % of the limit (slave and felt force).
"""

from __future__ import annotations

import dataclasses

import argparse
import concurrent.futures
import json
import math
import multiprocessing
import os
import sys
import time
from pathlib import Path

import numpy as np

from common.config import merge, to_dict
from link.scenario import BilateralScenario, Fault

DEMO_SCENARIO = Path(__file__).resolve().parent / "scenarios" / "demo.toml"
LOCKSTEP_FAULT_AT_S = 4.0
LOCKSTEP_TAIL_S = 3.0
LOCKSTEP_MIN_S = 8.0
IMPACT_FAULT_AT_S = 2.0
PROC_FAULT_AT_S = 4.5
PROC_FAULT_S = 1.0
PROC_DURATION_S = 11.0
JUMP_WINDOW_S = 0.010
RESUME_POSITION_RAD = 0.010
RESUME_FORCE_FRACTION = 0.10
GOAL_FORCE_RATIO = 1.1
FLOOR_FORCE_RATIO = 1.7
GOAL_SAFE_MARGIN_MS = 5.0
GOAL_JUMP_FRACTION = 0.10


def hold_scenario(**changes) -> BilateralScenario:
    """The demo scenario with the operator pushing into the wall by 3.5 s and holding there to the end."""
    from common.config import load_toml
    sc = merge(BilateralScenario(), load_toml(DEMO_SCENARIO))
    sc = merge(sc, {"master": {"hand": {"intent": {"kind": "keyframes", "times_s": [0.0, 1.0, 3.5, 1000.0],
                                                   "values": [0.0, 0.0, 1.25, 1.25]}}}})
    # the catalogue measures link and process faults against fixed goals: the timing guards (the node's overload
    # supervisor, the drives' command watchdogs) are off here, so the host's own overruns (a fault class of
    # their own: tests/link/test_overload.py) do not brake or hold the sides safe under the measurement
    sc = sc.replace(node=dataclasses.replace(sc.node, overload_enter_fraction=1.0, overload_max_gap_ms=1e6,
                                             overload_max_timeouts=10**9),
                    master=dataclasses.replace(sc.master, drive=dataclasses.replace(sc.master.drive, on_timeout="hold")),
                    slave=dataclasses.replace(sc.slave, drive=dataclasses.replace(sc.slave.drive, on_timeout="hold")))
    return sc.replace(**changes) if changes else sc


def lockstep_catalogue() -> list[tuple[str, Fault]]:
    """(case name, fault) of the lockstep part: every kind in the contact hold (from 4 s), and some kinds
    across the slave's impact on the wall (from 2 s; the impact itself is at about 3 s)."""
    at = LOCKSTEP_FAULT_AT_S
    cases: list[tuple[str, Fault]] = []
    for d in (0.1, 1.0, 5.0):
        for direction in ("to_slave", "to_master", "both"):
            cases.append((f"outage {d:g} s {direction.replace('_', ' ')}",
                          Fault(kind="outage", at_s=at, duration_s=d, direction=direction)))

    def others(at: float, where: str, delays=(100.0, 300.0, 1000.0), one_way=True):
        out = []
        for p in (0.25, 0.5):
            out.append((f"burst loss {p:.0%} (bursts of 10) both{where}",
                        Fault(kind="burst_loss", at_s=at, duration_s=2.0, loss_prob=p, burst_len=10.0)))
        out.append((f"jitter 20 ms, reordering, both{where}", Fault(kind="jitter", at_s=at, duration_s=2.0,
                                                                    jitter_ms=20.0)))
        out.append((f"duplication 50 % both{where}", Fault(kind="duplicate", at_s=at, duration_s=2.0,
                                                           duplicate_prob=0.5)))
        for ms in delays:
            out.append((f"delay +{ms:g} ms both{where}", Fault(kind="delay", at_s=at, duration_s=2.0, delay_ms=ms)))
        if one_way:
            for direction in ("to_slave", "to_master"):
                out.append((f"delay +1000 ms {direction.replace('_', ' ')}{where}",
                            Fault(kind="delay", at_s=at, duration_s=2.0, delay_ms=1000.0, direction=direction)))
        return out

    cases += others(at, "")
    cases.append(("outage 1 s both, at impact", Fault(kind="outage", at_s=IMPACT_FAULT_AT_S + 0.5, duration_s=1.0)))
    cases += [c for c in others(IMPACT_FAULT_AT_S, ", at impact", delays=(300.0, 1000.0), one_way=False)
              if not c[0].startswith("burst loss 25")]
    # process kills as lockstep emulations (experiments.lockstep.run_nodes): deterministic, no start-up time
    for role in ("master", "slave"):
        cases.append((f"SIGKILL {role}, restart (lockstep emulation)", Fault(kind=f"kill_{role}", at_s=at,
                                                                             duration_s=1.0)))
    return cases


def survivors_of(fault: Fault) -> tuple[str, ...]:
    """The sides whose safe-state entries count for a fault (a killed side's own records stop at the kill)."""
    return {"kill_master": ("s",), "kill_slave": ("m",)}.get(fault.kind, ("m", "s"))


def process_catalogue() -> list[tuple[str, Fault]]:
    """(case name, fault) of the real-process part."""
    at, d = PROC_FAULT_AT_S, PROC_FAULT_S
    return [("SIGKILL master, restart", Fault(kind="kill_master", at_s=at, duration_s=d)),
            ("SIGKILL slave, restart", Fault(kind="kill_slave", at_s=at, duration_s=d)),
            ("SIGKILL relay, restart", Fault(kind="kill_relay", at_s=at, duration_s=d)),
            ("netns veth cut 1 s", Fault(kind="netns_cut", at_s=at, duration_s=d)),
            ("processes: outage 1 s both (inline link)", Fault(kind="outage", at_s=at, duration_s=d))]


def lockstep_scenario(fault: Fault) -> BilateralScenario:
    end = fault.at_s + fault.duration_s
    return hold_scenario(duration_s=max(LOCKSTEP_MIN_S, end + LOCKSTEP_TAIL_S), faults=(fault,))


# --------------------------------------------------------------------------------------------- figures
def _pieces_from_lockstep(rec: dict) -> dict:
    n = len(rec["t"])
    tick = np.arange(n)
    return {"m": [{"tick": tick, "x": rec["x_m"], "f": rec["f_m"], "safe": rec["safe_m"], "age": rec["age_m"],
                   "peer_f": rec["peer_f_m"]}],
            "s": [{"tick": tick, "x": rec["x_s"], "f": rec["f_s"], "safe": rec["safe_s"], "age": rec["age_s"]}]}


def _on_grid(pieces: list[dict], key: str, n: int) -> np.ndarray:
    """One signal of a side on the tick grid ``0..n-1`` (NaN where no piece recorded the tick)."""
    out = np.full(n, np.nan)
    for p in pieces:
        ok = (p["tick"] >= 0) & (p["tick"] < n)
        out[p["tick"][ok].astype(np.int64)] = p[key][ok]
    return out


def _largest_change(t: np.ndarray, f: np.ndarray, window_s: float) -> float:
    """The largest ``|f(t_i) - f(t_j)|`` with ``0 <= t_i - t_j <= window_s`` over the valid samples."""
    ok = np.isfinite(f)
    t, f = t[ok], f[ok]
    if len(t) < 2:
        return 0.0
    worst = 0.0
    w = max(1, int(round(window_s / max(np.min(np.diff(t)), 1e-12))))
    # exact for a full grid; with missing ticks the lag in samples covers at most window_s
    for lag in range(1, w + 1):
        span = t[lag:] - t[:-lag]
        d = np.abs(f[lag:] - f[:-lag])[span <= window_s + 1e-9]
        if d.size:
            worst = max(worst, float(d.max()))
    return worst


def _safe_entries(pieces: list[dict], first_tick: int, n: int) -> list[tuple[int, float]]:
    """(tick, ticks since the last fresh peer message) at each entry into the safe state in ``[first_tick, n)``."""
    out = []
    for p in pieces:
        tick, safe, age = p["tick"], p["safe"], p["age"]
        rise = np.flatnonzero((safe[1:] > 0.5) & (safe[:-1] < 0.5)) + 1
        for i in rise:
            if first_tick <= tick[i] < n:
                out.append((int(tick[i]), float(age[i])))
    return out


def _safe_exits(pieces: list[dict], first_tick: int, n: int) -> list[int]:
    out = []
    for p in pieces:
        tick, safe = p["tick"], p["safe"]
        fall = np.flatnonzero((safe[1:] < 0.5) & (safe[:-1] > 0.5)) + 1
        out += [int(tick[i]) for i in fall if first_tick <= tick[i] < n]
    return sorted(out)


def evaluate(sc: BilateralScenario, fault: Fault, pieces: dict, reference: dict | None,
             survivors: tuple[str, ...] = ("m", "s")) -> dict:
    """The figures of one case (module docstring) from per-side record pieces.

    ``pieces`` maps ``"m"``/``"s"`` to lists of dicts with per-row arrays ``tick``, ``x`` (true position),
    ``f`` (true force on the side's environment: contact force, or the master's force on the hand), ``safe``
    (0/1) and ``age`` (ticks since the last accepted peer message). ``reference`` is the fault-free lockstep
    record (:func:`experiments.lockstep.run_nodes`) of the same scenario. ``survivors`` are the sides whose
    safe-state entries count (a killed side's own records stop at the kill).
    """
    dt = sc.dt_s
    n = int(round(sc.duration_s / dt))
    limit = sc.slave.force_limit
    t0 = int(round(fault.at_s / dt))
    t_end = int(round((fault.at_s + fault.duration_s) / dt))
    t = np.arange(n) * dt
    f_s = _on_grid(pieces["s"], "f", n)
    f_m = _on_grid(pieces["m"], "f", n)
    x_s = _on_grid(pieces["s"], "x", n)
    x_m = _on_grid(pieces["m"], "x", n)
    after = np.abs(f_s[t0:])
    peak = float(np.nanmax(after)) / limit if np.isfinite(after).any() else math.nan
    before = np.abs(f_s[:t0])
    peak_before = float(np.nanmax(before)) / limit if np.isfinite(before).any() else math.nan
    wd_ticks = max(1, int(round(sc.node.watchdog_ms * 1e-3 / dt)))
    entries = {side: _safe_entries(pieces[side], t0, n) for side in ("m", "s")}
    safe_delay = {side: (max(a for _, a in e) * dt * 1e3 if e else None) for side, e in entries.items()}
    expiry = {side: (max(a - wd_ticks for _, a in e) * dt * 1e3 if e else None) for side, e in entries.items()}
    exits = sorted(set(_safe_exits(pieces["m"], t0, n) + _safe_exits(pieces["s"], t0, n)))
    rec_a = exits[0] if exits else t_end
    rec_b = min(n, max([t_end] + exits[-1:]) + int(round((sc.node.ramp_ms * 1e-3 + 1.0) / dt)))
    w = slice(rec_a, rec_b)
    jump_s = _largest_change(t[w], f_s[w], JUMP_WINDOW_S) / limit
    jump_m = _largest_change(t[w], f_m[w], JUMP_WINDOW_S) / limit
    ref_s = ref_m = None
    if reference is not None:   # what the fault-free run does in the same window (e.g. an ordinary first contact)
        ref_s = _largest_change(t[w], reference["f_s"][:n][w], JUMP_WINDOW_S) / limit
        ref_m = _largest_change(t[w], reference["f_m"][:n][w], JUMP_WINDOW_S) / limit
    added = max(jump_s - (ref_s or 0.0), jump_m - (ref_m or 0.0))
    resume = None
    if reference is not None:
        bad = ((np.abs(x_s - reference["x_s"][:n]) > RESUME_POSITION_RAD)
               | (np.abs(x_m - reference["x_m"][:n]) > RESUME_POSITION_RAD)
               | (np.abs(f_s - reference["f_s"][:n]) > RESUME_FORCE_FRACTION * limit)
               | (np.abs(f_m - reference["f_m"][:n]) > RESUME_FORCE_FRACTION * limit)
               | ~np.isfinite(x_s) | ~np.isfinite(x_m) | ~np.isfinite(f_s) | ~np.isfinite(f_m))
        bad[:t_end] = False
        bad_idx = np.flatnonzero(bad)
        if not bad_idx.size:
            resume = 0.0
        elif bad_idx[-1] < n - int(round(0.5 / dt)):       # back for at least the last 0.5 s of the run
            resume = float((bad_idx[-1] + 1 - t_end) * dt)
    counted = [safe_delay[s] for s in survivors if safe_delay[s] is not None]
    worst_safe = max(counted) if counted else None
    res = {
        "peak_slave_force_ratio": peak, "peak_slave_force_ratio_before_fault": peak_before,
        "safe_delay_ms": {k: safe_delay[k] for k in ("m", "s")},
        "expiry_to_safe_ms": {k: expiry[k] for k in ("m", "s")},
        "safe_entries": {k: len(entries[k]) for k in ("m", "s")},
        "recovery_window_s": [rec_a * dt, rec_b * dt],
        "recovery_jump_slave": jump_s, "recovery_jump_felt": jump_m,
        "fault_free_jump_slave": ref_s, "fault_free_jump_felt": ref_m, "recovery_jump_added": added,
        "resume_tracking_s": resume, "watchdog_ms": sc.node.watchdog_ms, "force_limit": limit,
    }
    res["goals"] = {
        "force_goal_1.1x": bool(peak <= GOAL_FORCE_RATIO),
        "force_floor_1.7x": bool(peak <= FLOOR_FORCE_RATIO),
        "safe_within_watchdog_plus_5ms": (None if worst_safe is None
                                          else bool(worst_safe <= sc.node.watchdog_ms + GOAL_SAFE_MARGIN_MS)),
        "recovery_jump_10pct": bool(added <= GOAL_JUMP_FRACTION),
    }
    return res


# ------------------------------------------------------------------------------------------------ runs
def run_lockstep_case(name: str, fault: Fault, reference: dict | None = None) -> dict:
    """One lockstep case: run the scenario with this fault through the node loop and evaluate it."""
    from experiments.fused import run_nodes_fused as run_nodes   # run_nodes bit for bit, compiled
    sc = lockstep_scenario(fault)
    t = time.perf_counter()
    rec = run_nodes(sc)
    wall = time.perf_counter() - t
    if reference is None:
        reference = run_nodes(sc.replace(faults=()))
    out = evaluate(sc, fault, _pieces_from_lockstep(rec), reference, survivors=survivors_of(fault))
    out.update({"case": name, "runner": "lockstep", "fault": to_dict(fault), "duration_s": sc.duration_s,
                "wall_s": wall, "status": "ran"})
    return out


def _lockstep_job(args):
    name, fault_dict, ref_path = args
    fault = Fault(**fault_dict)
    ref = None
    if ref_path:
        with np.load(ref_path) as z:
            ref = {k: z[k] for k in z.files}
    return run_lockstep_case(name, fault, ref)


def run_lockstep(out: Path, jobs: int = 2, only: str | None = None) -> list[dict]:
    """Every lockstep case (``only``: those whose name contains it), ``jobs`` at a time."""
    from experiments.fused import run_nodes_fused as run_nodes   # run_nodes bit for bit, compiled
    cases = [(n, f) for n, f in lockstep_catalogue() if only is None or only in n]
    if not cases:
        return []
    longest = max(lockstep_scenario(f).duration_s for _, f in cases)
    ref = run_nodes(hold_scenario(duration_s=longest))          # fault-free reference, long enough for all
    ref_path = out / "reference_lockstep.npz"
    np.savez(ref_path, **{k: ref[k] for k in ("t", "x_m", "x_s", "f_m", "f_s")})
    args = [(n, to_dict(f), str(ref_path)) for n, f in cases]
    if jobs <= 1:
        return [_lockstep_job(a) for a in args]
    ctx = multiprocessing.get_context("fork")
    with concurrent.futures.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as ex:
        return list(ex.map(_lockstep_job, args))


def run_processes(out: Path, only: str | None = None, log=print) -> list[dict]:
    """Every real-process case, one after the other (each takes the CPU's two cores)."""
    from experiments import fault_procs
    from experiments.fused import run_nodes_fused as run_nodes   # run_nodes bit for bit, compiled
    cases = [(n, f) for n, f in process_catalogue() if only is None or only in n]
    if not cases:
        return []
    base = hold_scenario(duration_s=PROC_DURATION_S)
    reference = run_nodes(base)
    results = []
    for i, (name, fault) in enumerate(cases):
        sc = base.replace(faults=(fault,))
        folder = out / "procs" / f"{i:02d}-{fault.kind}"
        log(f"faults: {name} (real processes, {sc.duration_s:g} s) -> {folder}")
        r = fault_procs.run_case(sc, fault, folder)
        if r.get("status") == "ran":
            try:
                ev = evaluate(sc, fault, r.pop("pieces"), reference, survivors=r["survivors"])
                r.update(ev)
            except Exception as e:         # a record that cannot be evaluated is reported, not hidden
                r["status"] = "failed"
                r["reason"] = f"evaluation failed: {type(e).__name__}: {e}"
        r.pop("pieces", None)
        r.update({"case": name, "runner": "processes", "fault": to_dict(fault), "duration_s": sc.duration_s,
                  "folder": str(folder)})
        results.append(r)
    return results


# ---------------------------------------------------------------------------------------------- report
def _fmt(v, spec=".2f", none="-"):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return none
    return format(v, spec)


def _ff(r) -> str:
    """`` (fault-free a / b)`` when the fault-free run changes by more than 1 % of the limit in the window."""
    a, b = r.get("fault_free_jump_slave"), r.get("fault_free_jump_felt")
    if a is None or b is None or max(a, b) < 0.01:
        return ""
    return f" (fault-free {100 * a:.1f} / {100 * b:.1f})"


def _mark(v):
    return "n/a" if v is None else ("pass" if v else "**FAIL**")


def report_table(results: list[dict]) -> str:
    head = ("| fault | runner | peak F_s / limit | last fresh -> safe (ms) master / slave | watchdog expiry -> "
            "safe (ms) | recovery jump slave / felt (% of limit) | resume tracking (s) | F_s <= 1.1x | "
            "F_s <= 1.7x | safe <= wd + 5 ms | jump <= 10 % |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in results:
        if r.get("status") != "ran":
            lines.append(f"| {r['case']} | {r['runner']} | {r.get('status')}: {r.get('reason', '')} |"
                         + " |" * 8)
            continue
        sd, ex, g = r["safe_delay_ms"], r["expiry_to_safe_ms"], r["goals"]
        exp = [v for v in ex.values() if v is not None]
        lines.append(
            f"| {r['case']} | {r['runner']} | {_fmt(r['peak_slave_force_ratio'], '.3f')} | "
            f"{_fmt(sd['m'], '.1f')} / {_fmt(sd['s'], '.1f')} | {_fmt(max(exp) if exp else None, '.1f')} | "
            f"{_fmt(100 * r['recovery_jump_slave'], '.1f')} / {_fmt(100 * r['recovery_jump_felt'], '.1f')}"
            f"{_ff(r)} | "
            f"{_fmt(r['resume_tracking_s'], '.2f', 'not in run')} | {_mark(g['force_goal_1.1x'])} | "
            f"{_mark(g['force_floor_1.7x'])} | {_mark(g['safe_within_watchdog_plus_5ms'])} | "
            f"{_mark(g['recovery_jump_10pct'])} |")
    return "\n".join(lines) + "\n"


HOW_MEASURED = """\
How it was measured: every case runs the hold scenario (the demo scenario: architecture b, slave force limit
0.03 N·m, wall at 1 rad, 20 ms delay and 1 % loss each way, publishing every 4th tick of 10 kHz; the operator
pushes the slave into the wall, touching it at about 3 s, by 3.5 s and holds to the end). Lockstep cases run
the processes' node loop (watchdog 50 ms, master fade 100 ms, soft start 500 ms and 0.15 rad/s) deterministically in one
process (`experiments.lockstep.run_nodes`): every fault kind from 4 s, with the slave at its force limit in
contact, and the cases marked "at impact" from 2 s (2.5 s for the outage), across the slave's first contact.
The two "lockstep emulation" kills replace a side by a fresh one (new epoch; the slave at rest at the origin,
the master's device in the operator's hand), as a restarted process does, without its start-up time. Process cases run the master, the slave (and the relay)
as OS processes over Zenoh on loopback (or in two network namespaces joined by a veth pair); the fault starts
at 4.5 s and lasts 1 s (a killed process is restarted after 1 s and needs 1-2 s more to start up). Peak F_s
is over the fault's start to the run's end. Safe-state times are per side, from the records (`link/safe`,
`link/age_ms`); "-" where that side's watchdog never expired. A recovery jump is the largest change of the
slave's contact force (or of the force the operator feels) within any 10 ms of the recovery window (from the
first safe-state exit, or the fault's end, to 1.5 s after the fault's end or the last exit), over the force
limit; where the fault-free run changes by more than 1 % of the limit in the same window (an ordinary first
contact changes the slave force by 25 % of the limit in 10 ms) its figure is shown in brackets, and the goal
is judged on the excess over it. Resume tracking: time from the fault's end until positions stay within
10 mrad and forces within 10 % of the limit of the fault-free lockstep run, to the end of the run.
Real-process figures were measured on a 2-vCPU machine shared with other jobs and vary between runs.
"""


def write_report(out: Path, results: list[dict], meta: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(_jsonable({"meta": meta, "results": results}), indent=2,
                                                 allow_nan=False))
    ran = [r for r in results if r.get("status") == "ran"]
    skipped = [r for r in results if r.get("status") != "ran"]
    lines = ["# Fault catalogue", "", f"Generated by `teleop faults` on {meta['date']} (commit {_commit(meta['commit'])}); "
             f"{len(ran)} cases ran, {len(skipped)} skipped or failed. Wall time {meta['wall_s']:.0f} s.", "",
             report_table(results), HOW_MEASURED]
    fails = {g: [r["case"] for r in ran if r["goals"].get(g) is False] for g in
             ("force_goal_1.1x", "force_floor_1.7x", "safe_within_watchdog_plus_5ms", "recovery_jump_10pct")}
    lines.append("Goals missed: " + ("; ".join(f"{g}: {', '.join(c)}" for g, c in fails.items() if c) or "none")
                 + ".")
    for r in skipped:
        lines.append(f"\nSkipped/failed: {r['case']}: {r.get('reason', '')}")
    (out / "report.md").write_text("\n".join(lines) + "\n")


def _commit(c) -> str:
    if isinstance(c, dict):
        return f"{str(c.get('sha', '?'))[:10]}{' + local changes' if c.get('dirty') else ''}"
    return str(c)


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def run_catalogue(out: Path, *, procs: bool = True, lockstep: bool = True, jobs: int = 2,
                  only: str | None = None, log=print) -> int:
    from common.provenance import git_commit
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t = time.monotonic()
    results: list[dict] = []
    if lockstep:
        log(f"faults: lockstep catalogue ({jobs} workers)")
        results += run_lockstep(out, jobs=jobs, only=only)
    if procs:
        results += run_processes(out, only=only, log=log)
    meta = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "commit": git_commit(),
            "wall_s": time.monotonic() - t, "cpus": os.cpu_count(),
            "goals": {"force_ratio": GOAL_FORCE_RATIO, "force_floor_ratio": FLOOR_FORCE_RATIO,
                      "safe_margin_ms": GOAL_SAFE_MARGIN_MS, "jump_fraction": GOAL_JUMP_FRACTION},
            "scenario": to_dict(hold_scenario())}
    write_report(out, results, meta)
    log(report_table(results))
    log(f"faults: wrote {out / 'report.md'} and {out / 'results.json'}")
    return 0


def _cmd(args: argparse.Namespace) -> int:
    if args.jobs < 1:
        print("teleop faults: error: --jobs must be >= 1", file=sys.stderr)
        return 2
    return run_catalogue(Path(args.out), procs=not args.no_procs, lockstep=not args.no_lockstep, jobs=args.jobs,
                         only=args.only)


def add_command(sub) -> None:
    p = sub.add_parser("faults", help="run the fault catalogue (link faults in lockstep, process kills and "
                                      "network cuts as real processes) and write report.md and results.json",
                       description="Run the reliability issue's fault catalogue on the hold scenario (the slave "
                                   "pressing on the wall at its force limit): link outages of 0.1/1/5 s in each "
                                   "and both directions, Gilbert-Elliott burst loss to 50 %, jitter with "
                                   "reordering, duplication and delays to 1000 ms in lockstep; the master, the "
                                   "slave and the relay SIGKILLed and restarted, and the veth link between two "
                                   "network namespaces cut and restored, as real processes (skipped with a "
                                   "reason where the machine cannot). Writes DIR/report.md (a table with "
                                   "pass/fail per goal) and DIR/results.json.",
                       epilog="Real-process cases take about 20 s each and use both cores: run them alone on the "
                              "machine (e.g. under 'flock /tmp/teleop-rt.lock'). Exit status 0 when the "
                              "catalogue ran (whatever the goals say; see the report), 2 on a bad flag.")
    p.add_argument("--out", metavar="DIR", required=True, help="folder for report.md, results.json and run folders")
    p.add_argument("--jobs", type=int, default=2, help="lockstep cases run in parallel (default 2)")
    p.add_argument("--no-procs", action="store_true", help="skip the real-process cases")
    p.add_argument("--no-lockstep", action="store_true", help="skip the lockstep cases")
    p.add_argument("--only", metavar="TEXT", default=None, help="run only the cases whose name contains TEXT")
    p.set_defaults(func=_cmd)
