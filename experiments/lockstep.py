"""The lockstep runner: operator + master side + link + slave side + environment, tick by tick, one process.

Deterministic for a seed (the link's random numbers are the only randomness), as fast as the CPU allows.
There is one tick: the real processes' node (:class:`link.node.Node`: encode/decode, inline link model,
receiver, watchdog and safe state, soft-start ramps, ``node.exchange_every``) around each side, over an
in-memory transport (what a node publishes in a tick reaches the peer's next read; the inline link then holds
it for its delay plus one tick: a sample sent at tick k is used at tick k + 2 on a 0 ms link). So a sweep or an
experiment judges exactly the policy the processes run. :func:`run` is :func:`run_nodes` as one compiled loop
(:func:`experiments.fused.run_nodes_fused`, bit for bit the same); :func:`run_nodes` is the same loop in Python
over the node objects (for missed-tick patterns, kills and debugging). The scenario's link faults
(``[[faults]]``, :meth:`BilateralScenario.link_params`) are part of each direction's link model; ``kill_*``
faults restart that side as the processes do; network cuts need real processes.

Before the slave's first master sample its node holds it where it is (peer position = own position / alpha,
force 0), as the processes do; the policy-free loop this replaced gave the slave's law no sample instead, which
is the only difference between the two in a quiet run (a and b: bit for bit; c: <= 4e-8 relative, through the
task law's state).

Metrics (all from true signals, SI units; see :func:`metrics`):
``rms_position_error`` / ``max_position_error`` (x_s - alpha x_m), ``rms_force_error`` (F_m + beta F_s),
``peak_slave_force``, ``force_limit``, ``steady_contact_force`` (mean contact force over the hold window
``hold_window_s``), ``first_contact_overshoot`` (peak of the first contact interval lasting 20 ms or more
over the steady force, minus 1),
``free_motion_drag`` (RMS force felt while the slave touches nothing), ``stable`` and ``reflected_stiffness``
(``alpha beta K_e``, the wall stiffness the operator feels through the scalings (5.7)-(5.8), N·m/rad).

A PEA slave (``slave.plant_kind = "pea"``, Sections 5.4.1/5.5.5) has its position in m and force in N (the
master's stay in rad and N·m; alpha in m/rad, beta in N·m/N); the slave's metrics carry those units.

``stable`` is the whole-run verdict of :mod:`experiments.verdict`: False for a non-finite or unbounded signal
(|x| < 100 rad, |F| < 10 N·m; a PEA slave |x_s| < 0.1 mm, |F_s| < 100 N), for a contact limit cycle in the hold
window (the thesis's test, kept: within ``hold_window_s``, shifted by the master-to-slave delay since that is
when the slave sees the operator hold, the slave leaves and re-enters contact at most twice and the contact
force's peak-to-peak stays below 50 % of its mean; a run shorter than the hold window is judged on its second
half), for a growing or sustained oscillation of x_m, x_s, f_m or f_s anywhere in the run, and for an actuator
saturated for long. The verdict's figures are metrics too: the worst oscillation's amplitude, frequency, time
window, share in contact and signal (``oscillation_*``), saturation (``saturation_*``), each port's energy
(``energy_*``, a passivity observer; positive = out of the teleoperator into the hand or the wall), drag in the
approach and the retract (``drag_approach``, ``drag_retract`` and their windows) and the felt vs true wall
stiffness (``felt_stiffness``, ``felt_stiffness_ratio``, ``felt_force_ratio_hold``); see that module.
"""

from __future__ import annotations

import math

import numpy as np

from link.scenario import BilateralScenario, task_law
from experiments import verdict as _verdict
from master.side import MasterSide
from slave.side import SlaveSide

#: 'stable' bounds for a PEA slave (SI): beyond the PEA's stroke (T_em 150 V / k = 73 um) and far beyond
#: any force the scaled experiments reach (the RE-40 slave keeps |x| < 100 rad, |F| < 10 N·m).
PEA_POSITION_BOUND_M = _verdict.PEA_POSITION_BOUND_M
PEA_FORCE_BOUND_N = _verdict.PEA_FORCE_BOUND_N


def run(sc: BilateralScenario) -> dict[str, np.ndarray]:
    """Run the scenario through the node policy (:func:`run_nodes`, as one compiled loop:
    :func:`experiments.fused.run_nodes_fused`); return the recorded true signals (one row per tick)."""
    from experiments.fused import run_nodes_fused

    return run_nodes_fused(sc)


