"""CPython cost of one 10 kHz loop iteration for each plant + sensor + controller pipeline.

One "step" is a whole simulated loop iteration exactly as a lockstep run does it: read the sensor(s) from the
plant state, run the observer / controllers, step the plant with the output (so the plant's cost is included;
on hardware only the sensor read + controller part would run).

How it is measured: each case is built once, warmed up (``warmup`` steps), then run in batches of ``batch``
consecutive steps; ``time.perf_counter_ns`` is read around each batch and the batch's time divided by
``batch`` is one sample. The cases take turns in 5 rounds (so load elsewhere on the machine hits them alike);
``best_round_median_us`` is the smallest per-round median, the least disturbed estimate, and the floor
verdict uses it (the overall median's verdict is kept too). ``median_us`` and ``p99_us`` are over all samples (so p99 is the 99th percentile of
``batch``-step means, not of single steps; with batch = 100 the timer's own ~50-100 ns read costs < 1 ns per
step). The garbage collector stays on (the steps allocate only floats, which it does not track). References
are precomputed lists indexed per step, as the experiment loops do.

A second pass times ``steps/2`` single steps one by one to expose the tail the batch means hide (p99.9, max, and
how many single steps exceed the 100 us control period): a contact switch makes the plant split its step and
call scipy's ``expm`` several times.

Floors (the budget the 10 kHz process must meet, in us per step): SMHC pipeline 5, PEA + SMMRC + SMPC 10.
"""

from __future__ import annotations

import cProfile
import io
import math
import pstats
import time
from dataclasses import dataclass
from typing import Callable

from common.observers import ForceObserver, ObserverParams, ObserverState
from common.plants import PEA, RE40, PEAPlant, PlantState, WallSpec, dc_motor, pea_mechanics
from common.sensors import LOAD_CELL, STRAIN_GAUGE, Encoder, EncoderParams, NoisySensor
from common.smc import (SMFC, SMHC, SMMRC, SMPC, SMFCParams, SMFCState, SMHCParams, SMMRCParams, SMPCParams,
                        SMPCState, SlopeParams)

DT = 1e-4
PERIOD = 20000  # length of the precomputed reference tables (2 s), indexed modulo

# PEA gains: the tuned presets the experiments use (the cost does not depend on the values).
from experiments.pea_presets import PEA_SMFC, PEA_SMMRC, PEA_SMPC  # noqa: E402

PEA_WALL_K = 2.0e6


@dataclass
class Case:
    name: str
    description: str
    floor_us: float | None
    build: Callable[[], Callable[[int], None]]   # returns step(k)


def _table(f: Callable[[float], float]) -> list[float]:
    return [f(k * DT) for k in range(PERIOD)]


# ----------------------------------------------------------------------------------------------------------
# RE-40 cases
# ----------------------------------------------------------------------------------------------------------


def build_re40_smpc():
    plant = dc_motor(RE40, DT)
    mech = plant.mech
    enc = Encoder(EncoderParams())
    ctl = SMPC(SMPCParams(), mech.mass, mech.input_gain, DT, mech.u_min, mech.u_max)
    ps, cs = PlantState(), SMPCState()
    ref = _table(lambda t: 0.5 * math.sin(2 * math.pi * 1.0 * t))
    read, cstep, pstep = enc.read, ctl.step, plant.step

    def step(k: int) -> None:
        q = read(ps.x)
        u = cstep(cs, ref[k % PERIOD] - q)
        pstep(ps, u)
    return step


def _re40_wall_plant(x_wall: float):
    wall = WallSpec(side=1, stiffness=2.0, damping=0.002)
    return dc_motor(RE40, DT, walls=(wall,)), x_wall


def build_re40_obs_smfc():
    plant, xw = _re40_wall_plant(0.0)
    mech = plant.mech
    enc = Encoder(EncoderParams())
    obs = ForceObserver(ObserverParams(), RE40.inertia_kgm2, RE40.viscous_nms_per_rad,
                        RE40.torque_constant_nm_per_a, DT)
    ctl = SMFC(SMFCParams(), mech.mass, mech.input_gain, DT, mech.u_min, mech.u_max)
    ps, os_, cs = PlantState(0.02, 0.0), ObserverState(), SMFCState()
    fref = _table(lambda t: 0.05 + 0.02 * math.sin(2 * math.pi * 2.0 * t))
    read, ostep, cstep, pstep = enc.read, obs.step, ctl.step, plant.step
    box = [0.0]   # the current applied over the last step

    def step(k: int) -> None:
        q = read(ps.x)
        f_hat = ostep(os_, q, box[0])
        u = cstep(cs, fref[k % PERIOD], f_hat)
        box[0] = pstep(ps, u, 0.0, 0.0, 0.0, xw)
    return step


