"""The servo amplifier (drive) between a side's law and its motor: what it does when its command goes stale.

Beyond the thesis, whose dSpace board ran the loop in hard real time: a Python loop on a general-purpose OS
can miss ticks (an overrun), and while it does the simulated plant moves on with the last command held
(:meth:`slave.side.SlaveSide.hold_step`). Holding a large command for tens of milliseconds is what made the
slave run away under load (issue 9: -381 rad, current saturated at +-10 A): the RE-40's position loop has a
natural frequency near 170 rad/s, so a command held for 30 ms (5 rad of that loop's phase) turns the sampled
loop unstable, and each late step then commands the opposite saturation, which is held again. Real servo
amplifiers guard against exactly this with a command watchdog: a command not refreshed within a set time
disables the output stage, usually with dynamic braking. So does this drive:

* ``command_timeout_ms``: how long a command may be held (the loop missed its update) before the drive acts.
  Default 5 ms, the node's ``overload_max_gap_ms``: a stall the node does not treat as an overload is ridden
  through on the held command, as any sample-and-hold output does, and a longer one brakes while the node's
  overload supervisor stops the law (it restarts afresh, with the peer ramped back in, once the loop keeps
  time). It was 1 ms, and that gap between the two was the hazard issue 9's campaign found at 3x load: a 2-4
  ms stall while the reflex held the wall at 1.0x its limit made the drive brake, the wall pushed the
  unpowered slave back, and the law, resuming, drove it into the wall again at 1.12-1.48x (9 of 16 runs;
  the runs' recorded missed ticks replayed in lockstep reproduce each peak to 4 digits, and with 5 ms
  every replay peaks at 1.000x: ``tests/link/test_overload.py``). A shorter timeout is accepted; then
  the side's law restarts from what the drive applied whenever the watchdog acted
  (:func:`slave.side.slave_restart_law_k`);
* the **held-command ceiling**: a law may set, with each command, the largest magnitude the drive may hold
  for it while the loop is away (a servo drive's torque-limit register). The slave's reflex (architecture b)
  sets it in its force modes to the current that holds its force limit against the wall at rest
  (``force_limit / K_t``, 1.82 A for the RE-40 at 30 mN·m): a stall shorter than the timeout then rides
  through on the held command, but never on more than that current. Without it one lockstep run of issue 9's
  384-run stall grid peaked at 1.104x the limit: the reflex had just entered force mode with its current
  rising (1.62 -> 1.96 A), a 4-ms stall held 1.912 A and the slave kept pushing into the wall; with the
  ceiling it peaks at 1.047x. 0 = no ceiling (position modes, the master, the PEA); ``hold`` ignores it (it
  reproduces the runaway); ``hold_ceiling = false`` turns it off;
* ``on_timeout``:
  - ``"brake"`` (default): dynamic braking. For the RE-40 the winding is shorted through
    ``brake_resistance_ohm``: the back-EMF drives the current ``i = -K_t v / R`` (``K_t`` = the back-EMF
    constant in SI), clamped to the current limit, which stops the rotor with time constant
    ``J R / K_t^2`` (about 5 ms for Table A.1 with the default 0.1 ohm; Table A.1 gives no terminal
    resistance, so this is an assumption, stated). For the PEA the amplifier's output goes to 0 V (the stack
    retracts from its load).
  - ``"coast"``: the output stage is disabled (zero current / 0 V), nothing brakes.
  - ``"hold"``: the command is held however long the loop is late (the behaviour before this drive existed;
    kept to reproduce the runaway, never a default).

* the **trips** (RE-40 only; a piezo stack's travel is microns): the drive's own overspeed and travel
  protection, checked on every tick whether or not the loop ran, on the encoder (its speed through a 1 ms
  low-pass; one count a tick is 31 rad/s raw). Past ``trip_speed_rad_s`` (slave 30, master 100 rad/s), or
  with a slave workspace set, ``trip_overtravel_rad`` outside it, the drive latches and brakes (dynamic
  braking, as above) until the process ends, whatever it is commanded; summary.json's ``drive.tripped`` and
  the console say why and when, and the sweep's verdict calls such a run unstable. The case that asked for it:
  architecture b against a 50 N·m/rad wall (25x the default) approached at 2 rad/s, 10 % of ticks missed in
  runs of up to 3-5 ms: the reflex bounced off the wall harder each time until the slave flew off to 15,000
  rad; with the trip it stops at 1.016 rad (``tests/link/test_drive_trip.py``). The defaults sit above
  every run that is fine: the default sweep grid peaks at 12.4 rad/s (an unstable run of a), stable runs of
  the stall and stiff-wall grids at 6 rad/s, the scaled PEA scenario's master at 46 rad/s. The trip bounds
  the travel, not the force: the impacts before it (1.7-34x the force limit there) are the control's to
  prevent (issue 11).

When the loop comes back, the law resumes from what the motor actually got (``u_{k-1}`` = the applied input:
the bumpless rule of DESIGN "Known traps"), with its derivatives taken over the real time elapsed
(``n`` ticks, :meth:`common.smc.SMPC.step`).

:func:`stale_output` is the pure step: the input the drive applies on a tick without a fresh command.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from common.jit import kernel
from common.params import Params, param

ON_TIMEOUT = ("brake", "coast", "hold")


@dataclasses.dataclass(frozen=True)
class DriveParams(Params):
    """A side's servo amplifier: its command watchdog and what it does when it fires (module docstring)."""

    command_timeout_ms: float = param(5.0, unit="ms",
                                      help="a command held longer than this (the loop missed its updates) "
                                           "makes the drive act per on_timeout (default: the node's "
                                           "overload_max_gap_ms, see common/drive.py)",
                                      min=0.0, min_exclusive=True)
    on_timeout: str = param("brake", choices=ON_TIMEOUT,
                            help="brake: dynamic braking (RE-40) / 0 V (PEA); coast: output off; hold: keep "
                                 "the stale command (unsafe; reproduces the runaway)")
    hold_ceiling: bool = param(True, help="a law may cap what a stall holds (the slave's reflex in a force "
                                          "mode: the current that holds its force limit at rest; see "
                                          "common/drive.py); false: the full command is held")
    trip_speed_rad_s: float | None = param(30.0, unit="rad/s",
                                           help="RE-40 overspeed trip: the encoder's speed (1 ms low-pass) "
                                                "past this brakes the motor and latches until the process "
                                                "ends (none = off; see common/drive.py)",
                                           min=0.0, min_exclusive=True)
    trip_overtravel_rad: float | None = param(0.5, unit="rad",
                                              help="RE-40 slave with a workspace: the encoder reading this far "
                                                   "outside workspace_min_rad..workspace_max_rad trips the "
                                                   "drive as overspeed does (none = off)",
                                              min=0.0)
    brake_resistance_ohm: float = param(0.1, unit="ohm",
                                        help="RE-40 dynamic braking: winding plus braking-circuit resistance "
                                             "(not in Table A.1; 0.1 ohm stops the rotor in ~5 ms)",
                                        min=0.0, min_exclusive=True)

    def timeout_ticks(self, dt_s: float) -> int:
        """Held ticks the drive tolerates before acting (at least one)."""
        return max(1, int(round(self.command_timeout_ms * 1e-3 / dt_s)))


