"""Soft start: at start, after an emergency-stop clear and when the peer restarts (a new epoch), the coupling
ramps in over ``node.ramp_ms`` instead of snapping the slave to the master.

Oracle: the issue's goal. With the master 0.5 rad away when the coupling engages and ``ramp_ms`` = 500 ms,
a ramp moves the slave's reference at 1 rad/s: the slave's speed must stay below 2 rad/s (twice that, for its
tracking overshoot). A snap (the negative control: ``ramp_ms`` = 0.1 ms, one tick) drives it much faster, so
each test fails if the ramp is lost. Two link.node.Node loops in lockstep over in-memory transports; the
wall is out of the way (no contact: the speed is the slave's own doing). Architecture c is left out of the
first-contact test: its master couples to a slave position of 0 until the first slave data (the task law
sees no peer as a peer at 0), so it never gets 0.5 rad away while alone.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from common.environment import WallParams, constant, keyframes
from link.estop import CLEAR, STOP, Estop, EstopCommand, encode_estop
from link.node import Node
from link.scenario import BilateralScenario, task_law
from link.transport import InMemoryTransport
from master.side import MasterSide
from slave.side import SlaveSide

DT = 1e-4
OFFSET = 0.5          # rad between master and slave when the coupling engages
V_BOUND = 2.0         # rad/s: twice the ramp's 0.5 rad / 0.5 s
SNAP_RAMP_MS = 0.1    # one tick: no ramp


def _sc(arch, ramp_ms, intent, reengage=0.0):
    """``reengage``: node.reengage_speed_rad_s (0: the time ramp alone, as the ramp tests need)."""
    sc = BilateralScenario(arch=arch)
    hand = dataclasses.replace(sc.master.hand, intent=intent)
    return dataclasses.replace(sc, master=dataclasses.replace(sc.master, hand=hand),
                               slave=dataclasses.replace(sc.slave, wall=WallParams(enabled=False)),
                               node=dataclasses.replace(sc.node, ramp_ms=ramp_ms, reengage_speed_rad_s=reengage))


def _master(sc, transport, estop=None):
    task = task_law(sc, 0) if sc.arch == "c" else None
    return Node("master", MasterSide(sc.master, sc.arch, DT, sc.beta, task), sc.node, transport, DT, estop=estop)


def _slave(sc, transport, estop=None):
    task = task_law(sc, 1) if sc.arch == "c" else None
    return Node("slave", SlaveSide(sc.slave, sc.arch, DT, sc.alpha, task), sc.node, transport, DT, estop=estop)


class _Chan:
    def __init__(self):
        self.peer, self.inbox = None, []

    def publish(self, f):
        self.peer.inbox.append(f)

    def drain(self):
        f, self.inbox = self.inbox, []
        return f


def _estop_pair():
    a, b = _Chan(), _Chan()
    a.peer, b.peer = b, a
    return a, b


def _first_contact(arch, ramp_ms, reengage=0.0, duration_s=1.6, xs=None):
    """The master runs alone for 0.6 s (its hand takes it to 0.5 rad), then the slave starts hearing it."""
    sc = _sc(arch, ramp_ms, constant(OFFSET), reengage)
    tm, ts = InMemoryTransport.pair()
    m, s = _master(sc, tm), _slave(sc, ts)
    v, x_m0 = [], None
    for k in range(int(duration_s / DT)):
        m.step(k)
        if k < int(0.6 / DT):
            ts.drain()                   # nothing reaches the slave yet
        elif x_m0 is None:
            x_m0 = m.side.state.x
        s.step(k)
        v.append(s.side.state.v)
        if xs is not None:
            xs.append(s.side.state.x)
    return np.abs(np.asarray(v)), x_m0, s


@pytest.mark.parametrize("arch", ["a", "b"])
def test_first_contact_ramps_in(arch):
    v, x_m0, s = _first_contact(arch, 500.0)
    assert abs(x_m0 - OFFSET) < 0.05                        # the master really was 0.5 rad away
    assert abs(s.side.state.x - x_m0) < 0.05                 # and the slave got there
    assert v.max() < V_BOUND, v.max()


def test_first_contact_without_the_ramp_snaps():
    v, _, _ = _first_contact("a", SNAP_RAMP_MS)
    assert v.max() > 2 * V_BOUND


REENGAGE = 0.15       # rad/s: node.reengage_speed_rad_s's default
# At these slow speeds the slave's tick-by-tick velocity is dominated by its 2000-count encoder: each time the
# reference crosses a count (3.1 mrad, every 21 ms at 0.15 rad/s) the position loop answers with a short
# velocity spike of ~0.8-0.95 rad/s whatever the cap. What the cap bounds is the speed over a window much longer
# than a count step: 50 ms.
WINDOW_S = 0.05


def _window_speed(x):
    n = int(WINDOW_S / DT)
    x = np.asarray(x)
    return np.abs(x[n:] - x[:-n]).max() / WINDOW_S


@pytest.mark.parametrize("arch", ["a", "b"])
def test_first_contact_rate_limited_without_a_time_ramp(arch):
    """The re-engagement speed cap alone (no time ramp): 0.5 rad closes at REENGAGE, taking 3.3 s."""
    x = []
    _, x_m0, s = _first_contact(arch, SNAP_RAMP_MS, REENGAGE, 4.5, xs=x)
    assert abs(x[-1] - x_m0) < 0.05                          # it got there (0.6 + 3.3 s < 4.5 s)
    assert s._gap == 0.0
    assert _window_speed(x) < 1.5 * REENGAGE, _window_speed(x)
    assert abs(x[int(2.0 / DT)] - REENGAGE * 1.4) < 0.05     # at 2 s: 1.4 s at the cap from 0


def test_first_contact_without_the_cap_or_ramp_snaps():
    x = []
    _first_contact("a", SNAP_RAMP_MS, 0.0, 1.6, xs=x)
    assert _window_speed(x) > 4 * REENGAGE


def _after_estop(arch, ramp_ms):
    """Stopped at 0.2 s; during the stop the operator moves the master by 0.5 rad; cleared at 0.8 s."""
    sc = _sc(arch, ramp_ms, keyframes((0.0, 0.3, 0.4, 100.0), (0.0, 0.0, OFFSET, OFFSET)))
    tm, ts = InMemoryTransport.pair()
    cm, cs = _estop_pair()
    tool = _Chan()
    tool.peer = cs                                   # the tool talks to the slave only
    m, s = _master(sc, tm, Estop(cm)), _slave(sc, ts, Estop(cs))
    v = []
    for k in range(int(1.8 / DT)):
        if k == int(0.2 / DT):
            tool.publish(encode_estop(EstopCommand(sender="t", event_id=1, command=STOP, issued_s=time.monotonic())))
        if k == int(0.8 / DT):
            tool.publish(encode_estop(EstopCommand(sender="t", event_id=2, command=CLEAR, issued_s=time.monotonic())))
        m.step(k)
        s.step(k)
        if k >= int(0.8 / DT):
            v.append(s.side.state.v)
    return np.abs(np.asarray(v)), m, s


@pytest.mark.parametrize("arch", ["b"])
def test_estop_clear_ramps_in(arch):
    v, m, s = _after_estop(arch, 500.0)
    assert [e["kind"] for e in s.summary()["estop"]["events"]] == ["stop", "clear"]
    assert abs(s.side.state.x - m.side.state.x) < 0.05     # re-engaged and tracking
    assert v.max() < V_BOUND, v.max()


def test_estop_clear_without_the_ramp_snaps():
    v, _, _ = _after_estop("a", SNAP_RAMP_MS)
    assert v.max() > 2 * V_BOUND


class _Switch:
    """The slave's transport: hears master A until ``switch`` is set, then master B (no gap)."""

    def __init__(self, a, b):
        self.a, self.b, self.use_b = a, b, False

    def publish(self, f):
        self.a.publish(f)
        self.b.publish(f)

    def drain(self):
        keep, drop = (self.b, self.a) if self.use_b else (self.a, self.b)
        drop.drain()
        return keep.drain()


