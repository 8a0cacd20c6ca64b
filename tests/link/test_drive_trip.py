"""The drive's overspeed and travel trips (common/drive.py): the net under every other guard.

The constructed failing case came from a sweep of the scenario space, not from the issue's list: architecture
b against a 50 N·m/rad wall approached at 2 rad/s, with 10 % of the loop's ticks missed in runs of up to 3-5
ms (``teleop sweep --arch b --delay-ms 0,20,100 --loss 0,0.3 --vary miss.fraction=0.1,0.3,0.5 --vary
miss.run_ms=1,3,5 --vary slave.wall.stiffness=0.5,2,10,50 --vary operator.approach_speed_rad_s=0.5,2``, 432
runs): two runs bounced off the wall harder each time (the reflex in its force mode, a wall 25x stiffer than
the default) until the slave flew off to 14,000-15,000 rad. Neither the watchdog nor the overload supervisor
sees it (the stalls are short and rare); the drive's trip does.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.config import apply_overrides
from common.drive import Drive, DriveParams, TRIP_SPEED_FILTER_S, trip_message
from experiments import lockstep, sweep
from experiments.fused import run_nodes_fused
from link.process import run_faults
from link.scenario import BilateralScenario

KT = 0.01645
DT = 1e-4

#: one of the two runaway points of that sweep (the other: 20 ms, 30 % loss, runs of up to 5 ms); its seed is
#: the sweep's for that point (:func:`experiments.sweep.point_seed`)
RUNAWAY = ("b", 20.0, 0.0, (("miss.fraction", "0.1"), ("miss.run_ms", "3"), ("slave.wall.stiffness", "50"),
                            ("operator.approach_speed_rad_s", "2")))


def _runaway_run(*sets: str):
    arch, delay, loss, case = RUNAWAY
    base = apply_overrides(BilateralScenario(), list(sets)) if sets else BilateralScenario()
    sc = sweep.point_scenario(base, arch, delay, loss, None, case)
    mm, ms = sweep.point_misses(sc, case)
    rec = run_nodes_fused(sc, mm, ms)
    return sc, rec, lockstep.metrics(sc, rec)[0]


def test_without_the_trip_the_stiff_wall_stall_case_runs_away():
    """The constructed failing case: the trip off, the slave leaves for thousands of radians."""
    sc, rec, m = _runaway_run("slave.drive.trip_speed_rad_s=none")
    assert np.max(np.abs(rec["x_s"])) > 100.0            # rad: seen 14,060
    assert not m["drive_tripped"] and not m["stable"]


def test_the_trip_stops_the_runaway_and_the_verdict_names_it():
    sc, rec, m = _runaway_run()
    assert np.max(np.abs(rec["x_s"])) < 1.5               # rad: seen 1.016 (the wall is at 1 rad)
    assert m["drive_tripped"] and 0.0 < m["drive_trip_s"] < sc.duration_s
    assert not m["stable"]
    i = int(round(m["drive_trip_s"] / sc.dt_s))
    assert np.all(rec["trip_s"][i:] == 1.0) and np.all(rec["trip_s"][:i] == 0.0)
    # braked: the slave is at rest soon after the trip (5 ms time constant), wherever it was
    late = rec["x_s"][i + 2000:]
    assert np.ptp(late) < 0.05
    from experiments.verdict import judge
    assert any("drive tripped" in r for r in judge(sc, rec).reasons())


def test_no_trip_over_the_default_sweep_grid_and_the_demo():
    """The trips must not fire in runs that are fine: the default grid (a, b, c at 0-500 ms, 0-30 % loss) peaks at
    12.4 rad/s filtered speed (arch a at 50 ms, an unstable run), stable runs at 1.4 rad/s; the stall and
    stiff-wall grids of this issue's note at 6 rad/s in their stable runs; the scaled PEA scenario's master at
    46 rad/s (its trip is 100)."""
    base = BilateralScenario()
    for arch in ("a", "b", "c"):
        for delay in (0.0, 50.0, 500.0):
            sc = sweep.point_scenario(base, arch, delay, 0.1)
            rec = run_nodes_fused(sc)
            assert not rec["trip_s"].any() and not rec["trip_m"].any(), (arch, delay)
    from link.process import load_scenario
    from teleop.demo import default_scenario_path
    sc = load_scenario(BilateralScenario, str(default_scenario_path()), ["duration_s=10"])
    rec = run_nodes_fused(sc)
    assert not rec["trip_s"].any() and not rec["trip_m"].any()


def _ramp_until_trip(d: Drive, v: float, ticks: int) -> int | None:
    for k in range(ticks):
        if d.guard(v * k * DT, k):
            return k
    return None


def test_overspeed_trip_closed_form():
    """A constant speed v through the 1 ms first-order low-pass reaches the trip speed at the first k with
    v (1 - (1 - a)^(k)) > v_trip, a = dt / (tau + dt) (the first reading only primes the filter)."""
    p = DriveParams(trip_speed_rad_s=30.0)
    d = Drive(p, DT, KT, 10.0)
    a = DT / (TRIP_SPEED_FILTER_S + DT)
    v = 40.0
    k_expected = math.ceil(math.log(1 - 30.0 / v) / math.log(1 - a))     # 15 (14.54 rounded up)
    assert _ramp_until_trip(d, v, 1000) == k_expected
    t = d.trip
    assert t["reason"] == "overspeed" and t["tick"] == k_expected and t["limit"] == 30.0
    assert 30.0 < t["value"] < v
    assert d.guard(0.0, 5000)                                 # latched, even at rest
    assert "overspeed" in trip_message(t) and "30 rad/s" in trip_message(t)
    # just under the trip speed it never trips
    assert _ramp_until_trip(Drive(p, DT, KT, 10.0), 29.9, 5000) is None
    # off, or a device without back-EMF (the PEA): no trip at any speed
    assert _ramp_until_trip(Drive(DriveParams(trip_speed_rad_s=None), DT, KT, 10.0), 1e4, 1000) is None
    assert _ramp_until_trip(Drive(p, DT, None, 150.0), 1e4, 1000) is None


def test_overtravel_trip_and_the_braking_it_applies():
    d = Drive(DriveParams(trip_overtravel_rad=0.5), DT, KT, 10.0, workspace=(-0.2, 1.2))
    assert not d.guard(1.69, 0) and not d.guard(1.69, 1)      # inside workspace + margin
    assert d.guard(1.71, 2)
    assert d.trip["reason"] == "above its workspace" and d.trip["limit"] == pytest.approx(1.7)
    d2 = Drive(DriveParams(trip_overtravel_rad=0.5), DT, KT, 10.0, workspace=(-0.2, 1.2))
    assert d2.guard(-0.71, 0) and d2.trip["reason"] == "below its workspace"
    # no workspace: no travel trip
    assert not Drive(DriveParams(), DT, KT, 10.0).guard(1e3, 0)
    s = d.summary()
    assert s["tripped"]["tick"] == 2 and s["trip_position_rad"] == [pytest.approx(-0.7), pytest.approx(1.7)]


def test_a_tripped_run_is_a_fault_on_the_console():
    summary = {"messages_received": 10, "ticks_logged": 5, "ticks_run": 5,
               "drive": {"tripped": {"reason": "overspeed", "tick": 16377, "t_s": 1.6377, "value": 31.2,
                                     "limit": 30.0, "unit": "rad/s"}}}
    lines = run_faults(summary, 1e-4)
    assert any("drive tripped (overspeed: 31.2 rad/s past its 30 rad/s trip) at t = 1.6377 s" in x for x in lines)


def test_real_processes_a_tripped_slave_brakes_stays_and_says_so(tmp_path, load_harness):
    """Real processes beside the load harness: a slave whose overspeed trip (set to 0.3 rad/s, below the demo's
    approach) fires in the approach brakes from that tick on, stays where it stopped while the master keeps
    pushing, logs every tick, and names the trip in summary.json and its faults (seen by hand: 'drive tripped
    (overspeed: 2.9 rad/s past its 0.3 rad/s trip) at t = 3.0234 s')."""
    import sys
    import uuid
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).parent))
    import proc_helpers as ph
    procs = ph.Procs(ph.child_env(tmp_path))
    try:
        session = "t" + uuid.uuid4().hex[:10]
        ep = f"tcp/127.0.0.1:{ph.free_port()}"
        trip = ["slave.drive.trip_speed_rad_s=0.3"]
        s = procs.start_side("slave", tmp_path / "slave", session, listen=ep, duration_s=6.0, overrides=trip)
        m = procs.start_side("master", tmp_path / "master", session, connect=ep, duration_s=6.0, overrides=trip)
        assert ph.Procs.wait(s, 120) == 0, ph.log_text(tmp_path / "slave")
        assert ph.Procs.wait(m, 60) == 0, ph.log_text(tmp_path / "master")
    finally:
        procs.cleanup()
    summ = ph.read_summary(tmp_path / "slave")
    tr = summ["drive"]["tripped"]
    assert tr is not None and tr["reason"] == "overspeed" and tr["limit"] == 0.3 and abs(tr["value"]) > 0.3
    assert any(f.startswith("drive tripped (overspeed") for f in summ["faults"]), summ["faults"]
    assert summ["ticks_logged"] == summ["ticks_run"]
    rec = ph.read_records(tmp_path / "slave")
    after = rec["tick"] >= tr["tick"] + 1000            # 0.1 s after the trip (the brake's 5 ms time constant)
    assert after.sum() > 10_000
    x = rec["position/true"][after]
    assert np.ptp(x) < 0.01                             # braked and held, while the master kept pushing
    assert np.max(np.abs(rec["force/true"])) <= 1.1 * 0.03
    assert ph.read_summary(tmp_path / "master")["drive"]["tripped"] is None    # the master's own trip is 100
