"""Issue 9, "Records lost": the tick log is the record of truth and never loses a row; Rerun may be decimated.

The loop's rows go through a shared-memory ring to the telemetry children. Before the fix one child both
appended to the tick log and sent to Rerun: when Rerun sending fell behind (a niced child on a loaded host, a
viewer drawing beside it) the ring filled and the loop dropped rows, so the log lost them too. These tests starve
the Rerun sender (SIGSTOP, longer than the ring holds) and the tick-log writer (SIGSTOP, SIGKILL), feed rows at
the loop's real rate, and check the log holds every row exactly once and in order (exact: that is the property),
while what Rerun did not get is counted (sent + withheld == recorded).

Run like the other multi-process tests (``flock /tmp/teleop-rt.lock``); bounds are generous for a noisy 2-vCPU
host.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.runtime.recorder import _STATE, TelemetryProcess
from common.runtime.ticklog import open_log

sys.path.insert(0, str(Path(__file__).resolve().parent))
import proc_helpers as ph  # noqa: E402

CH = ("position/true", "force/true", "timing/lateness_us", "timing/held")
DT = 1e-4


@pytest.fixture
def rerun_env(tmp_path, monkeypatch):
    for var in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
        monkeypatch.setenv(var, str(tmp_path / var.lower()))
    monkeypatch.setenv("RERUN_ANALYTICS", "0")
    return tmp_path


def _rerun_pid(tp: TelemetryProcess) -> int:
    """The process that sends to Rerun (before the fix: the one telemetry child, which also wrote the log)."""
    p = getattr(tp, "_rerun_proc", None) or tp._proc  # noqa: SLF001
    return p.pid


def _logger_pid(tp: TelemetryProcess) -> int:
    return tp._proc.pid  # noqa: SLF001


def _feed(tp: TelemetryProcess, seconds: float, events=()) -> int:
    """Record rows at the loop's rate (10 kHz of wall time, in bursts every ~2 ms) for ``seconds``; ``events`` are
    ``(t_s, fn)`` called once at ``t_s`` into the feed. Returns the number of rows offered to ``record``."""
    events = sorted(events, key=lambda e: e[0])
    t0 = time.monotonic()
    k = 0
    rec = tp.record
    while True:
        now = time.monotonic() - t0
        while events and events[0][0] <= now:
            events.pop(0)[1]()
        if now >= seconds:
            break
        n = int(now / DT)
        while k < n:
            rec(k, (k * 1e-3, -1.0, 3.0, float(k % 7 == 0)))
            k += 1
        time.sleep(0.002)
    return k


def _check_every_row(log_path: Path, n: int) -> None:
    log = open_log(log_path)
    t = log.rows["tick"]
    assert log.torn_bytes == 0
    assert log.n_rows == n, (log.n_rows, n)
    assert np.array_equal(t, np.arange(n)), "rows out of order, repeated or missing"
    assert np.array_equal(log.rows["c0"], np.arange(n) * 1e-3)


def test_a_stalled_rerun_sender_loses_no_tick(rerun_env):
    """The Rerun sender is stopped for 3 s, longer than the 2 s ring holds. Before the fix that child also wrote
    the log: the ring filled and the loop dropped ~1 s of rows (the log missed them). Now every row is in the log
    and the rows Rerun did not get are counted as withheld."""
    tmp = rerun_env
    log_path = tmp / "master.ticklog"
    tp = TelemetryProcess(CH, int(2.0 / DT), DT, interval_s=0.25, recording_id="stall-rerun", app_id="teleop_test",
                          side="master", mode="save", path=str(tmp / "master.rrd"), log_path=log_path,
                          simplify=False)       # every row Rerun got is counted in the file below
    assert tp.warnings == []
    pid = _rerun_pid(tp)
    try:
        n = _feed(tp, 6.0, [(1.0, lambda: os.kill(pid, signal.SIGSTOP)), (4.0, lambda: os.kill(pid, signal.SIGCONT))])
    finally:
        os.kill(pid, signal.SIGCONT)
    final = tp.close()
    print(final, tp.warnings)
    assert final["recorded"] + final["dropped"] == n
    assert final["dropped"] == 0, final
    assert final["logged"] == n, final
    _check_every_row(log_path, n)
    assert final["sent"] + final["rerun_withheld"] == n, final
    assert final["rerun_withheld"] > 0 and final["sent"] > 0.3 * n, final
    assert final["backlog_rerun_max_s"] >= 2.0, final          # it was 3 s behind at least once
    assert final["backlog_log_max_s"] < 1.5, final              # the tick log never waited for it
    assert final["salvage"] is False and final["salvaged"] == 0
    # what was sent is in the recording, and the recording shows the decimation
    from common.runtime.recorder import rrd_segments

    files = rrd_segments(tmp / "master.rrd")
    assert _rrd_rows(files, "/master/position/true") == final["sent"]
    assert _rrd_rows(files, "/master/telemetry/rerun_stride") == final["sent"]


def _rrd_rows(files: list[str], entity: str) -> int:
    """Rows of ``entity``'s Scalars in saved .rrd files (``rerun rrd print -v``), after ``rerun rrd verify``."""
    import re

    rerun = Path(sys.executable).with_name("rerun")
    if not rerun.exists():
        pytest.skip(f"rerun CLI not found at {rerun}")
    env = dict(os.environ, CI="1")
    v = subprocess.run([str(rerun), "rrd", "verify", *files], env=env, capture_output=True, text=True, timeout=120)
    assert v.returncode == 0, v.stdout + v.stderr
    total = 0
    for f in files:
        out = subprocess.run([str(rerun), "rrd", "print", "-v", f], env=env, capture_output=True, text=True,
                             timeout=120).stdout
        for m in re.finditer(r"with (\d+) rows .*? - (/\S+) - data columns: \[[^\]]*Scalars:scalars", out):
            if m.group(2) == entity:
                total += int(m.group(1))
    return total


