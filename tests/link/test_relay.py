"""The relay process (``python -m link``, :mod:`link.relay`): the scenario's scripted link faults on the sides'
timeline.

Unit tests (no network): a :class:`link.relay.Relay` built from a scenario with ``[[faults]]`` drops exactly the
frames sent in an outage window and delays the frames sent in a delay window, the expectations written in
closed form from the window and the relay period; run-time changes keep the faults; the relay's tick comes from
the wall clock (:func:`link.relay.relay_tick`), and its loop (:func:`link.relay.serve`, with a fake clock) keeps
the timeline through overruns. Bad values give one clear error and exit status 2.

Real processes (slow): master, slave and relay on loopback with a 1 s to_slave outage in the middle of the run;
the slave's link age grows past its watchdog, it goes to its safe state during the window and recovers after,
and the relay's config can be read and changed while it runs (the faults survive the change).
"""

from __future__ import annotations

import json
import math
import re
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from common.params import ConfigError
from link.model import LinkParams
from link.relay import Relay, main, relay_tick, serve
from link.scenario import BilateralScenario, Fault

sys.path.insert(0, str(Path(__file__).resolve().parent))
import proc_helpers as ph  # noqa: E402


def _scenario(*faults: Fault, to_slave: LinkParams | None = None, to_master: LinkParams | None = None):
    kw = {}
    if to_slave is not None:
        kw["to_slave"] = to_slave
    if to_master is not None:
        kw["to_master"] = to_master
    return BilateralScenario(faults=tuple(faults), **kw)


def _drive(relay: Relay, ticks, names=("to_slave", "to_master")) -> dict:
    """One frame per direction per tick (``(name, k)``, sent at tick k); returns {name: {k: release tick}}."""
    out = {n: {} for n in names}
    for k in ticks:
        for n in names:
            for f in relay.step(n, [(n, k)], k):
                out[n][f[1]] = k
    last = max(ticks)
    for k in range(last + 1, last + 3000):          # drain: nothing more is sent
        for n in names:
            for f in relay.step(n, [], k):
                out[n][f[1]] = k
    return out


# ------------------------------------------------------------------------------------------------- outages
@pytest.mark.parametrize("period_s, at_s, dur_s, first, end", [
    (1e-3, 0.5, 0.2, 500, 700),         # window [at_s, at_s + duration_s) in periods
    (2e-3, 0.5, 0.2, 250, 350),
    (0.5e-3, 0.5, 0.2, 1000, 1400),
    (1e-3, 0.5004, 0.2, 500, 700),      # edges rounded to the nearest period
    (1e-3, 0.5006, 0.2, 501, 701),
])
def test_outage_fault_drops_exactly_the_frames_sent_in_its_window(period_s, at_s, dur_s, first, end):
    sc = _scenario(Fault(kind="outage", at_s=at_s, duration_s=dur_s, direction="to_slave"))
    relay = Relay.from_scenario(sc, period_s)
    n = end + 300
    got = _drive(relay, range(n))
    assert sorted(got["to_slave"]) == [k for k in range(n) if not first <= k < end]
    assert all(r == k + 1 for k, r in got["to_slave"].items())          # 0 ms delay: the next relay tick
    assert sorted(got["to_master"]) == list(range(n))                    # the other direction is untouched
    c = relay.describe()
    assert c["to_slave"]["counters"]["dropped_outage"] == end - first
    assert c["to_master"]["counters"]["dropped_outage"] == 0


def test_scenario_faults_of_both_directions_and_base_link_outages_combine():
    sc = _scenario(Fault(kind="outage", at_s=0.1, duration_s=0.05),                     # both
                   Fault(kind="outage", at_s=0.3, duration_s=0.02, direction="to_master"),
                   to_slave=LinkParams(outages=((0.2, 0.01),)))
    got = _drive(Relay.from_scenario(sc, 1e-3), range(400))
    assert sorted(set(range(400)) - set(got["to_slave"])) == list(range(100, 150)) + list(range(200, 210))
    assert sorted(set(range(400)) - set(got["to_master"])) == list(range(100, 150)) + list(range(300, 320))


