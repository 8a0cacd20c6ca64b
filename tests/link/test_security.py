"""The secure profile attacked the way an attacker would: every rogue is a separate OS process.

The rogues (``tests/link/rogue.py attack``) each open their own Zenoh session and, for about two seconds,
publish validly-encoded MasterMsg frames on the slave's input key ``teleop/S/master/state`` -- signed with
the *real* message key (an attacker who stole ``hmac.key`` but no role certificate), except the forger:

* ``plain``: plain TCP to the slave's TLS port;
* ``nocert``: TLS trusting the right CA, no client certificate;
* ``otherca``: a certificate from another CA claiming CN ``master``;
* ``intruder``: a certificate from the right CA with CN ``intruder``;
* ``forger``: the relay's legitimate certificate (CN ``link``, allowed to put on the slave's input), frames
  signed with a key that is not the message key: a relay in the middle forging the master.

Oracles (from issue 5): the secure slave accepts exactly the master's messages and none of the rogues'; a
frame with a bad signature is dropped and counted; the master has no listening socket. Negative controls:
the same rogues against receivers with access control off (mutual TLS on), with TLS but no client
certificates, and with plain TCP, show their messages arriving and being accepted -- so the first test can
fail. Run under ``flock /tmp/teleop-rt.lock`` like the other multi-process tests.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import proc_helpers as ph  # noqa: E402

from teleop import pki  # noqa: E402

pytestmark = pytest.mark.slow

ROGUE = Path(__file__).resolve().parent / "rogue.py"
ATTACK_S = 2.0
#: each rogue waits up to this long for a session before its attack's clock starts: beside the load harness
#: the same-CA intruder's TLS session took longer than the whole 2 s attack, so it "never connected" and the
#: test's precondition failed; the rogues that cannot connect wait it out (the test takes that much longer),
#: which only gives them more time to get in
CONNECT_WAIT_S = 8.0
RATE_HZ = 500.0


@pytest.fixture(scope="module")
def secure_dir(tmp_path_factory) -> Path:
    """A secure directory from ``pki.init`` plus the rogues' certificates (in a separate directory)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    d = tmp_path_factory.mktemp("secure")
    pki.init(d)
    r = d / "rogue"
    r.mkdir()
    ca_key = serialization.load_pem_private_key((d / "ca.key").read_bytes(), None)
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    names = pki._subject_alt_names((), ())
    for name, (k, c) in {"intruder": pki.make_leaf(ca_key, ca, "intruder", names),
                         "otherca": pki.make_leaf(*pki.make_ca(), "master", names)}.items():
        pki.write_file(r / f"{name}.pem", pki.cert_pem(c), 0o644)
        pki.write_file(r / f"{name}.key", pki.key_pem(k), 0o600)
    pki.write_file(r / "wrong.hmac", os.urandom(32), 0o600)
    return d


@pytest.fixture
def procs(tmp_path):
    p = ph.Procs(ph.child_env(tmp_path))
    yield p
    p.cleanup()


def _rogue_args(kind: str, port: int, session: str, d: Path, *, tcp: bool = False) -> list[str]:
    proto = "tcp" if kind == "plain" or tcp else "tls"
    a = [sys.executable, str(ROGUE), "attack", "--kind", kind, "--connect", f"{proto}/127.0.0.1:{port}",
         "--session", session, "--rate-hz", repr(RATE_HZ), "--duration-s", repr(ATTACK_S),
         "--connect-wait-s", repr(CONNECT_WAIT_S)]
    if kind != "plain":
        a += ["--ca", str(d / "ca.pem")]
    cert = {"otherca": d / "rogue" / "otherca", "intruder": d / "rogue" / "intruder", "forger": d / "link"}.get(kind)
    if cert is not None:
        a += ["--cert", f"{cert}.pem", "--key", f"{cert}.key"]
    a += ["--sign-key", str(d / "rogue" / "wrong.hmac" if kind == "forger" else d / "hmac.key")]
    return a


def _start(procs: ph.Procs, args: list[str]) -> subprocess.Popen:
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                         cwd=ph.ROOT, env=procs.env, text=True)
    procs.procs.append(p)
    return p


def _result(p: subprocess.Popen, timeout_s: float) -> dict:
    try:
        out, _ = p.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        ph.stop(p)
        raise AssertionError(f"pid {p.pid} ({' '.join(p.args[2:5])}) did not finish within {timeout_s} s")
    lines = [ln for ln in out.splitlines() if ln.startswith("{") and '"ready"' not in ln]
    assert p.returncode == 0 and lines, f"pid {p.pid} exited {p.returncode}:\n{out[-3000:]}"
    return json.loads(lines[-1])


