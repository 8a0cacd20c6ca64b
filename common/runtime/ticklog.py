"""The tick log: every tick's record of one side, appended to a file in checksummed chunks a few times a second.

A side process writes ``<run folder>/<side>.ticklog`` beside its Rerun recording (the telemetry child does the
writing, see ``common.runtime.recorder.TelemetryProcess``; the 10 kHz loop only fills a shared-memory ring). A
process killed at any moment, SIGKILL included, leaves a log that reads back up to its last complete chunk.

Layout (all integers little-endian)::

    b"TICKLOG\\x01"  u32 header_len  header (UTF-8 JSON, header_len bytes)
    chunk*:  b"TKCH"  u32 n_rows  u32 crc32(payload)  payload

``header`` is ``{"format": "teleop-ticklog", "version": 1, "channels": [...], "dt_s": ..., "meta": {...}}``.
A chunk's payload is ``n_rows`` packed rows ``int64 tick, float64 value per channel`` (the ring's own row
layout: ``row_dtype(len(channels))``), so writing a chunk is one ``writev`` of bytes already in memory (the
telemetry writer hands over the shared-memory ring's own bytes, in one or two pieces: no copy) and reading is
``np.frombuffer``. Each chunk goes out in a single ``writev`` call; a writer killed in the middle of one leaves
a *prefix* of it at the end of the file (a torn tail), which the reader drops and reports (``torn_bytes``); a
write that fails (a full disk) is cut back to the last complete chunk, so the file stays readable and the rows
can be written again. Any other damage (a bad chunk mark, a checksum that does not match, a header that does not
parse) is a corrupt file: :class:`TickLogError` names the offset and what is wrong. The file is flushed to the
kernel after every chunk (it survives the writer's death) but not fsync'ed (a power cut may lose the last
seconds).

Reading: ``read_log(path) -> {"tick": int64, channel: float64, ...}``; ``open_log(path)`` also gives the header,
the torn-tail size and the chunk count; ``TickLogTail(path).poll()`` returns the rows appended since its last
call (to follow a log while it is written). From the shell::

    python -m common.runtime.ticklog RUN/slave/slave.ticklog            # summary: rows, ticks, gaps, torn tail
    python -m common.runtime.ticklog RUN/slave/slave.ticklog --npz x.npz  # convert (same layout as records.npz)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import mmap
import os
import struct
import sys
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

__all__ = ["TickLog", "TickLogError", "TickLogTail", "TickLogWriter", "open_log", "read_log", "row_dtype"]

MAGIC = b"TICKLOG\x01"
CHUNK_MARK = b"TKCH"
FORMAT = "teleop-ticklog"
VERSION = 1
_HDR = struct.Struct("<8sI")          # magic, header length
_CHUNK = struct.Struct("<4sII")       # mark, rows, crc32
_MAX_HEADER = 1 << 20
_MAX_CHUNK_ROWS = 1 << 26


class TickLogError(ValueError):
    """A tick log that cannot be read: not a tick log, an unsupported version, or corrupt (with the offset)."""


def row_dtype(n_channels: int) -> np.dtype:
    """One packed row: ``tick`` int64 then ``c0 .. c{n-1}`` float64 (8 * (n + 1) bytes)."""
    return np.dtype([("tick", "<i8")] + [(f"c{j}", "<f8") for j in range(n_channels)])


def _check_channels(channels: Sequence[str]) -> tuple[str, ...]:
    channels = tuple(channels)
    if not channels:
        raise ValueError("a tick log needs at least one channel")
    if len(set(channels)) != len(channels) or "tick" in channels:
        raise ValueError(f"channel names must be unique and not 'tick': {channels}")
    if not all(isinstance(c, str) and c for c in channels):
        raise ValueError(f"channel names must be non-empty strings: {channels}")
    return channels


class TickLogWriter:
    """Append-only writer. ``TickLogWriter.create(path, channels, dt_s=..., meta=...)`` starts a new file
    (header written at once); ``TickLogWriter.append_to(path)`` continues an existing one, first cutting off a
    torn tail so the file stays readable. ``write_rows(rows)`` appends one chunk of ``row_dtype`` rows;
    ``write_columns({"tick": ..., channel: ...})`` builds them from columns. Not thread-safe."""

    def __init__(self, fd: int, path: Path, channels: tuple[str, ...], header: dict, rows: int = 0,
                 end: int | None = None) -> None:
        self._fd = fd
        self.path = path
        self.channels = channels
        self.header = header
        self.dtype = row_dtype(len(channels))
        self.rows_written = rows
        self.chunks_written = 0
        # where the file ends after the last complete chunk: a failed write is cut back to it, so a full disk or
        # an I/O error leaves no torn chunk in the middle of the file (the next write would make it corrupt)
        self._end = os.fstat(fd).st_size if end is None else int(end)

    @classmethod
    def create(cls, path: str | os.PathLike, channels: Sequence[str], *, dt_s: float,
               meta: Mapping | None = None) -> TickLogWriter:
        channels = _check_channels(channels)
        if not (dt_s > 0 and np.isfinite(dt_s)):
            raise ValueError(f"dt_s must be a positive number, got {dt_s!r}")
        header = {"format": FORMAT, "version": VERSION, "channels": list(channels), "dt_s": float(dt_s),
                  "row_bytes": 8 * (len(channels) + 1), "meta": dict(meta or {})}
        blob = json.dumps(header, allow_nan=False).encode()
        path = Path(path)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
        try:
            _write_all(fd, _HDR.pack(MAGIC, len(blob)) + blob)
        except BaseException:
            os.close(fd)
            raise
        return cls(fd, path, channels, header)

    @classmethod
    def append_to(cls, path: str | os.PathLike) -> TickLogWriter:
        path = Path(path)
        log = open_log(path, with_rows=False, verify=False)   # a restarted writer resumes fast on a long log
        if log.torn_bytes:
            os.truncate(path, log.end_offset)
        fd = os.open(path, os.O_WRONLY | os.O_APPEND)
        return cls(fd, path, tuple(log.channels), log.header, rows=log.n_rows, end=log.end_offset)

    def write_rows(self, rows: np.ndarray) -> int:
        """Append ``rows`` (a ``row_dtype`` array, any length; 0 writes nothing) as one chunk; returns the count."""
        if rows.dtype != self.dtype:
            raise ValueError(f"rows must have dtype {self.dtype}, got {rows.dtype}")
        n = int(rows.shape[0])
        if n == 0:
            return 0
        return self.write_buffers(n, [np.ascontiguousarray(rows).view(np.uint8)])

    def write_buffers(self, n_rows: int, parts: Sequence) -> int:
        """Append one chunk of ``n_rows`` rows whose packed bytes are the concatenation of ``parts`` (bytes-like
        objects, e.g. the two halves of a wrapped ring, written in place with one ``writev``: no copy). On an
        error (a full disk, say) the file is cut back to its last complete chunk and the error raised: nothing
        is counted, the caller may retry the same rows."""
        if self._fd < 0:
            raise ValueError("tick log writer is closed")
        n = int(n_rows)
        if n == 0:
            return 0
        views = [memoryview(p).cast("B") for p in parts]
        try:
            size = sum(v.nbytes for v in views)
            if size != n * self.dtype.itemsize:
                raise ValueError(f"{n} rows are {n * self.dtype.itemsize} bytes, the parts hold {size}")
            crc = 0
            for v in views:
                crc = zlib.crc32(v, crc)     # releases the GIL for buffers over 5 kB
            head = _CHUNK.pack(CHUNK_MARK, n, crc)
            try:
                _writev_all(self._fd, [head, *views])
            except BaseException:
                try:
                    os.ftruncate(self._fd, self._end)
                except OSError:
                    pass
                raise
        finally:
            for v in views:
                v.release()
        self._end += len(head) + size
        self.rows_written += n
        self.chunks_written += 1
        return n

    def write_columns(self, batch: Mapping[str, np.ndarray]) -> int:
        ticks = np.asarray(batch["tick"], dtype=np.int64)
        rows = np.empty(ticks.shape[0], dtype=self.dtype)
        rows["tick"] = ticks
        for j, name in enumerate(self.channels):
            rows[f"c{j}"] = batch[name]
        return self.write_rows(rows)

    def sync(self) -> None:
        if self._fd >= 0:
            os.fsync(self._fd)

    def close(self, fsync: bool = True) -> None:
        fd, self._fd = self._fd, -1
        if fd >= 0:
            try:
                if fsync:
                    os.fsync(fd)
            finally:
                os.close(fd)

    def __enter__(self) -> TickLogWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def _writev_all(fd: int, bufs: list) -> None:
    """``writev`` until every byte of ``bufs`` (byte memoryviews or bytes) is written (a short write continues)."""
    bufs = [memoryview(b) for b in bufs if len(b)]
    while bufs:
        n = os.writev(fd, bufs)
        while bufs and n >= bufs[0].nbytes:
            n -= bufs[0].nbytes
            bufs.pop(0)
        if bufs and n:
            bufs[0] = bufs[0][n:]


@dataclasses.dataclass
class TickLog:
    """A read tick log: ``header``, ``channels``, ``dt_s``, the rows (``row_dtype``), the number of complete
    chunks, where the last complete chunk ends (``end_offset``) and how many bytes of a torn tail followed it."""

    path: Path
    header: dict
    channels: list[str]
    dt_s: float
    rows: np.ndarray
    n_rows: int
    chunks: int
    end_offset: int
    torn_bytes: int

    def columns(self) -> dict[str, np.ndarray]:
        out = {"tick": self.rows["tick"].copy()}
        for j, name in enumerate(self.channels):
            out[name] = self.rows[f"c{j}"].copy()
        return out


def _parse_header(buf: bytes | memoryview, path: Path) -> tuple[dict, int]:
    if len(buf) < _HDR.size:
        if len(buf) == 0:
            raise TickLogError(f"{path}: empty file, not a tick log (its writer never wrote the header)")
        if bytes(buf[:len(MAGIC)]) == MAGIC[:len(buf)]:
            raise TickLogError(f"{path}: truncated tick log header ({len(buf)} bytes): the writer stopped "
                               f"before it had written anything")
        raise TickLogError(f"{path}: not a tick log (too short, no {MAGIC!r} mark)")
    magic, n = _HDR.unpack_from(buf, 0)
    if magic != MAGIC:
        if magic[:7] == MAGIC[:7]:
            raise TickLogError(f"{path}: tick log format version {magic[7]} is not supported (this reader: 1)")
        raise TickLogError(f"{path}: not a tick log (starts with {bytes(magic)!r}, expected {MAGIC!r})")
    if n > _MAX_HEADER:
        raise TickLogError(f"{path}: corrupt tick log: header length {n} at offset 8 is implausible")
    end = _HDR.size + n
    if len(buf) < end:
        raise TickLogError(f"{path}: truncated tick log header ({len(buf)} of {end} bytes)")
    try:
        header = json.loads(bytes(buf[_HDR.size:end]).decode())
    except (UnicodeDecodeError, ValueError) as exc:
        raise TickLogError(f"{path}: corrupt tick log header at offset {_HDR.size}: {exc}") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise TickLogError(f"{path}: not a tick log header (format {header.get('format') if isinstance(header, dict) else header!r})")
    if header.get("version") != VERSION:
        raise TickLogError(f"{path}: tick log version {header.get('version')!r} is not supported (this reader: 1)")
    try:
        channels = _check_channels(header["channels"])
        dt = float(header["dt_s"])
    except (KeyError, TypeError, ValueError) as exc:
        raise TickLogError(f"{path}: corrupt tick log header: {exc}") from None
    if header.get("row_bytes", 8 * (len(channels) + 1)) != 8 * (len(channels) + 1) or not dt > 0:
        raise TickLogError(f"{path}: corrupt tick log header: row_bytes/dt_s inconsistent with the channels")
    return header, end


def _scan(buf: memoryview, offset: int, row_bytes: int, path: Path,
          verify: bool = True) -> tuple[list[tuple[int, int]], int, int]:
    """Complete chunks from ``offset``: ([(payload offset, rows)], end of the last complete chunk, torn bytes).
    ``verify=False``: check the checksum of the file's last chunk only (the structure is still checked)."""
    chunks = []
    size = len(buf)
    pos = offset
    while pos < size:
        if size - pos < _CHUNK.size:
            m = min(len(CHUNK_MARK), size - pos)
            if bytes(buf[pos:pos + m]) != CHUNK_MARK[:m]:
                raise TickLogError(f"{path}: corrupt tick log: bad chunk mark at offset {pos}")
            return chunks, pos, size - pos
        mark, n, crc = _CHUNK.unpack_from(buf, pos)
        if mark != CHUNK_MARK:
            raise TickLogError(f"{path}: corrupt tick log: bad chunk mark {bytes(mark)!r} at offset {pos} "
                               f"(chunk {len(chunks)})")
        if n == 0 or n > _MAX_CHUNK_ROWS:
            raise TickLogError(f"{path}: corrupt tick log: chunk {len(chunks)} at offset {pos} claims {n} rows")
        start = pos + _CHUNK.size
        end = start + n * row_bytes
        if end > size:
            return chunks, pos, size - pos          # the writer died inside this chunk's write: a torn tail
        if (verify or end == size) and zlib.crc32(buf[start:end]) != crc:
            raise TickLogError(f"{path}: corrupt tick log: checksum mismatch in chunk {len(chunks)} at offset "
                               f"{pos} ({n} rows)")
        chunks.append((start, n))
        pos = end
    return chunks, pos, 0


