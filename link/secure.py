"""The secure profile (``--secure DIR``): mutual TLS, access control by certificate common name, signed frames.

``teleop pki init DIR`` (:mod:`teleop.pki`) writes a private CA, one certificate per role (CN ``master``,
``slave``, ``link``, ``operator``) and the message-signing key ``hmac.key``. A process started with
``--secure DIR`` calls :func:`load_profile` for its role (every problem is one :class:`ConfigError` naming the
file) and :func:`zenoh_settings` for the Zenoh configuration paths to write over its endpoints
(``extra_config=`` of :class:`link.transport.ZenohTransport`, ``extra`` of
:func:`link.transport.build_zenoh_config`). What they turn on, and why each piece is needed (all verified with
eclipse-zenoh 1.10.2 from Python; ``tests/link/test_security.py`` attacks it):

* **TLS with client certificates** (``transport/link/tls/*``: the CA as ``root_ca_certificate``, the role's
  certificate and key for both listening and connecting, ``enable_mtls`` and ``verify_name_on_connect``,
  ``close_link_on_expiration``), and only TLS links (``transport/link/protocols = ["tls"]``): plain TCP to the
  port fails the handshake; a client without a certificate, or with one from another CA, is refused. TLS
  alone would authenticate only the listener, and mTLS alone checks only the chain: a same-CA certificate
  with any CN still connects.
* **Access control** (``access_control``, ``default_permission = "deny"``): one subject per peer role,
  matched by ``cert_common_names`` *and* ``link_protocols = ["tls"]`` (a subject with only an ``id``, or
  matched by ``interfaces = ["lo"]``, matches every local process), and rules by exact key expression
  allowing exactly the traffic in :data:`PUBLICATIONS` and :data:`QUERIES`: for a publication ``key`` from
  role P to role S, P's session may send ``put`` on ``key`` to S (egress) and receive S's
  ``declare_subscriber`` (ingress), and S's session the reverse; queries likewise with ``query`` /
  ``reply`` / ``declare_queryable``. Default deny also blocks one's own traffic, hence both directions.
  A same-CA certificate with CN ``intruder`` connects but matches no subject: its puts are dropped on
  ingress, and nothing is sent to it (it cannot even see the state streams).
* **Signed frames**: master and slave sign every frame with HMAC-SHA256 under ``hmac.key``
  (:func:`common.messages.encode` with a key) and drop, and count as ``bad_signature``, any frame whose MAC
  fails. The relay (role ``link``) never holds the key: it forwards frames unchanged and cannot forge or
  alter them.
* The master keeps no listening socket (``listen/endpoints = []``, written by ``build_zenoh_config``);
  multicast scouting and gossip stay off (a rogue cannot discover the slave through a peer).

Key expressions (session ``S``): ``teleop/S/master/state`` and ``teleop/S/slave/state`` (the sides,
``link.transport.keys``), ``teleop/S/master/raw`` and ``teleop/S/slave/raw`` (into the relay),
``teleop/S/link/config`` (the relay's control queryable, queried by the ``operator``), and
``teleop/S/estop`` (the emergency stop of :mod:`link.estop`: put by the ``operator`` identity -- ``teleop estop
--secure DIR`` with the ``operator`` certificate, signing with ``hmac.key`` --, forwarded between the sides and
echoed back to the tool as its acknowledgement). No other identity may stop the sides: a same-CA intruder
cannot even do that. ``teleop/S/hello/<role>`` and ``teleop/S/hello-raw/<role>`` carry the start handshake
(its epochs and clock readings, not signed: the TLS identity and these rules say who sent them; a wrong tick 0
from a peer holding a side's certificate is beyond this profile's adversary). The relay's liveliness token
(``teleop/S/alive/link``) is granted to the sides (``LIVELINESS``: they ask for it when their handshake finds no
peer in relay placement, to say whether the relay is up); the sides' own tokens are granted to nobody, so
``python -m link.health`` (compose's health check, which runs without a certificate) does not work under this
profile.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import stat
from pathlib import Path

from common.params import ConfigError

#: Every role with a certificate. ``operator``: the operator's tools (emergency stop, relay control).
ROLES = ("master", "slave", "link", "operator")
#: Roles that sign and check frames (hold ``hmac.key``).
SIGNING_ROLES = ("master", "slave")
CA_CERT, HMAC_KEY = "ca.pem", "hmac.key"
HMAC_KEY_BYTES = 32

#: (key suffix after ``teleop/<session>/``, publishing role, subscribing role): every put the profile allows.
PUBLICATIONS = (
    ("master/state", "master", "slave"),     # inline placement: master -> slave
    ("slave/state", "slave", "master"),      # inline placement: slave -> master
    ("master/raw", "master", "link"),        # relay placement: master -> relay -> slave
    ("master/state", "link", "slave"),
    ("slave/raw", "slave", "link"),          # relay placement: slave -> relay -> master
    ("slave/state", "link", "master"),
    ("estop", "operator", "master"),         # emergency stop (link.estop): the operator's tool to a side,
    ("estop", "operator", "slave"),
    ("estop", "master", "slave"),            # a side forwards what it applied to its peer,
    ("estop", "slave", "master"),
    ("estop", "master", "operator"),         # and back to the tool (its acknowledgement)
    ("estop", "slave", "operator"),
    # the start handshake (link/handshake.py: tick 0 agreed without --start-at); missing until issue 9's
    # follow-up, so a secure pair started as README says waited 60 s and exited 3 ("peer never heard")
    ("hello/master", "master", "slave"),     # inline placement
    ("hello/slave", "slave", "master"),
    ("hello-raw/master", "master", "link"),  # relay placement: the relay forwards hello-raw -> hello
    ("hello/master", "link", "slave"),
    ("hello-raw/slave", "slave", "link"),
    ("hello/slave", "link", "master"),
)
#: (key suffix, declaring role, observing role): every liveliness token the profile lets a peer see (declared
#: by the first role; the second may receive its declaration, ask for it and get the answer).
LIVELINESS = (
    ("alive/link", "link", "master"),        # link.handshake.relay_presence: "the relay is up" / "no relay seen"
    ("alive/link", "link", "slave"),
)
#: (key suffix, querying role, answering role): every query the profile allows.
QUERIES = (
    ("link/config", "operator", "link"),     # teleop link get|set -> the relay
)


@dataclasses.dataclass(frozen=True)
class SecureProfile:
    """What :func:`load_profile` found valid in a secure directory for one role (paths are absolute)."""

    directory: Path
    role: str
    ca_path: Path
    cert_path: Path
    key_path: Path
    common_name: str
    not_after: datetime.datetime
    hmac_key: bytes | None      #: the message key (master, slave; operator if present); None for the relay
    names: tuple[str, ...] = ()  #: the certificate's subject alternative names (IP addresses and DNS names)


# ------------------------------------------------------------------------------------------------ loading
def _read(path: Path, what: str) -> bytes:
    if not path.exists():
        raise ConfigError(f"secure profile: {what} {str(path)!r}: no such file (make the directory with "
                          f"'teleop pki init DIR')")
    if not path.is_file():
        raise ConfigError(f"secure profile: {what} {str(path)!r}: not a regular file")
    try:
        return path.read_bytes()
    except OSError as e:
        raise ConfigError(f"secure profile: {what} {str(path)!r}: cannot be read: {e.strerror or e}") from None


def _check_private(path: Path, what: str) -> None:
    mode = path.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(f"secure profile: {what} {str(path)!r}: mode {oct(mode & 0o777)[2:]} lets other users "
                          f"read it; run 'chmod 600 {path}'")
    if path.stat().st_uid != os.geteuid():
        raise ConfigError(f"secure profile: {what} {str(path)!r}: owned by uid {path.stat().st_uid}, not by this "
                          f"user ({os.geteuid()})")


def _cn(cert) -> str | None:
    from cryptography.x509.oid import NameOID

    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else None


def load_profile(directory: str | os.PathLike, role: str,
                 now: datetime.datetime | None = None) -> SecureProfile:
    """Load and validate the secure directory for ``role``; one :class:`ConfigError` names the first problem.

    Checks: the directory exists; ``ca.pem`` is a CA certificate; ``ROLE.pem`` parses, carries CN = ``role``,
    is signed by that CA and valid now (not expired, not yet valid); ``ROLE.key`` is a private key matching
    the certificate, owned by this user and not readable by group or others; for master and slave
    ``hmac.key`` holds exactly 32 bytes, mode 0600 as well (the operator loads it when present; the relay
    never).
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec, rsa

    if role not in ROLES:
        raise ConfigError(f"secure profile: role {role!r} is not one of {', '.join(ROLES)}")
    d = Path(directory).expanduser()
    if not d.exists():
        raise ConfigError(f"--secure {str(directory)!r}: no such directory (make it with 'teleop pki init "
                          f"{directory}')")
    if not d.is_dir():
        raise ConfigError(f"--secure {str(directory)!r}: not a directory")
    d = d.resolve()
    now = now or datetime.datetime.now(datetime.timezone.utc)
    ca_path, cert_path, key_path = d / CA_CERT, d / f"{role}.pem", d / f"{role}.key"

    def load_cert(path: Path, what: str):
        data = _read(path, what)
        try:
            return x509.load_pem_x509_certificate(data)
        except ValueError:
            raise ConfigError(f"secure profile: {what} {str(path)!r}: not a PEM X.509 certificate") from None

    ca = load_cert(ca_path, "CA certificate")
    try:
        bc = ca.extensions.get_extension_for_class(x509.BasicConstraints).value
    except x509.ExtensionNotFound:
        bc = None
    if bc is None or not bc.ca:
        raise ConfigError(f"secure profile: CA certificate {str(ca_path)!r}: not a CA certificate "
                          f"(BasicConstraints CA:TRUE missing)")
    cert = load_cert(cert_path, f"{role} certificate")
    cn = _cn(cert)
    if cn != role:
        raise ConfigError(f"secure profile: {role} certificate {str(cert_path)!r}: common name is {cn!r}, "
                          f"expected {role!r}")
    try:
        cert.verify_directly_issued_by(ca)
    except Exception as e:  # InvalidSignature, ValueError (issuer name), TypeError (algorithm)
        raise ConfigError(f"secure profile: {role} certificate {str(cert_path)!r}: not issued by the CA in "
                          f"{str(ca_path)!r} ({type(e).__name__}: {e or 'signature does not verify'})") from None
    for what, c, path in (("CA certificate", ca, ca_path), (f"{role} certificate", cert, cert_path)):
        if now < c.not_valid_before_utc:
            raise ConfigError(f"secure profile: {what} {str(path)!r}: not valid before "
                              f"{c.not_valid_before_utc:%Y-%m-%d %H:%M} UTC (check this host's clock)")
        if now > c.not_valid_after_utc:
            raise ConfigError(f"secure profile: {what} {str(path)!r}: expired on "
                              f"{c.not_valid_after_utc:%Y-%m-%d %H:%M} UTC (make new ones with 'teleop pki init "
                              f"--force')")
    data = _read(key_path, f"{role} private key")
    _check_private(key_path, f"{role} private key")
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"secure profile: {role} private key {str(key_path)!r}: not an unencrypted PEM "
                          f"private key ({e})") from None
    if not isinstance(key, (ec.EllipticCurvePrivateKey, rsa.RSAPrivateKey)):
        raise ConfigError(f"secure profile: {role} private key {str(key_path)!r}: {type(key).__name__} is not "
                          f"supported (ECDSA or RSA)")
    pub = key.public_key().public_bytes(serialization.Encoding.DER,
                                        serialization.PublicFormat.SubjectPublicKeyInfo)
    if pub != cert.public_key().public_bytes(serialization.Encoding.DER,
                                             serialization.PublicFormat.SubjectPublicKeyInfo):
        raise ConfigError(f"secure profile: {role} private key {str(key_path)!r}: does not belong to the "
                          f"certificate {str(cert_path)!r}")
    hmac_key = None
    hk_path = d / HMAC_KEY
    if role in SIGNING_ROLES or (role == "operator" and hk_path.exists()):
        hmac_key = _read(hk_path, "message key")
        _check_private(hk_path, "message key")
        if len(hmac_key) != HMAC_KEY_BYTES:
            raise ConfigError(f"secure profile: message key {str(hk_path)!r}: {len(hmac_key)} bytes, expected "
                              f"exactly {HMAC_KEY_BYTES} random bytes")
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        names = tuple([str(ip) for ip in san.get_values_for_type(x509.IPAddress)]
                      + [n.lower() for n in san.get_values_for_type(x509.DNSName)])
    except x509.ExtensionNotFound:
        names = ()
    return SecureProfile(d, role, ca_path, cert_path, key_path, cn, cert.not_valid_after_utc, hmac_key, names)


