"""Sensors (encoder, strain gauge, load cell) and reference trajectories against closed forms and statistics."""

import math

import numpy as np
import pytest

from common.environment import Trajectory, constant, evaluate, evaluate_array, keyframes
from common.params import ConfigError
from common.sensors import (LOAD_CELL, STRAIN_GAUGE, Encoder, EncoderParams, NoisySensor, NoisySensorParams,
                            encoder_read)

RES = 2 * math.pi / 2000   # one count of the RE-40's encoder (A.1): 3.1416e-3 rad


# ----------------------------------------------------------------------------------------------------------
# encoder
# ----------------------------------------------------------------------------------------------------------


def test_encoder_resolution_is_2000_counts_per_revolution():
    p = EncoderParams()
    assert p.counts_per_rev == 2000
    assert p.resolution_rad == pytest.approx(3.14159265e-3, rel=1e-8)
    enc = Encoder(p)
    assert enc.read(2 * math.pi) / RES == pytest.approx(2000, abs=1e-9)
    assert enc.read(-2 * math.pi) / RES == pytest.approx(-2000, abs=1e-9)


@pytest.mark.parametrize("x_counts,mid,edge", [
    # true angle in counts -> reading in counts with phase 0.5 (nearest count) and phase 0 (floor: on an edge)
    (0.0, 0, 0), (0.2, 0, 0), (0.49, 0, 0), (0.51, 1, 0), (0.99, 1, 0), (1.01, 1, 1), (1.7, 2, 1),
    (-0.2, 0, -1), (-0.49, 0, -1), (-0.51, -1, -1), (-1.2, -1, -2), (123.4, 123, 123), (-123.6, -124, -124),
])
def test_encoder_quantisation_and_phase(x_counts, mid, edge):
    x = x_counts * RES
    mid_p, edge_p = EncoderParams(phase_counts=0.5), EncoderParams(phase_counts=0.0)
    assert encoder_read(mid_p, x) == pytest.approx(mid * RES, abs=1e-15)
    assert encoder_read(edge_p, x) == pytest.approx(edge * RES, abs=1e-15)
    assert Encoder(mid_p).read(x) == encoder_read(mid_p, x)
    assert Encoder(edge_p).read(x) == encoder_read(edge_p, x)


def test_encoder_error_band():
    xs = np.linspace(-3.0, 3.0, 20001)
    mid, edge = Encoder(EncoderParams(phase_counts=0.5)), Encoder(EncoderParams(phase_counts=0.0))
    e_mid = np.array([mid.read(x) - x for x in xs])
    e_edge = np.array([edge.read(x) - x for x in xs])
    assert np.all(np.abs(e_mid) <= RES / 2 * (1 + 1e-9))
    assert np.all((e_edge <= 1e-15) & (e_edge > -RES * (1 + 1e-9)))
    # uniform quantisation error: mean ~ 0 (mid) or -res/2 (edge), std ~ res/sqrt(12)
    assert abs(e_mid.mean()) < 0.02 * RES
    assert e_edge.mean() == pytest.approx(-RES / 2, rel=0.02)
    assert e_mid.std() == pytest.approx(RES / math.sqrt(12), rel=0.02)
    # readings are integer multiples of the resolution
    counts = np.array([mid.read(x) for x in xs]) / RES
    assert np.allclose(counts, np.round(counts), atol=1e-9)


