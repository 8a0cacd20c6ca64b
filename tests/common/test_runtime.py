"""common.runtime: clocks, real-time setup, the telemetry recorder and the Rerun sink.

The timing tests use generous bounds (shared, noisy 2-vCPU machines). The Rerun tests write .rrd files into a
temporary folder and check them with the ``rerun`` CLI from the venv; XDG_* point at the temporary folder and
``CI=1`` is passed to the CLI (in rerun 0.41 that is what switches the CLI's analytics off; RERUN_ANALYTICS is not
read), so nothing is written to $HOME.
"""

from __future__ import annotations

import gc
import os
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from common.runtime import clock as clock_mod
from common.runtime import (
    LockstepClock,
    RealtimeClock,
    Recorder,
    RerunSink,
    TelemetryProcess,
    gc_freeze_after_setup,
    realtime_setup,
    realtime_teardown,
)

CHANNELS = [
    "position/measured", "position/reference", "velocity/measured", "force/estimated", "force/measured",
    "force/reference", "control/u", "control/sigma", "timing/lateness_us", "timing/busy_us", "link/age_ms",
    "link/stale",
]


# -- LockstepClock -------------------------------------------------------------------------------------------

def test_lockstep_clock_counts_ticks_without_sleeping():
    c = LockstepClock(1e-4)
    assert c.tick == -1
    t0 = time.perf_counter()
    returns = [c.wait() for _ in range(10_000)]
    assert time.perf_counter() - t0 < 1.0  # 10 000 periods of 0.1 ms would be 1 s of sleeping
    assert set(returns) == {1}
    assert c.tick == 9_999 and c.ticks == 10_000
    assert c.t_s == pytest.approx(0.9999)
    s = c.stats()
    assert s["ticks"] == 10_000 and s["misses"] == 0 and s["miss_fraction"] == 0.0


def test_clocks_share_the_interface():
    rt, ls = RealtimeClock(1e-3), LockstepClock(1e-3)
    for name in ("wait", "stats", "reset_stats", "tick", "t_s", "period_s", "period_ns", "deadline_ns"):
        assert hasattr(rt, name) and hasattr(ls, name), name
    assert set(rt.stats()) == set(ls.stats())


@pytest.mark.parametrize("bad", [0.0, -1e-3, float("nan"), float("inf")])
def test_clocks_reject_bad_periods(bad):
    with pytest.raises(ValueError):
        RealtimeClock(bad)
    with pytest.raises(ValueError):
        LockstepClock(bad)


# -- RealtimeClock -------------------------------------------------------------------------------------------

def test_realtime_clock_1khz_average_period_and_tick_accounting():
    period = 1e-3
    c = RealtimeClock(period)
    first = c.wait()  # 1, unless the very first wake-up was already more than a period late
    t_first = time.monotonic()
    n = 0
    while time.monotonic() - t_first < 0.5:
        n += c.wait()
    elapsed = time.monotonic() - t_first
    # Average period from the tick count: within 5 % (ticks are counted against wall time, skipped ones too).
    assert n / (elapsed / period) == pytest.approx(1.0, abs=0.05)
    # Deadlines sit on the absolute grid: the deadline is exactly tick periods after the first one.
    assert c.deadline_ns - c._start_ns == c.tick * c.period_ns
    assert c.ticks == n + first == c.tick + 1
    s = c.stats()
    assert s["wakes"] + s["skipped"] == s["ticks"]
    assert 0.0 <= s["lateness_p50_us"] <= s["lateness_p99_us"] <= s["lateness_max_us"]
    assert s["lateness_max_us"] < period * 1e6  # lateness is measured against the deadline actually served


def test_realtime_clock_skips_ahead_after_a_stall():
    period = 1e-3
    c = RealtimeClock(period)
    for _ in range(20):
        c.wait()
    tick_before = c.tick
    t_stall = time.monotonic()
    time.sleep(0.005)  # a deliberate 5 ms stall of the loop body
    n = c.wait()
    t_after = time.monotonic()
    assert n > 1
    assert c.overruns >= 1
    # The ticks returned cover the wall time that passed: about 5-6 periods, never fewer than the stall.
    assert 5 <= n <= round((t_after - t_stall) / period) + 2
    assert c.tick == tick_before + n
    # ...and it keeps going on the same grid afterwards.
    assert c.wait() >= 1
    assert (c.deadline_ns - c.phase_ns) % c.period_ns == 0


