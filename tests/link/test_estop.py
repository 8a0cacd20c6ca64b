"""Emergency stop (link/estop.py, teleop/estop.py): frames, the latch, both sides' reaction, a real run.

Oracles: the issue's goals (both sides safe within milliseconds, latched until an explicit clear, master
force faded out, slave held) and the frame layout in link/estop.py's docstring. The node tests run two
link.node.Node loops in lockstep over in-memory transports; the estop channel is a small bus with an explicit
topology (tool - slave - master, as Zenoh peers without routing), so the master hears the tool only through
the slave's forwarding. The last test runs the real processes and ``teleop estop`` (run it under
``flock /tmp/teleop-rt.lock``).
"""

from __future__ import annotations

import dataclasses
import math
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from common.messages import REASONS
from link.estop import (CLEAR, STOP, Estop, EstopCommand, EstopLatch, decode_estop, encode_estop, estop_key,
                        try_decode_estop)
from link.node import Node
from link.scenario import BilateralScenario
from link.transport import InMemoryTransport
from master.side import MasterSide
from slave.side import SlaveSide

sys.path.insert(0, str(Path(__file__).resolve().parent))
import proc_helpers as ph  # noqa: E402

KEY = bytes(range(32))
DT = 1e-4


def _cmd(command=STOP, event_id=10, issued_s=1.0, repeat=0, sender="tool"):
    return EstopCommand(sender=sender, event_id=event_id, command=command, issued_s=issued_s, repeat=repeat)


# ------------------------------------------------------------------------------------------------- frames
@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_frames_round_trip(key):
    c = _cmd(CLEAR, 2**62, 123.5, 7, "estop-1")
    assert decode_estop(encode_estop(c, key), key) == c
    assert estop_key("demo1") == "teleop/demo1/estop"


def _payload(*fields):
    return msgpack.packb(list(fields))


@pytest.mark.parametrize("frame,key,reason", [
    ("text", None, "not_bytes"),
    (b"\x93\x03\x01", None, "too_short"),
    (b"\x00" * 300, None, "too_long"),
    (b"\xc1" * 20, None, "malformed"),
    (_payload(1, 1, "tool", 10, 1, 1.0, 0), None, "wrong_type_tag"),
    (_payload(3, 2, "tool", 10, 1, 1.0, 0), None, "schema_version"),
    (_payload(3, 1, "tool", 10, 1, 1.0), None, "field_count"),
    (_payload(3, 1, "tool", 10, 3, 1.0, 0), None, "out_of_range"),       # command neither stop nor clear
    (_payload(3, 1, "tool", 0, 1, 1.0, 0), None, "out_of_range"),        # event id 0
    (_payload(3, 1, "tool", 10, True, 1.0, 0), None, "field_type"),      # bool is not an int
    (_payload(3, 1, "tool", 10, 1, math.nan, 0), None, "non_finite"),
    (_payload(3, 1, "to ol", 10, 1, 1.0, 0), None, "bad_sender"),
    (_payload(3, 1, "tool", 10, 1, 1.0, 0) + b"\x00" * 32, KEY, "bad_signature"),
    (_payload(3, 1, "tool", 10, 1, 1.0, 0), KEY, "too_short"),           # unsigned where a key is required
])
def test_bad_frames_are_rejected_with_their_reason(frame, key, reason):
    cmd, why = try_decode_estop(frame, key)
    assert cmd is None and why == reason and why in REASONS


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_never_raise_and_never_pass_a_signature(frame):
    cmd, why = try_decode_estop(frame, KEY)
    assert cmd is None and why in REASONS
    cmd, why = try_decode_estop(frame)
    assert (cmd is None) != (why is None)


# -------------------------------------------------------------------------------------------------- latch
def test_latch_applies_newer_commands_only_and_clears_explicitly():
    la = EstopLatch(clear_grace_s=1.0)
    assert la.offer(_cmd(STOP, 10), b"s", 5, 1.0) and la.active
    assert not la.offer(_cmd(CLEAR, 9), b"c", 6, 1.1) and la.active      # older clear: ignored
    assert not la.offer(_cmd(CLEAR, 10), b"c", 6, 1.1) and la.active     # same id: ignored
    la.peer_flag(False, 1, 7, 1.2)
    assert la.active                                                     # the peer's flag never clears
    assert la.offer(_cmd(CLEAR, 11), b"c", 8, 1.3) and not la.active
    assert [(e["tick"], e["kind"], e["source"]) for e in la.events] == [(5, "stop", "command"), (8, "clear", "command")]


