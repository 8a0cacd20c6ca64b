"""The load harness: bounded busy processes (and, where present, a Rerun viewer) beside a run.

The sides' safety and timing claims are meant to hold "with the harness loading the cores to about 3x": a run
queue (and, given time, a load average) of about 3 x the CPU count. :class:`LoadHarness` produces that load,
bounded in count and in time, measures what it actually produced and leaves no process behind::

    with LoadHarness(factor=3, duration_s=60, viewer=True) as h:    # 3 x os.cpu_count() workers
        run(..., rerun=f"connect={h.viewer_url}")                   # the run streams into the viewer
    print(h.report["run_queue"]["mean"], h.report["worker_cpu_s"])

``teleop load`` runs it in the foreground for a person; ``python -m bench --load 3`` runs the benchmarks beside it;
the tests' ``load_harness`` fixture (tests/conftest.py) runs a test beside it, and ``TELEOP_TEST_LOAD=3`` runs the
whole test session beside it.

What a worker does
    Each worker is a fresh interpreter (``python -I -S teleop/load.py --worker SPEC``: no site or user paths,
    standard library only, so it starts in tens of ms) at normal priority (nice 0, SCHED_OTHER, inheriting the
    parent's CPU affinity). It works in periods of ``period_ms``: busy for ``duty`` of each period (wall time),
    asleep for the rest (with ``duty`` < 1 every period ends in a short sleep and a wake-up, as a real process's
    loop does; the scheduler's wake-up preemption then acts on the run's processes too). Busy is a CPU spin
    (blocks of 200 steps of an integer linear congruential generator in the interpreter: branchy bytecode that
    stays in the L1/L2 caches) and, with ``mem_mb`` > 0, between spin blocks a copy of one 256 KiB chunk from one
    half of a ``mem_mb`` buffer to the other, walking through the whole buffer (a memmove that streams past the
    last-level cache when ``mem_mb`` exceeds it (``lscpu``; 32 MiB of L3 on this project's machine, so 64 MB):
    it competes for memory bandwidth and evicts other processes' cache lines); a copy and a
    spin block take similar times (each worker's report has ``spin_s`` and ``copy_s``). At its deadline, or on
    SIGTERM, a worker writes one JSON line of what it did (busy and sleep seconds, chunks copied) and exits 0.

Bounds
    At most :data:`MAX_PROCS` workers for at most :data:`MAX_DURATION_S` s, at most :data:`MAX_MEM_MB` MB of
    buffer each (and together at most half the machine's available memory); the viewer with
    ``--memory-limit`` :data:`VIEWER_MEMORY_MB` MiB. Every process the harness starts (workers and viewer) ends
    by itself: it asks the kernel to SIGKILL it when the thread that started it dies (``prctl(PR_SET_PDEATHSIG)``
    on Linux; so start the harness from a thread that outlives it, e.g. the main thread), it stops at its own
    deadline (the workers' loops), and ``alarm()`` a little after that deadline is a kernel-side backstop
    (SIGALRM's default action ends the process even if its loop hung; the viewer inherits the alarm across
    ``exec``). :meth:`LoadHarness.stop` ends what still runs (SIGTERM, SIGKILL after a grace period, to each
    child's whole process group) and reaps it; :meth:`LoadHarness.leftovers` lists any process still alive in
    those process groups (it should be empty: the tests assert it). Loopback only: the workers open no socket,
    the viewer binds 127.0.0.1.

What it measures (:meth:`LoadHarness.snapshot` any time, :attr:`LoadHarness.report` after :meth:`stop`)
    ``worker_cpu_s``: CPU seconds (user + system) the workers consumed, from the kernel's accounting (``wait4``
    resource usage of each reaped worker, ``/proc/PID/stat`` for one still running), against ``demand_cpu_s``
    (procs x seconds x duty: what they would have had on idle cores). ``run_queue``: ``procs_running`` of
    ``/proc/stat`` (runnable tasks on the whole machine: the workers, the run, everybody else, and the sampling
    thread itself) sampled every ``sample_s``: mean, percentiles, max and mean per CPU: the instantaneous load.
    ``loadavg_start`` / ``loadavg_end`` / ``loadavg1_max`` from ``/proc/loadavg``: the 1-minute load average is
    an exponential average with a 60 s time constant, so after a step to L it reads L (1 - exp(-t / 60 s)):
    63 % of L after a minute, 95 % after three; short runs are judged by the run queue. ``machine``: busy and
    steal (hypervisor) fractions of all CPUs from ``/proc/stat`` and the fraction of time some task waited for a
    CPU (``/proc/pressure/cpu``) over the run.

The viewer (``viewer=True``): the rerun viewer binary rerun-sdk ships (``rerun_cli/rerun``: the binary itself, not
the ``bin/rerun`` launcher, so stopping it stops the viewer), bound to 127.0.0.1 on a free port, windowed when a
display is set (DISPLAY / WAYLAND_DISPLAY), else ``--headless`` (it still ingests and draws, offscreen). Its
gRPC URL is :attr:`LoadHarness.viewer_url` (``rerun+http://127.0.0.1:PORT/proxy``): give it to a side as
``--rerun connect=URL``. Its config, data and cache folders are a temporary folder the harness removes; its log is
kept in the report only as its last lines when it fails. Without a GPU it needs a software Vulkan driver (Debian /
Ubuntu: ``apt-get install mesa-vulkan-drivers``; Mesa's OpenGL llvmpipe lacks the R32Float render target rerun
0.47 needs and the headless viewer panics); the error says so.
"""