def _tls_client(d: Path, who: str) -> dict:
    """Zenoh settings of a TLS client presenting ``who``'s certificate (a role of ``d`` or a rogue's)."""
    base = d / "rogue" / who if who in ("intruder", "otherca") else d / who
    return {"transport/link/protocols": ["tls"], "transport/link/tls/root_ca_certificate": str(d / "ca.pem"),
            "transport/link/tls/connect_certificate": f"{base}.pem",
            "transport/link/tls/connect_private_key": f"{base}.key", "transport/link/tls/enable_mtls": True}


def _estop(d: Path, who: str, ep: str, session: str, key: bytes, wait_s: float) -> dict:
    from link.estop import STOP, EstopSender

    sender = EstopSender(session, (ep,), key=key, sender=who, extra_config=_tls_client(d, who))
    try:
        time.sleep(0.3)
        return sender.send(STOP, repeat_s=0.2, wait_s=wait_s)
    finally:
        sender.close()


# ------------------------------------------------------------------------------- the secure pair under attack
def test_secure_slave_accepts_only_the_master(procs, secure_dir, tmp_path, record_property):
    session = "sec" + uuid.uuid4().hex[:8]
    port = ph.free_port()
    ep = f"tls/127.0.0.1:{port}"
    start_at = time.monotonic() + 3.0
    # the sides run until the rogues and the stops are done (then SIGINT: safe state, flush, exit 0), so rogue
    # processes that take seconds to start on a loaded machine still attack a running slave
    kw = dict(scenario=ph.DEMO_SCENARIO, overrides=("to_slave.loss_prob=0", "to_master.loss_prob=0"),
              duration_s=120.0, start_at=start_at, realtime=False, extra=("--secure", str(secure_dir)))
    s = procs.start_side("slave", tmp_path / "slave", session, listen=ep, **kw)
    time.sleep(0.3)
    m = procs.start_side("master", tmp_path / "master", session, connect=ep, **kw)
    while time.monotonic() < start_at + 0.2:
        time.sleep(0.05)
    rogues = {k: _start(procs, _rogue_args(k, port, session, secure_dir))
              for k in ("plain", "nocert", "otherca", "intruder", "forger")}
    time.sleep(1.0)
    # beside the load harness a side may still be importing at this point (seen: no socket yet 4.5 s after its
    # start): wait for the slave's session to be open before reading both sides' sockets
    t_end = time.monotonic() + 30.0
    while port not in ph.listening_tcp_ports(s.pid) and time.monotonic() < t_end and s.poll() is None:
        time.sleep(0.1)
    master_listens = ph.listening_tcp_ports(m.pid)
    slave_listens = ph.listening_tcp_ports(s.pid)
    # the emergency stop: the intruder (holding the stolen message key) cannot stop the slave, the operator can
    hkey = (secure_dir / "hmac.key").read_bytes()
    stops = {who: _estop(secure_dir, who, ep, session, hkey, wait_s) for who, wait_s in (("intruder", 0.8),
                                                                                          ("operator", 2.0))}
    reports = {k: _result(p, 30) for k, p in rogues.items()}
    for p in (m, s):
        assert p.poll() is None, "a side ended before the test interrupted it"
        p.send_signal(signal.SIGINT)
    for p, out in ((s, tmp_path / "slave"), (m, tmp_path / "master")):
        assert ph.Procs.wait(p, 30) == 0, ph.log_text(out)
    ss, ms = ph.read_summary(tmp_path / "slave"), ph.read_summary(tmp_path / "master")
    bad_sig = ss["rejected_by_reason"].get("bad_signature", 0)
    record_property("rogues", json.dumps(reports))
    print("rogues:", json.dumps(reports), "\nslave:", {k: ss[k] for k in ("frames_received", "messages_received",
                                                                         "rejected_by_reason")},
          "master sent:", ms["messages_sent"])
    assert ss["secure"] and ms["secure"]
    # the master has no listening socket; the check itself sees the slave's listener
    assert master_listens == set()
    assert port in slave_listens
    # the rogues really tried
    assert all(r["sent"] > 0.5 * RATE_HZ * ATTACK_S for r in reports.values()), reports
    # transport level: no TLS, no client certificate, a foreign CA: no session at all
    for k in ("plain", "nocert", "otherca"):
        assert not reports[k]["connected"], (k, reports[k])
    # a same-CA certificate connects, but the access control shows it nothing and drops what it sends
    assert reports["intruder"]["connected"] and not reports["intruder"]["matched"]
    assert reports["intruder"]["watched"] == 0
    # the relay's certificate may put on the slave's input: its forged frames arrive and fail the signature
    assert reports["forger"]["connected"] and reports["forger"]["matched"]
    assert bad_sig >= 0.5 * reports["forger"]["sent"]
    assert set(ss["rejected_by_reason"]) == {"bad_signature"}, ss["rejected_by_reason"]
    # what is left is the master's: no more frames than it sent, most of them accepted, no other sender
    master_frames = ss["frames_received"] - bad_sig
    assert master_frames <= ms["messages_sent"]
    assert ss["messages_received"] >= 0.3 * ms["messages_sent"]
    assert ss["receiver"].get("wrong_sender", 0) == 0
    # only the operator's stop reached the slave (and the slave acknowledged it)
    assert not stops["intruder"]["acknowledged"] and stops["operator"]["acknowledged"], stops
    events = ss["estop"]["events"]
    assert [e["event_id"] for e in events if e["source"] == "command"] == [stops["operator"]["event_id"]], events
    # and the master heard the slave
    assert ms["messages_received"] >= 0.3 * ss["messages_sent"] and ms["messages_rejected"] == 0


