"""End to end: `assemblyopt plan` on a bundled assembly, and the validator catching faults
planted into a valid plan (an obstacle moved into a motion, broken limits, grasps, order)."""

from __future__ import annotations

import dataclasses
import itertools
import json
import shutil
import subprocess
import sys
from importlib.resources import files
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from assemblyopt.cli import main
from assemblyopt.geometry import pose_from_json, pose_to_json
from assemblyopt.pipeline import run_plan
from assemblyopt.validate import validate_plan
from tests.conftest import shared_assembly_dir


def _copy(planned: Path, tmp_path: Path) -> tuple[Path, dict]:
    out = tmp_path / "plan"
    shutil.copytree(planned, out)
    return out, json.loads((out / "plan.json").read_text())


def _write(out: Path, plan: dict) -> None:
    (out / "plan.json").write_text(json.dumps(plan))


def test_plan_keeps_every_joint_within_its_acceleration_limit(planned: Path) -> None:
    """The validator's second differences against the robots' published limits."""
    report = validate_plan(planned)
    assert report.ok and 0.0 < report.max_acceleration_ratio <= 1.0


def test_plan_writes_the_documented_files_and_validates(planned: Path) -> None:
    for name in ("plan.json", "stats.json", "fixture.stl", "viewer.html"):
        assert (planned / name).is_file(), name
    plan = json.loads((planned / "plan.json").read_text())
    schema = json.loads(files("assemblyopt").joinpath("schemas/plan.schema.json").read_text())
    jsonschema.validate(plan, schema)
    kinds = {t["kind"] for t in plan["trajectories"]}
    assert {"transit", "transfer", "insert", "retract", "gripper"} <= kinds
    inserted = [t["part"] for t in plan["trajectories"] if t["kind"] == "insert"]
    assert inserted == [s["part"] for s in plan["sequence"]["steps"]]
    # listed in the order they start; each arm's time runs forward
    starts = [t["t"][0] for t in plan["trajectories"]]
    assert starts == sorted(starts)
    for role in ("assemble", "hold"):
        ends = [(t["t"][0], t["t"][-1]) for t in plan["trajectories"] if t["arm"] == role]
        assert all(b[0] >= a[1] - 1e-9 for a, b in itertools.pairwise(ends))
    report = validate_plan(planned)
    assert report.ok and report.configurations > 1000 and report.contacts > 0
    stats = json.loads((planned / "stats.json").read_text())
    assert stats["success"] and all(s["success"] for s in stats["stages"].values())


def test_plan_reports_every_states_stability_and_margin(planned: Path) -> None:
    plan = json.loads((planned / "plan.json").read_text())
    report = plan["stability"]
    assert len(report["steps"]) == len(plan["sequence"]["steps"])
    # stability is on by default: every state the plan passes through stands (after an
    # insertion with its hold, unless the next hold is taken before the part is let go)
    assert report["steps"][0]["before_insertion"] is None
    assert all(e["before_insertion"]["stands"] for e in report["steps"][1:])
    assert report["steps"][-1]["with_hold"]["stands"]
    steps = plan["sequence"]["steps"]
    for e, nxt in zip(report["steps"], steps[1:], strict=False):
        assert (e["gripping_inserted"] is None) == e["without_hold"]["stands"]
        gripping = nxt.get("hold_switch") == "while gripping"
        assert e["with_hold"]["stands"] or gripping
        if not e["without_hold"]["stands"] and "hold_switch" in nxt:
            assert gripping and e["gripping_inserted"]["stands"]
    fractions = [
        e[w]["disturbance_fraction"]
        for e in report["steps"]
        for w in ("with_hold", "without_hold")
        if e[w]["disturbance_fraction"] is not None
    ]
    assert report["smallest_margin"] == min(fractions) > 0
    # the posts stand alone on the table: they slide first, at mu / sqrt(1 + mu^2)
    mu = report["friction"]
    assert report["steps"][0]["without_hold"]["disturbance_fraction"] == pytest.approx(
        mu / np.sqrt(1 + mu**2), rel=0.01
    )


def test_insertion_is_slower_than_free_motion(planned: Path) -> None:
    plan = json.loads((planned / "plan.json").read_text())
    v_lim = np.asarray(plan["workcell"]["arms"]["assemble"]["velocity_limits"])

    def peak(kind: str) -> float:
        out = 0.0
        for t in plan["trajectories"]:
            if t["kind"] == kind and t["arm"] == "assemble" and len(t["t"]) > 1:
                v = np.abs(np.diff(t["q"], axis=0)) / np.diff(t["t"])[:, None]
                out = max(out, float((v / v_lim).max()))
        return out

    assert 0 < peak("insert") < 0.5 * peak("transit") <= 1.0


def test_second_run_reuses_every_stage(planned: Path, tmp_path: Path) -> None:
    out, _ = _copy(planned, tmp_path)
    before = (out / "plan.json").read_bytes()
    stats = run_plan("bundled:peg_beam", out, jobs=1)
    assert stats["success"]
    assert all(stats["stages"][s]["reused"] for s in ("precedence", "grasps", "motion"))
    assert (out / "plan.json").read_bytes() == before


