"""`testbed run --serve`: a short run served on loopback, opened in headless Chromium
(Debian's, driven by Playwright), and looked at: the world view and every panel of the
recording's layout must draw something."""

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
# software WebGL: Rerun's viewer draws in headless Chromium only with it
CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--ignore-gpu-blocklist"]
VIEWPORT = {"width": 1600, "height": 1000}

# the recording's layout on that page, as fractions of the viewer's central area (the
# blueprint: the world 3/5 of the width, then a column of errors, distances, energy,
# other metrics and log with shares 2, 2, 1, 1, 1)
PANELS = {
    "world": (0.0, 0.6, 0.0, 1.0),
    "errors": (0.6, 1.0, 0.0, 2 / 7),
    "distances": (0.6, 1.0, 2 / 7, 4 / 7),
    "energy": (0.6, 1.0, 4 / 7, 5 / 7),
    "other metrics": (0.6, 1.0, 5 / 7, 6 / 7),
    "log": (0.6, 1.0, 6 / 7, 1.0),
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _central_area(img: np.ndarray) -> tuple[int, int, int, int]:
    """(x0, x1, y0, y1) of the viewer's central area: between the side panels and above
    the time panel, found as the largest block of rows/columns bounded by the panels'
    1-px separator lines (uniform grey columns and rows spanning most of the page)."""
    grey = img.mean(axis=2)
    h, w = grey.shape

    def lines(a: np.ndarray, axis: int) -> np.ndarray:
        # a separator: one colour along most of its length, different from its neighbours
        std = a.std(axis=axis)
        return np.flatnonzero(std < 1.0)

    cols = lines(grey[int(0.1 * h):int(0.6 * h)], 0)
    left = [c for c in cols if 0.05 * w < c < 0.3 * w]
    right = [c for c in cols if 0.7 * w < c < 0.95 * w]
    x0 = max(left) + 2 if left else int(0.125 * w)
    x1 = min(right) - 2 if right else int(0.81 * w)
    rows = lines(grey[:, x0:x1], 1)
    top = [r for r in rows if r < 0.1 * h]
    bottom = [r for r in rows if 0.6 * h < r < 0.9 * h]
    y0 = max(top) + 2 if top else int(0.04 * h)
    y1 = min(bottom) - 2 if bottom else int(0.75 * h)
    return x0, x1, y0, y1


def panel_spreads(img: np.ndarray) -> dict[str, float]:
    """The standard deviation of the grey level inside each panel (less its title bar and
    border): about 0 for a panel that drew nothing."""
    x0, x1, y0, y1 = _central_area(img)
    grey = img[..., :3].mean(axis=2)
    out = {}
    for name, (a, b, c, d) in PANELS.items():
        xa, xb = x0 + a * (x1 - x0), x0 + b * (x1 - x0)
        ya, yb = y0 + c * (y1 - y0), y0 + d * (y1 - y0)
        inner = grey[int(ya) + 24:int(yb) - 4, int(xa) + 6:int(xb) - 6]  # below the title
        out[name] = float(inner.std()) if inner.size else 0.0
    return out


@pytest.mark.slow
def test_a_served_run_draws_every_panel_in_headless_chromium(tmp_path):
    chromium = shutil.which("chromium")
    playwright = pytest.importorskip("playwright.sync_api")
    if chromium is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed (.ci/run installs it)")
        pytest.skip("chromium is not installed")
    web, grpc = _free_port(), _free_port()
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [Path(sys.executable).parent / "testbed", "run", "case2", "--set", "duration=20",
         "--serve", "--web-port", str(web), "--grpc-port", str(grpc), "--out", str(out),
         "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True, env=dict(os.environ, RERUN_ANALYTICS="0"))
    try:
        url = None
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:  # the URL, then the run's end
            line = proc.stdout.readline()
            if not line:
                break
            if "watch in a browser:" in line:
                url = line.split("watch in a browser:", 1)[1].strip()
            if "serving the recording" in line:
                break
        assert url and url.startswith(f"http://127.0.0.1:{web}/"), proc.stderr.read()
        assert (out / "summary.json").exists()  # the run is done; the server keeps it

        external = []
        with playwright.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport=VIEWPORT)

            def route(r):  # nothing leaves the machine
                if r.request.url.startswith("http://127.0.0.1"):
                    r.continue_()
                else:
                    external.append(r.request.url)
                    r.abort()

            page.route("**/*", route)
            page.goto(url)
            shot = tmp_path / "viewer.png"
            spreads = {}
            deadline = time.monotonic() + 240  # ~30 s on a quiet machine
            while time.monotonic() < deadline:
                time.sleep(5)
                page.screenshot(path=shot, timeout=120_000)
                from PIL import Image

                spreads = panel_spreads(np.asarray(Image.open(shot).convert("RGB"), float))
                if min(spreads.values()) > 8.0:
                    time.sleep(5)  # the last panels' lines settle
                    page.screenshot(path=shot, timeout=120_000)
                    break
            browser.close()
        spreads = panel_spreads(np.asarray(Image.open(shot).convert("RGB"), float))
        blank = [name for name, s in spreads.items() if s <= 8.0]
        assert not blank, f"panels that drew nothing: {blank} ({spreads}; see {shot})"
        assert all(not u.startswith("http://127.0.0.1") for u in external)
    finally:
        os.killpg(proc.pid, signal.SIGINT)  # testbed stops its web viewer's process group
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    for port in (web, grpc):  # the server is gone with it
        with socket.socket() as s:
            assert s.connect_ex(("127.0.0.1", port)) != 0
