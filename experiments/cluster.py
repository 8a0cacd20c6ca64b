"""Sweeps that outgrow one machine: the runs of ``teleop sweep ... --cluster ADDRESS`` on a Dask cluster.

The engine is Dask's ``distributed`` (an optional extra: ``pip install -e ".[cluster]"``; docs/sweep.md says
why Dask and not Ray: it was measured here). A cluster is a scheduler and any number of workers, on one
machine or many::

    dask scheduler                              # prints its address, tcp://HOST:8786
    DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False \
        dask worker tcp://HOST:8786 --nthreads 1 --nworkers 2   # on each machine: a process per core

Each worker needs this project installed at the same commit (``pip install -e .`` in a checkout, then
``python -m teleop.warm`` to fill its compiled-code cache). Before anything runs, :func:`connect` asks every
worker for its sources' digest and its dependency versions and refuses a worker whose differ from this
machine's: the same seeds then give the same ``results.json`` as the local pool (apart from ``wall_time_s``),
which ``tests/experiments/test_cluster.py`` checks on a real local cluster.

Only the runs go to the cluster: this process keeps the plan, the journal (``runs.jsonl``, written as runs
finish, so Ctrl-C and ``--resume`` work as on the local pool) and draws the report and plots. A worker that
dies mid-run is replaced by the scheduler and its run done again elsewhere (Dask retries a task whose worker
was lost); a run that raises is recorded, as on the local pool.
"""

from __future__ import annotations

import hashlib
import os
import re
import time
import uuid
from pathlib import Path
from typing import Any, Callable

from common.config import ConfigError

#: what to install for ``--cluster`` (pyproject's ``cluster`` extra)
INSTALL_HINT = 'pip install -e ".[cluster]"  (Dask\'s distributed package)'
#: how to start a cluster, for error messages
START_HINT = "start one with 'dask scheduler' and, on each machine, 'dask worker ADDRESS --nthreads 1'"

#: the packages whose sources make a run's numbers (the digest compared between this machine and the workers)
_PACKAGES = ("common", "link", "master", "slave", "experiments", "teleop")
_ROOT = Path(__file__).resolve().parent.parent

#: Dask's setting that turns its workers' statistical profiler off: sampling every thread's stack each 10 ms, it
#: made a 162-run sweep 19 % slower here (docs/sweep.md); LocalCluster sets it, and so should a cluster's workers
PROFILE_ENV = "DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED"

_ADDRESS = re.compile(r"^(?:(tcp|tls|ws|wss|inproc)://)?(\[[0-9a-fA-F:]+\]|[A-Za-z0-9_.-]+):(\d{1,5})$")


def normalise_address(address: str) -> str:
    """``HOST:PORT`` or ``SCHEME://HOST:PORT`` -> the scheduler's address (``tcp://`` by default); a
    :class:`ConfigError` naming the problem otherwise."""
    a = str(address).strip()
    m = _ADDRESS.match(a)
    if not m or not 0 < int(m.group(3)) < 65536:
        raise ConfigError(f"--cluster {address!r}: not a scheduler address (expected HOST:PORT or "
                          f"tcp://HOST:PORT, e.g. tcp://10.0.0.5:8786)")
    return a if m.group(1) else f"tcp://{a}"


def source_digest(root: Path = _ROOT) -> str:
    """A digest of the project's Python sources (the packages that compute a run), so that a worker running
    other code is found before it runs anything."""
    h = hashlib.blake2b(digest_size=12)
    for pkg in _PACKAGES:
        for p in sorted((root / pkg).rglob("*.py")):
            h.update(str(p.relative_to(root)).encode())
            h.update(b"\0")
            h.update(p.read_bytes())
            h.update(b"\0")
    return h.hexdigest()


def identity() -> dict[str, Any]:
    """What must match between this machine and a worker: the sources' digest and the dependency versions
    (numba and numpy change floating-point results across versions)."""
    from common.provenance import versions

    v = versions()
    v.pop("teleop-smc", None)           # the package version says less than the digest
    return {"sources": source_digest(), "versions": v, "jit_disabled": os.environ.get("NUMBA_DISABLE_JIT", "0")}


_MALLOC_SET = False


