"""Experiment framework: claims, registry order, loading, run folders, summary.json determinism, figures."""

import dataclasses
import json
import math
import operator
import sys
import textwrap
import tomllib
from pathlib import Path

import numpy as np
import pytest

from common.config import from_dict
from common.params import ConfigError, Params, param
from experiments import figures, framework
from experiments.framework import Claim, Experiment, ExperimentResult


@dataclasses.dataclass(frozen=True)
class ToyPlant(Params):
    gain: float = param(2.0, unit="1", min=0, min_exclusive=True, help="plant gain")


@dataclasses.dataclass(frozen=True)
class ToyScenario(Params):
    seed: int = param(1, min=0, help="noise seed")
    n: int = param(500, min=2, help="samples")
    noise: float = param(0.01, unit="rad", min=0, help="noise amplitude")
    bound: float = param(1.0, unit="rad", min=0, min_exclusive=True, help="claim bound")
    plant: ToyPlant = param(factory=ToyPlant)
    tags: tuple[str, ...] = param(("a", "b"), help="labels")


def toy_run(sc: ToyScenario, out: Path) -> ExperimentResult:
    rng = np.random.default_rng(sc.seed)
    t = np.linspace(0.0, 1.0, sc.n)
    e = sc.plant.gain * sc.noise * rng.standard_normal(sc.n)
    rms = np.sqrt(np.mean(e ** 2))
    (out / "trace.txt").write_text("ok\n")
    return ExperimentResult(
        metrics={"rms_rad": rms, "n": np.int64(sc.n), "peak": np.max(np.abs(e)), "ok": np.bool_(True),
                 "label": "toy", "curve": e[:3]},
        units={"rms_rad": "rad", "peak": "rad"},
        claims=[Claim("rms below bound", rms, "<=", sc.bound, "rad"),
                Claim("enough samples", sc.n, ">=", 2, "")],
        figures=["trace.txt"],
        notes={"t_end": t[-1]})


def broken_run(sc: ToyScenario, out: Path) -> ExperimentResult:
    return ExperimentResult(metrics={"bad": float("nan"), "big": np.float64("inf"), "arr": np.array([1.0, np.nan])},
                            claims=[Claim("nan claim", float("nan"), "<=", 1.0, "m"),
                                    Claim("inf claim", float("-inf"), ">=", 0.0, "m")])


@pytest.fixture
def registry():
    with framework.isolated_registry() as reg:
        yield reg


def _toy(name="fig9.1", run=toy_run, figs="9.1", scenario=None):
    return framework.register(Experiment(name, f"toy {name}", figs, scenario or ToyScenario(), run))


# --------------------------------------------------------------------------- claims


def test_claim_pass_computed():
    assert Claim("a", 1.0, "<=", 1.0, "m").passed
    assert not Claim("a", 1.1, "<=", 1.0, "m").passed
    assert Claim("a", 3, ">=", 2, "").passed
    assert not Claim("a", np.float64(1.0), ">=", 2.0).passed
    j = Claim("a", 0.5, "<=", 1.0, "m").to_json()
    assert j == {"claim": "a", "measured": 0.5, "op": "<=", "bound": 1.0, "unit": "m", "pass": True}


def test_claim_nonfinite_measured_fails_with_finite_sentinel():
    for op in ("<=", ">="):
        for bad in (math.nan, math.inf, -math.inf):
            c = Claim("x", bad, op, 0.0, "m")
            assert not c.passed
            j = c.to_json()
            json.dumps(j, allow_nan=False)
            assert j["pass"] is False and j["measured_nonfinite"] is True
            assert abs(j["measured"]) == framework.NONFINITE_SENTINEL
            # recomputing from the JSON agrees with the recorded flag
            assert {"<=": operator.le, ">=": operator.ge}[op](j["measured"], j["bound"]) is False


def test_claim_rejects_bad_op_and_bound():
    with pytest.raises(ValueError, match="op"):
        Claim("x", 1.0, "<", 2.0)
    with pytest.raises(ValueError, match="bound"):
        Claim("x", 1.0, "<=", math.nan)


