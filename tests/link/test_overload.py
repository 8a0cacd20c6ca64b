"""Safe under overload (issue 9): a slave whose loop misses ticks cannot run away or exceed its force limit.

The mechanism, found with injected misses in lockstep (:func:`experiments.lockstep.run_nodes` with
:func:`experiments.lockstep.miss_pattern`, missed ticks handled as the real-time process handles an overrun):
the RE-40 slave's position loop (natural frequency ~170 rad/s) is a sampled loop; an overrun holds its last
command, and a command held for 5-30 ms turns that loop unstable: the rotor is flung, each late step commands
the opposite saturation, which is held again (a runaway to -10^4 rad, current saturated). The fixes: the
drive's command watchdog (common/drive.py: brake after 5 ms of a stale command; it was 1 ms, see below) and
the node's overload supervisor (link/node.py: an overrun longer than 5 ms, more than two overruns past the
drive's timeout within 100 ms, or over 30 % of 100 ms missed, puts the side in its overload safe state: no law runs, the drive brakes; the law restarts from a fresh state once the loop keeps
time for 300 ms, and the peer ramps back in).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from common.config import apply_overrides
from common.drive import DriveParams, stale_output
from common.smc import SMPC, SMPCParams, SMPCState, SlopeParams
from experiments.fused import run_nodes_fused as run_nodes   # lockstep.run_nodes bit for bit (test_fused.py)
from experiments.lockstep import miss_pattern
from link.process import load_scenario
from link.scenario import BilateralScenario
from teleop.demo import default_scenario_path

sys.path.insert(0, str(Path(__file__).parent))   # proc_helpers

LIMIT = 0.03
UNSAFE = ["slave.drive.on_timeout=hold", "master.drive.on_timeout=hold", "node.overload_enter_fraction=1.0",
          "node.overload_max_gap_ms=100000", "node.overload_max_timeouts=1000000",
          "slave.drive.trip_speed_rad_s=none", "master.drive.trip_speed_rad_s=none",
          "slave.drive.trip_overtravel_rad=none"]


def demo(duration_s: float, *sets: str) -> BilateralScenario:
    return load_scenario(BilateralScenario, str(default_scenario_path()), [f"duration_s={duration_s}", *sets])


def slave_run(sc, fraction, run_ticks, seed=1):
    n = int(round(sc.duration_s / sc.dt_s))
    return run_nodes(sc, miss_slave=miss_pattern(n, fraction, run_ticks, seed),
                     miss_master=miss_pattern(n, fraction, run_ticks, seed + 100))


def test_runaway_reproduced_without_the_guards():
    """The constructed failing case: the same misses with the drive holding stale commands and no overload
    supervisor (the behaviour before issue 9) fling the slave far outside its workspace."""
    rec = slave_run(demo(8.0, *UNSAFE), 0.3, (50, 300))
    assert np.max(np.abs(rec["x_s"])) > 10.0            # rad: seen -10^4
    assert np.max(np.abs(rec["f_s"])) > 10 * LIMIT


@pytest.mark.parametrize("fraction,run_ticks", [(0.1, (1, 1)), (0.3, (1, 10)), (0.3, (50, 300)),
                                                (0.5, (1, 200)), (0.05, (100, 500)), (0.5, (100, 1000))])
def test_force_and_workspace_hold_at_any_miss_ratio(fraction, run_ticks):
    sc = demo(8.0)
    rec = slave_run(sc, fraction, run_ticks)
    assert np.all(np.isfinite(rec["x_s"]))
    assert np.max(np.abs(rec["f_s"])) <= 1.1 * LIMIT
    lo, hi = sc.slave.workspace_min_rad, sc.slave.workspace_max_rad
    assert lo <= np.min(rec["x_s"]) and np.max(rec["x_s"]) <= hi
    if run_ticks[1] > 50:                                 # runs past the 5 ms limit: the supervisor acted
        assert np.nanmax(rec["overload_s"]) == 1.0


def test_single_long_overrun_in_contact_recovers():
    """One 20 ms overrun of the slave while it holds the wall: overload safe state, braking, then the law
    restarts and the reflex holds the limit again (before the fix of the re-engagement this ran away)."""
    sc = demo(9.0)
    n = int(round(sc.duration_s / sc.dt_s))
    miss = np.zeros(n, bool)
    miss[60000:60200] = True
    rec = run_nodes(sc, miss_slave=miss)
    over = np.flatnonzero(rec["overload_s"] == 1.0)
    assert over.size and over[0] == 60000 + 50           # the 51st missed tick (60050) is past 5 ms
    assert over[-1] < 60200 + 4000                      # recovered within the 300 ms calm plus the gap
    assert np.max(np.abs(rec["f_s"])) <= 1.1 * LIMIT
    late = rec["f_s"][int(7.8 / sc.dt_s):int(8.0 / sc.dt_s)]
    assert np.all(late > 0.9 * LIMIT)                   # back on the wall at the limit (hold until 8 s)


#: the missed ticks (``timing/held``) of both sides' first 12 s in the 9 runs of issue 9's acceptance campaign
#: (``bench/overload_campaign.py``: 3x load, a live viewer, the compiled core at commit 6aafeaf) whose slave
#: exceeded 1.1x its force limit there (1.12-1.48x, ``peaks``), as (start tick, length) runs per side
CAMPAIGN = Path(__file__).parent / "data" / "overload_campaign_misses.npz"


def _campaign_replays(*sets: str) -> tuple[dict, dict]:
    """Each recorded run's missed ticks replayed in lockstep (the fused compiled driver, which handles a
    missed tick as the process does): the slave's peak force / limit per run, and the peak the real run had."""
    from experiments.fused import run_nodes_fused
    d = np.load(CAMPAIGN)
    sc = demo(12.0, *sets)
    n = int(round(sc.duration_s / sc.dt_s))
    peaks = {}
    for run in map(str, d["runs"]):
        miss = {}
        for side in ("slave", "master"):
            m = np.zeros(n, bool)
            for start, length in zip(d[f"{run}/{side}/start"], d[f"{run}/{side}/length"]):
                m[start:start + length] = True
            miss[side] = m
        rec = run_nodes_fused(sc, miss_master=miss["master"], miss_slave=miss["slave"])
        peaks[run] = float(np.nanmax(np.abs(rec["f_s"])) / LIMIT)
    return peaks, dict(zip(map(str, d["runs"]), map(float, d["peaks"])))


