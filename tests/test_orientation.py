"""Resting orientations of an assembly and parts set in place by hand (pre-placed bases):
the geometry against independent computations, the sequence program against brute force,
and both through the pipeline on the bundled assemblies that need them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from assemblyopt.assembly import Assembly, Orientation, load_assembly
from assemblyopt.contacts import compute_contacts
from assemblyopt.errors import ConfigError, PartNotFound
from assemblyopt.formulations.sequence import (
    PRE_PLACED,
    GraspOption,
    PrePlacedFirst,
    SequenceData,
    sequence_problem,
)
from assemblyopt.formulations.steps import SequencePlan, Step
from assemblyopt.geometry import rotation_aligning
from assemblyopt.pipeline.records import assembly_of, assembly_record
from assemblyopt.pipeline.stages import SequenceConfig, pre_placed_parts
from assemblyopt.solvers.sequence import BruteForceSequencer, CpSatSequencer, SequenceDP


def test_rotation_aligning_takes_a_onto_b_including_opposite_directions() -> None:
    rng = np.random.default_rng(3)
    cases = [rng.normal(size=(2, 3)) for _ in range(50)]
    cases += [np.array([[0, 0, 1.0], [0, 0, -1.0]]), np.array([[1.0, 0, 0], [-1.0, 0, 0]])]
    cases += [np.array([[0.3, -0.2, 0.9], [-0.3, 0.2, -0.9]])]
    for a, b in cases:
        R = rotation_aligning(a, b)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        assert np.allclose(R @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-12)


def _l_shape() -> Assembly:
    """Two boxes: a 10 × 6 × 2 cm slab and a 5 × 6 × 2 cm block on its left half."""
    a = trimesh.creation.box((0.10, 0.06, 0.02))
    a.apply_translation([0, 0, 0.01])
    b = trimesh.creation.box((0.05, 0.06, 0.02))
    b.apply_translation([-0.025, 0, 0.03])
    return Assembly.from_meshes("l_shape", {"a": a, "b": b}, source="test")


def _margin_to_polygon(c: np.ndarray, pts: np.ndarray) -> float:
    """Distance of ``c`` to the boundary of the convex hull of ``pts`` (negative if
    outside): Andrew's monotone chain, then every edge segment measured."""
    pts = sorted({(round(float(x), 9), round(float(y), 9)) for x, y in pts})

    def cross(o: tuple, a: tuple, b: tuple) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple] = []
    upper: list[tuple] = []
    for chain, seq in ((lower, pts), (upper, pts[::-1])):
        for p in seq:
            while len(chain) >= 2 and cross(chain[-2], chain[-1], p) <= 0:
                chain.pop()
            chain.append(p)
    ring = np.array(lower[:-1] + upper[:-1])  # counter-clockwise
    dists, inside = [], True
    for p, q in zip(ring, np.roll(ring, -1, axis=0), strict=True):
        e = q - p
        if np.linalg.norm(e) < 1e-9:
            continue
        t = np.clip(np.dot(c - p, e) / np.dot(e, e), 0.0, 1.0)
        dists.append(float(np.linalg.norm(c - (p + t * e))))
        inside &= bool(e[0] * (c[1] - p[1]) - e[1] * (c[0] - p[0]) > 0)
    return min(dists) if inside else -min(dists)


def test_resting_orientations_are_stable_faces_with_the_tipping_margin_by_hand() -> None:
    asm = _l_shape()
    found = asm.resting_orientations(max_count=10, min_stability=0.0)
    assert found[0].is_given and found[0].label == "as given"
    com = asm.com_m
    assert np.allclose(com, [-0.025 / 3, 0, (0.01 * 2 + 0.03) / 3])  # by hand
    normals = []
    for o in found:
        turned = asm if o.is_given else asm.reoriented(o)
        lo = turned.bounds_m[0]
        assert lo[2] == pytest.approx(asm.bounds_m[0][2], abs=1e-9)  # stays on the table
        verts = np.vstack([p.mesh.vertices for p in turned.parts.values()])
        low = verts[verts[:, 2] < lo[2] + 1e-7]  # the face on the table
        c = turned.com_m
        margin = _margin_to_polygon(c[:2], low[:, :2])
        assert margin > 0, o.label
        assert o.stability == pytest.approx(margin / (c[2] - lo[2]), rel=1e-6), o.label
        assert np.allclose(c, o.T_planned_source[:3, :3] @ com + o.T_planned_source[:3, 3])
        normals.append(np.linalg.inv(o.T_planned_source[:3, :3]) @ [0, 0, -1.0])
    # bottom, top of the block, the slanted hull face, both ends and both sides
    assert len(found) == 7
    assert (
        min(
            np.degrees(np.arccos(np.clip(a @ b, -1, 1)))
            for i, a in enumerate(normals)
            for b in normals[i + 1 :]
        )
        > 1.0
    )
    assert [o.stability for o in found[1:]] == sorted(
        (o.stability for o in found[1:]), reverse=True
    )
    assert len(asm.resting_orientations(max_count=3)) == 3


