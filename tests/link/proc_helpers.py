"""Helpers for tests that run the master and slave as real OS processes (``python -m master|slave``).

* :func:`free_port` -- a free TCP port on a loopback (or given) address;
* :class:`Procs` -- starts side processes (and any other command), remembers every one, and in
  :meth:`Procs.cleanup` kills and waits for each of them by its own pid (use it from a fixture finalizer, so
  nothing is left behind when a test fails);
* :func:`side_args` -- the command line of one side;
* :func:`read_summary` / :func:`read_records` -- a side's ``summary.json`` / ``records.npz``;
* :func:`garbage_frames` -- invalid frames of several kinds (random bytes, truncated, NaN, wrong types...);
* run as a script (``python tests/link/proc_helpers.py garbage ...``): a Zenoh publisher of those frames.
"""

from __future__ import annotations

import json
import os
import random
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from link.process import stop_process

ROOT = Path(__file__).resolve().parents[2]
DEMO_SCENARIO = ROOT / "experiments" / "scenarios" / "demo.toml"


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on right now on ``host`` (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def child_env(tmp: Path | None = None) -> dict:
    """Environment for child processes: the repo importable, single-threaded BLAS, Rerun quiet."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.update(CI="1", RERUN_ANALYTICS="0", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    if tmp is not None:
        for k in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
            env[k] = str(tmp / "xdg")
    return env


#: The timing guards off (the node's overload supervisor, and the drives' command watchdogs holding the last
#: command as before issue 9): the real-process tests of other features (e-stop, restarts, faults, relay,
#: distributed vs lockstep) assert normal operation around their event, and on a loaded CI machine the guards
#: would rightly brake or hold the sides safe under them (seen: hold drift and distributed/lockstep ratios
#: off by the braking on >1 ms overruns). The guards have their own tests: tests/link/test_overload.py
#: (lockstep with injected misses, and real processes with a real overrun).
OVERLOAD_OFF = ("node.overload_enter_fraction=1.0", "node.overload_max_gap_ms=1000000",
                "node.overload_max_timeouts=1000000000", "slave.drive.on_timeout=hold",
                "master.drive.on_timeout=hold")


def side_args(role: str, out: Path, session: str, *, listen: str | None = None, connect: str | None = None,
              scenario: Path | str | None = DEMO_SCENARIO, overrides=(), duration_s: float | None = None,
              start_at: float | None = None, rerun: str = "off", watchdog_ms: float | None = None,
              realtime: bool = True, extra=(), overload: bool = False) -> list[str]:
    """The command line of ``python -m ROLE`` with these options (``overload``: keep the overload supervisor;
    off by default, see :data:`OVERLOAD_OFF`)."""
    a = [sys.executable, "-m", role, "--session", session, "--out", str(out), "--rerun", rerun]
    if scenario is not None:
        a += ["--scenario", str(scenario)]
    for o in (() if overload else OVERLOAD_OFF):
        a += ["--set", o]
    for o in overrides:
        a += ["--set", o]
    if duration_s is not None:
        a += ["--duration-s", repr(float(duration_s))]
    if start_at is not None:
        a += ["--start-at", repr(float(start_at))]
    if listen:
        a += ["--listen", listen]
    if connect:
        a += ["--connect", connect]
    if watchdog_ms is not None:
        a += ["--watchdog-ms", repr(float(watchdog_ms))]
    if not realtime:
        a.append("--no-realtime")
    return a + list(extra)


class Procs:
    """Every process a test starts; :meth:`cleanup` ends each one (by its own pid) and waits for it."""

    def __init__(self, env: dict | None = None):
        self.env = env if env is not None else child_env()
        self.procs: list[subprocess.Popen] = []
        self.logs: list = []

    def start(self, args: list[str], log: Path | None = None, prefix: list[str] = ()) -> subprocess.Popen:
        """Start ``prefix + args`` (prefix e.g. ``["ip", "netns", "exec", "A"]``), output into ``log``."""
        if log is not None:
            log.parent.mkdir(parents=True, exist_ok=True)
            fh = open(log, "w")
            self.logs.append(fh)
            out = fh
        else:
            out = subprocess.DEVNULL
        p = subprocess.Popen(list(prefix) + list(args), stdout=out, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, cwd=ROOT, env=self.env)
        self.procs.append(p)
        return p

    def start_side(self, role: str, out: Path, session: str, prefix: list[str] = (), **kw) -> subprocess.Popen:
        out.mkdir(parents=True, exist_ok=True)
        return self.start(side_args(role, out, session, **kw), log=out / "process.log", prefix=prefix)

    @staticmethod
    def wait(p: subprocess.Popen, timeout_s: float) -> int:
        """Wait for ``p``; on timeout interrupt it (SIGINT, then SIGKILL) and raise ``TimeoutError``."""
        try:
            return p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            stop(p)
            raise TimeoutError(f"pid {p.pid} ({' '.join(map(str, p.args[:4]))}) did not end within {timeout_s} s")

    def wait_all(self, timeout_s: float) -> list[int]:
        end = time.monotonic() + timeout_s
        return [self.wait(p, max(0.1, end - time.monotonic())) for p in self.procs]

    def cleanup(self) -> None:
        for p in self.procs:
            stop(p)
        for fh in self.logs:
            fh.close()
        self.logs.clear()


stop = stop_process   # SIGINT, then SIGKILL; always reaps


def kill_hard(p: subprocess.Popen) -> float:
    """SIGKILL ``p`` (no flush, no goodbye), reap it; return the CLOCK_MONOTONIC time of the kill."""
    t = time.monotonic()
    p.kill()
    p.wait(timeout=10)
    return t


def listening_tcp_ports(pid: int | str = "self") -> set[int]:
    """Ports of the TCP sockets in LISTEN state that process ``pid`` holds (from /proc; no ss or psutil)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = set()
    for table in ("tcp", "tcp6"):
        try:
            with open(f"/proc/{pid}/net/{table}") as f:
                rows = f.read().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            cols = row.split()
            if cols[3] == "0A" and cols[9] in inodes:        # 0A = TCP_LISTEN
                ports.add(int(cols[1].rsplit(":", 1)[1], 16))
    return ports


def engaged_fraction(out: Path, role: str) -> tuple[float, float]:
    """A running side's tick log so far (``<out>/<role>.ticklog``, appended every 0.25 s): (seconds of ticks
    logged, fraction of them not in the safe state). (0, 0) while there is no log yet."""
    from common.runtime.ticklog import TickLogError, open_log
    try:
        log = open_log(out / f"{role}.ticklog")
    except (TickLogError, FileNotFoundError):
        return 0.0, 0.0
    if not log.n_rows:
        return 0.0, 0.0
    safe = log.rows[f"c{list(log.channels).index('link/safe')}"]
    return log.n_rows * 1e-4, float(np.mean(safe < 0.5))


def wait_engaged(out: Path, role: str, *, min_s: float, fraction: float, timeout_s: float) -> tuple[float, float]:
    """Wait until a running side has logged at least ``min_s`` of ticks of which at least ``fraction`` were out
    of its safe state (engaged with its peer): on a loaded host the peer may come up seconds late, and a test
    acting on the run at a fixed time would then act on a side still waiting. Returns the last reading."""
    t_end = time.monotonic() + timeout_s
    got = engaged_fraction(out, role)
    while (got[0] < min_s or got[1] < fraction) and time.monotonic() < t_end:
        time.sleep(0.1)
        got = engaged_fraction(out, role)
    return got


def read_summary(out: Path) -> dict:
    return json.loads((Path(out) / "summary.json").read_text())


def read_records(out: Path) -> dict[str, np.ndarray]:
    with np.load(Path(out) / "records.npz") as z:
        return {k: z[k] for k in z.files}


def log_text(out: Path) -> str:
    try:
        return (Path(out) / "process.log").read_text(errors="replace")[-4000:]
    except OSError:
        return "(no process.log)"


# ------------------------------------------------------------------------------------------------ garbage
def garbage_frames(rng: random.Random, epoch: int = 12345) -> list[tuple[str, bytes]]:
    """One round of invalid frames for the slave's key (it expects MasterMsg), each with the reason it
    should be rejected for."""
    import msgpack

    from common.messages import MASTER_TAG, SCHEMA_VERSION, SLAVE_TAG

    def master(pos=0.1, vel=0.0, force=0.0, sender="evil", tag=MASTER_TAG, schema=SCHEMA_VERSION, seq=1):
        return [tag, schema, sender, epoch, seq, seq, time.monotonic(), pos, vel, force, 0]

    good = msgpack.packb(master(), use_bin_type=True)
    frames = [
        ("random", bytes(rng.getrandbits(8) for _ in range(rng.randint(13, 80)))),
        ("too_short", b"\x9b\x01"),
        ("truncated", good[: max(13, len(good) // 2)]),
        ("non_finite", msgpack.packb(master(pos=float("nan")), use_bin_type=True)),
        ("non_finite", msgpack.packb(master(force=float("inf")), use_bin_type=True)),
        ("field_type", msgpack.packb(master(pos="0.1"), use_bin_type=True)),
        ("field_type", msgpack.packb(master(vel=True), use_bin_type=True)),
        ("out_of_range", msgpack.packb(master(pos=1e9), use_bin_type=True)),
        ("wrong_type_tag", msgpack.packb(master(tag=7), use_bin_type=True)),
        ("unexpected_type", msgpack.packb([SLAVE_TAG, SCHEMA_VERSION, "evil", epoch, 1, 1, 1.0, 0.0, 0.0, 0.0,
                                           0.03, 0, 0], use_bin_type=True)),
        ("schema_version", msgpack.packb(master(schema=99), use_bin_type=True)),
        ("field_count", msgpack.packb(master()[:-2], use_bin_type=True)),
        ("malformed", msgpack.packb({"tag": 1, "pos": 0.0}, use_bin_type=True) + b"\x00" * 12),
        ("bad_sender", msgpack.packb(master(sender="a b"), use_bin_type=True)),
        ("too_long", b"\x00" * 600),
    ]
    return frames


def _wait_matched(pub, timeout_s: float) -> bool:
    """Wait until some subscriber matches the publisher's key (the victim's); False on timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if pub.matching_status.matching:
                return True
        except Exception:
            return False
        time.sleep(0.005)
    return False


def _garbage_main(argv: list[str]) -> int:
    """``garbage --connect EP --key KEY --rate-hz R --duration-s D``: publish invalid frames on KEY."""
    import argparse

    sys.path.insert(0, str(ROOT))
    from link.transport import ZenohEndpointConfig, ZenohTransport

    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--key", required=True)
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--duration-s", type=float, default=3.0)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--start-at", type=float, default=None,
                    help="CLOCK_MONOTONIC time to start sending (launch early: a new process under load can take "
                         "seconds to start)")
    ap.add_argument("--end-by", type=float, default=None,
                    help="CLOCK_MONOTONIC time after which nothing is sent (the victim's end of run)")
    a = ap.parse_args(argv)
    rng = random.Random(a.seed)
    # the same as tests/link/garbage.py: a BLOCK publisher that starts once the victim's subscriber is known, so
    # every frame counted as sent reaches the victim (a loaded 2-core CI host delivered 445 of 4005 frames
    # with a DROP publisher after a fixed 0.5 s connect wait), and frames prepared up front (cheap to send)
    rounds = [garbage_frames(rng) for _ in range(32)]
    import zenoh

    from link.transport import ZenohEndpointConfig, build_zenoh_config

    conf, _ = build_zenoh_config(ZenohEndpointConfig(connect=(a.connect,)))
    session = zenoh.open(conf)
    pub = session.declare_publisher(a.key, congestion_control=zenoh.CongestionControl.BLOCK)
    sent: dict[str, int] = {}
    period = 1.0 / a.rate_hz
    try:
        # send only once the victim's subscriber is known here: Zenoh routes nothing before (a fixed 0.5 s
        # connect wait was too short on a loaded machine, and 90 % of the frames went nowhere, uncounted)
        t_wait = time.monotonic()
        matched = _wait_matched(pub, 30.0 if a.end_by is None else max(0.0, a.end_by - time.monotonic()))
        matched_after_s = time.monotonic() - t_wait
        if a.start_at is not None:
            while time.monotonic() < a.start_at:
                time.sleep(min(0.01, max(0.0, a.start_at - time.monotonic())))
        t_end = time.monotonic() + a.duration_s
        if a.end_by is not None:
            t_end = min(t_end, a.end_by)
        nxt = time.monotonic()
        r = 0
        while time.monotonic() < t_end:
            r += 1
            for kind, f in rounds[r % len(rounds)]:
                if time.monotonic() >= t_end:
                    break
                pub.put(f)
                sent[kind] = sent.get(kind, 0) + 1
                nxt += period
                delay = nxt - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
    finally:
        pub.undeclare()
        session.close()
    print(json.dumps({"sent": sent, "total": sum(sent.values()), "matched": matched,
                      "matched_after_s": round(matched_after_s, 3)}), flush=True)
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "garbage":
        sys.exit(_garbage_main(sys.argv[2:]))
    print("usage: proc_helpers.py garbage --connect EP --key KEY [--rate-hz R] [--duration-s D]", file=sys.stderr)
    sys.exit(2)
