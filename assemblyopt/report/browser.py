"""Headless Chromium for looking at viewer pages without a screen (screenshots, DOM dumps).

Uses Debian's ``chromium`` (``make test`` installs it); software WebGL (SwiftShader), no
sandbox, and no network: host names resolve nowhere and traffic goes to a dead proxy.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from pathlib import Path

FLAGS: tuple[str, ...] = (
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
)


def chromium() -> str | None:
    """Path of the Chromium executable, or None."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


def run_chromium(args: list[str], timeout_s: float = 180.0) -> subprocess.CompletedProcess:
    """Run headless Chromium with :data:`FLAGS` and a throw-away profile."""
    exe = chromium()
    if exe is None:
        raise FileNotFoundError("chromium is not installed (Debian: apt install chromium)")
    with tempfile.TemporaryDirectory() as profile:
        return subprocess.run(
            [exe, *FLAGS, f"--user-data-dir={profile}", *args],
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )


def screenshot(url: str, target: Path) -> Path:
    """Save a PNG of ``url`` (800 × 600) to ``target``."""
    proc = run_chromium([f"--screenshot={target}", url])
    if not Path(target).is_file():
        raise RuntimeError(f"chromium wrote no screenshot: {proc.stderr[-500:]}")
    return Path(target)


def dump_dom(url: str) -> str:
    """The page's DOM after its scripts ran."""
    return run_chromium(["--dump-dom", url]).stdout
