"""``python -m link.health`` (the containers' health check): exit 0 when the liveliness token
``teleop/<session>/alive/<role>`` is visible through the endpoint, 1 with one line otherwise, 2 on bad input.

The token is declared here by a Zenoh peer of the test's own (the one a side or the relay declares), listening
on loopback; a second peer connected to it declares another role's token, which the check must see through the
first one's endpoint (it asks as a client). No numpy is imported by the check.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _health(*args, timeout_s="2") -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "link.health", *args, "--timeout-s", timeout_s],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)


@pytest.fixture()
def peers():
    """A listening peer declaring the slave's token and a peer connected to it declaring the master's."""
    import zenoh

    from link.transport import ZenohEndpointConfig, build_zenoh_config

    session, port = f"h{uuid.uuid4().hex[:8]}", _port()
    ep = f"tcp/127.0.0.1:{port}"
    opened = []
    try:
        for listen, connect, role in (((ep,), (), "slave"), ((), (ep,), "master")):
            zc, _ = build_zenoh_config(ZenohEndpointConfig(listen=listen, connect=connect))
            s = zenoh.open(zc)
            opened.append(s)
            opened.append(s.liveliness().declare_token(f"teleop/{session}/alive/{role}"))
        time.sleep(0.3)
        yield session, ep
    finally:
        for obj in reversed(opened):
            try:
                obj.undeclare() if hasattr(obj, "undeclare") else obj.close()
            except Exception:
                pass


def test_token_present(peers):
    session, ep = peers
    p = _health("--session", session, "--role", "slave", "--connect", ep)
    assert p.returncode == 0, p.stderr
    assert f"teleop/{session}/alive/slave: present" in p.stdout


def test_peer_token_seen_through_the_listener(peers):
    """The master's token, declared by a peer connected to the slave, through the slave's endpoint."""
    session, ep = peers
    p = _health("--session", session, "--role", "master", "--connect", ep)
    assert p.returncode == 0, p.stderr


def test_token_absent_one_line(peers):
    session, ep = peers
    t = time.monotonic()
    p = _health("--session", session, "--role", "link", "--connect", ep, timeout_s="1")
    took = time.monotonic() - t
    assert p.returncode == 1
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "no such liveliness token" in lines[0], p.stderr
    assert took < 15, took


def test_nothing_listening_one_line():
    p = _health("--session", "s", "--role", "slave", "--connect", f"tcp/127.0.0.1:{_port()}", timeout_s="1")
    assert p.returncode == 1
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "no connection to" in lines[0], p.stderr


@pytest.mark.parametrize("args, what", [
    (["--session", "a/b", "--role", "slave", "--connect", "tcp/127.0.0.1:7447"], "session name"),
    (["--session", "s", "--role", "relay", "--connect", "tcp/127.0.0.1:7447"], "--role"),
    (["--session", "s", "--role", "slave", "--connect", "tcp/127.0.0.1:99999"], "port"),
    (["--session", "s", "--role", "slave"], "--connect"),
])
def test_bad_input_exit_2(args, what):
    p = _health(*args)
    assert p.returncode == 2, (p.stdout, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and what in lines[0], p.stderr


def test_imports_no_numpy():
    code = ("import sys, link.health; link.health.check('s', 'slave', ('tcp/127.0.0.1:1',), 0.2); "
            "assert 'numpy' not in sys.modules, 'numpy imported'")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, timeout=60)