def test_realtime_clock_total_ticks_match_elapsed_time_with_stalls():
    period = 1e-3
    c = RealtimeClock(period)
    c.wait()
    t0 = time.monotonic_ns()
    start_tick = c.tick
    total = 0
    for i in range(300):
        if i % 50 == 25:
            time.sleep(0.004)
        total += c.wait()
    elapsed_ticks = (time.monotonic_ns() - t0) / c.period_ns
    assert c.tick - start_tick == total
    assert abs(total - elapsed_ticks) <= 2


def test_realtime_clock_phase_offsets_the_grid():
    period = 1e-3
    a, b = RealtimeClock(period, 0.0), RealtimeClock(period, period / 2)
    a.wait()
    b.wait()
    assert a.deadline_ns % a.period_ns == 0
    assert b.deadline_ns % b.period_ns == b.period_ns // 2
    assert RealtimeClock(period, 1.25 * period).phase_ns == a.period_ns // 4  # phase is taken modulo the period


def test_realtime_clock_counts_late_ticks(monkeypatch):
    """Lateness above the threshold counts as a miss: make the sleep itself overshoot by 0.7 periods.

    The period is 50 ms so that the 0.3 periods between that lateness and a skipped tick (15 ms) hold on a
    loaded host: with 1 ms (0.3 ms of margin) a busy machine turned most late ticks into skipped ones (3 of 10
    late, seen beside a browser viewer), a different count for the same rule."""
    period_ns = 50_000_000
    c = RealtimeClock(period_ns / 1e9)
    real_sleep = c._sleep_until
    monkeypatch.setattr(c, "_sleep_until", lambda d: real_sleep(d + 7 * period_ns // 10))
    for _ in range(10):
        c.wait()
    s = c.stats()
    assert s["late"] >= 8  # the odd one may be an oversleep on a loaded machine
    assert s["misses"] >= s["late"]
    assert s["lateness_p50_us"] >= 0.65 * period_ns / 1e3


# -- realtime_setup ------------------------------------------------------------------------------------------

def test_realtime_setup_turns_failures_into_warnings(monkeypatch, tmp_path):
    def refuse(*_a, **_k):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(clock_mod, "_mlockall", lambda flags: 1)  # EPERM
    monkeypatch.setattr(clock_mod, "_DMA_FD", None)
    warnings = realtime_setup(priority=80, lock_memory=True, timer_slack_ns=None,
                              dma_latency_path=str(tmp_path / "no_such_device"))
    assert isinstance(warnings, list) and all(isinstance(w, str) for w in warnings)
    text = "\n".join(warnings)
    assert "SCHED_FIFO" in text and "PermissionError" in text
    assert "no_such_device" in text
    assert "mlockall" in text
    assert clock_mod._DMA_FD is None
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # nothing changed for this (the test) thread


def test_realtime_setup_holds_the_latency_request_open(monkeypatch, tmp_path):
    monkeypatch.setattr(os, "sched_setscheduler", lambda *a: None)  # keep the test thread SCHED_OTHER
    monkeypatch.setattr(clock_mod, "_DMA_FD", None)
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    warnings = realtime_setup(lock_memory=False, dma_latency_path=str(dev))
    try:
        assert warnings == []
        assert dev.read_bytes() == b"\x00\x00\x00\x00"  # 0 as a native 32-bit int
        fd = clock_mod._DMA_FD
        assert fd is not None
        os.fstat(fd)  # still open
    finally:
        realtime_teardown()
    assert clock_mod._DMA_FD is None
    with pytest.raises(OSError):
        os.fstat(fd)


def test_cpu_plan_puts_the_loops_apart_and_zenoh_off_its_own_loop():
    from common.runtime.clock import cpu_plan
    m, s = cpu_plan("master", [1, 0]), cpu_plan("slave", [0, 1])
    assert (m.loop, m.zenoh, s.loop, s.zenoh) == (0, (1,), 1, (0,))     # 2 CPUs: Zenoh on the peer loop's CPU
    s4 = cpu_plan("slave", [0, 1, 2, 3])
    assert s4.loop == 1 and s4.zenoh == (0, 2, 3)
    assert cpu_plan("master", [3]) == (None, None)                   # one CPU: no pinning
    with pytest.raises(ValueError, match="role"):
        cpu_plan("relay")


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity on this platform")
def test_realtime_setup_pins_only_the_calling_thread(monkeypatch):
    import threading

    monkeypatch.setattr(os, "sched_setscheduler", lambda *a: None)  # keep SCHED_OTHER
    allowed = os.sched_getaffinity(0)
    cpu = max(allowed)
    seen = {}

    def body():
        seen["warnings"] = realtime_setup(lock_memory=False, dma_latency=False, timer_slack_ns=None, cpu=cpu)
        seen["mine"] = os.sched_getaffinity(0)
        seen["bad"] = realtime_setup(lock_memory=False, dma_latency=False, timer_slack_ns=None, cpu=10_000)

    t = threading.Thread(target=body)
    t.start()
    t.join()
    assert seen["warnings"] == [] and seen["mine"] == {cpu}
    assert any("CPU 10000" in w and "not pinned" in w for w in seen["bad"])
    assert os.sched_getaffinity(0) == allowed                       # the test's own thread is untouched


def test_timer_slack_is_set_and_restored():
    import ctypes

    libc = clock_mod._LIBC
    get = lambda: libc.prctl(clock_mod._PR_GET_TIMERSLACK, 0, 0, 0, 0)  # noqa: E731
    before = get()
    try:
        assert clock_mod.set_timer_slack(1) is None
        assert get() == 1
    finally:
        libc.prctl(clock_mod._PR_SET_TIMERSLACK, ctypes.c_ulong(before), 0, 0, 0)
    assert get() == before


def test_gc_freeze_after_setup_freezes_and_can_disable():
    was_enabled = gc.isenabled()
    try:
        assert gc_freeze_after_setup(disable=True) > 0
        assert gc.get_freeze_count() > 0 and not gc.isenabled()
        assert clock_mod.gc_collect_young() >= 0
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()


# -- Recorder ------------------------------------------------------------------------------------------------

def test_recorder_round_trip():
    r = Recorder(CHANNELS, 100)
    rows = [(k, tuple(float(k * 100 + j) for j in range(len(CHANNELS)))) for k in range(37)]
    for k, vals in rows:
        assert r.record(k, vals)
    assert len(r) == 37
    out = r.flush()
    assert set(out) == {"tick", *CHANNELS}
    assert out["tick"].dtype == np.int64 and out["force/estimated"].dtype == np.float64
    np.testing.assert_array_equal(out["tick"], np.arange(37))
    for j, name in enumerate(CHANNELS):
        np.testing.assert_array_equal(out[name], [vals[j] for _, vals in rows])
    assert len(r) == 0 and r.flush()["tick"].size == 0
    # the flushed arrays are copies: later records do not change them
    r.record(99, (0.0,) * len(CHANNELS))
    assert out["tick"][0] == 0


def test_recorder_overflow_drops_and_counts_never_grows():
    r = Recorder(["a", "b"], 10)
    accepted = [r.record(k, (float(k), -float(k))) for k in range(25)]
    assert accepted == [True] * 10 + [False] * 15
    assert r.dropped == 15 and len(r) == 10 and r.capacity == 10
    out = r.flush()
    np.testing.assert_array_equal(out["tick"], np.arange(10))  # the oldest rows are kept, contiguous
    assert r.record(100, (1.0, 2.0)) and r.dropped == 15


def test_recorder_rejects_bad_rows_and_channels():
    r = Recorder(["a", "b"], 4)
    with pytest.raises(ValueError):
        r.record(0, (1.0,))
    with pytest.raises(ValueError):
        Recorder(["a", "a"], 4)
    with pytest.raises(ValueError):
        Recorder(["tick"], 4)
    with pytest.raises(ValueError):
        Recorder(["a"], 0)


def test_recorder_record_does_not_allocate():
    r = Recorder(CHANNELS, 1 << 17)  # room for all 100k rows: every record takes the write path
    vals = tuple(float(j) for j in range(len(CHANNELS)))
    for k in range(1000):  # warm up
        r.record(k, vals)
    r.flush()
    record = r.record
    tracemalloc.start()
    try:
        base, _ = tracemalloc.get_traced_memory()
        for k in range(100_000):
            record(k, vals)
        after, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert len(r) == 100_000 and r.dropped == 0
    assert after - base < 4096  # flat: no lasting allocation per record
    assert peak - base < 64 * 1024
    # the full-buffer path does not allocate either
    small = Recorder(CHANNELS, 16)
    tracemalloc.start()
    try:
        base, _ = tracemalloc.get_traced_memory()
        for k in range(100_000):
            small.record(k, vals)
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert small.dropped == 100_000 - 16 and after - base < 4096


def test_recorder_record_is_fast():
    r = Recorder(CHANNELS, 1 << 17)
    vals = tuple(float(j) for j in range(len(CHANNELS)))
    record = r.record
    best = float("inf")
    for _ in range(5):
        r.flush()
        t0 = time.perf_counter()
        for k in range(20_000):
            record(k, vals)
        best = min(best, (time.perf_counter() - t0) / 20_000)
    assert best < 10e-6  # target < 2 us; 10 us bound for a loaded shared machine


# -- RerunSink -----------------------------------------------------------------------------------------------

RERUN_CLI = Path(sys.executable).with_name("rerun")


@pytest.fixture
def rerun_env(tmp_path, monkeypatch):
    for var in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
        monkeypatch.setenv(var, str(tmp_path / var.lower()))
    monkeypatch.setenv("RERUN_ANALYTICS", "0")
    env = dict(os.environ, CI="1")
    return tmp_path, env


def _rerun(env, *args) -> subprocess.CompletedProcess:
    if not RERUN_CLI.exists():
        pytest.skip(f"rerun CLI not found at {RERUN_CLI}")
    return subprocess.run([str(RERUN_CLI), *args], env=env, capture_output=True, text=True, timeout=120)


def _batches(n_batches, rows, dt_s=1e-4):
    r = Recorder(CHANNELS, rows)
    for b in range(n_batches):
        for k in range(b * rows, (b + 1) * rows):
            r.record(k, tuple(np.sin(k * dt_s * (j + 1)) for j in range(len(CHANNELS))))
        yield r.flush()


def test_rerun_sink_save_writes_a_valid_rrd_with_the_entity_paths(rerun_env):
    tmp_path, env = rerun_env
    path = tmp_path / "master.rrd"
    sink = RerunSink("rec-test-1", "teleop_test", "master", "save", path=str(path))
    assert sink.mode == "save" and sink.warnings == []
    assert sink.send_blueprint()
    for batch in _batches(3, 500):
        assert sink.send(batch, batch["tick"], 1e-4)
    sink.close()
    assert sink.errors == 0 and sink.batches_sent == 3 and sink.rows_sent == 1500
    assert path.stat().st_size > 0
    verify = _rerun(env, "rrd", "verify", str(path))
    assert verify.returncode == 0, verify.stderr
    printed = _rerun(env, "rrd", "print", "-v", str(path))
    assert printed.returncode == 0, printed.stderr
    for name in CHANNELS:
        assert f"/master/{name}" in printed.stdout
    assert "rec-test-1" in printed.stdout and "Blueprint" in printed.stdout


def test_two_sinks_share_one_recording_id(rerun_env):
    tmp_path, env = rerun_env
    sinks = {side: RerunSink("shared-rec-42", "teleop_test", side, "save", path=str(tmp_path / f"{side}.rrd"))
             for side in ("master", "slave")}
    for batch in _batches(2, 250):
        for sink in sinks.values():
            assert sink.send(batch, batch["tick"], 1e-4)
    for sink in sinks.values():
        sink.close()
    for side in ("master", "slave"):
        f = tmp_path / f"{side}.rrd"
        assert _rerun(env, "rrd", "verify", str(f)).returncode == 0
        out = _rerun(env, "rrd", "print", "-v", str(f)).stdout
        assert "shared-rec-42" in out
        assert f"/{side}/force/estimated" in out
        other = "slave" if side == "master" else "master"
        assert f"/{other}/" not in out


def _scalar_rows(printed: str) -> dict[str, int]:
    """Rows of every temporal Scalars chunk per entity, from ``rerun rrd print -v``."""
    import re

    rows: dict[str, int] = {}
    for m in re.finditer(r"with (\d+) rows .*? - (/\S+) - data columns: \[[^\]]*Scalars:scalars", printed):
        rows[m.group(2)] = rows.get(m.group(2), 0) + int(m.group(1))
    return rows


def test_rerun_sink_splits_a_saved_recording_into_verified_segments_with_every_row(rerun_env):
    """rerun's file sink keeps a footer entry per chunk in memory until the file closes: the sink closes its file
    every segment_s and goes on in <stem>-001.rrd ...; every segment verifies, holds the recording id and the
    entities' styles, the first the blueprint, and together they hold every row once."""
    from common.runtime.recorder import rrd_segments

    tmp_path, env = rerun_env
    path = tmp_path / "master.rrd"
    sink = RerunSink("rec-seg-1", "teleop_test", "master", "save", path=str(path), segment_s=0.2,
                     simplify=False)      # every row counted: the simplification has its own test
    assert sink.send_blueprint()
    for batch in _batches(6, 200):
        assert sink.send(batch, batch["tick"], 1e-4)
        time.sleep(0.12)
    sink.close()
    assert sink.errors == 0 and sink.warnings == [] and sink.rows_sent == 1200
    assert sink.path == str(path) and len(sink.paths) >= 3
    assert sink.paths[1] == str(tmp_path / "master-001.rrd")
    assert rrd_segments(path) == sink.paths
    verify = _rerun(env, "rrd", "verify", *sink.paths)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    total: dict[str, int] = {}
    for f in sink.paths:
        printed = _rerun(env, "rrd", "print", "-v", f)
        assert printed.returncode == 0, printed.stderr
        out = printed.stdout
        assert "rec-seg-1" in out
        # the blueprint in the first segment only (each send_blueprint keeps memory inside rerun for good)
        assert ("Blueprint" in out) == (f == sink.paths[0]), f
        for name in CHANNELS:
            assert f"/master/{name}@SeriesLines:names" in out, (f, name)
        for ent, n in _scalar_rows(out).items():
            total[ent] = total.get(ent, 0) + n
    assert total == {f"/master/{name}": 1200 for name in CHANNELS}


def test_rerun_sink_one_file_without_segments_and_a_failed_segment_keeps_the_file(rerun_env, monkeypatch):
    import common.runtime.recorder as recorder_mod

    tmp_path, env = rerun_env
    one = RerunSink("rec-seg-2", "teleop_test", "slave", "save", path=str(tmp_path / "one.rrd"), segment_s=None)
    for batch in _batches(3, 100):
        assert one.send(batch, batch["tick"], 1e-4)
        time.sleep(0.05)
    one.close()
    assert one.paths == [str(tmp_path / "one.rrd")] and not (tmp_path / "one-001.rrd").exists()

    real = recorder_mod._segment_path
    monkeypatch.setattr(recorder_mod, "_segment_path",
                        lambda p, i: real(p, i) if i == 0 else str(tmp_path / "missing" / f"x-{i}.rrd"))
    sink = RerunSink("rec-seg-3", "teleop_test", "slave", "save", path=str(tmp_path / "s.rrd"), segment_s=0.05,
                     simplify=False)
    for batch in _batches(4, 100):
        assert sink.send(batch, batch["tick"], 1e-4)  # a segment that cannot be opened never fails a send
        time.sleep(0.08)
    sink.close()
    assert sink.paths == [str(tmp_path / "s.rrd")] and sink.errors == 0
    assert len([w for w in sink.warnings if "new segment" in w]) == 1  # warned once
    assert _rerun(env, "rrd", "verify", str(tmp_path / "s.rrd")).returncode == 0
    rows = _scalar_rows(_rerun(env, "rrd", "print", "-v", str(tmp_path / "s.rrd")).stdout)
    assert rows == {f"/slave/{name}": 400 for name in CHANNELS}


def test_rerun_sink_never_raises_into_the_loop(rerun_env):
    tmp_path, _ = rerun_env
    sink = RerunSink("rec-err", "teleop_test", "slave", "save", path=str(tmp_path / "s.rrd"))
    bad = {"position/measured": np.zeros(3)}
    assert sink.send(bad, np.arange(5), 1e-4) is False  # length mismatch inside rerun
    assert sink.send(bad, np.arange(5), 1e-4) is False
    assert sink.errors == 2
    assert len([w for w in sink.warnings if "send failed" in w]) == 1  # reported once
    assert sink.send({"position/measured": np.zeros(5)}, np.arange(5), 1e-4) is True
    sink.close()
    sink.close()  # idempotent
    assert sink.send({"position/measured": np.zeros(5)}, np.arange(5), 1e-4) is False  # closed: no-op


def test_rerun_sink_off_and_spawn_fallback(rerun_env, monkeypatch):
    tmp_path, _ = rerun_env
    off = RerunSink("r", "a", "master", "off")
    assert not off.enabled and off.send({"x": np.zeros(2)}, np.arange(2), 1e-4) is False
    off.close()
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    sp = RerunSink("r", "a", "master", "spawn", path=str(tmp_path / "spawned.rrd"))
    assert sp.mode == "save" and any("spawn" in w for w in sp.warnings)
    assert sp.send({"x": np.zeros(2)}, np.arange(2), 1e-4)
    sp.close()
    assert (tmp_path / "spawned.rrd").stat().st_size > 0
    with pytest.raises(ValueError):
        RerunSink("r", "a", "master", "bogus")


# -- TelemetryProcess ----------------------------------------------------------------------------------------

def _paced(tp, n, rows_per_burst=200, burst_s=0.02):
    """Record rows 0 .. n-1 at about the loop's rate (bursts of ``rows_per_burst`` every ``burst_s``)."""
    vals = tuple(float(j) for j in range(len(CHANNELS)))
    t0 = time.monotonic()
    for k in range(n):
        assert tp.record(k, vals)
        if k % rows_per_burst == rows_per_burst - 1:
            time.sleep(max(0.0, t0 + (k + 1) / rows_per_burst * burst_s - time.monotonic()))


def test_telemetry_process_sends_the_rows_from_a_child(rerun_env):
    """Rerun only (no tick log): a child sends the rows; whatever it could not send in time is counted, never
    waited for (sent + withheld == recorded, exactly), and the recording holds exactly the rows sent."""
    tmp_path, env = rerun_env
    path = tmp_path / "slave.rrd"
    tp = TelemetryProcess(CHANNELS, 4096, 1e-4, interval_s=0.02, blueprint=True,
                          recording_id="tp-rec", app_id="teleop_test", side="slave", mode="save", path=str(path),
                          simplify=False)       # every row counted: the simplification has its own test
    assert tp.warnings == [] and tp.alive and set(tp.pids) == {"rerun"}
    _paced(tp, 12_000)
    final = tp.close()
    assert final["recorded"] == 12_000 and final["dropped"] == 0 and final["errors"] == 0
    assert final["sent"] + final["rerun_withheld"] == 12_000 and final["sent"] > 6000, final
    assert final["rerun_mode"] == "save" and final["alive"] is False and "logged" not in final
    assert tp.warnings == []
    assert _rerun(env, "rrd", "verify", str(path)).returncode == 0
    out = _rerun(env, "rrd", "print", "-v", str(path)).stdout
    assert "tp-rec" in out and "/slave/link/age_ms" in out
    assert _scalar_rows(out)["/slave/link/age_ms"] == final["sent"]
    assert tp.close() == final  # idempotent


def test_telemetry_process_child_writes_segments_holding_every_row(rerun_env):
    from common.runtime.recorder import STRIDE_CHANNEL, rrd_segments

    tmp_path, env = rerun_env
    path = tmp_path / "master.rrd"
    tp = TelemetryProcess(CHANNELS, 20_000, 1e-4, interval_s=0.05, recording_id="tp-seg", app_id="teleop_test",
                          side="master", mode="save", path=str(path), segment_s=0.3, simplify=False)
    _paced(tp, 12_000, rows_per_burst=1000, burst_s=0.1)
    final = tp.close()
    assert final["sent"] + final["rerun_withheld"] == 12_000 and final["sent"] > 6000, final
    assert final["errors"] == 0 and tp.warnings == []
    files = rrd_segments(path)
    assert len(files) >= 2
    assert _rerun(env, "rrd", "verify", *files).returncode == 0
    total: dict[str, int] = {}
    for f in files:
        for ent, n in _scalar_rows(_rerun(env, "rrd", "print", "-v", f).stdout).items():
            total[ent] = total.get(ent, 0) + n
    assert total == {f"/master/{name}": final["sent"] for name in [*CHANNELS, STRIDE_CHANNEL]}


def test_the_live_view_is_thinned_within_its_tolerance_and_the_file_holds_what_was_sent(rerun_env):
    """With the line simplification (the default), a smooth channel and a flag go to Rerun as a few points
    each, the file holds exactly the points the sink counted per entity, and TelemetryProcess reports them.
    The bound itself (every tick within the tolerance) is tests/common/test_simplify.py's."""
    tmp_path, env = rerun_env
    sink = RerunSink("rec-thin", "teleop_test", "master", "save", path=str(tmp_path / "m.rrd"))
    n = 2500
    ticks = np.arange(n, dtype=np.int64)
    batch = {name: np.zeros(n) for name in CHANNELS}
    batch["position/true"] = np.sin(2 * np.pi * 0.5 * ticks * 1e-4)       # smooth
    batch["link/safe"] = (ticks >= 1000).astype(float)                      # a step
    # noise well above the lateness's 10 us floor (SIMPLIFY_ABS): kept
    batch["timing/lateness_us"] = np.random.default_rng(0).normal(0, 200, n)
    # the data's age jittering by 0-3 ticks (0-0.3 ms), under its 0.5 ms floor: a few points
    batch["link/age_ms"] = 0.1 * np.random.default_rng(1).integers(0, 4, n)
    for k in range(4):
        assert sink.send(batch, ticks + k * n, 1e-4)
    sink.close()
    pts = sink.points_by_channel
    assert pts["link/safe"] <= 4 * 4 and pts["position/true"] < 0.05 * 4 * n
    assert pts["timing/lateness_us"] > 0.9 * 4 * n
    assert pts["link/age_ms"] < 0.01 * 4 * n
    assert sink.values_offered == 4 * n * len(batch) and sink.points_sent == sum(pts.values())
    out = _rerun(env, "rrd", "print", "-v", str(tmp_path / "m.rrd")).stdout
    assert _scalar_rows(out) == {f"/master/{name}": pts[name] for name in batch}


def test_telemetry_process_never_waits_for_rerun(rerun_env):
    """Without a tick log nobody holds the ring: a sender that does not keep up (here it reads once, at close)
    gets what is still in the ring; the rest is withheld and counted, none dropped."""
    tmp_path, _ = rerun_env
    tp = TelemetryProcess(["a", "b"], 100, 1e-3, interval_s=30.0,
                          recording_id="tp2", app_id="teleop_test", side="master", mode="save",
                          path=str(tmp_path / "m.rrd"))
    t0 = time.monotonic()
    assert all(tp.record(k, (1.0, 2.0)) for k in range(1000))
    final = tp.close()
    assert final["dropped"] == 0 and final["recorded"] == 1000
    assert 0 < final["sent"] <= 100 and final["sent"] + final["rerun_withheld"] == 1000, final
    assert time.monotonic() - t0 < 20.0  # close does not wait out the 30 s interval


def test_telemetry_process_record_is_fast_and_does_not_allocate(tmp_path):
    tp = TelemetryProcess(CHANNELS, 100_000, 1e-4, interval_s=0.25, mode="off", recording_id="fast",
                          app_id="teleop_test", side="master", log_path=tmp_path / "f.ticklog")
    try:
        record = tp.record
        vals = tuple(float(j) for j in range(len(CHANNELS)))
        best = 1.0
        k = 0
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(20_000):
                record(k, vals)
                k += 1
            best = min(best, (time.perf_counter() - t0) / 20_000)
            time.sleep(0.3)   # let the writer release the rows
        assert best < 10e-6, best
        tracemalloc.start()
        try:
            base, _ = tracemalloc.get_traced_memory()
            for _ in range(20_000):
                record(k, vals)
                k += 1
            after, _ = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        assert after - base < 4096  # flat: no lasting allocation per record (the heartbeat check included)
    finally:
        final = tp.close()
    assert final["dropped"] == 0 and final["logged"] == k