from __future__ import annotations

import json
import math
import os
import re
import select
import shutil
import signal
import socket
import sys
import tempfile
import threading
import time

DEFAULT_FACTOR = 3.0        #: workers per CPU when neither factor nor procs is given
MAX_FACTOR = 16.0
MAX_PROCS = 64              #: at most this many workers
MAX_DURATION_S = 3600.0     #: at most this long
MAX_MEM_MB = 256            #: buffer per worker
MAX_PERIOD_MS = 1000.0
VIEWER_MEMORY_MB = 1024     #: the viewer's --memory-limit
VIEWER_START_TIMEOUT_S = 60.0
STOP_GRACE_S = 2.0          #: SIGTERM, then SIGKILL after this
ALARM_GRACE_S = 2           #: the kernel-side backstop fires this long after a child's deadline

_PR_SET_PDEATHSIG = 1       # <linux/prctl.h>
_SPIN = 200                 # LCG steps per spin block (~20-60 us in CPython)
_CHUNK = 256 * 1024         # bytes per memory-traffic copy
_HINT_NO_GPU = ("the viewer found no usable graphics driver; on a machine without a GPU install a software Vulkan "
                "driver (Debian/Ubuntu: apt-get install mesa-vulkan-drivers)")


class LoadError(ValueError):
    """A bad harness argument, or a part of the harness (a worker, the viewer) that could not start."""


# ----------------------------------------------------------------------------------------------------
# in the child processes (standard library only: they run with python -I -S)


def _die_with_parent(ppid: int) -> None:
    """Have the kernel SIGKILL this process when the thread that started it dies (Linux); exit if it already has."""
    if sys.platform.startswith("linux"):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG)")
    if os.getppid() != ppid:  # the parent died before prctl took effect
        os._exit(3)


def _arm_backstop(deadline_ns: int) -> None:
    """SIGALRM (default action: terminate) a little after the deadline, whatever the process is doing then."""
    remaining_s = max(0.0, (deadline_ns - time.monotonic_ns()) / 1e9)
    signal.alarm(int(math.ceil(remaining_s)) + ALARM_GRACE_S)


def _worker(spec: dict) -> int:
    """One busy worker (see the module docstring); writes ``ready PID`` then ``done {JSON}`` to ``report_fd``."""
    _die_with_parent(spec["ppid"])
    _arm_backstop(spec["deadline_ns"])
    stop = [False]

    def on_term(signum, frame):
        stop[0] = True

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C is for the harness, which then ends us
    deadline = spec["deadline_ns"] / 1e9
    duty, period = float(spec["duty"]), float(spec["period_s"])
    half = int(spec["mem_bytes"]) // 2 // _CHUNK * _CHUNK
    src = memoryview(bytearray(b"\x5a") * half) if half else None  # written once: real pages, not the zero page
    dst = memoryview(bytearray(b"\x00") * half) if half else None
    fd = int(spec["report_fd"])
    os.write(fd, f"ready {os.getpid()}\n".encode())
    st = {"spin_s": 0.0, "copy_s": 0.0, "sleep_s": 0.0, "sleeps": 0, "periods": 0, "chunks_copied": 0}
    x, off = 1, 0
    t_start = now = time.monotonic()
    while now < deadline and not stop[0]:
        period_end = min(now + period, deadline)
        busy_end = min(now + duty * period, deadline)
        while now < busy_end and not stop[0]:
            if src is not None:
                dst[off:off + _CHUNK] = src[off:off + _CHUNK]
                off = (off + _CHUNK) % half
                t = time.monotonic()
                st["copy_s"] += t - now
                st["chunks_copied"] += 1
                now = t
            for _ in range(_SPIN):
                x = (x * 1103515245 + 12345) & 0xFFFFFFFF
            t = time.monotonic()
            st["spin_s"] += t - now
            now = t
        if duty < 1.0 and period_end > now and not stop[0]:
            time.sleep(period_end - now)
            t = time.monotonic()
            st["sleep_s"] += t - now
            st["sleeps"] += 1
            now = t
        st["periods"] += 1
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    st.update(pid=os.getpid(), reason="stopped" if stop[0] else "deadline", wall_s=time.monotonic() - t_start,
              bytes_copied=st["chunks_copied"] * _CHUNK, mem_bytes=2 * half)
    try:
        os.write(fd, ("done " + json.dumps(st) + "\n").encode())
    except OSError:  # the harness is gone (no parent-death signal off Linux): nobody to tell
        pass
    return 0


def _exec_bounded(spec: dict, argv: list[str]) -> None:
    """Become ``argv`` (the viewer) with the parent-death signal and the alarm set: both survive ``exec``."""
    _die_with_parent(spec["ppid"])
    _arm_backstop(spec["deadline_ns"])
    os.execv(argv[0], argv)


# ----------------------------------------------------------------------------------------------------
# /proc readers


def _proc_stat() -> dict:
    """``procs_running``, ``procs_blocked`` and the aggregate ``cpu`` jiffies of /proc/stat."""
    out: dict = {}
    with open("/proc/stat", "rb") as f:
        for line in f.read().split(b"\n"):
            if line.startswith(b"cpu "):
                out["cpu"] = [int(v) for v in line.split()[1:]]
            elif line.startswith(b"procs_running "):
                out["running"] = int(line.split()[1])
            elif line.startswith(b"procs_blocked "):
                out["blocked"] = int(line.split()[1])
    return out


