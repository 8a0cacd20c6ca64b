"""Faults: the scenario's ``[[faults]]`` list, link faults in lockstep through the node loop, the catalogue's
report, and one fault carried by real processes.

Bounds are the issue's: slave force <= 1.7 x its limit through every link fault (the floor; the goal 1.1 x is
reported by ``teleop faults``), the safe state entered no earlier than the watchdog limit and within it + 5 ms of
the last fresh message, and left again once data flows; recovery without a change above 10 % of the limit
within 10 ms. Lockstep runs are deterministic, so these are checked on the exact records.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.config import apply_overrides, dump_toml, load_toml, merge, to_dict
from common.params import ConfigError
from experiments import faults as F
from experiments.fused import run_nodes_fused as run_nodes   # lockstep.run_nodes bit for bit (test_fused.py)
from experiments.lockstep import run
from link.model import LinkFault
from link.scenario import BilateralScenario, Fault

FAULT_AT_S = 1.6


def _quick(fault: Fault | None, tail_s: float = 1.5) -> BilateralScenario:
    """The catalogue's hold scenario with a faster push: in contact at about 1 s, holding from 1.2 s."""
    sc = F.hold_scenario()
    sc = merge(sc, {"master": {"hand": {"intent": {"kind": "keyframes", "times_s": [0.0, 0.2, 1.2, 1000.0],
                                                   "values": [0.0, 0.0, 1.25, 1.25]}}}})
    if fault is None:
        return sc.replace(duration_s=FAULT_AT_S + 1.0 + tail_s)
    return sc.replace(duration_s=fault.at_s + fault.duration_s + tail_s, faults=(fault,))


# ------------------------------------------------------------------------------------------ the faults list
FAULTS_TOML = """
duration_s = 10.0

[[faults]]
kind = "outage"
at_s = 4.0
duration_s = 1.0
direction = "to_slave"

[[faults]]
kind = "burst_loss"
at_s = 2.0
duration_s = 2.0
loss_prob = 0.5
burst_len = 20

[[faults]]
kind = "delay"
at_s = 6.0
duration_s = 0.5
delay_ms = 1000.0
direction = "to_master"

[[faults]]
kind = "kill_slave"
at_s = 5.0
duration_s = 0.5
"""


