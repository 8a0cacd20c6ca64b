"""Soak: the master and slave processes in real time for 10 minutes; memory must stay flat, misses steady.

How it is measured: the two sides start as in ``teleop demo`` (``python -m slave`` / ``python -m master`` on
loopback, shared start instant, the demo scenario with its 20 ms delay and 1 % loss, Rerun saved to files), with
the operator's intent a 0.1 Hz triangle between 0 and 1.25 rad so the slave goes into and out of contact with the
wall every 10 s for the whole run. Every ``sample_s`` (5 s) the soak reads ``VmRSS`` from ``/proc/PID/status`` of
each side and of each side's telemetry child, and reads the rows that each side's tick log gained since the last
sample (``common.runtime.ticklog.TickLogTail``: every tick's record, flushed four times a second). A tick counts
as a deadline miss when it was held (integrated after an overrun: the clock's *skipped*) or started more than half
a period late (the clock's *late*), the clock's own definition; misses are binned per minute of scenario time
(and per sample interval), held and late apart.

What else loads the machine, per sample interval (all from ``/proc``; jiffies are 1/``CLK_TCK`` s):

- per CPU (``cpuN`` lines of ``/proc/stat``): busy jiffies (user + nice + system + irq + softirq), steal
  (hypervisor) and total; ``/proc/pressure/cpu`` "some" (time some runnable task waited for a CPU); loadavg.
- our CPU time, from ``utime + stime`` of every process descended from the soak (the soak itself, both sides,
  their telemetry children, anything else they start) and of each of their threads. A side's *loop thread* is
  its SCHED_FIFO thread (field 41 ``policy``); the rest of its threads (Zenoh's, Python's) are its "threads".
  Its ``nonvoluntary_ctxt_switches`` (``/proc/PID/task/TID/status``) count how often it was preempted. A
  thread's time goes to its CPU when its affinity allows one CPU only (the loops and, on 2 CPUs, Zenoh's
  threads: ``cpu_plan``), else to the CPU it last ran on (field 39 ``processor``; counted apart as approximate).
- *other load*, two ways: (1) ``other processes``: ``utime + stime`` of every process not ours, plus the
  ``cutime + cstime`` their parents gain when they reap children (short-lived jobs), machine-wide; (2) per CPU,
  ``/proc/stat`` busy minus our time on that CPU. (2) is only as good as the kernel's tick-sampled CPU
  accounting (``CONFIG_TICK_CPU_ACCOUNTING``, HZ 250 on this VM) and came out negative on the master's loop CPU
  (-11 to -16 % per minute in a 2-minute run; probably because the master's deadlines fall on the tick grid, so
  the tick finds the CPU idle just as the loop wakes); (1) uses the tasks' own run time and is the "other load"
  the analysis uses. A correlation is not a cause: our loops' and threads' CPU *fall* when misses rise (a held
  tick skips the loop body), so they correlate negatively with misses as a consequence.

Reported per process: RSS in the first and last minute, its least-squares slope (MB/min) over the samples after
the first minute (start-up allocation excluded). Per minute: each side's miss ratio (held / late), other load,
steal, pressure, our telemetry children's and side threads' CPU, the loop threads' involuntary switches/s.
Over the minutes after the first (the start-up minute is left out of every fit and correlation): the Pearson and
Spearman correlations (``scipy.stats``) of each side's miss ratio with each of those, per minute and per sample
interval (more points, but neighbouring intervals are not independent: read the p-values as a guide); the
least-squares trend of the per-minute miss ratio against time (``scipy.stats.linregress``) with its 95 %
confidence interval; and the same trend with other load and steal regressed out (ordinary least squares of
misses on minute, other load, steal), with how much of the per-minute variance those two explain.

Goals: |slope| <= 0.5 MB/min for both side processes (10 minutes: < 5 MB); misses steady: |trend| <= 0.1 pp/min
for both sides (the point estimate; the verdict beside it says what the interval shows: "steady" when the whole
95 % interval lies within +-0.1 pp/min, "trend" when it lies wholly outside, else "not resolved" -- a 10-minute
run with the per-minute wander seen on this VM resolves about +-0.16 pp/min -- the last one, minutes 1-9: master
+0.089 [-0.066, +0.244], slave +0.067 [-0.098, +0.233] pp/min, residual sd 0.5 pp -- so "not resolved" is the
common honest answer); a run shorter than 4 full minutes has no trend and is not judged on it. Both sides
must end with ``ticks_run == ticks_logged``. The former criterion (last minute <= second minute + 1 pp) is still
computed and printed, not part of the goal: two single minutes of a series that wanders by 1.5 pp decide it. The
telemetry children's RSS slope has the same goal (|slope| <= 0.5 MB/min). It used to grow ~1 MB/min with
``--rerun save``: rerun's file sink keeps an index entry per chunk written until the file closes; the sink now
starts a new .rrd segment every ``common.runtime.recorder.SEGMENT_S`` (30 s), which bounds it, and sends the
blueprint once (each ``send_blueprint`` keeps memory inside the rerun SDK; see that module).

Run it alone: ``python -m bench.soak --duration-s 600`` (``--keep`` keeps the run folder, ``--out DIR`` puts it
there, ``--json FILE`` writes the result with every sample interval's figures); in ``make bench``
(``python -m bench --only soak``) its duration is ``TELEOP_SOAK_S`` (default 600). Numbers on a machine other
processes load are noisy; the memory slope is not.
"""

from __future__ import annotations

import argparse
import json
import math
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
          "(held or > half a period late) per minute from the tick logs as they are flushed; per interval the "
          "CPU time of every process and thread from /proc (ours vs others), steal and pressure; trend of the "
          "per-minute misses with its 95 % CI (linregress), correlations with the load (Pearson, Spearman)")