def build_re40_obs_smhc():
    plant, xw = _re40_wall_plant(0.3)
    mech = plant.mech
    enc = Encoder(EncoderParams())
    obs = ForceObserver(ObserverParams(), RE40.inertia_kgm2, RE40.viscous_nms_per_rad,
                        RE40.torque_constant_nm_per_a, DT)
    ctl = SMHC(SMHCParams(), mech.mass, mech.input_gain, DT, mech.u_min, mech.u_max)
    ps, os_, hs = PlantState(), ObserverState(), ctl.new_state()
    # in and out of contact with the wall at 0.3 rad once a second
    ref = _table(lambda t: 0.3 - 0.2 * math.cos(2 * math.pi * 0.5 * t))
    read, ostep, hstep, pstep = enc.read, obs.step, ctl.step, plant.step
    box = [0.0]

    def step(k: int) -> None:
        q = read(ps.x)
        f_hat = ostep(os_, q, box[0])
        u = hstep(hs, ref[k % PERIOD] - q, f_hat, 0.1, -0.1)
        box[0] = pstep(ps, u, 0.0, 0.0, 0.0, xw)
    return step


# ----------------------------------------------------------------------------------------------------------
# PEA cases
# ----------------------------------------------------------------------------------------------------------


def build_pea_sg_smmrc_smpc():
    plant = PEAPlant(PEA, DT)
    mech = plant.mech
    nominal = pea_mechanics(PEA.replace(hysteresis=False))
    sg = NoisySensor(STRAIN_GAUGE)
    mrc = SMMRC(PEA_SMMRC, nominal, DT)
    ctl = SMPC(PEA_SMPC, nominal.mass, nominal.input_gain, DT, mech.u_min, mech.u_max)
    ps, ms, cs = PlantState(), mrc.new_state(), SMPCState()
    ref = _table(lambda t: 10e-6 - 10e-6 * math.cos(2 * math.pi * 0.5 * t))
    read, mstep, cstep, pstep = sg.read, mrc.step, ctl.step, plant.step
    box = [0.0]   # u_in over the last step (after the amplifier's clamp)

    def step(k: int) -> None:
        x = read(ps.x)
        u_mr = mstep(ms, box[0], x)
        u_in = cstep(cs, ref[k % PERIOD] - x, box[0])
        box[0] = pstep(ps, u_in + u_mr) - u_mr
    return step


def build_pea_lc_smfc():
    wall = WallSpec(side=1, stiffness=PEA_WALL_K, damping=0.0)
    plant = PEAPlant(PEA, DT, walls=(wall,))
    mech = plant.mech
    xw = 5e-6
    lc = NoisySensor(LOAD_CELL)
    ctl = SMFC(PEA_SMFC, mech.mass, mech.input_gain, DT, mech.u_min, mech.u_max)
    ps, cs = PlantState(), SMFCState()
    fref = _table(lambda t: 20.0 + 10.0 * math.sin(2 * math.pi * 1.0 * t))
    read, cstep, pstep, force = lc.read, ctl.step, plant.step, plant.contact_force
    box = [0.0]

    def step(k: int) -> None:
        f = read(force(ps, xw))
        u = cstep(cs, fref[k % PERIOD], f, box[0])
        box[0] = pstep(ps, u, 0.0, 0.0, 0.0, xw)
    return step


CASES: dict[str, Case] = {c.name: c for c in [
    Case("re40_enc_smpc", "RE-40 + encoder + SMPC (3.19)", None, build_re40_smpc),
    Case("re40_enc_obs_smfc", "RE-40 + encoder + ForceObserver + SMFC (3.32)", None, build_re40_obs_smfc),
    Case("re40_enc_obs_smhc", "RE-40 + encoder + ForceObserver + SMHC (4.12, 4.3)", 5.0, build_re40_obs_smhc),
    Case("pea_sg_smmrc_smpc", "PEA + strain gauge + SMMRC (3.51) + SMPC", 10.0, build_pea_sg_smmrc_smpc),
    Case("pea_lc_smfc", "PEA + load cell + SMFC", None, build_pea_lc_smfc),
]}


# ----------------------------------------------------------------------------------------------------------
# measurement
# ----------------------------------------------------------------------------------------------------------


def _quantile(sorted_vals: list[float], q: float) -> float:
    i = min(len(sorted_vals) - 1, max(0, int(math.ceil(q * len(sorted_vals))) - 1))
    return sorted_vals[i]


ROUNDS = 5


