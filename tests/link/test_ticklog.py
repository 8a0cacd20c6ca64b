"""Nothing lost: the tick log (``common.runtime.ticklog``) and the side processes that write it.

Unit tests of the format (round trip, torn tail, corrupt files, following a growing log, the CLI), of the
telemetry child that writes it (it outlives a SIGKILLed parent; a dead child's rows are salvaged at close), and
real processes: ticks logged == ticks run for a normal run, and a SIGKILLed side leaves a readable log that
reaches to within 0.5 s of the kill (its child drains the ring) or, child killed too, to its last chunk.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from common.runtime.recorder import Recorder, TelemetryProcess
from common.runtime.ticklog import (MAGIC, TickLogError, TickLogTail, TickLogWriter, open_log, read_log,
                                    row_dtype)

sys.path.insert(0, str(Path(__file__).resolve().parent))
import proc_helpers as ph  # noqa: E402

CH = ("position/true", "force/true", "timing/held")


def _batch(k0: int, n: int, rng: np.random.Generator) -> dict:
    b = {"tick": np.arange(k0, k0 + n, dtype=np.int64)}
    for c in CH:
        b[c] = rng.standard_normal(n)
    return b


def _write(path: Path, sizes=(2500, 2500, 1000), seed=0) -> dict:
    rng = np.random.default_rng(seed)
    batches, k = [], 0
    with TickLogWriter.create(path, CH, dt_s=1e-4, meta={"side": "slave"}) as w:
        for n in sizes:
            b = _batch(k, n, rng)
            if k == 0:   # special values go through bit for bit
                b["force/true"][:4] = [np.nan, np.inf, -np.inf, -0.0]
            assert w.write_columns(b) == n
            batches.append(b)
            k += n
    return {c: np.concatenate([b[c] for b in batches]) for c in ("tick",) + CH}


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k], equal_nan=True)
                                        for k in a)


# -- format ----------------------------------------------------------------------------------------------------

def test_round_trip_bit_for_bit(tmp_path):
    p = tmp_path / "a.ticklog"
    want = _write(p)
    got = read_log(p)
    assert _same(got, want)
    assert np.signbit(got["force/true"][3])                       # -0.0 kept
    log = open_log(p)
    assert (log.n_rows, log.chunks, log.torn_bytes) == (6000, 3, 0)
    assert log.channels == list(CH) and log.dt_s == 1e-4 and log.header["meta"] == {"side": "slave"}
    # the file is the packed rows plus 12 bytes per chunk plus the header: compact
    assert p.stat().st_size == log.end_offset
    assert p.stat().st_size - 6000 * 8 * (len(CH) + 1) - 3 * 12 < 400


def test_matches_the_recorder_layout(tmp_path):
    rec = Recorder(CH, 100)
    for k in range(50):
        rec.record(k, (k * 0.5, -k, float(k % 2)))
    cols = rec.flush()
    with TickLogWriter.create(tmp_path / "r.ticklog", CH, dt_s=1e-4) as w:
        w.write_columns(cols)
    assert _same(read_log(tmp_path / "r.ticklog"), cols)


def test_empty_log_reads_as_no_rows(tmp_path):
    TickLogWriter.create(tmp_path / "e.ticklog", CH, dt_s=1e-4).close()
    r = read_log(tmp_path / "e.ticklog")
    assert set(r) == {"tick", *CH} and all(len(v) == 0 for v in r.values())


@pytest.mark.parametrize("cut", [1, 3, 11, 12, 13, 5000, -1])
def test_torn_tail_is_dropped_and_reported(tmp_path, cut):
    """A writer killed inside its last write leaves a prefix of that chunk: the rows before it read back."""
    p = tmp_path / "t.ticklog"
    want = _write(p, sizes=(2500, 2500, 1000))
    size = p.stat().st_size
    last_chunk = 12 + 1000 * 8 * (len(CH) + 1)
    keep = size - last_chunk + (cut if cut > 0 else last_chunk + cut)
    with open(p, "r+b") as f:
        f.truncate(keep)
    log = open_log(p)
    assert log.n_rows == 5000 and log.torn_bytes == keep - (size - last_chunk)
    assert _same(log.columns(), {k: v[:5000] for k, v in want.items()})
    # a writer continuing the file first cuts the torn tail off, so the file stays readable
    with TickLogWriter.append_to(p) as w:
        w.write_columns({k: v[5000:] for k, v in want.items()})
    assert _same(read_log(p), want) and open_log(p).torn_bytes == 0


def test_corrupt_files_fail_with_one_clear_error(tmp_path):
    p = tmp_path / "c.ticklog"
    _write(p)
    good = p.read_bytes()
    hdr_end = len(good) - 6000 * 8 * (len(CH) + 1) - 3 * 12

    def bad(data: bytes, match: str):
        q = tmp_path / "bad.ticklog"
        q.write_bytes(data)
        with pytest.raises(TickLogError, match=match):
            read_log(q)

    flipped = bytearray(good)
    flipped[hdr_end + 12 + 100] ^= 0x40                          # a bit in the first chunk's payload
    bad(bytes(flipped), rf"checksum mismatch in chunk 0 at offset {hdr_end}\b")
    second = hdr_end + 12 + 2500 * 32
    marked = bytearray(good)
    marked[second:second + 4] = b"XXXX"
    bad(bytes(marked), rf"bad chunk mark b'XXXX' at offset {second} \(chunk 1\)")
    last = bytearray(good)
    last[-1] ^= 0xFF                                             # a complete last chunk that is wrong: corrupt
    bad(bytes(last), "checksum mismatch in chunk 2")
    bad(b"PK\x03\x04 not a log at all", "not a tick log")
    bad(b"", "empty file, not a tick log")
    bad(MAGIC[:7] + b"\x02" + good[8:], "version 2 is not supported")
    bad(good[:8] + (1 << 30).to_bytes(4, "little") + good[12:], "header length 1073741824 at offset 8")
    garbled = bytearray(good)
    garbled[13] = ord("{")                                      # {{"format"...: not JSON
    bad(bytes(garbled), "corrupt tick log header")
    bad(good[:5], "truncated tick log header")
    with pytest.raises(TickLogError, match="cannot read tick log"):
        read_log(tmp_path / "missing.ticklog")


def test_writer_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="unique"):
        TickLogWriter.create(tmp_path / "x", ("a", "a"), dt_s=1e-4)
    with pytest.raises(ValueError, match="dt_s"):
        TickLogWriter.create(tmp_path / "x", ("a",), dt_s=0.0)
    with TickLogWriter.create(tmp_path / "x", ("a",), dt_s=1e-4) as w:
        with pytest.raises(ValueError, match="dtype"):
            w.write_rows(np.zeros(3, dtype=row_dtype(2)))


def test_a_chunk_from_parts_equals_one_from_rows(tmp_path):
    """write_buffers: a chunk whose bytes come in pieces (the two halves of a wrapped ring), written in place."""
    rng = np.random.default_rng(3)
    b = _batch(0, 300, rng)
    rows = np.empty(300, dtype=row_dtype(len(CH)))
    rows["tick"] = b["tick"]
    for j, c in enumerate(CH):
        rows[f"c{j}"] = b[c]
    raw = memoryview(rows.view(np.uint8))
    cut = 117 * rows.dtype.itemsize
    with TickLogWriter.create(tmp_path / "a", CH, dt_s=1e-4) as w:
        assert w.write_buffers(300, [raw[:cut], raw[cut:]]) == 300
        with pytest.raises(ValueError, match="bytes"):
            w.write_buffers(299, [raw])
    with TickLogWriter.create(tmp_path / "b", CH, dt_s=1e-4) as w:
        w.write_rows(rows)
    assert (tmp_path / "a").read_bytes() == (tmp_path / "b").read_bytes()


def test_a_failed_write_leaves_no_torn_chunk_behind(tmp_path, monkeypatch):
    """A write that fails half-way (a full disk) is cut back, so the next chunk does not follow a torn one (which
    would make the whole file corrupt) and the same rows can be written again."""
    import errno

    import common.runtime.ticklog as tl

    p = tmp_path / "f.ticklog"
    want = _write(p, sizes=(100,))
    real = os.writev

    def half_then_enospc(fd, bufs):
        real(fd, [bytes(memoryview(bufs[0])[:10])])   # part of the chunk reaches the file, then the disk is full
        raise OSError(errno.ENOSPC, "No space left on device")

    rng = np.random.default_rng(4)
    more = _batch(100, 50, rng)
    with TickLogWriter.append_to(p) as w:
        monkeypatch.setattr(tl.os, "writev", half_then_enospc)
        with pytest.raises(OSError, match="No space"):
            w.write_columns(more)
        monkeypatch.setattr(tl.os, "writev", real)
        assert w.rows_written == 100 and open_log(p).torn_bytes == 0
        w.write_columns(more)
    got = read_log(p)
    assert _same(got, {k: np.concatenate([want[k], more[k]]) for k in want})


def test_tail_follows_a_growing_log(tmp_path):
    p = tmp_path / "g.ticklog"
    tail = TickLogTail(p)
    assert tail.poll() is None                                   # not there yet
    rng = np.random.default_rng(1)
    w = TickLogWriter.create(p, CH, dt_s=1e-4)
    assert len(tail.poll()["tick"]) == 0
    w.write_columns(_batch(0, 100, rng))
    chunk = _batch(100, 50, rng)
    rows = np.empty(50, dtype=row_dtype(len(CH)))
    rows["tick"] = chunk["tick"]
    for j, c in enumerate(CH):
        rows[f"c{j}"] = chunk[c]
    with open(p, "ab") as f:                                     # a half-written chunk: not returned yet
        f.write(b"TKCH" + (50).to_bytes(4, "little"))
    got = tail.poll()
    assert np.array_equal(got["tick"], np.arange(100))
    assert len(tail.poll()["tick"]) == 0
    os.truncate(p, tail.offset)
    w.write_columns(chunk)
    got = tail.poll()
    assert np.array_equal(got["tick"], np.arange(100, 150)) and np.array_equal(got[CH[0]], chunk[CH[0]])
    assert tail.rows_read == 150
    w.close()


def test_cli_summary_and_npz(tmp_path):
    p = tmp_path / "s.ticklog"
    want = _write(p)
    env = ph.child_env()
    r = subprocess.run([sys.executable, "-m", "common.runtime.ticklog", str(p), "--json", "--npz",
                        str(tmp_path / "s.npz")], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert (info["rows"], info["first_tick"], info["last_tick"], info["missing_ticks"]) == (6000, 0, 5999, 0)
    with np.load(tmp_path / "s.npz") as z:
        assert _same({k: z[k] for k in z.files}, want)
    (tmp_path / "bad.ticklog").write_bytes(b"garbage")
    r = subprocess.run([sys.executable, "-m", "common.runtime.ticklog", str(tmp_path / "bad.ticklog")],
                       capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 1 and "ticklog: error:" in r.stderr and "not a tick log" in r.stderr


# -- the telemetry child writes it -------------------------------------------------------------------------

def _contiguous(ticks: np.ndarray, first: int, n: int) -> bool:
    return len(ticks) == n and np.array_equal(ticks, np.arange(first, first + n))


def test_child_logs_every_row_and_survives_a_sigkilled_parent(tmp_path):
    """The parent records 20,000 rows and SIGKILLs itself: its child still writes every one of them."""
    log = tmp_path / "k.ticklog"
    script = textwrap.dedent(f"""
        import os, signal, sys, time
        from common.runtime.recorder import TelemetryProcess
        tp = TelemetryProcess(("a", "b"), 100_000, 1e-4, interval_s=0.25, mode="off", recording_id="k",
                              app_id="t", side="slave", log_path={str(log)!r})
        for k in range(20_000):
            tp.record(k, (k * 1.0, -1.0))
        print(tp._proc.pid, flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=ph.child_env(),
                       timeout=60)
    assert p.returncode == -signal.SIGKILL, p.stderr
    child = int(p.stdout.split()[0])
    end = time.monotonic() + 20
    while Path(f"/proc/{child}").exists() and time.monotonic() < end:
        time.sleep(0.05)
    r = read_log(log)
    assert _contiguous(r["tick"], 0, 20_000) and np.array_equal(r["a"], np.arange(20_000.0))


