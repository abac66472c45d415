"""A report renders in headless Chromium (skipped where Chromium is not installed)."""

import numpy as np
import pytest
from matplotlib.image import imread

from gsat.report import Section, render_html
from gsat.viz.browser import find_chromium, screenshot


@pytest.mark.skipif(find_chromium() is None, reason="Chromium is not installed (Debian package `chromium`)")
def test_report_screenshot_shows_content(tmp_path):
    page = render_html("gsat report", [Section("Metrics").table(["method", "F1"], [["gsat", 0.9]] * 30)])
    html = tmp_path / "r.html"
    html.write_text(page)
    png = screenshot(html, tmp_path / "r.png", width=800, height=600)
    img = imread(png)
    assert img.shape[:2] == (600, 800)
    dark = (img[..., :3].mean(axis=2) < 0.5).mean()
    assert 0.005 < dark < 0.5  # text and table lines drawn on a white page
    assert np.unique(img[..., :3].reshape(-1, 3), axis=0).shape[0] > 10