# ------------------------------------------------------------------------------------------ zenoh settings
def check_endpoints(listen, connect, profile: SecureProfile | None = None, where: str = "--secure") -> None:
    """Every endpoint of a secure process must be ``tls/...``, and (with ``profile``) its host one of the
    certificate's names: ``teleop pki init`` gives every role the same names, and a connecting side checks
    the listener's certificate against the host it dialled, so a host missing there would only show as a
    connection that never comes up. Raises one ConfigError naming the endpoint."""
    import ipaddress

    from link.transport import validate_endpoint

    for flag, eps in (("--listen", listen), ("--connect", connect)):
        for ep in eps:
            proto, host, _ = validate_endpoint(ep, flag)
            if proto != "tls":
                raise ConfigError(f"{where}: {flag} {ep!r} is not a TLS endpoint; the secure profile accepts "
                                  f"only tls/HOST:PORT (e.g. tls/127.0.0.1:7447)")
            if profile is None or not profile.names:
                continue
            h = host[1:-1] if host.startswith("[") else host
            try:
                ip = ipaddress.ip_address(h)
            except ValueError:
                ip = None
            if ip is not None and ip.is_unspecified and flag == "--listen":
                continue                # 0.0.0.0 / [::]: every interface; clients dial a named one
            known = str(ip) if ip is not None else h.lower().rstrip(".")
            if known not in profile.names:
                raise ConfigError(f"{where}: {flag} {ep!r}: {h} is not among the names of the certificate "
                                  f"{str(profile.cert_path)!r} ({', '.join(profile.names)}); a TLS peer would "
                                  f"refuse it. Make the certificates with 'teleop pki init DIR --force --host {h}'")