def test_faults_list_loads_from_toml_and_reaches_each_directions_link(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(FAULTS_TOML)
    sc = merge(BilateralScenario(), load_toml(path))
    assert [f.kind for f in sc.faults] == ["outage", "burst_loss", "delay", "kill_slave"]
    assert sc.faults[1].burst_len == 20.0 and sc.faults[3].direction == "both"
    to_s, to_m = sc.link_params("to_slave"), sc.link_params("to_master")
    assert [f.kind for f in to_s.faults] == ["outage", "burst_loss"]          # the kill is no link fault
    assert [f.kind for f in to_m.faults] == ["burst_loss", "delay"]
    assert all(type(f) is LinkFault for f in to_s.faults + to_m.faults)
    assert to_s.outage_ticks == ((40000, 50000),) and to_m.outage_ticks == ()
    assert to_m.at_tick(60000).delay_ms == sc.to_master.delay_ms + 1000.0
    assert to_m.at_tick(30000).ge_bad_to_good_prob == pytest.approx(1 / 20)
    # the scenario written out (as a run folder's scenario.toml) reads back equal
    again = tmp_path / "again.toml"
    again.write_text(dump_toml(to_dict(sc)))
    assert merge(BilateralScenario(), load_toml(again)) == sc


@pytest.mark.parametrize("patch, fragment", [
    ('kind = "flood"', "faults[0].kind: 'flood' is not one of outage, burst_loss"),
    ('kind = "burst_loss"\nloss_prob = 0.6', "faults[0].loss_prob: must be <= 0.5"),
    ('kind = "burst_loss"', "faults[0].loss_prob: kind 'burst_loss' needs loss_prob > 0"),
    ('kind = "delay"\ndelay_ms = 2000.0', "faults[0].delay_ms: must be <= 1000.0 ms"),
    ('kind = "outage"\njitter_ms = 5.0', "faults[0].jitter_ms: not used by kind 'outage'"),
    ('kind = "kill_master"\ndirection = "to_slave"', "faults[0].direction: not used by kind 'kill_master'"),
    ('kind = "outage"\ndirection = "sideways"', "faults[0].direction: 'sideways' is not one of"),
    ('kind = "outage"\nduration_s = 0.0', "faults[0].duration_s: must be > 0.0 s"),
    ('kind = "outage"\nat_s = 12.0', "faults[0].at_s: 12.0 s is not within the run"),
    ('kind = "delay"\ndelay = 5.0', "unknown key 'faults[0].delay'"),
    ('kind = "outage"\nat_s = "soon"', "faults[0].at_s: expected a number, got 'soon'"),
])
def test_bad_fault_entries_fail_with_one_message_naming_the_key(tmp_path, patch, fragment):
    path = tmp_path / "bad.toml"
    path.write_text("duration_s = 10.0\n\n[[faults]]\n" + patch + "\n")
    with pytest.raises(ConfigError) as e:
        merge(BilateralScenario(), load_toml(path))
    assert fragment in str(e.value)


def test_fault_overrides_index_the_list_and_name_the_key():
    sc = BilateralScenario().replace(faults=(Fault(kind="outage", at_s=1.0, duration_s=0.5),))
    assert apply_overrides(sc, ["faults[0].duration_s=2.0"]).faults[0].duration_s == 2.0
    with pytest.raises(ConfigError, match=r"faults\[0\]\.delay_ms: not used by kind 'outage'"):
        apply_overrides(sc, ["faults[0].delay_ms=5"])
    with pytest.raises(ConfigError, match=r"faults\[3\]: index out of range"):
        apply_overrides(sc, ["faults[3].at_s=1"])


def test_plain_lockstep_runner_applies_the_link_faults_too():
    fault = Fault(kind="outage", at_s=FAULT_AT_S, duration_s=0.5, direction="to_slave")
    rec = run(_quick(fault))
    dt = 1e-4
    # the slave's newest master sample grows old by the outage (plus the link delay); the master's does not
    assert rec["age_s"].max() * dt >= 0.5 and rec["age_m"].max() * dt < 0.05


# ------------------------------------------------------------------------------------- lockstep link faults
LINK_FAULTS = [
    Fault(kind="outage", at_s=FAULT_AT_S, duration_s=1.0),
    Fault(kind="outage", at_s=FAULT_AT_S, duration_s=0.3, direction="to_master"),
    Fault(kind="burst_loss", at_s=FAULT_AT_S, duration_s=1.0, loss_prob=0.5, burst_len=10.0),
    Fault(kind="jitter", at_s=FAULT_AT_S, duration_s=1.0, jitter_ms=20.0),
    Fault(kind="duplicate", at_s=FAULT_AT_S, duration_s=1.0, duplicate_prob=0.5),
    Fault(kind="delay", at_s=FAULT_AT_S, duration_s=1.0, delay_ms=1000.0),
]


@pytest.fixture(scope="module")
def fault_free():
    rec = run_nodes(_quick(None))
    return rec


def test_fault_free_node_run_never_enters_the_safe_state_after_start(fault_free):
    # negative control: what the fault tests see as safe-state entries is caused by the faults
    late = fault_free["t"] >= 0.5
    assert not fault_free["safe_m"][late].any() and not fault_free["safe_s"][late].any()
    assert fault_free["f_s"].max() > 0.9 * 0.03          # in contact at the force limit when the faults strike


@pytest.mark.parametrize("fault", LINK_FAULTS, ids=lambda f: f"{f.kind}-{f.direction}")
def test_link_fault_in_lockstep_keeps_force_bounded_goes_safe_and_recovers_smoothly(fault):
    sc = _quick(fault)
    rec = run_nodes(sc)
    res = F.evaluate(sc, fault, F._pieces_from_lockstep(rec), None)
    limit = sc.slave.force_limit
    dt = sc.dt_s
    wd = sc.node.watchdog_ms
    assert res["peak_slave_force_ratio"] <= 1.7, res
    # which side loses its peer: an outage or a 1 s delay starves the receiving side(s) beyond the watchdog
    starved = fault.kind in ("outage", "delay")
    sides = {"to_slave": ("s",), "to_master": ("m",), "both": ("m", "s")}[fault.direction] if starved else ()
    for side in ("m", "s"):
        if side in sides:
            assert res["safe_entries"][side] >= 1, (side, res)
            assert wd <= res["safe_delay_ms"][side] <= wd + 5.0, (side, res)
            # and it left the safe state again once data came back, and stayed engaged to the end
            assert rec["safe_" + side][-int(0.2 / dt):].max() == 0, side
        else:
            assert res["safe_entries"][side] == 0, (side, res)
    assert res["recovery_jump_slave"] <= 0.10, res
    assert res["recovery_jump_felt"] <= 0.10, res
    # in the safe state the master renders no force once faded, and the slave holds under its limit
    if "m" in sides:
        i = int(np.flatnonzero(np.diff(rec["safe_m"]) == 1)[0]) + 1
        fade = int(round(sc.node.fade_ms * 1e-3 / dt))
        held = rec["safe_m"][i:] > 0.5
        after_fade = np.arange(i, len(rec["t"]))[held] >= i + fade
        assert np.abs(rec["peer_f_m"][i:][held][after_fade]).max() == 0.0
    if "s" in sides:
        assert np.abs(rec["f_s"][rec["safe_s"] > 0.5]).max() <= 1.1 * limit


def test_killed_slave_in_lockstep_emulation_the_master_notices_and_renders_no_force():
    fault = Fault(kind="kill_slave", at_s=FAULT_AT_S, duration_s=0.5)
    sc = _quick(fault, tail_s=2.0)
    rec = run_nodes(sc)
    dt = sc.dt_s
    a, b = int(round(fault.at_s / dt)), int(round((fault.at_s + fault.duration_s) / dt))
    assert np.isnan(rec["f_s"][a:b]).all() and np.isfinite(rec["f_s"][b:]).all()     # gone, then a new one
    res = F.evaluate(sc, fault, F._pieces_from_lockstep(rec), None, survivors=F.survivors_of(fault))
    assert res["safe_entries"]["m"] == 1
    assert 50.0 <= res["safe_delay_ms"]["m"] <= 55.0
    i = a + int(np.argmax(rec["safe_m"][a:] > 0.5))
    fade = int(round(sc.node.fade_ms * 1e-3 / dt))
    assert np.abs(rec["peer_f_m"][i + fade:b]).max() == 0.0          # faded out: the master renders no force
    assert rec["peer_f_m"][i - 1] > 0.5 * sc.slave.force_limit       # (it did before: the slave was in contact)
    assert rec["safe_m"][-int(0.2 / dt):].max() == 0                  # engaged with the new slave at the end


def test_largest_change_matches_closed_form():
    t = np.arange(0, 1.0, 1e-4)
    ramp = 3.0 * t                                            # slope 3 / s: 0.03 per 10 ms
    assert F._largest_change(t, ramp, 0.010) == pytest.approx(0.03, rel=1e-6)
    step = np.where(t >= 0.5, 2.0, 0.0)
    assert F._largest_change(t, step, 0.010) == pytest.approx(2.0)
    gappy = step.copy()
    gappy[4990:5010] = np.nan                                 # a missed-deadline gap: still seen across it
    assert F._largest_change(t, gappy, 0.010) == pytest.approx(2.0)


# -------------------------------------------------------------------------------------------- the command
def test_teleop_faults_writes_report_and_results(tmp_path, monkeypatch):
    from teleop.cli import main
    monkeypatch.setattr(F, "LOCKSTEP_MIN_S", 5.5)             # a shorter run than the catalogue's 8 s
    rc = main(["faults", "--out", str(tmp_path), "--no-procs", "--only", "outage 0.1 s to master", "--jobs", "1"])
    assert rc == 0
    res = json.loads((tmp_path / "results.json").read_text())["results"]
    assert [r["case"] for r in res] == ["outage 0.1 s to master"]
    r = res[0]
    assert r["runner"] == "lockstep" and r["status"] == "ran"
    assert r["safe_entries"]["m"] == 1 and r["safe_entries"]["s"] == 0
    assert r["goals"]["force_floor_1.7x"] and r["goals"]["safe_within_watchdog_plus_5ms"]
    assert r["resume_tracking_s"] is not None and 0.0 <= r["resume_tracking_s"] < 1.5
    report = (tmp_path / "report.md").read_text()
    assert "| outage 0.1 s to master | lockstep |" in report and "How it was measured" in report


def test_teleop_faults_rejects_a_bad_flag(capsys):
    from teleop.cli import main
    assert main(["faults", "--out", "x", "--jobs", "0"]) == 2
    assert "--jobs" in capsys.readouterr().err


# ------------------------------------------------------------------------------- real processes (one case)
@pytest.mark.slow
def test_outage_fault_in_the_scenario_file_cuts_the_real_processes_inline_links(tmp_path):
    from experiments import fault_procs
    fault = Fault(kind="outage", at_s=2.5, duration_s=1.0)
    sc = F.hold_scenario(duration_s=5.5).replace(faults=(fault,))
    sc = merge(sc, {"master": {"hand": {"intent": {"kind": "keyframes", "times_s": [0.0, 0.2, 1.2, 1000.0],
                                                   "values": [0.0, 0.0, 1.25, 1.25]}}}})
    r = fault_procs.run_case(sc, fault, tmp_path / "case")
    assert r["status"] == "ran", r.get("reason")
    dt = 1e-4
    w0 = int(round(fault.at_s / dt))
    for name in ("master", "slave"):
        link = r["processes"][name]["inline_link"]
        # the inline link drops what this side *receives* in the window: 1 s of the peer's 2.5 kHz stream
        # (missed deadlines send fewer; generous lower bound), plus what queued up while this side was stalled
        # just before the window and was drained in it: at most the frames sent since the last tick it stepped
        # before the window opened (seen: a 100 ms stall on a loaded machine, 2749 frames)
        with np.load(tmp_path / "case" / name / "records.npz") as z:
            tick, held = z["tick"], z["timing/held"]
        stepped = tick[(tick < w0) & (held == 0)]
        backlog = (w0 - int(stepped[-1])) // 4 + 1 if stepped.size else 0
        assert 1000 <= link["dropped_outage"] <= 2500 + backlog + 25, (name, link, backlog)
        assert r["processes"][name]["safe_state_entries"] >= 1, name    # the outage (the start is not an entry)
    ev = F.evaluate(sc, fault, r["pieces"], None)
    assert ev["safe_entries"]["m"] >= 1 and ev["safe_entries"]["s"] >= 1, ev
    for side in ("m", "s"):
        # watchdog 50 ms after the last fresh message; a missed deadline may postpone the check by a few ticks
        assert 50.0 <= ev["safe_delay_ms"][side] <= 50.0 + 25.0, ev
    assert ev["peak_slave_force_ratio"] <= 1.7, ev
    assert max(ev["recovery_jump_slave"], ev["recovery_jump_felt"]) <= 0.25, ev
    for p in r["pieces"].values():
        assert p[0]["safe"][-int(0.3 / 1e-4):].max() == 0          # engaged again at the end
