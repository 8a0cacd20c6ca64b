"""Emergency-stop latency under load (issue 9 "E-stop starved"): how long a stop and a clear take to be applied
by both real side processes, loops at SCHED_FIFO 80 pinned one per CPU, while the load harness keeps the cores
at ~3x (:class:`teleop.load.LoadHarness`, factor 3: 6 busy workers on 2 CPUs, nice 0).

One case = one run of both sides (``python -m slave`` / ``python -m master``, the demo scenario, real time on,
``--rerun off``) and ``tries`` stops and as many clears from a separate process, one after the other, 0.4 s apart,
under the load. Per command:

* **applied** (per side): when the side's loop applied it, from its ``summary.json`` (``estop.events``: the tick
  on the shared start grid, so ``start + tick x 100 us``), counted from the moment the issuing process was
  *spawned* (for a tool: the harness's ``posix_spawn``, as a shell would start it; for the demo's keys: the key
  written into the demo's terminal). "Both within 50 ms" is the goal (20 of 20); also ``latency_ms`` as the
  side reports it (from the issuer's ``issued_s``, i.e. after its start-up);
* **acknowledged**: when the tool (or the key thread) had both sides' acknowledgements, from the spawn;
* **tool wall**: spawn to exit (``--repeat-s 0``: it exits once both acknowledged).

Cases (``names()``):

``old``
    the code before this work (``git archive OLD_COMMIT``), sides and tool: ``python -m teleop.cli estop
    --connect EP`` over Zenoh (its start-up imports zenoh, numpy, the whole command line). 3 tries by default:
    each takes seconds to minutes. The failing case.
``zenoh``
    this code, Zenoh only (``python -m teleop.estop --no-local --connect EP``): the path other hosts and
    containers without a shared socket directory still use.
``cli``
    ``python -m teleop.cli estop`` (the teleop command line's start-up, at SCHED_OTHER, before the tool's
    first instruction; the local path after it).
``local``
    ``python -m teleop.estop``: the tool's own entry (raises itself first thing; local sockets).
``local_chrt``
    ``chrt -f 90 python -m teleop.estop``: the interpreter's start-up above the loops too.
``script_chrt``
    ``chrt -f 90 python -I -S teleop/estop.py``: no site, no package import: the shortest start.
``keys``
    the demo's keys: a process holding :class:`teleop.keys.KeyControl` on a pseudo-terminal (its reader
    thread at SCHED_FIFO 90), its main thread in the demo's wait loop (SCHED_OTHER, ``poll(0.1)``); the
    harness writes ``e`` / ``c`` into the terminal, as a terminal would.
``console``
    ``python -m teleop.estop --console`` on a pseudo-terminal, started before the load (the armed console
    of another terminal); the harness types the keys.
``console_zenoh``
    the console with ``--no-local --connect EP``: its Zenoh session open ahead of time, the sides' Zenoh
    runtime threads (SCHED_OTHER) on the path: sides on other hosts, containers without the shared directory.
``compose``
    both sides in a network namespace of their own (as containers: their own loopback, unreachable from the
    host's), sharing only the socket directory with the host (a volume); ``chrt -f 90 python -m teleop.estop``
    from the host.
``file_shell``
    the stop file from the user's open terminal: an interactive ``bash`` at SCHED_OTHER on a pseudo-terminal
    (its controlling terminal, started before the load, as a shell a user left open), into which the harness
    types ``: > <dir>/<session>.stop`` and Enter, as a terminal would (shell builtins: no process start). The
    sides' loops check the file every 2 ms (:class:`link.estop.StopFile`). Counted from the write into the
    terminal; the stops only (each is cleared, not measured, by ``teleop.estop.issue`` from a FIFO 90 thread
    here, which removes the file, once the file is there).
``file_bash_c``
    the same file from a new ``bash -c ': > FILE'`` spawned at SCHED_OTHER (a one-shot from an ordinary
    shell: one fork/exec of a small program), counted from the spawn.

``python -m bench.estop [--case NAME ...] [--tries N] [--root DIR] [--old-commit C] [--json FILE]``;
``--root`` runs the sides and tools from another tree (e.g. a copy with a patched link/process.py). The
environment variable ``BENCH_ESTOP_TRIES`` sets the tries under ``python -m bench``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OLD_COMMIT = "325801d"
"""The commit before the local stop path (its e-stop is the one issue 9 measured)."""
CASES = ("old", "zenoh", "cli", "local", "local_chrt", "shell90", "shell79", "script90", "script79", "keys",
         "console", "console_zenoh", "compose", "file_shell", "file_bash_c")
DEFAULT_CASES = ("old", "zenoh", "cli", "local", "shell90", "script90", "script79", "keys", "console", "compose",
                 "file_shell", "file_bash_c")
FILE_CASES = ("file_shell", "file_bash_c")
GOAL_MS = 50.0
#: the cases the goal is for (the others show what the goal is measured against)
GOAL_CASES = ("script90", "keys", "console", "compose", "file_shell")
LOAD_FACTOR = 3.0
GAP_S = 0.4
DT = 1e-4
TRIES_ENV = "BENCH_ESTOP_TRIES"

METHOD = ("both side processes (FIFO 80, pinned) under teleop.load factor 3; per case N stops + N clears from a "
          "separate process; applied = the side's event tick on the start grid minus the issuer's spawn time")


def names() -> list[str]:
    return list(CASES)


# ------------------------------------------------------------------------------------------------ helpers
def _env(root: Path, tmp: Path, sock_dir: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(root)
    env.update(CI="1", RERUN_ANALYTICS="0", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
               TELEOP_ESTOP_DIR=str(sock_dir))
    for k in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
        env[k] = str(tmp / "xdg")
    return env


def _find(session: str, sock_dir: Path) -> list:
    from teleop.estop import find_sides
    return find_sides(session, str(sock_dir))


def _free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _side_argv(root: Path, role: str, out: Path, session: str, ep: str, start_at: float, duration_s: float) -> list:
    a = [sys.executable, "-m", role, "--session", session, "--out", str(out), "--rerun", "off",
         "--scenario", str(root / "experiments" / "scenarios" / "demo.toml"), "--duration-s", repr(duration_s),
         "--start-at", repr(start_at)]
    return a + (["--listen", ep] if role == "slave" else ["--connect", ep])


def _stop(p: subprocess.Popen, grace_s: float = 20.0) -> None:
    from link.process import stop_process      # SIGINT, SIGKILL after grace_s, always reaped
    stop_process(p, grace_s)


class _Load:
    """teleop.load.LoadHarness (factor 3) if present, else as many bounded busy interpreters."""

    def __init__(self, factor: float, duration_s: float):
        self.h = None
        self.procs: list[subprocess.Popen] = []
        self.kind = "none"
        if factor <= 0:
            return
        try:
            from teleop.load import LoadHarness
            self.h = LoadHarness(factor=factor, duration_s=duration_s).start()
            self.kind = f"teleop.load factor {factor:g} ({self.h.procs} workers)"
        except ImportError:
            n = max(1, round(factor * (os.cpu_count() or 1)))
            code = f"import time\nt=time.monotonic()+{duration_s}\nwhile time.monotonic()<t: pass"
            self.procs = [subprocess.Popen([sys.executable, "-I", "-S", "-c", code]) for _ in range(n)]
            self.kind = f"{n} busy interpreters"

    def stop(self) -> dict:
        if self.h is not None:
            r = self.h.stop()
            rq = (r or {}).get("run_queue", {})
            return {"kind": self.kind, "run_queue_mean": rq.get("mean"), "loadavg1_max": r.get("loadavg1_max"),
                    "worker_cpu_s": r.get("worker_cpu_s")}
        for p in self.procs:
            p.kill()
            p.wait()
        return {"kind": self.kind}


def _old_tree(commit: str, tmp: Path) -> Path:
    d = tmp / f"old-{commit}"
    d.mkdir(parents=True, exist_ok=True)
    arch = subprocess.run(["git", "-C", str(ROOT), "archive", commit], capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(d)], input=arch, check=True)
    return d


#: case -> (priority of the process that spawns the tool: None = SCHED_OTHER like an ordinary shell, else
#: SCHED_FIFO at it like a shell started with 'chrt -f P bash'; the tool's command line)
TOOLS = {
    "old": (None, "old"), "zenoh": (None, "zenoh"), "cli": (None, "cli"), "local": (None, "module"),
    "local_chrt": (None, "chrt"), "shell90": (90, "module"), "shell79": (79, "module"),
    "script90": (90, "script"), "script79": (79, "script"), "compose": (90, "script"),
}


def _tool_argv(case: str, root: Path, session: str, ep: str, clear: bool) -> list:
    common = ["--session", session] + (["--clear"] if clear else [])
    fast = ["--json", "--repeat-s", "0", "--wait-s", "5"]
    py = sys.executable
    kind = TOOLS[case][1]
    if kind == "old":
        return [py, "-m", "teleop.cli", "estop", *common, "--connect", ep, "--repeat-s", "0.5", "--wait-s", "5"]
    if kind == "zenoh":
        return [py, "-m", "teleop.estop", *common, "--no-local", "--connect", ep, *fast]
    if kind == "cli":
        return [py, "-m", "teleop.cli", "estop", *common, *fast]
    if kind == "module":
        return [py, "-m", "teleop.estop", *common, *fast]
    if kind == "chrt":
        return ["chrt", "-f", "90", py, "-m", "teleop.estop", *common, *fast]
    if kind == "script":
        return [py, "-I", "-S", str(root / "teleop" / "estop.py"), *common, *fast]
    raise ValueError(case)


def _spawn(prio: int | None, argv: list, timeout_s: float, **kw) -> tuple:
    """Run ``argv`` from a thread at SCHED_FIFO ``prio`` (None: this SCHED_OTHER thread): the child inherits
    the spawning thread's policy, as from a shell started with ``chrt -f PRIO``. (rc, output, t_spawn, t_exit)"""
    import threading
    box = {}

    def go():
        if prio is not None:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        t0 = time.monotonic()
        try:
            p = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, **kw)
            box.update(rc=p.returncode, out=p.stdout + p.stderr)
        except subprocess.TimeoutExpired as e:
            box.update(rc=None, out=f"timeout after {timeout_s} s: {e.stdout or ''}")
        box.update(t0=t0, t1=time.monotonic())

    if prio is None:
        go()
    else:
        t = threading.Thread(target=go)
        t.start()
        t.join()
    return box["rc"], box["out"], box["t0"], box["t1"]


