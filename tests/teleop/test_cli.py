"""The teleop command line: subcommands, output, exit codes, error messages."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

from common.params import Params, param
from experiments import framework
from experiments.framework import Claim, Experiment, ExperimentResult
from teleop import cli


@dataclasses.dataclass(frozen=True)
class Motor(Params):
    inertia_kgm2: float = param(0.002, unit="kg·m²", min=0, min_exclusive=True, help="rotor inertia")


@dataclasses.dataclass(frozen=True)
class CliScenario(Params):
    error_rad: float = param(0.001, unit="rad", min=0, help="the error the toy 'measures'")
    mode: str = param("position", choices=("position", "force"), help="control mode")
    motor: Motor = param(factory=Motor)


def cli_run(sc: CliScenario, out: Path) -> ExperimentResult:
    (out / "fig.png").write_bytes(b"not really a png")
    return ExperimentResult(metrics={"error_rad": sc.error_rad, "mode": sc.mode}, units={"error_rad": "rad"},
                            claims=[Claim("tracking error", sc.error_rad, "<=", 0.01, "rad")],
                            figures=["fig.png"])


@pytest.fixture
def toys():
    with framework.isolated_registry():
        framework.register(Experiment("fig3.10", "Toy ten", "3.10", CliScenario(), cli_run))
        framework.register(Experiment("fig3.2", "Toy two", "3.2-3.3", CliScenario(), cli_run))
        framework.register(Experiment("fig4.5", "Toy demo", "4.5", CliScenario(), cli_run))
        yield


def test_version(capsys):
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.startswith("teleop ")


def test_no_command_is_usage_error(capsys):
    assert cli.main([]) == 2
    assert "teleop: error:" in capsys.readouterr().err


def test_experiment_list(toys, capsys):
    assert cli.main(["experiment", "list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == ["fig3.2", "fig3.10", "fig4.5"]
    assert lines[0].split()[1] == "3.2-3.3" and lines[0].endswith("Toy two")


def test_run_passing(toys, tmp_path, capsys):
    out = tmp_path / "r"
    assert cli.main(["experiment", "run", "fig3.2", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "PASS  tracking error: measured 0.001 rad <= 0.01 rad" in text
    assert "error_rad = 0.001 rad" in text
    assert text.splitlines()[-1] == f"run folder: {out}"
    s = json.loads((out / "summary.json").read_text())
    assert s["all_claims_pass"] is True and (out / "scenario.toml").exists()


def test_run_failing_claim_exit_1(toys, tmp_path, capsys):
    code = cli.main(["experiment", "run", "fig3.2", "--out", str(tmp_path / "r"), "--set", "error_rad=0.5",
                     "--set", "mode=force"])
    assert code == 1
    text = capsys.readouterr().out
    assert "FAIL  tracking error: measured 0.5 rad <= 0.01 rad" in text
    assert "mode = force" in text
    assert "1 of 1 claims FAILED" in text
    assert text.splitlines()[-1].startswith("run folder: ")


def test_run_relative_out_printed_relative(toys, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["experiment", "run", "fig3.2", "--out", "runs/x"]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == "run folder: runs/x"


@pytest.mark.parametrize("argv, fragment", [
    (["experiment", "run", "fig9.9"], "unknown experiment 'fig9.9'"),
    (["experiment", "run", "fig3.2", "--set", "motor.inertia_kgm=1"], "did you mean 'motor.inertia_kgm2'"),
    (["experiment", "run", "fig3.2", "--set", "error_rad=nan"], "error_rad: must be finite"),
    (["experiment", "run", "fig3.2", "--set", "motor.inertia_kgm2=-1"], "motor.inertia_kgm2: must be > 0 kg·m²"),
    (["experiment", "run", "fig3.2", "--set", "error_rad"], "missing '='"),
    (["experiment", "run", "fig3.2", "--set", "mode=speed"], "'speed' is not one of position, force"),
    (["scenario", "show", "fig3.2", "--set", "nope=1"], "unknown key 'nope'"),
    (["scenario", "keys", "fig99"], "unknown experiment 'fig99'"),
])
def test_config_errors_one_line_exit_2(toys, tmp_path, monkeypatch, capsys, argv, fragment):
    monkeypatch.chdir(tmp_path)
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    err = captured.err
    assert err.startswith("teleop: error: ") and err.count("\n") == 1, err
    assert fragment in err
    assert "Traceback" not in err + captured.out
    assert not (tmp_path / "runs").exists()


def test_bad_scenario_file_names_file_and_line(toys, tmp_path, capsys):
    f = tmp_path / "broken.toml"
    f.write_text("error_rad = 0.1\nmode = \n")
    assert cli.main(["experiment", "run", "fig3.2", "--scenario", str(f), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "broken.toml" in err and "line 2" in err and err.count("\n") == 1
    assert cli.main(["experiment", "run", "fig3.2", "--scenario", str(tmp_path / "missing.toml")]) == 2
    assert "missing.toml: no such file" in capsys.readouterr().err


def test_scenario_file_used(toys, tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text("error_rad = 0.002\n[motor]\ninertia_kgm2 = 0.5\n")
    assert cli.main(["experiment", "run", "fig3.2", "--scenario", str(f), "--out", str(tmp_path / "r")]) == 0
    s = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert s["scenario"]["motor"]["inertia_kgm2"] == 0.5 and s["metrics"]["error_rad"] == 0.002


def test_scenario_keys(toys, capsys):
    assert cli.main(["scenario", "keys", "fig3.2"]) == 0
    out = capsys.readouterr().out
    assert "CliScenario" in out
    lines = out.splitlines()
    i = next(n for n, line in enumerate(lines) if line.startswith("motor.inertia_kgm2"))
    row = " ".join([lines[i]] + [ln.strip() for ln in lines[i + 1:i + 3] if ln.startswith("    ")])  # its block
    assert "kg·m²" in row and "> 0" in row and "rotor inertia" in row
    assert cli.main(["scenario", "keys"]) == 0
    out = capsys.readouterr().out
    assert out.count("CliScenario (experiments fig3.2, fig3.10, fig4.5)") == 1


def test_scenario_show_is_toml(toys, capsys):
    import tomllib

    assert cli.main(["scenario", "show", "fig3.2", "--set", "motor.inertia_kgm2=0.25", "--set", "mode=force"]) == 0
    d = tomllib.loads(capsys.readouterr().out)
    assert d == {"error_rad": 0.001, "mode": "force", "motor": {"inertia_kgm2": 0.25}}


def test_subcommand_help_mentions_units_and_defaults(capsys):
    assert cli.main(["experiment", "run", "--help"]) == 0
    text = capsys.readouterr().out
    assert "--set KEY=VALUE" in text and "--scenario FILE.toml" in text and "--out DIR" in text
    assert "Default: runs/NAME-YYYYmmdd-HHMMSS" in text and "Units" in text
    for argv in (["experiment", "--help"], ["experiment", "list", "--help"], ["scenario", "keys", "--help"],
                 ["scenario", "show", "--help"], ["demo", "--help"]):
        assert cli.main(argv) == 0
        assert "usage: teleop" in capsys.readouterr().out


def test_installed_console_script_help():
    exe = Path(sys.executable).parent / "teleop"
    if not exe.exists():
        pytest.skip("teleop console script not installed next to this interpreter")
    p = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    for word in ("experiment", "scenario", "demo", "--version"):
        assert word in p.stdout
    p = subprocess.run([str(exe), "experiment", "run"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "teleop experiment run: error:" in p.stderr and "Traceback" not in p.stderr


def test_summary_values_print_with_their_units_or_none():
    """A ratio (unit "1") or a yes/no prints bare, a share per mode as words, a physical value with its unit
    (issue 12: "Dimensionless values print with unit '1'; mode_fraction prints as a raw dict")."""
    import contextlib
    import io
    summary = {"experiment": "x", "title": "t", "thesis_figures": "-", "claims": [
        {"claim": "share", "measured": 0.25, "op": "<=", "bound": 0.5, "unit": "1", "pass": True}],
        "metrics": {"ratio": 0.5, "stable": True, "peak": 0.03, "mode_fraction": {"position": 0.4, "force+": 0.6}},
        "units": {"ratio": "1", "stable": "bool", "peak": "N·m"}, "figures": [], "notes": {},
        "run": {"out_dir": "/tmp/x"}}
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        cli._print_summary(summary)
    out = buf.getvalue()
    assert "measured 0.25 <= 0.5\n" in out
    assert "  ratio = 0.5\n" in out and "  stable = true\n" in out and "  peak = 0.03 N·m\n" in out
    assert "  mode_fraction = position 0.4, force+ 0.6\n" in out


def test_scenario_keys_of_the_demo_fit_an_80_column_terminal(capsys, monkeypatch):
    """'teleop demo --help' points to 'teleop scenario keys NAME': the demo is a name it knows, and the
    reference fits the terminal (it was 423-602 columns wide)."""
    from teleop import cli
    monkeypatch.setenv("COLUMNS", "80")
    assert cli.main(["scenario", "keys", "demo"]) == 0
    out = capsys.readouterr().out
    assert "slave.force_limit = 0.03" in out and "slave.drive.trip_speed_rad_s = 30.0" in out
    assert max(len(line) for line in out.splitlines()) <= 80
