"""Multilateral control: one master and N-1 slaves, every peer running the same task-based law (Section 5.5).

The thesis derives the task-based law (5.10)-(5.43) for two peers and notes that its decentralised structure
generalises to "a coordination and/or cooperation of more than two plants" (Sections 5.5, 6). With N peers
(peer 0 the master, held by the operator's hand; peers 1..N-1 slaves, each touching its own wall), the
N control inputs regulate N tasks (:class:`common.bilateral.TaskLaw`):

* N-1 position consensus tasks ``sigma_i = C e_i + e_i_dot``, ``e_i = x_i - alpha_i x_0`` (5.15), (5.17);
* one force-balance task ``sigma_f = F_0 + sum_i beta_i F_i`` (5.16), (5.25): with forces on each peer's
  environment, the operator's hand (F_0) balances the sum of the slaves' contact forces.

Each peer computes the whole ``u`` of (5.43) from its own fresh encoder reading and force-observer estimate and
the other peers' latest received (delayed) samples, and applies only its own component.

Lockstep runner (:func:`run`), the N-peer version of :mod:`experiments.lockstep` with the same conventions:
every ordered pair of peers (i -> j) has its own :class:`link.model.Link` (own parameters, own seed) and j
keeps one :class:`link.receiver.Receiver` per other peer. Each tick k: every link releases what is due and the
receivers take it, the true signals are recorded, every peer steps (read sensors -> law -> plant) and its
outgoing sample is handed to its N-1 outgoing links at tick k+1. Deterministic for a seed: the links' random
numbers are the only randomness; link (i -> j) is seeded ``seed * N (N-1) + index`` with ``index`` counting
the ordered pairs (0,1), (0,2), ..., (1,0), ..., so that for N = 2 the seeds are those of
:func:`experiments.lockstep.run` (``2 seed`` master -> slave, ``2 seed + 1`` back) and a two-peer run here is
the lockstep runner's architecture "c" (tested: bit for bit until the operator moves, then within 1e-7 of each
signal's peak; the lockstep runner is the node policy, whose slave is held in place before its first master
sample, where this runner gives the law no sample).

Metrics (:func:`metrics`, true signals, SI units; forces on each peer's environment, F_0 on the hand):
``rms_position_error_<i>`` / ``max_position_error_<i>`` (x_i - alpha_i x_0) per slave, ``rms_force_balance_error``
/ ``max_force_balance_error`` (F_0 + sum beta_i F_i), ``operator_force_hold`` (mean of -F_0 over the hold: the
force the operator pushes against), ``slave_force_sum_hold`` (mean of sum beta_i F_i there),
``hold_balance_error`` (mean |F_0 + sum beta_i F_i| there) and ``hold_balance_ratio`` (that over
``slave_force_sum_hold``), ``steady_contact_force_<i>``, ``peak_contact_force_<i>``, ``stable``.

``stable`` is the two-peer rule of :mod:`experiments.lockstep` applied to every slave, plus a drift bound: every
recorded signal is finite and below its bound (|x| < 100 rad, |F| < 10 N·m on every peer); no slave drifts off
its master, max |x_i - alpha_i x_0| < 0.05 rad (16 encoder counts; the two-peer law stays within 13 mrad at
5 ms, while a lost slave-slave mode splits the slaves by a few tenths of a radian without touching any wall,
which the contact rule alone would not see); and within the hold window (shifted by the largest
master-to-slave delay) every slave leaves and re-enters contact at most twice and, where it is in contact
there, its contact force's peak-to-peak stays below 50 % of its mean.

Default scenario: the operator of :mod:`experiments.lockstep` (keyframes 0 s -> 0 rad, 1 s -> 0, 4 s -> 1.25,
6 s -> 1.25, 9 s -> 0, 10 s -> 0; hand 0.5 N·m/rad, 0.01 N·m·s/rad) and two RE-40 slaves, unscaled
(alpha = beta = 1): slave 1 against a 1 N·m/rad wall at 0.95 rad, slave 2 against a 4 N·m/rad wall at
1.02 rad. The quasi-static balance ``0.5 (1.25 - x) = 1 (x - 0.95) + 4 (x - 1.02)`` gives x = 1.028 rad, a
0.078 N·m contact on slave 1 and 0.033 N·m on slave 2, 0.111 N·m felt by the operator. Why not stiffer or
nearer walls: the master has to hold the sum against the hand with its own motor, and the RE-40's 10 A give
only 0.1645 N·m; a 2 N·m/rad wall at 0.8 rad plus a 4 N·m/rad wall at 1.0 rad would ask 0.19 N·m (the master
saturates and the tasks are lost) and the second wall would never be reached (the hand stops near 0.89 rad).

Gains (beyond the thesis, which runs two peers without delay): the law's fresh gains are those of the two-peer
runner, but its delayed-data gains are softened here, ``c_delayed_per_s`` 60 -> 40 and ``d_x_delayed_per_s``
100 -> 60 (the two-peer defaults are left alone: 40/60 there doubles the two-peer RMS position error at 5 ms).
Measured: with the two-peer values, a slave-slave "differential" mode (x_1 - x_2, which the master and the
hand's damping do not see) grows at 5 ms into a 0.37 rad split at the slaves' current limit, without touching
any wall, also with the force observers switched off and without encoder quantisation; with 40/60 it is stable at
5, 10 and 20 ms (also with 10 % loss) and breaks again by 40 ms. A reading consistent with this (not a proof):
each slave sees its own position fresh (weight 2/3 in its row of B_t^{-1}) and the other slave's delayed (1/3);
the position loop of (5.43) summed over steps is a type-3 PID loop, conditionally stable (phase below -180
degrees under about sqrt(C D)), and the delayed third lowers and lags its gain near crossover; smaller C, D move
the conditional region down. At 0 ms the peers' data is two ticks old (one beyond the first, blend weight 0.91
on the fresh gains), so the 0 ms results barely change.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from common.bilateral import PeerSample, TaskLaw, TaskParams
from common.environment import HandParams, WallParams, constant, evaluate, keyframes
from common.observers import ForceObserver, ObserverParams, ObserverState
from common.params import ConfigError, Params, param
from common.plants import DCMotorParams, PlantState, dc_motor
from common.sensors import Encoder, EncoderParams
from experiments import figures
from experiments.framework import Claim, Experiment, ExperimentResult, register
from link.model import Link, LinkParams
from link.receiver import Receiver

__all__ = ["SlaveSpec", "LinkOverride", "MultilateralScenario", "Peer", "build_peers", "run", "metrics",
           "link_seed", "report", "run_experiment"]

# position bounds and force bounds of 'stable' (as in experiments/lockstep.py)
_X_BOUND_RAD = 100.0
_F_BOUND_NM = 10.0
# beyond this a slave has lost the master (16 encoder counts; the two-peer task law stays within 13 mrad at 5 ms)
_DRIFT_BOUND_RAD = 0.05


def _push_hold_retract() -> HandParams:
    return HandParams(stiffness=0.5, damping=0.01,
                      intent=keyframes((0.0, 1.0, 4.0, 6.0, 9.0, 10.0), (0.0, 0.0, 1.25, 1.25, 0.0, 0.0)))


@dataclasses.dataclass(frozen=True)
class SlaveSpec(Params):
    """One slave peer: its device, sensors, wall, scaling and its environment's damping estimate."""

    wall: WallParams = param(factory=WallParams, help="the slave's environment: a unilateral wall (3.4)")
    alpha: float = param(1.0, unit="rad/rad", help="position scaling x_i = alpha_i x_0 (5.7)", min=0.0,
                         min_exclusive=True)
    beta: float = param(1.0, unit="N·m/N·m", help="force scaling in F_0 + sum beta_i F_i = 0 (5.8)", min=0.0,
                        min_exclusive=True)
    damping_estimate: float = param(0.5, unit="N·m·s/rad", help="b_hat of this slave's environment in B_t",
                                    min=0.0, min_exclusive=True)
    plant: DCMotorParams = param(factory=DCMotorParams, help="the slave device (RE-40, Table A.1)")
    encoder: EncoderParams = param(factory=EncoderParams, help="the slave's encoder")
    observer: ObserverParams = param(factory=ObserverParams, help="external torque observer (3.34-3.35)")


