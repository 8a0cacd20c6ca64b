"""The device boundary in the real processes: ``teleop-master --device simulated`` and ``teleop-slave --device
FILE.py:CALLABLE`` (a driver file whose encoder gives one NaN), over Zenoh, beside the load harness when asked
(TELEOP_TEST_LOAD). The bad reading is named in the summary and never reaches the law; the run still presses the
wall within the reflex's force limit."""

import sys
import uuid
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import proc_helpers as ph  # noqa: E402

FLAKY = Path(__file__).parent / "data" / "flaky_device.py"


def test_both_sides_through_the_device_boundary(tmp_path, load_harness):
    procs = ph.Procs(ph.child_env(tmp_path))
    try:
        session = "t" + uuid.uuid4().hex[:10]
        ep = f"tcp/127.0.0.1:{ph.free_port()}"
        s = procs.start_side("slave", tmp_path / "slave", session, listen=ep, duration_s=6.0,
                             extra=["--device", f"{FLAKY}:make"])
        m = procs.start_side("master", tmp_path / "master", session, connect=ep, duration_s=6.0,
                             extra=["--device", "simulated"])
        assert ph.Procs.wait(s, 120) == 0, ph.log_text(tmp_path / "slave")
        assert ph.Procs.wait(m, 60) == 0, ph.log_text(tmp_path / "master")
    finally:
        procs.cleanup()
    ss, sm = ph.read_summary(tmp_path / "slave"), ph.read_summary(tmp_path / "master")
    assert sm["device"] == {"name": "MasterSide plant (simulated)", "bad_readings": 0, "bad_writes": 0,
                            "first_fault": None}
    dev = ss["device"]
    assert dev["name"] == "flaky test encoder (simulated RE-40)" and dev["bad_readings"] == 1
    assert dev["first_fault"].startswith("flaky test encoder (simulated RE-40): tick 30000: bad reading position=nan")
    assert "1 bad readings" in ph.log_text(tmp_path / "slave")
    assert ss["messages_received"] > 1000 and sm["messages_received"] > 1000
    assert ss["ticks_logged"] == ss["ticks_run"]
    rec = ph.read_records(tmp_path / "slave")
    assert np.all(np.isfinite(rec["position/measured"]))          # the NaN never reached the side
    assert np.max(rec["position/true"]) > 0.95                      # it reached the wall at 1 rad
    assert np.max(np.abs(rec["force/true"])) <= 1.1 * 0.03           # and the reflex held its limit
