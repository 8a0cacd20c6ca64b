"""Memory of the telemetry child's Rerun sink over time: ``python -m bench.telemetry_mem --minutes M --variant NAME``.

How it is measured: one process (this one, re-executed with the variant's environment) runs a ``RerunSink`` the
way ``_telemetry_main`` does: the side's 12 channels (``link.process.CHANNELS``), rows at 10 kHz of wall time,
every ``--interval-s`` (default ``link.process.FLUSH_S`` = ``TelemetryProcess``'s 0.25 s) the rows since the last
pass copied out of a structured ring exactly like the child (``rows[i0:i0+n].copy()``, one field view per
channel) and handed to ``RerunSink.send``; saved to a file in a temporary folder. Every ``--sample-s`` it reads
``VmRSS`` from ``/proc/self/status``; at the end it prints the least-squares slope in MB/min (1e6 bytes) over the
samples after the first minute, and with ``--json FILE`` writes every sample. On a loaded machine rerun's
writer falls behind and what is in flight shows up as growth; ``--settle`` flushes before each sample, and
``--replay N`` (N back-to-back sends, each flushed; RSS against the number of sends) takes time out entirely.
Variant ``child`` instead starts a real ``TelemetryProcess`` (the production children: the tick-log writer and the
Rerun sender, ring of ``link.process.LOG_RING_S``), feeds its ring at 10 kHz from this process and samples each
child's ``/proc/PID/status`` (the slope is of their sum; ``slope_mb_per_min_by_child`` each one's; note that a
child's RSS includes the ring pages it has touched, so it rises over the first lap of the ring, ``LOG_RING_S``,
then stays: keep ``--minutes`` well above it). ``--list`` lists the variants.

Not a ``python -m bench`` module (no ``run``/``names``): it takes minutes per variant and measures memory only.
Run variants concurrently if you like (they are not timing-sensitive), but under ``flock -s /tmp/teleop-rt.lock``.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.soak import rss_mb, slope_per_min  # the soak's own readings: VmRSS in MB, slope per minute

ROOT = Path(__file__).resolve().parents[1]
_MARK = "TELEMETRY_MEM_VARIANT"

# name -> (environment to set before the interpreter starts, what the run does differently, description).
# Variants with a "footer" option write one file for the whole run (segment_s=None), as recorder.py did before.
VARIANTS: dict[str, tuple[dict[str, str], dict, str]] = {
    "baseline": ({}, {}, "RerunSink exactly as recorder.py builds it now (save mode, segments every SEGMENT_S)"),
    "footer": ({}, {"footer": True}, "one file for the whole run with the .rrd footer on (rec.save(), rerun's "
                                     "default; the pre-fix behaviour)"),
    "nofooter": ({}, {"footer": False}, "one file, rec.save(write_footer=False)"),
    "segment-30s": ({}, {"segment_s": 30.0}, "RerunSink as now, segments every 30 s"),
    "segment-10s": ({}, {"segment_s": 10.0}, "RerunSink as now, segments every 10 s (for --replay)"),
    "seg10-purge0": ({"MIMALLOC_PURGE_DELAY": "0"}, {"segment_s": 10.0}, "segments every 10 s, MIMALLOC_PURGE_DELAY=0"),
    "idle": ({}, {"idle": "stream"}, "bare RecordingStream saving to a file (footer on), nothing sent"),
    "idle-sink": ({}, {"idle": "sink"}, "RerunSink set up (entities' static SeriesLines logged), nothing sent"),
    "build-only": ({}, {"build_only": True}, "build TimeColumn/Scalars as send() does, never call send_columns"),
    "batch-never": ({}, {"batcher": "NEVER", "footer": True}, "ChunkBatcherConfig.NEVER() (footer on)"),
    "batch-lowlat": ({}, {"batcher": "LOW_LATENCY", "footer": True}, "ChunkBatcherConfig.LOW_LATENCY() (footer on)"),
    "flush-5s": ({"RERUN_FLUSH_TICK_SECS": "5", "RERUN_FLUSH_NUM_BYTES": str(1 << 30),
                  "RERUN_FLUSH_NUM_ROWS": str(1 << 40), "RERUN_CHUNK_MAX_ROWS": str(1 << 20)},
                 {"footer": True}, "batcher env: 5 s flush tick, huge byte/row thresholds (footer on)"),
    "arrow-system": ({"ARROW_DEFAULT_MEMORY_POOL": "system"}, {"footer": True}, "pyarrow system pool (footer on)"),
    "arrow-jemalloc0": ({"ARROW_DEFAULT_MEMORY_POOL": "jemalloc"}, {"jemalloc_decay0": True, "footer": True},
                        "pyarrow jemalloc pool, decay 0 ms (footer on)"),
    "arrow-release": ({}, {"release_unused": True, "footer": True},
                      "pa.default_memory_pool().release_unused() after each send (footer on)"),
    "arena2": ({"MALLOC_ARENA_MAX": "2"}, {"footer": True}, "glibc MALLOC_ARENA_MAX=2 (footer on)"),
    "trim": ({}, {"malloc_trim": True, "footer": True}, "glibc malloc_trim(0) after each send (footer on)"),
    "multicol": ({}, {"multicol": True, "footer": True},
                 "one send_columns per batch: all 12 channels as one entity, Scalars of width 12 (footer on)"),
    "interval-1s": ({}, {"interval_s": 1.0, "footer": True}, "batches every 1 s instead of 0.25 s (footer on)"),
    "nofooter-trim": ({}, {"footer": False, "malloc_trim": True},
                      "write_footer=False and malloc_trim(0) after each send"),
    "child": ({}, {"child": True}, "the real TelemetryProcess children (recorder.py as it is), their RSS sampled"),
}


def _values(ticks: np.ndarray, n_channels: int) -> np.ndarray:
    """Plausible rows: slow sines and a few step-like channels, (n, n_channels) float64."""
    t = ticks.astype(np.float64) * 1e-4
    cols = [np.sin(2 * np.pi * (0.1 + 0.05 * j) * t) + 0.01 * np.cos(2 * np.pi * 37 * t) for j in range(n_channels)]
    return np.stack(cols, axis=1)


def _patch_rerun(opts: dict) -> None:
    """Apply the variant's RecordingStream options (batcher config, footer) to what RerunSink builds."""
    import rerun as rr

    batcher = opts.get("batcher")
    footer = opts.get("footer")
    if batcher is None and footer is None:
        return
    base = rr.RecordingStream

    class Patched(base):  # type: ignore[misc, valid-type]
        def __init__(self, *a, **kw):
            if batcher is not None:
                cfg = getattr(rr.ChunkBatcherConfig, batcher)
                kw["batcher_config"] = cfg() if callable(cfg) else cfg
            super().__init__(*a, **kw)

        if footer is not None:
            def save(self, path, default_blueprint=None, **kw):  # noqa: D401 - override
                kw["write_footer"] = bool(footer)
                return base.save(self, path, default_blueprint, **kw)

    rr.RecordingStream = Patched