def test_peer_flag_latches_on_its_edge_and_on_a_new_epoch_but_not_in_the_clear_grace():
    la = EstopLatch(clear_grace_s=1.0)
    la.peer_flag(False, 1, 0, 0.0)
    la.peer_flag(True, 1, 1, 0.1)
    assert la.active and la.events[-1]["source"] == "peer"
    la.offer(_cmd(CLEAR, 20), b"c", 2, 0.2)
    la.peer_flag(True, 1, 3, 0.3)                 # still on: no edge
    la.peer_flag(False, 1, 4, 0.4)
    la.peer_flag(True, 1, 5, 0.5)                 # an edge, but within the grace after the clear
    assert not la.active
    la.peer_flag(True, 2, 6, 3.0)                 # a restarted peer whose first message says stop
    assert la.active and la.events[-1]["tick"] == 6


# ------------------------------------------------------------------------------------------ node lockstep
class _Bus:
    """Estop frames between named ends; ``links`` says who hears whom (no routing, as Zenoh peers)."""

    def __init__(self, links):
        self.ends = {}
        self.links = {frozenset(pair) for pair in links}

    def end(self, name):
        bus = self

        class End:
            def __init__(self):
                self.inbox = []

            def publish(self, frame):
                for other, e in bus.ends.items():
                    if other != name and frozenset((name, other)) in bus.links:
                        e.inbox.append(bytes(frame))

            def drain(self):
                f, self.inbox = self.inbox, []
                return f

        self.ends[name] = End()
        return self.ends[name]


def _scenario(**kw):
    from common.environment import keyframes
    sc = BilateralScenario(**kw)
    # the operator pushes the slave into the wall (1 rad) by 1 s and holds at 1.25 rad
    hand = dataclasses.replace(sc.master.hand, intent=keyframes((0.0, 0.2, 1.0, 100.0), (0.0, 0.0, 1.25, 1.25)))
    sc = dataclasses.replace(sc, master=dataclasses.replace(sc.master, hand=hand))
    link = dataclasses.replace(sc.to_slave, delay_ms=20.0)          # the demo's 20 ms each way
    return dataclasses.replace(sc, to_slave=link, to_master=link)


class _Pair:
    """Master and slave nodes stepping in lockstep, their states over InMemoryTransport, estop over a bus."""

    def __init__(self, bus, sc=None, key=None, names=("master", "slave")):
        self.sc = sc or _scenario()
        dt = self.sc.dt_s
        self.tm, self.ts = InMemoryTransport.pair()
        self.m = Node("master", MasterSide(self.sc.master, self.sc.arch, dt, self.sc.beta), self.sc.node, self.tm,
                      dt, link_in=self.sc.to_master, seed=3, estop=Estop(bus.end(names[0]), key=key))
        self.s = self.new_slave(bus, names[1], key)
        self.rec = {"x_s": [], "x_m": [], "f_felt": [], "safe_m": [], "safe_s": []}

    def new_slave(self, bus, name, key=None):
        self.s = Node("slave", SlaveSide(self.sc.slave, self.sc.arch, self.sc.dt_s, self.sc.alpha), self.sc.node,
                      self.ts, self.sc.dt_s, link_in=self.sc.to_slave, seed=2, estop=Estop(bus.end(name), key=key))
        return self.s

    def run(self, k0, k1, slave=True):
        for k in range(k0, k1):
            self.m.step(k)
            if slave:
                self.s.step(k)
            else:
                self.ts.drain()
            r = self.rec
            r["x_s"].append(self.s.side.state.x)
            r["x_m"].append(self.m.side.state.x)
            r["f_felt"].append(self.m.side.true_force(k * DT))
            r["safe_m"].append(self.m.safe)
            r["safe_s"].append(self.s.safe)

    def arr(self, name):
        return np.asarray(self.rec[name])