# --------------------------------------------------------------------------------------- negative controls
def test_negative_controls_the_same_rogues_get_through_without_the_protection(procs, secure_dir):
    """Receivers without access control (mTLS on), with TLS but no client certificates, and with plain TCP:
    each rogue that the secure slave kept out reaches one of them, and its signed frames are accepted."""
    setups = {  # victim mode -> (rogues, which of them must get through)
        "mtls": (("intruder", "nocert", "otherca"), ("intruder",)),
        "tls": (("nocert", "otherca"), ("nocert", "otherca")),
        "tcp": (("plain",), ("plain",)),
    }
    victims, rogues = {}, {}
    for mode, (kinds, _) in setups.items():
        port = ph.free_port()
        session = "neg" + uuid.uuid4().hex[:8]
        ep = f"{'tcp' if mode == 'tcp' else 'tls'}/127.0.0.1:{port}"
        victims[mode] = _start(procs, [sys.executable, str(ROGUE), "victim", "--listen", ep, "--session", session,
                                       "--mode", mode, "--secure", str(secure_dir), "--duration-s", "6"])
        rogues[mode] = (port, session, kinds)
    time.sleep(1.5)
    started = {(mode, k): _start(procs, _rogue_args(k, port, session, secure_dir, tcp=(mode == "tcp")))
               for mode, (port, session, kinds) in rogues.items() for k in kinds}
    reports = {key: _result(p, 30) for key, p in started.items()}
    seen = {mode: _result(p, 30) for mode, p in victims.items()}
    print("victims:", json.dumps(seen), "\nrogues:", json.dumps({f"{a}/{b}": r for (a, b), r in reports.items()}))
    for mode, (kinds, through) in setups.items():
        for k in kinds:
            r = reports[(mode, k)]
            if k in through:
                assert r["connected"] and r["matched"] and r["watched"] > 0, (mode, k, r)
                assert seen[mode]["accepted"].get(k, 0) >= 0.5 * r["sent"], (mode, k, seen[mode], r)
            else:   # mTLS alone already refuses these
                assert not r["connected"] and seen[mode]["accepted"].get(k, 0) == 0, (mode, k, r)


