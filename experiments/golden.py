"""Golden traces of today's node-policy runs: the reference a new simulation core must reproduce (issue 10, step 6).

Each case is a short, deterministic run whose every recorded signal (one row per tick, float64 as computed) is
stored in ``tests/golden/<case>.npz``; ``tests/test_golden.py`` re-runs each case and requires the same arrays
bit for bit (issue 10: "to 1e-9 relative, or bit for bit"). The cases (:data:`CASES`):

``arch_a``, ``arch_b``, ``arch_c``
    :func:`experiments.lockstep.run_nodes` (two :class:`link.node.Node` loops over an in-memory transport) on
    the demo scenario (``experiments/scenarios/demo.toml``: RE-40 pair, 2 N·m/rad wall at 1 rad, slave force
    limit 0.03 N·m, workspace and velocity limits, 20 ms one-way delay and 1 % loss each way, publishing every
    4th tick) with the operator's 15 s push compressed into 1 s (:data:`PUSH`: rest to 0.05 s, 0 -> 1.25 rad
    by 0.55 s, hold to 0.75 s, back to 0.5 rad by 1 s; the slave, held to its 2 rad/s velocity limit, touches
    the wall at 0.51-0.63 s and leaves it at 0.92-0.99 s), so a short run still covers the start (safe until
    the first data, then the soft start), free motion at the velocity limit, impact, the hold (b: the reflex in
    force mode at its limit from 0.64 s) and the release. 1 s.
``pea_b``
    ``run_nodes`` on the scaled RE-40 -> PEA force-hybrid pair of Fig 5.13
    (:func:`experiments.ch5_scaled.hybrid_scenario` (35 rad, 1 N): 35 rad -> 35 nm, obstacle at 10 nm, 0 ms
    link, every-tick exchange) with the raised-cosine push's period shortened from 8 s to 2.4 s and started at
    0 s: in contact from 0.43 s, the reflex in force mode at the 1 N limit from 0.61 s. 0.85 s.
``multilateral``
    :func:`experiments.multilateral.run`, that module's own lockstep runner (it has no node policy: its ``Peer``
    mirrors the sides, and issue 10 item 1 moves it onto the one tick): the default scenario (one master, two
    slaves against a 1 N·m/rad wall at 0.95 rad and a 4 N·m/rad wall at 1.02 rad) with :data:`PUSH` and a 5 ms,
    1 % loss link on every directed pair (so the per-pair link seeds matter): both slaves in contact. 1 s.
``kill_slave``
    a kill as the fault catalogue runs it in one process: ``experiments.faults`` has the lockstep emulation
    ``"SIGKILL slave, restart (lockstep emulation)"`` (``run_nodes`` replaces the side by a fresh one with a new
    epoch after ``duration_s``). A real SIGKILL needs real processes (``experiments.fault_procs``) and the wall
    clock, so it cannot give a golden trace; this emulation is the in-process equivalent. The catalogue's hold
    scenario (:func:`experiments.faults.hold_scenario`: the demo scenario with the timing guards off) with the
    push compressed (:data:`HOLD_PUSH`: in contact from 0.63 s, the reflex in force mode from 0.64 s), the
    slave killed at 0.7 s for 0.2 s: its signals are NaN while it is down; the master goes safe 50 ms after
    its last data and fades; the new slave (at rest at the origin) is engaged with the soft start. 1.15 s.
``outage_both``
    the same hold scenario with a 0.1 s link outage both ways from 0.7 s (the catalogue's outage kind,
    applied by the nodes' inline links): both watchdogs expire at 0.77 s, both sides go safe and ramp back in
    from 0.82 s. 1.15 s.
``miss_b``
    the demo scenario (:data:`PUSH`, architecture b, timing guards on) with injected missed ticks, handled as
    ``tests/link/test_overload.py`` does (:func:`experiments.lockstep.miss_pattern`; a missed tick moves the
    plant with the held input): 5 % of ticks in runs of 1-8 on each side (seed 1 slave, 101 master), a 1.5 ms
    overrun of the master at 0.3 s (past its drive's command timeout, set to 1 ms here (the default is 5 ms):
    the drive brakes, the law restarts from the braked input, the supervisor tolerates one) and a 20 ms overrun of the slave at 0.7 s in contact, in force mode (the overload
    supervisor enters its safe state after 5 ms, brakes, and restarts the law after 300 ms of kept time, at
    1.12 s; the peer ramps back in). 1.25 s.

Signals: everything the runner returns (``run_nodes``: ``t, x_m, x_s, f_m, f_s, u_m, u_s, mode, safe_m,
safe_s, age_m, age_s, peer_x_m, peer_f_m, peer_x_s, peer_f_s, overload_m, overload_s``; multilateral: ``t`` and
(n, 3) ``x, f, u, f_hat, age``). Node counters (``Node.summary``) are not recorded: they carry the pid, the
epoch (wall-clock ns) and one-way ages from ``time.monotonic``, which no two runs share.

Each ``.npz`` also holds ``_meta``: a JSON string with the case's description, the git commit it was recorded
from (``sha``, ``dirty``, and the uncommitted files outside ``tests/``, which would have entered the trace),
and the numpy/python versions.

Command line::

    python -m experiments.golden record [--out DIR] [--only CASE]   # write DIR/<case>.npz (default tests/golden)
    python -m experiments.golden compare [--dir DIR] [--only CASE]  # re-run; per signal max abs / rel diff

``compare`` exits 1 when any signal differs by more than 1e-9 relative (NaN must match NaN), 2 when a trace
is missing or its signals differ in name or shape.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

GOLDEN_DIR = Path(__file__).resolve().parent.parent / "tests" / "golden"
REL_TOL = 1e-9
META_KEY = "_meta"

#: The demo's push compressed into 1 s: (times_s, values) of the operator's intended master position (rad):
#: 2.5 rad/s in (the demo: 0.4 rad/s), 3 rad/s out; the slave's reference is limited to 2 rad/s.
PUSH = ((0.0, 0.05, 0.55, 0.75, 1.0), (0.0, 0.0, 1.25, 1.25, 0.5))
RUN_S = 1.0
#: The fault catalogue's push into the wall held to the end (experiments.faults.hold_scenario), compressed as
#: PUSH.
HOLD_PUSH = ((0.0, 0.05, 0.55, 1000.0), (0.0, 0.0, 1.25, 1.25))
FAULT_AT_S = 0.7
FAULT_RUN_S = 1.15


def _intent(times_values) -> dict:
    times, values = times_values
    return {"master": {"hand": {"intent": {"kind": "keyframes", "times_s": list(times), "values": list(values)}}}}


def demo_scenario(arch: str, duration_s: float = RUN_S):
    """The demo scenario (demo.toml) with :data:`PUSH`, architecture ``arch``, ``duration_s`` long."""
    from common.config import load_toml, merge
    from experiments.faults import DEMO_SCENARIO
    from link.scenario import BilateralScenario
    sc = merge(merge(BilateralScenario(), load_toml(DEMO_SCENARIO)), _intent(PUSH))
    return sc.replace(arch=arch, duration_s=duration_s)


def pea_scenario(duration_s: float = 0.85):
    """Fig 5.13's RE-40 -> PEA force-hybrid pair (35 rad -> 35 nm, 1 N limit) with the push's period shortened
    (8 s -> 2.4 s) and started at 0 s instead of 1 s (a PEA tick costs twice an RE-40 tick: 0.85 s)."""
    import dataclasses

    from experiments import ch5_scaled
    sc = ch5_scaled.hybrid_scenario(35.0, 1.0, duration_s)
    hand = dataclasses.replace(sc.master.hand, intent=ch5_scaled._raised_cosine(35.0, 2.4, start_s=0.0))
    return sc.replace(master=dataclasses.replace(sc.master, hand=hand), hold_window_s=(0.65, 0.85))


def multilateral_scenario(duration_s: float = RUN_S):
    """The default multilateral scenario with :data:`PUSH` and a 5 ms, 1 % loss link on every pair."""
    import dataclasses

    from common.environment import keyframes
    from experiments.multilateral import MultilateralScenario
    from link.model import LinkParams
    sc = MultilateralScenario()
    return sc.replace(duration_s=duration_s, hand=dataclasses.replace(sc.hand, intent=keyframes(*PUSH)),
                      link=LinkParams(delay_ms=5.0, loss_prob=0.01), hold_window_s=(0.6, 0.75))


def fault_scenario(fault, duration_s: float = FAULT_RUN_S):
    """The fault catalogue's hold scenario (timing guards off) with :data:`HOLD_PUSH` and one fault."""
    from common.config import merge
    from experiments.faults import hold_scenario
    sc = merge(hold_scenario(), _intent(HOLD_PUSH))
    return sc.replace(duration_s=duration_s, faults=(fault,))


