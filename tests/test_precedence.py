"""Precedence planning on synthetic cases with known answers, re-checked independently."""

import dataclasses
import json
from importlib.resources import files

import jsonschema
import numpy as np
import pytest
import trimesh

from assemblyopt.assembly import Assembly, load_assembly
from assemblyopt.bundled import box_mm, cyl_x_mm, cyl_z_mm, mm_to_trimesh
from assemblyopt.cli import main
from assemblyopt.collision import densify_path
from assemblyopt.errors import DisassemblyError
from assemblyopt.formulations.precedence import (
    InvalidCandidate,
    PrecedenceConstraint,
    orders_respecting,
)
from assemblyopt.formulations.steps import SequencePlan
from assemblyopt.precedence import PrecedenceGraph
from assemblyopt.solvers.disassembly import DisassemblyConfig, DisassemblyPlanner
from assemblyopt.solvers.precedence import plan_precedence
from tests.conftest import shared_assembly_dir


def _assembly(name, solids):
    return Assembly.from_meshes(
        name, {k: mm_to_trimesh(v) for k, v in solids.items()}, source="test"
    )


def _stack():
    """Three blocks, each with a boss on top that sits in a recess of the next one."""
    solids = {}
    for i, name in enumerate(("bottom", "middle", "top")):
        z0 = i * 20.0
        block = box_mm((-15, -15, z0), (15, 15, z0 + 20))
        if i > 0:
            block = block - cyl_z_mm(0, 0, z0 - 1, z0 + 5, 5.2)
        if i < 2:
            block = block + cyl_z_mm(0, 0, z0 + 20, z0 + 25, 5.0)
        solids[name] = block
    return _assembly("stack", solids)


def _independent_max_penetration(asm, part, poses, obstacles):
    """Deepest penetration of surface samples of the moving part into any obstacle, by
    trimesh (closest point + ray containment), at every pose given."""
    mesh = asm.part(part).mesh
    verts = trimesh.sample.sample_surface(mesh, 2000, seed=99)[0]
    worst = 0.0
    for ob in obstacles:
        q = trimesh.proximity.ProximityQuery(asm.part(ob).mesh)
        for T in poses:
            pts = verts @ T[:3, :3].T + T[:3, 3]
            lo, hi = asm.part(ob).bounds_m
            near = np.all((pts > lo - 1e-3) & (pts < hi + 1e-3), axis=1)
            if near.any():
                worst = max(worst, float(q.signed_distance(pts[near]).max()))  # >0 inside
    return worst


# --- known answers ---------------------------------------------------------------------


def test_peg_in_a_blind_hole_leaves_along_its_axis():
    block = box_mm((-20, -20, 0), (20, 20, 30)) - cyl_x_mm(5, 21, 0, 15, 4.2)  # hole from +x
    peg = cyl_x_mm(6, 32, 0, 15, 4.0)
    asm = _assembly("blind", {"block": block, "peg": peg})
    result = DisassemblyPlanner(asm).plan("peg", ["block"])
    assert result.success and result.path.method == "straight"
    assert np.allclose(result.path.directions[0], [1, 0, 0])
    assert result.path.length_m == pytest.approx(0.015 + 0.005, abs=2.5e-3)  # 15 mm in + clearance
    assert set(result.blockers) >= {"+z", "-z", "+y", "-y", "-x"}


def test_stack_comes_apart_top_down():
    graph = plan_precedence(_stack())
    assert graph.tiers == (("top",), ("middle",), ("bottom",))
    assert set(graph.edges) == {("bottom", "middle"), ("middle", "top")}
    assert all(np.allclose(graph.paths[p].directions[0], [0, 0, 1]) for p in ("top", "middle"))


def test_interlocked_slider_exits_by_sliding_only():
    """A T-shaped slider in a T-slot: only ±y (along the slot) frees it."""
    base = (
        box_mm((-20, -30, 0), (20, 30, 20))
        - box_mm((-5, -31, 8), (5, 31, 21))
        - box_mm((-12, -31, 8), (12, 31, 14))
    )
    slider = box_mm((-11.8, -20, 8.2), (11.8, 20, 13.8)) + box_mm((-4.8, -20, 13.8), (4.8, 20, 30))
    asm = _assembly("tslot", {"base": base, "slider": slider})
    result = DisassemblyPlanner(asm).plan("slider", ["base"])
    assert result.success
    assert abs(result.path.directions[0][1]) == pytest.approx(1.0)
    assert result.blockers["+z"] == ["base"] and result.blockers["+x"] == ["base"]


