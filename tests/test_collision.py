import numpy as np
import pytest
import trimesh

from assemblyopt.collision import BodyGroup, CollisionChecker, densify_path
from assemblyopt.geometry import make_pose, rot_x
from assemblyopt.workcell import ArmSpec, WorkcellSpec, preset_robot_specs


def _parts_group(asm):
    return BodyGroup(
        names=asm.part_ids,
        classes=["part"] * len(asm),
        geometries=[asm.part(p).collision_geometry for p in asm.part_ids],
    )


def test_box_pairs_with_margins_match_the_gap():
    checker = CollisionChecker({"part": 0.002, "table": 0.0})
    boxes = BodyGroup.boxes({"a": ("part", (0.02, 0.02, 0.02))})
    table = BodyGroup.boxes({"t": ("table", (0.2, 0.2, 0.02))})
    T_table = make_pose(translation=(0, 0, -0.01))
    for gap, expected in ((0.001, True), (0.003, False)):  # buffer 2 mm on the part
        T_box = make_pose(translation=(0, 0, 0.01 + gap))
        hits = checker.group_vs_group(boxes, T_box[None], table, T_table[None])
        assert bool(hits) is expected, gap
        d = checker.distance(boxes.geometries[0], T_box, table.geometries[0], T_table)
        assert d == pytest.approx(gap, abs=1e-9)


def test_two_buffered_bodies_keep_the_larger_buffer_apart():
    """A buffer is the distance a body keeps from anything: two hands (1 cm each) count as
    colliding closer than 1 cm, not 2 cm; a hand and a finger (2.5 mm) closer than 1 cm."""
    checker = CollisionChecker({"hand": 0.01, "finger": 0.0025})
    assert checker.margin("hand", "hand") == 0.01
    assert checker.margin("finger", "hand") == checker.margin("hand", "finger") == 0.01
    assert checker.margin("finger", "table") == 0.0025
    a = BodyGroup.boxes({"a": ("hand", (0.02, 0.02, 0.02))})
    for cls, gap, expected in (
        ("hand", 0.015, False),
        ("hand", 0.009, True),
        ("finger", 0.011, False),
        ("finger", 0.009, True),
    ):
        b = BodyGroup.boxes({"b": (cls, (0.02, 0.02, 0.02))})
        T_b = make_pose(translation=(0.02 + gap, 0.0, 0.0))
        hits = checker.group_vs_group(a, np.eye(4)[None], b, T_b[None])
        assert bool(hits) is expected, (cls, gap)


def test_gripper_alone_around_a_block(dual_panda):
    """A 30 mm block between the Franka fingers: free when open, hit when closing on it."""
    robot = dual_panda.robot("assemble")
    checker = CollisionChecker({"finger": 0.0, "hand": 0.0, "part": 0.0})
    block = BodyGroup.boxes({"block": ("part", (0.03, 0.03, 0.03))})
    T_tcp = make_pose(rot_x(np.pi), (0.0, 0.0, 0.3))  # pointing down
    T_block = make_pose(translation=(0.0, 0.0, 0.3))
    assert checker.gripper_vs_bodies(robot, T_tcp, 0.04, block, T_block[None]) == []
    hits = checker.gripper_vs_bodies(robot, T_tcp, 0.02, block, T_block[None])
    assert hits and all(h.class_a == "finger" for h in hits)
    # the same check through the whole arm model agrees once IK puts the TCP there
    q = robot.rest_q
    T_world_tcp = robot.fk(q)
    assert (
        checker.gripper_vs_bodies(robot, T_world_tcp, 0.02, block, T_world_tcp[None]) != []
    ) == (checker.robot_vs_bodies(robot, q, 0.02, block, T_world_tcp[None]) != [])


def test_arms_too_close_collide():
    spec = preset_robot_specs()["panda"]
    near = make_pose(translation=(0.0, 0.20, 0.0))
    cell = WorkcellSpec(
        name="cramped",
        arms=(
            ArmSpec("assemble", spec, make_pose(translation=(0.05, 0.2, 0))),
            ArmSpec("hold", spec, near),
        ),
    ).build()
    checker = CollisionChecker(cell.buffers_m)
    a, h = cell.robot("assemble"), cell.robot("hold")
    assert checker.robot_vs_robot(a, a.rest_q, 0.04, h, h.rest_q, 0.04)


