"""The two-sided bilateral scenario: one description of both sides, the link and the run.

It sits below master/ and slave/ so that both processes (``python -m master``, ``python -m slave``) and the
lockstep runner (``experiments/lockstep.py``) read the same scenario file into the same validated dataclass:
each process builds only its own side from it, and applies its direction of the link model inline.

Faults (``[[faults]]`` in the scenario file): a list of scripted :class:`Fault` windows, each saying what goes
wrong, when (``at_s``, seconds since tick 0), for how long (``duration_s``), in which link direction
(``to_slave``, ``to_master`` or ``both``) and with which parameters. The link kinds (``outage``, ``burst_loss``,
``jitter``, ``duplicate``, ``delay``; see :mod:`link.model`, "Fault timeline") become part of the link model of
their direction(s) (:meth:`BilateralScenario.link_params`), so lockstep runs and the real processes' inline links
apply the same timeline. The process and network kinds (``kill_master``, ``kill_slave``, ``kill_relay``: SIGKILL,
restart after ``duration_s``; ``netns_cut``: the veth link between the sides' network namespaces down, then up)
are carried out by the real-process fault runner (``experiments/fault_procs.py``); a lockstep run has no
processes and ignores them.
"""

from __future__ import annotations

import dataclasses

from common.bilateral import TaskLaw, TaskParams
from common.environment import HandParams, keyframes
from common.params import ConfigError, Params, param
from common.sides import MasterParams, SlaveParams
from link.model import FAULT_KINDS, LinkFault, LinkParams
from link.node import NodeParams

ARCHS = ("a", "b", "c")
PROCESS_FAULT_KINDS = ("kill_master", "kill_slave", "kill_relay", "netns_cut")
DIRECTIONS = ("to_slave", "to_master", "both")

def _push_hold_retract() -> HandParams:
    return HandParams(stiffness=0.5, damping=0.01,
                      intent=keyframes((0.0, 1.0, 4.0, 6.0, 9.0, 10.0), (0.0, 0.0, 1.25, 1.25, 0.0, 0.0)))


@dataclasses.dataclass(frozen=True)
class Fault(LinkFault):
    """One scripted fault: a link impairment of one or both directions, or (real processes only) a process
    killed and restarted or the network between the sides cut and restored (module docstring)."""

    kind: str = param("outage", choices=FAULT_KINDS + PROCESS_FAULT_KINDS,
                      help="outage, burst_loss, jitter, duplicate, delay (link); kill_master, kill_slave, "
                           "kill_relay, netns_cut (real processes: down for duration_s, then restarted/restored)")
    direction: str = param("both", choices=DIRECTIONS, help="link direction(s) a link fault impairs")

    def check(self) -> None:
        if self.kind in PROCESS_FAULT_KINDS:
            self._only_own(())
            if self.direction != "both":
                raise ConfigError(f"Fault.direction: not used by kind {self.kind!r} (it cuts or restarts a "
                                  f"whole process or network link); remove it")
            return
        super().check()

    @property
    def is_link(self) -> bool:
        return self.kind in FAULT_KINDS

    def link_fault(self) -> LinkFault:
        """This fault as the :class:`link.model.LinkFault` of one direction (link kinds only)."""
        if not self.is_link:
            raise ValueError(f"a {self.kind} fault is not a link fault")
        return LinkFault(**{f.name: getattr(self, f.name) for f in dataclasses.fields(LinkFault)})


