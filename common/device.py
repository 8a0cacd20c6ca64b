"""The device boundary: what a side reads from its device and writes to it, so that a real device can take the
simulated plant's place.

A side's tick is read -> update -> write. The *read* is the device's position (its encoder, in the side's
position unit) and velocity (what its drive measures, for dynamic braking); the *write* is the actuator's
command (the RE-40's current, A), and the device answers with what it applied (after its own amplifier's
clamp). Everything between, the observers, the law, the drive's watchdog and trips, stays in the side's
compiled step. A :class:`Device` is anything with these members::

    name: str                        # for messages: "RE-40 master (simulated)", "lab slave on /dev/ttyUSB0"
    position_unit, command_unit      # "rad" and "A" for the RE-40 sides: checked against the side's
    command_limit                    # |command| the device accepts (A); the side's current limit must not exceed it
    read(tick) -> DeviceReading      # at the start of the tick: position, velocity
    write(tick, command) -> float    # at the end of the tick: the command; returns the command applied
    close()                          # optional

:class:`DeviceSide` wraps a side (``master.side.MasterSide``, ``slave.side.SlaveSide`` with the RE-40) and its
device: the side's step then runs with the device's reading instead of its simulated encoder, and its command
goes to the device instead of its simulated plant (``P[EXT]``: the step kernels' ``*_device_read`` /
``*_device_write``). The node (link/node.py) drives a ``DeviceSide`` as it drives a side.
:class:`SimulatedDevice` is the side's own simulated plant behind the boundary: a side driven through it runs
bit for bit as the side with its plant built in (``tests/common/test_device.py``).

Bad readings never crash the loop and are never used: a reading that raises, is not a finite number, or lies
outside ``position_limit`` (default 1e4 device units) makes that tick a braking tick (the law does not run,
the drive brakes on the last good velocity, as in the node's overload safe state), is counted
(``bad_readings``) and its first message kept (``first_fault``); an applied command that is not finite counts
the same way and is replaced by the command sent. Real hardware should also have its own watchdog in the
amplifier: a missed tick of the computer holds the device's last command until then.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Protocol, runtime_checkable

from common.params import ConfigError


class DeviceReading(NamedTuple):
    """One reading of a device: ``position`` (the side's position unit, rad for the RE-40) and ``velocity``
    (that unit per second)."""
    position: float
    velocity: float


class DeviceError(Exception):
    """A device that cannot be read or written this tick (raise it from ``read``/``write``; the side brakes)."""


@runtime_checkable
class Device(Protocol):
    name: str
    position_unit: str
    command_unit: str
    command_limit: float

    def read(self, tick: int) -> DeviceReading: ...

    def write(self, tick: int, command: float) -> float: ...


class DeviceBoundary:
    """What a side class offers the boundary (``master.side.MasterSide``, ``slave.side.SlaveSide``):

    * ``DEVICE_SLOTS = (P_EXT, S_X, S_V, S_U)``: the slot of its ``P`` that switches its step kernels to an
      external device, the slots of its ``S`` that take the device's reading (position, velocity), and the
      tuple of ``S`` slots that take the command applied (the first holds the command to write);
    * ``position_unit``, ``current_limit_a``, ``device_reading()`` and ``device_apply(tick, u)`` (its simulated
      plant read and written: what :class:`SimulatedDevice` calls);
    * :meth:`rebuilt`, from the constructor's arguments the class keeps in ``self._args``.
    """

    def rebuilt(self):
        """A new side from the same parameters, at its initial state: the plant of a :class:`SimulatedDevice`
        (a deep copy would not do: the component states are views of ``S``, which a copy makes into separate
        arrays)."""
        return type(self)(*self._args)


class DeviceSide:
    """A side whose device is ``device`` (a :class:`Device`) instead of its built-in simulated plant.

    ``step(tick, peer)`` and ``hold_step(tick, brake)`` are the side's, with the device read before and written
    after; every other attribute is the side's (``x_meas``, ``f_hat``, ``seq``, ``restart_law``, ``drive``,
    ...), and ``state`` / ``contact_force`` / ``hand_force_on_device`` / ``true_force`` / ``place_at`` are the
    device's where it has them (a :class:`SimulatedDevice` has: the truth lives in the device).
    """

    #: what belongs to the device's world, not to the controller: the truth a simulation has, and the simulated
    #: hand a person at the operator page moves (teleop/operator.py)
    _WORLD = ("state", "contact_force", "hand_force_on_device", "true_force", "place_at", "hand_anchor",
              "set_hand_anchor")

    class _Measured:
        """``state`` of a device without a simulated truth: its last good reading."""

        def __init__(self, owner: "DeviceSide") -> None:
            self._o = owner

        @property
        def x(self) -> float:
            return float(self._o.side.S[self._o._s_x])

        @property
        def v(self) -> float:
            return float(self._o.side.S[self._o._s_v])

    def __init__(self, side, device: Device, position_limit: float = 1e4) -> None:
        slots = getattr(type(side), "DEVICE_SLOTS", None)
        if slots is None:
            raise ConfigError(f"{type(side).__name__} has no device boundary (DEVICE_SLOTS)")
        if getattr(side, "pea", False):
            raise ConfigError("the device boundary is built for the RE-40 sides; the PEA slave's sensors "
                              "(strain gauge, load cell) and SMMRC are not behind it yet")
        missing = [m for m in ("name", "position_unit", "command_unit", "command_limit", "read", "write")
                   if not hasattr(device, m)]
        if missing:
            raise ConfigError(f"device {device!r}: not a Device (no {', '.join(missing)}); see common/device.py")
        want_pos, want_cmd = side.position_unit, "A"
        if device.position_unit != want_pos or device.command_unit != want_cmd:
            raise ConfigError(f"device {device.name!r}: reads {device.position_unit!r} and takes "
                              f"{device.command_unit!r}; this side needs {want_pos!r} and {want_cmd!r}")
        lim = float(device.command_limit)
        if not (math.isfinite(lim) and lim > 0.0):
            raise ConfigError(f"device {device.name!r}: command_limit must be a positive number of "
                              f"{device.command_unit}, got {device.command_limit!r}")
        if side.current_limit_a > lim:
            raise ConfigError(f"device {device.name!r}: accepts at most {lim:g} A, but the side's law may "
                              f"command {side.current_limit_a:g} A (lower the plant's current_limit_a)")
        if not (math.isfinite(position_limit) and position_limit > 0.0):
            raise ConfigError(f"position_limit: must be a positive number, got {position_limit!r}")
        self.side, self.device, self.position_limit = side, device, float(position_limit)
        self._p_ext, self._s_x, self._s_v, self._s_u = slots[0], slots[1], slots[2], tuple(slots[3])
        side.P[self._p_ext] = 1.0
        self.bad_readings = 0
        self.bad_writes = 0
        self.first_fault: str | None = None
        # what stands in for a simulation's truth with a real device, made once (the recorder asks every tick)
        self._measured = DeviceSide._Measured(self)
        self._estimate = lambda t: float(side.f_hat)

    def __getattr__(self, name):
        if name.startswith("__") or "side" not in self.__dict__:   # copy/pickle probing a half-made object
            raise AttributeError(name)
        if name in DeviceSide._WORLD:
            world = getattr(self.device, "world", None)
            if world is not None and hasattr(world, name):
                return getattr(world, name)
            # a real device: no truth to record; the reading and the observer's estimate stand in for it
            if name == "state":
                return self._measured
            if name in ("contact_force", "hand_force_on_device", "true_force"):
                return self._estimate
            if name in ("hand_anchor", "set_hand_anchor"):
                raise ConfigError(f"device {self.device.name!r} has no simulated hand to move: the operator page "
                                  f"(--operator-http) drives a simulated master only (--device simulated or none)")
        return getattr(self.side, name)

    def summary(self) -> dict:
        """What the process's summary.json says about the device."""
        return {"name": self.device.name, "bad_readings": self.bad_readings, "bad_writes": self.bad_writes,
                "first_fault": self.first_fault}

    def _fault(self, msg: str) -> None:
        if self.first_fault is None:
            self.first_fault = f"{self.device.name}: {msg}"

    def _read(self, tick: int) -> bool:
        """The device's reading into the side's state; False (and counted) for a bad one."""
        try:
            r = self.device.read(tick)
            x, v = float(r[0]), float(r[1])
        except Exception as e:  # noqa: BLE001 -- a driver's failure, whatever it is, must not stop the loop
            self.bad_readings += 1
            self._fault(f"tick {tick}: read failed: {type(e).__name__}: {e}")
            return False
        if not (math.isfinite(x) and math.isfinite(v)) or abs(x) > self.position_limit:
            self.bad_readings += 1
            self._fault(f"tick {tick}: bad reading position={x!r} {self.device.position_unit}, "
                        f"velocity={v!r} {self.device.position_unit}/s (finite, |position| <= "
                        f"{self.position_limit:g} expected)")
            return False
        S = self.side.S
        S[self._s_x], S[self._s_v] = x, v
        return True

    def _write(self, tick: int) -> None:
        S = self.side.S
        u = float(S[self._s_u[0]])
        try:
            applied = self.device.write(tick, u)
            applied = u if applied is None else float(applied)
        except Exception as e:  # noqa: BLE001 -- a driver's failure, whatever it is, must not stop the loop
            self.bad_writes += 1
            self._fault(f"tick {tick}: write of {u!r} A failed: {type(e).__name__}: {e}")
            return
        if not math.isfinite(applied):
            self.bad_writes += 1
            self._fault(f"tick {tick}: the device says it applied {applied!r} A")
            return
        for i in self._s_u:
            S[i] = applied

    def step(self, tick: int, peer):
        from common.bilateral import PeerSample

        if not self._read(tick):
            # the last good reading stays in S; the law does not run; the drive brakes
            self.side.hold_step(tick, brake=True)
            self._write(tick)
            return PeerSample(self.side.seq, tick, self.side.x_meas, 0.0, self.side.f_hat, 3)
        out = self.side.step(tick, peer)
        self._write(tick)
        return out

    def hold_step(self, tick: int, brake: bool = False) -> None:
        ok = self._read(tick)
        self.side.hold_step(tick, brake=brake or not ok)
        self._write(tick)

    def close(self) -> None:
        close = getattr(self.device, "close", None)
        if callable(close):
            close()