# ------------------------------------------------------------------------------------------------ cases
def _nodes(sc, **kw) -> dict[str, np.ndarray]:
    from experiments.lockstep import run_nodes
    return run_nodes(sc, **kw)


def case_arch_a() -> dict[str, np.ndarray]:
    return _nodes(demo_scenario("a"))


def case_arch_b() -> dict[str, np.ndarray]:
    return _nodes(demo_scenario("b"))


def case_arch_c() -> dict[str, np.ndarray]:
    return _nodes(demo_scenario("c"))


def case_pea_b() -> dict[str, np.ndarray]:
    return _nodes(pea_scenario())


def case_multilateral() -> dict[str, np.ndarray]:
    from experiments.multilateral import run
    return run(multilateral_scenario())


def case_kill_slave() -> dict[str, np.ndarray]:
    from link.scenario import Fault
    return _nodes(fault_scenario(Fault(kind="kill_slave", at_s=FAULT_AT_S, duration_s=0.2)))


def case_outage_both() -> dict[str, np.ndarray]:
    from link.scenario import Fault
    return _nodes(fault_scenario(Fault(kind="outage", at_s=FAULT_AT_S, duration_s=0.1, direction="both")))


#: miss_b: single overruns (ticks [start, end)): the master's 1.5 ms (past its drive's 1 ms command timeout: the
#: drive brakes, the supervisor tolerates it) in free motion, the slave's 20 ms (past 5 ms: overload safe state)
#: while it holds the wall
MASTER_OVERRUN = (3000, 3015)
SLAVE_OVERRUN = (7000, 7200)