def test_peg_slides_out_of_its_hole_but_not_sideways(peg_beam):
    checker = CollisionChecker({"part": 0.0})
    group = _parts_group(peg_beam)
    poses = np.repeat(np.eye(4)[None], len(peg_beam), axis=0)
    i = group.index("peg_left")
    others = BodyGroup(
        names=[n for n in group.names if n != "peg_left"],
        classes=["part"] * (len(group) - 1),
        geometries=[
            g for n, g in zip(group.names, group.geometries, strict=True) if n != "peg_left"
        ],
    )
    up = densify_path([np.eye(4), make_pose(translation=(0, 0, 0.05))], max_step_m=5e-4)
    # at the start the head rests on the beam (touching faces); once lifted, nothing is hit
    assert checker.motion_collisions(group, i, up[:1], others, poses[:-1]) == {"beam": 0}
    assert checker.motion_collisions(group, i, up[1:], others, poses[:-1]) == {}
    side = densify_path([np.eye(4), make_pose(translation=(0.01, 0, 0))], max_step_m=5e-4)
    first = checker.motion_collisions(group, i, side[1:], others, poses[:-1])
    assert set(first) == {"beam", "post_left"}
    # the radial clearance is 0.2 mm: the shaft hits the post's hole wall at the first step
    assert first["post_left"] == 0


def test_world_aabbs_bound_the_turned_corners(dual_panda):
    """The broad phase's boxes (centre moved, half extents |R| h) are those of the eight
    turned corners of each local box, for one configuration and for a stack of them."""
    robot = dual_panda.robot("assemble")
    checker = CollisionChecker(dual_panda.buffers_m)
    group = checker.robot_group(robot)
    rng = np.random.default_rng(0)
    stack = np.stack(
        [checker.robot_poses(robot, robot.rest_q + rng.normal(0, 0.5, robot.dof), 0.03)] * 2
    )
    for poses in (stack[0], stack):
        lo, hi = group.world_aabbs(poses)
        pts = np.einsum("...nij,nkj->...nki", poses[..., :3, :3], group.corners)
        pts += poses[..., None, :3, 3]
        assert np.allclose(lo, pts.min(axis=-2) - 1e-9, rtol=0, atol=1e-12)
        assert np.allclose(hi, pts.max(axis=-2) + 1e-9, rtol=0, atol=1e-12)


def test_gripper_sweep_gives_each_pose_the_single_check_verdict(dual_panda, peg_beam):
    """Many TCP poses around a part with one broad phase (gripper_sweep): each pose's
    verdict is gripper_vs_bodies' own, hits and misses alike, with the table's buffers."""
    from scipy.spatial.transform import Rotation

    robot = dual_panda.robot("assemble")
    checker = CollisionChecker(dual_panda.buffers_m)
    parts = _parts_group(peg_beam)
    poses = np.stack([np.eye(4)] * len(parts))
    rng = np.random.default_rng(4)
    lo, hi = np.array([-0.12, -0.05, -0.02]), np.array([0.12, 0.05, 0.12])
    tcps = np.stack(
        [
            make_pose(Rotation.random(random_state=k).as_matrix(), rng.uniform(lo, hi))
            for k in range(120)
        ]
    )
    for aperture in (0.01, 0.05):
        sweep = checker.gripper_sweep(robot, tcps, aperture, parts, poses)
        alone = [bool(checker.gripper_vs_bodies(robot, T, aperture, parts, poses)) for T in tcps]
        assert [sweep.collides(k) for k in range(len(tcps))] == alone
        assert any(alone) and not all(alone)


