"""Parts pushed home (issue 16): the release points, the lateral hold, the push pose, the
grasp stage on bundled:bracket_bolts, and a whole plan of bundled:close_pins through the
validator, with plans it must reject."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from assemblyopt.assembly import load_assembly
from assemblyopt.collision import CollisionChecker
from assemblyopt.geometry import make_pose, rot_z
from assemblyopt.solvers.push import laterally_held, push_contact, release_points
from assemblyopt.workcell import load_workcell


@pytest.fixture(scope="module")
def bracket():
    return load_assembly("bundled:bracket_bolts")


def test_release_points_follow_the_first_straight_unturned_stretch() -> None:
    up = [make_pose(translation=(0.0, 0.0, 0.004 * i)) for i in range(6)]  # 0 … 20 mm up
    side = [make_pose(translation=(0.003 * i, 0.0, 0.02)) for i in range(1, 3)]
    turned = [make_pose(rot_z(0.3), (0.0, 0.0, 0.024))]
    pts = release_points(up + side, max_m=0.05)
    assert [p.index for p in pts] == [1, 2, 3, 4, 5]  # not past the corner
    assert np.allclose([p.distance_m for p in pts], [0.004, 0.008, 0.012, 0.016, 0.02])
    assert all(np.allclose(p.direction, [0, 0, 1]) for p in pts)
    assert [p.index for p in release_points(up, max_m=0.01)] == [1, 2]
    assert [p.index for p in release_points(up[:3] + turned, max_m=0.05)] == [1, 2]
    assert release_points(up[:1], 0.05) == []


def test_a_bolt_is_held_on_its_line_only_while_its_shank_is_in_the_foot(bracket) -> None:
    """Against brute force: the bolt moved across its line in 16 directions (not only the
    four the test uses) meets the bracket or the plate while its shank (13 mm) is in the
    foot's hole (the top 5 mm of it), and moves freely once it is out."""
    P = bracket.part("bolt0")
    around = [(bracket.part(p).collision_geometry, np.eye(4)) for p in ("plate", "bracket")]
    checker = CollisionChecker({})
    for out_mm, expect in ((4.0, True), (9.0, True), (14.0, False), (20.0, False)):
        T = make_pose(translation=(0.0, 0.0, out_mm * 1e-3))
        got = laterally_held(P.collision_geometry, T, np.array([0.0, 0.0, 1.0]), around, 1e-3)
        brute = []
        for a in np.linspace(0, 2 * np.pi, 16, endpoint=False):
            S = T.copy()
            S[:3, 3] += 1e-3 * np.array([np.cos(a), np.sin(a), 0.0])
            brute.append(any(checker.collide(P.collision_geometry, S, g, G) for g, G in around))
        assert got is expect and all(brute) is expect, out_mm


@pytest.mark.parametrize("yaw", [0.0, np.pi / 4, np.pi / 2])
def test_the_push_pose_puts_the_closed_fingertips_on_the_back_face(bracket, yaw) -> None:
    """Independently of the advancement: the closed gripper at the pose is within 20 um of
    the bolt and clear of it (Coal distances), a finger is what is nearest, the TCP axis
    points down the insertion through the centre of mass, and 0.1 mm lower it cuts in."""
    robot = load_workcell("dual_panda").robot("assemble")
    P = bracket.part("bolt0")
    u = np.array([0.0, 0.0, 1.0])
    T = push_contact(robot, P.mesh, P.collision_geometry, P.mass.com_m, u, yaw, 0.0)
    assert T is not None
    assert np.allclose(T[:3, 2], -u)
    assert np.linalg.norm(np.cross(T[:3, 3] - P.mass.com_m, u)) < 1e-9
    bodies = robot.gripper_geometry_in_tcp(0.0)

    def nearest(T_tcp):
        return min(
            (CollisionChecker.distance(g, T_tcp @ G, P.collision_geometry, np.eye(4)), i)
            for i, g, G in bodies
        )

    gap, i = nearest(T)
    assert 0.0 < gap <= 2e-5 and robot.body_classes[i] == "finger"
    lower = T.copy()
    lower[:3, 3] -= 1e-4 * u
    assert nearest(lower)[0] <= 0.0


