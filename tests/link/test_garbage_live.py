"""A live slave fed garbage on its input key at 1 kHz for 5 s, alongside the real master, keeps controlling.

Two runs of the demo scenario's master and slave as real processes (7.5 s each, the operator pushing the slave
into the wall): one clean, one with ``tests/link/garbage.py`` publishing on the slave's input key
(``teleop/<session>/master/state``) every millisecond for 5 s: random bytes, truncated frames, wrong schema
version, NaN, out-of-range and wrong-type frames, oversized frames, valid frames from another sender, and
the real master's frames of the clean run replayed (valid, but of an earlier session: stale). Asserted: every
kind is rejected and counted by reason (``summary.json``: ``rejected_by_reason`` for the decoder, ``receiver``
for sender and sequence), no garbage is accepted (no session change; the slave's peer position stays the
master's), the slave stays engaged and tracks as in the clean run, and its deadline-miss ratio rises by less
than a generous bound (the precise comparison with the goal, <= 0.5 percentage points, is
``python -m bench --only garbage``).
"""

from __future__ import annotations

import json
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import proc_helpers as ph  # noqa: E402

pytestmark = pytest.mark.slow

DT = 1e-4
STARTUP_S = 3.5
DURATION_S = 7.5
G_FROM_S, G_LEN_S, G_RATE_HZ = 1.5, 5.0, 1000.0
GARBAGE = HERE / "garbage.py"


@pytest.fixture
def procs(tmp_path):
    p = ph.Procs(ph.child_env(tmp_path))
    yield p
    p.cleanup()


def run_pair(procs, base: Path, *, garbage: bool, duration_s: float = DURATION_S, g_from_s: float = G_FROM_S,
             g_len_s: float = G_LEN_S, rate_hz: float = G_RATE_HZ, old_epoch: int | None = None) -> dict:
    """Run master + slave (and the garbage publisher if asked); return both summaries, the slave's records and
    what the publisher sent."""
    session = "g" + uuid.uuid4().hex[:10]
    ep = f"tcp/127.0.0.1:{ph.free_port()}"
    start_at = time.monotonic() + STARTUP_S
    s = procs.start_side("slave", base / "slave", session, listen=ep, start_at=start_at, duration_s=duration_s)
    time.sleep(0.3)
    m = procs.start_side("master", base / "master", session, connect=ep, start_at=start_at, duration_s=duration_s)
    g = None
    if garbage:
        (base / "garbage").mkdir(parents=True, exist_ok=True)
        g = procs.start([sys.executable, str(GARBAGE), "--connect", ep, "--key", f"teleop/{session}/master/state",
                         "--rate-hz", repr(rate_hz), "--duration-s", repr(g_len_s),
                         "--start-at", repr(start_at + g_from_s)]
                        + (["--old-epoch", str(old_epoch)] if old_epoch is not None else []),
                        log=base / "garbage" / "process.log")
    for p, name, t in ((s, "slave", duration_s + STARTUP_S + 40), (m, "master", 20)):
        rc = ph.Procs.wait(p, t)
        assert rc == 0, f"{name} exited {rc}:\n{ph.log_text(base / name)}"
    out = {"slave": ph.read_summary(base / "slave"), "master": ph.read_summary(base / "master"),
           "records": ph.read_records(base / "slave"), "sent": None}
    if g is not None:
        assert ph.Procs.wait(g, 20) == 0, ph.log_text(base / "garbage")
        out["sent"] = json.loads(ph.log_text(base / "garbage").strip().splitlines()[-1])
    return out


def window_figures(r: dict, g_from_s: float = G_FROM_S, g_len_s: float = G_LEN_S) -> dict:
    """Slave figures over the garbage window (from 0.2 s after it starts to its end)."""
    w = (r["tick"] >= int((g_from_s + 0.2) / DT)) & (r["tick"] < int((g_from_s + g_len_s) / DT))
    x, peer = r["position/true"][w], r["position/peer"][w]
    return {"ticks": int(w.sum()), "safe_fraction": float(np.mean(r["link/safe"][w])),
            "age_p90_ms": float(np.percentile(r["link/age_ms"][w], 90)),
            "rms_tracking_error_rad": float(np.sqrt(np.mean((x - peer) ** 2))),
            "peer_max_abs_rad": float(np.max(np.abs(peer)))}