def test_key_in_an_l_slot_needs_the_compliant_search():
    base = (
        box_mm((-30, -10, 0), (30, 10, 40))
        - box_mm((-25, -6, 10), (25, 6, 22))
        - box_mm((-25, -6, 10), (-11, 6, 41))
    )
    key = box_mm((8, -5.5, 10), (20, 5.5, 21.5))
    asm = _assembly("lslot", {"base": base, "key": key})
    planner = DisassemblyPlanner(asm, DisassemblyConfig())
    assert not planner.plan("key", ["base"], compliant=False).success
    result = planner.plan("key", ["base"])
    assert result.success and result.compliant_used and result.path.method == "compliant"
    assert len(result.path.directions) == 2
    assert result.path.directions[0][0] < -0.99 and result.path.directions[-1][2] > 0.99
    dense = np.stack(densify_path(list(result.path.poses), max_step_m=2.5e-4))
    assert _independent_max_penetration(asm, "key", dense, ["base"]) < 2e-4 + 1e-4


def test_trapped_part_gives_an_error_naming_it():
    shell = box_mm((-20, -20, 0), (20, 20, 40)) - box_mm((-12, -12, 8), (12, 12, 32))
    ball = box_mm((-8, -8, 12), (8, 8, 28))
    asm = _assembly("trapped", {"shell": shell, "cube": ball})
    with pytest.raises(DisassemblyError) as info:
        plan_precedence(asm, DisassemblyConfig(max_pushes=100, compliant_max_segments=2))
    assert info.value.stuck == {"cube": ["shell"], "shell": ["cube"]}
    assert "'cube' blocked by 'shell'" in str(info.value)
    # the shell's way down meets the table before the cube: another way up may help
    assert info.value.on_ground == {"shell"}
    assert "the table is the first thing in the way of 'shell'" in info.value.problem


# --- bundled and shared assemblies -----------------------------------------------------


def test_shelf_frame_graph_and_independent_recheck(shelf_frame):
    graph = plan_precedence(shelf_frame, jobs=2)
    assert graph.tiers[0] == ("pin_left", "pin_right", "top")
    assert graph.tiers[-1] == ("base",)
    assert np.allclose(graph.paths["pin_left"].directions[0], [-1, 0, 0])
    assert np.allclose(graph.paths["pin_right"].directions[0], [1, 0, 0])
    assert abs(graph.paths["shelf"].directions[0][1]) == pytest.approx(1.0)  # slides out along y
    assert ("shelf", "pin_left") in graph.edges and ("upright_left", "shelf") in graph.edges
    # every path, re-checked with an independent query at 0.25 mm, penetrates no obstacle
    for tier_index, tier in enumerate(graph.tiers):
        present = [p for t in graph.tiers[tier_index:] for p in t]
        for part in tier:
            path = graph.paths[part]
            # 0.25 mm spacing; the odd poses lie between the planner's own 0.5 mm steps
            dense = np.stack(densify_path(list(path.poses), max_step_m=2.5e-4))[1::2]
            others = [p for p in path.obstacles if p != part]
            assert set(others) <= set(present)
            assert _independent_max_penetration(shelf_frame, part, dense, others) < 3e-4, part
            end = path.poses[-1]
            for ob in others:
                moved = shelf_frame.part(part).mesh.copy().apply_transform(end)
                gap = trimesh.proximity.closest_point(shelf_frame.part(ob).mesh, moved.vertices)[1]
                assert gap.min() >= 0.005 - 1e-4, (part, ob)


def test_precedence_is_deterministic_and_round_trips(peg_beam):
    a = plan_precedence(peg_beam)
    b = plan_precedence(peg_beam, jobs=2)

    def strip(g):
        data = g.to_json()
        data.pop("stats")
        for p in data["paths"].values():
            p.pop("seconds")
        return json.dumps(data, sort_keys=True)

    assert strip(a) == strip(b)
    again = PrecedenceGraph.from_json(json.loads(json.dumps(a.to_json())))
    assert again.edges == a.edges and again.tiers == a.tiers
    assert np.allclose(again.paths["peg_left"].poses[-1], a.paths["peg_left"].poses[-1])