def test_campaign_stalls_with_the_old_1ms_watchdog_exceed_the_limit():
    """The constructed failing case, from the field: with the drive's watchdog at its old 1 ms, the stalls the
    real processes met at 3x load (a 2-4 ms overrun while the reflex holds the wall: the drive brakes, the wall
    pushes the slave back, the law drives it in again) still take the slave past 1.1x its limit. (With the old
    law resume as well the replays gave the real runs' peaks to 4 digits: 1.357 for 1.357, 1.317 for 1.317.)"""
    peaks, real = _campaign_replays("slave.drive.command_timeout_ms=1", "master.drive.command_timeout_ms=1")
    print("replayed peak / limit, 1 ms watchdog:", peaks, "real runs:", real)
    assert sum(p > 1.1 for p in peaks.values()) >= 3, peaks


def test_campaign_stalls_replayed_hold_the_force_limit():
    """The same recorded stalls with the defaults (a stale command held up to 5 ms, the node's overload gap):
    every run holds 1.1x its limit (seen: 1.000x in all 9)."""
    peaks, real = _campaign_replays()
    print("replayed peak / limit:", peaks, "real runs:", real)
    assert max(peaks.values()) <= 1.1, peaks


def test_a_short_timeout_restarts_the_law_from_what_the_drive_applied():
    """A watchdog shorter than the node's overload gap (accepted) braking during a 3.2 ms stall at the wall:
    the law restarts from the braked input instead of resuming its old contact current into a slave the wall
    pushed back (that resume peaked at 1.35x; restarted: 1.05x)."""
    from experiments.fused import run_nodes_fused
    sc = demo(8.0, "slave.drive.command_timeout_ms=1")
    n = int(round(sc.duration_s / sc.dt_s))
    miss = np.zeros(n, bool)
    miss[65000:65032] = True
    rec = run_nodes_fused(sc, miss_slave=miss)
    assert np.max(np.abs(rec["f_s"][65000:70000])) <= 1.1 * LIMIT
    assert np.all(rec["f_s"][72000:78000] > 0.9 * LIMIT)          # back on the wall at the limit


#: the one run of issue 9's 384-run stall grid (``teleop sweep --arch b --delay-ms 0,5,20,100 --loss 0,0.1,0.3
#: --vary node.exchange_every=1,4 --vary miss.fraction=0.05,0.1,0.2,0.3 --vary miss.run_ms=2,3,4,5``) that
#: passed 1.1x the limit: 0 ms, no loss, every-tick exchange, 10 % of ticks missed in runs of up to 5 ms
STALL_GRID_POINT = ("b", 0.0, 0.0, (("node.exchange_every", "1"), ("miss.fraction", "0.1"), ("miss.run_ms", "5")),
                    1851346153)


