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


def _central_area(img: np.ndarray) -> tuple[int, int, int, int] | None:
    """(x0, x1, y0, y1) of the viewer's central area, between the side panels and above the
    time panel: bounded by the panels' 1-px separator lines (a uniform light grey); None
    while the viewer has not laid out its panels (still loading)."""
    grey = img[..., :3].mean(axis=2)
    h, w = grey.shape

    def separators(a: np.ndarray, axis: int) -> np.ndarray:
        return np.flatnonzero((a.std(axis=axis) < 1.5) & (np.abs(a.mean(axis=axis) - 223) < 8))

    cols = separators(grey[int(0.1 * h):int(0.6 * h)], 0)
    left = [c for c in cols if 0.05 * w < c < 0.3 * w]
    right = [c for c in cols if 0.7 * w < c < 0.95 * w]
    if not (left and right):
        return None
    x0, x1 = max(left) + 1, min(right)
    rows = separators(grey[:, x0 + 10:x0 + (x1 - x0) // 2], 1)
    top = [r for r in rows if r < 0.1 * h]
    bottom = [r for r in rows if 0.6 * h < r < 0.9 * h]
    if not (top and bottom):
        return None
    return x0, x1, max(top) + 1, min(bottom)


def panel_contents(img: np.ndarray) -> dict[str, float]:
    """What each panel drew, below its title bar: for the world view and the plots the
    share of coloured pixels (data; axes, grid and labels are grey), for the log the grey
    level's spread below its header row (text rows). About 0 for a panel with no data."""
    area = _central_area(img)
    if area is None:
        return {name: 0.0 for name in PANELS}
    x0, x1, y0, y1 = area
    grey = img[..., :3].mean(axis=2)
    colour = img[..., :3].max(axis=2) - img[..., :3].min(axis=2)
    out = {}
    for name, (a, b, c, d) in PANELS.items():
        xa, xb = int(x0 + a * (x1 - x0)) + 6, int(x0 + b * (x1 - x0)) - 6
        ya, yb = int(y0 + c * (y1 - y0)) + 24, int(y0 + d * (y1 - y0)) - 4
        if name == "log":  # its table's header row ends ~50 px below; rows come after
            out[name] = float(grey[ya + 52:yb, xa:xb].std())
        else:
            out[name] = float(np.mean(colour[ya:yb, xa:xb] > 60))
    return out


def blank_panels(img: np.ndarray) -> list[str]:
    return [name for name, v in panel_contents(img).items()
            if v <= (LOG_SPREAD if name == "log" else COLOURED_SHARE)]


COLOURED_SHARE = 0.0005
LOG_SPREAD = 3.0


@pytest.mark.slow
def test_the_panel_check_tells_an_empty_panel_from_a_drawn_one():
    """The check below on two screenshots of this viewer: the run as served, and the same
    run under the blueprint's former "other metrics" rule (one newline-joined string,
    which showed that panel's axes but no data) with no warning in its log."""
    from PIL import Image

    good = np.asarray(Image.open(ROOT / "docs" / "web-viewer.png").convert("RGB"), float)
    assert blank_panels(good) == []
    bad = good.copy()  # the other-metrics panel's data and the log's rows wiped
    x0, x1, y0, y1 = _central_area(good)
    for name in ("other metrics", "log"):
        a, b, c, d = PANELS[name]
        xa, xb = int(x0 + a * (x1 - x0)) + 6, int(x0 + b * (x1 - x0)) - 6
        ya, yb = int(y0 + c * (y1 - y0)) + 24, int(y0 + d * (y1 - y0)) - 4
        top = ya + (52 if name == "log" else 0)
        bad[top:yb, xa:xb] = 255.0
    assert blank_panels(bad) == ["other metrics", "log"]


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
        # a UAV mass far outside its range: a warning, so the log panel has a row too
        [Path(sys.executable).parent / "testbed", "run", "case2", "--set", "duration=20",
         "--set", "uav.mass=0.005",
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
            from PIL import Image

            deadline = time.monotonic() + 240  # ~30 s on a quiet machine
            while time.monotonic() < deadline:
                time.sleep(5)
                page.screenshot(path=shot, timeout=120_000)
                if not blank_panels(np.asarray(Image.open(shot).convert("RGB"), float)):
                    time.sleep(5)  # the last panels' lines settle
                    page.screenshot(path=shot, timeout=120_000)
                    break
            browser.close()
        img = np.asarray(Image.open(shot).convert("RGB"), float)
        assert not blank_panels(img), f"panels with no data: {blank_panels(img)} " \
            f"({panel_contents(img)}; see {shot})"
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
