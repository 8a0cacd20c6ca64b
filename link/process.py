"""A side as an OS process: configure -> activate -> run at 10 kHz -> safe state -> flush -> exit.

``python -m master`` and ``python -m slave`` (console scripts ``teleop-master`` / ``teleop-slave``) call
:func:`main` with their role and a factory that builds their side from the scenario. The process:

1. reads the scenario (TOML file, then ``--set`` overrides; one clear error and exit 2 on a bad input);
2. tries real-time setup (SCHED_FIFO, /dev/cpu_dma_latency, mlockall) *before* opening Zenoh so Zenoh's
   threads inherit it, warning (never failing) where it is not permitted;
3. opens one Zenoh session on explicit endpoints (multicast scouting and gossip off; listening on a non-loopback
   address warns while the link is not secured), publishes its own state and subscribes to the peer's;
4. runs the :class:`link.node.Node` loop on an absolute-deadline clock (phase: master 0, slave half a period),
   integrating missed ticks after an overrun, recording telemetry into a preallocated buffer that a background
   thread hands to Rerun (``send_columns``) four times a second;
5. on SIGINT/SIGTERM or at the end of ``--duration-s``: enters its safe state for a moment, flushes the
   telemetry, writes ``summary.json`` and ``records.npz`` into ``--out``, closes the session, exits 0.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from common.config import ConfigError, apply_overrides, dump_toml, load_toml, merge, to_dict
from common.params import Params
from common.provenance import git_commit, versions
from link.node import Node

#: Telemetry channels, one Rerun entity each under /<side>/ (the blueprint groups position, force, timing/link).
CHANNELS = ("position/true", "position/measured", "position/peer", "force/peer", "force/true", "force/estimated",
            "control/u", "control/mode", "link/safe", "link/age_ms", "timing/lateness_us")
FLUSH_S = 0.25
LOOP_PRIORITY = 80


def build_parser(role: str) -> argparse.ArgumentParser:
    other = "slave" if role == "master" else "master"
    p = argparse.ArgumentParser(
        prog=f"teleop-{role}",
        description=f"The {role} side of the bilateral teleoperator as a 10 kHz process over Eclipse Zenoh. "
                    f"It runs its own plant simulation and its side of the scenario's architecture, exchanging "
                    f"state with the {other} process.",
        epilog="Separate hosts: run the slave with --listen tcp/0.0.0.0:7447 (or its address) and the master "
               "with --connect tcp/SLAVE_HOST:7447. A Zenoh router works too: connect both to it.")
    p.add_argument("--scenario", metavar="FILE.toml", help="scenario file (a BilateralScenario; default: built-in)")
    p.add_argument("--set", dest="overrides", metavar="KEY=VALUE", action="append", default=[],
                   help="override one scenario key (repeatable); keys as in 'teleop sweep --keys'")
    p.add_argument("--listen", metavar="ENDPOINT", action="append", default=[],
                   help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable). Default: the slave "
                        "listens on tcp/127.0.0.1:7447; the master listens on nothing")
    p.add_argument("--connect", metavar="ENDPOINT", action="append", default=[],
                   help="Zenoh endpoint to connect to, e.g. tcp/HOST:7447 (repeatable). Default: the master "
                        "connects to tcp/127.0.0.1:7447")
    p.add_argument("--zenoh-config", metavar="FILE", default="", help="a Zenoh JSON5 config file, loaded first")
    p.add_argument("--session", default="default", help="session name in the key expressions (default: default)")
    p.add_argument("--duration-s", type=float, default=None, help="run time in s (default: the scenario's)")
    p.add_argument("--out", metavar="DIR", default=None, help=f"run folder (default: runs/{role}-TIMESTAMP)")
    p.add_argument("--rerun", default="save", metavar="MODE",
                   help="spawn | connect[=URL] | save[=FILE] | off (default: save into the run folder)")
    p.add_argument("--recording-id", default=None, help="Rerun recording id shared by both sides")
    p.add_argument("--start-at", type=float, default=None, metavar="MONOTONIC_S",
                   help="CLOCK_MONOTONIC time at which tick 0 starts (both sides on one host share it)")
    p.add_argument("--no-realtime", action="store_true", help="skip SCHED_FIFO / dma-latency setup")
    p.add_argument("--watchdog-ms", type=float, default=None, help="peer silence before the safe state "
                                                                    "(default 50 ms)")
    p.add_argument("--exchange-every", type=int, default=None, help="publish every N ticks (default 1)")
    p.add_argument("--placement", choices=("inline", "relay"), default=None,
                   help="inline: this node applies the scenario's link impairment to what it receives "
                        "(default); relay: a teleop-link process does")
    return p


def _rerun_mode(spec: str, out: Path, role: str) -> tuple[str, str, str]:
    mode, _, arg = spec.partition("=")
    if mode not in ("spawn", "connect", "save", "off"):
        raise ConfigError(f"--rerun: expected spawn, connect[=URL], save[=FILE] or off, got {spec!r}")
    if mode == "save":
        return mode, "", arg or str(out / f"{role}.rrd")
    return mode, arg, ""


def load_scenario(cls: type, path: str | None, overrides) -> Params:
    sc = cls()
    if path:
        sc = merge(sc, load_toml(path))
    return apply_overrides(sc, overrides)


class _Telemetry:
    """Per-tick telemetry: a local recorder (kept for records.npz) and, unless Rerun is off, a child process
    that sends the same rows to Rerun (sending from the loop's own process raised deadline misses 10-20x)."""

    def __init__(self, recorder, child):
        self.recorder = recorder
        self.child = child
        self.batches: list[dict] = []

    def record(self, tick, values):
        self.recorder.record(tick, values)
        if self.child is not None:
            self.child.record(tick, values)

    def flush(self):
        b = self.recorder.flush()
        if len(b["tick"]):
            self.batches.append(b)

    def close(self) -> dict:
        self.flush()
        out = {}
        if self.child is not None:
            try:
                self.child.close()
                out = self.child.stats()
            except Exception as e:  # telemetry never fails the run
                out = {"error": str(e)}
        return out

    def records(self) -> dict:
        if not self.batches:
            return {}
        return {k: np.concatenate([b[k] for b in self.batches]) for k in self.batches[0]}


def main(role: str, build_side: Callable, scenario_cls: type, argv=None) -> int:
    args = build_parser(role).parse_args(argv)
    try:
        return _run(role, build_side, scenario_cls, args)
    except ConfigError as e:
        print(f"teleop-{role}: error: {e}", file=sys.stderr)
        return 2


def _run(role, build_side, scenario_cls, args) -> int:
    from common.runtime.clock import RealtimeClock, gc_freeze_after_setup, realtime_setup
    from common.runtime.recorder import Recorder, TelemetryProcess
    from link.transport import ZenohEndpointConfig, ZenohTransport, build_zenoh_config, keys

    sc = load_scenario(scenario_cls, args.scenario, args.overrides)
    duration = args.duration_s if args.duration_s is not None else sc.duration_s
    if not (duration > 0 and math.isfinite(duration)):
        raise ConfigError(f"--duration-s: must be a positive number of seconds, got {duration!r}")
    np_over = {}
    if args.watchdog_ms is not None:
        np_over["watchdog_ms"] = args.watchdog_ms
    if args.exchange_every is not None:
        np_over["exchange_every"] = args.exchange_every
    if args.placement is not None:
        np_over["placement"] = args.placement
    node_params = dataclasses.replace(sc.node, **np_over)
    out = Path(args.out or f"runs/{role}-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    mode, url, path = _rerun_mode(args.rerun, out, role)
    listen = tuple(args.listen) or (("tcp/127.0.0.1:7447",) if role == "slave" else ())
    connect = tuple(args.connect) or (("tcp/127.0.0.1:7447",) if role == "master" else ())
    zcfg = ZenohEndpointConfig(listen=listen, connect=connect, config_file=args.zenoh_config)
    _, warnings = build_zenoh_config(zcfg)
    for w in warnings:
        print(f"teleop-{role}: warning: {w}", file=sys.stderr)
    side = build_side(sc)
    dt = sc.dt_s
    rec_id = args.recording_id or f"teleop-{args.session}"
    child = None
    if mode != "off":
        # the telemetry child must start before the real-time setup (it would inherit SCHED_FIFO)
        child = TelemetryProcess(CHANNELS, capacity_ticks=int(8 * FLUSH_S / dt), dt_s=dt, interval_s=FLUSH_S,
                                 blueprint=(role == "master"), recording_id=rec_id, app_id="teleop", side=role,
                                 mode=mode, url=url, path=path)
        for w in child.warnings:
            print(f"teleop-{role}: warning: {w}", file=sys.stderr)
    telemetry = _Telemetry(Recorder(CHANNELS, capacity_ticks=int(2 * FLUSH_S / dt)), child)
    # real time next, before Zenoh opens, so Zenoh's threads inherit the policy
    # Zenoh opens first, so its runtime threads stay SCHED_OTHER; then the loop thread alone goes SCHED_FIFO.
    # Measured on 2 vCPUs with both sides on one host: with Zenoh's threads FIFO too (inherited) the misses
    # were 3x lower, but the two processes then exceeded the kernel's real-time budget (sched_rt_runtime_us,
    # 95 %) and throttling stopped both for up to 50 ms, during which the plants ran on with held inputs.
    k_master, k_slave = keys(args.session)
    pub, sub = (k_master, k_slave) if role == "master" else (k_slave, k_master)
    if node_params.placement == "relay":
        pub = pub.replace("/state", "/raw")      # the relay forwards raw -> state with the impairment
    transport = ZenohTransport(zcfg, pub, sub)
    if not args.no_realtime:
        for w in realtime_setup(priority=LOOP_PRIORITY):
            print(f"teleop-{role}: warning: {w}", file=sys.stderr)
    link_in = sc.to_master if role == "master" else sc.to_slave
    node = Node(role, side, node_params, transport, dt, link_in=link_in,
                seed=(2 * sc.seed + (1 if role == "master" else 0)))
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    phase = 0.0 if role == "master" else 0.5 * dt
    clock = RealtimeClock(dt, phase_s=phase)
    period_ns = int(round(dt * 1e9))
    phase_ns = int(round(phase * 1e9))
    if args.start_at is not None:
        # wait until the shared start instant: both sides on one host count ticks from the same grid point,
        # so their records line up tick by tick (the slave's deadlines sit half a period later)
        while time.monotonic() < args.start_at - 0.002 and not stop.is_set():
            time.sleep(min(0.01, max(0.0, args.start_at - time.monotonic())))
        start_ns = -(-int(args.start_at * 1e9) // period_ns) * period_ns
    else:
        start_ns = None
    gc_freeze_after_setup()
    n_ticks = int(round(duration / dt))
    flush_every = max(1, int(FLUSH_S / dt))
    state = {"late_us": 0.0}

    def record(nd, kk, out_sample, peer):
        s = nd.side
        age = (kk - nd.last_arrival_tick) if nd.last_arrival_tick is not None else -1
        telemetry.record(kk, (s.state.x, s.x_meas, nd.used[0], nd.used[1], s.true_force(kk * dt), s.f_hat, s.u,
                              float(getattr(out_sample, "mode", 0)), 1.0 if nd.safe else 0.0, age * dt * 1e3,
                              state["late_us"]))

    node.recorder = record
    t_start = time.monotonic()
    clock.wait()
    if start_ns is None:
        start_ns = clock.deadline_ns - phase_ns
    k = max(0, (clock.deadline_ns - phase_ns - start_ns) // period_ns)
    last_flush = k
    try:
        while k < n_ticks and not stop.is_set():
            state["late_us"] = (time.monotonic_ns() - clock.deadline_ns) * 1e-3
            node.step(k)
            if k - last_flush >= flush_every:
                telemetry.flush()
                last_flush = k
            clock.wait()
            k_next = (clock.deadline_ns - phase_ns - start_ns) // period_ns
            for j in range(k + 1, min(k_next, n_ticks)):   # overrun: the plant moves on with the held input
                node.hold_step(j)
            k = k_next
        # safe state for a moment before leaving (the slave holds, the master fades)
        node.force_safe = True
        for _ in range(int(0.02 / dt)):
            node.step(k)
            k += 1
            clock.wait()
    finally:
        tstats = telemetry.close()
        cstats = clock.stats()
        summary = node.summary()
        summary.update({
            "side": role, "zenoh_id": transport.zenoh_id, "architecture": getattr(sc, "arch", None),
            "duration_s": time.monotonic() - t_start, "ticks_run": k, "ticks_planned": n_ticks,
            "deadline_miss_ratio": cstats.get("miss_fraction"), "clock": cstats,
            "transport": transport.counters() if hasattr(transport, "counters") else None,
            "rerun": {"mode": mode, "file": path, "telemetry": tstats},
            "recorder_dropped": telemetry.recorder.dropped,
            "commit": git_commit(), "versions": versions(),
        })
        recs = telemetry.records()
        if recs:
            np.savez(out / "records.npz", **recs)
            summary["metrics"] = side_metrics(role, recs, sc)
        transport.close()
        (out / "scenario.toml").write_text(dump_toml(to_dict(sc)))
        (out / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2, allow_nan=False))
        print(f"teleop-{role}: {summary['ticks_run']} ticks, deadline misses "
              f"{100 * (summary['deadline_miss_ratio'] or 0):.1f} %, received {summary['messages_received']} "
              f"messages; summary: {out / 'summary.json'}", flush=True)
        if mode == "save" and path:
            print(f"teleop-{role}: Rerun recording {path} (open it with: rerun {path})", flush=True)
    return 0


def side_metrics(role: str, r: dict, sc) -> dict:
    """What one side can compute alone: tracking of the peer's (received) signals and its own forces."""
    x, peer_x, f, peer_f = r["position/true"], r["position/peer"], r["force/true"], r["force/peer"]
    if role == "slave":
        ep = x - sc.alpha * peer_x
        out = {"rms_position_error_vs_received": float(np.sqrt(np.mean(ep ** 2))),
               "peak_slave_force": float(np.max(np.abs(f))), "force_limit": getattr(sc.slave, "force_limit", None)}
    else:
        ef = f + sc.beta * peer_f
        out = {"rms_force_error_vs_received": float(np.sqrt(np.mean(ef ** 2))),
               "peak_felt_force": float(np.max(np.abs(f)))}
    out["safe_fraction"] = float(np.mean(r["link/safe"]))
    return out


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, np.integer):
        return int(v)
    return v