def _default_slaves() -> tuple[SlaveSpec, ...]:
    return (SlaveSpec(wall=WallParams(stiffness=1.0, position=constant(0.95))),
            SlaveSpec(wall=WallParams(stiffness=4.0, position=constant(1.02))))


def _multilateral_task() -> TaskParams:
    """The two-peer task law with softer delayed-data gains (see the module docstring)."""
    return TaskParams(c_delayed_per_s=40.0, d_x_delayed_per_s=60.0)


@dataclasses.dataclass(frozen=True)
class LinkOverride(Params):
    """Parameters of one directed link (peer ``src`` -> peer ``dst``) that differ from the common ones."""

    src: int = param(0, unit="1", help="sending peer (0: master, 1..: slaves)", min=0)
    dst: int = param(1, unit="1", help="receiving peer", min=0)
    link: LinkParams = param(factory=LinkParams, help="this direction's impairments")

    def check(self) -> None:
        if self.src == self.dst:
            raise ConfigError(f"LinkOverride: src and dst must differ, got {self.src} -> {self.dst}")


@dataclasses.dataclass(frozen=True)
class MultilateralScenario(Params):
    """One master (with the operator's hand) and ``n_slaves`` slaves, all linked pairwise."""

    n_slaves: int = param(2, unit="1", help="number of slaves (the first n_slaves of 'slaves' are used)", min=1)
    slaves: tuple[SlaveSpec, ...] = param(factory=_default_slaves, help="the slaves, in peer order 1, 2, ...")
    hand: HandParams = param(factory=_push_hold_retract, help="the operator's hand and what it intends")
    master_plant: DCMotorParams = param(factory=DCMotorParams, help="the master device (RE-40, Table A.1)")
    master_encoder: EncoderParams = param(factory=EncoderParams, help="the master's encoder")
    master_observer: ObserverParams = param(factory=ObserverParams, help="the master's torque observer")
    master_damping_estimate: float = param(0.5, unit="N·m·s/rad",
                                           help="b_hat of the master's environment (the hand) in B_t",
                                           min=0.0, min_exclusive=True)
    task: TaskParams = param(factory=_multilateral_task,
                             help="the task-based law every peer runs (delayed-data gains softened, see the "
                                  "module docstring)")
    link: LinkParams = param(factory=LinkParams, help="impairments of every directed link (each its own state "
                                                      "and seed)")
    link_overrides: tuple[LinkOverride, ...] = param((), help="per-direction exceptions to 'link'")
    dt_s: float = param(1e-4, unit="s", help="control period of every peer", min=0.0, min_exclusive=True)
    duration_s: float = param(10.0, unit="s", help="simulated time", min=0.0, min_exclusive=True)
    seed: int = param(1, unit="1", help="seed of the links' random numbers", min=0)
    hold_window_s: tuple[float, ...] = param((4.5, 6.0), unit="s",
                                             help="(start, end) of the contact hold used by the hold metrics "
                                                  "and 'stable'")

    def check(self) -> None:
        if self.hand.release_s is not None:
            raise ConfigError("MultilateralScenario.hand.release_s: the multilateral runner does not model the "
                              "operator letting go; leave it unset (the bilateral runs do)")
        if len(self.slaves) < self.n_slaves:
            raise ConfigError(f"MultilateralScenario.slaves: {len(self.slaves)} given, n_slaves needs "
                              f"{self.n_slaves}")
        if len(self.hold_window_s) != 2 or not self.hold_window_s[0] < self.hold_window_s[1]:
            raise ConfigError("MultilateralScenario.hold_window_s: must be (start, end) with start < end")
        n = self.n_slaves + 1
        seen = set()
        for k, o in enumerate(self.link_overrides):
            if o.src >= n or o.dst >= n:
                raise ConfigError(f"MultilateralScenario.link_overrides[{k}]: peer {max(o.src, o.dst)} out of "
                                  f"range 0..{n - 1}")
            if (o.src, o.dst) in seen:
                raise ConfigError(f"MultilateralScenario.link_overrides[{k}]: {o.src} -> {o.dst} given twice")
            seen.add((o.src, o.dst))

    @property
    def n_peers(self) -> int:
        return self.n_slaves + 1

    @property
    def active_slaves(self) -> tuple[SlaveSpec, ...]:
        return self.slaves[:self.n_slaves]

    def link_params(self, src: int, dst: int) -> LinkParams:
        for o in self.link_overrides:
            if o.src == src and o.dst == dst:
                return o.link
        return self.link


