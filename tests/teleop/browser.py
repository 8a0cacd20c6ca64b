"""Headless Chromium for the browser tests (``make test-browser``): Debian's chromium and chromium-driver driven
by selenium; software WebGL through SwiftShader (../RECIPES: "Web viewer in headless Chromium")."""

from __future__ import annotations

import os
import shutil

import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
DRIVER = shutil.which("chromedriver")


def require_browser():
    """selenium's (webdriver, Options, Service), or skip saying what is missing."""
    if os.environ.get("TELEOP_BROWSER_TEST", "0") != "1":
        pytest.skip("the browser tests run with `make test-browser` (TELEOP_BROWSER_TEST=1): 1-3 minutes here")
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.options import Options
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        pytest.skip("selenium is not installed (pip install -e '.[dev]')")
    if not CHROMIUM or not DRIVER:
        pytest.skip("no headless browser: apt-get install chromium chromium-driver")
    return webdriver, Options, Service


def headless_chrome(profile_dir, page_load_strategy: str = "normal"):
    """A headless Chromium that reaches 127.0.0.1 only (every other host name resolves to nothing)."""
    webdriver, Options, Service = require_browser()
    o = Options()
    for a in ("--headless", "--no-sandbox", "--disable-background-networking", "--disable-component-update",
              "--disable-sync", "--no-first-run", "--enable-unsafe-swiftshader", "--window-size=1600,900",
              f"--user-data-dir={profile_dir}", "--host-resolver-rules=MAP * ~NOTFOUND , EXCLUDE 127.0.0.1"):
        o.add_argument(a)
    o.binary_location = CHROMIUM
    o.page_load_strategy = page_load_strategy
    return webdriver.Chrome(options=o, service=Service(DRIVER))
