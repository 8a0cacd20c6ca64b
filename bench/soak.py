"""Soak: the master and slave processes in real time for 10 minutes; memory must stay flat, misses steady.

How it is measured: the two sides start as in ``teleop demo`` (``python -m slave`` / ``python -m master`` on
loopback, shared start instant, the demo scenario with its 20 ms delay and 1 % loss, Rerun saved to files), with
the operator's intent a 0.1 Hz triangle between 0 and 1.25 rad so the slave goes into and out of contact with the
wall every 10 s for the whole run. Every ``sample_s`` the soak reads ``VmRSS`` from ``/proc/PID/status`` of each
side and of each side's telemetry child, and reads the rows that each side's tick log gained since the last
sample (``common.runtime.ticklog.TickLogTail``: every tick's record, flushed four times a second). A tick counts
as a deadline miss when it was held (integrated after an overrun: the clock's *skipped*) or started more than half
a period late (the clock's *late*), the clock's own definition; the ratio is binned per minute of scenario time.

Reported per process: RSS in the first and last minute, its least-squares slope (MB/min) over the samples after
the first minute (start-up allocation excluded), and the per-minute miss ratios with their spread and trend.
Goals: |slope| <= 0.5 MB/min for both side processes (10 minutes: < 5 MB), and the last minute's miss ratio no more
than the second minute's + 1 percentage point (no creeping slowdown; minute one holds the start-up). Both sides
must end with ``ticks_run == ticks_logged``. The telemetry children's slope is reported beside it, not part of the
goal: with ``--rerun save`` the Rerun SDK's recording stream in the child grew ~1-2 MB/min in every run measured
(a child that only writes the tick log stayed flat: 47 MB, -0.03 MB/min over 2 minutes); it never touches the loop.

Run it alone: ``python -m bench.soak --duration-s 600`` (``--keep`` keeps the run folder, ``--out DIR`` puts it
there); in ``make bench`` (``python -m bench --only soak``) its duration is ``TELEOP_SOAK_S`` (default 600).
Numbers on a machine other processes load are noisy; the memory slope is not.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

METHOD = ("both side processes in real time (demo scenario, 0.1 Hz in-and-out-of-contact intent, Rerun saved) for "
          "TELEOP_SOAK_S s (default 600); VmRSS of each process and telemetry child every 5 s; deadline misses "
          "(held or > half a period late) per minute from the tick logs as they are flushed")
DEFAULT_S = 600.0
SOAK_OVERRIDES = ("master.hand.intent.kind=triangle", "master.hand.intent.offset=0.625",
                  "master.hand.intent.amplitude=0.625", "master.hand.intent.frequency_hz=0.1")
SLOPE_GOAL_MB_PER_MIN = 0.5
MISS_CREEP_GOAL = 0.01
ROOT = Path(__file__).resolve().parents[1]


def names() -> list[str]:
    return ["soak"]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float | None:
    """VmRSS of ``pid`` in MB (1e6 bytes), None once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024 / 1e6
    except (OSError, ValueError, IndexError):
        return None
    return None


def telemetry_child(pid: int) -> int | None:
    """The telemetry child process of side process ``pid`` (``_telemetry_main`` in its command line)."""
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if ppid == pid and b"_telemetry_main" in (d / "cmdline").read_bytes():
                return int(d.name)
        except (OSError, ValueError, IndexError):
            continue
    return None


def slope_per_min(t_s: np.ndarray, y: np.ndarray) -> float | None:
    """Least-squares slope of ``y`` against time, per minute."""
    if len(t_s) < 3 or np.ptp(t_s) <= 0:
        return None
    return float(np.polyfit(t_s / 60.0, y, 1)[0])