def _issue(end, command, event_id, key=None):
    end.publish(encode_estop(_cmd(command, event_id, time.monotonic()), key))


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_estop_via_the_slave_stops_both_sides_holds_until_cleared(key):
    bus = _Bus([("tool", "slave"), ("slave", "master")])
    tool = bus.end("tool")
    p = _Pair(bus, key=key)
    t_stop, t_clear = 15000, 25000                 # 1.5 s (in contact, pushing), 2.5 s
    p.run(0, t_stop)
    assert not p.m.safe and not p.s.safe
    f_before = abs(p.arr("f_felt")[-100:]).mean()
    _issue(tool, STOP, 100, key)
    tool.publish(b"garbage frame that is not msgpack")
    p.run(t_stop, t_clear)
    safe_m, safe_s = p.arr("safe_m"), p.arr("safe_s")
    poll = p.s.estop_poll_ticks
    first_s = t_stop + int(np.argmax(safe_s[t_stop:]))
    first_m = t_stop + int(np.argmax(safe_m[t_stop:]))
    assert first_s - t_stop <= poll                       # the slave: within one poll (0.5 ms)
    assert first_m - t_stop <= 2 * poll                   # the master: forwarded, long before the 20 ms link
    assert safe_s[first_s:].all() and safe_m[first_m:].all()   # latched, 1.5 s, no clear
    xs, xm = p.arr("x_s"), p.arr("x_m")
    assert np.ptp(xm[first_m:]) > 0.03                    # the hand, unopposed, moved the master on...
    assert np.ptp(xs[first_s:]) < min(5e-3, 0.1 * np.ptp(xm[first_m:]))   # ...while the slave held
    fade = p.m.fade_ticks
    assert f_before > 0.01
    assert np.abs(p.arr("f_felt")[first_m + fade + 100:]).max() < 0.2 * f_before   # force faded out
    _issue(tool, CLEAR, 50, key)                          # an older clear is ignored
    p.run(t_clear, t_clear + 1000)
    assert p.arr("safe_s")[-1] and p.arr("safe_m")[-1]
    _issue(tool, CLEAR, 200, key)
    p.run(t_clear + 1000, t_clear + 3000)
    assert not p.arr("safe_s")[-1] and not p.arr("safe_m")[-1]
    for node in (p.m, p.s):
        ev = node.summary()["estop"]
        assert [e["kind"] for e in ev["events"]] == ["stop", "clear"]
        assert all(e["latency_ms"] is not None and 0 <= e["latency_ms"] < 1e3 for e in ev["events"])
    rej = p.s.summary()["estop"]["rejected_by_reason"]
    assert sum(rej.values()) == 1 and set(rej) <= {"malformed", "too_short"}


def test_unsigned_or_forged_estop_is_rejected_when_a_key_is_set():
    bus = _Bus([("tool", "slave"), ("slave", "master")])
    tool = bus.end("tool")
    p = _Pair(bus, key=KEY)
    p.run(0, 3000)
    _issue(tool, STOP, 100, None)
    _issue(tool, STOP, 101, bytes(reversed(KEY)))
    p.run(3000, 4000)
    assert not p.s.estop and not p.m.estop
    assert p.s.summary()["estop"]["rejected_by_reason"] == {"too_short": 1, "bad_signature": 1}


def test_a_restarted_slave_meets_the_latched_stop_and_is_cleared_with_the_master():
    bus = _Bus([("tool", "master"), ("master", "slave"), ("master", "slave2")])
    tool = bus.end("tool")
    p = _Pair(bus)
    p.run(0, 5000)
    _issue(tool, STOP, 100)
    p.run(5000, 6000)
    assert p.m.estop and p.s.estop
    p.run(6000, 8000, slave=False)                       # the slave process is gone (killed)
    s2 = p.new_slave(bus, "slave2")                      # a new process: new epoch, knows nothing
    p.run(8000, 11000)
    assert s2.estop and s2.safe_entries == 0             # latched from the start: it never left the safe state
    assert np.asarray(p.rec["safe_s"][-3000:]).all()
    assert s2.estop_latch.event_id == 100                # the master's re-send told it the event
    _issue(tool, CLEAR, 200)
    p.run(11000, 13000)
    assert not p.m.estop and not s2.estop and not s2.safe and not p.m.safe


