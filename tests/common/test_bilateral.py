"""The task-based law (5.43) is the same law on every peer: swapping which peer is called the master changes
nothing (Section 5.5: 'sides of bilateral control are interchangeable')."""

import random

import pytest

from common.bilateral import TaskLaw, TaskParams

J, KT = 1.351e-5, 0.01645
DT = 1e-4


def laws(order):
    """Two peers' laws for plants listed in ``order`` (index 0 plays the 'master' role)."""
    masses = [p["m"] for p in order]
    gains = [p["g"] for p in order]
    damp = [p["b"] for p in order]
    return [TaskLaw(TaskParams(age_scale_ms=0.0), me, masses, gains, damp, [1.0, 1.0], [1.0, 1.0], DT,
                    [(-10.0, 10.0)] * 2) for me in range(2)]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_roles_swap_without_changing_any_input(seed):
    a = {"m": J, "g": KT, "b": 0.5}
    b = {"m": 2 * J, "g": KT, "b": 0.8}           # a different second device, so a swap is not trivial
    la, lb = laws([a, b])                          # a is the 'master'
    sb, sa = laws([b, a])                          # b is the 'master'
    st = [l.new_state() for l in (la, lb, sb, sa)]
    rng = random.Random(seed)
    xa = xb = fa = fb = 0.0
    for k in range(3000):
        xa += rng.gauss(0, 1e-3)
        xb += rng.gauss(0, 1e-3)
        fa = rng.gauss(0, 0.01)
        fb = rng.gauss(0, 0.01)
        ua = la.step(st[0], [xa, xb], [fa, fb])
        ub = lb.step(st[1], [xa, xb], [fa, fb])
        ub2 = sb.step(st[2], [xb, xa], [fb, fa])   # same physical peer b, now peer 0
        ua2 = sa.step(st[3], [xb, xa], [fb, fa])
        assert ua2 == pytest.approx(ua, rel=1e-9, abs=1e-12)
        assert ub2 == pytest.approx(ub, rel=1e-9, abs=1e-12)


def test_singular_without_environment_damping():
    with pytest.raises(Exception, match="damping"):
        TaskLaw(TaskParams(), 0, [J, J], [KT, KT], [0.0, 0.5], [1, 1], [1, 1], DT, [(-1, 1)] * 2)


def test_task_law_velocity_cap_off_or_never_binding_is_bit_for_bit_the_law():
    """v_limit infinite, or so large it never binds: the same inputs sequence for sequence (the thesis law)."""
    rng = random.Random(7)
    laws = [TaskLaw(TaskParams(), 1, [1.4e-5, 1.4e-5], [0.0302, 0.0302], [0.01, 0.01], [1.0, 1.0], [1.0, 1.0],
                    1e-4, [(-3.0, 3.0), (-3.0, 3.0)]) for _ in range(3)]
    states = [law.new_state() for law in laws]
    for k in range(3000):
        x = [rng.uniform(-1, 1), rng.uniform(-1, 1)]
        f = [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1)]
        u0 = laws[0].step(states[0], x, f, None, 1)
        u1 = laws[1].step(states[1], x, f, None, 1, float("inf"), 5.0, 0.3)
        u2 = laws[2].step(states[2], x, f, None, 1, 1e15, 5.0, 0.3)
        assert u0 == u1 == u2, k


def test_task_law_velocity_cap_clips_this_peers_position_task():
    """The capped sigma is v -+ v_limit when the manifold would ask for more: the update equals the law's update
    with that sigma (the increment is linear in sigma and its difference)."""
    args = ([1.4e-5, 1.4e-5], [0.0302, 0.0302], [0.01, 0.01], [1.0, 1.0], [1.0, 1.0], 1e-4,
            [(-1e9, 1e9), (-1e9, 1e9)])
    capped, free = TaskLaw(TaskParams(c_per_s=100.0), 1, *args), TaskLaw(TaskParams(c_per_s=100.0), 1, *args)
    sc, sf = capped.new_state(), free.new_state()
    # a far master: e = x_s - x_m = -1 rad, sigma = C e = -100 rad/s; capped at v - v_limit = 0 - 2 = -2
    capped.step(sc, [1.0, 0.0], [0.0, 0.0], None, 1, 2.0, 0.0, 0.0)
    free.step(sf, [1.0, 0.0], [0.0, 0.0], None, 1)
    assert sf.sig[0] == pytest.approx(-100.0) and sc.sig[0] == pytest.approx(-2.0)
    # moving at 1.5 rad/s toward it: sigma may be as low as 1.5 - 2 = -0.5
    capped.step(sc, [1.0, 0.0], [0.0, 0.0], None, 1, 2.0, 0.0, 1.5)
    assert sc.sig[0] == pytest.approx(-0.5)
    # the force task is never clipped
    assert sc.sig[1] == sf.sig[1] == 0.0

