"""The sweep report in a real headless browser (Debian's chromium driven by Playwright).

The page is loaded with every network request blocked: the test asserts that none was
attempted (but the file itself), that nothing was logged as an error, and that each plot
drew its traces as SVG (the numbers of traces follow from the study, not from the page).
"""

import os
import shutil
from pathlib import Path

import pytest

from testbed.cli import main

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# Chromium's own connections (component updates, sync, ...) stay off: the machine has no
# network, and they are not the page's
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]

pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed "
                                "(.ci/run installs it)")


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    study = root / "study.toml"
    study.write_text('scenario = "case2"\nseeds = "0-1"\n[set]\nduration = 3.0\n'
                     '[grid]\n"protocol.k2" = [6.0, 18.0]\n"protocol.k4" = [0.0, 1.0]\n')
    out = root / "out"
    assert main(["sweep", str(study), "--out", str(out), "--jobs", "2", "--quiet",
                 "--record"]) == 0
    return out


def test_report_renders_offline_without_errors(report_dir, tmp_path):
    from playwright.sync_api import sync_playwright

    page_file = report_dir / "report.html"
    url = page_file.resolve().as_uri()
    requested, errors = [], []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": 1300, "height": 900})

            def route(r):
                if r.request.url == url:
                    r.continue_()
                else:
                    requested.append(r.request.url)
                    r.abort()

            page.route("**/*", route)
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url, wait_until="load")
            page.wait_for_selector(".plot .main-svg", timeout=30_000)
            page.wait_for_timeout(500)
            plots = page.eval_on_selector_all(".plot", """els => els.map(el => {
                const gd = el.querySelector('.js-plotly-plot');
                return {label: el.dataset.label,
                        data: gd && gd.data ? gd.data.length : -1,
                        drawn: el.querySelectorAll('.scatterlayer .trace, .heatmaplayer .hm').length,
                        svgs: el.querySelectorAll('svg.main-svg').length};
            })""")
            # REPORT_SHOT: where to keep the screenshot (to look at it); default: tmp_path
            shot = Path(os.environ.get("REPORT_SHOT", tmp_path / "report.png"))
            page.screenshot(path=str(shot), full_page=True)
        finally:
            browser.close()
    assert requested == [], requested
    assert errors == [], errors
    by_label = {p["label"]: p for p in plots}
    # the study: one controller (paper), grid protocol.k2 x protocol.k4 (2 x 2), 2 seeds ->
    # one plot per varied key (runs + mean: 2 traces), one success heat map (1 trace)
    want = {"vs grid.protocol.k2": 2, "vs grid.protocol.k4": 2,
            "success protocol.k2 x protocol.k4 (paper)": 1}
    assert set(by_label) == set(want), by_label
    for label, n in want.items():
        assert by_label[label]["data"] == n, (label, by_label[label])
        assert by_label[label]["drawn"] == n, (label, by_label[label])
        assert by_label[label]["svgs"] >= 1
    assert shot.stat().st_size > 20_000
    # the runs table links each run's recording, which exists
    text = page_file.read_text()
    for i in range(8):
        assert f'href="runs/{i:05d}/run.rrd"' in text
        assert (report_dir / "runs" / f"{i:05d}" / "run.rrd").exists()


def test_report_of_a_directory_without_a_study_is_exit_2(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "study.json" in err and len(err.strip().splitlines()) == 1