def _stall_grid_peak(*sets: str) -> float:
    from experiments import sweep
    from experiments.fused import run_nodes_fused
    arch, delay, loss, case, seed = STALL_GRID_POINT
    base = apply_overrides(BilateralScenario(), list(sets)) if sets else BilateralScenario()
    sc = sweep.point_scenario(base, arch, delay, loss, seed, case)
    mm, ms = sweep.point_misses(sc, case)
    rec = run_nodes_fused(sc, mm, ms)
    return float(np.nanmax(np.abs(rec["f_s"])) / sc.slave.force_limit)


def test_a_stall_just_after_entering_force_mode_holds_no_more_than_the_limit_current():
    """The constructed failing case first: without the held-command ceiling, a 4 ms stall right after the
    reflex entered force mode (its current rising 1.62 -> 1.96 A) holds 1.912 A and the slave pushes on into
    the wall: 1.104x the limit (seen). With the ceiling (the current that holds the limit at rest,
    ``force_limit / K_t`` = 1.82 A) the same stall peaks at 1.047x (seen)."""
    without = _stall_grid_peak("slave.drive.hold_ceiling=false")
    with_ceiling = _stall_grid_peak()
    print(f"peak / limit: {without:.4f} without the ceiling, {with_ceiling:.4f} with it")
    assert without > 1.1
    assert with_ceiling <= 1.06


def test_hold_ceiling_caps_only_a_held_command():
    from common.drive import Drive
    kt = 0.01645
    d = Drive(DriveParams(), 1e-4, kt, 10.0)
    d.command(1.912)
    d.ceiling = 0.03 / kt
    assert d.stale(0.5) == pytest.approx(0.03 / kt)          # within the timeout: held, at most the ceiling
    d.command(-3.0)
    assert d.stale(0.5) == pytest.approx(-0.03 / kt)          # either sign
    d.command(1.0)
    assert d.stale(0.5) == 1.0                                # below the ceiling: held as commanded
    assert d.ceiled_ticks == 2 and d.summary()["ticks_held_at_ceiling"] == 2
    for _ in range(60):                                       # past the timeout the watchdog brakes as before
        u = d.stale(0.5)
    assert u == pytest.approx(-kt * 0.5 / 0.1)
    h = Drive(DriveParams(on_timeout="hold"), 1e-4, kt, 10.0)
    h.command(1.912)
    h.ceiling = 0.03 / kt
    assert h.stale(0.5) == 1.912                              # "hold" keeps the stale command (the runaway case)
    d0 = Drive(DriveParams(), 1e-4, kt, 10.0)
    d0.command(5.0)
    assert d0.stale(0.5) == 5.0                               # no ceiling set (0): the full command


def test_stale_output_closed_form():
    p = DriveParams(command_timeout_ms=1.0, brake_resistance_ohm=0.1)
    kt = 0.01645
    assert stale_output(p, 3.0, 10, 10, 50.0, kt, 10.0) == 3.0                    # within the timeout: held
    assert stale_output(p, 3.0, 11, 10, 50.0, kt, 10.0) == pytest.approx(-kt * 50.0 / 0.1)   # back-EMF brake
    assert stale_output(p, 3.0, 11, 10, 1000.0, kt, 10.0) == -10.0               # clamped to the limit
    assert stale_output(DriveParams(on_timeout="coast"), 3.0, 11, 10, 50.0, kt, 10.0) == 0.0
    assert stale_output(DriveParams(on_timeout="hold"), 3.0, 500, 10, 50.0, kt, 10.0) == 3.0
    assert stale_output(p, 90.0, 11, 10, 0.0, None, 150.0) == 0.0                 # a PEA: 0 V


