"""Emergency stop (link/estop.py, teleop/estop.py): frames, the latch, both sides' reaction, the local stop path,
real runs, and the stop under load (issue 9).

Oracles: the issues' goals (both sides safe within milliseconds, latched until an explicit clear, master
force faded out, slave held; issue 9: applied by both sides within 50 ms of the issuing process's start on a
machine loaded to ~3x with the loops at SCHED_FIFO 80, here with generous bounds: CI is a noisy 2-core
machine, bench/estop.py has the precise figures) and the frame layouts in link/estop.py's docstring. The node
tests run two link.node.Node loops in lockstep over in-memory transports; the estop channel is a small bus
with an explicit topology (tool - slave - master, as Zenoh peers without routing), so the master hears the
tool only through the slave's forwarding. The local-path tests bind real sockets in a temporary directory
and poll the sides' Estop from a thread. The last tests run the real processes and ``teleop estop`` (run
them under ``flock /tmp/teleop-rt.lock``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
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
from link.estop import (CLEAR, STOP, Estop, EstopAck, EstopCommand, EstopLatch, LocalChannel, decode_estop,
                        decode_estop_ack, encode_estop, encode_estop_ack, estop_key, find_local_sides,
                        open_side_estop, try_decode_any, try_decode_estop)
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

    def __init__(self, bus, sc=None, key=None, names=("master", "slave"), master_stopfile=None):
        self.sc = sc or _scenario()
        dt = self.sc.dt_s
        self.tm, self.ts = InMemoryTransport.pair()
        self.m = Node("master", MasterSide(self.sc.master, self.sc.arch, dt, self.sc.beta), self.sc.node, self.tm,
                      dt, link_in=self.sc.to_master, seed=3,
                      estop=Estop(bus.end(names[0]), key=key, stopfile=master_stopfile))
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


# ------------------------------------------------------------------------------------------ acknowledgements
@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_ack_frames_round_trip_and_are_told_apart_from_commands(key):
    a = EstopAck(sender="slave", event_id=2**62, command=STOP, latched=2**62, active=1)
    f = encode_estop_ack(a, key)
    assert decode_estop_ack(f, key) == a and a.applied
    assert try_decode_any(f, key) == (a, None)
    assert try_decode_estop(f, key) == (None, "wrong_type_tag")           # not a command
    c = _cmd()
    assert try_decode_any(encode_estop(c, key), key) == (c, None)
    assert not EstopAck(sender="m", event_id=5, command=STOP, latched=6, active=1).applied   # superseded


@pytest.mark.parametrize("fields,reason", [
    ((4, 1, "slave", 10, 1, 10), "field_count"),
    ((4, 1, "slave", 10, 1, 10, 2), "out_of_range"),                    # active is 0 or 1
    ((4, 1, "slave", 10, 3, 10, 1), "out_of_range"),
    ((4, 1, "slave", 10, 1, -1, 1), "out_of_range"),
    ((4, 1, "sl ave", 10, 1, 10, 1), "bad_sender"),
    ((4, 1, "slave", 10, 1, 10, True), "field_type"),
    ((5, 1, "slave", 10, 1, 10, 1), "wrong_type_tag"),
])
def test_bad_ack_frames_are_rejected_with_their_reason(fields, reason):
    assert try_decode_any(_payload(*fields)) == (None, reason) and reason in REASONS


def test_the_tools_hand_made_frames_are_link_estops_byte_for_byte():
    """teleop/estop.py encodes commands and decodes acks without msgpack or hmac (start-up time at FIFO)."""
    import hashlib
    import hmac

    from teleop import estop as tool

    @settings(max_examples=300, deadline=None)
    @given(st.text(alphabet=st.characters(min_codepoint=33, max_codepoint=126), min_size=1, max_size=64),
           st.integers(1, 2**63 - 1), st.sampled_from([STOP, CLEAR]), st.floats(0.0, 1e10),
           st.integers(0, 2**31 - 1), st.integers(0, 2**63 - 1), st.booleans(),
           st.one_of(st.none(), st.binary(min_size=16, max_size=100)))
    def check(sender, event_id, command, issued, repeat, latched, active, key):
        c = EstopCommand(sender=sender, event_id=event_id, command=command, issued_s=issued, repeat=repeat)
        assert tool.encode_command(sender, event_id, command, issued, repeat, key) == encode_estop(c, key)
        a = EstopAck(sender=sender, event_id=event_id, command=command, latched=latched, active=int(active))
        assert tool.decode_ack(encode_estop_ack(a, key), key) == (sender, event_id, command, latched, int(active))
        if key is not None:
            assert tool.hmac_sha256(key, sender.encode()) == hmac.new(key, sender.encode(), hashlib.sha256).digest()
            assert tool.decode_ack(encode_estop_ack(a, key), bytes(reversed(key)) + b"x") is None   # forged
            assert tool.decode_ack(encode_estop_ack(a), key) is None                            # unsigned

    check()
    assert tool.decode_ack(encode_estop(_cmd())) is None                 # a command is not an ack
    for junk in (b"", b"\x97" + b"\x04" * 7, b"\x97\x04\x01\xd9", bytes(300)):
        assert tool.decode_ack(junk) is None


def test_each_side_acknowledges_on_zenoh_and_forwards_its_peers_ack_to_the_tool():
    """Tool - slave - master (no routing): the tool hears the master's acknowledgement through the slave."""
    bus = _Bus([("tool", "slave"), ("slave", "master")])
    tool = bus.end("tool")
    m = Estop(bus.end("master"), key=KEY, name="master")
    s = Estop(bus.end("slave"), key=KEY, name="slave")
    _issue(tool, STOP, 77, KEY)
    for k in range(20):
        s.poll(k)
        m.poll(k)
    acks = {}
    for f in tool.drain():
        msg, why = try_decode_any(f, KEY)
        assert why is None
        if type(msg) is EstopAck:
            acks.setdefault(msg.sender, msg)
    assert set(acks) == {"master", "slave"} and all(a.applied and a.active for a in acks.values())
    assert s.acks_forwarded == 1 and m.acks_forwarded == 1    # once each: the echo ends
    assert sum(s.rejects.values()) == sum(m.rejects.values()) == 0   # acks are no bad frames


