"""The verdict over a whole bilateral run: is it stable, and if not, what oscillates, how much, where.

:func:`judge` reads the true signals a lockstep run records (:func:`experiments.lockstep.run` / ``run_nodes``:
``t, x_m, x_s, f_m, f_s, u_m, u_s``) and the scenario, and returns a :class:`Verdict`;
:func:`experiments.lockstep.metrics` puts its numbers into the bilateral metrics (so into the sweep's
``results.json`` and ``report.md``). Forces follow the code base's convention (``common/plants.py``, eq. 3.4):
``f_s`` is the slave's force **on the wall**, ``f_m`` the master's force **on the operator's hand**; both are
"force on the environment".

``stable`` is True only when all of these hold (each is also reported on its own):

1. **Finite and bounded** (:attr:`Verdict.bounded`): every recorded signal finite, ``|x| < 100 rad`` and
   ``|F| < 10 N·m`` (a PEA slave: ``|x_s| < 0.1 mm``, ``|F_s| < 100 N``), as before this module.
2. **No contact limit cycle in the hold** (:attr:`Verdict.hold_ok`, the thesis's test, unchanged): within
   ``hold_window_s`` shifted by the master-to-slave delay the slave leaves and re-enters contact at most twice,
   and the contact force's peak-to-peak stays below 50 % of its mean.
3. **No oscillation anywhere in the run** (:attr:`Verdict.oscillations`): contact or free space, before,
   during or after the hold, in any of ``x_m``, ``x_s``, ``f_m``, ``f_s``. See "Oscillation" below.
4. **No actuator saturated for long** (:attr:`Verdict.saturated_long`): no side's actuator (RE-40 current,
   PEA voltage) sits at its limit for 10 ms or more at a stretch, nor for 1 % of the run in total.
   Why 10 ms: at 10 A the RE-40 (Table A.1) accelerates free at K_t i / J = 1.2e4 rad/s², so 10 ms at the rail
   is 120 rad/s and 0.6 rad of travel: half the default push, hundreds of times the operator's speed. It is
   also the position loop's own time constant (1/C_x = 10 ms for C_x = 100 /s): a command pinned at the rail
   for longer than that is no longer the sliding-mode law acting but the amplifier. Saturating for a tick or
   a few at an encoder edge or a first contact is a transient and allowed; 1 % of a 10 s run is 100 ms.
5. **Settled after the operator lets go** (:attr:`Verdict.release`, only with ``master.hand.release_s``):
   from :data:`RELEASE_SETTLE_S` (1 s) after the hand lets go to the end of the run, both devices stay within
   their position swing threshold (below: 10 encoder counts peak-to-peak for the RE-40). A device that drifts
   off, rings or runs away after it is not settled: the classic haptic stability test.

Oscillation
    Each signal is reduced to its **turning points with hysteresis** (:func:`turning_points`): a new maximum
    (minimum) is confirmed only once the signal has fallen (risen) from it by the signal's swing threshold
    ``h``. Anything that reverses by less than ``h`` (encoder quantisation, the SMC's chattering, sensor
    noise) leaves no turning point at all, and slow monotonic motion (the operator's approach) leaves none
    either. Consecutive turning points at most :data:`MAX_HALF_PERIOD_S` apart form an **episode**
    (:func:`episodes`); an episode of at least :data:`MIN_CYCLES` full cycles is an oscillation when it is

    * growing: the swings grow by 5 % a cycle or more (a log-linear fit of swing against time, over the
      swings after the first cycle, in which any ring builds up as its excitation reaches it; a constant
      limit cycle reads within 2 % of 1), or
    * sustained: it lasts :data:`SUSTAIN_S` (1 s) or more, whatever its decay: the issue asks both devices to
      settle within 1 s, and a ring that outlasts that is not settled, or
    * unfinished: it is still going when the run ends (its last turning point within one
      :data:`MAX_HALF_PERIOD_S` of the end) and it is not clearly decaying (less than 10 % a cycle).

    Growing and unfinished need :data:`MIN_CYCLES` cycles after the first to be judged: a ring that the end of
    the record cuts after three cycles (the PEA pair's master rings for ~0.1 s at each corner of the operator's
    intent, and its run ends 40 ms after the last corner) is too short to tell from a settling one.

    A decaying ring (first contact, a release) that dies out within 1 s is not an oscillation. An episode's
    amplitude is half the median swing (peak, not peak-to-peak, for a sinusoid its amplitude), its frequency
    the inverse of the median time across three consecutive turning points (a period); "where" is its time window, the share of its
    samples in contact, and the phase of the run it overlaps (approach, contact, retract, after). (Each
    swing is averaged with the next, so that slow motion under the oscillation, which lengthens the swings
    one way and shortens them the other, cancels.)

    Swing thresholds ``h`` (peak-to-peak; :func:`thresholds`):

    * positions, RE-40: 10 encoder counts (2000 counts/rev: 31.4 mrad; an amplitude of 15.7 mrad). The
      encoder's quantisation is one count and the SMC's chattering at a count edge moves the true position by
      a count or two, so 10 counts is 5x above both; it is 2.5 % of the default 1.25 rad push. A PEA slave:
      ``max(alpha x 10 counts, 50 x the strain gauge's noise)`` (5 nm with the 0.1 nm gauge; the scaled
      experiments move 25 nm).
    * slave contact force: 50 % of the slave's force limit (15 mN·m of the default 30): the bound the thesis's
      hold test puts on the force's peak-to-peak (50 % of the mean, and the reflex's mean is its limit), and
      25x the 2 % steady ripple the reflex holds. Master force on the hand: the same, times beta (what the
      operator feels at the limit, eq. 5.8).

Energy (passivity observer on each port, Hannaford & Ryu's time-domain integral of power)
    ``energy_port_master = ∫ f_m v_m dt`` and ``energy_port_slave = ∫ f_s v_s dt`` (J; computed as ∫ f dx on
    the true positions, trapezoidal). With forces on the environment, **positive means energy flowed out of
    the teleoperator into its environment**: into the operator's hand (master) or into the wall (slave);
    negative, that the environment did work on the device (the operator pushing it). The teleoperator (both
    devices, their controllers and the link) starts at rest, so it is passive only if what it has given out
    never exceeds what it was given: ``energy_net_out_max`` = max over time of the sum of both ports' energy,
    > 0 means the controllers and the link created energy (an active two-port). ``energy_actuator_master``,
    ``energy_actuator_slave`` = ∫ b_u u v dt, the work each controller's actuator did on its device
    (b_u = K_t; a PEA: T_em times the commanded voltage, ignoring the hysteresis): positive = the controller
    injected energy into the device, negative = it braked it.

Drag in named windows
    From the operator's intent (``master.hand.intent`` keyframes: its motion starts at the first keyframe
    after which the value changes, ends at the last change) and the contact signal ``f_s > 0`` as the master
    learns of it (shifted by the slave-to-master delay): ``approach`` = motion start to the first felt contact;
    ``retract`` = the last felt contact's end to the motion's end. Drag = RMS of ``f_m`` over the window (0 and
    a zero-length window when there is none). ``free_motion_drag`` (every free sample, bounces included) stays.

Felt vs true wall stiffness
    ``felt_stiffness``: least-squares slope of the force felt along the wall's normal, ``-side f_m``, against
    the master's position, over the felt contact samples (N·m/rad at the master); the true one, through the
    scalings, is ``reflected_stiffness = alpha beta K_e``; ``felt_stiffness_ratio`` is their ratio.
    ``felt_force_ratio_hold``: mean felt force in the hold over the true wall's force at the operator's
    commanded penetration ``beta K_e side (alpha x_m - x_w)``: 1 is a transparent wall, below 1 a wall felt
    softer (the reflex of architecture b limits it by design).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from common.jit import kernel

__all__ = ["Episode", "Verdict", "judge", "turning_points", "episodes", "thresholds", "port_energy",
           "saturation", "SIGNALS", "MIN_CYCLES", "MAX_HALF_PERIOD_S", "SUSTAIN_S", "GROWING_PER_CYCLE",
           "SAT_LONG_S", "SAT_TOTAL_FRACTION", "COUNTS_FOR_SWING", "FORCE_SWING_OF_LIMIT"]

#: the signals searched for oscillations, in this order (``oscillation_signal`` is an index into it)
SIGNALS = ("x_m", "x_s", "f_m", "f_s")
#: an episode needs this many full cycles (2 turning points each) to be an oscillation
MIN_CYCLES = 3
#: turning points further apart than this end an episode (oscillations of 0.5 Hz and faster; the operator's
#: own reversals, seconds apart and a few per run, never make three cycles)
MAX_HALF_PERIOD_S = 1.0
#: an episode this long is not settling (the issue: devices settle within 1 s)
SUSTAIN_S = 1.0
#: swings growing by this factor a cycle or more: a growing oscillation
GROWING_PER_CYCLE = 1.05
#: an unfinished episode (still going at the end of the run) decaying faster than this a cycle is settling
DECAYING_PER_CYCLE = 0.9
#: saturation: at the rail this long at a stretch, or this share of the run, is "long"
SAT_LONG_S = 0.010
#: the operator letting go (``master.hand.release_s``): both devices must be at rest this long after it
#: (issue 11: "letting go of the master never makes either device run away; both settle within 1 s")
RELEASE_SETTLE_S = 1.0
SAT_TOTAL_FRACTION = 0.01
#: position swing threshold in encoder counts (RE-40); force swing threshold as a share of the force limit
COUNTS_FOR_SWING = 10
FORCE_SWING_OF_LIMIT = 0.5
#: PEA slave position swing threshold in strain-gauge noise standard deviations
PEA_NOISE_FOR_SWING = 50.0
#: bounds of 'bounded' (as experiments/lockstep.py has always had them)
RE40_POSITION_BOUND_RAD, RE40_FORCE_BOUND_NM = 100.0, 10.0
PEA_POSITION_BOUND_M, PEA_FORCE_BOUND_N = 1e-4, 100.0


@dataclasses.dataclass(frozen=True)
class Episode:
    """A run of swings of one signal larger than its threshold, turning points at most
    :data:`MAX_HALF_PERIOD_S` apart."""

    signal: str
    start_s: float
    end_s: float
    cycles: float                 # full cycles (turning points - 1) / 2
    amplitude: float              # half the median swing, consecutive swings averaged (signal units)
    frequency_hz: float           # 1 / the median period (two consecutive half periods)
    growth_per_cycle: float       # swing ratio per cycle from a log-linear fit (1: constant)
    max_swing: float              # largest peak-to-peak swing (signal units)
    threshold: float              # the swing threshold h (peak-to-peak) it was found with
    contact_fraction: float       # share of its samples in which the slave touches the wall
    kind: str                     # "growing", "sustained", "unfinished" or "settling"
    phase: str = ""               # the run's phase(s) it overlaps: approach, contact, retract, after, ...

    @property
    def oscillating(self) -> bool:
        return self.kind != "settling"

    def describe(self, unit: str = "") -> str:
        where = "contact" if self.contact_fraction >= 0.5 else "free space"
        u = " " + unit if unit else ""
        return (f"{self.kind} oscillation of {self.signal}: amplitude {self.amplitude:.4g}{u} (largest "
                f"{0.5 * self.max_swing:.4g}{u}) at {self.frequency_hz:.3g} Hz, {self.start_s:.2f}-{self.end_s:.2f} s ({self.cycles:g} cycles, "
                f"{where}: {100 * self.contact_fraction:.0f} % in contact; {self.phase or 'no named phase'}), "
                f"x{self.growth_per_cycle:.3g} a cycle")


@dataclasses.dataclass
class Verdict:
    """The whole-run verdict (module docstring): ``stable`` and the figures behind it."""

    stable: bool
    bounded: bool
    hold_ok: bool
    contact_reentries_in_hold: int
    hold_ptp_ok: bool
    saturated_long: bool
    oscillations: list[Episode]
    settling: list[Episode]
    saturation: dict[str, tuple[float, float]]     # side -> (fraction of ticks at the rail, longest stretch s)
    energy: dict[str, float]
    windows: dict[str, tuple[float, float]]
    drag: dict[str, float]
    felt: dict[str, float]
    thresholds: dict[str, float]
    units: dict[str, str]
    #: the operator letting go: ``release_s`` (None: never), ``settled`` (both devices within their position
    #: swing threshold from ``RELEASE_SETTLE_S`` after it to the end), ``settle_s`` (from the release to the
    #: first instant after which both stay within it; the rest of the run if never), ``motion_x_m`` /
    #: ``motion_x_s`` (their peak-to-peak from release + 1 s to the end), ``judged`` (the run lasts that long)
    release: dict = dataclasses.field(default_factory=lambda: {"release_s": None, "settled": True, "judged": False,
                                                               "settle_s": 0.0, "motion_x_m": 0.0,
                                                               "motion_x_s": 0.0})
    #: when each side's drive tripped (its overspeed or travel trip, common/drive.py), s; absent: it did not.
    #: A tripped run is never stable: the safety net caught what the control let happen.
    trips: dict = dataclasses.field(default_factory=dict)

    @property
    def worst(self) -> Episode | None:
        """The oscillation with the largest swing relative to its threshold (None: none)."""
        if not self.oscillations:
            return None
        return max(self.oscillations, key=lambda e: e.max_swing / e.threshold)

    def reasons(self) -> list[str]:
        """Why the run is not stable (empty when it is)."""
        out = []
        if not self.bounded:
            out.append("a signal is not finite or leaves its bound")
        if not self.hold_ok:
            out.append(f"contact limit cycle in the hold ({self.contact_reentries_in_hold} re-entries"
                       + ("" if self.hold_ptp_ok else ", force peak-to-peak >= 50 % of its mean") + ")")
        for e in self.oscillations:
            out.append(e.describe(self.units.get(e.signal, "")))
        for side, (frac, longest) in self.saturation.items():
            if longest >= SAT_LONG_S or frac >= SAT_TOTAL_FRACTION:
                out.append(f"{side} actuator saturated {100 * frac:.2f} % of the run, longest {1e3 * longest:.1f} ms")
        for side, t_s in self.trips.items():
            out.append(f"the {side}'s drive tripped at {t_s:.4f} s (overspeed or travel limit: it braked from "
                       f"then on)")
        r = self.release
        if not r["settled"]:
            out.append(f"after the operator let go at {r['release_s']:g} s the devices did not settle within "
                       f"{RELEASE_SETTLE_S:g} s: from then on x_m moved {r['motion_x_m']:.4g} "
                       f"{self.units.get('x_m', '')} and x_s {r['motion_x_s']:.4g} {self.units.get('x_s', '')} "
                       f"(peak to peak)")
        return out

    def metrics(self) -> tuple[dict, dict]:
        """The verdict's numbers as metric keys (all finite numbers or bools, as the sweep's records need)."""
        w = self.worst
        m = {
            "bounded": bool(self.bounded),
            "hold_limit_cycle": not self.hold_ok,
            "oscillating": bool(self.oscillations),
            "oscillation_count": len(self.oscillations),
            "oscillation_signal": SIGNALS.index(w.signal) if w else -1,
            "oscillation_amplitude": w.amplitude if w else 0.0,
            "oscillation_peak_amplitude": 0.5 * w.max_swing if w else 0.0,
            "oscillation_amplitude_ratio": (2 * w.amplitude / w.threshold) if w else 0.0,
            "oscillation_frequency_hz": w.frequency_hz if w else 0.0,
            "oscillation_start_s": w.start_s if w else 0.0,
            "oscillation_end_s": w.end_s if w else 0.0,
            "oscillation_contact_fraction": w.contact_fraction if w else 0.0,
            "oscillation_growth_per_cycle": w.growth_per_cycle if w else 0.0,
            "release_settled": bool(self.release["settled"]),
            "release_settle_s": float(self.release["settle_s"]),
            "release_motion_x_m": float(self.release["motion_x_m"]),
            "release_motion_x_s": float(self.release["motion_x_s"]),
            "saturation_fraction_master": self.saturation["master"][0],
            "saturation_longest_master_s": self.saturation["master"][1],
            "saturation_fraction_slave": self.saturation["slave"][0],
            "saturation_longest_slave_s": self.saturation["slave"][1],
            "saturated_long": bool(self.saturated_long),
            "drive_tripped": bool(self.trips),
            "drive_trip_s": min(self.trips.values()) if self.trips else -1.0,
        }
        m.update(self.energy)
        for name in ("approach", "retract"):
            a, b = self.windows[name]
            m[f"drag_{name}"] = self.drag[name]
            m[f"{name}_start_s"], m[f"{name}_end_s"] = a, b
        m.update(self.felt)
        m = {k: (v if isinstance(v, (bool, int)) else _finite(v)) for k, v in m.items()}
        u = self.units
        units = {"bounded": "bool", "hold_limit_cycle": "bool", "oscillating": "bool", "oscillation_count": "1",
                 "oscillation_signal": "index into " + "/".join(SIGNALS) + " (-1: none)",
                 "oscillation_amplitude": "unit of the signal", "oscillation_peak_amplitude": "unit of the signal",
                 "oscillation_amplitude_ratio": "1",
                 "oscillation_frequency_hz": "Hz", "oscillation_start_s": "s", "oscillation_end_s": "s",
                 "oscillation_contact_fraction": "1", "oscillation_growth_per_cycle": "1",
                 "saturation_fraction_master": "1", "saturation_longest_master_s": "s",
                 "saturation_fraction_slave": "1", "saturation_longest_slave_s": "s", "saturated_long": "bool",
                 "drive_tripped": "bool", "drive_trip_s": "s (-1: none)",
                 "drag_approach": "N·m", "drag_retract": "N·m", "approach_start_s": "s", "approach_end_s": "s",
                 "retract_start_s": "s", "retract_end_s": "s",
                 "felt_stiffness": "N·m/rad", "felt_stiffness_ratio": "1", "felt_force_ratio_hold": "1"}
        units.update({k: "J" for k in self.energy})
        if w:
            units["oscillation_amplitude"] = units["oscillation_peak_amplitude"] = u.get(w.signal, "")
        return m, units


def _finite(v: float) -> float:
    v = float(v)
    return v if math.isfinite(v) else 0.0


# ---------------------------------------------------------------------------------------------------------
# oscillation


@kernel
def _zigzag(y, h, out):
    """The turning points of ``y`` with hysteresis ``h`` into ``out``; returns how many (compiled: one pass)."""
    n = y.size
    m = 0
    hi = 0
    lo = 0
    trend = 0
    for j in range(1, n):
        x = y[j]
        if trend == 0:
            if x > y[hi]:
                hi = j
            if x < y[lo]:
                lo = j
            if y[hi] - y[lo] >= h:
                if hi > lo:
                    out[m] = lo
                    trend = 1
                else:
                    out[m] = hi
                    trend = -1
                m += 1
        elif trend > 0:
            if x > y[hi]:
                hi = j
            elif y[hi] - x >= h:
                out[m] = hi
                m += 1
                trend = -1
                lo = j
        else:
            if x < y[lo]:
                lo = j
            elif x - y[lo] >= h:
                out[m] = lo
                m += 1
                trend = 1
                hi = j
    if trend > 0:
        out[m] = hi          # the end of the last swing (at least h from the previous point)
        m += 1
    elif trend < 0:
        out[m] = lo
        m += 1
    return m


def turning_points(y: np.ndarray, h: float) -> np.ndarray:
    """Indices of ``y``'s turning points with hysteresis ``h`` (peak-to-peak): alternate maxima and minima,
    each confirmed by the signal moving ``h`` or more away from it; the end of the final swing is included
    when that swing is at least ``h``. Reversals smaller than ``h`` leave none. ``y`` must be finite."""
    y = np.ascontiguousarray(y, dtype=np.float64)
    if y.size < 2 or not h > 0:
        return np.zeros(0, dtype=np.int64)
    out = np.empty(y.size + 1, dtype=np.int64)
    m = _zigzag(y, float(h), out)
    return out[:m].copy()


def episodes(t: np.ndarray, y: np.ndarray, h: float, signal: str = "y", contact: np.ndarray | None = None,
             min_cycles: float = MIN_CYCLES) -> list[Episode]:
    """The episodes of ``y`` (module docstring) with at least ``min_cycles`` cycles, each classified."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    ok = np.isfinite(y) & np.isfinite(t)
    if not ok.all():
        t, y = t[ok], y[ok]
        contact = None if contact is None else np.asarray(contact)[ok]
    tp = turning_points(y, h)
    if tp.size < 2 * min_cycles + 1:
        return []
    tt = t[tp]
    gaps = np.diff(tt)
    breaks = np.flatnonzero(gaps > MAX_HALF_PERIOD_S)
    bounds = np.concatenate(([0], breaks + 1, [tp.size]))
    t_end = t[-1]
    out = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        idx = tp[a:b]
        if idx.size < 2 * min_cycles + 1:
            continue
        te = t[idx]
        sw = np.abs(np.diff(y[idx]))
        half = np.diff(te)
        cycles = (idx.size - 1) / 2.0
        freq = 1.0 / float(np.median(half[1:] + half[:-1]))     # a full period: two consecutive halves
        tm = 0.5 * (te[1:] + te[:-1])
        # growth per cycle from a log-linear fit of the swings, leaving out the first cycle (two swings): any
        # ring builds up over its first cycle as the excitation (a keyframe corner, a contact) reaches it
        judged = sw.size - 2 >= 2 * min_cycles
        g_sw, g_tm = (sw[2:], tm[2:]) if judged else (sw, tm)
        slope = np.polyfit(g_tm, np.log(g_sw), 1)[0] if g_sw.size >= 2 and np.ptp(g_tm) > 0 else 0.0
        growth = float(math.exp(min(slope / freq, 50.0)))
        duration = float(te[-1] - te[0])
        if judged and growth >= GROWING_PER_CYCLE:
            kind = "growing"
        elif duration >= SUSTAIN_S:
            kind = "sustained"
        elif judged and t_end - te[-1] <= MAX_HALF_PERIOD_S and growth >= DECAYING_PER_CYCLE:
            kind = "unfinished"
        else:
            kind = "settling"
        cf = float(np.mean(contact[idx[0]:idx[-1] + 1])) if contact is not None else 0.0
        out.append(Episode(signal=signal, start_s=float(te[0]), end_s=float(te[-1]), cycles=cycles,
                           amplitude=0.25 * float(np.median(sw[1:] + sw[:-1])), frequency_hz=freq,
                           growth_per_cycle=growth, max_swing=float(np.max(sw)), threshold=float(h), contact_fraction=cf, kind=kind))
    return out