def _worker_malloc() -> None:
    """Undo, in this worker process, the 64 KiB malloc trim threshold Dask's nanny starts workers with
    (``MALLOC_TRIM_THRESHOLD_``, to hand memory back to the OS eagerly). glibc then also fixes its mmap threshold
    at 128 KiB, so each run's ~10 MB of recorded signals is mapped and unmapped afresh: measured here, a 10 s
    run took 0.17-0.26 s instead of 0.12-0.14 s. Large thresholds (64 MB mmap, 128 MB trim) give back the
    speed; a sweep worker's memory is its runs' arrays, reused run after run. Once per process; nothing on a
    C library without ``mallopt``."""
    global _MALLOC_SET
    if _MALLOC_SET:
        return
    _MALLOC_SET = True
    if "MALLOC_TRIM_THRESHOLD_" not in os.environ:
        return
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 1 << 26)      # M_MMAP_THRESHOLD
        libc.mallopt(-1, 1 << 27)      # M_TRIM_THRESHOLD
    except (OSError, AttributeError):   # not glibc
        pass


def _prepare_worker() -> dict[str, Any]:
    """Run on each worker before the sweep: its identity, and the compiled core loaded (or compiled, on a
    worker whose cache is cold) by a two-tick run, so that the first real run is not slowed and a worker that
    cannot run fails here, naming itself."""
    import dataclasses as dc

    from link.scenario import BilateralScenario
    from experiments.fused import run_nodes_fused

    _worker_malloc()
    t0 = time.monotonic()
    sc = BilateralScenario()
    run_nodes_fused(dc.replace(sc, duration_s=2 * sc.dt_s))
    out = identity()
    out["prepare_s"] = round(time.monotonic() - t0, 3)
    import dask

    out["profiling"] = bool(dask.config.get("distributed.worker.profile.enabled", True))
    out["pid"] = os.getpid()
    return out


def _run_on_worker(base, task: tuple) -> tuple[int, dict, dict]:
    from experiments.sweep import run_point

    _worker_malloc()                   # also in a worker the nanny started after the check (one that died)
    return run_point(base, task)


def _probe(addr: str, timeout_s: float) -> None:
    """For a ``tcp://`` address: wait (up to ``timeout_s``) until something listens there, and raise the
    "no scheduler" error if nothing does, before a Dask client is made. (A client that fails to connect leaves
    its event-loop thread running, and a process with a second thread can no longer fork the local pool's
    workers safely: :func:`experiments.sweep.start_method`.)"""
    import socket

    m = _ADDRESS.match(addr)
    if not m or m.group(1) != "tcp":
        return
    host, port = m.group(2).strip("[]"), int(m.group(3))
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host, port), timeout=max(0.1, min(2.0, timeout_s))):
                return
        except OSError as e:
            if time.monotonic() >= deadline:
                raise ConfigError(f"--cluster {addr}: no Dask scheduler answered within {timeout_s:g} s "
                                  f"({e.strerror or e}); {START_HINT}") from None
            time.sleep(0.2)


class Cluster:
    """A connection to a Dask scheduler whose workers were checked (:func:`connect`)."""

    def __init__(self, client, address: str, workers: dict[str, dict]) -> None:
        self.client, self.address, self.workers = client, address, workers

    @property
    def slots(self) -> int:
        """How many runs the cluster runs at once (the workers' threads)."""
        info = self.client.scheduler_info()
        return max(1, sum(int(w.get("nthreads", 1)) for w in info.get("workers", {}).values()))

    def describe(self) -> dict[str, Any]:
        return {"engine": "dask.distributed", "address": self.address, "n_workers": len(self.workers),
                "slots": self.slots,
                "workers_profiling": sum(1 for w in self.workers.values() if w.get("profiling")),
                "prepare_s_max": max((w.get("prepare_s", 0.0) for w in self.workers.values()), default=0.0)}

    def run(self, base, tasks: list[tuple], done: Callable[[tuple, dict, dict], None]) -> None:
        """Run the tasks on the workers, calling ``done(task, record, units)`` here as each finishes; Ctrl-C
        cancels what has not finished and re-raises."""
        from distributed import as_completed

        from experiments.sweep import failed_record

        client = self.client
        [base_f] = client.scatter([base], broadcast=True, hash=False)
        tag = uuid.uuid4().hex[:8]
        futs = {client.submit(_run_on_worker, base_f, t, pure=False, key=f"teleop-run-{tag}-{t[0]}"): t
                for t in tasks}
        try:
            for fut in as_completed(list(futs), loop=client.loop):
                task = futs[fut]
                try:
                    _, rec, units = fut.result()
                except Exception as e:  # noqa: BLE001 -- a run lost with its worker too often, a pickling error
                    rec, units = failed_record(f"{type(e).__name__}: {e}".strip()), {}
                done(task, rec, units)
                fut.release()
        except BaseException:
            client.cancel(list(futs))
            raise
        finally:
            client.cancel([base_f])

    def close(self) -> None:
        try:
            self.client.close(timeout=5)
        except Exception:  # noqa: BLE001 -- closing a connection that is already gone
            pass