def open_log(path: str | os.PathLike, *, with_rows: bool = True, verify: bool = True) -> TickLog:
    """Read a whole tick log. A torn last chunk is dropped (``torn_bytes``); anything else raises TickLogError.
    ``verify=False`` (with ``with_rows=False``: to find where a log ends) skips the checksums but the last one's.

    The file is memory-mapped, so reading it costs one copy of its rows in memory (not two)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size else None
    except (OSError, ValueError) as exc:
        raise TickLogError(f"{path}: cannot read tick log: {getattr(exc, 'strerror', None) or exc}") from None
    buf = memoryview(mm) if mm is not None else memoryview(b"")
    try:
        header, off = _parse_header(buf, path)
        channels = list(header["channels"])
        dtype = row_dtype(len(channels))
        chunks, end, torn = _scan(buf, off, dtype.itemsize, path, verify or with_rows)
        n_rows = sum(n for _, n in chunks)
        rows = np.empty(n_rows if with_rows else 0, dtype=dtype)
        if with_rows:
            i = 0
            for start, n in chunks:
                rows[i:i + n] = np.frombuffer(buf, dtype=dtype, count=n, offset=start)
                i += n
    finally:
        try:
            buf.release()
            if mm is not None:
                mm.close()
        except BufferError:  # a view still alive: the mapping goes with it
            pass
    return TickLog(path, header, channels, float(header["dt_s"]), rows, n_rows, len(chunks), end, torn)


def read_log(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """``{"tick": int64 array, channel: float64 array, ...}`` of every complete chunk (the records.npz layout)."""
    return open_log(path).columns()


class TickLogTail:
    """Follow a log being written: each ``poll()`` returns the columns of the chunks completed since the last
    one (empty arrays when there are none); a chunk still being written is left for a later poll."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.header: dict | None = None
        self.channels: list[str] = []
        self.dtype: np.dtype | None = None
        self.offset = 0
        self.rows_read = 0

    def poll(self) -> dict[str, np.ndarray] | None:
        """New rows as columns, or None while the file does not exist or has no complete header yet."""
        try:
            with open(self.path, "rb") as f:
                if self.header is None:
                    head = f.read(_HDR.size)
                    if len(head) < _HDR.size:
                        return None
                    magic, n = _HDR.unpack(head)
                    rest = f.read(n) if magic == MAGIC and n <= _MAX_HEADER else b""
                    if magic == MAGIC and len(rest) < n:
                        return None
                    self.header, self.offset = _parse_header(head + rest, self.path)
                    self.channels = list(self.header["channels"])
                    self.dtype = row_dtype(len(self.channels))
                f.seek(self.offset)
                data = f.read()
        except FileNotFoundError:
            return None
        buf = memoryview(data)
        chunks, end, _torn = _scan(buf, 0, self.dtype.itemsize, self.path)
        n_rows = sum(n for _, n in chunks)
        rows = np.empty(n_rows, dtype=self.dtype)
        i = 0
        for start, n in chunks:
            rows[i:i + n] = np.frombuffer(buf, dtype=self.dtype, count=n, offset=start)
            i += n
        self.offset += end
        self.rows_read += n_rows
        out = {"tick": rows["tick"].copy()}
        for j, name in enumerate(self.channels):
            out[name] = rows[f"c{j}"].copy()
        return out