def test_bolts_no_grasp_reaches_are_given_grasps_that_push_them_home(bracket) -> None:
    """bundled:bracket_bolts: every grasp of a bolt at its goal meets the bracket, so each
    bolt's assembling grasps let it go short and push it home; the plate's do not."""
    from assemblyopt.solvers.grasps import plan_grasps
    from assemblyopt.solvers.precedence import plan_precedence

    wc = load_workcell("dual_panda")
    result = plan_grasps(bracket, wc, plan_precedence(bracket), jobs=2)
    for bolt in ("bolt0", "bolt1"):
        pushed = result.parts[bolt].assembling
        assert pushed and all(f.push is not None and f.push.distance_m > 0 for f in pushed)
        f = pushed[0]
        assert len(f.push.q_path) == f.push.release_index + 1  # goal … release point
    assert all(f.push is None for f in result.parts["plate"].assembling)


def test_a_stuck_sequence_pushes_a_pin_home_and_the_validator_rejects_bad_pushes(
    tmp_path: Path,
) -> None:
    """bundled:close_pins: every grasp of the second pin meets the first, so the sequence
    is stuck; the pipeline adds grasps that push it home and plans. The plan validates;
    the validator rejects a push pose off where the TCP comes down, a push whose rows run
    back out, and a pin let go short with no push stated."""
    from assemblyopt.pipeline.run import run_plan
    from assemblyopt.validate import validate_plan

    stats = run_plan("bundled:close_pins", tmp_path, jobs=2)
    assert stats["success"], stats.get("failure")
    assert len(stats["push_parts"]) == 1
    pin = stats["push_parts"][0]
    assert validate_plan(tmp_path, jobs=2).ok
    plan = json.loads((tmp_path / "plan.json").read_text())
    steps = {s["part"]: s for s in plan["sequence"]["steps"]}
    assert [p for p, s in steps.items() if s.get("push")] == [pin]
    assert list(steps)[-1] == pin  # (the first pin has grasps that reach its goal)
    kinds = [(t["kind"], t["part"]) for t in plan["trajectories"] if t["arm"] == "assemble"]
    i = kinds.index(("insert", pin))
    # insert to the release point, let go, back off, close, come down, push
    assert kinds[i + 1] == ("gripper", pin) and ("push", pin) in kinds[i + 2 : i + 8]

    def rejects(edit, check: str) -> None:
        bad = tmp_path.parent / f"bad_{check}"
        shutil.rmtree(bad, ignore_errors=True)
        shutil.copytree(tmp_path, bad)
        p = copy.deepcopy(plan)
        edit(p)
        (bad / "plan.json").write_text(json.dumps(p))
        got = validate_plan(bad, jobs=2)
        assert not got.ok and any(v.check == check for v in got.violations), [
            str(v) for v in got.violations
        ]

    def pushes(p):
        return [t for t in p["trajectories"] if t["kind"] == "push"]

    def stated_pose_off(p):  # the stated push pose 3 mm off where the TCP comes down
        step = next(s for s in p["sequence"]["steps"] if s["part"] == pin)
        step["push"]["T_part_tcp"]["xyz"][0] += 0.003

    def pulls_back(p):  # halfway, the push's rows run back: the bolt comes out again
        tr = pushes(p)[0]
        n = len(tr["q"])
        m = n // 2 + 1
        tr["q"] = tr["q"][:m] + tr["q"][m - 2 :: -1][: n - m]

    def no_push_stated(p):
        for s in p["sequence"]["steps"]:
            s.pop("push", None)

    rejects(stated_pose_off, "grasp")
    rejects(pulls_back, "push")
    rejects(no_push_stated, "grasp")
