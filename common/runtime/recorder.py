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
``Recorder``) and child processes read it.

The tick log is the record of truth, Rerun is a view (issue 9: with one child doing both, Rerun sending fell
behind on a loaded host beside a viewer, the ring filled and the loop dropped rows: the log lost the last seconds
of 7 of 8 runs). So two children read the ring, each at its own pace. The **tick-log writer** (nice 0, never
imports rerun) appends every row to the side's tick log (``log_path``; ``common.runtime.ticklog``) four times a
second -- a 2500-row chunk is ~260 kB, one ``writev`` straight from the shared memory (~0.3-1 ms with its
checksum, tens of periods if the loop did it) -- and only then frees the rows' slots: it is the only reader the
loop can ever wait for, and it never waits behind Rerun. The **Rerun sender** (nice 10 once set up) never holds
the ring: when it falls behind it decimates (every N-th row of its backlog) and skips rows the loop overwrote
before it got to them, counting every row it did not send; the channel ``telemetry/rerun_stride`` shows the
decimation in the viewer. What the loop pays per tick is the ``record`` call alone. A tick-log writer that dies or
stalls is replaced (a watchdog thread of the loop's process, woken from ``record`` when the writer's heartbeat
stands still), and at close whatever it left in the ring is appended by the loop's process itself (salvage).

The children outlive their parent: when the parent dies (even by SIGKILL) the tick-log writer sees its parent id
change, drains what is left in the ring into the log and exits, so a killed side's log ends at its last recorded
tick; if the writer itself is killed too, the log ends at its last chunk (at most ``interval_s`` plus one write
earlier). They ignore SIGINT and SIGTERM (a Ctrl-C reaches the whole process group; the parent, which handles
them, closes the children after its own safe-state tail, and they would otherwise lose that tail).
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
#: The live view's line simplification (:mod:`common.runtime.simplify`): a channel's samples are thinned so
#: that the lines between the kept ones pass within this fraction of the channel's range (seen so far) of
#: every tick; 1e-4 is a tenth of a pixel on a 1000-pixel plot of that range. The loop lateness, noisy at the
#: microsecond level, gets 1e-3 (one pixel). Measured on an 8 s demo's records: 12 channels at 10 kHz
#: (2.7 MB/s per side in Rerun) thin to 13,100-17,300 points per second, 0.35-0.46 MB/s. The tick log keeps
#: every tick at full precision.
SIMPLIFY_REL = {"timing/lateness_us": 1e-3}
SIMPLIFY_REL_DEFAULT = 1e-4
#: ... and never finer than these, in the channel's unit, where finer is noise to a person (the tick log keeps
#: every value): the data's age within 0.5 ms (it jitters by a few ticks as messages arrive a little early or
#: late: 27 % of a demo master's points; what a person looks for, an outage's growing age, is a straight line and
#: stays exact), the loop's lateness within 10 us (a tenth of the 100 us period: scheduler jitter, 47 % of the
#: points; every overrun stays). On a 15 s demo's records the master's points fell from 264k to 106k, and the
#: recordings from 0.47-0.49 to 0.25-0.32 MB/s per side (docs/running.md).
SIMPLIFY_ABS = {"link/age_ms": 0.5, "timing/lateness_us": 10.0}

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