def link_seed(seed: int, n: int, src: int, dst: int) -> int:
    """Seed of the directed link src -> dst among n peers (for n = 2: the lockstep runner's seeds)."""
    index = src * (n - 1) + (dst if dst < src else dst - 1)
    return seed * n * (n - 1) + index


def _task_law(sc: MultilateralScenario, me: int) -> TaskLaw:
    plants = [sc.master_plant] + [s.plant for s in sc.active_slaves]
    return TaskLaw(sc.task, me, [p.inertia_kgm2 for p in plants], [p.torque_constant_nm_per_a for p in plants],
                   [sc.master_damping_estimate] + [s.damping_estimate for s in sc.active_slaves],
                   [1.0] + [s.alpha for s in sc.active_slaves], [1.0] + [s.beta for s in sc.active_slaves],
                   sc.dt_s, [(-p.current_limit_a, p.current_limit_a) for p in plants])


class Peer:
    """One peer: device, sensors and the task law; ``step(tick, received)`` is read -> update -> write.

    ``received[j]`` is the newest sample held from peer j (None before the first; ignored for j = me). The
    master (index 0) carries the operator's hand, a slave its wall. Mirrors master/side.py and slave/side.py
    for architecture "c" operation by operation, so that two peers reproduce the lockstep runner exactly.
    """

    def __init__(self, me: int, plant_p: DCMotorParams, encoder_p: EncoderParams, observer_p: ObserverParams,
                 law: TaskLaw, dt_s: float, hand: HandParams | None = None, wall: WallParams | None = None):
        self.me = me
        self.dt = dt_s
        self.hand = hand
        self.wall = wall
        if hand is not None:
            self.plant = dc_motor(plant_p, dt_s, hand.stiffness, hand.damping)
        else:
            walls = (wall.spec(),) if wall is not None and wall.enabled else ()
            self.plant = dc_motor(plant_p, dt_s, walls=walls)
        self.state = PlantState()
        self.encoder = Encoder(encoder_p)
        self.observer = ForceObserver(observer_p, plant_p.inertia_kgm2, plant_p.viscous_nms_per_rad,
                                      plant_p.torque_constant_nm_per_a, dt_s)
        self.obs_state = ObserverState()
        self.law = law
        self.law_state = law.new_state()
        self.n = law.n
        self.x_buf = [0.0] * self.n
        self.f_buf = [0.0] * self.n
        self.u = 0.0
        self.f_hat = 0.0
        self.age = 0
        self.seq = 0

    def env_force(self, t: float) -> float:
        """True force of this peer on its environment (N·m): on the hand (master) or on the wall (slave)."""
        if self.hand is not None:
            h = self.hand
            xh, vh = evaluate(h.intent, t)
            return -(h.stiffness * (xh - self.state.x) + h.damping * (vh - self.state.v))
        if self.wall is None or not self.wall.enabled:
            return 0.0
        xw, vw = evaluate(self.wall.position, t)
        return self.plant.contact_force(self.state, xw, vw)

    def step(self, tick: int, received) -> PeerSample:
        t = tick * self.dt
        me = self.me
        x_meas = self.encoder.read(self.state.x)
        f_hat = self.observer.step(self.obs_state, x_meas, self.u)
        xs, fs = self.x_buf, self.f_buf
        age = 0
        for j in range(self.n):
            if j == me:
                xs[j], fs[j] = x_meas, f_hat
                continue
            s = received[j]
            if s is None:
                xs[j] = fs[j] = 0.0
            else:
                xs[j], fs[j] = s.position, s.force
                a = tick - s.sent_tick
                if a > age:
                    age = a
        u = self.law.step(self.law_state, xs, fs, None, age)
        if self.hand is not None:
            xh, vh = evaluate(self.hand.intent, t)
            self.u = self.plant.step(self.state, u, 0.0, xh, vh)
        elif self.wall is not None and self.wall.enabled:
            xw, vw = evaluate(self.wall.position, t)
            self.u = self.plant.step(self.state, u, 0.0, 0.0, 0.0, xw, vw)
        else:
            self.u = self.plant.step(self.state, u, 0.0, 0.0, 0.0)
        self.f_hat = f_hat
        self.age = age
        self.seq += 1
        return PeerSample(self.seq, tick, x_meas, 0.0, f_hat)