# ------------------------------------------------------------------------------------------- the local path
class _Sides:
    """Master and slave Estop with real local sockets in ``d``, polled every 0.5 ms from one thread."""

    def __init__(self, d, session="loc1", key=None, roles=("master", "slave")):
        import threading
        self.e = {r: open_side_estop(session, r, None, key, directory=d) for r in roles}
        assert all(not e.warnings for e in self.e.values()), [e.warnings for e in self.e.values()]
        self.tick = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._loop, daemon=True)
        self._t.start()

    def _loop(self):
        while not self._stop.is_set():
            self.tick += 5
            for e in self.e.values():
                e.poll(self.tick)
            time.sleep(0.0005)

    def close(self):
        self._stop.set()
        self._t.join(5)
        for e in self.e.values():
            e.close()


@pytest.fixture
def sock_dir(tmp_path):
    d = tmp_path / "s"          # short: a socket path has at most 107 bytes
    return str(d)


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_local_stop_and_clear_are_applied_and_acknowledged_by_both_sides(sock_dir, key):
    from teleop.estop import CLEAR as T_CLEAR, STOP as T_STOP, issue, report
    sides = _Sides(sock_dir, key=key)
    try:
        assert sorted(r for r, _, _ in find_local_sides("loc1", sock_dir)) == ["master", "slave"]
        assert oct(os.stat(sides.e["slave"].local.path).st_mode & 0o777) == "0o600"
        r1 = issue("loc1", T_STOP, key=key, directory=sock_dir, repeat_s=0.0, wait_s=3.0, zenoh="never")
        assert all(e.latch.active for e in sides.e.values())
        r2 = issue("loc1", T_CLEAR, key=key, directory=sock_dir, repeat_s=0.0, wait_s=3.0, zenoh="never")
        assert not any(e.latch.active for e in sides.e.values())
    finally:
        sides.close()
    for r in (r1, r2):
        assert r["both"] and set(r["sides"]) == {"master", "slave"}, r
        assert all(e["via"] == "local" and e["applied"] and e["ack_ms"] < 1000 for e in r["sides"].values())
        assert report(r, 3.0)[0] == 0 and "applied by both sides" in report(r, 3.0)[1]
    assert [e["active"] for e in r1["sides"].values()] == [True, True]
    for e in sides.e.values():
        ev = e.summary()
        assert [x["kind"] for x in ev["events"]] == ["stop", "clear"] and ev["acks_sent"] >= 2
        assert ev["rejected_by_reason"] == {} and ev["local"]["frames"] >= 2
        # each side forwarded what it applied to the other (which ignored the copy: same id)
        assert ev["forwarded"] == 2 and ev["local"]["peer_sends"] == 2
    assert not os.listdir(sock_dir)          # the sockets and the tool's reply sockets are gone


def test_acknowledged_by_both_only_when_both_applied_it(sock_dir):
    """One side missing, and one side holding a later event: never 'both'; the exit code says so."""
    from teleop.estop import STOP as T_STOP, issue, report
    sides = _Sides(sock_dir, roles=("slave",))
    try:
        r = issue("loc1", T_STOP, directory=sock_dir, repeat_s=0.0, wait_s=0.3, zenoh="never")
        assert not r["both"] and r["acknowledged"] and set(r["sides"]) == {"slave"}
        code, msg = report(r, 0.3)
        assert code == 1 and "master: none" in msg and "no master socket" in msg
        later = time.time_ns() + 10**12                       # a later command applied first
        sides.e["slave"].latch.offer(_cmd(STOP, later), b"x", 0, time.monotonic())
        r = issue("loc1", T_STOP, directory=sock_dir, repeat_s=0.0, wait_s=0.3, zenoh="never")
        assert not r["both"] and not r["sides"]["slave"]["applied"] and r["sides"]["slave"]["latched"] == later
        assert "superseded" in report(r, 0.3)[1]
    finally:
        sides.close()


def test_unsigned_or_forged_local_commands_are_rejected_and_unanswered(sock_dir):
    from teleop.estop import STOP as T_STOP, issue
    sides = _Sides(sock_dir, key=KEY)
    try:
        for k in (None, bytes(reversed(KEY))):
            r = issue("loc1", T_STOP, key=k, directory=sock_dir, repeat_s=0.0, wait_s=0.2, zenoh="never")
            assert r["sides"] == {} and not r["both"]
        assert not any(e.latch.active for e in sides.e.values())
    finally:
        sides.close()
    rej = sides.e["slave"].summary()["rejected_by_reason"]
    assert set(rej) == {"too_short", "bad_signature"} and sides.e["slave"].acks_sent == 0