class _MissBins:
    """Per-minute (scenario time) counts of ticks, held ticks and late ticks of one side, fed from its log."""

    def __init__(self, dt_s: float) -> None:
        self.dt_s = dt_s
        self.ticks: dict[int, int] = {}
        self.misses: dict[int, int] = {}

    def add(self, cols: dict) -> None:
        t = cols["tick"]
        if not len(t):
            return
        late = cols["timing/lateness_us"] > 0.5 * self.dt_s * 1e6
        miss = (cols["timing/held"] == 1.0) | late
        minute = (t * self.dt_s // 60.0).astype(np.int64)
        for m in np.unique(minute):
            sel = minute == m
            self.ticks[int(m)] = self.ticks.get(int(m), 0) + int(sel.sum())
            self.misses[int(m)] = self.misses.get(int(m), 0) + int(miss[sel].sum())

    def ratios(self, full_minutes: int) -> list[float]:
        return [self.misses.get(m, 0) / self.ticks[m] for m in range(full_minutes) if self.ticks.get(m)]


def soak(duration_s: float = DEFAULT_S, out: Path | None = None, sample_s: float = 5.0, rerun: str = "save",
         keep: bool = False, quiet: bool = False) -> dict:
    from common.runtime.ticklog import TickLogTail

    if not (duration_s >= 120):
        raise ValueError(f"a soak needs at least 2 minutes (first minute excluded from the slope), got {duration_s}")
    tmp = None
    if out is None:
        tmp = tempfile.mkdtemp(prefix="teleop-soak-")
        out = Path(tmp)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    port = _free_port()
    session = f"soak{uuid.uuid4().hex[:8]}"
    start_at = time.monotonic() + 4.0
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("RERUN_ANALYTICS", "0")
    common = ["--scenario", str(ROOT / "experiments" / "scenarios" / "demo.toml"), "--session", session,
              "--recording-id", f"teleop-soak-{session}", "--start-at", repr(start_at), "--duration-s",
              repr(float(duration_s))]
    for o in SOAK_OVERRIDES:
        common += ["--set", o]
    procs, logs = {}, {}
    try:
        for role in ("slave", "master"):
            (out / role).mkdir(exist_ok=True)
            side_rerun = f"save={out / role / (role + '.rrd')}" if rerun == "save" else rerun
            args = [sys.executable, "-m", role, *common, "--out", str(out / role), "--rerun", side_rerun]
            args += ["--listen", f"tcp/127.0.0.1:{port}"] if role == "slave" else ["--connect", f"tcp/127.0.0.1:{port}"]
            logs[role] = open(out / role / "process.log", "w")
            procs[role] = subprocess.Popen(args, stdout=logs[role], stderr=subprocess.STDOUT,
                                           stdin=subprocess.DEVNULL, env=env, cwd=ROOT)
            if role == "slave":
                time.sleep(0.3)
        tails = {r: TickLogTail(out / r / f"{r}.ticklog") for r in procs}
        bins = {r: _MissBins(1e-4) for r in procs}
        samples: dict[str, list[tuple[float, float]]] = {}
        children: dict[str, int | None] = {r: None for r in procs}
        end = start_at + duration_s + 120.0
        next_sample = start_at
        next_note = start_at + 60.0
        while time.monotonic() < end and any(p.poll() is None for p in procs.values()):
            time.sleep(max(0.0, min(next_sample - time.monotonic(), 1.0)))
            now = time.monotonic()
            if now < next_sample:
                continue
            next_sample += sample_s
            t = now - start_at
            for role, p in procs.items():
                if children[role] is None:
                    children[role] = telemetry_child(p.pid)
                for name, pid in ((role, p.pid), (f"{role}-telemetry", children[role])):
                    v = rss_mb(pid) if pid is not None else None
                    if v is not None and 0 <= t <= duration_s and p.poll() is None:   # not the shutdown
                        samples.setdefault(name, []).append((t, v))
                cols = tails[role].poll()
                if cols is not None:
                    bins[role].dt_s = float(tails[role].header["dt_s"])
                    bins[role].add(cols)
            if not quiet and now >= next_note:
                next_note += 60.0
                last = {r: (b.misses.get(int(t // 60) - 1, 0), b.ticks.get(int(t // 60) - 1, 0)) for r, b in bins.items()}
                rss = {n: round(v[-1][1], 1) for n, v in samples.items() if v}
                print(f"soak: {t / 60:.0f} min, RSS MB {rss}, misses last minute "
                      + ", ".join(f"{r} {100 * m / n:.2f} %" for r, (m, n) in last.items() if n), flush=True)
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs.values():
            try:
                p.wait(timeout=120)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for role in procs:
            cols = tails[role].poll()
            if cols is not None:
                bins[role].add(cols)
        result = _summarise(out, duration_s, sample_s, procs, samples, bins)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
        for f in logs.values():
            f.close()
        if tmp is not None and not keep:
            shutil.rmtree(tmp, ignore_errors=True)
    result["run_folder"] = str(out) if (keep or tmp is None) else None
    return result


def _summarise(out: Path, duration_s: float, sample_s: float, procs: dict, samples: dict, bins: dict) -> dict:
    full = int(duration_s // 60)
    memory = {}
    for name, s in samples.items():
        a = np.array(s)
        t, v = a[:, 0], a[:, 1]
        first = v[t < 60.0]
        last = v[t >= (full - 1) * 60.0] if full >= 2 else v[-3:]
        after = t >= 60.0
        memory[name] = {"first_minute_mb": float(np.mean(first)) if len(first) else None,
                        "last_minute_mb": float(np.mean(last)) if len(last) else None,
                        "max_mb": float(v.max()), "samples": int(len(v)),
                        "slope_mb_per_min": slope_per_min(t[after], v[after])}
    misses, sides = {}, {}
    for role, b in bins.items():
        r = b.ratios(full)
        misses[role] = {"per_minute": [round(x, 5) for x in r],
                        "second_minute": r[1] if len(r) > 1 else (r[0] if r else None),
                        "last_minute": r[-1] if r else None, "mean": float(np.mean(r)) if r else None,
                        "spread_pp": 100 * float(np.ptp(r)) if r else None,
                        "trend_pp_per_min": (100 * slope_per_min(np.arange(len(r)) * 60.0, np.array(r))
                                             if len(r) >= 3 else None)}
        try:
            s = json.loads((out / role / "summary.json").read_text())
            sides[role] = {k: s.get(k) for k in ("ticks_run", "ticks_logged", "ticks_held", "deadline_miss_ratio",
                                                 "messages_received", "messages_lost", "safe_state_entries")}
        except (OSError, ValueError):
            sides[role] = {"error": "no summary.json"}
        sides[role]["returncode"] = procs[role].returncode
    def flat_for(names):
        return all(n in memory and memory[n]["slope_mb_per_min"] is not None
                   and abs(memory[n]["slope_mb_per_min"]) <= SLOPE_GOAL_MB_PER_MIN for n in names)

    flat = flat_for(procs)
    flat_children = flat_for([f"{r}-telemetry" for r in procs])
    steady = all(m["last_minute"] is not None and m["second_minute"] is not None
                 and m["last_minute"] <= m["second_minute"] + MISS_CREEP_GOAL for m in misses.values())
    complete = all(s.get("ticks_run") is not None and s.get("ticks_run") == s.get("ticks_logged")
                   and s.get("returncode") == 0 for s in sides.values())
    return {"name": "soak", "duration_s": duration_s, "sample_s": sample_s, "memory": memory, "misses": misses,
            "sides": sides, "flat_memory": flat, "flat_memory_telemetry": flat_children, "steady_misses": steady, "every_tick_logged": complete,
            "meets_floor": bool(flat and steady and complete), "loadavg_end": list(os.getloadavg())}


def run(selected=None, steps: int = 0, batch: int = 0, do_profile: bool = False) -> list[dict]:
    return [soak(float(os.environ.get("TELEOP_SOAK_S", DEFAULT_S)), quiet=False)]


def format_table(rows: list[dict]) -> str:
    r = rows[0]
    lines = [f"soak {r['duration_s'] / 60:.1f} min, both sides real time (goals: |RSS slope| <= "
             f"{SLOPE_GOAL_MB_PER_MIN} MB/min after the first minute; last-minute misses <= second minute + "
             f"{100 * MISS_CREEP_GOAL:.0f} pp)",
             f"  {'process':18}{'RSS 1st min':>13}{'RSS last min':>14}{'max':>9}{'slope MB/min':>14}"]
    for name, m in r["memory"].items():
        f = (lambda x, p=1: "-" if x is None else f"{x:.{p}f}")
        lines.append(f"  {name:18}{f(m['first_minute_mb']):>13}{f(m['last_minute_mb']):>14}{f(m['max_mb']):>9}"
                     f"{f(m['slope_mb_per_min'], 3):>14}")
    for role, m in r["misses"].items():
        per = " ".join(f"{100 * x:.2f}" for x in m["per_minute"])
        trend = m["trend_pp_per_min"]
        lines.append(f"  {role} misses per minute (%): {per}; spread {m['spread_pp']:.2f} pp, trend "
                     f"{'-' if trend is None else f'{trend:+.3f}'} pp/min")
    for role, s in r["sides"].items():
        lines.append(f"  {role}: exit {s.get('returncode')}, ticks run {s.get('ticks_run')}, logged "
                     f"{s.get('ticks_logged')}, held {s.get('ticks_held')}, clock miss ratio "
                     f"{100 * (s.get('deadline_miss_ratio') or 0):.2f} %")
    lines.append(f"  flat memory: sides {r['flat_memory']}, telemetry children {r['flat_memory_telemetry']}; steady "
                 f"misses {r['steady_misses']}; every tick logged {r['every_tick_logged']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.soak", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration-s", type=float, default=float(os.environ.get("TELEOP_SOAK_S", DEFAULT_S)),
                    help="run time of both sides in s (default 600, or TELEOP_SOAK_S; at least 120)")
    ap.add_argument("--sample-s", type=float, default=5.0, help="RSS and log sampling interval in s (default 5)")
    ap.add_argument("--rerun", default="save", help="the sides' --rerun (default save, into the run folder)")
    ap.add_argument("--out", default=None, help="run folder (default: a temporary folder, removed afterwards)")
    ap.add_argument("--keep", action="store_true", help="keep the temporary run folder")
    ap.add_argument("--json", metavar="FILE", default=None, help="also write the result as JSON")
    a = ap.parse_args(argv)
    if not a.duration_s >= 120:
        ap.error(f"--duration-s: at least 120 s (the first minute is excluded from the slope), got {a.duration_s}")
    if not a.sample_s > 0:
        ap.error(f"--sample-s: must be positive, got {a.sample_s}")
    r = soak(a.duration_s, Path(a.out) if a.out else None, a.sample_s, a.rerun, a.keep)
    print(format_table([r]))
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(r, indent=2) + "\n")
    return 0 if r["meets_floor"] else 1


if __name__ == "__main__":
    sys.exit(main())