def build_peers(sc: MultilateralScenario) -> list[Peer]:
    dt = sc.dt_s
    peers = [Peer(0, sc.master_plant, sc.master_encoder, sc.master_observer, _task_law(sc, 0), dt, hand=sc.hand)]
    for i, s in enumerate(sc.active_slaves, start=1):
        peers.append(Peer(i, s.plant, s.encoder, s.observer, _task_law(sc, i), dt, wall=s.wall))
    return peers


def run(sc: MultilateralScenario) -> dict[str, np.ndarray]:
    """Run the scenario; return the recorded true signals, one row per tick, one column per peer.

    ``t`` (n,), and (n, N) arrays: ``x`` (true positions), ``f`` (true forces on each environment),
    ``u`` (applied currents), ``f_hat`` (observer estimates), ``age`` (age in ticks of the oldest peer data
    each peer used; 0 before any arrived).
    """
    dt = sc.dt_s
    n_p = sc.n_peers
    pairs = [(i, j) for i in range(n_p) for j in range(n_p) if i != j]
    links = {}
    for i, j in pairs:
        lp = sc.link_params(i, j)
        if abs(lp.dt_s - dt) > 1e-15:
            raise ConfigError(f"link {i} -> {j}: dt_s ({lp.dt_s}) must equal dt_s ({dt})")
        links[(i, j)] = Link(lp, seed=link_seed(sc.seed, n_p, i, j))
    peers = build_peers(sc)
    receivers = [[Receiver() if j != i else None for j in range(n_p)] for i in range(n_p)]  # [receiver][sender]
    held = [[None] * n_p for _ in range(n_p)]
    n = int(round(sc.duration_s / dt))
    rec = {"t": np.empty(n)}
    for k in ("x", "f", "u", "f_hat", "age"):
        rec[k] = np.empty((n, n_p))
    t_a, x_a, f_a, u_a, fh_a, age_a = rec["t"], rec["x"], rec["f"], rec["u"], rec["f_hat"], rec["age"]
    outbox: list[list] = [[] for _ in range(n_p)]
    link_list = [(i, j, links[(i, j)], receivers[j][i]) for i, j in pairs]
    for k in range(n):
        t = k * dt
        for i, j, lk, r in link_list:
            held[j][i] = r.receive(lk.step(outbox[i], k))
        t_a[k] = t
        xr, fr = x_a[k], f_a[k]
        for i, p in enumerate(peers):
            xr[i] = p.state.x
            fr[i] = p.env_force(t)
        ur, fhr, ar = u_a[k], fh_a[k], age_a[k]
        for i, p in enumerate(peers):
            outbox[i] = [p.step(k, held[i])]
            ur[i], fhr[i], ar[i] = p.u, p.f_hat, p.age
    return rec


