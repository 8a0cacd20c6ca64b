"""The whole-run verdict (experiments/verdict.py, issue 11 part 1).

Synthetic signals first, whose answer is their construction: a decaying sinusoid settles; a constant or a
growing one oscillates, with the amplitude, frequency and onset it was built with; the encoder's quantisation
and the SMC's chattering are not oscillations. Then a synthetic run of the default scenario (a transparent
pair against the 2 N·m/rad wall) with known energy, drag windows and felt stiffness, with and without an
oscillation added after the retract. Then lockstep runs: the constructed failing cases, which the hold-window
rule alone (``bounded and hold_ok``, what ``stable`` was before the verdict) calls stable, and runs known to
settle.
"""

import dataclasses
import math

import numpy as np
import pytest

from common.environment import evaluate_array
from experiments import verdict as vd
from experiments.lockstep import metrics, run
from link.scenario import BilateralScenario
from link.model import LinkParams

DT = 1e-4
COUNT = 2 * math.pi / 2000          # one encoder count (rad)
H_X = 10 * COUNT                    # the position swing threshold (10 counts)


def _t(duration=5.0):
    return np.arange(int(round(duration / DT))) * DT


def _sine(t, t0, amp, f_hz, tau=math.inf):
    """amp e^{-(t - t0)/tau} sin(2 pi f (t - t0)) from t0 on (tau < 0: growing), 0 before."""
    s = t - t0
    env = amp * np.exp(-s / tau) if math.isfinite(tau) else amp * np.ones_like(t)
    return np.where(s >= 0, env * np.sin(2 * math.pi * f_hz * s), 0.0)


# ---- synthetic signals: the oracle is the construction


def test_decaying_sinusoid_settles():
    t = _t()
    y = 0.5 + _sine(t, 1.0, 0.3, 5.0, tau=0.25)          # a ring of 0.3 rad, 5 Hz, 55 % lost a cycle
    eps = vd.episodes(t, y, H_X, "x_s")
    assert eps, "the ring has more than 3 cycles above 10 counts: it is an episode"
    assert all(e.kind == "settling" and not e.oscillating for e in eps)
    assert eps[0].growth_per_cycle == pytest.approx(math.exp(-1 / (5.0 * 0.25)), rel=0.1)


def test_constant_sinusoid_is_a_sustained_oscillation():
    t = _t()
    y = 0.2 * t + _sine(t, 1.5, 0.05, 7.0)                 # on a slow ramp, from 1.5 s to the end
    (e,) = vd.episodes(t, y, H_X, "x_m")
    assert e.oscillating and e.kind == "sustained"
    assert e.amplitude == pytest.approx(0.05, rel=0.05)
    assert e.frequency_hz == pytest.approx(7.0, rel=0.02)
    assert e.start_s == pytest.approx(1.5, abs=1 / 7.0)
    assert e.end_s == pytest.approx(t[-1], abs=1 / 7.0)
    assert e.growth_per_cycle == pytest.approx(1.0, abs=0.02)


def test_growing_sinusoid_is_a_growing_oscillation():
    t = _t()
    y = _sine(t, 1.0, 0.002, 8.0, tau=-0.6)               # from 0.6 count to ~0.6 rad: x1.23 a cycle
    (e,) = vd.episodes(t, y, H_X, "x_s")
    assert e.kind == "growing"
    assert e.growth_per_cycle == pytest.approx(math.exp(1 / (8.0 * 0.6)), rel=0.03)
    assert e.frequency_hz == pytest.approx(8.0, rel=0.02)
    assert e.start_s > 1.0 + 0.6 * math.log(H_X / 2 / 0.002) - 0.2   # found once it exceeds the threshold


def test_short_oscillation_still_going_at_the_end_is_unfinished():
    t = _t()
    y = _sine(t, 4.4, 0.05, 10.0)                          # 6 cycles, cut by the end of the record
    (e,) = vd.episodes(t, y, H_X, "x_m")
    assert e.kind == "unfinished" and e.oscillating


def test_encoder_quantisation_is_not_an_oscillation():
    rng = np.random.default_rng(3)
    t = _t()
    # a push, the SMC's chattering moving the device by up to a count either way, read by the encoder
    true = 0.4 * np.clip(t - 1.0, 0.0, 3.0) + rng.uniform(-COUNT, COUNT, t.size)
    y = np.round(true / COUNT) * COUNT
    y += COUNT * np.sign(np.sin(2 * math.pi * 900 * t))                        # and a 1-count edge dither
    assert vd.episodes(t, y, H_X, "x_m") == []
    assert vd.turning_points(y, H_X).size <= 2