def test_a_stale_socket_is_replaced_and_reported_not_waited_for(sock_dir):
    """A side killed without removing its socket: the next side of that role removes it; a tool sending to one
    that is still there gets 'connection refused' at once."""
    import socket as so

    from teleop.estop import STOP as T_STOP, issue
    os.makedirs(sock_dir, mode=0o700)
    stale = os.path.join(sock_dir, "loc1.master.999999.sock")
    s = so.socket(so.AF_UNIX, so.SOCK_DGRAM)
    s.bind(stale)
    s.close()                                                  # the file stays, nobody is bound
    r = issue("loc1", T_STOP, directory=sock_dir, repeat_s=0.0, wait_s=0.2, zenoh="never")
    assert "refused" in " ".join(r["local"]["errors"].values()) or "nobody" in " ".join(r["local"]["errors"].values())
    ch = LocalChannel("loc1", "master", sock_dir)
    try:
        assert not os.path.exists(stale) and [p for _, _, p in find_local_sides("loc1", sock_dir)] == [ch.path]
    finally:
        ch.close()
    assert not os.path.exists(ch.path)


def test_the_default_socket_directory_must_be_private(tmp_path, monkeypatch):
    from link.estop import LOCAL_DIR_ENV, local_dir
    monkeypatch.delenv(LOCAL_DIR_ENV, raising=False)
    assert local_dir() == f"/tmp/teleop-estop-{os.geteuid()}"
    monkeypatch.setenv(LOCAL_DIR_ENV, str(tmp_path / "x"))
    assert local_dir() == str(tmp_path / "x") and local_dir(tmp_path / "y") == str(tmp_path / "y")
    e = open_side_estop("loc1", "slave", None, None, directory="/proc/no/such/dir")
    assert e.local is None and "Zenoh only" in e.warnings[0]     # a warning, never an error
    e = open_side_estop("loc1", "slave", None, None, directory=str(tmp_path / ("d" * 120)))
    assert e.local is None and "longer than" in e.warnings[0]


def test_local_poll_cost_when_empty_is_small(sock_dir):
    """The loop polls its local socket every estop_poll_ms: measured ~1-2 us per poll (a poll(0) syscall)."""
    e = open_side_estop("loc1", "slave", None, None, directory=sock_dir)
    try:
        n = 20000
        t0 = time.perf_counter()
        for k in range(n):
            e.poll(k)
        per_poll_us = (time.perf_counter() - t0) / n * 1e6
    finally:
        e.close()
    print(f"estop poll, empty local socket and no Zenoh: {per_poll_us:.2f} us")
    assert per_poll_us < 25.0


def test_a_flood_on_the_local_socket_costs_a_poll_at_most_16_frames(sock_dir):
    import socket as so
    e = open_side_estop("loc1", "slave", None, None, directory=sock_dir)
    s = so.socket(so.AF_UNIX, so.SOCK_DGRAM)
    s.setblocking(False)
    sent = 0
    try:
        for _ in range(200):
            try:
                s.sendto(b"junk junk junk", e.local.path)
                sent += 1
            except BlockingIOError:
                break
        e.poll(0)
        assert e.local_frames == min(sent, 16)
        for k in range(1, 50):
            e.poll(k)
        assert e.local_frames == sent and e.rejects["malformed"] == sent and not e.latch.active
    finally:
        s.close()
        e.close()


def test_tool_fast_path_flags_and_errors(sock_dir, capsys):
    from teleop.estop import main, parse_fast
    o = parse_fast(["--session=s1", "--clear", "--connect", "tcp/h:1", "--connect=tcp/g:2", "--repeat-s", "0",
                    "--json", "--local-dir", "/x"])
    assert (o.session, o.clear, o.connect, o.repeat_s, o.json, o.local_dir) == ("s1", True, ["tcp/h:1", "tcp/g:2"],
                                                                                 0.0, True, "/x")
    assert parse_fast(["--help"]) is None and parse_fast(["--session"]) is None and parse_fast(["x"]) is None
    assert main(["--session", "a/b"]) == 2 and main(["--repeat-s", "-1"]) == 2 and main(["--connect", "no"]) == 2
    assert main(["--bogus"]) == 2                          # argparse's usage error
    capsys.readouterr()
    sides = _Sides(sock_dir)
    try:
        assert main(["--session", "loc1", "--local-dir", sock_dir, "--repeat-s", "0", "--json"]) == 0
    finally:
        sides.close()
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["both"] and out["t_start"] <= out["issued_s"] + 1e-9