DEFAULT_S = 600.0
SOAK_OVERRIDES = ("master.hand.intent.kind=triangle", "master.hand.intent.offset=0.625",
                  "master.hand.intent.amplitude=0.625", "master.hand.intent.frequency_hz=0.1")
SLOPE_GOAL_MB_PER_MIN = 0.5
MISS_CREEP_GOAL = 0.01              # the former criterion: last minute <= second minute + 1 pp
TREND_GOAL_PP_PER_MIN = 0.1         # |trend of the per-minute miss ratio| <= 0.1 percentage points per minute
SKIP_S = 60.0                       # start-up: left out of every fit and correlation
TREND_MIN_POINTS = 3                # a slope with a confidence interval needs >= 3 minutes after the first
ROOT = Path(__file__).resolve().parents[1]
CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
SCHED_FIFO = 1
# the load measures the misses are correlated with: key -> what it is (unit)
DRIVERS = {
    "other_load": "other processes' CPU, machine-wide (% of one CPU)",
    "other_stat_loop_cpu": "/proc/stat busy minus ours on this side's loop CPU (% of that CPU; tick-sampled)",
    "steal": "hypervisor steal, mean over CPUs (%)",
    "steal_loop_cpu": "steal on this side's loop CPU (%)",
    "cpu_pressure": "/proc/pressure/cpu some (% of time)",
    "loop_nvcsw": "this side's loop thread involuntary switches (1/s)",
    "telemetry": "both telemetry children's CPU (% of one CPU)",
    "side_threads": "both sides' non-loop threads' CPU (% of one CPU)",
}


def names() -> list[str]:
    return ["soak"]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int | str = "self") -> float | None:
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
    t_s, y = np.asarray(t_s, dtype=float), np.asarray(y, dtype=float)
    if len(t_s) < 3 or np.ptp(t_s) <= 0:
        return None
    return float(np.polyfit(t_s / 60.0, y, 1)[0])


# ---------------------------------------------------------------------------------------------------------------
# /proc sampling (Linux)

def _stat_fields(path: str) -> list[str] | None:
    """The fields of a ``/proc/.../stat`` file after ``comm``: index i is field i + 3 of proc(5)."""
    try:
        with open(path, "rb") as f:
            s = f.read()
        return s[s.rindex(b")") + 2:].decode().split()
    except (OSError, ValueError):
        return None


def _cpu_list(text: str) -> tuple[int, ...]:
    """``"0-2,5"`` -> (0, 1, 2, 5)."""
    out: list[int] = []
    for part in text.strip().split(","):
        if not part:
            continue
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return tuple(out)


def read_cpu_stat(text: str | None = None) -> dict[int, dict[str, int]]:
    """Per CPU jiffies from ``/proc/stat``: busy (user nice system irq softirq), steal, total (all eight)."""
    if text is None:
        text = Path("/proc/stat").read_text()
    cpus = {}
    for line in text.splitlines():
        if line.startswith("cpu") and line[3:4].isdigit():
            name, *v = line.split()
            user, nice, system, idle, iowait, irq, softirq, steal = (int(x) for x in (v + ["0"] * 8)[:8])
            cpus[int(name[3:])] = {"busy": user + nice + system + irq + softirq, "steal": steal,
                                   "total": user + nice + system + idle + iowait + irq + softirq + steal}
    return cpus


