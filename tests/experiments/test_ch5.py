"""Chapter 5 with two RE-40s (fig5.4, fig5.18): the thesis's claims as the experiments state them."""

import json

import pytest

from experiments.framework import VOLATILE_KEYS, run_experiment, strip_volatile


@pytest.mark.parametrize("name", ["fig5.4", "fig5.18"])
def test_chapter5_claims_hold(tmp_path, name):
    s = run_experiment(name, out_dir=tmp_path / name)
    assert s["claims"], "no claims checked"
    for c in s["claims"]:
        holds = c["measured"] <= c["bound"] if c["op"] == "<=" else c["measured"] >= c["bound"]
        assert holds, c
    assert (tmp_path / name / "summary.json").exists()


def test_fig54_reflex_limit_moves_with_the_setting(tmp_path):
    """The held torque follows the configured limit: it comes from the reflex, not from a clamp."""
    s = run_experiment("fig5.4", out_dir=tmp_path / "l20", overrides=["bilateral.slave.force_limit=0.02"])
    holds = s["metrics"]["steady_contact_force_holds"]
    assert all(abs(h - 0.02) <= 0.02 * 0.02 for h in holds), holds


def test_fig54_deterministic(tmp_path):
    a = run_experiment("fig5.4", out_dir=tmp_path / "a", overrides=["bilateral.duration_s=4.0"])
    b = run_experiment("fig5.4", out_dir=tmp_path / "b", overrides=["bilateral.duration_s=4.0"])
    assert strip_volatile(a) == strip_volatile(b)
