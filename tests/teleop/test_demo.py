"""The main job: master and slave as two real OS processes over Zenoh on loopback (a short run)."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
RERUN = Path(sys.executable).with_name("rerun")


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "run"
    env = dict(os.environ, CI="1", XDG_CONFIG_HOME=str(out.parent / "xdg"), XDG_DATA_HOME=str(out.parent / "xdg"),
               XDG_CACHE_HOME=str(out.parent / "xdg"))
    p = subprocess.run([sys.executable, "-m", "teleop.cli", "demo", "--out", str(out), "--duration-s", "6",
                        "--rerun", "save"], capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)
    return p, out


def test_demo_exits_zero_and_names_its_run_folder(demo):
    p, out = demo
    assert p.returncode == 0, p.stdout + p.stderr
    assert p.stdout.strip().splitlines()[-1] == f"run folder: {out}"


def test_both_sides_ran_as_separate_processes_and_exchanged(demo):
    _, out = demo
    m = json.loads((out / "master" / "summary.json").read_text())
    s = json.loads((out / "slave" / "summary.json").read_text())
    assert m["pid"] != s["pid"] and m["zenoh_id"] and s["zenoh_id"] and m["zenoh_id"] != s["zenoh_id"]
    # 6 s of ticks at 10 kHz, published every node.exchange_every-th tick (the demo scenario's setting): even a
    # loaded machine that misses a third of its deadlines delivers more than half of them each way
    every = int(re.search(r"exchange_every\s*=\s*(\d+)", (out / "slave" / "scenario.toml").read_text()).group(1))
    expected = 6.0 / 1e-4 / every
    assert m["messages_received"] > 0.5 * expected and s["messages_received"] > 0.5 * expected
    assert m["messages_rejected"] == 0 and s["messages_rejected"] == 0


def test_the_reflex_holds_across_processes(demo):
    """20 ms each way, 1 % loss: the slave's contact force stays bounded by its reflex limit."""
    _, out = demo
    doc = json.loads((out / "metrics.json").read_text())
    met = doc["metrics"]
    assert met["peak_slave_force"] <= 1.7 * met["force_limit"]
    s = json.loads((out / "slave" / "summary.json").read_text())
    if s["overload"]["ticks"] < 0.2 * s["ticks_run"]:
        assert met["peak_slave_force"] > 0.5 * met["force_limit"]  # the operator did push the slave into the wall
    else:
        # a host that cannot keep the loop's time (seen: 26-32 % misses on an idle but throttled VM): the slave
        # is held in its overload safe state instead of pushing, and the run must say so
        assert any("overload safe state" in f for f in doc["faults"]["slave"]), doc["faults"]


def test_recordings_verify_and_hold_both_sides(demo):
    _, out = demo
    rrds = sorted(out.rglob("*.rrd"))
    assert len(rrds) == 2
    env = dict(os.environ, CI="1")
    v = subprocess.run([str(RERUN), "rrd", "verify", *map(str, rrds)], capture_output=True, text=True, env=env,
                       timeout=60)
    assert v.returncode == 0, v.stderr
    text = "".join(subprocess.run([str(RERUN), "rrd", "print", "-v", str(f)], capture_output=True, text=True,
                                  env=env, timeout=60).stdout for f in rrds)
    assert "/master/position/true" in text and "/slave/force/true" in text


def test_recordings_are_thinned_for_viewing(demo):
    """Rerun gets each channel thinned to within 1e-4 of its range (common/runtime/simplify.py): 0.44-0.51 MB/s
    per side measured in a 15 s demo, 2.7 MB/s before. A generous bound here (the figure goes to docs): under
    1.2 MB/s per side of the run, with every row the sender handled thinned (points < values offered)."""
    _, out = demo
    for role in ("master", "slave"):
        s = json.loads((out / role / "summary.json").read_text())
        size = sum(Path(f).stat().st_size for f in s["rerun"]["files"])
        seconds = s["ticks_run"] * 1e-4
        assert size / seconds < 1.2e6, (role, size, seconds)
        t = s["rerun"]["telemetry"]
        assert 0 < t["rerun_points_sent"] < 0.5 * t["rerun_values_offered"], t


def test_no_process_left_behind(demo):
    _, out = demo
    pids = [json.loads((out / r / "summary.json").read_text())["pid"] for r in ("master", "slave")]
    for pid in pids:
        assert not Path(f"/proc/{pid}").exists()


# ------------------------------------------------------------------------------ emergency-stop keys
def test_estop_keys_are_off_when_stdin_is_not_a_terminal():
    """A pipe (CI, a script) as stdin: no key reading, so the demo cannot block on it."""
    from teleop.keys import KeyControl
    r, w = os.pipe()
    try:
        with os.fdopen(r, "r") as stdin:
            assert KeyControl.open("s1", "tcp/127.0.0.1:1", stdin=stdin, quiet=True) is None
    finally:
        os.close(w)


def test_estop_keys_on_a_terminal_send_stop_and_clear():
    """On a pseudo-terminal, single key presses 'e' and 'c' issue a stop and a clear; other keys nothing
    (read by the demo's wait loop: poll)."""
    import pty
    import time as _time

    from teleop.keys import KeyControl
    master_fd, slave_fd = pty.openpty()
    sent = []
    try:
        with os.fdopen(slave_fd, "r") as tty_in:
            assert tty_in.isatty()
            kc = KeyControl(lambda what: sent.append(what) or {"acknowledged": True, "ack_ms": 1.0}, tty_in,
                            quiet=True)
            kc.single_keys()
            t0 = _time.monotonic()
            kc.poll(0.05)                                   # nothing typed: returns after the timeout
            assert _time.monotonic() - t0 < 1.0 and sent == []
            for ch in (b"x", b"e", b"c"):
                os.write(master_fd, ch)
                kc.poll(1.0)
            kc.close()
    finally:
        os.close(master_fd)
    assert sent == ["stop", "clear"]
    assert [r["acknowledged"] for r in kc.results] == [True, True]