def test_hull_prefilter_gives_the_mesh_verdicts():
    """Meshes are checked by their convex hulls first (a box or another convex shape as
    itself): the verdicts equal Coal's exact ones at every pose and margin, for large
    meshes (the xArm's links), small ones (the Panda's), a box against a mesh, and a flat
    mesh (no hull: checked exactly, and no Qhull crash)."""
    import coal

    from assemblyopt.coal_utils import bvh_from_mesh
    from assemblyopt.collision import HULL_MIN_TRIANGLES
    from assemblyopt.workcell import load_workcell

    def meshes(workcell: str) -> list:
        arm = load_workcell(workcell).robot("assemble")
        return [
            o.geometry
            for o in arm.geometry.geometryObjects
            if getattr(o.geometry, "num_tris", 0) >= HULL_MIN_TRIANGLES
        ]

    xarm, panda = meshes("dual_xarm"), meshes("dual_panda")
    assert len(xarm) >= 2 and len(panda) >= 2
    assert min(g.num_tris for g in panda) < 1000  # (below the old threshold)
    plate = trimesh.creation.box([0.08, 0.06, 0.02])
    V = plate.vertices.copy()
    V[:, 2] = 0.0  # a flat mesh of 12 triangles: every vertex in one plane
    flat = bvh_from_mesh(V, np.repeat(plate.faces, 6, axis=0))  # (72 triangles)
    cases = [
        (xarm[0], xarm[-1]),
        (panda[0], panda[-1]),
        (coal.Box(0.05, 0.02, 0.08), panda[-1]),
        (flat, panda[-1]),
    ]
    checker = CollisionChecker({})
    rng = np.random.default_rng(3)
    for a, b in cases:
        verdicts = []
        for _ in range(150):
            R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
            T = make_pose(R * np.sign(np.linalg.det(R)), rng.normal(size=3) * 0.06)
            margin = float(rng.choice([0.0, 0.002, 0.01]))
            req, res = coal.CollisionRequest(), coal.CollisionResult()
            req.security_margin = margin
            tf = coal.Transform3s()
            tf.setRotation(T[:3, :3])
            tf.setTranslation(T[:3, 3])
            want = bool(coal.collide(a, coal.Transform3s(), b, tf, req, res))
            got = checker.collide(a, np.eye(4), b, T, margin)
            assert got == want
            verdicts.append(want)
        assert 0.1 < np.mean(verdicts) < 0.9
    assert xarm[0].convex is not None and panda[-1].convex is not None  # hulls built
    assert flat.convex is None  # checked exactly


def _cramped_pandas():
    """Two Pandas 40 cm apart, facing the same way: their arms meet often."""
    spec = preset_robot_specs()["panda"]
    return WorkcellSpec(
        name="cramped",
        arms=(
            ArmSpec("assemble", spec, make_pose(translation=(0.0, -0.2, 0))),
            ArmSpec("hold", spec, make_pose(translation=(0.0, 0.2, 0))),
        ),
    ).build()


def test_hit_memo_changes_the_work_not_the_verdicts():
    """Two close arms at neighbouring configurations: a first-hit query with a memo (the
    last hit's pair tried first) answers as the plain query, reports a pair that every-hit
    query finds, and needs fewer narrow-phase calls than the plain first-hit query."""
    from assemblyopt.collision import HitMemo

    cell = _cramped_pandas()
    a, h = cell.robot("assemble"), cell.robot("hold")
    every_ck, first_ck, memo_ck = (CollisionChecker(cell.buffers_m) for _ in range(3))
    memo = HitMemo()
    rng = np.random.default_rng(3)
    q_a = a.rest_q.copy()
    colliding = 0
    for _ in range(200):
        q_a = np.clip(q_a + rng.normal(0, 0.15, a.dof), a.lower_limits, a.upper_limits)
        q_h = h.rest_q + rng.normal(0, 0.3, h.dof)
        P_a, P_h = every_ck.robot_poses(a, q_a, 0.04), every_ck.robot_poses(h, q_h, 0.04)
        every = every_ck.group_vs_group(every_ck.robot_group(a), P_a, every_ck.robot_group(h), P_h)
        first = first_ck.group_vs_group(
            first_ck.robot_group(a), P_a, first_ck.robot_group(h), P_h, first_only=True
        )
        remembered = memo_ck.group_vs_group(
            memo_ck.robot_group(a), P_a, memo_ck.robot_group(h), P_h, first_only=True, memo=memo
        )
        assert bool(remembered) == bool(first) == bool(every)
        if remembered:
            colliding += 1
            assert remembered[0] in every
    assert 20 < colliding < 180  # both verdicts are exercised
    assert memo_ck.narrow_phase_calls < first_ck.narrow_phase_calls


