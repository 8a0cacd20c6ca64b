"""A side as an OS process: configure -> activate -> run at 10 kHz -> safe state -> flush -> exit.

``python -m master`` and ``python -m slave`` (console scripts ``teleop-master`` / ``teleop-slave``) call
:func:`main` with their role and a factory that builds their side from the scenario. The process:

1. reads the scenario (TOML file, then ``--set`` overrides; one clear error and exit 2 on a bad input);
2. tries real-time setup (SCHED_FIFO, /dev/cpu_dma_latency, mlockall) *before* opening Zenoh so Zenoh's
   threads inherit it, warning (never failing) where it is not permitted;
3. opens one Zenoh session on explicit endpoints (multicast scouting and gossip off; listening on a non-loopback
   address warns while the link is not secured), publishes its own state and subscribes to the peer's; with
   ``--secure DIR`` (:mod:`link.secure`) over mutual TLS with access control, every frame HMAC-signed;
4. runs the :class:`link.node.Node` loop on an absolute-deadline clock (phase: master 0, slave half a period),
   integrating missed ticks after an overrun, recording one row per tick (held ticks too, ``timing/held`` = 1)
   into a shared-memory ring read by two child processes: a tick-log writer that drains every row four times a
   second into ``--out/<role>.ticklog`` (``common.runtime.ticklog``: checksummed chunks, readable after a
   SIGKILL up to the last chunk; never dropped: it is the record of truth) and, unless ``--rerun off``, a
   Rerun sender (``send_columns``) that never holds the ring and is decimated under load, counted;
5. on SIGINT/SIGTERM or at the end of ``--duration-s``: enters its safe state for a moment, lets the child
   flush, writes ``summary.json`` (``ticks_run`` = ``ticks_logged`` = rows in the log, ticks ``first_tick`` ..
   ``end_tick - 1``) and ``records.npz`` (the log's columns) into ``--out``, closes the session, exits 0.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from common.cliparse import ArgumentParser
from common.config import ConfigError, apply_overrides, dump_toml, load_toml, merge, to_dict
from common.params import Params
from common.provenance import git_commit, versions
from link.node import Node

#: Telemetry channels, one Rerun entity each under /<side>/ (the blueprint: common.runtime.recorder.RerunSink._blueprint).
CHANNELS = ("position/true", "position/measured", "position/peer", "force/peer", "force/true", "force/estimated",
            "control/u", "control/mode", "link/safe", "link/age_ms", "timing/lateness_us", "timing/held")
FLUSH_S = 0.25
#: The shared-memory ring between the loop and the telemetry children holds this much (s): the tick-log writer
#: may fall this far behind, or be dead this long (its replacement resumes from the ring), before a row is
#: dropped; the Rerun sender never holds it. 30 s = 300,000 rows, ~31 MB (reserved at start; fits Docker's
#: 64 MB /dev/shm).
LOG_RING_S = 30.0
LOOP_PRIORITY = 80
#: A side whose first tick comes later than this after the agreed tick 0 reports a late start (issue 9's goal:
#: both sides within 100 ms of tick 0).
LATE_START_MS = 100.0


def build_parser(role: str) -> argparse.ArgumentParser:
    other = "slave" if role == "master" else "master"
    p = ArgumentParser(
        prog=f"teleop-{role}",
        description=f"The {role} side of the bilateral teleoperator as a 10 kHz process over Eclipse Zenoh. "
                    f"It runs its own plant simulation and its side of the scenario's architecture, exchanging "
                    f"state with the {other} process.",
        epilog="Separate hosts: run the slave with --listen tcp/0.0.0.0:7447 (or its address) and the master "
               "with --connect tcp/SLAVE_HOST:7447; start them in either order: they agree on tick 0 over the "
               "link (--wait-peer-s). Through the relay (--placement relay on both sides): the relay connects "
               "to the slave (teleop-link --connect tcp/SLAVE_HOST:7447 --listen tcp/0.0.0.0:7448) and the "
               "master connects to the relay (--connect tcp/RELAY_HOST:7448), never to the slave: Zenoh peers "
               "do not route, so only master -> relay -> slave carries the traffic. Exit status: 0 ok; 2 bad "
               "input or endpoint (one line); 3 no peer answered the handshake; 4 the run never heard its "
               "peer or lost tick-log records.")
    p.add_argument("--scenario", metavar="FILE.toml", help="scenario file (a BilateralScenario; default: built-in)")
    p.add_argument("--set", dest="overrides", metavar="KEY=VALUE", action="append", default=[],
                   help="override one scenario key (repeatable); keys as in 'teleop sweep --keys'")
    p.add_argument("--listen", metavar="ENDPOINT", action="append", default=[],
                   help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable). Default (no --listen, "
                        "--connect or --zenoh-config given): the slave listens on tcp/127.0.0.1:7447; the master "
                        "listens on nothing")
    p.add_argument("--connect", metavar="ENDPOINT", action="append", default=[],
                   help="Zenoh endpoint to connect to, e.g. tcp/HOST:7447 (repeatable). Default (no --listen, "
                        "--connect or --zenoh-config given): the master connects to tcp/127.0.0.1:7447")
    p.add_argument("--zenoh-config", metavar="FILE", default="", help="a Zenoh JSON5 config file, loaded first")
    p.add_argument("--secure", metavar="DIR", default=None,
                   help="secure profile from 'teleop pki init DIR': mutual TLS with the role's certificate, "
                        "access control by certificate name, HMAC-signed messages; endpoints must be tls/ "
                        "(default endpoint then tls/127.0.0.1:7447). See docs/security.md")
    p.add_argument("--session", default="default", help="session name in the key expressions (default: default)")
    p.add_argument("--duration-s", type=float, default=None, help="run time in s (default: the scenario's)")
    p.add_argument("--device", metavar="SPEC", default=None,
                   help="drive this side's device through the device boundary (common/device.py, "
                        "docs/device.md): 'simulated' (the side's own plant behind it), MODULE:CALLABLE or "
                        "FILE.py:CALLABLE (CALLABLE(side) returns the device: a real one's driver). "
                        "Default: the plant simulated inside the side's step")
    p.add_argument("--out", metavar="DIR", default=None, help=f"run folder (default: runs/{role}-TIMESTAMP)")
    p.add_argument("--rerun", default="save", metavar="MODE",
                   help="spawn | connect[=URL] | save[=FILE] | off (default: save into the run folder)")
    p.add_argument("--recording-id", default=None, help="Rerun recording id shared by both sides")
    p.add_argument("--start-at", type=float, default=None, metavar="MONOTONIC_S",
                   help="CLOCK_MONOTONIC time at which tick 0 starts (both sides on one host share it); "
                        "default: agree on tick 0 with the peer over the link (a handshake, link/handshake.py)")
    p.add_argument("--wait-peer-s", type=float, default=60.0, metavar="S",
                   help="how long to wait for the peer's handshake before giving up with an error (default 60)")
    p.add_argument("--no-realtime", action="store_true", help="skip SCHED_FIFO / dma-latency setup")
    p.add_argument("--watchdog-ms", type=float, default=None, help="peer silence before the safe state "
                                                                    "(default 50 ms)")
    p.add_argument("--exchange-every", type=int, default=None, help="publish every N ticks (default 1)")
    p.add_argument("--placement", choices=("inline", "relay"), default=None,
                   help="inline: this node applies the scenario's link impairment to what it receives "
                        "(default); relay: a teleop-link process does")
    if role == "master":
        p.add_argument("--operator-http", metavar="HOST:PORT", default=None,
                       help="a person at the controls: serve a page (http://HOST:PORT/) whose slider moves the "
                            "operator's hand, with the felt and the slave's contact force drawn live "
                            "(teleop/operator.py). The hand's scripted intent is replaced by a constant one "
                            "the page moves, starting where the script starts. Serve on 127.0.0.1 and reach it "
                            "from elsewhere with ssh -L PORT:127.0.0.1:PORT. Default: off")
        p.add_argument("--operator-speed-rad-s", type=float, default=None, metavar="RAD_S",
                       help="with --operator-http: the fastest the hand follows the slider (default 1)")
    return p


def _operator_setup(sc, args):
    """``--operator-http``: the scenario with a constant hand intent at the script's start, and the (not yet
    started) :class:`teleop.operator.OperatorServer` bound to its port; (sc, None) without the flag."""
    spec = getattr(args, "operator_http", None)
    speed = getattr(args, "operator_speed_rad_s", None)
    if spec is None:
        if speed is not None:
            raise ConfigError("--operator-speed-rad-s: needs --operator-http")
        return sc, None
    from common.environment import constant, evaluate
    from teleop.operator import DEFAULT_SPEED_RAD_S, LiveOperator, OperatorServer, parse_host_port
    host, port = parse_host_port(spec)
    hand = sc.master.hand
    x0 = float(evaluate(hand.intent, 0.0)[0])
    sc = dataclasses.replace(sc, master=dataclasses.replace(sc.master, hand=dataclasses.replace(
        hand, intent=constant(x0), release_s=None)))
    lo, hi, _ = sc.slave.reference_limits()
    alpha = sc.alpha or 1.0
    lo, hi = sorted((lo / alpha, hi / alpha))
    if not (math.isfinite(lo) and math.isfinite(hi)):      # no slave workspace: a range around the start
        lo, hi = x0 - 1.0, x0 + 2.0
    wall = float(evaluate(sc.slave.wall.position, 0.0)[0]) / alpha if sc.slave.wall.enabled else None
    limit = sc.slave.force_limit if sc.arch == "b" else None

    class _Deferred:      # the side exists later: the operator binds to it in _operator_bind
        hand_anchor = x0

        def set_hand_anchor(self, x):
            pass
    op = LiveOperator(_Deferred(), lo, hi, DEFAULT_SPEED_RAD_S if speed is None else speed, force_limit=limit,
                      wall=wall)
    # the page's threads above the loop unless the side runs without real-time scheduling (teleop/operator.py)
    from teleop.operator import PRIORITY
    return sc, OperatorServer(op, host, port, priority=None if args.no_realtime else PRIORITY)


def _operator_bind(srv, side, dt) -> None:
    op = srv.operator
    op.side = side
    side.set_hand_anchor(op.anchor)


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
    """Per-tick telemetry: the loop writes each row into a shared-memory ring; a child process appends the rows
    to the tick log (``<out>/<role>.ticklog``, every ``FLUSH_S``) and, unless Rerun is off, sends them to Rerun
    (sending or writing from the loop's own process raised deadline misses 10-20x). ``records.npz`` is made from
    the log at the end, so the loop process holds no growing buffer (flat memory over a long run)."""

    def __init__(self, child, log_path: Path):
        self.child = child
        self.log_path = log_path
        self.record = child.record

    def close(self) -> dict:
        try:
            final = self.child.close()
            return dict(final, warnings=list(self.child.warnings))
        except Exception as e:  # telemetry never fails the run
            return {"error": str(e)}

    def records(self) -> tuple[dict, dict]:
        """The log's columns and its description (rows, ticks, gaps, torn tail), or ({}, {"error": ...})."""
        from common.runtime.ticklog import TickLogError, describe, open_log

        try:
            log = open_log(self.log_path)
        except TickLogError as e:
            return {}, {"error": str(e)}
        return (log.columns() if log.n_rows else {}), describe(log)


def main(role: str, build_side: Callable, scenario_cls: type, argv=None) -> int:
    args = build_parser(role).parse_args(argv)
    try:
        return _run(role, build_side, scenario_cls, args)
    except ConfigError as e:
        print(f"teleop-{role}: error: {e}", file=sys.stderr)
        return 2


def _warm_process_paths(side) -> None:
    """Call once, before the start, what this loop calls beside the node's step (whose kernels the node warms):
    the recorder's true force (its kernels loaded at the first call took 5.4 ms on the slave's first tick, which
    with the late start above put the slave in its overload safe state in every demo) and a restarted master's
    placement (2 ms: the hand's intent evaluated, the encoder read), so that no kernel is loaded inside the loop."""
    side.true_force(0.0)
    owner = side
    if hasattr(side, "device"):      # a common.device.DeviceSide: copy the side object that places, never the
        owner = getattr(side.device, "world", None) or side.side      # driver (it may hold ports and handles)
    if hasattr(owner, "place_at"):   # on a copy: the side itself must start as built
        import copy
        copy.deepcopy(owner).place_at(1)


def _run(role, build_side, scenario_cls, args) -> int:
    from common.runtime.clock import CpuPlan, RealtimeClock, cpu_plan, gc_freeze_after_setup, realtime_setup
    from common.runtime.recorder import TelemetryProcess, rrd_segments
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
    mode, url, path = _rerun_mode(args.rerun, out, role)
    default_ep = "tls/127.0.0.1:7447" if args.secure else "tcp/127.0.0.1:7447"
    # the default endpoints apply only when no endpoint is given at all: not with a --zenoh-config file (its own
    # lists are used), nor with --listen or --connect (a master told to listen for a relay connects nowhere else)
    use_default = not (args.zenoh_config or args.listen or args.connect)
    listen = tuple(args.listen) or ((default_ep,) if role == "slave" and use_default else ())
    connect = tuple(args.connect) or ((default_ep,) if role == "master" and use_default else ())
    zcfg = ZenohEndpointConfig(listen=listen, connect=connect, config_file=args.zenoh_config)
    from link.secure import load as load_secure
    secure_extra, msg_key = load_secure(args.secure, role, args.session, listen, connect)
    _, warnings = build_zenoh_config(zcfg, secure_extra)
    k_master, k_slave = keys(args.session)
    if not (args.wait_peer_s > 0 and math.isfinite(args.wait_peer_s)):
        raise ConfigError(f"--wait-peer-s: must be a positive number of seconds, got {args.wait_peer_s!r}")
    for ep in listen:
        check_listen_endpoint(ep)
    make_device = None
    if args.device is not None:       # a driver that cannot be loaded is an input error too
        from common.device import device_factory

        make_device = device_factory(args.device)
    sc, operator = _operator_setup(sc, args) if role == "master" else (sc, None)   # binds its port
    side = build_side(sc)
    if make_device is not None:
        from common.device import DeviceSide

        try:
            side = DeviceSide(side, make_device(side))
            if operator is not None:
                side.hand_anchor          # the page needs a simulated hand: refused now, before anything is made
        except ConfigError:
            if operator is not None:
                operator.close()
            raise
    # every input is checked: only now is anything created
    out.mkdir(parents=True, exist_ok=True)
    for w in warnings:
        print(f"teleop-{role}: warning: {w}", file=sys.stderr)
    if args.device is not None:
        print(f"teleop-{role}: device: {side.device.name}", file=sys.stderr, flush=True)
    _warm_process_paths(side)
    dt = sc.dt_s
    if operator is not None:
        _operator_bind(operator, side, dt)
    rec_id = args.recording_id or f"teleop-{args.session}"
    # the telemetry child (tick log always, Rerun unless off) must start before the real-time setup (it would
    # inherit SCHED_FIFO)
    log_path = out / f"{role}.ticklog"
    try:
        child = TelemetryProcess(CHANNELS, capacity_ticks=int(LOG_RING_S / dt), dt_s=dt, interval_s=FLUSH_S,
                                 blueprint=(mode != "off"), recording_id=rec_id,
                                 app_id="teleop", side=role, mode=mode, url=url, path=path, log_path=log_path,
                                 log_meta={"side": role, "session": args.session, "pid": os.getpid(),
                                           "start_at": args.start_at})
    except OSError as e:
        raise ConfigError(f"--out: cannot create the tick log {log_path}: {e.strerror or e}") from None
    except MemoryError as e:   # /dev/shm too small for the ring
        raise ConfigError(str(e)) from None
    for w in child.warnings:
        print(f"teleop-{role}: warning: {w}", file=sys.stderr)
    telemetry = _Telemetry(child, log_path)
    # Zenoh opens first, so its runtime threads stay SCHED_OTHER; then the loop thread alone goes SCHED_FIFO.
    # Measured on 2 vCPUs with both sides on one host: with Zenoh's threads FIFO too (inherited) the misses
    # were 3x lower, but the two processes then exceeded the kernel's real-time budget (sched_rt_runtime_us,
    # 95 %) and throttling stopped both for up to 50 ms, during which the plants ran on with held inputs.
    pub, sub = (k_master, k_slave) if role == "master" else (k_slave, k_master)
    if node_params.placement == "relay":
        pub = pub.replace("/state", "/raw")      # the relay forwards raw -> state with the impairment
    # pinning (cpu_plan): this loop on its own CPU, this process's Zenoh threads on the others
    plan = CpuPlan(None, None) if args.no_realtime else cpu_plan(role)
    try:
        transport = ZenohTransport(zcfg, pub, sub, extra_config=secure_extra, thread_cpus=plan.zenoh)
    except Exception as e:   # zenoh.ZError: a port taken meanwhile, an address not on this host, a bad config
        telemetry.close()
        eps = ", ".join([f"listen {x}" for x in listen] + [f"connect {x}" for x in connect]) or "no endpoint"
        raise ConfigError(f"cannot open the Zenoh session ({eps}): {str(e).strip().splitlines()[0][:300]}") \
            from None
    for w in transport.warnings:
        print(f"teleop-{role}: warning: {w}", file=sys.stderr)
    from link.handshake import (Handshake, HandshakeError, HelloChannel, alive_key, declare_alive, hello_keys,
                                relay_presence)
    alive = declare_alive(transport._session, alive_key(args.session, role))
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()
        interrupted.append(signal.Signals(signum).name)

    interrupted: list[str] = []
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    hs = Handshake(role, 0, HelloChannel(transport._session, *hello_keys(args.session, role,
                                                                          node_params.placement)))
    from link.estop import open_side_estop   # its host-local stop socket, and teleop/<session>/estop on this session
    estop = open_side_estop(args.session, role, transport._session, msg_key)
    for w in estop.warnings:
        print(f"teleop-{role}: warning: {w}", file=sys.stderr)
    if operator is not None:      # its threads start before the loop's real-time setup: normal priority
        operator.start()
        print(f"teleop-{role}: operator page: {operator.url} (a slider for the hand, range "
              f"{operator.operator.lo:g}..{operator.operator.hi:g} rad, at most {operator.operator.speed:g} rad/s)",
              flush=True)
        time.sleep(0.05)          # its threads have set their priority (or said why not)
        for w in operator.warnings:
            print(f"teleop-{role}: warning: {w}", file=sys.stderr)
    if not args.no_realtime:
        for w in realtime_setup(priority=LOOP_PRIORITY, cpu=plan.loop):
            print(f"teleop-{role}: warning: {w}", file=sys.stderr)
    link_in = sc.link_params("to_master" if role == "master" else "to_slave")   # the scenario's faults included
    node = Node(role, side, node_params, transport, dt, link_in=link_in,
                seed=(2 * sc.seed + (1 if role == "master" else 0)), key=msg_key, estop=estop)
    hs.epoch = node.epoch
    if operator is not None:
        operator.operator.peer = lambda: (node.used[0], node.used[1], node.safe)
    start_at = args.start_at
    if start_at is None:
        # agree on tick 0 with the peer (link/handshake.py), however late either process came up
        eps = ", ".join([f"listening on {x}" for x in listen] + [f"connected to {x}" for x in connect])
        where = f"on session {args.session!r} ({eps or 'no endpoint'})"
        if node_params.placement == "relay":
            where += ("; relay placement: the teleop-link relay must run, connected to the slave, with the master "
                      "connected to the relay (master -> relay -> slave)")
            where += "; " + relay_presence(transport._session, args.session)
        print(f"teleop-{role}: waiting up to {args.wait_peer_s:g} s for the "
              f"{'slave' if role == 'master' else 'master'} {where}", flush=True)
        try:
            start_at = hs.wait(args.wait_peer_s, where, stop)
        except HandshakeError as e:
            print(f"teleop-{role}: error: {e}", file=sys.stderr, flush=True)
            telemetry.close()
            estop.close()
            transport.close()
            (out / "summary.json").write_text(json.dumps(_jsonable({
                "side": role, "pid": os.getpid(), "error": str(e), "ticks_run": 0, "ticks_logged": 0,
                "messages_received": 0, "handshake": hs.summary(), "faults": [f"handshake: {e}"],
                "commit": git_commit(), "versions": versions()}), indent=2))
            return 3
        print(f"teleop-{role}: peer epoch {hs.peer_epoch} heard, round trip "
              f"{(hs.rtt or 0) * 1e3:.2f} ms; tick 0 in {start_at - time.monotonic():+.3f} s", flush=True)
    # setup is done: freeze what exists now, before waiting for tick 0 (the collection takes 55-60 ms with the
    # compiled core loaded; done after the wait it made every side start 46-63 ms late, 460-630 ticks)
    gc_freeze_after_setup()
    phase = 0.0 if role == "master" else 0.5 * dt
    clock = RealtimeClock(dt, phase_s=phase)
    period_ns = int(round(dt * 1e9))
    phase_ns = int(round(phase * 1e9))
    # wait until the shared start instant: both sides count ticks from the same grid point, so their records
    # line up tick by tick (the slave's deadlines sit half a period later)
    while time.monotonic() < start_at - 0.002 and not stop.is_set():
        hs.step()
        time.sleep(min(0.005, max(0.0, start_at - time.monotonic())))
    start_ns = -(-int(start_at * 1e9) // period_ns) * period_ns
    n_ticks = int(round(duration / dt))
    # every tick gets one record, a held one too (an overrun's missed deadlines, integrated with the held input:
    # timing/held = 1, timing/lateness_us = how long after its deadline it was integrated)
    state = {"late_us": 0.0, "held": 0.0, "mode": 0.0, "held_n": 0}

    def record(nd, kk, out_sample, peer):
        s = nd.side
        age = (kk - nd.last_arrival_tick) if nd.last_arrival_tick is not None else -1
        mode = state["mode"] = float(getattr(out_sample, "mode", 0)) if out_sample is not None else state["mode"]
        telemetry.record(kk, (s.state.x, s.x_meas, nd.used[0], nd.used[1], s.true_force(kk * dt), s.f_hat, s.u,
                              mode, 1.0 if nd.safe else 0.0, age * dt * 1e3, state["late_us"], state["held"]))

    node.recorder = record
    if operator is not None:      # the page's clock: ticks since the shared start (nothing on the loop's path)
        operator.operator.tick = lambda: (max(0, int((time.monotonic() - start_at) / dt)) if start_at is not None
                                          else 0)
    t_start = time.monotonic()
    if start_ns is not None and not stop.is_set():
        # the clock's first deadline is the first grid point after now: from half a period before tick 0's
        # instant that is tick 0's (never an earlier grid point, which would count ticks below 0)
        lead_s = (start_ns - period_ns // 2 - time.monotonic_ns()) * 1e-9
        if lead_s > 0:
            time.sleep(lead_s)
    clock.wait()
    if start_ns is None:
        start_ns = clock.deadline_ns - phase_ns
    k = first_tick = max(0, (clock.deadline_ns - phase_ns - start_ns) // period_ns)
    if first_tick > 0 and hasattr(side, "place_at"):
        side.place_at(first_tick)     # a (re)started master: its device is where the operator's hand holds it
    try:
        while k < n_ticks and not stop.is_set():
            state["late_us"] = (time.monotonic_ns() - clock.deadline_ns) * 1e-3
            node.step(k)
            if k % 100 == 0:      # every 10 ms: answer a (re)starting peer's hello (a ring drain when idle)
                hs.poll()
            clock.wait()
            k_next = (clock.deadline_ns - phase_ns - start_ns) // period_ns
            if k_next > k + 1:   # overrun: the plant moves on with the held input, each held tick recorded
                state["held"] = 1.0
                for j in range(k + 1, k_next):
                    node.hold_step(j)
                    state["late_us"] = (time.monotonic_ns() - start_ns - phase_ns - j * period_ns) * 1e-3
                    record(node, j, None, None)
                state["held"] = 0.0
                state["held_n"] += k_next - k - 1
            k = k_next
        # safe state for a moment before leaving (the slave holds, the master fades)
        node.force_safe = True
        for _ in range(int(0.02 / dt)):
            node.step(k)
            k += 1
            clock.wait()
    finally:
        if operator is not None:
            operator.close()
        tstats = telemetry.close()
        cstats = clock.stats()
        summary = node.summary()
        summary.update({
            "side": role, "zenoh_id": transport.zenoh_id, "architecture": getattr(sc, "arch", None),
            "secure": bool(args.secure),
            "duration_s": time.monotonic() - t_start, "ticks_run": k - first_tick, "first_tick": first_tick,
            "end_tick": k, "ticks_held": state["held_n"], "ticks_planned": n_ticks,
            "deadline_miss_ratio": cstats.get("miss_fraction"), "clock": cstats,
            "transport": transport.counters() if hasattr(transport, "counters") else None,
            "rerun": {"mode": mode, "file": path, "files": rrd_segments(path) if mode == "save" and path else [],
                      "telemetry": tstats},
            "recorder_dropped": tstats.get("dropped"),
            "commit": git_commit(), "versions": versions(),
        })
        recs, summary["log"] = telemetry.records()
        summary["ticks_logged"] = summary["log"].get("rows", 0)
        summary["handshake"] = hs.summary()
        summary["start"] = {"tick0_monotonic_s": start_at, "first_tick": first_tick,
                            "late_start_ms": first_tick * dt * 1e3}
        summary["interrupted_by"] = interrupted[0] if interrupted else None
        if operator is not None:
            op = operator.operator
            summary["operator"] = {"url": operator.url, "targets_set": op.targets_set, "range_rad": [op.lo, op.hi],
                                   "speed_rad_s": op.speed, "last_target_rad": op.target}
        if hasattr(side, "device"):
            summary["device"] = side.summary()
        summary["faults"] = run_faults(summary, dt)
        if recs:
            np.savez(out / "records.npz", **recs)
            summary["metrics"] = side_metrics(role, recs, sc)
            summary["metrics"]["faults"] = summary["faults"]
        if alive is not None:
            try:
                alive.undeclare()
            except Exception:
                pass
        hs.ch.close()
        estop.close()
        transport.close()
        (out / "scenario.toml").write_text(dump_toml(to_dict(sc)))
        (out / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2, allow_nan=False))
        print(f"teleop-{role}: {summary['ticks_run']} ticks, deadline misses "
              f"{100 * (summary['deadline_miss_ratio'] or 0):.1f} %, received {summary['messages_received']} "
              f"messages; summary: {out / 'summary.json'}", flush=True)
        for f in summary["faults"]:
            print(f"teleop-{role}: fault: {f}", file=sys.stderr, flush=True)
        dev = summary.get("device")
        if dev and (dev["bad_readings"] or dev["bad_writes"]):
            print(f"teleop-{role}: warning: device: {dev['bad_readings']} bad readings and {dev['bad_writes']} "
                  f"failed writes (those ticks braked); the first: {dev['first_fault']}", file=sys.stderr,
                  flush=True)
        for w in tstats.get("warnings", []):
            print(f"teleop-{role}: warning: telemetry: {w}", file=sys.stderr)
        if tstats.get("rerun_withheld"):
            print(f"teleop-{role}: Rerun got {tstats['sent']} of {tstats['recorded']} rows (decimated under load; "
                  f"the tick log has all {tstats.get('logged')})", flush=True)
        if mode == "save" and path:
            from common.runtime.recorder import view_command
            print(f"teleop-{role}: Rerun recording {path} (open it with: {view_command([path])})", flush=True)
    if summary["messages_received"] == 0:
        print(f"teleop-{role}: error: the run never heard its peer (0 messages received)", file=sys.stderr)
        return 4
    if summary["ticks_logged"] != summary["ticks_run"]:
        print(f"teleop-{role}: error: the tick log holds {summary['ticks_logged']} of the {summary['ticks_run']} "
              f"ticks run", file=sys.stderr)
        return 4
    return 0


def run_faults(summary: dict, dt_s: float) -> list[str]:
    """Everything that went wrong in a run, one line each (summary.json ``faults``, the console, the demo)."""
    out = []
    if summary.get("messages_received", 0) == 0:
        out.append("never heard its peer (0 messages received)")
    if summary.get("ticks_logged") != summary.get("ticks_run"):
        out.append(f"tick log holds {summary.get('ticks_logged')} of {summary.get('ticks_run')} ticks run")
    dropped = (summary.get("recorder_dropped") or 0)
    if dropped:
        out.append(f"telemetry ring dropped {dropped} rows")
    start = summary.get("start") or {}
    if start.get("late_start_ms", 0.0) > LATE_START_MS:
        out.append(f"started {start['late_start_ms']:.1f} ms after tick 0 (first tick {start['first_tick']}): "
                   f"this process came up after the agreed start")
    for reason, ticks in sorted((summary.get("safe_ticks_by_reason") or {}).items()):
        if reason == "shutdown":
            continue
        if reason == "no peer yet" and ticks * dt_s < 1.0:
            continue                                      # the soft start's first data: normal
        out.append(f"safe state {ticks * dt_s:.3f} s ({reason})")
    ov = summary.get("overload") or {}
    if ov.get("entries"):
        out.append(f"overload safe state entered {ov['entries']} times ({ov['ticks'] * dt_s:.3f} s; the loop "
                   f"missed more than {100 * ov['enter_fraction']:.0f} % of {ov['window_ms']:g} ms, an overrun "
                   f"exceeded {ov['max_gap_ms']:g} ms, or more than {ov['max_timeouts']} overruns outlasted the "
                   f"drive's command timeout)")
    if summary.get("interrupted_by"):
        out.append(f"interrupted by {summary['interrupted_by']} at tick {summary.get('end_tick')} of "
                   f"{summary.get('ticks_planned')}")
    trip = (summary.get("drive") or {}).get("tripped")
    if trip:
        from common.drive import trip_message
        out.append(trip_message(trip))
    hs = summary.get("handshake") or {}
    if hs.get("conflict_count"):
        out.append(f"another peer of the same role announced itself {hs['conflict_count']} times (ignored)")
    return out


def check_listen_endpoint(ep: str) -> None:
    """One clear error for a listen endpoint this host cannot take (a port in use, an address not here),
    before Zenoh is opened: Zenoh's own outcomes for a taken port varied (a traceback, or a silent run without
    a listener, or a second slave on the same port taking over the master's connection)."""
    import errno
    import socket
    proto, _, addr = ep.partition("/")
    if proto not in ("tcp", "tls") or ":" not in addr:
        return                                   # other transports: Zenoh checks them
    host, _, port_s = addr.rpartition(":")
    host = host.strip("[]")
    try:
        port = int(port_s.split("#")[0])
    except ValueError:
        raise ConfigError(f"--listen {ep}: the port {port_s!r} is not a number") from None
    if port == 0:
        return
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(fam, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise ConfigError(f"--listen {ep}: port {port} is already in use on {host} (another side or "
                                  f"relay still running? 'ss -ltnp | grep {port}' shows who); choose another "
                                  f"port") from None
            if e.errno == errno.EADDRNOTAVAIL:
                raise ConfigError(f"--listen {ep}: {host} is not an address of this host") from None
            if e.errno == errno.EACCES:
                raise ConfigError(f"--listen {ep}: no permission to listen on port {port}") from None
            raise ConfigError(f"--listen {ep}: cannot listen there: {e.strerror}") from None
        except socket.gaierror as e:
            raise ConfigError(f"--listen {ep}: unknown host {host!r} ({e.strerror})") from None


def stop_process(p, grace_s: float = 5.0) -> None:
    """End the process ``p`` (a ``subprocess.Popen``) if it still runs: SIGINT first (a side enters its safe
    state, flushes and exits 0), SIGKILL after ``grace_s``; always reap it."""
    import subprocess
    if p.poll() is None:
        try:
            p.send_signal(signal.SIGINT)
            p.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            p.kill()
    try:
        p.wait(timeout=10)
    except subprocess.TimeoutExpired:  # pragma: no cover - a process that survives SIGKILL
        pass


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