def test_rows_a_dead_child_left_are_salvaged_at_close(tmp_path):
    log = tmp_path / "s.ticklog"
    tp = TelemetryProcess(("a",), 10_000, 1e-4, interval_s=0.05, mode="off", recording_id="s", app_id="t",
                          side="master", log_path=log)
    for k in range(500):
        tp.record(k, (float(k),))
    end = time.monotonic() + 20
    while tp.stats()["logged"] < 500 and time.monotonic() < end:
        time.sleep(0.02)
    assert tp.stats()["logged"] == 500
    tp._proc.kill()                                              # the child dies (say, a crash)
    tp._proc.wait(timeout=10)
    for k in range(500, 800):
        tp.record(k, (float(k),))
    final = tp.close()
    assert final["salvaged"] == 300 and final["logged"] == 800 and final["dropped"] == 0
    r = read_log(log)
    assert _contiguous(r["tick"], 0, 800) and np.array_equal(r["a"], np.arange(800.0))
    assert any("appended 300" in w for w in tp.warnings)


def test_an_unwritable_log_path_fails_at_once(tmp_path):
    with pytest.raises(OSError):
        TelemetryProcess(("a",), 100, 1e-4, mode="off", recording_id="u", app_id="t", side="master",
                         log_path=tmp_path / "no" / "such" / "dir" / "x.ticklog")