def test_brake_time_constant_matches_physics():
    """Braking alone (no law) slows the RE-40 rotor with time constant J R / K_t^2 (closed form)."""
    from common.plants import DCMotorParams, PlantState, dc_motor
    from common.drive import Drive
    mp = DCMotorParams()
    dt = 1e-4
    plant = dc_motor(mp, dt)
    d = Drive(DriveParams(), dt, mp.torque_constant_nm_per_a, mp.current_limit_a)
    st = PlantState()
    st.v = 5.0
    for _ in range(200):                                  # 20 ms
        plant.step(st, d.stale(st.v))
    tau = mp.inertia_kgm2 * 0.1 / mp.torque_constant_nm_per_a ** 2
    tau_total = 1.0 / (1.0 / tau + mp.viscous_nms_per_rad / mp.inertia_kgm2)
    held_s = DriveParams().command_timeout_ms * 1e-3
    expected = 5.0 * math.exp(-(0.02 - held_s) / tau_total)   # held (at 0 A) until the watchdog fires
    assert st.v == pytest.approx(expected, rel=0.05)


def test_smpc_elapsed_time_derivative():
    """After a gap of n ticks the SMPC's derivative is the error's rate over the real elapsed time: a ramp
    error sampled every tick and one sampled after a 5-tick gap give the same filtered-free derivative."""
    p = SMPCParams(c_per_s=100.0, slope=SlopeParams(kind="none", d0_per_s=150.0), lam=0.03, deriv_cutoff_rad_s=0.0)
    law = SMPC(p, 1.35e-5, 0.01645, 1e-4, -10.0, 10.0)
    a, b = SMPCState(), SMPCState()
    rate = 2.0                                            # rad/s
    for k in range(20):
        law.step(a, rate * k * 1e-4)
    for k in range(15):
        law.step(b, rate * k * 1e-4)
    law.step(b, rate * 19 * 1e-4, n=5)                    # ticks 15..18 missed
    assert b.de == pytest.approx(rate, rel=1e-9) and a.de == pytest.approx(rate, rel=1e-9)


def test_n1_is_the_thesis_law_bit_for_bit():
    p = SMPCParams()
    law = SMPC(p, 1.35e-5, 0.01645, 1e-4, -10.0, 10.0)
    a, b = SMPCState(), SMPCState()
    rng = np.random.default_rng(3)
    for e in rng.normal(0, 0.01, 200):
        assert law.step(a, float(e)) == law.step(b, float(e), n=1)


def test_overload_params_are_checked():
    with pytest.raises(Exception, match="overload_enter_fraction"):
        apply_overrides(BilateralScenario(), ["node.overload_enter_fraction=1.5"])
    with pytest.raises(Exception, match="on_timeout"):
        apply_overrides(BilateralScenario(), ["slave.drive.on_timeout=explode"])


def test_real_processes_a_stopped_slave_brakes_and_recovers(tmp_path, load_harness):
    """Real processes beside the load harness, and a real overrun: the slave process is SIGSTOPped for 40 ms
    while it holds the wall. Its node must see the overrun (overload safe state entered), its contact force
    must stay within 1.1x the limit over the whole run, and every tick must be logged."""
    import os
    import signal
    import time
    import uuid

    import proc_helpers as ph
    procs = ph.Procs(ph.child_env(tmp_path))
    try:
        session = "o" + uuid.uuid4().hex[:10]
        ep = f"tcp/127.0.0.1:{ph.free_port()}"
        s = procs.start_side("slave", tmp_path / "slave", session, listen=ep, duration_s=10.0, overload=True)
        m = procs.start_side("master", tmp_path / "master", session, connect=ep, duration_s=10.0, overload=True)
        t_end = time.monotonic() + 90
        while time.monotonic() < t_end and "tick 0 in" not in ph.log_text(tmp_path / "slave"):
            time.sleep(0.1)
        time.sleep(7.0)                 # tick 0 is 1 s after the handshake; the demo holds the wall at 5-8 s
        os.kill(s.pid, signal.SIGSTOP)
        time.sleep(0.04)
        os.kill(s.pid, signal.SIGCONT)
        assert ph.Procs.wait(s, 120) == 0, ph.log_text(tmp_path / "slave")
        assert ph.Procs.wait(m, 60) == 0, ph.log_text(tmp_path / "master")
    finally:
        procs.cleanup()
    summ = ph.read_summary(tmp_path / "slave")
    assert summ["ticks_logged"] == summ["ticks_run"]
    assert summ["overload"]["entries"] >= 1
    assert max(e["gap_ms"] for e in summ["overload"]["first"]) > 5.0 or summ["overload"]["entries"] > 1
    rec = ph.read_records(tmp_path / "slave")
    assert np.max(np.abs(rec["force/true"])) <= 1.1 * LIMIT
    assert -0.5 <= np.min(rec["position/true"]) and np.max(rec["position/true"]) <= 1.5
