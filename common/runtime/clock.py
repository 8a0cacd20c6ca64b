"""Loop clocks and real-time process setup for the 10 kHz node loops.

A node loop is ``read -> update -> write -> record telemetry -> clock.wait()``. Two clocks share one interface:

``RealtimeClock(period_s, phase_s=0.0)``
    Absolute deadlines on CLOCK_MONOTONIC on a grid ``D_k = k * period + phase`` (so separate processes on one
    machine share the grid; the master and slave loops use phases half a period apart). ``wait()`` advances the
    deadline with ``next += period`` and sleeps with ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, ...)``
    (called through ctypes, which releases the GIL while it sleeps; no busy-waiting). It never drifts: if the
    loop body ran past the next deadline (an *overrun*), the clock skips to the next deadline still in the future
    and ``wait()`` returns the number of periods elapsed since the previous ``wait()`` (> 1). If the scheduler
    wakes the thread more than a whole period late, the deadlines it slept through are counted the same way.
    The caller integrates the returned number of ticks in its plant simulation, so simulated time never lags
    wall-clock time.

``LockstepClock(period_s)``
    Same interface; ``wait()`` returns 1 at once. For tests and the single-process lockstep runner.

Counters (``RealtimeClock.stats()``):

- ``ticks``: deadlines elapsed (sum of ``wait()`` returns); ``wakes``: ``wait()`` calls (loop iterations).
- ``overruns``: iterations whose body ran past the next deadline.
- ``oversleeps``: wake-ups more than a whole period after the deadline slept for (preemption, throttling).
- ``skipped``: deadlines that no iteration served (``ticks - wakes``).
- ``late``: iterations that started more than ``miss_threshold`` (default 0.5) periods after their deadline.
- ``misses = late + skipped``: deadlines not served within the threshold; ``miss_fraction = misses / ticks``.
- lateness (start time minus deadline, us) and body time (previous wake to this ``wait()``, us): p50, p99, max
  over a preallocated ring of the last ``stats_capacity`` iterations, plus the all-time max lateness. Lateness is
  measured against the deadline actually served, so it stays below one period; ``wake_delay_max_us`` is the
  worst wake-up delay after the sleep's own deadline (it can span several periods: the longest stall seen).

Real-time setup (Linux): ``realtime_setup()`` puts the *calling thread* under SCHED_FIFO, sets its timer slack
to 1 ns (SCHED_OTHER's default 50 us slack alone delays every wake-up by ~55 us), holds /dev/cpu_dma_latency at 0
(for the process lifetime, or until ``realtime_teardown()``) and locks memory. Every
failure comes back as a warning string, never an exception. Threads inherit the scheduling policy *and
priority* of the thread that creates them, and Zenoh creates its runtime threads when the session opens: call
``realtime_setup()`` BEFORE ``zenoh.open()`` if Zenoh's threads should be FIFO too, after it to keep them
SCHED_OTHER. Inherited, they run at the loop's own priority, and FIFO threads of equal priority do not preempt
each other (a busy Zenoh thread would delay the loop's wake-up); to put them just below the loop, call
``realtime_setup(priority=P - 1)`` before ``zenoh.open()`` and ``os.sched_setscheduler(0, os.SCHED_FIFO,
os.sched_param(P))`` after it. The same holds for Rerun's threads (created with the ``RecordingStream``, i.e. by
``RerunSink``). Then ``gc_freeze_after_setup()`` once setup is done.

CPU pinning: ``realtime_setup(cpu=N)`` pins the calling (loop) thread; :func:`cpu_plan` gives each side process
its loop CPU and the CPUs for its Zenoh threads (``ZenohTransport(thread_cpus=...)``, set before the session
opens): on 2 CPUs the master loop on CPU 0, the slave loop on CPU 1, each process's Zenoh threads on the other
loop's CPU. Measured with a minimal two-process 10 kHz exchange (``every 4th tick``, 30 us of work per tick, 5 s,
2 vCPUs, interleaved runs): misses 0.15-0.17 % pinned this way against 0.2-0.4 % unpinned and 0.5 % with the
Zenoh threads on their own loop's CPU; with the side processes 0.4-1.2 % pinned against 0.7-1.9 % unpinned
(noisy: a shared machine).

What a miss is (``stats()``): a deadline whose iteration started more than ``miss_threshold`` periods (0.5:
50 us at 10 kHz) after it, or that no iteration served at all (skipped after an overrun or an oversleep). It
counts lateness at the *start* of an iteration; a body that runs long shows up as the skipped deadlines after
it. Lateness below the threshold is not a miss but is reported (p50/p99/max).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import resource
import struct
import sys
import time
from typing import NamedTuple

import numpy as np

__all__ = [
    "CpuPlan",
    "LockstepClock",
    "RealtimeClock",
    "bare_loop_misses",
    "cpu_plan",
    "gc_collect_young",
    "gc_freeze_after_setup",
    "realtime_setup",
    "realtime_teardown",
    "set_timer_slack",
]

_CLOCK_MONOTONIC = 1
_TIMER_ABSTIME = 1
_EINTR = 4
_MCL_CURRENT = 1
_MCL_FUTURE = 2
_PR_SET_TIMERSLACK = 29
_PR_GET_TIMERSLACK = 30
_NS = 1_000_000_000

DEFAULT_MISS_THRESHOLD = 0.5  # a tick is late if it starts more than half a period after its deadline
DMA_LATENCY_PATH = "/dev/cpu_dma_latency"


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _load_libc():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError:
        return None
    return libc


_LIBC = _load_libc()
_clock_nanosleep = None
if _LIBC is not None and hasattr(_LIBC, "clock_nanosleep"):
    _clock_nanosleep = _LIBC.clock_nanosleep
    _clock_nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.POINTER(_Timespec)]
    _clock_nanosleep.restype = ctypes.c_int


class _Ring:
    """Preallocated float64 ring; ``push`` allocates nothing."""

    __slots__ = ("buf", "i", "n")

    def __init__(self, capacity: int) -> None:
        self.buf = np.zeros(capacity, dtype=np.float64)
        self.i = 0
        self.n = 0

    def push(self, x: float) -> None:
        buf = self.buf
        buf[self.i] = x
        self.i += 1
        if self.i == buf.shape[0]:
            self.i = 0
        if self.n < buf.shape[0]:
            self.n += 1

    def summary(self) -> dict:
        if self.n == 0:
            return {"p50": 0.0, "p99": 0.0, "max": 0.0}
        v = self.buf[: self.n]
        p50, p99 = np.percentile(v, [50.0, 99.0])
        return {"p50": float(p50), "p99": float(p99), "max": float(v.max())}

    def clear(self) -> None:
        self.i = 0
        self.n = 0


class RealtimeClock:
    """Absolute-deadline periodic clock on CLOCK_MONOTONIC (see the module docstring for the semantics).

    ``period_s``: loop period (s), rounded to whole nanoseconds. ``phase_s``: offset of this process's deadline
    grid (s, taken modulo the period). ``miss_threshold``: lateness, as a fraction of the period, above which an
    iteration counts as late. ``stats_capacity``: iterations kept in the lateness/body-time rings.

    ``tick`` is the index of the deadline the current iteration serves (0 after the first ``wait()``, -1 before);
    ``t_s`` is that deadline relative to the first one; ``deadline_ns`` is it on CLOCK_MONOTONIC.
    """

    def __init__(
        self,
        period_s: float,
        phase_s: float = 0.0,
        *,
        miss_threshold: float = DEFAULT_MISS_THRESHOLD,
        stats_capacity: int = 1 << 16,
    ) -> None:
        if not (period_s > 0.0 and np.isfinite(period_s)):
            raise ValueError(f"period_s must be positive and finite, got {period_s!r}")
        if not np.isfinite(phase_s):
            raise ValueError(f"phase_s must be finite, got {phase_s!r}")
        if not miss_threshold > 0.0:
            raise ValueError(f"miss_threshold must be positive, got {miss_threshold!r}")
        if stats_capacity < 1:
            raise ValueError(f"stats_capacity must be >= 1, got {stats_capacity!r}")
        self.period_ns = int(round(period_s * _NS))
        if self.period_ns < 1:
            raise ValueError(f"period_s below 1 ns: {period_s!r}")
        self.period_s = self.period_ns / _NS
        self.phase_ns = int(round(phase_s * _NS)) % self.period_ns
        self.miss_threshold = float(miss_threshold)
        self._late_limit_ns = int(self.miss_threshold * self.period_ns)
        self._ts = _Timespec()
        self._ts_ptr = ctypes.pointer(self._ts)
        self._lateness_us = _Ring(stats_capacity)
        self._busy_us = _Ring(stats_capacity)
        self._next_ns: int | None = None
        self._start_ns = 0
        self._woke_ns = 0
        self.tick = -1
        self.reset_stats()

    # -- interface shared with LockstepClock -------------------------------------------------------------
    @property
    def t_s(self) -> float:
        return max(self.tick, 0) * self.period_s

    @property
    def deadline_ns(self) -> int:
        return self._next_ns if self._next_ns is not None else 0

    def wait(self) -> int:
        """Sleep until the next deadline; return the number of periods elapsed since the previous wait (>= 1)."""
        period = self.period_ns
        now = time.monotonic_ns()
        nxt = self._next_ns
        if nxt is None:
            # First call: the first grid point strictly in the future.
            nxt = ((now - self.phase_ns) // period + 1) * period + self.phase_ns
            self._start_ns = nxt
            elapsed = 1
        else:
            self._busy_us.push((now - self._woke_ns) * 1e-3)
            nxt += period
            elapsed = 1
            if now >= nxt:
                # Overrun: skip to the next deadline still in the future instead of running back-to-back.
                behind = (now - nxt) // period + 1
                nxt += behind * period
                elapsed += behind
                self.overruns += 1
        self._sleep_until(nxt)
        woke = time.monotonic_ns()
        late = woke - nxt
        if late > self.max_wake_delay_ns:
            self.max_wake_delay_ns = late
        if late >= period:
            # Woken more than a period late: the deadlines slept through are elapsed ticks too.
            extra = late // period
            nxt += extra * period
            late -= extra * period
            elapsed += extra
            self.oversleeps += 1
        self._next_ns = nxt
        self._woke_ns = woke
        if late > self._late_limit_ns:
            self.late += 1
        if late > self.max_lateness_ns:
            self.max_lateness_ns = late
        self._lateness_us.push(late * 1e-3)
        self.wakes += 1
        self.ticks += elapsed
        self.tick = (nxt - self._start_ns) // period
        return elapsed

    def _sleep_until(self, deadline_ns: int) -> None:
        if _clock_nanosleep is None:  # not Linux/glibc: relative sleep (less precise, still drift-free)
            dt = deadline_ns - time.monotonic_ns()
            if dt > 0:
                time.sleep(dt / _NS)
            return
        ts = self._ts
        ts.tv_sec = deadline_ns // _NS
        ts.tv_nsec = deadline_ns % _NS
        while _clock_nanosleep(_CLOCK_MONOTONIC, _TIMER_ABSTIME, self._ts_ptr, None) == _EINTR:
            pass  # a signal interrupted the sleep; the absolute deadline is unchanged

    def reset_stats(self) -> None:
        """Zero the counters and rings (the deadline grid and ``tick`` are kept)."""
        self.ticks = 0
        self.wakes = 0
        self.overruns = 0
        self.oversleeps = 0
        self.late = 0
        self.max_lateness_ns = 0
        self.max_wake_delay_ns = 0
        self._lateness_us.clear()
        self._busy_us.clear()

    def stats(self) -> dict:
        skipped = self.ticks - self.wakes
        misses = self.late + skipped
        lat = self._lateness_us.summary()
        busy = self._busy_us.summary()
        return {
            "period_us": self.period_ns * 1e-3,
            "phase_us": self.phase_ns * 1e-3,
            "miss_threshold_us": self._late_limit_ns * 1e-3,
            "ticks": self.ticks,
            "wakes": self.wakes,
            "overruns": self.overruns,
            "oversleeps": self.oversleeps,
            "skipped": skipped,
            "late": self.late,
            "misses": misses,
            "miss_fraction": misses / self.ticks if self.ticks else 0.0,
            "lateness_p50_us": lat["p50"],
            "lateness_p99_us": lat["p99"],
            "lateness_max_us": lat["max"],
            "lateness_max_all_us": self.max_lateness_ns * 1e-3,
            "wake_delay_max_us": self.max_wake_delay_ns * 1e-3,
            "busy_p50_us": busy["p50"],
            "busy_p99_us": busy["p99"],
            "busy_max_us": busy["max"],
            "window": self._lateness_us.n,
        }


class LockstepClock:
    """The ``RealtimeClock`` interface without time: ``wait()`` returns 1 at once and advances ``tick``."""

    def __init__(self, period_s: float = 1e-4) -> None:
        if not (period_s > 0.0 and np.isfinite(period_s)):
            raise ValueError(f"period_s must be positive and finite, got {period_s!r}")
        self.period_ns = int(round(period_s * _NS))
        self.period_s = float(period_s)
        self.tick = -1
        self.ticks = 0

    @property
    def t_s(self) -> float:
        return max(self.tick, 0) * self.period_s

    @property
    def deadline_ns(self) -> int:
        return max(self.tick, 0) * self.period_ns

    def wait(self) -> int:
        self.tick += 1
        self.ticks += 1
        return 1

    def reset_stats(self) -> None:
        self.ticks = 0

    def stats(self) -> dict:
        return {
            "period_us": self.period_ns * 1e-3,
            "phase_us": 0.0,
            "miss_threshold_us": 0.0,
            "ticks": self.ticks,
            "wakes": self.ticks,
            "overruns": 0,
            "oversleeps": 0,
            "skipped": 0,
            "late": 0,
            "misses": 0,
            "miss_fraction": 0.0,
            "lateness_p50_us": 0.0,
            "lateness_p99_us": 0.0,
            "lateness_max_us": 0.0,
            "lateness_max_all_us": 0.0,
            "wake_delay_max_us": 0.0,
            "busy_p50_us": 0.0,
            "busy_p99_us": 0.0,
            "busy_max_us": 0.0,
            "window": 0,
        }


# -- process setup -------------------------------------------------------------------------------------------

_DMA_FD: int | None = None  # held open for the process lifetime: closing it releases the latency request


def _mlockall(flags: int) -> int:
    """``mlockall(flags)``; returns 0 or the errno. Separate so tests can replace it."""
    if _LIBC is None or not hasattr(_LIBC, "mlockall"):
        return -1
    if _LIBC.mlockall(ctypes.c_int(flags)) != 0:
        return ctypes.get_errno()
    return 0


def _munlockall() -> None:
    if _LIBC is not None and hasattr(_LIBC, "munlockall"):
        _LIBC.munlockall()


def set_timer_slack(ns: int = 1) -> str | None:
    """``prctl(PR_SET_TIMERSLACK, ns)`` for the calling thread; returns a warning or None.

    SCHED_OTHER threads get a default timer slack of 50 us: the kernel may defer every wake-up by up to that to
    coalesce timers, which alone makes a 100 us loop start ~55 us late (measured). SCHED_FIFO threads have no
    slack. Needs no privileges, so it is the one remedy left when SCHED_FIFO is refused.
    """
    if _LIBC is None or not hasattr(_LIBC, "prctl"):
        return "timer slack: prctl not available"
    if _LIBC.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(max(1, int(ns))), 0, 0, 0) != 0:
        return f"timer slack: {os.strerror(ctypes.get_errno())}"
    return None


def realtime_setup(
    priority: int = 80,
    lock_memory: bool = True,
    *,
    timer_slack_ns: int | None = 1,
    dma_latency: bool = True,
    dma_latency_path: str = DMA_LATENCY_PATH,
    switch_interval_s: float | None = None,
    cpu: int | None = None,
) -> list[str]:
    """Best-effort real-time setup for the calling thread and process; returns warnings, never raises.

    1. SCHED_FIFO at ``priority`` (clamped to the system's range) for the *calling thread*
       (``os.sched_setscheduler(0, ...)``). Threads created afterwards inherit it: call this before opening the
       Zenoh session if Zenoh's threads should be FIFO, after it if not (see the module docstring).
    2. Writes 0 as a 32-bit int to ``/dev/cpu_dma_latency`` and keeps the fd open (the kernel keeps CPUs out of
       deep C-states only while it is open); released by ``realtime_teardown()`` or process exit.
    3. ``mlockall(MCL_CURRENT | MCL_FUTURE)`` when ``lock_memory``; skipped (with a warning) unless root or an
       unlimited RLIMIT_MEMLOCK, because with a finite limit MCL_FUTURE makes later allocations fail. Note that
       MCL_FUTURE commits every later mapping, including each new thread's whole stack.
    4. Timer slack of the calling thread set to ``timer_slack_ns`` (see ``set_timer_slack``; skip with None).
    5. ``sys.setswitchinterval(switch_interval_s)`` if given: how long the loop thread may wait for the GIL held
       by another Python thread (Zenoh callbacks, a telemetry thread) before forcing a switch (default 5 ms).
    6. Pins the calling thread to ``cpu`` if given (``os.sched_setaffinity(0, {cpu})``; see :func:`cpu_plan`).
    """
    global _DMA_FD
    warnings: list[str] = []

    try:
        lo = os.sched_get_priority_min(os.SCHED_FIFO)
        hi = os.sched_get_priority_max(os.SCHED_FIFO)
        prio = min(max(int(priority), lo), hi)
        if prio != priority:
            warnings.append(f"SCHED_FIFO priority {priority} clamped to {prio} (range {lo}..{hi})")
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except AttributeError:
        warnings.append("SCHED_FIFO: not available on this platform")
    except OSError as exc:  # PermissionError without CAP_SYS_NICE / RLIMIT_RTPRIO
        warnings.append(f"SCHED_FIFO: {exc.__class__.__name__}: {exc.strerror or exc}")

    if dma_latency and _DMA_FD is None:
        fd = None
        try:
            fd = os.open(dma_latency_path, os.O_WRONLY)
            os.write(fd, struct.pack("i", 0))
            _DMA_FD = fd
        except OSError as exc:
            if fd is not None:
                os.close(fd)
            warnings.append(f"{dma_latency_path}: {exc.__class__.__name__}: {exc.strerror or exc}")

    if lock_memory:
        soft, _hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)
        if os.geteuid() != 0 and soft != resource.RLIM_INFINITY:
            warnings.append(f"mlockall skipped: not root and RLIMIT_MEMLOCK is finite ({soft} bytes)")
        else:
            err = _mlockall(_MCL_CURRENT | _MCL_FUTURE)
            if err:
                warnings.append(f"mlockall: {os.strerror(err) if err > 0 else 'not available'}")

    if timer_slack_ns is not None:
        w = set_timer_slack(timer_slack_ns)
        if w:
            warnings.append(w)

    if cpu is not None:
        try:
            allowed = os.sched_getaffinity(0)
            if int(cpu) in allowed:
                os.sched_setaffinity(0, {int(cpu)})   # pid 0: the calling thread only (Linux)
            else:
                warnings.append(f"CPU pinning: CPU {cpu} not among this thread's CPUs {sorted(allowed)}; not pinned")
        except (AttributeError, OSError, ValueError, TypeError) as exc:
            warnings.append(f"CPU pinning to {cpu!r}: {exc}")

    if switch_interval_s is not None:
        try:
            sys.setswitchinterval(switch_interval_s)
        except (ValueError, TypeError) as exc:
            warnings.append(f"setswitchinterval({switch_interval_s!r}): {exc}")

    return warnings


class CpuPlan(NamedTuple):
    """Where one side's threads run: ``loop`` (the SCHED_FIFO loop thread) and ``zenoh`` (Zenoh's runtime
    threads, via ``ZenohTransport(thread_cpus=...)``); None leaves the scheduler free."""

    loop: int | None
    zenoh: tuple[int, ...] | None


def cpu_plan(role: str, cpus=None) -> CpuPlan:
    """CPU pinning for the two side processes on one host (``role`` "master" or "slave").

    With two or more usable CPUs (``cpus``, default this process's affinity, sorted), the master's loop runs
    on the first and the slave's on the second; each process's Zenoh threads run on the CPUs *other* than its
    own loop's (on 2 CPUs: the peer loop's CPU, which is idle while this loop computes, since the loops are
    phase-offset). The loop thread is then never preempted by its own process's Zenoh work, and a SCHED_FIFO
    loop cannot migrate onto the other loop's CPU. With fewer than two CPUs: no pinning. Measured on 2 vCPUs
    (both sides exchanging every 4th tick, machine shared, ranges over interleaved runs): see README,
    "Performance".
    """
    if role not in ("master", "slave"):
        raise ValueError(f"cpu_plan: role must be master or slave, got {role!r}")
    if cpus is None:
        cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else ()
    cpus = sorted(int(c) for c in cpus)
    if len(cpus) < 2:
        return CpuPlan(None, None)
    loop = cpus[0] if role == "master" else cpus[1]
    return CpuPlan(loop, tuple(c for c in cpus if c != loop))


def realtime_teardown() -> list[str]:
    """Undo ``realtime_setup`` for this thread/process: SCHED_OTHER, close the DMA-latency fd, munlockall."""
    global _DMA_FD
    warnings: list[str] = []
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError) as exc:
        warnings.append(f"SCHED_OTHER: {exc}")
    if _DMA_FD is not None:
        try:
            os.close(_DMA_FD)
        except OSError as exc:
            warnings.append(f"close dma latency fd: {exc}")
        _DMA_FD = None
    _munlockall()
    if _LIBC is not None and hasattr(_LIBC, "prctl"):
        _LIBC.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(0), 0, 0, 0)  # 0: back to the thread's default slack
    return warnings


def gc_freeze_after_setup(disable: bool = False) -> int:
    """Call once setup is done: collect, then move every live object to the permanent generation.

    The frozen objects are never scanned again, so a collection triggered later in the loop only walks what
    the loop itself allocated (little, with preallocated buffers). With ``disable=True`` automatic collection
    is switched off as well; then call ``gc_collect_young()`` from the loop at a point with slack (e.g. right
    after a telemetry flush, a few times a second) so reference cycles cannot accumulate. Returns the number
    of frozen objects.
    """
    gc.collect()
    gc.freeze()
    if disable:
        gc.disable()
    return gc.get_freeze_count()


def gc_collect_young(generation: int = 0) -> int:
    """The manual collection hook for loops that ran ``gc_freeze_after_setup(disable=True)``."""
    return gc.collect(generation)


def bare_loop_misses(
    duration_s: float,
    period_s: float,
    *,
    phase_s: float = 0.0,
    miss_threshold: float = DEFAULT_MISS_THRESHOLD,
    realtime: bool = False,
    priority: int = 80,
    timer_slack_ns: int | None = None,
) -> dict:
    """Benchmark: a loop that does nothing but ``RealtimeClock.wait()`` for ``duration_s``; returns its stats.

    With ``realtime=True`` it runs ``realtime_setup(priority)`` first and ``realtime_teardown()`` after (the
    warnings are in the result); ``timer_slack_ns`` alone (without ``realtime``) sets just the timer slack; the
    result's ``policy`` says which scheduler the loop thread actually had.
    """
    warnings = realtime_setup(priority=priority) if realtime else []
    if timer_slack_ns is not None and not realtime:
        w = set_timer_slack(timer_slack_ns)
        warnings += [w] if w else []
    try:
        policy = {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_FIFO: "SCHED_FIFO"}.get(
            os.sched_getscheduler(0), str(os.sched_getscheduler(0))
        )
        slack = _LIBC.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0) if _LIBC is not None else -1
        gc_freeze_after_setup()
        clock = RealtimeClock(period_s, phase_s, miss_threshold=miss_threshold,
                              stats_capacity=max(1, int(round(duration_s / period_s)) + 16))
        n = int(round(duration_s / period_s))
        t0 = time.monotonic()
        while clock.tick < n:
            clock.wait()
        wall = time.monotonic() - t0
        gc.unfreeze()
    finally:
        if realtime:
            warnings += realtime_teardown()
    out = clock.stats()
    out.update({"duration_s": duration_s, "wall_s": wall, "policy": policy, "timer_slack_ns": slack,
                "warnings": warnings})
    return out
