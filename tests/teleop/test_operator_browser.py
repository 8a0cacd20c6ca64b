"""A person at the controls, in a real browser: ``teleop demo --operator web`` with headless Chromium moving
the page's slider (issue 12, part 1).

The test drives the page as a person would: it waits for the page to show live data, drags the slider into
free space, then past the wall, then back (the slider's value set and its ``input`` event fired, which is what
a drag does; and one arrow-key press, the page's nudge). It reads what the page shows, and afterwards the
slave's own records: the slave follows the hand in free space, the reflex holds the contact force at its limit
at the wall (never above 1.1x), and the slave comes back when the hand does. About 60-90 s on 2 cores (the
demo's real-time loops beside the browser): ``make test-browser``, not ``make test``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))   # browser.py
from browser import headless_chrome, require_browser  # noqa: E402

sys.path.insert(0, os.path.join(ROOT, "tests", "link"))   # proc_helpers
from proc_helpers import free_port as _free_port  # noqa: E402


def _shown(driver, el: str) -> float | None:
    txt = driver.find_element("id", el).text.strip()
    try:
        return float(txt)
    except ValueError:
        return None


def _wait_for(driver, cond, timeout_s: float, what: str):
    t_end = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < t_end:
        last = {k: _shown(driver, k) for k in ("target", "xm", "xs", "ff", "fs", "fl")}
        if cond(last):
            return last
        time.sleep(0.2)
    pytest.fail(f"{what}: not seen within {timeout_s:g} s; the page showed {last}")


def _drag(driver, x: float) -> None:
    driver.execute_script("const s = document.getElementById('slider'); s.value = arguments[0]; "
                          "s.dispatchEvent(new Event('input', {bubbles: true}));", str(x))


def test_a_person_moves_the_slider_and_the_slave_follows_and_holds_at_the_wall(tmp_path):
    require_browser()
    port = _free_port()
    out = tmp_path / "run"
    demo = subprocess.Popen([sys.executable, "-m", "teleop.cli", "demo", "--operator", "web", "--operator-port",
                             str(port), "--duration-s", "120", "--rerun", "off", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                            env=dict(os.environ, CI="1"))
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(demo.stdout), daemon=True)
    reader.start()
    driver = None
    marks = {}
    try:
        url = f"http://127.0.0.1:{port}/"
        driver = headless_chrome(tmp_path / "chrome")
        t_end = time.monotonic() + 90
        while True:                                     # the master serves the page once it is built
            try:
                driver.get(url)
                if driver.find_elements("id", "slider"):
                    break
            except Exception:
                pass
            assert time.monotonic() < t_end and demo.poll() is None, "no operator page:\n" + "".join(lines)
            time.sleep(0.5)
        _wait_for(driver, lambda s: s["xs"] is not None and s["fl"] == 30.0, 60, "live data from the slave")
        # free space: the hand to 0.6 rad, the master and the slave follow (the wall is at 1 rad)
        _drag(driver, 0.6)
        marks["free"] = _wait_for(driver, lambda s: s["xs"] is not None and abs(s["xs"] - 0.6) < 0.02
                                  and abs(s["xm"] - 0.6) < 0.02, 20, "the slave following to 0.6 rad")
        # past the wall: the hand to 1.4 rad; the slave stops at the wall, the reflex holds its force limit
        _drag(driver, 1.4)
        marks["wall"] = _wait_for(driver, lambda s: s["fs"] is not None and s["fs"] > 0.9 * 30.0
                                  and s["xm"] > 1.3, 20, "the reflex holding at the wall")
        assert marks["wall"]["xs"] < 1.05                # at the wall (1 rad), not through it
        assert marks["wall"]["fs"] <= 1.1 * 30.0
        # the operator feels it: the master pushes the hand back (-x) with the slave's contact force (thesis
        # convention: each force on its side's environment, f_m = -beta f_s in contact)
        assert marks["wall"]["ff"] < -0.5 * 30.0
        time.sleep(2.0)                                  # hold it there
        # a key press on the page nudges the target (ArrowLeft: -10 mrad)
        before = _shown(driver, "target")
        driver.find_element("tag name", "body").send_keys("\ue012")     # Keys.ARROW_LEFT
        _wait_for(driver, lambda s: s["target"] is not None and abs(s["target"] - (before - 0.01)) < 1e-6, 5,
                  "the arrow key's nudge")
        # back into free space: the slave leaves the wall
        _drag(driver, 0.3)
        marks["back"] = _wait_for(driver, lambda s: s["xs"] is not None and abs(s["xs"] - 0.3) < 0.02
                                  and abs(s["fs"]) < 1.0, 20, "the slave back at 0.3 rad")
    finally:
        if driver is not None:
            driver.quit()
        if demo.poll() is None:
            demo.send_signal(signal.SIGINT)
        demo.wait(timeout=120)
        reader.join(timeout=5)
    assert demo.returncode in (0, 130), "".join(lines)[-3000:]
    text = "".join(lines)
    assert f"open http://127.0.0.1:{port}/" in text
    # the slave's own records (true contact force, not the page's): the reflex held 1.1x its limit
    rec = np.load(out / "slave" / "records.npz")
    f = rec["force/true"]
    x = rec["position/true"]
    assert np.nanmax(f) <= 1.1 * 0.03, np.nanmax(f)
    assert np.nanmax(f) >= 0.9 * 0.03                   # it did reach the limit
    assert np.nanmax(x) < 1.05
    ms = json.loads((out / "master" / "summary.json").read_text())
    assert ms["operator"]["targets_set"] >= 3 and ms["operator"]["url"] == f"http://127.0.0.1:{port}/"
    print("seen on the page:", marks, "slave peak force", float(np.nanmax(f)))