def _run_sink(args, opts: dict, out: Path) -> dict:
    from common.runtime.recorder import RerunSink, _ring_layout
    from link.process import CHANNELS

    import rerun as rr

    interval = float(opts.get("interval_s", args.interval_s))
    dt = 1e-4
    _patch_rerun(opts)
    libc = ctypes.CDLL("libc.so.6") if opts.get("malloc_trim") else None
    pool = None
    if opts.get("release_unused") or opts.get("jemalloc_decay0"):
        import pyarrow as pa

        pool = pa.default_memory_pool()
        if opts.get("jemalloc_decay0"):
            pa.jemalloc_set_decay_ms(0)
        print(f"pyarrow pool: {pool.backend_name}", flush=True)

    idle = opts.get("idle")
    sink = None
    rec = None
    path = out / "telemetry.rrd"
    if idle == "stream":
        rec = rr.RecordingStream(application_id="teleop", recording_id="mem-idle")
        rec.save(str(path))
    else:
        from common.runtime.recorder import SEGMENT_S

        seg = opts["segment_s"] if "segment_s" in opts else (None if "footer" in opts else SEGMENT_S)
        sink = RerunSink("mem-" + args.variant, "teleop", "master", "save", path=str(path), segment_s=seg)
        if sink.mode != "save":
            raise SystemExit(f"sink not saving: {sink.warnings}")
        print(f"sink: {sink.path} mode={sink.mode} segment_s={seg}", flush=True)
        if idle == "sink":
            for c in CHANNELS:
                sink._entity(c)  # noqa: SLF001 - the static SeriesLines of every entity, as a first send would
    cap = int(10.0 / dt)
    _, dtype = _ring_layout(len(CHANNELS))
    ring = np.zeros(cap, dtype=dtype)
    if args.replay:
        return _replay(args, opts, sink, rr, cap, ring, libc)
    t0 = time.monotonic()
    end = t0 + args.minutes * 60.0
    next_sample = t0
    samples: list[tuple[float, float]] = []
    done = 0  # rows produced so far
    sends = 0
    send_s: list[float] = []
    while True:
        now = time.monotonic()
        if now >= next_sample:
            if args.settle and sink is not None and sink._rec is not None:  # noqa: SLF001
                sink._rec.flush(timeout_sec=30.0)  # noqa: SLF001 - nothing in flight when RSS is read
            r = rss_mb()
            samples.append((now - t0, r))
            print(f"t={now - t0:7.1f}s rss={r:8.2f} MB sends={sends} rows={done}", flush=True)
            next_sample += args.sample_s
        if now >= end:
            break
        if idle is None:
            n = int((now - t0) / dt) - done
            if n > 0:
                n = min(n, cap)
                ticks = np.arange(done, done + n, dtype=np.int64)
                i0 = done % cap
                idx = (np.arange(n) + i0) % cap
                ring["tick"][idx] = ticks
                vals = _values(ticks, len(CHANNELS))
                for j in range(len(CHANNELS)):
                    ring[f"c{j}"][idx] = vals[:, j]
                chunk = ring[i0:i0 + n].copy() if i0 + n <= cap else np.concatenate((ring[i0:], ring[:(i0 + n) - cap]))
                ts = time.perf_counter()
                if opts.get("multicol"):
                    wide = np.stack([chunk[f"c{j}"] for j in range(len(CHANNELS))], axis=1)
                    dur = (chunk["tick"] * int(round(dt * 1e9))).astype("timedelta64[ns]")
                    sink._rec.send_columns(  # noqa: SLF001
                        "/master/all",
                        indexes=[rr.TimeColumn("tick", sequence=chunk["tick"]), rr.TimeColumn("time", duration=dur)],
                        columns=rr.Scalars.columns(scalars=wide), strict=True)
                elif opts.get("build_only"):
                    ticks_ = np.asarray(chunk["tick"], dtype=np.int64)
                    dur = (ticks_ * int(round(dt * 1e9))).astype("timedelta64[ns]")
                    _ = [rr.TimeColumn("tick", sequence=ticks_), rr.TimeColumn("time", duration=dur)]
                    for j in range(len(CHANNELS)):
                        _ = rr.Scalars.columns(scalars=np.asarray(chunk[f"c{j}"], dtype=np.float64))
                else:
                    batch = {name: chunk[f"c{j}"] for j, name in enumerate(CHANNELS)}
                    if not sink.send(batch, chunk["tick"], dt):
                        raise SystemExit(f"send failed: {sink.warnings}")
                send_s.append(time.perf_counter() - ts)
                if libc is not None:
                    libc.malloc_trim(0)
                if pool is not None and opts.get("release_unused"):
                    pool.release_unused()
                done += n
                sends += 1
        wake = min(time.monotonic() + interval, next_sample, end)
        time.sleep(max(0.0, wake - time.monotonic()))
    t_close = time.perf_counter()
    if sink is not None:
        sink.close()
        print(f"segments written: {len(sink.paths)}; warnings {sink.warnings}; errors {sink.errors}", flush=True)
    if rec is not None:
        rec.flush(timeout_sec=5.0)
        rec.disconnect()
    close_s = time.perf_counter() - t_close
    files = sorted(out.rglob("*.rrd"))
    return {"samples": samples, "rows": done, "sends": sends, "close_s": close_s,
            "send_ms_median": float(np.median(send_s) * 1e3) if send_s else None,
            "files": [(str(f), f.stat().st_size) for f in files]}


