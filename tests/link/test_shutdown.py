"""Shutdown on SIGINT/SIGTERM: the side enters its safe state, flushes its telemetry, writes its summary and
records, and exits 0 (the process runner's contract); its tick log holds one record for every tick it ran.

SIGTERM goes to the process alone (``kill PID``); SIGINT to its whole process group, as a terminal's Ctrl-C does,
so the telemetry child gets it too (it must ignore it and still log the shutdown's safe-state tail)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.runtime.ticklog import open_log

sys.path.insert(0, str(Path(__file__).resolve().parent))
import proc_helpers as ph  # noqa: E402


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_gives_safe_state_summary_and_exit_zero(tmp_path, sig):
    port = ph.free_port()
    session = f"shut{sig.value}{int(time.time() * 1e3) % 100000}"
    start = time.monotonic() + 3.0
    env = ph.child_env(tmp_path)
    slave = subprocess.Popen(ph.side_args("slave", tmp_path / "slave", session, listen=f"tcp/127.0.0.1:{port}",
                                          duration_s=60, start_at=start, rerun=f"save={tmp_path / 's.rrd'}"),
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             start_new_session=True)
    master = subprocess.Popen(ph.side_args("master", tmp_path / "master", session, connect=f"tcp/127.0.0.1:{port}",
                                           duration_s=60, start_at=start), env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    try:
        # the start instant plus 2.5 s of control, and on a loaded host (where the master may come up seconds
        # after the start instant, the slave safe until then) until the slave has been engaged most of its run,
        # so that the records below begin with a stretch of normal operation
        time.sleep(3.0 + 2.5)
        # (the run is 60 s long so that waiting up to 25 s still signals it well before half its ticks)
        got = ph.wait_engaged(tmp_path / "slave", "slave", min_s=2.5, fraction=0.6,
                              timeout_s=max(0.1, start + 25.0 - time.monotonic()))
        assert got[1] >= 0.6, f"the slave was not engaged with its master within 25 s of the start: {got}"
        if sig == signal.SIGINT:
            os.killpg(slave.pid, sig)              # Ctrl-C: the side and its children
        else:
            slave.send_signal(sig)
        out, _ = slave.communicate(timeout=30)
        assert slave.returncode == 0, out
    finally:
        for p in (slave, master):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    s = json.loads((tmp_path / "slave" / "summary.json").read_text())
    assert s["ticks_run"] < 0.5 * s["ticks_planned"]       # it stopped on the signal, not at the end
    rec = dict(np.load(tmp_path / "slave" / "records.npz"))
    assert rec["link/safe"][-1] == 1.0                     # its last recorded ticks are in the safe state
    assert rec["link/safe"][len(rec["link/safe"]) // 2] == 0.0   # and it had been engaged before
    # every tick it ran has its record, in order, none twice, the held ones and the safe-state tail included
    log = open_log(tmp_path / "slave" / "slave.ticklog")
    t = log.rows["tick"]
    assert s["ticks_run"] == s["ticks_logged"] == log.n_rows == len(rec["tick"]) > 2.0 / 1e-4
    assert np.array_equal(t, np.arange(s["first_tick"], s["end_tick"])) and np.array_equal(rec["tick"], t)
    assert log.torn_bytes == 0 and s["recorder_dropped"] == 0
    assert int(rec["timing/held"].sum()) == s["ticks_held"]
    assert np.all(rec["link/safe"][-200:] == 1.0)                 # the 20 ms tail is in the log
    assert (tmp_path / "s.rrd").stat().st_size > 0
    v = subprocess.run([str(Path(sys.executable).with_name("rerun")), "rrd", "verify", str(tmp_path / "s.rrd")],
                       capture_output=True, text=True, env=env, timeout=60)
    assert v.returncode == 0, v.stderr