# --------------------------------------------------------------------------------------------------- delays
def _fifo_release(base_ticks: int, extra_ticks: int, first: int, end: int, n: int) -> dict:
    """Closed form of a FIFO link: frame k is due at k + 1 + base (+ extra inside [first, end)), and never
    overtakes an earlier frame (its release tick is the running maximum)."""
    out, last = {}, -1
    for k in range(n):
        r = k + 1 + base_ticks + (extra_ticks if first <= k < end else 0)
        last = max(last, r)
        out[k] = last
    return out


@pytest.mark.parametrize("period_s", [1e-3, 2e-3])
def test_delay_fault_delays_the_frames_sent_in_its_window(period_s):
    at_s, dur_s, base_ms, extra_ms = 0.3, 0.1, 6.0, 20.0
    sc = _scenario(Fault(kind="delay", at_s=at_s, duration_s=dur_s, delay_ms=extra_ms, direction="to_master"),
                   to_master=LinkParams(dt_s=1e-4, delay_ms=base_ms))
    relay = Relay.from_scenario(sc, period_s)
    first, end = round(at_s / period_s), round((at_s + dur_s) / period_s)
    n = end + 200
    got = _drive(relay, range(n))
    want = _fifo_release(round(base_ms * 1e-3 / period_s), round(extra_ms * 1e-3 / period_s), first, end, n)
    assert got["to_master"] == want
    assert got["to_slave"] == {k: k + 1 for k in range(n)}
    # in time: frames sent in the window arrive base + extra (+1 tick) later, the ones before it base (+1) later
    assert (got["to_master"][first] - first) * period_s == pytest.approx((base_ms + extra_ms) * 1e-3 + period_s)
    assert (got["to_master"][first - 1] - (first - 1)) * period_s == pytest.approx(base_ms * 1e-3 + period_s)


# -------------------------------------------------------------------------------------- run-time changes
def test_run_time_update_keeps_the_faults_and_describe_shows_them():
    sc = _scenario(Fault(kind="outage", at_s=0.5, duration_s=0.2, direction="to_slave"),
                   Fault(kind="delay", at_s=0.3, duration_s=0.1, delay_ms=20.0, direction="to_master"))
    relay = Relay.from_scenario(sc, 1e-3)
    d = relay.describe()
    assert [(f["kind"], f["at_s"], f["duration_s"]) for f in d["to_slave"]["faults"]] == [("outage", 0.5, 0.2)]
    assert [(f["kind"], f["delay_ms"]) for f in d["to_master"]["faults"]] == [("delay", 20.0)]
    assert d["to_slave"]["tick"] is None and d["to_slave"]["active_faults"] == []
    got = {n: {} for n in ("to_slave", "to_master")}

    def run(ticks):
        for k in ticks:
            for n in got:
                for f in relay.step(n, [(n, k)], k):
                    got[n][f[1]] = k

    run(range(0, 200))
    reply = relay.update({"to_slave": {"delay_ms": 3.0}, "to_master": {"loss_prob": 0.0, "delay_ms": 2.0}})
    assert reply["to_slave"]["delay_ms"] == 3.0 and len(reply["to_slave"]["faults"]) == 1
    assert reply["to_master"]["delay_ms"] == 2.0 and len(reply["to_master"]["faults"]) == 1
    run(range(200, 350))
    d = relay.describe()
    assert d["to_master"]["active_faults"] == [0] and d["to_slave"]["active_faults"] == []
    assert d["to_master"]["tick"] == d["to_slave"]["tick"] == 349
    assert got["to_master"][320] == 320 + 1 + 2 + 20                      # the delay fault survived the change
    run(range(350, 600))
    assert relay.describe()["to_slave"]["active_faults"] == [0]
    relay.update({"to_slave": {"jitter_ms": 0.0}})                          # a change during the window
    run(range(600, 900))
    assert sorted(set(range(896)) - set(got["to_slave"])) == list(range(500, 700))   # 896..899 in flight
    assert got["to_slave"][800] == 800 + 1 + 3
    # a faults list replaces the timeline: [] removes it
    relay.update({"to_slave": {"faults": []}})
    assert relay.describe()["to_slave"]["faults"] == []
    relay.update({"to_slave": {"faults": [{"kind": "outage", "at_s": 1.0, "duration_s": 0.05}]}})
    run(range(900, 1200))
    assert sorted(set(range(900, 1150)) - set(got["to_slave"])) == list(range(1000, 1050))


