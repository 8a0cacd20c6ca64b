"""The bilateral issue's delay-sweep assertions on the default sweep scenario (unscaled RE-40 pair, 2 N·m/rad
wall at 1 rad, the operator pushing in, holding and retracting, 10 s, slave force limit 30 mN·m).

One sweep per architecture over the issue's grid (delays 0-500 ms one-way, loss 0-30 % each direction), run
on two worker processes; the module-scoped fixture runs it once (about a minute on two cores).
"""

import pytest

from link.scenario import BilateralScenario
from experiments.sweep import run_sweep

DELAYS = (0, 1, 5, 10, 20, 50, 100, 200, 500)
LOSSES = (0.0, 0.1, 0.3)


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    recs = run_sweep(BilateralScenario(), ["a", "b", "c"], DELAYS, LOSSES, workers=2, out_dir=out,
                     progress=False, plots=False)
    return {(r["arch"], r["delay_ms"], r["loss"]): r for r in recs}, out


def test_grid_complete(grid):
    recs, _ = grid
    assert len(recs) == 81
    assert all(r["error"] is None for r in recs.values())


def test_force_position_at_zero_delay(grid):
    recs, out = grid
    r = recs[("a", 0, 0.0)]
    assert r["stable"]
    assert r["rms_position_error"] <= 2e-3
    assert r["rms_force_error"] <= 2e-3
    # at larger delays the classical architecture loses stability, and the sweep says so
    assert not all(recs[("a", d, l)]["stable"] for d in DELAYS for l in LOSSES)
    assert "stability boundary" in (out / "report.md").read_text().lower()


def test_reflex_safe_at_every_delay_and_loss(grid):
    recs, _ = grid
    for d in DELAYS:
        for l in LOSSES:
            r = recs[("b", d, l)]
            lim = r["force_limit"]
            assert r["stable"], (d, l)
            assert abs(r["steady_contact_force"] - lim) <= 0.02 * lim, (d, l, r["steady_contact_force"])
            assert r["peak_slave_force"] <= 1.7 * lim, (d, l, r["peak_slave_force"])


def test_reflex_peak_close_to_limit(grid):
    """The issue's aim beyond the 1.7x floor: <= 1.1x the limit everywhere."""
    recs, _ = grid
    worst = max(recs[("b", d, l)]["peak_slave_force"] / recs[("b", d, l)]["force_limit"]
                for d in DELAYS for l in LOSSES)
    assert worst <= 1.1, worst


#: (c) at 500 ms, every loss: not stable under the whole-run verdict (issue 11 part 1; the hold-window rule
#: called it stable). No oscillation: the task-based law drags the operator with the master's full torque
#: (RMS 139 mN·m during the approach, 156 mN·m in the retract, 4.6-5.2x the force limit), its current at the
#: 10 A rail 16 % of the run, up to 13-18 ms at a stretch (the verdict's bound: 10 ms, 1 %). A finding for the
#: gains (issue 11 part 3), kept visible as a strict xfail until they fix it.
C_SATURATED_AT = [(500, l) for l in LOSSES]


def test_task_based_stable_everywhere_and_transparent_at_zero(grid):
    recs, _ = grid
    for d in DELAYS:
        for l in LOSSES:
            if (d, l) not in C_SATURATED_AT:
                assert recs[("c", d, l)]["stable"], (d, l)
    r = recs[("c", 0, 0.0)]
    assert r["rms_position_error"] <= 2e-3
    assert r["rms_force_error"] <= 2e-3


def test_task_based_at_500ms_fails_only_by_saturation(grid):
    """What makes (c) at 500 ms not stable: its master's amplifier, not an oscillation or the hold."""
    recs, _ = grid
    for key in C_SATURATED_AT:
        r = recs[("c",) + key]
        assert r["bounded"] and not r["hold_limit_cycle"] and not r["oscillating"], key
        assert r["saturated_long"] and r["saturation_fraction_master"] >= 0.1, key
        assert r["drag_approach"] >= 3 * r["force_limit"], key


@pytest.mark.xfail(strict=True, reason="(c) at 500 ms saturates the master's current 16 % of the run while it "
                                       "drags the operator (see C_SATURATED_AT): a finding for issue 11's gains")
def test_task_based_stable_at_500ms(grid):
    recs, _ = grid
    assert all(recs[("c",) + key]["stable"] for key in C_SATURATED_AT)