def test_reoriented_mass_and_contacts_match_a_recomputation() -> None:
    asm = load_assembly("bundled:peg_beam")
    o = asm.resting_orientations()[1]
    turned = asm.reoriented(o)
    for pid, part in turned.parts.items():
        props = part.mesh.mass_properties
        assert np.allclose(part.mass.com_m, props["center_mass"], atol=1e-9)
        assert np.allclose(
            part.mass.inertia_kg_m2, props["inertia"] * part.mass.density_kg_m3, atol=1e-12
        )
        assert np.allclose(
            part.mesh.vertices,
            trimesh.transform_points(asm.part(pid).mesh.vertices, o.T_planned_source),
            atol=1e-12,
        )
    again = compute_contacts(turned.parts, turned.contact_eps_m)
    assert again.pairs() == turned.contacts.pairs()
    for key in again.pairs():
        moved = turned.contacts.contacts[key]
        fresh = again.contacts[key]
        # same contact patch: every recomputed point lies near a transformed one
        d = np.linalg.norm(fresh.points_m[:, None] - moved.points_m[None], axis=2).min(axis=1)
        assert np.median(d) < 2e-3
    with pytest.raises(ConfigError, match="already reoriented"):
        turned.reoriented(o)


def test_a_stage_record_reloads_the_turned_assembly() -> None:
    asm = load_assembly("bundled:small_table")
    o = asm.resting_orientations()[1]
    assert o.label == "turned 180° about y"
    turned = asm.reoriented(o)
    assert turned.resting_on_ground() == ["top"]
    record = json.loads(json.dumps(assembly_record(turned)))
    back = assembly_of(record)
    assert back.orientation.index == 1
    for pid in asm.part_ids:
        assert np.allclose(back.part(pid).mesh.vertices, turned.part(pid).mesh.vertices)
    assert Orientation.from_json(None).is_given


def _lowest_brute_force(mesh: trimesh.Trimesh, poses: list, T: np.ndarray) -> float:
    """Lowest z of every vertex of ``mesh`` at every pose 1 mm / 0.01 rad apart."""
    from assemblyopt.collision import densify_path

    dense = densify_path(poses, max_step_m=1e-3, max_step_rad=0.01)
    return min(float(trimesh.transform_points(mesh.vertices, T @ P)[:, 2].min()) for P in dense)