def test_smc_chattering_in_contact_is_not_an_oscillation():
    rng = np.random.default_rng(4)
    t = _t()
    lim = 0.03
    f = lim * (1 + 0.02 * np.sign(np.sin(2 * math.pi * 1000 * t)) + 0.02 * rng.standard_normal(t.size))
    h = vd.FORCE_SWING_OF_LIMIT * lim
    assert vd.episodes(t, f, h, "f_s") == []
    # the same ripple at 30 % of the limit is a sustained oscillation
    f2 = lim * (1 + 0.3 * np.sin(2 * math.pi * 40 * t))
    (e,) = vd.episodes(t, f2, h, "f_s")
    assert e.kind == "sustained" and e.frequency_hz == pytest.approx(40, rel=0.02)


def test_turning_points_of_a_triangle():
    t = _t(1.0)
    y = np.abs(((t * 4) % 2) - 1)                           # triangle 0..1, 2 Hz: extrema every 0.25 s
    tp = vd.turning_points(y, 0.5)
    assert np.allclose(np.diff(t[tp]), 0.25, atol=2 * DT)
    assert vd.turning_points(y, 1.5).size == 0             # larger than any swing: none


def test_port_energy_of_a_spring_and_saturation_stretches():
    x = np.concatenate((np.linspace(0, 0.1, 1001), np.linspace(0.1, 0.0, 1001)))
    e = vd.port_energy(x, 2.0 * x)                          # F = K x on the environment: stored 1/2 K x^2
    assert e[1000] == pytest.approx(0.5 * 2.0 * 0.1 ** 2, rel=1e-9)
    assert e[-1] == pytest.approx(0.0, abs=1e-12)           # given back
    u = np.zeros(10_000)
    u[100:250] = 10.0                                       # 150 ticks at the rail
    u[5000:5010] = -10.0
    frac, longest = vd.saturation(u, -10.0, 10.0, DT)
    assert longest == pytest.approx(0.015) and frac == pytest.approx(160 / 10_000)


def test_thresholds_of_the_default_scenario():
    th = vd.thresholds(BilateralScenario())
    assert th["x_m"] == pytest.approx(H_X) and th["x_s"] == pytest.approx(H_X)
    assert th["f_s"] == pytest.approx(0.015) and th["f_m"] == pytest.approx(0.015)


# ---- a synthetic run of the default scenario


def _synthetic_run(sc, extra=None):
    """A perfectly transparent pair: x_s = x_m = the operator's intent, F_s the wall's spring force, F_m = -F_s."""
    t = _t(sc.duration_s)
    x, _ = evaluate_array(sc.master.hand.intent, t)
    if extra is not None:
        x = x + extra(t)
    k, xw = sc.slave.wall.stiffness, sc.slave.wall.position.offset
    fs = k * np.maximum(x - xw, 0.0)
    z = np.zeros_like(t)
    return {"t": t, "x_m": x, "x_s": x.copy(), "f_m": -fs, "f_s": fs, "u_m": z, "u_s": z}


def test_synthetic_transparent_run_is_stable_with_known_figures():
    sc = BilateralScenario()
    v = vd.judge(sc, _synthetic_run(sc))
    assert v.stable and v.bounded and v.hold_ok and not v.oscillations and not v.saturated_long
    # intent 0 -> 1.25 rad over 1-4 s against the wall at 1 rad: contact from 3.4 s to 6.6 s
    assert v.windows["approach"] == pytest.approx((1.0, 3.4), abs=2e-3)
    assert v.windows["retract"] == pytest.approx((6.6, 9.0), abs=2e-3)
    assert v.drag["approach"] == pytest.approx(0.0, abs=1e-12) and v.drag["retract"] == pytest.approx(0.0, abs=1e-12)
    assert v.felt["felt_stiffness"] == pytest.approx(2.0, rel=1e-6)     # felt = true: transparent
    assert v.felt["felt_stiffness_ratio"] == pytest.approx(1.0, rel=1e-6)
    assert v.felt["felt_force_ratio_hold"] == pytest.approx(1.0, rel=1e-6)
    # the wall is a lossless spring: what the slave put in came back; the master gave the operator exactly
    # what the operator put in: a lossless, passive two-port
    assert v.energy["energy_port_slave"] == pytest.approx(0.0, abs=1e-9)
    assert v.energy["energy_net_out"] == pytest.approx(0.0, abs=1e-9)
    assert v.energy["energy_net_out_max"] == pytest.approx(0.0, abs=1e-9)


