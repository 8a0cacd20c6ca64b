"""Real time, side by side in one run: a bare 10 kHz loop's misses, Zenoh's own round trip between two
processes, and the project's two side processes (master and slave over Zenoh on loopback) with their deadline
misses, delivery and one-way age; plus the machine they ran on.

How it is measured, in this order, in one bench run:

1. **bare loop**: :func:`common.runtime.clock.bare_loop_misses` (SCHED_FIFO, timer slack 1 ns, dma latency 0):
   a loop that only sleeps to absolute 100 us deadlines, for ``min(10 s, duration)``: the floor the machine
   itself sets.
2. **zenoh raw**: ``python -m link.zenoh_probe --count 10000 --rate-hz 10000 --json``: two processes on
   loopback, Zenoh's Python binding timing frames in its subscriber callbacks (no control loop in the way);
   one way = the mean of the two directions' p50 on the shared CLOCK_MONOTONIC.
3. **project**: :func:`teleop.demo.run_demo` for ``duration`` s (default 30), ``--rerun off``, the demo scenario
   on an unimpaired link (delay and loss set to 0) at its exchange rate (``node.exchange_every``: 4, i.e. each
   side publishes every 4th tick; ``--exchange-every`` adds other rates), and the two ``summary.json``.
   Deadline misses are the clock's ``miss_fraction`` (:mod:`common.runtime.clock`: deadlines whose iteration
   started more than half a period late, plus deadlines no iteration served, over all deadlines). Delivery is
   the messages a side accepted over those its peer sent. One-way age is the receiving loop's read time minus
   the sender's send time (one host: one clock); it includes the wait for the receiving loop's next tick.

Goals (issue 4, these 2-vCPU machines): misses <= 1 % per process (aim 0.5 %), >= 99.9 % delivered, one-way
age p50 <= 1.5x Zenoh's raw one way from the same run. A row's ``meets_floor`` is False when a goal is missed
(``make bench`` then lists it). The machine is usually shared: its load average is printed with the figures.

``make bench`` runs it with the default duration (or ``BENCH_REALTIME_S`` seconds); alone:
``python -m bench.realtime --duration 10 [--exchange-every 1] [--receive callback]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_DURATION_S = 30.0
DURATION_ENV = "BENCH_REALTIME_S"
GOAL_MISS = 0.01
AIM_MISS = 0.005
GOAL_DELIVERED = 0.999
GOAL_AGE_RATIO = 1.5
UNIMPAIRED = ("to_slave.delay_ms=0", "to_slave.loss_prob=0", "to_master.delay_ms=0", "to_master.loss_prob=0")

METHOD = ("bare_loop_misses (FIFO) min(10 s, duration); link.zenoh_probe 10k frames at 10 kHz; teleop demo "
          "(both side processes, rerun off, unimpaired link) for the duration (30 s); all in one bench run")


def names() -> list[str]:
    return ["realtime"]


def _read(path: Path) -> str:
    try:
        return path.read_text().strip()
    except OSError:
        return ""


def machine() -> dict:
    """What the figures depend on: CPUs, kernel, virtualisation, real-time budget, load, versions."""
    cpuinfo = _read(Path("/proc/cpuinfo"))
    model = next((ln.split(":", 1)[1].strip() for ln in cpuinfo.splitlines() if ln.startswith("model name")), "")
    flags = next((ln for ln in cpuinfo.splitlines() if ln.startswith("flags")), "")
    try:
        from importlib.metadata import version
        zenoh_version = version("eclipse-zenoh")
    except Exception:
        zenoh_version = None
    return {
        "cpu_model": model or platform.processor(), "cpu_count": os.cpu_count(),
        "cpus_usable": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "virtualised": " hypervisor" in flags, "kernel": platform.release(), "python": platform.python_version(),
        "sched_rt_runtime_us": _read(Path("/proc/sys/kernel/sched_rt_runtime_us")),
        "sched_rt_period_us": _read(Path("/proc/sys/kernel/sched_rt_period_us")),
        "cpuidle_driver": _read(Path("/sys/devices/system/cpu/cpuidle/current_driver")),
        "eclipse_zenoh": zenoh_version, "loadavg": list(os.getloadavg()),
    }


def _probe(timeout_s: float = 120.0) -> dict:
    p = subprocess.run([sys.executable, "-m", "link.zenoh_probe", "--count", "10000", "--rate-hz", "10000",
                        "--json"], capture_output=True, text=True, timeout=timeout_s)
    try:
        probe = json.loads(p.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {"error": (p.stderr or p.stdout)[-500:]}
    probe["oneway_p50_us"] = 0.5 * (probe["oneway_fwd_p50_us"] + probe["oneway_back_p50_us"])
    return probe


def _project(duration_s: float, exchange_every: int | None, receive: str | None) -> dict:
    from teleop.demo import run_demo

    overrides = list(UNIMPAIRED)
    if exchange_every is not None:
        overrides.append(f"node.exchange_every={exchange_every}")
    old = os.environ.get("TELEOP_ZENOH_RECEIVE")
    if receive is not None:
        os.environ["TELEOP_ZENOH_RECEIVE"] = receive
    try:
        with tempfile.TemporaryDirectory() as d:
            out = Path(d) / "demo"
            rc = run_demo(out=out, overrides=overrides, duration_s=duration_s, rerun="off", quiet=True,
                          timeout_s=duration_s + 60.0)
            summaries = {}
            for role in ("master", "slave"):
                try:
                    summaries[role] = json.loads((out / role / "summary.json").read_text())
                except (OSError, ValueError):
                    pass
    finally:
        if receive is not None:
            if old is None:
                os.environ.pop("TELEOP_ZENOH_RECEIVE", None)
            else:
                os.environ["TELEOP_ZENOH_RECEIVE"] = old
    sides = {}
    for role, s in summaries.items():
        peer = summaries.get("slave" if role == "master" else "master", {})
        clock = s.get("clock") or {}
        age = s.get("one_way_age_ms") or {}
        sent = peer.get("messages_sent")
        got = s.get("messages_received")
        transport = s.get("transport") or {}
        sides[role] = {
            "miss_fraction": s.get("deadline_miss_ratio"), "ticks": clock.get("ticks"),
            "late": clock.get("late"), "skipped": clock.get("skipped"), "overruns": clock.get("overruns"),
            "lateness_p50_us": clock.get("lateness_p50_us"), "lateness_p99_us": clock.get("lateness_p99_us"),
            "busy_p50_us": clock.get("busy_p50_us"), "busy_p99_us": clock.get("busy_p99_us"),
            "received": got, "peer_sent": sent,
            "delivered": (got / sent) if (sent and got is not None) else None,
            "age_p50_us": None if age.get("p50") is None else 1e3 * age["p50"],
            "age_p99_us": None if age.get("p99") is None else 1e3 * age["p99"],
            "lost": s.get("messages_lost"), "receive": transport.get("receive"),
        }
    if exchange_every is None:
        exchange_every = _scenario_exchange_every()
    return {"rc": rc, "exchange_every": exchange_every, "receive": receive or os.environ.get(
        "TELEOP_ZENOH_RECEIVE", "channel"), "duration_s": duration_s, "sides": sides}


def _scenario_exchange_every() -> int | None:
    """The demo scenario's ``node.exchange_every`` (what a run without the override uses)."""
    try:
        from common.config import load_toml
        from teleop.demo import default_scenario_path
        return int(load_toml(default_scenario_path()).get("node", {}).get("exchange_every", 1))
    except Exception:
        return None