# ---------------------------------------------------------------------- the secure relay and its control queries
def test_secure_relay_forwards_and_answers_control_queries_only_from_the_operator(procs, secure_dir, tmp_path):
    """slave <- relay <- master, all three with --secure: the state flows through the relay (which holds no
    message key: the sides' signatures still verify), and the relay answers its control queries for the
    operator identity only (the master's valid certificate gets no answer and changes nothing)."""
    import zenoh

    from link.relay import query_config
    from link.transport import ZenohEndpointConfig, build_zenoh_config

    session = "rel" + uuid.uuid4().hex[:8]
    ep_s, ep_r = f"tls/127.0.0.1:{ph.free_port()}", f"tls/127.0.0.1:{ph.free_port()}"
    sec = ("--secure", str(secure_dir))
    # no --start-at: the sides agree on tick 0 in their handshake, through the relay (as users start them), so
    # a relay that takes seconds to open its TLS session on a loaded host delays the run instead of eating it
    # (with a fixed start 3 s ahead, CI saw the slave receive 25 % of the master's messages)
    kw = dict(scenario=ph.DEMO_SCENARIO, duration_s=2.5, realtime=False, extra=sec + ("--placement", "relay"))
    sp = procs.start_side("slave", tmp_path / "slave", session, listen=ep_s, **kw)
    relay = procs.start([sys.executable, "-m", "link", *sec, "--listen", ep_r, "--connect", ep_s,
                         "--scenario", str(ph.DEMO_SCENARIO), "--session", session, "--duration-s", "60"],
                        log=tmp_path / "relay.log")
    mp = procs.start_side("master", tmp_path / "master", session, connect=ep_r, **kw)
    t_end = time.monotonic() + 30.0       # a loaded machine: the relay may still be opening its Zenoh session
    while "teleop-link: relaying" not in (tmp_path / "relay.log").read_text() and time.monotonic() < t_end:
        assert relay.poll() is None, (tmp_path / "relay.log").read_text()
        time.sleep(0.05)
    reply = query_config(session, (ep_r,), secure=str(secure_dir), timeout_s=3.0)
    assert set(reply) == {"to_slave", "to_master"}, reply
    changed = query_config(session, (ep_r,), {"to_slave": {"delay_ms": 7.0}}, secure=str(secure_dir),
                           timeout_s=3.0)
    assert changed["to_slave"]["delay_ms"] == 7.0
    zc, _ = build_zenoh_config(ZenohEndpointConfig(connect=(ep_r,)), _tls_client(secure_dir, "master"))
    z = zenoh.open(zc)
    try:
        time.sleep(0.5)
        assert list(z.info.peers_zid()), "the master certificate should connect"
        answers = list(z.get(f"teleop/{session}/link/config", payload=json.dumps({"to_slave": {"delay_ms": 99}}),
                             timeout=1.0))
    finally:
        z.close()
    assert [a for a in answers if a.ok is not None] == []
    assert query_config(session, (ep_r,), secure=str(secure_dir), timeout_s=3.0)["to_slave"]["delay_ms"] == 7.0
    for p, out in ((sp, tmp_path / "slave"), (mp, tmp_path / "master")):
        assert ph.Procs.wait(p, 30) == 0, ph.log_text(out)
    ph.stop(relay)
    ss, ms = ph.read_summary(tmp_path / "slave"), ph.read_summary(tmp_path / "master")
    print("relay placement: slave", ss["messages_received"], "of", ms["messages_sent"], "master",
          ms["messages_received"], "of", ss["messages_sent"])
    assert "(secure)" in (tmp_path / "relay.log").read_text()
    assert ss["messages_received"] >= 0.3 * ms["messages_sent"] and ss["messages_rejected"] == 0
    assert ms["messages_received"] >= 0.3 * ss["messages_sent"] and ms["messages_rejected"] == 0


# ------------------------------------------------------------------------------- liveliness under the profile
@pytest.mark.parametrize("granted", [True, False])
def test_sides_see_the_relays_liveliness_token_only_where_granted(secure_dir, granted):
    """In relay placement a side whose handshake hears no peer asks whether the relay is up (its liveliness
    token, link.handshake.relay_presence). Under the profile's default deny that question needs its grant:
    with it, a side's session (the master's certificate) sees the relay's token through mutual TLS; with the
    same profile minus the liveliness grants (the negative control) it does not, which is what the sides
    printed before ("no relay seen" beside a running relay)."""
    import zenoh

    from link import secure
    from link.handshake import alive_key, declare_alive, relay_presence
    from link.transport import ZenohEndpointConfig, build_zenoh_config

    session = "liv" + uuid.uuid4().hex[:8]
    ep = f"tls/127.0.0.1:{ph.free_port()}"
    lv = secure.LIVELINESS if granted else ()

    def settings(role):
        s = secure.zenoh_settings(secure.load_profile(secure_dir, role), session)
        s["access_control"] = secure.access_rules(role, session, liveliness=lv)
        return s

    zl, _ = build_zenoh_config(ZenohEndpointConfig(listen=(ep,)), settings("link"))
    zm, _ = build_zenoh_config(ZenohEndpointConfig(connect=(ep,)), settings("master"))
    relay = zenoh.open(zl)
    side = None
    try:
        token = declare_alive(relay, alive_key(session, "link"))
        assert token is not None
        side = zenoh.open(zm)
        t_end = time.monotonic() + 10.0
        while not list(side.info.peers_zid()) and time.monotonic() < t_end:
            time.sleep(0.05)
        assert list(side.info.peers_zid()), "the master's certificate should connect to the relay"
        said = relay_presence(side, session, timeout_s=1.0)
        if granted:     # the token's declaration may take a moment to reach the side
            while said != "the relay is up" and time.monotonic() < t_end:
                said = relay_presence(side, session, timeout_s=1.0)
            assert said == "the relay is up"
        else:
            assert said.startswith("no relay seen"), said
    finally:
        if side is not None:
            side.close()
        relay.close()