def _replay(args, opts, sink, rr, cap, ring, libc) -> dict:
    """Back-to-back sends of interval_s worth of rows, each flushed (blocking): RSS against the number of sends."""
    from link.process import CHANNELS

    dt = 1e-4
    n = int(round(float(opts.get("interval_s", args.interval_s)) / dt))
    samples = []
    done = 0
    t0 = time.monotonic()
    for k in range(args.replay + 1):
        if k % 100 == 0:
            r = rss_mb()
            samples.append((k, r))
            print(f"sends={k:6d} rss={r:8.2f} MB t={time.monotonic() - t0:6.1f}s", flush=True)
        if k == args.replay:
            break
        ticks = np.arange(done, done + n, dtype=np.int64)
        chunk = np.zeros(n, dtype=ring.dtype)
        chunk["tick"] = ticks
        vals = _values(ticks, len(CHANNELS))
        for j in range(len(CHANNELS)):
            chunk[f"c{j}"] = vals[:, j]
        batch = {name: chunk[f"c{j}"] for j, name in enumerate(CHANNELS)}
        if not sink.send(batch, chunk["tick"], dt):
            raise SystemExit(f"send failed: {sink.warnings}")
        sink._rec.flush(timeout_sec=30.0)  # noqa: SLF001 - nothing in flight when RSS is read
        if libc is not None:
            libc.malloc_trim(0)
        done += n
    sink.close()
    return {"samples": samples, "rows": done, "sends": args.replay, "replay": True, "segments": len(sink.paths)}