def _cpu_pressure_us() -> int | None:
    try:
        for line in Path("/proc/pressure/cpu").read_text().splitlines():
            if line.startswith("some"):
                return int(line.rsplit("total=", 1)[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def _thread(pid: int, tid: int) -> dict | None:
    f = _stat_fields(f"/proc/{pid}/task/{tid}/stat")
    if f is None:
        return None
    th = {"own": int(f[11]) + int(f[12]), "start": int(f[19]), "cpu": int(f[36]), "fifo": int(f[38]) == SCHED_FIFO,
          "nvcsw": None, "allowed": None}
    try:
        for line in Path(f"/proc/{pid}/task/{tid}/status").read_text().splitlines():
            if line.startswith("nonvoluntary_ctxt_switches:"):
                th["nvcsw"] = int(line.split()[1])
            elif line.startswith("Cpus_allowed_list:"):
                th["allowed"] = _cpu_list(line.split(":", 1)[1])
    except (OSError, ValueError):
        pass
    return th


class ProcSampler:
    """Snapshots of the CPU time of every process (and of every thread of ours) with /proc/stat and loadavg.

    Ours: the soak (``root``) and every process descended from it, labelled ``soak``, the side's role for a side
    process (``roles``: role -> pid), ``<role>-telemetry`` for its telemetry child, ``<label>-other`` for
    anything else below a labelled process. A snapshot is a plain dict (see :func:`interval_load`).
    """

    def __init__(self, root: int, roles: dict[str, int]) -> None:
        self.root = root
        self.roles = dict(roles)
        self._telemetry: dict[int, bool] = {}

    def _is_telemetry(self, pid: int) -> bool:
        if pid not in self._telemetry:
            try:
                self._telemetry[pid] = b"_telemetry_main" in Path(f"/proc/{pid}/cmdline").read_bytes()
            except OSError:
                return False
        return self._telemetry[pid]

    def snapshot(self, t: float) -> dict:
        cpus = read_cpu_stat()
        try:
            uptime_ticks = float(Path("/proc/uptime").read_text().split()[0]) * CLK_TCK
        except (OSError, ValueError, IndexError):
            uptime_ticks = math.nan
        procs: dict[int, dict] = {}
        for name in os.listdir("/proc"):
            if not name.isdigit():
                continue
            f = _stat_fields(f"/proc/{name}/stat")
            if f is None:
                continue
            procs[int(name)] = {"ppid": int(f[1]), "own": int(f[11]) + int(f[12]),
                                "children": int(f[13]) + int(f[14]), "start": int(f[19]), "label": None}
        by_role = {pid: role for role, pid in self.roles.items()}

        def label(pid: int, depth: int = 0) -> str | None:
            p = procs.get(pid)
            if p is None or depth > 64:
                return None
            if p["label"] is not None:
                return p["label"]
            if pid == self.root:
                lab = "soak"
            elif pid in by_role:
                lab = by_role[pid]
            else:
                up = label(p["ppid"], depth + 1)
                if up is None:
                    return None
                base = up.removesuffix("-other")
                lab = f"{up}-telemetry" if up in self.roles and self._is_telemetry(pid) else f"{base}-other"
            p["label"] = lab
            return lab

        for pid in procs:
            label(pid)
        for pid, p in procs.items():
            if p["label"] is None:
                continue
            threads = {}
            try:
                tids = [int(x) for x in os.listdir(f"/proc/{pid}/task")]
            except OSError:
                tids = []
            for tid in tids:
                th = _thread(pid, tid)
                if th is not None:
                    threads[tid] = th
            p["threads"] = threads
        return {"t": t, "uptime_ticks": uptime_ticks, "cpus": cpus, "pressure_us": _cpu_pressure_us(),
                "loadavg": os.getloadavg()[0], "procs": procs}


def interval_load(prev: dict, cur: dict, roles=("master", "slave")) -> dict:
    """What ran between two snapshots (:meth:`ProcSampler.snapshot`), as additive counts (jiffies, switches, us).

    A process or thread present in both counts its increase; one first seen in ``cur`` counts its whole time if
    it started after ``prev`` was taken (else it was missed, and counts 0). Processes not ours also count what
    their parents gained in ``cutime + cstime`` (children reaped in the interval), less the last-seen time of
    those children we saw vanish (already counted). Keys: ``t0, t1, seconds``; ``jiffies_cpuN, busy_cpuN,
    steal_cpuN`` (from /proc/stat), ``ours_cpuN`` (our threads' time on CPU N) and ``ours_approx_cpuN`` (the part
    placed by the thread's last CPU, not by its affinity); ``ours`` (all our processes), ``ours_<label>`` per
    process label, ``ours_<role>-loop`` (its SCHED_FIFO thread) and ``ours_<role>-threads`` (the rest of it);
    ``ours_unplaced`` (ours, in threads that exited: no CPU); ``other_procs``; ``nvcsw_<role>`` (loop thread);
    ``pressure_us``; ``loadavg_s`` (loadavg x seconds, so that it bins like a count).
    """
    out: dict = {"t0": prev["t"], "t1": cur["t"], "seconds": cur["t"] - prev["t"]}
    for c, v in cur["cpus"].items():
        p = prev["cpus"].get(c, v)
        out[f"jiffies_cpu{c}"] = v["total"] - p["total"]
        out[f"busy_cpu{c}"] = v["busy"] - p["busy"]
        out[f"steal_cpu{c}"] = v["steal"] - p["steal"]
        out[f"ours_cpu{c}"] = 0
        out[f"ours_approx_cpu{c}"] = 0
    since = prev.get("uptime_ticks", math.nan)

    def grew(a: dict | None, b: dict) -> int:
        if a is not None and a.get("start") == b.get("start"):
            return max(0, b["own"] - a["own"])
        return b["own"] if b.get("start", -1) >= since else 0   # new since prev (nan: never)

    ours_total, other, unplaced = 0, 0, 0
    for role in roles:
        out[f"nvcsw_{role}"] = 0
        out[f"ours_{role}-loop"] = 0
        out[f"ours_{role}-threads"] = 0
    pprocs = prev["procs"]
    for pid, p in cur["procs"].items():
        q = pprocs.get(pid)
        if q is not None and q.get("start") != p.get("start"):
            q = None
        d = grew(q, p)
        if p["label"] is None:
            other += d
            continue
        ours_total += d
        out[f"ours_{p['label']}"] = out.get(f"ours_{p['label']}", 0) + d
        placed = 0
        qthreads = (q or {}).get("threads", {})
        loop_d = 0
        for tid, th in p.get("threads", {}).items():
            qt = qthreads.get(tid)
            td = grew(qt, th)
            placed += td
            allowed = th.get("allowed")
            c = allowed[0] if allowed and len(allowed) == 1 else th["cpu"]
            if f"ours_cpu{c}" in out:
                out[f"ours_cpu{c}"] += td
                if not (allowed and len(allowed) == 1):
                    out[f"ours_approx_cpu{c}"] += td
            if p["label"] in roles and th.get("fifo"):
                loop_d += td
                if qt is not None and th.get("nvcsw") is not None and qt.get("nvcsw") is not None:
                    out[f"nvcsw_{p['label']}"] += th["nvcsw"] - qt["nvcsw"]
        unplaced += max(0, d - placed)
        if p["label"] in roles:
            out[f"ours_{p['label']}-loop"] += loop_d
            out[f"ours_{p['label']}-threads"] += d - loop_d
    # reaped children of processes not ours: their parents' cutime + cstime, less what we saw of them
    seen_gone: dict[int, int] = {}
    for pid, q in pprocs.items():
        p = cur["procs"].get(pid)
        if p is None or p.get("start") != q.get("start"):
            seen_gone[q["ppid"]] = seen_gone.get(q["ppid"], 0) + q["own"] + q["children"]
    for pid, p in cur["procs"].items():
        q = pprocs.get(pid)
        if p["label"] is None and q is not None and q.get("start") == p.get("start"):
            other += max(0, p["children"] - q["children"] - seen_gone.get(pid, 0))
    out["ours"] = ours_total
    out["ours_unplaced"] = unplaced
    out["other_procs"] = other
    pa, pb = prev.get("pressure_us"), cur.get("pressure_us")
    out["pressure_us"] = (pb - pa) if pa is not None and pb is not None else 0
    out["loadavg_s"] = cur.get("loadavg", 0.0) * out["seconds"]
    return out


# ---------------------------------------------------------------------------------------------------------------
# pure analysis

def bin_intervals(rows: list[dict], width: float, n_bins: int) -> list[dict]:
    """Sum additive per-interval counts into bins ``[k * width, (k + 1) * width)``, k < n_bins.

    Each row has ``t0``, ``t1`` and counts; an interval straddling a bin edge is split in proportion to its
    overlap (the counts are assumed spread evenly over it). Each bin gets the summed counts and ``seconds``, the
    time its intervals covered.
    """
    bins = [{"seconds": 0.0} for _ in range(n_bins)]
    for r in rows:
        t0, t1 = float(r["t0"]), float(r["t1"])
        if not t1 > t0:
            continue
        for k in range(max(0, int(t0 // width)), min(n_bins, int(math.ceil(t1 / width)))):
            ov = min(t1, (k + 1) * width) - max(t0, k * width)
            if ov <= 0:
                continue
            w = ov / (t1 - t0)
            b = bins[k]
            b["seconds"] += ov
            for key, v in r.items():
                if key in ("t0", "t1", "seconds") or not isinstance(v, (int, float)):
                    continue
                b[key] = b.get(key, 0.0) + w * v
    return bins


def load_rates(b: dict, roles: dict[str, int | None]) -> dict:
    """A bin of :func:`bin_intervals` counts -> the drivers in :data:`DRIVERS` (and a few more), as rates.

    ``roles``: role -> its loop CPU (None if unknown). % of one CPU = jiffies / (all CPUs' jiffies / n CPUs).
    """
    cpus = sorted(int(k[len("jiffies_cpu"):]) for k in b if k.startswith("jiffies_cpu"))
    if not cpus or b.get("seconds", 0) <= 0:
        return {}
    jif = {c: b[f"jiffies_cpu{c}"] for c in cpus}
    one_cpu = sum(jif.values()) / len(cpus)
    if one_cpu <= 0:
        return {}

    def pct_cpu(x):
        return 100.0 * x / one_cpu

    def on(c, key):
        return 100.0 * b.get(f"{key}_cpu{c}", 0.0) / jif[c] if jif.get(c) else None

    r = {"seconds": b["seconds"],
         "other_load": pct_cpu(b.get("other_procs", 0.0)),
         "steal": 100.0 * sum(b.get(f"steal_cpu{c}", 0.0) for c in cpus) / sum(jif.values()),
         "cpu_pressure": 100.0 * b.get("pressure_us", 0.0) / (1e6 * b["seconds"]),
         "loadavg": b.get("loadavg_s", 0.0) / b["seconds"],
         "ours": pct_cpu(b.get("ours", 0.0)),
         "telemetry": pct_cpu(sum(b.get(f"ours_{role}-telemetry", 0.0) for role in roles)),
         "side_threads": pct_cpu(sum(b.get(f"ours_{role}-threads", 0.0) for role in roles)),
         "soak": pct_cpu(b.get("ours_soak", 0.0))}
    for c in cpus:
        r[f"busy_cpu{c}"] = on(c, "busy")
        r[f"steal_cpu{c}"] = on(c, "steal")
        r[f"ours_cpu{c}"] = on(c, "ours")
        r[f"other_stat_cpu{c}"] = 100.0 * (b.get(f"busy_cpu{c}", 0.0) - b.get(f"ours_cpu{c}", 0.0)) / jif[c]
    for role, c in roles.items():
        r[f"{role}_loop"] = pct_cpu(b.get(f"ours_{role}-loop", 0.0))
        r[f"{role}_loop_nvcsw"] = b.get(f"nvcsw_{role}", 0.0) / b["seconds"]
        r[f"{role}_steal_loop_cpu"] = r.get(f"steal_cpu{c}") if c is not None else None
        r[f"{role}_other_stat_loop_cpu"] = r.get(f"other_stat_cpu{c}") if c is not None else None
    return r


def driver(rates: dict, role: str, key: str):
    """The value of driver ``key`` (:data:`DRIVERS`) for side ``role`` in one bin's :func:`load_rates`."""
    if key in ("loop_nvcsw", "steal_loop_cpu", "other_stat_loop_cpu"):
        return rates.get(f"{role}_{key}")
    return rates.get(key)


class MissBins:
    """Counts of ticks, held ticks and late ticks of one side per bin of ``width_s`` scenario seconds."""

    def __init__(self, dt_s: float, width_s: float = 60.0) -> None:
        self.dt_s = dt_s
        self.width_s = width_s
        self.ticks: dict[int, int] = {}
        self.misses: dict[int, int] = {}
        self.held: dict[int, int] = {}
        self.late: dict[int, int] = {}

    def add(self, cols: dict) -> None:
        t = np.asarray(cols["tick"])
        if not len(t):
            return
        held = np.asarray(cols["timing/held"]) == 1.0
        late = (np.asarray(cols["timing/lateness_us"]) > 0.5 * self.dt_s * 1e6) & ~held
        k = np.floor(t * self.dt_s / self.width_s).astype(np.int64)
        for m in np.unique(k):
            sel = k == m
            m = int(m)
            self.ticks[m] = self.ticks.get(m, 0) + int(sel.sum())
            self.held[m] = self.held.get(m, 0) + int(held[sel].sum())
            self.late[m] = self.late.get(m, 0) + int(late[sel].sum())
            self.misses[m] = self.held[m] + self.late[m]

    def ratios(self, n_bins: int) -> list[float]:
        """Miss ratio of bins 0 .. n_bins - 1 that hold ticks (the former interface)."""
        return [self.misses.get(m, 0) / self.ticks[m] for m in range(n_bins) if self.ticks.get(m)]

    def table(self, n_bins: int) -> list[dict | None]:
        """Per bin: ticks, miss / held / late ratios; None for a bin without ticks."""
        out: list[dict | None] = []
        for m in range(n_bins):
            n = self.ticks.get(m, 0)
            out.append(None if not n else {"ticks": n, "miss": self.misses.get(m, 0) / n,
                                           "held": self.held.get(m, 0) / n, "late": self.late.get(m, 0) / n})
        return out


_MissBins = MissBins


def _finite(x) -> float | None:
    return float(x) if x is not None and np.isfinite(x) else None


def correlation(y, x) -> dict:
    """Pearson and Spearman correlation of ``y`` with ``x`` (pairs where both are finite), with p-values."""
    from scipy import stats

    y = np.asarray([np.nan if v is None else v for v in y], dtype=float)
    x = np.asarray([np.nan if v is None else v for v in x], dtype=float)
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    out = {"n": int(len(x)), "pearson_r": None, "pearson_p": None, "spearman_rho": None, "spearman_p": None}
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return out
    pr = stats.pearsonr(x, y)
    sr = stats.spearmanr(x, y)
    out.update(pearson_r=_finite(pr[0]), pearson_p=_finite(pr[1]), spearman_rho=_finite(sr[0]),
               spearman_p=_finite(sr[1]))
    return out


def trend(x, y, level: float = 0.95) -> dict:
    """Least-squares line of ``y`` against ``x`` (``scipy.stats.linregress``): slope, its standard error and
    ``level`` confidence interval (Student t, n - 2 degrees of freedom), p-value (slope 0), n."""
    from scipy import stats

    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    out = {"n": int(len(x)), "slope": None, "intercept": None, "stderr": None, "ci": None, "p": None,
           "residual_sd": None}
    if len(x) < 2 or np.ptp(x) == 0:
        return out
    if len(x) == 2:
        s = (y[1] - y[0]) / (x[1] - x[0])
        out.update(slope=float(s), intercept=float(y[0] - s * x[0]))
        return out
    r = stats.linregress(x, y)
    res = y - (r.intercept + r.slope * x)
    sd = float(np.sqrt(np.sum(res ** 2) / (len(x) - 2)))
    se = sd / float(np.sqrt(np.sum((x - x.mean()) ** 2)))   # linregress's stderr, also when y is constant (nan)
    half = float(stats.t.ppf(0.5 + level / 2, len(x) - 2) * se)
    out.update(slope=float(r.slope), intercept=float(r.intercept), stderr=se,
               ci=[float(r.slope - half), float(r.slope + half)], p=_finite(r.pvalue), residual_sd=sd)
    return out


def adjusted_trend(x, y, covariates: dict, level: float = 0.95) -> dict:
    """Ordinary least squares ``y ~ 1 + x + covariates``: the slope of ``x`` with the covariates held fixed, its
    standard error and confidence interval (t, n - p degrees of freedom), each covariate's coefficient, and how
    much of the variance of ``y`` the covariates explain beyond the line in ``x`` (``r2_added``)."""
    from scipy import stats

    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    names = list(covariates)
    cols = [np.ones_like(x), x] + [np.asarray(covariates[k], dtype=float) for k in names]
    a = np.column_stack(cols)
    n, p = a.shape
    out = {"n": int(n), "covariates": names, "slope": None, "stderr": None, "ci": None, "p": None,
           "coefficients": None, "r2_line": None, "r2_full": None, "r2_added": None, "residual_sd": None}
    ok = np.all(np.isfinite(a), axis=1) & np.isfinite(y)
    a, y, x = a[ok], y[ok], x[ok]
    n = len(y)
    out["n"] = int(n)
    if n - p < 1 or np.linalg.matrix_rank(a) < p:
        return out
    beta, *_ = np.linalg.lstsq(a, y, rcond=None)
    res = y - a @ beta
    s2 = float(res @ res) / (n - p)
    cov = s2 * np.linalg.inv(a.T @ a)
    se = float(np.sqrt(cov[1, 1]))
    half = float(stats.t.ppf(0.5 + level / 2, n - p) * se)
    tss = float(np.sum((y - y.mean()) ** 2))
    line = np.polyfit(x, y, 1)
    rss_line = float(np.sum((y - np.polyval(line, x)) ** 2))
    r2_line = 1 - rss_line / tss if tss > 0 else None
    r2_full = 1 - float(res @ res) / tss if tss > 0 else None
    pval = float(2 * stats.t.sf(abs(beta[1]) / se, n - p)) if se > 0 else None
    out.update(slope=float(beta[1]), stderr=se, ci=[float(beta[1] - half), float(beta[1] + half)], p=pval,
               coefficients={k: float(beta[2 + i]) for i, k in enumerate(names)}, r2_line=r2_line,
               r2_full=r2_full, r2_added=(r2_full - r2_line) if r2_line is not None else None,
               residual_sd=float(np.sqrt(s2)))
    return out


def verdict(tr: dict, goal: float) -> str:
    """``steady``: the whole confidence interval within +-goal; ``trend``: wholly outside; ``not resolved``:
    the interval straddles a bound; ``too short``: no interval."""
    ci = tr.get("ci")
    if not ci:
        return "too short"
    lo, hi = ci
    if -goal <= lo and hi <= goal:
        return "steady"
    if lo > goal or hi < -goal:
        return "trend"
    return "not resolved"


def analyse_misses(miss_bins: list[dict | None], load_bins: list[dict], role: str, first: int = 1,
                   bin_min: float = 1.0) -> dict:
    """One side's misses against time and the load, over bins ``first`` .. end (each ``bin_min`` minutes).

    ``miss_bins``: :meth:`MissBins.table`; ``load_bins``: :func:`load_rates` per bin (same length or shorter).
    Returns the trend (pp/min, :func:`trend`), the trend with other load and steal regressed out
    (:func:`adjusted_trend`), and the correlation of the miss ratio with each driver of :data:`DRIVERS`.
    """
    idx = [k for k in range(first, len(miss_bins)) if miss_bins[k] is not None]
    y = [100.0 * miss_bins[k]["miss"] for k in idx]
    x = [k * bin_min for k in idx]
    rates = [load_bins[k] if k < len(load_bins) else {} for k in idx]
    out = {"bins": idx, "trend": trend(x, y)}
    cov = {"other_load": [driver(r, role, "other_load") for r in rates],
           "steal": [driver(r, role, "steal") for r in rates]}
    cov = {k: [np.nan if v is None else v for v in vs] for k, vs in cov.items()}
    usable = {k: v for k, v in cov.items()
              if len(v) and np.all(np.isfinite(v)) and np.ptp(np.asarray(v, dtype=float)) > 0}
    out["adjusted"] = adjusted_trend(x, y, usable) if usable else None
    out["correlations"] = {k: correlation(y, [driver(r, role, k) for r in rates]) for k in DRIVERS}
    return out


# ---------------------------------------------------------------------------------------------------------------
# the run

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
        bins = {r: MissBins(1e-4, 60.0) for r in procs}
        fine = {r: MissBins(1e-4, sample_s) for r in procs}
        samples: dict[str, list[tuple[float, float]]] = {}
        children: dict[str, int | None] = {r: None for r in procs}
        sampler = ProcSampler(os.getpid(), {r: p.pid for r, p in procs.items()})
        snap, intervals, loop_cpu = None, [], {r: None for r in procs}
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
            running = all(p.poll() is None for p in procs.values())
            if 0 <= t <= duration_s + 0.5 and running:       # CPU time: not the shutdown
                s = sampler.snapshot(t)
                if snap is not None:
                    intervals.append(interval_load(snap, s, tuple(procs)))
                snap = s
                for role, p in procs.items():
                    for th in s["procs"].get(p.pid, {}).get("threads", {}).values():
                        if th["fifo"] and th["allowed"] and len(th["allowed"]) == 1:
                            loop_cpu[role] = th["allowed"][0]
            for role, p in procs.items():
                if children[role] is None:
                    children[role] = telemetry_child(p.pid)
                for name, pid in ((role, p.pid), (f"{role}-telemetry", children[role])):
                    v = rss_mb(pid) if pid is not None else None
                    if v is not None and 0 <= t <= duration_s and p.poll() is None:   # not the shutdown
                        samples.setdefault(name, []).append((t, v))
                cols = tails[role].poll()
                if cols is not None:
                    for b in (bins[role], fine[role]):
                        b.dt_s = float(tails[role].header["dt_s"])
                        b.add(cols)
            if not quiet and now >= next_note:
                next_note += 60.0
                m = int(t // 60) - 1
                last = {r: (b.misses.get(m, 0), b.ticks.get(m, 0)) for r, b in bins.items()}
                rss = {n: round(v[-1][1], 1) for n, v in samples.items() if v}
                lr = load_rates(bin_intervals(intervals, 60.0, m + 1)[m], loop_cpu) if intervals and m >= 0 else {}
                load = (f", other load {lr['other_load']:.0f} % of a CPU, steal {lr['steal']:.2f} %"
                        if lr else "")
                print(f"soak: {t / 60:.0f} min, RSS MB {rss}, misses last minute "
                      + ", ".join(f"{r} {100 * k / n:.2f} %" for r, (k, n) in last.items() if n) + load, flush=True)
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
                fine[role].add(cols)
        result = _summarise(out, duration_s, sample_s, procs, samples, bins, fine, intervals, loop_cpu)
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


def _round(x, nd=4):
    if isinstance(x, float):
        return round(x, nd) if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _round(v, nd) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_round(v, nd) for v in x]
    return x


def _summarise(out: Path, duration_s: float, sample_s: float, procs: dict, samples: dict, bins: dict,
               fine: dict | None = None, intervals: list | None = None, loop_cpu: dict | None = None) -> dict:
    full = int(duration_s // 60)
    intervals = intervals or []
    loop_cpu = loop_cpu or {r: None for r in procs}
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
                        "slope_mb_per_min": slope_per_min(t[after], v[after]),
                        "series_s_mb": [[round(float(ti), 1), round(float(vi), 2)] for ti, vi in zip(t, v)]}
    load_min = [load_rates(b, loop_cpu) for b in bin_intervals(intervals, 60.0, full)]
    n_fine = int(duration_s // sample_s)
    load_fine = [load_rates(b, loop_cpu) for b in bin_intervals(intervals, sample_s, n_fine)]
    first_fine = int(math.ceil(SKIP_S / sample_s))
    misses, sides = {}, {}
    for role, b in bins.items():
        r = b.ratios(full)
        table = b.table(full)
        an = analyse_misses(table, load_min, role, first=int(SKIP_S // 60))
        an_fine = (analyse_misses(fine[role].table(n_fine), load_fine, role, first=first_fine,
                                  bin_min=sample_s / 60.0) if fine else None)
        tr = an["trend"]
        short = len(an["bins"]) < TREND_MIN_POINTS
        misses[role] = {"per_minute": [round(x, 5) for x in r],
                        "per_minute_held": [None if m is None else round(m["held"], 5) for m in table],
                        "per_minute_late": [None if m is None else round(m["late"], 5) for m in table],
                        "second_minute": r[1] if len(r) > 1 else (r[0] if r else None),
                        "last_minute": r[-1] if r else None, "mean": float(np.mean(r)) if r else None,
                        "spread_pp": 100 * float(np.ptp(r)) if r else None,
                        "trend_pp_per_min": tr["slope"],
                        "trend": tr, "trend_verdict": verdict(tr, TREND_GOAL_PP_PER_MIN) if not short else "too short",
                        "trend_adjusted": an["adjusted"],
                        "trend_adjusted_verdict": (verdict(an["adjusted"], TREND_GOAL_PP_PER_MIN)
                                                   if an["adjusted"] and not short else "too short"),
                        "fit_minutes": an["bins"],
                        "correlations_per_minute": an["correlations"],
                        "correlations_per_interval": an_fine["correlations"] if an_fine else None,
                        "per_interval": ([None if m is None else round(m["miss"], 5)
                                          for m in fine[role].table(n_fine)] if fine else None)}
        try:
            s = json.loads((out / role / "summary.json").read_text())
            sides[role] = {k: s.get(k) for k in ("ticks_run", "ticks_logged", "ticks_held", "deadline_miss_ratio",
                                                 "messages_received", "messages_lost", "safe_state_entries")}
        except (OSError, ValueError):
            sides[role] = {"error": "no summary.json"}
        sides[role]["returncode"] = procs[role].returncode
        sides[role]["loop_cpu"] = loop_cpu.get(role)

    def flat_for(names):
        return all(n in memory and memory[n]["slope_mb_per_min"] is not None
                   and abs(memory[n]["slope_mb_per_min"]) <= SLOPE_GOAL_MB_PER_MIN for n in names)

    flat = flat_for(procs)
    flat_children = flat_for([f"{r}-telemetry" for r in procs])
    steady_old = all(m["last_minute"] is not None and m["second_minute"] is not None
                     and m["last_minute"] <= m["second_minute"] + MISS_CREEP_GOAL for m in misses.values())
    if any(m["trend_verdict"] == "too short" for m in misses.values()):
        steady = None          # not judged: fewer than TREND_MIN_POINTS minutes after the first
    else:
        steady = all(abs(m["trend"]["slope"]) <= TREND_GOAL_PP_PER_MIN for m in misses.values())
    complete = all(s.get("ticks_run") is not None and s.get("ticks_run") == s.get("ticks_logged")
                   and s.get("returncode") == 0 for s in sides.values())
    keep_keys = ["other_load", "steal", "cpu_pressure", "loadavg", "ours", "telemetry", "side_threads", "soak"]
    per_minute_load = [_round(lr, 3) for lr in load_min]
    per_interval = [_round({k: v for k, v in lr.items() if k in keep_keys or k.endswith(("_loop_nvcsw", "_loop"))
                            or k.startswith(("steal_cpu", "other_stat_cpu"))}, 3) for lr in load_fine]
    approx = sum(r.get(k, 0) for r in intervals for k in r if k.startswith("ours_approx_cpu"))
    ours_all = sum(r.get("ours", 0) for r in intervals)
    return _round({"name": "soak", "duration_s": duration_s, "sample_s": sample_s, "memory": memory,
                   "misses": misses, "load_per_minute": per_minute_load, "load_per_interval": per_interval,
                   "load_notes": {"drivers": DRIVERS, "clk_tck": CLK_TCK,
                                  "ours_placed_by_last_cpu_fraction": (approx / ours_all) if ours_all else None,
                                  "ours_unplaced_fraction": (sum(r.get("ours_unplaced", 0) for r in intervals)
                                                             / ours_all) if ours_all else None},
                   "sides": sides, "flat_memory": flat, "flat_memory_telemetry": flat_children,
                   "steady_misses": steady, "steady_misses_old_criterion": steady_old,
                   "trend_goal_pp_per_min": TREND_GOAL_PP_PER_MIN, "every_tick_logged": complete,
                   "meets_floor": bool(flat and flat_children and steady is not False and complete),
                   "loadavg_end": list(os.getloadavg())}, 6)


def run(selected=None, steps: int = 0, batch: int = 0, do_profile: bool = False) -> list[dict]:
    return [soak(float(os.environ.get("TELEOP_SOAK_S", DEFAULT_S)), quiet=False)]


def _f(x, p=2, sign=False):
    if x is None:
        return "-"
    return f"{x:+.{p}f}" if sign else f"{x:.{p}f}"


def _ci(tr: dict | None) -> str:
    if not tr or tr.get("slope") is None:
        return "-"
    if not tr.get("ci"):
        return f"{tr['slope']:+.3f} (no CI)"
    return f"{tr['slope']:+.3f} [{tr['ci'][0]:+.3f}, {tr['ci'][1]:+.3f}]"


def format_table(rows: list[dict]) -> str:
    r = rows[0]
    g = r.get("trend_goal_pp_per_min", TREND_GOAL_PP_PER_MIN)
    lines = [f"soak {r['duration_s'] / 60:.1f} min, both sides real time (goals: |RSS slope| <= "
             f"{SLOPE_GOAL_MB_PER_MIN} MB/min after the first minute; |trend of per-minute misses| <= {g} pp/min, "
             f"fitted over the minutes after the first)",
             f"  {'process':18}{'RSS 1st min':>13}{'RSS last min':>14}{'max':>9}{'slope MB/min':>14}"]
    for name, m in r["memory"].items():
        f = (lambda x, p=1: "-" if x is None else f"{x:.{p}f}")
        lines.append(f"  {name:18}{f(m['first_minute_mb']):>13}{f(m['last_minute_mb']):>14}{f(m['max_mb']):>9}"
                     f"{f(m['slope_mb_per_min'], 3):>14}")
    roles = list(r["misses"])
    lpm = r.get("load_per_minute") or []
    cpus = sorted({int(k[len("steal_cpu"):]) for lr in lpm for k in lr if k.startswith("steal_cpu")})
    lines.append("  per minute: misses % (held/late) per side; other load = other processes' CPU, % of one CPU "
                 "(cpuN: /proc/stat busy - ours, tick-sampled); steal %; pressure %; ours % of one CPU; "
                 "loop involuntary switches/s")
    head = f"  {'min':>3}" + "".join(f"{role + ' miss (held/late)':>25}" for role in roles)
    head += f"{'other':>7}" + "".join(f"{'cpu' + str(c):>7}" for c in cpus) + f"{'steal':>7}{'press':>7}"
    head += f"{'telem':>7}{'thrds':>7}{'loops':>7}" + "".join(f"{role[:1] + ' inv/s':>9}" for role in roles)
    head += f"{'load1':>7}"
    lines.append(head)
    for k in range(int(r["duration_s"] // 60)):
        row = f"  {k:>3}"
        for role in roles:
            m = r["misses"][role]
            held, late = m["per_minute_held"], m["per_minute_late"]
            if k < len(held) and held[k] is not None:
                row += f"{100 * (held[k] + late[k]):>9.2f} ({100 * held[k]:.2f}/{100 * late[k]:.2f})".rjust(25)
            else:
                row += f"{'-':>25}"
        lr = lpm[k] if k < len(lpm) else {}
        row += f"{_f(lr.get('other_load'), 0):>7}" + "".join(f"{_f(lr.get(f'other_stat_cpu{c}'), 0):>7}"
                                                            for c in cpus)
        row += f"{_f(lr.get('steal')):>7}{_f(lr.get('cpu_pressure'), 1):>7}"
        loops = sum(lr.get(f"{role}_loop") or 0 for role in roles) if lr else None
        row += f"{_f(lr.get('telemetry'), 0):>7}{_f(lr.get('side_threads'), 0):>7}{_f(loops, 0):>7}"
        row += "".join(f"{_f(lr.get(f'{role}_loop_nvcsw'), 1):>9}" for role in roles)
        row += f"{_f(lr.get('loadavg')):>7}"
        lines.append(row)
    for role in roles:
        m = r["misses"][role]
        adj = m.get("trend_adjusted") or {}
        fm = m["fit_minutes"]
        span = f"{fm[0]}-{fm[-1]}" if fm else "-"
        lines.append(f"  {role}: mean {_f(100 * m['mean'] if m['mean'] is not None else None)} %, spread "
                     f"{_f(m['spread_pp'])} pp; trend {_ci(m['trend'])} pp/min (95 % CI, minutes {span}"
                     f"): {m['trend_verdict']}; with {' + '.join(adj.get('covariates') or []) or '-'} regressed out "
                     f"{_ci(adj)}: {m['trend_adjusted_verdict']} (they explain "
                     f"{_f(100 * adj['r2_added'] if adj.get('r2_added') is not None else None, 0)} % of the variance"
                     f" beyond the line)")
        for level, key in (("minute", "correlations_per_minute"), ("interval", "correlations_per_interval")):
            cs = m.get(key) or {}
            parts = []
            for name, c in cs.items():
                if c.get("pearson_r") is None:
                    continue
                parts.append(f"{name} r {c['pearson_r']:+.2f} (p {c['pearson_p']:.2g}) rho {c['spearman_rho']:+.2f}")
            n = max((c.get("n", 0) for c in cs.values()), default=0)
            lines.append(f"    misses vs load per {level} (n {n}): " + ("; ".join(parts) if parts else "-"))
    for role, s in r["sides"].items():
        lines.append(f"  {role}: exit {s.get('returncode')}, loop CPU {s.get('loop_cpu')}, ticks run "
                     f"{s.get('ticks_run')}, logged {s.get('ticks_logged')}, held {s.get('ticks_held')}, clock miss "
                     f"ratio {100 * (s.get('deadline_miss_ratio') or 0):.2f} %")
    notes = r.get("load_notes") or {}
    if notes.get("ours_placed_by_last_cpu_fraction") is not None:
        lines.append(f"  our CPU time placed on a CPU by its last CPU (not pinned): "
                     f"{100 * notes['ours_placed_by_last_cpu_fraction']:.0f} %; in exited threads (no CPU): "
                     f"{100 * notes['ours_unplaced_fraction']:.1f} %")
    steady = r["steady_misses"]
    lines.append(f"  flat memory: sides {r['flat_memory']}, telemetry children {r['flat_memory_telemetry']}; steady "
                 f"misses (|trend| <= {g} pp/min) "
                 f"{'not judged (too few minutes)' if steady is None else steady}; former criterion (last minute "
                 f"<= second + {100 * MISS_CREEP_GOAL:.0f} pp) {r['steady_misses_old_criterion']}; every tick logged "
                 f"{r['every_tick_logged']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.soak", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration-s", type=float, default=float(os.environ.get("TELEOP_SOAK_S", DEFAULT_S)),
                    help="run time of both sides in s (default 600, or TELEOP_SOAK_S; at least 120)")
    ap.add_argument("--sample-s", type=float, default=5.0,
                    help="RSS, CPU and log sampling interval in s (default 5)")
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
