"""``python -m link`` / ``teleop-link``: the emulated link as a relay process between master and slave.

With ``node.placement = "relay"`` each side publishes on ``teleop/<session>/<role>/raw``; the relay subscribes
to both raw keys, passes each direction's frames through the same pure link model as in lockstep
(:mod:`link.model`: delay, jitter, loss, bursts, duplication, outages) and republishes them on
``teleop/<session>/<role>/state``, which the peer subscribes to. It never decodes or alters a frame.

Scripted faults: each direction's link model is the scenario's ``to_slave`` / ``to_master`` link with the
scenario's link faults (``[[faults]]`` of kind outage, burst_loss, jitter, duplicate, delay) for that direction
added to its fault timeline (:meth:`link.scenario.BilateralScenario.link_params`), the same timeline lockstep
runs and the inline placement apply. Process and network faults (kill_*, netns_cut) are not the relay's: the
fault runner carries them out. Nodes in the relay placement apply no link model of their own.

Timeline: the relay counts its ticks on the sides' clock. ``--start-at T`` is the CLOCK_MONOTONIC time of
scenario time 0, the sides' ``--start-at`` (default: the relay's own start). The relay steps at the grid points
``T + k * period``, and each step takes its tick from the wall clock, ``k = floor((now - T) / period)``
(:func:`relay_tick`), never from a count of its own steps: after an overrun the ticks in between are skipped
(what arrived meanwhile is sent at the current tick, releases due meanwhile go out now), so the timeline does
not drift, and a relay restarted with the same ``T`` picks up at the right tick (:func:`serve`). A frame that
reaches the relay in ``((k - 1) * period, k * period]`` of scenario time is sent at tick ``k``, so a fault
window ``[at_s, at_s + duration_s)`` (edges rounded to whole relay periods, like delays) impairs the frames that
reach the relay in that span of scenario time, give or take one period (the frames' transport latency on one
host is well under a period). Before ``T`` the relay forwards nothing (the sides send nothing before their
tick 0); frames that arrive early are sent at tick 0.

Run-time control: the relay answers Zenoh queries on ``teleop/<session>/link/config``. A query without payload
returns the current parameters of both directions as JSON (each with its ``faults`` timeline, the indices of
the faults ``active_faults`` at the relay's last ``tick``, and the ``counters``); a query whose payload is a
JSON object such as ``{"to_slave": {"delay_ms": 50, "loss_prob": 0.1}}`` changes them (validated like the
scenario file; frames in flight keep their schedule) and returns the new parameters, or an error naming the bad
key. A change updates the keys it names and keeps the others, the fault timeline included; a ``faults`` list
replaces the direction's timeline (``[]`` removes it), its windows in scenario time as in the scenario file.
``teleop link get|set`` wraps these queries.

Secure profile (``--secure DIR``, see :mod:`link.secure`): the relay runs with the ``link`` certificate over
mutual TLS (endpoints ``tls/...``, default listen ``tls/127.0.0.1:7448``), its access control lets it receive
only the sides' raw keys, send only their state keys and answer control queries only from the ``operator``
identity (:func:`query_config` with ``secure=DIR``). It never holds the message key: it cannot forge or alter
a side's signed frames, only delay or drop them.

Exchange rate: Zenoh costs about 35-40 us of CPU per message sent or received on a 2-vCPU machine, so a relay
forwarding 2 x 10 kHz does not fit there. The relay therefore steps at its own, lower rate (``--period-ms``,
default 1 ms): delays and fault windows are counted in relay ticks (rounded to whole periods), and what arrives
within one period is forwarded together. Pair it with ``--exchange-every`` on the sides (e.g. 4: 2.5 kHz) on
small machines, or use the inline placement (the default), which costs nothing extra.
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

from common.cliparse import ArgumentParser
from common.config import ConfigError, apply_overrides, load_toml, merge, to_dict
from link.model import Link, LinkParams


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="teleop-link",
        description="The emulated lossy, delayed link as a relay process between the master and the slave "
                    "(for machines with cores to spare, and for changing impairments while running). It applies "
                    "the scenario's to_slave and to_master link models, with the scenario's scripted link faults "
                    "([[faults]]: outage, burst_loss, jitter, duplicate, delay), to the frames it forwards, on the "
                    "sides' timeline (their tick 0, learned from their start handshake, or --start-at).",
        epilog="On a 2-vCPU machine the relay cannot forward 2 x 10 kHz (Zenoh costs ~35-40 us of CPU per "
               "message there): it steps every --period-ms (default 1 ms) and the sides should publish at a "
               "lower rate (--exchange-every 4 on both). Run-time control: 'teleop link get' / 'teleop link set "
               "to_slave.delay_ms=50' (a change keeps the fault timeline unless it gives a faults list). "
               "Scenario time 0 (for a fault at at_s) is the sides' tick 0: learned from their start handshake, "
               "which the relay forwards (late by at most the quickest hello's one-way time), or given with "
               "--start-at.")
    p.add_argument("--scenario", metavar="FILE.toml",
                   help="scenario file (its to_slave / to_master links and its link faults are used)")
    p.add_argument("--set", dest="overrides", metavar="KEY=VALUE", action="append", default=[],
                   help="override a scenario key (repeatable)")
    p.add_argument("--session", default="default", help="session name in the key expressions (default: default)")
    p.add_argument("--listen", metavar="ENDPOINT", action="append", default=[],
                   help="Zenoh endpoint to listen on (repeatable; default: tcp/127.0.0.1:7448)")
    p.add_argument("--connect", metavar="ENDPOINT", action="append", default=[],
                   help="Zenoh endpoint to connect to, e.g. the slave's (repeatable)")
    p.add_argument("--zenoh-config", metavar="FILE", default="", help="a Zenoh JSON5 config file, loaded first")
    p.add_argument("--secure", metavar="DIR", default=None,
                   help="secure profile from 'teleop pki init DIR' (the link certificate; tls/ endpoints only, "
                        "default listen tls/127.0.0.1:7448). See docs/security.md")
    p.add_argument("--period-ms", type=float, default=1.0, help="relay step period in ms (default 1)")
    p.add_argument("--exchange-every", type=int, default=None,
                   help="accepted for symmetry with the sides (the relay forwards whatever arrives)")
    p.add_argument("--start-at", type=float, default=None, metavar="MONOTONIC_S",
                   help="CLOCK_MONOTONIC time (s) of scenario time 0, the sides' --start-at: relay ticks and "
                        "fault windows count from it, on the wall clock (default: the tick 0 the sides agree on "
                        "in their start handshake, learned from their hellos). A time in the past is fine (a "
                        "restarted relay picks up at the current tick)")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this many seconds from the relay's "
                                                                   "start (default: run until SIGINT/SIGTERM)")
    p.add_argument("--seed", type=int, default=None, help="seed of the link's random numbers (default: scenario's)")
    return p


#: the tolerance (in periods) of :func:`relay_tick`: a time within a nanosecond (at 1 ms) of a grid point is on it
_TICK_EPS = 1e-6
#: a --start-at further ahead than this is taken for a mistake (e.g. a time.time() value, not CLOCK_MONOTONIC)
MAX_START_AHEAD_S = 3600.0


def relay_tick(now_s: float, start_s: float, period_s: float) -> int:
    """The relay tick of CLOCK_MONOTONIC time ``now_s``: ``floor((now_s - start_s) / period_s)`` for scenario
    time 0 at ``start_s`` (negative before it), a grid point counting as the tick it starts."""
    return math.floor((now_s - start_s) / period_s + _TICK_EPS)


def check_start_at(start_at: float | None, now_s: float) -> None:
    """ConfigError unless ``start_at`` (``--start-at``) is None or a plausible CLOCK_MONOTONIC time."""
    if start_at is None:
        return
    if not math.isfinite(start_at) or start_at < 0:
        raise ConfigError(f"--start-at: must be a CLOCK_MONOTONIC time in seconds (finite, >= 0), got {start_at!r}")
    if start_at - now_s > MAX_START_AHEAD_S:
        raise ConfigError(f"--start-at: {start_at!r} is {start_at - now_s:.0f} s ahead of CLOCK_MONOTONIC "
                          f"(now {now_s:.3f} s); expected the sides' start instant (time.monotonic(), "
                          f"not time.time())")


class StartFromHellos:
    """The sides' tick 0 on the relay's clock, learned from the start handshake's hellos it forwards
    (link/handshake.py), for a relay given no ``--start-at``.

    A hello carries its sender's CLOCK_MONOTONIC at sending (``t_tx``) and, once agreed, tick 0 on the sender's
    clock (``t0``). The relay has no round trip of its own, so it bounds the sender's clock offset from below:
    ``offset = sender - relay >= t_tx - t_rx`` (the hello took a non-negative time to arrive); the largest
    ``t_tx - t_rx`` seen (the quickest hello) is kept. Tick 0 on the relay's clock is then
    ``t0 - offset``: late by at most the quickest hello's one-way time (microseconds on loopback and between
    containers, which share the host's monotonic clock; the network's one-way latency across hosts). The
    slave's announcement is preferred (it fixes tick 0), the master's (converted the same way) is used when
    the slave's hellos do not reach the relay. Pure: fed by :meth:`offer`, read by :meth:`start`.
    """

    def __init__(self) -> None:
        self.offset_lb: dict[str, float] = {}      # role -> max(t_tx - t_rx) seen
        self.t0: dict[str, float] = {}             # role -> the latest announced tick 0 (sender's clock)
        self.rejected = 0

    def offer(self, role: str, frame: bytes, t_rx: float) -> None:
        from link.handshake import decode_hello
        try:
            h = decode_hello(frame)
        except ValueError:
            self.rejected += 1
            return
        if h["role"] != role or h["t_tx"] is None:
            self.rejected += 1
            return
        d = h["t_tx"] - t_rx
        if role not in self.offset_lb or d > self.offset_lb[role]:
            self.offset_lb[role] = d
        if h["t0"] is not None:
            self.t0[role] = h["t0"]

    def start(self) -> tuple[float, str] | None:
        """(tick 0 on the relay's clock, the role it was learned from), or None before any side announced it."""
        for role in ("slave", "master"):
            if role in self.t0:
                return self.t0[role] - self.offset_lb[role], role
        return None


class Relay:
    """The relay's state: one link model per direction (fault timeline included), and the counters.

    ``start_s`` is the CLOCK_MONOTONIC time of scenario time 0 (:meth:`tick_at`); ``tick`` the last tick
    stepped (None before the first step)."""

    def __init__(self, to_slave: LinkParams, to_master: LinkParams, period_s: float, seed: int = 0,
                 start_s: float = 0.0):
        self.period_s = period_s
        self.start_s = start_s
        self.tick: int | None = None
        self.params = {"to_slave": self._own(to_slave, "to_slave"), "to_master": self._own(to_master, "to_master")}
        self._seeds = {"to_slave": 2 * seed, "to_master": 2 * seed + 1}
        self.links = {name: Link(self.params[name], seed=sd) for name, sd in self._seeds.items()}
        self.dropped_on_start = 0      # frames in flight when the relay adopted the sides' start (adopt_start)
        self.lock = threading.Lock()

    @classmethod
    def from_scenario(cls, sc, period_s: float, seed: int | None = None, start_s: float = 0.0) -> "Relay":
        """The relay of a :class:`link.scenario.BilateralScenario`: each direction's link with the scenario's
        link faults for it (:meth:`~link.scenario.BilateralScenario.link_params`); ``seed`` default the
        scenario's."""
        return cls(sc.link_params("to_slave"), sc.link_params("to_master"), period_s,
                   sc.seed if seed is None else seed, start_s)

    def _own(self, p: LinkParams, where: str) -> LinkParams:
        """``p`` stepped at the relay's period (its delays and fault windows counted in relay ticks)."""
        try:
            return dataclasses.replace(p, dt_s=self.period_s)
        except ConfigError as e:
            raise ConfigError(f"{where}: at the relay period {self.period_s * 1e3:g} ms: {e}") from None

    def adopt_start(self, start_s: float) -> int:
        """Move scenario time 0 to ``start_s`` (a start learned from the sides' hellos). Normally nothing is in
        flight then (the sides send data only after agreeing on tick 0); a relay that came up while the sides
        run may hold frames queued on its own provisional timeline: those are dropped (their release ticks mean
        nothing on the new one) and their number returned, so the caller can report them."""
        with self.lock:
            dropped = 0
            for name, lk in list(self.links.items()):
                n = lk.counters().get("in_flight", 0)
                if n:
                    dropped += n
                    self.links[name] = Link(self.params[name], seed=self._seeds[name])
            self.start_s = start_s
            self.tick = None
            self.dropped_on_start += dropped
            return dropped

    def tick_at(self, now_s: float) -> int:
        """The relay tick of CLOCK_MONOTONIC time ``now_s`` (:func:`relay_tick`; negative before the start)."""
        return relay_tick(now_s, self.start_s, self.period_s)

    def _active(self, p: LinkParams) -> list[int]:
        if self.tick is None:
            return []
        out = []
        for i, f in enumerate(p.faults):
            a, b = f.ticks(p.dt_s)
            if a <= self.tick < b:
                out.append(i)
        return out

    def describe(self) -> dict:
        with self.lock:
            return {name: {**to_dict(p), "active_faults": self._active(p), "tick": self.tick,
                           "counters": self.links[name].counters()} for name, p in self.params.items()}

    def update(self, change: dict) -> dict:
        """Apply a run-time change (``{"to_slave": {"delay_ms": 50}}``): the keys given replace the current
        ones, the others (the fault timeline included) stay; returns :meth:`describe`. ConfigError on a bad
        change, which then changes nothing."""
        if not isinstance(change, dict):
            raise ConfigError("link config: expected a JSON object like {\"to_slave\": {\"delay_ms\": 50}}")
        new = {}
        for name, part in change.items():
            if name not in self.params:
                raise ConfigError(f"link config: unknown direction {name!r} (known: to_slave, to_master)")
            if not isinstance(part, dict):
                raise ConfigError(f"link config: {name}: expected a JSON object of link parameters, got {part!r}")
            ro = sorted(set(part) & {"counters", "active_faults", "tick"})
            if ro:
                raise ConfigError(f"link config: {name}.{ro[0]}: read-only (reported by the relay, not a parameter)")
            if "dt_s" in part:
                dt = part["dt_s"]
                if isinstance(dt, bool) or not isinstance(dt, (int, float)) or abs(dt - self.period_s) > 1e-12:
                    raise ConfigError(f"link config: {name}.dt_s: fixed at the relay period "
                                      f"({self.period_s!r} s, --period-ms), got {dt!r}")
            new[name] = self._own(merge(self.params[name], part, where=name), name)
        with self.lock:
            for name, p in new.items():
                self.params[name] = p
                self.links[name].set_params(p)
        return self.describe()

    def step(self, name: str, frames: list, tick: int) -> list:
        """Send ``frames`` in direction ``name`` at relay ``tick`` (non-decreasing) and return what is released."""
        with self.lock:
            if self.tick is None or tick > self.tick:
                self.tick = tick
            return self.links[name].step(frames, tick)


def serve(relay: Relay, take, put, stop, until: float | None = None, clock=time.monotonic,
          sleep=time.sleep, learn=None) -> None:
    """The relay's loop, until ``stop.is_set()`` or CLOCK_MONOTONIC time ``until``: at each grid point
    ``relay.start_s + k * period`` take what arrived (``take() -> {direction: [frames]}``), send it through the
    direction's link at tick ``k`` = :meth:`Relay.tick_at` of the wall clock, and hand what the links release to
    ``put(direction, frame)``. A frame reaching the relay in ``((k - 1) * period, k * period]`` of scenario time is
    thus sent at tick ``k``. After an overrun the loop goes on at the current grid point (the ticks in between
    are skipped, nothing is lost), so its ticks stay on the sides' timeline. Before ``relay.start_s`` it only
    waits. ``clock`` and ``sleep`` are ``time.monotonic`` and ``time.sleep`` (replaceable in tests); ``learn(now)``,
    if given, runs first in every iteration (the relay adopting a start learned from the sides' hellos)."""
    while not stop.is_set():
        now = clock()
        if until is not None and now >= until:
            break
        if learn is not None:
            learn(now)
        tick = relay.tick_at(now)
        if tick < 0:      # before scenario time 0: the sides send nothing yet; what arrives waits for tick 0
            sleep(min(0.05, relay.start_s - now))
            continue
        for name, frames in take().items():
            for f in relay.step(name, frames, tick):
                put(name, f)
        delay = relay.start_s + (tick + 1) * relay.period_s - clock()
        if delay > 0:
            sleep(delay)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _run(args)
    except ConfigError as e:
        print(f"teleop-link: error: {e}", file=sys.stderr)
        return 2


def _run(args) -> int:
    import zenoh

    from link.scenario import BilateralScenario
    from link.secure import load as load_secure
    from link.transport import ZenohEndpointConfig, build_zenoh_config, keys

    sc = BilateralScenario()
    if args.scenario:
        sc = merge(sc, load_toml(args.scenario))
    sc = apply_overrides(sc, args.overrides)
    if not (args.period_ms > 0 and math.isfinite(args.period_ms)):
        raise ConfigError(f"--period-ms: must be a positive number of ms, got {args.period_ms}")
    if args.period_ms > 1000.0:
        raise ConfigError(f"--period-ms: must be <= 1000 ms (the link model's longest tick), got {args.period_ms:g}")
    if args.duration_s is not None and not (args.duration_s > 0 and math.isfinite(args.duration_s)):
        raise ConfigError(f"--duration-s: must be a positive number of seconds, got {args.duration_s!r}")
    if args.exchange_every is not None and args.exchange_every < 1:
        raise ConfigError(f"--exchange-every: must be >= 1, got {args.exchange_every}")
    check_start_at(args.start_at, time.monotonic())
    period = args.period_ms * 1e-3
    relay = Relay.from_scenario(sc, period, args.seed)     # the scenario's link faults included
    listen = tuple(args.listen) or (("tls" if args.secure else "tcp") + "/127.0.0.1:7448",)
    secure_extra, _ = load_secure(args.secure, "link", args.session, listen, tuple(args.connect))
    zconf, warnings = build_zenoh_config(ZenohEndpointConfig(listen=listen, connect=tuple(args.connect),
                                                             config_file=args.zenoh_config), secure_extra)
    for w in warnings:
        print(f"teleop-link: warning: {w}", file=sys.stderr)
    k = keys(args.session)
    raw = {"to_slave": k.master.replace("/state", "/raw"), "to_master": k.slave.replace("/state", "/raw")}
    out = {"to_slave": k.master, "to_master": k.slave}
    inbox = {"to_slave": [], "to_master": []}
    ilock = threading.Lock()
    # the relay is link infrastructure beside two real-time loops: its loop and Zenoh threads (created by the
    # open below, inheriting it) run at link.transport.ZENOH_NICE, or a busy host starves its forwarding
    from link.transport import ZENOH_NICE
    try:
        os.setpriority(os.PRIO_PROCESS, 0, ZENOH_NICE)
    except OSError as e:
        print(f"teleop-link: warning: cannot set nice {ZENOH_NICE} ({e.strerror}); a busy host may starve the "
              f"relay's forwarding", file=sys.stderr)
    session = zenoh.open(zconf)
    pubs = {name: session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                            priority=zenoh.Priority.REAL_TIME, express=True)
            for name, key in out.items()}

    def make_cb(name):
        def cb(sample):
            b = sample.payload.to_bytes()
            with ilock:
                inbox[name].append(b)
        return cb

    subs = [session.declare_subscriber(key, make_cb(name)) for name, key in raw.items()]
    # the sides' start handshake (link/handshake.py) passes unimpaired: hello-raw/<role> -> hello/<role>
    base = k.master.rsplit("/", 2)[0]
    hello_pubs = {r: session.declare_publisher(f"{base}/hello/{r}", congestion_control=zenoh.CongestionControl.DROP)
                  for r in ("master", "slave")}
    hellos = {"master": 0, "slave": 0}

    learned = StartFromHellos()
    llock = threading.Lock()

    def on_hello(sample):
        r = str(sample.key_expr).rsplit("/", 1)[-1]
        if r in hello_pubs:
            t_rx = time.monotonic()
            b = sample.payload.to_bytes()
            hellos[r] += 1
            hello_pubs[r].put(b)
            if args.start_at is None:
                with llock:
                    learned.offer(r, b, t_rx)

    # one exact key per role (not hello-raw/*): the secure profile's access rules grant exact keys only
    subs.extend(session.declare_subscriber(f"{base}/hello-raw/{r}", on_hello) for r in ("master", "slave"))
    from link.handshake import alive_key, declare_alive
    alive = declare_alive(session, alive_key(args.session, "link"))
    cfg_key = f"teleop/{args.session}/link/config"

    def on_query(query):
        try:
            payload = query.payload
            if payload is not None and len(payload.to_bytes()):
                reply = relay.update(json.loads(payload.to_bytes().decode()))
            else:
                reply = relay.describe()
            query.reply(cfg_key, json.dumps(reply))
        except (ConfigError, ValueError) as e:
            query.reply_err(json.dumps({"error": str(e)}))

    queryable = session.declare_queryable(cfg_key, on_query)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    t0 = time.monotonic()
    relay.start_s = t0 if args.start_at is None else args.start_at
    n_faults = {n: len(p.faults) for n, p in relay.params.items()}
    origin = ("--start-at" if args.start_at is not None else
              "the relay's own start until the sides' start handshake tells it theirs")
    print(f"teleop-link: relaying session {args.session!r} every {args.period_ms:g} ms"
          f"{' (secure)' if args.secure else ''}; control queries on {cfg_key}; scenario time 0 at monotonic "
          f"{relay.start_s:.6f} s ({relay.start_s - t0:+.3f} s from now; {origin}); scripted link faults: "
          f"to_slave {n_faults['to_slave']}, to_master {n_faults['to_master']}", flush=True)
    start_info = {"source": "--start-at" if args.start_at is not None else "relay start", "adopted": 0}

    def learn(now: float) -> None:
        with llock:
            got = learned.start()
        if got is None:
            return
        t0_sides, role = got
        if abs(t0_sides - relay.start_s) <= 0.5 * relay.period_s:
            return
        if start_info["adopted"] and relay.tick is not None:
            return      # a start already adopted and data flowing: keep the timeline (a change is reported)
        dropped = relay.adopt_start(t0_sides)
        with llock:
            lb = learned.offset_lb[role]
        # offset_lb_s: the sender's clock minus the relay's, bounded from below by the quickest hello; on one host
        # (a shared CLOCK_MONOTONIC) it is minus that hello's one-way time, by which the adopted tick 0 is late
        start_info.update(source=f"{role}'s hello", adopted=start_info["adopted"] + 1, monotonic_s=t0_sides,
                          dropped_in_flight=relay.dropped_on_start, offset_lb_s=lb, hellos_seen=dict(hellos))
        print(f"teleop-link: scenario time 0 from the {role}'s start handshake: monotonic {t0_sides:.6f} s "
              f"({t0_sides - now:+.3f} s from now); fault windows count from it"
              + (f"; {dropped} frames queued on the provisional timeline dropped" if dropped else ""), flush=True)

    def take() -> dict:
        with ilock:
            batch = {n: inbox[n] for n in inbox}
            inbox["to_slave"], inbox["to_master"] = [], []
        return batch

    try:
        serve(relay, take, lambda name, f: pubs[name].put(f), stop,
              until=None if args.duration_s is None else t0 + args.duration_s,
              learn=None if args.start_at is not None else learn)
    finally:
        queryable.undeclare()
        for s in subs:
            s.undeclare()
        for p in list(pubs.values()) + list(hello_pubs.values()):
            p.undeclare()
        if alive is not None:
            alive.undeclare()
        session.close()
        print("teleop-link: " + json.dumps(dict(relay.describe(), hellos_forwarded=hellos, start=start_info,
                                                hellos_rejected=learned.rejected)), flush=True)
    return 0


