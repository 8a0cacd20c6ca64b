"""RE-40 experiments: SMFC torque control on the observed torque (Figs 3.5-3.6), adaptive-slope SMPC position
control with the 2000-count encoder (Figs 3.19-3.21) and the cascaded hybrid controller (Figs 4.5-4.8).

Every experiment simulates the Maxon RE-40 (:func:`common.plants.dc_motor`, Table A.1, exact ZOH at ``dt_s``,
10 A amplifier limit) in lockstep with the thesis's discrete sliding-mode laws of :mod:`common.smc`. The encoder
(:class:`common.sensors.Encoder`, 2000 counts/rev) and the external torque observer
(:class:`common.observers.ForceObserver`, (3.34)-(3.35)) feed only the controllers; every metric and claim is
computed from the simulation's TRUE signals unless its name says ``measured`` or ``observed``. Torques are
torques ON the environment (eq. 3.4, the code base's convention).

Tick convention: at tick ``k`` (``t_k = k dt``) the encoder reads ``x_k``, the observer is updated with that
reading and the current applied over the previous step, the controller computes ``u_k`` from the references
at ``t_k``, and the plant holds ``u_k`` over ``[t_k, t_{k+1})``. Recorded arrays hold ``x_k``, ``r(t_k)``,
``u_k`` and the true contact torque at ``x_k``.

* ``fig3.5`` SMFC (3.32) against a stationary wall (2 N·m/rad, 2 mN·m·s/rad), step torque references, the
  observed torque as feedback; ``fig3.6`` the same against a moving wall (its surface follows a sine).
* ``fig3.19`` (3.19-3.20) SMPC (3.19) with a one-count square-wave reference; ``fig3.21`` SMPC with the
  adaptive slope of Fig. 3.18b (``second_unbounded``, ``D = D0 + D1 |e|``) tracking a 1 rad, 0.5 Hz sine.
* ``fig4.5`` (4.5-4.8) the SMHC (4.12 + safe 4.3 selection + margin cap, :class:`common.smc.SMHC`) with a sine
  position reference that pushes into a wall on each side and constant +-F_lim torque references; plus a
  first-contact overshoot table over approach speeds x wall stiffnesses and a run at two other limits.

Readings and choices (see docs/thesis-interpretation.md and the docstrings of :mod:`common.smc`):

* SMPC gains. ``lambda`` scales ``[G_x B]^{-1}`` and the error derivative is low-pass filtered. The one-count
  square wave needs a fast derivative (``deriv_cutoff 1000 rad/s``, ``lambda 0.05``) so that the derivative
  kick at the count transition brakes the rotor within the half count left before it passes the new level; a
  growing slope (``D1 > 0``) adds integral action at one-count errors and makes the rotor drift past the level,
  so Fig. 3.19 runs with the constant slope (``kind none``). The sine of Fig. 3.21 runs with the slower
  derivative (``300 rad/s``, ``lambda 0.02``) and the adaptive slope ``second_unbounded`` (``D0 = 100 /s``,
  ``D1 = 1e4 /(s rad)``: 131 /s at one count). Its reference is ``-cos`` (it starts at rest, no velocity
  step), so the large-D1 transient of a ``sin`` start does not occur.
* Force control (3.32): the environment damping estimate in ``[G_f A_ext B]^{-1}`` is a gain (docs/thesis-interpretation.md);
  3 N·m·s/rad with ``D_f = 300 /s`` was robust over wall speeds 0-3 rad/s in simulation.
* Observer noise band. With the encoder, the observer's noise is the response of its filter to one count
  transition: the second difference of a one-count step is a doublet of momentum ``J res / dt``, which the
  second-order filter ``w^2/(s+w)^2`` turns into a transient of peak ``J res w^2`` (1.70 mN·m at 200 rad/s).
  This band (a property of the observer, not of a run) is the yardstick of the observer claims.
* Hybrid controller: ``margin_gain`` follows the wall stiffness estimate, ``k_b = margin_kb_ke / K_est``
  (``margin_kb_ke = 1.5``). docs/thesis-interpretation.md (4.3/4.4) says about 0.4; here 0.4 made the force rise take more than a
  second on a 2 N·m/rad wall and, worse, the small cap (``k_b F_lim`` in free space) starved the SMPC when
  the rotor leaves a wall: it must unwind the ~1.8 A that held the limit while the capped error winds its
  integral up, and the rotor then crossed free space too fast and bounced between the walls. A stiffer
  position loop (``c = 150 /s``, constant slope ``D = 100 /s``) and ``k_b K_e = 1.5`` removed that in every
  case tried (encoder phases 0, 0.25, 0.5, 0.77; sine amplitudes 0.6 and 1 rad; limits 20-40 mN·m);
  ``c <= 100 /s`` or ``k_b K_e <= 1.25`` brought it back in some of them. The growing slope
  (``second_unbounded``) fed with the capped force-mode error destabilised the force loop, hence ``none``.
* Steady contact torque: when the limit's position falls on an encoder edge the rotor dithers across it and the
  torque carries the observer's one-count band (e.g. +-10 % at 20 mN·m); the claim therefore uses each
  contact's mean over its steady window, and the instantaneous maximum deviation is reported beside it.
* First-contact table: soft walls approached fast exceed the 10 % aim (0.5 N·m/rad: 18 % at 1 rad/s, and at
  2 rad/s the rotor bounces); the claimed case (1 rad/s, 2 N·m/rad, 30 mN·m) stays within 5 %.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from common.environment import Trajectory, WallParams, constant, evaluate_array, keyframes
from common.observers import ForceObserver, ObserverParams, ObserverState
from common.params import ConfigError, Params, param
from common.plants import DCMotorParams, PlantState, dc_motor
from common.sensors import Encoder, EncoderParams
from common.smc import (MODE_FORCE_NEG, MODE_FORCE_POS, MODE_NAMES, MODE_POSITION, SMFC, SMFCParams,
                        SMFCState, SMHC, SMHCParams, SMPC, SMPCParams, SMPCState, SMPEEParams, SlopeParams)
from experiments import figures
from experiments.framework import Claim, Experiment, ExperimentResult, register

COUNT_RAD = 2.0 * math.pi / 2000.0
MNM = 1e3  # N·m -> mN·m

#: SMPC for the one-count square wave (Figs 3.19-3.20): fast derivative, constant slope.
RE40_SMPC_SQUARE = SMPCParams(c_per_s=40.0, slope=SlopeParams(kind="none", d0_per_s=60.0), lam=0.05,
                              deriv_cutoff_rad_s=1000.0)
#: SMPC with the adaptive slope of Fig. 3.18b for the sine (Fig. 3.21) and inside the hybrid controller.
RE40_SMPC_SINE = SMPCParams(c_per_s=60.0, slope=SlopeParams(kind="second_unbounded", d0_per_s=100.0, d1=1.0e4),
                            lam=0.02, deriv_cutoff_rad_s=300.0)
RE40_SMFC = SMFCParams(d_per_s=300.0, damping_estimate=3.0, lam=1.0, sigma_dot_cutoff_rad_s=0.0)


def _n_ticks(duration_s: float, dt_s: float) -> int:
    n = int(round(duration_s / dt_s))
    if n < 2:
        raise ConfigError(f"duration_s ({duration_s}) must cover at least two steps of dt_s ({dt_s})")
    return n


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else float("nan")


def _maxabs(x: np.ndarray) -> float:
    return float(np.max(np.abs(x))) if x.size else float("nan")


def _encoder_res(p: EncoderParams) -> float:
    return p.resolution_rad


def _common_check(sc) -> None:
    if not sc.dt_s > 0:
        raise ConfigError("dt_s must be > 0")


# ==========================================================================================================
# position control: Figs 3.19-3.21
# ==========================================================================================================


def _sine_reference() -> Trajectory:
    # -cos: starts at -1 rad at rest (no velocity step); 1 rad amplitude, 0.5 Hz
    return Trajectory(kind="sine", amplitude=1.0, frequency_hz=0.5, phase_rad=-math.pi / 2)


def _square_reference() -> Trajectory:
    # levels 0 and one count (offset +- amplitude, both exact in floating point); starts on the low level
    return Trajectory(kind="square", offset=COUNT_RAD / 2, amplitude=COUNT_RAD / 2, frequency_hz=5.0,
                      phase_rad=math.pi)


@dataclasses.dataclass(frozen=True)
class PositionScenario(Params):
    """RE-40 SMPC (3.19) position control with the 2000-count encoder."""

    plant: DCMotorParams = param(factory=DCMotorParams, help="the RE-40 (Table A.1)")
    encoder: EncoderParams = param(factory=EncoderParams, help="incremental encoder (2000 counts/rev)")
    controller: SMPCParams = param(factory=lambda: RE40_SMPC_SINE, help="SMPC (3.19) gains and slope (3.54)")
    reference: Trajectory = param(factory=_sine_reference, unit="rad", help="position reference")
    start_at_reference: bool = param(True, help="start the rotor at the reference's initial value (at rest)")
    x0_rad: float = param(0.0, unit="rad", help="initial angle when start_at_reference is false")
    settle_s: float = param(0.2, unit="s", help="claims skip the first settle_s seconds", min=0.0)
    bound_counts: float = param(1.0, unit="counts", help="claim bound on the error", min=0.0, min_exclusive=True)
    magnify_t0_s: float = param(1.8, unit="s", help="start of the magnified error window", min=0.0)
    magnify_t1_s: float = param(2.2, unit="s", help="end of the magnified error window", min=0.0)
    duration_s: float = param(4.0, unit="s", help="simulated time", min=0.0, min_exclusive=True)
    dt_s: float = param(1e-4, unit="s", help="control/simulation period", min=0.0, min_exclusive=True)
    seed: int = param(1, unit="1", help="noise seed (these runs have no random source; kept for uniformity)",
                      min=0)

    def check(self) -> None:
        if not self.magnify_t1_s > self.magnify_t0_s:
            raise ConfigError("PositionScenario: magnify_t1_s must exceed magnify_t0_s")


def _square_scenario() -> PositionScenario:
    return PositionScenario(controller=RE40_SMPC_SQUARE, reference=_square_reference(), start_at_reference=True,
                            settle_s=0.0, magnify_t0_s=0.195, magnify_t1_s=0.23, duration_s=1.0)


def simulate_position(sc: PositionScenario) -> dict[str, np.ndarray]:
    """Lockstep SMPC run; returns ``t, ref, x`` (true), ``x_meas`` (encoder), ``u`` (applied current)."""
    dt = sc.dt_s
    n = _n_ticks(sc.duration_s, dt)
    t = np.arange(n) * dt
    ref, _ = evaluate_array(sc.reference, t)
    p = sc.plant
    plant = dc_motor(p, dt)
    st = PlantState(float(ref[0]) if sc.start_at_reference else sc.x0_rad)
    enc = Encoder(sc.encoder)
    ctl = SMPC(sc.controller, p.inertia_kgm2, p.torque_constant_nm_per_a, dt, -p.current_limit_a,
               p.current_limit_a)
    cs = SMPCState()
    x = np.empty(n)
    xm = np.empty(n)
    u_log = np.empty(n)
    read, cstep, pstep = enc.read, ctl.step, plant.step
    refl = ref.tolist()
    u = 0.0
    for k in range(n):
        xk = st.x
        m = read(xk)
        x[k] = xk
        xm[k] = m
        u = cstep(cs, refl[k] - m, u)
        u = pstep(st, u)
        u_log[k] = u
    return {"t": t, "ref": ref, "x": x, "x_meas": xm, "u": u_log}


def sine_metrics(sc: PositionScenario, d: dict) -> dict[str, float]:
    res = _encoder_res(sc.encoder)
    sel = d["t"] >= sc.settle_s
    em = (d["ref"] - d["x_meas"]) / res
    et = (d["ref"] - d["x"]) / res
    return {"max_measured_error_counts": _maxabs(em[sel]), "max_true_error_counts": _maxabs(et[sel]),
            "rms_true_error_counts": _rms(et[sel]), "max_current_a": _maxabs(d["u"][sel]),
            "reference_amplitude_rad": float(sc.reference.amplitude),
            "reference_frequency_hz": float(sc.reference.frequency_hz)}


def square_metrics(sc: PositionScenario, d: dict) -> dict[str, float]:
    """Edges: 'reached' = first sample at which the TRUE position is within half a count of the new level."""
    res = _encoder_res(sc.encoder)
    ref, x, t = d["ref"], d["x"], d["t"]
    et = (ref - x) / res
    edges = np.nonzero(np.diff(ref) != 0.0)[0] + 1
    reach = []
    for j, i0 in enumerate(edges):
        i1 = edges[j + 1] if j + 1 < len(edges) else len(ref)
        ok = np.nonzero(np.abs(et[i0:i1]) < 0.5)[0]
        reach.append(ok[0] * sc.dt_s if ok.size else math.inf)
    reach = np.array(reach)
    # how far the rotor went past each new level (counts; negative: it stopped short of the level)
    past = []
    for j, i0 in enumerate(edges):
        i1 = edges[j + 1] if j + 1 < len(edges) else len(ref)
        s = 1.0 if ref[i0] > ref[i0 - 1] else -1.0
        past.append(float(np.max(s * (x[i0:i1] - ref[i0]))) / res)
    after_first = et[edges[0] + 1:] if edges.size else et
    return {"edges": int(edges.size), "worst_edge_reach_s": float(reach.max()) if reach.size else math.nan,
            "mean_edge_reach_s": float(reach.mean()) if reach.size else math.nan,
            "max_true_error_counts": _maxabs(et),
            "max_true_error_counts_except_edge_samples": _maxabs(np.delete(et, edges)) if edges.size else _maxabs(et),
            "max_measured_error_counts": _maxabs((ref - d["x_meas"]) / res),
            "max_current_a": _maxabs(d["u"]),
            "max_true_error_counts_after_first_edge": _maxabs(after_first),
            "max_travel_past_level_counts": max(past) if past else math.nan}


def _position_figures(sc: PositionScenario, d: dict, out: Path, name: str, mag_name: str, title: str) -> list[str]:
    res = _encoder_res(sc.encoder)
    t = d["t"]
    em = (d["ref"] - d["x_meas"]) / res
    et = (d["ref"] - d["x"]) / res
    figures.stacked(out / name, t, [
        {"ylabel": "position [rad]", "series": [("reference", d["ref"], {"color": "k", "linestyle": "--"}),
                                                ("true", d["x"], None),
                                                ("encoder", d["x_meas"], {"alpha": 0.7})],
         "title": "position and position reference"},
        {"ylabel": "error [counts]", "series": [("measured (ref - encoder)", em, None),
                                                ("true (ref - x)", et, {"alpha": 0.7})],
         "title": "position error"},
        {"ylabel": "current [A]", "series": [("applied", d["u"], None)]},
    ], title=title)
    figures.magnified(out / mag_name, t, [("measured", em, None), ("true", et, {"alpha": 0.7})],
                      sc.magnify_t0_s, sc.magnify_t1_s, "error [counts]",
                      title=f"magnified position error, {sc.magnify_t0_s} < t < {sc.magnify_t1_s} s")
    return [name, mag_name]


def run_fig3_21(sc: PositionScenario, out: Path) -> ExperimentResult:
    d = simulate_position(sc)
    m = sine_metrics(sc, d)
    figs = _position_figures(sc, d, out, "fig3_21.png", "fig3_21_magnified.png",
                             "RE-40: adaptive sliding-mode position control, sine reference")
    claims = [Claim(f"max measured error (unquantised reference - encoder) after {sc.settle_s} s",
                    m["max_measured_error_counts"], "<=", sc.bound_counts, "counts")]
    units = {k: "counts" for k in m if k.endswith("_counts")}
    units.update(max_current_a="A", reference_amplitude_rad="rad", reference_frequency_hz="Hz")
    return ExperimentResult(metrics=m, units=units, claims=claims, figures=figs,
                            notes={"slope_kind": sc.controller.slope.kind,
                                   "reference": "x_ref = offset + A sin(2 pi f t + phase); default -cos, at rest "
                                                "at t = 0 (1 rad, 0.5 Hz)"})


def run_fig3_19(sc: PositionScenario, out: Path) -> ExperimentResult:
    d = simulate_position(sc)
    m = square_metrics(sc, d)
    figs = _position_figures(sc, d, out, "fig3_19.png", "fig3_20.png",
                             "RE-40: position control for a one-increment square reference")
    claims = [Claim("each edge reached (true position within half a count of the new level), worst edge",
                    m["worst_edge_reach_s"] * 1e3, "<=", 10.0, "ms"),
              Claim("max true error over the whole run (1e-9 count tolerance)", m["max_true_error_counts"], "<=",
                    sc.bound_counts + 1e-9, "counts")]
    units = {k: "counts" for k in m if k.endswith("_counts") or k.endswith("_edge")}
    units.update(worst_edge_reach_s="s", mean_edge_reach_s="s", max_current_a="A", edges="1")
    return ExperimentResult(metrics=m, units=units, claims=claims, figures=figs,
                            notes={"slope_kind": sc.controller.slope.kind,
                                   "error_at_edge": "right at an edge the true error is the level change, one count "
                                                    "(the rotor rests on the near side of the old level)",
                                   "encoder_phase": "the claim needs the levels inside their counts (phase_counts "
                                                    "around 0.3-0.7): with phase 0 a level lies on a count edge "
                                                    "and a rotor at rest on the new level is already >= 1 count "
                                                    "from the next one"})


# ==========================================================================================================
# force control on the observed torque: Figs 3.5-3.6
# ==========================================================================================================


def _step_torques() -> Trajectory:
    e = 1e-4
    return keyframes((0.0, 0.5, 0.5 + e, 1.5, 1.5 + e, 2.5, 2.5 + e, 4.0),
                     (0.0, 0.0, 0.02, 0.02, 0.04, 0.04, 0.02, 0.02))


def _fixed_wall() -> WallParams:
    return WallParams(side=1, stiffness=2.0, damping=0.002, position=constant(0.0))


def _moving_wall() -> WallParams:
    return WallParams(side=1, stiffness=2.0, damping=0.002,
                      position=Trajectory(kind="sine", amplitude=0.2, frequency_hz=0.5, start_s=1.0))


@dataclasses.dataclass(frozen=True)
class ForceScenario(Params):
    """RE-40 SMFC (3.32) against a wall, fed back with the observed torque (3.34)-(3.35)."""

    plant: DCMotorParams = param(factory=DCMotorParams, help="the RE-40 (Table A.1)")
    encoder: EncoderParams = param(factory=EncoderParams, help="incremental encoder (2000 counts/rev)")
    observer: ObserverParams = param(factory=ObserverParams, help="external torque observer (3.34)-(3.35)")
    controller: SMFCParams = param(factory=lambda: RE40_SMFC, help="SMFC (3.32) gains")
    wall: WallParams = param(factory=_fixed_wall, help="the obstacle (side +1); the rotor starts on its surface")
    reference: Trajectory = param(factory=_step_torques, unit="N·m", help="torque reference (on the environment)")
    settle_s: float = param(0.3, unit="s", help="settled = the reference has been constant and the wall "
                                                "has been moving (or not) the same way for this long", min=0.0)
    obs_rms_band_fraction: float = param(0.5, unit="1", help="claim: RMS(observed - true) <= this x band",
                                         min=0.0, min_exclusive=True)
    obs_max_band_multiple: float = param(2.0, unit="1", help="claim: max|observed - true| <= this x band",
                                         min=0.0, min_exclusive=True)
    tracking_rms_fraction: float = param(0.03, unit="1", help="claim: RMS(F_ref - F_true) <= this x max|F_ref|",
                                         min=0.0, min_exclusive=True)
    duration_s: float = param(4.0, unit="s", help="simulated time", min=0.0, min_exclusive=True)
    dt_s: float = param(1e-4, unit="s", help="control/simulation period", min=0.0, min_exclusive=True)
    seed: int = param(1, unit="1", help="noise seed (these runs have no random source; kept for uniformity)",
                      min=0)

    def check(self) -> None:
        if self.wall.side != 1:
            raise ConfigError("ForceScenario.wall.side: the force experiments push toward +x (side = 1)")


def simulate_force(sc: ForceScenario) -> dict[str, np.ndarray]:
    dt = sc.dt_s
    n = _n_ticks(sc.duration_s, dt)
    t = np.arange(n) * dt
    fref, _ = evaluate_array(sc.reference, t)
    xw, vw = evaluate_array(sc.wall.position, t)
    p = sc.plant
    plant = dc_motor(p, dt, walls=(sc.wall.spec(),))
    st = PlantState(float(xw[0]))
    enc = Encoder(sc.encoder)
    obs = ForceObserver(sc.observer, p.inertia_kgm2, p.viscous_nms_per_rad, p.torque_constant_nm_per_a, dt)
    ost = ObserverState(enc.read(st.x))
    ctl = SMFC(sc.controller, p.inertia_kgm2, p.torque_constant_nm_per_a, dt, -p.current_limit_a,
               p.current_limit_a)
    cs = SMFCState()
    f_true = np.empty(n)
    f_obs = np.empty(n)
    x = np.empty(n)
    u_log = np.empty(n)
    read, ostep, cstep, pstep, cf = enc.read, obs.step, ctl.step, plant.step, plant.contact_force
    frl, xwl, vwl = fref.tolist(), xw.tolist(), vw.tolist()
    u = 0.0
    for k in range(n):
        xk = st.x
        fh = ostep(ost, read(xk), u)
        a, b = xwl[k], vwl[k]
        f_true[k] = cf(st, a, b)
        f_obs[k] = fh
        x[k] = xk
        u = cstep(cs, frl[k], fh, u)
        u = pstep(st, u, 0.0, 0.0, 0.0, a, b)
        u_log[k] = u
    return {"t": t, "ref": fref, "f_true": f_true, "f_obs": f_obs, "x": x, "x_wall": xw, "u": u_log}


def observer_band(sc: ForceScenario) -> float:
    """Peak observer response to one encoder count transition, ``J res w^2`` (N·m): see the module docstring."""
    j = sc.observer.inertia_kgm2 if sc.observer.inertia_kgm2 is not None else sc.plant.inertia_kgm2
    return j * _encoder_res(sc.encoder) * sc.observer.cutoff_rad_s ** 2


def settled_mask(t: np.ndarray, signals: list[np.ndarray], settle_s: float, dt: float) -> np.ndarray:
    """True where every signal's change pattern (constant or not) has not changed for ``settle_s``.

    A signal "changes pattern" where its first difference jumps (a step of a reference, the start of a wall's
    motion)."""
    n = len(t)
    last = np.zeros(n, dtype=int)
    for s in signals:
        d1 = np.diff(s, prepend=s[0])
        scale = max(float(np.max(np.abs(d1))), 1e-300)
        jump = np.abs(np.diff(d1, prepend=d1[0])) > 1e-3 * scale
        idx = np.where(jump, np.arange(n), 0)
        last = np.maximum(last, np.maximum.accumulate(idx))
    return (np.arange(n) - last) * dt >= settle_s


def force_metrics(sc: ForceScenario, d: dict) -> dict[str, float]:
    sel = settled_mask(d["t"], [d["ref"], d["x_wall"]], sc.settle_s, sc.dt_s)
    sel &= d["t"] >= sc.settle_s
    eo = d["f_obs"] - d["f_true"]
    ef = d["ref"] - d["f_true"]
    band = observer_band(sc)
    amp = float(np.max(np.abs(d["ref"])))
    return {"observer_band_nm": band, "settled_fraction": float(np.mean(sel)),
            "observed_minus_true_rms_nm": _rms(eo[sel]), "observed_minus_true_max_nm": _maxabs(eo[sel]),
            "tracking_error_rms_nm": _rms(ef[sel]), "tracking_error_max_nm": _maxabs(ef[sel]),
            "reference_amplitude_nm": amp, "tracking_error_rms_fraction": _rms(ef[sel]) / amp,
            "max_current_a": _maxabs(d["u"]), "wall_travel_rad": float(np.ptp(d["x_wall"]))}


def _run_force(sc: ForceScenario, out: Path, stem: str, title: str) -> ExperimentResult:
    d = simulate_force(sc)
    m = force_metrics(sc, d)
    t = d["t"]
    figures.stacked(out / f"{stem}.png", t, [
        {"ylabel": "torque [mN·m]", "series": [("reference", d["ref"] * MNM, {"color": "k", "linestyle": "--"}),
                                               ("observed", d["f_obs"] * MNM, None),
                                               ("true", d["f_true"] * MNM, {"alpha": 0.8})],
         "title": "external torque (on the obstacle)"},
        {"ylabel": "error [mN·m]", "series": [("reference - true", (d["ref"] - d["f_true"]) * MNM, None),
                                              ("observed - true", (d["f_obs"] - d["f_true"]) * MNM, {"alpha": 0.7})],
         "title": "torque errors"},
        {"ylabel": "angle [rad]", "series": [("rotor", d["x"], None),
                                             ("obstacle surface", d["x_wall"], {"linestyle": "--"})]},
    ], title=title)
    band = m["observer_band_nm"]
    amp = m["reference_amplitude_nm"]
    claims = [
        Claim("observer: RMS(observed - true torque) over settled windows <= "
              f"{sc.obs_rms_band_fraction} x band (band = J res w^2, one count transition)",
              m["observed_minus_true_rms_nm"] * MNM, "<=", sc.obs_rms_band_fraction * band * MNM, "mN·m"),
        Claim(f"observer: max|observed - true torque| over settled windows <= {sc.obs_max_band_multiple} x band",
              m["observed_minus_true_max_nm"] * MNM, "<=", sc.obs_max_band_multiple * band * MNM, "mN·m"),
        Claim(f"true torque tracking RMS over settled windows <= {sc.tracking_rms_fraction:.0%} of max|F_ref|",
              m["tracking_error_rms_nm"] * MNM, "<=", sc.tracking_rms_fraction * amp * MNM, "mN·m"),
    ]
    units = {k: "N·m" for k in m if k.endswith("_nm")}
    units.update(settled_fraction="1", tracking_error_rms_fraction="1", max_current_a="A", wall_travel_rad="rad")
    return ExperimentResult(metrics=m, units=units, claims=claims, figures=[f"{stem}.png"],
                            notes={"feedback": "observed torque (ForceObserver, second-order low-pass)",
                                   "settled": f"reference constant and wall motion unchanged for >= {sc.settle_s} s"})


def run_fig3_5(sc: ForceScenario, out: Path) -> ExperimentResult:
    return _run_force(sc, out, "fig3_5", "RE-40: external torque control on observed torque, stationary obstacle")


def run_fig3_6(sc: ForceScenario, out: Path) -> ExperimentResult:
    return _run_force(sc, out, "fig3_6", "RE-40: external torque control on observed torque, moving obstacle")


def _moving_scenario() -> ForceScenario:
    return ForceScenario(wall=_moving_wall(), reference=keyframes((0.0, 0.3, 0.3001, 4.0), (0.0, 0.0, 0.03, 0.03)))


# ==========================================================================================================
# cascaded hybrid control: Figs 4.5-4.8
# ==========================================================================================================


#: SMPC inside the hybrid controller: the sine gains with a constant slope (the growing slope, fed the capped
#: force-mode error, destabilised the force loop at k_b K_e = 1).
RE40_SMPC_HYBRID = dataclasses.replace(RE40_SMPC_SINE, c_per_s=150.0, slope=SlopeParams(kind="none", d0_per_s=100.0))


def _hybrid_controller() -> SMHCParams:
    return SMHCParams(position=RE40_SMPC_HYBRID,
                      estimator=SMPEEParams(d_per_s=2000.0, stiffness_estimate=100.0, sigma_dot_cutoff_rad_s=300.0,
                                            margin_gain=0.5))


def _hybrid_reference() -> Trajectory:
    return Trajectory(kind="sine", amplitude=1.0, frequency_hz=0.25)


def _wall_pos() -> WallParams:
    return WallParams(side=1, stiffness=2.0, damping=0.002, position=constant(0.4))


def _wall_neg() -> WallParams:
    return WallParams(side=-1, stiffness=2.0, damping=0.002, position=constant(-0.4))


@dataclasses.dataclass(frozen=True)
class HybridScenario(Params):
    """RE-40 cascaded hybrid control (SMHC): sine position reference into a wall on each side, +-F_lim."""

    plant: DCMotorParams = param(factory=DCMotorParams, help="the RE-40 (Table A.1)")
    encoder: EncoderParams = param(factory=EncoderParams, help="incremental encoder (2000 counts/rev)")
    observer: ObserverParams = param(factory=ObserverParams, help="external torque observer (3.34)-(3.35)")
    controller: SMHCParams = param(factory=_hybrid_controller,
                                   help="SMHC; estimator.margin_gain is replaced by margin_kb_ke / K_est when "
                                        "auto_margin is true")
    auto_margin: bool = param(True, help="margin_gain follows the wall stiffness estimate: k_b = margin_kb_ke/K_est")
    margin_kb_ke: float = param(1.5, unit="1", help="k_b K_est when auto_margin is true", min=0.0)
    stiffness_estimate: float = param(0.0, unit="N·m/rad",
                                      help="the controller's wall stiffness estimate K_est (0: the true stiffness "
                                           "of the stiffer wall)", min=0.0)
    reference: Trajectory = param(factory=_hybrid_reference, unit="rad", help="position reference")
    wall_pos: WallParams = param(factory=_wall_pos, help="obstacle on the + side (side must be +1)")
    wall_neg: WallParams = param(factory=_wall_neg, help="obstacle on the - side (side must be -1)")
    force_limit: float = param(0.03, unit="N·m", help="F_lim: references +F_lim and -F_lim", min=0.0,
                                  min_exclusive=True)
    steady_after_contact_s: float = param(0.8, unit="s",
                                          help="steady window starts this long after each contact begins", min=0.0)
    steady_margin_rad: float = param(0.1, unit="rad",
                                     help="and lasts while the reference is this far beyond the position at which "
                                          "the wall's torque equals the limit", min=0.0)
    steady_tolerance: float = param(0.02, unit="1", help="claim: |F - F_lim| <= this x F_lim in the steady window",
                                    min=0.0, min_exclusive=True)
    current_fraction_bound: float = param(0.5, unit="1",
                                          help="claim: |i| during contact <= this x current limit", min=0.0,
                                          min_exclusive=True)
    other_force_limits: tuple[float, ...] = param((0.02, 0.04), unit="N·m", help="extra runs at these limits", min=0.0)
    other_limits_duration_s: float = param(4.5, unit="s", help="simulated time of each extra-limit run (one "
                                                               "period of the default sine touches both walls)",
                                           min=0.0, min_exclusive=True)
    sweep_speeds_rad_s: tuple[float, ...] = param((0.25, 0.5, 1.0, 2.0), unit="rad/s",
                                                  help="first-contact table: approach speeds", min=0.0)
    sweep_stiffness_nm_per_rad: tuple[float, ...] = param((0.5, 2.0, 8.0), unit="N·m/rad",
                                                          help="first-contact table: wall stiffnesses", min=0.0)
    sweep_wall_rad: float = param(0.05, unit="rad", help="first-contact table: wall position (rotor starts at 0)",
                                  min=0.0, min_exclusive=True)
    sweep_hold_s: float = param(0.6, unit="s", help="first-contact table: time simulated after contact", min=0.0,
                                min_exclusive=True)
    overshoot_case_speed_rad_s: float = param(1.0, unit="rad/s", help="claimed case: approach speed", min=0.0,
                                              min_exclusive=True)
    overshoot_case_stiffness: float = param(2.0, unit="N·m/rad", help="claimed case: wall stiffness", min=0.0,
                                            min_exclusive=True)
    overshoot_bound: float = param(0.10, unit="1", help="claim: first-contact overshoot <= this fraction", min=0.0)
    magnify_t0_s: float = param(10.0, unit="s", help="magnified position error window (Fig. 4.6: 10 < t < 12)")
    magnify_t1_s: float = param(12.0, unit="s", help="end of the magnified window")
    duration_s: float = param(12.0, unit="s", help="simulated time of the main run", min=0.0, min_exclusive=True)
    dt_s: float = param(1e-4, unit="s", help="control/simulation period", min=0.0, min_exclusive=True)
    seed: int = param(1, unit="1", help="noise seed (these runs have no random source; kept for uniformity)",
                      min=0)

    def check(self) -> None:
        if self.wall_pos.side != 1 or self.wall_neg.side != -1:
            raise ConfigError("HybridScenario: wall_pos.side must be +1 and wall_neg.side -1")
        if not self.magnify_t1_s > self.magnify_t0_s:
            raise ConfigError("HybridScenario: magnify_t1_s must exceed magnify_t0_s")


def hybrid_controller_params(sc: HybridScenario, stiffness_true: float) -> SMHCParams:
    """The SMHC parameters actually used: ``margin_gain = margin_kb_ke / K_est`` when ``auto_margin``."""
    c = sc.controller
    if not sc.auto_margin:
        return c
    k_est = sc.stiffness_estimate if sc.stiffness_estimate > 0 else stiffness_true
    if not k_est > 0:
        return c
    return dataclasses.replace(c, estimator=dataclasses.replace(c.estimator, margin_gain=sc.margin_kb_ke / k_est))


def simulate_hybrid(plant_p: DCMotorParams, encoder_p: EncoderParams, observer_p: ObserverParams,
                    controller_p: SMHCParams, ref: np.ndarray, dt: float, f_lim: float,
                    walls: tuple[WallParams, ...], x0: float) -> dict[str, np.ndarray]:
    """Lockstep SMHC run with fixed walls (``walls``: up to one per side, positions taken at t = 0)."""
    n = len(ref)
    specs = tuple(w.spec() for w in walls)
    xw = [float(evaluate_array(w.position, np.zeros(1))[0][0]) for w in walls] + [0.0, 0.0]
    plant = dc_motor(plant_p, dt, walls=specs)
    st = PlantState(x0)
    enc = Encoder(encoder_p)
    obs = ForceObserver(observer_p, plant_p.inertia_kgm2, plant_p.viscous_nms_per_rad,
                        plant_p.torque_constant_nm_per_a, dt)
    ost = ObserverState(enc.read(x0))
    ctl = SMHC(controller_p, plant_p.inertia_kgm2, plant_p.torque_constant_nm_per_a, dt,
               -plant_p.current_limit_a, plant_p.current_limit_a)
    cs = ctl.new_state()
    f_true = np.empty(n)
    f_obs = np.empty(n)
    x = np.empty(n)
    xm = np.empty(n)
    u_log = np.empty(n)
    mode = np.empty(n, dtype=np.int8)
    e_sel = np.empty(n)
    read, ostep, cstep, pstep, cf = enc.read, obs.step, ctl.step, plant.step, plant.contact_force
    refl = ref.tolist()
    a1, a2 = xw[0], xw[1]
    lo = -f_lim
    u = 0.0
    for k in range(n):
        xk = st.x
        m = read(xk)
        fh = ostep(ost, m, u)
        f_true[k] = cf(st, a1, 0.0, a2, 0.0)
        f_obs[k] = fh
        x[k] = xk
        xm[k] = m
        u = cstep(cs, refl[k] - m, fh, f_lim, lo, u)
        mode[k] = cs.mode
        e_sel[k] = cs.e_sel
        u = pstep(st, u, 0.0, 0.0, 0.0, a1, 0.0, a2, 0.0)
        u_log[k] = u
    return {"ref": ref, "f_true": f_true, "f_obs": f_obs, "x": x, "x_meas": xm, "u": u_log, "mode": mode,
            "e_sel": e_sel}


def _contact_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) index pairs of the runs of True in ``mask``."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist()))


def run_sine_hybrid(sc: HybridScenario, f_lim: float | None = None, duration_s: float | None = None) -> dict:
    f_lim = sc.force_limit if f_lim is None else f_lim
    dt = sc.dt_s
    n = _n_ticks(sc.duration_s if duration_s is None else duration_s, dt)
    t = np.arange(n) * dt
    ref, _ = evaluate_array(sc.reference, t)
    k_true = max(sc.wall_pos.stiffness, sc.wall_neg.stiffness)
    cp = hybrid_controller_params(sc, k_true)
    d = simulate_hybrid(sc.plant, sc.encoder, sc.observer, cp, ref, dt, f_lim, (sc.wall_pos, sc.wall_neg),
                        float(ref[0]))
    d["t"] = t
    d["f_lim"] = f_lim
    d["margin_gain"] = cp.estimator.margin_gain
    return d


def hybrid_steady(sc: HybridScenario, d: dict) -> dict[str, float]:
    """Steady contact force on each side (see ``steady_after_contact_s`` / ``steady_margin_rad``)."""
    t, f, ref, f_lim = d["t"], d["f_true"], d["ref"], d["f_lim"]
    out: dict[str, float] = {}
    nafter = int(round(sc.steady_after_contact_s / sc.dt_s))
    for name, w, s in (("pos", sc.wall_pos, 1), ("neg", sc.wall_neg, -1)):
        xw = float(evaluate_array(w.position, np.zeros(1))[0][0])
        x_lim = xw + s * f_lim / w.stiffness if w.stiffness > 0 else xw
        contact = (s * f) > 0.0
        window = np.zeros_like(contact)
        for i0, i1 in _contact_runs(contact):
            window[i0 + nafter:i1] = True
        window &= s * (ref - x_lim) >= sc.steady_margin_rad
        dev = (s * f[window] - f_lim) / f_lim
        # the steady torque of each contact: its mean over that contact's steady window
        means = [float(np.mean(s * f[a:b][window[a:b]]) / f_lim - 1.0)
                 for a, b in _contact_runs(window)]
        out[f"steady_{name}_samples"] = int(window.sum())
        out[f"steady_{name}_windows"] = len(means)
        out[f"steady_{name}_worst_window_mean_rel_dev"] = max(abs(m) for m in means) if means else math.nan
        out[f"steady_{name}_max_rel_dev"] = _maxabs(dev)
        out[f"steady_{name}_mean_rel_dev"] = float(np.mean(dev)) if dev.size else math.nan
        runs = _contact_runs(contact)
        if runs:
            # first episode: from the first contact until the reference is back on the free side of the wall
            i0 = runs[0][0]
            beyond = np.nonzero(s * (ref[i0:] - xw) > 0.0)[0]
            j0 = i0 + int(beyond[0]) if beyond.size else i0
            back = np.nonzero(s * (ref[j0:] - xw) < 0.0)[0]
            i1 = max(j0 + int(back[0]) if back.size else len(f), i0 + 1)
            out[f"first_contact_{name}_overshoot"] = float(np.max(s * f[i0:i1]) / f_lim - 1.0)
        else:
            out[f"first_contact_{name}_overshoot"] = math.nan
    contact_any = d["f_true"] != 0.0
    out["contact_max_current_a"] = _maxabs(d["u"][contact_any])
    out["contact_max_current_fraction"] = out["contact_max_current_a"] / sc.plant.current_limit_a
    out["limit_equivalent_current_a"] = f_lim / sc.plant.torque_constant_nm_per_a
    return out


def approach_overshoot(sc: HybridScenario, speed: float, stiffness: float, f_lim: float | None = None) -> dict:
    """Ramp at ``speed`` from rest at 0 into one wall at ``sweep_wall_rad``; first-contact peak vs the limit."""
    f_lim = sc.force_limit if f_lim is None else f_lim
    dt = sc.dt_s
    xw = sc.sweep_wall_rad
    target = xw + f_lim / stiffness + 0.3     # far enough beyond the wall that the limit, not the target, binds
    t_contact = xw / speed
    n = _n_ticks(t_contact + sc.sweep_hold_s, dt)
    t = np.arange(n) * dt
    ref = np.minimum(speed * t, target)
    wall = dataclasses.replace(sc.wall_pos, stiffness=stiffness, position=constant(xw))
    cp = hybrid_controller_params(sc, stiffness) if sc.stiffness_estimate == 0 else hybrid_controller_params(sc, 0)
    d = simulate_hybrid(sc.plant, sc.encoder, sc.observer, cp, ref, dt, f_lim, (wall,), 0.0)
    f = d["f_true"]
    runs = _contact_runs(f > 0.0)
    if not runs:
        return {"overshoot": math.nan, "peak_nm": 0.0, "final_rel": math.nan, "t98_s": math.nan,
                "max_current_a": math.nan, "contacts": 0}
    i0 = runs[0][0]
    peak = float(np.max(f))  # over the whole approach (a bounce and re-contact counts too)
    j = np.nonzero(f[i0:] >= 0.98 * f_lim)[0]
    return {"overshoot": peak / f_lim - 1.0, "peak_nm": peak, "final_rel": float(f[-1] / f_lim),
            "t98_s": float(j[0] * dt) if j.size else math.nan,
            "max_current_a": _maxabs(d["u"][i0:]), "contacts": len(runs)}


def overshoot_table(sc: HybridScenario) -> list[dict]:
    rows = []
    for k in sc.sweep_stiffness_nm_per_rad:
        for v in sc.sweep_speeds_rad_s:
            r = approach_overshoot(sc, v, k)
            rows.append({"speed_rad_s": v, "stiffness_nm_per_rad": k, **r})
    return rows


def run_fig4_5(sc: HybridScenario, out: Path) -> ExperimentResult:
    d = run_sine_hybrid(sc)
    m = hybrid_steady(sc, d)
    t = d["t"]
    f_lim = d["f_lim"]
    n = len(t)
    modes = {MODE_NAMES[k]: float(np.mean(d["mode"] == k)) for k in (MODE_POSITION, MODE_FORCE_POS, MODE_FORCE_NEG)}
    for k, v in modes.items():
        m[f"mode_fraction_{k}"] = v
    contact = d["f_true"] != 0.0
    m["contact_fraction"] = float(np.mean(contact))
    in_force = (d["mode"] == MODE_FORCE_POS) | (d["mode"] == MODE_FORCE_NEG)
    m["force_mode_fraction_during_contact"] = float(np.mean(in_force[contact])) if contact.any() else math.nan
    m["margin_gain_used"] = d["margin_gain"]
    res = _encoder_res(sc.encoder)
    e_true = d["ref"] - d["x"]
    free = ~contact & (d["mode"] == MODE_POSITION) & (t >= 0.2)
    m["free_space_max_measured_error_counts"] = _maxabs(((d["ref"] - d["x_meas"]) / res)[free])

    # first-contact table
    table = overshoot_table(sc)
    case = approach_overshoot(sc, sc.overshoot_case_speed_rad_s, sc.overshoot_case_stiffness)
    m["case_overshoot"] = case["overshoot"]
    m["case_t98_s"] = case["t98_s"]
    m["case_max_current_a"] = case["max_current_a"]
    # other limits
    others = []
    for fl in sc.other_force_limits:
        dd = run_sine_hybrid(sc, f_lim=fl, duration_s=sc.other_limits_duration_s)
        s = hybrid_steady(sc, dd)
        others.append({"force_limit": fl, **{k: s[k] for k in ("steady_pos_worst_window_mean_rel_dev",
                                                                   "steady_neg_worst_window_mean_rel_dev",
                                                                   "steady_pos_max_rel_dev", "steady_neg_max_rel_dev",
                                                                   "steady_pos_mean_rel_dev", "steady_neg_mean_rel_dev",
                                                                   "contact_max_current_fraction")}})

    # figures (thesis layout: 4.5 position/error, 4.6 magnified error, 4.7 torques, 4.8 torque errors) + modes
    walls_p = float(evaluate_array(sc.wall_pos.position, np.zeros(1))[0][0])
    walls_n = float(evaluate_array(sc.wall_neg.position, np.zeros(1))[0][0])
    figures.stacked(out / "fig4_5.png", t, [
        {"ylabel": "position [rad]", "series": [("reference", d["ref"], {"color": "k", "linestyle": "--"}),
                                                ("position", d["x"], None),
                                                ("wall +", np.full(n, walls_p), {"color": "r", "linewidth": 0.6}),
                                                ("wall -", np.full(n, walls_n), {"color": "b", "linewidth": 0.6})],
         "title": "position and position reference"},
        {"ylabel": "error [rad]", "series": [("x_ref - x", e_true, None)], "title": "position error"},
    ], title="RE-40 hybrid control: position")
    figures.magnified(out / "fig4_6.png", t, [("x_ref - x", e_true / res, None)], sc.magnify_t0_s,
                      sc.magnify_t1_s, "error [counts]",
                      title=f"magnified position error, {sc.magnify_t0_s} < t < {sc.magnify_t1_s} s")
    figures.stacked(out / "fig4_7.png", t, [
        {"ylabel": "torque [mN·m]", "series": [("observed", d["f_obs"] * MNM, None),
                                               ("true", d["f_true"] * MNM, {"alpha": 0.8}),
                                               ("+F_lim", np.full(n, f_lim * MNM), {"color": "k", "linestyle": "--"}),
                                               ("-F_lim", np.full(n, -f_lim * MNM), {"color": "k", "linestyle": ":"})],
         "title": "observed torque and torque references"},
        {"ylabel": "mode", "series": [("0 position, 1 force+, 2 force-", d["mode"].astype(float), None)],
         "title": "controller mode"},
        {"ylabel": "current [A]", "series": [("applied", d["u"], None)]},
    ], title="RE-40 hybrid control: torque")
    figures.stacked(out / "fig4_8.png", t, [
        {"ylabel": "error [mN·m]", "series": [("+F_lim - observed", (f_lim - d["f_obs"]) * MNM, None)],
         "title": "torque error, positive reference"},
        {"ylabel": "error [mN·m]", "series": [("-F_lim - observed", (-f_lim - d["f_obs"]) * MNM, None)],
         "title": "torque error, negative reference"},
    ], title="RE-40 hybrid control: torque errors")
    figs = ["fig4_5.png", "fig4_6.png", "fig4_7.png", "fig4_8.png"]

    tol = sc.steady_tolerance
    claims = [
        Claim("steady contact torque on the + wall within tolerance of +F_lim (worst contact's |mean F/F_lim - 1|)",
              m["steady_pos_worst_window_mean_rel_dev"], "<=", tol, "1"),
        Claim("steady contact torque on the - wall within tolerance of -F_lim (worst contact's |mean F/F_lim - 1|)",
              m["steady_neg_worst_window_mean_rel_dev"], "<=", tol, "1"),
        Claim(f"first-contact overshoot, {sc.overshoot_case_speed_rad_s} rad/s into {sc.overshoot_case_stiffness} "
              f"N·m/rad, F_lim {sc.force_limit * MNM:g} mN·m", case["overshoot"], "<=", sc.overshoot_bound, "1"),
        Claim("the limit comes from the controller: max |i| during contact / current limit",
              m["contact_max_current_fraction"], "<=", sc.current_fraction_bound, "1"),
        Claim("the controller is in a force mode during contact (fraction of contact time)",
              m["force_mode_fraction_during_contact"], ">=", 0.9, "1"),
    ]
    for o in others:
        fl = o["force_limit"] * MNM
        claims.append(Claim(f"limit {fl:g} mN·m: steady + contact torque within tolerance",
                            o["steady_pos_worst_window_mean_rel_dev"], "<=", tol, "1"))
        claims.append(Claim(f"limit {fl:g} mN·m: steady - contact torque within tolerance",
                            o["steady_neg_worst_window_mean_rel_dev"], "<=", tol, "1"))
    units = {"contact_max_current_a": "A", "limit_equivalent_current_a": "A", "margin_gain_used": "rad/(N·m)",
             "case_t98_s": "s", "case_max_current_a": "A", "free_space_max_measured_error_counts": "counts"}
    units.update({k: "1" for k in m if k not in units})
    return ExperimentResult(
        metrics=m, units=units, claims=claims, figures=figs,
        notes={"first_contact_table": table, "other_limits": others,
               "mode_fractions": modes,
               "overshoot_definition": "peak true contact torque during the first contact / F_lim - 1 "
                                       "(negative: the peak stays below the limit)",
               "steady_window": f"from {sc.steady_after_contact_s} s after each contact begins, while the "
                                f"reference is >= {sc.steady_margin_rad} rad beyond the limit position",
               "margin_gain": f"k_b = {sc.margin_kb_ke} / K_est (auto_margin={sc.auto_margin})"})


# ==========================================================================================================

register(Experiment("fig3.5", "RE-40 torque control (3.32) on the observed torque, stationary obstacle", "3.5",
                    ForceScenario(), run_fig3_5))
register(Experiment("fig3.6", "RE-40 torque control (3.32) on the observed torque, moving obstacle", "3.6",
                    _moving_scenario(), run_fig3_6))
register(Experiment("fig3.19", "RE-40 SMPC (3.19), one-count square-wave reference", "3.19-3.20",
                    _square_scenario(), run_fig3_19))
register(Experiment("fig3.21", "RE-40 SMPC (3.19) with adaptive slope (3.54, Fig. 3.18b), sine reference", "3.21",
                    PositionScenario(), run_fig3_21))
register(Experiment("fig4.5", "RE-40 cascaded hybrid force/position control (SMHC), walls on both sides",
                    "4.5-4.8", HybridScenario(), run_fig4_5))
