"""The device boundary (common/device.py): a side driven through it runs as the side with its plant built in,
and a device that misbehaves (bad readings, failed writes, wrong units or limits) is named, never used and
never crashes the loop.

Oracles: the sides with their built-in simulated plants (the code the whole suite checks against the thesis),
compared bit for bit with the same sides driven through :class:`SimulatedDevice`; and a scripted test double
whose readings and limits the test chooses.
"""

import math

import numpy as np
import pytest

from common.config import ConfigError, apply_overrides
from common.device import DeviceError, DeviceReading, DeviceSide, SimulatedDevice
from experiments import lockstep
from link.scenario import BilateralScenario
from master.side import MasterSide
from slave.side import SlaveSide

#: the operator's push-hold-retract compressed into 0.6 s, so the slave reaches the wall (sweep tests' SHORT)
SHORT = ["duration_s=0.6", "hold_window_s=[0.3, 0.4]",
         "master.hand.intent.times_s=[0.0, 0.02, 0.25, 0.35, 0.45, 0.6]",
         "master.hand.intent.values=[0.0, 0.0, 1.25, 1.25, 0.0, 0.0]"]


def _same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.parametrize("arch", ["a", "b", "c"])
def test_through_the_boundary_bit_for_bit_with_missed_ticks(arch):
    sc = apply_overrides(BilateralScenario(), SHORT + [f"arch={arch!r}"])
    n = int(round(sc.duration_s / sc.dt_s))
    mm = lockstep.miss_pattern(n, 0.1, (1, 5), seed=3)
    ms = lockstep.miss_pattern(n, 0.1, (1, 5), seed=4)
    built_in = lockstep.run_nodes(sc, mm, ms)
    through = lockstep.run_nodes(sc, mm, ms, devices=True)
    assert np.nanmax(built_in["f_s"]) > 0.01            # it pressed the wall: contact went through the boundary
    assert np.any(mm) and np.any(ms)
    _same(built_in, through)


def _tripping():
    """A fast push with 30 % of the ticks missed in runs of up to 5 ms: the watchdog brakes and the slave's
    drive trips, so the drive's braking, which uses the velocity the device reports, acts."""
    sc = apply_overrides(BilateralScenario(), SHORT + ["arch='b'", "slave.wall.stiffness=50.0",
                                                      "master.hand.intent.times_s=[0.0, 0.02, 0.1, 0.35, 0.45, 0.6]"])
    n = int(round(sc.duration_s / sc.dt_s))
    return sc, lockstep.miss_pattern(n, 0.3, (1, 50), seed=7)


def test_a_braking_and_tripping_drive_bit_for_bit():
    sc, miss = _tripping()
    built_in = lockstep.run_nodes(sc, miss, miss)
    through = lockstep.run_nodes(sc, miss, miss, devices=True)
    assert built_in["trip_s"].max() == 1.0
    _same(built_in, through)


def test_the_comparison_sees_a_device_whose_velocity_is_one_percent_off(monkeypatch):
    """The constructed failing case for the two tests above: a device reporting 1.01x its velocity."""
    sc, miss = _tripping()
    built_in = lockstep.run_nodes(sc, miss, miss)
    true_read = SimulatedDevice.read
    monkeypatch.setattr(SimulatedDevice, "read",
                        lambda self, t: DeviceReading(true_read(self, t)[0], 1.01 * true_read(self, t)[1]))
    off = lockstep.run_nodes(sc, miss, miss, devices=True)
    differ = [k for k in built_in if not np.array_equal(built_in[k], off[k], equal_nan=True)]
    assert {"x_s", "u_s", "x_m"} <= set(differ)


class Scripted:
    """A test double: readings from ``positions`` (one per tick, rad) and a velocity of 0; every command
    kept; ``fail_read`` / ``fail_write``: ticks whose read raises / whose write raises."""

    def __init__(self, positions, command_limit=10.0, fail_read=(), fail_write=(), applied_scale=1.0):
        self.name = "scripted test double"
        self.position_unit, self.command_unit, self.command_limit = "rad", "A", command_limit
        self.positions = list(positions)
        self.fail_read, self.fail_write = set(fail_read), set(fail_write)
        self.applied_scale = applied_scale
        self.commands: list[tuple[int, float]] = []

    def read(self, tick):
        if tick in self.fail_read:
            raise DeviceError("encoder cable unplugged")
        return DeviceReading(self.positions[tick], 0.0)

    def write(self, tick, command):
        if tick in self.fail_write:
            raise DeviceError("amplifier fault")
        self.commands.append((tick, command))
        return command * self.applied_scale


