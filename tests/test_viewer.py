"""viewer.html: a self-contained meshcat page with one node per part and robot body."""

from __future__ import annotations

import base64
import json
import re
import shutil
from pathlib import Path

import umsgpack

from assemblyopt.report.viewer import plan_scene


def test_scene_has_every_part_and_robot_body(planned) -> None:
    from assemblyopt.plan import robots_from_plan

    plan = json.loads((planned / "plan.json").read_text())
    scene = plan_scene(planned)
    robots = robots_from_plan(plan)
    parts = {n for n in scene.nodes if n.startswith("/assemblyopt/parts/")}
    assert parts == {f"/assemblyopt/parts/{p}/shape" for p in plan["assembly"]["parts"]}
    for role, r in robots.items():
        bodies = {n for n in scene.nodes if n.startswith(f"/assemblyopt/{role}/")}
        assert len(bodies) == len(r.geometry.geometryObjects)
    end = max(tr["t"][-1] for tr in plan["trajectories"])  # (the two arms' may overlap)
    assert abs(scene.duration_s - end) < 0.2


def test_static_page_is_self_contained_and_animated(planned) -> None:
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


def test_live_meshcat_server_receives_the_whole_scene(planned) -> None:
    """`assemblyopt view`: the scene sent to a local meshcat server comes back complete."""
    import meshcat

    scene = plan_scene(planned, paths=True, grasps_of="beam")
    vis = meshcat.Visualizer()  # a local server on 127.0.0.1
    try:
        scene.send(vis)
        page = vis.static_html()
    finally:
        if vis.window.server_proc is not None:
            vis.window.server_proc.kill()
            vis.window.server_proc.wait()
    # the server returns one drawing command per object, transform and the animation
    assert page.count("handle_command_bytearray") >= len(scene.nodes)
    assert any(n.startswith("/assemblyopt/precedence/") for n in scene.nodes)
    assert any(n.startswith("/assemblyopt/grasps/beam/") for n in scene.nodes)


def test_view_cli_writes_a_static_page_and_names_unknown_parts(planned, tmp_path, capsys) -> None:
    from assemblyopt.cli import main

    page = tmp_path / "v.html"
    assert main(["view", str(planned), "--paths", "--html", str(page)]) == 0
    assert page.stat().st_size > 1e5
    assert main(["view", str(planned), "--grasps", "nope", "--html", str(page)]) == 1
    assert "Valid parts" in capsys.readouterr().err


def test_packing_and_animated_poses_match_meshcat(planned) -> None:
    """The page's commands packed by msgpack are the bytes meshcat's own umsgpack makes,
    and an animated pose is what meshcat's set_transform sets (the quaternion up to its
    sign convention w >= 0, which both keep)."""
    import numpy as np
    from meshcat.animation import Animation
    from scipy.spatial.transform import Rotation

    from assemblyopt.report.viewer import _Anchor, _animate_pose

    scene = plan_scene(planned)
    ours = scene.packed()
    theirs = [umsgpack.packb(c.lower(), force_float_precision="single") for c in scene.commands]
    assert ours == theirs
    a, b = Animation(), Animation()
    anchor = _Anchor(scene.commands[0].path)
    rotations = Rotation.random(50, random_state=3).as_matrix()
    for k, R in enumerate(rotations):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, [0.1 * k, -0.2, 0.3]
        _animate_pose(a.at_frame(anchor, k), T)
        b.at_frame(anchor, k).set_transform(T)
    ca, cb = next(iter(a.clips.values())), next(iter(b.clips.values()))
    for prop in ("position", "quaternion"):
        ta, tb = ca.tracks[prop], cb.tracks[prop]
        assert ta.jstype == tb.jstype and ta.frames == tb.frames
        assert np.allclose(ta.values, tb.values, rtol=0, atol=1e-12)


def test_pictures_simplify_meshes_that_are_not_closed() -> None:
    """Decimation for the pictures gives up on a mesh with a non-manifold edge (as a
    fixture STL can have): vertex clustering then keeps the shape with fewer triangles."""
    import numpy as np
    import trimesh

    from assemblyopt.report.pictures import _simplify

    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.05)  # 20,480 triangles
    # a fin on one edge: three triangles share it (libigl's decimation returns nothing)
    a, b = sphere.edges_unique[0]
    V = np.vstack([sphere.vertices, sphere.vertices[a] * 1.2])
    fin = trimesh.Trimesh(V, np.vstack([sphere.faces, [[a, b, len(V) - 1]]]), process=False)
    small = _simplify(fin, 2000)
    assert 0 < len(small.faces) <= 4000
    assert np.allclose(small.bounds, fin.bounds, atol=0.01)
    on_sphere = np.abs(np.linalg.norm(small.vertices, axis=1) - 0.05) < 0.005
    assert on_sphere.mean() > 0.99


def test_pictures_split_the_long_slivers_of_a_plate_with_holes() -> None:
    """A plate with two holes, triangulated as a boolean tool does (long slivers across
    its faces): drawn with no edge longer than a quarter of its diagonal, the same surface
    (area, bounds), and no more triangles than the drawing budget allows for."""
    import manifold3d as mf
    import numpy as np
    import pytest
    import trimesh

    from assemblyopt.report.pictures import _for_drawing

    plate = mf.Manifold.cube([0.1, 0.1, 0.01], center=True)
    for x in (-0.03, 0.03):
        plate = plate - mf.Manifold.cylinder(0.02, 0.004, 0.004, 64, center=True).translate(
            [x, 0.0, 0.0]
        )
    out = plate.to_mesh()
    mesh = trimesh.Trimesh(out.vert_properties[:, :3], out.tri_verts)
    longest = np.linalg.norm(np.ptp(mesh.vertices, axis=0)) / 4
    assert mesh.edges_unique_length.max() > longest  # slivers to split
    drawn = _for_drawing(mesh, 1500)
    assert drawn.edges_unique_length.max() <= longest + 1e-12
    assert drawn.area == pytest.approx(mesh.area, rel=1e-9)
    assert np.allclose(drawn.bounds, mesh.bounds)
    assert len(drawn.faces) < 4 * 1500


def test_step_pictures_drawn_in_two_processes_equal_one(planned: Path, tmp_path: Path) -> None:
    """The plan's step pictures, drawn by two processes (``--jobs 2``: the first steps in
    a second process while the page is written), equal those drawn by one, and the
    contact sheet holds them all."""
    from PIL import Image

    from assemblyopt.report.pictures import step_pictures

    planned = Path(shutil.copytree(planned, tmp_path / "plan"))
    written = step_pictures(planned, subdir="steps_one_process")
    steps = sorted(p.name for p in written if p.name.startswith("step_"))
    assert steps == sorted(p.name for p in (planned / "steps").glob("step_*.png"))
    assert len(steps) == len(json.loads((planned / "plan.json").read_text())["sequence"]["steps"])
    for name in steps:
        assert (planned / "steps" / name).read_bytes() == (
            planned / "steps_one_process" / name
        ).read_bytes(), name
    tile = Image.open(planned / "steps" / steps[0])
    sheet = Image.open(planned / "steps" / "contact_sheet.png")
    cols = min(4, len(steps))
    rows = -(-len(steps) // cols)
    assert sheet.width >= cols * round(tile.width / 2) and sheet.height >= rows * round(
        tile.height / 2
    )
