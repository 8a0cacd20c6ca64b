"""A device driver for ``teleop-slave --device tests/link/data/flaky_device.py:make`` (tests/link/test_device_process.py):
the side's own simulated plant behind the device boundary, whose encoder returns NaN once, at BAD_TICK."""

import math

from common.device import DeviceReading, SimulatedDevice

BAD_TICK = 30_000        # 3 s into the run: the slave is pushing the wall then


class Flaky(SimulatedDevice):
    def read(self, tick):
        r = super().read(tick)
        return DeviceReading(math.nan, r.velocity) if tick == BAD_TICK else r


def make(side):
    return Flaky(side.rebuilt(), name="flaky test encoder (simulated RE-40)")
