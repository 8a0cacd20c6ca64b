"""Chapter-3 PEA experiments: position (Fig. 3.1), force (Figs 3.2-3.4) and SMMRC open-loop (Figs 3.10-3.16).

Every experiment simulates :class:`common.plants.PEAPlant` (Table A.2, exact ZOH at ``dt_s``, Bouc-Wen voltage
hysteresis on unless switched off) in lockstep with the thesis's discrete sliding-mode laws of
:mod:`common.smc`. Sensors (:mod:`common.sensors`) feed only the controllers; every metric and claim is computed
from the simulation's TRUE signals unless its name says ``measured``.

Tick convention: at tick ``k`` (time ``t_k = k dt``) the sensor reads the state ``x_k``, the controllers compute
``u_k`` from the reference at ``t_k``, and the plant holds ``u_k`` over ``[t_k, t_{k+1})``. The recorded arrays
hold ``x_k``, ``r(t_k)`` and ``u_k``, so the error ``e_k = r(t_k) - x_k`` is what the controller sees (minus the
sensor noise).

* ``fig3.1`` PEA position control (3.19) of a 1 Hz, 40 um peak-to-peak sine, three variants in one run: SMPC
  alone on the hysteretic plant; SMPC + SMMRC (3.51) with ``u = u_in + u_mr`` (3.36), the SMMRC dictating the
  nominal plant (A.2.11); the same on the plant with hysteresis switched off (the ideal the SMMRC aims at).
* ``fig3.2`` (3.2-3.3) force control (3.32) against a stiff load cell, force measured by the (noisy) load cell,
  step reference; ``fig3.4`` the same with a sinusoidal reference.
* ``fig3.10`` (3.10-3.13), ``fig3.14`` (5 nm), ``fig3.15`` (1 nm), ``fig3.16`` (0.5 nm): SMMRC open-loop
  position control (Fig. 3.9): the input is the desired model's static inverse applied to the reference
  (:func:`common.smc.inverse_static_model`), the SMMRC makes the hysteretic plant follow the desired model.
  Each step sits on an operating point (default 10 um, approached by a 0.1 s ramp and held 0.2 s so that the
  plant and the hysteresis settle) so that the sub-nanometre steps are steps of a loaded actuator, as on the
  real bench. The same input without the SMMRC is run as the comparison (hysteresis makes it miss the target).

Readings of the thesis used here (docs/thesis-interpretation.md): the SMMRC's sign is '-' (see :class:`common.smc.SMMRC`), its
sigma is a state error between plant and model, and the tuned gains (``experiments.pea_presets``) are large
because the laws' nominal ``B = [0; T_em/m]`` treats the stiffness-dominated PEA as a double integrator.
The force experiments run on the raw hysteretic plant (the thesis introduces the SMMRC-dictated plant only
after them: "Hereafter, the experiments on PEA will be made using this dictated plant"); ``use_smmrc = true``
adds it.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from common.environment import Trajectory, WallParams, constant, evaluate, evaluate_array
from common.params import ConfigError, Params, param
from common.plants import PEAParams, PEAPlant, PlantState, pea_mechanics
from common.sensors import LOAD_CELL, STRAIN_GAUGE, NoisySensor, NoisySensorParams
from common.smc import (SMFC, SMFCParams, SMFCState, SMMRC, SMMRCParams, SMPC, SMPCParams, SMPCState,
                        inverse_static_model)
from experiments import figures
from experiments.framework import Claim, Experiment, ExperimentResult, register
from experiments.pea_presets import PEA_SMFC, PEA_SMMRC, PEA_SMPC

UM = 1e6
NM = 1e9


def sensor_seed(scenario_seed: int, sensor: NoisySensorParams) -> int:
    """Noise seed of a sensor: both the scenario's ``seed`` and the sensor's own ``seed`` change it."""
    return int(np.random.SeedSequence([int(scenario_seed), int(sensor.seed)]).generate_state(1)[0])


def _n_ticks(duration_s: float, dt_s: float) -> int:
    n = int(round(duration_s / dt_s))
    if n < 2:
        raise ConfigError(f"duration_s ({duration_s}) must cover at least two steps of dt_s ({dt_s})")
    return n


def _window(t: np.ndarray, t0: float, t1: float | None = None) -> np.ndarray:
    m = t >= t0
    if t1 is not None:
        m &= t <= t1
    if not m.any():
        raise ConfigError(f"metric window [{t0}, {t1}] s contains no samples")
    return m


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


# ==========================================================================================================
# fig3.1: position control (3.19), with and without the SMMRC (3.51)
# ==========================================================================================================


@dataclasses.dataclass(frozen=True)
class PositionScenario(Params):
    """PEA position tracking (Fig. 3.1): SMPC (3.19), optionally with the SMMRC (3.51) dictating the plant."""

    plant: PEAParams = param(factory=PEAParams, help="PEA (Table A.2) with Bouc-Wen hysteresis")
    nominal: PEAParams = param(factory=PEAParams,
                               help="nominal plant (Table A.2) the controllers invert and the SMMRC's desired "
                                    "model (A.2.11); its hysteresis fields are not used")
    smpc: SMPCParams = param(factory=lambda: PEA_SMPC, help="position controller (3.19)")
    smmrc: SMMRCParams = param(factory=lambda: PEA_SMMRC, help="model reference controller (3.51)")
    sensor: NoisySensorParams = param(factory=lambda: STRAIN_GAUGE, help="strain gauge (position sensor)")
    reference: Trajectory = param(
        factory=lambda: Trajectory(kind="sine", offset=30e-6, amplitude=20e-6, frequency_hz=1.0,
                                   phase_rad=-math.pi / 2),
        unit="m", help="position reference (default 40 um peak-to-peak, 1 Hz, starting at its 10 um minimum)")
    duration_s: float = param(2.5, unit="s", help="simulated time", min=0.0, min_exclusive=True)
    dt_s: float = param(1e-4, unit="s", help="control and simulation step", min=0.0, min_exclusive=True)
    seed: int = param(1, unit="1", help="noise seed (combined with sensor.seed)", min=0)
    transient_s: float = param(0.5, unit="s", help="metrics use t >= transient_s (after the initial jump)",
                               min=0.0)
    magnify_t0_s: float = param(1.0, unit="s", help="start of the magnified error window (a reversal)", min=0.0)
    magnify_t1_s: float = param(1.1, unit="s", help="end of the magnified error window", min=0.0)
    rms_bound_m: float = param(10e-9, unit="m", help="claim: SMPC + SMMRC RMS error bound", min=0.0,
                               min_exclusive=True)

    def check(self) -> None:
        if not self.transient_s < self.duration_s:
            raise ConfigError("PositionScenario: transient_s must be below duration_s")
        if not self.magnify_t0_s < self.magnify_t1_s:
            raise ConfigError("PositionScenario: magnify_t0_s must be below magnify_t1_s")


def simulate_position(sc: PositionScenario, use_smmrc: bool = True, hysteresis: bool | None = None) -> dict:
    """One lockstep run of Fig. 3.1: returns ``t, x, x_ref, x_meas, u, u_mr, x_model`` (SI units).

    ``hysteresis`` overrides ``sc.plant.hysteresis`` (None: keep it).
    """
    pp = sc.plant if hysteresis is None else dataclasses.replace(sc.plant, hysteresis=hysteresis)
    dt = sc.dt_s
    n = _n_ticks(sc.duration_s, dt)
    mech = pea_mechanics(sc.nominal)  # the controllers and the desired model know only the nominal plant
    plant = PEAPlant(pp, dt)
    ps = PlantState()
    pc = SMPC(sc.smpc, mech.mass, mech.input_gain, dt, mech.u_min, mech.u_max)
    pcs = SMPCState()
    mr = SMMRC(sc.smmrc, mech, dt)
    mrs = mr.new_state(0.0)
    sens = NoisySensor(dataclasses.replace(sc.sensor, seed=sensor_seed(sc.seed, sc.sensor)))
    ref = sc.reference
    t = np.arange(n) * dt
    r_arr, _ = evaluate_array(ref, t)
    x = np.empty(n)
    xm = np.empty(n)
    u = np.empty(n)
    umr = np.zeros(n)
    xmod = np.full(n, np.nan)
    u_in = 0.0
    u_mr = 0.0
    read, pc_step, mr_step, p_step = sens.read, pc.step, mr.step, plant.step
    r_list = r_arr.tolist()
    for k in range(n):
        xk = ps.x
        y = read(xk)
        if use_smmrc:
            u_mr = mr_step(mrs, u_in, y)          # model advanced with the u_in applied over the last step
            xmod[k] = mrs.model.x
        u_in = pc_step(pcs, r_list[k] - y)
        u[k] = p_step(ps, u_in + u_mr)
        x[k] = xk
        xm[k] = y
        umr[k] = u_mr
    return {"t": t, "x": x, "x_ref": r_arr, "x_meas": xm, "u": u, "u_mr": umr, "x_model": xmod}


def position_metrics(sc: PositionScenario, runs: dict[str, dict]) -> dict[str, float]:
    out = {}
    for name, d in runs.items():
        m = _window(d["t"], sc.transient_s)
        e = d["x_ref"][m] - d["x"][m]
        out[f"rms_error_{name}_m"] = _rms(e)
        out[f"max_abs_error_{name}_m"] = float(np.max(np.abs(e)))
    return out


def run_fig3_1(sc: PositionScenario, out: Path) -> ExperimentResult:
    runs = {
        "smpc": simulate_position(sc, use_smmrc=False),
        "smpc_smmrc": simulate_position(sc, use_smmrc=True),
        "smpc_smmrc_nohyst": simulate_position(sc, use_smmrc=True, hysteresis=False),
    }
    met = position_metrics(sc, runs)
    rms_mr = met["rms_error_smpc_smmrc_m"]
    ratio_ideal = rms_mr / met["rms_error_smpc_smmrc_nohyst_m"]
    ratio_alone = met["rms_error_smpc_m"] / rms_mr
    met["ratio_smmrc_to_nohyst"] = ratio_ideal
    met["ratio_smpc_alone_to_smmrc"] = ratio_alone
    met["u_max_v"] = float(np.max(runs["smpc_smmrc"]["u"]))
    met["u_min_v"] = float(np.min(runs["smpc_smmrc"]["u"]))
    win = f"t >= {sc.transient_s:g} s"
    claims = [
        Claim(f"SMPC + SMMRC RMS tracking error (true position, {win})", rms_mr, "<=", sc.rms_bound_m, "m"),
        Claim("SMPC + SMMRC within 10 % of the hysteresis-free plant (RMS ratio)", ratio_ideal, "<=", 1.10, "1"),
        Claim("SMPC alone measurably worse than SMPC + SMMRC (RMS ratio)", ratio_alone, ">=", 1.2, "1"),
    ]
    d = runs["smpc_smmrc"]
    t = d["t"]
    e = {k: (v["x_ref"] - v["x"]) * NM for k, v in runs.items()}
    styles = {"smpc": {"color": "tab:red", "alpha": 0.8}, "smpc_smmrc": {"color": "tab:blue"},
              "smpc_smmrc_nohyst": {"color": "k", "linestyle": "--", "linewidth": 0.8}}
    labels = {"smpc": "SMPC alone", "smpc_smmrc": "SMPC + SMMRC", "smpc_smmrc_nohyst": "SMPC + SMMRC, no hysteresis"}
    figures.stacked(out / "fig3_1.png", t, [
        {"ylabel": "position [um]", "title": "PEA position control (3.19)",
         "series": [("reference", d["x_ref"] * UM, {"color": "k", "linestyle": "--"}),
                    ("SMPC + SMMRC", d["x"] * UM, {"color": "tab:blue"})]},
        {"ylabel": "error [nm]", "series": [(labels[k], e[k], styles[k]) for k in runs]},
        {"ylabel": "voltage [V]", "series": [("u = u_in + u_mr", d["u"], {"color": "tab:blue"}),
                                             ("u_mr", d["u_mr"], {"color": "tab:green"})]},
    ], title=f"after the initial transient ({win})", magnify=(sc.transient_s, sc.duration_s))
    figures.magnified(out / "fig3_1_error_magnified.png", t, [(labels[k], e[k], styles[k]) for k in runs],
                      sc.magnify_t0_s, sc.magnify_t1_s, "error [nm]",
                      title=f"position error magnified for {sc.magnify_t0_s:g} < t < {sc.magnify_t1_s:g} s")
    units = {k: ("m" if k.endswith("_m") else "V" if k.endswith("_v") else "1") for k in met}
    return ExperimentResult(metrics=met, units=units, claims=claims,
                            figures=["fig3_1.png", "fig3_1_error_magnified.png"],
                            notes={"metric_window": win, "position_sensor": "strain gauge",
                                   "variants": list(runs)})


# ==========================================================================================================
# fig3.2 / fig3.4: force control (3.32) against the load cell
# ==========================================================================================================


@dataclasses.dataclass(frozen=True)
class ForceScenario(Params):
    """PEA force control (Figs 3.2-3.4): SMFC (3.32) pressing on a stiff load cell that measures the force."""

    plant: PEAParams = param(factory=PEAParams, help="PEA (Table A.2) with Bouc-Wen hysteresis")
    nominal: PEAParams = param(factory=PEAParams,
                               help="nominal plant (Table A.2) the controllers invert and the SMMRC's desired "
                                    "model (A.2.11); its hysteresis fields are not used")
    smfc: SMFCParams = param(factory=lambda: PEA_SMFC, help="force controller (3.32)")
    use_smmrc: bool = param(False, help="add the SMMRC (3.51) under the force controller")
    smmrc: SMMRCParams = param(factory=lambda: PEA_SMMRC, help="model reference controller (if use_smmrc)")
    position_sensor: NoisySensorParams = param(factory=lambda: STRAIN_GAUGE,
                                               help="strain gauge (used only by the SMMRC)")
    load_cell: NoisySensorParams = param(factory=lambda: LOAD_CELL, help="load cell (force sensor)")
    wall: WallParams = param(factory=lambda: WallParams(side=1, stiffness=2.0e6, damping=20.0,
                                                        position=constant(0.0)),
                             help="the load cell as a spring-damper obstacle, touching the tip at rest")
    reference: Trajectory = param(factory=lambda: Trajectory(kind="step", offset=0.0, amplitude=5.0,
                                                             start_s=0.5),
                                  unit="N", help="force reference (force on the environment)")
    duration_s: float = param(1.5, unit="s", help="simulated time", min=0.0, min_exclusive=True)
    dt_s: float = param(1e-4, unit="s", help="control and simulation step", min=0.0, min_exclusive=True)
    seed: int = param(1, unit="1", help="noise seed (combined with the sensors' seeds)", min=0)
    settle_s: float = param(0.6, unit="s", help="metrics use t >= settle_s", min=0.0)
    magnify_t0_s: float = param(0.49, unit="s", help="start of the magnified window (Fig. 3.3)", min=0.0)
    magnify_t1_s: float = param(0.53, unit="s", help="end of the magnified window", min=0.0)
    error_bound_fraction: float = param(0.01, unit="1",
                                        help="claim bound: error / (step height or sine amplitude)", min=0.0,
                                        min_exclusive=True)

    def check(self) -> None:
        if not self.wall.enabled:
            raise ConfigError("ForceScenario.wall.enabled: force control needs the load cell (wall) present")
        if not self.settle_s < self.duration_s:
            raise ConfigError("ForceScenario: settle_s must be below duration_s")
        if not self.magnify_t0_s < self.magnify_t1_s:
            raise ConfigError("ForceScenario: magnify_t0_s must be below magnify_t1_s")


def simulate_force(sc: ForceScenario) -> dict:
    """One lockstep run of Figs 3.2-3.4: returns ``t, f, f_ref, f_meas, x, u`` (f: force on the load cell)."""
    pp = sc.plant
    dt = sc.dt_s
    n = _n_ticks(sc.duration_s, dt)
    mech = pea_mechanics(sc.nominal)  # the controllers and the desired model know only the nominal plant
    plant = PEAPlant(pp, dt, walls=(sc.wall.spec(),))
    ps = PlantState()
    fc = SMFC(sc.smfc, mech.mass, mech.input_gain, dt, mech.u_min, mech.u_max)
    fcs = SMFCState()
    mr = SMMRC(sc.smmrc, mech, dt)
    mrs = mr.new_state(0.0)
    cell = NoisySensor(dataclasses.replace(sc.load_cell, seed=sensor_seed(sc.seed, sc.load_cell)))
    gauge = NoisySensor(dataclasses.replace(sc.position_sensor, seed=sensor_seed(sc.seed + 7919, sc.position_sensor)))
    t = np.arange(n) * dt
    f = np.empty(n)
    fm = np.empty(n)
    fr = np.empty(n)
    x = np.empty(n)
    u = np.empty(n)
    ref, wpos = sc.reference, sc.wall.position
    use_mr = sc.use_smmrc
    u_f = 0.0
    u_mr = 0.0
    for k in range(n):
        tk = k * dt
        xw, vw = evaluate(wpos, tk)
        r, _ = evaluate(ref, tk)
        fk = plant.contact_force(ps, xw, vw)
        y = cell.read(fk)
        if use_mr:
            u_mr = mr.step(mrs, u_f, gauge.read(ps.x), y)
        u_f = fc.step(fcs, r, y)
        x[k] = ps.x
        u[k] = plant.step(ps, u_f + u_mr, 0.0, 0.0, 0.0, xw, vw)
        f[k] = fk
        fm[k] = y
        fr[k] = r
    return {"t": t, "f": f, "f_ref": fr, "f_meas": fm, "x": x, "u": u}


def _force_figures(sc: ForceScenario, d: dict, out: Path, main: str, magnified: str | None, title: str,
                   view: tuple[float, float] | None = None) -> list[str]:
    t = d["t"]
    e_mn = (d["f_ref"] - d["f"]) * 1e3
    figures.stacked(out / main, t, [
        {"ylabel": "force [N]", "title": title,
         "series": [("load cell (measured)", d["f_meas"], {"color": "tab:gray", "alpha": 0.6}),
                    ("true force", d["f"], {"color": "tab:blue"}),
                    ("reference", d["f_ref"], {"color": "k", "linestyle": "--"})]},
        {"ylabel": "force error [mN]", "series": [("F_ref - F (true)", e_mn, {"color": "tab:red"})]},
        {"ylabel": "voltage [V]", "series": [("u", d["u"], {"color": "tab:green"})]},
    ], magnify=view)
    names = [main]
    if magnified:
        figures.stacked(out / magnified, t, [
            {"ylabel": "force [N]", "series": [("load cell (measured)", d["f_meas"], {"color": "tab:gray"}),
                                                ("true force", d["f"], {"color": "tab:blue"}),
                                                ("reference", d["f_ref"], {"color": "k", "linestyle": "--"})]},
            {"ylabel": "force error [mN]", "series": [("F_ref - F (true)", e_mn, {"color": "tab:red"})]},
        ], title=f"magnified for {sc.magnify_t0_s:g} < t < {sc.magnify_t1_s:g} s",
            magnify=(sc.magnify_t0_s, sc.magnify_t1_s))
        names.append(magnified)
    return names


def force_step_metrics(sc: ForceScenario, d: dict) -> dict[str, float]:
    m = _window(d["t"], sc.settle_s)
    e = d["f_ref"][m] - d["f"][m]
    step = abs(sc.reference.amplitude)
    after = d["t"] >= sc.reference.start_s
    peak = float(np.max(d["f"][after])) if after.any() else float("nan")
    ref_final = sc.reference.offset + sc.reference.amplitude
    met = {
        "mean_abs_error_n": float(np.mean(np.abs(e))),
        "mean_error_n": float(np.mean(e)),
        "max_abs_error_n": float(np.max(np.abs(e))),
        "rms_error_measured_n": _rms(d["f_ref"][m] - d["f_meas"][m]),
        "overshoot_fraction": (peak - ref_final) / step if step > 0 else float("nan"),
        "step_n": step,
    }
    met["mean_abs_error_fraction"] = met["mean_abs_error_n"] / step if step > 0 else float("nan")
    # rise time to 90 % of the step, from the step instant
    if step > 0:
        ts = d["t"][after]
        reached = np.nonzero(np.abs(d["f"][after] - sc.reference.offset) >= 0.9 * step)[0]
        met["rise_time_90_s"] = float(ts[reached[0]] - sc.reference.start_s) if reached.size else float("nan")
    return met


def run_fig3_2(sc: ForceScenario, out: Path) -> ExperimentResult:
    if sc.reference.kind != "step":
        raise ConfigError("fig3.2: reference.kind must be 'step' (use fig3.4 for a sine)")
    d = simulate_force(sc)
    met = force_step_metrics(sc, d)
    win = f"t >= {sc.settle_s:g} s"
    claims = [Claim(f"steady-state force error, mean |F_ref - F| of the true force over {win}, "
                    f"as a fraction of the step", met["mean_abs_error_fraction"], "<=", sc.error_bound_fraction, "1")]
    figs = _force_figures(sc, d, out, "fig3_2.png", "fig3_3.png",
                          "PEA force control (3.32), load cell, step reference")
    units = {k: ("N" if k.endswith("_n") else "s" if k.endswith("_s") else "1") for k in met}
    return ExperimentResult(metrics=met, units=units, claims=claims, figures=figs,
                            notes={"metric_window": win, "force_sensor": "load cell (noisy); metrics on the true force",
                                   "wall": "spring-damper at x = 0 touching the tip at rest (zero preload)",
                                   "reference": f"step {sc.reference.offset:g} -> "
                                                f"{sc.reference.offset + sc.reference.amplitude:g} N at "
                                                f"t = {sc.reference.start_s:g} s"})


def force_sine_metrics(sc: ForceScenario, d: dict) -> dict[str, float]:
    m = _window(d["t"], sc.settle_s)
    e = d["f_ref"][m] - d["f"][m]
    amp = abs(sc.reference.amplitude)
    met = {"rms_error_n": _rms(e), "max_abs_error_n": float(np.max(np.abs(e))),
           "rms_error_measured_n": _rms(d["f_ref"][m] - d["f_meas"][m]), "amplitude_n": amp}
    met["rms_error_fraction"] = met["rms_error_n"] / amp if amp > 0 else float("nan")
    return met


def run_fig3_4(sc: ForceScenario, out: Path) -> ExperimentResult:
    if sc.reference.kind != "sine":
        raise ConfigError("fig3.4: reference.kind must be 'sine'")
    d = simulate_force(sc)
    met = force_sine_metrics(sc, d)
    win = f"t >= {sc.settle_s:g} s"
    claims = [Claim(f"RMS force error of the true force over {win}, as a fraction of the amplitude",
                    met["rms_error_fraction"], "<=", sc.error_bound_fraction, "1")]
    figs = _force_figures(sc, d, out, "fig3_4.png", None,
                          f"PEA force control (3.32), load cell, sine reference ({win})",
                          view=(sc.settle_s, sc.duration_s))
    units = {k: ("N" if k.endswith("_n") else "1") for k in met}
    return ExperimentResult(metrics=met, units=units, claims=claims, figures=figs,
                            notes={"metric_window": win,
                                   "bound_reason": "default 2 % of the amplitude: at the thesis's plot scale the "
                                                   "response is indistinguishable from the reference; the load "
                                                   "cell's 2 mN noise alone is 0.1 % of a 2 N amplitude, the rest "
                                                   "is the integral loop's lag (about A w dt / g) and hysteresis"})


FIG3_4_DEFAULT = ForceScenario(
    reference=Trajectory(kind="sine", offset=3.0, amplitude=2.0, frequency_hz=1.0, start_s=0.0),
    duration_s=2.5, settle_s=0.5, magnify_t0_s=1.0, magnify_t1_s=1.1, error_bound_fraction=0.02)


# ==========================================================================================================
# fig3.10-3.16: SMMRC open-loop position control (Fig. 3.9)
# ==========================================================================================================


@dataclasses.dataclass(frozen=True)
class OpenLoopStepScenario(Params):
    """SMMRC open-loop position control (Fig. 3.9): ``u_in = k x_ref / T_em``, ``u = u_in + u_mr``."""

    plant: PEAParams = param(factory=PEAParams, help="PEA (Table A.2) with Bouc-Wen hysteresis")
    nominal: PEAParams = param(factory=PEAParams,
                               help="nominal plant (Table A.2) the controllers invert and the SMMRC's desired "
                                    "model (A.2.11); its hysteresis fields are not used")
    smmrc: SMMRCParams = param(factory=lambda: PEA_SMMRC, help="model reference controller (3.51)")
    sensor: NoisySensorParams = param(factory=lambda: STRAIN_GAUGE, help="strain gauge (0.1 nm noise)")
    reference: Trajectory = param(factory=lambda: Trajectory(kind="step", offset=10e-6, amplitude=1e-6,
                                                             start_s=0.3),
                                  unit="m", help="step on an operating point: offset = operating point, "
                                                 "amplitude = step, start_s = step time")
    approach_s: float = param(0.1, unit="s", help="the reference ramps from 0 to its value over [0, approach_s] "
                                                  "(must end before the step)", min=0.0)
    duration_s: float = param(0.4, unit="s", help="simulated time", min=0.0, min_exclusive=True)
    dt_s: float = param(1e-4, unit="s", help="control and simulation step", min=0.0, min_exclusive=True)
    seed: int = param(1, unit="1", help="noise seed (combined with sensor.seed)", min=0)
    settling_s: float = param(5e-3, unit="s", help="settling time after the step: the settled window is "
                                                   "[start_s + settling_s, duration_s]", min=0.0)
    tolerance_fraction: float = param(0.2, unit="1", help="claim: settled within this fraction of the step",
                                      min=0.0, min_exclusive=True)
    magnify_after_s: float = param(0.01, unit="s", help="magnified error windows span this long after the step",
                                   min=0.0, min_exclusive=True)

    def check(self) -> None:
        r = self.reference
        if r.kind != "step" or r.amplitude == 0.0:
            raise ConfigError("OpenLoopStepScenario.reference: must be a step (kind 'step', amplitude != 0)")
        if not self.approach_s <= r.start_s:
            raise ConfigError("OpenLoopStepScenario: approach_s must end before the step (reference.start_s)")
        if not r.start_s + self.settling_s < self.duration_s:
            raise ConfigError("OpenLoopStepScenario: start_s + settling_s must be below duration_s")


def open_loop_reference(sc: OpenLoopStepScenario, t: float) -> float:
    r, _ = evaluate(sc.reference, t)
    if t < sc.approach_s:
        r *= t / sc.approach_s
    return r


def simulate_open_loop(sc: OpenLoopStepScenario, use_smmrc: bool = True) -> dict:
    """One lockstep run of Fig. 3.9: returns ``t, x, x_ref, x_meas, x_model, u, u_mr``."""
    pp = sc.plant
    dt = sc.dt_s
    n = _n_ticks(sc.duration_s, dt)
    mech = pea_mechanics(sc.nominal)  # the controllers and the desired model know only the nominal plant
    plant = PEAPlant(pp, dt)
    ps = PlantState()
    mr = SMMRC(sc.smmrc, mech, dt)
    mrs = mr.new_state(0.0)
    sens = NoisySensor(dataclasses.replace(sc.sensor, seed=sensor_seed(sc.seed, sc.sensor)))
    t = np.arange(n) * dt
    r_arr = np.array([open_loop_reference(sc, float(tk)) for tk in t])
    x = np.empty(n)
    xm = np.empty(n)
    xmod = np.empty(n)
    u = np.empty(n)
    umr = np.zeros(n)
    k_p, b_u = mech.stiffness, mech.input_gain
    u_in = 0.0
    u_mr = 0.0
    r_list = r_arr.tolist()
    for k in range(n):
        xk = ps.x
        y = sens.read(xk)
        # the model always runs (also without the SMMRC) so that its response can be compared
        if use_smmrc:
            u_mr = mr.step(mrs, u_in, y)
        else:
            mr.model.step(mrs.model, u_in)
        xmod[k] = mrs.model.x
        u_in = inverse_static_model(k_p, b_u, r_list[k])
        u[k] = plant.step(ps, u_in + u_mr)
        x[k] = xk
        xm[k] = y
        umr[k] = u_mr
    return {"t": t, "x": x, "x_ref": r_arr, "x_meas": xm, "x_model": xmod, "u": u, "u_mr": umr}


def open_loop_metrics(sc: OpenLoopStepScenario, d: dict, d_open: dict | None = None) -> dict[str, float]:
    """Settling rule: over ``[start_s + settling_s, end]`` the mean of the true position is within
    ``tolerance * |step|`` of the target AND the largest deviation from the target stays within it too."""
    r = sc.reference
    step = r.amplitude
    target = r.offset + r.amplitude
    t = d["t"]
    m = _window(t, r.start_s + sc.settling_s)
    pre = _window(t, r.start_s - 0.02, r.start_s - 1e-12)
    dev = d["x"][m] - target
    met = {
        "step_m": step,
        "target_m": target,
        "settled_mean_error_fraction": float(abs(np.mean(dev)) / abs(step)),
        "settled_max_deviation_fraction": float(np.max(np.abs(dev)) / abs(step)),
        "settled_std_fraction": float(np.std(dev) / abs(step)),
        "pre_step_error_fraction": float(abs(np.mean(d["x"][pre]) - r.offset) / abs(step)),
        "plant_model_rms_fraction": _rms(d["x"][m] - d["x_model"][m]) / abs(step),
        "model_settled_error_fraction": float(abs(np.mean(d["x_model"][m]) - target) / abs(step)),
        "u_mr_final_v": float(d["u_mr"][-1]),
    }
    if d_open is not None:
        xo = d_open["x"]
        rise = np.mean(xo[m]) - np.mean(xo[pre])
        met["open_loop_step_miss_fraction"] = float(1.0 - rise / step)
        met["open_loop_target_miss_fraction"] = float(abs(np.mean(xo[m]) - target) / abs(target))
    # time for the plant to enter and stay within the tolerance band (true position)
    after = t >= r.start_s
    inside = np.abs(d["x"][after] - target) <= sc.tolerance_fraction * abs(step)
    outside = np.nonzero(~inside)[0]
    ta = t[after]
    if outside.size == 0:
        met["band_entry_time_s"] = 0.0
    elif outside[-1] + 1 < ta.size:
        met["band_entry_time_s"] = float(ta[outside[-1] + 1] - r.start_s)
    else:
        met["band_entry_time_s"] = float("nan")
    return met


def _step_label(step_m: float) -> str:
    a = abs(step_m)
    return f"{step_m * UM:g} um" if a >= 1e-7 else f"{step_m * NM:g} nm"


def run_open_loop(sc: OpenLoopStepScenario, out: Path, fig_numbers: tuple[str, ...]) -> ExperimentResult:
    d = simulate_open_loop(sc, use_smmrc=True)
    d0 = simulate_open_loop(sc, use_smmrc=False)
    met = open_loop_metrics(sc, d, d0)
    r = sc.reference
    tol = sc.tolerance_fraction
    lab = _step_label(r.amplitude)
    win = f"[{r.start_s + sc.settling_s:g}, {sc.duration_s:g}] s (settling time {sc.settling_s * 1e3:g} ms)"
    claims = [
        Claim(f"{lab} step: |mean true position - target| over {win}, fraction of the step",
              met["settled_mean_error_fraction"], "<=", tol, "1"),
        Claim(f"{lab} step: max |true position - target| over {win}, fraction of the step",
              met["settled_max_deviation_fraction"], "<=", tol, "1"),
        Claim(f"{lab} step: RMS plant - model position over {win}, fraction of the step (the plant follows "
              f"the desired model)", met["plant_model_rms_fraction"], "<=", 0.1, "1"),
        Claim(f"{lab} step: without the SMMRC the hysteretic plant misses the step by (fraction)",
              met["open_loop_step_miss_fraction"], ">=", 0.1, "1"),
    ]
    t = d["t"]
    op = r.offset
    scale, unit = (UM, "um") if abs(r.amplitude) >= 1e-7 else (NM, "nm")
    rel = lambda y: (y - op) * scale  # noqa: E731  (position relative to the operating point)
    pre = _window(t, r.start_s - 0.02, r.start_s - 1e-12)
    open_shifted = (d0["x"] - np.mean(d0["x"][pre])) * scale  # the hysteretic plant also misses the operating point
    open_label = "plant without SMMRC (shifted to its pre-step level)"
    t0, t1 = r.start_s - 0.1 * sc.magnify_after_s, r.start_s + sc.magnify_after_s
    view = (r.start_s - 0.02, min(sc.duration_s, r.start_s + 0.08))
    names = []
    if len(fig_numbers) == 4:  # Figs 3.10-3.13: model response, model error, plant response, plant error
        f10, f11, f12, f13 = (f"fig{n.replace('.', '_')}.png" for n in fig_numbers)
        figures.stacked(out / f10, t, [
            {"ylabel": f"x - {op * UM:g} um [{unit}]", "title": f"SMMRC open loop, model response, {lab} step",
             "series": [("reference", rel(d["x_ref"]), {"color": "k", "linestyle": "--"}),
                        ("model", rel(d["x_model"]), {"color": "tab:orange"})]},
            {"ylabel": f"model error [{unit}]", "series": [("x_ref - x_model", (d["x_ref"] - d["x_model"]) * scale,
                                                             {"color": "tab:orange"})]},
        ], magnify=view)
        figures.magnified(out / f11, t, [("x_ref - x_model", (d["x_ref"] - d["x_model"]) * NM,
                                          {"color": "tab:orange"})], t0, t1, "model error [nm]",
                          title=f"magnified model position error, {lab} step")
        figures.stacked(out / f12, t, [
            {"ylabel": f"x - {op * UM:g} um [{unit}]", "title": f"SMMRC open loop, plant response, {lab} step",
             "series": [("reference", rel(d["x_ref"]), {"color": "k", "linestyle": "--"}),
                        ("plant with SMMRC", rel(d["x"]), {"color": "tab:blue"}),
                        (open_label, open_shifted, {"color": "tab:red", "alpha": 0.7})]},
            {"ylabel": f"plant error [{unit}]", "series": [("x_ref - x (SMMRC)", (d["x_ref"] - d["x"]) * scale,
                                                             {"color": "tab:blue"})]},
        ], magnify=view)
        figures.magnified(out / f13, t, [("x_ref - x (SMMRC)", (d["x_ref"] - d["x"]) * NM, {"color": "tab:blue"}),
                                         ("x_model - x", (d["x_model"] - d["x"]) * NM,
                                          {"color": "tab:green", "linestyle": ":"})],
                          t0, t1, "plant error [nm]", title=f"magnified plant position error, {lab} step")
        names = [f10, f11, f12, f13]
    else:
        fname = f"fig{fig_numbers[0].replace('.', '_')}.png"
        figures.stacked(out / fname, t, [
            {"ylabel": f"x - {op * UM:g} um [{unit}]", "title": f"SMMRC open loop, plant response, {lab} step",
             "series": [("strain gauge (measured)", rel(d["x_meas"]), {"color": "tab:gray", "alpha": 0.5}),
                        ("plant with SMMRC (true)", rel(d["x"]), {"color": "tab:blue"}),
                        (open_label, open_shifted, {"color": "tab:red", "alpha": 0.7}),
                        ("reference", rel(d["x_ref"]), {"color": "k", "linestyle": "--"})]},
            {"ylabel": f"plant error [{unit}]", "series": [("x_ref - x (SMMRC)", (d["x_ref"] - d["x"]) * scale,
                                                             {"color": "tab:blue"})]},
        ], magnify=view)
        names = [fname]
    units = {k: ("m" if k.endswith("_m") else "s" if k.endswith("_s") else "V" if k.endswith("_v") else "1")
             for k in met}
    return ExperimentResult(metrics=met, units=units, claims=claims, figures=names,
                            notes={"settled_window": win, "operating_point_m": op,
                                   "settling_rule": "after the settling time, the mean of the true position is "
                                                    "within tolerance x step of the target and its largest "
                                                    "deviation from the target stays within it too",
                                   "open_loop_step_miss": "1 - (mean after - mean before the step) / step, "
                                                          "same input without the SMMRC"})


def _open_loop_scenario(step_m: float) -> OpenLoopStepScenario:
    return OpenLoopStepScenario(reference=Trajectory(kind="step", offset=10e-6, amplitude=step_m, start_s=0.3))


# ==========================================================================================================
# registration
# ==========================================================================================================

register(Experiment("fig3.1", "PEA position control with SMPC (3.19), with and without the SMMRC (3.51)",
                    "3.1", PositionScenario(), run_fig3_1))
register(Experiment("fig3.2", "PEA force control (3.32) against the load cell, step reference", "3.2-3.3",
                    ForceScenario(), run_fig3_2))
register(Experiment("fig3.4", "PEA force control (3.32) against the load cell, sinusoidal reference", "3.4",
                    FIG3_4_DEFAULT, run_fig3_4))
register(Experiment("fig3.10", "PEA SMMRC open-loop position control, 1 um step", "3.10-3.13",
                    _open_loop_scenario(1e-6),
                    lambda sc, out: run_open_loop(sc, out, ("3.10", "3.11", "3.12", "3.13"))))
register(Experiment("fig3.14", "PEA SMMRC open-loop position control, 5 nm step", "3.14",
                    _open_loop_scenario(5e-9), lambda sc, out: run_open_loop(sc, out, ("3.14",))))
register(Experiment("fig3.15", "PEA SMMRC open-loop position control, 1 nm step", "3.15",
                    _open_loop_scenario(1e-9), lambda sc, out: run_open_loop(sc, out, ("3.15",))))
register(Experiment("fig3.16", "PEA SMMRC open-loop position control, 0.5 nm step", "3.16",
                    _open_loop_scenario(0.5e-9), lambda sc, out: run_open_loop(sc, out, ("3.16",))))