def describe(log: TickLog) -> dict:
    """Rows, tick range, gaps (missing tick numbers inside the range), repeats, torn tail: what a reader checks."""
    t = log.rows["tick"]
    d = np.diff(t)
    out = {"path": str(log.path), "channels": log.channels, "dt_s": log.dt_s, "rows": log.n_rows,
           "chunks": log.chunks, "torn_bytes": log.torn_bytes, "meta": log.header.get("meta", {})}
    if t.size:
        out.update({"first_tick": int(t[0]), "last_tick": int(t[-1]),
                    "missing_ticks": int(np.sum(d[d > 1] - 1)), "non_increasing": int(np.sum(d <= 0))})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m common.runtime.ticklog",
                                 description="Summarise a side's tick log (RUN/<side>/<side>.ticklog) or convert "
                                             "it to .npz (the layout of records.npz).")
    ap.add_argument("path", help="the .ticklog file")
    ap.add_argument("--npz", metavar="OUT.npz", help="write the columns to this .npz file")
    ap.add_argument("--json", action="store_true", help="print the summary as JSON")
    a = ap.parse_args(argv)
    try:
        log = open_log(a.path)
    except TickLogError as exc:
        print(f"ticklog: error: {exc}", file=sys.stderr)
        return 1
    info = describe(log)
    if a.npz:
        np.savez(a.npz, **log.columns())
        info["npz"] = a.npz
    if a.json:
        print(json.dumps(info))
    else:
        span = (f"ticks {info['first_tick']}..{info['last_tick']}, {info['missing_ticks']} missing, "
                f"{info['non_increasing']} out of order" if log.n_rows else "no rows")
        print(f"{a.path}: {log.n_rows} rows in {log.chunks} chunks ({span}), dt {log.dt_s} s, "
              f"{len(log.channels)} channels, torn tail {log.torn_bytes} bytes"
              + (f"; wrote {a.npz}" if a.npz else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
