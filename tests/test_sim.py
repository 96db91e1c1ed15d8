"""Physics execution (MuJoCo): the model against Pinocchio, the decomposition against the
CAD, stability against the stability program, and a whole plan executed."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import jsonschema
import mujoco
import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from assemblyopt.assembly import Assembly
from assemblyopt.errors import ConfigError, UnknownController
from assemblyopt.formulations.stability import StabilityData
from assemblyopt.geometry import make_pose, pose_from_json
from assemblyopt.sim.controllers import make_controller
from assemblyopt.sim.decompose import (
    DecompositionConfig,
    _excess,
    convex_pieces,
    excess_m,
    outside_m,
)
from assemblyopt.sim.run import SimConfig, settle, write_simulation
from assemblyopt.sim.scene import build_scene
from assemblyopt.solvers.stability import StabilitySolver

SCHEMA = Path(__file__).parents[1] / "assemblyopt" / "schemas" / "sim.schema.json"


def test_mujoco_tcp_matches_pinocchio_on_every_preset_arm(any_workcell):
    robots = {role: any_workcell.robot(role) for role in ("assemble", "hold")}
    scene = build_scene(robots, None, {}, [], None)
    data = scene.new_data()
    rng = np.random.default_rng(3)
    worst = 0.0
    for role, robot in robots.items():
        for _ in range(25):
            q = robot.random_q(rng)
            data.qpos[scene.arms[role].qpos] = q
            mujoco.mj_kinematics(scene.model, data)
            worst = max(worst, float(np.abs(scene.tcp_pose(data, role) - robot.fk(q)).max()))
    assert worst < 1e-6


def test_decomposed_peg_fits_its_hole_and_a_shifted_one_does_not(peg_beam):
    pieces = {p: convex_pieces(peg_beam.part(p).mesh) for p in ("beam", "peg_left")}
    scene = build_scene({}, peg_beam, pieces, [], None, parts=["beam", "peg_left"])
    data = scene.new_data()

    def depth(dx: float) -> float:
        scene.set_part_pose(data, "beam", np.eye(4))
        scene.set_part_pose(data, "peg_left", make_pose(translation=(dx, 0.0, 0.0)))
        mujoco.mj_forward(scene.model, data)
        return max([-float(c.dist) for c in data.contact[: data.ncon]] + [0.0])

    # the CAD has 0.2 mm of clearance and no interpenetration: the pieces keep the hole
    assert depth(0.0) < 1e-4
    # 1 mm sideways the peg is 0.8 mm into the hole's wall
    assert 0.5e-3 < depth(1e-3) < 1.1e-3
    assert len(pieces["beam"]) > 4  # the hole is not one convex hull


def test_pieces_keep_a_blind_hole_open_down_to_its_bottom(peg_beam):
    """CoACD alone fills the post's blind hole by 0.2-0.4 mm (its pieces bridge the bore),
    more than the 0.2 mm clearance: the peg stopped 14 mm short. Refined, every piece lies
    within the post to less than the clearance (most to 0.1 mm; what is left is at the
    bore's bottom corner, under the peg's end), and the peg goes in at every height."""
    post = peg_beam.part("post_left").mesh
    raw = convex_pieces(post, DecompositionConfig(max_refinements=0))
    assert max(excess_m(post, V, F) for V, F in raw.pieces) > 2e-4
    refined = convex_pieces(post)
    assert refined.refined > 0
    worst = [_excess(post, V, F) for V, F in refined.pieces]
    assert max(e for e, _ in worst) < 2e-4
    # what sticks out more than 0.1 mm is at the bore's bottom (z = 24 mm), under the
    # peg's end (z = 26 mm)
    assert all(p[2] < 0.025 for e, p in worst if e > 1e-4)
    # no material lost, none added, on 20,000 random points (libigl's signed distance,
    # the pieces' own half-spaces): deeper than 0.1 mm inside the post is in a piece, and
    # nothing in a piece is further than 0.2 mm outside the post
    rng = np.random.default_rng(0)
    lo, hi = post.bounds
    points = rng.uniform(lo - 1e-3, hi + 1e-3, size=(20_000, 3))
    outside = outside_m(post, points)
    in_piece = np.zeros(len(points), bool)
    for V, _ in refined.pieces:
        eq = ConvexHull(V).equations
        in_piece |= np.all(points @ eq[:, :3].T + eq[:, 3] <= 1e-9, axis=1)
    assert in_piece[outside < -1e-4].all()
    assert (outside[in_piece] < 2e-4).all()
    pieces = {"post_left": refined, "peg_left": convex_pieces(peg_beam.part("peg_left").mesh)}
    scene = build_scene({}, peg_beam, pieces, [], None, parts=["post_left", "peg_left"])
    data = scene.new_data()
    for dz in (0.0, 0.004, 0.008, 0.012, 0.016):  # the bore is 17 mm deep
        scene.set_part_pose(data, "post_left", np.eye(4))
        scene.set_part_pose(data, "peg_left", make_pose(translation=(0.0, 0.0, dz)))
        mujoco.mj_forward(scene.model, data)
        depth = max([-float(c.dist) for c in data.contact[: data.ncon]] + [0.0])
        assert depth < 1e-4, (dz, depth)


def test_an_axisymmetric_part_is_judged_by_the_swing_of_its_axis():
    """A peg turned about its own axis is where it should be; tilted, it is not. A square
    prism has no axis of symmetry: any turn counts."""
    from assemblyopt.sim.run import angle_error, symmetry_axis

    peg = trimesh.creation.cylinder(radius=0.004, height=0.03, sections=48)
    box = trimesh.creation.box((0.01, 0.01, 0.03))
    axis = symmetry_axis(peg, peg.center_mass, peg.moment_inertia)
    assert axis is not None and abs(abs(axis[2]) - 1.0) < 1e-9
    assert symmetry_axis(box, box.center_mass, box.moment_inertia) is None
    twist = make_pose(Rotation.from_euler("z", 5, degrees=True).as_matrix())
    tilt = make_pose(Rotation.from_euler("x", 3, degrees=True).as_matrix())
    assert angle_error(twist, np.eye(4), axis) < 1e-9
    assert np.rad2deg(angle_error(twist @ tilt, np.eye(4), axis)) == pytest.approx(3.0)
    assert np.rad2deg(angle_error(twist, np.eye(4), None)) == pytest.approx(5.0)
    # asked again (every run of a plan asks): the same axis from the process's memo, a
    # copy the caller may change
    again = symmetry_axis(peg.copy(), peg.center_mass, peg.moment_inertia)
    assert np.array_equal(again, axis) and again is not axis


def test_bad_simulation_settings_are_typed_errors():
    with pytest.raises(ConfigError, match="fixture model"):
        SimConfig(fixture="glue")
    with pytest.raises(ConfigError, match="trials"):
        SimConfig(trials=0)
    with pytest.raises(UnknownController, match="open-loop"):
        make_controller("learned", None, None)  # type: ignore[arg-type]


def test_decomposition_is_cached_by_digest(tmp_path, monkeypatch):
    monkeypatch.setenv("ASSEMBLYOPT_CACHE", str(tmp_path))
    ring = trimesh.creation.annulus(r_min=0.01, r_max=0.02, height=0.01, sections=24)
    cfg = DecompositionConfig(threshold=0.05)
    first = convex_pieces(ring, cfg)
    again = convex_pieces(ring, cfg)
    assert not first.cached and again.cached and first.digest == again.digest
    assert len(first) == len(again) >= 3
    for (V1, F1), (V2, F2) in zip(first.pieces, again.pieces, strict=True):
        assert np.array_equal(V1, V2) and np.array_equal(F1, F2)
    assert list(tmp_path.glob("coacd/*.npz"))


def test_decomposition_over_budget_is_split_then_kept_as_hulls(tmp_path, monkeypatch):
    """CoACD stopped by its work budget: the cell is halved, and once no halving is left
    each half is kept as its convex hull; the pieces still fill the ring's volume."""
    monkeypatch.setenv("ASSEMBLYOPT_CACHE", str(tmp_path))
    ring = trimesh.creation.annulus(r_min=0.01, r_max=0.02, height=0.01, sections=24)
    within = convex_pieces(ring, DecompositionConfig(threshold=0.05))
    assert within.splits == within.hull_fallbacks == 0
    tight = DecompositionConfig(
        threshold=0.05, max_pieces_examined=1, max_splits=1, max_refinements=0
    )
    over = convex_pieces(ring, tight)
    assert (over.splits, over.hull_fallbacks) == (1, 2)  # one cell, two halves as hulls
    assert len(over) == 2
    hull_volume = sum(trimesh.Trimesh(V, F).volume for V, F in over.pieces)
    assert hull_volume >= ring.volume * (1 - 1e-9)
    again = convex_pieces(ring, tight)
    assert again.cached and (again.splits, again.hull_fallbacks) == (1, 2)