def _parse_tool(case: str, out: str) -> dict:
    import re
    if case == "old":
        m = re.search(r"\(event (\d+)\)", out)
        return {"event_id": int(m.group(1)) if m else None, "both": None, "acked": "acknowledged by" in out}
    for line in reversed(out.strip().splitlines()):
        if line.startswith("{"):
            r = json.loads(line)
            return {"event_id": r["event_id"], "both": r["both"], "issued_s": r["issued_s"], "sides": r["sides"],
                    "acked": r["acknowledged"], "sent_ms": r.get("sent_ms"), "warnings": r.get("warnings")}
    return {"event_id": None, "both": False, "acked": False}


# ---------------------------------------------------------------------------------------------- keys driver
def keys_driver(session: str, endpoint: str) -> int:
    """A stand-in for the demo process: KeyControl on this process's terminal (stdin), its main thread in the
    demo's wait loop (``keys.poll(0.1)`` at SCHED_OTHER, as teleop.demo); each command's result as a JSON
    line. The keys come from another process (the harness, as a terminal would) into the terminal."""
    from teleop.keys import KeyControl
    kc = KeyControl.open(session, endpoint, stdin=sys.stdin, quiet=True, json_lines=True)
    if kc is None:
        print(json.dumps({"error": "stdin is not a terminal"}), flush=True)
        return 2
    print(json.dumps({"ready": True, "reader_warning": kc.reader_warning}), flush=True)
    try:
        while kc._reader.is_alive():
            kc.poll(0.1)
    finally:
        kc.close()
    return 0