@pytest.mark.parametrize("kwargs,field", [
    ({"counts_per_rev": 0}, "counts_per_rev"), ({"counts_per_rev": 2000.5}, "counts_per_rev"),
    ({"phase_counts": 1.5}, "phase_counts"), ({"phase_counts": -0.1}, "phase_counts"),
    ({"phase_counts": float("nan")}, "phase_counts"),
])
def test_encoder_params_validation(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        EncoderParams(**kwargs)


# ----------------------------------------------------------------------------------------------------------
# noisy sensors
# ----------------------------------------------------------------------------------------------------------


def samples(p: NoisySensorParams, value: float, n: int) -> np.ndarray:
    s = NoisySensor(p)
    return np.array([s.read(value) for _ in range(n)])


@pytest.mark.parametrize("p,value", [(LOAD_CELL, 0.3), (STRAIN_GAUGE, 2e-6),
                                     (NoisySensorParams(noise_std=0.5, bias=0.25, seed=7), -1.0)])
def test_noise_statistics_within_sampling_error(p, value):
    n = 50000
    y = samples(p, value, n)
    sd = p.noise_std
    # 4.5 standard errors: the mean's is sd/sqrt(n), the std's is sd/sqrt(2n) (Gaussian)
    assert abs(y.mean() - value - p.bias) < 4.5 * sd / math.sqrt(n)
    assert abs(y.std(ddof=1) - sd) < 4.5 * sd / math.sqrt(2 * n)
    # Gaussian tails: ~0.27 % beyond 3 sd (binomial sd ~ sqrt(n p) = 12 samples)
    beyond = np.mean(np.abs(y - value - p.bias) > 3 * sd)
    assert abs(beyond - 0.0027) < 4.5 * math.sqrt(0.0027 / n)


def test_noise_is_the_seeded_generator_stream_across_blocks():
    """Drawn in blocks, the noise is still exactly numpy's stream for the seed (past a block boundary)."""
    p = NoisySensorParams(noise_std=0.01, seed=42)
    n = 2 * 4096 + 17
    y = samples(p, 1.0, n)
    expected = 1.0 + 0.01 * np.random.default_rng(42).standard_normal(n)
    np.testing.assert_allclose(y, expected, rtol=0, atol=1e-15)


def test_noise_determinism_by_seed():
    a = samples(NoisySensorParams(noise_std=1.0, seed=3), 0.0, 5000)
    b = samples(NoisySensorParams(noise_std=1.0, seed=3), 0.0, 5000)
    c = samples(NoisySensorParams(noise_std=1.0, seed=4), 0.0, 5000)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)
    assert abs(np.corrcoef(a, c)[0, 1]) < 0.06   # independent streams (4 sd of 1/sqrt(5000))


def test_noiseless_and_quantised_readings():
    s = NoisySensor(NoisySensorParams(noise_std=0.0, bias=0.5))
    assert s.read(1.25) == 1.75
    q = NoisySensor(NoisySensorParams(noise_std=0.0, resolution=0.1))
    assert q.read(0.26) == pytest.approx(0.3, abs=1e-15)
    assert q.read(-0.26) == pytest.approx(-0.3, abs=1e-15)
    qn = samples(NoisySensorParams(noise_std=0.05, resolution=0.1, seed=5), 0.0, 2000)
    assert np.allclose(qn / 0.1, np.round(qn / 0.1), atol=1e-9)
    assert len(np.unique(np.round(qn / 0.1))) >= 3