def _contact_stats(f: np.ndarray, hold: np.ndarray) -> tuple[float, int, bool]:
    """(mean contact force in the hold, re-entries in the hold, peak-to-peak rule) of one slave."""
    contact = f > 1e-6
    f_hold = f[hold & contact]
    steady = float(np.mean(f_hold)) if f_hold.size else 0.0
    reentries = int(np.count_nonzero(np.diff(contact[hold].astype(np.int8)) == 1)) if hold.any() else 0
    ptp_ok = True
    if f_hold.size and steady > 0:
        ptp_ok = bool(np.ptp(f_hold) < 0.5 * steady)
    return steady, reentries, ptp_ok


def metrics(sc: MultilateralScenario, rec: dict[str, np.ndarray]) -> tuple[dict, dict]:
    """The multilateral metrics and their units, from the true signals (see the module docstring)."""
    t, x, f = rec["t"], rec["x"], rec["f"]
    slaves = sc.active_slaves
    alphas = np.array([s.alpha for s in slaves])
    betas = np.array([s.beta for s in slaves])
    finite = all(np.all(np.isfinite(v)) for v in rec.values())
    bounded = bool(finite and np.max(np.abs(x)) < _X_BOUND_RAD and np.max(np.abs(f)) < _F_BOUND_NM)
    ep = x[:, 1:] - alphas[None, :] * x[:, :1]
    slave_sum = f[:, 1:] @ betas
    ef = f[:, 0] + slave_sum
    shift = max(sc.link_params(0, i).delay_ticks for i in range(1, sc.n_peers)) * sc.dt_s
    h0, h1 = sc.hold_window_s[0] + shift, sc.hold_window_s[1] + shift
    hold = (t >= h0) & (t <= h1)
    m: dict = {}
    u: dict = {}
    stable = bounded
    drift = float(np.max(np.abs(ep))) if finite and ep.size else math.inf
    stable = stable and drift < _DRIFT_BOUND_RAD
    for i in range(len(slaves)):
        e = ep[:, i]
        steady, reentries, ptp_ok = _contact_stats(f[:, i + 1], hold)
        stable = stable and reentries <= 2 and ptp_ok
        k = i + 1
        m[f"rms_position_error_{k}"] = float(np.sqrt(np.mean(e ** 2))) if finite else math.inf
        m[f"max_position_error_{k}"] = float(np.max(np.abs(e))) if finite else math.inf
        m[f"steady_contact_force_{k}"] = steady
        m[f"peak_contact_force_{k}"] = float(np.max(np.abs(f[:, k]))) if finite else math.inf
        m[f"contact_reentries_in_hold_{k}"] = reentries
        u.update({f"rms_position_error_{k}": "rad", f"max_position_error_{k}": "rad",
                  f"steady_contact_force_{k}": "N·m", f"peak_contact_force_{k}": "N·m",
                  f"contact_reentries_in_hold_{k}": "1"})
    m["max_rms_position_error"] = max(m[f"rms_position_error_{i + 1}"] for i in range(len(slaves)))
    m["rms_force_balance_error"] = float(np.sqrt(np.mean(ef ** 2))) if finite else math.inf
    m["max_force_balance_error"] = float(np.max(np.abs(ef))) if finite else math.inf
    if hold.any() and finite:
        op = float(np.mean(-f[hold, 0]))
        ssum = float(np.mean(slave_sum[hold]))
        herr = float(np.mean(np.abs(ef[hold])))
    else:
        op = ssum = 0.0
        herr = math.inf
    m["operator_force_hold"] = op
    m["slave_force_sum_hold"] = ssum
    m["hold_balance_error"] = herr
    m["hold_balance_ratio"] = herr / ssum if ssum > 0 else math.inf
    m["stable"] = bool(stable)
    u.update({"max_rms_position_error": "rad", "rms_force_balance_error": "N·m", "max_force_balance_error": "N·m",
              "operator_force_hold": "N·m", "slave_force_sum_hold": "N·m", "hold_balance_error": "N·m",
              "hold_balance_ratio": "1", "stable": "bool"})
    return m, u