def _log_only(tmp: Path, ring_s: float, **kw) -> TelemetryProcess:
    tp = TelemetryProcess(CH, int(ring_s / DT), DT, interval_s=0.25, mode="off", recording_id="w", app_id="t",
                          side="slave", log_path=tmp / "slave.ticklog", **kw)
    assert tp.warnings == [] and set(tp.pids) == {"log"}
    return tp


def test_a_stopped_tick_log_writer_is_replaced_and_loses_no_tick(tmp_path):
    """The tick-log writer itself is stopped for 4 s, longer than the 3 s ring: the watchdog sees its heartbeat
    stand still, kills it and starts a new one, which resumes at the log's last row."""
    tp = _log_only(tmp_path, 3.0, stall_s=0.5)
    old = tp._proc  # noqa: SLF001
    try:
        n = _feed(tp, 7.0, [(1.0, lambda: old.send_signal(signal.SIGSTOP)),
                            (5.0, lambda: old.send_signal(signal.SIGCONT))])   # Popen: not once it is reaped
    finally:
        old.send_signal(signal.SIGCONT)
    final = tp.close()
    print(final, tp.warnings)
    assert final["dropped"] == 0 and final["recorded"] == n and final["logged"] == n and final["unlogged"] == 0
    _check_every_row(tmp_path / "slave.ticklog", n)
    assert final["logger_restarts"] >= 1 and final["salvage"] is True
    assert any("stalled" in w and "restarted" in w for w in tp.warnings), tp.warnings
    assert 0.4 < final["backlog_log_max_s"] < 3.0, final


def test_a_killed_tick_log_writer_is_replaced_and_loses_no_tick(tmp_path):
    tp = _log_only(tmp_path, 3.0, stall_s=0.5)
    old = tp._proc  # noqa: SLF001
    n = _feed(tp, 4.0, [(1.0, old.kill)])
    final = tp.close()
    print(final, tp.warnings)
    assert final["dropped"] == 0 and final["logged"] == n == final["recorded"]
    _check_every_row(tmp_path / "slave.ticklog", n)
    assert final["logger_restarts"] == 1 and final["salvage"] is True
    assert any("died (exit status -9)" in w for w in tp.warnings), tp.warnings