@pytest.mark.parametrize("change, words", [
    ({"to_slave": {"faults": [{"kind": "kill_relay", "at_s": 1.0, "duration_s": 1.0}]}}, "to_slave.faults[0].kind"),
    ({"to_slave": {"faults": [{"kind": "delay", "at_s": 1.0, "duration_s": 1.0}]}}, "to_slave.faults[0].delay_ms"),
    ({"to_master": {"dt_s": 0.5}}, "to_master.dt_s: fixed at the relay period"),
    ({"to_slave": {"counters": {}}}, "to_slave.counters: read-only"),
    ({"to_slave": 5}, "to_slave: expected a JSON object"),
    ({"sideways": {}}, "unknown direction 'sideways'"),
    ([1, 2], "expected a JSON object"),
])
def test_bad_run_time_changes_name_the_key_and_change_nothing(change, words):
    sc = _scenario(Fault(kind="outage", at_s=0.5, duration_s=0.2, direction="to_slave"))
    relay = Relay.from_scenario(sc, 1e-3)
    before = relay.describe()
    with pytest.raises(ConfigError, match=words.replace("[", r"\[").replace("]", r"\]").replace(".", r"\.")):
        relay.update(change)
    assert relay.describe() == before
    relay.update({"to_master": {"dt_s": 1e-3}})        # its own period is accepted (a get -> set round trip)


# ------------------------------------------------------------------------------------------ the relay tick
def test_relay_tick_from_a_monotonic_time():
    start, p = 12345.678, 1e-3
    for k in (0, 1, 7, 999, 4500, 123456):
        for frac in (0.0, 0.25, 0.999):
            assert relay_tick(start + (k + frac) * p, start, p) == k, (k, frac)
    assert relay_tick(start - 0.1 * p, start, p) == -1
    assert relay_tick(start - 2.5 * p, start, p) == -3
    assert relay_tick(start + 0.75, start, 2.5e-4) == 3000
    r = Relay(LinkParams(), LinkParams(), p, start_s=start)
    # a restarted relay with the sides' start instant 4.5 s in the past picks up at tick 4500
    assert r.tick_at(start + 4.5) == 4500
    # after an overrun the tick follows the wall clock, not the number of steps taken
    assert [r.tick_at(start + t) for t in (0.0, 0.001, 0.002, 0.0073, 0.008)] == [0, 1, 2, 7, 8]


class _FakeTime:
    """A monotonic clock that moves only when the loop sleeps (or a stall is injected)."""

    def __init__(self, t: float):
        self.t = t

    def clock(self) -> float:
        return self.t

    def sleep(self, d: float) -> None:
        self.t += max(0.0, d)


def _fake_run(relay: Relay, send_times: np.ndarray, until: float, stalls: dict[float, float]):
    """Run :func:`serve` on fake time: frame j reaches the relay (to_slave) at ``send_times[j]``; at the first
    step at or after each stall time the step takes that long extra (an overrun). Returns {j: put time}."""
    ft = _FakeTime(relay.start_s - 0.3)                 # the relay starts before scenario time 0
    nxt = [0]
    put_at = {}
    pending = sorted(stalls.items())

    def take():
        j0 = nxt[0]
        j1 = int(np.searchsorted(send_times, ft.t, side="right"))
        nxt[0] = j1
        if pending and ft.t >= pending[0][0]:
            ft.t += pending.pop(0)[1]
        return {"to_slave": list(range(j0, j1)), "to_master": []}

    def put(name, j):
        put_at[j] = ft.t

    serve(relay, take, put, threading.Event(), until=until, clock=ft.clock, sleep=ft.sleep)
    return put_at