def _cpu_pressure_us() -> int | None:
    """Total microseconds some task waited for a CPU (/proc/pressure/cpu), or None without PSI."""
    try:
        with open("/proc/pressure/cpu") as f:
            for line in f:
                if line.startswith("some "):
                    return int(line.rsplit("total=", 1)[1])
    except (OSError, ValueError, IndexError):
        pass
    return None


def _pid_stat(pid: int) -> list[str] | None:
    """Fields of /proc/PID/stat after the command name (index 0 = state, field 3), or None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            data = f.read()
    except OSError:
        return None
    return data[data.rindex(b")") + 2:].decode().split()


def _pid_cpu_s(pid: int) -> float:
    f = _pid_stat(pid)
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK") if f else 0.0


def processes_in_groups(pgids) -> list[int]:
    """Pids of the live (not zombie) processes of the whole machine whose process group is one of ``pgids``."""
    pgids = {int(g) for g in pgids}
    out = []
    if not pgids:
        return out
    for name in os.listdir("/proc"):
        if name.isdigit():
            f = _pid_stat(int(name))
            if f and f[0] != "Z" and int(f[2]) in pgids:
                out.append(int(name))
    return sorted(out)


def _percentile(sorted_vals: list, q: float) -> float:
    if not sorted_vals:
        return float("nan")
    k = (len(sorted_vals) - 1) * q
    lo, hi = int(math.floor(k)), int(math.ceil(k))
    return float(sorted_vals[lo] + (sorted_vals[hi] - sorted_vals[lo]) * (k - lo))


# ----------------------------------------------------------------------------------------------------
# the viewer


def find_viewer() -> str | None:
    """The rerun viewer binary (rerun-sdk's ``rerun_cli/rerun``, else ``rerun`` on PATH), or None."""
    from common.runtime.recorder import _find_viewer  # the one place that knows where rerun-sdk puts it

    return _find_viewer()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _log_tail(path: str, lines: int = 12) -> str:
    try:
        with open(path, "rb") as f:
            text = f.read()[-8000:].decode(errors="replace")
    except OSError:
        return ""
    text = re.sub(r"\x1b\[[0-9;]*m", "", text)  # the viewer colours its log
    return "\n".join(text.strip().splitlines()[-lines:])


# ----------------------------------------------------------------------------------------------------
# the harness


def _check_number(name: str, value, lo: float, hi: float, *, lo_open: bool = True) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise LoadError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(v) or (v <= lo if lo_open else v < lo) or v > hi:
        span = f"{'>' if lo_open else '>='} {lo:g} and <= {hi:g}"
        raise LoadError(f"{name}: must be {span}, got {v:g}")
    return v


def _mem_available_mb() -> float | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) / 1024
    except (OSError, ValueError):
        pass
    return None