def _run_child(args, out: Path) -> dict:
    """The production children: a TelemetryProcess fed at 10 kHz from here (its tick-log writer and its Rerun
    sender), each child's RSS sampled from /proc/PID/status; ``samples`` is their sum."""
    from common.runtime.recorder import TelemetryProcess
    from link.process import CHANNELS, LOG_RING_S

    dt = 1e-4
    tp = TelemetryProcess(CHANNELS, capacity_ticks=int(LOG_RING_S / dt), dt_s=dt, interval_s=args.interval_s,
                          recording_id="mem-child", app_id="teleop", side="master", mode="save",
                          path=str(out / "master.rrd"), log_path=out / "master.ticklog")
    pids = tp.pids
    print(f"children {pids}; warnings {tp.warnings}", flush=True)
    t0 = time.monotonic()
    end = t0 + args.minutes * 60.0
    next_sample = t0
    samples = []
    by_child: dict[str, list] = {name: [] for name in pids}
    done = 0
    n_ch = len(CHANNELS)
    while True:
        now = time.monotonic()
        if now >= next_sample:
            rss = {name: rss_mb(pid) for name, pid in pids.items()}
            for name, r in rss.items():
                by_child[name].append((now - t0, r))
            total = None if any(r is None for r in rss.values()) else sum(rss.values())
            samples.append((now - t0, total))
            print(f"t={now - t0:7.1f}s children rss={rss} MB stats={tp.stats()}", flush=True)
            next_sample += args.sample_s
        if now >= end:
            break
        n = int((now - t0) / dt) - done
        if n > 0:
            ticks = np.arange(done, done + n, dtype=np.int64)
            vals = _values(ticks, n_ch).tolist()
            rec = tp.record
            for k in range(n):
                rec(done + k, vals[k])
            done += n
        time.sleep(0.01)
    t_close = time.perf_counter()
    final = tp.close()
    close_s = time.perf_counter() - t_close
    slopes = {}
    for name, ser in by_child.items():
        after = [(t, r) for t, r in ser if r is not None and t >= 60.0]
        slopes[name] = slope_per_min([t for t, _ in after], [r for _, r in after])
    files = sorted(out.rglob("*.rrd"))
    return {"samples": samples, "rows": done, "final": final, "close_s": close_s, "warnings": tp.warnings,
            "slope_mb_per_min_by_child": slopes, "samples_by_child": by_child,
            "files": [(str(f), f.stat().st_size) for f in files]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.telemetry_mem", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=4.0)
    ap.add_argument("--variant", default="baseline", choices=sorted(VARIANTS))
    ap.add_argument("--interval-s", type=float, default=None, help="batch interval (default link.process.FLUSH_S)")
    ap.add_argument("--sample-s", type=float, default=5.0)
    ap.add_argument("--out", default=None, help="folder for the .rrd (default: a temporary one, removed)")
    ap.add_argument("--json", default=None, help="write samples and the slope to this file")
    ap.add_argument("--replay", type=int, default=0, metavar="SENDS",
                    help="no pacing: this many sends back to back, each followed by a blocking flush (no backlog); "
                         "RSS sampled every 100 sends, slope reported per 1000 sends")
    ap.add_argument("--settle", action="store_true",
                    help="paced sink variants: a blocking flush before each RSS sample, so data still in flight "
                         "(a backlog on a loaded machine) is not counted as growth")
    ap.add_argument("--list", action="store_true")
    args = ap.parse_args(argv)
    if args.list:
        for name, (env, opts, desc) in VARIANTS.items():
            print(f"{name:16s} {desc}  env={env}")
        return 0
    env, opts, desc = VARIANTS[args.variant]
    if os.environ.get(_MARK) != args.variant:  # start over with the variant's environment (malloc, arrow pool)
        new_env = dict(os.environ)
        new_env.update(env)
        new_env[_MARK] = args.variant
        new_env.setdefault("RERUN_ANALYTICS", "0")
        new_env["PYTHONPATH"] = str(ROOT) + (os.pathsep + new_env["PYTHONPATH"] if new_env.get("PYTHONPATH") else "")
        os.execve(sys.executable, [sys.executable, "-m", "bench.telemetry_mem", *sys.argv[1:]], new_env)
    if args.interval_s is None:
        from link.process import FLUSH_S

        args.interval_s = FLUSH_S
    interval = opts.get("interval_s", args.interval_s)
    print(f"variant {args.variant}: {desc}; env {env}; {args.minutes} min, interval {interval} s, pid {os.getpid()}",
          flush=True)
    tmp = None
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="telemetry-mem-")
        out = Path(tmp.name)
    try:
        res = _run_child(args, out) if opts.get("child") else _run_sink(args, opts, out)
    finally:
        if tmp is not None:
            tmp.cleanup()
    s = [(t, r) for t, r in res["samples"] if r is not None]
    if res.get("replay"):  # x = sends; skip the first 200 sends (warm-up), slope per 1000 sends
        after = [(t, r) for t, r in s if t >= 200]
        per_k = slope_per_min([t * 60.0 / 1000.0 for t, _ in after], [r for _, r in after])
        per_send_kb = per_k  # MB per 1000 sends == kB per send
        print(f"RESULT {args.variant} replay: {per_k} MB per 1000 sends = {per_send_kb} kB per send "
              f"(12 chunks each); at 4 sends/s (240 per min) that is "
              f"{None if per_k is None else round(per_k * 0.24, 3)} MB/min", flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps({"variant": args.variant, "mb_per_1000_sends": per_k, **res},
                                                  default=str, indent=1))
        return 0
    after = [(t, r) for t, r in s if t >= 60.0]
    slope = slope_per_min([t for t, _ in after], [r for _, r in after])
    first = [r for t, r in s if t < 60.0]
    last = [r for t, r in s if t >= s[-1][0] - 60.0] if s else []
    summary = {"variant": args.variant, "minutes": args.minutes, "env": env, "opts": opts,
               "slope_mb_per_min": slope, "rss_first_min_mb": float(np.mean(first)) if first else None,
               "rss_last_min_mb": float(np.mean(last)) if last else None,
               **{k: v for k, v in res.items() if k not in ("samples", "samples_by_child")}}
    print(json.dumps(summary, default=str), flush=True)
    print(f"RESULT {args.variant}: slope {slope if slope is None else round(slope, 3)} MB/min after the first minute "
          f"({len(after)} samples), rss {summary['rss_first_min_mb']:.1f} -> {summary['rss_last_min_mb']:.1f} MB",
          flush=True)
    if "slope_mb_per_min_by_child" in res:
        print(f"RESULT {args.variant} by child: " + ", ".join(
            f"{k} {v if v is None else round(v, 3)} MB/min" for k, v in res["slope_mb_per_min_by_child"].items()),
            flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({**summary, "samples": res["samples"],
                                               "samples_by_child": res.get("samples_by_child")}, default=str, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