#: P layout of a :class:`Drive` (``Drive.P``) and S layout (``Drive.S``)
DR_TIMEOUT, DR_ON_TIMEOUT, DR_R, DR_HAS_EMF, DR_EMF, DR_LIMIT, DR_CEIL_ON, DR_DT, DR_VF_A, DR_TRIP_V, DR_TRIP_LO, \
    DR_TRIP_HI = range(12)
DR_P_SIZE = 12
# DR_LAST < 0: no step yet; DR_CEIL: the held-command ceiling the law set with its last command (0: none);
# DR_CEILED: held ticks on which the ceiling cut the command
# DR_TRIP: why the drive tripped (TRIP_*; 0: it has not), at DR_TRIP_TICK, the speed or position that tripped it
# DR_TRIP_VALUE; DR_XP / DR_HAS_XP: the last encoder reading; DR_VF: the filtered speed
(DR_U_CMD, DR_STALE, DR_LAST, DR_TIMEOUTS, DR_ACTED, DR_RESTARTS, DR_CEIL, DR_CEILED, DR_TRIP, DR_TRIP_TICK,
 DR_TRIP_VALUE, DR_XP, DR_HAS_XP, DR_VF) = range(14)
DR_S_SIZE = 14
TRIP_NONE, TRIP_OVERSPEED, TRIP_BELOW, TRIP_ABOVE = range(4)
TRIP_NAMES = {TRIP_OVERSPEED: "overspeed", TRIP_BELOW: "below its workspace", TRIP_ABOVE: "above its workspace"}
#: the overspeed trip's low-pass on the encoder's differences (one count a tick is 31 rad/s raw for the RE-40's
#: 2000 counts at 10 kHz; filtered over 1 ms a count's flicker is ~3 rad/s)
TRIP_SPEED_FILTER_S = 1e-3
ON_BRAKE, ON_COAST, ON_HOLD = range(3)


