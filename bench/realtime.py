"""Real time, side by side in one run: a bare 10 kHz loop's misses, Zenoh's own round trip between two
processes, and the project's two processes (30 s demo scenario) with their misses and one-way age.

How it is measured: ``common.runtime.clock.bare_loop_misses(10 s, 1e-4, realtime=True)`` in this process;
``python -m link.zenoh_probe --count 10000 --rate-hz 10000 --json`` (two processes on loopback, round trip on
a shared monotonic clock); ``teleop.demo.run_demo(duration_s=30, rerun="off")`` on an unimpaired link (the demo
scenario with its delay and loss set to 0) and the two summaries (the
clock's miss fraction = late + skipped deadlines over ticks; one-way age = receive time - send time on the
shared clock). Goals on 2 vCPUs: misses <= 1 % per process, >= 99.9 % delivered, one-way age p50 <= 1.5x Zenoh's.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

METHOD = ("bare_loop_misses 10 s FIFO; link.zenoh_probe 10k frames at 10 kHz; teleop demo 30 s, rerun off; "
          "all in one bench run")


def names() -> list[str]:
    return ["realtime"]


def run(selected=None, steps: int = 0, batch: int = 0, do_profile: bool = False) -> list[dict]:
    from common.runtime.clock import bare_loop_misses
    from teleop.demo import run_demo

    bare = bare_loop_misses(10.0, 1e-4, realtime=True)
    p = subprocess.run([sys.executable, "-m", "link.zenoh_probe", "--count", "10000", "--rate-hz", "10000",
                        "--json"], capture_output=True, text=True, timeout=300)
    try:
        probe = json.loads(p.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        probe = {"error": p.stderr[-500:]}
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "demo"
        unimpaired = ["to_slave.delay_ms=0", "to_slave.loss_prob=0", "to_master.delay_ms=0", "to_master.loss_prob=0"]
        rc = run_demo(out=out, overrides=unimpaired, duration_s=30.0, rerun="off", quiet=True, timeout_s=120)
        sides = {}
        for role in ("master", "slave"):
            try:
                s = json.loads((out / role / "summary.json").read_text())
            except (OSError, ValueError):
                continue
            peer_sent = None
            try:
                other = json.loads((out / ("slave" if role == "master" else "master") / "summary.json").read_text())
                peer_sent = other["messages_sent"]
            except (OSError, ValueError, KeyError):
                pass
            sides[role] = {"miss_fraction": s.get("deadline_miss_ratio"), "received": s.get("messages_received"),
                           "peer_sent": peer_sent, "one_way_age_ms": s.get("one_way_age_ms"),
                           "lost": s.get("messages_lost")}
    return [{"name": "realtime", "bare_loop": {k: bare.get(k) for k in ("miss_fraction", "lateness_p50_us",
                                                                         "lateness_p99_us", "lateness_max_us",
                                                                         "policy")},
             "zenoh_probe": probe, "demo_rc": rc, "sides": sides}]


def format_table(rows: list[dict]) -> str:
    r = rows[0]
    b = r["bare_loop"]
    lines = ["real time (2 vCPU), one run:",
             f"  bare 10 kHz loop: misses {100 * (b['miss_fraction'] or 0):.2f} %, lateness p50/p99/max "
             f"{b['lateness_p50_us']}/{b['lateness_p99_us']}/{b['lateness_max_us']} us ({b.get('policy')})",
             f"  zenoh probe: {json.dumps(r['zenoh_probe'])[:300]}"]
    for role, s in r["sides"].items():
        dl = (s["received"] / s["peer_sent"] * 100) if s.get("peer_sent") else float("nan")
        age = s.get("one_way_age_ms") or {}
        lines.append(f"  {role}: misses {100 * (s['miss_fraction'] or 0):.2f} % (goal <= 1 %), received "
                     f"{dl:.2f} % of the peer's messages (goal >= 99.9 %, unimpaired link), one-way age p50 "
                     f"{age.get('p50')} ms, p99 {age.get('p99')} ms")
    return "\n".join(lines)
