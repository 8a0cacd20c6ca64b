"""Telemetry for the 10 kHz loops: a preallocated per-tick buffer and a batched Rerun sink.

A Rerun ``log`` call per sample costs ~38 us, a third of a 100 us period, so the loop never talks to Rerun per
tick. It calls ``Recorder.record(tick, values)`` (one ``struct.pack_into`` into a preallocated buffer: O(1), no
lasting allocation); a few times a second it calls ``Recorder.flush()`` and hands the columns to
``RerunSink.send()``, which sends each channel as one ``rr.send_columns`` chunk of ``rr.Scalars`` on two
timelines: ``tick`` (sequence) and ``time`` (duration, ``tick * dt_s``).

Channel names are entity paths below the side: channel ``position/measured`` of side ``master`` is logged at
``/master/position/measured``. The blueprint (``RerunSink.send_blueprint``) expects the groups ``position/``,
``force/``, ``timing/`` and ``link/`` (e.g. ``timing/lateness_us``, ``link/age_ms``).

Master and slave are separate processes with separate ``RerunSink``s created with the same ``recording_id`` and
``app_id``: a viewer they both connect to shows them as one recording; saved to two .rrd files, opening both
files in one viewer (``rerun a.rrd b.rrd``) merges them the same way.

Saved recordings are split into segments of ``segment_s`` (default ``SEGMENT_S`` = 30 s): ``master.rrd`` holds
the first, ``master-001.rrd``, ``master-002.rrd`` ... the next ones (the sink's recording stream is saved to the
next file at the first send after ``segment_s``; rerun closes the previous file with its footer). Every segment is
a complete .rrd of the same recording (same ``recording_id``; its own store info and the entities' static series
styles; the blueprint, if one was sent, is in the first only: each ``send_blueprint`` keeps memory inside the
rerun SDK for good) that ``rerun rrd verify`` accepts; open all of a run's files together
(``rerun runs/demo-…/*/*.rrd``) to see the whole recording; ``rrd_segments(path)`` lists one side's files.
Why: rerun's file sink keeps an index entry (the footer's manifest) in memory for every chunk it has written
until the file is closed, ~360 bytes per chunk (measured): 12 chunks per send, 4 sends a second, ~1 MB/min for as
long as the file is open. Without the footer (``save(write_footer=False)``) memory stays flat, but rerun 0.41's
``rrd verify`` rejects such a file and readers that need the manifest lose random access. Closing the file every
``segment_s`` bounds that index to one segment's chunks (~0.5 MB at 30 s; 30 rather than 120 s keeps the
sawtooth small: in 10-minute soaks the slave's child measured -0.06 MB/min at 30 s, -0.10 to +0.81 at 120 s).

Where to send from: a ``send`` of 0.25 s (2500 rows x 12 channels) costs milliseconds of Python and Rust time
(measured 2-13 ms on a loaded 2-vCPU machine, 30 ms for the first), tens of 100 us periods. Inline in the loop
thread it skips those ticks; from another thread of the same process it competes for the GIL. ``TelemetryProcess``
takes it out of the process: the loop writes rows into a shared-memory ring (same ``record`` API and cost as
``Recorder``) and a child process (SCHED_OTHER, niced) drains the ring into a ``RerunSink`` every ``interval_s``.

The same child appends every row to the side's tick log (``log_path``; ``common.runtime.ticklog``) before it
sends to Rerun, so nothing is written to disk from the loop's process either: a 2500-row chunk is ~260 kB, one
``write`` (measured ~0.3-1 ms with its checksum, tens of periods if the loop did it). What the loop pays per tick
is the ``record`` call alone. The child outlives its parent: when the parent dies (even by SIGKILL) it sees its
parent id change, drains what is left in the ring into the log and exits, so a killed side's log ends at its last
recorded tick; if the child itself is killed too, the log ends at its last chunk (at most ``interval_s`` plus one
write earlier). It ignores SIGINT and SIGTERM (a Ctrl-C reaches the whole process group; the parent, which
handles them, closes the child after its own safe-state tail, and the child would otherwise lose that tail).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import struct
import subprocess
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

__all__ = ["Recorder", "RerunSink", "TelemetryProcess", "rrd_segments", "SEGMENT_S"]

#: Saved recordings start a new .rrd file (segment) every this many seconds (see the module docstring).
SEGMENT_S = 30.0

_log = logging.getLogger(__name__)


class Recorder:
    """Fixed-capacity buffer of ``(tick, value_1 .. value_n)`` rows, float64 values, one column per channel.

    ``record(tick, values)`` writes one row with a single precompiled ``struct.pack_into`` into a preallocated
    numpy buffer (no lasting allocation, no growth). ``flush()`` returns copies of the rows recorded since the
    previous flush as ``{"tick": int64 array, channel: float64 array, ...}`` and empties the buffer.

    Overflow: when the buffer is full (not flushed in time), new rows are dropped and counted in ``dropped``
    (cumulative); the rows already held are kept, so what is sent stays contiguous. Single-threaded: record and
    flush from the loop thread.
    """

    __slots__ = ("channels", "capacity", "dropped", "_n", "_row_bytes", "_pack", "_raw", "_mem", "_rows")

    def __init__(self, channels: Sequence[str], capacity_ticks: int) -> None:
        channels = tuple(channels)
        if not channels:
            raise ValueError("Recorder needs at least one channel")
        if len(set(channels)) != len(channels):
            raise ValueError(f"duplicate channel names: {channels}")
        for name in channels:
            if not isinstance(name, str) or not name.strip("/") or name == "tick":
                raise ValueError(f"bad channel name {name!r} (non-empty, not 'tick')")
        if int(capacity_ticks) < 1:
            raise ValueError(f"capacity_ticks must be >= 1, got {capacity_ticks!r}")
        self.channels = channels
        self.capacity = int(capacity_ticks)
        self.dropped = 0
        self._n = 0
        n = len(channels)
        self._pack = struct.Struct("<q" + "d" * n).pack_into
        self._row_bytes = 8 * (n + 1)
        dtype = np.dtype([("tick", "<i8")] + [(f"c{j}", "<f8") for j in range(n)])
        assert dtype.itemsize == self._row_bytes
        self._raw = np.zeros(self.capacity * self._row_bytes, dtype=np.uint8)
        self._mem = memoryview(self._raw)
        self._rows = self._raw.view(dtype)

    def __len__(self) -> int:
        return self._n

    def record(self, tick: int, values: Sequence[float]) -> bool:
        """Append one row; returns False (and counts it in ``dropped``) when the buffer is full."""
        n = self._n
        if n >= self.capacity:
            self.dropped += 1
            return False
        try:
            self._pack(self._mem, n * self._row_bytes, tick, *values)
        except struct.error as exc:
            raise ValueError(f"record expects an int tick and {len(self.channels)} floats: {exc}") from None
        self._n = n + 1
        return True

    def flush(self) -> dict[str, np.ndarray]:
        """Copies of the rows since the last flush (``"tick"`` plus one array per channel); empties the buffer."""
        n = self._n
        rows = self._rows[:n]
        out = {"tick": rows["tick"].copy()}
        for j, name in enumerate(self.channels):
            out[name] = rows[f"c{j}"].copy()
        self._n = 0
        return out


# Series colours per side (matplotlib tab10 halves): master cool, slave warm, so traces never collide.
_PALETTE = {
    "master": [(31, 119, 180), (44, 160, 44), (148, 103, 189), (23, 190, 207), (127, 127, 127)],
    "slave": [(255, 127, 14), (214, 39, 40), (140, 86, 75), (227, 119, 194), (188, 189, 34)],
}
_MODES = ("spawn", "connect", "save", "off")


def _segment_path(path: str, index: int) -> str:
    """Segment ``index`` of the recording saved at ``path``: 0 is ``path`` itself, then ``<stem>-001<suffix>`` ..."""
    if index == 0:
        return path
    p = Path(path)
    return str(p.with_name(f"{p.stem}-{index:03d}{p.suffix}"))


def rrd_segments(path: str | os.PathLike) -> list[str]:
    """The existing segment files of the recording saved at ``path`` (``path`` first, then in segment order)."""
    out = []
    k = 0
    while Path(_segment_path(str(path), k)).exists():
        out.append(_segment_path(str(path), k))
        k += 1
    return out


def _has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _find_viewer() -> str | None:
    """The rerun viewer binary: the one rerun-sdk ships (rerun_cli/rerun), else ``rerun`` on PATH."""
    try:
        import rerun_cli  # type: ignore[import-not-found]

        exe = Path(rerun_cli.__file__).with_name("rerun")
        if exe.is_file() and os.access(exe, os.X_OK):
            return str(exe)
    except ImportError:
        pass
    return shutil.which("rerun")


class RerunSink:
    """Batched Rerun output for one side; failures are counted and reported once, never raised.

    ``mode``: ``"spawn"`` a viewer (only with a display and a viewer binary, otherwise it falls back to
    ``"save"`` with a warning), ``"connect"`` to a viewer's gRPC ``url`` (default
    ``rerun+http://127.0.0.1:9876/proxy``), ``"save"`` to ``path`` (default ``runs/rerun/<recording_id>-<side>.rrd``),
    or ``"off"``. A sink that cannot be set up also falls back to ``"off"`` with a warning. ``mode`` tells what
    the sink actually does; ``warnings`` lists every problem; ``errors`` counts failed sends.

    ``"save"`` starts a new segment file every ``segment_s`` seconds (at the first ``send`` after that; ``None``
    or 0: one file for the whole run, whose footer index then grows ~1 MB/min, see the module docstring).
    ``path`` is the first segment's file, ``paths`` lists every segment written so far. A segment that cannot be
    opened is warned about once and the sink keeps writing the current file (it retries a segment later).

    In ``"connect"`` mode nothing fails while the viewer is unreachable: rerun buffers, and ``close()`` then takes
    ``flush_timeout_s`` plus rerun's own 5 s final connection attempt before dropping the data (counted once).
    """

    def __init__(
        self,
        recording_id: str,
        app_id: str,
        side: str,
        mode: str = "off",
        url: str = "",
        path: str = "",
        *,
        spawn_port: int = 9876,
        flush_timeout_s: float = 2.0,
        segment_s: float | None = SEGMENT_S,
    ) -> None:
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
        self.side = side.strip("/")
        if not self.side:
            raise ValueError("side must be a non-empty entity path part")
        self.recording_id = str(recording_id)
        self.app_id = str(app_id)
        self.mode = mode
        self.path = ""
        self.warnings: list[str] = []
        self.errors = 0
        self.batches_sent = 0
        self.rows_sent = 0
        self._flush_timeout_s = float(flush_timeout_s)
        self._segment_s = float(segment_s) if segment_s else 0.0
        if self._segment_s < 0:
            raise ValueError(f"segment_s must be >= 0 or None, got {segment_s!r}")
        self.paths: list[str] = []
        self._seg_index = 0
        self._seg_t0 = 0.0
        self._seg_warned = False
        self._entities: dict[str, str] = {}
        self._rr = None
        self._rec = None
        if mode == "off":
            return
        try:
            import rerun as rr

            self._rr = rr
            self._rec = self._new_stream()
            if mode == "spawn":
                viewer = _find_viewer()
                if not _has_display() or viewer is None:
                    why = "no display (DISPLAY/WAYLAND_DISPLAY unset)" if viewer else "no rerun viewer binary"
                    self._warn(f"spawn: {why}; saving to a file instead")
                    mode = "save"
                else:
                    try:
                        rr.spawn(port=spawn_port, executable_path=viewer, recording=self._rec)
                    except Exception as exc:  # noqa: BLE001 - any spawn failure falls back to a file
                        self._warn(f"spawn failed ({exc.__class__.__name__}: {exc}); saving to a file instead")
                        mode = "save"
            if mode == "connect":
                self._rec.connect_grpc(url or None)
                self.path = url or "rerun+http://127.0.0.1:9876/proxy"
            if mode == "save":
                target = Path(path) if path else Path("runs") / "rerun" / f"{self.recording_id}-{self.side}.rrd"
                target.parent.mkdir(parents=True, exist_ok=True)
                self._rec.save(str(target))
                self.path = str(target)
                self.paths = [self.path]
                self._seg_t0 = time.monotonic()
            self.mode = mode
            self._warm_up()
        except Exception as exc:  # noqa: BLE001 - telemetry never stops the node
            self._warn(f"rerun sink disabled ({exc.__class__.__name__}: {exc})")
            self._rec = None
            self.mode = "off"

    # -- helpers ---------------------------------------------------------------------------------------------
    def _new_stream(self):
        return self._rr.RecordingStream(application_id=self.app_id, recording_id=self.recording_id)

    def _log_static(self, rec, channel: str, ent: str, colour_index: int) -> None:
        palette = _PALETTE.get(self.side, _PALETTE["master"])
        colour = palette[colour_index % len(palette)]
        rec.log(ent, self._rr.SeriesLines(names=f"{self.side} {channel.strip('/')}", colors=[colour]),
                static=True, strict=True)

    def _close_stream(self, rec) -> None:
        """Flush (bounded) and disconnect ``rec``; the file sink then writes its footer and closes the file."""
        try:
            rec.flush(timeout_sec=self._flush_timeout_s)
        except Exception as exc:  # noqa: BLE001
            self._failed("flush", exc)
        try:
            rec.disconnect()
        except Exception as exc:  # noqa: BLE001
            self._failed("disconnect", exc)

    def _maybe_rotate(self) -> None:
        """In ``"save"`` mode, start the next segment file once the current one is ``segment_s`` old."""
        if not self._segment_s or self.mode != "save":
            return
        now = time.monotonic()
        if now - self._seg_t0 < self._segment_s:
            return
        self._seg_t0 = now  # on failure: retry one segment period later, keep writing the current file
        nxt = _segment_path(self.path, self._seg_index + 1)
        # re-save the same RecordingStream to the next file: rerun swaps its file sink, the old one writes its
        # footer and closes. (A fresh RecordingStream per segment kept ~0.3 MB per rotation, measured with
        # ``bench.telemetry_mem --replay``: 2.1 MB over 6 rotations; re-saving: flat.)
        rec = self._rec
        try:
            rec.flush(timeout_sec=self._flush_timeout_s)
            rec.save(nxt)
        except Exception as exc:  # noqa: BLE001 - telemetry never stops the loop; the old file stays open
            if not self._seg_warned:
                self._seg_warned = True
                self._warn(f"new segment {nxt} failed ({exc.__class__.__name__}: {exc}); "
                           f"still writing {self.paths[-1]}")
            return
        self._seg_index += 1
        self.paths.append(nxt)
        # each segment carries the series styles again; the blueprint stays in the first segment only: every
        # send_blueprint keeps ~0.4-0.8 MB inside the rerun SDK for good (measured: 100 sends +38 MB; 250
        # rotations re-sending it +198 MB, without it +0.5 MB), and a viewer opening the run's files together
        # takes it from the first
        try:
            for k, (channel, ent) in enumerate(self._entities.items()):
                self._log_static(rec, channel, ent, k)
        except Exception as exc:  # noqa: BLE001
            self._failed("segment set-up", exc)

    def _warn(self, msg: str) -> None:
        self.warnings.append(msg)
        _log.warning("RerunSink[%s]: %s", self.side, msg)

    def _warm_up(self) -> None:
        """Build (not send) one of each object ``send`` uses: rerun's lazy imports then happen at setup, not in
        the first send (measured ~20 ms, once over 300 ms, on a loaded machine)."""
        rr = self._rr
        z = np.zeros(2, dtype=np.int64)
        rr.TimeColumn("tick", sequence=z)
        rr.TimeColumn("time", duration=z.astype("timedelta64[ns]"))
        rr.Scalars.columns(scalars=np.zeros(2))
        rr.SeriesLines(names="warm-up", colors=[(0, 0, 0)])

    def _failed(self, what: str, exc: BaseException) -> None:
        self.errors += 1
        if self.errors == 1:
            self._warn(f"{what} failed ({exc.__class__.__name__}: {exc}); further failures are only counted")

    def _entity(self, channel: str) -> str:
        ent = self._entities.get(channel)
        if ent is None:
            ent = f"/{self.side}/{channel.strip('/')}"
            self._log_static(self._rec, channel, ent, len(self._entities))
            self._entities[channel] = ent
        return ent

    # -- API -------------------------------------------------------------------------------------------------
    @property
    def enabled(self) -> bool:
        return self._rec is not None

    def send(self, batch: Mapping[str, np.ndarray], ticks: Iterable[int] | np.ndarray, dt_s: float) -> bool:
        """Send one batch: ``batch[channel]`` (float arrays, one value per tick; a ``"tick"`` key is ignored),
        ``ticks`` the tick indices, ``dt_s`` the tick period (the ``time`` timeline is ``ticks * dt_s``).

        Returns True when every channel was handed to Rerun; never raises.
        """
        if self._rec is None:
            return False
        self._maybe_rotate()
        try:
            rr = self._rr
            ticks = np.asarray(ticks, dtype=np.int64)
            if ticks.size == 0:
                return True
            # Durations as exact integer nanoseconds: rerun's float-seconds path truncates (0.0003 s -> 299999 ns).
            dur = (ticks * int(round(dt_s * 1e9))).astype("timedelta64[ns]")
            indexes = [rr.TimeColumn("tick", sequence=ticks), rr.TimeColumn("time", duration=dur)]
            for channel, values in batch.items():
                if channel == "tick":
                    continue
                self._rec.send_columns(
                    self._entity(channel),
                    indexes=indexes,
                    columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)),
                    strict=True,
                )
            if self.mode == "save":
                # wait until rerun has written this batch: a writer that falls behind (a starved, nice-10 child)
                # then holds the rows in our bounded shared-memory ring, where an overflow is counted, instead
                # of queueing them inside rerun, where they would show only as memory growth
                self._rec.flush(timeout_sec=self._flush_timeout_s)
            self.batches_sent += 1
            self.rows_sent += int(ticks.size)
            return True
        except Exception as exc:  # noqa: BLE001 - telemetry never stops the loop
            self._failed("send", exc)
            return False

    def send_blueprint(self, sides: Sequence[str] = ("master", "slave")) -> bool:
        """Position, force and timing panels (time-series views over every side's group), time panel on ``time``."""
        if self._rec is None:
            return False
        try:
            sides = tuple(sides)
            self._rec.send_blueprint(self._blueprint(sides))
            return True
        except Exception as exc:  # noqa: BLE001
            self._failed("send_blueprint", exc)
            return False

    @staticmethod
    def _blueprint(sides: Sequence[str]):
        import rerun.blueprint as rrb

        def view(name: str, groups: Sequence[str]) -> rrb.TimeSeriesView:
            return rrb.TimeSeriesView(
                name=name, origin="/", contents=[f"+ /{s}/{g}/**" for g in groups for s in sides]
            )

        return rrb.Blueprint(
            rrb.Vertical(
                view("position", ["position"]),
                view("force", ["force"]),
                view("timing", ["timing", "link"]),
            ),
            rrb.TimePanel(timeline="time"),
            collapse_panels=False,
        )

    def close(self) -> None:
        """Flush (bounded by ``flush_timeout_s``) and disconnect; idempotent, never raises."""
        rec, self._rec = self._rec, None
        if rec is None:
            return
        self._close_stream(rec)
        if self.errors:
            self._warn(f"{self.errors} telemetry call(s) failed in total")

    def __enter__(self) -> RerunSink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- telemetry in a separate process ------------------------------------------------------------------------

_HDR_WORDS = 8  # int64: write index, read index, stop flag, rows sent, send errors, child state, rows logged, log errors
_W, _R, _STOP, _SENT, _ERR, _STATE, _LOGGED, _LOGERR = range(8)


def _ring_layout(n_channels: int) -> tuple[int, np.dtype]:
    dtype = np.dtype([("tick", "<i8")] + [(f"c{j}", "<f8") for j in range(n_channels)])
    return 8 * (n_channels + 1), dtype


class TelemetryProcess:
    """``Recorder``-like front end whose rows a child process sends to Rerun; the loop never calls Rerun.

    The loop thread calls ``record(tick, values)`` (one ``struct.pack_into`` into a shared-memory ring and an
    index store, ~1 us). A child process started here (``python -c``, so nothing of the parent's ``__main__`` is
    re-imported) attaches the ring, drops to SCHED_OTHER and nice 10, builds a ``RerunSink(**sink)`` and every
    ``interval_s`` sends the rows written since its last pass, ``time`` = ``tick * dt_s``. When the child falls
    ``capacity_ticks`` rows behind, ``record`` drops new rows and counts them in ``dropped``; the ring never grows.

    Start it before ``realtime_setup()`` (a child forked from a SCHED_FIFO thread starts FIFO; it resets itself,
    but only after the interpreter has started). Single producer: record from one thread. The ring relies on
    x86-64's ordered stores (the row is written before the index that publishes it).
    The constructor waits up to ``ready_timeout_s`` for the child's sink (0: do not wait; see ``wait_ready``).
    ``close()`` lets the child drain and flush, then frees the ring; ``stats()`` reports rows sent and errors.

    ``log_path``: also append every row to this tick log (created here, so a bad path fails at once with
    ``OSError``; header ``meta`` = ``log_meta``). The child releases ring slots only once their rows are in the log;
    if the child died, ``close()`` appends what is still in the ring itself (rows whose tick is above the log's
    last one: ticks must increase), cutting off a torn tail first. ``stats()`` then adds ``logged`` (rows in the
    log), ``log_errors`` (failed writes) and ``salvaged`` (rows the parent appended). ``sink`` may be
    ``mode="off"``: the child then only logs (and never imports rerun). A saved recording is split into segment
    files every ``sink["segment_s"]`` (``RerunSink``; default ``SEGMENT_S``): ``rrd_segments(path)`` lists them.
    """

    def __init__(
        self,
        channels: Sequence[str],
        capacity_ticks: int,
        dt_s: float,
        *,
        interval_s: float = 0.25,
        blueprint: bool = False,
        ready_timeout_s: float = 30.0,
        log_path: str | os.PathLike | None = None,
        log_meta: Mapping | None = None,
        **sink: object,
    ) -> None:
        from multiprocessing import shared_memory

        Recorder(channels, 1)  # validates the channel names
        if int(capacity_ticks) < 1 or not dt_s > 0 or not interval_s > 0:
            raise ValueError("capacity_ticks >= 1, dt_s > 0 and interval_s > 0 required")
        self.channels = tuple(channels)
        self.capacity = int(capacity_ticks)
        self.dropped = 0
        self.warnings: list[str] = []
        row_bytes, _ = _ring_layout(len(self.channels))
        self._row_bytes = row_bytes
        self._pack = struct.Struct("<q" + "d" * len(self.channels)).pack_into
        self._shm = shared_memory.SharedMemory(create=True, size=8 * _HDR_WORDS + row_bytes * self.capacity)
        self._mem = self._shm.buf
        self._hdr = np.ndarray((_HDR_WORDS,), dtype=np.int64, buffer=self._shm.buf)
        self._hdr[:] = 0
        self._base = 8 * _HDR_WORDS
        self._w = 0
        self.log_path = None if log_path is None else str(log_path)
        self._salvaged = 0
        if self.log_path is not None:
            from common.runtime.ticklog import TickLogWriter

            TickLogWriter.create(self.log_path, self.channels, dt_s=float(dt_s), meta=log_meta).close(fsync=False)
        cfg = {"log": self.log_path,
            "shm": self._shm.name, "channels": list(self.channels), "capacity": self.capacity, "dt_s": float(dt_s),
            "interval_s": float(interval_s), "blueprint": bool(blueprint), "sink": sink, "parent": os.getpid(),
        }
        import common  # the child imports this package from the same place

        env = dict(os.environ)
        root = str(Path(common.__file__).resolve().parent.parent)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self._proc = subprocess.Popen(
            [sys.executable, "-c", "from common.runtime.recorder import _telemetry_main; _telemetry_main()",
             json.dumps(cfg)],
            env=env, stdin=subprocess.DEVNULL, close_fds=True,
        )
        self._flush_timeout_s = float(sink.get("flush_timeout_s", 2.0)) + 2 * float(interval_s) + 10.0
        if ready_timeout_s > 0 and not self.wait_ready(ready_timeout_s):
            self.warnings.append(f"telemetry child not ready after {ready_timeout_s} s (rows may be dropped)")

    def wait_ready(self, timeout_s: float) -> bool:
        """Block until the child has its sink up (it takes ~1 s to import rerun); False on timeout or exit."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self._hdr[_STATE] >= 1:
                return True
            if self._proc.poll() is not None:
                return False
            time.sleep(0.01)
        return False

    def __len__(self) -> int:
        return self._w - int(self._hdr[_R])

    def record(self, tick: int, values: Sequence[float]) -> bool:
        """Append one row to the ring; False (counted in ``dropped``) when the child is a full ring behind."""
        w = self._w
        if w - self._hdr[_R] >= self.capacity:
            self.dropped += 1
            return False
        try:
            self._pack(self._mem, self._base + (w % self.capacity) * self._row_bytes, tick, *values)
        except struct.error as exc:
            raise ValueError(f"record expects an int tick and {len(self.channels)} floats: {exc}") from None
        self._w = w = w + 1
        self._hdr[_W] = w  # publish after the row is written
        return True

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def stats(self) -> dict:
        hdr = self._hdr
        out = {"recorded": self._w, "sent": int(hdr[_SENT]) if hdr is not None else -1,
               "errors": int(hdr[_ERR]) if hdr is not None else -1, "dropped": self.dropped,
               "alive": self.alive}
        if self.log_path is not None:
            out.update({"logged": (int(hdr[_LOGGED]) if hdr is not None else -1) + self._salvaged,
                        "log_errors": int(hdr[_LOGERR]) if hdr is not None else -1, "salvaged": self._salvaged})
        return out

    def _salvage(self) -> None:
        """After the child is gone: append the rows it had not logged (still in the ring) to the log."""
        from common.runtime.ticklog import TickLogError, TickLogWriter, open_log

        w, r = self._w, int(self._hdr[_R])
        if w <= r:
            return
        _, dtype = _ring_layout(len(self.channels))
        ring = np.ndarray((self.capacity,), dtype=dtype, buffer=self._shm.buf, offset=self._base)
        idx = np.arange(r, w) % self.capacity
        rows = ring[idx]
        del ring
        try:
            log = open_log(self.log_path)
            if log.n_rows:
                rows = rows[rows["tick"] > log.rows["tick"][-1]]   # the child may have written them already
            writer = TickLogWriter.append_to(self.log_path)
            try:
                self._salvaged += writer.write_rows(rows)
            finally:
                writer.close()
            self.warnings.append(f"telemetry child left {w - r} rows unlogged; appended {len(rows)} to the log")
        except (OSError, TickLogError) as exc:
            self.warnings.append(f"could not append the child's unlogged rows to {self.log_path}: {exc}")

    def close(self) -> dict:
        """Ask the child to drain, flush and exit (bounded wait, then terminate); free the ring. Idempotent."""
        if self._proc is None:
            return self._final
        self._hdr[_STOP] = 1
        try:
            self._proc.wait(timeout=self._flush_timeout_s)
        except subprocess.TimeoutExpired:
            self.warnings.append("telemetry child did not exit in time; terminated")
            self._proc.terminate()
            self._proc.wait(timeout=5)
        if self._proc.returncode != 0:
            self.warnings.append(f"telemetry child exited with {self._proc.returncode}")
        if self.log_path is not None:
            self._salvage()
        final = self.stats()
        final["alive"] = False
        self._proc = None
        self._hdr = None
        self._mem = None
        try:
            self._shm.close()
            self._shm.unlink()
        except (BufferError, FileNotFoundError) as exc:
            self.warnings.append(f"shared memory cleanup: {exc}")
        self._final = final
        return final

    def __enter__(self) -> TelemetryProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _telemetry_main() -> None:
    """Child side of ``TelemetryProcess`` (argv[1]: JSON config)."""
    from multiprocessing import resource_tracker, shared_memory

    import signal

    cfg = json.loads(sys.argv[1])
    for sig in (signal.SIGINT, signal.SIGTERM):  # the parent ends this process (close, or its own death)
        signal.signal(sig, signal.SIG_IGN)
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    try:
        os.nice(10)
    except OSError:
        pass
    shm = shared_memory.SharedMemory(name=cfg["shm"])
    try:  # attaching registers the segment with this process's tracker, which would unlink it at exit
        resource_tracker.unregister(shm._name, "shared_memory")  # noqa: SLF001
    except Exception:  # noqa: BLE001
        pass
    channels, cap, dt_s = cfg["channels"], int(cfg["capacity"]), float(cfg["dt_s"])
    row_bytes, dtype = _ring_layout(len(channels))
    hdr = np.ndarray((_HDR_WORDS,), dtype=np.int64, buffer=shm.buf)
    rows = np.ndarray((cap,), dtype=dtype, buffer=shm.buf, offset=8 * _HDR_WORDS)
    log = None
    if cfg.get("log"):
        from common.runtime.ticklog import TickLogWriter

        log = TickLogWriter.append_to(cfg["log"])
    sink = RerunSink(**cfg["sink"])
    if cfg["blueprint"]:
        sink.send_blueprint()
    hdr[_STATE] = 1
    parent = int(cfg["parent"])
    interval = float(cfg["interval_s"])
    try:
        while True:
            stop = bool(hdr[_STOP]) or os.getppid() != parent
            w, r = int(hdr[_W]), int(hdr[_R])
            if w > r:
                i0, n = r % cap, w - r
                chunk = rows[i0:i0 + n].copy() if i0 + n <= cap else np.concatenate((rows[i0:], rows[:(i0 + n) - cap]))
                if log is not None:
                    try:
                        log.write_rows(chunk)
                        hdr[_LOGGED] += n
                    except OSError:
                        hdr[_LOGERR] += 1
                hdr[_R] = w  # the rows are copied (and logged): the producer may reuse their slots
                batch = {name: chunk[f"c{j}"] for j, name in enumerate(channels)}
                sink.send(batch, chunk["tick"], dt_s)
                hdr[_SENT] += n
                hdr[_ERR] = sink.errors
            if stop:
                if int(hdr[_W]) == int(hdr[_R]):
                    break
                continue
            wake = time.monotonic() + interval
            while not hdr[_STOP] and time.monotonic() < wake:  # sleep in slices so close() is prompt
                time.sleep(min(0.05, interval))
    finally:
        if log is not None:
            try:
                log.close(fsync=True)
            except OSError:
                hdr[_LOGERR] += 1
        sink.close()
        hdr[_ERR] = sink.errors
        hdr[_STATE] = 2
        del hdr, rows
        shm.close()