@kernel(forceinline=True)
def stale_output_k(on_timeout, brake_r, held, stale_ticks, timeout_ticks, velocity, has_emf, emf, limit):
    """The input the drive applies on a tick without a fresh command (:func:`stale_output`)."""
    if stale_ticks <= timeout_ticks or on_timeout == ON_HOLD:
        return held
    if on_timeout == ON_COAST or not has_emf:
        return 0.0
    i = -emf * velocity / brake_r
    return limit if i > limit else (-limit if i < -limit else i)


@kernel(forceinline=True)
def drive_stale(p, s, velocity):
    """One missed tick: the input to apply (held, or braking/coasting once the watchdog fired)."""
    s[DR_STALE] += 1.0
    held = s[DR_U_CMD]
    u = stale_output_k(int(p[DR_ON_TIMEOUT]), p[DR_R], held, s[DR_STALE], p[DR_TIMEOUT], velocity,
                       p[DR_HAS_EMF] != 0.0, p[DR_EMF], p[DR_LIMIT])
    if u != held:
        s[DR_ACTED] += 1.0
        if s[DR_STALE] == p[DR_TIMEOUT] + 1.0:
            s[DR_TIMEOUTS] += 1.0
        return u
    c = s[DR_CEIL]
    if c > 0.0 and int(p[DR_ON_TIMEOUT]) != ON_HOLD and (u > c or u < -c):
        s[DR_CEILED] += 1.0
        return c if u > c else -c
    return u


@kernel(forceinline=True)
def drive_guard(p, s, x_meas, tick):
    """The drive's own protection, on every tick whether or not the loop ran (a real drive's overspeed and
    limit-switch faults do not wait for the controller): the encoder's speed through a 1 ms low-pass, and its
    position against the travel limits. Past either the drive trips: it latches (``DR_TRIP``, the tick and the
    value) and from then on brakes whatever it is commanded (:func:`drive_trip_output`). Returns whether it
    is tripped."""
    if s[DR_TRIP] != 0.0:
        return True
    if s[DR_HAS_XP] != 0.0:
        s[DR_VF] += p[DR_VF_A] * ((x_meas - s[DR_XP]) / p[DR_DT] - s[DR_VF])
    s[DR_XP], s[DR_HAS_XP] = x_meas, 1.0
    why, val = TRIP_NONE, 0.0
    vf = s[DR_VF]
    if p[DR_TRIP_V] > 0.0 and (vf > p[DR_TRIP_V] or vf < -p[DR_TRIP_V]):
        why, val = TRIP_OVERSPEED, vf
    elif x_meas < p[DR_TRIP_LO]:
        why, val = TRIP_BELOW, x_meas
    elif x_meas > p[DR_TRIP_HI]:
        why, val = TRIP_ABOVE, x_meas
    if why == TRIP_NONE:
        return False
    s[DR_TRIP], s[DR_TRIP_TICK], s[DR_TRIP_VALUE] = float(why), float(tick), val
    return True


@kernel(forceinline=True)
def drive_trip_output(p, velocity):
    """A tripped drive's output: dynamic braking (RE-40: ``-K_t v / R``, clamped), 0 for a device without
    back-EMF."""
    if p[DR_HAS_EMF] == 0.0:
        return 0.0
    i = -p[DR_EMF] * velocity / p[DR_R]
    return p[DR_LIMIT] if i > p[DR_LIMIT] else (-p[DR_LIMIT] if i < -p[DR_LIMIT] else i)


@kernel(forceinline=True)
def drive_brake(p, s, velocity):
    """A tick on which the side runs no law: the drive acts as if its watchdog had fired."""
    s[DR_STALE] = max(s[DR_STALE], p[DR_TIMEOUT]) + 1.0
    held = s[DR_U_CMD]
    u = stale_output_k(int(p[DR_ON_TIMEOUT]), p[DR_R], held, s[DR_STALE], p[DR_TIMEOUT], velocity,
                       p[DR_HAS_EMF] != 0.0, p[DR_EMF], p[DR_LIMIT])
    if u != held:
        s[DR_ACTED] += 1.0
    return u


@kernel(forceinline=True)
def drive_acted_k(P, o, s):
    """Whether the watchdog has replaced the held command on the ticks since the law's last step (it braked or
    coasted; never with ``on_timeout = "hold"``). ``P[o:]``: the drive's parameter block (read in place: no
    array view made per tick), ``s``: its state."""
    return s[DR_STALE] > P[o + DR_TIMEOUT] and int(P[o + DR_ON_TIMEOUT]) != ON_HOLD