def _peer_restart(arch, ramp_ms, reengage=0.0, duration_s=1.6, xs=None):
    """Master A (at 0) is replaced at 0.6 s by master B (a new process, new epoch, 0.5 rad away) with no silence
    longer than the watchdog: the slave must re-engage with the ramp."""
    sc_a = _sc(arch, ramp_ms, constant(0.0), reengage)
    sc_b = _sc(arch, ramp_ms, constant(OFFSET), reengage)
    ta_m, ta_s = InMemoryTransport.pair()
    tb_m, tb_s = InMemoryTransport.pair()
    ma, mb = _master(sc_a, ta_m), _master(sc_b, tb_m)
    sw = _Switch(ta_s, tb_s)
    s = _slave(sc_a, sw)
    v = []
    for k in range(int(duration_s / DT)):
        ma.step(k)
        mb.step(k)
        sw.use_b = k >= int(0.6 / DT)
        s.step(k)
        if sw.use_b:
            v.append(s.side.state.v)
            if xs is not None:
                xs.append(s.side.state.x)
    assert mb.epoch != ma.epoch
    return np.abs(np.asarray(v)), s, mb


@pytest.mark.parametrize("arch", ["b"])
def test_peer_restart_with_a_new_epoch_ramps_in(arch):
    v, s, mb = _peer_restart(arch, 500.0)
    assert s.summary()["reengagements_new_epoch"] == 1 and s.safe_entries == 0   # no watchdog expiry
    assert abs(s.side.state.x - mb.side.state.x) < 0.05
    assert v.max() < V_BOUND, v.max()