def test_garbage_on_the_slaves_input_key_is_rejected_and_the_slave_keeps_controlling(procs, tmp_path,
                                                                                      record_property):
    clean = run_pair(procs, tmp_path / "clean", garbage=False)
    dirty = run_pair(procs, tmp_path / "garbage", garbage=True, old_epoch=clean["master"]["epoch"])
    sent, ss, cs = dirty["sent"], dirty["slave"], clean["slave"]
    by_reason, rx = ss["rejected_by_reason"], ss["receiver"]
    fc, fg = window_figures(clean["records"]), window_figures(dirty["records"])
    miss_rise_pp = 100 * (ss["deadline_miss_ratio"] - cs["deadline_miss_ratio"])
    figures = {"garbage_sent": sent["total"], "garbage_rate_hz": round(sent["total"] / G_LEN_S),
               "sent_by_kind": json.dumps(sent["sent"], sort_keys=True),
               "rejected_by_reason": json.dumps(by_reason, sort_keys=True),
               "receiver": json.dumps({k: rx[k] for k in ("wrong_sender", "stale", "duplicate", "stale_epoch",
                                                          "epoch_changes")}),
               "miss_clean": round(cs["deadline_miss_ratio"], 4),
               "miss_garbage": round(ss["deadline_miss_ratio"], 4),
               "miss_rise_pp": round(miss_rise_pp, 2),
               "rms_err_clean_mrad": round(1e3 * fc["rms_tracking_error_rad"], 3),
               "rms_err_garbage_mrad": round(1e3 * fg["rms_tracking_error_rad"], 3),
               "safe_fraction_garbage": round(fg["safe_fraction"], 4)}
    for k, v in figures.items():
        record_property(k, v)
    print("measured: " + ", ".join(f"{k}={v}" for k, v in figures.items()))

    # the publisher saw the slave's subscriber and sent for 5 s, asking for 1 kHz. Its BLOCK publisher (so that
    # every frame counted reaches the victim) slows down when the victim's Zenoh receive thread is starved: on a
    # loaded 2-core host beside two 10 kHz loops it reached 300-900 Hz; at least 200 Hz (100 frames of each
    # kind) keeps every ratio below meaningful. The achieved rate is in the figures.
    assert sent["matched"], sent
    assert sent["total"] >= 0.2 * G_RATE_HZ * G_LEN_S, sent
    assert sent["sent"]["old_session"] >= 0.2 * G_RATE_HZ * G_LEN_S / len(sent["sent"]), sent
    # every kind was rejected and counted by its reason (1 % inline loss and Zenoh's DROP lose a few)
    n = sent["sent"]
    for reason, kinds in (("schema_version", ["wrong_version"]), ("non_finite", ["nan"]),
                          ("out_of_range", ["huge"]), ("unexpected_type", ["wrong_type"]),
                          ("too_long", ["oversized"])):
        got, want = by_reason.get(reason, 0), sum(n[k] for k in kinds)
        assert 0.7 * want <= got <= want, (reason, got, want, by_reason)
    assert by_reason.get("malformed", 0) + by_reason.get("too_short", 0) >= 0.7 * (n["random"] + n["truncated"])
    assert 0.7 * n["wrong_sender"] <= rx["wrong_sender"] <= n["wrong_sender"], (rx, n)
    assert rx["stale"] + rx["duplicate"] >= 0.7 * n["stale"], (rx, n)    # live replays, if it saw the stream
    # the earlier run's frames: an older epoch, rejected (not taken as the master restarting, which would retire
    # the real master's epoch and lock it out; needs the node's receiver on epoch_rule = "increases")
    assert rx["epoch_changes"] == 0, ("the slave took a replayed frame of an earlier run as a new session of its "
                                      "master", rx)
    assert 0.7 * n["old_session"] <= rx["stale_epoch"] <= n["old_session"], (rx, n)
    assert ss["messages_rejected"] <= sent["total"] and cs["messages_rejected"] == 0
    # nothing was accepted from the publisher: the peer is still the master
    assert fg["peer_max_abs_rad"] < 2.0                          # the master's hand stays below 1.25 rad
    # the slave kept controlling: engaged, fresh data, tracking as in the clean run
    assert fg["ticks"] > 0.5 * G_LEN_S / DT
    assert fg["safe_fraction"] < 0.05 and fg["age_p90_ms"] < 50
    assert ss["messages_received"] >= 0.8 * cs["messages_received"]
    assert fg["rms_tracking_error_rad"] <= 2 * fc["rms_tracking_error_rad"] + 5e-3, (fg, fc)
    # generous: on a shared 2-vCPU machine run-to-run noise alone is several points
    assert miss_rise_pp < 15.0, figures
