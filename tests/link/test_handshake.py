"""The shared start (link/handshake.py) and the endpoint checks of link/process.py.

Unit tests drive two :class:`Handshake` objects over an in-memory link with a known clock offset and one-way
delay, so the oracle is arithmetic: the master's tick 0, converted from the slave's clock, must land on the
slave's tick 0 in true time within the link's asymmetry (zero here)."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading

import pytest

from link.handshake import Handshake, HandshakeError, decode_hello, encode_hello, first_tick


class World:
    """True time, two clocks (slave = true + offset_s, master = true) and a symmetric delayed link."""

    def __init__(self, offset_s: float, delay_s: float):
        self.t = 100.0
        self.offset = offset_s
        self.delay = delay_s
        self.queues = {"master": [], "slave": []}    # frames in flight to that role: (arrival true time, bytes)

    def clock(self, role):
        return (lambda: self.t + self.offset) if role == "slave" else (lambda: self.t)

    def channel(self, role):
        world = self
        peer = "slave" if role == "master" else "master"

        class Ch:
            def publish(self, frame):
                world.queues[peer].append((world.t + world.delay, frame))

            def drain(self):
                due = [f for t, f in world.queues[role] if t <= world.t]
                world.queues[role] = [(t, f) for t, f in world.queues[role] if t > world.t]
                return due
        return Ch()


def run_pair(world, steps, master_from=0, slave_from=0, dt=0.001):
    hs = {r: Handshake(r, 1000 + i, world.channel(r), lead_s=0.5, clock=world.clock(r))
          for i, r in enumerate(("master", "slave"))}
    for i in range(steps):
        world.t += dt
        for r, start in (("master", master_from), ("slave", slave_from)):
            if i >= start:
                hs[r].step()
    return hs


@pytest.mark.parametrize("offset_s,delay_s", [(0.0, 0.0005), (12345.678, 0.020), (-50.0, 0.25)])
def test_both_sides_agree_on_tick0_in_true_time(offset_s, delay_s):
    world = World(offset_s, delay_s)
    hs = run_pair(world, 3000)
    assert hs["master"].t0 is not None and hs["slave"].t0 is not None
    true_slave = hs["slave"].t0 - offset_s            # slave clock -> true time
    true_master = hs["master"].t0                     # the master's clock is true time
    assert abs(true_master - true_slave) < 1e-3       # symmetric link: exact up to the 1 ms step of this world
    assert hs["master"].rtt == pytest.approx(2 * delay_s, abs=2e-3)


class SlowFirstWorld(World):
    """The master's hellos of the first 0.3 s wait 40 ms on the way to the slave (a relay still starting), then the link is
    symmetric at 0.5 ms: the first round trip's offset is 20 ms off."""

    def channel(self, role):
        world = self
        peer = "slave" if role == "master" else "master"

        class Ch:
            def publish(self, frame):
                slow = role == "master" and world.t < world.t_fast
                world.queues[peer].append((world.t + (0.040 if slow else world.delay), frame))

            def drain(self):
                due = [f for t, f in world.queues[role] if t <= world.t]
                world.queues[role] = [(t, f) for t, f in world.queues[role] if t > world.t]
                return due
        return Ch()


def test_the_master_refines_a_converted_tick0_over_several_round_trips():
    """The constructed failing case (seen through a real relay, twice in this session's full suites: the master
    started 20-24 ms after the slave): converting the slave's tick 0 with its first, lopsided round trip. Kept
    refining with the smallest round trip until tick 0 is 0.3 s away, the master lands on the slave's tick 0
    within the fast link's asymmetry (none here)."""
    world = SlowFirstWorld(12345.678, 0.0005)
    world.t_fast = world.t + 0.3
    hs = {r: Handshake(r, 1000 + i, world.channel(r), lead_s=1.0, clock=world.clock(r))
          for i, r in enumerate(("master", "slave"))}
    first_t0 = final_t0 = None
    for _ in range(1200):                              # 1.2 s of 1 ms steps, tick 0 about 1 s ahead
        world.t += 0.001
        for h in hs.values():
            h.step()
        m = hs["master"]
        if first_t0 is None and m.t0 is not None:
            first_t0 = m.t0
        if final_t0 is None and m.final(m.clock()):   # where wait() returns it
            final_t0 = m.t0
    true_slave = hs["slave"].t0 - world.offset
    assert abs(first_t0 - true_slave) > 0.015          # the first conversion: ~20 ms off (the old behaviour)
    assert final_t0 is not None and hs["master"].round_trips >= 10
    assert abs(final_t0 - true_slave) < 1.5e-3         # refined: the 1 ms step of this world


def test_late_master_adopts_the_running_slave_timeline():
    world = World(7.0, 0.002)
    hs = run_pair(world, 8000, master_from=6000)      # the master comes up 6 s after the slave
    assert hs["slave"].t0 is not None
    true0 = hs["slave"].t0 - 7.0
    assert abs(hs["master"].t0 - true0) < 1e-3
    assert first_tick(hs["master"].t0, world.t, 1e-4) > 0


def test_no_peer_is_one_clear_error():
    world = World(0.0, 0.001)
    h = Handshake("master", 1, world.channel("master"))      # real clock: the timeout is real time
    with pytest.raises(HandshakeError, match="no slave answered within 0.05 s .heard nothing. on session"):
        h.wait(0.05, "on session 'x'")


def test_two_slaves_are_refused():
    class Ch:
        def __init__(self):
            self.frames = [encode_hello("slave", 11, 1.0, None, None, None),
                           encode_hello("slave", 22, 1.0, None, None, None)]

        def publish(self, f):
            pass

        def drain(self):
            out, self.frames = self.frames, [encode_hello("slave", 11, 1.0, None, None, None),
                                             encode_hello("slave", 22, 1.0, None, None, None)]
            return out
    h = Handshake("master", 1, Ch())
    with pytest.raises(HandshakeError, match="two slaves answer on this session"):
        h.wait(2.0, "")


@pytest.mark.parametrize("frame,reason", [(b"\xc1", "malformed"), (b"\x93\x01\x02\x03", "wrong_type_tag"),
                                          (encode_hello("robot", 1, 1.0, None, None, None), "field")])
def test_bad_hellos_are_counted_not_raised(frame, reason):
    with pytest.raises(ValueError, match=reason):
        decode_hello(frame)

    class Ch:
        def publish(self, f):
            pass

        def drain(self):
            return [frame]
    h = Handshake("slave", 1, Ch())
    h.step()
    assert h.rejects == {reason: 1}


def test_listen_port_in_use_is_one_line_and_exit_2(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        p = subprocess.run([sys.executable, "-m", "slave", "--listen", f"tcp/127.0.0.1:{port}", "--rerun", "off",
                            "--no-realtime", "--duration-s", "1", "--out", str(tmp_path / "s")],
                           capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    lines = [x for x in p.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and f"port {port} is already in use" in lines[0] and "Traceback" not in p.stderr


def test_a_side_without_a_peer_exits_3_naming_the_session(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    p = subprocess.run([sys.executable, "-m", "master", "--connect", f"tcp/127.0.0.1:{port}", "--rerun", "off",
                        "--no-realtime", "--session", "lonely", "--wait-peer-s", "2", "--out", str(tmp_path / "m")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 3
    assert "no slave answered within 2 s" in p.stderr and "'lonely'" in p.stderr
    assert (tmp_path / "m" / "summary.json").exists()