@pytest.mark.parametrize("stalls", [{}, {0.45: 0.030, 0.6: 0.017, 0.75: 0.050}])
def test_loop_on_the_wall_clock_keeps_an_outage_on_the_sides_timeline_through_overruns(stalls):
    start, p = 5000.0, 1e-3
    at_s, dur_s = 0.5, 0.2
    relay = Relay.from_scenario(_scenario(Fault(kind="outage", at_s=at_s, duration_s=dur_s, direction="to_slave")),
                                p, start_s=start)
    dt_send = 4e-4                                      # a side at 10 kHz publishing every 4th tick
    n = 2500
    send = start + np.arange(n) * dt_send
    put_at = _fake_run(relay, send, until=start + n * dt_send + 0.1,
                       stalls={start + t: d for t, d in stalls.items()})
    dropped = sorted(set(range(n)) - set(put_at))
    # a frame reaching the relay in ((k - 1) p, k p] is sent at tick k: the window [at_s, at_s + dur_s) drops the
    # frames sent in (at_s - p, at_s + dur_s - p]
    want = [j for j in range(n) if at_s - p < j * dt_send <= at_s + dur_s - p + 1e-12]
    assert want[0] == 1248 and len(want) == 500
    assert dropped == want
    # the others arrive 1 to 2 periods later (0 ms delay), and after a stall as soon as it is over
    lat = np.array([put_at[j] - send[j] for j in sorted(put_at)])
    assert lat.min() >= p - 1e-9
    if not stalls:
        assert lat.max() <= 2 * p + 1e-9


def test_loop_delay_fault_in_scenario_time():
    start, p = 100.0, 1e-3
    sc = _scenario(Fault(kind="delay", at_s=0.3, duration_s=0.1, delay_ms=20.0, direction="to_slave"),
                   to_slave=LinkParams(dt_s=1e-4, delay_ms=5.0))
    relay = Relay.from_scenario(sc, p, start_s=start)
    dt_send = 4e-4
    n = 1500
    send = start + np.arange(n) * dt_send
    put_at = _fake_run(relay, send, until=start + 0.7, stalls={})
    lat = {j: put_at[j] - send[j] for j in put_at}
    t = np.arange(n) * dt_send
    inside = [j for j in range(n) if 0.3 + 1e-9 < t[j] <= 0.4 - p]          # sent at ticks 301 .. 399
    before = [j for j in range(n) if 0.05 <= t[j] <= 0.3 - p]
    after = [j for j in range(n) if 0.45 <= t[j] <= 0.6]                    # once the FIFO queue has drained
    assert len(put_at) == n
    for group, d in ((inside, 25e-3), (before, 5e-3), (after, 5e-3)):
        v = np.array([lat[j] for j in group])
        assert v.min() >= d + p - 1e-9 and v.max() <= d + 2 * p + 1e-9, (d, v.min(), v.max())