class SimulatedDevice:
    """The side's simulated plant behind the device boundary: ``world`` is a second side built from the same
    parameters, of which only the plant (with the hand or the wall, and the encoder) is used
    (``world.device_reading()`` / ``world.device_apply(tick, u)``). A side driven through it runs bit for bit as
    the side with its plant built in; it is the reference for a real device's driver and the test double of the
    boundary."""

    def __init__(self, world, name: str | None = None) -> None:
        self.world = world
        self.name = name or f"{type(world).__name__} plant (simulated)"
        self.position_unit = world.position_unit
        self.command_unit = "A"
        self.command_limit = float(world.current_limit_a)

    def read(self, tick: int) -> DeviceReading:
        return DeviceReading(*self.world.device_reading())

    def write(self, tick: int, command: float) -> float:
        return self.world.device_apply(tick, command)


def load_device(spec: str, side) -> Device:
    """:func:`device_factory` of ``spec`` called on ``side``."""
    return device_factory(spec)(side)


def device_factory(spec: str):
    """The device ``spec`` names for ``side`` (``teleop-master/-slave --device SPEC``):

    * ``simulated``: :class:`SimulatedDevice` over a copy of the side's own plant (the boundary, tried out);
    * ``MODULE:CALLABLE`` (an importable module) or ``FILE.py:CALLABLE`` (a path): ``CALLABLE(side)`` returns
      the device (it may read the side's parameters: ``side.p``, ``side.dt``, ``side.position_unit``; a
      simulated one builds its plant with ``side.rebuilt()``).

    Returns the callable ``side -> device``, resolved now (the module imported, the file run), so that a spec
    that names nothing fails before a side is built. Raises :class:`ConfigError` naming what is wrong (no such
    module, file or callable; when called: the callable raised)."""
    import importlib
    import importlib.util
    from pathlib import Path

    spec = str(spec).strip()
    if spec == "simulated":
        return lambda side: SimulatedDevice(side.rebuilt())
    where, sep, attr = spec.rpartition(":")
    if not sep or not where or not attr.isidentifier():
        raise ConfigError(f"--device {spec!r}: expected 'simulated', MODULE:CALLABLE or FILE.py:CALLABLE")
    if where.endswith(".py"):
        path = Path(where)
        if not path.is_file():
            raise ConfigError(f"--device {spec!r}: no file {path}")
        mspec = importlib.util.spec_from_file_location(f"teleop_device_{path.stem}", path)
        mod = importlib.util.module_from_spec(mspec)
        try:
            mspec.loader.exec_module(mod)
        except Exception as e:  # noqa: BLE001 -- a user's driver file: whatever it raised, named
            raise ConfigError(f"--device {spec!r}: {path} raised {type(e).__name__}: {e}") from None
    else:
        try:
            mod = importlib.import_module(where)
        except ImportError as e:
            raise ConfigError(f"--device {spec!r}: cannot import {where!r} ({e})") from None
    factory = getattr(mod, attr, None)
    if not callable(factory):
        raise ConfigError(f"--device {spec!r}: {where} has no callable {attr!r}")

    def make(side):
        try:
            return factory(side)
        except Exception as e:  # noqa: BLE001 -- a user's driver: whatever it raised, named
            raise ConfigError(f"--device {spec!r}: {attr}(side) raised {type(e).__name__}: {e}") from None
    return make