def test_validator_sphere_bound_of_a_box_against_exact_distances():
    """The validator's broad phase against a box (the table) tests each bounding sphere
    against the box itself: a sphere it calls far is farther than its radius from the
    box by Coal's distance (sound), and one that overlaps the box is near (tight)."""
    import coal

    from assemblyopt.coal_utils import to_coal
    from assemblyopt.validate import _Body

    rng = np.random.default_rng(3)
    size = (0.8, 0.5, 0.05)
    T = make_pose(rot_x(0.3), (0.1, -0.2, -0.025))
    box = _Body("table", "table", coal.Box(*size))
    centres = rng.uniform(-0.7, 0.7, (400, 3))
    radii = rng.uniform(0.005, 0.15, 400)
    near = box.near(T, centres, radii)
    req, res = coal.DistanceRequest(), coal.DistanceResult()
    for c, r, flag in zip(centres, radii, near, strict=True):
        res.clear()
        d = coal.distance(coal.Sphere(float(r)), to_coal(make_pose(translation=c)),
                          box.geometry, to_coal(T), req, res)  # fmt: skip
        if not flag:
            assert d > 0.0
        if d < -1e-6:
            assert flag
    assert 0 < near.sum() < len(near)
    # not a box: the sphere around its local AABB (radius 0.1 * sqrt(3) for a ball of 0.1)
    ball = _Body("b", "part", coal.Sphere(0.1))
    far = ball.near(np.eye(4), np.array([[0.0, 0.0, 0.28], [0.0, 0.0, 0.27]]), np.array([0.1, 0.1]))
    assert far.tolist() == [False, True]


def test_one_hit_per_body_finds_the_bodies_every_hit_finds_with_fewer_checks():
    """Two close arms at random configurations: ``first_per_b`` names the same bodies of
    the second arm as the every-hit query, one hit each, with fewer narrow-phase calls;
    the bulk ``colliding_placements`` gives each placement the single query's verdict."""
    cell = _cramped_pandas()
    a, h = cell.robot("assemble"), cell.robot("hold")
    every_ck, per_b_ck = CollisionChecker(cell.buffers_m), CollisionChecker(cell.buffers_m)
    rng = np.random.default_rng(5)
    placements, verdicts = [], []
    for _ in range(120):
        q_a = a.rest_q + rng.normal(0, 0.4, a.dof)
        q_h = h.rest_q + rng.normal(0, 0.4, h.dof)
        P_a, P_h = every_ck.robot_poses(a, q_a, 0.04), every_ck.robot_poses(h, q_h, 0.04)
        group_a, group_h = every_ck.robot_group(a), every_ck.robot_group(h)
        every = every_ck.group_vs_group(group_a, P_a, group_h, P_h)
        per_b = per_b_ck.group_vs_group(group_a, P_a, group_h, P_h, first_per_b=True)
        assert {x.b for x in per_b} == {x.b for x in every}
        assert len(per_b) == len({x.b for x in per_b})
        assert all(x in every for x in per_b)
        placements.append(P_h)
        verdicts.append(bool(every))
    assert 10 < sum(verdicts) < 110
    assert per_b_ck.narrow_phase_calls < every_ck.narrow_phase_calls
    # the first arm at its last configuration against the second at every one of them
    bulk = every_ck.colliding_placements(group_a, P_a, group_h, np.asarray(placements))
    single = [
        bool(every_ck.group_vs_group(group_a, P_a, group_h, P, first_only=True)) for P in placements
    ]
    assert bulk.tolist() == single
    assert 0 < sum(single) < len(single)  # both verdicts
    assert every_ck.first_colliding_placement(group_a, P_a, group_h, np.asarray(placements)) == (
        single.index(True) if any(single) else -1
    )