def connect(address: str, timeout_s: float = 10.0, stream=None) -> Cluster:
    """Connect to the scheduler at ``address``, wait (up to ``timeout_s``) for a worker, and check and prepare
    every worker (:func:`_prepare_worker`). Raises :class:`ConfigError` naming the problem: ``distributed`` not
    installed, no scheduler there, no workers, a worker running other sources or versions, a worker that
    cannot run a tick."""
    addr = normalise_address(address)
    try:
        import distributed
    except ImportError:
        raise ConfigError(f"--cluster needs Dask's distributed package, which is not installed: "
                          f"{INSTALL_HINT}") from None
    _probe(addr, timeout_s)
    try:
        client = distributed.Client(addr, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError) as e:
        raise ConfigError(f"--cluster {addr}: no Dask scheduler answered within {timeout_s:g} s ({e}); "
                          f"{START_HINT}") from None
    ok = False
    try:
        try:
            client.wait_for_workers(1, timeout=timeout_s)
        except (TimeoutError, OSError):
            raise ConfigError(f"--cluster {addr}: the scheduler has no workers after {timeout_s:g} s; "
                              f"{START_HINT}") from None
        if stream is not None:
            n = len(client.scheduler_info().get("workers", {}))
            print(f"sweep: cluster {addr}: {n} worker{'s' if n != 1 else ''}; checking their sources and "
                  f"loading the compiled core (a worker with a cold cache compiles it once: 1-3 min)",
                  file=stream, flush=True)
        seen = {}
        # one task pinned to each worker (a task, not client.run: a cold worker's compile then runs in its
        # thread pool and does not block the worker's heartbeats)
        preps = {w: client.submit(_prepare_worker, pure=False, workers=[w], allow_other_workers=False,
                                  key=f"teleop-prepare-{uuid.uuid4().hex[:8]}")
                 for w in client.scheduler_info().get("workers", {})}
        for w, fut in preps.items():
            try:
                seen[w] = fut.result()
            except Exception as e:  # noqa: BLE001 -- whatever a worker raised, named
                raise ConfigError(f"--cluster {addr}: worker {w} could not run a tick: "
                                  f"{type(e).__name__}: {e}") from None
        mine = identity()
        for w, got in sorted(seen.items()):
            if got["sources"] != mine["sources"]:
                raise ConfigError(f"--cluster {addr}: worker {w} runs other sources (digest {got['sources']}, "
                                  f"here {mine['sources']}); install this checkout on it and restart it")
            diff = {k: (got["versions"].get(k), v) for k, v in mine["versions"].items()
                    if got["versions"].get(k) != v}
            if diff:
                shown = ", ".join(f"{k} {a} (here {b})" for k, (a, b) in sorted(diff.items()))
                raise ConfigError(f"--cluster {addr}: worker {w} has other versions: {shown}")
            if got["jit_disabled"] != mine["jit_disabled"]:
                raise ConfigError(f"--cluster {addr}: worker {w} has NUMBA_DISABLE_JIT={got['jit_disabled']} "
                                  f"(here {mine['jit_disabled']})")
        profiling = sorted(w for w, got in seen.items() if got.get("profiling"))
        if profiling and stream is not None:
            print(f"sweep: note: {len(profiling)} of {len(seen)} workers run Dask's profiler, which slows runs by "
                  f"about a fifth; start workers with {PROFILE_ENV}=False", file=stream, flush=True)
        ok = True
        return Cluster(client, addr, dict(seen))
    finally:
        if not ok:
            try:
                client.close(timeout=5)
            except Exception:  # noqa: BLE001
                pass


