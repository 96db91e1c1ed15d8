"""viewer.html in headless Chromium (no network): loads without JavaScript errors, draws
something, and the animation moves. Skipped, with the reason, where Chromium is absent
(`make test` installs Debian's chromium first)."""

from __future__ import annotations

import re
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from assemblyopt.report.browser import chromium, dump_dom, screenshot

pytestmark = pytest.mark.skipif(chromium() is None, reason="chromium is not installed")


def test_viewer_page_loads_without_errors_and_animates(planned: Path, tmp_path: Path) -> None:
    url = (planned / "viewer.html").resolve().as_uri()
    dom = dump_dom(url)
    title = re.search(r"<title>(.*?)</title>", dom, re.S)
    assert title and title.group(1).endswith("| errors 0"), (title and title.group(1), dom[:500])
    blank = mpimg.imread(screenshot("about:blank", tmp_path / "blank.png"))
    start = mpimg.imread(screenshot(url + "#t=0", tmp_path / "t0.png"))
    later = mpimg.imread(screenshot(url + "#t=20", tmp_path / "t20.png"))
    assert start.shape == blank.shape
    assert np.abs(start - blank).mean() > 0.02  # the scene is drawn
    assert np.abs(later - start).mean() > 1e-3  # and the arms have moved