def test_c_prec_checks_edges_and_anchoring(shelf_frame):
    graph = plan_precedence(shelf_frame)
    c = PrecedenceConstraint(graph, shelf_frame.contacts, shelf_frame.resting_on_ground())
    orders = orders_respecting(graph)
    assert orders and all(graph.is_valid_order(o) for o in orders)
    good = SequencePlan.of(orders[0])
    assert c.is_satisfied(good)
    # pins before the shelf break the edges, and a pin alone is anchored by nothing
    bad = SequencePlan.of(("pin_left", *[p for p in orders[0] if p != "pin_left"]))
    lines = c.explain(bad)
    assert any("shelf before pin_left" in line for line in lines)
    assert any("step 0 (pin_left) anchored" in line for line in lines)
    # held by the holding arm, the lone pin is anchored
    held = SequencePlan.of(bad.order, held=("pin_left",) + (None,) * (len(bad.order) - 1))
    assert not any("step 0" in line for line in c.explain(held))
    with pytest.raises(InvalidCandidate, match="missing"):
        c.evaluate(SequencePlan.of(("base",)))


@pytest.mark.shared
def test_cli_precedence_on_shared_beam(tmp_path, capsys):
    assert (
        main(
            [
                "precedence",
                str(shared_assembly_dir("beam")),
                "--units",
                "cm",
                "--out",
                str(tmp_path),
                "--jobs",
                "2",
            ]
        )
        == 0
    )
    data = json.loads((tmp_path / "precedence.json").read_text())
    schema = json.loads(files("assemblyopt").joinpath("schemas/precedence.schema.json").read_text())
    jsonschema.validate(data, schema)
    assert data["tiers"] == [["0", "1"], ["2", "3"], ["6"]]
    assert sorted(map(tuple, data["edges"])) == [("2", "0"), ("3", "1"), ("6", "2"), ("6", "3")]
    assert (tmp_path / "precedence.png").read_bytes()[:4] == b"\x89PNG"
    assert "3 tiers" in capsys.readouterr().out


def test_cli_precedence_bundled(tmp_path):
    assert main(["precedence", "bundled:peg_beam", "--out", str(tmp_path)]) == 0
    graph = PrecedenceGraph.from_json(json.loads((tmp_path / "precedence.json").read_text()))
    assert graph.tiers[0] == ("peg_left", "peg_right")
    assert load_assembly("bundled:peg_beam").part_ids == sorted(graph.parts)


# --- oblique insertions: axes from the contact geometry ---------------------------------