def test_when_writers_keep_dying_the_side_appends_the_rows_itself(tmp_path):
    """Every writer is killed (four times, one more than the restarts allowed): from then on the side process's
    watchdog thread appends the rows itself; still every row in the log."""
    tp = _log_only(tmp_path, 3.0, stall_s=0.3)
    killed = []

    def kill_current():   # checked every 0.1 s: each new writer is killed once it runs (state 1)
        p, running = tp._proc, tp._hv[_STATE] == 1  # noqa: SLF001
        if len(killed) < 4 and p is not None and p not in killed and p.poll() is None and running:
            killed.append(p)
            p.kill()

    n = _feed(tp, 8.0, [(0.5 + 0.1 * i, kill_current) for i in range(70)])
    final = tp.close()
    print(final, tp.warnings)
    assert len(killed) == 4, killed
    assert final["dropped"] == 0 and final["logged"] == n == final["recorded"]
    _check_every_row(tmp_path / "slave.ticklog", n)
    assert final["logger_restarts"] == 3 and final["salvaged"] > 0 and final["salvage"] is True
    assert any("appends the rows to the log itself" in w for w in tp.warnings), tp.warnings


def test_a_writer_stalled_at_close_is_killed_and_its_rows_salvaged(tmp_path):
    """The writer stops just before the end; close() waits while its heartbeat stands still for stall_s, kills
    it and appends every row still in the ring itself, before it returns."""
    tp = _log_only(tmp_path, 10.0, stall_s=1.0)
    old = tp._proc  # noqa: SLF001
    n = _feed(tp, 2.0, [(1.5, lambda: old.send_signal(signal.SIGSTOP))])
    t0 = time.monotonic()
    final = tp.close()
    print(final, tp.warnings, time.monotonic() - t0)
    assert time.monotonic() - t0 < 30
    assert final["dropped"] == 0 and final["logged"] == n == final["recorded"] and final["unlogged"] == 0
    _check_every_row(tmp_path / "slave.ticklog", n)
    assert final["salvaged"] >= 0.2 / DT and final["salvage"] is True and final["logger_restarts"] == 0
    assert any("stalled at close" in w for w in tp.warnings) and any("appended" in w for w in tp.warnings)


def test_a_row_the_loop_cannot_place_is_counted_and_reported(tmp_path):
    """The one loss left: a writer stopped for longer than the ring holds with the watchdog too slow to notice
    (stall_s above the ring: clamped to half the ring, here the writer is stopped before it could notice). The
    loop never waits: it drops, counts and the close reports it."""
    tp = TelemetryProcess(("a",), 100, 1e-3, interval_s=30.0, mode="off", recording_id="d", app_id="t",
                          side="master", log_path=tmp_path / "d.ticklog")
    t0 = time.monotonic()
    accepted = sum(tp.record(k, (float(k),)) for k in range(1000))
    assert accepted <= 100 + 1 and tp.dropped == 1000 - accepted     # at most one pass of the writer in between
    final = tp.close()
    assert final["dropped"] == 1000 - accepted and final["first_dropped_tick"] == accepted
    assert final["logged"] == accepted == final["recorded"]
    assert any(f"dropped {1000 - accepted} rows" in w for w in tp.warnings), tp.warnings
    assert time.monotonic() - t0 < 20.0                                # close does not wait out the 30 s interval


def test_a_ring_that_cannot_be_had_fails_at_once(tmp_path):
    """All of the ring is reserved up front: too little /dev/shm is an error at start, not a SIGBUS in the loop."""
    with pytest.raises(MemoryError, match="shared memory for the telemetry ring"):
        TelemetryProcess(CH, 10 ** 12, DT, mode="off", recording_id="big", app_id="t", side="master",
                         log_path=tmp_path / "big.ticklog")


# -- real side processes beside real load ----------------------------------------------------------------------