def _wait_for(cond, timeout_s=10.0):
    import time as _time
    t0 = _time.monotonic()
    while not cond() and _time.monotonic() - t0 < timeout_s:
        _time.sleep(0.005)
    return cond()


def test_estop_keys_are_read_and_sent_above_the_loops():
    """The reader thread runs at SCHED_FIFO 90 (teleop.estop.PRIORITY, above the side loops' 80) and each
    command's thread inherits it, so nothing on the key's path waits for CPU the loops leave over; the demo's
    wait loop (poll) then only sleeps."""
    import pty

    from teleop.estop import PRIORITY
    from teleop.keys import KeyControl
    seen = []

    def send(what):
        seen.append((what, os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
        return {"both": True, "sides": {"master": {"applied": True, "ack_ms": 0.5},
                                        "slave": {"applied": True, "ack_ms": 0.4}}}

    master_fd, slave_fd = pty.openpty()
    try:
        with os.fdopen(slave_fd, "r") as tty_in:
            kc = KeyControl(send, tty_in, quiet=True)
            kc.single_keys()
            kc.start_reader()
            before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
            kc.poll(0.01)                                   # the wait loop's thread: raised until close()
            during = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
            os.write(master_fd, b"e")
            assert _wait_for(lambda: len(kc.results) == 1)
            os.write(master_fd, b"zc")
            assert _wait_for(lambda: len(kc.results) == 2)
            kc.close()
    finally:
        os.close(master_fd)
    assert [w for w, _, _ in seen] == ["stop", "clear"]
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before     # given back
    if kc.reader_warning is None:                       # root or CAP_SYS_NICE (these machines: root)
        assert all(pol == os.SCHED_FIFO and prio == PRIORITY for _, pol, prio in seen), seen
        assert during == (os.SCHED_FIFO, PRIORITY)
    else:
        assert "SCHED_FIFO" in kc.reader_warning
    assert not kc._reader.is_alive()


def test_estop_keys_reach_both_sides_through_their_local_sockets(tmp_path):
    """KeyControl.open on a terminal, two sides' Estop with real local sockets polled from a thread: 'e' is
    applied and acknowledged by both, 'c' clears both; what the demo prints says so."""
    import pty
    import threading

    from link.estop import open_side_estop
    from teleop.keys import KeyControl, _describe
    d = str(tmp_path / "s")
    sides = {r: open_side_estop("keys1", r, None, None, directory=d) for r in ("master", "slave")}
    halt = threading.Event()

    def loop():
        k = 0
        while not halt.is_set():
            k += 5
            for e in sides.values():
                e.poll(k)
            halt.wait(0.0005)

    t = threading.Thread(target=loop, daemon=True)
    t.start()
    master_fd, slave_fd = pty.openpty()
    try:
        with os.fdopen(slave_fd, "r") as tty_in:
            kc = KeyControl.open("keys1", "tcp/127.0.0.1:1", stdin=tty_in, quiet=True, directory=d,
                                 zenoh_fallback=False)
            os.write(master_fd, b"e")
            assert _wait_for(lambda: len(kc.results) == 1)
            stopped = {r: e.latch.active for r, e in sides.items()}
            os.write(master_fd, b"c")
            assert _wait_for(lambda: len(kc.results) == 2)
            kc.close()
    finally:
        os.close(master_fd)
        halt.set()
        t.join(5)
        for e in sides.values():
            e.close()
    assert stopped == {"master": True, "slave": True}
    assert not any(e.latch.active for e in sides.values())
    for res in kc.results:
        assert res["both"] and {e["via"] for e in res["sides"].values()} == {"local"}, res
        assert _describe(res).startswith("applied by both sides (master ")
    assert [res["command"] for res in kc.results] == ["stop", "clear"]


def test_a_runaway_or_a_force_beyond_its_limit_is_a_fault_line_and_exit_5():
    """The overload campaign's unguarded runs: a slave at -18,665 rad and 262x its force limit exited 0 with no
    FAULT line. Now both are safety faults (the demo exits 5); a run inside its limits has none."""
    import numpy as np

    from link.scenario import BilateralScenario
    from teleop.demo import _safety_faults, default_scenario_path
    from common.config import load_toml, merge

    sc = merge(BilateralScenario(), load_toml(default_scenario_path()))
    lo, hi, _ = sc.slave.reference_limits()
    lim = sc.slave.force_limit
    calm = {"x_s": np.linspace(lo, 0.9 * hi, 1000)}
    assert _safety_faults(sc, calm, {"force_limit": lim, "peak_slave_force": 1.05 * lim}) == []
    away = {"x_s": np.concatenate([np.zeros(10), np.linspace(0.0, -18665.0, 100)])}
    got = _safety_faults(sc, away, {"force_limit": lim, "peak_slave_force": 262 * lim})
    assert len(got) == 2 and "262.00x" in got[0] and "left its workspace" in got[1], got
    assert _safety_faults(sc, {"x_s": np.array([0.0, np.nan])}, {"force_limit": lim, "peak_slave_force": 0.0})
