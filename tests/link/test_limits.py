"""Slave workspace and velocity limits (SlaveParams.workspace_*/velocity_limit_*), enforced on the slave side.

Oracles: the limits themselves (the scenario's numbers), not the code under test. The slave is driven by
PeerSamples straight into SlaveSide.step (what the node hands it) and, once, through a Node fed valid but
hostile MasterMsg frames. Stated bounds (measured on this code, 2 s runs, wall out of the way):

* workspace: the RE-40 slave stays within the workspace + 0.01 rad (measured overshoot <= 4 mrad); the PEA
  within + 0.1 um of a 1.3 um workspace (measured <= 0.05 um);
* velocity: the reference follows a trapezoid (velocity limit, acceleration limit = velocity limit / 0.1 s).
  The RE-40 slave's own speed (architectures a, b: the SMPC's velocity-capped manifold, c: the task law's
  position task capped the same way, on the observed velocity, SlaveParams.velocity_limit_device) stays below
  1.1x the limit for every master stream, also through the node (measured <= 1.031x; before the cap
  1.25x/1.77x (a), 1.49x (c) for a master running off beyond the workspace / reversing faster than the
  limit, 0.91x for a hostile stream, 1.14x through the node). The far target's cruise settles at the limit
  (the closed form of the capped manifold). The PEA (reference limit only: its SMPC's sigma is
  no velocity error, see slave/side.py) moves at most 1.1x its limit per tick (measured <= 1.08x).
* contact: the cap never raises the peak contact force (architecture b's reflex is uncapped in force mode).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.bilateral import PeerSample
from common.config import apply_overrides
from common.environment import WallParams, constant
from common.messages import encode_master_fields
from common.params import ConfigError
from common.sides import SlaveParams, pea_slave
from link.node import Node, NodeParams
from link.scenario import BilateralScenario, task_law
from link.transport import InMemoryTransport
from slave.side import SlaveSide, limit_reference

DT = 1e-4
WS = (-0.5, 0.8)          # rad
V_LIM = 1.0               # rad/s
RE40_LIMITS = {"workspace_min_rad": WS[0], "workspace_max_rad": WS[1], "velocity_limit_rad_s": V_LIM}


# ------------------------------------------------------------------------------------------------ pure rule
def test_limit_reference_clamps_and_follows_a_trapezoid():
    inf = float("inf")
    assert limit_reference(2.0, 0.795, 0.005, -0.5, 0.8, 0.01, 0.001)[0] == 0.8       # clamp (within one step)
    x = 0.123456789
    assert limit_reference(x, 0.1234, 0.0, -inf, inf, inf, inf)[0] is x                 # no limit: the same float
    assert limit_reference(x, 0.1234, 0.0, -inf, inf, 1.0, 1.0)[0] is x                 # not binding: the same
    # from rest toward a far target (closed form): the step grows by max_dstep per tick up to max_step, then
    # the reference brakes and stops exactly on the target, never past it
    max_step, max_dstep, target = 0.01, 0.001, 0.5
    r, step, steps = 0.0, 0.0, []
    for _ in range(200):
        r, step = limit_reference(target, r, step, -inf, inf, max_step, max_dstep)
        steps.append(step)
        assert r <= target
    steps = np.asarray(steps)
    assert steps[:10] == pytest.approx(max_dstep * np.arange(1, 11))                  # accelerating
    assert steps.max() == pytest.approx(max_step) and (np.abs(steps) <= max_step + 1e-15).all()
    assert r == target and steps[-1] == 0.0                                           # stopped on it
    moving = np.flatnonzero(steps)
    assert (np.abs(np.diff(steps[:moving[-1] + 1])) <= max_dstep + 1e-12).all()       # bounded acceleration
    # a reversal: moving up at full speed, the target jumps below: the step falls by max_dstep per tick
    r2, s2 = limit_reference(-1.0, 0.3, max_step, -inf, inf, max_step, max_dstep)
    assert s2 == pytest.approx(max_step - max_dstep) and r2 == pytest.approx(0.3 + max_step - max_dstep)


def test_limits_are_validated_and_settable_from_the_scenario():
    with pytest.raises(ConfigError, match="workspace_min_rad"):
        SlaveParams(workspace_min_rad=1.0, workspace_max_rad=0.5)
    with pytest.raises(ConfigError, match="velocity_limit_rad_s"):
        SlaveParams(velocity_limit_rad_s=0.0)
    with pytest.raises(ConfigError, match="pea_velocity_limit_m_s"):
        SlaveParams(pea_velocity_limit_m_s=-1.0)
    with pytest.raises(ConfigError, match="other device"):
        SlaveParams(pea_workspace_max_m=1e-6)                 # an RE-40 slave with a PEA limit
    with pytest.raises(ConfigError, match="other device"):
        pea_slave(workspace_max_rad=0.5)
    with pytest.raises(ConfigError, match="finite"):
        SlaveParams(workspace_max_rad=float("inf"))
    sc = apply_overrides(BilateralScenario(), ["slave.workspace_max_rad=0.8", "slave.velocity_limit_rad_s=2"])
    assert sc.slave.reference_limits() == (-np.inf, 0.8, 2.0)
    assert pea_slave(pea_workspace_max_m=1e-6).reference_limits()[1] == 1e-6


# ------------------------------------------------------------------------------------------- closed loop
def _run_slave(arch: str, sp: SlaveParams, alpha: float, stream, t_s: float = 2.0):
    sc = BilateralScenario(arch=arch, slave=sp, alpha=alpha)
    s = SlaveSide(sp, arch, DT, alpha, task_law(sc, 1) if arch == "c" else None)
    n = int(t_s / DT)
    x, v = np.empty(n), np.empty(n)
    for k in range(n):
        s.step(k, PeerSample(k, max(0, k - 1), stream(k), 0.0, 0.0))
        x[k], v[k] = s.state.x, s.state.v
    return x, v, s


def _streams(scale: float, seed: int = 1):
    rng = np.random.default_rng(seed)
    return {
        "beyond_workspace": lambda k: scale * min(2.0, 2.0 * k * DT),          # ramps to 2.5x the upper limit
        "too_fast": lambda k: scale * 0.6 * np.sin(2 * np.pi * 3.0 * k * DT),   # 11 rad/s peak, reversing
        "hostile": lambda k: float(rng.uniform(-1e4, 1e4)),                     # any valid position, each tick
    }


@pytest.mark.parametrize("arch", ["a", "b", "c"])
@pytest.mark.parametrize("stream", ["beyond_workspace", "too_fast", "hostile"])
def test_re40_slave_stays_in_its_workspace_and_near_its_velocity_limit(arch, stream):
    sp = SlaveParams(wall=WallParams(enabled=False), **RE40_LIMITS)
    x, v, s = _run_slave(arch, sp, 1.0, _streams(1.0)[stream])
    assert WS[0] - 0.01 <= x.min() and x.max() <= WS[1] + 0.01, (x.min(), x.max())
    # measured (2 s runs): a 1.000 / 1.004 / 0.876, b 1.000 / 0.971 / 0.740, c 1.000 / 1.031 / 0.703 (before the
    # device cap, the reference limited alone: a 1.25 / 1.77, b 1.14 / 1.18, c 1.49 / 1.49)
    assert np.abs(v).max() <= 1.1 * V_LIM, np.abs(v).max()
    assert s.reference_limited_ticks > 0.5 * len(x)


@pytest.mark.parametrize("arch", ["a", "c"])
def test_re40_far_target_cruise_settles_at_the_velocity_limit(arch):
    """Closed form: on the capped manifold a far target is approached at v_lim (encoder quantisation aside)."""
    sp = SlaveParams(wall=WallParams(enabled=False), **RE40_LIMITS)
    x, v, s = _run_slave(arch, sp, 1.0, _streams(1.0)["beyond_workspace"])
    cruise = (x > 0.2) & (x < 0.7)
    assert cruise.sum() > 3000
    assert np.median(v[cruise]) == pytest.approx(V_LIM, rel=0.02)
    assert np.abs(v[cruise] - V_LIM).max() <= 0.05 * V_LIM


def test_without_the_device_cap_the_slave_overshoots_its_limit():
    """Negative control: the limited reference alone (velocity_limit_device=False) lets the device run above it."""
    sp = SlaveParams(wall=WallParams(enabled=False), velocity_limit_device=False, **RE40_LIMITS)
    for arch in ("a", "c"):
        _, v, _ = _run_slave(arch, sp, 1.0, _streams(1.0)["too_fast"])
        assert np.abs(v).max() > 1.3 * V_LIM, arch


def test_re40_speed_observer_tracks_the_true_velocity_in_free_motion():
    """Oracle: the simulated rotor's velocity. When trusted, the observer is within 0.05 rad/s of it, where the
    encoder's filtered difference is off by up to 1 rad/s."""
    sp = SlaveParams(wall=WallParams(enabled=False), **RE40_LIMITS)
    s = SlaveSide(sp, "a", DT, 1.0)
    f = _streams(1.0)["too_fast"]
    errs = []
    for k in range(10000):
        v_true = s.state.v                      # the velocity at the instant the encoder is read
        s.step(k, PeerSample(k, max(0, k - 1), f(k), 0.0, 0.0))
        if s.v_hat is not None:
            errs.append(s.v_hat - v_true)
    assert len(errs) > 9000 and np.abs(errs).max() < 0.05


