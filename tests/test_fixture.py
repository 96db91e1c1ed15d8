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
    layout_cpsat,
    layout_maxrects,
    maxrects,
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
    caster = trimesh.ray.ray_triangle.RayMeshIntersector(fixture)
    parts = BodyGroup(order, ["part"] * len(order), [asm.part(p).collision_geometry for p in order])
    for i, p in enumerate(order):
        entry = data["parts"][p]
        T_part = pose_from_json(entry["T_world_part"])
        T_tcp = pose_from_json(entry["T_world_tcp"])
        assert np.allclose(T_tcp, T_part @ grasps[p][0], atol=1e-9)  # the planned grasp, no regrasp
        assert T_tcp[2, 2] < -0.999  # approaching straight down
        # the centre of mass over the hull of the points where the mould carries the part
        # (independent check on the STL: rays cast down from the part's surface meet the
        # mould within 1 mm)
        S = (
            trimesh.sample.sample_surface(asm.part(p).mesh, 4000, seed=3)[0] @ T_part[:3, :3].T
            + T_part[:3, 3]
        )
        hit, ray, _ = caster.intersects_location(
            S - [0.0, 0.0, 1e-5], np.tile([0.0, 0.0, -1.0], (len(S), 1)), multiple_hits=False
        )
        gap = S[ray, 2] - hit[:, 2]
        support = S[ray[gap < 1e-3]][:, :2]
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
    with pytest.raises(FixtureError, match=r"need at least \d+ cm² .* holds 100 cm²") as err:
        design_fixture(asm, tiny, order, grasps)
    assert "needs" in err.value.fix and "second board" in err.value.fix


def test_packers_on_random_rectangles():
    rng = np.random.default_rng(0)
    sizes = [(int(w), int(h)) for w, h in rng.integers(20, 90, size=(8, 2))]
    mr = pack_maxrects(sizes, 400, 400)
    foot = [[(0, 0, w, h)] for w, h in sizes]
    cp = layout_cpsat(foot, {}, 400, 400, layout_maxrects(foot, {}, 400, 400), 5.0)
    assert mr is not None and cp is not None
    assert cp.area_mm2 <= mr[0] * mr[1]
    for W, H, pos in (mr, (*cp.board_mm, cp.origins_mm)):
        boxes = [(x, y, w, h) for (x, y), (w, h) in zip(pos, sizes, strict=True)]
        for i, (x, y, w, h) in enumerate(boxes):
            assert x + w <= W and y + h <= H
            for x2, y2, w2, h2 in boxes[i + 1 :]:
                assert x + w <= x2 or x2 + w2 <= x or y + h <= y2 or y2 + h2 <= y
    assert maxrects([(50, 50)], 40) is None


def _disjoint(a, b):
    return a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1]


def test_layout_chooses_options_and_keeps_shadows_clear():
    """Brute force on a small instance: every option combination packed by CP-SAT alone
    must not beat the joint model, and the joint model's shadows stay clear."""
    import itertools

    foot = [[(0, 0, 60, 20), (0, 0, 20, 60)], [(0, 0, 40, 40)], [(0, 0, 30, 10), (0, 0, 10, 30)]]
    # item 0's gripper sweeps a 20 mm strip beyond its +x end where item 1 stands
    shadows = {(0, 1): [(60, 0, 80, 20), (0, 60, 20, 80)]}
    joint = layout_cpsat(foot, shadows, 200, 200, None, 10.0)
    assert joint is not None
    best = None
    for combo in itertools.product(*[range(len(f)) for f in foot]):
        one = [[f[k]] for f, k in zip(foot, combo, strict=True)]
        sh = {key: [v[combo[key[0]]]] for key, v in shadows.items()}
        got = layout_cpsat(one, sh, 200, 200, None, 10.0)
        if got is not None and (best is None or got.area_mm2 < best):
            best = got.area_mm2
    assert joint.area_mm2 == best

    def placed(r, i):
        x, y = joint.origins_mm[i]
        return (r[0] + x, r[1] + y, r[2] + x, r[3] + y)

    rects = [placed(f[k], i) for i, (f, k) in enumerate(zip(foot, joint.choices, strict=True))]
    for i, j in itertools.combinations(range(3), 2):
        assert _disjoint(rects[i], rects[j])
    assert _disjoint(placed(shadows[0, 1][joint.choices[0]], 0), rects[1])


