"""Grasp generation and the feasibility rules of Alg. 2-5, re-checked independently."""

import json
from importlib.resources import files
from typing import Any

import jsonschema
import numpy as np
import pytest
import trimesh

from assemblyopt.cli import main
from assemblyopt.collision import BodyGroup, CollisionChecker
from assemblyopt.formulations.ik import pose_error
from assemblyopt.geometry import make_pose
from assemblyopt.grasp import Grasp
from assemblyopt.solvers.grasps import GraspConfig, GraspPlanner, plan_grasps, sample_grasps
from assemblyopt.solvers.ik import run_now
from assemblyopt.solvers.precedence import plan_precedence
from assemblyopt.workcell import ArmSpec, WorkcellSpec, load_workcell, preset_robot_specs
from tests.conftest import shared_assembly_dir


@pytest.fixture(scope="module")
def peg_setup(peg_beam, dual_panda):
    graph = plan_precedence(peg_beam)
    result = plan_grasps(peg_beam, dual_panda, graph, GraspConfig(max_grasps=40), jobs=2)
    return peg_beam, dual_panda, graph, result


def test_candidates_are_antipodal_and_fit_the_gripper(peg_beam, dual_panda):
    robot = dual_panda.robot("assemble")
    config = GraspConfig(max_grasps=60)
    grasps = sample_grasps(peg_beam, "beam", robot, config)
    assert 0 < len(grasps) <= 60
    again = sample_grasps(peg_beam, "beam", robot, config)
    assert [g.T_part_tcp.tolist() for g in grasps] == [g.T_part_tcp.tolist() for g in again]
    mesh = peg_beam.part("beam").mesh
    hi = robot.spec.gripper.aperture_range_m[1]
    for g in grasps:
        R = g.T_part_tcp[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
        assert g.antipodality >= 0.95 and config.openings(g.width_m, hi) is not None
        p, q = g.contacts_m
        assert np.allclose(np.abs((q - p) / np.linalg.norm(q - p) @ R[:, 1]), 1.0)  # finger axis
        assert np.abs(mesh.nearest.signed_distance(g.contacts_m)).max() < 1e-6
    assert len({tuple(np.round(g.contacts_m.ravel(), 4)) for g in grasps}) > 10  # many pairs


def test_grasp_on_a_part_inside_a_preceding_part_is_rejected(peg_setup):
    asm, wc, graph, _ = peg_setup
    planner = GraspPlanner(asm, wc, graph)
    # a grasp on the peg's shaft, which sits inside the beam and the post
    centre = np.array([-0.055, 0.0, 0.047])
    R = np.column_stack([[0, 1, 0], [1, 0, 0], [0, 0, -1]]).astype(float)  # approach down
    g = Grasp(
        0,
        "peg_left",
        make_pose(R, centre),
        0.008,
        centre + np.array([[-0.004, 0.0, 0.0], [0.004, 0.0, 0.0]]),
        np.zeros((0, 3)),
        1.0,
    )
    before = sorted(graph.assembled_before("peg_left"))
    assert {"beam", "post_left"} <= set(before)
    robot = wc.robot("assemble")
    check = planner.check_pose(robot, g, wc.T_world_assembly, before, [], [0.0084], None)
    q, why, _ = run_now(planner.ik, check)
    assert q is None and why == "gripper hits a preceding part"


def test_collision_with_a_later_part_goes_to_the_conditional_set(peg_setup):
    asm, wc, _, result = peg_setup
    robot = wc.robot("assemble")
    posts = result.parts["post_left"].assembling
    with_beam = [f for f in posts if "beam" in f.collides_with]
    assert with_beam, "some grasps of the post reach over where the beam will be"
    checker = CollisionChecker(wc.buffers_m)
    beam = BodyGroup(["beam"], ["part"], [asm.part("beam").collision_geometry])
    for f in with_beam[:5]:
        # independent re-check: the arm at the recorded joints reaches the grasp and hits the beam
        T = wc.T_world_assembly @ f.grasp.T_part_tcp
        dp, dr = pose_error(robot.fk(f.q_goal), T)
        assert dp < 1e-3 and dr < 1e-2
        assert checker.robot_vs_bodies(
            robot, f.q_goal, f.aperture_m, beam, wc.T_world_assembly[None]
        )
    # along the insertion path, joint steps stay bounded (continuous IK)
    for f in posts[:10]:
        steps = np.abs(np.diff(np.array(f.q_path), axis=0))
        assert steps.size == 0 or steps.max() <= GraspConfig().max_joint_step_rad + 1e-9


def test_pairs_have_no_arm_collision_and_respect_blocking(peg_setup):
    _, wc, graph, result = peg_setup
    checker = CollisionChecker(wc.buffers_m)
    arm_a, arm_h = wc.robot("assemble"), wc.robot("hold")
    assert result.pairs, "some dual-arm pairs exist"
    for (a, h), pairs in list(result.pairs.items()):
        if not pairs:
            continue
        assert a not in graph.assembled_before(h)
        ga = {f.grasp.id: f for f in result.parts[a].assembling}
        gh = {f.grasp.id: f for f in result.parts[h].holding}
        for ia, ih in pairs[:3]:
            fa, fh = ga[ia], gh[ih]
            assert a not in fh.blocks_insertion_of
            assert not checker.robot_vs_robot(
                arm_a, fa.q_goal, fa.aperture_m, arm_h, fh.q_goal, fh.aperture_m
            )


def test_pair_check_equals_checking_every_combination_one_at_a_time(peg_setup):
    """The pair check's bulk broad phase and remembered hits change only the work: its
    pairs are those of checking each combination (three assembling configurations
    against the holding one, every body pair) by itself, by the rule its docstring
    states (the first n x n block, else the rest by the sum of positions). A part pair the
    precedence rules out has none, and with ``any_order`` those of the same rule."""
    asm, wc, graph, result = peg_setup
    planner = GraspPlanner(asm, wc, graph, GraspConfig(max_grasps=40))
    checker = CollisionChecker(wc.buffers_m)
    arm_a, arm_h = wc.robot("assemble"), wc.robot("hold")
    n, extra = planner.config.pair_grasps, planner.config.pair_extra
    compared = ruled_out_compared = 0
    for a in asm.part_ids:
        for h in asm.part_ids:
            pa, ph = result.parts[a], result.parts[h]
            got = planner.pairs(pa, ph)
            if a == h:
                assert got == [] and planner.pairs(pa, ph, any_order=True) == []
                continue
            ruled_out = a in graph.assembled_before(h)
            if ruled_out:
                assert got == []
                got = planner.pairs(pa, ph, any_order=True)
                ruled_out_compared += 1
            ga = pa.assembling
            gh = sorted(
                (f for f in ph.holding if a not in f.blocks_insertion_of),
                key=lambda f: (f.across_fixture, len(f.blocks_insertion_of)),
            )

            def free(i: int, j: int, ga: list = ga, gh: list = gh) -> bool:
                fa, fh = ga[i], gh[j]
                qs = (fa.q_path[0], fa.q_path[len(fa.q_path) // 2], fa.q_path[-1])
                return not any(
                    checker.robot_vs_robot(arm_a, q, fa.aperture_m, arm_h, fh.q_goal, fh.aperture_m)
                    for q in qs
                )

            want = [(i, j) for i in range(min(n, len(ga))) for j in range(min(n, len(gh)))]
            want = [ij for ij in want if free(*ij)]
            if not want:
                rest = sorted(
                    (i + j, i, j)
                    for i in range(len(ga))
                    for j in range(len(gh))
                    if i >= n or j >= n
                )
                for _, i, j in rest:
                    if free(i, j):
                        want.append((i, j))
                        if len(want) >= extra:
                            break
            assert got == [(ga[i].grasp.id, gh[j].grasp.id) for i, j in want], (a, h)
            compared += len(ga) * len(gh) > 0
    assert compared >= 4 and ruled_out_compared >= 2


def test_parts_with_few_survivors_are_sampled_denser(peg_beam, dual_panda):
    """A peg standing in the beam keeps few candidates at the first density (the gripper
    hits the beam and posts at the goal for most): the denser rounds find more, the same
    ones every time, within the work budget."""
    from assemblyopt.solvers.grasp_sampling import sample_until

    graph = plan_precedence(peg_beam)
    planner = GraspPlanner(peg_beam, dual_panda, graph)
    arm = dual_panda.robot("assemble")
    keep, _ = planner.goal_filter("peg_left")
    first = sample_grasps(peg_beam, "peg_left", arm, GraspConfig(), keep, {})
    denser, record = sample_until(peg_beam, "peg_left", arm, GraspConfig(), keep)
    assert len(first) < 50 and len(denser) > len(first)
    assert record["round"] >= 1 and record["surface_points"] > GraspConfig().surface_points
    again, _ = sample_until(peg_beam, "peg_left", arm, GraspConfig(), keep)
    assert [g.T_part_tcp.tobytes() for g in again] == [g.T_part_tcp.tobytes() for g in denser]
    # a part that has enough at the first density is not sampled again
    _, beam = sample_until(peg_beam, "beam", arm, GraspConfig(), None)
    assert beam["round"] == 0


def test_refined_grasps_are_new_and_pass_the_full_checks(peg_beam, dual_panda):
    """Grasps next to a few seeds: none repeats a seed or another, each keeps its seed's
    contacts on the finger axis, and each passes the finger-room check (the gripper alone
    at the release opening, checked pose by pose) and the goal filter."""
    from assemblyopt.solvers.grasp_sampling import refine_grasps

    graph = plan_precedence(peg_beam)
    planner = GraspPlanner(peg_beam, dual_panda, graph)
    arm = dual_panda.robot("assemble")
    keep, _ = planner.goal_filter("beam")
    config = GraspConfig()
    seeds = sample_grasps(peg_beam, "beam", arm, config, keep, {})[:6]
    refined = refine_grasps(peg_beam, "beam", arm, config, seeds, keep, 40, 10_000)
    assert len(refined) == 40 - len(seeds)
    again = refine_grasps(peg_beam, "beam", arm, config, seeds, keep, 40, 10_000)
    assert [g.T_part_tcp.tobytes() for g in again] == [g.T_part_tcp.tobytes() for g in refined]
    keys = {np.round(g.T_part_tcp, 6).tobytes() for g in seeds + refined}
    assert len(keys) == len(seeds) + len(refined)
    checker = CollisionChecker({})
    part = peg_beam.part("beam")
    group = BodyGroup(["beam"], ["part"], [part.collision_geometry])
    hi = arm.spec.gripper.aperture_range_m[1]
    for g in refined:
        _, release = config.openings(g.width_m, hi)
        assert not checker.gripper_vs_bodies(arm, g.T_part_tcp, release, group, np.eye(4)[None])
        assert keep(g, release)
        p, q = g.contacts_m
        local = (g.contacts_m - g.T_part_tcp[:3, 3]) @ g.T_part_tcp[:3, :3]
        assert np.allclose(local[:, [0, 2]], local[:1, [0, 2]], atol=1e-9)  # on the y axis
        assert np.linalg.norm(q - p) == pytest.approx(g.width_m)
        R = g.T_part_tcp[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0


def test_unreachable_part_has_no_grasps(peg_beam):
    spec = load_workcell("dual_panda").spec
    far = WorkcellSpec(
        spec.name, spec.arms, spec.table, make_pose(translation=(0.0, -1.4, 0.0))
    ).build()
    graph = plan_precedence(peg_beam)
    planner = GraspPlanner(peg_beam, far, graph, GraspConfig(max_grasps=10))
    out = planner.plan_part("beam")
    assert out.candidates and not out.assembling and not out.holding
    assert "ik" in out.explanation("assemble") and "ik" in out.explanation("hold")


def test_cli_grasps_writes_schema_valid_json(tmp_path, capsys):
    assert (
        main(
            ["grasps", "bundled:peg_beam", "--out", str(tmp_path), "--grasps", "20", "--jobs", "2"]
        )
        == 0
    )
    data = json.loads((tmp_path / "grasps.json").read_text())
    schema = json.loads(files("assemblyopt").joinpath("schemas/grasps.schema.json").read_text())
    jsonschema.validate(data, schema)
    assert all(v["assembling"] and v["holding"] for v in data["parts"].values())
    assert "precedence planned" in capsys.readouterr().out
    # a second run reads the precedence stage from the folder
    assert main(["grasps", "bundled:peg_beam", "--out", str(tmp_path), "--grasps", "5"]) == 0
    assert "read from" in capsys.readouterr().out
    assert main(["sequence", str(tmp_path), "--stability", "0.5"]) == 0
    seq = json.loads((tmp_path / "sequence.json").read_text())
    assert seq["stability_friction"] == 0.5
    # CP-SAT takes stability as lazy cuts: the same optimum
    assert main(["sequence", str(tmp_path), "--stability", "0.5", "--solver", "cpsat"]) == 0
    cpsat = json.loads((tmp_path / "sequence.json").read_text())
    assert cpsat["objective"]["totals"] == pytest.approx(seq["objective"]["totals"], abs=1e-5)
    assert cpsat["solver"]["id"] == "cpsat" and cpsat["solver"]["rounds"] >= 1
    assert main(["sequence", str(tmp_path)]) == 0
    seq = json.loads((tmp_path / "sequence.json").read_text())
    order = [s["part"] for s in seq["steps"]]
    assert order.index("beam") < order.index("peg_left") and order.index("post_left") < order.index(
        "beam"
    )
    assert main(["sequence", str(tmp_path / "nowhere")]) == 1
    assert "missing stage outputs" in capsys.readouterr().err


@pytest.mark.shared
def test_shared_beam_every_part_has_grasps(tmp_path):
    assert (
        main(
            [
                "grasps",
                str(shared_assembly_dir("beam")),
                "--units",
                "cm",
                "--out",
                str(tmp_path),
                "--grasps",
                "30",
                "--jobs",
                "2",
            ]
        )
        == 0
    )
    data = json.loads((tmp_path / "grasps.json").read_text())
    for part, v in data["parts"].items():
        assert v["assembling"] and v["holding"], (part, v["explanation"])
    # the sequence stage on the same folder: DP and CP-SAT reach the same objective
    totals = {}
    schema = json.loads(files("assemblyopt").joinpath("schemas/sequence.schema.json").read_text())
    for solver in ("dp", "cpsat"):
        assert main(["sequence", str(tmp_path), "--solver", solver]) == 0
        seq = json.loads((tmp_path / "sequence.json").read_text())
        jsonschema.validate(seq, schema)
        assert sorted(s["part"] for s in seq["steps"]) == sorted(data["parts"])
        totals[solver] = seq["objective"]["totals"]
    assert np.allclose(totals["dp"], totals["cpsat"], rtol=1e-6, atol=1e-9)


# --- screwing ---------------------------------------------------------------------------


def test_the_last_joint_turns_the_tcp_about_its_approach_axis(any_workcell) -> None:
    from assemblyopt.solvers.grasps import wrist_turn_sign

    robot = any_workcell.robot("assemble")
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = robot.lower_limits + rng.uniform(0.2, 0.8, len(robot.lower_limits)) * (
            robot.upper_limits - robot.lower_limits
        )
        sign = wrist_turn_sign(robot, q)
        assert sign in (1.0, -1.0)
        # independent: finite turn of the last joint against the TCP frame
        dq = np.zeros(len(q))
        dq[-1] = 0.7
        T0, T1 = robot.fk(q), robot.fk(q + dq)
        assert np.allclose(T1[:3, 3], T0[:3, 3], atol=1e-9)
        assert np.allclose(T1[:3, 2], T0[:3, 2], atol=1e-9)
        angle = np.arctan2(T0[:3, 1] @ T1[:3, 0], T0[:3, 0] @ T1[:3, 0])
        assert angle == pytest.approx(sign * 0.7, abs=1e-9)


def test_symmetry_turn_of_a_square_and_a_round_shaft() -> None:

    from assemblyopt.contacts import surface_samples
    from assemblyopt.sdf import MeshSDF
    from assemblyopt.solvers.grasps import symmetry_turn

    axis_point, axis = np.zeros(3), np.array([0, 0, 1.0])
    square = trimesh.creation.box((0.03, 0.03, 0.08))
    pads = np.array([[0.015, y, z] for y in (-0.005, 0.005) for z in (-0.01, 0.01)])
    pads = np.vstack([pads, pads * [-1, 1, 1]])
    turn = symmetry_turn(MeshSDF(square), surface_samples(square, 20000, 0), axis_point, axis, pads)
    assert turn == pytest.approx(np.pi / 2)
    rod = trimesh.creation.cylinder(0.012, 0.08, sections=48)
    pads_r = np.array(
        [[0.012 * np.cos(a), 0.012 * np.sin(a), z] for a in (0, np.pi) for z in (-0.01, 0.01)]
    )
    turn = symmetry_turn(MeshSDF(rod), surface_samples(rod, 20000, 0), axis_point, axis, pads_r)
    assert turn == pytest.approx(2 * np.pi / 48)
    # off the axis nothing maps onto itself
    assert (
        symmetry_turn(
            MeshSDF(square), surface_samples(square, 20000, 0), np.array([0.004, 0, 0]), axis, pads
        )
        is None
    )


def test_jaw_openings_of_narrow_and_wide_grasps() -> None:
    config = GraspConfig()
    holding, release = config.openings(0.02, 0.085)
    assert holding == pytest.approx(0.021) and release == pytest.approx(0.022)
    # wider than the gripper's widest / (1 + release_margin): open fully, hold halfway
    holding, release = config.openings(0.080, 0.085)
    assert release == 0.085 and holding == pytest.approx(0.0825)
    assert config.openings(0.0815, 0.085) is None  # less than 4 mm to spare at release


def test_a_box_narrower_than_the_aperture_is_grasped_across_with_the_jaw_wide_open() -> None:
    """A 78 mm block (the widest 85 mm opening less 7 mm): grasped across its 78 mm with
    the release opening clamped to the gripper's widest, each finger's pad face then
    clear of the block face it closes on."""
    from assemblyopt.assembly import Assembly

    block = trimesh.creation.box((0.078, 0.14, 0.03))
    block.apply_translation([0.0, 0.0, 0.015])
    asm = Assembly.from_meshes("block", {"block": block}, source="test")
    robot = load_workcell("dual_ur5").robot("assemble")
    hi = robot.spec.gripper.aperture_range_m[1]
    config = GraspConfig(max_grasps=60)
    grasps = sample_grasps(asm, "block", robot, config)
    across = [g for g in grasps if abs(g.width_m - 0.078) < 1e-6]
    assert len(across) >= 10
    for g in across:
        holding, release = config.openings(g.width_m, hi)
        assert release == hi and g.width_m < holding < release
        # the inner faces of the fingers at the release opening, in the part frame: each
        # at least 3.5 mm outside the block face it closes on
        y = g.T_part_tcp[:3, 1]
        assert abs(abs(y[0]) - 1.0) < 1e-9  # closing across x
        centre = g.T_part_tcp[:3, 3]
        for side in (-1.0, 1.0):
            face = centre + side * (release / 2) * y
            assert abs(face[0]) >= 0.039 + 3.5e-3 - 1e-9


def test_finger_material_is_the_generic_fingers_thickness() -> None:
    """The generic gripper's fingers are boxes of known thickness: probed on the closing
    axis, each is solid from its pad face outward by exactly that (to the probe's step)."""
    from assemblyopt.solvers.grasp_sampling import finger_material_m

    robot = load_workcell("dual_ur5").robot("assemble")
    assert robot.spec.gripper.kind == "generic"
    thickness = robot.spec.gripper.generic.finger_size_m[1]
    m = finger_material_m(robot, np.array([0.0, 0.005]))
    assert np.allclose(m[..., 0], 0.0, atol=2.5e-4)
    assert np.allclose(m[..., 1] - m[..., 0], thickness, atol=5e-4)


def test_box_crossings_match_points_sampled_along_the_rays() -> None:
    from assemblyopt.solvers.grasp_sampling import LineObstacles

    rng = np.random.default_rng(0)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R[:, 0] *= np.sign(np.linalg.det(R))  # a rotation, not a reflection
    T = make_pose(R, [0.1, -0.05, 0.02])
    size = np.array([0.2, 0.1, 0.05])
    origins = rng.uniform(-0.2, 0.3, size=(200, 3))
    dirs = rng.normal(size=(200, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    dirs[:20] = [1.0, 0.0, 0.0]  # some parallel to world axes (not to the box's)
    got = LineObstacles(boxes=((T, size),)).crossings(origins, dirs)
    ts = np.linspace(0.0, 1.0, 20001)
    for o, d, stretches in zip(origins, dirs, got, strict=True):
        local = (o + ts[:, None] * d - T[:3, 3]) @ T[:3, :3]
        inside = np.all(np.abs(local) <= size / 2, axis=1)
        want = ts[inside]
        if want.size == 0:
            assert not stretches or stretches[0][1] < 0 or stretches[0][0] > 1.0
            continue
        ((t_in, t_out),) = stretches
        assert abs(max(t_in, 0.0) - want.min()) < 1e-4 and abs(min(t_out, 1.0) - want.max()) < 1e-4


def test_grasp_line_test_drops_only_options_the_full_checks_reject(
    peg_beam, dual_panda, monkeypatch
) -> None:
    """With and without the grasp-line test, the same candidates in the same order, and
    every option it drops is one the finger-room or goal check would have rejected."""
    from assemblyopt.solvers import grasp_sampling

    graph = plan_precedence(peg_beam)
    planner = GraspPlanner(peg_beam, dual_panda, graph)
    part = "peg_left"
    arm = dual_panda.robot("assemble")
    keep, obstacles = planner.goal_filter(part)
    assert obstacles.meshes  # the beam and the post come first
    config = GraspConfig(surface_points=400, max_grasps=1000)
    pruned_counts: dict[str, int] = {}
    pruned = sample_grasps(peg_beam, part, arm, config, keep, pruned_counts, None, None, obstacles)
    monkeypatch.setattr(
        grasp_sampling,
        "finger_material_m",
        lambda robot, depths: np.full((len(depths), 2, 2), np.inf),
    )
    full_counts: dict[str, int] = {}
    full = sample_grasps(peg_beam, part, arm, config, keep, full_counts)
    assert [g.T_part_tcp.tobytes() for g in pruned] == [g.T_part_tcp.tobytes() for g in full]
    assert (
        pruned_counts["finger on the grasp line"] > 0
        and "finger on the grasp line" not in full_counts
    )
    rejected = ("no finger room", "gripper collides at the goal", "finger on the grasp line")
    assert sum(pruned_counts.get(k, 0) for k in rejected) == sum(
        full_counts.get(k, 0) for k in rejected
    )
    # both tests dropped some: the part on the line, and the table or a placed part
    assert pruned_counts["no finger room"] < full_counts["no finger room"]
    assert (
        pruned_counts["gripper collides at the goal"] < full_counts["gripper collides at the goal"]
    )


def test_a_pad_that_cuts_into_the_part_is_found_where_the_jaw_opens(dual_panda):
    """A 20 mm block with a wider foot under the pads' lower half: at the holding opening
    (21 mm; the fingers' contact with the part is not checked there) the pads cut into
    a foot wider than that, at the release (22 mm) they clear it. The fingers' inner
    faces are at ±aperture/2 (found here by bisection), so the release check must fail
    exactly when the foot is wider than a row the motion stage checks as it opens the
    jaw (its gripper step apart, as MotionConfig computes them)."""
    from assemblyopt.assembly import Assembly
    from assemblyopt.bundled import box_mm, mm_to_trimesh
    from assemblyopt.solvers.arm_motions import MotionConfig

    robot = dual_panda.robot("assemble")
    config = GraspConfig()
    ap_grasp, ap_release = config.openings(0.020, robot.spec.gripper.aperture_range_m[1])
    assert (ap_grasp, ap_release) == pytest.approx((0.021, 0.022))
    step = MotionConfig().gripper_step_m
    rows = np.linspace(
        ap_grasp, ap_release, max(2, int(np.ceil((ap_release - ap_grasp) / step)) + 1)
    )[1:-1]
    R = np.column_stack([[1, 0, 0], [0, -1, 0], [0, 0, -1]]).astype(float)  # down, jaw along y
    T_tcp = make_pose(R, np.array([0.0, 0.0, 0.025]))  # pads over z 16-34 mm
    tight = CollisionChecker({})
    verdicts = []
    for foot_mm in (20.0, 20.9, 21.3, 21.8):
        solid = box_mm((-30, -10, 0), (30, 10, 40)) + box_mm(
            (-30, -foot_mm / 2, 0), (30, foot_mm / 2, 20)
        )
        asm = Assembly.from_meshes("foot", {"block": mm_to_trimesh(solid)}, source="test")
        planner = GraspPlanner(asm, dual_panda, None)  # type: ignore[arg-type]
        group = BodyGroup.of_class("part", {"block": asm.part("block").collision_geometry})
        clear = [
            ap
            for ap in np.arange(0.0195, 0.0225, 1e-4)
            if not tight.gripper_vs_bodies(robot, T_tcp, float(ap), group, np.eye(4)[None])
        ]
        assert min(clear) == pytest.approx(max(20.0, foot_mm) * 1e-3, abs=1.5e-4)
        assert not tight.gripper_vs_bodies(robot, T_tcp, ap_release, group, np.eye(4)[None])
        expect_hit = bool(np.any(rows < foot_mm * 1e-3))
        why = planner.opening(robot, T_tcp, ap_grasp, ap_release, "block", np.eye(4), [])
        assert why == ("opening: a finger hits the grasped part" if expect_hit else ""), foot_mm
        verdicts.append(expect_hit)
    assert verdicts == [False, False, False, True]  # (a row at 21.5 mm)


def test_holds_reaching_across_the_fixture_are_found_and_ranked_last(peg_setup):
    from assemblyopt.formulations.sequence import SequenceData

    asm, wc, graph, result = peg_setup
    planner = GraspPlanner(asm, wc, graph, GraspConfig())
    probes, points = planner.pickup_probes()
    arm_a, arm_h = wc.robot("assemble"), wc.robot("hold")
    region = wc.fixture_region
    # the probes are pickups: the TCP straight down, on the grid over the fixture region
    assert len(np.unique(points)) >= 20
    tcp_body = [o.name for o in arm_a.geometry.geometryObjects].index("panda_hand_0")
    for P in probes:
        T = P[tcp_body]
        assert T[2, 2] == pytest.approx(-1.0, abs=1e-6)
        assert region.x_range_m[0] <= T[0, 3] <= region.x_range_m[1]
        assert region.y_range_m[0] <= T[1, 3] <= region.y_range_m[1]
    tight = CollisionChecker({})

    def blocked(q: np.ndarray, aperture: float) -> float:  # one probe at a time
        P_h = tight.robot_poses(arm_h, q, aperture)
        hit = [
            bool(
                tight.group_vs_group(
                    tight.robot_group(arm_h), P_h, tight.robot_group(arm_a), P, first_only=True
                )
            )
            for P in probes
        ]
        free = {int(k) for k, h in zip(points, hit, strict=True) if not h}
        return 1.0 - len(free) / len(set(points.tolist()))

    # the holding arm reaching down into the middle of the region, and at rest
    T_low = make_pose(np.diag([1.0, -1.0, -1.0]), (0.0, np.mean(region.y_range_m), 0.12))
    res = planner.ik.solve_pose(arm_h, T_low, initial_guesses=[np.asarray(arm_h.rest_q)])
    assert res.success
    across = planner.pickups_blocked(arm_h, res.solution, 0.04)
    assert across > 0.5 and across == pytest.approx(blocked(res.solution, 0.04))
    rest = np.asarray(arm_h.rest_q)
    assert planner.pickups_blocked(arm_h, rest, 0.04) == pytest.approx(blocked(rest, 0.04))
    assert planner.pickups_blocked(arm_h, rest, 0.04) < 0.5
    for r in result.parts.values():
        for f in r.holding[:5]:
            assert f.pickups_blocked == pytest.approx(blocked(f.q_goal, f.aperture_m), abs=1e-6)
    # the sequence keeps a hold that reaches across the fixture after every other one
    grasps = json.loads(json.dumps(result.to_json()))
    part = max(asm.part_ids, key=lambda p: len(grasps["parts"][p]["holding"]))
    for f in grasps["parts"][part]["holding"]:
        f["pickups_blocked"] = 0.0
    full = SequenceData.from_stages(asm, graph, grasps, None, 1000, 1000)
    first = full.holding[part][0].id
    held_first = next(f for f in grasps["parts"][part]["holding"] if f["grasp"] == first)
    held_first["pickups_blocked"] = 0.9
    moved = SequenceData.from_stages(asm, graph, grasps, None, 1000, 1000)
    assert [g.id for g in moved.holding[part]] == [g.id for g in full.holding[part][1:]] + [first]


def test_a_holding_gripper_narrower_than_the_sampled_one_rejects_what_it_cannot_take(
    peg_beam,
):
    """Candidates are sampled for the assembling arm's gripper (UR5: 85 mm); a holding
    Panda hand (80 mm) rejects the grasps it could not let go of, with the reason, instead
    of stopping the stage; the ones it can take are checked as before."""
    from assemblyopt.grasp import PartGrasps
    from assemblyopt.solvers.ik import run_batched

    spec = {"assemble": "ur5", "hold": "panda"}
    specs = {role: preset_robot_specs()[name] for role, name in spec.items()}
    cell = WorkcellSpec(
        name="mixed",
        arms=(
            ArmSpec("assemble", specs["assemble"], make_pose(translation=(0.45, 0.2, 0.0))),
            ArmSpec("hold", specs["hold"], make_pose(translation=(-0.45, 0.2, 0.0))),
        ),
    ).build()
    graph = plan_precedence(peg_beam)
    planner = GraspPlanner(peg_beam, cell, graph, GraspConfig())
    part = peg_beam.part_ids[0]
    # (the width alone decides: the pose is never reached)
    wide = Grasp(0, part, np.eye(4), 0.078, np.zeros((2, 3)), np.zeros((0, 3)), 1.0)
    panda, ur5 = cell.robot("hold"), cell.robot("assemble")
    assert planner.apertures(panda, wide) is None and planner.apertures(ur5, wide) is not None
    out = PartGrasps(part, [wide])

    def hold() -> Any:
        return (yield from planner.holding(panda, wide, [], [], out))

    assert run_batched(planner.ik, [hold()]) == [None]
    assert out.rejected["hold"] == {"too wide for the franka_hand gripper": 1}


def test_rays_are_cast_by_embree_with_the_hits_of_trimesh_numpy_caster():
    """Grasp sampling casts its rays through trimesh's Embree intersector (embreex): the
    same hits, rays and triangles as trimesh's numpy ray_triangle, to 1e-12 m, beyond the
    0.1 mm from the ray's origin that the sampling ignores (ray_triangle also reports the
    surface the ray starts 1 um inside of)."""
    from trimesh.ray import ray_pyembree, ray_triangle

    from assemblyopt import load_assembly

    asm = load_assembly("bundled:peg_beam")
    for pid in asm.part_ids:
        mesh = asm.part(pid).mesh
        assert isinstance(mesh.ray, ray_pyembree.RayMeshIntersector)
        pts, faces = trimesh.sample.sample_surface(mesh, 300, seed=1)
        normals = mesh.face_normals[faces]
        args = (pts - 1e-6 * normals, -normals)
        got = mesh.ray.intersects_location(*args, multiple_hits=True)
        want = ray_triangle.RayMeshIntersector(mesh).intersects_location(*args, multiple_hits=True)

        def ordered(hits, pts=pts):
            loc, ray, tri = hits
            far = np.linalg.norm(loc - pts[ray], axis=1) >= 1e-4
            loc, ray, tri = loc[far], ray[far], tri[far]
            k = np.lexsort((loc[:, 2], loc[:, 1], loc[:, 0], ray))
            return loc[k], ray[k], tri[k]

        (la, ra, ta), (lb, rb, tb) = ordered(got), ordered(want)
        assert len(la) == len(lb) > 0, pid
        assert np.array_equal(ra, rb) and np.array_equal(ta, tb), pid
        assert np.abs(la - lb).max() < 1e-12, pid
