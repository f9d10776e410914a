"""An experiment's report page, rendered by a real headless Chromium (Debian ``chromium`` +
``chromium-driver``, installed by ``tools/install-browser.sh`` from ``make test``).

On a small simulated run made through the real CLI: the page loads from the file system with
every image decoded, the headline score table is on the first screen (1280 x 800), the
thesis sections come after it, its links resolve, and text from the config is shown as text,
never run as markup.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from conftest import run_cli, run_cli_inprocess

DESCRIPTION = 'walk <img src=x onerror="document.title=\'pwned\'"> & <b>bold</b>'


def _driver():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    chromium, driver = shutil.which("chromium"), shutil.which("chromedriver")
    assert chromium and driver, "chromium and chromedriver are needed: run tools/install-browser.sh (make test does)"
    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1280,800",
              "--allow-file-access-from-files", "--no-first-run"):
        opts.add_argument(a)
    d = webdriver.Chrome(service=Service(executable_path=driver), options=opts)
    d.set_page_load_timeout(300)
    return d


@pytest.fixture(scope="module")
def page(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("page")
    run_cli("simulate", base / "cal", "--seed", "5", "--calibration")
    run_cli("simulate", base / "loc", "--seed", "3", "--points", "80", "--calibration-ref", "../cal")
    cfg = base / "loc" / "experiment.toml"
    text = re.sub(r"(?m)^algorithms = .*$", 'algorithms = ["ekf-normal", "ekf-separated", "rts", "batch"]',
                  cfg.read_text())
    text = re.sub(r'(?m)^description = .*$', f"description = '''{DESCRIPTION}'''", text, count=1)
    cfg.write_text(text)
    run_cli("run", base / "loc", "-q")
    run_cli_inprocess("report", base / "cal", "-q")   # in this process: one process start saved
    return base / "loc" / "artifacts" / "report" / "index.html"


def test_page_loads_with_every_image_and_the_score_table_on_the_first_screen(page):
    d = _driver()
    try:
        d.get(page.resolve().as_uri())
        assert d.execute_script("return document.readyState") == "complete"
        imgs = d.execute_script(
            "return Array.from(document.images).map(i => [i.getAttribute('src'), i.complete, i.naturalWidth])")
        assert len(imgs) >= 5, imgs  # error CDF, error over time, track view, 2 residual figures
        bad = [i for i in imgs if not (i[1] and i[2] > 0)]
        assert not bad, f"images that did not load: {bad}"
        srcs = [i[0] for i in imgs]
        for fig in ("error_cdf", "error_over_time", "track_view"):
            assert f"figures/{fig}.png" in srcs
        # the headline table: first section, entirely within the first screen
        box = d.execute_script("""
            const s = document.querySelector('main section');
            const t = s.querySelector('table');
            const r = t.getBoundingClientRect();
            return [s.id, r.top, r.bottom, window.innerHeight, t.rows.length, t.innerText];""")
        sec_id, top, bottom, height, nrows, text = box
        assert sec_id == "scores"
        assert height >= 600 and 0 <= top and bottom <= height, box  # 1280 x 800 window: ~660 px of page
        assert nrows == 1 + 4  # header + one row per estimator
        assert "RMSE" in text and "PCRLB" in text and "★" in text
        # the thesis sections come after it
        order = d.execute_script("return Array.from(document.querySelectorAll('main section')).map(s => s.id)")
        assert order[0] == "scores" and order.index("range-residuals-per-anchor") == 1, order
        assert order[-1] == "artifacts"
        # config text is text: the <img> in the description is not an element, no handler ran
        assert d.title != "pwned"
        assert d.execute_script("return document.querySelectorAll('header img, header b').length") == 0
        assert "<img src=x" in d.find_element("css selector", "header .meta").text
        # links: the calibration page and an artifact open
        hrefs = d.execute_script("return Array.from(document.querySelectorAll('nav.links a')).map(a => a.href)")
        cal = next(h for h in hrefs if h.endswith("/cal/artifacts/report/index.html"))
        d.get(cal)
        assert d.execute_script("return document.querySelectorAll('main section').length") >= 1
        assert "Range calibration" in d.page_source
    finally:
        d.quit()


def test_artifact_links_resolve(page):
    from urllib.parse import unquote

    html = page.read_text()
    links = re.findall(r'href="(\.\./[^"#]+)"', html)
    art = [u for u in links if "/artifacts/" not in u and not u.endswith("index.html")]
    assert any(u.endswith("score/scores.json") for u in art) and any(u.endswith("localize/trajectory.parquet") for u in art)
    for u in links:
        if u.endswith("reports/index.html"):
            continue  # the index over all experiments is written by `uwbloc report-index` (make all)
        assert (page.parent / unquote(u)).exists(), u
