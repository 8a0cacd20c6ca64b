"""``teleop demo --rerun serve``: both sides streamed live into the web viewer, looked at in a real browser.

Headless Chromium (Debian's chromium and chromium-driver, driven by selenium; software WebGL through
SwiftShader, ../RECIPES: "Web viewer in headless Chromium") opens the URL the demo prints while the sides run,
and the screenshot is read back: the blueprint puts each side's loop lateness in its own panel on the bottom
row (master left, slave right), so the master's series colour must be drawn in the bottom-left panel and the
slave's in the bottom-right one, and neither in the other's (the cross-check is what makes a mixed-up or
missing side fail; `test_the_screenshot_verdict_sees_a_missing_or_mixed_side` shows it failing on doctored
copies of README's screenshot, in ``make test``). Without a browser the test skips and says what to install. It takes 45-105 s on 2 cores
(the page's WebAssembly viewer loads for 35-40 s beside the two real-time loops), so it runs with
``make test-browser``, not ``make test``.
"""

from __future__ import annotations

import os
import re
import shutil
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

#: each side's loop-lateness series colour (common.runtime.recorder._PALETTE, channel 10 of 12 -> index 0)
MASTER_RGB, SLAVE_RGB = (31, 119, 180), (255, 127, 14)


def _count(region: np.ndarray, rgb) -> int:
    return int((np.abs(region - np.array(rgb)).sum(axis=2) < 40).sum())


#: pixels of a side's colour its own lateness panel must show (a live run of a few seconds draws 550-800)
MIN_PIXELS = 150


def panel_problems(im: np.ndarray) -> list[str]:
    """What is wrong with a screenshot (RGB 0-255) of the viewer with the demo's blueprint: the bottom row holds
    the master's loop lateness on the left and the slave's on the right; each must draw its own side's colour
    and hardly the other's. Empty: both sides' data are where they belong."""
    h, w, _ = im.shape
    bottom = im[int(0.55 * h):int(0.85 * h)]
    left, right = bottom[:, :w // 2], bottom[:, w // 2:]
    m_left, s_right = _count(left, MASTER_RGB), _count(right, SLAVE_RGB)
    out = []
    if m_left <= MIN_PIXELS:
        out.append(f"the master's lateness panel (bottom left) shows no master data ({m_left} px)")
    if s_right <= MIN_PIXELS:
        out.append(f"the slave's lateness panel (bottom right) shows no slave data ({s_right} px)")
    if _count(left, SLAVE_RGB) >= max(m_left, 1) / 5 or _count(right, MASTER_RGB) >= max(s_right, 1) / 5:
        out.append("each lateness panel must hold its own side only")
    return out


def _read_rgb(path) -> np.ndarray:
    from matplotlib.image import imread
    return (imread(str(path))[..., :3] * 255).astype(int)


def test_the_screenshot_verdict_sees_a_missing_or_mixed_side():
    """The verdict the browser test applies, on README's real screenshot and on copies made to fail it: the
    slave's panel blanked, the master's blanked, the two halves swapped (the sides' panels mixed up)."""
    im = _read_rgb(os.path.join(ROOT, "docs", "images", "live-web-viewer.png"))
    assert panel_problems(im) == []
    h, w, _ = im.shape
    rows = slice(int(0.55 * h), int(0.85 * h))
    no_slave, no_master, swapped = im.copy(), im.copy(), im.copy()
    no_slave[rows, w // 2:] = 255
    no_master[rows, :w // 2] = 255
    swapped[rows, : w // 2], swapped[rows, w - w // 2:] = im[rows, w - w // 2:], im[rows, : w // 2]
    assert any("slave data" in p for p in panel_problems(no_slave))
    assert any("master data" in p for p in panel_problems(no_master))
    assert panel_problems(swapped), "a blueprint that swaps the sides must fail"


def test_served_demo_shows_both_sides_live_in_a_browser(tmp_path):
    require_browser()
    from selenium.common.exceptions import TimeoutException
    env = dict(os.environ, CI="1", RERUN_ANALYTICS="0", XDG_CONFIG_HOME=str(tmp_path / "xdg"),
               XDG_DATA_HOME=str(tmp_path / "xdg"), XDG_CACHE_HOME=str(tmp_path / "xdg"))
    demo = subprocess.Popen([sys.executable, "-m", "teleop.cli", "demo", "--rerun", "serve", "--duration-s", "150",
                             "--out", str(tmp_path / "run")], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env, cwd=ROOT)
    lines: list[str] = []
    url = None
    t_end = time.monotonic() + 90
    for line in demo.stdout:
        lines.append(line)
        m = re.search(r"live view in a browser: (http://127\.0\.0\.1:\d+/\?url=\S+)", line)
        if m:
            url = m.group(1)
            break
        if time.monotonic() > t_end:
            break
    rest = threading.Thread(target=lambda: lines.extend(demo.stdout), daemon=True)
    rest.start()
    driver = None
    try:
        assert url, "the demo printed no web viewer URL:\n" + "".join(lines)
        assert "rerun%2Bhttp%3A%2F%2F127.0.0.1%3A" in url          # the viewer's own gRPC relay, on loopback
        driver = headless_chrome(tmp_path / "chrome", page_load_strategy="none")   # look while it loads
        driver.get(url)
        shot = tmp_path / "live.png"
        problems = ["no screenshot taken"]
        for _ in range(40):                    # the page loads (35-40 s on 2 busy cores), the data streams in
            time.sleep(2)
            try:
                driver.save_screenshot(str(shot))
            except TimeoutException:          # the renderer is busy loading the viewer (10 s): look again
                continue
            problems = panel_problems(_read_rgb(shot))
            if not problems:
                break
        assert problems == [], problems
        if os.environ.get("TELEOP_BROWSER_SHOT"):    # README's picture: TELEOP_BROWSER_SHOT=docs/images/x.png
            shutil.copyfile(shot, os.environ["TELEOP_BROWSER_SHOT"])
    finally:
        if driver is not None:
            driver.quit()
        if demo.poll() is None:
            demo.send_signal(signal.SIGINT)        # seen: no need to run the rest (Ctrl-C: both sides stop, exit 130)
        demo.wait(timeout=150)
        rest.join(timeout=5)
    assert demo.returncode in (0, 130), "".join(lines)[-3000:]
    for role in ("master", "slave"):
        import json
        s = json.loads((tmp_path / "run" / role / "summary.json").read_text())
        tel = s["rerun"]["telemetry"]
        # streamed to the viewer (under the browser's load some rows are decimated and a final flush may time
        # out: counted in the summary, printed by the side; the tick log keeps every row)
        assert s["rerun"]["mode"] == "connect" and tel["sent"] > 0, tel
        assert s["ticks_logged"] == s["ticks_run"]