# ---------------------------------------------------------------------------------------------------------------
# the experiment

#: claim bounds at the default scenario, 0 ms (see report)
POSITION_RMS_BOUND_RAD = 2e-3
FORCE_BALANCE_RMS_BOUND_NM = 2e-3
HOLD_BALANCE_RATIO_BOUND = 0.01
MIN_HOLD_CONTACT_NM = 0.01
STABLE_RULE = ("finite, |x| < 100 rad and |F| < 10 N·m on every peer; no slave drifts off (max |x_i - alpha_i x_0| "
               "< 0.05 rad); per slave in the hold window: <= 2 contact re-entries and contact-force "
               "peak-to-peak < 50 % of its mean")


def _figures(out: Path, sc: MultilateralScenario, rec: dict[str, np.ndarray]) -> list[str]:
    t, x, f = rec["t"], rec["x"], rec["f"]
    slaves = sc.active_slaves
    pos = [("master x_0", x[:, 0], {"color": "k", "linestyle": "--"})]
    err = []
    for i, s in enumerate(slaves, start=1):
        pos.append((f"slave {i} x_{i}", x[:, i], None))
        err.append((f"x_{i} - {s.alpha:g} x_0", 1e3 * (x[:, i] - s.alpha * x[:, 0]), None))
    figures.stacked(out / "multilateral_positions.png", t,
                    [{"ylabel": "position [rad]", "series": pos},
                     {"ylabel": "position error [mrad]", "series": err}],
                    title="Multilateral: positions")
    betas = np.array([s.beta for s in slaves])
    ssum = f[:, 1:] @ betas
    fs = [(f"slave {i} F_{i}", f[:, i], None) for i in range(1, len(slaves) + 1)]
    figures.stacked(out / "multilateral_forces.png", t,
                    [{"ylabel": "force [N·m]", "series": [("operator feels -F_0", -f[:, 0], {"color": "k"}),
                                                         ("sum beta_i F_i", ssum, {"linestyle": "--"})]},
                     {"ylabel": "contact force [N·m]", "series": fs}],
                    title="Multilateral: forces on each environment")
    figures.stacked(out / "multilateral_force_balance.png", t,
                    [{"ylabel": "F_0 + sum beta_i F_i [mN·m]", "series": [("balance error", 1e3 * (f[:, 0] + ssum),
                                                                            None)]}],
                    title="Multilateral: force-balance task error")
    return ["multilateral_positions.png", "multilateral_forces.png", "multilateral_force_balance.png"]