def _ten_small_parts(folder):
    """Plates, motor, bearing, shaft, spacer, pulley, cap and two clips, apart from each
    other (only the fixture is under test), with a top-down grasp across each."""
    from assemblyopt import load_assembly
    from assemblyopt.bundled import box_mm, cyl_x_mm, cyl_z_mm, mm_to_trimesh

    solids = {
        "plate_a": box_mm((0, 0, 0), (70, 50, 8)),
        "plate_b": box_mm((100, 0, 0), (170, 50, 8)),
        "motor": cyl_z_mm(230, 25, 0, 40, 21),
        "bearing": cyl_z_mm(300, 25, 0, 7, 11) - cyl_z_mm(300, 25, -1, 8, 4),
        "shaft": cyl_x_mm(0, 60, 100, 4, 4),
        "spacer": cyl_z_mm(100, 100, 0, 5, 6) - cyl_z_mm(100, 100, -1, 6, 4),
        "pulley": cyl_z_mm(150, 100, 0, 15, 15),
        "cap": cyl_z_mm(200, 100, 0, 10, 12.5),
        "clip_a": box_mm((250, 90, 0), (270, 98, 12)),
        "clip_b": box_mm((300, 90, 0), (320, 98, 12)),
    }
    for name, solid in solids.items():
        mm_to_trimesh(solid).export(folder / f"{name}.stl")
    asm = load_assembly(str(folder))
    grasps = {}
    for p in asm.part_ids:
        lo, hi = asm.part(p).mesh.bounds
        narrow = int(np.argmin((hi - lo)[:2]))
        y = np.eye(3)[narrow]
        z = np.array([0.0, 0.0, -1.0])
        T = np.eye(4)
        T[:3, :3] = np.column_stack([np.cross(y, z), y, z])
        centre = (lo + hi) / 2
        T[:3, 3] = [centre[0], centre[1], hi[2] - min(0.01, (hi[2] - lo[2]) / 2)]
        grasps[p] = (T, float((hi - lo)[narrow]))
    return asm, grasps


def test_ten_small_parts_fit_with_every_pickup_clear(tmp_path):
    """Many parts on one board: the layout chooses yaws and places so that every pickup
    gripper (grasp and release widths, along the approach) clears the parts still on the
    board (exact check) and the fixture, and every part stands in its pocket."""
    asm, grasps = _ten_small_parts(tmp_path)
    wc = load_workcell("dual_panda")
    order = sorted(asm.part_ids, key=lambda p: -asm.part(p).mesh.volume)
    result = design_fixture(asm, wc, order, grasps)
    W, H = result.board_mm
    region = wc.fixture_region
    assert (region.x_range_m[1] - region.x_range_m[0]) * 1000 >= W
    assert (region.y_range_m[1] - region.y_range_m[0]) * 1000 >= H
    assert all(result.stats["gripper_clear_of_fixture"].values())
    robot = wc.robot("assemble")
    checker = CollisionChecker({"finger": 0.0, "hand": 0.0})
    for i, p in enumerate(order):
        pl = result.placements[p]
        assert np.allclose(pl.T_world_tcp, pl.T_world_part @ grasps[p][0], atol=1e-9)
        later = order[i + 1 :]
        if not later:
            continue
        sub = BodyGroup(
            later, ["part"] * len(later), [asm.part(q).collision_geometry for q in later]
        )
        poses = np.stack([result.placements[q].T_world_part for q in later])
        for dz in (0.0, 0.03, 0.1):
            T = pl.T_world_tcp.copy()
            T[2, 3] += dz
            for ap in (pl.aperture_m, pl.aperture_m * 1.1):
                assert not checker.gripper_vs_bodies(robot, T, ap, sub, poses), (p, dz)
    assert result.mesh.is_watertight
    # fewer options (one yaw each) cannot give a smaller board
    from dataclasses import replace as dc_replace

    from assemblyopt.solvers.fixture import FixtureConfig

    one_yaw = design_fixture(asm, wc, order, grasps, dc_replace(FixtureConfig(), yaw_steps=1))
    assert result.board_mm[0] * result.board_mm[1] <= one_yaw.board_mm[0] * one_yaw.board_mm[1]


def test_excluded_pickup_poses_are_not_used(planned):
    asm, order, grasps = _inputs(planned)
    wc = load_workcell("dual_panda")
    first = design_fixture(asm, wc, order, grasps)
    p = order[0]
    yaw = first.stats["pickup_yaw_deg"][p]
    k = first.placements[p].yaw_index
    again = design_fixture(asm, wc, order, grasps, excluded_pickups=[(p, k)])
    assert again.stats["pickup_yaw_deg"][p] != yaw
    every = [(p, i) for i in range(12)]
    with pytest.raises(FixtureError, match="every pickup pose"):
        design_fixture(asm, wc, order, grasps, excluded_pickups=every)