def _verdict(project: dict, raw_oneway_us: float | None) -> list[str]:
    missed = []
    for role in ("master", "slave"):
        s = project["sides"].get(role)
        if s is None:
            missed.append(f"{role}: no summary")
            continue
        if s["miss_fraction"] is None or s["miss_fraction"] > GOAL_MISS:
            missed.append(f"{role} misses")
        if s["delivered"] is None or s["delivered"] < GOAL_DELIVERED:
            missed.append(f"{role} delivery")
        if raw_oneway_us and (s["age_p50_us"] is None or s["age_p50_us"] > GOAL_AGE_RATIO * raw_oneway_us):
            missed.append(f"{role} one-way age")
    return missed


def run(selected=None, steps: int = 0, batch: int = 0, do_profile: bool = False, *,
        duration_s: float | None = None, exchange_every=(None,), receive=(None,)) -> list[dict]:
    from common.runtime.clock import bare_loop_misses

    if duration_s is None:
        duration_s = float(os.environ.get(DURATION_ENV, DEFAULT_DURATION_S))
    if not duration_s > 0:
        raise SystemExit(f"bench.realtime: duration must be > 0 s, got {duration_s!r}")
    t0 = time.monotonic()
    mach = machine()
    bare = bare_loop_misses(min(10.0, duration_s), 1e-4, realtime=True)
    probe = _probe()
    projects = [_project(duration_s, e, r) for r in receive for e in exchange_every]
    raw = probe.get("oneway_p50_us")
    missed = []
    for p in projects:
        p["goals_missed"] = _verdict(p, raw)
    if projects:     # the goals apply to the first run: the scenario's exchange rate, default receive mode
        missed = list(projects[0]["goals_missed"])
    mach["loadavg_end"] = list(os.getloadavg())
    return [{"name": "realtime", "machine": mach, "wall_s": time.monotonic() - t0,
             "bare_loop": {k: bare.get(k) for k in ("miss_fraction", "lateness_p50_us", "lateness_p99_us",
                                                     "lateness_max_us", "policy", "duration_s", "warnings")},
             "zenoh_probe": probe, "projects": projects, "goals_missed": missed, "meets_floor": not missed}]


def _f(v, fmt: str = "{:.0f}", none: str = "-") -> str:
    return none if v is None else fmt.format(v)