@pytest.mark.parametrize("arch", ["a", "b", "c"])
@pytest.mark.parametrize("stream", ["hold", "too_fast"])
def test_the_device_cap_never_raises_the_contact_force(arch, stream):
    """A wall at 0.1 rad inside the workspace: the device cap does not raise the peak true contact force."""
    f = (lambda k: 0.2) if stream == "hold" else _streams(1.0)["too_fast"]
    peaks = []
    for dev in (False, True):
        sp = SlaveParams(wall=WallParams(position=constant(0.1)), velocity_limit_device=dev, **RE40_LIMITS)
        task = task_law(BilateralScenario(arch=arch, slave=sp), 1) if arch == "c" else None
        s = SlaveSide(sp, arch, DT, 1.0, task)
        peak = 0.0
        for k in range(15000):
            s.step(k, PeerSample(k, max(0, k - 1), f(k), 0.0, 0.0))
            peak = max(peak, s.true_force((k + 1) * DT))
        peaks.append(peak)
    assert peaks[0] > 0.0
    if arch == "b":     # the reflex (uncapped in force mode): the same peak, at its limit
        assert peaks[1] <= peaks[0] * 1.001 and peaks[1] <= 1.02 * sp.force_limit, peaks
    else:               # a: the position loop pushing 0.1 rad into the wall; measured +0.4 % (hold), -26 %
        assert peaks[1] <= peaks[0] * 1.01, peaks