def thresholds(sc) -> dict[str, float]:
    """Peak-to-peak swing thresholds per signal for scenario ``sc`` (module docstring)."""
    count = 2.0 * math.pi / sc.master.encoder.counts_per_rev
    h_xm = COUNTS_FOR_SWING * count
    if sc.slave.plant_kind == "pea":
        h_xs = max(sc.alpha * h_xm, PEA_NOISE_FOR_SWING * sc.slave.strain_gauge.noise_std)
    else:
        h_xs = COUNTS_FOR_SWING * 2.0 * math.pi / sc.slave.encoder.counts_per_rev
    h_fs = FORCE_SWING_OF_LIMIT * sc.slave.force_limit
    return {"x_m": h_xm, "x_s": h_xs, "f_m": sc.beta * h_fs, "f_s": h_fs}


# ---------------------------------------------------------------------------------------------------------
# energy, saturation, windows


def port_energy(x: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Cumulative ∫ f v dt = ∫ f dx along the record (trapezoidal; 0 at the first sample; NaN samples add 0)."""
    x = np.asarray(x, dtype=float)
    f = np.asarray(f, dtype=float)
    w = 0.5 * (f[1:] + f[:-1]) * np.diff(x)
    w[~np.isfinite(w)] = 0.0
    return np.concatenate(([0.0], np.cumsum(w)))


def saturation(u: np.ndarray, lo: float, hi: float, dt: float) -> tuple[float, float]:
    """(share of ticks with the actuator at a rail, longest stretch at a rail in s)."""
    u = np.asarray(u, dtype=float)
    tol = 1e-6 * max(abs(lo), abs(hi))
    at = np.isfinite(u) & ((u >= hi - tol) | (u <= lo + tol))
    if not at.any():
        return 0.0, 0.0
    # longest run of True
    e = np.diff(np.concatenate(([0], at.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(e == 1), np.flatnonzero(e == -1)
    return float(np.mean(at)), float(np.max(ends - starts) * dt)


def _motion_span(intent) -> tuple[float, float] | None:
    """(start, end) of the operator's intended motion from keyframes; None for other trajectories."""
    if getattr(intent, "kind", None) != "keyframes" or len(intent.times_s) < 2:
        return None
    ts, vs = intent.times_s, intent.values
    moving = [i for i in range(len(ts) - 1) if vs[i + 1] != vs[i]]
    if not moving:
        return None
    return float(ts[moving[0]]), float(ts[moving[-1] + 1])


def _intervals(mask: np.ndarray) -> list[tuple[int, int]]:
    e = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return list(zip(np.flatnonzero(e == 1), np.flatnonzero(e == -1)))


# ---------------------------------------------------------------------------------------------------------
# the verdict


def judge(sc, rec: dict[str, np.ndarray]) -> Verdict:
    """The verdict over the whole run ``rec`` of scenario ``sc`` (module docstring)."""
    t, xm, xs, fm, fs = (np.asarray(rec[k], dtype=float) for k in ("t", "x_m", "x_s", "f_m", "f_s"))
    dt = sc.dt_s
    n = t.size
    pea = sc.slave.plant_kind == "pea"
    finite = all(np.all(np.isfinite(np.asarray(v, dtype=float))) for v in rec.values())
    x_s_bound, f_s_bound = (PEA_POSITION_BOUND_M, PEA_FORCE_BOUND_N) if pea else (RE40_POSITION_BOUND_RAD,
                                                                                    RE40_FORCE_BOUND_NM)
    bounded = bool(finite and np.max(np.abs(xm)) < RE40_POSITION_BOUND_RAD and np.max(np.abs(xs)) < x_s_bound
                   and np.max(np.abs(fs)) < f_s_bound and np.max(np.abs(fm)) < RE40_FORCE_BOUND_NM)
    contact = fs > 1e-6            # NaN compares False: a missing sample is not contact

    # -- the thesis's hold-window test (unchanged from experiments/lockstep.py)
    shift = sc.to_slave.delay_ticks * dt
    h0, h1 = sc.hold_window_s[0] + shift, sc.hold_window_s[1] + shift
    hold = (t >= h0) & (t <= h1)
    if not hold.any():
        hold = t >= 0.5 * t[-1]
    f_hold = fs[hold & contact]
    reentries = int(np.count_nonzero(np.diff(contact[hold].astype(np.int8)) == 1)) if hold.any() else 0
    ptp_ok = True
    if f_hold.size and np.mean(f_hold) > 0:
        ptp_ok = bool(np.ptp(f_hold) < 0.5 * np.mean(f_hold))
    hold_ok = reentries <= 2 and ptp_ok

    # -- windows: the operator's motion (intent keyframes) and contact as the master learns of it
    lag = sc.to_master.delay_ticks
    felt_contact = np.zeros(n, bool)
    if lag < n:
        felt_contact[lag:] = contact[:n - lag]
    span = _motion_span(sc.master.hand.intent)
    m0, m1 = span if span else (float(t[0]), float(t[-1]) + dt)
    iv = _intervals(felt_contact)
    if iv:
        c0, c1 = float(t[iv[0][0]]), (float(t[iv[-1][1]]) if iv[-1][1] < n else float(t[-1]) + dt)
        approach = (m0, max(m0, c0))
        retract = (c1, max(c1, m1)) if c1 < m1 else (c1, c1)
    else:
        approach, retract = (m0, m1), (m1, m1)
    windows = {"approach": approach, "retract": retract}

    def rms_in(w):
        sel = (t >= w[0]) & (t < w[1]) & np.isfinite(fm)
        return float(np.sqrt(np.mean(fm[sel] ** 2))) if sel.any() else 0.0
    drag = {k: rms_in(w) for k, w in windows.items()}

    # -- phases for the oscillations' "where"
    phases = [("approach", approach), ("retract", retract)]
    if iv:
        phases.append(("contact", (approach[1], retract[0])))
        phases.append(("after", (max(retract[1], m1), float(t[-1]) + dt)))
    phases.append(("hold", (h0, h1)))

    # -- oscillations
    th = thresholds(sc)
    sig = {"x_m": xm, "x_s": xs, "f_m": fm, "f_s": fs}
    found: list[Episode] = []
    for name in SIGNALS:
        for e in episodes(t, sig[name], th[name], name, contact):
            ph = [p for p, (a, b) in phases if b > a and e.start_s < b and e.end_s >= a]
            found.append(dataclasses.replace(e, phase=", ".join(ph)))
    osc = [e for e in found if e.oscillating]
    settling = [e for e in found if not e.oscillating]

    # -- saturation
    if pea:
        lo_s, hi_s = sc.slave.pea.voltage_min_v, sc.slave.pea.voltage_max_v
    else:
        lo_s, hi_s = -sc.slave.plant.current_limit_a, sc.slave.plant.current_limit_a
    lim_m = sc.master.plant.current_limit_a
    sat = {"master": saturation(rec["u_m"], -lim_m, lim_m, dt) if "u_m" in rec else (0.0, 0.0),
           "slave": saturation(rec["u_s"], lo_s, hi_s, dt) if "u_s" in rec else (0.0, 0.0)}
    sat_long = any(longest >= SAT_LONG_S - 0.5 * dt or frac >= SAT_TOTAL_FRACTION
                   for frac, longest in sat.values())

    # -- energy (passivity observer on each port; module docstring for the signs)
    e_m, e_s = port_energy(xm, fm), port_energy(xs, fs)
    net = e_m + e_s
    b_m = sc.master.plant.torque_constant_nm_per_a
    b_s = sc.slave.pea.force_constant_n_per_v if pea else sc.slave.plant.torque_constant_nm_per_a
    energy = {
        "energy_port_master": float(e_m[-1]),
        "energy_port_slave": float(e_s[-1]),
        "energy_net_out": float(net[-1]),
        "energy_net_out_max": float(np.max(net)),
        "energy_actuator_master": float(port_energy(xm, b_m * np.asarray(rec["u_m"], float))[-1])
        if "u_m" in rec else 0.0,
        "energy_actuator_slave": float(port_energy(xs, b_s * np.asarray(rec["u_s"], float))[-1])
        if "u_s" in rec else 0.0,
    }

    # -- felt vs true wall stiffness
    wall = sc.slave.wall
    side = wall.side
    felt = {"felt_stiffness": 0.0, "felt_stiffness_ratio": 0.0, "felt_force_ratio_hold": 0.0}
    sel = felt_contact & np.isfinite(fm) & np.isfinite(xm)
    true_k = sc.alpha * sc.beta * wall.stiffness
    if np.count_nonzero(sel) >= 10 and np.ptp(xm[sel]) > 0:
        k_felt = float(np.polyfit(xm[sel], -side * fm[sel], 1)[0]) * side
        felt["felt_stiffness"] = k_felt
        felt["felt_stiffness_ratio"] = k_felt / true_k if true_k > 0 else 0.0
    hs = hold & np.isfinite(fm) & np.isfinite(xm)
    if hs.any() and wall.stiffness > 0:
        idx = np.flatnonzero(hs)[::10]
        if wall.position.kind == "constant":
            xw = np.full(idx.size, wall.position.offset)
        else:
            from common.environment import evaluate_array
            xw = evaluate_array(wall.position, t[idx])[0]
        pen = np.maximum(side * (sc.alpha * xm[idx] - xw), 0.0)
        want = sc.beta * wall.stiffness * float(np.mean(pen))
        if want > 0:
            felt["felt_force_ratio_hold"] = float(np.mean(-side * fm[idx])) / want

    # -- the operator letting go: both devices at rest (within their swing thresholds) 1 s after it
    release = {"release_s": sc.master.hand.release_s, "settled": True, "judged": False, "settle_s": 0.0,
               "motion_x_m": 0.0, "motion_x_s": 0.0}
    r0 = sc.master.hand.release_s
    if r0 is not None and r0 < float(t[-1]):
        def suffix_ptp(y):
            y = np.where(np.isfinite(y), y, np.inf)         # a non-finite sample never counts as at rest
            return np.maximum.accumulate(y[::-1])[::-1] - np.minimum.accumulate(y[::-1])[::-1]
        pm, ps_ = suffix_ptp(xm), suffix_ptp(xs)
        rest = (pm < th["x_m"]) & (ps_ < th["x_s"]) & (t >= r0)
        i_rest = int(np.argmax(rest)) if rest.any() else n
        release["settle_s"] = (float(t[i_rest]) if i_rest < n else float(t[-1]) + dt) - r0
        after = t >= r0 + RELEASE_SETTLE_S
        if after.any():
            release["judged"] = True
            release["motion_x_m"] = _finite(float(pm[int(np.argmax(after))]))
            release["motion_x_s"] = _finite(float(ps_[int(np.argmax(after))]))
            release["settled"] = bool(release["settle_s"] <= RELEASE_SETTLE_S + 0.5 * dt)
    xu, fu = ("m", "N") if pea else ("rad", "N·m")
    units = {"x_m": "rad", "x_s": xu, "f_m": "N·m", "f_s": fu}
    trips = {}
    for side, key in (("master", "trip_m"), ("slave", "trip_s")):
        tr = np.asarray(rec.get(key, ()), dtype=float)
        if tr.size and np.any(tr > 0.5):
            trips[side] = float(t[int(np.argmax(tr > 0.5))])
    stable = bool(bounded and hold_ok and not osc and not sat_long and release["settled"] and not trips)
    return Verdict(stable=stable, trips=trips, bounded=bounded, hold_ok=hold_ok, contact_reentries_in_hold=reentries,
                   hold_ptp_ok=ptp_ok, saturated_long=sat_long, oscillations=osc, settling=settling,
                   saturation=sat, energy=energy, windows=windows, drag=drag, felt=felt, thresholds=th,
                   units=units, release=release)