def view_command(paths) -> str:
    """A command that opens these recordings in the native viewer, runnable as printed: the venv's ``rerun``
    launcher (or the bundled binary) by its path, since ``.venv/bin`` is often not on PATH."""
    import shlex
    exe = os.path.join(os.path.dirname(sys.executable), "rerun")
    exe = exe if os.path.exists(exe) else (_find_viewer() or "rerun")
    return " ".join(shlex.quote(str(w)) for w in [exe, *paths])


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
        simplify: bool = True,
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
        self.points_sent = 0          # (tick, value) points handed to Rerun after the line simplification
        self.values_offered = 0       # values it was given (rows x channels)
        self.simplify = bool(simplify)
        self.points_by_channel: dict[str, int] = {}
        self._span: dict[str, list[float]] = {}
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
            x = ticks.astype(np.float64)
            thin = self.simplify and ticks.size > 2 and bool(np.all(np.diff(ticks) > 0))
            for channel, values in batch.items():
                if channel == "tick":
                    continue
                v = np.asarray(values, dtype=np.float64)
                idx = indexes
                if thin:
                    keep = self._keep(channel, x, v)
                    if not keep.all():
                        idx = [rr.TimeColumn("tick", sequence=ticks[keep]),
                               rr.TimeColumn("time", duration=dur[keep])]
                        v = v[keep]
                self._rec.send_columns(
                    self._entity(channel),
                    indexes=idx,
                    columns=rr.Scalars.columns(scalars=v),
                    strict=True,
                )
                self.points_sent += int(v.size)
                self.points_by_channel[channel] = self.points_by_channel.get(channel, 0) + int(v.size)
                self.values_offered += int(ticks.size)
            if self.mode == "save":
                # wait until rerun has written this batch: a writer that falls behind (a starved, nice-10 child)
                # then shows as a backlog in our shared-memory ring, which TelemetryProcess's sender decimates
                # and counts, instead of queueing inside rerun, where it would show only as memory growth
                self._rec.flush(timeout_sec=self._flush_timeout_s)
            self.batches_sent += 1
            self.rows_sent += int(ticks.size)
            return True
        except Exception as exc:  # noqa: BLE001 - telemetry never stops the loop
            self._failed("send", exc)
            return False

    def _keep(self, channel: str, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The samples of one channel's batch to send (:mod:`common.runtime.simplify`), its tolerance a
        fraction (:data:`SIMPLIFY_REL`) of the channel's range seen so far, at least :data:`SIMPLIFY_ABS`."""
        from common.runtime.simplify import simplify
        fin = v[np.isfinite(v)]
        span = self._span.get(channel)
        if fin.size:
            lo, hi = float(fin.min()), float(fin.max())
            span = [lo, hi] if span is None else [min(span[0], lo), max(span[1], hi)]
            self._span[channel] = span
        tol = SIMPLIFY_REL.get(channel, SIMPLIFY_REL_DEFAULT) * ((span[1] - span[0]) if span else 0.0)
        return simplify(x, v, max(tol, SIMPLIFY_ABS.get(channel, 0.0)))

    def send_blueprint(self, sides: Sequence[str] = ("master", "slave")) -> bool:
        """The panels of :meth:`_blueprint`, time panel on ``time``."""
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

        """One quantity and unit per panel, so that each axis can be read (issue 12: lateness in us, age in ms
        and 0/1 flags shared one axis): position and force; the motor current and the age of the peer data the
        law used; the 0/1 flags (safe state, held tick) and the slave's mode (0-3); each side's loop lateness
        in its own panel (the two loops have their own clocks and budgets). Every side's series in every
        panel but the lateness ones; the side panels are collapsed to leave the plots the width."""

        def view(name: str, paths: Sequence[str], only: Sequence[str] | None = None) -> rrb.TimeSeriesView:
            return rrb.TimeSeriesView(
                name=name, origin="/", contents=[f"+ /{s}/{p}" for p in paths for s in (only or sides)]
            )

        return rrb.Blueprint(
            rrb.Vertical(
                rrb.Horizontal(view("position [rad]", ["position/**"]), view("force [N·m]", ["force/**"])),
                rrb.Horizontal(view("motor current [A]", ["control/u"]),
                               view("age of the peer data used [ms]", ["link/age_ms"])),
                rrb.Horizontal(view("safe state, held tick (0/1); slave mode (0-3)",
                                    ["link/safe", "timing/held", "control/mode"]),
                               view("telemetry decimation (1 = every tick)", ["telemetry/**"])),
                rrb.Horizontal(*[view(f"{s} loop lateness [µs]", ["timing/lateness_us"], only=[s]) for s in sides]),
                row_shares=[3, 2, 2, 2],
            ),
            rrb.BlueprintPanel(state="collapsed"),
            rrb.SelectionPanel(state="collapsed"),
            rrb.TimePanel(timeline="time"),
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


# -- telemetry in separate processes ------------------------------------------------------------------------

#: int64 words at the start of the shared memory, before the ring's rows; each has one writer.
_HDR_WORDS = 24
(_W,            # the loop: rows placed in the ring (the index of the next row)
 _R,            # tick-log writer: ring rows released to the loop, all of them in the log (never moves back)
 _STOP,         # parent: 1 = drain what is left and exit
 _SENT,         # Rerun sender: rows handed to Rerun
 _ERR,          # Rerun sender: failed Rerun calls
 _STATE,        # tick-log writer: 0 starting, 1 running, 2 done (the parent resets it to 0 for a restart)
 _LOGGED,       # tick-log writer (the parent when it appends itself): rows in the log file
 _LOGERR,       # tick-log writer: failed writes (each retried)
 _RR,           # Rerun sender: ring rows it has gone past (sent or withheld)
 _WITHHELD,     # Rerun sender: rows it went past without sending (decimated, overwritten before it got there)
 _RSTATE,       # Rerun sender: 0 starting, 1 running, 2 done
 _BEAT,         # tick-log writer: heartbeat, +1 every pass and every sleep slice
 _LOG_MAXB,     # tick-log writer: the largest backlog (rows) it found at the start of a pass
 _RR_MAXB,      # Rerun sender: the same for its own backlog
 _STRIDE_MAX,   # Rerun sender: the largest decimation (rows gone past per row sent) of one pass, x1000
 _RMODE,        # Rerun sender: what its sink does (index into _MODES; -1 until known)
 _LOST,         # tick-log writer: rows known missing from the log (a log cut short behind its writer's back)
 _PTS,          # Rerun sender: points (tick, value) handed to Rerun after the line simplification
 _OFFERED,      # Rerun sender: values it simplified (rows sent x channels)
 ) = range(19)

#: Rows per tick-log chunk at most (a writer catching up after a stall writes several): 6.8 MB at 12 channels.
_LOG_CHUNK_ROWS = 1 << 16
#: The children sleep in slices this long (heartbeat, prompt stop).
_SLICE_S = 0.05
#: A tick-log writer that died or stalled is replaced this many times; after that the parent writes the log.
_MAX_RESTARTS = 3
#: Rerun channel (under /<side>/) with the decimation of each batch: rows the sender went past per row it sent
#: (1 = every row). The blueprint's timing view shows it.
STRIDE_CHANNEL = "telemetry/rerun_stride"


def _ring_layout(n_channels: int) -> tuple[int, np.dtype]:
    dtype = np.dtype([("tick", "<i8")] + [(f"c{j}", "<f8") for j in range(n_channels)])
    return 8 * (n_channels + 1), dtype


def _ring_parts(mem: memoryview, base: int, row_bytes: int, cap: int, pos: int, n: int) -> list[memoryview]:
    """The bytes of ring rows ``pos .. pos + n - 1`` in place: one slice, or two where the ring wraps."""
    i0 = pos % cap
    a = base + i0 * row_bytes
    if i0 + n <= cap:
        return [mem[a:a + n * row_bytes]]
    return [mem[a:base + cap * row_bytes], mem[base:base + (i0 + n - cap) * row_bytes]]


class TelemetryProcess:
    """``Recorder``-like front end whose rows child processes append to the tick log and send to Rerun.

    The loop thread calls ``record(tick, values)``: one ``struct.pack_into`` into a shared-memory ring of
    ``capacity_ticks`` rows and an index store, ~1 us, never a wait. Two child processes (``python -c``, so
    nothing of the parent's ``__main__`` is re-imported) read the ring, each at its own pace:

    * the **tick-log writer** (``log_path`` given; SCHED_OTHER, nice 0 like the loop's other helpers, never
      imports rerun) appends every row to the tick log every ``interval_s`` -- one ``writev`` straight from the
      ring, ~1 ms -- and only then releases the rows' slots to the loop. It is the only reader the loop ever
      waits for: the ring fills only if *it* falls ``capacity_ticks`` rows behind, and a row the loop then cannot
      place is dropped and counted (``dropped``; the ring never grows). The log is the record of truth.
    * the **Rerun sender** (``sink["mode"]`` not ``"off"``; SCHED_OTHER; nice 0 while it sets up, then nice 10,
      all its threads; nice 0 again after the loop, for its last batch and flush) builds a ``RerunSink(**sink)``
      and every ``interval_s`` sends the rows written since its last pass (``time`` = ``tick * dt_s``). It
      never holds the ring: when it is more than ``rerun_max_lag_s`` behind (a loaded host, a viewer drawing
      beside it) it decimates -- it sends every N-th row of its backlog, N chosen so one pass sends at most
      ``rerun_max_lag_s`` of rows -- and rows the loop overwrote before it got to them are skipped. Every row it
      went past without sending is counted (``rerun_withheld``), and each batch carries the channel
      ``STRIDE_CHANNEL`` (rows gone past per row sent; 1 = all) so the viewer shows where it was decimated.

    Failures of the tick-log writer: ``record`` looks at the writer's heartbeat every 1024 rows; when it has not
    moved for ``stall_s`` (the writer died, was stopped, hangs), a watchdog thread of this process (created here,
    so SCHED_OTHER and unpinned; it sleeps on an event until then) kills the writer, waits for it and starts a
    new one, which cuts off a torn tail and resumes at the log's last row (the ring still holds every row after
    it: the loop never overwrites an unreleased row). After ``_MAX_RESTARTS`` restarts the watchdog thread
    appends the rows itself (one ``writev`` per pass, the GIL released while writing). At ``close()`` a writer
    that does not finish (no heartbeat for ``stall_s``, or not done within a minute) is killed, and every row
    still in the ring is appended by this process (salvage) before ``close`` returns. Restarts and salvage are
    reported in ``warnings`` and ``stats()``. A child ignores SIGINT and SIGTERM (a Ctrl-C reaches the whole
    process group; the parent closes them after its own safe-state tail) and outlives its parent: when the parent
    dies (even by SIGKILL) the tick-log writer appends what is left in the ring and exits, so a killed side's log
    ends at its last recorded tick.

    Start it before ``realtime_setup()`` (a child or thread made from a SCHED_FIFO thread starts FIFO). Single
    producer: record from one thread. The ring relies on x86-64's ordered stores (the row is written before the
    index that publishes it). The constructor waits up to ``ready_timeout_s`` for the tick-log writer, then up to
    ``rerun_ready_s`` for the Rerun sender (without a log: ``ready_timeout_s``; 0: do not wait; see
    ``wait_ready``). ``close()`` lets them drain and flush, frees the ring and returns the final ``stats()``.

    ``log_path``: the tick log, created here (a bad path fails at once with ``OSError``; header ``meta`` =
    ``log_meta``). Without it there is no tick-log writer, the loop never waits for anyone and the ring only
    feeds Rerun. ``sink`` may be ``mode="off"``: then there is no Rerun sender (and rerun is never imported). A
    saved recording is split into segment files every ``sink["segment_s"]`` (``RerunSink``; default
    ``SEGMENT_S``): ``rrd_segments(path)`` lists them.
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
        rerun_max_lag_s: float = 1.0,
        stall_s: float = 3.0,
        rerun_ready_s: float = 10.0,
        **sink: object,
    ) -> None:
        import threading
        from multiprocessing import shared_memory

        Recorder(channels, 1)  # validates the channel names
        if int(capacity_ticks) < 1 or not dt_s > 0 or not interval_s > 0:
            raise ValueError("capacity_ticks >= 1, dt_s > 0 and interval_s > 0 required")
        if not (rerun_max_lag_s > 0 and stall_s > 0):
            raise ValueError("rerun_max_lag_s > 0 and stall_s > 0 required")
        self.channels = tuple(channels)
        self.capacity = int(capacity_ticks)
        self.dt_s = float(dt_s)
        self.dropped = 0
        self.first_dropped_tick: int | None = None
        self.logger_restarts = 0
        self.warnings: list[str] = []
        self.log_path = None if log_path is None else str(log_path)
        if self.log_path is not None:  # first: a bad path fails before anything else exists
            from common.runtime.ticklog import TickLogWriter

            TickLogWriter.create(self.log_path, self.channels, dt_s=float(dt_s), meta=log_meta).close(fsync=False)
        row_bytes, _ = _ring_layout(len(self.channels))
        self._row_bytes = row_bytes
        self._pack = struct.Struct("<q" + "d" * len(self.channels)).pack_into
        self._base = 8 * _HDR_WORDS
        size = self._base + row_bytes * self.capacity
        self._shm = shared_memory.SharedMemory(create=True, size=size)
        fd = getattr(self._shm, "_fd", -1)
        if fd >= 0 and hasattr(os, "posix_fallocate"):
            # reserve every page now: on a full /dev/shm (Docker's default is 64 MB) the loop would otherwise
            # die of SIGBUS the first time it wrote to a page that cannot be had
            try:
                os.posix_fallocate(fd, 0, size)
            except OSError as exc:
                self._shm.close()
                self._shm.unlink()
                raise MemoryError(f"cannot reserve {size / 1e6:.1f} MB of shared memory for the telemetry ring "
                                  f"({exc.strerror or exc}): /dev/shm is too small (Docker: shm_size)") from None
        self._mem = self._shm.buf
        self._hv = self._mem[:self._base].cast("q")   # the header words as Python ints (faster than numpy)
        for i in range(_HDR_WORDS):
            self._hv[i] = 0
        self._hv[_RMODE] = -1
        self._w = 0
        self._salvaged = 0
        self._log_maxb = 0
        self._parent_writes = False
        self._final: dict | None = None
        self._mode = str(sink.get("mode", "off"))
        self._cfg = {
            "log": self.log_path, "shm": self._shm.name, "channels": list(self.channels),
            "capacity": self.capacity, "dt_s": float(dt_s), "interval_s": float(interval_s),
            "blueprint": bool(blueprint), "sink": sink, "parent": os.getpid(),
            "rerun_max_lag_s": float(rerun_max_lag_s),
            "stride_channel": STRIDE_CHANNEL if STRIDE_CHANNEL not in self.channels else None,
        }
        import common  # the children import this package from the same place

        env = dict(os.environ)
        root = str(Path(common.__file__).resolve().parent.parent)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self._env = env
        ring_s = self.capacity * self.dt_s
        self._stall_s = min(float(stall_s), max(0.2, ring_s / 2))
        self._start_grace_s = max(self._stall_s, min(30.0, ring_s / 2))   # a (re)starting writer imports numpy
        self._interval_s = float(interval_s)
        self._rerun_timeout_s = 2 * float(sink.get("flush_timeout_s", 2.0)) + 2 * float(interval_s) + 15.0
        self._rerun_proc: subprocess.Popen | None = None
        self._proc: subprocess.Popen | None = None      # the tick-log writer
        self._beat = -1
        self._beat_t = time.monotonic()
        self._closing = False
        self._wake = threading.Event()
        self._wd_lock = threading.Lock()
        self._wd: threading.Thread | None = None
        try:
            # the Rerun sender first: it is the one that needs ~1 s to import rerun, and bench.soak measures the
            # first `_telemetry_main` child of a side
            if self._mode != "off":
                self._rerun_proc = self._spawn("rerun")
            if self.log_path is not None:
                self._proc = self._spawn("log")
                self._wd = threading.Thread(target=self._watchdog, name="ticklog-watchdog", daemon=True)
                old = threading.stack_size(1 << 20)   # it only waits and spawns; mlockall would pin 8 MB of stack
                try:
                    self._wd.start()
                finally:
                    threading.stack_size(old)
        except BaseException:
            self._kill_children()
            self._free()
            raise
        self.record = self._record_logged if self.log_path is not None else self._record_free
        # wait for the tick-log writer (imports numpy only: fast even on a loaded host), then for the Rerun
        # sender at most rerun_ready_s (on an idle host it is up in ~1 s, so it imports rerun before the loop
        # starts; beside a busy viewer that can take tens of seconds, and nothing needs to wait for it: the rows
        # it could not read by then are counted as withheld). Without a log only the Rerun sender is waited for.
        if ready_timeout_s > 0:
            if self.log_path is not None and not self.wait_ready(ready_timeout_s, rerun=False):
                self.warnings.append(f"tick-log writer not ready after {ready_timeout_s} s")
            if self._rerun_proc is not None:
                t = ready_timeout_s if self.log_path is None else min(ready_timeout_s, rerun_ready_s)
                if not self.wait_ready(t, rerun=True) and self.log_path is None:
                    self.warnings.append(f"telemetry child not ready after {t} s")

    # -- children ------------------------------------------------------------------------------------------
    def _spawn(self, role: str) -> subprocess.Popen:
        return subprocess.Popen(
            [sys.executable, "-c", "from common.runtime.recorder import _telemetry_main; _telemetry_main()",
             role, json.dumps(self._cfg)],
            env=self._env, stdin=subprocess.DEVNULL, close_fds=True,
        )

    @property
    def pids(self) -> dict[str, int]:
        """Process ids of the children: ``{"log": ..., "rerun": ...}`` (those that were started)."""
        out = {}
        if self._proc is not None:
            out["log"] = self._proc.pid
        if self._rerun_proc is not None:
            out["rerun"] = self._rerun_proc.pid
        return out

    def wait_ready(self, timeout_s: float, rerun: bool = True) -> bool:
        """Block until the tick-log writer runs and (``rerun``) the Rerun sender has its sink up (~1 s to import
        rerun on an idle host); False on timeout or when one of them exited first."""
        end = time.monotonic() + timeout_s
        procs = (self._proc, self._rerun_proc) if rerun else (self._proc,)
        while time.monotonic() < end:
            hv = self._hv
            log_ok = self._proc is None or hv[_STATE] >= 1
            rr_ok = not rerun or self._rerun_proc is None or hv[_RSTATE] >= 1
            if log_ok and rr_ok:
                return True
            if any(p is not None and p.poll() is not None for p in procs):
                return False
            time.sleep(0.01)
        return False

    @property
    def alive(self) -> bool:
        return any(p is not None and p.poll() is None for p in (self._proc, self._rerun_proc))

    def __len__(self) -> int:
        """Rows recorded and not yet in the log (without a log: not yet gone past by the Rerun sender)."""
        return self._w - int(self._hv[_R if self.log_path is not None else _RR])

    # -- the loop's side -----------------------------------------------------------------------------------
    def _record_logged(self, tick: int, values: Sequence[float]) -> bool:
        """Append one row to the ring; False (counted in ``dropped``) when the tick-log writer is a ring behind."""
        w = self._w
        hv = self._hv
        if w - hv[_R] >= self.capacity:
            self._drop(tick)
            return False
        try:
            self._pack(self._mem, self._base + (w % self.capacity) * self._row_bytes, tick, *values)
        except struct.error as exc:
            raise ValueError(f"record expects an int tick and {len(self.channels)} floats: {exc}") from None
        self._w = w + 1
        hv[_W] = w + 1  # publish after the row is written
        if not w & 1023:
            self._watch(w)
        return True

    def _record_free(self, tick: int, values: Sequence[float]) -> bool:
        """Append one row (no tick log: nobody to wait for; the Rerun sender skips what it finds overwritten)."""
        w = self._w
        try:
            self._pack(self._mem, self._base + (w % self.capacity) * self._row_bytes, tick, *values)
        except struct.error as exc:
            raise ValueError(f"record expects an int tick and {len(self.channels)} floats: {exc}") from None
        self._w = w + 1
        self._hv[_W] = w + 1
        return True

    record = _record_logged  # replaced per instance in __init__

    def _drop(self, tick: int) -> None:
        if self.first_dropped_tick is None:
            self.first_dropped_tick = int(tick)
        self.dropped += 1
        if not self.dropped & 1023:
            self._watch(self._w)

    def _watch(self, w: int) -> None:
        """Every 1024 rows: note the backlog; wake the watchdog when the writer's heartbeat has stood still."""
        hv = self._hv
        b = w - hv[_R]
        if b > self._log_maxb:
            self._log_maxb = b
        beat = hv[_BEAT]
        now = time.monotonic()
        if beat != self._beat:
            self._beat, self._beat_t = beat, now
        elif (now - self._beat_t >= (self._stall_s if hv[_STATE] else self._start_grace_s)
              and not self._parent_writes and not self._wake.is_set()):
            self._wake.set()

    # -- the watchdog thread -------------------------------------------------------------------------------
    def _watchdog(self) -> None:
        while True:
            self._wake.wait()
            with self._wd_lock:
                if self._closing:
                    return
                try:
                    self._replace_writer()
                except Exception as exc:  # noqa: BLE001 - the loop never sees it; close() salvages
                    self.warnings.append(f"tick-log watchdog: {exc.__class__.__name__}: {exc}")
                self._beat, self._beat_t = self._hv[_BEAT], time.monotonic()
                self._wake.clear()
                if self._closing:   # close() set the event just before the clear
                    return
                if not self._parent_writes:
                    continue
            self._parent_write_loop()
            return

    def _replace_writer(self) -> None:
        """Kill the dead or stalled tick-log writer, reap it, start a new one (or write from here from now on)."""
        old = self._proc
        stale = time.monotonic() - self._beat_t
        code = old.poll()
        if code is None:
            why = f"stalled (no heartbeat for {stale:.1f} s)"
            old.kill()
        else:
            why = f"died (exit status {code})"
        try:
            old.wait(timeout=30)
        except subprocess.TimeoutExpired:  # stuck in the kernel: try again after another stall_s
            self.warnings.append(f"tick-log writer {why}, killed, but not gone after 30 s")
            return
        at = f"at row {self._hv[_R]} of {self._w}"
        if self.logger_restarts < _MAX_RESTARTS:
            self._hv[_STATE] = 0
            try:
                self._proc = self._spawn("log")
                self.logger_restarts += 1
                self.warnings.append(f"tick-log writer {why} {at}; restarted (restart {self.logger_restarts}), "
                                     f"it resumes at the log's last row")
                return
            except OSError as exc:
                why += f"; a new one could not be started ({exc})"
        self._parent_writes = True
        self._proc = None
        self.warnings.append(f"tick-log writer {why} {at}; this process appends the rows to the log itself "
                             f"from now on")

    def _parent_write_loop(self) -> None:
        """Degraded mode (the writer could not be kept running): append the ring's rows every interval_s."""
        from common.runtime.ticklog import TickLogError, TickLogWriter

        writer = None
        failed = False
        while not self._closing:
            try:
                if writer is None:
                    writer = TickLogWriter.append_to(self.log_path)
                self._append_from_ring(writer, 4096)
            except (OSError, ValueError) as exc:
                self._hv[_LOGERR] += 1
                if not failed:
                    failed = True
                    self.warnings.append(f"appending to {self.log_path} failed ({exc}); retrying")
            except TickLogError as exc:   # a corrupt log (damaged from outside): no point in rescanning it
                self._hv[_LOGERR] += 1
                self.warnings.append(f"cannot append to {self.log_path}: {exc}")
                break
            self._wake.wait(self._interval_s)
        if writer is not None:
            try:
                writer.close(fsync=False)
            except OSError:
                pass

    def _append_from_ring(self, writer, chunk_rows: int = _LOG_CHUNK_ROWS) -> int:
        """Append the ring's rows after the log's last one with ``writer`` (which this process holds): rows
        ``writer.rows_written + lost`` .. the loop's last; releases them to the loop; returns how many."""
        hv = self._hv
        pos = writer.rows_written + hv[_LOST]
        r = hv[_R]
        if pos < r:   # the log lost released rows behind its writers' back: they cannot come back
            hv[_LOST] += r - pos
            self.warnings.append(f"the tick log lacks {r - pos} rows it had held (rows {pos}..{r - 1})")
            pos = r
        elif pos > r:
            hv[_R] = pos
        done = 0
        w = self._w
        while pos < w:
            n = min(w - pos, chunk_rows)
            parts = _ring_parts(self._mem, self._base, self._row_bytes, self.capacity, pos, n)
            try:
                writer.write_buffers(n, parts)
            finally:
                for p in parts:
                    p.release()
            pos += n
            done += n
            hv[_R] = pos
            hv[_LOGGED] = writer.rows_written
            self._salvaged += n
        return done

    # -- closing ---------------------------------------------------------------------------------------------
    def _finish_writer(self) -> bool:
        """After STOP: wait for the tick-log writer while its heartbeat moves (or, every row written, while it
        closes the file); kill it when it stalls. True when it is gone (reaped), so this process may write the
        log."""
        proc = self._proc
        hv = self._hv
        beat, t_beat = hv[_BEAT], time.monotonic()
        hard = t_beat + max(60.0, 20 * self._stall_s)
        killed = None
        while proc.poll() is None:
            now = time.monotonic()
            b = hv[_BEAT]
            if b != beat or hv[_R] >= self._w:    # every row is in the log: it is closing (fsync) the file
                beat, t_beat = b, now
            elif now - t_beat >= (self._stall_s if hv[_STATE] else self._start_grace_s):
                killed = f"stalled at close (no heartbeat for {now - t_beat:.1f} s)"
            if now > hard:
                killed = "did not finish within a minute of close"
            if killed:
                proc.kill()
                break
            time.sleep(0.01)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.warnings.append(f"tick-log writer {killed or 'still running'}: killed, but not gone after 30 s; "
                                 f"its {self._w - hv[_R]} unwritten rows are not salvaged")
            return False
        if killed:
            self.warnings.append(f"tick-log writer {killed}; killed")
        elif proc.returncode != 0:
            self.warnings.append(f"tick-log writer exited with {proc.returncode}")
        return True

    def _salvage(self) -> None:
        """The writer is gone: append every row still in the ring (after the log's last) to the log here."""
        from common.runtime.ticklog import TickLogError, TickLogWriter

        left = self._w - self._hv[_R]
        try:
            writer = TickLogWriter.append_to(self.log_path)   # cuts off a torn tail the writer left
            try:
                n = self._append_from_ring(writer)
            finally:
                writer.close()
            self.warnings.append(f"the tick-log writer left {left} rows unlogged; appended {n} to the log "
                                 f"(the rest it had written)" if n != left else
                                 f"the tick-log writer left {left} rows unlogged; appended {n} to the log")
        except (OSError, TickLogError, ValueError) as exc:
            self.warnings.append(f"could not append the {left} unlogged rows to {self.log_path}: {exc}")

    def _finish_rerun(self) -> None:
        """The loop is over: the sender may have nice 0 now (best effort: every thread of it, rerun's too) for its
        last batch and the flush; a sender that never got its sink up gets a few seconds, then is killed."""
        proc = self._rerun_proc
        _renice(proc.pid, 0)
        timeout = self._rerun_timeout_s if self._hv[_RSTATE] >= 1 else 5.0
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.warnings.append(f"Rerun sender did not finish within {timeout:.0f} s of close; killed "
                                 f"(its last .rrd segment may lack its footer)")
            proc.kill()
            proc.wait(timeout=30)
            return
        if proc.returncode != 0:
            self.warnings.append(f"Rerun sender exited with {proc.returncode}")

    def _kill_children(self) -> None:
        for p in (self._proc, self._rerun_proc):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(timeout=30)

    def _free(self) -> None:
        self._hv.release()
        self._hv = None
        self._mem = None
        try:
            self._shm.close()
            self._shm.unlink()
        except (BufferError, FileNotFoundError) as exc:
            self.warnings.append(f"shared memory cleanup: {exc}")

    def stats(self) -> dict:
        """Counters (see the keys below); after ``close()`` the final ones.

        ``recorded`` rows placed in the ring; ``dropped`` rows the loop could not place (the tick-log writer a
        whole ring behind; 0 unless it failed for longer than the ring holds), ``first_dropped_tick``;
        ``ring_s`` the ring's span; ``alive`` whether a child runs. With a tick log: ``logged`` rows in the log,
        ``unlogged`` = recorded - logged (0 after close), ``log_errors`` failed writes (retried),
        ``backlog_log_max_s`` the tick-log writer's largest backlog, ``logger_restarts`` writers replaced after
        dying or stalling, ``salvaged`` rows this process appended itself, ``salvage`` whether either happened.
        Rerun: ``rerun_mode`` what the sender's sink does, ``sent`` rows sent (``rerun_points_sent`` the points
        of those rows' values left after the line simplification, of ``rerun_values_offered``), ``rerun_withheld`` rows not sent
        (decimated or skipped; after close sent + withheld == recorded), ``rerun_stride_max`` the largest
        decimation of one batch, ``backlog_rerun_max_s`` the sender's largest backlog, ``errors`` failed Rerun
        calls."""
        if self._final is not None:
            return dict(self._final)
        hv = self._hv
        dt = self.dt_s
        out = {"recorded": self._w, "dropped": self.dropped, "first_dropped_tick": self.first_dropped_tick,
               "ring_s": self.capacity * dt, "alive": self.alive,
               "rerun_mode": _MODES[hv[_RMODE]] if hv[_RMODE] >= 0 else ("off" if self._mode == "off" else None),
               "sent": hv[_SENT], "rerun_withheld": hv[_WITHHELD], "rerun_stride_max": hv[_STRIDE_MAX] / 1000,
               "backlog_rerun_max_s": hv[_RR_MAXB] * dt, "errors": hv[_ERR],
               "rerun_points_sent": hv[_PTS], "rerun_values_offered": hv[_OFFERED]}
        if self.log_path is not None:
            logged = hv[_LOGGED]
            out.update({"logged": logged, "unlogged": self._w - logged, "log_errors": hv[_LOGERR],
                        "backlog_log_max_s": max(hv[_LOG_MAXB], self._log_maxb) * dt,
                        "logger_restarts": self.logger_restarts, "salvaged": self._salvaged,
                        "salvage": bool(self._salvaged or self.logger_restarts or self._parent_writes)})
            if hv[_LOST]:
                out["lost"] = hv[_LOST]
        return out

    def close(self) -> dict:
        """Let the children drain and flush (a stalled or dead tick-log writer is killed and its rows appended
        here), free the ring; returns the final ``stats()``. Idempotent."""
        if self._final is not None:
            return dict(self._final)
        hv = self._hv
        hv[_STOP] = 1
        self._closing = True
        self._wake.set()
        if self._wd is not None:
            self._wd.join(timeout=120)   # a restart in progress finishes first
        if self._proc is not None:
            if self._finish_writer() and hv[_R] < self._w:
                self._salvage()
        elif self.log_path is not None and hv[_R] < self._w:
            self._salvage()
        if self._rerun_proc is not None:
            self._finish_rerun()
        final = self.stats()
        final["alive"] = False
        if self._rerun_proc is not None:
            unread = self._w - hv[_RR]        # rows the sender never got to (it was killed, or its sink is off)
            final["rerun_withheld"] += unread
            if final["rerun_mode"] == "off" and self._mode != "off":
                self.warnings.append(f"the Rerun sender's sink is off (see its warning above); "
                                     f"{final['rerun_withheld']} rows not sent")
        if self.dropped:
            self.warnings.append(f"the loop dropped {self.dropped} rows from tick {self.first_dropped_tick} on: "
                                 f"the tick-log writer was a whole ring ({final['ring_s']:.1f} s) behind")
        if self.log_path is not None and final["unlogged"]:
            self.warnings.append(f"{final['unlogged']} recorded rows are not in the tick log")
        self._final = final
        self._free()
        return dict(final)

    def __enter__(self) -> TelemetryProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _renice(pid: int, nice: int) -> None:
    """Set the nice value of every thread of process ``pid`` (Linux: nice is per thread); ignore failures."""
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return
    for tid in tids:
        try:
            os.setpriority(os.PRIO_PROCESS, int(tid), nice)
        except (OSError, ValueError):
            pass


def _telemetry_main() -> None:
    """A child of ``TelemetryProcess``: argv[1] its role (``log`` or ``rerun``), argv[2] the JSON config."""
    from multiprocessing import resource_tracker, shared_memory

    import signal

    role, cfg = sys.argv[1], json.loads(sys.argv[2])
    for sig in (signal.SIGINT, signal.SIGTERM):  # the parent ends this process (close, or its own death)
        signal.signal(sig, signal.SIG_IGN)
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    shm = shared_memory.SharedMemory(name=cfg["shm"])
    try:  # attaching registers the segment with this process's tracker, which would unlink it at exit
        resource_tracker.unregister(shm._name, "shared_memory")  # noqa: SLF001
    except Exception:  # noqa: BLE001
        pass
    try:
        (_log_child if role == "log" else _rerun_child)(cfg, shm)
    finally:
        try:
            shm.close()
        except BufferError:
            pass


def _sleep_slices(hv, interval: float, beat: bool) -> None:
    """Sleep ``interval`` in slices (prompt stop); ``beat``: the tick-log writer's heartbeat goes on meanwhile."""
    wake = time.monotonic() + interval
    while not hv[_STOP] and time.monotonic() < wake:
        time.sleep(min(_SLICE_S, interval))
        if beat:
            hv[_BEAT] += 1


def _log_child(cfg: dict, shm) -> None:
    """The tick-log writer: every row of the ring into the log, then its slot back to the loop."""
    from common.runtime.ticklog import TickLogWriter

    cap, base = int(cfg["capacity"]), 8 * _HDR_WORDS
    row_bytes, _ = _ring_layout(len(cfg["channels"]))
    mem = shm.buf
    hv = mem[:base].cast("q")
    parent, interval = int(cfg["parent"]), float(cfg["interval_s"])
    log = TickLogWriter.append_to(cfg["log"])   # a killed predecessor's torn tail is cut off
    pos = log.rows_written + hv[_LOST]          # the log's rows are the ring's rows 0 .. pos - 1
    if pos < hv[_R]:
        print(f"telemetry: the tick log lacks {hv[_R] - pos} rows it had held", file=sys.stderr, flush=True)
        hv[_LOST] += hv[_R] - pos
        pos = hv[_R]
    elif pos > hv[_R]:
        hv[_R] = pos                            # a predecessor wrote them but died before releasing them
    hv[_LOGGED] = log.rows_written
    hv[_STATE] = 1
    reported = False
    failed_at_stop = 0
    try:
        while True:
            hv[_BEAT] += 1
            stop = bool(hv[_STOP]) or os.getppid() != parent
            w = hv[_W]
            if w - pos > hv[_LOG_MAXB]:
                hv[_LOG_MAXB] = w - pos
            failed = False
            while pos < w:
                n = min(w - pos, _LOG_CHUNK_ROWS)
                parts = _ring_parts(mem, base, row_bytes, cap, pos, n)
                try:
                    log.write_buffers(n, parts)
                except OSError as exc:   # a full disk, say: the rows stay in the ring, retried next pass
                    hv[_LOGERR] += 1
                    failed = True
                    if not reported:
                        reported = True
                        print(f"telemetry: writing {cfg['log']} failed ({exc}); retrying", file=sys.stderr,
                              flush=True)
                    break
                finally:
                    for p in parts:
                        p.release()
                pos += n
                hv[_LOGGED] = log.rows_written
                hv[_R] = pos                # the rows are in the log: the loop may reuse their slots
                hv[_BEAT] += 1
            if stop:
                if not failed and pos >= hv[_W]:
                    break
                failed_at_stop += failed
                if failed_at_stop > 40:     # ~2 s of retries: leave the rest to the parent's salvage
                    break
                time.sleep(_SLICE_S)
                continue
            _sleep_slices(hv, 0.5 if failed else interval, True)
    finally:
        try:
            log.close(fsync=True)
        except OSError:
            hv[_LOGERR] += 1
        hv[_STATE] = 2
        hv.release()


def _rerun_child(cfg: dict, shm) -> None:
    """The Rerun sender: what it can of the ring, decimated when behind, never holding the loop."""
    channels, cap, dt_s = cfg["channels"], int(cfg["capacity"]), float(cfg["dt_s"])
    base = 8 * _HDR_WORDS
    _, dtype = _ring_layout(len(channels))
    hv = shm.buf[:base].cast("q")
    rows = np.ndarray((cap,), dtype=dtype, buffer=shm.buf, offset=base)
    parent, interval = int(cfg["parent"]), float(cfg["interval_s"])
    max_rows = max(1, int(round(float(cfg["rerun_max_lag_s"]) / dt_s)))
    margin = cap // 8                        # rows close to being overwritten are not worth copying
    stride_ch = cfg.get("stride_channel")
    sink = RerunSink(**cfg["sink"])
    try:
        hv[_RMODE] = _MODES.index(sink.mode)
        if not sink.enabled:
            return
        if cfg["blueprint"]:
            sink.send_blueprint()
        if sink.simplify:
            # load the compiled line simplification now, at nice 0: loading numba and the kernel at the first
            # batch, at nice 10 beside the loops, left a 4-5 s backlog the sender then decimated (47k rows of a
            # 15 s demo withheld)
            from common.runtime.simplify import simplify
            simplify(np.arange(3.0), np.zeros(3), 0.0)
        # set up at nice 0 (importing rerun is ~1-2 CPU seconds: at nice 10 beside a few busy processes it took
        # more than a minute), send at nice 10: every thread, rerun's own included (nice is per thread on Linux)
        _renice(os.getpid(), 10)
        hv[_RSTATE] = 1
        rr = hv[_RR]
        while True:
            stop = bool(hv[_STOP]) or os.getppid() != parent
            w = hv[_W]
            if w > rr:
                if w - rr > hv[_RR_MAXB]:
                    hv[_RR_MAXB] = w - rr
                lo = max(rr, w - (cap - margin))
                stride = -(-(w - lo) // max_rows)
                idx = np.arange(lo, w, stride, dtype=np.int64)
                chunk = rows[idx % cap]                     # a copy
                oldest = hv[_W] - cap + 1                   # rows below it may have been overwritten meanwhile
                if idx[0] < oldest:
                    chunk = chunk[idx >= oldest]
                sent = 0
                if len(chunk):
                    batch = {name: chunk[f"c{j}"] for j, name in enumerate(channels)}
                    if stride_ch:
                        batch[stride_ch] = np.full(len(chunk), (w - rr) / len(chunk))
                    if sink.send(batch, chunk["tick"], dt_s):
                        sent = len(chunk)
                    if (w - rr) * 1000 // len(chunk) > hv[_STRIDE_MAX]:
                        hv[_STRIDE_MAX] = (w - rr) * 1000 // len(chunk)
                hv[_SENT] += sent
                hv[_PTS] = sink.points_sent
                hv[_OFFERED] = sink.values_offered
                hv[_WITHHELD] += (w - rr) - sent
                rr = w
                hv[_RR] = rr
                hv[_ERR] = sink.errors
                del chunk, idx
            if stop:
                break
            _sleep_slices(hv, interval, False)
    finally:
        sink.close()
        hv[_ERR] = sink.errors
        hv[_RSTATE] = 2
        del rows
        hv.release()