def _box(lo, hi):
    lo, hi = np.asarray(lo, float) * 1e-3, np.asarray(hi, float) * 1e-3
    return trimesh.creation.box(extents=hi - lo, transform=make_pose(translation=(lo + hi) / 2))


def test_what_the_stability_program_calls_unstable_falls_and_stable_stands():
    bridge = {
        "post_a": _box((-70, -10, 0), (-50, 10, 40)),
        "post_b": _box((50, -10, 0), (70, 10, 40)),
        "beam": _box((-75, -10, 40), (75, 10, 50)),
    }
    asm = Assembly.from_meshes("bridge", bridge, source="test")
    solver = StabilitySolver(StabilityData.from_assembly(asm))
    both, one = ["post_a", "post_b", "beam"], ["post_a", "beam"]
    assert solver.check(set(both)).stable and not solver.check(set(one)).stable
    stands = settle(asm, both, seconds=1.0)
    falls = settle(asm, one, seconds=1.0)
    assert max(d for d, _ in stands.values()) < 0.5e-3
    assert falls["beam"][0] > 0.01 and falls["beam"][1] > np.radians(10)


def _shift_insertion(out: Path, step: int, offset_m: np.ndarray) -> None:
    """Move the assembling arm's approach, insertion and release of ``step`` by
    ``offset_m`` (world) at the TCP: ramped in over the last transfer, ramped out over
    the retract (first-order IK, exact to micrometres for millimetres)."""
    from assemblyopt.plan import robots_from_plan

    plan = json.loads((out / "plan.json").read_text())
    robot = robots_from_plan(plan)["assemble"]
    mine = [
        k
        for k, tr in enumerate(plan["trajectories"])
        if tr["arm"] == "assemble" and tr["step"] == step
    ]
    kinds = [plan["trajectories"][k]["kind"] for k in mine]
    first = mine[max(i for i, kd in enumerate(kinds) if kd == "transfer")]
    last = mine[max(i for i, kd in enumerate(kinds) if kd == "retract")]
    for k in mine:
        if not first <= k <= last:
            continue
        tr = plan["trajectories"][k]
        Q = np.asarray(tr["q"], float)
        n = len(Q)
        ramp = np.ones(n)
        if k == first:
            ramp = np.linspace(0.0, 1.0, n)
        elif k == last:
            ramp = np.linspace(1.0, 0.0, n)
        for i in range(n):
            J = robot.frame_jacobian(Q[i])
            dq = np.linalg.lstsq(J, np.r_[offset_m * ramp[i], 0.0, 0.0, 0.0], rcond=None)[0]
            Q[i] = Q[i] + dq
        tr["q"] = Q.tolist()
    (out / "plan.json").write_text(json.dumps(plan))


