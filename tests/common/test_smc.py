"""The sliding-mode family (common.smc) against closed forms derived by hand, scipy, and simple physics.

Oracles:
* SMPC (3.19) on an ideal double integrator: the closed loop is linear; its characteristic polynomial is
  derived below by hand from the ZOH double integrator and the discrete law, and the poles measured from the
  simulated error sequence (Prony, data only) are compared with the manifold rates C (3.8-3.9) and D (3.12)
  and with their first-order discrete perturbation.
* SMFC (3.32) against a wall: the closed-loop one-step matrix is built from scipy's ZOH of the contact
  dynamics and the law as printed; its powers are the exact discrete closed form of sigma_f.
* slope (3.54): hand-computed values.
"""

import math

import numpy as np
import pytest
from scipy.signal import cont2discrete

from common.params import ConfigError
from common.plants import (PEA, RE40, ContactPlant, DCMotorParams, Mechanics, PEAPlant, PlantState, WallSpec,
                           dc_motor, dc_motor_mechanics, pea_mechanics)
from common.smc import (MODE_FORCE_NEG, MODE_FORCE_POS, MODE_POSITION, SMFC, SMHC, SMMRC, SMPC,
                        DisturbanceCompParams, SMDisturbanceCompensator, SMFCParams, SMFCState, SMHCParams,
                        SMMRCParams, SMPCParams, SMPCState, SMPEEParams, SlopeParams, slope)

DT = 1e-4
J = RE40.inertia_kgm2
KT = RE40.torque_constant_nm_per_a


def ideal_motor(u_lim: float = 10.0) -> Mechanics:
    """The RE-40's inertia and torque constant with no damping: an ideal double integrator."""
    return Mechanics(J, 0.0, 0.0, KT, -u_lim, u_lim)


# ----------------------------------------------------------------------------------------------------------
# SMPC on the manifold
# ----------------------------------------------------------------------------------------------------------


def smpc_char_poly(c: float, d: float, dt: float) -> np.ndarray:
    """Closed-loop characteristic polynomial of (3.19) (lam = 1, raw backward difference) on J q'' = K_t i.

    ZOH double integrator: (z-1)^2 X = dt^2/2 (z+1) A with A = (K_t/J) U.
    Law, with delta = (1 - z^-1)/dt:  (1 - z^-1) A = (delta + D) S,  S = (C + delta) E,  E = -X (regulation).
    => 2 z (z-1)^3 + (z+1) (z(1 + D dt) - 1) (z(1 + C dt) - 1) = 0.
    """
    p1 = np.polymul([2.0, 0.0], np.polymul([1.0, -1.0], np.polymul([1.0, -1.0], [1.0, -1.0])))
    p2 = np.polymul([1.0, 1.0], np.polymul([1.0 + d * dt, -1.0], [1.0 + c * dt, -1.0]))
    return np.polyadd(p1, p2)


def run_smpc_regulation(c: float, d: float, e0: float, n: int):
    mech = ideal_motor()
    plant = ContactPlant(mech, DT)
    ctl = SMPC(SMPCParams(c_per_s=c, slope=SlopeParams(d0_per_s=d), lam=1.0, deriv_cutoff_rad_s=0.0),
               J, KT, DT, mech.u_min, mech.u_max)
    st, ps = SMPCState(), PlantState()
    es, sig, us = np.empty(n), np.empty(n), np.empty(n)
    for k in range(n):
        e = e0 - ps.x  # exact position feedback
        u = ctl.step(st, e)
        es[k], sig[k], us[k] = e, st.sigma, u
        plant.step(ps, u)
    return es, sig, us


def prony2(y: np.ndarray) -> np.ndarray:
    """Two modes y_{k+2} = p y_{k+1} + q y_k fitted by least squares: the roots of z^2 - p z - q."""
    a = np.column_stack([y[1:-1], y[:-2]])
    (p, q), *_ = np.linalg.lstsq(a, y[2:], rcond=None)
    return np.sort(np.roots([1.0, -p, -q]).real)


C_X, D_X = 60.0, 300.0


def test_smpc_error_obeys_the_hand_derived_closed_loop_recurrence():
    es, _, us = run_smpc_regulation(C_X, D_X, 0.01, 3000)
    assert np.max(np.abs(us)) < 10.0  # never saturated: the loop is linear
    cp = smpc_char_poly(C_X, D_X, DT)
    resid = np.convolve(es, cp, mode="valid")  # sum_j cp_j e_{k+4-j}
    # rounding only: terms are |cp_j| |e| <= 5 * 0.01; allow 1e-12 of that
    assert np.max(np.abs(resid)) < 1e-12 * np.sum(np.abs(cp)) * 0.01


