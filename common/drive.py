"""The servo amplifier (drive) between a side's law and its motor: what it does when its command goes stale.

Beyond the thesis, whose dSpace board ran the loop in hard real time: a Python loop on a general-purpose OS
can miss ticks (an overrun), and while it does the simulated plant moves on with the last command held
(:meth:`slave.side.SlaveSide.hold_step`). Holding a large command for tens of milliseconds is what made the
slave run away under load (issue 9: -381 rad, current saturated at +-10 A): the RE-40's position loop has a
natural frequency near 170 rad/s, so a command held for 30 ms (5 rad of that loop's phase) turns the sampled
loop unstable, and each late step then commands the opposite saturation, which is held again. Real servo
amplifiers guard against exactly this with a command watchdog: a command not refreshed within a set time
disables the output stage, usually with dynamic braking. So does this drive:

* ``command_timeout_ms``: how long a command may be held (the loop missed its update) before the drive acts;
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

When the loop comes back, the law resumes from what the motor actually got (``u_{k-1}`` = the applied input:
the bumpless rule of DESIGN "Known traps"), with its derivatives taken over the real time elapsed
(``n`` ticks, :meth:`common.smc.SMPC.step`).

:func:`stale_output` is the pure step: the input the drive applies on a tick without a fresh command.
"""

from __future__ import annotations

import dataclasses

from common.params import Params, param

ON_TIMEOUT = ("brake", "coast", "hold")


@dataclasses.dataclass(frozen=True)
class DriveParams(Params):
    """A side's servo amplifier: its command watchdog and what it does when it fires (module docstring)."""

    command_timeout_ms: float = param(1.0, unit="ms",
                                      help="a command held longer than this (the loop missed its updates) "
                                           "makes the drive act per on_timeout",
                                      min=0.0, min_exclusive=True)
    on_timeout: str = param("brake", choices=ON_TIMEOUT,
                            help="brake: dynamic braking (RE-40) / 0 V (PEA); coast: output off; hold: keep "
                                 "the stale command (unsafe; reproduces the runaway)")
    brake_resistance_ohm: float = param(0.1, unit="ohm",
                                        help="RE-40 dynamic braking: winding plus braking-circuit resistance "
                                             "(not in Table A.1; 0.1 ohm stops the rotor in ~5 ms)",
                                        min=0.0, min_exclusive=True)

    def timeout_ticks(self, dt_s: float) -> int:
        """Held ticks the drive tolerates before acting (at least one)."""
        return max(1, int(round(self.command_timeout_ms * 1e-3 / dt_s)))


def stale_output(p: DriveParams, held: float, stale_ticks: int, timeout_ticks: int, velocity: float,
                 back_emf_constant: float | None, limit: float) -> float:
    """The input the drive applies on a tick without a fresh command.

    ``held``: the last command; ``stale_ticks``: ticks since it was written (1 on the first missed tick);
    ``velocity``: the motor's velocity (the back-EMF's, a physical quantity, not a sensor reading);
    ``back_emf_constant``: K_t in N·m/A = V·s/rad for a DC motor, None for a voltage-driven device (PEA);
    ``limit``: the drive's current (or voltage) limit, |output| <= limit.
    """
    if stale_ticks <= timeout_ticks or p.on_timeout == "hold":
        return held
    if p.on_timeout == "coast" or back_emf_constant is None:
        return 0.0
    i = -back_emf_constant * velocity / p.brake_resistance_ohm
    return limit if i > limit else (-limit if i < -limit else i)


class Drive:
    """A side's drive state: the law's last command, how long it has been held, and the watchdog's counters.

    ``command(u)`` records a fresh command (a law step); ``stale(velocity)`` is one missed tick and returns the
    input to apply (:func:`stale_output`); ``resume(tick)`` is called by the law's next step (see there).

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

    __slots__ = ("p", "timeout_ticks", "back_emf", "limit", "u_cmd", "stale_ticks", "last_step_tick", "timeouts",
                 "acted_ticks", "restarts")

    def __init__(self, p: DriveParams, dt_s: float, back_emf_constant: float | None, limit: float):
        self.p = p
        self.timeout_ticks = p.timeout_ticks(dt_s)
        self.back_emf = back_emf_constant
        self.limit = limit
        self.u_cmd = 0.0
        self.stale_ticks = 0
        self.last_step_tick: int | None = None
        self.timeouts = 0          # times the command watchdog fired
        self.acted_ticks = 0       # held ticks on which the drive braked or coasted instead of holding
        self.restarts = 0          # law restarts after an overload safe state

    def command(self, u: float) -> None:
        self.u_cmd = u

    def stale(self, velocity: float) -> float:
        self.stale_ticks += 1
        u = stale_output(self.p, self.u_cmd, self.stale_ticks, self.timeout_ticks, velocity, self.back_emf,
                         self.limit)
        if u != self.u_cmd:
            self.acted_ticks += 1
            if self.stale_ticks == self.timeout_ticks + 1:
                self.timeouts += 1
        return u

    def brake(self, velocity: float) -> float:
        """A tick on which the side runs no law (its node is in the overload safe state): the drive acts as if
        its watchdog had fired (brakes or coasts; with ``hold`` it holds the last command)."""
        self.stale_ticks = max(self.stale_ticks, self.timeout_ticks) + 1
        u = stale_output(self.p, self.u_cmd, self.stale_ticks, self.timeout_ticks, velocity, self.back_emf,
                         self.limit)
        if u != self.u_cmd:
            self.acted_ticks += 1
        return u

    def resume(self, tick: int) -> int:
        """Ticks since the last law step (1 normally); the law resumes from its own last command."""
        n = 1 if self.last_step_tick is None else max(1, tick - self.last_step_tick)
        self.last_step_tick, self.stale_ticks = tick, 0
        return n

    def summary(self) -> dict:
        return {"command_timeout_ms": self.p.command_timeout_ms, "on_timeout": self.p.on_timeout,
                "watchdog_fired": self.timeouts, "ticks_braked_or_coasted": self.acted_ticks,
                "law_restarts": self.restarts}