@pytest.mark.parametrize("kwargs,field", [
    ({"noise_std": -1.0}, "noise_std"), ({"resolution": -0.1}, "resolution"),
    ({"seed": -1}, "seed"), ({"bias": float("inf")}, "bias"), ({"noise_std": float("nan")}, "noise_std"),
])
def test_noisy_sensor_params_validation(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        NoisySensorParams(**kwargs)


# ----------------------------------------------------------------------------------------------------------
# trajectories
# ----------------------------------------------------------------------------------------------------------

TRAJS = {
    "constant": (Trajectory(kind="constant", offset=0.7), lambda t: 0.7 + 0 * t),
    "step": (Trajectory(kind="step", offset=0.1, amplitude=0.5, start_s=0.3),
             lambda t: np.where(t >= 0.3, 0.6, 0.1)),
    "sine": (Trajectory(kind="sine", offset=0.2, amplitude=1.5, frequency_hz=2.0, phase_rad=0.4, start_s=0.1),
             lambda t: np.where(t >= 0.1, 0.2 + 1.5 * np.sin(4 * np.pi * (t - 0.1) + 0.4), 0.2 + 1.5 * np.sin(0.4))),
    "square": (Trajectory(kind="square", offset=-0.1, amplitude=2.0, frequency_hz=3.0, start_s=0.05),
               lambda t: np.where(t >= 0.05, -0.1 + 2.0 * np.sign(np.sin(6 * np.pi * (t - 0.05))), -0.1)),
    "triangle": (Trajectory(kind="triangle", offset=1.0, amplitude=0.5, frequency_hz=1.5, phase_rad=0.3),
                 lambda t: 1.0 + 0.5 * 2 / np.pi * np.arcsin(np.sin(3 * np.pi * t + 0.3))),
    "keyframes": (Trajectory(kind="keyframes", offset=0.05, times_s=(0.1, 0.4, 0.5, 0.9),
                             values=(0.0, 1.2, 1.2, -0.3)),
                  lambda t: 0.05 + np.interp(t, [0.1, 0.4, 0.5, 0.9], [0.0, 1.2, 1.2, -0.3])),
}

# times that avoid discontinuities and corners (checked for each kind by the finite-difference test)
TIMES = np.array([0.0, 0.0123, 0.077, 0.21, 0.333, 0.45, 0.61, 0.7777, 0.95, 1.2, 1.9])


@pytest.mark.parametrize("name", list(TRAJS))
def test_trajectory_value_vs_closed_form(name):
    tr, f = TRAJS[name]
    for t in TIMES:
        x, _ = evaluate(tr, float(t))
        assert x == pytest.approx(float(f(np.array(t))), abs=1e-12), (name, t)


@pytest.mark.parametrize("name", list(TRAJS))
def test_trajectory_derivative_vs_finite_difference(name):
    tr, f = TRAJS[name]
    h = 1e-6
    for t in TIMES:
        _, v = evaluate(tr, float(t))
        fd = (float(f(np.array(t + h))) - float(f(np.array(t - h)))) / (2 * h)
        assert v == pytest.approx(fd, rel=1e-5, abs=1e-6), (name, t)


@pytest.mark.parametrize("name", list(TRAJS))
def test_evaluate_array_equals_evaluate(name):
    tr, _ = TRAJS[name]
    t = np.linspace(-0.2, 2.0, 997)
    x, v = evaluate_array(tr, t)
    ref = np.array([evaluate(tr, float(ti)) for ti in t])
    np.testing.assert_allclose(x, ref[:, 0], rtol=0, atol=1e-13)
    np.testing.assert_allclose(v, ref[:, 1], rtol=0, atol=1e-10)
    assert x.shape == t.shape and v.shape == t.shape


def test_keyframes_hold_outside_and_helpers():
    tr = keyframes([1.0, 2.0], [3.0, 5.0])
    assert evaluate(tr, 0.0) == (3.0, 0.0)
    assert evaluate(tr, 2.5) == (5.0, 0.0)
    assert evaluate(tr, 1.5) == (4.0, 2.0)
    assert evaluate(keyframes([1.0], [2.0]), 7.0) == (2.0, 0.0)
    assert evaluate(constant(-2.5), 10.0) == (-2.5, 0.0)


@pytest.mark.parametrize("kwargs,match", [
    ({"kind": "keyframes"}, "keyframes"),
    ({"kind": "keyframes", "times_s": (0.0, 1.0), "values": (1.0,)}, "keyframes"),
    ({"kind": "keyframes", "times_s": (0.0, 1.0, 1.0), "values": (1.0, 2.0, 3.0)}, "times_s"),
    ({"kind": "keyframes", "times_s": (1.0, 0.5), "values": (1.0, 2.0)}, "times_s"),
    ({"kind": "keyframes", "times_s": (0.0, float("nan")), "values": (1.0, 2.0)}, "times_s"),
    ({"kind": "ramp"}, "kind"),
    ({"kind": "sine", "frequency_hz": 0.0}, "frequency_hz"),
])
def test_trajectory_validation(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        Trajectory(**kwargs)