# ------------------------------------------------------------------------------------------- bad values
@pytest.mark.parametrize("args, words", [
    (["--start-at", "nan"], "--start-at: must be a CLOCK_MONOTONIC time"),
    (["--start-at", "inf"], "--start-at: must be a CLOCK_MONOTONIC time"),
    (["--start-at=-5"], "--start-at: must be a CLOCK_MONOTONIC time"),
    (["--start-at", repr(time.time())], "not time.time()"),
    (["--period-ms", "2000"], "--period-ms: must be <= 1000 ms"),
    (["--period-ms", "0"], "--period-ms: must be a positive number"),
])
def test_bad_values_give_one_clear_error(args, words, capsys):
    assert main(args + ["--listen", f"tcp/127.0.0.1:{ph.free_port()}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("teleop-link: error: ") and words in err and err.count("\n") == 1, err


def test_a_bad_scenario_fault_gives_one_clear_error(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[faults]]\nkind = "outage"\nat_s = 1.0\nduration_s = 0.5\ndelay_ms = 5.0\n')
    assert main(["--scenario", str(bad), "--listen", f"tcp/127.0.0.1:{ph.free_port()}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("teleop-link: error: ") and "delay_ms" in err and "outage" in err, err


def test_help_documents_the_start_instant_and_the_faults(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "--start-at MONOTONIC_S" in out and "[[faults]]" in out and "sides' --start-at" in out


# ------------------------------------------------------------------------------------------ real processes
def _relay_last_counters(log: str) -> dict:
    lines = [ln for ln in log.splitlines() if ln.startswith("teleop-link: {")]
    return json.loads(lines[-1][len("teleop-link: "):]) if lines else {}


@pytest.mark.slow
def test_real_relay_applies_a_scripted_outage_on_the_sides_timeline(tmp_path):
    """slave <- relay <- master on loopback, placement relay, a to_slave outage [3, 4) s: the slave's link
    age grows past its watchdog and it holds in its safe state during the window, then recovers; the master
    (to_master untouched) never goes safe; the relay's config is read and changed while it runs. Started as a
    user (or compose) starts them: no --start-at anywhere; the sides agree on tick 0 in their handshake and the
    relay learns it from the hellos it forwards, so the fault lands on the sides' timeline."""
    from link.relay import query_config

    at_s, dur_s, run_s, wd_ms = 3.0, 1.0, 6.5, 50.0
    scenario = tmp_path / "relay_outage.toml"
    scenario.write_text(ph.DEMO_SCENARIO.read_text() + f"""
[[faults]]
kind = "outage"
at_s = {at_s}
duration_s = {dur_s}
direction = "to_slave"
""")
    env = ph.child_env(tmp_path)
    procs = ph.Procs(env)
    session = "rl" + uuid.uuid4().hex[:8]
    ep_s, ep_r = f"tcp/127.0.0.1:{ph.free_port()}", f"tcp/127.0.0.1:{ph.free_port()}"
    try:
        kw = dict(scenario=scenario, duration_s=run_s, watchdog_ms=wd_ms, extra=("--placement", "relay"))
        sp = procs.start_side("slave", tmp_path / "slave", session, listen=ep_s, **kw)
        relay = procs.start([sys.executable, "-m", "link", "--listen", ep_r, "--connect", ep_s, "--scenario",
                             str(scenario), "--session", session, "--duration-s", "120"], log=tmp_path / "relay.log")
        time.sleep(0.3)
        mp = procs.start_side("master", tmp_path / "master", session, connect=ep_r, **kw)
        # the relay learns tick 0 from the handshake it forwards; then its config is read and changed while it
        # runs (before the window: the fault must survive it)
        t_end = time.monotonic() + 60.0
        learned = re.compile(r"scenario time 0 from the (slave|master)'s start handshake: monotonic ([0-9.]+) s")
        while not learned.search((tmp_path / "relay.log").read_text()) and time.monotonic() < t_end:
            assert relay.poll() is None, (tmp_path / "relay.log").read_text()
            time.sleep(0.05)
        got_start = learned.search((tmp_path / "relay.log").read_text())
        assert got_start, "the relay never learned the sides' tick 0:\n" + (tmp_path / "relay.log").read_text()
        start_at = float(got_start[2])
        got = query_config(session, (ep_r,), timeout_s=5.0)
        assert [(f["kind"], f["at_s"], f["duration_s"]) for f in got["to_slave"]["faults"]] == [
            ("outage", at_s, dur_s)], got
        assert got["to_master"]["faults"] == [] and got["to_slave"]["delay_ms"] == 20.0
        changed = query_config(session, (ep_r,), {"to_master": {"delay_ms": 25.0}}, timeout_s=5.0)
        assert changed["to_master"]["delay_ms"] == 25.0 and len(changed["to_slave"]["faults"]) == 1, changed
        bad = query_config(session, (ep_r,), {"to_slave": {"delay_ms": -1}}, timeout_s=5.0)
        assert "to_slave.delay_ms" in bad.get("error", ""), bad
        t_changed = time.monotonic() - start_at
        again = query_config(session, (ep_r,), timeout_s=5.0)
        assert again["to_master"]["delay_ms"] == 25.0 and len(again["to_slave"]["faults"]) == 1
        for p, out in ((sp, tmp_path / "slave"), (mp, tmp_path / "master")):
            assert ph.Procs.wait(p, 60) == 0, ph.log_text(out)
        ph.stop(relay)
        assert relay.returncode == 0, (tmp_path / "relay.log").read_text()
    finally:
        procs.cleanup()
    assert t_changed < at_s, f"the config change came at {t_changed:.2f} s, after the window opened"
    relay_log = (tmp_path / "relay.log").read_text()
    # the relay's tick 0 is the sides', late by the quickest hello's one-way time (StartFromHellos): exactly that
    # on one host, where the relay's offset bound is minus it. That time is microseconds on a quiet loopback and
    # was 3.9 ms on CI's loaded host (a handful of hellos, each waiting for a CPU), hence no fixed bound of ms
    # on the error itself, only "not seconds off" (a relay counting from its own start would be)
    start_info = _relay_last_counters(relay_log).get("start") or {}
    assert start_info.get("source") == "slave's hello", start_info
    one_way_s, t0_relay = -start_info["offset_lb_s"], start_info["monotonic_s"]
    print("relay tick 0 late by", t0_relay - ph.read_summary(tmp_path / "slave")["start"]["tick0_monotonic_s"],
          "s; quickest hello one-way", one_way_s, "s; hellos", start_info.get("hellos_seen"))
    for side in ("slave", "master"):
        t0_side = ph.read_summary(tmp_path / side)["start"]["tick0_monotonic_s"]
        if side == "slave":
            assert 0.0 <= t0_relay - t0_side == pytest.approx(one_way_s, abs=2e-6), (t0_relay, t0_side, start_info)
        # the master's tick 0 is the slave's through its own offset estimate (within its round trip)
        assert -2e-3 <= t0_relay - t0_side < 0.1, (side, t0_relay, t0_side)
    dt = 1e-4
    s_rec, m_rec = ph.read_records(tmp_path / "slave"), ph.read_records(tmp_path / "master")
    t_s, safe_s, age_s = s_rec["tick"] * dt, s_rec["link/safe"] > 0.5, s_rec["link/age_ms"]
    t_m, safe_m = m_rec["tick"] * dt, m_rec["link/safe"] > 0.5
    end_s = run_s - 0.05                                  # leave out the shutdown tail (safe state on exit)
    assert t_s[0] < at_s - 0.9 and t_m[0] < at_s - 0.9, f"the sides started late: {t_s[0]:.2f} s, {t_m[0]:.2f} s"
    before = (t_s >= at_s - 0.8) & (t_s < at_s - 0.1)
    # well past the watchdog and the 20 ms delay, and past the ~0.3 s by which a starved process's Zenoh
    # queues (relay, slave: seen at load 7 on 2 cores) may still deliver frames the relay took before the window
    slack = 0.5
    window = (t_s >= at_s + slack) & (t_s < at_s + dur_s)
    after = (t_s >= at_s + dur_s + 0.6) & (t_s < end_s)
    rise = np.flatnonzero(safe_s[1:] & ~safe_s[:-1]) + 1
    rise_t = t_s[rise]
    onset = rise_t[rise_t <= at_s + slack][-1:]         # the entry the window's safe stretch began with
    fall = np.flatnonzero(~safe_s[1:] & safe_s[:-1]) + 1
    fall_t = t_s[fall]
    back = fall_t[fall_t > at_s + slack]
    figures = {
        "slave safe before/window/after": [float(safe_s[m].mean()) for m in (before, window, after)],
        "slave max age in window ms": float(age_s[window].max()),
        "slave max / median age after ms": [float(age_s[after].max()), float(np.median(age_s[after]))],
        "slave safe onset s": float(onset[0]) if onset.size else None,
        "slave safe exit s": float(back[0]) if back.size else None,
        "master safe in window": float(safe_m[(t_m >= at_s) & (t_m < at_s + dur_s)].mean()),
        "master median age in window ms": float(np.median(m_rec["link/age_ms"][(t_m >= at_s) & (t_m < at_s + dur_s)])),
        "relay": {n: c.get("counters") for n, c in _relay_last_counters(relay_log).items() if n.startswith("to_")},
        "relay start": _relay_last_counters(relay_log).get("start"),
    }
    print("measured:", json.dumps(figures))
    # a busy 2-core host stalls the processes now and then for ~0.1 s (seen: 0.14 s of safe state before the
    # window at load 9), hence the loose bounds outside the window; the median age says the link is live
    assert safe_s[before].mean() < 0.5 and np.median(age_s[before]) < 30.0, figures
    assert safe_s[window].mean() > 0.9, figures
    assert age_s[window].max() > 0.4 * dur_s * 1e3 and age_s[window].max() > 5 * wd_ms, figures
    # on the sides' timeline: safe from about at_s + 20 ms delay + watchdog (not seconds off, as a relay counting
    # its own ticks from its own start would put it), out again soon after the window closes
    assert onset.size and at_s < onset[0] < at_s + slack, figures
    assert back.size and at_s + dur_s < back[0] < at_s + dur_s + 0.6, figures
    assert safe_s[after].mean() < 0.5 and np.median(age_s[after]) < 30.0, figures
    m_window = (t_m >= at_s) & (t_m < at_s + dur_s)                        # to_master is not cut
    assert safe_m[m_window].mean() < 0.5 and np.median(m_rec["link/age_ms"][m_window]) < 30.0, figures
    counters = _relay_last_counters(relay_log)
    assert counters, relay_log[-2000:]
    # the master publishes every 4th tick: 2500 frames/s, about dur_s * 2500 of them sent in the window. The
    # relay cuts what reaches it in the window, so frames a starved relay or Zenoh queue held from before the
    # window are cut too: beside the load harness and a viewer it cut 2854 (1.14 windows' worth). The upper
    # bound allows that backlog up to the same `slack` as above; that the cut lasted its duration, no longer, is
    # asserted by the slave's safe exit within 0.6 s of the window's end
    n_win = dur_s / (4 * dt)
    n_backlog = slack / (4 * dt)
    assert 0.5 * n_win <= counters["to_slave"]["counters"]["dropped_outage"] <= 1.05 * n_win + n_backlog, counters
    assert counters["to_master"]["counters"]["dropped_outage"] == 0, counters
    assert math.isclose(counters["to_master"]["delay_ms"], 25.0)


# ------------------------------------------------------------------------------ the start, learned from hellos
def test_start_from_hellos_bounds_the_offset_by_the_quickest_hello_and_prefers_the_slave():
    from link.handshake import encode_hello
    from link.relay import StartFromHellos

    est = StartFromHellos()
    assert est.start() is None
    offset = 1234.5                        # slave clock - relay clock
    t0_slave = 5000.0                      # tick 0 on the slave's clock
    for t_rx, delay in ((10.0, 0.004), (10.05, 0.0002), (10.1, 0.003)):
        t_tx = t_rx - delay + offset
        est.offer("slave", encode_hello("slave", 7, t_tx, None, t0_slave, None), t_rx)
    t0, role = est.start()
    assert role == "slave"
    # late by the quickest hello's one-way time (0.2 ms), never early
    assert t0 - (t0_slave - offset) == pytest.approx(0.0002, abs=1e-9)
    # the master's announcement (its own clock) is used only without the slave's
    m = StartFromHellos()
    m.offer("master", encode_hello("master", 8, 100.0, None, 103.0, None), 50.0)
    assert m.start() == (pytest.approx(53.0), "master")
    # bad frames are counted, not raised; a hello on the other role's key is not believed
    m.offer("slave", b"\x00garbage", 1.0)
    m.offer("slave", encode_hello("master", 8, 1.0, None, 2.0, None), 1.0)
    assert m.rejected == 2 and m.start()[1] == "master"


def test_adopting_the_sides_start_moves_the_timeline_and_drops_what_was_queued_on_the_old_one():
    from link.model import LinkParams
    from link.relay import Relay

    p = LinkParams(dt_s=1e-3, delay_ms=20.0)
    r = Relay(p, p, 1e-3, seed=3, start_s=100.0)
    assert r.tick_at(100.0105) == 10
    assert r.step("to_slave", [b"a", b"b"], 10) == []          # queued for 20 ms on the provisional timeline
    assert r.adopt_start(102.0) == 2 and r.dropped_on_start == 2
    assert r.tick is None and r.tick_at(102.0) == 0 and r.tick_at(101.0) < 0
    assert r.step("to_slave", [b"c"], 0) == []
    released = [f for k in range(1, 40) for f in r.step("to_slave", [], k)]
    assert released == [b"c"]                                   # the old frames are gone, the new one arrives
    assert r.adopt_start(103.0) == 0 and r.dropped_on_start == 2     # nothing in flight: nothing dropped