# --------------------------------------------------------------------------------------- an open terminal
class _Shell:
    """An interactive bash at SCHED_OTHER whose controlling terminal is a pseudo-terminal (a user's open
    terminal); :meth:`type` writes a line into it as a terminal would. A thread drains what it echoes."""

    def __init__(self, env: dict):
        import fcntl
        import pty
        import termios
        import threading
        self.mfd, sfd = pty.openpty()

        def ctty():                                        # in the child: own session, the pty as its terminal
            os.setsid()
            fcntl.ioctl(0, termios.TIOCSCTTY, 0)

        env = dict(env, PS1="$ ", HISTFILE="/dev/null", TERM="dumb", INPUTRC="/dev/null")
        self.p = subprocess.Popen(["bash", "--norc", "--noprofile", "-i"], stdin=sfd, stdout=sfd, stderr=sfd,
                                  env=env, preexec_fn=ctty, close_fds=True)
        os.close(sfd)
        self.out = bytearray()
        self._t = threading.Thread(target=self._drain, daemon=True)
        self._t.start()

    def _drain(self) -> None:
        while True:
            try:
                b = os.read(self.mfd, 4096)
            except OSError:
                return
            if not b:
                return
            self.out += b[-4096:]
            del self.out[:-8192]

    def type(self, line: str) -> float:
        t0 = time.monotonic()
        os.write(self.mfd, line.encode() + b"\r")           # Enter, as a terminal sends it
        return t0

    def close(self) -> None:
        try:
            os.write(self.mfd, b"exit\r")
            self.p.wait(timeout=10)
        except Exception:
            self.p.kill()
            self.p.wait()
        os.close(self.mfd)