def test_smpc_sigma_decays_at_d_then_error_at_c():
    """sigma_dot + D sigma = 0 (3.12) and, once sigma ~ 0, e_dot + C e = 0 (3.8-3.9), up to O(D dt).

    The poles are measured from the simulated sequences alone (Prony). The discrete law differs from the
    continuous manifold in two ways: the backward difference is an implicit-Euler derivative (pole 1/(1 + D dt),
    rate ~ D (1 - D dt/2)), and the plant answers u_k one step late, which moves the pole by D^3 dt^2/(C - D)
    (the 2 z (z-1)^3 term of the characteristic polynomial, first order). For D dt = 0.03 the total is ~2.3 %
    on D and ~0.5 % on C: the tolerances below (4 %, 1.5 %) are those bounds with margin; the first-order
    predictions themselves are checked to 0.2 %.
    """
    es, sig, _ = run_smpc_regulation(C_X, D_X, 0.01, 3000)
    # after ~40 steps the fast complex pair (|z| ~ 0.72) has died out: two real modes remain
    z_c, z_d = prony2(es[60:1500])[::-1]
    rate_c, rate_d = -math.log(z_c) / DT, -math.log(z_d) / DT
    assert rate_d == pytest.approx(D_X, rel=0.04)
    assert rate_c == pytest.approx(C_X, rel=0.015)
    zd_pred = 1.0 / (1.0 + D_X * DT) + D_X ** 3 * DT ** 2 / (C_X - D_X)
    zc_pred = 1.0 / (1.0 + C_X * DT) + C_X ** 3 * DT ** 2 / (D_X - C_X)
    assert rate_d == pytest.approx(-math.log(zd_pred) / DT, rel=2e-3)
    assert rate_c == pytest.approx(-math.log(zc_pred) / DT, rel=2e-3)
    # sigma itself: e^{-D t} from its value at 2 ms (fast modes gone) to 10 ms, within the same 4 % on the rate
    k0, k1 = 20, 100
    measured = -math.log(sig[k1] / sig[k0]) / ((k1 - k0) * DT)
    assert measured == pytest.approx(D_X, rel=0.04)
    # once on the manifold (|sigma| << C |e|), e decays at C
    # (the discrete C mode keeps a residual sigma/(C e) = (C - rate_c)/C ~ 5e-3, hence 1e-2)
    on = np.nonzero(np.abs(sig) < 1e-2 * C_X * np.abs(es))[0]
    assert on.size and on[0] < 1500
    k0 = int(on[0]) + 10
    k1 = k0 + 1000
    measured = -math.log(es[k1] / es[k0]) / ((k1 - k0) * DT)
    assert measured == pytest.approx(C_X, rel=0.015)


# ----------------------------------------------------------------------------------------------------------
# SMFC on the manifold
# ----------------------------------------------------------------------------------------------------------

K_E, B_E, D_F = 2.0, 0.002, 100.0


def smfc_closed_loop_matrix(k_e: float, b_e: float, d: float) -> np.ndarray:
    """One-step map of the deviations [x, v, u_{k-1}, sigma_{k-1}] of J x'' = K_t u - K_e x - b_e x'.

    Plant: scipy's ZOH. Law (3.32) as printed, gain J / (b_e K_t) (the exact [G_f A_ext B]^{-1}):
    sigma_k = -(K_e x_k + b_e v_k) (deviation), u_k = u_{k-1} + g ((sigma_k - sigma_{k-1})/dt + D sigma_k).
    """
    g = J / (b_e * KT)
    a = np.array([[0.0, 1.0], [-k_e / J, -b_e / J]])
    b = np.array([[0.0], [KT / J]])
    ad, bd, *_ = cont2discrete((a, b, np.eye(2), np.zeros((2, 1))), DT, method="zoh")
    cx = np.array([-k_e, -b_e])
    urow = np.zeros(4)
    urow[:2] = g * (1.0 / DT + d) * cx
    urow[2] = 1.0
    urow[3] = -g / DT
    phi = np.zeros((4, 4))
    phi[:2, :2] = ad
    phi[:2, :] += np.outer(bd[:, 0], urow)
    phi[2, :] = urow
    phi[3, :2] = cx
    return phi


