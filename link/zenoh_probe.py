"""Zenoh round-trip and CPU-cost probe between two OS processes on loopback.

``python -m link.zenoh_probe --count 10000 --rate-hz 1000`` starts an echo peer in a subprocess, connects to it
over ``tcp/127.0.0.1:<free port>`` (scouting off, explicit endpoints, the same publisher settings as
:class:`link.transport.ZenohTransport`), and runs three phases:

1. **idle**: the paced send loop without ``put``, for the loop's own CPU cost (subtracted below);
2. **one-way**: ``count`` frames to the echo peer, which only counts them: the probe's CPU per frame is the
   cost of a publish, the echo's CPU per frame the cost of a receive (``time.process_time``, which includes
   Zenoh's own threads in each process);
3. **round trip**: ``count`` frames, each echoed back with the echo's receive time appended. Both processes
   read ``time.monotonic_ns`` (CLOCK_MONOTONIC, shared by all processes of a host), so the forward and return
   one-way times are measured, not halved.

Times are taken in the subscriber callbacks (on the Zenoh thread), so they measure Zenoh plus the Python
binding, not the polling period of a node loop (a 10 kHz loop adds up to 0.1 ms per hop).
``--json`` prints the result as one JSON object (used by ``make bench``). A run takes about
``3 * count / rate_hz`` seconds plus one for start-up.

Figures from a 2-vCPU machine shared with other jobs are in :mod:`link.transport`'s docstring; they move by a
factor of two to three with the machine's load, so compare runs made side by side.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from typing import Sequence

import numpy as np

from link.transport import ZenohEndpointConfig, build_zenoh_config

PING_KEY = "teleop/probe/ping"
PONG_KEY = "teleop/probe/pong"
_HDR = struct.Struct("<qq")     # seq, t_send_ns
_ECHO = struct.Struct("<q")     # t_echo_recv_ns, appended by the echo


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago on ``host`` (bind to port 0 and release)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _publisher(session, key):
    import zenoh
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                     priority=zenoh.Priority.REAL_TIME, express=True)


def _callback(fn):
    import zenoh
    try:
        return zenoh.handlers.Callback(fn, indirect=False)
    except TypeError:
        return fn


# ---------------------------------------------------------------------------------------------------- echo
def run_echo(connect: str) -> int:
    """Echo side: commands on stdin (``count`` / ``echo`` / ``report`` / ``quit``), one JSON line per report."""
    import zenoh
    zc, _ = build_zenoh_config(ZenohEndpointConfig(connect=(connect,)))
    session = zenoh.open(zc)
    pub = _publisher(session, PONG_KEY)
    state = {"echo": False, "n": 0}
    tail = _ECHO.pack

    def on_ping(sample) -> None:
        t = time.monotonic_ns()
        b = sample.payload.to_bytes()
        state["n"] += 1
        if state["echo"]:
            pub.put(b + tail(t))

    sub = session.declare_subscriber(PING_KEY, _callback(on_ping))
    print(json.dumps({"ready": True}), flush=True)
    cpu0 = time.process_time()
    for line in sys.stdin:
        cmd = line.strip()
        if cmd in ("count", "echo"):
            state["echo"] = cmd == "echo"
            state["n"] = 0
            cpu0 = time.process_time()
        elif cmd == "report":
            print(json.dumps({"n": state["n"], "cpu_s": time.process_time() - cpu0}), flush=True)
        elif cmd == "quit":
            break
    sub.undeclare()
    pub.undeclare()
    session.close()
    return 0


# ---------------------------------------------------------------------------------------------------- probe
def _paced(count: int, rate_hz: float, fn) -> None:
    """Call ``fn(i)`` ``count`` times at ``rate_hz`` on an absolute schedule (sleep between calls)."""
    period = 1.0 / rate_hz
    nxt = time.monotonic()
    for i in range(count):
        fn(i)
        nxt += period
        rest = nxt - time.monotonic()
        if rest > 0:
            time.sleep(rest)


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else float("nan")


def run_probe(count: int = 10000, rate_hz: float = 1000.0, size: int = 70, timeout_s: float = 30.0) -> dict:
    """Run the three phases against an echo subprocess; return the figures (microseconds) as a dict."""
    import zenoh
    size = max(size, _HDR.size)
    port = free_tcp_port()
    listen = f"tcp/127.0.0.1:{port}"
    zc, _ = build_zenoh_config(ZenohEndpointConfig(listen=(listen,)))
    session = zenoh.open(zc)
    child = None
    try:
        pub = _publisher(session, PING_KEY)
        lock = threading.Lock()
        pongs: list[tuple[bytes, int]] = []

        def on_pong(sample) -> None:
            t = time.monotonic_ns()
            b = sample.payload.to_bytes()
            with lock:
                pongs.append((b, t))

        sub = session.declare_subscriber(PONG_KEY, _callback(on_pong))
        env = dict(os.environ)
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
        child = subprocess.Popen([sys.executable, "-m", "link.zenoh_probe", "--echo", "--connect", listen],
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=root)

        def cmd(c: str, reply: bool = False) -> dict | None:
            child.stdin.write(c + "\n")
            child.stdin.flush()
            if reply:
                line = child.stdout.readline()
                if not line:
                    raise RuntimeError("echo process exited")
                return json.loads(line)
            return None

        if not json.loads(child.stdout.readline() or "{}").get("ready"):
            raise RuntimeError("echo process did not start")
        deadline = time.monotonic() + timeout_s
        while not (pub.matching_status.matching and sub is not None):
            if time.monotonic() > deadline:
                raise RuntimeError("echo peer never subscribed")
            time.sleep(0.01)
        time.sleep(0.2)
        pad = bytes(size - _HDR.size)
        hdr = _HDR.pack
        put = pub.put

        # 1. idle pacing loop
        c0 = time.process_time()
        _paced(count, rate_hz, lambda i: hdr(i, time.monotonic_ns()) + pad)
        idle_cpu = time.process_time() - c0

        # 2. one-way: publish cost here, receive cost in the echo
        cmd("count")
        time.sleep(0.05)
        c0 = time.process_time()
        _paced(count, rate_hz, lambda i: put(hdr(i, time.monotonic_ns()) + pad))
        send_cpu = time.process_time() - c0
        time.sleep(0.2)
        r = cmd("report", reply=True)
        oneway_n, echo_cpu = r["n"], r["cpu_s"]

        # 3. round trip
        cmd("echo")
        time.sleep(0.05)
        with lock:
            pongs.clear()
        put_ns = np.zeros(count)
        clock = time.perf_counter_ns

        def timed_put(i: int) -> None:
            frame = hdr(i, time.monotonic_ns()) + pad
            t0 = clock()
            put(frame)
            put_ns[i] = clock() - t0

        _paced(count, rate_hz, timed_put)
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            with lock:
                if len(pongs) >= count:
                    break
            time.sleep(0.01)
        with lock:
            got = list(pongs)
        cmd("quit")
        child.wait(timeout=10)
        sub.undeclare()
        pub.undeclare()
    finally:
        if child is not None and child.poll() is None:
            child.kill()
            child.wait()
        session.close()

    rtt, fwd, back, seqs = [], [], [], []
    for b, t_back in got:
        seq, t0 = _HDR.unpack_from(b, 0)
        (t_echo,) = _ECHO.unpack_from(b, len(b) - _ECHO.size)
        seqs.append(seq)
        rtt.append(t_back - t0)
        fwd.append(t_echo - t0)
        back.append(t_back - t_echo)
    us = lambda v: np.asarray(v, dtype=float) / 1e3  # noqa: E731
    rtt_us, fwd_us, back_us = us(rtt), us(fwd), us(back)
    in_order = bool(np.all(np.diff(seqs) > 0)) if seqs else False
    return {
        "count": count, "rate_hz": rate_hz, "payload_bytes": size, "endpoint": "tcp/127.0.0.1 (loopback)",
        "rtt_received": len(got), "rtt_in_order": in_order,
        "rtt_p50_us": _pct(rtt_us, 50), "rtt_p99_us": _pct(rtt_us, 99), "rtt_max_us": _pct(rtt_us, 100),
        "oneway_fwd_p50_us": _pct(fwd_us, 50), "oneway_fwd_p99_us": _pct(fwd_us, 99),
        "oneway_back_p50_us": _pct(back_us, 50), "oneway_back_p99_us": _pct(back_us, 99),
        "oneway_received": oneway_n,
        "put_p50_us": _pct(put_ns / 1e3, 50), "put_p99_us": _pct(put_ns / 1e3, 99),
        "put_max_us": _pct(put_ns / 1e3, 100),
        "cpu_per_publish_us": (send_cpu - idle_cpu) / count * 1e6,
        "cpu_per_receive_us": echo_cpu / max(oneway_n, 1) * 1e6,
        "cpu_idle_loop_per_tick_us": idle_cpu / count * 1e6,
    }


def _report(r: dict) -> str:
    return "\n".join([
        f"zenoh probe: {r['count']} frames of {r['payload_bytes']} B at {r['rate_hz']:g} Hz over {r['endpoint']}",
        f"  round trip  p50 {r['rtt_p50_us']:8.1f} us   p99 {r['rtt_p99_us']:8.1f} us   max {r['rtt_max_us']:8.1f} us"
        f"   ({r['rtt_received']}/{r['count']} back, in order: {r['rtt_in_order']})",
        f"  one way ->  p50 {r['oneway_fwd_p50_us']:8.1f} us   p99 {r['oneway_fwd_p99_us']:8.1f} us",
        f"  one way <-  p50 {r['oneway_back_p50_us']:8.1f} us   p99 {r['oneway_back_p99_us']:8.1f} us",
        f"  put() call  p50 {r['put_p50_us']:8.1f} us   p99 {r['put_p99_us']:8.1f} us   max {r['put_max_us']:8.1f} us",
        f"  CPU per publish {r['cpu_per_publish_us']:6.1f} us, per received frame {r['cpu_per_receive_us']:6.1f} us"
        f"  (idle pacing loop {r['cpu_idle_loop_per_tick_us']:.1f} us/tick, subtracted from publish)",
    ])


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m link.zenoh_probe", description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=10000, help="frames per phase (default 10000)")
    ap.add_argument("--rate-hz", type=float, default=1000.0, help="send rate (default 1000 Hz)")
    ap.add_argument("--size", type=int, default=70, help="payload bytes (default 70, about one MasterMsg frame)")
    ap.add_argument("--json", action="store_true", help="print the result as one JSON object")
    ap.add_argument("--echo", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--connect", default="", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.echo:
        return run_echo(a.connect)
    if a.count < 10 or not 0 < a.rate_hz <= 100000:
        ap.error("--count must be >= 10 and --rate-hz in (0, 100000]")
    r = run_probe(a.count, a.rate_hz, a.size)
    print(json.dumps(r) if a.json else _report(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
