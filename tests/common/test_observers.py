"""ForceObserver (3.34)-(3.35) against closed forms: the w^2/(s+w)^2 step response and a worst-case noise bound.

The plant is the exact-ZOH RE-40 (tested against solve_ivp in test_plants.py); a known external torque enters
as ``f_dev = -F`` (torque on the device), so the force on the environment, which the observer returns, is +F.
"""

import math

import numpy as np
import pytest

from common.observers import ForceObserver, ObserverParams, ObserverState
from common.params import ConfigError
from common.plants import RE40, PlantState, WallSpec, dc_motor
from common.sensors import Encoder, EncoderParams

DT = 1e-4
J, KM, KT = RE40.inertia_kgm2, RE40.viscous_nms_per_rad, RE40.torque_constant_nm_per_a


def make_observer(w: float = 200.0) -> ForceObserver:
    return ForceObserver(ObserverParams(cutoff_rad_s=w), J, KM, KT, DT)


def run(force_on_env: float, n: int, k0: int = 0, quantise: bool = False, w: float = 200.0,
        current=lambda k: 0.05 * math.sin(2 * math.pi * 3.0 * k * DT)):
    """Observer output with a constant external torque -F on the device from step k0 on."""
    obs, plant, enc = make_observer(w), dc_motor(RE40, DT), Encoder(EncoderParams())
    ps, os_ = PlantState(), ObserverState()
    y = np.empty(n)
    i_prev = 0.0
    for k in range(n):
        q = enc.read(ps.x) if quantise else ps.x
        y[k] = obs.step(os_, q, i_prev)
        i = current(k)
        plant.step(ps, i, -force_on_env if k >= k0 else 0.0)
        i_prev = i
    return y


def continuous_step(f: float, w: float, tau: np.ndarray) -> np.ndarray:
    tau = np.maximum(tau, 0.0)
    return f * (1.0 - (1.0 + w * tau) * np.exp(-w * tau))


@pytest.mark.parametrize("f", [0.02, -0.01])
def test_estimate_converges_to_the_applied_force(f):
    y = run(f, 3000)
    # 15 ms = 3/w... use the tail: (1 + w t) e^{-w t} at t = 0.3 s, w = 200 is ~ 5e-25
    assert y[-1] == pytest.approx(f, rel=1e-8)


def test_step_response_is_the_critically_damped_second_order_low_pass():
    """y(t) = F (1 - (1 + w t) e^{-w t}) from the onset of the force.

    The raw estimate at step k is centred on instant k-1 (the docstring's one-step lag: the second difference
    needs q_k), and each exact first-order section treats its input as held over the interval ending at k; to
    first order in w dt these half-sample shifts cancel, so the discrete response matches the continuous curve
    with no shift up to a second-order error, bounded here by (w dt)^2 F = 4e-4 F. Shifting the curve by the
    full step is wrong by at most one sample times the curve's largest slope, (w/e) dt F, which bounds the
    lag to at most one step.
    """
    w, f, k0, n = 200.0, 0.02, 100, 3000
    y = run(f, n, k0=k0, w=w)
    t = (np.arange(n) - k0) * DT
    assert np.max(np.abs(y[:k0])) < 1e-9 * f        # nothing before the force (only rounding)
    err0 = np.max(np.abs(y - continuous_step(f, w, t)))
    assert err0 <= (w * DT) ** 2 * f
    err1 = np.max(np.abs(y - continuous_step(f, w, t - DT)))
    assert err1 <= (w / math.e) * DT * f
    # a two-step lag would not fit within that bound
    assert np.max(np.abs(y - continuous_step(f, w, t - 2 * DT))) > (w / math.e) * DT * f


def test_bandwidth_parameter_sets_the_rise_time():
    """Critically damped w^2/(s+w)^2 reaches 1 - 2/e = 0.2642 of F at t = 1/w (discrete error O(w dt))."""
    for w in (100.0, 400.0):
        y = run(0.01, 2000, k0=0, w=w)
        k = int(round(1.0 / (w * DT)))
        assert y[k] / 0.01 == pytest.approx(1.0 - 2.0 / math.e, abs=w * DT)