def test_synthetic_oscillation_after_the_retract_is_found_where_it_is():
    sc = BilateralScenario()
    rec = _synthetic_run(sc, lambda t: _sine(t, 7.5, 0.1, 5.0))
    v = vd.judge(sc, rec)
    assert v.bounded and v.hold_ok            # what 'stable' used to be: this run passed it
    assert not v.stable
    w = v.worst
    assert w.signal in ("x_m", "x_s") and w.kind == "sustained"
    assert w.amplitude == pytest.approx(0.1, rel=0.05) and w.frequency_hz == pytest.approx(5.0, rel=0.02)
    assert w.start_s == pytest.approx(7.5, abs=0.2) and w.contact_fraction == 0.0
    assert "retract" in w.phase
    m, units = v.metrics()
    assert m["oscillation_signal"] == vd.SIGNALS.index(w.signal)
    assert units["oscillation_amplitude"] == "rad"
    assert all(isinstance(x, bool) or math.isfinite(x) for x in m.values())


def test_long_saturation_fails_the_verdict():
    sc = BilateralScenario()
    rec = _synthetic_run(sc)
    rec["u_s"] = rec["u_s"].copy()
    rec["u_s"][20_000:20_000 + int(vd.SAT_LONG_S / DT)] = sc.slave.plant.current_limit_a
    v = vd.judge(sc, rec)
    assert v.saturated_long and not v.stable
    rec["u_s"][20_000 + 50:20_000 + int(vd.SAT_LONG_S / DT)] = 0.0     # 5 ms: a transient
    assert vd.judge(sc, rec).stable


# ---- lockstep runs


def scenario(arch, delay_ms=0.0, hand=None, trips=False, **kw):
    """The lockstep scenario of these tests. The drives' overspeed and travel trips (common/drive.py) are off
    unless ``trips``: these runs study what the laws themselves do (oscillations, limit cycles, a master let go),
    which a trip would cut short by braking the device (its own tests: tests/link/test_drive_trip.py; with it on,
    see test_a_master_let_go_in_contact_trips_its_drive)."""
    sc = BilateralScenario(arch=arch, to_slave=LinkParams(delay_ms=delay_ms), to_master=LinkParams(delay_ms=delay_ms),
                           **kw)
    if not trips:
        sc = dataclasses.replace(sc, master=dataclasses.replace(sc.master, drive=dataclasses.replace(
            sc.master.drive, trip_speed_rad_s=None)), slave=dataclasses.replace(sc.slave, drive=dataclasses.replace(
                sc.slave.drive, trip_speed_rad_s=None, trip_overtravel_rad=None)))
    if hand is not None:
        k, b = hand
        h = dataclasses.replace(sc.master.hand, stiffness=k, damping=b)
        sc = dataclasses.replace(sc, master=dataclasses.replace(sc.master, hand=h))
    return sc


#: the constructed failing cases: (arch, one-way delay ms, (hand stiffness N·m/rad, damping N·m·s/rad))
SOFT_C_20 = ("c", 20.0, (0.15, 0.005))       # quiet in the hold, growing in free space after the retract
SOFTER_C_20 = ("c", 20.0, (0.3, 0.002))      # quiet in the hold, oscillating before and after it
SOFT_A_0 = ("a", 0.0, (0.1, 0.002))          # the (a): limit cycle in contact

_cache: dict = {}


def _judged(arch, delay_ms=0.0, hand=None):
    key = (arch, delay_ms, hand)
    if key not in _cache:
        sc = scenario(arch, delay_ms, hand)
        rec = run(sc)
        _cache[key] = (sc, rec, vd.judge(sc, rec))
    return _cache[key]


