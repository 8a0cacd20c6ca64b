"""The load harness (teleop/load.py): its workers really consume CPU, end by themselves at their deadline and die
with their parent; the viewer option starts a real viewer that ingests a side's telemetry and is stopped; bad
arguments give clear errors; nothing is left behind."""

from __future__ import annotations

import ipaddress
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from teleop import cli, load
from teleop.load import LoadError, LoadHarness

ROOT = Path(__file__).resolve().parents[2]


def _alive(pid: int) -> bool:
    f = load._pid_stat(pid)
    return f is not None and f[0] != "Z"


def _env() -> dict:
    env = dict(os.environ, RERUN_ANALYTICS="0")
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _listening_addresses(pid: int) -> set[str]:
    """Local addresses of the TCP sockets in LISTEN state that ``pid`` holds (from /proc)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = set()
    for table in ("tcp", "tcp6"):
        with open(f"/proc/{pid}/net/{table}") as f:
            for row in f.read().splitlines()[1:]:
                cols = row.split()
                if cols[3] != "0A" or cols[9] not in inodes:  # 0A = TCP_LISTEN
                    continue
                raw = bytes.fromhex(cols[1].split(":")[0])
                words = b"".join(struct.pack("<I", w) for w in struct.unpack(f">{len(raw) // 4}I", raw))
                out.add(socket.inet_ntop(socket.AF_INET if table == "tcp" else socket.AF_INET6, words))
    return out


def _is_loopback(addr: str) -> bool:
    a = ipaddress.ip_address(addr)
    return a.is_loopback or (a.version == 6 and a.ipv4_mapped is not None and a.ipv4_mapped.is_loopback)


def _start_viewer_or_skip(**kw) -> LoadHarness:
    if load.find_viewer() is None:
        pytest.skip("no rerun viewer binary (rerun-sdk's rerun_cli/rerun, or rerun on PATH)")
    h = LoadHarness(viewer=True, **kw)
    try:
        return h.start()
    except LoadError as e:
        if load._HINT_NO_GPU in str(e):
            pytest.skip("the rerun viewer needs a graphics driver; without a GPU a software Vulkan one "
                        "(apt-get install mesa-vulkan-drivers)")
        raise


# ----------------------------------------------------------------------------------------------------
# workers


@pytest.mark.parametrize("duty, mem_mb", [(1.0, 0), (0.5, 64)])
def test_workers_consume_their_duty_of_cpu(duty, mem_mb):
    with LoadHarness(procs=1, duration_s=2.0, duty=duty, mem_mb=mem_mb) as h:
        assert h.wait(timeout_s=8.0), "the worker outlived its 2 s deadline by 6 s"
    r = h.report
    demand = 2.0 * duty
    assert r["demand_cpu_s"] == pytest.approx(demand, rel=0.05)
    # With spare capacity the worker gets its whole duty; on a busy machine a fair share of it (CPUs / runnable
    # tasks, measured beside it), and the CI machine is noisy: 40 % of that. A worker that did not spin would
    # take only its start-up (~0.05 s). Above, the duty bounds it: a worker that skipped its sleeps would take 2 s.
    share = min(1.0, r["cpu_count"] / r["run_queue"]["mean"])
    assert 0.4 * share * demand <= r["worker_cpu_s"] <= 1.15 * demand + 0.3, r
    (w,) = r["workers"]
    assert w["status"] == "exit 0" and w["reason"] == "deadline"
    # Its own counters: every period ends in a sleep when duty < 1, never when 1; a worker that ran copied when it
    # had a buffer, never without. (Start-up counts against the bound: on a heavily loaded machine a 2 s worker
    # can spend it starting.)
    assert w["periods"] > 0 or share < 0.5
    assert w["sleeps"] >= w["periods"] - 1 if duty < 1 else w["sleeps"] == 0
    assert (w["bytes_copied"] > 0) == (mem_mb > 0 and w["periods"] > 0)
    assert r["run_queue"]["samples"] >= 10 and r["run_queue"]["max"] >= 1
    assert len(r["loadavg_start"]) == len(r["loadavg_end"]) == 3


def test_workers_end_by_themselves_at_their_deadline():
    h = LoadHarness(procs=2, duration_s=1.0).start()
    pids = list(h.worker_pids)
    t0 = time.monotonic()
    try:
        while any(_alive(p) for p in pids) and time.monotonic() - t0 < 5.0:
            time.sleep(0.02)
        gone_s = time.monotonic() - t0
        assert not any(_alive(p) for p in pids), "workers still alive 5 s after a 1 s deadline"
        assert gone_s < 3.5   # from start()'s return, which waits for the workers to run (slow under load)
        assert not h.running
    finally:
        r = h.stop()
    # their own deadline (stop() came after; the kernel's alarm backstop would show as SIGALRM), reaped at most a
    # few s later on a loaded machine
    assert r["worker_end_reasons"] == {"deadline": 2}
    assert all(w["status"] == "exit 0" and 0.9 <= w["ended_s"] <= 6.0 for w in r["workers"])


def test_stop_ends_everything_early_reaps_it_and_leaves_nothing():
    h = LoadHarness(procs=3, duration_s=60.0, duty=0.5).start()
    time.sleep(0.5)
    t0 = time.monotonic()
    r = h.stop()
    assert time.monotonic() - t0 < load.STOP_GRACE_S + 1.0
    assert r["worker_end_reasons"] == {"stopped": 3}
    assert r["elapsed_s"] < 20.0 and r["demand_cpu_s"] == pytest.approx(3 * r["elapsed_s"] * 0.5, rel=0.01)
    assert h.leftovers() == []
    for pid in h.worker_pids:
        assert not _alive(pid)
        with pytest.raises(ChildProcessError):  # reaped: no zombie of ours either
            os.waitpid(pid, os.WNOHANG)
    assert h.stop() is r  # idempotent


def test_leftover_check_sees_a_live_process_of_a_group():
    p = subprocess.Popen(["sleep", "30"], start_new_session=True)
    try:
        assert load.processes_in_groups([p.pid]) == [p.pid]
    finally:
        p.kill()
        p.wait()
    assert load.processes_in_groups([p.pid]) == []


@pytest.mark.parametrize("with_viewer", [False, True], ids=["workers", "workers+viewer"])
def test_children_die_when_the_parent_is_killed(with_viewer):
    if with_viewer:  # skip here, not in the child, when no viewer can run
        _start_viewer_or_skip(procs=1, duration_s=1.0).stop()
    code = ("import json, time\n"
            "from teleop.load import LoadHarness\n"
            f"h = LoadHarness(procs=2, duration_s=30.0, viewer={with_viewer}).start()\n"
            "print(json.dumps(h.worker_pids + ([h.viewer_pid] if h.viewer_pid else [])), flush=True)\n"
            "time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=_env(), cwd=ROOT)
    try:
        line = parent.stdout.readline()
        pids = json.loads(line)
        assert len(pids) == 2 + with_viewer and all(_alive(p) for p in pids)
        parent.kill()
        parent.wait(timeout=10)
        t0 = time.monotonic()
        while any(_alive(p) for p in pids) and time.monotonic() - t0 < 3.0:
            time.sleep(0.02)
        assert not [p for p in pids if _alive(p)], "children outlived their SIGKILLed parent by 3 s"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        parent.stdout.close()


# ----------------------------------------------------------------------------------------------------
# the viewer


def test_viewer_starts_ingests_a_sides_telemetry_and_is_stopped():
    from common.runtime.recorder import RerunSink

    h = _start_viewer_or_skip(procs=1, duration_s=30.0)
    pid = h.viewer_pid
    try:
        assert os.path.realpath(f"/proc/{pid}/exe") == os.path.realpath(load.find_viewer())  # the binary itself
        port = int(h.viewer_url.split(":")[2].split("/")[0])
        assert h.viewer_url == f"rerun+http://127.0.0.1:{port}/proxy"
        addrs = _listening_addresses(pid)
        assert addrs and all(_is_loopback(a) for a in addrs), addrs
        rid = f"load-test-{os.getpid()}"
        with RerunSink(rid, "teleop-load-test", "master", mode="connect", url=h.viewer_url) as sink:
            ticks = np.arange(2000)
            assert sink.send({"position/true": np.sin(ticks * 1e-3)}, ticks, 1e-4)
        t0, seen = time.monotonic(), None
        while time.monotonic() - t0 < 15.0:
            state = h.viewer_state()
            seen = [r for r in state.recordings if rid in r.store_id]
            if seen and any(t.name == "tick" and t.end == 1999 for t in seen[0].timelines) and state.views:
                break
            time.sleep(0.2)
        else:
            pytest.fail(f"the viewer did not show the recording: {seen}")
        assert any(v.view_class == "TimeSeries" for v in state.views)
    finally:
        r = h.stop()
    assert not _alive(pid)
    assert h.leftovers() == []
    assert r["viewer"]["pid"] == pid and r["viewer"]["cpu_s"] > 0 and r["viewer"]["status"] != "running"


def test_viewer_without_a_binary_is_a_clear_error_and_starts_nothing(monkeypatch):
    monkeypatch.setattr(load, "find_viewer", lambda: None)
    h = LoadHarness(procs=1, duration_s=5.0, viewer=True)
    with pytest.raises(LoadError, match="no rerun viewer binary"):
        h.start()
    assert h.worker_pids == [] and h.leftovers() == []


# ----------------------------------------------------------------------------------------------------
# arguments and the command line


@pytest.mark.parametrize("kwargs, message", [
    ({"factor": 0}, "factor: must be > 0 and <= 16, got 0"),
    ({"factor": float("nan")}, "factor: must be > 0 and <= 16, got nan"),
    ({"factor": 17}, "factor: must be > 0"),
    ({"factor": "x"}, "factor: expected a number, got 'x'"),
    ({"procs": 0}, "procs: must be a whole number from 1 to 64, got 0"),
    ({"procs": 65}, "procs: must be a whole number"),
    ({"procs": 2.5}, "procs: must be a whole number"),
    ({"factor": 3, "procs": 2}, "not both"),
    ({"duration_s": 0}, "duration_s: must be > 0 and <= 3600, got 0"),
    ({"duration_s": 3601}, "duration_s: must be > 0 and <= 3600"),
    ({"duration_s": float("inf")}, "duration_s: must be > 0"),
    ({"duty": 0}, "duty: must be > 0 and <= 1"),
    ({"duty": 1.5}, "duty: must be > 0 and <= 1"),
    ({"period_ms": 0.5}, "period_ms: must be >= 1 and <= 1000"),
    ({"mem_mb": -1}, "mem_mb: must be >= 0 and <= 256"),
    ({"mem_mb": 300}, "mem_mb: must be >= 0 and <= 256"),
])
def test_bad_arguments_raise_clear_errors(kwargs, message):
    with pytest.raises(LoadError) as e:
        LoadHarness(**kwargs)
    assert message in str(e.value)


def test_a_harness_starts_once():
    h = LoadHarness(procs=1, duration_s=1.0).start()
    try:
        with pytest.raises(LoadError, match="already started"):
            h.start()
    finally:
        h.stop()


@pytest.mark.parametrize("argv, message", [
    (["--seconds", "0"], "--seconds: must be > 0 and <= 3600, got 0"),
    (["--seconds", "4000"], "--seconds: must be > 0 and <= 3600, got 4000"),
    (["--seconds", "nan"], "--seconds: must be > 0"),
    (["--procs", "0"], "--procs: must be a whole number from 1 to 64"),
    (["--factor", "-1"], "--factor: must be > 0 and <= 16"),
    (["--factor", "2", "--procs", "2"], "--factor and --procs: give one of them"),
    (["--duty", "0"], "--duty: must be > 0 and <= 1"),
    (["--period-ms", "0"], "--period-ms: must be >= 1"),
    (["--mem-mb", "1000"], "--mem-mb: must be >= 0 and <= 256"),
    (["--every-s", "0"], "--every-s: must be > 0"),
])
def test_cli_bad_values_are_one_line_errors(argv, message, capsys):
    assert cli.main(["load", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"teleop: error: {message}") and err.count("\n") == 1, err


def test_cli_runs_the_harness_and_reports_the_load(tmp_path, capsys):
    out_json = tmp_path / "load.json"
    assert cli.main(["load", "--procs", "1", "--seconds", "1", "--every-s", "0.5", "--json", str(out_json)]) == 0
    out = capsys.readouterr().out
    assert "started 1 worker" in out and "worker CPU" in out and "run queue" in out and "load average" in out
    r = json.loads(out_json.read_text())
    assert r["procs"] == 1 and r["worker_end_reasons"] == {"deadline": 1} and r["worker_cpu_s"] > 0


def test_cli_ctrl_c_stops_everything_cleanly():
    p = subprocess.Popen([sys.executable, "-m", "teleop.cli", "load", "--procs", "2", "--seconds", "30"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT)
    try:
        first = p.stdout.readline()
        assert first.startswith("started 2 workers"), first
        pids = [int(x) for x in first.split("(pids ")[1].split(")")[0].split(", ")]
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=load.STOP_GRACE_S + 8)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 0, err
    assert "interrupted after" in out and "2 stopped" in out
    assert not [x for x in pids if _alive(x)]


# ----------------------------------------------------------------------------------------------------
# the fixture


def test_fixture_runs_the_test_beside_a_running_harness(load_harness):
    assert load_harness.running
    time.sleep(1.0)
    s = load_harness.snapshot()
    assert s["run_queue"]["samples"] >= 3
    assert s["worker_cpu_s"] > 0.1 * s["procs"] * min(1.0, s["cpu_count"] / s["run_queue"]["mean"])
    if not os.environ.get("TELEOP_TEST_LOAD"):
        assert s["procs"] == max(1, round(load.DEFAULT_FACTOR * (os.cpu_count() or 1)))


@pytest.mark.parametrize("load_harness", [{"procs": 1, "duty": 0.5}], indirect=True)
def test_fixture_takes_options(load_harness):
    if os.environ.get("TELEOP_TEST_LOAD"):
        pytest.skip("TELEOP_TEST_LOAD: the session's harness replaces the test's options")
    assert load_harness.procs == 1 and load_harness.duty == 0.5 and load_harness.running
