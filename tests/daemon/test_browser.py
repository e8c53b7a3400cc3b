"""The live page in a real browser: headless Chromium (selenium) on `fo daemon --web`.

Skipped, saying why, where no browser can be driven (no chromium/chromedriver,
no selenium): `.ci/run` installs them on a fresh machine.
"""

from __future__ import annotations

import io
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from fo_firmware_host.daemon.client import ApiClient
from fo_firmware_host.emulated import data_dir, shipped_calibration, stop_process

pytest.importorskip("aiohttp", reason="the web extra (aiohttp) is not installed")
webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed")
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
DRIVER = shutil.which("chromedriver")
pytestmark = [
    pytest.mark.timeout(120),
    pytest.mark.skipif(CHROMIUM is None or DRIVER is None,
                       reason="no headless browser: apt-get install chromium chromium-driver"),
]
SHOTS_ENV = "FO_WEB_SCREENSHOTS"
"""A directory to save the page's screenshots in (docs/ for docs/web-view*.png)."""


def _until(what: str, cond: Callable[[], Any], timeout: float = 30.0) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


@pytest.fixture
def daemon(tmp_path: Path) -> Iterator[tuple[str, ApiClient]]:
    """`fo daemon --web 127.0.0.1:0` on the lockstep emulated module: (page URL, API client)."""
    log_path = tmp_path / "daemon.log"
    with log_path.open("w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "tools.cli", "daemon", "--link", "emu://?seed=1",
             "--socket", str(tmp_path / "fo.sock"), "--tables", str(data_dir()),
             "--table", "demo_shapes.fot", "--calibration", str(shipped_calibration(1)),
             "--no-telemetry", "--no-correction", "--web", "127.0.0.1:0"],
            stdout=log, stderr=subprocess.STDOUT)
    try:
        def url() -> str | None:
            assert proc.poll() is None, log_path.read_text()
            m = re.search(r"web page and WebSocket API on (http://\S+/)", log_path.read_text())
            return m.group(1) if m else None

        page = _until("the web server", url)
        client = ApiClient(tmp_path / "fo.sock", timeout=10.0)
        _until("idle", lambda: _state(client) == "idle")
        yield page, client
        client.close()
    finally:
        stop_process(proc, timeout=30)


def _state(client: ApiClient) -> str | None:
    try:
        return str(client.connect().request("status")["state"])
    except OSError:
        client.close()
        return None


@pytest.fixture
def browser() -> Iterator[Any]:
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    opts = Options()
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1280,1000"):
        opts.add_argument(arg)
    opts.binary_location = CHROMIUM or ""
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(DRIVER or ""), options=opts)
    driver.set_script_timeout(10)
    try:
        yield driver
    finally:
        driver.quit()


def _fo_state(driver: Any) -> dict[str, Any]:
    return driver.execute_script("return JSON.parse(JSON.stringify(window.foState || {}))")


def _view_png(driver: Any) -> bytes:
    return bytes(driver.find_element("id", "view").screenshot_as_png)


def _pixels(png: bytes) -> Any:
    import numpy as np
    from matplotlib import image

    return np.asarray(image.imread(io.BytesIO(png), format="png"))


def test_page_live_view_and_estop(daemon: tuple[str, ApiClient], browser: Any,
                                  tmp_path: Path) -> None:
    import numpy as np

    shots = Path(os.environ.get(SHOTS_ENV) or tmp_path)
    page, client = daemon
    client.request("enable")
    client.request("goto-shape", shape="bowl", duration_s=0.5)
    browser.get(page)
    _until("the page connected and enabled",
           lambda: _fo_state(browser).get("state") == "enabled")
    _until("the bowl drawn", lambda: (v := _fo_state(browser).get("view")) and v["predicted"]
           and v["target"] and "bowl" in v["target"] and v["surface"])
    time.sleep(1.0)  # the move is over: the measured pose settles
    first = _view_png(browser)
    shapes = _fo_state(browser)["view"]["shapes"]
    assert "bowl" in shapes and len(shapes) >= 2
    other = next(s for s in shapes if s != "bowl")
    client.request("goto-shape", shape=other, duration_s=0.5)
    _until(f"{other} drawn", lambda: other in (_fo_state(browser)["view"]["target"] or ""))
    time.sleep(1.0)
    second = _view_png(browser)
    a, b = _pixels(first), _pixels(second)
    assert a.shape == b.shape
    changed = np.abs(a - b).max(axis=-1) > 0.1
    assert changed.mean() > 0.005, "the 3D view did not change between two shapes"
    (shots / "web-view.png").write_bytes(browser.get_screenshot_as_png())
    # the page's state is the daemon's
    st = client.request("status")
    fo = _fo_state(browser)
    assert fo["connected"] and fo["state"] == st["state"] == "enabled"
    assert fo["faults"] == [] and fo["degraded"] == [] and fo["errors"] == []
    # one click on the e-stop stops the module (the page owns no motion)
    browser.find_element("id", "estop").click()
    _until("estop", lambda: client.request("status")["state"] == "estop", 10.0)
    _until("the page shows it", lambda: _fo_state(browser).get("state") == "estop", 10.0)
    (shots / "web-view-estop.png").write_bytes(browser.get_screenshot_as_png())
    errors = [e for e in browser.get_log("browser") if e.get("level") == "SEVERE"]
    assert errors == [], errors
