"""Pickup fixture: layout, stability in pockets, gripper clearance, printable mesh."""

import json

import numpy as np
import pytest
import trimesh
from matplotlib.path import Path as PolyPath
from scipy.spatial import ConvexHull

from assemblyopt.cli import main
from assemblyopt.coal_utils import bvh_from_mesh
from assemblyopt.collision import BodyGroup, CollisionChecker
from assemblyopt.geometry import pose_from_json
from assemblyopt.pipeline.records import assembling_grasps
from assemblyopt.solvers.fixture import (
    FixtureError,
    design_fixture,
    maxrects,
    pack_cpsat,
    pack_maxrects,
)
from assemblyopt.workcell import FixtureRegion, WorkcellSpec, load_workcell


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    out = tmp_path_factory.mktemp("fixture")
    assert (
        main(["grasps", "bundled:peg_beam", "--out", str(out), "--grasps", "30", "--jobs", "2"])
        == 0
    )
    assert main(["sequence", str(out)]) == 0
    assert main(["fixture", str(out)]) == 0
    return out


def _inputs(out):
    from assemblyopt import load_assembly

    seq = json.loads((out / "sequence.json").read_text())
    asm = load_assembly(seq["assembly"]["source"])
    order = [s["part"] for s in seq["steps"]]
    return asm, order, assembling_grasps(seq)


def test_layout_is_disjoint_inside_the_board_and_cpsat_not_worse(planned):
    from importlib.resources import files

    import jsonschema

    data = json.loads((planned / "pickup.json").read_text())
    schema = json.loads(files("assemblyopt").joinpath("schemas/pickup.schema.json").read_text())
    jsonschema.validate(data, schema)
    assert (planned / "fixture.png").read_bytes()[:4] == b"\x89PNG"
    W, H = data["board_mm"]
    rects = [v["rect_mm"] for v in data["parts"].values()]
    for i, (x, y, w, h) in enumerate(rects):
        assert x >= 0 and y >= 0 and x + w <= W and y + h <= H
        for x2, y2, w2, h2 in rects[i + 1 :]:
            assert x + w <= x2 or x2 + w2 <= x or y + h <= y2 or y2 + h2 <= y
    assert data["cpsat_area_mm2"] <= data["maxrects_area_mm2"]
    assert all(data["stats"]["gripper_clear_of_fixture"].values())
    assert W % 25 == 0 and H % 25 == 0


def test_mesh_is_printable_in_millimetres(planned):
    mesh = trimesh.load(planned / "fixture.stl")
    assert mesh.is_watertight and mesh.volume > 0
    data = json.loads((planned / "pickup.json").read_text())
    assert mesh.extents[0] == pytest.approx(data["board_mm"][0], abs=1.0)  # mm


