"""Grasp-oriented pickup fixture (App. C.4): pickup poses, packing, mold, STL.

1. Pickup pose of each part: the planned assembling grasp with the gripper approaching
   straight down (the part-gripper transform is kept, so no regrasp), yawed about the
   vertical to the smallest footprint; the part's lowest point on the fixture's base.
2. Layout: footprint rectangles (xy extent + gap) packed by MaxRects (best short side
   fit), then by CP-SAT (``add_no_overlap_2d`` on a 1 mm grid, board sides on the 25 mm
   optical-board pitch, minimal area, warm-started from MaxRects). Where the pickup
   gripper would hit a part still on the board, that part's rectangle grows and the
   layout is solved again.
3. Mold (manifold3d): a base plate, a pad per part with the part's silhouette cut to the
   minimal depth at which its centre of mass projects inside the hull of its supports,
   finger cavities swept along the vertical approach, four countersunk mounting holes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import manifold3d as mf
import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.spatial import ConvexHull, Delaunay

from assemblyopt.assembly import Assembly
from assemblyopt.coal_utils import bvh_from_mesh
from assemblyopt.collision import BodyGroup, CollisionChecker
from assemblyopt.contacts import surface_samples
from assemblyopt.errors import AssemblyOptError
from assemblyopt.geometry import Mat4, make_pose, rot_z
from assemblyopt.robots import Robot
from assemblyopt.workcell import Workcell

PITCH_MM = 25


class FixtureError(AssemblyOptError):
    """The fixture cannot be made (does not fit the workcell's fixture region, ...)."""


@dataclass(frozen=True)
class FixtureConfig:
    """Dimensions in metres unless the name says mm."""

    gap_m: float = 0.02
    grow_m: float = 0.02
    base_m: float = 0.005
    min_depth_m: float = 0.003
    finger_buffer_m: float = 0.0025
    #: the pickup gripper's lowest point stays this far above the table top
    table_clearance_m: float = 0.005
    approach_m: float = 0.10
    yaw_steps: int = 12
    #: CP-SAT's budget in its deterministic time units (about seconds on a fast core)
    cpsat_time_s: float = 5.0
    max_rounds: int = 8
    hole_radius_m: float = 0.003
    countersink_radius_m: float = 0.006
    #: the plan's seed (the pocket depths' surface samples draw from seed + 5)
    seed: int = 0


@dataclass
class Placement:
    part: str
    T_world_part: Mat4
    T_world_tcp: Mat4
    aperture_m: float
    rect_mm: tuple[int, int, int, int]  # x, y, w, h on the board (mm)
    depth_m: float


@dataclass
class FixtureResult:
    placements: dict[str, Placement]
    board_mm: tuple[int, int]
    T_world_board: Mat4
    maxrects_area_mm2: int
    cpsat_area_mm2: int
    #: the mold, metres, world frame (None for a layout not yet molded)
    mesh: trimesh.Trimesh | None
    stats: dict[str, Any] = field(default_factory=dict)


# --- pickup orientation ------------------------------------------------------------------


def pickup_rotation(
    assembly: Assembly, part: str, T_part_tcp: Mat4, yaw_steps: int
) -> tuple[Mat4, float]:
    """Part rotation in the world for a top-down pickup with this grasp, and its yaw (rad).

    The TCP points down (z = -z_world); the yaw about the vertical minimises the
    footprint's bounding-box area.
    """
    R0 = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # TCP z down
    V = np.asarray(assembly.part(part).mesh.convex_hull.vertices)
    best: tuple[float, float, Mat4] | None = None
    for k in range(yaw_steps):
        yaw = np.pi * k / yaw_steps
        T_world_tcp = make_pose(rot_z(yaw) @ R0)
        T_world_part = T_world_tcp @ np.linalg.inv(T_part_tcp)
        P = V @ T_world_part[:3, :3].T
        ext = P.max(0) - P.min(0)
        area = float(ext[0] * ext[1])
        if best is None or area < best[0] - 1e-12:
            best = (area, yaw, T_world_part)
    assert best is not None
    R = np.eye(4)
    R[:3, :3] = best[2][:3, :3]
    return R, best[1]


# --- packing -----------------------------------------------------------------------------


def maxrects(sizes: list[tuple[int, int]], width: int) -> list[tuple[int, int]] | None:
    """MaxRects, best short side fit, in a bin of ``width`` and unbounded height."""
    free = [(0, 0, width, 10**9)]
    out: list[tuple[int, int] | None] = [None] * len(sizes)
    order = sorted(range(len(sizes)), key=lambda i: (-sizes[i][0] * sizes[i][1], i))
    for i in order:
        w, h = sizes[i]
        best = None
        for fx, fy, fw, fh in free:
            if w <= fw and h <= fh:
                score = (min(fw - w, fh - h), max(fw - w, fh - h), fy, fx)
                if best is None or score < best[0]:
                    best = (score, fx, fy)
        if best is None:
            return None
        _, x, y = best
        out[i] = (x, y)
        new_free = []
        for fx, fy, fw, fh in free:
            if x >= fx + fw or x + w <= fx or y >= fy + fh or y + h <= fy:
                new_free.append((fx, fy, fw, fh))
                continue
            if x > fx:
                new_free.append((fx, fy, x - fx, fh))
            if x + w < fx + fw:
                new_free.append((x + w, fy, fx + fw - x - w, fh))
            if y > fy:
                new_free.append((fx, fy, fw, y - fy))
            if y + h < fy + fh:
                new_free.append((fx, y + h, fw, fy + fh - y - h))
        free = [
            r
            for r in new_free
            if not any(
                r != o
                and o[0] <= r[0]
                and o[1] <= r[1]
                and r[0] + r[2] <= o[0] + o[2]
                and r[1] + r[3] <= o[1] + o[3]
                for o in new_free
            )
        ]
    return out  # type: ignore[return-value]


def _round_up(v: int, pitch: int = PITCH_MM) -> int:
    return int(np.ceil(v / pitch) * pitch)


def pack_maxrects(
    sizes: list[tuple[int, int]], max_w: int, max_h: int
) -> tuple[int, int, list[tuple[int, int]]] | None:
    """Smallest-area MaxRects layout over board widths on the optical-board pitch."""
    best = None
    widest = max(w for w, _ in sizes)
    for W in range(_round_up(widest), max_w + 1, PITCH_MM):
        pos = maxrects(sizes, W)
        if pos is None:
            continue
        H = _round_up(max(y + h for (_, y), (_, h) in zip(pos, sizes, strict=True)))
        used_w = _round_up(max(x + w for (x, _), (w, _) in zip(pos, sizes, strict=True)))
        if max_h < H:
            continue
        if best is None or used_w * H < best[0] * best[1]:
            best = (used_w, H, pos)
    return best


def pack_cpsat(
    sizes: list[tuple[int, int]],
    max_w: int,
    max_h: int,
    hint: tuple[int, int, list] | None,
    time_s: float,
) -> tuple[int, int, list[tuple[int, int]]] | None:
    """Minimal board area with ``add_no_overlap_2d`` (1 mm grid, sides on the pitch)."""
    from ortools.sat.python import cp_model

    m = cp_model.CpModel()
    a = m.new_int_var(1, max_w // PITCH_MM, "a")
    b = m.new_int_var(1, max_h // PITCH_MM, "b")
    W, H = PITCH_MM * a, PITCH_MM * b
    xs, ys, xi, yi = [], [], [], []
    for i, (w, h) in enumerate(sizes):
        x = m.new_int_var(0, max_w - w, f"x{i}")
        y = m.new_int_var(0, max_h - h, f"y{i}")
        m.add(x + w <= W)
        m.add(y + h <= H)
        xs.append(x)
        ys.append(y)
        xi.append(m.new_fixed_size_interval_var(x, w, f"ix{i}"))
        yi.append(m.new_fixed_size_interval_var(y, h, f"iy{i}"))
    m.add_no_overlap_2d(xi, yi)
    area = m.new_int_var(1, (max_w // PITCH_MM) * (max_h // PITCH_MM), "area")
    m.add_multiplication_equality(area, [a, b])
    m.minimize(area)
    if hint is not None:
        hw, hh, pos = hint
        m.add_hint(a, hw // PITCH_MM)
        m.add_hint(b, hh // PITCH_MM)
        for (x, y), vx, vy in zip(pos, xs, ys, strict=True):
            m.add_hint(vx, x)
            m.add_hint(vy, y)
    solver = cp_model.CpSolver()
    # deterministic: one worker and a limit in CP-SAT's deterministic time (work units,
    # not wall seconds), so the layout does not depend on the machine's load
    solver.parameters.max_deterministic_time = time_s
    solver.parameters.num_workers = 1
    status = solver.solve(m)
    if status not in (cp_model.OPTIMAL, cp_model.FEASIBLE):
        return None
    return (
        PITCH_MM * solver.value(a),
        PITCH_MM * solver.value(b),
        [(solver.value(x), solver.value(y)) for x, y in zip(xs, ys, strict=True)],
    )


# --- depth and mold ----------------------------------------------------------------------


def gripper_lowest_z(robot: Robot, T_world_tcp: Mat4, aperture_m: float) -> float:
    """Lowest world z of the hand and fingers (corners of their local boxes) at a TCP pose."""
    z = np.inf
    for _, geom, T_tcp_geom in robot.gripper_geometry_in_tcp(aperture_m):
        geom.computeLocalAABB()
        lo, hi = np.asarray(geom.aabb_local.min_), np.asarray(geom.aabb_local.max_)
        corners = np.array(
            [[x, y, zz] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for zz in (lo[2], hi[2])]
        )
        T = T_world_tcp @ T_tcp_geom
        z = min(z, float((corners @ T[:3, :3].T + T[:3, 3])[:, 2].min()))
    return z


def stable_depth(
    points_world: NDArray, com_world: NDArray, min_depth: float, tol: float = 5e-4
) -> float:
    """Smallest pocket depth at which the CoM's xy lies inside the hull of the supports.

    Supports at depth d: surface points within ``tol`` of the lowest point (the floor),
    and points on the silhouette (xy near the outline's hull) no higher than z_min + d.
    """
    P = np.asarray(points_world, float)
    z0 = P[:, 2].min()
    hull = ConvexHull(P[:, :2])
    eq = hull.equations  # a x + b y + c <= 0 inside
    outline = np.max(P[:, :2] @ eq[:, :2].T + eq[:, 2], axis=1) > -tol
    height = P[:, 2].max() - z0
    for d in np.arange(min_depth, height + 1e-3, 1e-3):
        support = (P[:, 2] <= z0 + tol) | (outline & (P[:, 2] <= z0 + d))
        S = P[support, :2]
        if len(S) >= 3:
            try:
                if Delaunay(S).find_simplex(com_world[:2][None])[0] >= 0:
                    return float(d)
            except Exception:  # degenerate (collinear) supports
                pass
    return float(max(min_depth, height))


def _manifold(mesh: trimesh.Trimesh) -> mf.Manifold:
    return mf.Manifold(
        mf.Mesh(
            vert_properties=np.asarray(mesh.vertices, np.float32),
            tri_verts=np.asarray(mesh.faces, np.uint32),
        )
    )


def _box(lo: NDArray, hi: NDArray) -> mf.Manifold:
    return mf.Manifold.cube(list(map(float, hi - lo))).translate(list(map(float, lo)))


def finger_sweeps(
    robot: Robot, T_world_tcp: Mat4, aperture: float, buffer: float, up: float
) -> list[mf.Manifold]:
    """Hand and finger bounding boxes at the release width, inflated, swept up along the
    vertical approach: the room the pickup motion needs."""
    out = []
    for _, geom, T in robot.gripper_geometry_in_tcp(aperture):
        geom.computeLocalAABB()
        lo = np.asarray(geom.aabb_local.min_) - buffer
        hi = np.asarray(geom.aabb_local.max_) + buffer
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        W = T_world_tcp @ T
        pts = corners @ W[:3, :3].T + W[:3, 3]
        pts = np.vstack([pts, pts + np.array([0.0, 0.0, up])])
        out.append(mf.Manifold.hull_points([tuple(map(float, p)) for p in pts]))
    return out


# --- the whole design --------------------------------------------------------------------


def design_fixture(
    assembly: Assembly,
    workcell: Workcell,
    order: list[str],
    grasps: dict[str, tuple[Mat4, float]],
    config: FixtureConfig | None = None,
) -> FixtureResult:
    """Fixture for parts picked in ``order`` with ``grasps[part] = (T_part_tcp, aperture)``."""
    c = config or FixtureConfig()
    t0 = time.perf_counter()
    layout = plan_layout(assembly, workcell, order, grasps, c)
    mesh = mold(assembly, workcell.robot("assemble"), order, layout, c)
    clear = gripper_clearance(workcell, layout.placements, mesh)
    stats = {"seconds": time.perf_counter() - t0, **layout.stats, "gripper_clear_of_fixture": clear}
    return replace(layout, mesh=mesh, stats=stats)


def _footprints(
    assembly: Assembly, order: list[str], grasps: dict[str, tuple[Mat4, float]], yaw_steps: int
) -> tuple[dict[str, Mat4], dict[str, tuple[NDArray, NDArray]]]:
    """Per part its pickup rotation and the (min, max) corners of its rotated vertices."""
    rot: dict[str, Mat4] = {}
    foot: dict[str, tuple[NDArray, NDArray]] = {}
    for p in order:
        R, _ = pickup_rotation(assembly, p, grasps[p][0], yaw_steps)
        rot[p] = R
        V = np.asarray(assembly.part(p).mesh.vertices) @ R[:3, :3].T
        foot[p] = (V.min(0), V.max(0))
    return rot, foot


def _lifts(
    robot: Robot,
    order: list[str],
    grasps: dict[str, tuple[Mat4, float]],
    rot: dict[str, Mat4],
    foot: dict[str, tuple[NDArray, NDArray]],
    c: FixtureConfig,
) -> dict[str, float]:
    """How far each part is raised so that its pickup fingers clear the table (the mold
    below them is cut away by the finger sweeps)."""
    lift: dict[str, float] = {}
    for p in order:
        T_part = make_pose(rot[p][:3, :3], (0.0, 0.0, -float(foot[p][0][2])))
        T_tcp = T_part @ grasps[p][0]
        z_grip = min(
            gripper_lowest_z(robot, T_tcp, ap) for ap in (grasps[p][1], grasps[p][1] * 1.1)
        )
        lift[p] = max(0.0, c.table_clearance_m - c.base_m - z_grip)
    return lift


def plan_layout(
    assembly: Assembly,
    workcell: Workcell,
    order: list[str],
    grasps: dict[str, tuple[Mat4, float]],
    c: FixtureConfig,
) -> FixtureResult:
    """Pack the footprints (MaxRects, then CP-SAT) and grow the rectangles of parts whose
    pickup gripper hits a part still on the board, until none does. The result has no mesh
    yet (:func:`mold` makes it); its stats hold the rounds, growth and lift per part."""
    robot = workcell.robot("assemble")
    region = workcell.fixture_region
    max_w = int((region.x_range_m[1] - region.x_range_m[0]) * 1000) // PITCH_MM * PITCH_MM
    max_h = int((region.y_range_m[1] - region.y_range_m[0]) * 1000) // PITCH_MM * PITCH_MM
    rot, foot = _footprints(assembly, order, grasps, c.yaw_steps)
    lift = _lifts(robot, order, grasps, rot, foot, c)
    grow = dict.fromkeys(order, 0.0)
    checker = CollisionChecker({"finger": c.finger_buffer_m, "hand": 0.005, "part": 0.0})
    group = BodyGroup(
        order, ["part"] * len(order), [assembly.part(p).collision_geometry for p in order]
    )
    for rounds in range(1, c.max_rounds + 1):
        sizes = [
            (
                int(np.ceil((foot[p][1][0] - foot[p][0][0] + c.gap_m + grow[p]) * 1000)),
                int(np.ceil((foot[p][1][1] - foot[p][0][1] + c.gap_m + grow[p]) * 1000)),
            )
            for p in order
        ]
        mr = pack_maxrects(sizes, max_w, max_h)
        if mr is None:
            raise FixtureError(
                f"the {len(order)} footprints (plus gaps) do not fit the fixture region "
                f"{max_w} × {max_h} mm.",
                "Enlarge the workcell's fixture_region or reduce gap_m.",
            )
        W, H, pos = pack_cpsat(sizes, max_w, max_h, mr, c.cpsat_time_s) or mr
        T_board = make_pose(
            translation=(
                (region.x_range_m[0] + region.x_range_m[1]) / 2 - W / 2000,
                region.y_range_m[0],
                workcell.table.top_z_m,
            )
        )
        placements: dict[str, Placement] = {}
        for p, (x, y), (w, h) in zip(order, pos, sizes, strict=True):
            lo, hi = foot[p]
            centre = np.array([(x + w / 2) / 1000, (y + h / 2) / 1000, 0.0])
            t = (
                T_board[:3, 3]
                + centre
                - np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2] - c.base_m - lift[p]])
            )
            T_world_part = make_pose(rot[p][:3, :3], t)
            T_world_tcp = T_world_part @ grasps[p][0]
            placements[p] = Placement(p, T_world_part, T_world_tcp, grasps[p][1], (x, y, w, h), 0.0)
        hit = _pickups_hitting_neighbours(robot, order, placements, group, checker, c)
        for p in hit:
            grow[p] += c.grow_m
        if not hit:
            stats = {"rounds": rounds, "grown_m": grow, "lift_m": lift}
            return FixtureResult(placements, (W, H), T_board, mr[0] * mr[1], W * H, None, stats)
    raise FixtureError(
        f"the pickup gripper still hits neighbouring parts after {c.max_rounds} rounds.",
        "Enlarge gap_m or the fixture region.",
    )


def _pickups_hitting_neighbours(
    robot: Robot,
    order: list[str],
    placements: dict[str, Placement],
    group: BodyGroup,
    checker: CollisionChecker,
    c: FixtureConfig,
) -> list[str]:
    """The parts whose pickup gripper hits a part still on the board: checked along the
    vertical approach up to the first such part, then at the pickup pose only (the next
    round, with the first one's rectangle grown, checks everything again)."""
    poses = np.stack([placements[p].T_world_part for p in order])
    hit: list[str] = []
    for i, p in enumerate(order):
        later = order[i + 1 :]
        if not later:
            continue
        sub = BodyGroup(
            later, ["part"] * len(later), [group.geometries[group.index(q)] for q in later]
        )
        sub_poses = poses[[order.index(q) for q in later]]
        pl = placements[p]
        for dz in (0.0,) if hit else (0.0, 0.02, 0.05, c.approach_m):
            T = make_pose(translation=(0, 0, dz)) @ pl.T_world_tcp
            apertures = (pl.aperture_m, pl.aperture_m * 1.05)
            if any(checker.gripper_vs_bodies(robot, T, ap, sub, sub_poses) for ap in apertures):
                hit.append(p)
                break
    return hit


def mold(
    assembly: Assembly, robot: Robot, order: list[str], layout: FixtureResult, c: FixtureConfig
) -> trimesh.Trimesh:
    """The mold (metres, world frame): base plate, a pad per part cut to its stable pocket
    depth (set on the placements), finger cavities and four countersunk holes."""
    T_board = layout.T_world_board
    W, H = layout.board_mm
    pieces = []
    cavities = []
    for p in order:
        pl = layout.placements[p]
        S = surface_samples(assembly.part(p).mesh, 3000, seed=c.seed + 5)
        Sw = S @ pl.T_world_part[:3, :3].T + pl.T_world_part[:3, 3]
        com = pl.T_world_part[:3, :3] @ assembly.part(p).mass.com_m + pl.T_world_part[:3, 3]
        pl.depth_m = stable_depth(Sw, com, c.min_depth_m)
        x, y, w, h = pl.rect_mm
        # pads 0.05 mm inside their rectangles: neighbours never share an edge or a corner
        # (which would make the union non-manifold there)
        inset = np.array([5e-5, 5e-5, 0.0])
        lo = T_board[:3, 3] + np.array([x / 1000, y / 1000, 0.0]) + inset
        hi = (
            lo
            - 2 * inset
            + np.array([w / 1000, h / 1000, c.base_m + layout.stats["lift_m"][p] + pl.depth_m])
        )
        pieces.append(_box(lo, hi))
        cavities += _pocket_cavities(assembly, robot, pl, c)
    base = _box(T_board[:3, 3], T_board[:3, 3] + np.array([W / 1000, H / 1000, c.base_m]))
    solid = mf.Manifold.batch_boolean([base, *pieces], mf.OpType.Add)
    holes = _mounting_holes(T_board, W, H, c)
    solid = mf.Manifold.batch_boolean([solid, *cavities, *holes], mf.OpType.Subtract)
    out = solid.to_mesh()
    return trimesh.Trimesh(
        np.asarray(out.vert_properties)[:, :3], np.asarray(out.tri_verts), process=True
    )


def _pocket_cavities(
    assembly: Assembly, robot: Robot, pl: Placement, c: FixtureConfig
) -> list[mf.Manifold]:
    """The part's silhouette from its lowest point up, and the room of its pickup fingers
    (closing on it and releasing it)."""
    part_m = _manifold(assembly.part(pl.part).mesh.copy().apply_transform(pl.T_world_part))
    # the lowest point of a mesh is a vertex (samples can miss a thin protrusion, which
    # would then sink into the pad below the cavity)
    V_w = np.asarray(assembly.part(pl.part).mesh.vertices) @ pl.T_world_part[:3, :3].T
    z_floor = float((V_w + pl.T_world_part[:3, 3])[:, 2].min())
    # simplify (10 µm): projections can carry degenerate sliver contours, which act as
    # holes and leave a thin wall of material standing inside the part
    shadow = part_m.project().simplify(1e-5)
    out = [mf.Manifold.extrude(shadow, 1.0).translate([0.0, 0.0, z_floor])]
    for ap in (pl.aperture_m, pl.aperture_m * 1.1):
        out += finger_sweeps(robot, pl.T_world_tcp, ap, c.finger_buffer_m, 1.0)
    return out


def _mounting_holes(T_board: Mat4, W: int, H: int, c: FixtureConfig) -> list[mf.Manifold]:
    """Four countersunk holes for M6 screws, half a pitch in from each corner."""
    holes = []
    sink_h = c.countersink_radius_m - c.hole_radius_m  # 45° countersink
    for cx in (PITCH_MM / 2, W - PITCH_MM / 2):
        for cy in (PITCH_MM / 2, H - PITCH_MM / 2):
            at = T_board[:3, 3] + np.array([cx / 1000, cy / 1000, -0.001])
            holes.append(
                mf.Manifold.cylinder(1.0, c.hole_radius_m, circular_segments=32).translate(list(at))
            )
            cone = mf.Manifold.cylinder(
                sink_h + 1e-4, c.hole_radius_m, c.countersink_radius_m + 1e-4, circular_segments=32
            )
            holes.append(cone.translate([at[0], at[1], T_board[2, 3] + c.base_m - sink_h]))
    return holes


def gripper_clearance(
    workcell: Workcell, placements: dict[str, Placement], mesh: trimesh.Trimesh
) -> dict[str, bool]:
    """Per part: the gripper at its pickup (grasp and release widths) clears the mold and
    the table."""
    robot = workcell.robot("assemble")
    fixture = BodyGroup(["fixture"], ["fixture"], [bvh_from_mesh(mesh.vertices, mesh.faces)])
    exact = CollisionChecker({})
    table = BodyGroup.boxes({"table": ("table", workcell.table.size_m)})
    return {
        p: not any(
            exact.gripper_vs_bodies(robot, pl.T_world_tcp, ap, fixture, np.eye(4)[None])
            or exact.gripper_vs_bodies(
                robot, pl.T_world_tcp, ap, table, workcell.table.T_world_table[None]
            )
            for ap in (pl.aperture_m, pl.aperture_m * 1.1)
        )
        for p, pl in placements.items()
    }