def test_parts_rest_in_their_pockets_and_a_misplaced_pad_carries_its_part(planned: Path):
    """On the fixture alone (no arms), every part settles where its pocket is: in place,
    and 2 mm / 3° off when its pad is misplaced by that much (the part with it)."""
    from assemblyopt.plan import PlanFolder
    from assemblyopt.sim.run import _misplacement
    from assemblyopt.sim.scene import FixtureModel

    folder = PlanFolder.load(planned)
    asm = folder.assembly
    pick = {
        p: pose_from_json(v["T_world_part"]) for p, v in folder.plan["fixture"]["parts"].items()
    }
    pieces = {p: convex_pieces(asm.part(p).mesh) for p in pick}
    for offset in ([0.0, 0.0, 0.0], [0.002, -0.002, np.radians(3.0)]):
        error = {
            p: _misplacement(offset, T @ np.r_[asm.part(p).mass.com_m, 1.0])
            for p, T in pick.items()
        }
        scene = build_scene(
            {}, asm, pieces, [], FixtureModel(folder.fixture, pick, error), parts=list(pick)
        )
        data = scene.new_data()
        start = {p: error[p] @ T for p, T in pick.items()}
        for p, T in start.items():
            scene.set_part_pose(data, p, T)
        for _ in range(250):
            mujoco.mj_step(scene.model, data)
        for p, T in start.items():
            moved = scene.part_pose(data, p)[:3, 3] - T[:3, 3]
            assert np.linalg.norm(moved) < 5e-4, (p, offset, moved)


