"""``python -m link.health``: is a side (or the relay) of a session up? A health check for containers.

    python -m link.health --session S --role slave|master|link --connect ENDPOINT [--timeout-s 2]

Opens a short Zenoh *client* session that connects to ``ENDPOINT`` only (scouting off, no listener; otherwise
the sides' configuration, :func:`link.transport.build_zenoh_config`), asks for the liveliness token
``teleop/<S>/alive/<role>`` that a running side or relay declares, and exits 0 when it is there, 1 with one
line saying what is missing otherwise (no connection, or connected but no token), 2 on bad arguments. The
whole check ends within about ``--timeout-s`` (plus the session's opening). It imports no numpy.

A client, not a peer: the peer it connects to answers for itself and for the peers connected to it (measured
with Zenoh 1.x: through the slave's listener a client sees the master's token too, a peer session only the
slave's), so one endpoint, the slave's, is enough to check every process of a session.
"""

from __future__ import annotations

import re
import sys
import time

ROLES = ("slave", "master", "link")


def token_key(session: str, role: str) -> str:
    """``teleop/<session>/alive/<role>``: the liveliness token of a running side or relay."""
    return f"teleop/{session}/alive/{role}"


def check(session: str, role: str, connect: tuple[str, ...], timeout_s: float = 2.0) -> tuple[bool, str]:
    """(present, one line): is the liveliness token of ``role`` in ``session`` visible through ``connect``?
    Raises :class:`common.params.ConfigError` on a bad session name or endpoint."""
    import zenoh

    from link.transport import ZenohEndpointConfig, build_zenoh_config, keys

    keys(session)                                    # validates the session name
    key = token_key(session, role)
    zconf, _ = build_zenoh_config(ZenohEndpointConfig(listen=(), connect=tuple(connect), mode="client"))
    end = time.monotonic() + timeout_s
    try:
        s = zenoh.open(zconf)           # a client fails at once when nothing answers at the endpoint
    except Exception as e:              # zenoh.ZError
        why = re.sub(r"\s+at\s+\S+\.rs:\d+\.?", "", str(e)).strip()
        return False, f"{key}: no connection to {', '.join(connect)} ({why})"
    try:
        while not (list(s.info.peers_zid()) or list(s.info.routers_zid())):
            if time.monotonic() >= end:
                return False, f"{key}: no connection to {', '.join(connect)} within {timeout_s:g} s"
            time.sleep(0.02)
        # ask until the deadline: a token declared just after the connection reaches us a moment later
        while True:
            left = end - time.monotonic()
            for r in s.liveliness().get(key, timeout=max(0.1, min(0.5, left))):
                if r.ok is not None:
                    return True, f"{key}: present (via {', '.join(connect)})"
            if time.monotonic() >= end:
                return False, (f"{key}: connected to {', '.join(connect)} but no such liveliness token "
                               f"within {timeout_s:g} s")
            time.sleep(0.05)
    finally:
        s.close()


def main(argv=None) -> int:
    from common.cliparse import ArgumentParser
    from common.params import ConfigError

    p = ArgumentParser(prog="python -m link.health",
                       description="Exit 0 when the liveliness token teleop/<session>/alive/<role> is visible "
                                   "through the endpoint, 1 with one line otherwise (a container health check).")
    p.add_argument("--session", required=True, help="session name (as given to the sides)")
    p.add_argument("--role", required=True, choices=ROLES, help="whose token: slave, master or link (the relay)")
    p.add_argument("--connect", metavar="ENDPOINT", action="append", required=True,
                   help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--timeout-s", type=float, default=2.0, help="give up after this many seconds (default 2)")
    args = p.parse_args(argv)
    if not (args.timeout_s > 0):
        print(f"link.health: error: --timeout-s: must be a positive number of seconds, got {args.timeout_s!r}",
              file=sys.stderr)
        return 2
    try:
        ok, line = check(args.session, args.role, tuple(args.connect), args.timeout_s)
    except ConfigError as e:
        print(f"link.health: error: {e}", file=sys.stderr)
        return 2
    print(f"link.health: {line}", file=sys.stdout if ok else sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