def format_table(rows: list[dict]) -> str:
    r = rows[0]
    m, b, z = r["machine"], r["bare_loop"], r["zenoh_probe"]
    raw = z.get("oneway_p50_us")
    pct = lambda v, d=2: _f(None if v is None else 100 * v, "{:.%df} %%" % d)  # noqa: E731
    cols = [("bare loop", None), ("zenoh raw", None)]
    for p in r["projects"]:
        tag = f"every {p['exchange_every'] or '?'}" + ("" if p["receive"] == "channel" else f", {p['receive']}")
        for role in ("master", "slave"):
            cols.append((f"{role} ({tag})", p["sides"].get(role, {})))
    w = max(12, max(len(c[0]) for c in cols) + 2)
    head = f"{'':24}" + "".join(f"{c[0]:>{w}}" for c in cols) + "   goal"
    lines = [
        f"machine: {m['cpu_model']}, {m['cpu_count']} CPUs ({'virtual' if m['virtualised'] else 'bare metal'}), "
        f"Linux {m['kernel']}, Python {m['python']}, eclipse-zenoh {m['eclipse_zenoh']}, RT budget "
        f"{m['sched_rt_runtime_us']}/{m['sched_rt_period_us']} us, load average "
        f"{m['loadavg'][0]:.2f} -> {m['loadavg_end'][0]:.2f} (shared machines inflate misses and tails)",
        head]

    def row(label, bare_v, zen_v, side_fn, goal=""):
        cells = [bare_v, zen_v] + [side_fn(s) for _, s in cols[2:]]
        lines.append(f"{label:24}" + "".join(f"{c:>{w}}" for c in cells) + (f"   {goal}" if goal else ""))

    row("deadline misses", pct(b.get("miss_fraction")), "-", lambda s: pct(s.get("miss_fraction")),
        f"<= {100 * GOAL_MISS:g} % (aim {100 * AIM_MISS:g} %)")
    row("lateness p50/p99 us", f"{_f(b.get('lateness_p50_us'))}/{_f(b.get('lateness_p99_us'))}", "-",
        lambda s: f"{_f(s.get('lateness_p50_us'))}/{_f(s.get('lateness_p99_us'))}")
    row("loop body p50/p99 us", "-", "-", lambda s: f"{_f(s.get('busy_p50_us'))}/{_f(s.get('busy_p99_us'))}")
    row("one-way p50/p99 us", "-", f"{_f(raw)}/{_f(z.get('oneway_fwd_p99_us'))}",
        lambda s: f"{_f(s.get('age_p50_us'))}/{_f(s.get('age_p99_us'))}",
        f"p50 <= {GOAL_AGE_RATIO:g}x raw = {_f(None if raw is None else GOAL_AGE_RATIO * raw)} us")
    row("  age / raw one way", "-", "1.0", lambda s: _f(None if not (raw and s.get("age_p50_us")) else
                                                        s["age_p50_us"] / raw, "{:.1f}x"))
    row("round trip p50/p99 us", "-", f"{_f(z.get('rtt_p50_us'))}/{_f(z.get('rtt_p99_us'))}", lambda s: "-")
    row("delivered", "-", pct(None if not z.get("count") else z.get("rtt_received", 0) / z["count"]),
        lambda s: pct(s.get("delivered")), f">= {100 * GOAL_DELIVERED:g} %")
    lines.append(f"zenoh CPU per publish {_f(z.get('cpu_per_publish_us'), '{:.1f}')} us, per received frame "
                 f"{_f(z.get('cpu_per_receive_us'), '{:.1f}')} us; project run "
                 f"{r['projects'][0]['duration_s']:g} s per column pair, bare loop {_f(b.get('duration_s'), '{:g}')}"
                 f" s; receive mode: {', '.join(sorted({p['receive'] for p in r['projects']}))}")
    if z.get("error"):
        lines.append(f"zenoh probe failed: {z['error']}")
    for p in r["projects"]:
        if p["rc"] != 0:
            lines.append(f"project run (every {p['exchange_every'] or '?'}) exited {p['rc']}")
    lines.append("goals: " + ("all met" if not r["goals_missed"] else "missed: " + ", ".join(r["goals_missed"])))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.realtime", description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=None,
                    help=f"seconds of the two-process run (default ${DURATION_ENV} or {DEFAULT_DURATION_S:g})")
    ap.add_argument("--exchange-every", type=int, action="append", default=None, metavar="N",
                    help="also run with node.exchange_every=N (repeatable; default: the scenario's, 4)")
    ap.add_argument("--receive", action="append", choices=("channel", "callback"), default=None,
                    help="Zenoh receive mode of the side processes (repeatable, for A/B; default channel)")
    ap.add_argument("--json", metavar="FILE", help="also write the row as JSON")
    a = ap.parse_args(argv)
    if a.duration is not None and not a.duration > 0:
        ap.error("--duration must be > 0 s")
    rows = run(duration_s=a.duration, exchange_every=[None] + (a.exchange_every or []),
               receive=a.receive or [None])
    print(format_table(rows))
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    sys.exit(main())