def report(sc: MultilateralScenario, rec: dict[str, np.ndarray], out: Path) -> ExperimentResult:
    """Metrics, figures and claims of a recorded run (``run_experiment`` without the simulation).

    Bounds, for the default scenario at 0 ms:

    * every slave's RMS position error <= 2 mrad: below one encoder count (3.14 mrad), as the two-peer task
      law achieves on its scenario (1.9 mrad);
    * RMS force-balance error <= 2 mN·m: the two-peer issue's transparency bound, 1.8 % of the 0.111 N·m the
      operator holds against. (Its maximum, 4.2 mN·m, is the hand's damping force b_h v_h jumping when the
      operator starts to move at 1 s: the master cannot have moved yet.)
    * over the hold, mean |F_0 + sum beta_i F_i| <= 1 % of the slaves' force sum: the operator feels the sum;
    * every slave is in contact in the hold with at least 10 mN·m (so the sum has two terms) and ``stable``.
    """
    m, u = metrics(sc, rec)
    figs = _figures(out, sc, rec)
    claims = [Claim(f"slave {i} RMS position error x_{i} - alpha_{i} x_0", m[f"rms_position_error_{i}"], "<=",
                    POSITION_RMS_BOUND_RAD, "rad") for i in range(1, sc.n_peers)]
    claims.append(Claim("RMS force-balance error F_0 + sum beta_i F_i", m["rms_force_balance_error"], "<=",
                        FORCE_BALANCE_RMS_BOUND_NM, "N·m"))
    claims.append(Claim("hold: mean |F_0 + sum beta_i F_i| over the slaves' force sum", m["hold_balance_ratio"],
                        "<=", HOLD_BALANCE_RATIO_BOUND, "1"))
    claims += [Claim(f"hold: slave {i} in contact (mean contact force)", m[f"steady_contact_force_{i}"], ">=",
                     MIN_HOLD_CONTACT_NM, "N·m") for i in range(1, sc.n_peers)]
    claims.append(Claim("stable (bounded, no drift, no contact limit cycle; 1 = true)", float(m["stable"]), ">=",
                        1.0, "1"))
    notes = {"link_delay_ms": sc.link.delay_ms, "link_loss_prob": sc.link.loss_prob,
             "stable_rule": STABLE_RULE,
             "bounds_hold_for": "the default scenario at 0 ms; under delay the claims are reported, not promised"}
    return ExperimentResult(metrics=m, units=u, claims=claims, figures=figs, notes=notes)


def run_experiment(sc: MultilateralScenario, out: Path) -> ExperimentResult:
    """Run the scenario, then :func:`report` it."""
    return report(sc, run(sc), out)


register(Experiment("multilateral", "Multilateral: one master, two slaves touching different walls", "none",
                    MultilateralScenario(), run_experiment,
                    description="Section 5.5's task-based law generalised to one master and N-1 slaves "
                                "(not a thesis figure)."))
