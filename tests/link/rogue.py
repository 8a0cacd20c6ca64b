"""Attacker and victim processes for tests/link/test_security.py (each one a separate OS process).

``python tests/link/rogue.py attack --kind KIND --connect EP --session S [...]``
    Opens its own Zenoh session (scouting off) as one kind of rogue and, whatever happens, tries for
    ``--duration-s`` to command the slave: it publishes validly-encoded, HMAC-signed :class:`MasterMsg`
    frames (sender id = KIND, signed with ``--sign-key FILE`` or, by default, a fresh random key) on the
    slave's input key ``teleop/S/master/state`` at ``--rate-hz``, and subscribes to the slave's output
    ``teleop/S/slave/state``. It prints one JSON line: ``connected`` (a peer session was ever established),
    ``matched`` (a subscriber on the input key was ever visible: the rogue "sees the subscription"),
    ``sent`` (frames handed to Zenoh), ``watched`` (slave frames it received), ``connect_wait_s`` (how long it
    waited for a session before the attack's clock started: ``--connect-wait-s``, at most; a loaded machine
    can take seconds to complete a TLS session, and a rogue that attacks before it is connected tests
    nothing). KIND (the TLS material is
    given with ``--ca``, ``--cert``, ``--key``):

    * ``plain``: plain TCP to the TLS port (``--connect tcp/...``), no TLS at all;
    * ``nocert``: TLS trusting the right CA, no client certificate;
    * ``otherca``: a client certificate from another CA claiming CN ``master``;
    * ``intruder``: a same-CA certificate with CN ``intruder``;
    * ``forger``: a legitimate relay certificate (CN ``link``) publishing frames with a wrong signature
      (a relay or router in the middle forging a side's messages).

``python tests/link/rogue.py victim --listen EP --session S --mode MODE [--secure DIR] [...]``
    A slave-like receiver for the negative controls: it listens with the slave's key expressions, publishes
    a slave state stream at 100 Hz (for the rogues to watch), decodes
    every frame it receives with the profile's HMAC key and prints one JSON line with the counts by sender
    id (``accepted`` with a valid signature, ``bad_signature`` otherwise) and by reject reason. MODE:
    ``secure`` (the full profile: mTLS + access control), ``mtls`` (mTLS, access control off), ``tls``
    (server-side TLS only, no client certificates), ``tcp`` (no TLS).
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from common.messages import MAC_LEN, MasterMsg, SlaveMsg, encode, try_decode  # noqa: E402
from link.transport import ZenohEndpointConfig, build_zenoh_config, keys  # noqa: E402

KINDS = ("plain", "nocert", "otherca", "intruder", "forger")


def _tls(ca: str | None, cert: str | None, key: str | None, mtls: bool) -> dict:
    out = {"transport/link/protocols": ["tls"], "transport/link/tls/enable_mtls": mtls}
    if ca:
        out["transport/link/tls/root_ca_certificate"] = ca
    if cert:
        out["transport/link/tls/connect_certificate"] = cert
        out["transport/link/tls/listen_certificate"] = cert
    if key:
        out["transport/link/tls/connect_private_key"] = key
        out["transport/link/tls/listen_private_key"] = key
    return out


def attack(a) -> dict:
    import zenoh

    k = keys(a.session)
    extra = {} if a.kind == "plain" else _tls(a.ca, a.cert, a.key, mtls=bool(a.cert))
    zc, _ = build_zenoh_config(ZenohEndpointConfig(connect=(a.connect,)), extra)
    sign_key = Path(a.sign_key).read_bytes() if a.sign_key else secrets.token_bytes(32)
    report = {"kind": a.kind, "connected": False, "matched": False, "sent": 0, "watched": 0, "errors": 0}
    lock = threading.Lock()

    def on_sample(sample):
        with lock:
            report["watched"] += 1

    t_open = time.monotonic()
    try:
        s = zenoh.open(zc)
    except Exception as e:               # a refused TLS handshake may surface here
        report["open_error"] = str(e)[:200]
        return report
    try:
        pub = s.declare_publisher(k.master)
        sub = s.declare_subscriber(k.slave, on_sample)
        t_wait_end = time.monotonic() + a.connect_wait_s
        while time.monotonic() < t_wait_end and not (list(s.info.peers_zid()) or list(s.info.routers_zid())):
            time.sleep(0.02)
        report["connect_wait_s"] = round(time.monotonic() - t_open, 3)
        epoch = time.time_ns() & ((1 << 62) - 1)
        period = 1.0 / a.rate_hz
        t_end = time.monotonic() + a.duration_s
        nxt = time.monotonic()
        seq = 0
        while time.monotonic() < t_end:
            if not report["connected"]:
                report["connected"] = bool(list(s.info.peers_zid()) or list(s.info.routers_zid()))
            if not report["matched"]:
                report["matched"] = bool(pub.matching_status.matching)
            seq += 1
            frame = encode(MasterMsg(sender=a.kind, epoch=epoch, seq=seq, sent_tick=seq,
                                     send_time_s=time.monotonic(), position=0.5, velocity=0.0, force=0.0),
                           sign_key)
            try:
                pub.put(frame)
                report["sent"] += 1
            except Exception:
                report["errors"] += 1
            nxt += period
            d = nxt - time.monotonic()
            if d > 0:
                time.sleep(d)
        sub.undeclare()
        pub.undeclare()
    finally:
        s.close()
    return report


def victim(a) -> dict:
    import zenoh

    from link.secure import load_profile, zenoh_settings

    k = keys(a.session)
    prof = load_profile(a.secure, "slave") if a.secure else None
    if a.mode == "secure":
        extra = zenoh_settings(prof, a.session)
    elif a.mode == "mtls":
        extra = zenoh_settings(prof, a.session, access_control=False)
    elif a.mode == "tls":
        extra = _tls(str(prof.ca_path), str(prof.cert_path), str(prof.key_path), mtls=False)
    else:
        extra = {}
    hkey = prof.hmac_key if prof is not None else None
    zc, _ = build_zenoh_config(ZenohEndpointConfig(listen=(a.listen,)), extra)
    frames: list[bytes] = []
    lock = threading.Lock()

    def on_sample(sample):
        b = sample.payload.to_bytes()
        with lock:
            frames.append(b)

    s = zenoh.open(zc)
    try:
        sub = s.declare_subscriber(k.master, on_sample)
        pub = s.declare_publisher(k.slave)
        print(json.dumps({"ready": True}), flush=True)
        t_end = time.monotonic() + a.duration_s
        seq = 0
        while time.monotonic() < t_end:      # a slave's state stream at 100 Hz, for the rogues to watch
            seq += 1
            pub.put(encode(SlaveMsg(sender="slave", epoch=1, seq=seq, sent_tick=seq, send_time_s=time.monotonic(),
                                    position=0.0, velocity=0.0, force=0.0, force_limit=0.03, mode=0), hkey))
            time.sleep(0.01)
        pub.undeclare()
        sub.undeclare()
    finally:
        s.close()
    accepted: dict[str, int] = {}
    bad_sig: dict[str, int] = {}
    reasons: dict[str, int] = {}
    for f in frames:
        msg, reason = try_decode(f, MasterMsg, hkey)
        if msg is not None:
            accepted[msg.sender] = accepted.get(msg.sender, 0) + 1
            continue
        reasons[reason] = reasons.get(reason, 0) + 1
        inner, _ = try_decode(f[:-MAC_LEN], MasterMsg, None) if len(f) > MAC_LEN else (None, None)
        who = inner.sender if inner is not None else "?"
        bad_sig[who] = bad_sig.get(who, 0) + 1
    return {"mode": a.mode, "frames": len(frames), "accepted": accepted, "bad_signature": bad_sig,
            "rejected": reasons}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    pa = sub.add_parser("attack")
    pa.add_argument("--kind", choices=KINDS, required=True)
    pa.add_argument("--connect", required=True)
    pa.add_argument("--session", required=True)
    pa.add_argument("--ca")
    pa.add_argument("--cert")
    pa.add_argument("--key")
    pa.add_argument("--sign-key", help="file with the HMAC key to sign with (default: a random key)")
    pa.add_argument("--rate-hz", type=float, default=500.0)
    pa.add_argument("--duration-s", type=float, default=3.0)
    pa.add_argument("--connect-wait-s", type=float, default=0.0,
                    help="wait up to this long for a session before the attack starts (default 0)")
    pv = sub.add_parser("victim")
    pv.add_argument("--listen", required=True)
    pv.add_argument("--session", required=True)
    pv.add_argument("--mode", choices=("secure", "mtls", "tls", "tcp"), required=True)
    pv.add_argument("--secure", help="the secure directory (for every mode but tcp)")
    pv.add_argument("--duration-s", type=float, default=4.0)
    a = ap.parse_args(argv)
    out = attack(a) if a.cmd == "attack" else victim(a)
    out["pid"] = os.getpid()
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
