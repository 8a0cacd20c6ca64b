"""Deadline misses of a live slave fed garbage on its input key: the rise against clean runs (goal <= 0.5 pp).

How it is measured: the demo scenario's slave and master as real processes on loopback (``python -m slave`` /
``python -m master``, Rerun off, real-time setup as in the demo), 7 s per run; in a *garbage* run
``tests/link/garbage.py`` publishes on the slave's input key at 1 kHz from 1 s to 6 s (random bytes,
truncated, wrong schema, NaN, out of range, wrong type, oversized, another sender, replays of the previous
clean run's master frames); in a *decoy* run the same publisher sends the same frames to a key nobody
subscribes to, which separates the publisher's own CPU use (a third busy process on two cores) from the
slave's cost of receiving and rejecting. Clean, decoy and garbage runs alternate (:data:`ROUNDS` rounds), so
slow drifts of the machine's load hit all alike. Per run: the slave's ``deadline_miss_ratio`` (late + skipped
deadlines over ticks, whole run) and its rejected frames by reason. The figures are the mean over garbage runs
minus the mean over clean runs (``rise_pp``, the goal's figure: ``meets_floor`` is ``rise_pp <= 0.5``) and minus
the mean over decoy runs (``rise_vs_decoy_pp``: what handling the garbage costs the slave itself). The spread of
the clean runs is given for scale: on a shared 2-vCPU machine it is often as large as the effect.
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GARBAGE = ROOT / "tests" / "link" / "garbage.py"

METHOD = ("demo scenario, slave + master processes, 7 s per run, clean, decoy and garbage runs alternating; "
          "garbage: tests/link/garbage.py at 1 kHz on the slave's input key from 1 s to 6 s; "
          "slave deadline_miss_ratio")

ROUNDS = 3
DURATION_S = 7.0
G_FROM_S, G_LEN_S, RATE_HZ = 1.0, 5.0, 1000.0
GOAL_PP = 0.5


def names() -> list[str]:
    return ["garbage"]


def _run(base: Path, mode: str, old_epoch: int | None) -> dict:
    sys.path.insert(0, str(ROOT / "tests" / "link"))
    import proc_helpers as ph

    procs = ph.Procs(ph.child_env(base))
    try:
        session = "b" + uuid.uuid4().hex[:10]
        ep = f"tcp/127.0.0.1:{ph.free_port()}"
        start_at = time.monotonic() + 3.5
        s = procs.start_side("slave", base / "slave", session, listen=ep, start_at=start_at, duration_s=DURATION_S)
        time.sleep(0.3)
        m = procs.start_side("master", base / "master", session, connect=ep, start_at=start_at,
                             duration_s=DURATION_S)
        g = None
        if mode != "clean":
            key = f"teleop/{session}/master/state" if mode == "garbage" else f"teleop/{session}/decoy"
            args = [sys.executable, str(GARBAGE), "--connect", ep, "--key", key,
                    "--rate-hz", repr(RATE_HZ), "--duration-s", repr(G_LEN_S),
                    "--start-at", repr(start_at + G_FROM_S)]
            if old_epoch is not None:
                args += ["--old-epoch", str(old_epoch)]
            g = procs.start(args, log=base / "garbage.log")
        rc_s = ph.Procs.wait(s, DURATION_S + 60)
        rc_m = ph.Procs.wait(m, 30)
        sent = None
        if g is not None:
            ph.Procs.wait(g, 30)
            try:
                sent = json.loads((base / "garbage.log").read_text().strip().splitlines()[-1])
            except (OSError, ValueError, IndexError):
                sent = None
        if rc_s != 0 or rc_m != 0:
            return {"error": f"exit codes slave {rc_s}, master {rc_m}: {ph.log_text(base / 'slave')[-300:]}"}
        ss, ms = ph.read_summary(base / "slave"), ph.read_summary(base / "master")
        return {"miss": ss["deadline_miss_ratio"], "master_miss": ms["deadline_miss_ratio"],
                "rejected": ss["messages_rejected"], "rejected_by_reason": ss["rejected_by_reason"],
                "receiver": ss["receiver"], "received": ss["messages_received"],
                "garbage_sent": sent["total"] if sent else None, "master_epoch": ms["epoch"]}
    finally:
        procs.cleanup()


def run(selected=None, steps: int = 0, batch: int = 0, do_profile: bool = False) -> list[dict]:
    runs: dict[str, list[dict]] = {"clean": [], "decoy": [], "garbage": []}
    old_epoch = None
    with tempfile.TemporaryDirectory() as d:
        for i in range(ROUNDS):
            for mode in runs:
                r = _run(Path(d) / f"{i}-{mode}", mode, old_epoch)
                if "error" in r:
                    return [{"name": "garbage", "error": r["error"], "meets_floor": False}]
                runs[mode].append(r)
                if mode == "clean":
                    old_epoch = r["master_epoch"]
    clean, dirty = runs["clean"], runs["garbage"]
    mc = [100 * r["miss"] for r in clean]
    md = [100 * r["miss"] for r in runs["decoy"]]
    mg = [100 * r["miss"] for r in dirty]
    rise = statistics.mean(mg) - statistics.mean(mc)
    return [{"name": "garbage", "rounds": ROUNDS, "miss_clean_pct": mc, "miss_decoy_pct": md,
             "miss_garbage_pct": mg, "mean_clean_pct": statistics.mean(mc), "mean_decoy_pct": statistics.mean(md),
             "mean_garbage_pct": statistics.mean(mg), "clean_spread_pp": max(mc) - min(mc), "rise_pp": rise,
             "rise_vs_decoy_pp": statistics.mean(mg) - statistics.mean(md), "goal_pp": GOAL_PP,
             "meets_floor": rise <= GOAL_PP,
             "garbage_sent": [r["garbage_sent"] for r in dirty],
             "rejected": [r["rejected"] for r in dirty],
             "wrong_sender": [r["receiver"].get("wrong_sender") for r in dirty],
             "stale_epoch": [r["receiver"].get("stale_epoch") for r in dirty],
             "epoch_changes": [r["receiver"].get("epoch_changes") for r in dirty],
             "received_clean": [r["received"] for r in clean], "received_garbage": [r["received"] for r in dirty],
             "rejected_by_reason_last": dirty[-1]["rejected_by_reason"]}]


def format_table(rows: list[dict]) -> str:
    r = rows[0]
    if "error" in r:
        return f"garbage: FAILED to run: {r['error']}"
    f = ", ".join
    return "\n".join([
        f"slave deadline-miss %, clean runs:   {f(f'{x:.2f}' for x in r['miss_clean_pct'])} "
        f"(mean {r['mean_clean_pct']:.2f}, spread {r['clean_spread_pp']:.2f} pp)",
        f"slave deadline-miss %, decoy runs:   {f(f'{x:.2f}' for x in r['miss_decoy_pct'])} "
        f"(mean {r['mean_decoy_pct']:.2f}; the publisher's own CPU use)",
        f"slave deadline-miss %, garbage runs: {f(f'{x:.2f}' for x in r['miss_garbage_pct'])} "
        f"(mean {r['mean_garbage_pct']:.2f})",
        f"rise: {r['rise_pp']:+.2f} pp vs clean (goal <= {r['goal_pp']} pp: "
        f"{'met' if r['meets_floor'] else 'MISSED'}), {r['rise_vs_decoy_pp']:+.2f} pp vs decoy",
        f"garbage frames sent {r['garbage_sent']}, rejected by the slave {r['rejected']} (decoder) + wrong_sender "
        f"{r['wrong_sender']} + stale_epoch {r['stale_epoch']}; epoch changes {r['epoch_changes']}",
        f"messages received from the master: clean {r['received_clean']}, garbage {r['received_garbage']}",
    ])
