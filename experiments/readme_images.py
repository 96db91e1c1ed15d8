"""Regenerate the README's pictures from a plan folder (default: out/demo from `make demo`).

    .venv/bin/python experiments/readme_images.py [OUT]

Writes docs/images/viewer_shelf_frame.png (viewer.html in headless Chromium, 62 s into the
plan), steps_shelf_frame.png (the step contact sheet) and gantt_shelf_frame.png.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

from assemblyopt.report.browser import chromium, screenshot
from assemblyopt.report.charts import gantt_png
from assemblyopt.report.pictures import step_pictures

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
    if chromium() is None:
        print("chromium not found: viewer screenshot not updated")
        return
    url = (out / "viewer.html").resolve().as_uri() + "#t=62"
    screenshot(url, images / "viewer_shelf_frame.png")
    print(f"wrote {images}")


if __name__ == "__main__":
    main()