def test_surface_pieces_stay_under_the_surface_and_follow_its_planes():
    """Brute force over every sample: no piece rises above the sampled surface; every
    cell is under one piece at most, whose top at the cell's samples is within a level
    step (plus the slope rounding) of the surface where the surface is planar there; a
    plateau is one box and a sloped plane one prism (the old boxes rounded a slope into
    a staircase one level deep, and the erosion before them lowered it by a cell)."""
    from assemblyopt.sim.scene import cell_planes, surface_pieces

    rng = np.random.default_rng(3)
    cell, level = 1e-3, 1e-4
    h = cell / 2
    ny, nx = 31, 41
    sy, sx = (np.arange(2 * ny + 1) - ny) * h, (np.arange(2 * nx + 1) - nx) * h
    X, Y = np.meshgrid(sx, sy)
    S = np.zeros_like(X)
    S[4:21, 6:31] = 3e-3  # a plateau (samples 4..20, 6..30: cells 2..9, 3..14)
    slope = (slice(26, 59), slice(4, 77))  # cells 13..28, 2..37
    S[slope] = 8e-3 + 0.3 * X[slope] + 0.1 * Y[slope]
    S[4:21, 40:80] = rng.uniform(0, 2e-3, (17, 40))  # rough: cell by cell
    pieces = surface_pieces(S, cell, level)
    tops = []  # (x range, y range, height at (x, y))
    for c, half in pieces.boxes:
        tops.append(
            (
                c[0] - half[0],
                c[0] + half[0],
                c[1] - half[1],
                c[1] + half[1],
                lambda x, y, z=c[2] + half[2]: np.full_like(x, z),
            )
        )
        assert c[2] - half[2] == pytest.approx(0.0, abs=1e-12)
    for V in pieces.prisms:
        top = V[4:]
        A = np.c_[top[:, :2], np.ones(4)]
        coef = np.linalg.lstsq(A, top[:, 2], rcond=None)[0]
        assert np.allclose(A @ coef, top[:, 2], atol=1e-12)  # a plane
        assert np.allclose(V[:4, 2], 0.0)
        tops.append(
            (
                top[:, 0].min(),
                top[:, 0].max(),
                top[:, 1].min(),
                top[:, 1].max(),
                lambda x, y, k=coef: k[0] * x + k[1] * y + k[2],
            )
        )
    cover = np.zeros((ny, nx), int)
    xc, yc = (np.arange(nx) - (nx - 1) / 2) * cell, (np.arange(ny) - (ny - 1) / 2) * cell
    for x0, x1, y0, y1, f in tops:
        inside = (x0 - 1e-12 <= X) & (x1 + 1e-12 >= X) & (y0 - 1e-12 <= Y) & (y1 + 1e-12 >= Y)
        assert np.all(f(X[inside], Y[inside]) <= S[inside] + 1e-12)  # under the surface
        cover += np.outer((yc > y0) & (yc < y1), (xc > x0) & (xc < x1))
    assert cover.max() <= 1
    a, b, c = cell_planes(S, cell, 1e-4)
    W = np.lib.stride_tricks.sliding_window_view(S, (3, 3))[::2, ::2]
    planar = (W.max((2, 3)) - W.min((2, 3)) > 0) & (W.min((2, 3)) > 2 * level)
    for r, q in zip(*np.nonzero(planar), strict=True):
        x, y = xc[q], yc[r]
        f = next(f for x0, x1, y0, y1, f in tops if x0 < x < x1 and y0 < y < y1)
        gap = W[r, q] - f(
            X[2 * r : 2 * r + 3, 2 * q : 2 * q + 3], Y[2 * r : 2 * r + 3, 2 * q : 2 * q + 3]
        )
        if (
            np.ptp(
                W[r, q]
                - (
                    c[r, q]
                    + a[r, q] * (X[2 * r : 2 * r + 3, 2 * q : 2 * q + 3] - x)
                    + b[r, q] * (Y[2 * r : 2 * r + 3, 2 * q : 2 * q + 3] - y)
                )
            )
            < 1e-9
        ):
            assert gap.min() <= level + 5e-4 * 0.04 + 1e-12, (r, q, gap.min())
    plateau = [half for _, half in pieces.boxes if half[2] == pytest.approx(1.5e-3)]
    assert len(plateau) == 1
    assert len(pieces.prisms) >= 1
    big = max(pieces.prisms, key=lambda V: np.ptp(V[:, 0]) * np.ptp(V[:, 1]))
    assert np.ptp(big[:, 0]) * np.ptp(big[:, 1]) >= 0.9 * (36 * 16) * cell * cell