class LocalCluster:
    """A real Dask cluster on this machine, as users start one (``dask scheduler`` and ``dask worker``
    processes on loopback), for tests, the benchmark and trying ``--cluster`` out::

        with LocalCluster(n_workers=2, directory=tmp) as c:
            run_sweep(..., cluster=c.address)

    Not a mock: a scheduler process and a nanny process supervising ``n_workers`` worker processes of one
    thread each. Raises :class:`ConfigError` if they do not come up within ``timeout_s``.
    """

    def __init__(self, n_workers: int = 2, directory: str | os.PathLike | None = None,
                 timeout_s: float = 60.0) -> None:
        if int(n_workers) != n_workers or n_workers < 1:
            raise ConfigError(f"n_workers: must be an integer >= 1, got {n_workers!r}")
        self.n_workers, self.timeout_s = int(n_workers), float(timeout_s)
        self.directory = None if directory is None else Path(directory)
        self.address: str | None = None
        self.startup_s: float | None = None
        self._procs: list = []

    def __enter__(self) -> "LocalCluster":
        import json
        import subprocess
        import sys
        import tempfile

        try:
            import distributed  # noqa: F401 -- only to fail early, naming the extra
        except ImportError:
            raise ConfigError(f"a local Dask cluster needs Dask's distributed package: {INSTALL_HINT}") from None
        t0 = time.monotonic()
        if self.directory is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="teleop-dask-")
            self.directory = Path(self._tmp.name)
        self.directory.mkdir(parents=True, exist_ok=True)
        sfile = self.directory / "scheduler.json"
        sfile.unlink(missing_ok=True)
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
                   **{PROFILE_ENV: "False"},
                   PYTHONPATH=os.pathsep.join(p for p in (str(_ROOT), os.environ.get("PYTHONPATH")) if p))
        log = self._log = open(self.directory / "cluster.log", "ab")
        common = ["--no-dashboard"]
        self._procs.append(subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0",
             "--scheduler-file", str(sfile), *common], stdout=log, stderr=log, env=env, cwd=self.directory))
        try:
            while not sfile.is_file() or not sfile.read_text().strip().endswith("}"):
                self._alive_or_raise(t0)
                time.sleep(0.05)
            self.address = json.loads(sfile.read_text())["address"]
            self._procs.append(subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", "--scheduler-file", str(sfile),
                 "--nworkers", str(self.n_workers), "--nthreads", "1", "--host", "127.0.0.1",
                 "--local-directory", str(self.directory / "workers"), *common],
                stdout=log, stderr=log, env=env, cwd=self.directory))
            from distributed import Client

            with Client(self.address, timeout=self.timeout_s, set_as_default=False) as c:
                while len(c.scheduler_info().get("workers", {})) < self.n_workers:
                    self._alive_or_raise(t0)
                    time.sleep(0.1)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        self.startup_s = time.monotonic() - t0
        return self

    def _alive_or_raise(self, t0: float) -> None:
        for p in self._procs:
            if p.poll() is not None:
                raise ConfigError(f"local Dask cluster: {p.args[2]} exited with status {p.returncode} "
                                  f"(log: {self.directory / 'cluster.log'})")
        if time.monotonic() - t0 > self.timeout_s:
            raise ConfigError(f"local Dask cluster: not up after {self.timeout_s:g} s "
                              f"(log: {self.directory / 'cluster.log'})")

    def pids(self) -> list[int]:
        """The scheduler's and the nanny's process ids (the workers are the nanny's children)."""
        return [p.pid for p in self._procs]

    def __exit__(self, *exc) -> None:
        from link.process import stop_process

        for p in reversed(self._procs):   # workers first, so they do not try to reconnect to a gone scheduler
            stop_process(p, grace_s=15)   # SIGINT: Dask's processes close cleanly on it
        self._procs.clear()
        if getattr(self, "_log", None) is not None:
            self._log.close()
            self._log = None
        tmp = getattr(self, "_tmp", None)
        if tmp is not None:
            tmp.cleanup()