def test_sign_convention_force_on_the_environment():
    """Pressing a wall: the observer reads the wall's force on the environment, K_e (x - x_w) > 0 = K_t i."""
    wall = WallSpec(side=1, stiffness=2.0, damping=0.002)
    plant, obs = dc_motor(RE40, DT, walls=(wall,)), make_observer()
    ps, os_ = PlantState(), ObserverState()
    i = 0.5
    y = 0.0
    for _ in range(5000):
        y = obs.step(os_, ps.x, i if os_.n else 0.0)
        plant.step(ps, i, 0.0, 0.0, 0.0, -0.01)   # wall surface at -0.01 rad: in contact from the start
    f_wall = plant.contact_force(ps, -0.01)
    assert f_wall == pytest.approx(KT * i, rel=1e-3)  # static balance
    assert y > 0.0
    assert y == pytest.approx(f_wall, rel=1e-3)
    # and a torque pushing the device (+ on the device) is a negative force on the environment
    assert run(-0.01, 3000)[-1] == pytest.approx(-0.01, rel=1e-8)


def _l1_of_cascade(kernel: list[float], a: float, n: int = 20000) -> float:
    """L1 norm of the impulse response of kernel(z^-1) ((1-a)/(1-a z^-1))^2 (worst-case gain to a bounded input)."""
    x = np.zeros(n)
    x[:len(kernel)] = kernel
    y1 = y2 = 0.0
    total = 0.0
    for v in x:
        y1 = a * y1 + (1.0 - a) * v
        y2 = a * y2 + (1.0 - a) * y1
        total += abs(y2)
    return total


def test_quantisation_noise_band_with_the_2000_count_encoder():
    """With encoder counts the estimate's deviation from F is bounded by the filter's worst-case gain.

    The quantisation error n_k of the encoder satisfies |n_k| <= res/2 (mid-count phase). It enters the raw
    estimate as J (1 - z^-1)^2 n / dt^2 + K_m (1 - z^-2) n / (2 dt); through the cascade its peak is at most
    (J/dt^2 L1[(1-z^-1)^2 H] + K_m/(2 dt) L1[(1-z^-2) H]) res/2 with H the two first-order sections.
    """
    w, f = 200.0, 0.005
    n = 20000
    y = run(f, n, quantise=True, w=w, current=lambda k: f / KT + 0.3 * math.sin(2 * math.pi * 2.0 * k * DT))
    err = y[2000:] - f
    res = 2 * math.pi / 2000
    a = math.exp(-w * DT)
    bound = (J / DT ** 2 * _l1_of_cascade([1.0, -2.0, 1.0], a)
             + KM / (2 * DT) * _l1_of_cascade([1.0, 0.0, -1.0], a)) * res / 2
    rms = float(np.sqrt(np.mean(err ** 2)))
    assert np.max(np.abs(err)) <= bound
    assert abs(float(np.mean(err))) < 0.05 * bound     # no bias from quantisation
    # RMS ~ 0.5 mN·m at w = 200 rad/s (about 3 % of K_t x 1 A); recorded for the report
    assert 1e-5 < rms < 0.5 * bound, rms


def test_observer_uses_nominal_overrides_and_validates():
    wrong = ForceObserver(ObserverParams(inertia_kgm2=2 * J), J, KM, KT, DT)
    assert wrong.J == 2 * J and wrong.Kt == KT
    with pytest.raises(ConfigError, match="cutoff_rad_s"):
        ObserverParams(cutoff_rad_s=0.0)
    with pytest.raises(ConfigError, match="inertia_kgm2"):
        ObserverParams(inertia_kgm2=float("nan"))
    with pytest.raises(ConfigError):
        ForceObserver(ObserverParams(), 0.0, KM, KT, DT)