def test_one_run_loads_the_assembly_twice_the_planner_and_the_validator(
    planned: Path, tmp_path: Path, monkeypatch
) -> None:
    """The stages and the report share the run's assembly; only the validator, which must
    stay independent, loads its own. Sequence, fixture and motion are planned again here
    (their cache records are dropped), and plan.json comes out the same."""
    import assemblyopt.assembly as assembly_module

    out, _ = _copy(planned, tmp_path)
    before = json.loads((out / "plan.json").read_text())
    records = json.loads((out / "stages.json").read_text())
    for name in ("sequence", "fixture", "motion"):
        records.pop(name)
    (out / "stages.json").write_text(json.dumps(records))
    loads = []
    compute = assembly_module.compute_contacts
    monkeypatch.setattr(
        assembly_module, "compute_contacts", lambda *a, **k: loads.append(1) or compute(*a, **k)
    )
    stats = run_plan("bundled:peg_beam", out, jobs=1)
    assert stats["success"]
    assert not stats["stages"]["motion"]["reused"] and stats["stages"]["grasps"]["reused"]
    assert len(loads) == 2
    after = json.loads((out / "plan.json").read_text())
    for key in ("t", "q", "aperture_m", "kind", "arm", "part"):
        assert [tr[key] for tr in after["trajectories"]] == [
            tr[key] for tr in before["trajectories"]
        ]
    assert after["sequence"] == before["sequence"] and after["fixture"] == before["fixture"]


def test_a_failed_pick_moves_the_part_on_the_fixture_not_the_plan(
    planned: Path, tmp_path: Path, monkeypatch
) -> None:
    """The feedback loop: a pick that fails where the part sits gets another pickup yaw
    (the fixture alone is planned again, the sequence is kept), the attempt is reported in
    stats.json and the plan validates."""
    import assemblyopt.solvers.plan as plan_module
    from assemblyopt.solvers.arm_motions import MotionError

    out, before = _copy(planned, tmp_path)
    pickup_before = json.loads((out / "pickup.json").read_text())
    records = json.loads((out / "stages.json").read_text())
    records.pop("motion")
    (out / "stages.json").write_text(json.dumps(records))
    pick = plan_module.MotionPlanner._pick
    failed: list[tuple[str, int]] = []

    def pick_failing_once(self, state, s):  # type: ignore[no-untyped-def]
        if not failed:
            failed.append((s.part, s.grasp_id))
            raise MotionError(
                f"step {s.index}: cannot pick {s.part!r} (planted).",
                "",
                [("pickup", s.part, s.grasp_id)],
            )
        return pick(self, state, s)

    monkeypatch.setattr(plan_module.MotionPlanner, "_pick", pick_failing_once)
    stats = run_plan("bundled:peg_beam", out, jobs=1)
    assert stats["success"], stats["stages"]["validate"]["violations"]
    part, gid = failed[0]
    feedback = stats["stages"]["motion"]["feedback"]
    assert feedback["attempts"] == 1 and feedback["tried"][0]["replanned"] == ["fixture"]
    assert "pickup yaw" in feedback["tried"][0]["change"]
    old_yaw = pickup_before["parts"][part]["yaw_index"]
    pickup = json.loads((out / "pickup.json").read_text())
    assert pickup["excluded_pickups"] == [[part, gid, old_yaw]]
    assert pickup["parts"][part]["yaw_index"] != old_yaw
    after = json.loads((out / "plan.json").read_text())
    assert after["sequence"] == before["sequence"]


def test_feedback_tries_other_pickups_before_giving_up_the_grasp(planned: Path) -> None:
    from assemblyopt import load_assembly
    from assemblyopt.pipeline.run import MotionStage, PlanRun
    from assemblyopt.pipeline.stages import PlanConfig
    from assemblyopt.solvers.arm_motions import MotionError
    from assemblyopt.workcell import load_workcell

    config = PlanConfig.seeded(0)
    run = PlanRun(
        planned,
        load_assembly("bundled:peg_beam"),
        load_workcell("dual_panda"),
        "dual_panda",
        config,
        1,
        lambda _m: None,
    )
    part = json.loads((planned / "sequence.json").read_text())["steps"][0]["part"]
    exc = MotionError("planted.", "", [("pickup", part, 7)])
    changes = [MotionStage._remedy(run, exc) for _ in range(config.max_pickup_changes + 2)]
    kinds = [[s.name for s in c[1]] if c else None for c in changes]
    assert kinds[: config.max_pickup_changes] == [["fixture"]] * config.max_pickup_changes
    assert kinds[config.max_pickup_changes] == ["sequence", "fixture"]
    assert run.excluded == [("assemble", part, 7)]
    assert kinds[-1] is None  # nothing left to change for this failure


def test_same_plan_under_load_and_with_one_job(planned: Path, tmp_path: Path) -> None:
    """Same inputs and seed give byte-identical plan.json, with a CPU-bound process running
    beside the planner and with one job instead of the fixture's two (no wall-clock limit
    decides anything, and plan.json holds no timings)."""
    burner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        stats = run_plan("bundled:peg_beam", tmp_path / "loaded", jobs=1)
    finally:
        burner.kill()
        burner.wait()
    assert stats["success"]
    assert (tmp_path / "loaded" / "plan.json").read_bytes() == (planned / "plan.json").read_bytes()
    assert stats["stages"]["motion"]["counts"]["rrt_seconds"] >= 0.0  # timings: stats.json