# --------------------------------------------------------------------------- registry


def test_registry_thesis_order(registry):
    for n in ["fig5.4", "fig3.10", "fig4.2", "fig3.2", "fig3.1", "fig4.10", "fig3.9"]:
        _toy(n, figs=n[3:])
    assert [e.name for e in framework.all_experiments()] == [
        "fig3.1", "fig3.2", "fig3.9", "fig3.10", "fig4.2", "fig4.10", "fig5.4"]


def test_get_unknown_lists_known_and_suggests(registry):
    _toy("fig3.2")
    _toy("fig4.5")
    assert framework.get("fig4.5").name == "fig4.5"
    with pytest.raises(ConfigError) as e:
        framework.get("fig4.6")
    msg = str(e.value)
    assert "unknown experiment 'fig4.6'" in msg and "did you mean 'fig4.5'" in msg
    assert "fig3.2, fig4.5" in msg


def test_register_duplicate_from_other_module_rejected(registry):
    _toy("fig3.3")
    _toy("fig3.3")  # same module: a reload replaces
    with pytest.raises(ValueError, match="registered twice"):
        framework.register(Experiment("fig3.3", "other", "3.3", ToyScenario(), json.dumps))


def test_isolated_registry_restores(registry):
    _toy("fig7.7")
    with framework.isolated_registry():
        assert framework.all_experiments() == []
    assert [e.name for e in framework.all_experiments()] == ["fig7.7"]