def measure_all(cases: list[Case], steps: int = 200_000, batch: int = 100, warmup: int = 20_000,
                rounds: int = ROUNDS) -> list[dict]:
    """Time every case; the cases take turns in ``rounds`` rounds so that a burst of load elsewhere on the
    machine affects all of them alike, and each round's median is kept (``best_round_median_us`` is the least
    disturbed estimate of the code's own cost, as ``timeit`` recommends taking the minimum of repeats)."""
    clock = time.perf_counter_ns
    steppers = []
    for case in cases:
        step = case.build()
        for k in range(warmup):
            step(k)
        steppers.append(step)
    nb = max(1, steps // batch)
    per_round = [max(1, nb // rounds)] * rounds
    per_round[-1] += nb - sum(per_round)
    samples: list[list[float]] = [[] for _ in cases]
    round_medians: list[list[float]] = [[] for _ in cases]
    ks = [warmup] * len(cases)
    for r in range(rounds):
        for i, step in enumerate(steppers):
            k = ks[i]
            got = []
            for _ in range(per_round[r]):
                t0 = clock()
                for j in range(k, k + batch):
                    step(j)
                t1 = clock()
                k += batch
                got.append((t1 - t0) / batch / 1000.0)
            ks[i] = k
            samples[i] += got
            got.sort()
            round_medians[i].append(_quantile(got, 0.5))
    rows = []
    for i, (case, step) in enumerate(zip(cases, steppers)):
        sm = sorted(samples[i])
        med, p99 = _quantile(sm, 0.5), _quantile(sm, 0.99)
        best = min(round_medians[i])
        # single steps, timed one by one (each sample includes one timer read, ~0.05-0.1 us): the tail that the
        # batch means hide, e.g. a contact switch (split step with several matrix exponentials)
        single = []
        k = ks[i]
        for j in range(k, k + max(1, steps // 2)):
            t0 = clock()
            step(j)
            single.append((clock() - t0) / 1000.0)
        single.sort()
        floor = case.floor_us
        rows.append({
            "name": case.name, "description": case.description, "steps": len(sm) * batch, "batch": batch,
            "rounds": rounds, "median_us": round(med, 4), "p99_us": round(p99, 4),
            "best_round_median_us": round(best, 4), "round_medians_us": [round(v, 4) for v in round_medians[i]],
            "min_us": round(sm[0], 4), "max_us": round(sm[-1], 4),
            "single_steps": len(single), "single_median_us": round(_quantile(single, 0.5), 4),
            "single_p999_us": round(_quantile(single, 0.999), 4), "single_max_us": round(single[-1], 4),
            "single_over_100us": sum(1 for v in single if v > 100.0),
            "floor_us": floor,
            "meets_floor": None if floor is None else bool(best <= floor),
            "meets_floor_overall_median": None if floor is None else bool(med <= floor)})
    return rows


def profile(case: Case, steps: int = 50_000, top: int = 25) -> str:
    """cProfile of ``steps`` steps of a case (cumulative and own time), as text."""
    step = case.build()
    for k in range(2000):
        step(k)
    pr = cProfile.Profile()
    pr.enable()
    for k in range(steps):
        step(k)
    pr.disable()
    out = io.StringIO()
    st = pstats.Stats(pr, stream=out)
    st.sort_stats("tottime").print_stats(top)
    return out.getvalue()


def names() -> list[str]:
    return list(CASES)


def run(selected: list[str] | None = None, steps: int = 200_000, batch: int = 100, do_profile: bool = False,
        echo: Callable[[str], None] = print) -> list[dict]:
    cases = [CASES[name] for name in (selected or names())]
    rows = measure_all(cases, steps=steps, batch=batch)
    for case, row in zip(cases, rows):
        if do_profile or row["meets_floor"] is False or row["meets_floor_overall_median"] is False:
            text = profile(case)
            row["profile_top"] = text
            echo(f"--- cProfile of {case.name} (floor {case.floor_us} us, median {row['median_us']} us, "
                 f"best round {row['best_round_median_us']} us) ---")
            echo(text)
    return rows


def format_table(rows: list[dict]) -> str:
    head = (f"{'case':<20} {'median us':>10} {'best rnd':>9} {'p99 us':>9} {'1-step p99.9':>12} "
            f"{'1-step max':>11} {'>100us':>6} {'floor us':>9}  {'ok':<4} description")
    lines = [head, "-" * len(head)]
    for r in rows:
        floor = "" if r["floor_us"] is None else f"{r['floor_us']:.1f}"
        ok = "" if r["meets_floor"] is None else (
            ("yes" if r["meets_floor_overall_median"] else "yes*") if r["meets_floor"] else "NO")
        lines.append(f"{r['name']:<20} {r['median_us']:>10.3f} {r['best_round_median_us']:>9.3f} "
                     f"{r['p99_us']:>9.3f} {r['single_p999_us']:>12.2f} "
                     f"{r['single_max_us']:>11.1f} {r['single_over_100us']:>6d} {floor:>9}  {ok:<4} "
                     f"{r['description']}")
    if any(r["meets_floor"] and not r["meets_floor_overall_median"] for r in rows):
        lines.append("yes*: the best round's median meets the floor, the overall median does not (machine load)")
    return "\n".join(lines)


METHOD = ("time.perf_counter_ns around batches of consecutive steps (sensor read + observer/controllers + "
          "plant step); per-step sample = batch time / batch size; cases interleaved in 5 rounds; median and "
          "p99 over all batch samples, floor verdict on the best round's median; "
          "then steps/2 more steps timed one by one for the tail (p99.9, max, count over the 100 us period); "
          "after a warm-up; gc on; single process, CPython")