def test_paths_through_the_table_match_every_vertex_at_every_pose() -> None:
    from assemblyopt.precedence import DisassemblyPath, PrecedenceGraph
    from assemblyopt.solvers.precedence import paths_through_table

    asm = _l_shape()  # b sits on a; a lies on the table
    up, side = np.eye(4), np.eye(4)
    up[2, 3] = 0.05  # b leaves upwards
    side[0, 3] = -0.15  # a slides out to -x along the table
    turn = np.eye(4)
    turn[:3, :3] = trimesh.transformations.rotation_matrix(0.8, [0, 0, 1])[:3, :3]
    tilt = np.eye(4)
    tilt[:3, :3] = trimesh.transformations.rotation_matrix(0.6, [1, 0, 0])[:3, :3]
    tilt[:3, 3] = [0.0, -0.05, 0.0]  # (b comes down through a's end and back up)
    seen: set[tuple[str, ...]] = set()
    for a_path, b_path in ((side, up), (side, tilt @ up), (turn, up)):
        graph = PrecedenceGraph(
            tiers=(("b",), ("a",)),
            edges=(("a", "b"),),
            paths={
                "b": DisassemblyPath("b", (np.eye(4), b_path), "straight", ((0, 0, 1),), ("a",)),
                "a": DisassemblyPath("a", (np.eye(4), a_path), "straight", ((-1, 0, 0),), ()),
            },
        )
        for o in asm.resting_orientations(max_count=10, min_stability=0.0):
            T = o.T_planned_source
            turned = asm if o.is_given else asm.reoriented(o)
            expected = []
            for pid in ("a", "b"):
                if turned.resting_on_ground() == [pid]:  # the base: removed last, alone
                    continue
                mesh = asm.part(pid).mesh
                rest = float(trimesh.transform_points(mesh.vertices, T)[:, 2].min())
                low = _lowest_brute_force(mesh, list(graph.paths[pid].poses), T)
                assert abs(low - (min(rest, 0.0) - 2e-4)) >= 2e-4  # none within the tolerance
                if low < min(rest, 0.0) - 2e-4:
                    expected.append(pid)
            assert paths_through_table(asm, graph, T) == sorted(expected), o.label
            seen.add(tuple(expected))
    assert seen == {(), ("a",), ("b",), ("a", "b")}, seen
    # as given: a slides along the table and b leaves upwards; upside down, b goes down
    graph_up = PrecedenceGraph(
        tiers=(("b",), ("a",)),
        edges=(),
        paths={
            "b": DisassemblyPath("b", (np.eye(4), up), "straight", ((0, 0, 1),), ("a",)),
            "a": DisassemblyPath("a", (np.eye(4), side), "straight", ((-1, 0, 0),), ()),
        },
    )
    flip = np.eye(4)
    flip[:3, :3] = np.diag([1.0, -1.0, -1.0])
    flip[2, 3] = 0.04  # upside down, lowest point on the table
    assert paths_through_table(asm, graph_up, np.eye(4)) == []
    assert paths_through_table(asm, graph_up, flip) == []  # b is the base there


# --- pre-placed parts in the sequence program -------------------------------------------


def _plate_data() -> SequenceData:
    """A plate no arm can place, three parts on it; b needs a, the hold of a blocks c."""
    g = GraspOption
    return SequenceData(
        parts=("plate", "a", "b", "c"),
        before={
            "plate": frozenset(),
            "a": frozenset({"plate"}),
            "b": frozenset({"plate", "a"}),
            "c": frozenset({"plate"}),
        },
        assembling={
            "plate": (),
            "a": (g(1, torque=0.3), g(2, torque=0.1, collides_with=frozenset({"c"}))),
            "b": (g(1, torque=0.2),),
            "c": (g(1, torque=0.05),),
        },
        holding={"plate": (g(7, contacts=3),), "a": (g(5, contacts=4, blocks=frozenset({"c"})),)},
        pairs={
            ("b", "a"): frozenset({(1, 5)}),
            ("c", "a"): frozenset({(1, 5)}),
            ("a", "plate"): frozenset({(1, 7), (2, 7)}),
            ("b", "plate"): frozenset({(1, 7)}),
        },
    )


class _Asm:
    """What pre_placed_parts reads of an assembly."""

    def __init__(self, on_table: list[str]) -> None:
        self.on_table = on_table
        self.orientation = Orientation()

    def resting_on_ground(self) -> list[str]:
        return self.on_table

    def part(self, pid: str) -> object:
        if pid not in ("plate", "a", "b", "c"):
            raise PartNotFound(pid, ("plate", "a", "b", "c"))
        return type("P", (), {"id": pid})()


def test_the_part_no_grasp_can_place_is_pre_placed_and_solvers_agree() -> None:
    data = _plate_data()
    placed, why = pre_placed_parts(_Asm(["plate", "c"]), data, SequenceConfig())  # type: ignore[arg-type]
    assert placed == ["plate"] and "no assembling grasp" in why
    assert pre_placed_parts(_Asm(["plate"]), data, SequenceConfig(auto_base=False)) == ([], None)  # type: ignore[arg-type]
    # without pre-placing, nothing is feasible (the plate has no grasp)
    assert not SequenceDP().solve(sequence_problem(data)).success
    with_base = data.with_pre_placed(placed)
    problem = sequence_problem(with_base, pre_placed=placed)
    results = [S().solve(problem) for S in (SequenceDP, BruteForceSequencer, CpSatSequencer)]
    assert all(r.success for r in results)
    assert len({tuple(round(float(c), 9) for c in r.cost) for r in results}) == 1
    for r in results:
        first = r.solution.steps[0]
        assert (first.part, first.grasp, first.held) == ("plate", PRE_PLACED, None)
        assert all(v == 0.0 for v in problem.evaluate(r.solution).violations.values())


