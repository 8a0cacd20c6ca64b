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