MISS_RUN_S = 1.25    # the law restarts at about 1.12 s; 0.13 s more to see it ramp in and re-engage


def miss_b_patterns(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(master, slave) missed ticks of ``miss_b``: 5 % of ticks in runs of 1-8 (within the drives' 1 ms
    command timeout) on both sides, and :data:`MASTER_OVERRUN` / :data:`SLAVE_OVERRUN`."""
    from experiments.lockstep import miss_pattern
    miss_m = miss_pattern(n, 0.05, (1, 8), seed=101)
    miss_s = miss_pattern(n, 0.05, (1, 8), seed=1)
    miss_m[MASTER_OVERRUN[0]:MASTER_OVERRUN[1]] = True
    miss_s[SLAVE_OVERRUN[0]:SLAVE_OVERRUN[1]] = True
    return miss_m, miss_s


def case_miss_b() -> dict[str, np.ndarray]:
    from common.config import apply_overrides
    # the master's drive keeps the 1 ms watchdog this case was recorded with (the default became 5 ms, the
    # node's overload gap: issue 9), so its 1.5 ms overrun still makes the drive brake and the law restart
    # from the braked input (slave.side.slave_restart_law_k, master.side.master_restart_law_k)
    sc = apply_overrides(demo_scenario("b", duration_s=MISS_RUN_S), ["master.drive.command_timeout_ms=1"])
    miss_m, miss_s = miss_b_patterns(int(round(sc.duration_s / sc.dt_s)))
    return _nodes(sc, miss_master=miss_m, miss_slave=miss_s)


#: name -> zero-argument function returning the recorded signals of that case
CASES: dict[str, Callable[[], dict[str, np.ndarray]]] = {
    "arch_a": case_arch_a,
    "arch_b": case_arch_b,
    "arch_c": case_arch_c,
    "pea_b": case_pea_b,
    "multilateral": case_multilateral,
    "kill_slave": case_kill_slave,
    "outage_both": case_outage_both,
    "miss_b": case_miss_b,
}

DESCRIPTIONS = {
    "arch_a": "run_nodes, demo.toml (20 ms, 1 % loss, exchange_every 4) with PUSH, arch a, 1 s",
    "arch_b": "run_nodes, demo.toml (20 ms, 1 % loss, exchange_every 4) with PUSH, arch b, 1 s",
    "arch_c": "run_nodes, demo.toml (20 ms, 1 % loss, exchange_every 4) with PUSH, arch c, 1 s",
    "pea_b": "run_nodes, ch5_scaled.hybrid_scenario(35 rad, 1 N) PEA slave, arch b, push period 2.4 s from 0 s, 0.85 s",
    "multilateral": "experiments.multilateral.run, default 1 master + 2 slaves, PUSH, 5 ms / 1 % loss links, 1 s",
    "kill_slave": "run_nodes, faults.hold_scenario with HOLD_PUSH, kill_slave at 0.7 s for 0.2 s (lockstep "
                  "emulation of the catalogue), 1.15 s",
    "outage_both": "run_nodes, faults.hold_scenario with HOLD_PUSH, outage both ways at 0.7 s for 0.1 s, 1.15 s",
    "miss_b": "run_nodes, demo.toml with PUSH, arch b, guards on, miss_pattern(n, 0.05, (1, 8)) slave seed 1 "
              "+ ticks 7000-7199, master seed 101 + ticks 3000-3014, 1.25 s",
}


# ------------------------------------------------------------------------------------------- files, diffs
def meta() -> dict:
    """Provenance stored with each trace."""
    import platform

    import subprocess

    from common.provenance import git_commit
    src = Path(__file__).resolve().parent.parent
    try:
        p = subprocess.run(["git", "--no-optional-locks", "-C", str(src), "status", "--porcelain", "-z",
                            "--untracked-files=no"], capture_output=True, text=True, timeout=10)
        entries = p.stdout.split("\0") if p.returncode == 0 else ["?? (git status failed)"]
    except (OSError, subprocess.SubprocessError) as e:
        entries = [f"?? (git status failed: {e})"]
    changed = [e[3:] for e in entries if len(e) > 3 and not e[3:].startswith("tests/")]
    return {"commit": git_commit(), "uncommitted_source_files": changed, "numpy": np.__version__,
            "python": platform.python_version(), "recorded_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def save(path: Path, rec: dict[str, np.ndarray], info: dict) -> None:
    arrays = {k: np.asarray(v) for k, v in rec.items()}
    if META_KEY in arrays:
        raise ValueError(f"signal name {META_KEY!r} is reserved")
    np.savez_compressed(path, **arrays, **{META_KEY: np.array(json.dumps(info, sort_keys=True))})


def load(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    """(signals, meta) of one stored trace."""
    with np.load(path, allow_pickle=False) as z:
        rec = {k: z[k] for k in z.files if k != META_KEY}
        info = json.loads(str(z[META_KEY])) if META_KEY in z.files else {}
    return rec, info


def diff(ref: np.ndarray, new: np.ndarray) -> dict:
    """How ``new`` differs from ``ref`` (same shape): max abs and max relative difference over the finite
    entries, whether the NaN patterns agree, whether the arrays are bit-identical, the first differing row."""
    ref = np.asarray(ref, np.float64)
    new = np.asarray(new, np.float64)
    bits = ref.tobytes() == new.tobytes()
    nan_r, nan_n = np.isnan(ref), np.isnan(new)
    nan_ok = bool(np.array_equal(nan_r, nan_n))
    both = ~nan_r & ~nan_n
    d = np.zeros(ref.shape)
    d[both] = np.abs(ref[both] - new[both])
    scale = np.maximum(np.abs(ref), np.abs(new))
    rel = np.zeros(ref.shape)
    nz = both & (scale > 0)
    rel[nz] = d[nz] / scale[nz]
    # beyond tolerance: a relative difference above REL_TOL, a NaN on one side only, or inf vs a finite value
    inf_bad = both & np.isinf(scale) & (ref != new)
    bad = (rel > REL_TOL) | (nan_r != nan_n) | inf_bad
    rows = bad.reshape(bad.shape[0], -1).any(axis=1) if bad.ndim else np.atleast_1d(bad)
    first = int(np.argmax(rows)) if rows.any() else None
    finite_d = d[np.isfinite(d)]
    return {"max_abs": float(finite_d.max()) if finite_d.size else 0.0,
            "max_rel": float(rel.max()) if rel.size else 0.0, "bit_identical": bits, "nan_pattern_equal": nan_ok,
            "within_tol": first is None, "first_bad_row": first}


def compare_case(name: str, stored: dict[str, np.ndarray], new: dict[str, np.ndarray]) -> tuple[list[dict], list[str]]:
    """(per-signal rows, structural problems) of a re-run against its stored trace."""
    problems = []
    if set(stored) != set(new):
        problems.append(f"{name}: signals differ: missing {sorted(set(stored) - set(new))}, "
                        f"new {sorted(set(new) - set(stored))}")
    rows = []
    for k in sorted(set(stored) & set(new)):
        a, b = np.asarray(stored[k]), np.asarray(new[k])
        if a.shape != b.shape:
            problems.append(f"{name}/{k}: shape {a.shape} stored, {b.shape} now")
            continue
        r = diff(a, b)
        r["signal"] = k
        if r["first_bad_row"] is not None:
            i = r["first_bad_row"]
            r["stored_value"], r["new_value"] = a[i].tolist(), b[i].tolist()
        rows.append(r)
    return rows, problems


# ------------------------------------------------------------------------------------------- commands
def _selected(only: list[str] | None) -> list[str]:
    names = list(CASES) if not only else only
    unknown = [n for n in names if n not in CASES]
    if unknown:
        raise SystemExit(f"golden: unknown case(s) {', '.join(unknown)}; known: {', '.join(CASES)}")
    return names


def record(out: Path, only: list[str] | None = None, log=print) -> int:
    out.mkdir(parents=True, exist_ok=True)
    info = meta()
    if info["uncommitted_source_files"]:
        log(f"golden: warning: uncommitted changes outside tests/ enter these traces: "
            f"{', '.join(info['uncommitted_source_files'])}")
    for name in _selected(only):
        t = time.perf_counter()
        rec = CASES[name]()
        wall = time.perf_counter() - t
        path = out / f"{name}.npz"
        save(path, rec, {**info, "case": name, "description": DESCRIPTIONS.get(name, "")})
        log(f"golden: {name}: {len(rec)} signals, {len(rec['t'])} ticks, {wall:.2f} s -> {path} "
            f"({path.stat().st_size / 1024:.0f} KiB)")
    return 0


def compare(folder: Path, only: list[str] | None = None, log=print) -> int:
    status = 0
    for name in _selected(only):
        path = folder / f"{name}.npz"
        if not path.exists():
            log(f"golden: {name}: no stored trace {path}")
            status = max(status, 2)
            continue
        stored, info = load(path)
        t = time.perf_counter()
        new = CASES[name]()
        wall = time.perf_counter() - t
        rows, problems = compare_case(name, stored, new)
        sha = info.get("commit", {}).get("sha", "?") if isinstance(info.get("commit"), dict) else info.get("commit")
        log(f"== {name} ({wall:.2f} s; stored from {str(sha)[:10]}, numpy {info.get('numpy', '?')})")
        log(f"   {'signal':<12} {'max abs':>11} {'max rel':>11}  bit-identical")
        for r in rows:
            flag = "yes" if r["bit_identical"] else "no"
            line = f"   {r['signal']:<12} {r['max_abs']:11.3e} {r['max_rel']:11.3e}  {flag}"
            if not r["within_tol"]:
                line += (f"  BEYOND {REL_TOL:g} rel from tick {r['first_bad_row']}: stored {r['stored_value']!r}, "
                         f"now {r['new_value']!r}")
                status = max(status, 1)
            log(line)
        for p in problems:
            log(f"   {p}")
            status = 2
    log("golden: " + ("all cases within 1e-9 relative" if status == 0 else f"differences found (exit {status})"))
    return status


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.golden",
                                 description="Record or compare the golden traces of today's node-policy runs "
                                             "(issue 10: the reference a new core must reproduce).")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="run every case and write DIR/<case>.npz")
    r.add_argument("--out", type=Path, default=GOLDEN_DIR, help=f"folder for the traces (default {GOLDEN_DIR})")
    r.add_argument("--only", action="append", metavar="CASE", help="record only this case (repeatable)")
    c = sub.add_parser("compare", help="re-run every case against its stored trace; exit 1 beyond 1e-9 relative")
    c.add_argument("--dir", type=Path, default=GOLDEN_DIR, help=f"folder of the traces (default {GOLDEN_DIR})")
    c.add_argument("--only", action="append", metavar="CASE", help="compare only this case (repeatable)")
    a = ap.parse_args(argv)
    if a.cmd == "record":
        return record(a.out, a.only)
    return compare(a.dir, a.only)


if __name__ == "__main__":
    sys.exit(main())
