"""docker-compose.yml and the Dockerfile: the file is valid, its commands run, and the demo runs on a real engine.

Without an engine (any machine):
* ``docker-compose config -q`` accepts the file (Debian's docker-compose 1.29, no engine needed), with and without
  the relay profile; skipped when docker-compose is not installed;
* the services, their topology (master -> link -> slave in the relay profile, both sides ``--placement
  relay``), ports bound to 127.0.0.1 only, health checks behind every ``depends_on``, no ``--start-at``;
* the relay profile's three commands run as local processes on loopback for a few seconds (container paths
  and host names mapped to a temporary folder and 127.0.0.1) and frames pass through the relay.

On a real engine (tests/compose/compose_demo.py; slow: about 70 s for both when the image is cached, 3 minutes on
a loaded machine; opt-in, see below): whenever a Docker engine answers, or can be started here (dockerd installed, root: the test starts it and stops it by its pid), the
image is built from the Dockerfile on a local Debian base (``teleop-base/bookworm-py:1``, made once with
debootstrap and kept by the engine; never pulled) and the inline and relay demos are run with
docker-compose. Each run must give ../shared/checks/demo's verdicts for the process demo: both sides'
summary.json with messages received, the slave's peak force within 1.1 x its force limit, every .rrd passing
``rerun rrd verify`` with both sides in the recordings, ticks_logged == ticks_run, nothing left running (no
container, no network); the relay run must show frames forwarded by the relay. Skipped, with the reason, when
no engine, docker-compose, base image or debootstrap is available. They run only when asked for
(``make test-compose``, i.e. TELEOP_COMPOSE_DEMO=1): `make test` keeps the engine-free part.
"""

import contextlib
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
yaml = pytest.importorskip("yaml", reason="PyYAML parses docker-compose.yml")
sys.path.insert(0, str(ROOT / "tests" / "compose"))
import compose_demo as cdemo  # noqa: E402

COMPOSE = shutil.which("docker-compose")


def _port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def compose():
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def _defaults(text: str) -> str:
    """``${NAME:-default}`` -> default (what docker-compose substitutes when NAME is unset)."""
    return re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", text)


def _cmd(svc: dict) -> list[str]:
    return shlex.split(_defaults(svc["command"]))


