"""Every user-facing input fails with one clear message naming the problem, and nothing starts half-configured.

One table (:data:`CASES`): a command line of ``teleop``, ``teleop-master``, ``teleop-slave`` or ``teleop-link``
with one bad input (scenario file missing / not TOML / unknown key / wrong type / out of range / NaN, ``--set``
with a bad key or value, bad endpoint, ``--rerun`` mode, duration, exchange rate, watchdog, session name, Zenoh
config file missing or malformed, ``--secure`` directory missing or empty) and a fragment the error must contain.
Each command runs as a subprocess in an empty working directory of its own (all cases at once, a few in
parallel). Checked for each:

* ``test_one_clear_error``: exit status 2; stderr is exactly one line, ``PROG: error: ...``, naming the problem
  (the fragment); no traceback; nothing on stdout;
* ``test_nothing_started``: the command failed and its working directory is still empty (no run folder: the
  bad input was found before anything was created, opened or spawned).

``teleop-master`` and ``teleop-slave`` share their code (link/process.py): the slave gets every case, the
master a sample. About 50 commands; ~25 s of CPU, so ~15 s on an idle 2-vCPU machine (more under load).

"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
TIMEOUT_S = 60.0                # a bad input is found within the first second or two; this is for a hang

INPUTS = {
    "bad_syntax.toml": 'arch = "b"\nduration_s = [1\n',
    "unknown_key.toml": "nosuch = 1\n",
    "wrong_type.toml": 'duration_s = "long"\n',
    "out_of_range.toml": "duration_s = -1.0\n",
    "nan.toml": "duration_s = nan\n",
    "nested_unknown.toml": "[slave]\nforce_limt = 0.03\n",
    "bad.json5": '{ mode: "peer", listen: { endpoints: [ }\n',
    # bad both ways: the slave's default listen endpoint replaces the file's, the master's default connect
    # endpoint the file's; each must still reject the other list
    "wrong_endpoint.json5": '{ mode: "peer", listen: { endpoints: ["tcp/nohost"] }, '
                            'connect: { endpoints: ["tcp/nohost"] } }\n',
}


def _c(name, prog, args, fragment):
    return {"name": name, "prog": prog, "args": args, "fragment": fragment}


def _side_cases(prog: str) -> list[dict]:
    base = ["--no-realtime", "--rerun", "off"]
    return [
        _c(f"{prog} scenario missing", prog, ["--scenario", "{in}/missing.toml"] + base, "no such file"),
        _c(f"{prog} scenario syntax", prog, ["--scenario", "{in}/bad_syntax.toml"] + base, "invalid TOML"),
        _c(f"{prog} scenario unknown key", prog, ["--scenario", "{in}/unknown_key.toml"] + base,
           "unknown key 'nosuch'"),
        _c(f"{prog} scenario nested unknown key", prog, ["--scenario", "{in}/nested_unknown.toml"] + base,
           "force_limt"),
        _c(f"{prog} scenario wrong type", prog, ["--scenario", "{in}/wrong_type.toml"] + base,
           "duration_s: expected a number"),
        _c(f"{prog} scenario out of range", prog, ["--scenario", "{in}/out_of_range.toml"] + base,
           "duration_s: must be > 0"),
        _c(f"{prog} scenario NaN", prog, ["--scenario", "{in}/nan.toml"] + base, "duration_s: must be finite"),
        _c(f"{prog} set bad key", prog, ["--set", "slave.nosuch=1"] + base, "unknown key 'slave.nosuch'"),
        _c(f"{prog} set bad value", prog, ["--set", "duration_s=abc"] + base, "cannot parse value 'abc'"),
        _c(f"{prog} set no equals", prog, ["--set", "duration_s"] + base, "missing '='"),
        _c(f"{prog} set out of range", prog, ["--set", "to_slave.loss_prob=2"] + base, "loss_prob: must be <= 1"),
        _c(f"{prog} set NaN", prog, ["--set", "slave.force_limit=nan"] + base, "must be finite"),
        _c(f"{prog} listen no port", prog, ["--listen", "tcp/nohost"] + base, "expected PROTO/HOST:PORT"),
        _c(f"{prog} connect bad port", prog, ["--connect", "tcp/127.0.0.1:99999"] + base, "port '99999'"),
        _c(f"{prog} rerun mode", prog, ["--rerun", "bogus", "--no-realtime"], "--rerun"),
        _c(f"{prog} negative duration", prog, ["--duration-s", "-1"] + base, "--duration-s"),
        _c(f"{prog} exchange-every 0", prog, ["--exchange-every", "0"] + base, "exchange_every"),
        _c(f"{prog} exchange-every text", prog, ["--exchange-every", "x"] + base, "--exchange-every"),
        _c(f"{prog} negative watchdog", prog, ["--watchdog-ms", "-5"] + base, "watchdog_ms"),
        _c(f"{prog} zenoh config missing", prog, ["--zenoh-config", "{in}/missing.json5"] + base, "no such file"),
        _c(f"{prog} zenoh config malformed", prog, ["--zenoh-config", "{in}/bad.json5"] + base, "bad.json5"),
        _c(f"{prog} zenoh config bad endpoint", prog, ["--zenoh-config", "{in}/wrong_endpoint.json5"] + base,
           "tcp/nohost"),
        _c(f"{prog} session name", prog, ["--session", "a/b"] + base, "session name"),
        _c(f"{prog} device spec", prog, ["--device", "bogus"] + base, "expected 'simulated', MODULE:CALLABLE"),
        _c(f"{prog} device module", prog, ["--device", "nosuchmod:make"] + base, "cannot import 'nosuchmod'"),
        _c(f"{prog} device file", prog, ["--device", "{in}/missing.py:make"] + base, "no file"),
    ]


def _secure_cases(prog: str) -> list[dict]:
    base = ["--no-realtime", "--rerun", "off"]
    return [
        _c(f"{prog} secure dir missing", prog, ["--secure", "{in}/no-such-dir"] + base, "no-such-dir"),
        _c(f"{prog} secure dir empty", prog, ["--secure", "{in}/empty-dir"] + base, "ca.pem"),
    ]


def _has_secure_flag() -> bool:
    """Whether the side processes have ``--secure`` yet (it was being added alongside this test)."""
    try:
        return '"--secure"' in (ROOT / "link" / "process.py").read_text()
    except OSError:
        return False


CASES: list[dict] = (
    _side_cases("teleop-slave")
    + [c for c in _side_cases("teleop-master") if c["name"].split(" ", 1)[1] in (
        "scenario unknown key", "set bad value", "set NaN", "connect bad port", "rerun mode", "negative duration",
        "zenoh config malformed", "zenoh config bad endpoint")]
    + [
        _c("teleop experiment unknown", "teleop", ["experiment", "run", "nosuch"], "unknown experiment 'nosuch'"),
        _c("teleop experiment set bad key", "teleop", ["experiment", "run", "fig4.5", "--set", "nosuch=1"],
           "unknown key 'nosuch'"),
        _c("teleop experiment scenario syntax", "teleop",
           ["experiment", "run", "fig4.5", "--scenario", "{in}/bad_syntax.toml"], "invalid TOML"),
        _c("teleop scenario show NaN", "teleop", ["scenario", "show", "fig4.5", "--set", "duration_s=nan"],
           "must be finite"),
        _c("teleop scenario keys unknown", "teleop", ["scenario", "keys", "nosuch"], "unknown experiment"),
        _c("teleop sweep delay text", "teleop", ["sweep", "--delay-ms", "x"], "--delay-ms: 'x'"),
        _c("teleop sweep loss above 1", "teleop", ["sweep", "--loss", "2"], "--loss"),
        _c("teleop sweep workers 0", "teleop", ["sweep", "--workers", "0"], "--workers"),
        _c("teleop sweep arch", "teleop", ["sweep", "--arch", "z"], "--arch: 'z'"),
        _c("teleop sweep set bad key", "teleop", ["sweep", "--set", "nosuch=1"], "unknown key 'nosuch'"),
        _c("teleop sweep scenario wrong type", "teleop", ["sweep", "--scenario", "{in}/wrong_type.toml"],
           "duration_s"),
        _c("teleop sweep duration negative", "teleop", ["sweep", "--duration-s", "-1"], "duration_s"),
        _c("teleop demo set bad key", "teleop", ["demo", "--set", "nosuch=1", "--rerun", "off"],
           "unknown key 'nosuch'"),
        _c("teleop demo rerun mode", "teleop", ["demo", "--rerun", "bogus"], "--rerun"),
        _c("teleop demo operator kind", "teleop", ["demo", "--operator", "joystick"], "--operator"),
        _c("teleop demo operator port without web", "teleop", ["demo", "--operator-port", "8090", "--rerun", "off"],
           "--operator-port: needs --operator web"),
        _c("teleop demo operator port range", "teleop", ["demo", "--operator", "web", "--operator-port", "70000",
                                                         "--rerun", "off"], "outside 1..65535"),
        _c("teleop-master operator http port", "teleop-master",
           ["--operator-http", "127.0.0.1:http", "--no-realtime", "--rerun", "off"], "is not a number"),
        _c("teleop-master operator speed without http", "teleop-master",
           ["--operator-speed-rad-s", "1", "--no-realtime", "--rerun", "off"], "needs --operator-http"),
        _c("teleop-master operator speed zero", "teleop-master",
           ["--operator-http", "127.0.0.1:0", "--operator-speed-rad-s", "0", "--no-realtime", "--rerun", "off"],
           "operator speed"),
        _c("teleop unknown command", "teleop", ["nosuchcmd"], "nosuchcmd"),
        _c("teleop-link scenario unknown key", "teleop-link", ["--scenario", "{in}/unknown_key.toml"],
           "unknown key 'nosuch'"),
        _c("teleop-link set out of range", "teleop-link", ["--set", "to_slave.loss_prob=2"], "loss_prob"),
        _c("teleop-link period 0", "teleop-link", ["--period-ms", "0"], "--period-ms"),
        _c("teleop-link listen", "teleop-link", ["--listen", "tcp/x"], "expected PROTO/HOST:PORT"),
        _c("teleop-link connect", "teleop-link", ["--connect", "udp/300.1.1.1:7447"], "IPv4"),
        _c("teleop-link zenoh config missing", "teleop-link", ["--zenoh-config", "{in}/missing.json5"],
           "no such file"),
        _c("teleop-link zenoh config malformed", "teleop-link", ["--zenoh-config", "{in}/bad.json5"], "bad.json5"),
        _c("teleop-link negative duration", "teleop-link",
           ["--duration-s", "-1", "--listen", "tcp/127.0.0.1:{port}"], "--duration-s"),
        _c("teleop-link exchange-every 0", "teleop-link",
           ["--exchange-every", "0", "--duration-s", "0.5", "--listen", "tcp/127.0.0.1:{port}"], "exchange"),
        _c("teleop-link exchange-every text", "teleop-link", ["--exchange-every", "x"], "--exchange-every"),
    ]
    + (_secure_cases("teleop-slave") + _secure_cases("teleop-master") if _has_secure_flag()
       else [])
)


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.update(RERUN_ANALYTICS="0", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    return env


def _free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> dict:
    """Run every case (4 at a time); ``name -> (returncode, stdout, stderr, seconds, leftover files)``."""
    base = tmp_path_factory.mktemp("user_inputs")
    inputs = base / "inputs"
    inputs.mkdir()
    for name, text in INPUTS.items():
        (inputs / name).write_text(text)
    (inputs / "empty-dir").mkdir()
    env = _env()

    def one(i_case):
        i, case = i_case
        cwd = base / f"case{i:03d}"
        cwd.mkdir()
        args = [a.replace("{in}", str(inputs)).replace("{port}", str(_free_port())) for a in case["args"]]
        t0 = time.monotonic()
        try:
            p = subprocess.run([str(BIN / case["prog"]), *args], capture_output=True, text=True, cwd=cwd, env=env,
                               timeout=TIMEOUT_S, stdin=subprocess.DEVNULL)
            rc, out, err = p.returncode, p.stdout, p.stderr
        except subprocess.TimeoutExpired as e:
            rc, out, err = "timeout", str(e.stdout or ""), str(e.stderr or "")
        seconds = time.monotonic() - t0
        left = sorted(str(q.relative_to(cwd)) for q in cwd.rglob("*"))
        shutil.rmtree(cwd, ignore_errors=True)
        return case["name"], (rc, out, err, seconds, left)

    with ThreadPoolExecutor(max_workers=4) as pool:
        return dict(pool.map(one, enumerate(CASES)))


def _params():
    return [pytest.param(case, id=case["name"]) for case in CASES]


@pytest.mark.parametrize("case", _params())
def test_one_clear_error(case, results):
    rc, out, err, _, _ = results[case["name"]]
    prog = case["prog"]
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err, err
    assert rc == 2, (rc, err[-2000:])
    assert len(lines) == 1, err[-2000:]
    assert lines[0].startswith(f"{prog}: error: "), lines[0]
    assert case["fragment"] in lines[0], (case["fragment"], lines[0])
    assert out.strip() == "", out[-1000:]


@pytest.mark.parametrize("case", _params())
def test_nothing_started(case, results):
    rc, _, err, _, left = results[case["name"]]
    assert rc != 0, "the bad input was accepted"
    assert left == [], f"left behind in the working directory: {left[:10]}"


def test_the_table_covers_every_entry_point_and_input_kind():
    assert len(CASES) == len({c["name"] for c in CASES})
    progs = {c["prog"] for c in CASES}
    assert progs == {"teleop", "teleop-master", "teleop-slave", "teleop-link"}
    names = " ".join(c["name"] for c in CASES)
    for kind in ("scenario missing", "scenario syntax", "unknown key", "wrong type", "out of range", "NaN",
                 "set bad key", "set bad value", "listen", "connect", "rerun", "negative duration",
                 "exchange-every", "zenoh config missing", "zenoh config malformed"):
        assert kind in names, kind