def test_poll_cost_per_tick_is_small():
    """The loop polls an empty channel every estop_poll_ms: measured ~0.2-0.5 us per poll here."""
    e = Estop(_Bus([]).end("x"))
    n = 20000
    t0 = time.perf_counter()
    for k in range(n):
        e.poll(k)
    per_poll_us = (time.perf_counter() - t0) / n * 1e6
    print(f"estop poll, empty channel: {per_poll_us:.2f} us")
    assert per_poll_us < 20.0


def test_cli_rejects_bad_flags():
    from teleop.cli import main
    assert main(["estop", "--repeat-s", "-1"]) == 2
    assert main(["estop", "--connect", "nonsense"]) == 2
    assert main(["estop", "--session", "a/b"]) == 2


# ---------------------------------------------------------------------------------------- real processes
@pytest.mark.slow
def test_teleop_estop_stops_and_clears_both_real_processes(tmp_path):
    env = ph.child_env(tmp_path)
    procs = ph.Procs(env)
    try:
        session = "e" + uuid.uuid4().hex[:10]
        ep = f"tcp/127.0.0.1:{ph.free_port()}"
        start_at = time.monotonic() + 3.5
        # the sides run until this test interrupts them (SIGINT: safe state, flush, exit 0), so a loaded machine
        # on which each estop tool takes seconds to start cannot end the run before the clear arrives
        dur = 120.0
        s = procs.start_side("slave", tmp_path / "slave", session, listen=ep, start_at=start_at, duration_s=dur)
        time.sleep(0.3)
        m = procs.start_side("master", tmp_path / "master", session, connect=ep, start_at=start_at,
                             duration_s=dur)
        cli = [sys.executable, "-m", "teleop.cli", "estop", "--session", session, "--connect", ep,
               "--repeat-s", "0.5", "--wait-s", "5"]
        # the tool takes 1-2 s to start on a loaded machine: the events' ticks in the summaries say when each
        # command arrived; the stop lasts at least as long as the clear's tool takes to start
        while time.monotonic() < start_at + 1.0:
            time.sleep(0.05)
        t_stop_s = time.monotonic() - start_at
        r1 = subprocess.run(cli, env=env, capture_output=True, text=True, timeout=60)
        time.sleep(0.5)
        r2 = subprocess.run(cli + ["--clear"], env=env, capture_output=True, text=True, timeout=60)
        time.sleep(3.0)                                  # normal operation after the clear, then stop the run
        for p in (m, s):
            assert p.poll() is None, "a side ended before the test interrupted it"
            p.send_signal(signal.SIGINT)
        for p, out in ((s, tmp_path / "slave"), (m, tmp_path / "master")):
            assert ph.Procs.wait(p, 40) == 0, ph.log_text(out)
    finally:
        procs.cleanup()
    assert r1.returncode == 0 and "acknowledged" in r1.stdout, r1.stdout + r1.stderr
    assert r2.returncode == 0, r2.stdout + r2.stderr
    lat = {}
    for role in ("master", "slave"):
        summ = ph.read_summary(tmp_path / role)
        ev = summ["estop"]["events"]
        assert [e["kind"] for e in ev] == ["stop", "clear"], ev
        stop, clear = ev
        assert stop["source"] == "command", ev
        assert stop["latency_ms"] is not None and stop["latency_ms"] < 100.0     # generous; goal: a few ms
        lat[role] = (stop["latency_ms"], clear["latency_ms"])
        rec = ph.read_records(tmp_path / role)
        tick, safe = rec["tick"], rec["link/safe"]
        during = (tick > stop["tick"]) & (tick < clear["tick"])
        assert during.sum() > 0.5 * (clear["tick"] - stop["tick"]) and safe[during].all()
        assert stop["tick"] * DT > t_stop_s                  # the stop did not come before the command
        after = (tick > clear["tick"] + 2000) & (tick < tick[-1] - 100)
        assert after.any() and safe[after].mean() < 0.5      # released: back to normal operation
        if role == "slave":
            assert np.ptp(rec["position/true"][during]) < 0.01
        else:
            faded = during & (tick > stop["tick"] + 1500)
            assert np.abs(rec["force/true"][faded]).max() < 0.01
    print(f"measured: estop latency (stop, clear) ms: {lat}; tool: {r1.stdout.strip()}")