#: what each row of PUBLICATIONS / QUERIES / LIVELINESS grants: (message, flow on the first role's session);
#: the second role's session gets the same message with the opposite flow (default deny blocks both ends)
_GRANTS = {
    "publication": (("put", "egress"), ("declare_subscriber", "ingress")),
    "query": (("query", "egress"), ("reply", "ingress"), ("declare_queryable", "ingress")),
    "liveliness": (("liveliness_token", "egress"), ("liveliness_query", "ingress"),
                   ("declare_liveliness_subscriber", "ingress"), ("reply", "egress")),
}
_OPPOSITE = {"egress": "ingress", "ingress": "egress"}


def access_rules(role: str, session: str, *, publications=PUBLICATIONS, queries=QUERIES,
                 liveliness=LIVELINESS) -> dict:
    """The ``access_control`` section for ``role``'s session: default deny; per peer role, what it may do."""
    from link.transport import keys

    keys(session)                      # validates the session name
    base = f"teleop/{session}/"
    grants: dict[str, dict[tuple[str, str], list[str]]] = {}

    def allow(peer: str, flow: str, message: str, key: str) -> None:
        lst = grants.setdefault(peer, {}).setdefault((flow, message), [])
        if key not in lst:
            lst.append(key)

    for kinds, table in (("publication", publications), ("query", queries), ("liveliness", liveliness)):
        for suffix, first, second in table:
            for message, flow in _GRANTS[kinds]:
                if role == first:
                    allow(second, flow, message, base + suffix)
                if role == second:
                    allow(first, _OPPOSITE[flow], message, base + suffix)
    rules, subjects, policies = [], [], []
    for peer in sorted(grants):
        subjects.append({"id": f"cn_{peer}", "cert_common_names": [peer], "link_protocols": ["tls"]})
        ids = []
        for (flow, message), ks in sorted(grants[peer].items()):
            rid = f"{peer}_{flow}_{message}"
            rules.append({"id": rid, "permission": "allow", "flows": [flow], "messages": [message],
                          "key_exprs": ks})
            ids.append(rid)
        policies.append({"id": f"policy_{peer}", "rules": ids, "subjects": [f"cn_{peer}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def zenoh_settings(profile: SecureProfile, session: str, *, access_control: bool = True) -> dict:
    """Zenoh config path -> JSON value for ``profile.role`` in ``session`` (written over the endpoints).

    ``access_control=False`` leaves mutual TLS on and the access control off (only for the tests' negative
    control, which shows that without it a same-CA intruder gets through)."""
    s = {
        "transport/link/protocols": ["tls"],
        "transport/link/tls/root_ca_certificate": str(profile.ca_path),
        "transport/link/tls/listen_certificate": str(profile.cert_path),
        "transport/link/tls/listen_private_key": str(profile.key_path),
        "transport/link/tls/connect_certificate": str(profile.cert_path),
        "transport/link/tls/connect_private_key": str(profile.key_path),
        "transport/link/tls/enable_mtls": True,
        "transport/link/tls/verify_name_on_connect": True,
        "transport/link/tls/close_link_on_expiration": True,
    }
    if access_control:
        s["access_control"] = access_rules(profile.role, session)
    return s


def load(directory: str | os.PathLike | None, role: str, session: str, listen=(), connect=()):
    """For a process's ``--secure DIR`` (None: not secure): ``(zenoh settings dict or None, hmac key or None)``.

    Validates the directory for ``role`` and that every endpoint is ``tls/``; raises :class:`ConfigError`."""
    if directory is None or directory == "":
        return None, None
    prof = load_profile(directory, role)
    check_endpoints(listen, connect, prof)
    return zenoh_settings(prof, session), prof.hmac_key
