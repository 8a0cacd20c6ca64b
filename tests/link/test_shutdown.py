"""Shutdown on SIGINT/SIGTERM: the side enters its safe state, flushes its telemetry, writes its summary and
records, and exits 0 (the process runner's contract)."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import proc_helpers as ph  # noqa: E402


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_gives_safe_state_summary_and_exit_zero(tmp_path, sig):
    port = ph.free_port()
    session = f"shut{sig.value}{int(time.time() * 1e3) % 100000}"
    start = time.monotonic() + 3.0
    env = ph.child_env(tmp_path)
    slave = subprocess.Popen(ph.side_args("slave", tmp_path / "slave", session, listen=f"tcp/127.0.0.1:{port}",
                                          duration_s=30, start_at=start, rerun=f"save={tmp_path / 's.rrd'}"),
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    master = subprocess.Popen(ph.side_args("master", tmp_path / "master", session, connect=f"tcp/127.0.0.1:{port}",
                                           duration_s=30, start_at=start), env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    try:
        time.sleep(3.0 + 2.5)                      # start instant plus 2.5 s of control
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
    assert (tmp_path / "s.rrd").stat().st_size > 0
    v = subprocess.run([str(Path(sys.executable).with_name("rerun")), "rrd", "verify", str(tmp_path / "s.rrd")],
                       capture_output=True, text=True, env=env, timeout=60)
    assert v.returncode == 0, v.stderr
