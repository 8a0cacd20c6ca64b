"""docker-compose.yml: valid, and each service's command runs outside Docker (no engine on these machines).

The file is checked with Debian's docker-compose (`docker-compose config -q`, no engine needed) when it is
installed, parsed with PyYAML otherwise (skipped when neither is available), and the master, slave and link
commands are run as local processes on loopback for a few seconds, with the container paths and host names
mapped to a temporary folder and 127.0.0.1.
"""

import json
import shlex
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
yaml = pytest.importorskip("yaml", reason="PyYAML parses docker-compose.yml")


def _port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def compose():
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="Debian's docker-compose is not installed")
def test_compose_schema_valid():
    p = subprocess.run(["docker-compose", "-f", str(ROOT / "docker-compose.yml"), "config", "-q"],
                       capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 0, p.stderr


def test_services_and_commands():
    svc = compose()["services"]
    for name, module in (("slave", "slave"), ("master", "master"), ("link", "link")):
        cmd = shlex.split(svc[name]["command"])
        assert cmd[:3] == ["python", "-m", module]


def _local(cmd: str, tmp: Path, slave_port: int, relay_port: int, start_at: float) -> list[str]:
    args = shlex.split(cmd)
    out = []
    for a in args:
        a = a.replace("/scenarios", str(ROOT / "experiments" / "scenarios")).replace("/runs", str(tmp))
        a = a.replace("tcp/0.0.0.0:7447", f"tcp/127.0.0.1:{slave_port}").replace("tcp/slave:7447",
                                                                                  f"tcp/127.0.0.1:{slave_port}")
        a = a.replace("tcp/0.0.0.0:7448", f"tcp/127.0.0.1:{relay_port}")
        out.append(a)
    out[0] = sys.executable
    return out


def test_service_commands_run_locally(tmp_path):
    svc = compose()["services"]
    sp, rp = _port(), _port()
    start = time.monotonic() + 4.0
    procs = {}
    for name in ("slave", "link", "master"):
        cmd = _local(svc[name]["command"], tmp_path, sp, rp, start)
        if name == "link":
            cmd += ["--duration-s", "7"]
        else:
            cmd += ["--duration-s", "3", "--start-at", repr(start)]
        procs[name] = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                       text=True)
        time.sleep(0.3)
    outs = {n: p.communicate(timeout=60)[0] for n, p in procs.items()}
    for n, p in procs.items():
        assert p.returncode == 0, (n, outs[n])
    for side in ("master", "slave"):
        s = json.loads((tmp_path / side / "summary.json").read_text())
        assert s["messages_received"] > 1000, side
        assert (tmp_path / side / f"{side}.rrd").exists()