class LoadHarness:
    """Bounded busy workers, and optionally a Rerun viewer, beside a run; measures the load they produce.

    ``factor``: workers per CPU (``round(factor x os.cpu_count())``, at least 1; default :data:`DEFAULT_FACTOR`
    when ``procs`` is not given either); ``procs``: the number of workers (give one of the two).
    ``duration_s``: every worker ends by itself this long after :meth:`start`. ``duty`` (0..1]: busy fraction of
    each ``period_ms`` (1 = spin without sleeping); ``mem_mb``: memory-traffic buffer per worker (0 = CPU spin
    only). ``viewer``: also start a Rerun viewer (:attr:`viewer_url`); ``viewer_headless``: None = headless
    unless a display is set. ``sample_s``: run-queue sampling interval. Bad values raise :class:`LoadError`.

    Use as a context manager, or :meth:`start` then :meth:`stop` (also called at interpreter exit).
    """

    def __init__(self, factor: float | None = None, *, procs: int | None = None, duration_s: float = 60.0,
                 duty: float = 1.0, period_ms: float = 10.0, mem_mb: float = 0.0, viewer: bool = False,
                 viewer_headless: bool | None = None, sample_s: float = 0.1) -> None:
        self.cpu_count = os.cpu_count() or 1
        if factor is not None and procs is not None:
            raise LoadError("give factor (workers per CPU) or procs (workers), not both")
        if procs is not None:
            if isinstance(procs, bool) or not isinstance(procs, int) or not 1 <= procs <= MAX_PROCS:
                raise LoadError(f"procs: must be a whole number from 1 to {MAX_PROCS}, got {procs!r}")
            self.factor = procs / self.cpu_count
            self.procs = procs
        else:
            f = _check_number("factor", DEFAULT_FACTOR if factor is None else factor, 0.0, MAX_FACTOR)
            n = max(1, round(f * self.cpu_count))
            if n > MAX_PROCS:
                raise LoadError(f"factor: {f:g} x {self.cpu_count} CPUs is {n} workers, more than {MAX_PROCS}")
            self.factor, self.procs = f, n
        self.duration_s = _check_number("duration_s", duration_s, 0.0, MAX_DURATION_S)
        self.duty = _check_number("duty", duty, 0.0, 1.0)
        self.period_ms = _check_number("period_ms", period_ms, 1.0, MAX_PERIOD_MS, lo_open=False)
        self.mem_mb = _check_number("mem_mb", mem_mb, 0.0, MAX_MEM_MB, lo_open=False)
        avail = _mem_available_mb()
        if self.mem_mb and avail is not None and self.mem_mb * self.procs > avail / 2:
            raise LoadError(f"mem_mb: {self.procs} workers x {self.mem_mb:g} MB is more than half of the "
                            f"{avail:.0f} MB available")
        self.sample_s = _check_number("sample_s", sample_s, 0.0, 10.0)
        self.viewer = bool(viewer)
        self.viewer_headless = viewer_headless
        self.viewer_url: str | None = None
        self.viewer_pid: int | None = None
        self.worker_pids: list[int] = []
        self.report: dict | None = None
        self._lock = threading.Lock()
        self._started = False
        self._stopped = False
        self._alive: dict[int, str] = {}          # pid -> "worker" | "viewer", not yet reaped
        self._exits: dict[int, dict] = {}         # pid -> {"status": ..., "cpu_s": ...}
        self._done: dict[int, dict] = {}          # worker pid -> its final JSON line
        self._ready: set[int] = set()
        self._samples: list[int] = []
        self._loadavg1_max = 0.0
        self._last: dict | None = None            # the latest sample: t, /proc/stat, loadavg, CPU pressure
        self._tmp: str | None = None
        self._viewer_log: str | None = None
        self._viewer_headless_used: bool | None = None
        self._reap_lock = threading.Lock()
        self._rfd: int | None = None
        self._buf = b""
        self._thread: threading.Thread | None = None
        self._stop_evt = threading.Event()

    # -------------------------------------------------------------------------------- lifecycle

    def __enter__(self) -> "LoadHarness":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> "LoadHarness":
        """Start the viewer (if asked; waits until it answers), then the workers (waits until they run)."""
        if self._started:
            raise LoadError("this harness was already started; make a new one")
        self._started = True
        import atexit

        atexit.register(self.stop)
        try:
            self.loadavg_start = list(os.getloadavg())
            if self.viewer:
                self._start_viewer()
            self._start_workers()
        except BaseException:
            self.stop()
            raise
        return self

    def _spawn(self, argv: list[str], env: dict | None = None, out_path: str | None = None) -> int:
        """posix_spawn ``argv`` in a process group of its own (a terminal's Ctrl-C reaches only the harness)."""
        acts = [(os.POSIX_SPAWN_OPEN, 0, os.devnull, os.O_RDONLY, 0)]
        if out_path:
            acts += [(os.POSIX_SPAWN_OPEN, 1, out_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600),
                     (os.POSIX_SPAWN_DUP2, 1, 2)]
        pid = os.posix_spawn(argv[0], argv, os.environ if env is None else env, file_actions=acts, setpgroup=0,
                             setsigmask=(), setsigdef=(signal.SIGINT, signal.SIGTERM, signal.SIGALRM))
        return pid

    def _start_workers(self) -> None:
        r, w = os.pipe()
        self._rfd = r
        os.set_inheritable(w, True)
        now_ns = time.monotonic_ns()
        self._deadline_ns = now_ns + int(self.duration_s * 1e9)
        spec = {"ppid": os.getpid(), "deadline_ns": self._deadline_ns, "duty": self.duty,
                "period_s": self.period_ms / 1000.0, "mem_bytes": int(self.mem_mb * 1024 * 1024), "report_fd": w}
        argv = [sys.executable, "-I", "-S", os.path.abspath(__file__), "--worker", json.dumps(spec)]
        self._stat0 = _proc_stat()
        self._psi0 = _cpu_pressure_us()
        self._t0 = time.monotonic()
        try:
            for _ in range(self.procs):
                pid = self._spawn(argv)
                with self._lock:
                    self._alive[pid] = "worker"
                self.worker_pids.append(pid)
        finally:
            os.close(w)
        self._thread = threading.Thread(target=self._sample_loop, name="load-harness-sampler", daemon=True)
        self._thread.start()  # it also reads the workers' pipe and reaps them
        # wait until every worker runs, or has ended (its exit is then in the report)
        t_end = time.monotonic() + 10.0 + 0.5 * self.procs
        while time.monotonic() < t_end:
            with self._lock:
                pending = [p for p in self.worker_pids if p not in self._ready and p not in self._exits]
            if not pending:
                break
            time.sleep(0.01)

    def _start_viewer(self) -> None:
        exe = find_viewer()
        if exe is None:
            raise LoadError("viewer: no rerun viewer binary (rerun-sdk's rerun_cli/rerun, or rerun on PATH)")
        self._tmp = tempfile.mkdtemp(prefix="teleop-load-")
        headless = self.viewer_headless
        if headless is None:
            headless = not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
        self._viewer_headless_used = bool(headless)
        port = _free_port()
        env = dict(os.environ, RERUN_ANALYTICS="0")
        for k in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
            env[k] = os.path.join(self._tmp, "xdg")
        args = [exe, "--bind", "127.0.0.1", "--port", str(port), "--hide-welcome-screen",
                "--memory-limit", f"{VIEWER_MEMORY_MB}MiB"] + (["--headless"] if headless else [])
        deadline_ns = time.monotonic_ns() + int((VIEWER_START_TIMEOUT_S + self.duration_s + 5.0) * 1e9)
        spec = {"ppid": os.getpid(), "deadline_ns": deadline_ns}
        self._viewer_log = os.path.join(self._tmp, "viewer.log")
        argv = [sys.executable, "-I", "-S", os.path.abspath(__file__), "--exec", json.dumps(spec), "--", *args]
        pid = self._spawn(argv, env=env, out_path=self._viewer_log)
        with self._lock:
            self._alive[pid] = "viewer"
        self.viewer_pid = pid
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        self._wait_viewer(pid, port, url)
        self.viewer_url = url

    def _viewer_failed(self, what: str) -> LoadError:
        # the cause is a panic line above a stack trace of 25+ lines: look for it in the whole end of the log
        log = _log_tail(self._viewer_log or "", lines=400)
        hint = _HINT_NO_GPU if any(s in log for s in ("render context", "R32Float", "graphics adapter",
                                                      "lacking some abilities")) else ""
        panic = next((ln.strip() for ln in log.splitlines() if "panicked at" in ln), "")
        tail = "\n".join(log.splitlines()[-12:])
        return LoadError(f"viewer: {what}" + (f"; {hint}" if hint else "") + (f" ({panic})" if panic else "")
                         + (f". Its log ends: {tail}" if tail else ""))

    def _wait_viewer(self, pid: int, port: int, url: str) -> None:
        """Until the viewer listens on its port and answers a request (its UI loop then runs and draws)."""
        t_end = time.monotonic() + VIEWER_START_TIMEOUT_S
        while True:
            self._reap(block=False)
            if pid in self._exits:
                raise self._viewer_failed(f"exited while starting ({self._exits[pid]['status']})")
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                pass
            if time.monotonic() > t_end:
                raise self._viewer_failed(f"did not listen on 127.0.0.1:{port} within {VIEWER_START_TIMEOUT_S:g} s")
            time.sleep(0.1)
        try:
            import rerun as rr
        except ImportError:  # no SDK to ask: a listening port is all we can check
            return
        while True:
            try:
                rr.Viewer(url).get_state()
                return
            except Exception as exc:  # noqa: BLE001 - still starting, or dead (checked below)
                err = exc
            self._reap(block=False)
            if pid in self._exits:
                raise self._viewer_failed(f"exited while starting ({self._exits[pid]['status']})")
            if time.monotonic() > t_end:
                raise self._viewer_failed(f"did not answer within {VIEWER_START_TIMEOUT_S:g} s ({err})")
            time.sleep(0.2)

    def viewer_state(self):
        """The viewer's state (``rerun.Viewer(url).get_state()``: recordings, timelines, views)."""
        if not self.viewer_url:
            raise LoadError("no viewer was started")
        import rerun as rr

        return rr.Viewer(self.viewer_url).get_state()

    @property
    def running(self) -> bool:
        """True while some worker still runs (reaps those that ended)."""
        if self._started and not self._stopped:
            self._reap(block=False)
        with self._lock:
            return any(kind == "worker" for kind in self._alive.values())

    def wait(self, timeout_s: float | None = None) -> bool:
        """Until every worker has ended (by its deadline, normally); False on timeout."""
        t_end = None if timeout_s is None else time.monotonic() + timeout_s
        while self.running:
            if t_end is not None and time.monotonic() >= t_end:
                return False
            time.sleep(0.05)
        return True

    def stop(self) -> dict:
        """End whatever still runs (SIGTERM, SIGKILL after :data:`STOP_GRACE_S`), reap it, and return the report."""
        if self._stopped or not self._started:
            return self.report or {}
        self._stopped = True
        import atexit

        atexit.unregister(self.stop)
        self._stop_evt.set()
        if self._thread is not None:
            self._thread.join()
        if self.running:        # stopped before the deadline: the load ends now
            self._sample()
        with self._lock:
            pids = list(self._alive)
        for pid in pids:
            self._signal_group(pid, signal.SIGTERM)
        t_end = time.monotonic() + STOP_GRACE_S
        while self._alive and time.monotonic() < t_end:
            self._read_reports(0.02)
            self._reap(block=False)
        for pid in list(self._alive):   # still there: sweep its group, then reap
            self._signal_group(pid, signal.SIGKILL)
        self._reap(block=True)
        for g in processes_in_groups(self._pgids()):  # descendants that outlived their leader
            try:
                os.kill(g, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self._read_reports(0.0)
        if self._rfd is not None:
            os.close(self._rfd)
            self._rfd = None
        if self._tmp:
            shutil.rmtree(self._tmp, ignore_errors=True)
        self.report = self.snapshot()
        return self.report

    def _pgids(self) -> list[int]:
        return self.worker_pids + ([self.viewer_pid] if self.viewer_pid else [])

    def leftovers(self) -> list[int]:
        """Live processes in the process groups of the harness's children (should be [] after :meth:`stop`)."""
        return processes_in_groups(self._pgids())

    def _signal_group(self, pid: int, sig: int) -> None:
        try:
            os.killpg(pid, sig)   # each child leads its own group; the pid is ours until we reap it
        except (ProcessLookupError, PermissionError):
            pass

    def _reap(self, block: bool) -> None:
        """Collect the exit status and CPU time (``wait4``'s resource usage) of every child that has ended."""
        with self._reap_lock:  # the sampler thread and the caller's thread both reap
            for pid in list(self._alive):
                try:
                    got, status, ru = os.wait4(pid, 0 if block else os.WNOHANG)
                except ChildProcessError:  # someone else reaped it (a waitpid(-1) elsewhere): CPU unknown
                    got, status, ru = pid, None, None
                if got == 0:
                    continue
                if status is None:
                    how = "reaped elsewhere"
                elif os.WIFEXITED(status):
                    how = f"exit {os.WEXITSTATUS(status)}"
                elif os.WIFSIGNALED(status):
                    how = f"killed by {signal.Signals(os.WTERMSIG(status)).name}"
                else:
                    how = f"status {status}"
                cpu = (ru.ru_utime + ru.ru_stime) if ru is not None else 0.0
                t0 = getattr(self, "_t0", None)
                with self._lock:
                    self._alive.pop(pid)
                    self._exits[pid] = {"status": how, "cpu_s": cpu,
                                        "t_s": None if t0 is None else time.monotonic() - t0}

    def _read_reports(self, timeout_s: float) -> None:
        if self._rfd is None:
            time.sleep(timeout_s)
            return
        ready, _, _ = select.select([self._rfd], [], [], timeout_s)
        if not ready:
            return
        data = os.read(self._rfd, 65536)
        if not data:  # every worker has closed its end
            os.close(self._rfd)
            self._rfd = None
            return
        self._buf += data
        *lines, self._buf = self._buf.split(b"\n")
        for line in lines:
            kind, _, rest = line.decode(errors="replace").partition(" ")
            with self._lock:
                if kind == "ready":
                    self._ready.add(int(rest))
                elif kind == "done":
                    d = json.loads(rest)
                    self._done[int(d["pid"])] = d

    def _sample(self) -> None:
        """One sample: the run queue, the load average, the CPU counters (the report's end point)."""
        s = _proc_stat()
        last = {"t": time.monotonic(), "stat": s, "loadavg": list(os.getloadavg()), "psi": _cpu_pressure_us()}
        with self._lock:
            if "running" in s:
                self._samples.append(s["running"])
            self._loadavg1_max = max(self._loadavg1_max, last["loadavg"][0])
            self._last = last

    def _sample_loop(self) -> None:
        """Every ``sample_s`` until stop() or the last worker's end (so the figures cover the load only)."""
        next_t = time.monotonic()
        while not self._stop_evt.is_set():
            self._sample()
            self._reap(block=False)
            if not self.running:
                self._read_reports(0.0)
                return
            next_t += self.sample_s
            while not self._stop_evt.is_set():
                left = next_t - time.monotonic()
                if left <= 0:
                    break
                self._read_reports(min(left, 0.05))

    # -------------------------------------------------------------------------------- measurement

    def snapshot(self) -> dict:
        """What the harness started and the load it measured so far (the final :attr:`report` after stop)."""
        if not self._started or not hasattr(self, "_t0"):
            return {}
        if self._last is None:
            self._sample()
        with self._lock:
            last = self._last
            samples = sorted(self._samples)
            exits = {p: dict(e) for p, e in self._exits.items()}
            done = dict(self._done)
            alive = dict(self._alive)
            la_max = self._loadavg1_max
        per_worker = []
        for pid in self.worker_pids:
            if pid in exits:
                cpu, status, t_end = exits[pid]["cpu_s"], exits[pid]["status"], exits[pid]["t_s"]
            else:
                cpu, status, t_end = _pid_cpu_s(pid), "running", None
            d = done.get(pid, {})
            per_worker.append({"pid": pid, "cpu_s": round(cpu, 3), "status": status,
                               "reason": d.get("reason") or ("running" if pid in alive else "killed"),
                               "ended_s": None if t_end is None else round(t_end, 3),
                               **{k: (round(d[k], 4) if isinstance(d[k], float) else d[k])
                                  for k in ("wall_s", "spin_s", "copy_s", "sleep_s", "sleeps", "periods", "bytes_copied")
                                  if k in d}})
        ended = [w["ended_s"] for w in per_worker if w["ended_s"] is not None]
        wall = last["t"] - self._t0
        load_s = min(wall, self.duration_s)
        worker_cpu = sum(w["cpu_s"] for w in per_worker)
        demand = self.procs * load_s * self.duty
        machine = {}
        c0, c1 = self._stat0.get("cpu"), last["stat"].get("cpu")
        if c0 and c1:
            d = [b - a for a, b in zip(c0, c1)]
            total = sum(d[:8]) or 1
            machine = {"busy_fraction": round(1 - (d[3] + d[4]) / total, 4),
                       "steal_fraction": round(d[7] / total, 4) if len(d) > 7 else None}
        psi1 = last["psi"]
        if self._psi0 is not None and psi1 is not None and wall > 0:
            machine["cpu_pressure_some_fraction"] = round((psi1 - self._psi0) / 1e6 / wall, 4)
        rq = {"samples": len(samples), "sample_s": self.sample_s}
        if samples:
            mean = sum(samples) / len(samples)
            rq.update(mean=round(mean, 3), p50=_percentile(samples, 0.5), p95=_percentile(samples, 0.95),
                      max=samples[-1], min=samples[0], mean_per_cpu=round(mean / self.cpu_count, 3))
        reasons: dict[str, int] = {}
        for w in per_worker:
            reasons[w["reason"]] = reasons.get(w["reason"], 0) + 1
        out = {
            "procs": self.procs, "factor": round(self.factor, 4), "cpu_count": self.cpu_count,
            "duration_s": self.duration_s, "duty": self.duty, "period_ms": self.period_ms, "mem_mb": self.mem_mb,
            "started_workers": len(self._ready), "elapsed_s": round(wall, 3),
            "workers_ended_s": round(max(ended), 3) if len(ended) == self.procs else None,
            "worker_cpu_s": round(worker_cpu, 3), "demand_cpu_s": round(demand, 3),
            "cpu_of_demand": round(worker_cpu / demand, 4) if demand > 0 else None,
            "bytes_copied": sum(w.get("bytes_copied", 0) for w in per_worker),
            "worker_end_reasons": reasons,
            "run_queue": rq,
            "loadavg_start": self.loadavg_start, "loadavg_end": last["loadavg"],
            "loadavg1_max": round(la_max, 2),
            "machine": machine,
            "workers": per_worker,
            "viewer": None,
        }
        if self.viewer_pid:
            vcpu = exits[self.viewer_pid]["cpu_s"] if self.viewer_pid in exits else _pid_cpu_s(self.viewer_pid)
            out["viewer"] = {"url": self.viewer_url, "pid": self.viewer_pid, "headless": self._viewer_headless_used,
                             "cpu_s": round(vcpu, 3),
                             "status": exits.get(self.viewer_pid, {}).get("status", "running")}
        return out


def summary_lines(r: dict) -> list[str]:
    """A person's reading of a report (``teleop load``, ``python -m bench --load``)."""
    if not r:
        return ["load harness: not started"]
    rq = r["run_queue"]
    lines = [f"load harness: {r['procs']} workers ({r['factor']:.3g} per CPU x {r['cpu_count']} CPUs), duty "
             f"{r['duty']:g}" + (f", {r['mem_mb']:g} MB memory traffic each" if r["mem_mb"] else "")
             + f", for {r['elapsed_s']:.1f} s (bound {r['duration_s']:g} s)"]
    lines.append(f"  worker CPU {r['worker_cpu_s']:.1f} s of {r['demand_cpu_s']:.1f} s demanded"
                 + (f" ({100 * r['cpu_of_demand']:.0f} %)" if r["cpu_of_demand"] is not None else ""))
    if rq.get("samples"):
        lines.append(f"  run queue (runnable tasks, whole machine, every {rq['sample_s']:g} s): mean {rq['mean']:.2f} "
                     f"({rq['mean_per_cpu']:.2f} per CPU), p50 {rq['p50']:g}, p95 {rq['p95']:g}, max {rq['max']}")
    la0, la1 = r["loadavg_start"], r["loadavg_end"]
    lines.append(f"  load average (1/5/15 min) {la0[0]:.2f}/{la0[1]:.2f}/{la0[2]:.2f} -> "
                 f"{la1[0]:.2f}/{la1[1]:.2f}/{la1[2]:.2f}, 1-min max {r['loadavg1_max']:.2f} "
                 f"({r['loadavg1_max'] / r['cpu_count']:.2f} per CPU)")
    m = r.get("machine") or {}
    if m:
        parts = [f"busy {100 * m['busy_fraction']:.0f} %"]
        if m.get("steal_fraction") is not None:
            parts.append(f"steal {100 * m['steal_fraction']:.1f} %")
        if m.get("cpu_pressure_some_fraction") is not None:
            parts.append(f"some task waiting for a CPU {100 * m['cpu_pressure_some_fraction']:.0f} % of the time")
        lines.append("  machine: " + ", ".join(parts))
    if r.get("bytes_copied"):
        lines.append(f"  memory traffic: {r['bytes_copied'] / 2**30:.1f} GiB copied")
    lines.append("  workers ended: " + ", ".join(f"{n} {k}" for k, n in sorted(r["worker_end_reasons"].items())))
    v = r.get("viewer")
    if v:
        lines.append(f"  viewer: pid {v['pid']} ({'headless' if v['headless'] else 'windowed'}) at {v['url']}, "
                     f"CPU {v['cpu_s']:.1f} s, {v['status']}")
    return lines


# ----------------------------------------------------------------------------------------------------
# teleop load


_FLAGS = {"factor": "--factor", "procs": "--procs", "duration_s": "--seconds", "duty": "--duty",
          "period_ms": "--period-ms", "mem_mb": "--mem-mb", "viewer": "--viewer"}


def _as_config_error(e: LoadError):
    """The harness's error in the command's words (``duration_s: ...`` -> ``--seconds: ...``)."""
    from common.params import ConfigError

    name, sep, rest = str(e).partition(":")
    return ConfigError(f"{_FLAGS[name]}:{rest}" if sep and name in _FLAGS else str(e))


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def _cmd_load(args) -> int:
    from common.params import ConfigError

    if args.factor is not None and args.procs is not None:
        raise ConfigError("--factor and --procs: give one of them (workers per CPU, or workers)")
    if not (math.isfinite(args.every_s) and args.every_s > 0):
        raise ConfigError(f"--every-s: must be > 0, got {args.every_s:g}")
    if args.json:
        try:  # before the load starts: a bad path fails now, not after the run
            os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
            open(args.json, "a").close()
        except OSError as e:
            raise ConfigError(f"--json: cannot write {args.json}: {e.strerror}") from None
    try:
        h = LoadHarness(args.factor, procs=args.procs, duration_s=args.seconds, duty=args.duty,
                        period_ms=args.period_ms, mem_mb=args.mem_mb, viewer=args.viewer)
    except LoadError as e:
        raise _as_config_error(e) from None
    prev = signal.signal(signal.SIGTERM, _raise_interrupt)  # 'kill PID' ends it as cleanly as Ctrl-C
    interrupted = False
    try:
        try:
            h.start()
        except LoadError as e:
            raise _as_config_error(e) from None
        print(f"started {len(h.worker_pids)} worker{'s' if len(h.worker_pids) != 1 else ''} "
              f"(pids {', '.join(map(str, h.worker_pids[:8]))}{', ...' if len(h.worker_pids) > 8 else ''}) "
              f"for {h.duration_s:g} s; Ctrl-C ends them", flush=True)
        if h.viewer_url:
            print(f"viewer: pid {h.viewer_pid}, {'headless' if h._viewer_headless_used else 'windowed'}; stream into "
                  f"it with --rerun connect={h.viewer_url}", flush=True)
        t_next = time.monotonic() + args.every_s
        while not h.wait(timeout_s=max(0.0, t_next - time.monotonic())):
            s = h.snapshot()
            rq = s["run_queue"]
            print(f"  t={s['elapsed_s']:5.0f} s  run queue mean {rq.get('mean', float('nan')):.2f}  load average "
                  f"{s['loadavg_end'][0]:.2f}  worker CPU {s['worker_cpu_s']:.1f} s", flush=True)
            t_next += args.every_s
    except KeyboardInterrupt:
        interrupted = True
    finally:
        report = h.stop()
        signal.signal(signal.SIGTERM, prev)
    if interrupted:
        print(f"interrupted after {report.get('elapsed_s', 0):.1f} s; stopped everything")
    print("\n".join(summary_lines(report)))
    left = h.leftovers()
    if left:
        print(f"warning: processes still alive: {left}", file=sys.stderr)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
            f.write("\n")
        print(f"wrote {args.json}")
    return 1 if left else 0


def add_command(sub) -> None:
    p = sub.add_parser(
        "load", help="load the machine: bounded busy processes (and a Rerun viewer) beside a run",
        description="Start bounded busy worker processes at normal priority (default 3 per CPU: a run queue of "
                    "about 3x the CPU count) and optionally a Rerun viewer, in the foreground, so that a run "
                    "started beside them (teleop demo, python -m master|slave, a test) meets a loaded machine. "
                    "Every process ends by itself after --seconds, or when this command ends (Ctrl-C, or even "
                    "SIGKILL). At the end it prints the load it measured: the workers' CPU seconds, the run queue "
                    "(runnable tasks on the machine, sampled every 0.1 s), the load average before and after "
                    "(a 1-minute average: it needs minutes to reach the run queue) and the machine's busy, steal "
                    "and CPU-pressure fractions. See teleop/load.py for what a worker does.",
        epilog="exit status: 0 the harness ran (also when ended by Ctrl-C) and left no process behind, 1 a "
               "process was left behind, 2 usage error or the viewer could not start\n\n"
               "examples:\n"
               "  teleop load --seconds 120\n"
               "  teleop load --factor 3 --duty 0.8 --mem-mb 64 --viewer --json runs/load.json\n"
               "  teleop load --procs 6 --seconds 30 &  teleop demo")
    p.add_argument("--factor", type=float, default=None, metavar="F",
                   help=f"workers per CPU (F x {os.cpu_count()} CPUs, rounded; > 0 and <= {MAX_FACTOR:g}). "
                        f"Default: {DEFAULT_FACTOR:g} unless --procs is given")
    p.add_argument("--procs", type=int, default=None, metavar="N",
                   help=f"number of workers (1..{MAX_PROCS}); instead of --factor")
    p.add_argument("--seconds", type=float, default=60.0, metavar="S",
                   help=f"how long the workers run, in s (> 0 and <= {MAX_DURATION_S:g}). Default: 60")
    p.add_argument("--duty", type=float, default=1.0, metavar="D",
                   help="busy fraction of each period (0..1]; below 1 each period ends in a short sleep. "
                        "Default: 1 (spin)")
    p.add_argument("--period-ms", type=float, default=10.0, metavar="MS",
                   help=f"work period in ms ({1:g}..{MAX_PERIOD_MS:g}). Default: 10")
    p.add_argument("--mem-mb", type=float, default=0.0, metavar="MB",
                   help=f"memory-traffic buffer per worker in MB (0..{MAX_MEM_MB}): its busy time alternates CPU "
                        "spin with copying through the buffer. Default: 0 (spin only)")
    p.add_argument("--viewer", action="store_true",
                   help="also start a Rerun viewer on 127.0.0.1 (headless without a display) and print its URL for "
                        "--rerun connect=URL. Default: off")
    p.add_argument("--every-s", type=float, default=5.0, metavar="S",
                   help="print a status line this often, in s. Default: 5")
    p.add_argument("--json", metavar="FILE", default=None, help="also write the measured report as JSON to FILE")
    p.set_defaults(func=_cmd_load)


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "--worker":
        sys.exit(_worker(json.loads(sys.argv[2])))
    if len(sys.argv) >= 5 and sys.argv[1] == "--exec" and sys.argv[3] == "--":
        _exec_bounded(json.loads(sys.argv[2]), sys.argv[4:])
    sys.exit("teleop/load.py runs the load harness's child processes; run 'teleop load' instead")