def test_a_wide_flat_part_rests_flat_in_its_pocket():
    """A 160 x 45 mm plate in a pocket of a mould block: it stays where it is. (On a
    MuJoCo height field at 1 mm it tipped 7° over its first rows, the only ones given
    contacts out of the 50 MuJoCo keeps per geom pair.)"""
    from assemblyopt.sim.scene import FixtureModel

    plate = _box((-80, -22.5, 0), (80, 22.5, 6))
    asm = Assembly.from_meshes("plate", {"plate": plate}, source="test")
    block = _box((-90, -32.5, -5), (90, 32.5, 5))
    mould = block.difference(_box((-80.5, -23, 0), (80.5, 23, 6)))
    pick = {"plate": make_pose(translation=[0.0, 0.0, 0.0])}
    pieces = {"plate": convex_pieces(plate)}
    scene = build_scene({}, asm, pieces, [], FixtureModel(mould, pick), parts=["plate"])
    data = scene.new_data()
    scene.set_part_pose(data, "plate", pick["plate"])
    for _ in range(250):
        mujoco.mj_step(scene.model, data)
    T = scene.part_pose(data, "plate")
    assert np.linalg.norm(T[:3, 3]) < 2e-4
    assert np.degrees(np.arccos(np.clip(T[2, 2], -1, 1))) < 0.1


