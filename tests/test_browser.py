"""viewer.html in headless Chromium (no network): loads without JavaScript errors, draws
something, and the animation moves. Skipped, with the reason, where Chromium is absent
(`make test` installs Debian's chromium first)."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed")

FLAGS = [
    "--headless=new",
    "--no-sandbox",
    "--no-first-run",
    "--disable-extensions",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--host-resolver-rules=MAP * ~NOTFOUND",
    "--proxy-server=127.0.0.1:9",
    "--window-size=800,600",
    "--virtual-time-budget=15000",
]


def _run(args: list[str], tmp_path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [CHROMIUM, *FLAGS, f"--user-data-dir={tmp_path / 'profile'}", *args],
        capture_output=True,
        text=True,
        timeout=180,
    )


def _shot(url: str, tmp_path: Path, name: str) -> np.ndarray:
    import matplotlib.image as mpimg

    target = tmp_path / f"{name}.png"
    proc = _run([f"--screenshot={target}", url], tmp_path)
    assert target.is_file(), proc.stderr[-2000:]
    return mpimg.imread(target)


def test_viewer_page_loads_without_errors_and_animates(planned: Path, tmp_path: Path) -> None:
    url = (planned / "viewer.html").resolve().as_uri()
    dom = _run(["--dump-dom", url], tmp_path).stdout
    title = re.search(r"<title>(.*?)</title>", dom, re.S)
    assert title and title.group(1).endswith("| errors 0"), (title and title.group(1), dom[:500])
    blank = _shot("about:blank", tmp_path, "blank")
    start = _shot(url + "#t=0", tmp_path, "t0")
    later = _shot(url + "#t=20", tmp_path, "t20")
    assert start.shape == blank.shape
    assert np.abs(start - blank).mean() > 0.02  # the scene is drawn
    assert np.abs(later - start).mean() > 1e-3  # and the arms have moved
