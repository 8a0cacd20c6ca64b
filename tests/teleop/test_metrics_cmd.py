"""``teleop metrics MASTER_DIR SLAVE_DIR``: bilateral metrics of two side folders made apart.

The oracle is the lockstep runner's own metrics of the same run (:func:`experiments.lockstep.metrics` on the
records of :func:`experiments.lockstep.run_nodes`): the run is written out as the two processes write their
folders (each side's ticks, its own true signals, its summary with the epochs they exchanged), with the
sides' tick ranges cut differently as a late start and an early end cut them, and the command must find the
metrics of the shared ticks. Then: a real demo's folders give the demo's own metrics.json, and every folder
that does not fit is one line and exit 2.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from common.config import apply_overrides, dump_toml, to_dict
from experiments.lockstep import metrics, run_nodes
from link.scenario import BilateralScenario
from teleop import cli

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
M_EPOCH, S_EPOCH = 1111, 2222


def _write_side(folder, role, sc, rec, ticks, epoch, peer_epoch, faults=()):
    folder.mkdir(parents=True)
    x, f, u = (rec["x_m"], rec["f_m"], rec["u_m"]) if role == "master" else (rec["x_s"], rec["f_s"], rec["u_s"])
    n = len(ticks)
    np.savez(folder / "records.npz", **{
        "tick": ticks, "position/true": x[ticks], "force/true": f[ticks], "control/u": u[ticks],
        "control/mode": rec["mode"][ticks] if role == "slave" else np.zeros(n)})
    (folder / "scenario.toml").write_text(dump_toml(to_dict(sc)))
    (folder / "summary.json").write_text(json.dumps({
        "side": role, "epoch": epoch, "handshake": {"peer_epoch": peer_epoch},
        "ticks_planned": len(rec["t"]), "faults": list(faults)}))


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    sc = apply_overrides(BilateralScenario(), ["duration_s=6.0", "hold_window_s=[4.0, 5.0]"])
    rec = run_nodes(sc)
    n = len(rec["t"])
    base = tmp_path_factory.mktemp("apart")
    # the slave started 120 ticks late, the master's log ends 300 ticks early: they share [120, n - 300)
    _write_side(base / "m", "master", sc, rec, np.arange(0, n - 300), M_EPOCH, S_EPOCH, ["late start 0 ms"])
    _write_side(base / "s", "slave", sc, rec, np.arange(120, n), S_EPOCH, M_EPOCH)
    shared = slice(120, n - 300)
    want, _ = metrics(sc, {k: rec[k][shared] for k in ("t", "x_m", "x_s", "f_m", "f_s", "u_m", "u_s", "mode")})
    return base, want


def _cli(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(argv)
    return code, out.getvalue(), err.getvalue()


def test_metrics_of_folders_made_apart_equal_the_lockstep_runs_on_the_shared_ticks(pair, tmp_path):
    base, want = pair
    code, out, err = _cli(["metrics", str(base / "m"), str(base / "s"), "--json", "--out", str(tmp_path / "m.json")])
    assert code == 0, err
    got = json.loads(out)
    assert got["ticks"] == len(np.arange(120, 6 * 10_000 - 300))
    for k, v in want.items():
        if isinstance(v, float):
            assert got["metrics"][k] == pytest.approx(v, rel=1e-12, abs=1e-15), k
        else:
            assert got["metrics"][k] == v, k
    assert got["faults"]["master"] == ["late start 0 ms"]
    assert json.loads((tmp_path / "m.json").read_text())["metrics"] == got["metrics"]
    code, out, _ = _cli(["metrics", str(base / "m"), str(base / "s")])          # the table, with units
    assert code == 0 and "peak slave force" in out and "mN·m" in out and "FAULT master: late start" in out


def test_folders_that_do_not_fit_are_one_line_and_exit_2(pair, tmp_path):
    base, _ = pair
    other = tmp_path / "other_slave"
    other.mkdir()
    for name in ("records.npz", "scenario.toml"):
        (other / name).write_bytes((base / "s" / name).read_bytes())
    summ = json.loads((base / "s" / "summary.json").read_text())
    (other / "summary.json").write_text(json.dumps(dict(summ, handshake={"peer_epoch": 999})))
    half = tmp_path / "half"
    half.mkdir()
    (half / "summary.json").write_text("{}")
    bad_json = tmp_path / "bad"
    bad_json.mkdir()
    for name in ("records.npz", "scenario.toml"):
        (bad_json / name).write_bytes((base / "m" / name).read_bytes())
    (bad_json / "summary.json").write_text("{not json")
    for argv, needle in (
            ([base / "s", base / "m"], "give MASTER_DIR first"),
            ([base / "m", other], "not the same run: the slave's peer was epoch 999"),
            ([base / "m", half], "no records.npz"),
            ([base / "m", tmp_path / "nowhere"], "not a directory"),
            ([bad_json, base / "s"], "not JSON")):
        code, out, err = _cli(["metrics", *map(str, argv)])
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and needle in lines[0], (argv, err)


def test_check_exits_1_for_a_safety_violation(pair, tmp_path):
    base, _ = pair
    hot = tmp_path / "hot"
    hot.mkdir()
    r = dict(np.load(base / "s" / "records.npz"))
    r["force/true"] = r["force/true"] * 3.0                     # 3x the reflex's limit: a violation
    np.savez(hot / "records.npz", **r)
    for name in ("summary.json", "scenario.toml"):
        (hot / name).write_bytes((base / "s" / name).read_bytes())
    assert _cli(["metrics", str(base / "m"), str(base / "s"), "--check"])[0] == 0
    code, out, _ = _cli(["metrics", str(base / "m"), str(hot), "--check"])
    assert code == 1 and "FAULT slave: safety: the slave's contact force peaked" in out


def test_a_tripped_drive_makes_the_run_unstable_and_says_why(pair, tmp_path):
    """A slave whose drive tripped (summary.json drive.tripped, as the process writes it) is never a stable run,
    however its signals look: the records gain the trip from its tick on, and the table says why."""
    base, want = pair
    assert want["stable"] is True
    tripped = tmp_path / "tripped"
    tripped.mkdir()
    for name in ("records.npz", "scenario.toml"):
        (tripped / name).write_bytes((base / "s" / name).read_bytes())
    summ = json.loads((base / "s" / "summary.json").read_text())
    trip = {"reason": "overspeed", "tick": 30234, "t_s": 3.0234, "value": 31.2, "limit": 30.0, "unit": "rad/s"}
    (tripped / "summary.json").write_text(json.dumps(dict(summ, drive={"tripped": trip})))
    code, out, err = _cli(["metrics", str(base / "m"), str(tripped), "--json"])
    assert code == 0, err
    got = json.loads(out)["metrics"]
    assert got["stable"] is False and got["drive_tripped"] is True and got["drive_trip_s"] == pytest.approx(3.0234)
    code, out, _ = _cli(["metrics", str(base / "m"), str(tripped)])
    assert "a drive tripped at 3.0234 s" in out


def test_a_real_demo_folder_gives_the_demos_own_metrics(tmp_path):
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "teleop.cli", "demo", "--out", str(out), "--duration-s", "4",
                        "--rerun", "off"], capture_output=True, text=True, timeout=150, cwd=ROOT,
                       env=dict(os.environ, CI="1"))
    assert (out / "metrics.json").is_file(), p.stdout[-2000:] + p.stderr[-2000:]
    demo = json.loads((out / "metrics.json").read_text())["metrics"]
    r = subprocess.run([sys.executable, "-m", "teleop.cli", "metrics", str(out / "master"), str(out / "slave"),
                        "--json"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)["metrics"]
    assert got.keys() == demo.keys()
    for k, v in demo.items():
        if k == "stable" and v is None:
            continue
        assert got[k] == (pytest.approx(v, rel=1e-12) if isinstance(v, float) else v), k
