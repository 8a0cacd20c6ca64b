"""``teleop pki init`` and the secure profile's loading and Zenoh settings (no network).

Oracles are outside the code under test: the certificates are checked with the ``cryptography`` X.509 API
(chain signature, CN, SANs, key usages, validity), the modes with ``os.stat``, the access-control section
against the flows the issue asks for (default deny; subjects by certificate CN over TLS only; the master's
own puts and the slave's subscription allowed, nothing for any other name), and zenoh itself must accept
every role's settings.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import shutil
import stat
import sys
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from common.params import ConfigError
from link.secure import access_rules, check_endpoints, load, load_profile, zenoh_settings
from teleop import pki
from teleop.cli import main as cli_main

ROLES = ("master", "slave", "link", "operator")


@pytest.fixture(scope="module")
def made(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("pki") / "secure"
    pki.init(d, hosts=["10.0.0.2", "robot.lan"], sans=["IP:fd00::7", "DNS:ops.example"])
    return d


@pytest.fixture
def copy(made, tmp_path) -> Path:
    d = tmp_path / "copy"
    shutil.copytree(made, d)
    return d


def _cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_init_writes_a_ca_role_certificates_and_a_message_key(made):
    assert sorted(p.name for p in made.iterdir()) == sorted(pki.files_for())
    assert _mode(made) == 0o700
    ca = _cert(made / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert ca.extensions.get_extension_for_class(x509.KeyUsage).value.key_cert_sign
    for role in ROLES:
        c = _cert(made / f"{role}.pem")
        c.verify_directly_issued_by(ca)                       # raises if the chain is wrong
        assert c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == role
        assert not c.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        eku = c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(eku)
        san = c.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert set(san.get_values_for_type(x509.IPAddress)) == {ipaddress.ip_address(a) for a in
                                                                ("127.0.0.1", "::1", "10.0.0.2", "fd00::7")}
        assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "robot.lan", "ops.example"}
        now = datetime.datetime.now(datetime.timezone.utc)
        assert c.not_valid_before_utc < now < c.not_valid_after_utc
        assert 364 <= (c.not_valid_after_utc - now).days <= 365
        key = serialization.load_pem_private_key((made / f"{role}.key").read_bytes(), None)
        assert key.public_key().public_numbers() == c.public_key().public_numbers()
        assert _mode(made / f"{role}.key") == 0o600 and _mode(made / f"{role}.pem") == 0o644
    assert _mode(made / "ca.key") == 0o600
    assert len((made / "hmac.key").read_bytes()) == 32 and _mode(made / "hmac.key") == 0o600


def test_two_inits_make_different_keys(made, tmp_path):
    other = tmp_path / "other"
    pki.init(other)
    assert (other / "hmac.key").read_bytes() != (made / "hmac.key").read_bytes()
    with pytest.raises(Exception):
        _cert(other / "master.pem").verify_directly_issued_by(_cert(made / "ca.pem"))


def test_init_refuses_to_overwrite_without_force(made, tmp_path, capsys):
    d = tmp_path / "d"
    assert cli_main(["pki", "init", str(d)]) == 0
    before = (d / "hmac.key").read_bytes()
    assert cli_main(["pki", "init", str(d)]) == 2
    err = capsys.readouterr().err
    assert "refusing to overwrite" in err and "ca.pem" in err and "--force" in err
    assert (d / "hmac.key").read_bytes() == before
    (d / "hmac.key").unlink()
    assert cli_main(["pki", "init", str(d)]) == 2                 # one existing file is enough
    assert cli_main(["pki", "init", str(d), "--force"]) == 0
    assert (d / "hmac.key").read_bytes() != before
    assert not list(d.glob("*.tmp"))


@pytest.mark.parametrize("argv, needle", [
    (["--host", "not a host"], "--host 'not a host'"),
    (["--san", "IP:999.1.1.1"], "not an IP address"),
    (["--days", "0"], "--days"),
])
def test_init_rejects_bad_values_before_writing(tmp_path, capsys, argv, needle):
    d = tmp_path / "d"
    assert cli_main(["pki", "init", str(d), *argv]) == 2
    assert needle in capsys.readouterr().err
    assert not d.exists()


def test_init_into_a_file_fails_clearly(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(ConfigError, match="not a directory"):
        pki.init(f)


def test_check_command_validates_every_role(made, capsys):
    assert cli_main(["pki", "check", str(made)]) == 0
    out = capsys.readouterr().out
    assert all(f"{r}: ok" in out for r in ("master", "slave", "link"))


# ------------------------------------------------------------------------------------------- load_profile
def test_load_profile_gives_paths_and_the_key_to_the_sides_only(made):
    for role in ROLES:
        p = load_profile(made, role)
        assert p.common_name == role and p.cert_path == (made / f"{role}.pem").resolve()
        assert (p.hmac_key == (made / "hmac.key").read_bytes()) == (role != "link")
        assert "10.0.0.2" in p.names and "robot.lan" in p.names


def test_the_relay_needs_no_message_key(copy):
    (copy / "hmac.key").unlink()
    assert load_profile(copy, "link").hmac_key is None
    with pytest.raises(ConfigError, match=r"hmac.key.*no such file"):
        load_profile(copy, "master")


def _expect(d: Path, role: str, *needles: str, **kw) -> None:
    with pytest.raises(ConfigError) as e:
        load_profile(d, role, **kw)
    for n in needles:
        assert n in str(e.value), str(e.value)


def test_missing_directory_and_files(copy, tmp_path):
    _expect(tmp_path / "nope", "master", "no such directory", "teleop pki init")
    (copy / "slave.key").unlink()
    _expect(copy, "slave", "slave.key", "no such file")
    (copy / "ca.pem").unlink()
    _expect(copy, "master", "ca.pem", "no such file")


def test_private_keys_readable_by_others_are_refused(copy):
    os.chmod(copy / "master.key", 0o644)
    _expect(copy, "master", "master.key", "mode 644", "chmod 600")
    os.chmod(copy / "hmac.key", 0o640)
    _expect(copy, "slave", "hmac.key", "mode 640")


def test_wrong_common_name_foreign_ca_and_mismatched_key(copy, tmp_path):
    shutil.copy(copy / "master.pem", copy / "slave.pem")          # the master's certificate as the slave's
    _expect(copy, "slave", "slave.pem", "common name is 'master'")
    other = tmp_path / "other"
    pki.init(other)
    shutil.copy(other / "master.pem", copy / "master.pem")
    shutil.copy(other / "master.key", copy / "master.key")
    _expect(copy, "master", "master.pem", "not issued by the CA")
    shutil.copy(other / "link.key", copy / "link.key")            # right certificate, wrong key
    _expect(copy, "link", "link.key", "does not belong to the certificate")


def test_expired_and_not_yet_valid_certificates(made):
    later = datetime.datetime.now(datetime.timezone.utc) + datetime.timedelta(days=400)
    _expect(made, "master", "master.pem", "expired on", now=later)
    earlier = datetime.datetime.now(datetime.timezone.utc) - datetime.timedelta(days=1)
    _expect(made, "master", "not valid before", "clock", now=earlier)


def test_wrong_length_message_key_and_garbage_files(copy):
    pki.write_file(copy / "hmac.key", b"short", 0o600)
    _expect(copy, "master", "hmac.key", "5 bytes", "32")
    (copy / "ca.pem").write_text("not a certificate")
    _expect(copy, "master", "ca.pem", "not a PEM X.509 certificate")


def test_unknown_role(made):
    _expect(made, "intruder", "role 'intruder'")


# ----------------------------------------------------------------------------------------- zenoh settings
def test_endpoints_must_be_tls_and_named_in_the_certificates(made):
    prof = load_profile(made, "slave")
    check_endpoints(("tls/10.0.0.2:7447", "tls/0.0.0.0:7447"), ("tls/robot.lan:7447", "tls/[::1]:7447"), prof)
    with pytest.raises(ConfigError, match=r"--listen 'tcp/127.0.0.1:7447' is not a TLS endpoint"):
        check_endpoints(("tcp/127.0.0.1:7447",), (), prof)
    with pytest.raises(ConfigError, match=r"10\.0\.0\.9 is not among the names.*--host 10\.0\.0\.9"):
        check_endpoints((), ("tls/10.0.0.9:7447",), prof)
    assert load(None, "slave", "s", ("tcp/127.0.0.1:1",), ()) == (None, None)


def _grants(acl: dict, cn: str) -> set[tuple[str, str, str]]:
    """(flow, message, key) allowed for the subject matching certificate CN ``cn``."""
    subs = {s["id"] for s in acl["subjects"] if cn in s.get("cert_common_names", ())}
    rules = {r["id"]: r for r in acl["rules"]}
    out = set()
    for pol in acl["policies"]:
        if subs & set(pol["subjects"]):
            for rid in pol["rules"]:
                r = rules[rid]
                assert r["permission"] == "allow"
                out |= {(f, m, k) for f in r["flows"] for m in r["messages"] for k in r["key_exprs"]}
    return out


def test_access_control_allows_exactly_the_needed_flows():
    slave = access_rules("slave", "s1")
    assert slave["enabled"] and slave["default_permission"] == "deny"
    for sub in slave["subjects"]:          # a subject without a CN, or not TLS-only, would match everyone
        assert sub["cert_common_names"] and sub["link_protocols"] == ["tls"] and set(sub) == {
            "id", "cert_common_names", "link_protocols"}
    from_master = _grants(slave, "master")
    assert ("ingress", "put", "teleop/s1/master/state") in from_master
    assert ("egress", "declare_subscriber", "teleop/s1/master/state") in from_master
    assert ("egress", "put", "teleop/s1/slave/state") in from_master
    assert ("ingress", "declare_subscriber", "teleop/s1/slave/state") in from_master
    assert not any(k.endswith("/slave/state") and m == "put" and f == "ingress" for f, m, k in from_master)
    assert _grants(slave, "intruder") == set() and _grants(slave, "") == set()
    # the relay may put the master's state to the slave (relay placement); the operator only the estop
    assert ("ingress", "put", "teleop/s1/master/state") in _grants(slave, "link")
    assert {k for _, m, k in _grants(slave, "operator") if m == "put"} == {"teleop/s1/estop"}
    master = access_rules("master", "s1")
    assert ("egress", "put", "teleop/s1/master/state") in _grants(master, "slave")
    assert ("ingress", "put", "teleop/s1/master/state") not in _grants(master, "slave")
    relay = access_rules("link", "s1")
    op = _grants(relay, "operator")
    assert {("ingress", "query", "teleop/s1/link/config"), ("egress", "reply", "teleop/s1/link/config")} <= op
    assert not any(m == "query" for _, m, _ in _grants(relay, "master") | _grants(relay, "slave"))
    with pytest.raises(ConfigError, match="session name"):
        access_rules("slave", "bad/name")


@pytest.mark.parametrize("role", ROLES)
def test_zenoh_accepts_every_roles_settings(made, role):
    import json

    from link.transport import ZenohEndpointConfig, build_zenoh_config

    extra = zenoh_settings(load_profile(made, role), "s1")
    listen = ("tls/127.0.0.1:7447",) if role in ("slave", "link") else ()
    zc, warnings = build_zenoh_config(ZenohEndpointConfig(listen=listen, connect=()), extra)
    tls = json.loads(zc.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["listen_certificate"].endswith(f"{role}.pem")
    assert json.loads(zc.get_json("access_control/default_permission")) == "deny"
    assert json.loads(zc.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(zc.get_json("listen/endpoints")) == list(listen)


def test_process_refuses_a_bad_secure_directory_before_starting(made, tmp_path):
    import subprocess

    root = Path(__file__).resolve().parents[2]
    env = dict(os.environ, PYTHONPATH=str(root))
    for argv, needle in (
        (["--secure", str(tmp_path / "none")], "no such directory"),
        (["--secure", str(made), "--listen", "tcp/127.0.0.1:7447"], "is not a TLS endpoint"),
    ):
        r = subprocess.run([sys.executable, "-m", "slave", "--out", str(tmp_path / "o"), "--rerun", "off",
                            "--no-realtime", *argv], capture_output=True, text=True, timeout=60, cwd=root, env=env)
        assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr
