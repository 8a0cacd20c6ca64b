"""Plant discretisation against an independent integration of the continuous model (scipy.solve_ivp)."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from common.params import ConfigError
from common.plants import (PEA, RE40, ContactPlant, DCMotorParams, PEAParams, PEAPlant, PlantState, WallSpec,
                           dc_motor, dc_motor_mechanics, pea_mechanics)

DT = 1e-4


def reference_step(mech, hand_k, hand_b, walls, x, v, u, f, xh, vh, xw, vw, dt=DT):
    """Integrate the continuous model over one step with inputs held (anchors moving at held velocity)."""
    u = min(max(u, mech.u_min), mech.u_max)

    def rhs(t, y):
        pos, vel = y
        force = mech.input_gain * u + f - mech.damping * vel - mech.stiffness * pos
        force += hand_k * (xh + vh * t - pos) + hand_b * (vh - vel)
        for w, xwi, vwi in zip(walls, xw, vw):
            wp = xwi + vwi * t
            if w.side * (pos - wp) > 0:
                force -= w.stiffness * (pos - wp) + w.damping * (vel - vwi)
        return [vel, force / mech.mass]

    def make_event(w, xwi, vwi):
        ev = lambda t, y: y[0] - (xwi + vwi * t)
        return ev

    events = [make_event(w, a, b) for w, a, b in zip(walls, xw, vw)]
    t0, y0 = 0.0, [x, v]
    while True:
        sol = solve_ivp(rhs, (t0, dt), y0, method="DOP853", rtol=1e-13, atol=1e-30, events=events or None)
        hit = [te for te in (sol.t_events or []) if len(te)]
        if sol.status == 1 and hit and sol.t[-1] < dt * (1 - 1e-12):
            # restart exactly at the event so the integrator sees the switch cleanly
            t0, y0 = sol.t[-1], list(sol.y[:, -1])
            # nudge past the event
            t_next = min(t0 + dt * 1e-9, dt)
            s2 = solve_ivp(rhs, (t0, t_next), y0, method="DOP853", rtol=1e-13, atol=1e-30)
            t0, y0 = s2.t[-1], list(s2.y[:, -1])
            if t0 >= dt:
                return y0
            continue
        return list(sol.y[:, -1])


def rel_err(a, b, scale):
    return abs(a - b) / scale


@pytest.mark.parametrize("case", ["free", "hand", "contact", "moving_wall"])
def test_dc_motor_step_matches_solve_ivp(case):
    mech = dc_motor_mechanics(RE40)
    walls = ()
    hk = hb = 0.0
    xw, vw = (0.0, 0.0), (0.0, 0.0)
    x0, v0, u = 0.3, 2.0, 1.5
    if case == "hand":
        hk, hb = 0.5, 0.01
    if case == "contact":
        walls = (WallSpec(side=1, stiffness=2.0, damping=0.002),)
        xw = (0.29, 0.0)
    if case == "moving_wall":
        walls = (WallSpec(side=1, stiffness=2.0, damping=0.002), WallSpec(side=-1, stiffness=5.0, damping=0.0))
        xw, vw = (0.29, -0.5), (-1.0, 0.0)
    plant = ContactPlant(mech, DT, hk, hb, walls)
    st = PlantState(x0, v0)
    xh, vh = 0.1, 0.3
    for k in range(20):
        ref = reference_step(mech, hk, hb, walls, st.x, st.v, u, 0.001, xh, vh, xw, vw)
        plant.step(st, u, 0.001, xh, vh, xw[0], vw[0], xw[1], vw[1])
        assert rel_err(st.x, ref[0], max(abs(ref[0]), 1e-3)) < 1e-8
        assert rel_err(st.v, ref[1], max(abs(ref[1]), 1e-2)) < 1e-8
        xh += vh * DT
        xw = (xw[0] + vw[0] * DT, xw[1] + vw[1] * DT)


def test_contact_switch_mid_step_matches_solve_ivp():
    """A step that enters the wall partway: the split step matches the event-located reference."""
    mech = dc_motor_mechanics(RE40)
    walls = (WallSpec(side=1, stiffness=2.0, damping=0.001),)
    plant = ContactPlant(mech, DT, walls=walls)
    st = PlantState(0.99995, 1.0)  # reaches the wall at 1.0 half-way through the first step
    crossed = 0
    for k in range(40):
        ref = reference_step(mech, 0.0, 0.0, walls, st.x, st.v, 0.0, 0.0, 0.0, 0.0, (1.0,), (0.0,))
        before = st.contact
        plant.step(st, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0)
        crossed += before != st.contact
        assert abs(st.x - ref[0]) / 1.0 < 1e-8
        assert abs(st.v - ref[1]) / 1.0 < 1e-8
    assert crossed >= 1


def test_pea_step_matches_solve_ivp_free_and_contact():
    p = PEAParams(hysteresis=False)
    mech = pea_mechanics(p)
    for walls, xw in (((), (0.0, 0.0)), ((WallSpec(side=1, stiffness=2e6, damping=50.0),), (5e-6, 0.0))):
        plant = PEAPlant(p, DT, walls=walls)
        st = PlantState(0.0, 0.0)
        for k, u in enumerate([20.0] * 5 + [35.0] * 5):
            ref = reference_step(mech, 0.0, 0.0, walls, st.x, st.v, u, 0.0, 0.0, 0.0, xw, (0.0, 0.0))
            plant.step(st, u, 0.0, 0.0, 0.0, xw[0], 0.0)
            assert abs(st.x - ref[0]) / 1e-5 < 1e-8
            assert abs(st.v - ref[1]) / 1e-2 < 1e-8


def test_bounce_without_energy_gain():
    """An undamped wall returns the device at its approach speed (energy conserved, never gained)."""
    p = DCMotorParams(viscous_nms_per_rad=0.0)
    walls = (WallSpec(side=1, stiffness=2.0, damping=0.0),)
    plant = dc_motor(p, DT, walls=walls)
    st = PlantState(0.999937, 1.0)
    for _ in range(4000):
        plant.step(st, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0)
        if st.x < 0.99 and st.v < 0:
            break
    assert st.v < 0
    assert abs(abs(st.v) - 1.0) < 1e-9
    # with damping the rebound is slower, never faster
    walls = (WallSpec(side=1, stiffness=2.0, damping=0.001),)
    plant = dc_motor(p, DT, walls=walls)
    st = PlantState(0.999937, 1.0)
    for _ in range(4000):
        plant.step(st, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0)
        if st.x < 0.99 and st.v < 0:
            break
    assert -1.0 < st.v < 0


def test_current_limit_applied_and_reported():
    plant = dc_motor(DCMotorParams(current_limit_a=2.0), DT)
    st = PlantState()
    assert plant.step(st, 50.0) == 2.0
    assert plant.step(st, -50.0) == -2.0


def test_coulomb_friction_holds_below_breakaway():
    p = DCMotorParams(coulomb_friction_nm=0.01)
    plant = dc_motor(p, DT)
    st = PlantState()
    for _ in range(1000):
        plant.step(st, 0.005 / p.torque_constant_nm_per_a)  # 5 mN·m < 10 mN·m friction
    assert st.x == 0.0 and st.v == 0.0
    for _ in range(1000):
        plant.step(st, 0.02 / p.torque_constant_nm_per_a)
    # net 10 mN·m accelerates: v ~ a t with a = 0.01/J
    assert st.v == pytest.approx(0.01 / p.inertia_kgm2 * 0.1, rel=0.05)


def test_pea_hysteresis_ratio_in_thesis_range():
    """1 Hz 0-150 V sine: loop width / output range between 15 % and 20 % (A.2, 'about 15-20 %')."""
    plant = PEAPlant(PEA, DT)
    st = PlantState()
    t = np.arange(0, 3, DT)
    u = 75 - 75 * np.cos(2 * np.pi * t)
    x = np.empty_like(t)
    for k, uk in enumerate(u):
        plant.step(st, float(uk))
        x[k] = st.x
    m = t >= 2
    uu, xx = u[m], x[m]
    rising = np.gradient(uu) > 0
    grid = np.linspace(10, 140, 300)
    o, o2 = np.argsort(uu[rising]), np.argsort(uu[~rising])
    width = np.interp(grid, uu[~rising][o2], xx[~rising][o2]) - np.interp(grid, uu[rising][o], xx[rising][o])
    ratio = width.max() / (xx.max() - xx.min())
    assert 0.15 <= ratio <= 0.20
    # and switching hysteresis off removes the loop
    plant = PEAPlant(PEAParams(hysteresis=False), DT)
    st = PlantState()
    xs = []
    for uk in u:
        plant.step(st, float(uk))
        xs.append(st.x)
    xs = np.array(xs)[m]
    w2 = np.interp(grid, uu[~rising][o2], xs[~rising][o2]) - np.interp(grid, uu[rising][o], xs[rising][o])
    assert w2.max() / (xs.max() - xs.min()) < 0.02


def test_pea_static_gain_and_voltage_range():
    plant = PEAPlant(PEAParams(hysteresis=False), DT)
    st = PlantState()
    for _ in range(200):
        applied = plant.step(st, 100.0)
    assert st.x == pytest.approx(3.9 * 100 / 8e6, rel=1e-9)
    assert plant.step(st, 400.0) == 150.0
    assert plant.step(st, -400.0) == -20.0


def test_no_subnormals_in_decay():
    plant = PEAPlant(PEAParams(hysteresis=False), DT)
    st = PlantState(1e-6, 0.0)
    for _ in range(20000):
        plant.step(st, 0.0)
    assert st.x == 0.0 or abs(st.x) > 1e-300
    assert st.v == 0.0 or abs(st.v) > 1e-300


@pytest.mark.parametrize("bad", [dict(inertia_kgm2=-1.0), dict(inertia_kgm2=float("nan")),
                                 dict(current_limit_a=0.0), dict(torque_constant_nm_per_a="x")])
def test_bad_motor_params_named(bad):
    with pytest.raises(ConfigError) as e:
        DCMotorParams(**bad)
    assert list(bad)[0] in str(e.value)


def test_bad_pea_params_named():
    with pytest.raises(ConfigError, match="mass_kg"):
        PEAParams(mass_kg=-1.0)
    with pytest.raises(ConfigError, match="voltage_min_v"):
        PEAParams(voltage_min_v=200.0)
