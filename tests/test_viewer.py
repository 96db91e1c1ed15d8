"""viewer.html: a self-contained meshcat page with one node per part and robot body."""

from __future__ import annotations

import base64
import json
import re

import umsgpack

from assemblyopt.viewer import plan_scene
from tests.test_plan import planned  # noqa: F401  (the module-scoped plan fixture)


def test_scene_has_every_part_and_robot_body(planned) -> None:  # noqa: F811
    from assemblyopt.plan import robots_from_plan

    plan = json.loads((planned / "plan.json").read_text())
    scene = plan_scene(planned)
    robots = robots_from_plan(plan)
    parts = {n for n in scene.nodes if n.startswith("/assemblyopt/parts/")}
    assert parts == {f"/assemblyopt/parts/{p}/shape" for p in plan["assembly"]["parts"]}
    for role, r in robots.items():
        bodies = {n for n in scene.nodes if n.startswith(f"/assemblyopt/{role}/")}
        assert len(bodies) == len(r.geometry.geometryObjects)
    assert abs(scene.duration_s - plan["trajectories"][-1]["t"][-1]) < 0.2


def test_static_page_is_self_contained_and_animated(planned) -> None:  # noqa: F811
    page = (planned / "viewer.html").read_text()
    # no external script, style or image is loaded: everything is inline
    assert not re.search(r"<(script|img|iframe)[^>]*\ssrc=", page)
    assert not re.search(r"<link[^>]*href=", page)
    blobs = json.loads(re.search(r"var blobs = (\[.*?\]);", page, re.S).group(1))
    commands = [umsgpack.unpackb(base64.b64decode(b)) for b in blobs]
    kinds = {c["type"] for c in commands}
    assert {"set_object", "set_transform", "set_animation"} <= kinds
    anim = next(c for c in commands if c["type"] == "set_animation")
    clips = {a["path"] for a in anim["animations"]}
    assert any(p.startswith("/assemblyopt/parts/") for p in clips)
    assert any(p.startswith("/assemblyopt/assemble/") for p in clips)
