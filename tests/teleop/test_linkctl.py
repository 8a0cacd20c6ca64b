"""``teleop link get|set`` (teleop/linkctl.py): the relay's run-time control from the command line.

Unit: ``DIRECTION.KEY=VALUE`` items become one change; every bad item or flag is one line and exit status 2.
Real process: a relay (``python -m link``) alone on loopback answers ``get``, applies ``set`` (what a later
``get`` shows), refuses a bad value without changing anything (exit 1), and ``get`` on a port where no relay
runs says so (exit 1).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from common.params import ConfigError
from teleop.cli import main
from teleop.linkctl import parse_changes

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "link"))
import proc_helpers as ph  # noqa: E402


def test_items_become_one_change_per_direction():
    assert parse_changes(["to_slave.delay_ms=50", "to_master.loss_prob=0.05", "to_slave.faults=[]",
                          "to_master.reorder=true"]) == {
        "to_slave": {"delay_ms": 50, "faults": []}, "to_master": {"loss_prob": 0.05, "reorder": True}}


@pytest.mark.parametrize("item, words", [
    ("delay_ms=50", "DIRECTION.KEY=VALUE"),
    ("to_nowhere.delay_ms=5", "to_slave, to_master"),
    ("to_slave.delay_ms", "DIRECTION.KEY=VALUE"),
    ("to_slave.=5", "DIRECTION.KEY=VALUE"),
    ("to_slave.delay_ms=fast", "cannot parse the value 'fast'"),
    ("to_slave.ge.p=1", "nested keys"),
])
def test_bad_items_name_the_problem(item, words):
    with pytest.raises(ConfigError, match=words):
        parse_changes([item])


def test_an_item_given_twice_is_refused():
    with pytest.raises(ConfigError, match="given twice"):
        parse_changes(["to_slave.delay_ms=5", "to_slave.delay_ms=6"])


@pytest.mark.parametrize("argv, words", [
    (["link", "set"], "at least one"),
    (["link", "get", "to_slave.delay_ms=5"], "get takes no"),
    (["link", "get", "--connect", "nonsense"], "--connect"),
    (["link", "get", "--timeout-s", "0"], "--timeout-s"),
    (["link", "get", "--session", "a/b"], "--session"),
    (["link", "set", "x=1"], "DIRECTION.KEY=VALUE"),
])
def test_bad_flags_exit_2_with_one_line(argv, words, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and len(err.splitlines()) == 1 and "Traceback" not in err, err


def _teleop(env, *args, timeout=60):
    return subprocess.run([sys.executable, "-m", "teleop.cli", "link", *args], env=env, capture_output=True,
                          text=True, timeout=timeout, cwd=ph.ROOT)


@pytest.mark.slow
def test_get_and_set_on_a_running_relay(tmp_path):
    env = ph.child_env(tmp_path)
    procs = ph.Procs(env)
    session = "lc" + uuid.uuid4().hex[:8]
    ep = f"tcp/127.0.0.1:{ph.free_port()}"
    try:
        relay = procs.start([sys.executable, "-m", "link", "--listen", ep, "--scenario", str(ph.DEMO_SCENARIO),
                             "--session", session, "--duration-s", "120"], log=tmp_path / "relay.log")
        t_end = time.monotonic() + 30.0
        while "teleop-link: relaying" not in (tmp_path / "relay.log").read_text() and time.monotonic() < t_end:
            assert relay.poll() is None, (tmp_path / "relay.log").read_text()
            time.sleep(0.05)
        common = ["--session", session, "--connect", ep]
        got = _teleop(env, "get", *common)
        assert got.returncode == 0, got.stderr
        before = json.loads(got.stdout)
        assert before["to_slave"]["delay_ms"] == 20.0 and before["to_master"]["loss_prob"] == 0.01, before
        s = _teleop(env, "set", "to_slave.delay_ms=35", "to_master.loss_prob=0.2", *common)
        assert s.returncode == 0, s.stderr
        assert json.loads(s.stdout)["to_slave"]["delay_ms"] == 35.0
        bad = _teleop(env, "set", "to_slave.delay_ms=-1", "to_master.loss_prob=0.3", *common)
        assert bad.returncode == 1 and "refused" in bad.stderr and "to_slave.delay_ms" in bad.stderr, bad.stderr
        after = json.loads(_teleop(env, "get", *common).stdout)
        assert after["to_slave"]["delay_ms"] == 35.0 and after["to_master"]["loss_prob"] == 0.2, after
        nobody = _teleop(env, "get", "--session", session, "--connect", f"tcp/127.0.0.1:{ph.free_port()}",
                         "--timeout-s", "1")
        assert nobody.returncode == 1 and "no relay answered" in nobody.stderr, nobody.stderr
    finally:
        procs.cleanup()