def test_load_all_skips_missing_and_propagates_inner_import_error(tmp_path, monkeypatch, registry):
    pkg = tmp_path / "toyexp_pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "good.py").write_text(textwrap.dedent("""
        from experiments.framework import Experiment, ExperimentResult, register
        from common.params import Params
        import dataclasses
        @dataclasses.dataclass(frozen=True)
        class S(Params):
            pass
        register(Experiment("fig8.1", "from a module", "8.1", S(), lambda s, o: ExperimentResult()))
    """))
    (pkg / "broken.py").write_text("import toyexp_no_such_dependency\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        loaded = framework.load_all(["toyexp_pkg.good", "toyexp_pkg.absent", "toyexp_nopkg.x"])
        assert loaded == ["toyexp_pkg.good"]
        assert framework.get("fig8.1").title == "from a module"
        with pytest.raises(ImportError, match="toyexp_no_such_dependency"):
            framework.load_all(["toyexp_pkg.broken"])
    finally:
        for m in [m for m in sys.modules if m.startswith("toyexp_")]:
            del sys.modules[m]


def test_default_modules_list():
    assert framework.EXPERIMENT_MODULES == ("experiments.ch3_pea", "experiments.ch3_re40", "experiments.ch4",
                                            "experiments.ch5", "experiments.ch5_scaled",
                                            "experiments.multilateral")


# --------------------------------------------------------------------------- run_experiment


def test_run_writes_summary_and_scenario(registry, tmp_path):
    _toy("fig9.1")
    out = tmp_path / "run1"
    summary = framework.run_experiment("fig9.1", out_dir=out, overrides=["noise=0.02"])
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk == summary
    assert list(summary) == ["experiment", "title", "thesis_figures", "scenario", "metrics", "units", "claims",
                             "all_claims_pass", "figures", "notes", "run"]
    assert summary["experiment"] == "fig9.1" and summary["thesis_figures"] == "9.1"
    assert summary["scenario"]["noise"] == 0.02 and summary["scenario"]["tags"] == ["a", "b"]
    m = summary["metrics"]
    assert isinstance(m["n"], int) and m["n"] == 500 and m["ok"] is True and isinstance(m["curve"], list)
    assert summary["units"]["rms_rad"] == "rad"
    for c in summary["claims"]:
        assert set(c) >= {"claim", "measured", "op", "bound", "unit", "pass"}
        recomputed = c["measured"] <= c["bound"] if c["op"] == "<=" else c["measured"] >= c["bound"]
        assert c["pass"] == recomputed
    assert summary["all_claims_pass"] is True
    assert summary["figures"] == ["trace.txt"]
    run = summary["run"]
    assert set(run) == {"commit", "versions", "started_at", "elapsed_s", "hostname", "out_dir"}
    assert set(run["versions"]) == {"python", "numpy", "scipy", "numba", "matplotlib", "msgpack", "eclipse-zenoh",
                                    "rerun-sdk", "teleop-smc"}
    assert run["commit"] == "unknown" or set(run["commit"]) == {"sha", "dirty"}
    assert Path(run["out_dir"]) == out.resolve()
    # scenario.toml holds the scenario as run
    back = from_dict(ToyScenario, tomllib.loads((out / "scenario.toml").read_text()))
    assert back == ToyScenario(noise=0.02)


def test_failed_claim_recorded(registry, tmp_path):
    _toy("fig9.2")
    s = framework.run_experiment("fig9.2", out_dir=tmp_path / "r", overrides=["bound=1e-9"])
    assert s["all_claims_pass"] is False
    assert [c["pass"] for c in s["claims"]] == [False, True]


def _volatile_free(summary):
    return framework.strip_volatile(summary)


def test_two_runs_equal_after_stripping_volatile_keys(registry, tmp_path, monkeypatch):
    _toy("fig9.3")
    a = framework.run_experiment("fig9.3", out_dir=tmp_path / "a", overrides=["seed=5"])
    monkeypatch.chdir(tmp_path)
    b = framework.run_experiment("fig9.3", out_dir="b", overrides=["seed=5"])
    assert a != b  # out_dir (at least) differs
    sa = json.loads((tmp_path / "a" / "summary.json").read_text())
    sb = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert _volatile_free(sa) == _volatile_free(sb)
    # nothing outside the volatile keys mentions the run folder
    assert str(tmp_path) not in json.dumps(_volatile_free(sa))
    c = framework.run_experiment("fig9.3", out_dir=tmp_path / "c", overrides=["seed=6"])
    assert _volatile_free(c) != _volatile_free(sa)


def test_strip_volatile_removes_at_any_depth():
    tree = {"a": 1, "run": {"commit": {"sha": "x", "dirty": True}, "elapsed_s": 1.0},
            "l": [{"path": "/x", "k": 2}]}
    assert framework.strip_volatile(tree) == {"a": 1, "run": {}, "l": [{"k": 2}]}


def test_nonfinite_metrics_written_as_null(registry, tmp_path):
    _toy("fig9.4", run=broken_run)
    s = framework.run_experiment("fig9.4", out_dir=tmp_path / "r")
    text = (tmp_path / "r" / "summary.json").read_text()
    json.loads(text)
    assert "NaN" not in text and "Infinity" not in text
    assert s["metrics"] == {"bad": None, "big": None, "arr": [1.0, None]}
    assert s["notes"]["nonfinite_values"] == {"metrics.arr[1]": "nan", "metrics.bad": "nan", "metrics.big": "inf"}
    assert s["notes"]["nonfinite_claims"] == ["nan claim", "inf claim"]
    assert s["all_claims_pass"] is False
    assert s["claims"][0]["measured"] == 1e300 and s["claims"][1]["measured"] == -1e300


def test_scenario_file_then_overrides(registry, tmp_path):
    _toy("fig9.5")
    f = tmp_path / "sc.toml"
    f.write_text("seed = 9\nnoise = 0.5\n[plant]\ngain = 3.0\n")
    s = framework.run_experiment("fig9.5", out_dir=tmp_path / "r", scenario_file=f, overrides=["noise=0.25"])
    assert s["scenario"]["seed"] == 9 and s["scenario"]["noise"] == 0.25 and s["scenario"]["plant"]["gain"] == 3.0
    # the written scenario.toml can be fed back
    s2 = framework.run_experiment("fig9.5", out_dir=tmp_path / "r2", scenario_file=tmp_path / "r" / "scenario.toml")
    assert s2["scenario"] == s["scenario"] and s2["metrics"] == s["metrics"]


def test_scenario_file_errors_name_file(registry, tmp_path):
    _toy("fig9.6")
    f = tmp_path / "sc.toml"
    f.write_text("[plant]\ngian = 3.0\n")
    with pytest.raises(ConfigError) as e:
        framework.run_experiment("fig9.6", out_dir=tmp_path / "r", scenario_file=f)
    assert "sc.toml" in str(e.value) and "plant.gian" in str(e.value) and "plant.gain" in str(e.value)
    assert not (tmp_path / "r").exists()  # nothing written for a bad scenario


def test_out_dir_default_and_reuse(registry, tmp_path, monkeypatch):
    _toy("fig9.7")
    monkeypatch.chdir(tmp_path)
    s1 = framework.run_experiment("fig9.7")
    s2 = framework.run_experiment("fig9.7")
    p1, p2 = Path(s1["run"]["out_dir"]), Path(s2["run"]["out_dir"])
    assert p1.parent == tmp_path.resolve() / "runs" and p1.name.startswith("fig9.7-")
    assert p1 != p2 and (p1 / "summary.json").exists() and (p2 / "summary.json").exists()
    # an existing non-empty folder given explicitly is reused
    framework.run_experiment("fig9.7", out_dir=p1)
    assert (p1 / "summary.json").exists()
    (tmp_path / "afile").write_text("x")
    with pytest.raises(ConfigError, match="not a directory"):
        framework.run_experiment("fig9.7", out_dir=tmp_path / "afile")


def test_run_must_return_result(registry, tmp_path):
    _toy("fig9.8", run=lambda s, o: {"metrics": {}})
    with pytest.raises(TypeError, match="ExperimentResult"):
        framework.run_experiment("fig9.8", out_dir=tmp_path / "r")


# --------------------------------------------------------------------------- figures


def test_envelope_keeps_spikes_and_limits_points():
    n = 1_000_003
    t = np.arange(n) * 1e-4
    y = np.zeros(n)
    y[123_457] = 5.0
    y[900_001] = -3.0
    tt, yy = figures.envelope(t, y)
    assert len(yy) <= figures.MAX_POINTS
    assert yy.max() == 5.0 and yy.min() == -3.0
    assert np.all(np.diff(tt) >= 0)
    assert tt[np.argmax(yy)] == t[123_457]
    short_t, short_y = figures.envelope(t[:100], y[:100])
    assert len(short_y) == 100


def test_stacked_and_magnified_write_pngs(tmp_path):
    t = np.linspace(0, 2, 50_000)
    x = np.sin(2 * np.pi * t)
    p = figures.stacked(tmp_path / "a" / "stack.png", t, [
        {"ylabel": "position [rad]", "series": [("x", x, None), ("ref", np.cos(t), {"linestyle": "--"})],
         "title": "tracking"},
        {"ylabel": "error [rad]", "series": [("e", x - np.cos(t), {"color": "k"})]},
    ], title="toy figure")
    assert p.exists() and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    q = figures.magnified(tmp_path / "mag.png", t, [("x", x, None)], 0.5, 0.6, "position [rad]", "zoom")
    assert q.exists() and q.stat().st_size > 1000
    with pytest.raises(ValueError, match="shape"):
        figures.stacked(tmp_path / "bad.png", t, [{"ylabel": "y", "series": [("x", x[:10], None)]}])


def test_figures_do_not_open_windows_or_accumulate(tmp_path):
    import matplotlib

    assert matplotlib.get_backend().lower() == "agg" or "matplotlib.pyplot" in sys.modules
    t = np.linspace(0, 1, 200)
    for i in range(5):
        figures.stacked(tmp_path / f"f{i}.png", t, [{"ylabel": "y [m]", "series": [("y", t, None)]}])
    if "matplotlib.pyplot" in sys.modules:
        import matplotlib.pyplot as plt

        assert plt.get_fignums() == []