# -- real side processes -------------------------------------------------------------------------------------

def _check_log_matches_summary(out: Path, role: str) -> dict:
    s = ph.read_summary(out)
    log = open_log(out / f"{role}.ticklog")
    rec = ph.read_records(out)
    t = log.rows["tick"]
    assert s["ticks_run"] == s["ticks_logged"] == log.n_rows == len(rec["tick"]), (s["ticks_run"], log.n_rows,
                                                                                 s.get("rerun"), s.get("log"))
    assert _contiguous(t, s["first_tick"], s["ticks_run"]) and s["end_tick"] == t[-1] + 1
    assert log.torn_bytes == 0 and s["recorder_dropped"] == 0
    held = rec["timing/held"]
    assert int(held.sum()) == s["ticks_held"] and set(np.unique(held)) <= {0.0, 1.0}
    assert np.all(rec["timing/lateness_us"][held == 1.0] >= 100.0 * 0.5)   # held = integrated after its deadline
    return s


@pytest.fixture
def procs():
    p = ph.Procs()
    yield p
    p.cleanup()


def test_normal_run_logs_every_tick_it_runs(tmp_path, procs):
    port = ph.free_port()
    session = f"tlog{os.getpid()}{int(time.time() * 1e3) % 100000}"
    start = time.monotonic() + 4.0
    s = procs.start_side("slave", tmp_path / "slave", session, listen=f"tcp/127.0.0.1:{port}", duration_s=2.0,
                         start_at=start)
    m = procs.start_side("master", tmp_path / "master", session, connect=f"tcp/127.0.0.1:{port}", duration_s=2.0,
                         start_at=start)
    assert procs.wait(s, 45) == 0, ph.log_text(tmp_path / "slave")
    assert procs.wait(m, 45) == 0, ph.log_text(tmp_path / "master")
    for role in ("master", "slave"):
        summ = _check_log_matches_summary(tmp_path / role, role)
        why = {k: summ.get(k) for k in ("first_tick", "end_tick", "ticks_run", "ticks_logged", "ticks_planned")}
        assert summ["end_tick"] >= summ["ticks_planned"] + 200, why     # the run and its safe-state tail
        assert summ["first_tick"] < 2.0 / 1e-4, why                     # it started near the shared instant