def _clear_at_fifo(session: str, sock_dir: Path) -> dict:
    """The clear between two file stops (not measured): teleop.estop.issue from a thread at SCHED_FIFO 90
    (it removes the stop file, then sends the clear to both sides' sockets)."""
    import threading

    from teleop.estop import CLEAR, issue, raise_priority
    box = {}

    def go():
        raise_priority()
        box["r"] = issue(session, CLEAR, directory=str(sock_dir), repeat_s=0.0, wait_s=5.0, zenoh="never")

    t = threading.Thread(target=go)
    t.start()
    t.join()
    return box["r"]


# -------------------------------------------------------------------------------------------------- netns
def _netns(tag: str):
    name = f"tes{tag}"
    r = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"cannot create a network namespace: {r.stderr.strip()}")
    subprocess.run(["ip", "-n", name, "link", "set", "lo", "up"], check=True)
    return name


# --------------------------------------------------------------------------------------------------- a case
def _renice_threads(pid: int, nice: int) -> int:
    """Every thread of ``pid`` to ``nice`` (SCHED_OTHER ones: Zenoh's runtime; the FIFO loop ignores it)."""
    n = 0
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            os.setpriority(os.PRIO_PROCESS, int(tid), nice)
            n += 1
        except OSError:
            pass
    return n