@kernel
def restart_law_k(S, law_off, law_n, flag_slot, u_slot, u_slot_applied, drive_off):
    """A side's law restarted (both sides' ``restart_law``): its state block ``S[law_off:law_off + law_n]``
    afresh (a new law's state is all zeros; the sides check that when built), the restart request
    ``S[flag_slot] = 1`` with the input the drive applied (``S[u_slot] = S[u_slot_applied]``: the law's next
    step starts from it), the drive's restart counter, and no last step (the next step spans one tick)."""
    S[law_off:law_off + law_n] = 0.0
    S[flag_slot], S[u_slot] = 1.0, S[u_slot_applied]
    S[drive_off + DR_RESTARTS] += 1.0
    S[drive_off + DR_LAST] = -1.0


@kernel(forceinline=True)
def drive_resume(s, tick):
    """Ticks since the last law step (1 normally); the law resumes from its own last command."""
    last = s[DR_LAST]
    n = 1 if last < 0.0 else max(1, tick - int(last))
    s[DR_LAST], s[DR_STALE] = float(tick), 0.0
    return n


def stale_output(p: DriveParams, held: float, stale_ticks: int, timeout_ticks: int, velocity: float,
                 back_emf_constant: float | None, limit: float) -> float:
    """The input the drive applies on a tick without a fresh command.

    ``held``: the last command; ``stale_ticks``: ticks since it was written (1 on the first missed tick);
    ``velocity``: the motor's velocity (the back-EMF's, a physical quantity, not a sensor reading);
    ``back_emf_constant``: K_t in N·m/A = V·s/rad for a DC motor, None for a voltage-driven device (PEA);
    ``limit``: the drive's current (or voltage) limit, |output| <= limit.
    """
    return float(stale_output_k(ON_TIMEOUT.index(p.on_timeout), p.brake_resistance_ohm, float(held),
                                float(stale_ticks), float(timeout_ticks), float(velocity),
                                back_emf_constant is not None, float(back_emf_constant or 0.0), float(limit)))


def _field(i, conv):
    return property(lambda self: conv(self.S[i]), lambda self, val: self.S.__setitem__(i, val))