def _telemetry_child(pid: int) -> int:
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmd = (d / "cmdline").read_bytes()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == pid and b"_telemetry_main" in cmd and b"\x00log\x00" in cmd:   # the tick-log writer
            return int(d.name)
    raise AssertionError(f"no tick-log writer child of pid {pid}")


def _wait_gone(pid: int, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            st = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            return
        if st.rsplit(")", 1)[1].split()[0] == "Z":
            return
        time.sleep(0.05)
    raise AssertionError(f"pid {pid} still running after {timeout_s} s")


def test_sigkilled_sides_leave_a_readable_log(tmp_path, procs):
    """Slave: the process alone is SIGKILLed, its telemetry child drains the ring into the log. Master: process
    and telemetry child are SIGKILLed together, the log ends at the child's last chunk (flushed every 0.25 s)."""
    port = ph.free_port()
    session = f"tkill{os.getpid()}{int(time.time() * 1e3) % 100000}"
    start = time.monotonic() + 3.0
    s = procs.start_side("slave", tmp_path / "slave", session, listen=f"tcp/127.0.0.1:{port}", duration_s=30,
                         start_at=start)
    m = procs.start_side("master", tmp_path / "master", session, connect=f"tcp/127.0.0.1:{port}", duration_s=30,
                         start_at=start)
    time.sleep(max(0.0, start + 2.5 - time.monotonic()))
    s_child, m_child = _telemetry_child(s.pid), _telemetry_child(m.pid)
    t_kill = time.monotonic()
    os.kill(m_child, signal.SIGKILL)
    os.kill(m.pid, signal.SIGKILL)
    os.kill(s.pid, signal.SIGKILL)
    for p in (s, m):
        p.wait(timeout=10)
    _wait_gone(s_child, 15)
    _wait_gone(m_child, 5)
    assert not (tmp_path / "slave" / "summary.json").exists()        # really killed: no orderly shutdown
    dt = 1e-4
    kill_tick = (t_kill - start) / dt
    for role, bound_s in (("slave", 0.5), ("master", 0.5)):
        log = open_log(tmp_path / role / f"{role}.ticklog")           # readable (a torn tail at most)
        t = log.rows["tick"]
        assert len(t) > 1.5 / dt and _contiguous(t, int(t[0]), len(t))
        assert t[-1] <= kill_tick + 0.05 / dt                          # nothing after the kill
        print(f"{role}: last logged tick {(kill_tick - t[-1]) * dt * 1e3:.0f} ms before the kill, torn tail "
              f"{log.torn_bytes} bytes")
        assert t[-1] >= kill_tick - bound_s / dt, (role, (kill_tick - t[-1]) * dt)
    st = open_log(tmp_path / "slave" / "slave.ticklog").rows["tick"][-1]
    assert st >= kill_tick - 0.1 / dt                                  # the child drained up to the last tick