class _BusyProcs:
    """Fallback load when teleop.load is not there: bounded busy interpreters (each ends by itself)."""

    def __init__(self, n: int, duration_s: float):
        code = f"import time\nend = time.monotonic() + {float(duration_s)!r}\nwhile time.monotonic() < end: pass\n"
        self.procs = [subprocess.Popen([sys.executable, "-I", "-S", "-c", code]) for _ in range(n)]
        self.viewer_url = None

    def snapshot(self) -> dict:
        return {"procs": len(self.procs), "loadavg": Path("/proc/loadavg").read_text().split()[:3]}

    def stop(self) -> dict:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
            p.wait(timeout=30)
        return self.snapshot()

    def leftovers(self) -> list[int]:
        return [p.pid for p in self.procs if p.poll() is None]


def _start_load(duration_s: float):
    """3 busy processes per CPU and a Rerun viewer (teleop.load's harness when present; else busy processes)."""
    try:
        from teleop.load import LoadError, LoadHarness
    except ImportError:
        return _BusyProcs(3 * (os.cpu_count() or 1), duration_s)
    try:
        return LoadHarness(factor=3, duration_s=duration_s, viewer=True).start()
    except LoadError as e:          # no viewer here (no Vulkan driver, say): the busy workers alone
        print(f"load harness without its viewer: {e}")
        return LoadHarness(factor=3, duration_s=duration_s).start()


@pytest.fixture
def procs():
    p = ph.Procs()
    yield p
    p.cleanup()


@pytest.mark.slow
def test_sides_beside_heavy_load_and_a_viewer_log_every_tick(tmp_path, procs):
    """Issue 9's setting: both sides at 10 kHz on this (2-core) host beside 3 busy processes per CPU and a Rerun
    viewer that both stream to (run queue ~10-12). Before the fix 7 of 8 such runs lost the last seconds of their
    ticks. Now: every tick run is in the log (and records.npz), no ring drop, and Rerun's share is accounted."""
    duration = 12.0
    load = _start_load(duration + 60.0)
    try:
        rerun = f"connect={load.viewer_url}" if load.viewer_url else None
        port = ph.free_port()
        session = f"tload{os.getpid()}{int(time.time() * 1e3) % 100000}"
        sides = {}
        # no shared start instant: beside this load a side takes 10-20 s to import and open its session; each
        # runs its full duration from its own start
        for role, ep in (("slave", {"listen": f"tcp/127.0.0.1:{port}"}),
                         ("master", {"connect": f"tcp/127.0.0.1:{port}"})):
            out = tmp_path / role
            sides[role] = procs.start_side(role, out, session, duration_s=duration,
                                           rerun=rerun or f"save={out / (role + '.rrd')}", **ep)
        for role, p in sides.items():
            assert procs.wait(p, duration + 120) == 0, ph.log_text(tmp_path / role)
        snap = load.snapshot()
    finally:
        report = load.stop()
    print("load:", {k: report.get(k) for k in ("run_queue", "loadavg1_max", "worker_cpu_s", "viewer")
                    if isinstance(report, dict)} if isinstance(report, dict) else report, snap.get("run_queue"))
    assert not load.leftovers()
    for role in ("master", "slave"):
        s = ph.read_summary(tmp_path / role)
        tel = s["rerun"]["telemetry"]
        print(role, {k: s.get(k) for k in ("ticks_run", "ticks_logged", "deadline_miss_ratio")}, tel)
        log = open_log(tmp_path / role / f"{role}.ticklog")
        t = log.rows["tick"]
        assert s["ticks_run"] == s["ticks_logged"] == log.n_rows == tel["recorded"] == tel["logged"], (role, tel)
        assert np.array_equal(t, np.arange(s["first_tick"], s["end_tick"])) and log.torn_bytes == 0
        assert s["ticks_run"] > 0.9 * duration / DT
        assert tel["dropped"] == 0 and tel["unlogged"] == 0 and s["recorder_dropped"] == 0, tel
        assert tel["sent"] + tel["rerun_withheld"] == tel["recorded"], tel
        assert tel["backlog_log_max_s"] < 0.5 * tel["ring_s"], tel
        assert len(ph.read_records(tmp_path / role)["tick"]) == s["ticks_run"]