def test_pre_placed_first_reports_a_residual_where_the_base_comes_later() -> None:
    c = PrePlacedFirst(["plate"])
    late = SequencePlan(
        (
            Step("a", 1),
            Step("plate", PRE_PLACED),
            Step("b", 1),
            Step("c", 1),
        )
    )
    assert c.evaluate(late).tolist() == [1.0, 1.0, 0.0, 0.0]
    early = SequencePlan((Step("plate", PRE_PLACED), Step("a", 1), Step("b", 1), Step("c", 1)))
    assert not c.evaluate(early).any()


def test_a_fixed_base_must_exist_rest_on_the_table_and_go_first() -> None:
    data = _plate_data()
    with pytest.raises(PartNotFound, match="plate"):
        pre_placed_parts(_Asm(["plate"]), data, SequenceConfig(fixed_base="plat"))  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="does not rest on the table"):
        pre_placed_parts(_Asm(["plate"]), data, SequenceConfig(fixed_base="c"))  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="cannot go first"):
        pre_placed_parts(_Asm(["plate", "b"]), data, SequenceConfig(fixed_base="b"))  # type: ignore[arg-type]
    got = pre_placed_parts(_Asm(["plate"]), data, SequenceConfig(fixed_base="plate"))  # type: ignore[arg-type]
    assert got == (["plate"], "given (--fixed-base)")


# --- through the pipeline ---------------------------------------------------------------


@pytest.fixture(scope="module")
def small_table_plan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """bundled:small_table planned end to end: upside down, the top set by hand."""
    from assemblyopt.pipeline import run_plan

    out = tmp_path_factory.mktemp("small_table")
    stats = run_plan("bundled:small_table", out, jobs=2)
    assert stats["success"], stats["stages"]["validate"]["violations"]
    return out


def test_the_table_is_built_upside_down_with_its_top_set_by_hand(small_table_plan: Path) -> None:
    from importlib.resources import files

    import jsonschema

    stats = json.loads((small_table_plan / "stats.json").read_text())
    assert stats["orientation"]["label"] == "turned 180° about y"
    (given,) = stats["orientations_tried"]
    assert given["orientation"]["index"] == 0 and given["stage"] == "sequence"
    assert "no valid assembling grasp" in given["reason"]
    # the others were ranked by the given paths the table blocks: upside down, none
    ranked = stats["orientations_ranked"]
    assert ranked[0] == {"label": "turned 180° about y", "paths_through_table": 0}
    assert [r["paths_through_table"] for r in ranked] == sorted(
        r["paths_through_table"] for r in ranked
    )
    plan = json.loads((small_table_plan / "plan.json").read_text())
    schema = json.loads(files("assemblyopt.schemas").joinpath("plan.schema.json").read_text())
    jsonschema.validate(plan, schema)
    assert plan["assembly"]["orientation"]["index"] == 1
    assert plan["sequence"]["pre_placed"] == ["top"]
    steps = plan["sequence"]["steps"]
    assert steps[0]["part"] == "top" and steps[0]["pre_placed"]
    assert steps[0]["assembling_grasp"] is None
    assert "top" not in plan["fixture"]["parts"]
    assert not any(t["part"] == "top" for t in plan["trajectories"] if t["kind"] != "gripper")
    seq = json.loads((small_table_plan / "sequence.json").read_text())
    assert seq["pre_placed"]["parts"] == ["top"]
    # plan.json is in the mesh files' frame: the top's mesh at its goal pose lies upside
    # down on the table (its given top face now at the bottom)
    asm = load_assembly("bundled:small_table")
    top = trimesh.transform_points(
        asm.part("top").mesh.vertices,
        np.array(_pose(plan["assembly"]["parts"]["top"]["T_world_goal"])),
    )
    table = next(ob for ob in plan["workcell"]["obstacles"] if ob["kind"] == "box")
    table_top = _pose(table["pose"])[2, 3] + table["size_m"][2] / 2
    assert top[:, 2].min() == pytest.approx(table_top, abs=1e-6)
    legs = trimesh.transform_points(
        asm.part("leg_1").mesh.vertices,
        np.array(_pose(plan["assembly"]["parts"]["leg_1"]["T_world_goal"])),
    )
    assert legs[:, 2].min() == pytest.approx(table_top + 0.004, abs=1e-6)  # 6 mm in the top
    assert legs[:, 2].max() > table_top + 0.06  # and point up


