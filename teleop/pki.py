"""``teleop pki init DIR``: the private PKI of the secure profile (``--secure DIR`` on every process).

One command makes everything a secure deployment needs, in one directory:

==================  ======  ===========================================================================
file                mode    what
==================  ======  ===========================================================================
``ca.pem``          0644    the private certificate authority (self-signed, ECDSA P-256, CA:TRUE, 10 years)
``ca.key``          0600    its private key: needed only to issue more certificates; keep it off the hosts
``ROLE.pem``        0644    one leaf certificate per role, CN = ROLE (``master``, ``slave``, ``link``,
                            ``operator``), signed by the CA, serverAuth + clientAuth, SANs: IP 127.0.0.1,
                            IP ::1, DNS localhost, every ``--host`` and ``--san`` value
``ROLE.key``        0600    the role's private key (PKCS#8 PEM, ECDSA P-256)
``hmac.key``        0600    32 random bytes: the message-signing key of master and slave (HMAC-SHA256 over
                            each encoded frame, :mod:`common.messages`); the relay never gets it
==================  ======  ===========================================================================

The roles: ``master`` and ``slave`` are the two sides; ``link`` is the relay (``teleop-link``); ``operator``
is the identity of the operator's tools (``teleop estop``, ``teleop link get|set``). Copy to each host only
what it needs (see ``docs/security.md``): ``ca.pem`` everywhere, the host's own ``ROLE.pem``/``ROLE.key``,
and ``hmac.key`` to the master and the slave (and the operator's tools, to sign an emergency stop).

``init`` refuses to write into a directory that already holds any of these files unless ``--force``; it
creates the directory (mode 0700) if needed. Certificates are valid from one hour ago (clock skew) for
``--days`` days (default 365). Loading and validating a directory for one role is
:func:`link.secure.load_profile` (the processes use it; it lives in ``link`` because they may not import
``teleop``).
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
import re
import secrets
from pathlib import Path

from common.params import ConfigError

#: Roles that get a certificate, with the CN each carries (the CN is what the access control matches).
ROLES = ("master", "slave", "link", "operator")
CA_CERT, CA_KEY, HMAC_KEY = "ca.pem", "ca.key", "hmac.key"
HMAC_KEY_BYTES = 32
CA_DAYS = 3650
DEFAULT_DAYS = 365
_DNS_RE = re.compile(r"(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}"
                     r"[A-Za-z0-9])?)*")


def files_for(roles=ROLES) -> list[str]:
    """Every file ``init`` writes, in writing order."""
    out = [CA_CERT, CA_KEY]
    for r in roles:
        out += [f"{r}.pem", f"{r}.key"]
    return out + [HMAC_KEY]


def parse_san(value: str, where: str):
    """``IP:ADDR``, ``DNS:NAME``, or a bare address / host name -> a cryptography GeneralName."""
    from cryptography import x509

    kind, sep, rest = value.partition(":")
    if sep and kind.upper() in ("IP", "DNS"):
        text = rest
        force = kind.upper()
    else:
        text, force = value, None
    text = text.strip()
    if text.startswith("[") and text.endswith("]"):
        text = text[1:-1]
    if force in (None, "IP"):
        try:
            return x509.IPAddress(ipaddress.ip_address(text))
        except ValueError:
            if force == "IP":
                raise ConfigError(f"{where} {value!r}: {text!r} is not an IP address") from None
    if not _DNS_RE.fullmatch(text):
        raise ConfigError(f"{where} {value!r}: not an IP address or DNS name (e.g. 10.0.0.2, robot.lan, "
                          f"IP:10.0.0.2, DNS:robot.lan)")
    return x509.DNSName(text.lower())


def _subject_alt_names(hosts, sans) -> list:
    from cryptography import x509

    names = [x509.IPAddress(ipaddress.ip_address("127.0.0.1")), x509.IPAddress(ipaddress.ip_address("::1")),
             x509.DNSName("localhost")]
    for where, values in (("--host", hosts), ("--san", sans)):
        for v in values:
            n = parse_san(v, where)
            if n not in names:
                names.append(n)
    return names


def _new_key():
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _name(cn: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "teleop-smc"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def make_ca(days: int = CA_DAYS, cn: str = "teleop-smc private CA", now: datetime.datetime | None = None):
    """A self-signed CA: ``(private_key, certificate)``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    now = now or datetime.datetime.now(datetime.timezone.utc)
    key = _new_key()
    name = _name(cn)
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(hours=1))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(ski, critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def make_leaf(ca_key, ca_cert, cn: str, san_names: list, days: int = DEFAULT_DAYS,
              now: datetime.datetime | None = None, not_before: datetime.datetime | None = None):
    """A leaf certificate for ``cn`` signed by the CA, usable as TLS server and client: ``(key, cert)``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID

    now = now or datetime.datetime.now(datetime.timezone.utc)
    key = _new_key()
    cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca_cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(not_before or (now - datetime.timedelta(hours=1)))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=True, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName(san_names), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    return key, cert


def key_pem(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def cert_pem(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def write_file(path: Path, data: bytes, mode: int) -> None:
    """Write ``data`` to ``path`` created with ``mode`` (never world-readable in between); replaces a file."""
    tmp = path.with_name(path.name + ".tmp")
    if tmp.exists():
        tmp.unlink()
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        os.fchmod(fd, mode)     # the umask may have cleared bits we want (0644 for certificates)
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def init(directory: str | os.PathLike, *, hosts=(), sans=(), days: int = DEFAULT_DAYS, force: bool = False,
         roles=ROLES) -> list[Path]:
    """Create the CA, one certificate per role and the HMAC key in ``directory``; return the files written.

    Raises :class:`ConfigError` (naming the file or value) when ``directory`` is a file, already holds one of
    the files and ``force`` is False, is not writable, or a host / SAN / ``days`` value is invalid.
    """
    if isinstance(days, bool) or not isinstance(days, int) or not 1 <= days <= 36500:
        raise ConfigError(f"--days: must be an integer number of days in 1..36500, got {days!r}")
    for r in roles:
        if r not in ROLES:
            raise ConfigError(f"pki role {r!r}: not one of {', '.join(ROLES)}")
    names = _subject_alt_names(hosts, sans)          # validate before touching the disk
    d = Path(directory)
    if d.exists() and not d.is_dir():
        raise ConfigError(f"pki directory {str(d)!r}: exists and is not a directory")
    existing = [f for f in files_for(roles) if (d / f).exists()]
    if existing and not force:
        raise ConfigError(f"pki directory {str(d)!r} already holds {', '.join(existing)}: refusing to overwrite "
                          f"(use --force to replace every file, which invalidates the old certificates and key)")
    try:
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
        if not os.access(d, os.W_OK | os.X_OK):
            raise PermissionError(f"no write permission for {d}")
        ca_key, ca_cert = make_ca(max(days, CA_DAYS))
        written = []

        def put(name: str, data: bytes, mode: int) -> None:
            write_file(d / name, data, mode)
            written.append(d / name)

        put(CA_CERT, cert_pem(ca_cert), 0o644)
        put(CA_KEY, key_pem(ca_key), 0o600)
        for r in roles:
            k, c = make_leaf(ca_key, ca_cert, r, names, days)
            put(f"{r}.pem", cert_pem(c), 0o644)
            put(f"{r}.key", key_pem(k), 0o600)
        put(HMAC_KEY, secrets.token_bytes(HMAC_KEY_BYTES), 0o600)
    except OSError as e:
        raise ConfigError(f"pki directory {str(d)!r}: cannot write: {e.strerror or e}") from None
    return written


# --------------------------------------------------------------------------------------------- command line
_EPILOG = """\
examples:
  teleop pki init secure/                              loopback only (127.0.0.1, ::1, localhost)
  teleop pki init secure/ --host 10.0.0.2 --host robot.lan
  teleop pki check secure/ --role slave                validate what the slave would load
  teleop-slave  --secure secure/ --listen tls/10.0.0.2:7447 ...
  teleop-master --secure secure/ --connect tls/10.0.0.2:7447 ...

Threat model and which files go to which host: docs/security.md."""


def add_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pki", help="private CA, role certificates and message key for --secure",
                       description="Make and check the files of the secure profile (mutual TLS with a private CA, "
                                   "access control by certificate common name, HMAC-signed messages).",
                       epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    psub = p.add_subparsers(dest="pki_command", metavar="{init,check}", required=True)
    pi = psub.add_parser("init", help="create the CA, the role certificates and the HMAC key in DIR",
                         description="Create DIR (mode 0700) with ca.pem/ca.key, ROLE.pem/ROLE.key for the roles\n"
                                     f"{', '.join(ROLES)} (CN = role) and hmac.key (32 random bytes).\n"
                                     "Private keys are written with mode 0600; nothing is overwritten without --force.",
                         epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    pi.add_argument("dir", metavar="DIR", help="directory to create or fill")
    pi.add_argument("--host", action="append", default=[], metavar="ADDR|NAME",
                    help="an address or DNS name a process listens on or is reached at (repeatable); added to "
                         "every certificate's SANs besides 127.0.0.1, ::1 and localhost")
    pi.add_argument("--san", action="append", default=[], metavar="IP:ADDR|DNS:NAME",
                    help="an extra subject alternative name, typed explicitly (repeatable)")
    pi.add_argument("--days", type=int, default=DEFAULT_DAYS, help=f"certificate lifetime (default {DEFAULT_DAYS})")
    pi.add_argument("--force", action="store_true", help="replace existing files (old certificates stop working)")
    pi.set_defaults(func=_cmd_init)
    pc = psub.add_parser("check", help="validate DIR for one role (what --secure DIR would load)")
    pc.add_argument("dir", metavar="DIR")
    pc.add_argument("--role", choices=ROLES, action="append", default=None,
                    help="role to check (repeatable; default: master, slave, link)")
    pc.set_defaults(func=_cmd_check)


def _cmd_init(args) -> int:
    written = init(args.dir, hosts=args.host, sans=args.san, days=args.days, force=args.force)
    for f in written:
        print(f"{oct(f.stat().st_mode & 0o777)[2:]:>4}  {f}")
    print(f"pki: CA and certificates for {', '.join(ROLES)} valid for {args.days} days; keep {CA_KEY} off the "
          f"hosts; see docs/security.md for which file goes where")
    return 0


def _cmd_check(args) -> int:
    from link.secure import load_profile

    for role in args.role or ("master", "slave", "link"):
        prof = load_profile(args.dir, role)
        print(f"{role}: ok, certificate {prof.cert_path} CN={prof.common_name}, valid until "
              f"{prof.not_after:%Y-%m-%d %H:%M} UTC" + (", HMAC key loaded" if prof.hmac_key else ""))
    return 0

