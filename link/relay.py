"""``python -m link`` / ``teleop-link``: the emulated link as a relay process between master and slave.

With ``node.placement = "relay"`` each side publishes on ``teleop/<session>/<role>/raw``; the relay subscribes
to both raw keys, passes each direction's frames through the same pure link model as in lockstep
(:mod:`link.model`: delay, jitter, loss, bursts, duplication, outages) and republishes them on
``teleop/<session>/<role>/state``, which the peer subscribes to. It never decodes or alters a frame.

Run-time control: the relay answers Zenoh queries on ``teleop/<session>/link/config``. A query without payload
returns the current parameters of both directions as JSON; a query whose payload is a JSON object such as
``{"to_slave": {"delay_ms": 50, "loss_prob": 0.1}}`` changes them (validated like the scenario file; frames in
flight keep their schedule) and returns the new parameters, or an error naming the bad key.
``teleop link get|set`` wraps these queries.

Secure profile (``--secure DIR``, see :mod:`link.secure`): the relay runs with the ``link`` certificate over
mutual TLS (endpoints ``tls/...``, default listen ``tls/127.0.0.1:7448``), its access control lets it receive
only the sides' raw keys, send only their state keys and answer control queries only from the ``operator``
identity (:func:`query_config` with ``secure=DIR``). It never holds the message key: it cannot forge or alter
a side's signed frames, only delay or drop them.

Exchange rate: Zenoh costs about 35-40 us of CPU per message sent or received on a 2-vCPU machine, so a relay
forwarding 2 x 10 kHz does not fit there. The relay therefore steps at its own, lower rate (``--period-ms``,
default 1 ms): delays are counted in relay ticks (rounded to whole periods), and what arrives within one
period is forwarded together. Pair it with ``--exchange-every`` on the sides (e.g. 4: 2.5 kHz) on small
machines, or use the inline placement (the default), which costs nothing extra.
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

from common.cliparse import ArgumentParser
from common.config import ConfigError, apply_overrides, load_toml, merge, to_dict
from link.model import Link, LinkParams


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="teleop-link",
        description="The emulated lossy, delayed link as a relay process between the master and the slave "
                    "(for machines with cores to spare, and for changing impairments while running). It applies "
                    "the scenario's to_slave and to_master link models to the frames it forwards.",
        epilog="On a 2-vCPU machine the relay cannot forward 2 x 10 kHz (Zenoh costs ~35-40 us of CPU per "
               "message there): it steps every --period-ms (default 1 ms) and the sides should publish at a "
               "lower rate (--exchange-every 4 on both). Run-time control: 'teleop link get' / 'teleop link set "
               "to_slave.delay_ms=50'.")
    p.add_argument("--scenario", metavar="FILE.toml", help="scenario file (its to_slave / to_master links are used)")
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
    p.add_argument("--duration-s", type=float, default=None, help="stop after this many seconds (default: run "
                                                                   "until SIGINT/SIGTERM)")
    p.add_argument("--seed", type=int, default=None, help="seed of the link's random numbers (default: scenario's)")
    return p


class Relay:
    """The relay's state: one link model per direction, and the counters."""

    def __init__(self, to_slave: LinkParams, to_master: LinkParams, period_s: float, seed: int = 0):
        self.period_s = period_s
        self.params = {"to_slave": dataclasses.replace(to_slave, dt_s=period_s),
                       "to_master": dataclasses.replace(to_master, dt_s=period_s)}
        self.links = {"to_slave": Link(self.params["to_slave"], seed=2 * seed),
                      "to_master": Link(self.params["to_master"], seed=2 * seed + 1)}
        self.lock = threading.Lock()

    def describe(self) -> dict:
        with self.lock:
            return {name: {**to_dict(p), "counters": self.links[name].counters()} for name, p in self.params.items()}

    def update(self, change: dict) -> dict:
        if not isinstance(change, dict):
            raise ConfigError("link config: expected a JSON object like {\"to_slave\": {\"delay_ms\": 50}}")
        new = {}
        for name, part in change.items():
            if name not in self.params:
                raise ConfigError(f"link config: unknown direction {name!r} (known: to_slave, to_master)")
            new[name] = dataclasses.replace(merge(self.params[name], part, where=name), dt_s=self.period_s)
        with self.lock:
            for name, p in new.items():
                self.params[name] = p
                self.links[name].set_params(p)
        return self.describe()

    def step(self, name: str, frames: list, tick: int) -> list:
        with self.lock:
            return self.links[name].step(frames, tick)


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
    if args.duration_s is not None and not (args.duration_s > 0 and math.isfinite(args.duration_s)):
        raise ConfigError(f"--duration-s: must be a positive number of seconds, got {args.duration_s!r}")
    if args.exchange_every is not None and args.exchange_every < 1:
        raise ConfigError(f"--exchange-every: must be >= 1, got {args.exchange_every}")
    period = args.period_ms * 1e-3
    relay = Relay(sc.to_slave, sc.to_master, period, sc.seed if args.seed is None else args.seed)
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
    print(f"teleop-link: relaying session {args.session!r} every {args.period_ms:g} ms"
          f"{' (secure)' if args.secure else ''}; control queries on {cfg_key}", flush=True)
    t0 = time.monotonic()
    tick = 0
    next_t = t0
    try:
        while not stop.is_set():
            if args.duration_s is not None and time.monotonic() - t0 >= args.duration_s:
                break
            with ilock:
                batch = {n: inbox[n] for n in inbox}
                inbox["to_slave"], inbox["to_master"] = [], []
            for name, frames in batch.items():
                for f in relay.step(name, frames, tick):
                    pubs[name].put(f)
            tick += 1
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.monotonic()
    finally:
        queryable.undeclare()
        for s in subs:
            s.undeclare()
        for p in pubs.values():
            p.undeclare()
        session.close()
        print("teleop-link: " + json.dumps(relay.describe()), flush=True)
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
        time.sleep(0.3)  # let the session connect
        kwargs = {"payload": json.dumps(change)} if change is not None else {}
        for r in s.get(f"teleop/{session_name}/link/config", timeout=timeout_s, **kwargs):
            if r.ok is not None:
                return json.loads(r.ok.payload.to_bytes().decode())
            return json.loads(r.err.payload.to_bytes().decode())
        raise ConfigError(f"no relay answered on teleop/{session_name}/link/config via {', '.join(connect)}")
    finally:
        s.close()