def test_without_limits_the_same_streams_leave_the_workspace():
    """Negative control: the same hostile and too-far masters, no limits set, take the slave out."""
    sp = SlaveParams(wall=WallParams(enabled=False))
    x, v, s = _run_slave("a", sp, 1.0, _streams(1.0)["beyond_workspace"])
    assert x.max() > WS[1] + 0.5 and s.reference_limited_ticks == 0
    x, v, _ = _run_slave("a", sp, 1.0, _streams(1.0)["too_fast"])
    assert np.abs(v).max() > 5 * V_LIM


@pytest.mark.parametrize("stream", ["beyond_workspace", "hostile"])
def test_pea_slave_limits_are_in_metres(stream):
    alpha = 1e-6                                    # m/rad
    ws = (-0.5e-6, 0.8e-6)
    sp = pea_slave(pea_workspace_min_m=ws[0], pea_workspace_max_m=ws[1], pea_velocity_limit_m_s=1e-3)
    sp = dataclasses.replace(sp, wall=dataclasses.replace(sp.wall, enabled=False))
    x, _, s = _run_slave("a", sp, alpha, _streams(1.0)[stream])
    assert ws[0] - 0.1e-6 <= x.min() and x.max() <= ws[1] + 0.1e-6, (x.min(), x.max())
    assert s.reference_limited_ticks > 0


@pytest.mark.parametrize("arch", ["a", "b"])
@pytest.mark.parametrize("stream", ["beyond_workspace", "too_fast", "hostile"])
def test_pea_slave_speed_stays_near_its_velocity_limit(arch, stream):
    """A limit that binds (100 um/s, reached in 1 ms; the strain gauge's noise moves the tip ~3 um/s): the
    PEA's displacement per tick stays within 1.1x the limit. The PEA's velocity at the sampling instants is
    not its speed (its fast pole moves it early in each ZOH step), hence dx/dt."""
    v_lim, ws = 1e-4, (-0.5e-6, 0.8e-6)
    sp = pea_slave(pea_workspace_min_m=ws[0], pea_workspace_max_m=ws[1], pea_velocity_limit_m_s=v_lim,
                   velocity_limit_ramp_s=1e-3)
    sp = dataclasses.replace(sp, wall=dataclasses.replace(sp.wall, enabled=False))
    x, _, s = _run_slave(arch, sp, 1e-4, _streams(1.0)[stream])
    speed = np.abs(np.diff(x)) / DT
    assert speed.max() <= 1.1 * v_lim, speed.max() / v_lim
    assert speed.max() >= 0.9 * v_lim                 # the limit did bind


def test_limits_hold_through_the_node_against_a_hostile_master_stream():
    """Valid MasterMsg frames (accepted by decode and the receiver) with random positions and a jumping
    epoch: the slave's node still keeps the slave inside the workspace and under the speed bound."""
    sp = SlaveParams(wall=WallParams(enabled=False), **RE40_LIMITS)
    side = SlaveSide(sp, "b", DT, 1.0)
    a, b = InMemoryTransport.pair()
    node = Node("slave", side, NodeParams(ramp_ms=1.0), b, DT)
    rng = np.random.default_rng(7)
    n = int(1.5 / DT)
    x, v = np.empty(n), np.empty(n)
    for k in range(n):
        epoch = int(rng.integers(1, 4))                     # a few epochs, interleaved
        a.publish(encode_master_fields("master", epoch, k + 1, k, 1.0, float(rng.uniform(-1e4, 1e4)),
                                       0.0, float(rng.uniform(-1e6, 1e6)), 0))
        node.step(k)
        x[k], v[k] = side.state.x, side.state.v
    assert node.receiver.accepted > n / 4
    assert WS[0] - 0.01 <= x.min() and x.max() <= WS[1] + 0.01
    assert np.abs(v).max() <= 1.1 * V_LIM                   # measured 0.997x (1.14x without the device cap)