def test_peer_restart_without_the_ramp_snaps():
    v, _, _ = _peer_restart("a", SNAP_RAMP_MS)
    assert v.max() > 2 * V_BOUND


def test_peer_restart_rate_limited_without_a_time_ramp():
    x = []
    _, s, mb = _peer_restart("b", SNAP_RAMP_MS, reengage=REENGAGE, duration_s=4.5, xs=x)
    assert abs(s.side.state.x - mb.side.state.x) < 0.05
    assert _window_speed(x) < 1.5 * REENGAGE, _window_speed(x)


def test_data_jumping_ahead_re_engages():
    """A long delay that ends at once (the sender's tick jumps ahead of the arrivals by more than the watchdog
    limit: queued samples were skipped) re-engages with the ramp, without a watchdog expiry."""
    sc = _sc("b", 500.0, constant(0.0))
    tm, ts = InMemoryTransport.pair()
    m, s = _master(sc, tm), _slave(sc, ts)
    inner, feed = ts, _Fixed()
    s.transport = feed
    backlog = []
    for k in range(int(1.0 / DT)):
        m.step(k)
        frames = inner.drain()
        if int(0.3 / DT) <= k < int(0.6 / DT):
            backlog.extend(frames)                       # from 0.3 s the link holds frames back ...
            frames = [backlog.pop(0)] if k % 5 == 0 else []   # ... and lets the oldest through at 2 kHz
        elif k == int(0.6 / DT):
            backlog.clear()                              # at 0.6 s the delay ends: the newest arrive at once
        feed.frames = frames
        s.step(k)
    assert s.safe_entries == 0
    assert s.summary()["reengagements_skip_ahead"] == 1


class _Fixed:
    """A transport whose drain returns what the test put in ``frames``; publishing goes nowhere."""

    def __init__(self):
        self.frames = []

    def drain(self):
        f, self.frames = self.frames, []
        return f

    def publish(self, f):
        pass