def measure(case: str, tries: int, root: Path | None = None, old_commit: str = OLD_COMMIT,
            load_factor: float = LOAD_FACTOR, timeout_s: float = 90.0, zenoh_nice: int | None = None,
            keep: bool = False) -> dict:
    """Run one case (see the module docstring); the per-command records and a summary row. ``zenoh_nice``:
    renice the side processes' threads (their Zenoh runtime; the loop is FIFO) once they run; ``keep``: keep
    the run folders (sides' summaries and logs; ``row["tmp"]``), else they are removed."""
    tmp = Path(tempfile.mkdtemp(prefix=f"bench-estop-{case}-"))
    root = Path(root or ROOT)
    if case == "old":
        root = _old_tree(old_commit, tmp)
    sock_dir = tmp / "sock"
    env = _env(root, tmp, sock_dir)
    session = "b" + uuid.uuid4().hex[:10]
    ep = f"tcp/127.0.0.1:{_free_port()}"
    prefix: list[str] = []
    ns = None
    if case == "compose":
        ns = _netns(uuid.uuid4().hex[:6])
        prefix = ["ip", "netns", "exec", ns]
    start_at = time.monotonic() + 4.0
    procs = {}
    logs = []
    records: list[dict] = []
    clears: list[dict] = []
    from teleop.estop import stop_file_path
    stop_path = Path(stop_file_path(session, str(sock_dir)))
    load = None
    keys = None
    shell = None
    try:
        for role in ("slave", "master"):
            out = tmp / role
            out.mkdir()
            fh = open(out / "process.log", "w")
            logs.append(fh)
            procs[role] = subprocess.Popen(prefix + _side_argv(root, role, out, session, ep, start_at, 3600.0),
                                           stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=root,
                                           env=env)
            time.sleep(0.3)
        if case in ("keys", "console", "console_zenoh"):
            import pty
            mfd, sfd = pty.openpty()
            argv = ([sys.executable, "-m", "bench.estop", "--keys-driver", "--session", session, "--endpoint", ep]
                    if case == "keys" else
                    [sys.executable, "-m", "teleop.estop", "--console", "--json", "--session", session]
                    + (["--no-local", "--connect", ep] if case == "console_zenoh" else []))
            keys = subprocess.Popen(argv, stdin=sfd, stdout=subprocess.PIPE, text=True, cwd=ROOT,
                                    env=dict(env, PYTHONPATH=f"{root}{os.pathsep}{ROOT}"))
            os.close(sfd)
            json.loads(keys.stdout.readline())
        if case == "file_shell":
            shell = _Shell(env)
        # both sides running: their sockets exist (this code) or, for the old code, a generous while; a side
        # that starts after start_at (a slow start-up under the others' load) joins the grid late
        t_wait = time.monotonic()
        while time.monotonic() < start_at + 1.5 or (
                case != "old" and {r for r, _, _ in _find(session, sock_dir)} != {"master", "slave"}
                and time.monotonic() - t_wait < 120):
            time.sleep(0.05)
        if case == "old":
            time.sleep(6.0)
        if zenoh_nice is not None:
            time.sleep(1.0)
            for p in procs.values():
                _renice_threads(p.pid, zenoh_nice)
        per_try = 60.0 if case == "old" else 3.0
        load = _Load(load_factor, min(3000.0, 30.0 + 2 * tries * per_try))
        time.sleep(2.0)
        for i in range(tries):
            for clear in (False, True):
                for role, p in procs.items():
                    if p.poll() is not None:
                        raise RuntimeError(f"the {role} ended (exit {p.returncode}): "
                                           f"{(tmp / role / 'process.log').read_text()[-2000:]}")
                rec = {"try": i, "command": "clear" if clear else "stop"}
                if case in FILE_CASES:
                    if clear:                                   # not measured: once the file is there
                        t_wait = time.monotonic()
                        while not os.path.lexists(stop_path) and time.monotonic() - t_wait < 60:
                            time.sleep(0.005)
                        rec_clear = _clear_at_fifo(session, sock_dir)
                        clears.append({"try": i, "both": rec_clear["both"],
                                       "removed": (rec_clear.get("stop_file") or {}).get("removed"),
                                       "file_waited_ms": (time.monotonic() - t_wait) * 1e3})
                        time.sleep(GAP_S)
                        continue
                    cmd = f": > {stop_path}"
                    if shell is not None:
                        t0 = shell.type(cmd)
                        t1 = t0
                        rc = 0
                    else:
                        rc, out, t0, t1 = _spawn(None, ["bash", "-c", cmd], timeout_s, env=env)
                    rec.update(t_spawn=t0, wall_ms=(t1 - t0) * 1e3, rc=rc, event_id=None, both=None,
                               file=True)
                    records.append(rec)
                    time.sleep(GAP_S)
                    continue
                if keys is not None:
                    t0 = time.monotonic()
                    os.write(mfd, b"c" if clear else b"e")      # the key press, into the terminal
                    res = json.loads(keys.stdout.readline())
                    rec.update(t_spawn=t0, wall_ms=(time.monotonic() - t0) * 1e3, rc=0 if res.get("both")
                               else 1, event_id=res.get("event_id"), both=res.get("both"),
                               issued_s=res.get("issued_s"), sides=res.get("sides"))
                else:
                    argv = _tool_argv(case, root, session, ep, clear)
                    rc, out, t0, t1 = _spawn(TOOLS[case][0], argv, timeout_s, cwd=root, env=env)
                    rec.update(t_spawn=t0, wall_ms=(t1 - t0) * 1e3, rc=rc, **_parse_tool(case, out))
                    if rec["event_id"] is None:
                        rec["output"] = out[-1500:]
                records.append(rec)
                time.sleep(GAP_S)
        load_info = load.stop()
        load = None
        time.sleep(0.5)
    finally:
        if load is not None:
            load.stop()
        if shell is not None:
            shell.close()
        if keys is not None:
            try:
                os.write(mfd, b"\x04")                   # Ctrl-D: the reader ends, then the process
                keys.wait(timeout=10)
            except Exception:
                keys.kill()
                keys.wait()
            os.close(mfd)
        for p in procs.values():
            _stop(p)
        for fh in logs:
            fh.close()
        if ns is not None:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
    summaries = {}
    for role in ("master", "slave"):
        try:
            summaries[role] = json.loads((tmp / role / "summary.json").read_text())
        except (OSError, ValueError):
            summaries[role] = None
    _attach(records, summaries, start_at)
    row = _row(case, records, summaries, load_info, tries)
    if case in FILE_CASES:
        row["clears"] = {"n": len(clears), "both": sum(1 for c in clears if c["both"]),
                         "file_removed": sum(1 for c in clears if c["removed"])}
    if keep:
        row["tmp"] = str(tmp)
    else:
        import shutil
        shutil.rmtree(tmp, ignore_errors=True)
    if zenoh_nice is not None:
        row["name"] = f"{case}+nice{zenoh_nice}"
        row["sides_zenoh_nice"] = zenoh_nice
    return {"row": row, "records": records}


