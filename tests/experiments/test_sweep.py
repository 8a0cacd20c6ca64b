"""The delay sweep (experiments/sweep.py) and ``teleop sweep``: grid, seeds, files, determinism, failures.

Runs are short (0.5 s) with the operator's push-hold-retract compressed into them, so that the slave reaches
the wall and the lossy runs' random numbers matter; the hold window is moved into the run accordingly.
"""

import contextlib
import csv
import dataclasses
import io
import json
import math
import os
import tomllib

import pytest

from common.config import apply_overrides, merge
from experiments import lockstep, sweep
from link.scenario import BilateralScenario
from link.model import LinkParams
from teleop import cli

SHORT = ["duration_s=0.5", "hold_window_s=[0.3, 0.4]",
         "master.hand.intent.times_s=[0.0, 0.02, 0.25, 0.35, 0.45, 0.5]",
         "master.hand.intent.values=[0.0, 0.0, 1.25, 1.25, 0.0, 0.0]"]
ARCHS, DELAYS, LOSSES = ["a", "c"], [0.0, 5.0], [0.0, 0.2]
GRID = {(a, d, x) for a in ARCHS for d in DELAYS for x in LOSSES}
VOLATILE = {"wall_time_s"}


def short_base() -> BilateralScenario:
    return apply_overrides(BilateralScenario(), SHORT)


def strip(recs):
    return [{k: v for k, v in r.items() if k not in VOLATILE} for r in recs]


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """One in-process CLI sweep (grid with a duplicate and unsorted values) and its printed output."""
    out = tmp_path_factory.mktemp("sweep") / "run"
    argv = ["sweep", "--arch", "a,c,a", "--delay-ms", "5,0", "--loss", "0,0.2,0.0", "--workers", "1",
            "--out", str(out), "--no-progress"]
    for s in SHORT:
        argv += ["--set", s]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = cli.main(argv)
    return code, buf.getvalue(), out


def _strict_json(path):
    def bad(c):
        raise AssertionError(f"{path.name}: non-JSON constant {c}")
    return json.loads(path.read_text(encoding="utf-8"), parse_constant=bad)