def _pose(data: dict) -> np.ndarray:
    from assemblyopt.geometry import pose_from_json

    return pose_from_json(data)


def test_the_validator_checks_what_is_pre_placed(small_table_plan: Path, tmp_path: Path) -> None:
    import shutil

    from assemblyopt.geometry import pose_from_json, pose_to_json
    from assemblyopt.validate import validate_plan

    def broken(name: str, change) -> list[str]:
        out = tmp_path / name
        shutil.copytree(small_table_plan, out)
        plan = json.loads((out / "plan.json").read_text())
        change(plan)
        (out / "plan.json").write_text(json.dumps(plan))
        return [str(v) for v in validate_plan(out).violations]

    def lift(plan: dict) -> None:
        parts = plan["assembly"]["parts"]
        for p in parts:  # the whole assembly 5 mm up: the top floats
            T = pose_from_json(parts[p]["T_world_goal"])
            T[2, 3] += 0.005
            parts[p]["T_world_goal"] = pose_to_json(T)

    assert any("mm from the table top" in v for v in broken("lifted", lift))

    def unlist(plan: dict) -> None:
        plan["sequence"]["pre_placed"] = []

    found = broken("unlisted", unlist)
    assert any("not the first steps flagged" in v for v in found)
    assert any("top has no place on the fixture and is not pre-placed" in v for v in found)


def test_a_screwed_part_has_its_mate_held_unless_the_mate_is_pre_placed() -> None:
    from assemblyopt.formulations.sequence import HoldAgainstTorque
    from assemblyopt.geometry import rot_x

    g = GraspOption
    data = SequenceData(
        parts=("block", "bolt", "washer"),
        before={
            "block": frozenset(),
            "washer": frozenset({"block"}),
            "bolt": frozenset({"block", "washer"}),
        },
        assembling={
            "block": (g(1),),
            "washer": (g(1),),
            "bolt": (g(1, torque=0.1), g(2, torque=0.2)),
        },
        holding={
            "block": (g(4, contacts=2),),
            "washer": (g(6, contacts=9, R_world_tcp=rot_x(np.pi / 2)),),
        },
        pairs={("bolt", "block"): frozenset({(2, 4)}), ("bolt", "washer"): frozenset({(1, 6)})},
    )
    problem = sequence_problem(data, screwed={"bolt": "block"})
    results = [S().solve(problem) for S in (SequenceDP, BruteForceSequencer, CpSatSequencer)]
    assert all(r.success for r in results)
    assert len({tuple(round(float(c), 9) for c in r.cost) for r in results}) == 1
    for r in results:
        step = next(s for s in r.solution.steps if s.part == "bolt")
        assert (step.held, step.grasp) == ("block", 2)  # not the washer, better otherwise
    free = SequenceDP().solve(sequence_problem(data))
    assert next(s for s in free.solution.steps if s.part == "bolt").held == "washer"
    c = HoldAgainstTorque({"bolt": "block"})
    assert c.step_residual(frozenset({"block"}), None, Step("bolt", 1, "washer", 6)) == 1.0
    # a pre-placed mate is fixed on the table: no hold asked
    assert HoldAgainstTorque({"bolt": "block"}, ["block"]).mates == {}


# --- screwing in --------------------------------------------------------------------------