@dataclasses.dataclass(frozen=True)
class BilateralScenario(Params):
    """One bilateral run: both sides, the link and the run's length."""

    arch: str = param("b", help="a: force-position, b: force-hybrid reflex, c: task-based", choices=ARCHS)
    dt_s: float = param(1e-4, unit="s", help="control period of both sides", min=0.0, min_exclusive=True)
    duration_s: float = param(10.0, unit="s", help="simulated time", min=0.0, min_exclusive=True)
    seed: int = param(1, unit="1", help="seed of the link's random numbers", min=0)
    alpha: float = param(1.0, unit="rad/rad", help="position scaling x_s = alpha x_m (5.7)", min=0.0,
                         min_exclusive=True)
    beta: float = param(1.0, unit="N·m/N·m", help="force scaling F_m = -beta F_s (5.8)", min=0.0,
                        min_exclusive=True)
    master: MasterParams = param(factory=lambda: MasterParams(hand=_push_hold_retract()), help="master side")
    slave: SlaveParams = param(factory=SlaveParams, help="slave side")
    task: TaskParams = param(factory=TaskParams, help="task-based law (architecture c)")
    task_damping_estimate: float = param(0.5, unit="N·m·s/rad",
                                         help="b_hat of both sides' environments in B_t (architecture c)",
                                         min=0.0, min_exclusive=True)
    to_slave: LinkParams = param(factory=LinkParams, help="link master -> slave")
    to_master: LinkParams = param(factory=LinkParams, help="link slave -> master")
    hold_window_s: tuple[float, ...] = param((4.5, 6.0), unit="s",
                                             help="(start, end) of the contact hold used by 'stable'")
    node: NodeParams = param(factory=NodeParams, help="real-time process behaviour (watchdog, ramps, exchange)")
    faults: tuple[Fault, ...] = param((), help="scripted faults ([[faults]] tables: kind, at_s, duration_s, "
                                               "direction, parameters); see link/scenario.py")

    def check(self) -> None:
        if len(self.hold_window_s) != 2 or not self.hold_window_s[0] < self.hold_window_s[1]:
            raise ConfigError("BilateralScenario.hold_window_s: must be (start, end) with start < end")
        if self.duration_s < self.dt_s:
            raise ConfigError(f"BilateralScenario.duration_s ({self.duration_s} s) is shorter than one tick "
                              f"({self.dt_s} s)")
        for name in ("to_slave", "to_master"):
            lp = getattr(self, name)
            if abs(lp.dt_s - self.dt_s) > 1e-15:
                raise ConfigError(f"BilateralScenario.{name}.dt_s ({lp.dt_s} s) must equal dt_s ({self.dt_s} s): "
                                  f"the link is stepped once per control tick")
        for i, f in enumerate(self.faults):
            if f.at_s >= self.duration_s:
                raise ConfigError(f"BilateralScenario.faults[{i}].at_s: {f.at_s} s is not within the run "
                                  f"(duration_s = {self.duration_s} s)")

    def link_params(self, direction: str) -> LinkParams:
        """The link model of one direction (``"to_slave"`` or ``"to_master"``) with this scenario's link faults
        for that direction added to its fault timeline: what lockstep runs and the processes' inline links use."""
        if direction not in ("to_slave", "to_master"):
            raise ValueError(f"direction must be to_slave or to_master, got {direction!r}")
        base: LinkParams = getattr(self, direction)
        extra = tuple(f.link_fault() for f in self.faults if f.is_link and f.direction in (direction, "both"))
        return dataclasses.replace(base, faults=base.faults + extra) if extra else base


def task_law(sc: BilateralScenario, me: int) -> TaskLaw:
    """The task-based law (architecture c) for peer ``me`` (0 master, 1 slave) of this scenario."""
    mp = sc.master.plant
    if sc.slave.plant_kind == "pea":
        # the PEA slave: its nominal mass and T_em, its voltage range and its environment's damping estimate
        ms, gs, lo, hi = sc.slave.law_plant()
        return TaskLaw(sc.task, me, [mp.inertia_kgm2, ms], [mp.torque_constant_nm_per_a, gs],
                       [sc.task_damping_estimate, sc.slave.pea_task_damping_estimate], [1.0, sc.alpha],
                       [1.0, sc.beta], sc.dt_s, [(-mp.current_limit_a, mp.current_limit_a), (lo, hi)])
    sp = sc.slave.plant
    return TaskLaw(sc.task, me, [mp.inertia_kgm2, sp.inertia_kgm2],
                   [mp.torque_constant_nm_per_a, sp.torque_constant_nm_per_a],
                   [sc.task_damping_estimate] * 2, [1.0, sc.alpha], [1.0, sc.beta], sc.dt_s,
                   [(-mp.current_limit_a, mp.current_limit_a), (-sp.current_limit_a, sp.current_limit_a)])