def test_cli_writes_every_file(cli_run):
    code, text, out = cli_run
    assert code == 0
    assert text.splitlines()[-1] == f"run folder: {cli._display_path(str(out))}"
    assert "stability boundary" in text
    recs = _strict_json(out / "results.json")
    meta = _strict_json(out / "sweep.json")
    for k in ("grid", "workers", "elapsed_s", "commit", "versions", "units", "seed_rule"):
        assert k in meta
    assert meta["workers"] == 1 and meta["n_runs"] == len(GRID)
    assert meta["grid"] == {"archs": ARCHS, "delays_ms": DELAYS, "losses": LOSSES}
    # scenario.toml is the base scenario as run: it loads back into the same scenario
    data = tomllib.loads((out / "scenario.toml").read_text(encoding="utf-8"))
    assert merge(BilateralScenario(), data) == short_base()
    metric_keys = [k for k in recs[0] if k not in sweep.POINT_COLUMNS + sweep.TAIL_COLUMNS]
    assert metric_keys and "stable" in metric_keys
    # one PNG per metric that varies across the runs; the constant ones (the force limit, ...) are stated in
    # report.md instead of drawn as flat lines
    varies = {k for k in metric_keys if len({json.dumps(r[k]) for r in recs}) > 1}
    assert "force_limit" in metric_keys and "force_limit" not in varies and "rms_position_error" in varies
    assert (out / "overview.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for k in metric_keys:     # by default (--plots key): the headline metrics that vary
        if k in varies and k in sweep.KEY_METRICS:
            assert (out / f"{k}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        else:
            assert not (out / f"{k}.png").exists(), k
    report = (out / "report.md").read_text(encoding="utf-8")
    assert "![The architectures at a glance" in report
    assert "## The same in every run (not plotted)" in report and "`force_limit` = 30 mN·m" in report
    assert "Stability boundary" in report and "[mrad]" in report and "on 1 worker" in report
    for a in ARCHS:
        assert f"## Architecture {a}" in report


def test_plots_all_draws_every_metric_that_varies(cli_run, tmp_path):
    _, _, out = cli_run
    recs, meta = _strict_json(out / "results.json"), _strict_json(out / "sweep.json")
    sweep.write_outputs(tmp_path, short_base(), recs, meta, plots="all")
    metric_keys = [k for k in recs[0] if k not in sweep.POINT_COLUMNS + sweep.TAIL_COLUMNS]
    varies = {k for k in metric_keys if len({json.dumps(r[k]) for r in recs}) > 1}
    assert varies - set(sweep.KEY_METRICS), "the grid must vary some diagnostic, or this sees nothing"
    for k in metric_keys:
        assert (tmp_path / f"{k}.png").exists() == (k in varies), k
    with pytest.raises(sweep.ConfigError, match="plots"):
        sweep.write_outputs(tmp_path, short_base(), recs, meta, plots="some")


def test_results_cover_the_grid_with_finite_metrics(cli_run):
    _, _, out = cli_run
    recs = _strict_json(out / "results.json")
    keys = [(r["arch"], r["delay_ms"], r["loss"]) for r in recs]
    assert len(keys) == len(set(keys)) and set(keys) == GRID
    m, _ = lockstep.metrics(short_base(), lockstep.run(dataclasses.replace(short_base(), duration_s=0.01)))
    for r in recs:
        assert r["duration_s"] == 0.5 and r["error"] is None
        assert set(m) <= set(r)                      # every metric lockstep.metrics returns
        for k in m:
            assert r[k] is not None and (isinstance(r[k], bool) or math.isfinite(r[k])), (k, r)
    # the run reached the wall: the short scenario is not trivial
    assert max(r["peak_slave_force"] for r in recs) > 0.01


def _parse_cell(s):
    if s == "":
        return None
    if s in ("true", "false"):
        return s == "true"
    for conv in (int, float):
        try:
            return conv(s)
        except ValueError:
            pass
    return s


def test_csv_matches_json(cli_run):
    _, _, out = cli_run
    recs = _strict_json(out / "results.json")
    rows = list(csv.DictReader(io.StringIO((out / "results.csv").read_text(encoding="utf-8"))))
    assert len(rows) == len(recs)
    for row, rec in zip(rows, recs):
        assert list(row) == list(rec)
        for k in rec:
            assert _parse_cell(row[k]) == rec[k], k


def test_seeds_distinct_and_a_point_reruns_alone(cli_run):
    _, _, out = cli_run
    recs = _strict_json(out / "results.json")
    seeds = [r["seed"] for r in recs]
    assert len(set(seeds)) == len(seeds)
    # a point's seed depends on the base seed and the point only, not on the rest of the grid
    alone = sweep.grid_points(short_base(), ["c"], [5.0], [0.2])
    in_grid = next(r["seed"] for r in recs if (r["arch"], r["delay_ms"], r["loss"]) == ("c", 5.0, 0.2))
    assert [p[4] for p in alone] == [in_grid]
    other = dataclasses.replace(short_base(), seed=2)
    assert not set(seeds) & {p[4] for p in sweep.grid_points(other, ARCHS, DELAYS, LOSSES)}
    # re-run one lossy point by hand, straight through the lockstep runner: the same metrics
    r = next(r for r in recs if r["arch"] == "a" and r["delay_ms"] == 5.0 and r["loss"] == 0.2)
    link = LinkParams(delay_ms=5.0, loss_prob=0.2)
    sc = dataclasses.replace(short_base(), arch="a", seed=r["seed"], to_slave=link, to_master=link)
    m, _ = lockstep.metrics(sc, lockstep.run(sc))
    for k, v in m.items():
        assert r[k] == v, k


def test_two_workers_give_the_same_results(cli_run, tmp_path):
    _, _, out = cli_run
    one = _strict_json(out / "results.json")
    two = sweep.run_sweep(short_base(), ARCHS, DELAYS, LOSSES, workers=2, out_dir=tmp_path / "w2", progress=False,
                          plots=False)
    assert strip(two) == strip(one)
    assert strip(_strict_json(tmp_path / "w2" / "results.json")) == strip(one)
    assert _strict_json(tmp_path / "w2" / "sweep.json")["workers"] == 2


def test_spawned_workers_give_the_same_results(monkeypatch):
    """The fallback start method (no fork: macOS, Windows, a threaded caller) gives the same records."""
    base = apply_overrides(short_base(), ["duration_s=0.3"])
    grid = (["a", "b"], [0.0, 5.0], [0.2])
    here = sweep.run_sweep(base, *grid, workers=1, progress=False)
    monkeypatch.setattr(sweep, "start_method", lambda: "spawn")
    assert strip(sweep.run_sweep(base, *grid, workers=2, progress=False)) == strip(here)


@pytest.mark.parametrize("argv, needle", [
    (["--set", "slave.nonsense_key=1"], "nonsense_key"),
    (["--arch", "a,x"], "'x'"),
    (["--delay-ms", "0,soon"], "'soon'"),
    (["--loss", "1.5"], "1.5"),
    (["--delay-ms", "0,1e6"], "delay_ms"),
    (["--workers", "0"], "--workers"),
    (["--vary", "master.hand.stiffness"], "KEY=V1,V2"),
    (["--vary", "master.hand.stiffness="], "at least one value"),
    (["--vary", "master.hand.stifness=0.1"], "stifness"),
    (["--vary", "master.hand.stiffness=-1"], "master.hand.stiffness"),
    (["--vary", "miss.fraction=0.9"], "miss.fraction"),
    (["--vary", "miss.often=0.1"], "miss.often"),
    (["--vary", "link.delay_ms=5"], "--delay-ms"),
    (["--vary", "arch=a"], "--arch"),
    (["--vary", "operator.approach_speed_rad_s=0"], "(0, 20]"),
    (["--vary", "operator.approach_speed_rad_s=0.01"], "lengthen duration_s"),
    (["--vary", "operator.pace=1"], "operator.approach_speed_rad_s"),
    (["--vary", "node.exchange_every=1", "--vary", "node.exchange_every=2"], "given twice"),
])
def test_bad_arguments_exit_2_naming_them(argv, needle, tmp_path, capsys):
    out = tmp_path / "never"
    assert cli.main(["sweep", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("teleop: error: ") and needle in err[0]
    assert not out.exists()                            # nothing ran, no folder


def test_failing_run_is_recorded_not_fatal(monkeypatch, tmp_path):
    real = sweep._simulate

    def flaky(sc):
        if sc.arch == "c" and sc.to_slave.delay_ms == 5.0 and sc.to_master.loss_prob == 0.2:
            raise RuntimeError("solver exploded")
        return real(sc)

    monkeypatch.setattr(sweep, "_simulate", flaky)
    base = apply_overrides(short_base(), ["duration_s=0.05"])
    recs = sweep.run_sweep(base, ARCHS, DELAYS, LOSSES, workers=1, out_dir=tmp_path / "r", progress=False,
                           plots=False)
    assert len(recs) == len(GRID)
    bad = [r for r in recs if r["error"]]
    assert len(bad) == 1 and bad[0]["arch"] == "c" and bad[0]["delay_ms"] == 5.0 and bad[0]["loss"] == 0.2
    assert bad[0]["stable"] is False and "solver exploded" in bad[0]["error"]
    assert bad[0]["rms_position_error"] is None          # no value, but the column exists
    assert all(r["stable"] is True for r in recs if not r["error"])
    report = (tmp_path / "r" / "report.md").read_text(encoding="utf-8")
    assert "## Failed runs" in report and "solver exploded" in report
    assert json.loads((tmp_path / "r" / "sweep.json").read_text())["n_failed"] == 1


def test_impossible_scenario_is_rejected_before_any_run(tmp_path, capsys):
    """A link period that differs from the control period is a configuration error: exit 2, nothing run."""
    out = tmp_path / "r"
    code = cli.main(["sweep", "--arch", "b", "--delay-ms", "0,1", "--loss", "0", "--set", "duration_s=0.05",
                     "--set", "to_master.dt_s=2e-4", "--workers", "2", "--out", str(out), "--no-progress"])
    assert code == 2
    assert "to_master.dt_s" in capsys.readouterr().err
    assert not (out / "results.json").exists()


@pytest.mark.skipif(sweep.start_method() != "fork", reason="needs forked workers to inherit the patched runner")
def test_dead_worker_does_not_kill_the_sweep(monkeypatch, tmp_path):
    def crash(sc):
        if sc.arch == "c":
            os._exit(3)                                  # a crash below Python: the worker process is gone
        return {"rms_position_error": 0.0, "stable": True}, {"rms_position_error": "rad"}

    monkeypatch.setattr(sweep, "_simulate", crash)
    recs = sweep.run_sweep(short_base(), ["a", "c"], [0, 1, 2, 3], [0], workers=2, out_dir=tmp_path / "r",
                           progress=False)
    assert len(recs) == 8 and [r["arch"] for r in recs] == ["a"] * 4 + ["c"] * 4
    for r in recs[4:]:
        assert r["stable"] is False and "BrokenProcessPool" in r["error"]
    assert all(r["stable"] is True or "BrokenProcessPool" in r["error"] for r in recs[:4])
    assert (tmp_path / "r" / "report.md").exists() and (tmp_path / "r" / "stable.png").exists()


def test_report_names_the_stability_boundary(monkeypatch, tmp_path):
    def fake(sc):
        d, x = sc.to_slave.delay_ms, sc.to_slave.loss_prob
        stable = sc.arch == "c" or d < (20.0 if x == 0 else 10.0) or (sc.arch == "b" and d == 100.0)
        return {"rms_position_error": d * 1e-4, "peak_slave_force": 0.02, "stable": stable}, \
            {"rms_position_error": "rad", "peak_slave_force": "N·m", "stable": "bool"}

    monkeypatch.setattr(sweep, "_simulate", fake)
    recs = sweep.run_sweep(BilateralScenario(), ["a", "b", "c"], [0, 5, 10, 20, 100], [0, 0.1], workers=1,
                           out_dir=tmp_path / "r", progress=False, plots=False)
    report = (tmp_path / "r" / "report.md").read_text(encoding="utf-8")
    assert "| a (force-position) | 20 ms | 10 ms |" in report
    assert ("| b (force-hybrid reflex) | 20 ms (not monotonic: not stable at 20 ms) "
            "| 10 ms (not monotonic: not stable at 10, 20 ms) |") in report
    assert "| c (task-based) | stable throughout | stable throughout |" in report
    assert "### a, loss 0.1: stability boundary 10 ms" in report
    assert "rms_position_error [mrad]" in report and "peak_slave_force [mN·m]" in report
    table = sweep.summary_table(recs)
    assert [line.split()[:3] for line in table.splitlines()[2:]] == [["a", "20", "ms"], ["b", "20", "ms*"],
                                                                      ["c", "-", "-"]]


def test_progress_bar_tty_and_log(monkeypatch):
    log = io.StringIO()
    p = sweep.Progress(40, stream=log)
    for _ in range(40):
        p.update()
    lines = log.getvalue().splitlines()
    assert len(lines) == 10 and lines[-1].split()[2] == "40/40" and "ETA" in lines[0]

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty = Tty()
    p = sweep.Progress(3, stream=tty)
    for _ in range(3):
        p.update()
    text = tty.getvalue()
    assert text.count("\r") == 4 and text.endswith("3/3 100% elapsed 0:00 ETA 0:00\n")


def test_cli_default_grid_is_the_modules():
    args = cli.build_parser().parse_args(["sweep"])
    assert args.arch.split(",") == list(sweep.DEFAULT_ARCHS)
    assert [float(v) for v in args.delay_ms.split(",")] == list(sweep.DEFAULT_DELAYS_MS)
    assert [float(v) for v in args.loss.split(",")] == list(sweep.DEFAULT_LOSSES)
    assert sweep.DEFAULT_DELAYS_MS == (0, 1, 5, 10, 20, 50, 100, 200, 500)
    assert sweep.DEFAULT_LOSSES == (0, 0.1, 0.3)


# ------------------------------------------------------------------------------------ --vary dimensions
VARY = [("master.hand.stiffness", ("0.05", "0.5")), ("miss.fraction", ("0", "0.2")), ("miss.run_ms", ("3",))]


@pytest.fixture(scope="module")
def vary_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "vary"
    argv = ["sweep", "--arch", "b", "--delay-ms", "0,5", "--loss", "0", "--workers", "1", "--out", str(out),
            "--no-progress"]
    for s_ in SHORT:
        argv += ["--set", s_]
    for k, vals in VARY:
        argv += ["--vary", f"{k}={','.join(vals)}"]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = cli.main(argv)
    assert code == 0
    return buf.getvalue(), out


def test_vary_adds_a_column_per_key_and_covers_the_product(vary_run):
    text, out = vary_run
    recs = _strict_json(out / "results.json")
    assert len(recs) == 2 * 2 * 2 * 1
    cols = list(recs[0])
    assert cols[:6] == ["arch", "delay_ms", "loss", "master.hand.stiffness", "miss.fraction", "miss.run_ms"]
    got = {(r["delay_ms"], r["master.hand.stiffness"], r["miss.fraction"], r["miss.run_ms"]) for r in recs}
    assert got == {(d, k, f, 3) for d in (0.0, 5.0) for k in (0.05, 0.5) for f in (0, 0.2)}
    assert len({r["seed"] for r in recs}) == len(recs)
    meta = _strict_json(out / "sweep.json")
    assert meta["grid"]["vary"] == [{"key": "master.hand.stiffness", "values": [0.05, 0.5]},
                                    {"key": "miss.fraction", "values": [0, 0.2]},
                                    {"key": "miss.run_ms", "values": [3]}]
    report = (out / "report.md").read_text(encoding="utf-8")
    assert "master.hand.stiffness=0.05, miss.fraction=0.2, miss.run_ms=3" in report
    assert "x master.hand.stiffness 0.05, 0.5" in report
    assert "master.hand.stiffness=0.5, miss.fraction=0, miss.run_ms=3" in text     # the console table


def test_a_varied_point_reruns_alone_through_the_python_node_loop(vary_run):
    """Oracles outside the sweep: the scenario key set by hand (apply_overrides), the missed ticks as the
    lockstep Python node loop handles them (experiments.lockstep.run_nodes, not the compiled loop the sweep
    uses), and metrics() on that: equal to the sweep's record. A stiffness or miss pattern that did not reach
    the run would show here, since the four cases differ (checked)."""
    _, out = vary_run
    recs = _strict_json(out / "results.json")
    for r in recs:
        if r["delay_ms"] != 5.0:
            continue
        base = apply_overrides(short_base(), [f"master.hand.stiffness={r['master.hand.stiffness']!r}"])
        link = LinkParams(delay_ms=5.0, loss_prob=0.0)
        sc = dataclasses.replace(base, arch="b", seed=r["seed"], to_slave=link, to_master=link)
        n = int(round(sc.duration_s / sc.dt_s))
        mm = ms = None
        if r["miss.fraction"]:
            mm = lockstep.miss_pattern(n, 0.2, (1, 30), seed=2 * r["seed"] + 101)
            ms = lockstep.miss_pattern(n, 0.2, (1, 30), seed=2 * r["seed"] + 102)
            assert 0.1 < mm.mean() < 0.3 and mm.any() and not (mm == ms).all()
        m, _ = lockstep.metrics(sc, lockstep.run_nodes(sc, mm, ms))
        for k, v in m.items():
            assert r[k] == (None if isinstance(v, float) and not math.isfinite(v) else v), (r["seed"], k)
    at5 = [r for r in recs if r["delay_ms"] == 5.0]
    assert len({(r["rms_position_error"], r["peak_slave_force"]) for r in at5}) == 4


def test_without_vary_the_seeds_and_columns_stay_as_before():
    """A grid without --vary keeps the seed rule of earlier sweeps (results stay comparable)."""
    import hashlib

    text = "1|b|20.0|0.1"
    want = int.from_bytes(hashlib.blake2b(text.encode(), digest_size=8).digest(), "big") % 2 ** 31
    assert sweep.point_seed(1, "b", 20.0, 0.1) == want
    assert sweep.point_seed(1, "b", 20.0, 0.1, (("miss.fraction", "0.1"),)) != want


@pytest.mark.parametrize("speed", [0.25, 2.0])
def test_approach_speed_moves_the_first_contact_as_kinematics_say(speed):
    """The default push: the intent rises from 0 to 1.25 rad starting at 1 s; the wall is at 1 rad. At
    ``speed`` rad/s the intent reaches the wall at 1 + 1/speed s; the master follows through the hand's spring
    and the slave through the link, so the slave touches the wall a little after that and before the intent
    would at half the speed (closed form, not the code under test). The slave may lead the intent by up to
    two encoder counts (2000 counts a turn: the position loop closes on the encoder), hence the lower bound."""
    base = dataclasses.replace(BilateralScenario(), duration_s=14.0)     # room for the slow approach's intent
    sc = sweep.point_scenario(base, "b", 0.0, 0.0, case=(("operator.approach_speed_rad_s", repr(speed)),))
    rec = lockstep.run(dataclasses.replace(sc, duration_s=1.0 + 2.0 / speed + 0.5))
    touch = rec["t"][int((rec["f_s"] > 0).argmax())]
    assert (rec["f_s"] > 0).any()
    count = 2 * math.pi / 2000
    assert 1.0 + (1.0 - 2 * count) / speed <= touch <= 1.0 + 1.0 / speed + 0.5 * (1.0 / speed) + 0.1, touch


# ---- results kept as runs finish, Ctrl-C, --resume


def _interrupt_after(monkeypatch, n_runs: int) -> None:
    """Ctrl-C during the run after ``n_runs`` finished ones (in-process sweep: workers=1)."""
    real = sweep._run_point
    calls = {"n": 0}

    def run(task):
        if calls["n"] == n_runs:
            raise KeyboardInterrupt
        calls["n"] += 1
        return real(task)

    monkeypatch.setattr(sweep, "_run_point", run)


def test_ctrl_c_keeps_the_finished_runs_and_resume_equals_an_uninterrupted_sweep(cli_run, monkeypatch, tmp_path):
    _, _, full_dir = cli_run                       # the oracle: the same grid, never interrupted
    full = strip(_strict_json(full_dir / "results.json"))
    out = tmp_path / "cut"
    _interrupt_after(monkeypatch, 3)
    with pytest.raises(sweep.SweepInterrupted) as exc:
        sweep.run_sweep(short_base(), ARCHS, DELAYS, LOSSES, workers=1, out_dir=out, progress=False, plots=False)
    assert (exc.value.done, exc.value.total) == (3, len(full))
    kept = _strict_json(out / "results.json")
    assert strip(kept) == full[:3]                 # written at Ctrl-C, in grid order
    assert len((out / sweep.JOURNAL_FILE).read_text().splitlines()) == 3
    meta = _strict_json(out / "sweep.json")
    assert meta["interrupted"] == {"runs_done": 3, "runs_planned": len(full)}
    assert "Interrupted: 3 of 8 runs" in (out / "report.md").read_text()
    monkeypatch.undo()
    calls = []
    real = sweep._run_point
    monkeypatch.setattr(sweep, "_run_point", lambda t: calls.append(t[0]) or real(t))
    recs, warnings = sweep.resume_sweep(out, workers=1, progress=False, plots=False)
    assert warnings == [] and sorted(calls) == list(range(3, len(full)))   # only the missing ones ran
    assert strip(recs) == full and strip(_strict_json(out / "results.json")) == full
    meta = _strict_json(out / "sweep.json")
    assert "interrupted" not in meta and meta["resumed"] == {"runs_kept": 3, "runs_run": len(full) - 3}
    calls.clear()                                  # a complete sweep resumed runs nothing again
    assert strip(sweep.resume_sweep(out, workers=1, progress=False, plots=False)[0]) == full and calls == []


def test_a_torn_last_line_is_run_again_and_a_bad_journal_or_plan_is_refused(monkeypatch, tmp_path):
    base = apply_overrides(short_base(), ["duration_s=0.3"])
    out = tmp_path / "s"
    _interrupt_after(monkeypatch, 2)
    with pytest.raises(sweep.SweepInterrupted):
        sweep.run_sweep(base, ["b"], [0.0, 5.0], [0.0, 0.2], workers=1, out_dir=out, progress=False, plots=False)
    monkeypatch.undo()
    journal = out / sweep.JOURNAL_FILE
    good = journal.read_text()
    journal.write_text(good + good.splitlines()[0][:40])          # killed while writing a third line
    recs, warnings = sweep.resume_sweep(out, workers=1, progress=False, plots=False)
    assert len(recs) == 4 and len(warnings) == 1 and "line 3 is incomplete" in warnings[0]
    lines = good.splitlines()
    journal.write_text(lines[0][:40] + "\n" + lines[1] + "\n")     # a torn line that is not the last
    with pytest.raises(sweep.ConfigError, match=r"runs.jsonl: line 1"):
        sweep.read_resume(out)
    row = json.loads(lines[0])
    row["point"][4] += 1                                            # a run that is not the plan's point
    journal.write_text(json.dumps(row) + "\n")
    with pytest.raises(sweep.ConfigError, match=r"line 1: run 0 is not the plan's point 0"):
        sweep.read_resume(out)
    (out / sweep.PLAN_FILE).unlink()
    with pytest.raises(sweep.ConfigError, match=r"no sweep-plan.json"):
        sweep.read_resume(out)


@pytest.mark.parametrize("extra, needle", [(["--arch", "b"], "drop --arch"),
                                           (["--set", "duration_s=1"], "drop --set"),
                                           (["--out", "elsewhere"], "drop --out")])
def test_resume_refuses_grid_flags_with_one_line(extra, needle, tmp_path, capsys):
    assert cli.main(["sweep", "--resume", str(tmp_path), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]
    assert cli.main(["sweep", "--resume", str(tmp_path / "nothing")]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_a_real_ctrl_c_on_the_command_line_keeps_runs_and_resume_finishes(tmp_path):
    """The user's path: ``teleop sweep`` with 2 workers, SIGINT from the terminal mid-sweep -> exit 130, one
    line naming the resume command, the finished runs on disk; ``--resume`` then gives the same results.json
    as the same sweep run in one go."""
    import signal
    import subprocess
    import sys
    import time
    grid = ["--arch", "b,c", "--delay-ms", "0,5,20", "--loss", "0,0.2", "--workers", "2", "--no-progress"]
    sets = [a for s in SHORT for a in ("--set", s)]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    out = tmp_path / "cut"
    p = subprocess.Popen([sys.executable, "-m", "teleop.cli", "sweep", *grid, *sets, "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    journal = out / sweep.JOURNAL_FILE
    t_end = time.monotonic() + 120
    while time.monotonic() < t_end and p.poll() is None:
        if journal.exists() and len(journal.read_text().splitlines()) >= 2:
            break
        time.sleep(0.02)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    n_kept = len(journal.read_text().splitlines())
    assert p.returncode == 130, err
    assert f"interrupted after {n_kept} of 12 runs" in err and "teleop sweep --resume" in err, err
    assert 2 <= n_kept < 12 and len(_strict_json(out / "results.json")) == n_kept
    r = subprocess.run([sys.executable, "-m", "teleop.cli", "sweep", "--resume", str(out), "--workers", "2",
                        "--no-progress"], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"({n_kept} kept from before, {12 - n_kept} run now)" in r.stdout
    whole = sweep.run_sweep(apply_overrides(BilateralScenario(), SHORT), ["b", "c"], [0.0, 5.0, 20.0], [0.0, 0.2],
                            workers=1, progress=False, plots=False)
    assert strip(_strict_json(out / "results.json")) == strip(whole)
