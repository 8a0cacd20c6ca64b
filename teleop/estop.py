"""``teleop estop``: stop both sides of a running session at once; ``teleop estop --clear`` releases them.

    teleop estop [--session NAME] [--connect ENDPOINT] [--zenoh-config FILE] [--repeat-s S] [--secure DIR]
    teleop estop --clear [...]

The command goes to ``teleop/<session>/estop`` (:mod:`link.estop`) over a Zenoh session of its own, connected to
ENDPOINT (default ``tcp/127.0.0.1:7447``, the slave's default listen endpoint). The side it reaches forwards it
to its peer; a stopped side holds (slave) or fades its force out (master) and stays stopped until a clear,
which must be given explicitly. The command is re-sent for ``--repeat-s`` so that a side (re)started in that
time sees it too, and the stopped sides re-send it among themselves while they stay stopped.

Exit codes: 0 a side acknowledged (forwarded the command back), 1 none did within ``--wait-s``, 2 a usage or
configuration error.
"""

from __future__ import annotations

import argparse
import math
import sys

from common.params import ConfigError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def add_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "estop", help="emergency stop of a running session (--clear releases it)",
        description="Emergency stop: the slave holds its position under its force limit and the master fades "
                    "the force it renders to zero, within milliseconds, and both stay stopped until "
                    "'teleop estop --clear'. Prints whether a side acknowledged and how fast.",
        epilog="Examples:\n  teleop estop --session demo1234\n  teleop estop --clear --session demo1234\n"
               "  teleop estop --connect tcp/10.0.0.2:7447")
    p.add_argument("--clear", action="store_true", help="release a stop (both sides ramp back in)")
    p.add_argument("--session", default="default", help="session name of the running sides (default: default)")
    p.add_argument("--connect", metavar="ENDPOINT", action="append", default=[],
                   help=f"Zenoh endpoint of a side to reach (repeatable; default {DEFAULT_ENDPOINT}, the "
                        f"slave's default listen endpoint)")
    p.add_argument("--zenoh-config", metavar="FILE", default="", help="a Zenoh JSON5 config file, loaded first")
    p.add_argument("--repeat-s", metavar="S", type=float, default=2.0,
                   help="keep re-sending the command this long, s (default 2)")
    p.add_argument("--wait-s", metavar="S", type=float, default=3.0,
                   help="wait this long for a side's acknowledgement, s (default 3)")
    p.add_argument("--secure", metavar="DIR", default=None,
                   help="the secure profile ('teleop pki init DIR'): connect over mutual TLS as the operator "
                        "and sign the command with its key (the sides drop unsigned commands)")
    p.set_defaults(func=run)


def run(args, key: bytes | None = None, extra_config: dict | None = None) -> int:
    from link.estop import CLEAR, STOP, EstopSender
    from link.transport import validate_endpoint
    for name in ("repeat_s", "wait_s"):
        v = getattr(args, name)
        if not (math.isfinite(v) and 0.0 <= v <= 600.0):
            raise ConfigError(f"--{name.replace('_', '-')}: must be between 0 and 600 s, got {v!r}")
    connect = tuple(args.connect) or (DEFAULT_ENDPOINT,)
    for ep in connect:
        validate_endpoint(ep, "--connect")
    if getattr(args, "secure", None):
        from link.secure import load
        extra_config, key = load(args.secure, "operator", args.session, (), connect)
    try:
        sender = EstopSender(args.session, connect, args.zenoh_config, key=key, extra_config=extra_config)
    except ConfigError:
        raise
    except Exception as e:      # zenoh refused the configuration or could not open
        raise ConfigError(f"cannot open a Zenoh session to {', '.join(connect)}: {e}") from None
    try:
        for w in sender.warnings:
            print(f"teleop estop: warning: {w}", file=sys.stderr)
        res = sender.send(CLEAR if args.clear else STOP, repeat_s=args.repeat_s, wait_s=args.wait_s)
    finally:
        sender.close()
    what = "clear" if args.clear else "stop"
    if res["acknowledged"]:
        print(f"teleop estop: {what} (event {res['event_id']}) acknowledged by a side {res['ack_ms']:.1f} ms after "
              f"it was sent (connecting took {res['connect_ms'] or 0:.0f} ms); sent {res['sent']} times; each side's "
              f"summary.json lists its reaction (estop.events)")
        return 0
    print(f"teleop estop: {what} (event {res['event_id']}) sent {res['sent']} times but no side acknowledged it "
          f"within {args.wait_s:g} s: is a side running with --session {args.session} on {', '.join(connect)}?",
          file=sys.stderr)
    return 1