def _attach(records: list[dict], summaries: dict, start_at: float) -> None:
    """Each command's application time per side from the sides' events (its own event id; else a same-kind
    event from the peer flag between this command's spawn and the next one's)."""
    period_ns = int(round(DT * 1e9))
    start_ns = -(-int(start_at * 1e9) // period_ns) * period_ns
    for role, s in summaries.items():
        events = (((s or {}).get("estop") or {}).get("events")) or []
        phase = 0.0 if role == "master" else 0.5 * DT
        for j, rec in enumerate(records):
            t_next = records[j + 1]["t_spawn"] if j + 1 < len(records) else math.inf
            if rec.get("file"):          # a stop file: the first file stop of this side after the write
                ev = next((e for e in events if e["kind"] == "stop" and e["source"] == "file"
                           and rec["t_spawn"] - 0.005 <= start_ns * 1e-9 + e["tick"] * DT + phase < t_next), None)
            else:
                ev = next((e for e in events if e["event_id"] == rec.get("event_id") and e["source"] == "command"),
                          None)
            if ev is None and not rec.get("file"):
                ev = next((e for e in events if e["kind"] == rec["command"] and e["source"] == "peer"
                           and rec["t_spawn"] <= start_ns * 1e-9 + e["tick"] * DT + phase < t_next), None)
            if ev is None:
                rec.setdefault("applied_ms", {})[role] = None
                continue
            t_app = start_ns * 1e-9 + ev["tick"] * DT + phase
            rec.setdefault("applied_ms", {})[role] = (t_app - rec["t_spawn"]) * 1e3
            rec.setdefault("latency_ms", {})[role] = ev.get("latency_ms")
            rec.setdefault("source", {})[role] = ev["source"]
    for rec in records:
        sides = rec.get("sides") or {}
        if rec.get("issued_s") is not None and sides:
            acks = [sides[r]["ack_ms"] for r in ("master", "slave") if (sides.get(r) or {}).get("applied")]
            rec["acked_ms"] = ((rec["issued_s"] - rec["t_spawn"]) * 1e3 + max(acks)) if len(acks) == 2 else None


def _q(vals, p):
    v = sorted(x for x in vals if x is not None)
    if not v:
        return None
    return v[min(len(v) - 1, int(round(p * (len(v) - 1))))]


def _row(case: str, records: list[dict], summaries: dict, load_info: dict, tries: int) -> dict:
    both_applied = [max(r["applied_ms"].values()) if r.get("applied_ms") and None not in r["applied_ms"].values()
                    else None for r in records]
    n = len(records)
    within = sum(1 for v in both_applied if v is not None and v <= GOAL_MS)
    acked = [r.get("acked_ms") for r in records]
    lat = [max(r["latency_ms"].values()) if r.get("latency_ms") and None not in r["latency_ms"].values() else None
           for r in records]
    row = {
        "name": case, "commands": n, "tries": tries,
        "both_applied_within_goal": within, "goal_ms": GOAL_MS,
        "both_applied_ms_p50": _q(both_applied, 0.5), "both_applied_ms_p99": _q(both_applied, 0.99),
        "both_applied_ms_max": _q(both_applied, 1.0),
        "never_applied": sum(1 for v in both_applied if v is None),
        "both_acked": sum(1 for r in records if r.get("both")),
        "acked_ms_p50": _q(acked, 0.5), "acked_ms_max": _q(acked, 1.0),
        "side_latency_ms_p50": _q(lat, 0.5), "side_latency_ms_max": _q(lat, 1.0),
        "tool_wall_ms_p50": _q([r["wall_ms"] for r in records], 0.5),
        "tool_wall_ms_max": _q([r["wall_ms"] for r in records], 1.0),
        "load": load_info,
        "deadline_miss": {r: (s or {}).get("deadline_miss_ratio") for r, s in summaries.items()},
        "meets_floor": (within == n and n > 0) if case in GOAL_CASES else None,
    }
    return row


# ------------------------------------------------------------------------------------------ bench protocol
def run(selected, steps=None, batch=None, do_profile=False) -> list[dict]:
    tries = int(os.environ.get(TRIES_ENV, "20"))
    rows = []
    for case in (selected or GOAL_CASES):     # under python -m bench: the goal's cases (--only old etc. for more)
        r = measure(case, min(tries, 3) if case == "old" else tries)
        rows.append(r["row"])
    return rows


def _f(v, fmt="{:.1f}"):
    return "-" if v is None else fmt.format(v)


def format_table(rows) -> str:
    head = (f"{'case':12s} {'cmds':>4s} {'both<=50ms':>10s} {'applied p50/p99/max ms':>26s} "
            f"{'acked p50/max ms':>18s} {'side lat p50/max':>17s} {'wall p50/max ms':>17s} {'miss m/s %':>11s}")
    lines = [head]
    for r in rows:
        dm = r.get("deadline_miss") or {}
        lines.append(
            f"{r['name']:12s} {r['commands']:4d} {r['both_applied_within_goal']:>4d}/{r['commands']:<5d} "
            f"{_f(r['both_applied_ms_p50']):>9s}/{_f(r.get('both_applied_ms_p99')):>7s}/"
            f"{_f(r['both_applied_ms_max']):<8s} "
            f"{_f(r['acked_ms_p50']):>8s}/{_f(r['acked_ms_max']):<9s} "
            f"{_f(r['side_latency_ms_p50'], '{:.2f}'):>8s}/{_f(r['side_latency_ms_max'], '{:.2f}'):<8s} "
            f"{_f(r['tool_wall_ms_p50'], '{:.0f}'):>8s}/{_f(r['tool_wall_ms_max'], '{:.0f}'):<8s} "
            f"{_f(100 * dm['master'] if dm.get('master') is not None else None, '{:.1f}')}/"
            f"{_f(100 * dm['slave'] if dm.get('slave') is not None else None, '{:.1f}')}"
            + (f"  never applied: {r['never_applied']}" if r.get("never_applied") else ""))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.estop", description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", action="append", choices=CASES, help="a case (repeatable; default all but cli)")
    ap.add_argument("--tries", type=int, default=None, help="stops (and as many clears) per case (default 20; "
                                                            "old: 3)")
    ap.add_argument("--root", default=None, help="run the sides and tools from this tree (default: this one)")
    ap.add_argument("--old-commit", default=OLD_COMMIT)
    ap.add_argument("--load", type=float, default=LOAD_FACTOR, help="load factor (workers per CPU)")
    ap.add_argument("--json", default=None, help="write rows and per-command records here")
    ap.add_argument("--keep", action="store_true", help="keep each case's run folder (printed in the JSON)")
    ap.add_argument("--zenoh-nice", type=int, default=None,
                    help="renice the sides' threads (their Zenoh runtime) to this once they run")
    ap.add_argument("--keys-driver", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--session", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.keys_driver:
        return keys_driver(a.session, a.endpoint)
    out = {"created": time.strftime("%Y-%m-%d %H:%M:%S"), "cases": {}}
    rows = []
    for case in (a.case or DEFAULT_CASES):
        tries = a.tries if a.tries is not None else (3 if case == "old" else 20)
        r = measure(case, tries, root=a.root, old_commit=a.old_commit, load_factor=a.load, zenoh_nice=a.zenoh_nice,
                    keep=a.keep)
        rows.append(r["row"])
        out["cases"][case] = r
        print(format_table([r["row"]]).splitlines()[-1], flush=True)
        if a.json:
            Path(a.json).write_text(json.dumps(out, indent=1))
    print(format_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