def run_smfc(n: int, x0: float, f_ref: float):
    mech = ideal_motor()
    plant = ContactPlant(mech, DT, walls=(WallSpec(side=1, stiffness=K_E, damping=B_E),))
    ctl = SMFC(SMFCParams(d_per_s=D_F, damping_estimate=B_E, lam=1.0), J, KT, DT, mech.u_min, mech.u_max)
    u0 = K_E * x0 / KT  # at rest pressing the wall
    cs, ps = SMFCState(u0), PlantState(x0, 0.0)
    # a fresh PlantState says "no contact" whatever its position, and contact_force trusts that flag until the
    # first step: start it in contact explicitly
    ps.contact = (True, False)
    sig, us = np.empty(n), np.empty(n)
    for k in range(n):
        f = plant.contact_force(ps)
        us[k] = ctl.step(cs, f_ref, f)
        sig[k] = cs.sigma
        plant.step(ps, us[k])
        assert ps.contact[0]
    return sig, us


def test_smfc_sigma_matches_the_exact_discrete_closed_form():
    x0, f_ref = 0.01, 0.021
    sig, us = run_smfc(2000, x0, f_ref)
    assert np.max(np.abs(us)) < 10.0
    phi = smfc_closed_loop_matrix(K_E, B_E, D_F)
    x_eq = f_ref / K_E
    # the law starts with sigma_{-1} = sigma_0 and u_{-1} = u0: deviations from the equilibrium at f_ref
    s = np.array([x0 - x_eq, 0.0, K_E * (x0 - x_eq) / KT, -K_E * (x0 - x_eq)])
    pred = np.empty_like(sig)
    for k in range(sig.size):
        pred[k] = -(K_E * s[0] + B_E * s[1])
        s = phi @ s
    assert np.max(np.abs(sig - pred)) < 1e-9 * abs(sig[0])


def test_smfc_force_error_decays_at_d_f():
    """sigma_f_dot + D_f sigma_f = 0 (3.24) up to the discretisation: O(D dt + (b_e/J) dt) = 2.5 % here.

    The other slow mode, x -> F/K_e at K_e/b_e = 1000/s, lies in the manifold (F stays at F_ref along it)
    and is faster than D_f, so after 5 ms sigma_f is the single D_f mode. Tolerance 4 % on the rate.
    """
    sig, _ = run_smfc(2000, 0.01, 0.021)
    phi = smfc_closed_loop_matrix(K_E, B_E, D_F)
    ev = np.linalg.eigvals(phi)
    slow = ev[np.argmin(np.abs(ev - math.exp(-D_F * DT)))].real
    assert -math.log(slow) / DT == pytest.approx(D_F, rel=0.04)
    k0, k1 = 50, 1000
    measured = -math.log(sig[k1] / sig[k0]) / ((k1 - k0) * DT)
    assert measured == pytest.approx(D_F, rel=0.04)
    assert measured == pytest.approx(-math.log(slow) / DT, rel=1e-5)
    assert abs(sig[-1]) < 1e-6 * abs(sig[0])


# ----------------------------------------------------------------------------------------------------------
# anti-windup
# ----------------------------------------------------------------------------------------------------------


def test_smpc_stores_the_clipped_output_and_leaves_saturation_at_once():
    ctl = SMPC(SMPCParams(lam=1.0, deriv_cutoff_rad_s=0.0), J, KT, DT, -0.5, 0.5)
    st = SMPCState()
    for _ in range(200):  # a large constant error drives the output to its limit
        u = ctl.step(st, 1.0)
    assert u == 0.5 and st.u == 0.5
    # the error reverses: the very next output is below the limit (a wound-up integrator would stay there)
    u = ctl.step(st, -1.0)
    assert u < 0.5
    assert u == -0.5  # the reversal is large: it goes straight to the other limit