def _slave(arch="a"):
    sc = BilateralScenario()
    return SlaveSide(sc.slave, arch, sc.dt_s, sc.alpha)


def _master():
    sc = BilateralScenario()
    return MasterSide(sc.master, "a", sc.dt_s, sc.beta)


def test_the_law_sees_the_devices_position_and_its_command_goes_to_the_device():
    """The slave at rest while the master sits at 0.1 rad: the position law (3.19) pushes toward +0.1 with a
    positive current, within the drive's limit; the observer reads the applied current the device returned."""
    from common.bilateral import PeerSample

    dev = Scripted([0.0] * 200)
    side = DeviceSide(_slave(), dev)
    for k in range(200):
        side.step(k, PeerSample(k, k, 0.1, 0.0, 0.0))
    ticks, cmds = zip(*dev.commands)
    assert list(ticks) == list(range(200))
    assert max(cmds) > 0.1 and all(abs(c) <= side.current_limit_a + 1e-12 for c in cmds)
    assert side.u == pytest.approx(cmds[-1]) and side.x_meas == 0.0
    assert side.bad_readings == 0 and side.first_fault is None


def test_the_applied_command_is_what_the_observer_uses():
    from common.bilateral import PeerSample

    dev = Scripted([0.0] * 5, applied_scale=0.5)      # an amplifier that delivers half of what it is asked
    side = DeviceSide(_slave(), dev)
    side.step(0, PeerSample(0, 0, 0.1, 0.0, 0.0))
    assert side.u == pytest.approx(0.5 * dev.commands[0][1])


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 2e4])
def test_a_bad_reading_brakes_that_tick_is_counted_and_named(bad):
    from common.bilateral import PeerSample

    pos = [0.0] * 40
    pos[20] = bad
    dev = Scripted(pos)
    side = DeviceSide(_slave(), dev)
    outs = [side.step(k, PeerSample(k, k, 0.1, 0.0, 0.0)) for k in range(40)]
    assert side.bad_readings == 1
    assert "tick 20" in side.first_fault and "bad reading position=" in side.first_fault
    assert outs[20].mode == 3 and outs[19].mode == 0 and outs[21].mode == 0
    assert side.x_meas == 0.0                                         # the bad value never reached the side
    assert all(math.isfinite(c) for _, c in dev.commands)
    # the braking tick: the drive brakes on the last good velocity (0): no current
    assert dict(dev.commands)[20] == 0.0 and dict(dev.commands)[19] != 0.0


def test_a_failing_read_or_write_never_raises_out_of_the_loop():
    from common.bilateral import PeerSample

    dev = Scripted([0.0] * 30, fail_read={5, 6}, fail_write={10})
    side = DeviceSide(_master(), dev)
    for k in range(30):
        side.step(k, PeerSample(k, k, 0.0, 0.01, 0.0)) if k % 3 else side.hold_step(k)
    assert side.bad_readings == 2 and side.bad_writes == 1
    assert "tick 5: read failed: DeviceError: encoder cable unplugged" in side.first_fault
    assert 10 not in dict(dev.commands) and len(dev.commands) == 29


def test_wrong_devices_are_refused_naming_the_problem():
    with pytest.raises(ConfigError, match=r"reads 'm' and takes 'A'; this side needs 'rad' and 'A'"):
        d = Scripted([0.0])
        d.position_unit = "m"
        DeviceSide(_slave(), d)
    with pytest.raises(ConfigError, match=r"accepts at most 1 A, but the side's law may command 10 A"):
        DeviceSide(_slave(), Scripted([0.0], command_limit=1.0))
    with pytest.raises(ConfigError, match=r"command_limit must be a positive number"):
        DeviceSide(_slave(), Scripted([0.0], command_limit=math.nan))
    with pytest.raises(ConfigError, match=r"not a Device \(no read, write\)"):
        class Half:
            name, position_unit, command_unit, command_limit = "half", "rad", "A", 10.0
        DeviceSide(_slave(), Half())
    sc = apply_overrides(BilateralScenario(), ["slave.plant_kind='pea'"])
    pea = SlaveSide(sc.slave, "a", sc.dt_s, sc.alpha)
    with pytest.raises(ConfigError, match="built for the RE-40 sides"):
        DeviceSide(pea, SimulatedDevice(SlaveSide(sc.slave, "a", sc.dt_s, sc.alpha)))


