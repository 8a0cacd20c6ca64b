"""``teleop tune`` (experiments/tune.py): the search runs the sweep over space x candidates, ranks by failing runs
first, keeps the default beside the candidates, writes what it tried and why, and resumes.

The oracle for the ranking is the sweep's own records (each candidate's runs, read back from its folder) and a
constructed case whose answer is known from another mechanism: a drive that trips in every run.
"""

import json

import pytest

from common.config import ConfigError, apply_overrides
from experiments import tune
from link.scenario import BilateralScenario

SHORT = ["duration_s=0.5", "hold_window_s=[0.3, 0.4]",
         "master.hand.intent.times_s=[0.0, 0.02, 0.25, 0.35, 0.45, 0.5]",
         "master.hand.intent.values=[0.0, 0.0, 1.25, 1.25, 0.0, 0.0]"]


@pytest.fixture(scope="module")
def tuned(tmp_path_factory, run_cli):
    out = tmp_path_factory.mktemp("tune") / "t"
    argv = ["tune", "--arch", "b", "--delay-ms", "0,20", "--loss", "0", "--vary", "master.hand.stiffness=0.2,0.5",
            "--param", "slave.force_limit=0.01,0.05", "--max-peak-ratio", "1.1", "--workers", "2",
            "--out", str(out), "--no-progress"]
    for s in SHORT:
        argv += ["--set", s]
    code, stdout, err = run_cli(argv)
    assert code == 0, err
    return out, stdout


def test_every_candidate_over_the_whole_space_and_the_default_beside_them(tuned):
    out, stdout = tuned
    doc = json.loads((out / "tune.json").read_text())
    assert [p["key"] for p in doc["params"]] == ["slave.force_limit"]
    assert doc["params"][0]["values"] == [0.03, 0.01, 0.05]          # the default (0.03) added, first
    assert doc["default"] == {"slave.force_limit": 0.03}
    assert doc["runs"] == 3 * 2 * 2 and len(doc["candidates"]) == 3
    assert all(c["runs"] == 4 for c in doc["candidates"])
    results = json.loads((out / "sweep" / "results.json").read_text())
    for c in doc["candidates"]:                                       # scores are the sweep's records'
        rs = [r for r in results if r["slave.force_limit"] == c["params"]["slave.force_limit"]]
        assert c["max_position_error"] == pytest.approx(max(r["max_position_error"] for r in rs))
        assert c["worst_peak_ratio"] == pytest.approx(max(r["peak_slave_force"] / r["force_limit"] for r in rs))
        fails = sum(1 for r in rs if not r["stable"] or r["peak_slave_force"] > 1.1 * r["force_limit"])
        assert c["failing"] == fails
    assert [c["rank"] for c in doc["candidates"]] == [1, 2, 3]
    keys = [(c["failing"], c["max_position_error"]) for c in doc["candidates"]]
    assert keys == sorted(keys)
    assert doc["set"] == [f"slave.force_limit={doc['chosen']['slave.force_limit']!r}"]
    md = (out / "tune.md").read_text()
    assert "| rank | slave.force_limit | failing |" in md and "default" in md and doc["why"] in md
    assert "tune folder:" in stdout and "Set it with: `--set slave.force_limit=" in stdout


def test_a_candidate_known_to_fail_everywhere_ranks_last(tmp_path):
    """The constructed case: a slave drive that trips at 0.3 rad/s (below every approach here) trips in every
    run, and a tripped run is unstable (experiments/verdict.py), so that candidate fails all its runs and the
    default (30 rad/s) ranks above it, staying the choice."""
    base = BilateralScenario()          # the default 10 s push-hold-retract, where b is stable at these links
    doc = tune.tune(base, "b", [("slave.drive.trip_speed_rad_s", ("0.3",))], [0.0, 20.0], [0.0, 0.2],
                    out_dir=tmp_path / "t", workers=2, progress=False)
    first, last = doc["candidates"]
    assert last["params"] == {"slave.drive.trip_speed_rad_s": 0.3}
    assert last["failing"] == last["runs"] == 4
    assert first["params"] == doc["default"] and first["failing"] == 0
    assert doc["why"].startswith("the default stays: 0 failing of 4 runs")


def test_resume_scores_the_same(tuned, tmp_path, run_cli):
    import shutil

    out, _ = tuned
    copy = tmp_path / "t"
    shutil.copytree(out, copy)
    journal = copy / "sweep" / "runs.jsonl"
    lines = journal.read_text().splitlines()
    journal.write_text("\n".join(lines[:5]) + "\n")                   # as if interrupted after 5 runs
    code, stdout, err = run_cli(["tune", "--resume", str(copy), "--no-progress", "--workers", "1"])
    assert code == 0, err
    a = json.loads((out / "tune.json").read_text())
    b = json.loads((copy / "tune.json").read_text())
    strip = lambda d: [{k: v for k, v in c.items()} for c in d["candidates"]]   # noqa: E731
    assert strip(a) == strip(b) and a["chosen"] == b["chosen"]


@pytest.mark.parametrize("argv,msg", [
    (["tune", "--param", "task.c_per_s=1"], "give --arch and at least one --param"),
    (["tune", "--arch", "b"], "give --arch and at least one --param"),
    (["tune", "--arch", "z", "--param", "task.c_per_s=1"], "'z' is not an architecture"),
    (["tune", "--arch", "b", "--param", "slave.nosuch=1"], "slave.nosuch"),
    (["tune", "--arch", "b", "--param", "slave.position_law.slope.kind=first"], "a tune searches numbers"),
    (["tune", "--arch", "b", "--param", "slave.force_limit=0.02", "--vary", "slave.force_limit=0.03"],
     "both a --param and a --vary"),
    (["tune", "--resume", "/nonexistent-tune", "--arch", "b"], "drop --arch"),
    (["tune", "--arch", "b", "--param", "slave.force_limit=0.02", "--max-peak-ratio", "0.5"], "--max-peak-ratio"),
])
def test_bad_input_is_named(argv, msg, tmp_path, run_cli):
    code, _, err = run_cli(argv + ["--out", str(tmp_path / "o")] if "--resume" not in argv else argv)
    assert code == 2 and msg in err, err


def test_resume_of_a_folder_that_is_not_a_tune(tmp_path):
    with pytest.raises(ConfigError, match="not a tune folder"):
        tune.resume(tmp_path)