def query_config(session_name: str, connect: tuple[str, ...], change: dict | None = None, timeout_s: float = 5.0,
                 secure: str | None = None):
    """Read (``change`` None) or set the relay's link parameters; returns the relay's JSON reply as a dict.

    ``secure``: the secure directory; the query then goes over mutual TLS as the ``operator`` identity (the
    only one the relay answers), and ``connect`` must list ``tls/`` endpoints."""
    import zenoh

    from link.secure import load as load_secure
    from link.transport import ZenohEndpointConfig, build_zenoh_config

    secure_extra, _ = load_secure(secure, "operator", session_name, (), tuple(connect))
    zconf, _ = build_zenoh_config(ZenohEndpointConfig(listen=(), connect=tuple(connect)), secure_extra)
    s = zenoh.open(zconf)
    try:
        # wait for the connection (a TLS handshake on a loaded machine takes a second or more), then a moment
        # for the relay's queryable to be declared to this session
        t_end = time.monotonic() + timeout_s
        while not list(s.info.peers_zid()) and not list(s.info.routers_zid()) and time.monotonic() < t_end:
            time.sleep(0.02)
        time.sleep(0.1)
        kwargs = {"payload": json.dumps(change)} if change is not None else {}
        for r in s.get(f"teleop/{session_name}/link/config", timeout=timeout_s, **kwargs):
            if r.ok is not None:
                return json.loads(r.ok.payload.to_bytes().decode())
            return json.loads(r.err.payload.to_bytes().decode())
        raise ConfigError(f"no relay answered on teleop/{session_name}/link/config via {', '.join(connect)}")
    finally:
        s.close()