def test_parts_stand_in_their_pockets_and_the_gripper_is_clear(planned):
    asm, order, grasps = _inputs(planned)
    wc = load_workcell("dual_panda")
    data = json.loads((planned / "pickup.json").read_text())
    robot = wc.robot("assemble")
    fixture = trimesh.load(planned / "fixture.stl")
    fixture.apply_scale(1e-3)
    fix_group = BodyGroup(
        ["fixture"], ["fixture"], [bvh_from_mesh(fixture.vertices, fixture.faces)]
    )
    checker = CollisionChecker({"finger": 0.0, "hand": 0.0})
    parts = BodyGroup(order, ["part"] * len(order), [asm.part(p).collision_geometry for p in order])
    for i, p in enumerate(order):
        entry = data["parts"][p]
        T_part = pose_from_json(entry["T_world_part"])
        T_tcp = pose_from_json(entry["T_world_tcp"])
        assert np.allclose(T_tcp, T_part @ grasps[p][0], atol=1e-9)  # the planned grasp, no regrasp
        assert T_tcp[2, 2] < -0.999  # approaching straight down
        # centre of mass over the hull of the supports at the pocket depth (independent check)
        S = (
            trimesh.sample.sample_surface(asm.part(p).mesh, 4000, seed=3)[0] @ T_part[:3, :3].T
            + T_part[:3, 3]
        )
        z0 = S[:, 2].min()
        hull_all = ConvexHull(S[:, :2])
        eq = hull_all.equations
        rim = np.max(S[:, :2] @ eq[:, :2].T + eq[:, 2], axis=1) > -1e-3
        support = S[
            (S[:, 2] <= z0 + 1e-3) | (rim & (S[:, 2] <= z0 + entry["pocket_depth_m"] + 1e-3))
        ][:, :2]
        hull = ConvexHull(support)
        com = T_part[:3, :3] @ asm.part(p).mass.com_m + T_part[:3, 3]
        assert PolyPath(support[hull.vertices]).contains_point(com[:2], radius=1e-4), p
        # the gripper at the grasp and release widths clears the fixture and the parts still on it
        later = order[i + 1 :]
        poses = (
            np.stack([pose_from_json(data["parts"][q]["T_world_part"]) for q in later])
            if later
            else None
        )
        for ap in (entry["aperture_m"], entry["aperture_m"] * 1.1):
            assert not checker.gripper_vs_bodies(robot, T_tcp, ap, fix_group, np.eye(4)[None]), p
            if later:
                sub = BodyGroup(
                    later, ["part"] * len(later), [parts.geometries[parts.index(q)] for q in later]
                )
                assert not checker.gripper_vs_bodies(robot, T_tcp, ap, sub, poses), p


def test_parts_do_not_sink_into_the_mold(planned):
    """Each part at its pickup pose is clear of the fixture: trimesh's signed distance
    (an independent computation) of part samples in the mold and mold samples in the part."""
    asm, order, _ = _inputs(planned)
    data = json.loads((planned / "pickup.json").read_text())
    fixture = trimesh.load(planned / "fixture.stl")
    fixture.apply_scale(1e-3)
    mold_pts = trimesh.sample.sample_surface(fixture, 40000, seed=2)[0]
    for p in order:
        T = pose_from_json(data["parts"][p]["T_world_part"])
        mesh = asm.part(p).mesh.copy().apply_transform(T)
        pts = np.vstack([trimesh.sample.sample_surface(mesh, 3000, seed=2)[0], mesh.vertices])
        inside_mold = trimesh.proximity.signed_distance(fixture, pts)  # > 0 inside
        lo, hi = mesh.bounds
        near = mold_pts[np.all((mold_pts >= lo - 1e-3) & (mold_pts <= hi + 1e-3), axis=1)]
        inside_part = trimesh.proximity.signed_distance(mesh, near) if len(near) else [0.0]
        assert max(np.max(inside_mold), np.max(inside_part)) < 2e-4, p


def test_too_small_region_raises(planned):
    asm, order, grasps = _inputs(planned)
    spec = load_workcell("dual_panda").spec
    tiny = WorkcellSpec(
        spec.name,
        spec.arms,
        spec.table,
        spec.T_world_assembly,
        FixtureRegion((-0.05, 0.05), (0.1, 0.2)),
    ).build()
    with pytest.raises(FixtureError, match="do not fit"):
        design_fixture(asm, tiny, order, grasps)


def test_packers_on_random_rectangles():
    rng = np.random.default_rng(0)
    sizes = [(int(w), int(h)) for w, h in rng.integers(20, 90, size=(8, 2))]
    mr = pack_maxrects(sizes, 400, 400)
    cp = pack_cpsat(sizes, 400, 400, mr, 5.0)
    assert mr is not None and cp is not None
    assert cp[0] * cp[1] <= mr[0] * mr[1]
    for W, H, pos in (mr, cp):
        boxes = [(x, y, w, h) for (x, y), (w, h) in zip(pos, sizes, strict=True)]
        for i, (x, y, w, h) in enumerate(boxes):
            assert x + w <= W and y + h <= H
            for x2, y2, w2, h2 in boxes[i + 1 :]:
                assert x + w <= x2 or x2 + w2 <= x or y + h <= y2 or y2 + h2 <= y
    assert maxrects([(50, 50)], 40) is None