@pytest.fixture(scope="module")
def simulated(planned: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim_peg_beam")
    shutil.copytree(planned, out, dirs_exist_ok=True)
    write_simulation(out, SimConfig(seed=0))
    return out


def test_simulated_plan_outputs(simulated: Path):
    sim = json.loads((simulated / "sim.json").read_text())
    jsonschema.validate(sim, json.loads(SCHEMA.read_text()))
    steps = {s["part"]: s for s in sim["trials"][0]["steps"]}
    # the posts go onto the table, the beam onto them and the pegs through the beam into
    # the posts' bores (0.2 mm clearance), each within 1 mm and 2 degrees
    for part in ("post_left", "post_right", "beam", "peg_left", "peg_right"):
        s = steps[part]
        assert s["success"], s["failure"]
        assert s["slip_mm"] is not None
        # placed parts stay put in the hand; a peg pushed down a bore may slip ~1 mm
        assert s["slip_mm"] < (1.0 if "peg" not in part else 3.0)
    # the stability program and the physics agree where the physics could tell
    agree = sim["summary"]["stability_agreement"]
    assert agree["stands_fell"] == 0 and agree["falls_stood"] == 0
    stats = json.loads((simulated / "sim_stats.json").read_text())
    assert stats["trials"][0]["real_time_factor"] > 0
    assert (simulated / "sim_steps" / "step_01.png").is_file()
    page = (simulated / "sim.html").read_text()
    assert "<html" in page.lower() and len(page) > 100_000


def test_same_seed_same_sim_json(simulated: Path, tmp_path):
    out = tmp_path / "again"
    shutil.copytree(simulated, out)
    (out / "sim.json").unlink()
    write_simulation(out, SimConfig(seed=0))
    assert (out / "sim.json").read_bytes() == (simulated / "sim.json").read_bytes()


def test_an_insertion_shifted_3_mm_sideways_fails_that_step(simulated: Path, tmp_path):
    out = tmp_path / "shifted"
    shutil.copytree(simulated, out)
    plan = json.loads((out / "plan.json").read_text())
    beam_step = next(s for s, st in enumerate(plan["sequence"]["steps"]) if st["part"] == "beam")
    _shift_insertion(out, beam_step, np.array([0.0, 0.003, 0.0]))
    result = write_simulation(out, SimConfig(seed=0))
    steps = {s["step"]: s for s in result.sim["trials"][0]["steps"]}
    exact = {
        s["step"]: s for s in json.loads((simulated / "sim.json").read_text())["trials"][0]["steps"]
    }
    assert exact[beam_step]["success"]
    bad = steps[beam_step]
    assert not bad["success"] and "beam" in bad["failure"]
    assert 2.0 < bad["position_error_mm"] < 4.5
    # the steps before it are untouched
    for s in range(beam_step):
        assert steps[s]["success"]


def test_the_reference_carries_each_parts_planned_weight_in_the_hand(planned: Path):
    """Payload feed-forward data: while the assembling arm squeezes a part, its planned
    mass at its centre by the planned grasp (TCP frame); the holding arm carries none."""
    from assemblyopt.sim.reference import plan_reference

    plan = json.loads((planned / "plan.json").read_text())
    ref = plan_reference(plan, 0.002)
    arm = ref.arms["assemble"]
    parts = plan["assembly"]["parts"]
    grasps = {s["part"]: s["assembling_grasp"] for s in plan["sequence"]["steps"]}
    grips = [g for g in ref.grips if g.role == "assemble"]
    assert grips
    for g in grips:
        k = ref.index(0.5 * (g.t_start + g.t_end))
        mass = parts[g.part]["mass"]
        assert arm.payload_kg[k] == pytest.approx(mass["mass_kg"])
        T_tcp_part = np.linalg.inv(pose_from_json(grasps[g.part]["T_part_tcp"]))
        com = T_tcp_part @ np.r_[mass["com_m"], 1.0]
        assert np.allclose(arm.payload_com_tcp[k], com[:3])
    free = ~arm.squeeze
    assert np.all(arm.payload_kg[free] == 0.0)
    assert np.all(ref.arms["hold"].payload_kg == 0.0)


def _gripped_box(dual_panda, stiction: bool):
    """The assemble arm squeezing a 30 x 12 x 40 mm box at its TCP (no gravity: the loads
    are the test's), after half a second of closing; (scene, data, backend, box body)."""
    from assemblyopt.execute.backend import MujocoBackend
    from assemblyopt.sim.scene import PhysicsConfig

    box = _box((-15, -6, -20), (15, 6, 20))
    asm = Assembly.from_meshes("box", {"box": box}, source="test")
    cfg = PhysicsConfig(grip_stiction=stiction)
    robots = {"assemble": dual_panda.robot("assemble")}
    scene = build_scene(robots, asm, {"box": convex_pieces(box)}, [], None, cfg)
    scene.model.opt.gravity[:] = 0.0
    data = scene.new_data()
    arm = scene.arms["assemble"]
    q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
    data.qpos[arm.qpos] = q0
    data.qpos[arm.finger_qpos] = 0.01
    mujoco.mj_forward(scene.model, data)
    # the box's centre 12 mm beyond the TCP along the approach: the pads hold its end
    scene.set_part_pose(
        data, "box", scene.tcp_pose(data, "assemble") @ make_pose(translation=[0, 0, 0.012])
    )
    b = MujocoBackend(scene, data)
    b.command_joints("assemble", q0, np.zeros(7))
    b.gripper("assemble", 0.0, arm.finger_max_force_n)
    for _ in range(250):
        b.tick()
    body = scene.model.body("part/box").id
    return scene, data, b, body


def _in_hand(scene, data) -> np.ndarray:
    return np.linalg.inv(scene.tcp_pose(data, "assemble")) @ scene.part_pose(data, "box")


def test_a_grip_holds_a_part_inside_its_friction_limit_and_lets_it_slip_beyond(dual_panda):
    """Static friction of a grip (GripStiction): squeezed with the rated 70 N per finger
    (μ = 1), a box pushed across the pads with a quarter of the 140 N the grip can hold,
    while the arm swings, stays within 0.25 mm in the hand; MuJoCo's own friction (no
    state of rest) lets it creep; pushed with twice the limit it slides out."""
    drift = {}
    for stiction in (True, False):
        scene, data, b, body = _gripped_box(dual_panda, stiction)
        arm = scene.arms["assemble"]
        G0 = _in_hand(scene, data)
        q0 = data.qpos[arm.qpos].copy()
        for k in range(300):  # joint 1 swings at up to 1.5 rad/s
            s = k / 300
            q = q0.copy()
            q[0] += 0.45 * (s - np.sin(2 * np.pi * s) / (2 * np.pi))
            qd = np.zeros(7)
            qd[0] = 0.45 * (1 - np.cos(2 * np.pi * s)) / 0.6
            b.command_joints("assemble", q, qd)
            data.xfrc_applied[body, :3] = scene.tcp_pose(data, "assemble")[:3, 0] * 35.0
            b.tick()
        drift[stiction] = float(np.linalg.norm((_in_hand(scene, data) - G0)[:3, 3]))
        if stiction:
            G1 = _in_hand(scene, data)
            for _ in range(50):  # 0.1 s at twice the limit
                data.xfrc_applied[body, :3] = scene.tcp_pose(data, "assemble")[:3, 0] * 280.0
                b.tick()
            slid = float(np.linalg.norm((_in_hand(scene, data) - G1)[:3, 3]))
            assert slid > 5e-3, slid
    # the weld's own give under 35 N: 0.15 mm; MuJoCo's friction alone: 1.9 mm
    assert drift[True] < 2.5e-4, drift
    assert drift[False] > 5 * drift[True], drift
