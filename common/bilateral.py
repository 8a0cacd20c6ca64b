"""Bilateral control laws of chapter 5, one side at a time.

Each side runs in its own process (or lockstep slot), with its own fresh measurements and the peer's latest
received (delayed) signals, and applies only its own input. Objectives with scaling (5.7)-(5.8):
``x_s = alpha x_m`` and ``F_m = -beta F_s``, forces on each side's environment (the master's environment is
the operator's hand). Unscaled: alpha = beta = 1 (5.1)-(5.2).

* (a) force-position (Fig. 1.2, Section 5.4): :class:`SlavePositionLaw` (SMPC (3.19) tracking ``alpha x_m``)
  and :class:`MasterForceLaw` (SMFC (3.32) tracking ``-beta F_s``).
* (b) force-hybrid (Fig. 5.3): :class:`SlaveHybridLaw` (the cascaded SMHC of chapter 4 with +-F_lim, the
  reflex that bounds the contact force whatever the delay) with the same master.
* (c) task-based decentralised (5.10)-(5.43): :class:`TaskLaw`, the same law on both sides. Position task
  ``sigma_x = C e_x + e_x_dot`` with ``e_x = x_s - alpha x_m`` (5.15)-(5.18), force task
  ``sigma_f = F_m + beta F_s`` (5.16), (5.25); ``B_t = T B`` (5.34) with the environments' estimated damping
  (it is singular without, docs/thesis-interpretation.md), and ``u_k = u_{k-1} - lambda B_t^{-1} (sigma_t_dot + D_t sigma_t)``
  (5.43). The law is written for N >= 2 peers (peer 0 the master, 1..N-1 slaves): N-1 position consensus
  tasks ``x_i - alpha_i x_0`` and one force-balance task ``F_0 + sum_i beta_i F_i``; the two-peer case is
  the thesis's. Every peer computes the whole ``u`` from its fresh own signals and the others' delayed ones
  and applies its own component, so the sides are interchangeable.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from common.jit import kernel
from common.params import ConfigError, Params, param
from common.smc import MODE_NAMES as SMC_MODE_NAMES
from common.smc import (SMFC, SMHC, SMPC, SMFCParams, SMFCState, SMHCParams, SMPCParams, SMPCState, lowpass_coeff,
                        smfc_step, smhc_step, smpc_step)

__all__ = ["SlavePositionLaw", "MasterForceLaw", "SlaveHybridLaw", "TaskParams", "TaskLaw", "TaskState", "PeerSample",
           "SMC_MODE_NAMES"]


@kernel
def slave_position_step(p, s, x_s, x_m_peer, has_u_prev, u_prev, r_dot, has_v, v, n):
    """(a) slave: the SMPC (3.19) on ``e = alpha x_m(delayed) - x_s``; ``p`` = [alpha, SMPC P]."""
    return smpc_step(p[1:], s, p[0] * x_m_peer - x_s, has_u_prev, u_prev, r_dot, has_v, v, True, n)


class SlavePositionLaw:
    """(a) slave: SMPC on ``e = alpha x_m(delayed) - x_s``.

    ``velocity_limit`` (slave units/s; default none): the SMPC's velocity-capped manifold, so the slave device
    itself, not only its reference, stays near the limit; ``step``'s ``r_dot`` is the rate of the reference
    ``alpha x_m`` (slave units/s) and ``v`` the device's velocity estimate (None: ``r_dot - e_dot``).
    """

    def __init__(self, p: SMPCParams, mass: float, input_gain: float, dt_s: float, u_min: float, u_max: float,
                 alpha: float = 1.0, velocity_limit: float = math.inf):
        self.pc = SMPC(p, mass, input_gain, dt_s, u_min, u_max, velocity_limit)
        self.alpha = alpha
        self.P = np.concatenate([[alpha], self.pc.P])

    def new_state(self, s: np.ndarray | None = None) -> SMPCState:
        return SMPCState(s=s)

    def step(self, st: SMPCState, x_s: float, x_m_peer: float, u_applied_prev: float | None = None,
             r_dot: float = 0.0, v: float | None = None, n: int = 1) -> float:
        return float(slave_position_step(self.P, st.s, float(x_s), float(x_m_peer), u_applied_prev is not None,
                                         0.0 if u_applied_prev is None else float(u_applied_prev), float(r_dot),
                                         v is not None, 0.0 if v is None else float(v), int(n)))


@kernel
def master_force_step(p, s, f_m, f_s_peer, has_u_prev, u_prev, n, f_damp=0.0):
    """(a), (b) master: the SMFC (3.32) on ``sigma = -beta F_s(delayed) - f_damp - F_m``; ``p`` = [beta, SMFC P].

    ``f_damp``: a virtual damper's force on the hand (``b_v v_m``, master/side.py), zero in the thesis's law."""
    return smfc_step(p[1:], s, -p[0] * f_s_peer - f_damp, f_m, has_u_prev, u_prev, n)


class MasterForceLaw:
    """(a), (b) master: SMFC on ``sigma = -beta F_s(delayed) - F_m`` (force on the operator's hand)."""

    def __init__(self, p: SMFCParams, mass: float, input_gain: float, dt_s: float, u_min: float, u_max: float,
                 beta: float = 1.0):
        self.fc = SMFC(p, mass, input_gain, dt_s, u_min, u_max)
        self.beta = beta
        self.P = np.concatenate([[beta], self.fc.P])

    def new_state(self, s: np.ndarray | None = None) -> SMFCState:
        return SMFCState(s=s)

    def step(self, st: SMFCState, f_m: float, f_s_peer: float, u_applied_prev: float | None = None,
             n: int = 1) -> float:
        return float(master_force_step(self.P, st.s, float(f_m), float(f_s_peer), u_applied_prev is not None,
                                       0.0 if u_applied_prev is None else float(u_applied_prev), int(n)))


@kernel
def slave_hybrid_step(p, s, x_s, f_s, x_m_peer, has_u_prev, u_prev, r_dot, has_v, v, n):
    """(b) slave: the SMHC reflex (4.12, 4.3) with ``e_p = alpha x_m(delayed) - x_s`` and limits +-F_lim;
    ``p`` = [alpha, F_lim, SMHC P]."""
    f_lim = p[1]
    return smhc_step(p[2:], s, p[0] * x_m_peer - x_s, f_s, f_lim, -f_lim, has_u_prev, u_prev, r_dot, has_v, v, n)


class SlaveHybridLaw:
    """(b) slave: the SMHC reflex with ``e_p = alpha x_m(delayed) - x_s`` and limits +-``force_limit``.

    ``velocity_limit``, ``r_dot``, ``v``: as for :class:`SlavePositionLaw`, on the SMHC's inner SMPC.
    """

    def __init__(self, p: SMHCParams, mass: float, input_gain: float, dt_s: float, u_min: float, u_max: float,
                 force_limit: float, alpha: float = 1.0, velocity_limit: float = math.inf):
        if not (force_limit > 0 and math.isfinite(force_limit)):
            raise ConfigError(f"force_limit: must be a positive finite force, got {force_limit!r}")
        self.hc = SMHC(p, mass, input_gain, dt_s, u_min, u_max, velocity_limit)
        self.alpha = alpha
        self.f_lim = force_limit
        self.P = np.concatenate([[alpha, force_limit], self.hc.P])

    def new_state(self, s: np.ndarray | None = None):
        return self.hc.new_state(s=s)

    def step(self, st, x_s: float, f_s: float, x_m_peer: float, u_applied_prev: float | None = None,
             r_dot: float = 0.0, v: float | None = None, n: int = 1) -> float:
        return float(slave_hybrid_step(self.P, st.s, float(x_s), float(f_s), float(x_m_peer),
                                       u_applied_prev is not None,
                                       0.0 if u_applied_prev is None else float(u_applied_prev), float(r_dot),
                                       v is not None, 0.0 if v is None else float(v), int(n)))


@dataclasses.dataclass(frozen=True)
class TaskParams(Params):
    """Task-based decentralised bilateral control (5.10)-(5.43)."""

    c_per_s: float = param(100.0, unit="1/s", help="C_x of the position task (5.18)", min=0.0)
    d_x_per_s: float = param(150.0, unit="1/s", help="D_t entry of the position task(s)", min=0.0)
    d_f_per_s: float = param(300.0, unit="1/s", help="D_t entry of the force task", min=0.0)
    lam_x: float = param(0.03, unit="1", help="scale on the position rows of the update", min=0.0,
                         min_exclusive=True)
    lam_f: float = param(0.3, unit="1", help="scale on the force row of the update", min=0.0,
                         min_exclusive=True)
    deriv_cutoff_rad_s: float = param(400.0, unit="rad/s", help="low-pass on the task error derivatives",
                                      min=0.0)
    c_delayed_per_s: float = param(60.0, unit="1/s", help="C_x used when the peer's data is old (see "
                                                         "age_scale_ms)", min=0.0)
    d_x_delayed_per_s: float = param(100.0, unit="1/s", help="position-task D used when the peer's data is old",
                                     min=0.0)
    age_scale_ms: float = param(1.0, unit="ms",
                                help="delay-aware softening (beyond the thesis, which does not treat delay here): "
                                     "C and D of the position task blend from the fresh to the delayed values "
                                     "with weight 1/(1 + age/age_scale) on the fresh ones, age the peer data's "
                                     "smoothed age beyond one tick; 0 = always the fresh values", min=0.0)


#: TaskLaw P layout: constants, then per peer alpha, beta and this peer's row of lambda B_t^{-1}
(TL_N, TL_ME, TL_DT, TL_A, TL_C, TL_DX, TL_DF, TL_C_SLOW, TL_DX_SLOW, TL_AGE_SCALE, TL_AGE_A, TL_LO,
 TL_HI) = range(13)
TL_HDR = 13
#: TaskState S layout (n peers): started, smoothed age, then u[n], sig[n], dsig[n], ex[n-1], dex[n-1], and
#: scratch: the new sig[n] and the step's inputs x[n], f[n] (so a compiled caller needs no allocation)
TS_STARTED, TS_AGE = range(2)
TS_U = 2


def task_state_size(n: int) -> int:
    return TS_U + 3 * n + 2 * (n - 1) + 3 * n


class TaskState:
    """``u, sig, dsig, ex, dex`` (arrays), ``started``, ``age``: views of the float64 array ``s``."""

    __slots__ = ("s", "n", "u", "sig", "dsig", "ex", "dex", "sig_new", "x_in", "f_in")

    def __init__(self, n: int, s: np.ndarray | None = None):
        self.s = np.zeros(task_state_size(n)) if s is None else s
        self.s[:] = 0.0
        self.n = n
        o = TS_U
        self.u, self.sig, self.dsig = self.s[o:o + n], self.s[o + n:o + 2 * n], self.s[o + 2 * n:o + 3 * n]
        o += 3 * n
        self.ex, self.dex = self.s[o:o + n - 1], self.s[o + n - 1:o + 2 * n - 2]
        o += 2 * n - 2
        self.sig_new, self.x_in, self.f_in = self.s[o:o + n], self.s[o + n:o + 2 * n], self.s[o + 2 * n:o + 3 * n]

    @property
    def started(self) -> bool:
        return bool(self.s[TS_STARTED])

    @started.setter
    def started(self, b: bool) -> None:
        self.s[TS_STARTED] = float(b)

    @property
    def age(self) -> float:
        return float(self.s[TS_AGE])

    @age.setter
    def age(self, a: float) -> None:
        self.s[TS_AGE] = a


@kernel
def task_step(p, s, x, f, has_u_prev, u_prev, age_ticks, v_limit, r_dot, has_v, v, elapsed):
    """(5.43) ``u_k = u_{k-1} - lambda B_t^{-1} (sigma_t_dot + D_t sigma_t)`` for this peer (:meth:`TaskLaw.step`):
    position tasks ``sigma = C e + e_dot``, ``e = x_i - alpha_i x_0`` (5.15)-(5.18), the force task
    ``F_0 + sum beta_i F_i`` (5.16), (5.25); returns this peer's input."""
    n = int(p[TL_N])
    me = int(p[TL_ME])
    al = p[TL_HDR:TL_HDR + n]
    be = p[TL_HDR + n:TL_HDR + 2 * n]
    row = p[TL_HDR + 2 * n:TL_HDR + 3 * n]
    o = TS_U
    su, ssig, sdsig = s[o:o + n], s[o + n:o + 2 * n], s[o + 2 * n:o + 3 * n]
    o += 3 * n
    sex, sdex = s[o:o + n - 1], s[o + n - 1:o + 2 * n - 2]
    o += 2 * n - 2
    sig = s[o:o + n]
    a, dt = p[TL_A], p[TL_DT]
    if elapsed != 1:
        a, dt = a ** float(elapsed), dt * elapsed
    c, dx = p[TL_C], p[TL_DX]
    scale = p[TL_AGE_SCALE]
    if scale > 0.0:
        age_a = p[TL_AGE_A]
        s[TS_AGE] = age_a * s[TS_AGE] + (1.0 - age_a) * max(age_ticks - 1.0, 0.0)
        w = 1.0 / (1.0 + s[TS_AGE] / scale)
        c = p[TL_C_SLOW] + w * (c - p[TL_C_SLOW])
        dx = p[TL_DX_SLOW] + w * (dx - p[TL_DX_SLOW])
    started = s[TS_STARTED] != 0.0
    x0 = x[0]
    sig[:] = 0.0
    for i in range(1, n):
        e = x[i] - al[i] * x0                                                    # (5.15)
        if not started:
            sex[i - 1] = e
        de = a * sdex[i - 1] + (1.0 - a) * (e - sex[i - 1]) / dt
        sex[i - 1], sdex[i - 1] = e, de
        sig[i - 1] = c * e + de                                                  # (5.18)
        if i == me and v_limit != math.inf:
            v_dev = v if has_v else de + r_dot
            if sig[i - 1] > v_dev + v_limit:
                sig[i - 1] = v_dev + v_limit
            elif sig[i - 1] < v_dev - v_limit:
                sig[i - 1] = v_dev - v_limit
    fs = f[0]
    for j in range(1, n):
        fs += be[j] * f[j]
    sig[n - 1] = fs                                                              # (5.16), (5.25)
    if not started:
        for k in range(n):
            ssig[k] = sig[k]
        s[TS_STARTED] = 1.0
    incr = 0.0
    for k in range(n):
        if k == n - 1:
            ds = a * sdsig[k] + (1.0 - a) * (sig[k] - ssig[k]) / dt
        else:
            ds = (sig[k] - ssig[k]) / dt
        sdsig[k] = ds
        incr += row[k] * (elapsed * ds + elapsed * (dx if k < n - 1 else p[TL_DF]) * sig[k])   # (5.43)
    for k in range(n):
        ssig[k] = sig[k]
    up = u_prev if has_u_prev else su[me]
    u = up - incr
    if u > p[TL_HI]:
        u = p[TL_HI]
    elif u < p[TL_LO]:
        u = p[TL_LO]
    su[me] = u
    return u


class TaskLaw:
    """The task-space law for N peers; ``step`` returns this peer's input.

    ``masses``, ``input_gains``: each peer's plant (M_i, b_u,i); ``damping_estimates``: each peer's
    environment damping estimate b_hat,i (enters B_t's force row); ``alphas``/``betas`` per slave (index 0,
    the master, has alpha = beta = 1 by definition). ``u_limits``: per peer (u_min, u_max).
    """

    def __init__(self, p: TaskParams, me: int, masses, input_gains, damping_estimates, alphas, betas, dt_s: float,
                 u_limits):
        n = len(masses)
        if n < 2:
            raise ConfigError("TaskLaw: needs at least two peers")
        if not (len(input_gains) == len(damping_estimates) == len(alphas) == len(betas) == len(u_limits) == n):
            raise ConfigError("TaskLaw: one mass, input gain, damping estimate, alpha, beta and limit per peer")
        if not 0 <= me < n:
            raise ConfigError(f"TaskLaw: peer index {me} out of range 0..{n - 1}")
        if any(not (d > 0) for d in damping_estimates):
            raise ConfigError("TaskLaw: every damping estimate must be > 0 (B_t is singular otherwise)")
        self.n, self.me, self.dt = n, me, dt_s
        self.alphas = [1.0] + [float(a) for a in alphas[1:]]
        self.betas = [1.0] + [float(b) for b in betas[1:]]
        b = [g / m for g, m in zip(input_gains, masses)]            # B_i = [0; b_u,i / M_i]
        bt = np.zeros((n, n))
        for i in range(1, n):                                       # position rows: sigma_i = C e + e_dot
            bt[i - 1, 0] = -self.alphas[i] * b[0]
            bt[i - 1, i] = b[i]
        for j in range(n):                                          # force row: F_0 + sum beta_j F_j
            bt[n - 1, j] = self.betas[j] * damping_estimates[j] * b[j]
        self.bt = bt
        inv = np.linalg.inv(bt)
        lam = np.array([p.lam_x] * (n - 1) + [p.lam_f])
        # only this peer's row of lambda B_t^{-1} is needed: u_me += -row . (sigma_dot + D sigma)
        self.row = [float(v) for v in (inv * lam[None, :])[me]]
        self.rows = (inv * lam[None, :]).tolist()
        self.d_x, self.d_f = p.d_x_per_s, p.d_f_per_s
        self.c = p.c_per_s
        self.c_slow, self.d_x_slow = p.c_delayed_per_s, p.d_x_delayed_per_s
        self.a = lowpass_coeff(p.deriv_cutoff_rad_s, dt_s)
        self.u_limits = [tuple(map(float, lim)) for lim in u_limits]
        self.age_scale_ticks = p.age_scale_ms * 1e-3 / dt_s
        self.age_a = math.exp(-dt_s / 0.05)   # 50 ms smoothing of the data age
        lo, hi = self.u_limits[me]
        self.P = np.concatenate([[n, me, dt_s, self.a, self.c, self.d_x, self.d_f, self.c_slow, self.d_x_slow,
                                  self.age_scale_ticks, self.age_a, lo, hi], self.alphas, self.betas, self.row])

    def new_state(self, s: np.ndarray | None = None) -> TaskState:
        return TaskState(self.n, s)

    def step(self, st: TaskState, x, f, u_applied_prev: float | None = None, age_ticks: float = 0.0,
             v_limit: float = math.inf, r_dot: float = 0.0, v: float | None = None, n: int = 1) -> float:
        """``x[i]``, ``f[i]``: positions and forces of every peer (own fresh, others as last received);
        ``age_ticks``: how old the oldest peer data is (ticks since it was sent).

        ``v_limit`` (a slave peer's speed limit, its units/s; beyond the thesis, default none): this peer's
        position task slides on a velocity-capped manifold, as :class:`common.smc.SMPC` does. Its task error
        ``e = x_me - alpha x_0`` has ``sigma = C e + e_dot = x_me_dot - (alpha x_0_dot - C e)``: the manifold
        asks the slave to move at ``alpha x_0_dot - C e``, and clipping ``sigma`` to ``[v - v_limit,
        v + v_limit]`` (``v`` the slave's velocity; None: ``e_dot + r_dot``, ``r_dot`` the rate of
        ``alpha x_0``) caps that at ``v_limit``. The clip is continuous and acts in this peer's own update only
        (the limit is the slave's, whatever its peers compute); with ``v_limit`` infinite the law is unchanged
        bit for bit. ``n``: ticks since this peer's last step (1 normally, more after missed ticks): the task
        errors' derivatives and the reaching terms use the real elapsed time (as :meth:`common.smc.SMPC.step`);
        1 is (5.43) bit for bit."""
        st.x_in[:] = x
        st.f_in[:] = f
        return float(task_step(self.P, st.s, st.x_in, st.f_in, u_applied_prev is not None,
                               0.0 if u_applied_prev is None else float(u_applied_prev), float(age_ticks),
                               float(v_limit), float(r_dot), v is not None, 0.0 if v is None else float(v), int(n)))


class PeerSample:
    """What one side tells the other each tick (the lockstep stand-in for a wire message).

    ``seq`` and ``sent_tick`` let :class:`link.receiver.Receiver` keep the newest and know its age;
    ``position`` (rad or m), ``velocity``, ``force`` (on the side's environment), ``mode`` (slave: the SMHC
    mode, ``MODE_*`` of :mod:`common.smc`).
    """

    __slots__ = ("seq", "sent_tick", "epoch", "position", "velocity", "force", "mode")

    def __init__(self, seq: int, sent_tick: int, position: float, velocity: float, force: float, mode: int = 0,
                 epoch: int = 0):
        self.seq = seq
        self.sent_tick = sent_tick
        self.epoch = epoch
        self.position = position
        self.velocity = velocity
        self.force = force
        self.mode = mode


class SideArrays:
    """Builds a side's two arrays for its compiled step: ``P`` (parameters) and ``S`` (state), each a header of
    named slots followed by its components' blocks, whose offsets are stored in ``P`` (so a compiled caller
    finds every block from ``P`` alone). ``S`` is allocated first (:meth:`state`) so the components' state
    objects can be built as views of it; ``P`` is assembled at the end (:meth:`param` then :meth:`build_p`)."""

    def __init__(self, p_header: int, s_sizes: dict[str, int], s_header: int):
        self._p_blocks: list[np.ndarray] = [np.zeros(p_header)]
        self._p_len = p_header
        self._s_off: dict[str, int] = {}
        o = s_header
        for name, size in s_sizes.items():
            self._s_off[name] = o
            o += size
        self.S = np.zeros(o)
        self._s_size = dict(s_sizes)

    def state(self, name: str) -> np.ndarray:
        o = self._s_off[name]
        return self.S[o:o + self._s_size[name]]

    def s_offset(self, name: str) -> int:
        return self._s_off[name]

    def param(self, block) -> int:
        """Append a parameter block; returns its offset in P."""
        block = np.asarray(block, dtype=float).ravel()
        o = self._p_len
        self._p_blocks.append(block)
        self._p_len += block.size
        return o

    def build_p(self, header: dict[int, float]) -> np.ndarray:
        P = np.concatenate(self._p_blocks)
        for i, v in header.items():
            P[i] = v
        return P