def test_smpc_u_applied_prev_overrides_the_stored_input():
    p = SMPCParams(c_per_s=50.0, slope=SlopeParams(d0_per_s=200.0), lam=0.1, deriv_cutoff_rad_s=0.0)
    a, b = SMPC(p, J, KT, DT, -10, 10), SMPC(p, J, KT, DT, -10, 10)
    sa, sb = SMPCState(), SMPCState()
    for e in (0.01, 0.012):
        a.step(sa, e)
        b.step(sb, e)
    stored = sb.u
    ua = a.step(sa, 0.013, u_applied_prev=0.3)
    ub = b.step(sb, 0.013)
    gain = 0.1 * J / KT
    sigma_prev = 50.0 * 0.012 + (0.012 - 0.01) / DT
    sigma = 50.0 * 0.013 + (0.013 - 0.012) / DT
    incr = gain * ((sigma - sigma_prev) / DT + 200.0 * sigma)
    assert ua == pytest.approx(0.3 + incr, rel=1e-12)
    assert ub == pytest.approx(stored + incr, rel=1e-12)   # without the override: the stored value
    assert stored != 0.3
    assert sa.u == ua


def test_smfc_anti_windup_and_override():
    ctl = SMFC(SMFCParams(d_per_s=300.0, damping_estimate=0.01), J, KT, DT, -1.0, 1.0)
    st = SMFCState()
    for _ in range(100):
        u = ctl.step(st, 1.0, 0.0)
    assert u == 1.0 and st.u == 1.0
    assert ctl.step(st, 0.0, 1.0) < 1.0
    # override: the increment is added to the applied value, not to the stored one
    st2 = SMFCState()
    ctl.step(st2, 0.01, 0.0)
    u = ctl.step(st2, 0.01, 0.0, u_applied_prev=-0.2)
    g = J / (0.01 * KT)
    assert u == pytest.approx(-0.2 + g * (0.0 + 300.0 * 0.01), rel=1e-12)
    assert st2.u == u


# ----------------------------------------------------------------------------------------------------------
# slope (3.54)
# ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind,e,expected", [
    ("none", 0.0, 100.0), ("none", 5.0, 100.0),
    # first: D0 + D1 / (1 + D2 |e|) with D0 = 100, D1 = 50, D2 = 10
    ("first", 0.0, 150.0), ("first", 0.1, 125.0), ("first", 0.4, 110.0), ("first", -0.4, 110.0),
    # second: D0 - D1 / (1 + D2 |e|)
    ("second", 0.0, 50.0), ("second", 0.1, 75.0), ("second", 0.4, 90.0),
    # second_unbounded: D0 + D1 |e|
    ("second_unbounded", 0.0, 100.0), ("second_unbounded", 0.1, 105.0), ("second_unbounded", -2.0, 200.0),
])
def test_slope_formulas(kind, e, expected):
    p = SlopeParams(kind=kind, d0_per_s=100.0, d1=50.0, d2=10.0)
    assert slope(p, abs(e)) == pytest.approx(expected, rel=1e-12)


def test_slope_second_rejects_d1_above_d0():
    with pytest.raises(ConfigError, match="d1"):
        SlopeParams(kind="second", d0_per_s=10.0, d1=20.0)
    SlopeParams(kind="first", d0_per_s=10.0, d1=20.0)  # fine for the other kinds
    SlopeParams(kind="second", d0_per_s=20.0, d1=20.0)  # D(0) = 0 is allowed


def test_smpc_uses_the_adaptive_slope():
    """With kind 'first' the first step's increment is lam J/K_t D(|e|) C e (sigma_dot = 0 at the start)."""
    sp = SlopeParams(kind="first", d0_per_s=100.0, d1=50.0, d2=10.0)
    ctl = SMPC(SMPCParams(c_per_s=40.0, slope=sp, lam=0.5, deriv_cutoff_rad_s=0.0), J, KT, DT, -10, 10)
    u = ctl.step(SMPCState(), 0.1)
    assert u == pytest.approx(0.5 * J / KT * 125.0 * 40.0 * 0.1, rel=1e-12)


# ----------------------------------------------------------------------------------------------------------
# SMHC (4.12 + 4.3)
# ----------------------------------------------------------------------------------------------------------


def hybrid_params(margin_gain: float = 0.0) -> SMHCParams:
    return SMHCParams(position=SMPCParams(c_per_s=60.0, slope=SlopeParams(d0_per_s=100.0), lam=0.05),
                      estimator=SMPEEParams(margin_gain=margin_gain))