def test_pocket_depth_of_a_tilted_bar_against_its_geometry():
    """A bar tilted 30° stands on its pocket's conforming floor once the floor reaches past
    its centre of mass: depth = tan 30° × (horizontal distance from the low end to the
    centre of mass + margin), from the box's own geometry; the floor stays under the bar
    and meets its sloped underside."""
    from assemblyopt.solvers.fixture import pocket_floor, stable_depth

    L, t, tilt = 0.10, 0.012, np.radians(30.0)
    bar = trimesh.creation.box(extents=(L, 0.02, t))
    R = trimesh.transformations.rotation_matrix(tilt, (0, 1, 0))
    bar.apply_transform(R)
    bar.apply_translation(-bar.bounds[0])
    com = bar.center_mass
    x_low = bar.vertices[np.argmin(bar.vertices[:, 2]), 0]
    margin = 1e-3
    expected = np.tan(tilt) * (abs(com[0] - x_low) + margin)
    _, floor = pocket_floor(bar, 5e-4)
    depth = stable_depth(floor, com, 0.003, margin)
    assert expected - 1e-3 <= depth <= expected + 2e-3
    # the floor never rises into the bar (a ray up from each floor point meets the bar
    # no lower than the point)
    caster = trimesh.ray.ray_triangle.RayMeshIntersector(bar)
    hit, ray, _ = caster.intersects_location(
        floor - [0.0, 0.0, 1e-3], np.tile([0.0, 0.0, 1.0], (len(floor), 1)), multiple_hits=False
    )
    assert np.all(hit[:, 2] >= floor[ray, 2] - 1e-7)
    # and meets it where the underside is a plane: the bar's bottom face, its crease with
    # the low end face and the outline aside (lowering every point to the lowest within a
    # cell set it tan 30° × √2 × 0.5 mm = 0.4 mm low)
    gap = hit[:, 2] - floor[ray, 2]
    assert np.quantile(gap, 0.8) < 1e-6, np.quantile(gap, [0.5, 0.8, 0.9])


def test_rasterised_underside_equals_ray_casting(peg_beam):
    """The pocket floor's heights (rasterised triangles) against trimesh's rays cast up
    from below, on a tilted part with holes; small chunks give the same grid."""
    from assemblyopt.solvers.fixture import _lower_envelope

    mesh = peg_beam.part("beam").mesh.copy()
    mesh.apply_transform(trimesh.transformations.rotation_matrix(0.6, (1.0, 0.3, 0.0)))
    xs, ys, Z = _lower_envelope(mesh, 1e-3)
    X, Y = np.meshgrid(xs, ys)
    origins = np.c_[X.ravel(), Y.ravel(), np.full(X.size, mesh.bounds[0][2] - 0.01)]
    caster = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
    hit, ray, _ = caster.intersects_location(
        origins, np.tile([0.0, 0.0, 1.0], (len(origins), 1)), multiple_hits=False
    )
    expected = np.full(X.size, np.nan)
    expected[ray] = hit[:, 2]
    got = Z.ravel()
    assert np.array_equal(np.isnan(got), np.isnan(expected))
    assert np.nanmax(np.abs(got - expected)) < 1e-9
    assert np.array_equal(_lower_envelope(mesh, 1e-3, chunk_pairs=997)[2], Z, equal_nan=True)


def test_parts_keep_out_of_where_the_arms_are_at_each_insertion(planned):
    """A body hanging over a part's free place while the first part goes in (as an arm's
    elbow or a carried part can): with the arms given, the layout moves that part away,
    checked exactly against the placed parts."""
    from assemblyopt.geometry import make_pose
    from assemblyopt.solvers.fixture import StepArms

    asm, order, grasps = _inputs(planned)
    wc = load_workcell("dual_panda")
    free = design_fixture(asm, wc, order, grasps)
    last, first = order[-1], order[0]
    placed = trimesh.transform_points(
        asm.part(last).mesh.vertices, free.placements[last].T_world_part
    )
    hang = asm.part(first).mesh.bounds
    centre = placed[:, :2].mean(axis=0)
    shift = [*(centre - hang.mean(axis=0)[:2]), placed[:, 2].max() - 0.005 - hang[0, 2]]
    T_hanging = make_pose(translation=shift)
    rest = wc.robot("hold").rest_q
    arms = [StepArms((("hold", rest, 0.04),), first, (T_hanging,))] + [
        StepArms((("hold", rest, 0.04),)) for _ in order[1:]
    ]
    waiting = order[1:]
    group = BodyGroup(
        waiting, ["part"] * len(waiting), [asm.part(p).collision_geometry for p in waiting]
    )
    body = BodyGroup([first], ["part"], [asm.part(first).collision_geometry])
    checker = CollisionChecker({"part": 0.0})

    def hits(result):
        poses = np.stack([result.placements[p].T_world_part for p in waiting])
        return checker.group_vs_group(body, T_hanging[None], group, poses, first_only=False)

    assert [h.b for h in hits(free)] == [last]  # the check can fail
    kept = design_fixture(asm, wc, order, grasps, arms=arms)
    assert kept.stats["arm_keep_outs"] > 0 and kept.stats["parts_in_the_arms_way"] == []
    assert hits(kept) == []
    region = wc.fixture_region
    assert kept.board_mm[0] <= 1000 * (region.x_range_m[1] - region.x_range_m[0]) + 1e-6
    assert kept.board_mm[1] <= 1000 * (region.y_range_m[1] - region.y_range_m[0]) + 1e-6
    assert free.stats["arm_keep_outs"] == 0
    # arms that stay clear of the smallest layout leave it as it is
    clear = design_fixture(asm, wc, order, grasps, arms=arms[1:] + arms[1:2])
    assert clear.stats["arm_keep_outs"] == 0 and clear.stats["parts_in_the_arms_way"] == []
    for p in order:
        assert np.array_equal(clear.placements[p].T_world_part, free.placements[p].T_world_part)