class _Loopback:
    """An in-memory transport for one node: what it publishes in a tick reaches the peer's next drain."""

    __slots__ = ("inbox", "outbox")

    def __init__(self) -> None:
        self.inbox: list = []
        self.outbox: list = []

    def publish(self, frame: bytes) -> None:
        self.outbox.append(frame)

    def drain(self) -> list:
        frames, self.inbox = self.inbox, []
        return frames


def miss_pattern(n_ticks: int, fraction: float, run_ticks: tuple[int, int] = (1, 1), seed: int = 0) -> np.ndarray:
    """Ticks a loop misses (True), as overruns come on a busy host: runs of ``run_ticks[0]..run_ticks[1]``
    consecutive ticks (uniform), started at random so that about ``fraction`` of all ticks are missed.
    Deterministic for a seed; for :func:`run_nodes`'s ``miss_master`` / ``miss_slave``."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"fraction must be in [0, 1), got {fraction!r}")
    lo, hi = run_ticks
    if not 1 <= lo <= hi:
        raise ValueError(f"run_ticks must be (lo, hi) with 1 <= lo <= hi, got {run_ticks!r}")
    rng = np.random.default_rng(seed)
    miss = np.zeros(n_ticks, bool)
    mean_run = 0.5 * (lo + hi)
    p = fraction / (mean_run * (1.0 - fraction) + fraction)    # a run starts on a kept tick with probability p
    k = 0
    while k < n_ticks:
        if rng.random() < p:
            r = int(rng.integers(lo, hi + 1))
            miss[k:k + r] = True
            k += r
        k += 1
    return miss


def node_pair(sc: BilateralScenario, devices: bool = False):
    """What a lockstep driver of two nodes needs, built as the processes build it: ``(n_ticks, down,
    new_master, new_slave)``. ``down[role]``: the ``[start, end)`` ticks of that side's ``kill_*`` faults;
    ``new_master(transport)`` / ``new_slave(transport)``: a fresh side and its node on ``transport`` (inline
    link placement, the processes' link seeds: slave ``2 seed``, master ``2 seed + 1``). Shared by
    :func:`run_nodes` and :func:`experiments.fused.run_nodes_fused`. ``devices``: each side drives its plant
    through the device boundary (:class:`common.device.DeviceSide` over a :class:`common.device.SimulatedDevice`),
    as a side with a real device would."""
    import dataclasses

    from link.node import Node

    dt = sc.dt_s
    n = int(round(sc.duration_s / dt))
    node_p = dataclasses.replace(sc.node, placement="inline")
    down = {"master": [], "slave": []}
    for f in sc.faults:
        if f.kind in ("kill_master", "kill_slave"):
            down[f.kind[5:]].append((int(round(f.at_s / dt)), int(round((f.at_s + f.duration_s) / dt))))

    def master_side():
        return MasterSide(sc.master, sc.arch, dt, sc.beta, task_law(sc, 0) if sc.arch == "c" else None)

    def slave_side():
        return SlaveSide(sc.slave, sc.arch, dt, sc.alpha, task_law(sc, 1) if sc.arch == "c" else None)

    def through_device(build):
        if not devices:
            return build()
        from common.device import DeviceSide, SimulatedDevice

        return DeviceSide(build(), SimulatedDevice(build()))

    def new_master(tr):
        side = through_device(master_side)
        return side, Node("master", side, node_p, tr, dt, link_in=sc.link_params("to_master"), seed=2 * sc.seed + 1)

    def new_slave(tr):
        side = through_device(slave_side)
        return side, Node("slave", side, node_p, tr, dt, link_in=sc.link_params("to_slave"), seed=2 * sc.seed)

    return n, down, new_master, new_slave


def run_nodes(sc: BilateralScenario, miss_master: np.ndarray | None = None,
              miss_slave: np.ndarray | None = None, devices: bool = False) -> dict[str, np.ndarray]:
    """Run the scenario through two :class:`link.node.Node` loops (the processes' runtime) in lockstep.

    Each tick both nodes step (read through their inline link, watchdog, law, write); the frames each one
    published reach the other's next read, as between two processes on one tick grid. The sides are built as
    the processes build them, with the processes' link seeds (slave ``2 seed``, master ``2 seed + 1``); the link
    impairs what each node receives whatever ``node.placement`` says. Returns the true signals of :func:`run`
    plus, per tick: ``safe_m`` / ``safe_s`` (1 while that node is in its safe state), ``age_m`` / ``age_s``
    (ticks since that node last accepted a peer message, -1 before the first), ``peer_x_m`` / ``peer_f_m``
    (the slave position and force the master's law used) and ``peer_x_s`` / ``peer_f_s`` (the master's, used
    by the slave's law).

    ``kill_master`` / ``kill_slave`` faults are emulated as a process would live them: from ``at_s`` that side
    is gone (nothing stepped or sent; what was in flight to it is lost; its signals are NaN in the records), and
    at ``at_s + duration_s`` a new side and node start afresh (new epoch, fresh link state; the slave's plant at
    rest at the origin, the master's device where the operator's hand holds it), as a restarted process does, but without the process's start-up time. Other process kinds
    (relay, network namespaces) need real processes and are ignored.

    ``miss_master`` / ``miss_slave`` (boolean per tick, e.g. :func:`miss_pattern`): ticks that side's loop
    misses, handled as the real-time process handles an overrun (``Node.hold_step``: the plant moves on with
    the held command, the drive's watchdog and the node's overload supervisor act; nothing read or sent).
    ``overload_m`` / ``overload_s`` record 1 while that node is in its overload safe state, ``trip_m`` /
    ``trip_s`` 1 from the tick that side's drive tripped (:func:`trip_trace`).

    ``devices``: both sides drive their plants through the device boundary (:func:`node_pair`); the records are
    then the simulated devices' truth.
    """
    dt = sc.dt_s
    n, down, new_master, new_slave = node_pair(sc, devices)
    tm, ts = _Loopback(), _Loopback()
    m, nm = new_master(tm)
    s, ns = new_slave(ts)
    keys = ("t", "x_m", "x_s", "f_m", "f_s", "u_m", "u_s", "mode", "safe_m", "safe_s", "age_m", "age_s",
            "peer_x_m", "peer_f_m", "peer_x_s", "peer_f_s", "overload_m", "overload_s", "f_m_hat", "f_s_hat")
    rec = {k: np.full(n, np.nan) for k in keys}
    (t_a, xm_a, xs_a, fm_a, fs_a, um_a, us_a, mode_a, sm_a, ss_a, am_a, as_a, pxm_a, pfm_a, pxs_a,
     pfs_a, om_a, os_a, fmh_a, fsh_a) = (rec[k] for k in keys)
    for name, miss in (("miss_master", miss_master), ("miss_slave", miss_slave)):
        if miss is not None and len(miss) < n:
            raise ValueError(f"{name}: {len(miss)} ticks for a run of {n}")
    no_miss = np.zeros(n, bool)
    miss_m = no_miss if miss_master is None else np.asarray(miss_master, bool)
    miss_s = no_miss if miss_slave is None else np.asarray(miss_slave, bool)
    events = sorted({k for w in down.values() for ab in w for k in ab})
    m_up = s_up = True
    for k in range(n):
        if events and k == events[0]:
            events.pop(0)
            m_now = not any(a <= k < b for a, b in down["master"])
            s_now = not any(a <= k < b for a, b in down["slave"])
            if m_now and not m_up:
                tm.inbox.clear()
                m, nm = new_master(tm)
                m.place_at(k)     # as link/process.py does: the restarted device is where the hand holds it
            if s_now and not s_up:
                ts.inbox.clear()
                s, ns = new_slave(ts)
            m_up, s_up = m_now, s_now
        t = k * dt
        t_a[k] = t
        if m_up:
            xm_a[k] = m.state.x
            fm_a[k] = -m.hand_force_on_device(t)
            nm.hold_step(k) if miss_m[k] else nm.step(k)
            um_a[k] = m.u
            fmh_a[k] = m.f_hat
            om_a[k] = nm.overload
            sm_a[k] = nm.safe
            am_a[k] = -1 if nm.last_arrival_tick is None else k - nm.last_arrival_tick
            pxm_a[k], pfm_a[k] = nm.used
        if s_up:
            xs_a[k] = s.state.x
            fs_a[k] = s.contact_force(t)
            ns.hold_step(k) if miss_s[k] else ns.step(k)
            us_a[k] = s.u
            fsh_a[k] = s.f_hat
            os_a[k] = ns.overload
            mode_a[k] = 3 if ns.safe else getattr(getattr(s, "law_state", None), "mode", 0)
            ss_a[k] = ns.safe
            as_a[k] = -1 if ns.last_arrival_tick is None else k - ns.last_arrival_tick
            pxs_a[k], pfs_a[k] = ns.used
        # what one side published reaches the other's next read, if that side is running
        if s_up:
            ts.inbox += tm.outbox
        tm.outbox.clear()
        if m_up:
            tm.inbox += ts.outbox
        ts.outbox.clear()
        if not m_up:
            tm.inbox.clear()
        if not s_up:
            ts.inbox.clear()
    rec["trip_m"], rec["trip_s"] = trip_trace(m, n), trip_trace(s, n)
    return rec


def trip_trace(side, n: int) -> np.ndarray:
    """Per tick, 1 from the tick the side's drive tripped (its overspeed or travel trip, common/drive.py), else 0
    (the records' ``trip_m`` / ``trip_s``; a restarted side's own drive)."""
    out = np.zeros(n)
    trip = side.drive.trip if getattr(side, "drive", None) is not None else None
    if trip is not None:
        out[min(n, trip["tick"]):] = 1.0
    return out


def metrics(sc: BilateralScenario, rec: dict[str, np.ndarray]) -> tuple[dict, dict]:
    """The bilateral issue's metrics and their units, from the true signals; ``stable`` and the keys after
    ``reflected_stiffness`` come from the whole-run verdict (:func:`experiments.verdict.judge`)."""
    t, xm, xs, fm, fs = rec["t"], rec["x_m"], rec["x_s"], rec["f_m"], rec["f_s"]
    ep = xs - sc.alpha * xm
    ef = fm + sc.beta * fs
    v = _verdict.judge(sc, rec)
    finite = all(np.all(np.isfinite(a)) for a in rec.values())
    pea = sc.slave.plant_kind == "pea"
    contact = fs > 1e-6
    # contact intervals
    edges = np.flatnonzero(np.diff(contact.astype(np.int8)))
    starts = list(edges[~contact[edges]] + 1) if len(edges) else []
    if contact[0]:
        starts = [0] + starts
    ends = list(edges[contact[edges]] + 1) if len(edges) else []
    if contact[-1]:
        ends = ends + [len(t)]
    intervals = list(zip(starts, ends))
    # the slave sees the operator's hold one link delay later
    shift = sc.to_slave.delay_ticks * sc.dt_s
    h0, h1 = sc.hold_window_s[0] + shift, sc.hold_window_s[1] + shift
    hold = (t >= h0) & (t <= h1)
    if not hold.any():      # a run shorter than the hold window: judge its second half instead
        hold = t >= 0.5 * t[-1]
    f_hold = fs[hold & contact]
    steady = float(np.mean(f_hold)) if f_hold.size else 0.0
    first_overshoot = 0.0
    real = [ab for ab in intervals if (ab[1] - ab[0]) * sc.dt_s >= 0.02]   # ignore grazes shorter than 20 ms
    if real and steady > 0:
        fa, fb = real[0]
        first_overshoot = float(np.max(fs[fa:fb]) / steady - 1.0)
    free = ~contact
    mvals = {
        "rms_position_error": float(np.sqrt(np.mean(ep ** 2))) if finite else math.inf,
        "max_position_error": float(np.max(np.abs(ep))) if finite else math.inf,
        "rms_force_error": float(np.sqrt(np.mean(ef ** 2))) if finite else math.inf,
        "peak_slave_force": float(np.max(np.abs(fs))) if finite else math.inf,
        "force_limit": sc.slave.force_limit,
        "steady_contact_force": steady,
        "first_contact_overshoot": first_overshoot,
        "free_motion_drag": (float(np.sqrt(np.mean(fm[free] ** 2))) if free.any() else 0.0) if finite else math.inf,
        "contact_reentries_in_hold": v.contact_reentries_in_hold,
        "stable": v.stable,
        "reflected_stiffness": sc.alpha * sc.beta * sc.slave.wall.stiffness,
    }
    xu, fu = ("m", "N") if pea else ("rad", "N·m")
    units = {"rms_position_error": xu, "max_position_error": xu, "rms_force_error": "N·m",
             "peak_slave_force": fu, "force_limit": fu, "steady_contact_force": fu,
             "first_contact_overshoot": "1", "free_motion_drag": "N·m", "contact_reentries_in_hold": "1",
             "stable": "bool", "reflected_stiffness": "N·m/rad"}
    vm, vu = v.metrics()
    mvals.update(vm)
    units.update(vu)
    return mvals, units