def test_a_bolt_is_screwed_in_with_wrist_regrasps(tmp_path: Path) -> None:
    """Every stage but the validator (its full run on this plan, ~4 min, lives in
    experiments/bench_plan.py): the joints the plan gives turn the bolt along its stated
    screw, it is let go only on that screw, and regripped at the grasps the step lists."""
    from assemblyopt.geometry import pose_from_json, screw_poses
    from assemblyopt.pipeline.stages import (
        fixture_stage,
        grasps_stage,
        motion_stage,
        precedence_stage,
        sequence_stage,
    )
    from assemblyopt.plan import robots_from_plan
    from assemblyopt.workcell import load_workcell

    asm = load_assembly("bundled:bolt_block")
    wc = load_workcell("dual_panda")
    graph, _ = precedence_stage(asm, tmp_path, jobs=2)
    _, grasps = grasps_stage(asm, wc, graph, tmp_path, jobs=2)
    turning = grasps["parts"]["bolt"]["assembling"]
    assert turning and all(f["regrasp_after"] for f in turning)
    robot = wc.robot("assemble")
    for f in turning[:5]:  # joint limits hold; a regrasp keeps the TCP, turns the wrist
        Q = np.array(f["q_path"])
        assert np.all(Q - robot.lower_limits >= -1e-9)
        assert np.all(robot.upper_limits - Q >= -1e-9)
        for i in f["regrasp_after"]:
            a, b = robot.fk(Q[i]), robot.fk(Q[i + 1])
            assert np.allclose(a[:3, 3], b[:3, 3], atol=1e-6)
            assert np.allclose(a[:3, 2], b[:3, 2], atol=1e-6)
            assert abs(Q[i + 1][-1] - Q[i][-1]) > np.pi / 8
    _, _, seq = sequence_stage(tmp_path, assembly=asm)
    assert seq["screwed"]["bolt"]["into"] == "block"
    fixture_stage(tmp_path, "dual_panda", assembly=asm, workcell=wc)
    motion_stage(tmp_path, assembly=asm, workcell=wc)
    plan = json.loads((tmp_path / "plan.json").read_text())
    step = next(s for s in plan["sequence"]["steps"] if s["part"] == "bolt")
    screw = step["screw"]
    assert screw["handedness"] == "right" and screw["pitch_m"] == pytest.approx(0.006, rel=0.02)
    used = next(f for f in turning if f["grasp"] == step["assembling_grasp"]["id"])
    assert len(screw["regrasps"]) == len(used["regrasp_after"])
    robots = robots_from_plan(plan)
    goal = pose_from_json(plan["assembly"]["parts"]["bolt"]["T_world_goal"])
    grasp = pose_from_json(step["assembling_grasp"]["T_part_tcp"])
    listed = [pose_from_json(T) for T in screw["regrasps"]]
    a, u = np.array(screw["axis_point_world_m"]), np.array(screw["axis_direction_world"])
    lets_go, regrips = 0, 0
    P = goal
    for tr in plan["trajectories"]:
        if tr["arm"] != "assemble" or tr["part"] != "bolt" or tr["kind"] != "gripper":
            continue
        T_tcp = robots["assemble"].fk(np.array(tr["q"][-1]))
        opening = tr["aperture_m"][-1] > tr["aperture_m"][0]
        if opening:
            P = T_tcp @ np.linalg.inv(grasp)  # where the bolt is let go, by the grasp held
        if opening and np.linalg.norm(P[:3, 3] - goal[:3, 3]) > 1e-3:
            # independently: the screw through a and u with the pitch puts it there
            D = P @ np.linalg.inv(goal)
            theta = 2 * np.pi * float((D[:3, 3] - a + D[:3, :3] @ a) @ u) / screw["pitch_m"]
            world = screw_poses(a, u, screw["pitch_m"], [theta])[0] @ goal
            assert np.linalg.norm(world[:3, 3] - P[:3, 3]) < 1e-3
            assert np.allclose(world[:3, :3], P[:3, :3], atol=1e-2)
            lets_go += 1
        elif not opening and lets_go > regrips:
            grasp = listed[regrips]  # regripped where it was let go, at the next listed grasp
            assert np.allclose(T_tcp[:3, 3], (P @ grasp)[:3, 3], atol=1e-3)
            assert np.allclose(T_tcp[:3, :3], (P @ grasp)[:3, :3], atol=1e-2)
            regrips += 1
    assert lets_go == regrips == len(listed) >= 1
