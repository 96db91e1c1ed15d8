"""Regenerate the README's pictures from a plan folder (default: out/demo from `make demo`).

    .venv/bin/python experiments/readme_images.py [OUT]

Writes docs/images/viewer_shelf_frame.png (viewer.html in headless Chromium, 62 s into the
plan), steps_shelf_frame.png (the step contact sheet) and gantt_shelf_frame.png.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from assemblyopt.charts import gantt_png
from assemblyopt.pictures import step_pictures

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "out" / "demo"
    images = ROOT / "docs" / "images"
    images.mkdir(parents=True, exist_ok=True)
    plan = json.loads((out / "plan.json").read_text())
    (images / "gantt_shelf_frame.png").write_bytes(
        gantt_png(plan["trajectories"], f"{plan['assembly']['name']}: both arms")
    )
    sheet = next(p for p in step_pictures(out) if p.name == "contact_sheet.png")
    shutil.copy(sheet, images / "steps_shelf_frame.png")
    chromium = shutil.which("chromium")
    if chromium is None:
        print("chromium not found: viewer screenshot not updated")
        return
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run(
            [
                chromium,
                "--headless=new",
                "--no-sandbox",
                "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader",
                "--host-resolver-rules=MAP * ~NOTFOUND",
                "--proxy-server=127.0.0.1:9",
                "--window-size=800,600",
                "--virtual-time-budget=15000",
                f"--user-data-dir={profile}",
                f"--screenshot={images / 'viewer_shelf_frame.png'}",
                (out / "viewer.html").resolve().as_uri() + "#t=62",
            ],
            capture_output=True,
            check=True,
        )
    print(f"wrote {images}")


if __name__ == "__main__":
    main()