def test_the_simulated_device_reports_the_plants_encoder_and_velocity():
    world = _slave()
    dev = SimulatedDevice(world)
    assert dev.name.endswith("(simulated)") and dev.command_limit == world.current_limit_a
    for k in range(50):
        dev.write(k, 1.0)
    x, v = dev.read(50)
    assert v == world.state.v > 0.0
    assert abs(x - world.state.x) <= 2 * math.pi / world.p.encoder.counts_per_rev    # within one count


def test_load_device_names_what_is_wrong(tmp_path):
    from common.device import load_device

    side = _slave()
    assert isinstance(load_device("simulated", side), SimulatedDevice)
    for spec, msg in (("bogus", "expected 'simulated', MODULE:CALLABLE"), ("nosuchmod:make", "cannot import"),
                      (f"{tmp_path}/none.py:make", "no file"), ("math:nosuch", "math has no callable 'nosuch'"),
                      ("math:1x", "expected 'simulated'")):
        with pytest.raises(ConfigError, match=msg):
            load_device(spec, side)
    bad = tmp_path / "drv.py"
    bad.write_text("def make(side):\n    raise RuntimeError('no USB adapter')\n")
    with pytest.raises(ConfigError, match=r"make\(side\) raised RuntimeError: no USB adapter"):
        load_device(f"{bad}:make", side)
    broken = tmp_path / "broken.py"
    broken.write_text("import nosuchlib\n")
    with pytest.raises(ConfigError, match=r"broken.py raised ModuleNotFoundError"):
        load_device(f"{broken}:make", side)


def test_the_operator_page_moves_the_simulated_hand_and_refuses_a_real_device():
    """A person at the page moves the hand of the device's world (the simulated plant), not the controller's
    unused copy; a device without a simulated hand is refused, naming the flag."""
    from teleop.operator import LiveOperator

    sc = apply_overrides(BilateralScenario(), ["master.hand.intent.kind='constant'"])
    side = DeviceSide(MasterSide(sc.master, "a", sc.dt_s, sc.beta),
                      SimulatedDevice(MasterSide(sc.master, "a", sc.dt_s, sc.beta)))
    op = LiveOperator(side, -1.0, 2.0, speed_rad_s=1.0)
    op.set_target(0.5)
    op.advance(10.0)
    assert side.device.world.hand_anchor == 0.5 and side.side.hand_anchor == 0.0
    with pytest.raises(ConfigError, match="no simulated hand to move.*--operator-http"):
        DeviceSide(_master(), Scripted([0.0])).set_hand_anchor(0.1)


def test_a_driver_raising_anything_is_counted_not_raised():
    """Not only DeviceError: a driver bug (RuntimeError, KeyError, ...) in read or write must not stop the loop."""
    from common.bilateral import PeerSample

    class Buggy(Scripted):
        def read(self, tick):
            if tick == 3:
                raise KeyError("calibration")
            return super().read(tick)

        def write(self, tick, command):
            if tick == 4:
                raise RuntimeError("driver bug")
            return super().write(tick, command)

    dev = Buggy([0.0] * 10)
    side = DeviceSide(_slave(), dev)
    for k in range(10):
        side.step(k, PeerSample(k, k, 0.1, 0.0, 0.0))
    assert side.bad_readings == 1 and side.bad_writes == 1
    assert "tick 3: read failed: KeyError" in side.first_fault


def test_the_process_warm_up_never_copies_a_driver():
    """link/process.py warms a restarted master's placement on a copy: of the side, not of a driver that cannot
    be copied (a serial port)."""
    from link.process import _warm_process_paths

    class Uncopyable(Scripted):
        def __deepcopy__(self, memo):
            raise TypeError("cannot copy an open port")

    _warm_process_paths(DeviceSide(_master(), Uncopyable([0.0])))
    _warm_process_paths(DeviceSide(_master(), SimulatedDevice(_master())))