@pytest.mark.parametrize("margin_gain,amp", [(0.0, 1.0), (0.2, 0.05)])
def test_smhc_in_free_space_equals_the_bare_smpc(margin_gain, amp):
    """No contact force: the estimators stay above/below the actual error and the output is the SMPC's.

    With the margin cap on (k_b > 0) this holds only while |e| < k_b F_lim (the cap limits free-space errors
    too: 0.2 * 1 N·m = 0.2 rad here), hence the smaller amplitude.
    """
    hp = hybrid_params(margin_gain)
    mech = dc_motor_mechanics(RE40)
    hyb = SMHC(hp, J, KT, DT, mech.u_min, mech.u_max)
    pc = SMPC(hp.position, J, KT, DT, mech.u_min, mech.u_max)
    ph, pp = dc_motor(RE40, DT), dc_motor(RE40, DT)
    sh, sp = PlantState(), PlantState()
    hs, ps = hyb.new_state(), SMPCState()
    peak = 0.0
    for k in range(3000):
        ref = amp * math.sin(2 * math.pi * 5 * k * DT)
        uh = hyb.step(hs, ref - sh.x, 0.0, 1.0, -1.0)
        up = pc.step(ps, ref - sp.x)
        assert uh == up
        assert hs.mode == MODE_POSITION
        ph.step(sh, uh)
        pp.step(sp, up)
        peak = max(peak, abs(sh.x))
    assert peak > 0.5 * amp  # it did move


def run_hybrid_into_wall(side: int, n: int = 4000):
    """RE-40 + SMHC, reference ramping through a wall at side * 0.05 rad; exact contact force as F_hat."""
    wall = WallSpec(side=side, stiffness=2.0, damping=0.002)
    plant = dc_motor(RE40, DT, walls=(wall,))
    mech = plant.mech
    hyb = SMHC(hybrid_params(0.0), J, KT, DT, mech.u_min, mech.u_max)
    st, ps = hyb.new_state(), PlantState()
    xw = side * 0.05
    log = {k: np.empty(n) for k in ("e_p", "e_sel", "f", "mode", "inc")}
    inv = 1.0 / (hybrid_params().estimator.d_per_s * hybrid_params().estimator.stiffness_estimate)
    for k in range(n):
        ref = side * min(0.5, 2.0 * k * DT)   # 2 rad/s toward the wall, then hold 0.45 rad beyond it
        f = plant.contact_force(ps, xw)
        e_p = ref - ps.x
        u = hyb.step(st, e_p, f, 0.1, -0.1)
        log["e_p"][k], log["e_sel"][k], log["f"][k], log["mode"][k] = e_p, st.e_sel, f, st.mode
        log["inc"][k] = inv * (st.dsig_pos + hyb.d * st.sig_pos) if side > 0 else \
            inv * (st.dsig_neg + hyb.d * st.sig_neg)
        plant.step(ps, u, 0.0, 0.0, 0.0, xw)
    return log


def test_smhc_switches_to_force_mode_and_clips_the_error():
    log = run_hybrid_into_wall(+1)
    force = np.nonzero(log["mode"] == MODE_FORCE_POS)[0]
    assert force.size > 0
    k = int(force[-1])
    assert log["e_sel"][k] < log["e_p"][k]              # clipped
    assert log["e_p"][-1] > 0.3                          # the reference is well beyond the wall
    assert log["e_sel"][-1] < 0.01 * log["e_p"][-1]     # the position loop sees a small error
    # the force settles at the limit, not at K_e * 0.45 rad = 0.9 N·m
    assert log["f"][-1] == pytest.approx(0.1, rel=0.05)
    assert not np.any(log["mode"] == MODE_FORCE_NEG)


@pytest.mark.parametrize("sign", [+1, -1])
def test_smhc_single_step_above_the_limit_selects_the_estimate(sign):
    """One step with |F_hat| above the limit: e_sel = e_p + [D_f K_hat]^{-1} D_f (F_lim - F_hat) (4.12, '+')."""
    hp = hybrid_params(0.0)
    hyb = SMHC(hp, J, KT, DT, -10.0, 10.0)
    st = hyb.new_state()
    e_p, f_hat = sign * 0.05, sign * 0.3
    hyb.step(st, e_p, f_hat, 0.1, -0.1)
    lim = 0.1 if sign > 0 else -0.1
    expected = e_p + (lim - f_hat) / hp.estimator.stiffness_estimate
    assert st.mode == (MODE_FORCE_POS if sign > 0 else MODE_FORCE_NEG)
    assert st.e_sel == pytest.approx(expected, rel=1e-12)
    assert abs(st.e_sel) < abs(e_p)
    # the same error with the force below the limit is passed through untouched
    st2 = hyb.new_state()
    hyb.step(st2, e_p, sign * 0.05, 0.1, -0.1)
    assert st2.mode == MODE_POSITION and st2.e_sel == e_p