@pytest.mark.parametrize("case", [SOFT_C_20, SOFTER_C_20], ids=["hand0.15", "hand0.3"])
def test_soft_hand_task_based_20ms_oscillates_after_the_retract(case):
    """(c) at 20 ms with a soft, lightly damped hand: quiet in the hold, so the hold-window rule calls it
    stable; in free space after the operator retracts it oscillates at ~20 Hz with tenths of a radian on the
    slave, still going (and with the 0.15 N·m/rad hand growing) when the run ends."""
    sc, rec, v = _judged(*case)
    assert v.bounded and v.hold_ok                      # the old 'stable'
    assert not v.stable
    after = [e for e in v.oscillations if e.start_s >= sc.hold_window_s[1]]
    assert {e.signal for e in after} >= {"x_m", "x_s", "f_m"}
    xs = next(e for e in after if e.signal == "x_s")
    assert xs.contact_fraction < 0.5                    # free space (the wilder one hits the wall now and then)
    assert 15.0 <= xs.frequency_hz <= 30.0
    assert xs.amplitude >= 0.1                          # 6x its threshold and more
    assert xs.end_s >= sc.duration_s - 0.1              # still going when the run ends
    if case == SOFT_C_20:
        assert xs.kind == "growing" and xs.contact_fraction == 0.0 and "retract" in xs.phase
    m, _ = metrics(sc, rec)
    assert m["stable"] is False and m["oscillating"] and m["contact_reentries_in_hold"] <= 2


def test_soft_hand_force_position_limit_cycles_in_contact():
    """(a) at 0 ms with the issue's soft hand (0.1 N·m/rad, 0.002 N·m·s/rad): the hold rule sees it too (26
    re-entries); the verdict adds where, how big and how fast, and the saturated actuators."""
    sc, rec, v = _judged(*SOFT_A_0)
    assert not v.stable and not v.hold_ok
    fs = next(e for e in v.oscillations if e.signal == "f_s")
    assert "hold" in fs.phase and "contact" in fs.phase
    assert fs.amplitude >= sc.slave.force_limit          # the contact force swings by more than the limit
    assert 20.0 <= fs.frequency_hz <= 200.0
    assert v.saturation["master"][0] > 0.01


@pytest.mark.parametrize("arch,delay_ms", [("a", 0.0), ("b", 0.0), ("c", 0.0), ("b", 500.0)])
def test_runs_known_to_settle_are_stable(arch, delay_ms):
    sc, rec, v = _judged(arch, delay_ms)
    assert v.stable, v.reasons()
    assert not v.oscillations and not v.saturated_long
    m, _ = metrics(sc, rec)
    assert m["stable"] is True and m["oscillation_count"] == 0
    assert m["drag_approach"] <= 5e-3                   # the goal at 500 ms holds at every one here
    assert m["approach_end_s"] > m["approach_start_s"] == pytest.approx(1.0)


# ---- the operator letting go (master.hand.release_s): both devices must settle within 1 s


def _released(sc, at_s):
    h = dataclasses.replace(sc.master.hand, release_s=at_s)
    return dataclasses.replace(sc, master=dataclasses.replace(sc.master, hand=h))


@pytest.mark.parametrize("drift_rad_s, settled", [(0.0, True), (0.1, False)])
def test_synthetic_release_settled_only_if_both_devices_come_to_rest(drift_rad_s, settled):
    """A transparent run whose devices, after the hand lets go at 8.5 s (free space), either stop where they
    are or keep creeping at ``drift`` rad/s: 0.1 rad/s moves them 50 mrad from 1 s after the release to the
    end (0.5 s), more than 10 counts (31 mrad); no turning points, so no oscillation rule can see it, only the
    release rule."""
    sc = _released(BilateralScenario(), 8.5)
    run_ = _synthetic_run(sc)
    t = run_["t"]
    after = t >= 8.5
    x_stop = run_["x_m"][np.argmax(after)]
    x = np.where(after, x_stop + drift_rad_s * (t - 8.5), run_["x_m"])
    run_.update(x_m=x, x_s=x.copy())
    v = vd.judge(sc, run_)
    assert not v.oscillations and v.bounded
    assert v.release["judged"] and v.release["settled"] is settled and v.stable is settled
    if settled:
        assert v.release["settle_s"] == pytest.approx(0.0, abs=DT)
    else:
        assert v.release["motion_x_m"] == pytest.approx(0.1 * 0.5, rel=0.01)
        assert any("let go at 8.5 s" in r for r in v.reasons())


def test_release_without_release_s_is_not_judged():
    sc = BilateralScenario()
    v = vd.judge(sc, _synthetic_run(sc))
    assert v.release == {"release_s": None, "settled": True, "judged": False, "settle_s": 0.0, "motion_x_m": 0.0,
                         "motion_x_s": 0.0}


def _thesis_law(sc):
    """The master's SMFC as the thesis has it: no virtual damping (master.virtual_damping_nms_per_rad = 0)."""
    return dataclasses.replace(sc, master=dataclasses.replace(sc.master, virtual_damping_nms_per_rad=0.0))


