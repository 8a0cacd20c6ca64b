"""``teleop link get|set``: read or change a running relay's link parameters (``python -m link``).

    teleop link get [--session NAME] [--connect ENDPOINT] [--secure DIR]
    teleop link set to_slave.delay_ms=50 to_master.loss_prob=0.05 [...]

Both send one Zenoh query to ``teleop/<session>/link/config`` (:func:`link.relay.query_config`) over a session
of their own connected to ENDPOINT (default ``tcp/127.0.0.1:7448``, the relay's default listen endpoint) and
print the relay's reply: both directions' parameters, fault timelines, active faults and counters, as JSON.
``set`` takes ``DIRECTION.KEY=VALUE`` items (VALUE a TOML value: ``50``, ``0.1``, ``true``, ``"text"``), all
sent in one change; the relay validates them like the scenario file and changes nothing when one is bad.

Exit codes: 0 the relay answered (and applied the change), 1 no relay answered or it refused the change,
2 a usage or configuration error.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tomllib

from common.params import ConfigError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7448"
DIRECTIONS = ("to_slave", "to_master")


def add_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "link", help="read or change a running relay's delay, loss and faults (get|set)",
        description="Read or change the link parameters of a running relay (teleop-link / python -m link) "
                    "while master and slave run. Prints the relay's reply as JSON.",
        epilog="Examples:\n  teleop link get --session demo1234\n"
               "  teleop link set to_slave.delay_ms=50 to_master.loss_prob=0.05 --session demo1234\n"
               "  teleop link set 'to_slave.faults=[]'      # drop the scripted fault timeline")
    p.add_argument("action", choices=("get", "set"), help="get: print the parameters; set: change them")
    p.add_argument("items", nargs="*", metavar="DIRECTION.KEY=VALUE",
                   help="with set: the changes, DIRECTION one of to_slave, to_master")
    p.add_argument("--session", default="default", help="session name of the running relay (default: default)")
    p.add_argument("--connect", metavar="ENDPOINT", action="append", default=[],
                   help=f"Zenoh endpoint of the relay (repeatable; default {DEFAULT_ENDPOINT})")
    p.add_argument("--timeout-s", metavar="S", type=float, default=5.0,
                   help="wait this long for the relay's answer, s (default 5)")
    p.add_argument("--secure", metavar="DIR", default=None,
                   help="the secure profile ('teleop pki init DIR'): query over mutual TLS as the operator (the "
                        "only identity a secure relay answers); --connect then names tls/ endpoints")
    p.set_defaults(func=run)


def parse_changes(items: list[str]) -> dict:
    """``["to_slave.delay_ms=50", ...]`` -> ``{"to_slave": {"delay_ms": 50}}``; ConfigError naming a bad item."""
    change: dict = {}
    for item in items:
        key, eq, raw = item.partition("=")
        key, raw = key.strip(), raw.strip()
        direction, dot, name = key.partition(".")
        if not eq or not dot or not name or direction not in DIRECTIONS:
            raise ConfigError(f"set: {item!r}: expected DIRECTION.KEY=VALUE with DIRECTION one of "
                              f"{', '.join(DIRECTIONS)} (e.g. to_slave.delay_ms=50)")
        if "." in name:
            raise ConfigError(f"set: {item!r}: nested keys are not link parameters (e.g. to_slave.delay_ms=50)")
        try:
            value = tomllib.loads("v = " + raw)["v"]
        except tomllib.TOMLDecodeError:
            raise ConfigError(f"set: {item!r}: cannot parse the value {raw!r} (a TOML value: 50, 0.1, true, "
                              f"\"text\", [])") from None
        if name in change.setdefault(direction, {}):
            raise ConfigError(f"set: {key} is given twice")
        change[direction][name] = value
    return change


def run(args) -> int:
    from link.relay import query_config
    from link.transport import validate_endpoint

    if not (math.isfinite(args.timeout_s) and 0.0 < args.timeout_s <= 600.0):
        raise ConfigError(f"--timeout-s: must be between 0 and 600 s, got {args.timeout_s!r}")
    if "/" in args.session or not args.session:
        raise ConfigError(f"--session: must be a non-empty name without '/', got {args.session!r}")
    connect = tuple(args.connect) or (DEFAULT_ENDPOINT,)
    for ep in connect:
        validate_endpoint(ep, "--connect")
    if args.action == "get":
        if args.items:
            raise ConfigError(f"get takes no DIRECTION.KEY=VALUE items (got {' '.join(args.items)}); use set")
        change = None
    else:
        if not args.items:
            raise ConfigError("set: give at least one DIRECTION.KEY=VALUE (e.g. to_slave.delay_ms=50)")
        change = parse_changes(args.items)
    try:
        reply = query_config(args.session, connect, change, timeout_s=args.timeout_s, secure=args.secure)
    except ConfigError as e:
        if str(e).startswith("no relay answered"):
            print(f"teleop link: {e}: is a relay running with --session {args.session}?", file=sys.stderr)
            return 1
        raise
    if isinstance(reply, dict) and set(reply) == {"error"}:
        print(f"teleop link: the relay refused the change: {reply['error']}", file=sys.stderr)
        return 1
    print(json.dumps(reply, indent=2))
    return 0