def test_smhc_selected_error_is_bumpless_across_the_switch():
    log = run_hybrid_into_wall(+1)
    m = log["mode"]
    switches = np.nonzero(np.diff(m) != 0)[0] + 1
    assert switches.size >= 1
    de = np.abs(np.diff(log["e_sel"]))
    dep = np.abs(np.diff(log["e_p"]))
    for k in switches:
        # the jump at the switch is at most the actual error's own step plus this step's estimator increment
        assert de[k - 1] <= dep[k - 1] + abs(log["inc"][k]) + 1e-15
        # and it is small against the error itself (no bump of the size of an integrated estimator)
        assert de[k - 1] < 0.01 * max(abs(log["e_p"][k]), 1e-6) + 2 * dep[k - 1]


def test_smhc_negative_side_is_the_mirror_image():
    pos, neg = run_hybrid_into_wall(+1, 2000), run_hybrid_into_wall(-1, 2000)
    np.testing.assert_allclose(neg["e_sel"], -pos["e_sel"], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(neg["f"], -pos["f"], rtol=1e-9, atol=1e-15)
    mirrored = np.where(pos["mode"] == MODE_FORCE_POS, MODE_FORCE_NEG, pos["mode"])
    assert np.array_equal(neg["mode"], mirrored)
    assert np.any(neg["mode"] == MODE_FORCE_NEG)


# ----------------------------------------------------------------------------------------------------------
# disturbance compensation (2.33) and model reference (3.51)
# ----------------------------------------------------------------------------------------------------------


def test_disturbance_compensator_makes_a_frictional_motor_follow_the_nominal_model():
    n = 10000
    prof = [1.5 * math.sin(2 * math.pi * 2.0 * k * DT) for k in range(n)]   # A, open loop
    fric = DCMotorParams(coulomb_friction_nm=0.005)
    nominal = dc_motor(RE40, DT)
    nominal_mech = dc_motor_mechanics(RE40)

    def run(compensate: bool) -> np.ndarray:
        real = dc_motor(fric, DT)
        comp = SMDisturbanceCompensator(DisturbanceCompParams(), nominal_mech, DT)
        cs = comp.new_state()
        sr, sn = PlantState(), PlantState()
        dev = np.empty(n)
        u_prev = 0.0
        for k in range(n):
            dev[k] = sr.x - sn.x
            u_dis = comp.step(cs, u_prev, sr.x) if compensate else 0.0
            real.step(sr, prof[k] - u_dis)
            nominal.step(sn, prof[k])
            u_prev = prof[k]
        return dev

    rms_off = float(np.sqrt(np.mean(run(False) ** 2)))
    rms_on = float(np.sqrt(np.mean(run(True) ** 2)))
    assert rms_off > 1e-2   # friction matters: the uncompensated motor is far off (rad)
    assert rms_on * 5 <= rms_off, (rms_on, rms_off)


# The SMMRCParams defaults (C 3e4, D 3e3) give |u_mr| ~ 0.02 V on the PEA: far too weak (the law inverts
# B = [0; T_em/m] of a stiffness-dominated plant). These are the tuned values of experiments/pea_presets.py.
PEA_MRC = SMMRCParams(c_per_s=3.0e9, d_per_s=1.0e5, lam=1.0, deriv_cutoff_rad_s=3000.0, limit_v=60.0)


def test_smmrc_removes_the_hysteresis_from_the_pea():
    n = 5000
    prof = [70.0 + 50.0 * math.sin(2 * math.pi * 10.0 * k * DT) for k in range(n)]   # V, 20..120
    desired = pea_mechanics(PEA)
    model = ContactPlant(desired, DT)

    def run(mrc: bool) -> np.ndarray:
        plant = PEAPlant(PEA, DT)
        ctl = SMMRC(PEA_MRC, desired, DT)
        cs = ctl.new_state()
        sp, sm = PlantState(), PlantState()
        err = np.empty(n)
        u_prev = 0.0
        for k in range(n):
            err[k] = sp.x - sm.x
            u_mr = ctl.step(cs, u_prev, sp.x) if mrc else 0.0
            applied = plant.step(sp, prof[k] + u_mr)
            model.step(sm, prof[k])
            u_prev = applied - u_mr   # u_in after the amplifier's clamp (never active here)
        return err[n // 5:]   # past the first transient

    off, on = run(False), run(True)
    rms_off, rms_on = float(np.sqrt(np.mean(off ** 2))), float(np.sqrt(np.mean(on ** 2)))
    assert rms_off > 1e-6     # hysteresis error (m): ~10 % of the ~50 um stroke
    assert rms_on * 10 <= rms_off, (rms_on, rms_off)


# ----------------------------------------------------------------------------------------------------------
# parameter validation
# ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("cls,kwargs,field", [
    (SMPCParams, {"c_per_s": float("nan")}, "c_per_s"),
    (SMPCParams, {"lam": 0.0}, "lam"),
    (SMPCParams, {"lam": -1.0}, "lam"),
    (SMPCParams, {"deriv_cutoff_rad_s": -1.0}, "deriv_cutoff_rad_s"),
    (SlopeParams, {"kind": "third"}, "kind"),
    (SlopeParams, {"d0_per_s": float("inf")}, "d0_per_s"),
    (SlopeParams, {"d2": -0.1}, "d2"),
    (SMFCParams, {"damping_estimate": 0.0}, "damping_estimate"),
    (SMFCParams, {"d_per_s": float("nan")}, "d_per_s"),
    (DisturbanceCompParams, {"d_per_s": 0.0}, "d_per_s"),
    (DisturbanceCompParams, {"limit": -1.0}, "limit"),
    (SMMRCParams, {"c_per_s": -1.0}, "c_per_s"),
    (SMMRCParams, {"use_contact_force": 1}, "use_contact_force"),
    (SMPEEParams, {"stiffness_estimate": 0.0}, "stiffness_estimate"),
    (SMPEEParams, {"margin_gain": float("nan")}, "margin_gain"),
])
def test_parameter_validation_names_the_field(cls, kwargs, field):
    with pytest.raises(ConfigError, match=field):
        cls(**kwargs)