@pytest.mark.parametrize("arch, at_s", [("a", 2.5), ("b", 2.5), ("b", 5.0)])
def test_letting_go_of_the_thesis_master_runs_away(arch, at_s):
    """The constructed failing case: in (a) and (b) the master renders the slave's force through the SMFC on
    its observer's estimate of the hand's force; once the hand lets go that estimate no longer depends on the
    current (no environment), so the thesis's incremental law keeps whatever current it had (-0.64 A after the
    slave's first contact in (b) at 2.5 s) and the free master accelerates without end, the slave following
    it: thousands of rad by the end of the run. The old verdict called (a) at 2.5 s stable (still finite
    then); the release rule does not."""
    sc = _thesis_law(_released(scenario(arch), at_s))
    v = vd.judge(sc, run(sc))
    assert not v.release["settled"] and not v.stable
    assert max(v.release["motion_x_m"], v.release["motion_x_s"]) > 0.5           # rad: far beyond 31 mrad


_B_FREE = pytest.mark.xfail(strict=True, reason="issue 11: in (b) the damped free master and the slave's reflex "
                                                "keep a 4.6 Hz ring of ~19 mrad after a release in free space")


@pytest.mark.parametrize("arch, at_s", [("a", 2.5), ("a", 8.5), pytest.param("b", 2.5, marks=_B_FREE),
                                        pytest.param("b", 8.5, marks=_B_FREE)])
def test_the_virtual_damper_stops_a_master_let_go_in_free_space(arch, at_s):
    """The default master adds a virtual damper to the rendered force (b_v = J / 0.1 s, 0.06 mN·m on the hand
    at the default approach speed), which closes the free master's loop through its velocity: let go during
    the approach (2.5 s) or after the retract (8.5 s), both devices are at rest within 1 s in (a). In (b) the
    runaway is gone (tens of mrad instead of thousands of rad) but a ring stays (strict xfail)."""
    sc = _released(scenario(arch), at_s)
    v = vd.judge(sc, run(sc))
    assert v.release["judged"] and v.release["settled"] and v.stable, v.reasons()


@pytest.mark.parametrize("arch", ["a", "b"])
def test_letting_go_in_contact_is_bounded_by_the_damper(arch):
    """Let go in the hold (5 s), the rendered wall force pushes the free master back; the thesis's law then
    runs away (tens of thousands of rad: above), the damped master travels back a few tens of rad at most and
    stops. Not settled within 1 s (the strict xfail below keeps that visible), but bounded."""
    sc = _released(scenario(arch), 5.0)
    rec_thesis, rec = run(_thesis_law(sc)), run(sc)
    assert np.max(np.abs(rec_thesis["x_m"])) > 1000.0
    assert np.max(np.abs(rec["x_m"])) < 30.0 and np.max(np.abs(rec["x_s"])) < 30.0


@pytest.mark.xfail(strict=True, reason="issue 11: a master let go in contact is pushed back by the rendered wall "
                                       "force and does not settle within 1 s (10-24 rad of travel)")
@pytest.mark.parametrize("arch", ["a", "b"])
def test_letting_go_in_contact_settles_within_a_second(arch):
    sc = _released(scenario(arch), 5.0)
    v = vd.judge(sc, run(sc))
    assert v.release["settled"], v.reasons()


@pytest.mark.parametrize("arch", ["a", "b"])
def test_a_master_let_go_in_contact_trips_its_drive(arch):
    """The same release in the hold with the trips on (the default): the master, pushed back by the rendered
    wall force, passes its 100 rad/s overspeed trip and its drive brakes it; the verdict names the trip and
    calls the run unstable (the control did not keep it in hand, the safety net did)."""
    sc = _released(scenario(arch, trips=True), 5.0)
    rec = run(sc)
    v = vd.judge(sc, rec)
    assert "master" in v.trips and 5.0 < v.trips["master"] < 6.0, v.trips
    assert not v.stable and any("master's drive tripped" in r for r in v.reasons())
    assert np.max(np.abs(rec["x_m"])) < 30.0


def test_letting_go_in_free_space_settles_in_the_task_based_architecture():
    """(c) has no force loop on the hand: let go during the approach, both devices stop within 1 s (measured:
    at once, within 10 counts) and the run is stable."""
    sc = _released(scenario("c"), 2.5)
    v = vd.judge(sc, run(sc))
    assert v.release["judged"] and v.release["settled"] and v.stable, v.reasons()
    assert v.release["settle_s"] <= vd.RELEASE_SETTLE_S