# ------------------------------------------------------------------------------------------------ the file
@pytest.mark.skipif(COMPOSE is None, reason="Debian's docker-compose is not installed")
@pytest.mark.parametrize("profile", [[], ["--profile", "relay"]], ids=["default", "relay"])
def test_compose_schema_valid(profile):
    p = subprocess.run([COMPOSE, "-f", str(ROOT / "docker-compose.yml"), *profile, "config", "-q"],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert p.returncode == 0, p.stderr


def test_services_and_commands():
    svc = compose()["services"]
    for name, module in (("slave", "slave"), ("master", "master"), ("link", "link"),
                         ("relay-slave", "slave"), ("relay-master", "master")):
        cmd = _cmd(svc[name])
        assert cmd[:3] == ["python", "-m", module], name
        assert "--start-at" not in cmd, f"{name}: the sides agree on their start themselves"
    assert all("relay" in svc[n].get("profiles", []) for n in ("link", "relay-slave", "relay-master"))
    assert all(not svc[n].get("profiles") for n in ("slave", "master"))


def _opt(cmd: list[str], flag: str) -> list[str]:
    return [cmd[i + 1] for i, a in enumerate(cmd) if a == flag]


def test_relay_topology():
    """master -> link -> slave: the relay connects to the slave, the master to the relay, both sides relay-placed;
    the inline master connects to the inline slave."""
    svc = compose()["services"]
    rs, lk, rm = (_cmd(svc[n]) for n in ("relay-slave", "link", "relay-master"))
    assert _opt(rs, "--placement") == ["relay"] and _opt(rm, "--placement") == ["relay"]
    assert _opt(lk, "--connect") == ["tcp/relay-slave:7447"] and _opt(lk, "--listen") == ["tcp/0.0.0.0:7448"]
    assert _opt(rm, "--connect") == ["tcp/link:7448"]
    assert _opt(rs, "--listen") == ["tcp/0.0.0.0:7447"]
    m, s = _cmd(svc["master"]), _cmd(svc["slave"])
    assert _opt(m, "--connect") == ["tcp/slave:7447"] and "--placement" not in m + s


def test_ports_loopback_only_and_health_gated():
    svc = compose()["services"]
    for name, s in svc.items():
        for p in s.get("ports", []):
            assert _defaults(p).startswith("127.0.0.1:"), (name, p)
        dep = s.get("depends_on")
        if dep:
            assert isinstance(dep, dict), f"{name}: depends_on without a condition"
            for other, cond in dep.items():
                assert cond == {"condition": "service_healthy"}, (name, other)
                assert svc[other].get("healthcheck"), other
    for name, role in {"slave": "slave", "relay-slave": "slave", "link": "link"}.items():
        test = svc[name]["healthcheck"]["test"]
        assert test[:4] == ["CMD", "python", "-m", "link.health"] and test[test.index("--role") + 1] == role


def _local(cmd: list[str], tmp: Path, ports: dict) -> list[str]:
    """A service's command on this host: container paths into ``tmp``, every tcp endpoint onto 127.0.0.1 with
    the free port standing for its container port."""
    out = []
    for a in cmd:
        a = a.replace("/scenarios", str(ROOT / "experiments" / "scenarios")).replace("/runs", str(tmp))
        a = re.sub(r"tcp/[A-Za-z0-9.-]+:(7447|7448)", lambda m: f"tcp/127.0.0.1:{ports[m[1]]}", a)
        out.append(a)
    out[0] = sys.executable
    return out


def test_relay_commands_run_locally(tmp_path):
    """The relay profile's commands as local processes, started like the containers (no shared start given: the
    sides agree on theirs over the link): frames pass master -> relay -> slave and back."""
    svc = compose()["services"]
    ports = {"7447": _port(), "7448": _port()}
    procs, outs = {}, {}
    try:
        for name in ("relay-slave", "link", "relay-master"):
            cmd = _local(_cmd(svc[name]), tmp_path, ports)
            if name != "link":
                cmd += ["--duration-s", "3", "--rerun", "off"]
            procs[name] = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                           text=True)
            time.sleep(0.3)
        for name in ("relay-slave", "relay-master"):
            outs[name] = procs[name].communicate(timeout=120)[0]
        procs["link"].send_signal(signal.SIGINT)          # the relay runs until stopped, then prints its counters
        outs["link"] = procs["link"].communicate(timeout=30)[0]
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    for n, p in procs.items():
        assert p.returncode == 0, (n, outs[n])
    for side in ("master", "slave"):
        s = json.loads((tmp_path / side / "summary.json").read_text())
        assert s["messages_received"] > 500, side
    final = [ln for ln in outs["link"].splitlines() if ln.startswith("teleop-link: {")]
    counters = json.loads(final[-1].split(": ", 1)[1])
    assert all(counters[d]["counters"]["delivered"] > 500 for d in ("to_slave", "to_master")), counters
    for side in ("master", "slave"):       # everything the side received came through the relay
        got = json.loads((tmp_path / side / "summary.json").read_text())["frames_received"]
        assert got <= counters["to_slave" if side == "slave" else "to_master"]["counters"]["delivered"], side


# ------------------------------------------------------------------------------------------------ a real engine
@pytest.fixture(scope="module")
def engine():
    """The engine and the base image, under the machine-wide lock (taken first: a concurrent session's test may
    have started the daemon it sees and stop it when done)."""
    # opt-in (make test-compose): building the image and running both profiles costs 2-4 minutes even with the
    # base image cached, which alone would take the suite past its 10-minute budget on a 2-core CI machine
    if os.environ.get("TELEOP_COMPOSE_DEMO", "0") != "1":
        pytest.skip("the demo on a real engine runs with `make test-compose` (TELEOP_COMPOSE_DEMO=1)")
    with contextlib.ExitStack() as stack:
        try:
            stack.enter_context(cdemo.machine_lock())
            e = cdemo.engine(start=True)
            stack.callback(e.close)
            base = cdemo.ensure_base(e)
        except cdemo.Unavailable as exc:
            pytest.skip(f"no Docker engine or base image: {exc}")
        yield e, base


def _demo(engine, tmp_path, profile, **kw):
    e, base = engine
    t = time.monotonic()
    r = cdemo.run(e, base, tmp_path / "run", profile, project=f"teleoptest{os.getpid()}{profile[0]}", **kw)
    facts, bad = cdemo.check(r)
    facts["total_s"] = round(time.monotonic() - t, 1)
    print(json.dumps(facts, indent=1, default=str))
    assert not bad, (bad, facts)
    return facts


@pytest.mark.slow
def test_compose_demo_inline(engine, tmp_path):
    """The default services; from the host, a Zenoh client and `teleop estop` reach them through the slave's
    published port (the stop, 2 s after both loops run, must reach both sides)."""
    facts = _demo(engine, tmp_path, "inline", estop_after_s=2.0)
    assert facts["master"]["zenoh_id"] != facts["slave"]["zenoh_id"]
    assert facts["host_health"].startswith("rc 0"), \
        f"no slave token through its published port for a Zenoh client on the host: {facts['host_health']}"


@pytest.mark.slow
def test_compose_demo_relay(engine, tmp_path):
    _demo(engine, tmp_path, "relay")