def _cone_normals(axis: np.ndarray, half_angle_deg: float, n: int, seed: int) -> np.ndarray:
    """Outward normals of a cone about ``axis`` (half-angle 0: a cylinder)."""
    rng = np.random.default_rng(seed)
    axis = axis / np.linalg.norm(axis)
    u = np.cross(axis, [1.0, 0, 0] if abs(axis[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    t = rng.uniform(0, 2 * np.pi, n)
    a = np.radians(half_angle_deg)
    return np.cos(a) * (np.outer(np.cos(t), u) + np.outer(np.sin(t), v)) + np.sin(a) * axis


@pytest.mark.parametrize("half_angle", [0.0, 6.0, 20.0])
def test_revolution_axis_finds_cylinders_and_cones_among_other_faces(half_angle: float) -> None:
    from assemblyopt.contacts import revolution_axis

    rng = np.random.default_rng(1)
    for trial in range(5):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        ring = _cone_normals(axis, half_angle, 120, trial)
        ring += rng.normal(scale=0.005, size=ring.shape)  # sampled normals are not exact
        bottom = np.tile(-axis, (40, 1))  # a blind bore's bottom
        side = np.tile(np.cross(axis, rng.normal(size=3)), (30, 1))  # a flat face
        N = np.vstack([ring, bottom, side / np.linalg.norm(side, axis=1, keepdims=True)])
        found = revolution_axis(N[rng.permutation(len(N))])
        assert found is not None
        assert np.degrees(np.arccos(min(1.0, abs(float(found @ axis))))) < 1.0
    # one flat face, or two opposite ones (a plate in a slot): no axis
    assert revolution_axis(np.tile([0, 0, 1.0], (30, 1))) is None
    assert revolution_axis(np.repeat(np.array([[1.0, 0, 0], [-1.0, 0, 0]]), 20, axis=0)) is None
    assert revolution_axis(_cone_normals(np.array([0, 0, 1.0]), 0, 5, 0)) is None  # too few


def test_splayed_legs_come_out_along_their_tilted_axes_upside_down() -> None:
    stool = load_assembly("bundled:splayed_stool")
    # standing, the seat is locked by the splay and each leg's way out is into the floor
    with pytest.raises(DisassemblyError) as info:
        plan_precedence(stool, DisassemblyConfig(max_pushes=60, compliant_max_segments=1))
    assert info.value.on_ground == {"leg_1", "leg_2", "leg_3"}
    assert "the table is the first thing in the way of 'leg_1', 'leg_2', 'leg_3'" in (
        info.value.problem
    )
    assert "--orientations" in info.value.fix
    turned = stool.reoriented(stool.resting_orientations()[1])
    graph = plan_precedence(turned)
    assert list(graph.tiers[-1]) == ["seat"]
    R = turned.orientation.T_planned_source[:3, :3]
    for k in range(3):
        path = graph.paths[f"leg_{k + 1}"]
        assert path.method == "straight"
        d = np.asarray(path.directions[0])
        # the leg's own axis (splayed 15° from the seat's normal), as built, then turned
        phi = np.radians(90.0 + 120.0 * k)
        up = np.array(
            [
                -np.sin(np.radians(15)) * np.cos(phi),
                -np.sin(np.radians(15)) * np.sin(phi),
                np.cos(np.radians(15)),
            ]
        )
        out = R @ -up  # out of the seat is down along the leg, as built
        assert np.degrees(np.arccos(min(1.0, float(d @ out)))) < 1.0
        assert abs(float(d @ [0, 0, 1.0])) < np.cos(np.radians(10))  # not vertical


# --- screws -----------------------------------------------------------------------------


def _helicoid(axis: np.ndarray, point: np.ndarray, pitch: float, n: int, seed: int):
    """Points and normals of a 30° thread flank about the line (a conical helicoid):
    x(r, θ) = point + r (cos θ e1 + sin θ e2) + (pitch θ / 2π + r tan 30°) axis, r in
    [4, 8] mm."""
    rng = np.random.default_rng(seed)
    u = axis / np.linalg.norm(axis)
    e1 = np.cross(u, [1.0, 0, 0] if abs(u[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    r, th = rng.uniform(0.004, 0.008, n), rng.uniform(0, 6 * np.pi, n)
    radial = np.outer(np.cos(th), e1) + np.outer(np.sin(th), e2)
    flank = np.tan(np.radians(30.0))
    X = point + r[:, None] * radial + np.outer(pitch * th / (2 * np.pi) + flank * r, u)
    dx_dr = radial + flank * u
    dx_dth = (
        r[:, None] * (np.outer(-np.sin(th), e1) + np.outer(np.cos(th), e2))
        + pitch / (2 * np.pi) * u
    )
    N = np.cross(dx_dr, dx_dth)
    return X, N / np.linalg.norm(N, axis=1, keepdims=True)


@pytest.mark.parametrize("pitch", [0.006, -0.0035])
def test_screw_axis_and_pitch_of_a_thread_flank(pitch: float) -> None:
    from assemblyopt.contacts import pitch_estimate, screw_axis
    from assemblyopt.geometry import screw_poses

    axis, point = np.array([0.2, -0.1, 1.0]), np.array([0.01, 0.02, 0.03])
    X, N = _helicoid(axis, point, pitch, 200, 0)
    # a shoulder across the axis and a cylinder about it share the contact
    u0 = axis / np.linalg.norm(axis)
    Xs = point + np.random.default_rng(1).normal(scale=0.005, size=(60, 3))
    Xs -= np.outer((Xs - point) @ u0, u0)
    X, N = np.vstack([X, Xs]), np.vstack([N, np.tile(u0, (60, 1))])
    u, p = screw_axis(X, N)
    assert abs(float(u @ u0)) > np.cos(np.radians(0.1))
    assert np.linalg.norm(np.cross(p - point, u0)) < 1e-6  # on the line
    est = pitch_estimate(X, N, u, p)
    assert est == pytest.approx(pitch, rel=1e-6)  # (the hand does not depend on u's sign)
    # the screw poses move a flank point along the flank (finite differences)
    T = screw_poses(point, u0, pitch, [0.0, 1e-6])
    moved = X[0] @ T[1][:3, :3].T + T[1][:3, 3]
    assert abs(float((moved - X[0]) @ N[0])) < 1e-12


def test_a_bolt_comes_out_by_a_screw_motion_with_its_pitch(tmp_path) -> None:
    bolt = load_assembly("bundled:bolt_block")
    graph = plan_precedence(bolt)
    path = graph.paths["bolt"]
    assert path.method == "helical"
    s = path.screw
    assert s is not None and s.pitch_m == pytest.approx(0.006, rel=0.02)  # right-handed
    assert np.degrees(np.arccos(float(np.dot(s.direction, [0, 0, 1.0])))) < 0.5
    assert 2.4 < s.turns < 3.1  # 11.5 mm of thread and 5 mm of clearance: 2.75 turns
    # the stored poses are the screw (3° apart) and end free
    assert len(path.poses) > s.turns * 120
    T = path.poses[-1]
    assert T[2, 3] == pytest.approx(s.turns * s.pitch_m, rel=1e-3)
    again = PrecedenceGraph.from_json(json.loads(json.dumps(graph.to_json())))
    assert again.paths["bolt"].screw == s


@pytest.mark.parametrize("seed", range(6))
def test_the_deep_point_search_skips_only_what_the_distance_bound_rules_out(seed: int) -> None:
    """_first_deep queries a point again only where its last distance, less how far it
    moved, no longer keeps it clear: its answer (earliest deep pose, depth, normal) equals
    querying every point at every pose in the box, for a peg's samples pushed, turned and
    dragged through a bored block at random."""
    from assemblyopt.sdf import MeshSDF
    from assemblyopt.solvers.disassembly import _first_deep

    rng = np.random.default_rng(seed)
    block = mm_to_trimesh(box_mm((-20, -20, 0), (20, 20, 30)) - cyl_z_mm(0, 0, 10, 31, 6.2))
    sdf = MeshSDF(block)
    peg = mm_to_trimesh(cyl_z_mm(0, 0, 0, 40, 6.0))
    S = peg.sample(300, seed=seed) + np.array([0, 0, 0.012])
    K = 32
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angles = np.linspace(0.0, rng.uniform(0.0, 0.4), K)
    shift = np.linspace(0.0, 1.0, K)[:, None] * rng.normal(scale=0.004, size=3)
    X = (
        np.stack(
            [trimesh.transformations.rotation_matrix(a, axis)[:3, :3] @ S.T for a in angles]
        ).transpose(0, 2, 1)
        + (shift + rng.normal(scale=2e-4, size=3))[:, None]
    )
    lo, hi = block.bounds[0] - 1e-3, block.bounds[1] + 1e-3
    for thr in (-1e-4, -5e-4, -2e-3, -0.05):  # (nothing is 5 cm deep)
        got = _first_deep(sdf, X, lo, hi, thr)
        # every point in the box at every pose
        mask = np.all((lo < X) & (hi > X), axis=2)
        kk, nn = np.nonzero(mask)
        sd, _, N = sdf.query(X[kk, nn])
        bad = sd < thr
        if not bad.any():
            assert got is None
            continue
        k = int(kk[bad].min())
        j = int(np.argmin(np.where(bad & (kk == k), sd, np.inf)))
        assert got is not None and got[0] == k
        assert got[1] == float(-sd[j]) and np.array_equal(got[2], N[j])


def test_a_fruitless_screw_search_is_not_repeated_among_the_same_parts(monkeypatch) -> None:
    """bolt_block's block among the bolt: its screw search finds the table in the way
    (a blocker, no path). Handed back (``known_screw``), the search is skipped with the
    same outcome and the same pushes spent; among other obstacles it runs again."""
    asm = load_assembly("bundled:bolt_block")
    planner = DisassemblyPlanner(asm)
    first = planner.plan("block", ["bolt"], compliant=False)
    known = first.screw_search
    assert not first.success and known is not None
    assert known.blockers and all(b == ["<ground>"] for b in known.blockers.values())
    assert known.pushes > 0
    again = planner.plan("block", ["bolt"], compliant=False)
    pushes = planner._pushes
    calls = []
    real = DisassemblyPlanner._helical
    monkeypatch.setattr(
        DisassemblyPlanner, "_helical", lambda self, *a: calls.append(a) or real(self, *a)
    )
    skipped = planner.plan("block", ["bolt"], compliant=False, known_screw=known)
    assert not calls and planner._pushes == pushes
    assert skipped.blockers == again.blockers and skipped.screw_search == known
    assert list(skipped.blockers) == list(again.blockers)  # in the same order
    assert known.obstacles == ("bolt", "<ground>")
    other = dataclasses.replace(known, obstacles=("bolt",))  # a search among other obstacles
    redone = planner.plan("block", ["bolt"], compliant=False, known_screw=other)
    assert len(calls) == 1 and redone.screw_search == known