def test_controller_constructors_reject_bad_plants():
    with pytest.raises(ConfigError):
        SMPC(SMPCParams(), 0.0, KT, DT, -1, 1)
    with pytest.raises(ConfigError):
        SMFC(SMFCParams(), J, KT, DT, 1, -1)
    with pytest.raises(ConfigError):
        SMPC(SMPCParams(), J, KT, 0.0, -1, 1)


# ----------------------------------------------------------------------------------------------------------
# SMPC velocity-capped manifold (v_limit): off = (3.19) bit for bit; on = the device's speed is bounded
# ----------------------------------------------------------------------------------------------------------


def _random_errors(n: int = 4000, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(0.0, 2e-3, n)) + 0.05 * np.sin(np.arange(n) * 2e-3)


@pytest.mark.parametrize("v_limit", [math.inf, 1e12])
def test_smpc_velocity_cap_that_never_binds_is_bit_for_bit_the_plain_law(v_limit):
    """v_limit = inf (the default) or a cap that never binds: every output identical to the plain SMPC, with
    and without an applied-input override, whatever r_dot and v are passed."""
    p = SMPCParams(c_per_s=100.0, slope=SlopeParams(d0_per_s=150.0), lam=0.03, deriv_cutoff_rad_s=400.0)
    plain, capped = SMPC(p, J, KT, DT, -10.0, 10.0), SMPC(p, J, KT, DT, -10.0, 10.0, v_limit)
    s0, s1 = SMPCState(), SMPCState()
    for k, e in enumerate(_random_errors()):
        applied = None if k % 7 else 0.5 * s0.u
        u0 = plain.step(s0, float(e), applied)
        u1 = capped.step(s1, float(e), applied, r_dot=0.3 * math.sin(k * 1e-3), v=0.1 if k % 2 else None)
        assert u0 == u1 and s0.sigma == s1.sigma and s0.de == s1.de and s1.capped == 0


def test_smhc_velocity_cap_that_never_binds_is_bit_for_bit_the_plain_smhc():
    hp = hybrid_params(0.2)
    a, b = SMHC(hp, J, KT, DT, -10.0, 10.0), SMHC(hp, J, KT, DT, -10.0, 10.0, 1e12)
    sa, sb = a.new_state(), b.new_state()
    rng = np.random.default_rng(5)
    for k, e in enumerate(_random_errors(seed=4)):
        f = float(rng.uniform(-1.5, 1.5)) if k > 2000 else 0.0          # through both force limits too
        assert a.step(sa, float(e), f, 1.0, -1.0) == b.step(sb, float(e), f, 1.0, -1.0, None, 0.2, 0.0)
        assert sa.mode == sb.mode


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan])
def test_smpc_velocity_limit_is_validated(bad):
    with pytest.raises(ConfigError, match="v_limit"):
        SMPC(SMPCParams(), J, KT, DT, -1.0, 1.0, bad)