def test_the_tool_says_when_it_may_not_raise_itself_and_gives_back_a_callers_policy(monkeypatch):
    from teleop import estop as tool
    before = tool.current_policy()

    def refuse(*a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    w = tool.raise_priority()
    assert "cannot run at SCHED_FIFO 90 (Operation not permitted)" in w and "rtprio" in w
    monkeypatch.undo()
    assert tool.main(["--session", "a/b"]) == 2 and tool.current_policy() == before   # not left at FIFO


def test_the_local_stop_path_imports_no_zenoh_numpy_msgpack_or_link(sock_dir):
    """``python -I -S teleop/estop.py`` (no site, no package): a stop to two local sides needs none of them."""
    sides = _Sides(sock_dir)
    code = ("import runpy, sys, json; ns = runpy.run_path(sys.argv[1], run_name='estop_tool'); "
            "rc = ns['main'](['--session', 'loc1', '--local-dir', sys.argv[2], '--repeat-s', '0', '--json']); "
            "print(json.dumps({'rc': rc, 'mods': sorted(m for m in sys.modules if m.split('.')[0] in "
            "('numpy', 'zenoh', 'msgpack', 'hmac', 'hashlib', 'link', 'common', 'argparse', 'site'))}))")
    try:
        p = subprocess.run([sys.executable, "-I", "-S", "-c", code, str(ph.ROOT / "teleop" / "estop.py"), sock_dir],
                           capture_output=True, text=True, timeout=60)
    finally:
        sides.close()
    lines = p.stdout.strip().splitlines()
    res, tail = json.loads(lines[-2]), json.loads(lines[-1])
    assert tail == {"rc": 0, "mods": []}, p.stdout + p.stderr
    assert res["both"] and res["sent_ms"] < 1000


# ------------------------------------------------------------------------------------------- the stop file
def _wait_for(cond, timeout_s=5.0):
    end = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < end:
        time.sleep(0.001)
    return cond()


def test_the_stop_file_latches_both_sides_and_only_a_clear_releases_them(sock_dir):
    """``: > <dir>/<session>.stop`` stops both sides (events with source "file", latency from the file's
    mtime); removing the file clears nothing; ``teleop estop --clear`` removes it and releases both."""
    from link.estop import stop_command, stop_file_path
    from teleop.estop import CLEAR as T_CLEAR, issue, report
    sides = _Sides(sock_dir)
    path = stop_file_path("loc1", sock_dir)
    try:
        assert stop_command("loc1", sock_dir) == f": > {path}" and not os.path.exists(path)
        t0 = time.monotonic()
        subprocess.run(["bash", "-c", stop_command("loc1", sock_dir)], check=True)
        assert _wait_for(lambda: all(e.latch.active for e in sides.e.values()), 5.0)
        both_ms = (time.monotonic() - t0) * 1e3
        os.unlink(path)                                   # not a clear
        time.sleep(0.05)
        assert all(e.latch.active for e in sides.e.values())
        with open(path, "w"):                              # again, while stopped: nothing changes
            pass
        r = issue("loc1", T_CLEAR, directory=sock_dir, repeat_s=0.0, wait_s=3.0, zenoh="never")
        assert not any(e.latch.active for e in sides.e.values()) and not os.path.exists(path)
        time.sleep(0.05)                                  # the loops' file checks: nothing there any more
        assert not any(e.latch.active for e in sides.e.values())
    finally:
        sides.close()
    assert r["both"] and r["stop_file"]["removed"], r
    assert report(r, 3.0)[0] == 0 and "stop file" in report(r, 3.0)[1]
    for e in sides.e.values():
        ev = e.summary()
        assert [(x["kind"], x["source"]) for x in ev["events"]] == [("stop", "file"), ("clear", "command")], ev
        stop = ev["events"][0]
        assert stop["sender"].startswith("file:") and 0.0 <= stop["latency_ms"] < 5000.0
        assert ev["stop_file"]["path"] == path and not ev["stop_file"]["present_at_start"]
    ids = {e.summary()["events"][0]["event_id"] for e in sides.e.values()}
    assert len(ids) == 1                                 # one stop: the side that saw it first forwarded it
    print(f"measured: stop file to both sides latched {both_ms:.1f} ms (bash -c start-up included)")


def test_a_clear_that_arrives_while_the_stop_file_is_there_is_refused(sock_dir, monkeypatch):
    """The file is a level: a clear sent while it exists (here: the tool is kept from removing it, as when
    the file is written again between the removal and the clear) is refused by both sides, the tool says so
    and exits 1, and the sides hold a stop newer than that clear."""
    from link.estop import stop_file_path
    from teleop import estop as tool
    sides = _Sides(sock_dir)
    path = stop_file_path("loc1", sock_dir)
    try:
        with open(path, "w"):
            pass
        assert _wait_for(lambda: all(e.latch.active for e in sides.e.values()))
        monkeypatch.setattr(tool, "remove_stop_file", lambda s, d=None: {"path": path, "removed": False,
                                                                          "warning": None, "error": None})
        r = tool.issue("loc1", tool.CLEAR, directory=sock_dir, repeat_s=0.0, wait_s=0.5, zenoh="never")
        time.sleep(0.05)
        assert all(e.latch.active for e in sides.e.values())
    finally:
        sides.close()
    code, msg = tool.report(r, 0.5)
    assert code == 1 and not r["both"] and msg.count("refused the clear") == 2, msg
    for e in sides.e.values():
        ev = e.summary()
        kinds = [(x["kind"], x["source"]) for x in ev["events"]]
        assert ("clear_refused", "file") in kinds and ("clear", "command") not in kinds, kinds
        assert e.latch.event_id > r["event_id"] and ev["stop_file"]["clears_refused"] >= 1


def test_a_clear_refused_on_the_stop_files_host_stops_a_peer_elsewhere_again():
    """Sides on two hosts: only the master's host has the stop file. A clear given to the slave (over Zenoh)
    is applied there and forwarded; the master refuses it and sends a newer stop, so both stay stopped.
    Lockstep nodes, estop over an explicit bus (tool - slave - master)."""
    import tempfile

    from link.estop import StopFile, stop_file_path
    d = tempfile.mkdtemp(prefix="tsf-")
    bus = _Bus([("tool", "slave"), ("slave", "master")])
    tool = bus.end("tool")
    p = _Pair(bus, master_stopfile=StopFile("rem1", d))   # the master's host has the directory
    p.run(0, 3000)
    assert not p.m.estop and not p.s.estop
    with open(stop_file_path("rem1", d), "w"):
        pass
    p.run(3000, 3100)                                       # 10 ms
    assert p.m.estop and p.s.estop
    ev_m, ev_s = (n.estop_latch.events for n in (p.m, p.s))
    assert ev_m[0]["source"] == "file" and ev_s[0]["source"] == "file" and ev_m[0]["tick"] - 3000 <= 20
    _issue(tool, CLEAR, time.time_ns())                     # the file is still there
    p.run(3100, 3200)
    assert p.m.estop and p.s.estop, (ev_m, ev_s)
    assert [e["kind"] for e in ev_s] == ["stop", "clear", "stop"] and ev_m[-1]["kind"] == "clear_refused"
    os.unlink(stop_file_path("rem1", d))
    _issue(tool, CLEAR, time.time_ns())
    p.run(3200, 3300)
    assert not p.m.estop and not p.s.estop
    os.rmdir(d)


def test_a_stop_file_left_from_an_earlier_run_starts_the_side_stopped_and_says_so(sock_dir):
    """The stale-file rule: a side that starts while its session's stop file exists starts stopped (its first
    poll), with a warning naming the file, its age and the clear, and ``present_at_start`` in its summary."""
    from link.estop import stop_file_path
    os.makedirs(sock_dir, mode=0o700)
    path = stop_file_path("loc1", sock_dir)
    with open(path, "w"):
        pass
    old = time.time() - 3 * 3600
    os.utime(path, (old, old))
    e = open_side_estop("loc1", "slave", None, None, directory=sock_dir)
    try:
        assert len(e.warnings) == 1 and path in e.warnings[0], e.warnings
        assert "starts STOPPED" in e.warnings[0] and "3.0 h ago" in e.warnings[0] and "--clear" in e.warnings[0]
        assert e.poll(0) and e.latch.active
        ev = e.summary()
        assert ev["stop_file"]["present_at_start"] and ev["events"][0]["tick"] == 0
        assert ev["events"][0]["source"] == "file" and ev["events"][0]["latency_ms"] is None   # hours: no figure
        for k in range(1, 200):                           # stays stopped; the file is not touched
            assert e.poll(k)
        assert os.path.exists(path)
    finally:
        e.close()
    assert os.path.exists(path)                           # a side's end never removes the stop file


@pytest.mark.parametrize("before_boot", [False, True], ids=["1 min old", "older than the boot"])
def test_a_stop_file_from_before_the_sides_clock_began_logs_no_latency(sock_dir, before_boot):
    """A file a minute old gives its age as the latency; one older than CLOCK_MONOTONIC's origin (written
    before the host booted: a fresh CI machine) cannot be placed on the clock and logs none (it once logged the
    time since boot, 314 s, as the stop's latency)."""
    from link.estop import stop_file_path
    os.makedirs(sock_dir, mode=0o700)
    path = stop_file_path("loc2", sock_dir)
    with open(path, "w"):
        pass
    age_s = time.monotonic() + 60.0 if before_boot else 60.0
    old = time.time() - age_s
    os.utime(path, (old, old))
    e = open_side_estop("loc2", "slave", None, None, directory=sock_dir)
    try:
        assert e.poll(0) and e.latch.active
        lat = e.summary()["events"][0]["latency_ms"]
        if before_boot:
            assert lat is None
        else:
            assert lat == pytest.approx(60e3, abs=2e3)
    finally:
        e.close()


def test_a_bad_stop_file_path_gives_a_clear_warning_or_error_and_never_breaks_the_poll(sock_dir, tmp_path, capsys):
    """A directory at the stop path counts as a stop (with a warning); the clear refuses it with one line and
    exit 1 until it is removed; another user's file is ignored and counted; a directory that cannot be used
    is a warning and the side polls the rest."""
    from link.estop import stop_file_path
    from teleop.estop import main
    os.makedirs(sock_dir, mode=0o700)
    path = stop_file_path("loc1", sock_dir)
    os.mkdir(path)
    e = open_side_estop("loc1", "slave", None, None, directory=sock_dir)
    try:
        assert any("is a directory" in w and f"rmdir {path}" in w for w in e.warnings), e.warnings
        assert e.poll(0)
    finally:
        e.close()
    capsys.readouterr()
    assert main(["--clear", "--session", "loc1", "--local-dir", sock_dir, "--wait-s", "0.2", "--repeat-s", "0"]) == 1
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "clear NOT sent" in err and "is a directory" in err, err
    os.rmdir(path)
    if os.geteuid() == 0:                                 # another user's file (chown needs root)
        with open(path, "w"):
            pass
        os.chown(path, 54321, 54321)
        e = open_side_estop("loc1", "slave", None, None, directory=sock_dir)
        try:
            assert any("belongs to uid 54321" in w for w in e.warnings), e.warnings
            assert not any(e.poll(k) for k in range(20))
            assert e.summary()["stop_file"]["foreign_ignored"] >= 1
        finally:
            e.close()
        os.unlink(path)
    not_dir = tmp_path / "plain"
    not_dir.write_text("")
    e = open_side_estop("loc1", "slave", None, None, directory=str(not_dir))
    assert e.local is None and e.stopfile is None
    assert any("no emergency-stop file" in w for w in e.warnings), e.warnings
    assert not any(e.poll(k) for k in range(20))


def test_the_stop_file_check_is_cheap_and_every_fourth_poll(sock_dir):
    """Its cost, measured: one faccessat per check (~1-3 us here), on every 4th poll (2 ms at 0.5 ms)."""
    from link.estop import FILE_EVERY_POLLS, StopFile
    sf = StopFile("loc1", sock_dir)
    n = 20000
    t0 = time.perf_counter()
    for _ in range(n):
        sf.present()
    check_us = (time.perf_counter() - t0) / n * 1e6
    e = open_side_estop("loc1", "slave", None, None, directory=sock_dir)
    try:
        for k in range(400):
            e.poll(k)
        assert e.stopfile.checks == 400 // FILE_EVERY_POLLS == 100
    finally:
        e.close()
    print(f"stop file check (absent): {check_us:.2f} us, every {FILE_EVERY_POLLS} polls")
    assert check_us < 25.0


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
        # the operator starts moving at 8 s (not 2 s), so the stop lands while the slave is at rest however late
        # the sides come up: beside the load harness they started 1.4-4.2 s after the start instant, and a stop
        # landing in motion measures the slave's stopping distance (CI: 20 mrad from 0.4 rad/s), not its hold
        still = ("master.hand.intent.times_s=[0.0, 8.0, 11.0, 14.0, 17.0, 20.0]",)
        s = procs.start_side("slave", tmp_path / "slave", session, listen=ep, start_at=start_at, duration_s=dur,
                             overrides=still)
        time.sleep(0.3)
        m = procs.start_side("master", tmp_path / "master", session, connect=ep, start_at=start_at,
                             duration_s=dur, overrides=still)
        cli = [sys.executable, "-m", "teleop.cli", "estop", "--session", session, "--connect", ep,
               "--repeat-s", "0.5", "--wait-s", "5"]
        # the tool takes 1-2 s to start on a loaded machine: the events' ticks in the summaries say when each
        # command arrived; the stop lasts at least as long as the clear's tool takes to start. The stop is
        # issued once both sides run and are engaged (a side that is not up yet applies it on its first ticks,
        # which the latency below would count: 0.65-2.4 s under the harness)
        while time.monotonic() < start_at + 1.0:
            time.sleep(0.05)
        for role in ("slave", "master"):
            ph.wait_engaged(tmp_path / role, role, min_s=0.5, fraction=0.5, timeout_s=60.0)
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
    assert r1.returncode == 0 and "applied by both sides" in r1.stdout, r1.stdout + r1.stderr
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


@pytest.mark.slow
def test_the_stop_file_stops_both_real_processes_and_clear_releases_them(tmp_path):
    """Real sides: a stop file left there before they start makes both start stopped (said in each log);
    'teleop estop --clear' removes it and releases them; ': > FILE' typed into an already running bash then
    stops both within a generous bound (goal 50 ms under load: bench/estop.py), and a clear releases them."""
    import tempfile

    from link.estop import stop_file_path
    sock_dir = tempfile.mkdtemp(prefix="tsf-")
    env = dict(ph.child_env(tmp_path), TELEOP_ESTOP_DIR=sock_dir)
    procs = ph.Procs(env)
    session = "f" + uuid.uuid4().hex[:10]
    path = stop_file_path(session, sock_dir)
    with open(path, "w"):                                  # left from an earlier run
        pass
    ep = f"tcp/127.0.0.1:{ph.free_port()}"
    start_at = time.monotonic() + 3.5
    clear = [sys.executable, "-m", "teleop.estop", "--clear", "--session", session, "--json", "--repeat-s", "0",
             "--wait-s", "10"]
    shell = None
    try:
        s = procs.start_side("slave", tmp_path / "slave", session, listen=ep, start_at=start_at, duration_s=300)
        m = procs.start_side("master", tmp_path / "master", session, connect=ep, start_at=start_at, duration_s=300)
        shell = subprocess.Popen(["bash", "--norc", "--noprofile"], stdin=subprocess.PIPE, text=True, env=env)
        t_wait = time.monotonic()
        while time.monotonic() < start_at + 1.0 or (
                {r for r, _, _ in find_local_sides(session, sock_dir)} != {"master", "slave"}
                and time.monotonic() - t_wait < 120):
            time.sleep(0.05)
        r1 = subprocess.run(clear, env=env, capture_output=True, text=True, timeout=60, cwd=ph.ROOT)
        time.sleep(1.5)
        t_file = time.monotonic()
        shell.stdin.write(f": > {path}\n")                # the user's open terminal: a builtin, no process
        shell.stdin.flush()
        time.sleep(1.0)
        r2 = subprocess.run(clear, env=env, capture_output=True, text=True, timeout=60, cwd=ph.ROOT)
        time.sleep(2.0)
        for p in (m, s):
            assert p.poll() is None, "a side ended before the test interrupted it"
            p.send_signal(signal.SIGINT)
        for p, out in ((s, tmp_path / "slave"), (m, tmp_path / "master")):
            assert ph.Procs.wait(p, 60) == 0, ph.log_text(out)
    finally:
        if shell is not None:
            shell.stdin.close()
            shell.wait(timeout=10)
        procs.cleanup()
        import shutil
        shutil.rmtree(sock_dir, ignore_errors=True)
    for r in (r1, r2):
        res = json.loads(r.stdout.strip().splitlines()[-1])
        assert r.returncode == 0 and res["both"] and res["stop_file"]["removed"], r.stdout + r.stderr
    applied = {}
    for role in ("master", "slave"):
        assert "starts STOPPED" in ph.log_text(tmp_path / role) and path in ph.log_text(tmp_path / role)
        summ = ph.read_summary(tmp_path / role)
        ev = summ["estop"]["events"]
        assert [(e["kind"], e["source"]) for e in ev] == [("stop", "file"), ("clear", "command"),
                                                          ("stop", "file"), ("clear", "command")], ev
        assert summ["estop"]["stop_file"]["present_at_start"]
        first = summ.get("start", {}).get("first_tick") or 0
        # stopped from its first poll: within 20 ticks the loop ran (its first ticks after start-up are often
        # overruns, integrated as held ticks without a poll: 65 of the first 73 measured), and never out of its
        # safe state before
        rec0 = ph.read_records(tmp_path / role)
        upto = (rec0["tick"] >= first) & (rec0["tick"] <= ev[0]["tick"])
        assert (rec0["timing/held"][upto] == 0).sum() <= 20 + 1, (ev[0], first)
        assert rec0["link/safe"][upto].min() == 1.0, "the side left its safe state before the stop file latched"
        period_ns = int(round(DT * 1e9))
        start_s = -(-int(start_at * 1e9) // period_ns) * period_ns * 1e-9 + (0.5 * DT if role == "slave" else 0.0)
        applied[role] = (start_s + ev[2]["tick"] * DT - t_file) * 1e3
        assert ev[2]["latency_ms"] is not None and ev[2]["latency_ms"] < 1000.0
        rec = ph.read_records(tmp_path / role)
        tick, safe = rec["tick"], rec["link/safe"]
        for a, b in ((ev[0]["tick"], ev[1]["tick"]), (ev[2]["tick"], ev[3]["tick"])):
            during = (tick > a) & (tick < b)
            assert during.sum() > 0.5 * (b - a) and safe[during].all()
        after = (tick > ev[1]["tick"] + 2000) & (tick < ev[2]["tick"])
        assert after.any() and safe[after].mean() < 0.5    # released in between
    print(f"measured: stop file written by a running bash -> applied, ms: {applied}")
    assert 0.0 <= min(applied.values()) and max(applied.values()) < 1000.0   # generous: goal 50 ms under load


# --------------------------------------------------------------------------------------------- under load
def _spawn_from(prio, argv, env, timeout_s=60.0):
    """Run argv from a thread at SCHED_FIFO prio (a shell started with 'chrt -f PRIO'); (t_spawn, proc)."""
    import threading
    box = {}

    def go():
        if prio is not None:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        box["t0"] = time.monotonic()
        box["p"] = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=timeout_s, cwd=ph.ROOT)

    t = threading.Thread(target=go)
    t.start()
    t.join()
    return box["t0"], box["p"]


def _applied_ms(summary, role, event_id, t_spawn, start_at):
    """When the side applied event_id, from the issuing process's spawn (its event tick on the start grid)."""
    period_ns = int(round(DT * 1e9))
    start_s = -(-int(start_at * 1e9) // period_ns) * period_ns * 1e-9 + (0.5 * DT if role == "slave" else 0.0)
    ev = [e for e in summary["estop"]["events"] if e["event_id"] == event_id and e["source"] == "command"]
    return (start_s + ev[0]["tick"] * DT - t_spawn) * 1e3 if ev else None


@pytest.mark.slow
@pytest.mark.skipif(os.geteuid() != 0, reason="the loops need SCHED_FIFO and the tool FIFO 90: root")
@pytest.mark.parametrize("load_harness", [{"factor": 3, "duration_s": 110}], indirect=True)
def test_stop_under_load_is_applied_by_both_sides_fast_and_the_zenoh_path_is_not(tmp_path, load_harness):
    """Issue 9 with generous bounds: loops at FIFO 80 pinned one per CPU, the load harness at 3x. The tool
    started from a shell at FIFO 90 (``python -I -S teleop/estop.py``) and the armed console are applied by
    both sides within 250 ms (goal 50; bench/estop.py measures it precisely) and acknowledged by both; the
    negative control, the same tool over Zenoh only from an ordinary shell (the path issue 9 measured: start-up
    and Zenoh threads at SCHED_OTHER), takes longer than every local stop."""
    import pty
    import tempfile

    sock_dir = tempfile.mkdtemp(prefix="tes-")
    env = dict(ph.child_env(tmp_path), TELEOP_ESTOP_DIR=sock_dir)
    procs = ph.Procs(env)
    session = "l" + uuid.uuid4().hex[:10]
    ep = f"tcp/127.0.0.1:{ph.free_port()}"
    start_at = time.monotonic() + 4.0
    tool = [sys.executable, "-I", "-S", str(ph.ROOT / "teleop" / "estop.py"), "--session", session, "--json",
            "--repeat-s", "0", "--wait-s", "5"]
    local, keys, zenoh = [], [], []
    mfd = None
    try:
        s = procs.start_side("slave", tmp_path / "slave", session, listen=ep, start_at=start_at, duration_s=300)
        m = procs.start_side("master", tmp_path / "master", session, connect=ep, start_at=start_at, duration_s=300)
        mfd, sfd = pty.openpty()
        con = subprocess.Popen([sys.executable, "-m", "teleop.estop", "--console", "--json", "--session", session],
                               stdin=sfd, stdout=subprocess.PIPE, text=True, env=env, cwd=ph.ROOT)
        procs.procs.append(con)
        os.close(sfd)
        assert json.loads(con.stdout.readline())["ready"]
        t_wait = time.monotonic()                       # both sides up (a start-up under load takes seconds)
        while time.monotonic() < start_at + 2.0 or (
                {r for r, _, _ in find_local_sides(session, sock_dir)} != {"master", "slave"}
                and time.monotonic() - t_wait < 120):
            time.sleep(0.05)
        time.sleep(1.0)
        for i in range(5):
            for clear in (False, True):
                t0, p = _spawn_from(90, tool + (["--clear"] if clear else []), env)
                assert p.returncode == 0, p.stdout + p.stderr
                local.append((t0, json.loads(p.stdout.strip().splitlines()[-1])))
                time.sleep(0.3)
        for ch in b"ecec":
            t0 = time.monotonic()
            os.write(mfd, bytes((ch,)))
            keys.append((t0, json.loads(con.stdout.readline())))
            time.sleep(0.3)
        for clear in (False, True):
            t0, p = _spawn_from(None, [sys.executable, "-m", "teleop.estop", "--no-local", "--connect", ep,
                                       "--session", session, "--json", "--repeat-s", "0", "--wait-s", "20"]
                                + (["--clear"] if clear else []), env, timeout_s=120)
            zenoh.append((t0, json.loads(p.stdout.strip().splitlines()[-1])))
            time.sleep(0.3)
        os.write(mfd, b"\x04")
        assert con.wait(timeout=20) == 0
        for p in (m, s):
            assert p.poll() is None, "a side ended before the test interrupted it"
            p.send_signal(signal.SIGINT)
        for p, out in ((s, tmp_path / "slave"), (m, tmp_path / "master")):
            assert ph.Procs.wait(p, 60) == 0, ph.log_text(out)
    finally:
        if mfd is not None:
            os.close(mfd)
        procs.cleanup()
        import shutil
        shutil.rmtree(sock_dir, ignore_errors=True)
    summ = {r: ph.read_summary(tmp_path / r) for r in ("master", "slave")}
    figures = {}
    for name, runs in (("local", local), ("console", keys), ("zenoh", zenoh)):
        worst = []
        for t0, res in runs:
            assert res["both"], (name, res)                      # acknowledged by both = applied by both
            ms = [_applied_ms(summ[r], r, res["event_id"], t0, start_at) for r in ("master", "slave")]
            assert None not in ms, (name, res, summ["slave"]["estop"]["events"])
            worst.append(max(ms))
        figures[name] = worst
    print(f"measured under load ({load_harness.snapshot().get('run_queue', {})}): applied by both sides, ms from "
          f"the spawn / key press: " + "; ".join(f"{k}: max {max(v):.1f}, {', '.join(f'{x:.0f}' for x in v)}"
                                                for k, v in figures.items()))
    assert max(figures["local"]) < 250.0 and max(figures["console"]) < 250.0     # generous: goal 50 ms
    assert min(figures["zenoh"]) > max(figures["local"] + figures["console"])   # the failing path, same load


def test_a_reply_to_a_sender_seen_through_another_mount_goes_to_the_same_name_here(sock_dir):
    """Compose: the host's `teleop estop` binds /tmp/teleop-estop-0/.tool-X.sock, the side in its container
    sees that directory as /estop and receives the host's path as the sender address, which does not exist
    there; the acknowledgement goes to the same name in the side's own directory (measured before the fix: the
    stop applied in both containers 1.4-3.8 ms after the command, but neither acknowledgement came back)."""
    import socket as so

    os.makedirs(sock_dir, mode=0o700)
    ch = LocalChannel("mnt1", "slave", sock_dir)
    tool = so.socket(so.AF_UNIX, so.SOCK_DGRAM)
    tool_path = os.path.join(sock_dir, ".tool-1-abcd.sock")
    tool.bind(tool_path)
    tool.settimeout(2.0)
    try:
        host_view = os.path.join("/host/only/path/teleop-estop-0", os.path.basename(tool_path))
        assert not os.path.exists(host_view)
        assert ch.reply(host_view, b"ack") is True
        assert tool.recv(64) == b"ack"
        # a name that is not in this directory is not invented: the reply fails and is counted
        assert ch.reply("/host/only/path/.tool-2-ffff.sock", b"ack") is False and ch.send_errors == 1
    finally:
        tool.close()
        ch.close()