class Drive:
    """A side's drive state: the law's last command, how long it has been held, and the watchdog's counters.

    ``command(u)`` records a fresh command (a law step); ``stale(velocity)`` is one missed tick and returns the
    input to apply (:func:`stale_output`); ``resume(tick)`` is called by the law's next step (see there).
    Parameters are packed in ``P`` and the state lives in the float64 array ``S`` (``DR_*``); the attributes
    are views of it, and the compiled side steps use :func:`drive_stale`, :func:`drive_brake`,
    :func:`drive_resume` on the same arrays.

    After a short gap the law resumes from its own last command: its ``u`` accumulates the proportional and
    integral action (``u_k = u_{k-1} + ...``). Measured in lockstep (30 % of the slave's ticks missed in runs
    of 5-30 ms): resuming from the applied (braking) current instead, while keeping the old sliding variable,
    makes the next increment jump by ``gain (sigma_k - sigma_old) / dt`` (a runaway to -112 rad); restarting
    the law from a fresh state at every watchdog firing let the observer's lag after the braking feed the
    reflex phantom forces (a runaway to -162 rad); resuming from its own command kept the slave within
    4-6x the force limit and near its position. Sustained overload is the node's business: it puts the side in
    its overload safe state (:mod:`link.node`), where the drive brakes (:meth:`brake`) and no law runs, and the
    law restarts from a fresh state only once the loop keeps time again (``restarts``).
    """

    __slots__ = ("p", "dt", "timeout_ticks", "back_emf", "limit", "trip_lo", "trip_hi", "P", "S")

    def __init__(self, p: DriveParams, dt_s: float, back_emf_constant: float | None, limit: float,
                 S: np.ndarray | None = None, workspace: tuple[float | None, float | None] = (None, None)):
        self.p = p
        self.dt = dt_s
        self.timeout_ticks = p.timeout_ticks(dt_s)
        self.back_emf = back_emf_constant
        self.limit = limit
        # the trips guard a motor (RE-40) only: a piezo stack cannot run away (its travel is microns)
        motor = back_emf_constant is not None
        trip_v = p.trip_speed_rad_s if motor and p.trip_speed_rad_s is not None else 0.0
        margin = p.trip_overtravel_rad if motor else None
        lo, hi = workspace
        self.trip_lo = lo - margin if margin is not None and lo is not None else -math.inf
        self.trip_hi = hi + margin if margin is not None and hi is not None else math.inf
        self.P = np.array([self.timeout_ticks, ON_TIMEOUT.index(p.on_timeout), p.brake_resistance_ohm,
                           back_emf_constant is not None, back_emf_constant or 0.0, limit,
                           float(p.hold_ceiling), dt_s, dt_s / (TRIP_SPEED_FILTER_S + dt_s), trip_v,
                           self.trip_lo, self.trip_hi], dtype=float)
        self.S = np.zeros(DR_S_SIZE) if S is None else S
        self.S[:] = 0.0
        self.S[DR_LAST] = -1.0

    u_cmd = _field(DR_U_CMD, float)
    stale_ticks = _field(DR_STALE, int)
    timeouts = _field(DR_TIMEOUTS, int)          # times the command watchdog fired
    acted_ticks = _field(DR_ACTED, int)          # held ticks on which the drive braked or coasted instead of holding
    restarts = _field(DR_RESTARTS, int)          # law restarts: after an overload safe state or a watchdog action
    ceiling = _field(DR_CEIL, float)             # the held-command ceiling set with the last command (0: none)
    ceiled_ticks = _field(DR_CEILED, int)        # held ticks on which the ceiling cut the held command

    @property
    def trip(self) -> dict | None:
        """None, or why and when the drive tripped: ``reason``, ``tick``, ``t_s``, ``value`` (the filtered speed
        in rad/s or the position in rad that tripped it) and ``limit`` (what it passed)."""
        why = int(self.S[DR_TRIP])
        if why == TRIP_NONE:
            return None
        limit = {TRIP_OVERSPEED: self.P[DR_TRIP_V], TRIP_BELOW: self.trip_lo, TRIP_ABOVE: self.trip_hi}[why]
        tick = int(self.S[DR_TRIP_TICK])
        unit = "rad/s" if why == TRIP_OVERSPEED else "rad"
        return {"reason": TRIP_NAMES[why], "tick": tick, "t_s": tick * self.dt, "value": float(self.S[DR_TRIP_VALUE]),
                "limit": float(limit), "unit": unit}

    def guard(self, x_meas: float, tick: int) -> bool:
        """:func:`drive_guard`: whether the drive is tripped after this tick's encoder reading."""
        return bool(drive_guard(self.P, self.S, float(x_meas), int(tick)))

    @property
    def last_step_tick(self) -> int | None:
        return None if self.S[DR_LAST] < 0.0 else int(self.S[DR_LAST])

    @last_step_tick.setter
    def last_step_tick(self, tick: int | None) -> None:
        self.S[DR_LAST] = -1.0 if tick is None else float(tick)

    def command(self, u: float) -> None:
        self.S[DR_U_CMD] = u

    def stale(self, velocity: float) -> float:
        return float(drive_stale(self.P, self.S, float(velocity)))

    def brake(self, velocity: float) -> float:
        """A tick on which the side runs no law (its node is in the overload safe state): the drive acts as if
        its watchdog had fired (brakes or coasts; with ``hold`` it holds the last command)."""
        return float(drive_brake(self.P, self.S, float(velocity)))

    def resume(self, tick: int) -> int:
        """Ticks since the last law step (1 normally); the law resumes from its own last command."""
        return int(drive_resume(self.S, int(tick)))

    def summary(self) -> dict:
        return {"command_timeout_ms": self.p.command_timeout_ms, "on_timeout": self.p.on_timeout,
                "watchdog_fired": self.timeouts, "ticks_braked_or_coasted": self.acted_ticks,
                "law_restarts": self.restarts, "ticks_held_at_ceiling": self.ceiled_ticks,
                "trip_speed_rad_s": self.p.trip_speed_rad_s if self.back_emf is not None else None,
                "trip_position_rad": ([v if math.isfinite(v) else None for v in (self.trip_lo, self.trip_hi)]
                                      if self.back_emf is not None else None),
                "tripped": self.trip}


def trip_message(trip: dict) -> str:
    """One line for a tripped drive (the console, summary.json's faults)."""
    what = (f"{abs(trip['value']):.1f} rad/s past its {trip['limit']:g} rad/s trip" if trip["reason"] == "overspeed"
            else f"{trip['value']:.3f} rad, past its {trip['limit']:g} rad travel limit")
    return (f"drive tripped ({trip['reason']}: {what}) at t = {trip['t_s']:.4f} s; it braked the motor from "
            f"then on, whatever it was commanded")