def test_a_plan_whose_absolute_robot_paths_are_gone_still_validates_and_views(
    planned: Path, tmp_path: Path
) -> None:
    """plan.json copied to another machine (or kept after the venv moved): the preset
    robots are found by their package-relative URDF reference."""
    from assemblyopt.report.viewer import plan_scene

    out, plan = _copy(planned, tmp_path)
    for arm in plan["workcell"]["arms"].values():
        assert arm["urdf_ref"]["package"] == "example-robot-data"
        arm["urdf"] = "/nonexistent/venv/share/" + arm["urdf_ref"]["path"]
        arm["package_root"] = "/nonexistent/venv/share"
    _write(out, plan)
    report = validate_plan(out)
    assert report.ok, report.violations[:3]
    assert plan_scene(out).duration_s > 0


def test_validator_rejects_an_obstacle_moved_into_a_motion(planned: Path, tmp_path: Path) -> None:
    out, plan = _copy(planned, tmp_path)
    # a 6 cm cube where the assembling arm's TCP passes midway through its first transit
    from assemblyopt.workcell import load_workcell

    robot = load_workcell(plan["workcell"]["name"]).robot("assemble")
    k, tr = next(
        (i, t)
        for i, t in enumerate(plan["trajectories"])
        if t["kind"] == "transit" and t["arm"] == "assemble" and len(t["t"]) > 10
    )
    q_mid = np.asarray(tr["q"][len(tr["q"]) // 2])
    T = np.eye(4)
    T[:3, 3] = robot.fk(q_mid)[:3, 3]
    plan["workcell"]["obstacles"].append(
        {"name": "intruder", "kind": "box", "size_m": [0.06, 0.06, 0.06], "pose": pose_to_json(T)}
    )
    _write(out, plan)
    report = validate_plan(out)
    assert not report.ok
    hits = [v for v in report.violations if v.check == "collision" and "intruder" in v.message]
    assert hits and hits[0].trajectory == k
    # checked in two processes: the same report, in the same order, and the limit holds
    twice = validate_plan(out, jobs=2)
    assert twice.to_json() | {"seconds": 0} == report.to_json() | {"seconds": 0}
    few = validate_plan(out, max_violations=2, jobs=2)
    assert few.violations == report.violations[:2] and few.truncated == (len(report.violations) > 2)
    # the CLI prints the violations and exits non-zero
    assert main(["validate", str(out)]) == 1


def test_validator_rejects_a_part_moved_into_the_transfer(planned: Path, tmp_path: Path) -> None:
    out, plan = _copy(planned, tmp_path)
    # put a part still waiting on the fixture where the carried part passes
    trs = plan["trajectories"]
    k = next(i for i, t in enumerate(trs) if t["kind"] == "transfer" and len(t["t"]) > 10)
    carried = trs[k]["part"]
    later = [s["part"] for s in plan["sequence"]["steps"]]
    waiting = later[later.index(carried) + 1]
    from assemblyopt.workcell import load_workcell

    robot = load_workcell(plan["workcell"]["name"]).robot("assemble")
    q_mid = np.asarray(trs[k]["q"][len(trs[k]["q"]) // 2])
    T_tcp = robot.fk(q_mid)
    step = next(s for s in plan["sequence"]["steps"] if s["part"] == carried)
    T_part = T_tcp @ np.linalg.inv(pose_from_json(step["assembling_grasp"]["T_part_tcp"]))
    plan["fixture"]["parts"][waiting]["T_world_part"] = pose_to_json(T_part)
    _write(out, plan)
    report = validate_plan(out)
    assert any(
        v.check == "collision" and waiting in v.message and v.trajectory == k
        for v in report.violations
    ), [str(v) for v in report.violations[:5]]


@pytest.mark.parametrize("fault", ["limits", "jump", "speed", "acceleration", "grasp", "order"])
def test_validator_rejects_planted_faults(planned: Path, tmp_path: Path, fault: str) -> None:
    out, plan = _copy(planned, tmp_path)
    trs = plan["trajectories"]
    expected = {
        "limits": "joint limits",
        "jump": "continuity",
        "speed": "velocity",
        "acceleration": "acceleration",
        "grasp": "grasp",
        "order": "precedence",
    }[fault]
    if fault == "limits":
        tr = next(t for t in trs if t["kind"] == "transit")
        hi = plan["workcell"]["arms"][tr["arm"]]["upper_limits"]
        tr["q"][-2][0] = hi[0] + 0.05
    elif fault == "jump":
        del trs[3]
    elif fault == "speed":
        tr = next(t for t in trs if t["kind"] == "transit" and len(t["t"]) > 10)
        t0 = tr["t"][0]
        tr["t"] = [t0 + (x - t0) * 0.2 for x in tr["t"]]
    elif fault == "acceleration":  # a 4 mrad kink in a slow transfer: 20 rad/s², 0.2 rad/s
        tr = next(t for t in trs if t["kind"] == "transfer" and len(t["t"]) > 10)
        tr["q"][len(tr["q"]) // 2][0] += 0.004
    elif fault == "grasp":
        g = plan["sequence"]["steps"][0]["assembling_grasp"]["T_part_tcp"]
        g["xyz"][0] += 0.004
    elif fault == "order":
        plan["precedence"]["edges"] = [[v, u] for u, v in plan["precedence"]["edges"]]
    _write(out, plan)
    report = validate_plan(out)
    assert any(v.check == expected for v in report.violations), [
        str(v) for v in report.violations[:5]
    ]


def test_validator_checks_that_every_replayed_state_stands(planned: Path, tmp_path: Path) -> None:
    """The plan asks for stability: the validator checks every state its replay passes
    through (the parts in place, the ones an arm grips). With the world's gravity turned
    40° off the assembly's vertical (every goal tilted) the posts slide off at friction
    0.5, and it says so; a plan whose sequence did not require stability is not checked."""
    report = validate_plan(planned)
    assert report.ok and report.stability_states >= len(
        json.loads((planned / "plan.json").read_text())["sequence"]["steps"]
    )
    out, plan = _copy(planned, tmp_path)
    tilt = np.eye(4)
    tilt[:3, :3] = Rotation.from_euler("x", 40, degrees=True).as_matrix()
    for rec in plan["assembly"]["parts"].values():
        rec["T_world_goal"] = pose_to_json(tilt @ pose_from_json(rec["T_world_goal"]))
    _write(out, plan)
    report = validate_plan(out)
    falls = [v for v in report.violations if v.check == "stability"]
    assert falls and "do not stand under gravity" in falls[0].message, [
        str(v) for v in report.violations[:5]
    ]
    plan["stability"]["required"] = False
    _write(out, plan)
    assert not any(v.check == "stability" for v in validate_plan(out).violations)


def test_validate_without_a_plan_is_a_one_line_error(tmp_path: Path, capsys) -> None:
    assert main(["validate", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip()
    assert "plan.json does not exist" in err and "assemblyopt plan" in err


def test_plan_rejects_an_unknown_workcell(tmp_path: Path, capsys) -> None:
    code = main(["plan", "bundled:peg_beam", "--out", str(tmp_path), "--workcell", "nope"])
    assert code == 1
    err = capsys.readouterr().err
    assert "dual_panda" in err  # the valid names are listed
    assert not (tmp_path / "plan.json").exists()


def test_shared_beam_end_to_end(tmp_path: Path) -> None:
    """Smoke test of every stage on one shared Fabrica assembly."""
    src = shared_assembly_dir("beam")
    stats = run_plan(str(src), tmp_path, units="cm", jobs=2)
    assert stats["success"], stats["stages"]["validate"]["violations"][:5]
    assert set(stats["stages"]) == {
        "precedence",
        "grasps",
        "sequence",
        "fixture",
        "motion",
        "validate",
        "viewer",
    }
    assert (tmp_path / "viewer.html").stat().st_size > 1e5


def test_validator_and_planner_collision_checks_agree(planned: Path) -> None:
    """Two code paths (the validator's direct Coal calls with bounding spheres, the
    planner's grouped checker with AABBs) give the same verdict on random configurations."""
    import trimesh

    from assemblyopt.assembly import load_assembly
    from assemblyopt.coal_utils import bvh_from_mesh
    from assemblyopt.collision import BodyGroup, CollisionChecker
    from assemblyopt.solvers.motion import ArmScene
    from assemblyopt.validate import ValidationReport, _Replay
    from assemblyopt.workcell import load_workcell

    plan = json.loads((planned / "plan.json").read_text())
    report = ValidationReport()
    replay = _Replay(plan, planned, report, limit=10**9)
    wc = load_workcell(plan["workcell"]["name"])
    asm = load_assembly(plan["assembly"]["source"])
    arm, other = wc.robot("assemble"), wc.robot("hold")
    mesh = trimesh.load(planned / "fixture.stl", file_type="stl", force="mesh")
    mesh.apply_scale(0.001)
    poses = {p: pose_from_json(v["T_world_part"]) for p, v in plan["fixture"]["parts"].items()}
    ids = sorted(poses)
    scene = ArmScene(
        arm,
        CollisionChecker({}),
        [
            (BodyGroup.boxes({"table": ("table", wc.table.size_m)}), wc.table.T_world_table[None]),
            (
                BodyGroup(["fixture"], ["fixture"], [bvh_from_mesh(mesh.vertices, mesh.faces)]),
                np.eye(4)[None],
            ),
            (
                BodyGroup(ids, ["part"] * len(ids), [asm.part(p).collision_geometry for p in ids]),
                np.stack([poses[p] for p in ids]),
            ),
        ],
        other=(other, other.rest_q, 0.04),
        aperture_m=0.04,
    )
    P_o = other.geometry_placements(other.rest_q, 0.04)
    rng = np.random.default_rng(7)
    verdicts = []
    for _ in range(150):
        q = np.clip(arm.rest_q + rng.normal(0, 0.9, arm.dof), arm.lower_limits, arm.upper_limits)
        violation, _, _ = replay.check_config(
            0, 0, "assemble", q, 0.04, P_o, {"assemble": None, "hold": None}, {}, dict(poses), None
        )
        planner_hit = bool(scene.collisions(q, first_only=True))
        verdicts.append((violation is not None, planner_hit))
    assert all(a == b for a, b in verdicts), sum(a != b for a, b in verdicts)
    assert any(a for a, _ in verdicts) and not all(a for a, _ in verdicts)


def test_validator_lets_both_arms_grip_one_part_at_once(planned: Path) -> None:
    """A part carried by one arm while the other arm's fingers grip it too (the holding
    arm takes it over before the assembling arm lets go) is not a collision; the same
    fingers on it without that grip are."""
    from assemblyopt.validate import ValidationReport, _Replay

    plan = json.loads((planned / "plan.json").read_text())
    replay = _Replay(plan, planned, ValidationReport(), limit=10**9)
    grip = next(
        t
        for t in plan["trajectories"]
        if t["arm"] == "hold" and t["kind"] == "gripper" and t["part"] is not None
    )
    part = grip["part"]
    hold_arm, arm = replay.arms["hold"].robot, replay.arms["assemble"].robot
    # the jaw a little tighter than planned: its fingers touch the part (as they do when
    # the two arms' views of the part's pose differ by a fraction of a millimetre)
    q_hold, ap_hold = np.asarray(grip["q"][-1], float), 0.9 * float(grip["aperture_m"][-1])
    T_part = pose_from_json(plan["assembly"]["parts"][part]["T_world_goal"])
    # the assembling arm at home, "carrying" the part where the holding arm grips it
    q = arm.rest_q
    T_tcp_part = {"assemble": np.linalg.inv(arm.fk(q)) @ T_part}
    poses = {p: pose_from_json(v["T_world_goal"]) for p, v in plan["assembly"]["parts"].items()}
    P_hold = hold_arm.geometry_placements(q_hold, ap_hold)

    def check(hold_grips: str | None):
        grips = {"assemble": part, "hold": hold_grips}
        violation, _, _ = replay.check_config(
            0, 0, "assemble", q, 0.04, P_hold, grips, T_tcp_part, poses, None
        )
        return violation

    assert check(part) is None
    lone = check(None)
    assert lone is not None and f"carried {part} hits the hold arm's" in lone.message


def test_validator_depth_along_a_motion_equals_fresh_queries():
    """The validator's penetration depth with its per-pair memo (samples skipped while
    they moved less than their distance bound) equals the depth measured afresh at every
    pose, for a peg sliding into, through and out of a block's tight hole."""
    import trimesh

    from assemblyopt.coal_utils import bvh_from_mesh
    from assemblyopt.geometry import make_pose
    from assemblyopt.validate import _Body, _penetration

    block = trimesh.creation.box((0.06, 0.06, 0.04)).difference(
        trimesh.creation.cylinder(radius=0.0101, height=0.05, sections=48)
    )
    peg = trimesh.creation.cylinder(radius=0.0103, height=0.08, sections=40)  # 0.2 mm over
    bodies = [
        _Body(n, "part", bvh_from_mesh(m.vertices, m.faces), m)
        for n, m in (("block", block), ("peg", peg))
    ]
    memo: dict = {}
    depths = []
    for k, z in enumerate(np.linspace(0.09, -0.09, 61)):
        T = make_pose(
            rotation=trimesh.transformations.rotation_matrix(0.02 * k, [0, 0, 1])[:3, :3],
            translation=(0.0005 * np.sin(k), 0.0, z),
        )
        fresh = _penetration(bodies[1], T, bodies[0], np.eye(4))
        tracked = _penetration(bodies[1], T, bodies[0], np.eye(4), memo)
        assert tracked == pytest.approx(fresh, abs=1e-12)
        depths.append(fresh)
    assert max(depths) > 1.5e-4 and min(depths) == 0.0  # inside the hole it overlaps


def _moving(tr: dict) -> bool:
    q = np.asarray(tr["q"], float)
    return bool(np.abs(q - q[0]).max() > 1e-6)


def test_both_arms_move_at_once_and_stay_apart(planned: Path) -> None:
    """The plan overlaps the two arms' motions (both moving in one interval) and is shorter
    than one arm at a time; an independent replay (plan.timeline every 5 ms of every
    overlap, Coal's exact test of every body of one arm against every body of the other)
    finds the arms apart throughout."""
    from assemblyopt.collision import CollisionChecker
    from assemblyopt.plan import PlanFolder, timeline

    folder = PlanFolder.load(planned)
    plan = folder.plan
    sched = plan["motion"]["stats"]["schedule"]
    assert sched["concurrent"] and sched["robot_time_s"] < sched["robot_time_sequential_s"]
    trs = plan["trajectories"]
    assert [tr["t"][0] for tr in trs] == sorted(tr["t"][0] for tr in trs)
    spans = {
        r: [(tr["t"][0], tr["t"][-1]) for tr in trs if tr["arm"] == r and _moving(tr)]
        for r in ("assemble", "hold")
    }
    overlaps = [
        (max(a0, h0), min(a1, h1))
        for a0, a1 in spans["assemble"]
        for h0, h1 in spans["hold"]
        if min(a1, h1) - max(a0, h0) > 0.05
    ]
    assert overlaps
    times = np.concatenate([np.arange(t0, t1, 0.005) for t0, t1 in overlaps])
    checker = CollisionChecker({})
    ra, rh = folder.robots["assemble"], folder.robots["hold"]
    for f in timeline(plan, folder.robots, times):
        hits = checker.robot_vs_robot(
            ra, f.q["assemble"], f.aperture["assemble"], rh, f.q["hold"], f.aperture["hold"]
        )
        assert not hits, (f.t, hits[0])


def test_validator_checks_each_arm_against_the_other_where_it_is_at_that_instant(
    planned: Path, tmp_path: Path
) -> None:
    """A holding-arm motion moved in time (nothing else changed) so that it passes where
    the assembling arm is at that instant: the validator finds the arms hitting each other.
    The same configurations at their planned times are valid."""
    from assemblyopt.collision import CollisionChecker
    from assemblyopt.plan import robots_from_plan

    out, plan = _copy(planned, tmp_path)
    robots = robots_from_plan(plan)
    trs = plan["trajectories"]
    checker = CollisionChecker({})

    def rows(role: str) -> list[tuple[int, int, np.ndarray]]:
        return [
            (k, r, np.asarray(q, float))
            for k, tr in enumerate(trs)
            if tr["arm"] == role and _moving(tr)
            for r, q in enumerate(tr["q"])
        ]

    a_rows, h_rows = rows("assemble"), rows("hold")
    tcp_a = np.array([robots["assemble"].fk(q)[:3, 3] for _, _, q in a_rows])
    tcp_h = np.array([robots["hold"].fk(q)[:3, 3] for _, _, q in h_rows])
    d = np.linalg.norm(tcp_a[:, None] - tcp_h[None], axis=2)
    hold_starts = [tr["t"][0] for tr in trs if tr["arm"] == "hold"]
    found = None
    for flat in np.argsort(d, axis=None)[:1000]:
        i, j = np.unravel_index(flat, d.shape)
        (ka, ra, qa), (kh, rh, qh) = a_rows[i], h_rows[j]
        tau = trs[ka]["t"][ra]
        shift = tau - trs[kh]["t"][rh]
        start = trs[kh]["t"][0] + shift
        # nothing else of the holding arm starts between the moved motion's start and tau
        if any(start < s <= tau + 1e-9 for s in hold_starts if s != trs[kh]["t"][0]):
            continue
        ap_a, ap_h = trs[ka]["aperture_m"][ra], trs[kh]["aperture_m"][rh]
        if not checker.robot_vs_robot(robots["assemble"], qa, ap_a, robots["hold"], qh, ap_h):
            continue
        # ... and the holding arm standing where the moved motion ends is clear of the
        # assembling arm throughout (a replay that checked the assembling arm against
        # the holding arm where its last motion ended would pass the plan)
        window = [
            (np.asarray(q, float), float(a))
            for tr in trs
            if tr["arm"] == "assemble"
            for t, q, a in zip(tr["t"], tr["q"], tr["aperture_m"], strict=True)
            if start <= t <= start + trs[kh]["t"][-1] - trs[kh]["t"][0]
        ]
        ends = [(np.asarray(trs[kh]["q"][-1], float), trs[kh]["aperture_m"][-1])]
        pairs = [(w, e) for w in window for e in ends]
        if window and not any(
            checker.robot_vs_robot(robots["assemble"], q, a, robots["hold"], q_h, a_h)
            for (q, a), (q_h, a_h) in pairs
        ):
            found = (kh, shift)
            break
    assert found is not None, "no pair of arm configurations of this plan meets"
    kh, shift = found
    trs[kh]["t"] = [t + shift for t in trs[kh]["t"]]
    plan["trajectories"] = sorted(trs, key=lambda tr: tr["t"][0])
    _write(out, plan)
    report = validate_plan(out)
    assert any(v.check == "collision" and "other arm" in v.message for v in report.violations), [
        str(v) for v in report.violations[:8]
    ]


def test_a_concurrent_plan_the_validator_rejects_is_timed_one_arm_at_a_time(
    planned: Path, tmp_path: Path, monkeypatch
) -> None:
    """The validator is the judge: when it rejects the plan with both arms moving at once
    (here a validator that rejects any overlap), the same motions are timed one arm at a
    time, that plan is validated, and stats.json keeps what the first check found."""
    import assemblyopt.pipeline.run as run_module
    from assemblyopt.validate import ValidationReport, Violation

    real = run_module.validate_plan

    def strict(out: Path, **kw) -> ValidationReport:
        plan = json.loads((Path(out) / "plan.json").read_text())
        if plan["motion"]["stats"]["schedule"].get("overlapping_pairs"):
            return ValidationReport(violations=[Violation("collision", "planted")])
        return real(out, **kw)

    out, _ = _copy(planned, tmp_path)
    monkeypatch.setattr(run_module, "validate_plan", strict)
    stats = run_plan("bundled:peg_beam", out, jobs=2)
    assert stats["success"]
    assert stats["stages"]["validate"]["concurrent_violations"] == ["[collision] planted"]
    plan = json.loads((out / "plan.json").read_text())
    sched = plan["motion"]["stats"]["schedule"]
    assert not sched["concurrent"] and sched["robot_time_s"] == sched["robot_time_sequential_s"]
    first = json.loads((planned / "plan.json").read_text())["motion"]["stats"]["schedule"]
    assert sched["robot_time_s"] == first["robot_time_sequential_s"]


def test_concurrent_plan_keeps_insertions_alone_and_events_apart(planned: Path) -> None:
    """Nothing of the other arm runs during an insertion; the grips and releases of parts
    in the assembly (and the insertions) never overlap one another; each step's hold is
    taken before its insertion starts."""
    plan = json.loads((planned / "plan.json").read_text())
    trs = plan["trajectories"]
    inserts = [tr for tr in trs if tr["kind"] == "insert"]
    for ins in inserts:
        for tr in trs:
            if tr["arm"] != ins["arm"]:
                assert tr["t"][-1] <= ins["t"][0] + 1e-9 or tr["t"][0] >= ins["t"][-1] - 1e-9
    picked: set[str] = set()
    events = []
    for tr in trs:
        if tr["kind"] == "gripper" and tr["part"] is not None:
            if tr["part"] not in picked and tr["arm"] == "assemble":
                picked.add(tr["part"])  # the pickup from the fixture
                continue
            events.append(tr)
        elif tr["kind"] == "insert":
            events.append(tr)
    events.sort(key=lambda tr: tr["t"][0])
    assert all(b["t"][0] >= a["t"][-1] - 1e-9 for a, b in itertools.pairwise(events))
    for s in plan["sequence"]["steps"]:
        if s["held"] is None or s.get("pre_placed"):
            continue
        ins = next(tr for tr in inserts if tr["part"] == s["part"])
        grips = [
            tr
            for tr in trs
            if tr["arm"] == "hold" and tr["kind"] == "gripper" and tr["part"] == s["held"]
        ]
        closes = [g for g in grips if g["aperture_m"][-1] < g["aperture_m"][0]]
        assert any(g["t"][-1] <= ins["t"][0] + 1e-9 for g in closes)


def test_a_hold_in_the_way_of_the_next_pick_goes_home_first() -> None:
    """The hold-switch variants in order: when every earlier order fails because a hold
    stands in the way of the next pick, the holding arm lets go and goes home first, the
    assembling arm leaves and picks, then the new hold is taken; when the next pick is
    free, the first variant (the switch while gripping) is kept, as before."""
    from types import SimpleNamespace

    from assemblyopt.solvers.arm_motions import MotionConfig, MotionError, MotionState
    from assemblyopt.solvers.plan import MotionPlanner

    def planner(hold_blocks_pick: bool) -> tuple[MotionPlanner, list[str]]:
        calls: list[str] = []
        p = MotionPlanner.__new__(MotionPlanner)
        p.config, p.switch_support, p.switch_orders, p.stats = MotionConfig(), {}, {}, {}
        p.arms = SimpleNamespace(home=lambda state, role, step: calls.append(f"home {role}"))

        def release(state, step, go_home):
            calls.append("release hold" + (", home" if go_home else ""))
            state.hold = None

        def switch(state, s, step):
            if state.hold is not None:
                release(state, step, False)
            calls.append(f"take {s.held}")
            state.hold = (s.held, np.eye(4), 0.04, 1)

        def pick(state, s):
            if hold_blocks_pick and state.hold is not None:
                raise MotionError(f"cannot pick {s.part!r} (other arm)", "", [])
            calls.append(f"pick {s.part}")

        p._release_hold, p._switch_hold, p._pick = release, switch, pick
        p._leave = lambda state, s: calls.append(f"leave {s.part}")
        p._transfer = lambda state, s: calls.append(f"transfer {s.part}")
        return p, calls

    state = MotionState(q={}, aperture={}, assembled=["a"], on_fixture=["c"])
    arms = {"arm": "assemble", "hold_arm": "hold"}
    s = SimpleNamespace(index=1, part="b", held="a", hold_T_part_tcp=np.eye(4), **arms)
    nxt = SimpleNamespace(index=2, part="c", held="b", hold_T_part_tcp=np.eye(4), **arms)
    p, calls = planner(hold_blocks_pick=True)
    state.hold = ("a", np.eye(4), 0.04, 1)
    p._between(state, s, nxt)
    assert calls[-4:] == ["release hold, home", "leave b", "pick c", "take b"]
    assert p.stats["hold_switches"] == {"holding arm home first": 1}
    assert state.hold is not None and state.hold[0] == "b"
    p, calls = planner(hold_blocks_pick=False)
    state.hold = ("a", np.eye(4), 0.04, 1)
    p._between(state, s, nxt)
    assert calls == ["release hold", "take b", "leave b", "pick c"]
    assert p.stats["hold_switches"] == {"while gripping": 1}
    # the roles swap at the next step: the arm that inserted b holds it next, the arm that
    # held a inserts c. It cannot take b while it still grips b, nor can the other pick c
    # while it holds a: no switch while gripping, none after the next pick
    swapped = SimpleNamespace(
        index=2, part="c", held="b", hold_T_part_tcp=np.eye(4), arm="hold", hold_arm="assemble"
    )
    p, calls = planner(hold_blocks_pick=False)
    state.hold, state.holder = ("a", np.eye(4), 0.04, 1), "hold"
    p._between(state, s, swapped)
    assert calls == ["leave b", "release hold", "take b", "pick c"]
    assert p.stats["hold_switches"] == {"after retract": 1}
    # the assembly after b does not stand unheld: only the switch while the assembling arm
    # still grips b is tried (the holding arm's going home first would drop it), even where
    # the next pick is blocked; where b's grip does not hold it up either, no order works,
    # and the next hold is named for the sequence to change
    from assemblyopt.solvers.plan import SwitchSupport

    def falls_unheld(gripped_stands: bool, hold_blocks_pick: bool = False):
        p, calls = planner(hold_blocks_pick)
        p.switch_support = {1: SwitchSupport(None, False, gripped_stands)}
        state.hold, state.holder = ("a", np.eye(4), 0.04, 1), "hold"
        return p, calls

    def naming_its_hold(step: SimpleNamespace) -> SimpleNamespace:
        return SimpleNamespace(**vars(step), hold_culprits=[("hold", "b", 7)])

    p, calls = falls_unheld(gripped_stands=True, hold_blocks_pick=True)
    with pytest.raises(MotionError, match="no order of the hold switch works"):
        p._between(state, s, naming_its_hold(nxt))
    assert calls == ["release hold", "take b", "leave b"]  # (then the pick failed)
    p, calls = falls_unheld(gripped_stands=True)
    p._between(state, s, nxt)
    assert calls == ["release hold", "take b", "leave b", "pick c"]
    assert p.switch_orders == {2: "while gripping"}
    p, calls = falls_unheld(gripped_stands=False)
    with pytest.raises(MotionError, match="does not stand while the hold switches") as err:
        p._between(state, s, naming_its_hold(nxt))
    assert err.value.culprits == [("hold", "b", 7)] and calls == []
    # a swap of roles rules out the switch while gripping: nothing keeps it up
    p, calls = falls_unheld(gripped_stands=True)
    with pytest.raises(MotionError, match="ruled out by the arms' roles"):
        p._between(state, s, naming_its_hold(swapped))


FAR_ARM_CELL = """\
name: far_assembling_arm
arms:
  assemble:
    robot: panda
    base: {xyz: [1.7, 0.2, 0.0], rpy: [0, 0, -1.5707963267948966]}
  hold:
    robot: panda
    base: {xyz: [-0.45, 0.2, 0.0], rpy: [0, 0, -1.5707963267948966]}
fixture_region: {x_range_m: [-0.3, 0.0], y_range_m: [0.1, 0.45]}
"""


def test_only_swapping_the_roles_makes_this_cell_plan(tmp_path: Path) -> None:
    """The cell's assembling arm stands out of reach of the assembly and the fixture: with
    fixed roles no sequence exists; the plan then sets the roles free by itself (as
    --swap-roles does), the holding arm inserts every part, the plan validates, and the
    simulation's step windows follow that arm. With the roles kept fixed (--fixed-roles)
    there is no plan."""
    from assemblyopt.errors import AssemblyOptError
    from assemblyopt.pipeline.stages import PlanConfig
    from assemblyopt.plan import PlanFolder
    from assemblyopt.sim.reference import plan_reference

    cell = tmp_path / "cell.yaml"
    cell.write_text(FAR_ARM_CELL)
    base = PlanConfig.seeded(0)
    out = tmp_path / "swap"
    config = dataclasses.replace(base, orientations=1)
    stats = run_plan("bundled:peg_beam", out, workcell_name=str(cell), config=config)
    assert stats["success"] and len(stats["roles_freed"]) == 1
    assert "no valid assembling grasp" in stats["roles_freed"][0]["reason"]
    plan = json.loads((out / "plan.json").read_text())
    schema = json.loads(files("assemblyopt").joinpath("schemas/plan.schema.json").read_text())
    jsonschema.validate(plan, schema)
    steps = [s for s in plan["sequence"]["steps"] if not s.get("pre_placed")]
    assert steps and all(s["assembling_arm"] == "hold" for s in steps)
    moving = {tr["arm"] for tr in plan["trajectories"] if tr["kind"] in ("transfer", "insert")}
    assert moving == {"hold"}
    assert validate_plan(out).ok
    ref = plan_reference(PlanFolder.of(out).plan, 0.01)
    assert {w.arm for w in ref.steps} == {"hold"} and all(w.releases for w in ref.steps)
    fixed = tmp_path / "fixed"
    with pytest.raises(AssemblyOptError, match="no feasible assembly sequence"):
        run_plan(
            "bundled:peg_beam",
            fixed,
            workcell_name=str(cell),
            config=dataclasses.replace(base, orientations=1, free_roles_when_stuck=False),
        )