@pytest.mark.parametrize("sign", [+1, -1])
def test_smpc_velocity_cap_moves_the_ideal_plant_to_a_far_target_at_the_limit(sign):
    """Closed form of the capped manifold on an ideal double integrator (exact position and velocity):
    toward a far constant target, sigma = clamp(C e, +-v_lim) - x_dot -> 0 gives x_dot = v_lim until
    C |e| < v_lim, then e_dot = -C e (no overshoot); the speed never exceeds the limit by more than the
    reaching transient."""
    c, d, v_lim, target = 60.0, 300.0, 0.5, sign * 1.0
    mech = ideal_motor()
    plant = ContactPlant(mech, DT)
    ctl = SMPC(SMPCParams(c_per_s=c, slope=SlopeParams(d0_per_s=d), lam=1.0, deriv_cutoff_rad_s=0.0),
               J, KT, DT, mech.u_min, mech.u_max, v_lim)
    st, ps = SMPCState(), PlantState()
    n = 40000
    x, v = np.empty(n), np.empty(n)
    for k in range(n):
        ctl.step(st, target - ps.x, None, 0.0, ps.v)   # r_dot = 0: the target is constant
        plant.step(ps, st.u)
        x[k], v[k] = ps.x, ps.v
    cruise = (np.abs(target - x) > 1.5 * v_lim / c) & (np.arange(n) > 2000)
    assert cruise.sum() > 10000
    assert sign * v[cruise] == pytest.approx(v_lim, rel=1e-6)         # settles at the limit
    assert np.abs(v).max() <= v_lim * 1.01
    assert sign * (x - target).max() <= 1e-9 and x[-1] == pytest.approx(target, abs=1e-6)
    # and the same with the velocity taken from the error itself (v=None: x_dot = r_dot - e_dot)
    st2, ps2 = SMPCState(), PlantState()
    for k in range(n):
        ctl.step(st2, target - ps2.x)
        plant.step(ps2, st2.u)
        if k == n // 4:
            assert sign * ps2.v == pytest.approx(v_lim, rel=1e-3)


def test_smpc_velocity_cap_neither_winds_up_nor_kicks():
    """Saturated while the cap binds: the stored u is the applied one (anti-windup), and sigma is continuous
    where the cap starts to bind (no jump of the increment)."""
    mech = ideal_motor(u_lim=0.02)               # too weak to reach the limit quickly: saturates
    plant = ContactPlant(mech, DT)
    ctl = SMPC(SMPCParams(c_per_s=60.0, slope=SlopeParams(d0_per_s=300.0), lam=1.0, deriv_cutoff_rad_s=0.0),
               J, KT, DT, mech.u_min, mech.u_max, 0.5)
    st, ps = SMPCState(), PlantState()
    sig, saturated, peak_v = [], 0, 0.0
    for k in range(30000):
        u = ctl.step(st, 0.5 - ps.x, None, 0.0, ps.v)
        assert mech.u_min <= u <= mech.u_max and st.u == u
        saturated += abs(u) == mech.u_max
        plant.step(ps, u)
        sig.append(st.sigma)
        peak_v = max(peak_v, abs(ps.v))
    assert saturated > 100                         # it did saturate while the cap was binding
    assert peak_v <= 0.5 * 1.01 and ps.x == pytest.approx(0.5, abs=1e-4)
    assert np.abs(np.diff(sig)).max() < 0.1       # sigma moves smoothly (its scale here is ~0.5)


def test_smhc_velocity_cap_acts_in_position_mode_only():
    """In a force mode the reflex is never capped: it may retreat as fast as the environment pushes."""
    hp = hybrid_params(0.0)
    capped = SMHC(hp, J, KT, DT, -10.0, 10.0, 1e-3)
    sc = capped.new_state()
    for k in range(200):
        f = 2.0 if k >= 100 else 0.0            # above the +1 limit from k = 100: force mode
        capped.step(sc, 0.01, f, 1.0, -1.0, None, 0.0, 0.0)
        if k < 100:
            assert sc.pc.capped == 1              # position mode: the tiny cap binds
        else:
            assert sc.mode == MODE_FORCE_POS and sc.pc.capped == 0
