"""Grasp-oriented pickup fixture (App. C.4): pickup poses, packing, mold, STL.

1. Pickup poses of each part: the planned assembling grasp with the gripper approaching
   straight down (the part-gripper transform is kept, so no regrasp), at ``yaw_steps``
   yaws about the vertical; the part's lowest point on the fixture's base.
2. Layout: per part and yaw, its footprint rectangle (xy extent + gap) and the rectangle
   its pickup gripper sweeps below the top of each other part (or of its pad, for parts
   picked before it). CP-SAT chooses a yaw and a place per part on a 1 mm grid: footprints
   disjoint (``add_no_overlap_2d``), each gripper room clear of the footprints it would
   hit, board sides on the 25 mm optical-board pitch, minimal area, warm-started from
   MaxRects on the union rectangles. An exact check confirms the pickups are clear.
   Where an arm (or the part it carries) would touch a waiting part at another part's
   insertion, the layout is made again with the shadows of the arms' bodies kept out.
3. Mold (manifold3d): a base plate, a pad per part with the room above the part's lower
   envelope cut out (a floor that fits the part's underside, walls along its silhouette)
   to the minimal depth at which its centre of mass projects inside the hull of the floor
   that carries it (walls only push sideways; the finger cavities take floor away),
   finger cavities swept along the vertical approach, four countersunk mounting holes.
"""

from __future__ import annotations

import time
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import manifold3d as mf
import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.ndimage import grey_erosion
from scipy.spatial import ConvexHull

from assemblyopt.assembly import Assembly
from assemblyopt.coal_utils import bvh_from_mesh
from assemblyopt.collision import BodyGroup, CollisionChecker
from assemblyopt.errors import AssemblyOptError
from assemblyopt.geometry import Mat4, grid_envelope, make_pose, rot_z
from assemblyopt.robots import Robot
from assemblyopt.workcell import Workcell

PITCH_MM = 25
#: clearance of the pickup gripper's hand from the parts on the board, metres
HAND_BUFFER_M = 0.005


class FixtureError(AssemblyOptError):
    """The fixture cannot be made (does not fit the workcell's fixture region, ...)."""


@dataclass(frozen=True)
class FixtureConfig:
    """Dimensions in metres unless the name says mm."""

    gap_m: float = 0.02
    base_m: float = 0.005
    min_depth_m: float = 0.003
    #: a part stands in its pocket when its centre of mass is this far inside the hull
    #: of the floor that carries it
    support_margin_m: float = 0.001
    #: grid of the pocket floors fitted to the parts' undersides
    floor_cell_m: float = 0.0005
    finger_buffer_m: float = 0.0025
    #: the pickup gripper's lowest point stays this far above the table top
    table_clearance_m: float = 0.005
    approach_m: float = 0.10
    #: pickup yaws tried per part, evenly over a half turn
    yaw_steps: int = 12
    #: of those, the yaws whose footprint and gripper room take least space, per part
    pickup_options: int = 4
    #: CP-SAT's budget in its deterministic time units (here about 6 s of wall time each)
    cpsat_time_s: float = 1.0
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
    #: the pickup yaw, in steps of half a turn / yaw_steps
    yaw_index: int = 0
    #: how far the part is raised above the base so that its pickup fingers clear the table
    lift_m: float = 0.0


@dataclass(frozen=True)
class StepArms:
    """Where the arms are while one part is inserted (its index in the pick order): per
    configuration the arm's role, joint vector and jaw opening (m), and the world poses of
    the part the assembling arm carries there."""

    configs: tuple[tuple[str, NDArray, float], ...]
    carried: str | None = None
    T_world_carried: tuple[Mat4, ...] = ()


def step_arm_boxes(
    workcell: Workcell, assembly: Assembly, arms: StepArms, pad_m: float
) -> list[NDArray]:
    """Corners (8 × 3, world) of every arm body's local box at each configuration of
    ``arms``, and of the carried part's, inflated by ``pad_m``."""
    boxes: list[NDArray] = []
    for role, q, aperture in arms.configs:
        robot = workcell.robot(role)
        objs = robot.geometry.geometryObjects
        for o, T in zip(objs, robot.geometry_placements(q, aperture), strict=True):
            boxes.append(_box_corners(o.geometry, T, pad_m))
    if arms.carried is not None:
        geom = assembly.part(arms.carried).collision_geometry
        boxes += [_box_corners(geom, T, pad_m) for T in arms.T_world_carried]
    return boxes


@dataclass
class FixtureResult:
    placements: dict[str, Placement]
    board_mm: tuple[int, int]
    T_world_board: Mat4
    #: None where that packer found no layout
    maxrects_area_mm2: int | None
    cpsat_area_mm2: int | None
    #: the mold, metres, world frame (None for a layout not yet molded)
    mesh: trimesh.Trimesh | None
    stats: dict[str, Any] = field(default_factory=dict)


# --- pickup poses ------------------------------------------------------------------------

#: a rectangle on the board, mm, as (x0, y0, x1, y1)
Rect = tuple[int, int, int, int]


@dataclass(frozen=True)
class PickupOption:
    """One way a part can sit on the board with its planned grasp: the gripper approaches
    straight down, yawed about the vertical by ``yaw_index`` steps of the half turn.

    ``T_local_part`` places the part with the TCP on the vertical through the origin and
    the part's lowest point at z = 0; ``foot_mm`` is its footprint there (with half the
    gap on each side).
    """

    part: str
    yaw_index: int
    yaw_rad: float
    T_local_part: Mat4
    T_local_tcp: Mat4
    foot_mm: Rect


def pickup_options(
    assembly: Assembly, part: str, T_part_tcp: Mat4, yaw_steps: int, gap_m: float
) -> list[PickupOption]:
    """Every pickup yaw of a part for a top-down pickup with this grasp (TCP z down)."""
    R0 = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # TCP z down
    V = np.asarray(assembly.part(part).mesh.vertices)
    out = []
    for k in range(yaw_steps):
        yaw = float(np.pi * k / yaw_steps)
        T_tcp = make_pose(rot_z(yaw) @ R0)
        T_part = T_tcp @ np.linalg.inv(T_part_tcp)
        P = V @ T_part[:3, :3].T + T_part[:3, 3]
        shift = np.array([0.0, 0.0, -P[:, 2].min()])
        T_part = make_pose(translation=shift) @ T_part
        lo, hi = P.min(0) + shift, P.max(0) + shift
        half = gap_m / 2
        foot = (
            int(np.floor((lo[0] - half) * 1000)),
            int(np.floor((lo[1] - half) * 1000)),
            int(np.ceil((hi[0] + half) * 1000)),
            int(np.ceil((hi[1] + half) * 1000)),
        )
        out.append(PickupOption(part, k, yaw, T_part, make_pose(translation=shift) @ T_tcp, foot))
    return out


#: the 12 edges of a box whose corners are numbered 4 x + 2 y + z (x, y, z in {0, 1})
_BOX_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]


def _box_corners(geom: Any, T: Mat4, pad: float = 0.0) -> NDArray:
    """The 8 corners (numbered 4 x + 2 y + z) of a geometry's local bounding box, inflated
    by ``pad`` and placed by ``T``."""
    geom.computeLocalAABB()
    lo = np.asarray(geom.aabb_local.min_) - pad
    hi = np.asarray(geom.aabb_local.max_) + pad
    C = np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )
    return C @ T[:3, :3].T + T[:3, 3]


def pickup_buffers(c: FixtureConfig) -> dict[str, float]:
    """Clearances of the pickup gripper's finger and hand boxes from the parts, metres:
    the layout's rooms and the exact check after it use the same."""
    return {"finger": c.finger_buffer_m, "hand": HAND_BUFFER_M}


def gripper_boxes(
    robot: Robot, T_tcp: Mat4, apertures: tuple[float, ...], buffers: dict[str, float]
) -> list[NDArray]:
    """Corners of the hand and finger boxes at a pickup (each aperture), inflated by
    ``buffers`` per class."""
    return [
        _box_corners(geom, T_tcp @ T, buffers[robot.body_classes[i]])
        for ap in apertures
        for i, geom, T in robot.gripper_geometry_in_tcp(ap)
    ]


def shadow_below_mm(boxes: list[NDArray], below_z_m: float) -> Rect | None:
    """Bounding rectangle (mm) of the parts of the boxes below ``below_z_m``; None if
    nothing is that low.

    The approach comes straight down, so this covers every height of the approach: what a
    neighbour no taller than ``below_z_m`` must stay out of.
    """
    pts: list[NDArray] = []
    for C in boxes:
        pts += [c for c in C if c[2] <= below_z_m]
        for a, b in _BOX_EDGES:
            za, zb = C[a, 2], C[b, 2]
            if (za - below_z_m) * (zb - below_z_m) < 0:
                pts.append(C[a] + (below_z_m - za) / (zb - za) * (C[b] - C[a]))
    if not pts:
        return None
    P = np.asarray(pts)[:, :2] * 1000
    lo2, hi2 = np.floor(P.min(0)), np.ceil(P.max(0))
    return (int(lo2[0]), int(lo2[1]), int(hi2[0]), int(hi2[1]))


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


@dataclass
class Layout:
    """Where each item sits (the origin of its rectangles, mm) and which option it takes."""

    board_mm: tuple[int, int]
    origins_mm: list[tuple[int, int]]
    choices: list[int]

    @property
    def area_mm2(self) -> int:
        return self.board_mm[0] * self.board_mm[1]


def _union(rects: list[Rect | None]) -> Rect:
    rs = [r for r in rects if r is not None]
    return (
        min(r[0] for r in rs),
        min(r[1] for r in rs),
        max(r[2] for r in rs),
        max(r[3] for r in rs),
    )


def layout_maxrects(
    foot: list[list[Rect]],
    shadows: dict[tuple[int, int], list[Rect | None]],
    max_w: int,
    max_h: int,
) -> Layout | None:
    """A layout that is clear by construction: each item's option of smallest bounding
    rectangle around its footprint and all its shadows, those rectangles packed by
    MaxRects (smallest board area)."""
    choices, boxes = [], []
    for i, options in enumerate(foot):
        best = None
        for k, f in enumerate(options):
            box = _union([f, *(s[k] for (a, _), s in shadows.items() if a == i)])
            area = (box[2] - box[0]) * (box[3] - box[1])
            if best is None or area < best[0]:
                best = (area, k, box)
        assert best is not None
        choices.append(best[1])
        boxes.append(best[2])
    sizes = [(b[2] - b[0], b[3] - b[1]) for b in boxes]
    packed = pack_maxrects(sizes, max_w, max_h)
    if packed is None:
        return None
    W, H, pos = packed
    origins = [(x - b[0], y - b[1]) for (x, y), b in zip(pos, boxes, strict=True)]
    return Layout((W, H), origins, choices)


def layout_cpsat(
    foot: list[list[Rect]],
    shadows: dict[tuple[int, int], list[Rect | None]],
    max_w: int,
    max_h: int,
    hint: Layout | None,
    time_s: float,
    keep_out: dict[int, list[Rect]] | None = None,
    board_x_mm: float = 0.0,
) -> Layout | None:
    """Smallest board (sides on the 25 mm pitch) holding every item, by CP-SAT.

    Item ``i`` takes one of its options ``k``; its footprint ``foot[i][k]`` (mm, relative
    to the item's origin) lies on the board and clear of every other footprint
    (``add_no_overlap_2d``), and its shadow ``shadows[i, j][k]`` (the room its pickup
    gripper needs where item ``j`` stands) clear of item ``j``'s footprint. Item ``j``'s
    footprint is also clear of each rectangle ``keep_out[j]`` (mm, in the frame whose
    x the board's centre keeps at ``board_x_mm``: the board grows both ways in x and
    from 0 in y). One worker and a budget in CP-SAT's deterministic time: the result does
    not depend on the load.
    """
    from ortools.sat.python import cp_model

    m = cp_model.CpModel()
    a = m.new_int_var(1, max_w // PITCH_MM, "a")
    b = m.new_int_var(1, max_h // PITCH_MM, "b")
    W, H = PITCH_MM * a, PITCH_MM * b
    X, Y, use = [], [], []
    fx: list[list[Any]] = []
    fy: list[list[Any]] = []
    span = max(max_w, max_h)
    for i, options in enumerate(foot):
        x = m.new_int_var(-span, 2 * span, f"x{i}")
        y = m.new_int_var(-span, 2 * span, f"y{i}")
        bs = [m.new_bool_var(f"use{i}_{k}") for k in range(len(options))]
        m.add_exactly_one(bs)
        ix, iy = [], []
        for k, (x0, y0, x1, y1) in enumerate(options):
            m.add(x + x0 >= 0).only_enforce_if(bs[k])
            m.add(y + y0 >= 0).only_enforce_if(bs[k])
            m.add(x + x1 <= W).only_enforce_if(bs[k])
            m.add(y + y1 <= H).only_enforce_if(bs[k])
            ix.append(m.new_optional_fixed_size_interval_var(x + x0, x1 - x0, bs[k], f"fx{i}_{k}"))
            iy.append(m.new_optional_fixed_size_interval_var(y + y0, y1 - y0, bs[k], f"fy{i}_{k}"))
        X.append(x)
        Y.append(y)
        use.append(bs)
        fx.append(ix)
        fy.append(iy)
    m.add_no_overlap_2d([v for r in fx for v in r], [v for r in fy for v in r])
    for (i, j), rects in sorted(shadows.items()):
        sx, sy = [], []
        for k, r in enumerate(rects):
            if r is None:
                continue
            x0, y0, x1, y1 = r
            sx.append(m.new_optional_fixed_size_interval_var(X[i] + x0, x1 - x0, use[i][k], ""))
            sy.append(m.new_optional_fixed_size_interval_var(Y[i] + y0, y1 - y0, use[i][k], ""))
        if sx:
            m.add_no_overlap_2d(sx + fx[j], sy + fy[j])
    for j, rects in sorted((keep_out or {}).items()):
        for x0, y0, x1, y1 in rects:
            # board x of world x0: x0 - board_x + W / 2, rounded down (the width rounded up)
            start = m.new_int_var(-4 * span, 4 * span, "")
            c2 = int(np.floor(2 * (x0 - board_x_mm)))
            m.add(2 * start <= c2 + W)
            m.add(2 * start >= c2 + W - 1)
            kx = m.new_fixed_size_interval_var(start, x1 - x0 + 2, "")
            ky = m.new_fixed_size_interval_var(y0, y1 - y0, "")
            m.add_no_overlap_2d([kx, *fx[j]], [ky, *fy[j]])
    area = m.new_int_var(1, (max_w // PITCH_MM) * (max_h // PITCH_MM), "area")
    m.add_multiplication_equality(area, [a, b])
    m.minimize(area)
    if hint is not None:
        m.add_hint(a, hint.board_mm[0] // PITCH_MM)
        m.add_hint(b, hint.board_mm[1] // PITCH_MM)
        for i, ((hx, hy), k) in enumerate(zip(hint.origins_mm, hint.choices, strict=True)):
            m.add_hint(X[i], hx)
            m.add_hint(Y[i], hy)
            for kk, v in enumerate(use[i]):
                m.add_hint(v, int(kk == k))
    solver = cp_model.CpSolver()
    # deterministic: one worker and a limit in CP-SAT's deterministic time (work units,
    # not wall seconds), so the layout does not depend on the machine's load
    solver.parameters.max_deterministic_time = time_s
    solver.parameters.num_workers = 1
    status = solver.solve(m)
    if status not in (cp_model.OPTIMAL, cp_model.FEASIBLE):
        return None
    return Layout(
        (PITCH_MM * solver.value(a), PITCH_MM * solver.value(b)),
        [(solver.value(x), solver.value(y)) for x, y in zip(X, Y, strict=True)],
        [next(k for k, v in enumerate(bs) if solver.value(v)) for bs in use],
    )


# --- depth and mold ----------------------------------------------------------------------


def gripper_lowest_z(robot: Robot, T_world_tcp: Mat4, aperture_m: float) -> float:
    """Lowest world z of the hand and fingers (corners of their local boxes) at a TCP pose."""
    return min(
        float(_box_corners(geom, T_world_tcp @ T_tcp_geom)[:, 2].min())
        for _, geom, T_tcp_geom in robot.gripper_geometry_in_tcp(aperture_m)
    )


def stable_depth(
    floor_points: NDArray,
    com_world: NDArray,
    min_depth: float,
    margin_m: float = 0.0,
    step_m: float = 1e-3,
) -> float:
    """Smallest pocket depth at which the part stands on its pocket's floor.

    ``floor_points``: points of the part's lower envelope that the pocket's conforming
    floor carries (the finger cavities' points left out). At depth d the floor carries the
    points no higher than z_min + d; the part stands when its centre of mass's xy lies at
    least ``margin_m`` inside their convex hull. Walls only push sideways, so they are not
    counted; a part the floor never carries gets a pocket as deep as the part is tall.
    """
    P = np.asarray(floor_points, float)
    z0 = P[:, 2].min()
    height = P[:, 2].max() - z0
    xy1 = np.r_[np.asarray(com_world, float)[:2], 1.0]
    for d in np.arange(min_depth, height + step_m, step_m):
        S = P[P[:, 2] <= z0 + d, :2]
        if len(S) < 3:
            continue
        try:
            eq = ConvexHull(S).equations  # a x + b y + c <= 0 inside, (a, b) unit
        except Exception:  # degenerate (collinear) supports
            continue
        if float(np.max(eq @ xy1)) <= -margin_m:
            return float(d)
    return float(max(min_depth, height))


#: grid phases of the pocket floors (cells), tried in turn until the mold is watertight
_FLOOR_PHASES = (2.3137, 2.6781, 2.1429)


def _lower_envelope(
    mesh: trimesh.Trimesh,
    cell_m: float,
    chunk_pairs: int = 2_000_000,
    phase: float = _FLOOR_PHASES[0],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The part's underside on a grid over its footprint (two cells of border): per grid
    point the lowest height of the mesh above it (nan off the footprint), the first hit of
    a ray cast up from below. Rasterised: each triangle's height at the grid points inside
    its xy projection, the least kept (equal to trimesh's ray casting to 1e-15 m on the
    shared assemblies, 7-35x faster). Returns (xs, ys, heights (len(ys), len(xs)))."""
    lo, hi = np.asarray(mesh.bounds, float)
    nx = int(np.ceil((hi[0] - lo[0]) / cell_m)) + 5
    ny = int(np.ceil((hi[1] - lo[1]) / cell_m)) + 5
    # a grid off the footprint's edges by a fraction of a cell: a grid line on a vertical
    # face of the part (CAD dimensions are round) would make the mould's solids touch
    # along it, which leaves non-manifold edges
    xs = lo[0] + (np.arange(nx) - phase) * cell_m
    ys = lo[1] + (np.arange(ny) - phase) * cell_m
    T = np.asarray(mesh.vertices, float)[np.asarray(mesh.faces)]
    return xs, ys, grid_envelope(T, xs, ys, cell_m, lowest=True, chunk_pairs=chunk_pairs)


def _heightfield_solid(xs: NDArray, ys: NDArray, H: NDArray, z_bottom: float) -> mf.Manifold:
    """A closed solid: the surface z = H on the grid (linear over each half cell) above a
    flat bottom at ``z_bottom`` (below every height)."""
    ny, nx = H.shape
    X, Y = np.meshgrid(xs, ys)
    n = X.size
    idx = np.arange(n).reshape(ny, nx)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = [np.c_[a, b, d], np.c_[a, d, c]]  # top, counter-clockwise seen from above
    faces += [np.c_[a, d, b] + n, np.c_[a, c, d] + n]  # bottom, facing down
    ring = np.r_[idx[0, :], idx[1:, -1], idx[-1, -2::-1], idx[-2:0:-1, 0]]  # anticlockwise
    u, v = ring, np.roll(ring, -1)
    faces += [np.c_[u, v + n, v], np.c_[u, u + n, v + n]]  # sides, facing out
    V = np.vstack(
        [np.c_[X.ravel(), Y.ravel(), H.ravel()], np.c_[X.ravel(), Y.ravel(), np.full(n, z_bottom)]]
    )
    return mf.Manifold(
        mf.Mesh(vert_properties=V.astype(np.float32), tri_verts=np.vstack(faces).astype(np.uint32))
    )


def pocket_floor(
    mesh: trimesh.Trimesh,
    cell_m: float,
    phase: float = _FLOOR_PHASES[0],
    refine: int = 4,
    crease_m: float = 5e-5,
) -> tuple[mf.Manifold, NDArray[np.float64]]:
    """The floor of a part's pocket, fitted to its underside: a solid whose top, linear
    over each half cell, meets the underside at each grid point under the part where the
    underside is planar there, and stays below it everywhere: each grid point is lowered
    by the most any of its triangles rises above the underside at ``refine`` × finer
    samples, and where that is more than ``crease_m`` (an edge, a step or a crease of
    the underside near it) to the lowest point of the underside within one cell, too. Off
    its footprint the floor is 1.7 mm below the part's lowest point. Returns (the solid,
    its top's points under the part). (Lowering every grid point to the lowest within a
    cell, as before, set a floor under a slope of s a cell × s × √2 low: beam's posts lay
    in their pockets on a third of their undersides and tipped 2°.)"""
    xs, ys, Z = _lower_envelope(mesh, cell_m, phase=phase)
    z_floor = float(np.asarray(mesh.vertices)[:, 2].min())
    under = ~np.isnan(Z)
    H = np.where(under, Z, z_floor - 1.7e-3)
    # the underside at the finer samples of every cell: (cell rows, cell cols, r+1, r+1)
    r = refine
    fx = xs[0] + np.arange((len(xs) - 1) * r + 1) * (cell_m / r)
    fy = ys[0] + np.arange((len(ys) - 1) * r + 1) * (cell_m / r)
    T = np.asarray(mesh.vertices, float)[np.asarray(mesh.faces)]
    U = grid_envelope(T, fx, fy, cell_m / r, lowest=True)
    Uc = np.lib.stride_tricks.sliding_window_view(U, (r + 1, r + 1))[::r, ::r]
    t = np.arange(r + 1) / r
    u, v = t[None, :], t[:, None]  # along x (columns), along y (rows)
    a, b = H[:-1, :-1, None, None], H[:-1, 1:, None, None]
    c, d = H[1:, :-1, None, None], H[1:, 1:, None, None]
    # the two triangles of a cell: (a, b, d) where v <= u, (a, d, c) where v >= u
    excess_abd = np.where(v <= u, a + u * (b - a) + v * (d - b) - Uc, -np.inf)
    excess_adc = np.where(v >= u, a + v * (c - a) + u * (d - c) - Uc, -np.inf)
    e1 = np.nan_to_num(excess_abd, nan=-np.inf).max((2, 3)).clip(0.0)
    e2 = np.nan_to_num(excess_adc, nan=-np.inf).max((2, 3)).clip(0.0)
    drop = np.zeros_like(H)
    np.maximum(drop[:-1, :-1], np.maximum(e1, e2), out=drop[:-1, :-1])  # a
    np.maximum(drop[:-1, 1:], e1, out=drop[:-1, 1:])  # b
    np.maximum(drop[1:, 1:], np.maximum(e1, e2), out=drop[1:, 1:])  # d
    np.maximum(drop[1:, :-1], e2, out=drop[1:, :-1])  # c
    eroded = grey_erosion(np.where(under, Z, np.inf), size=(3, 3))
    H = np.where(drop > crease_m, np.minimum(H - drop, np.where(under, eroded, H)), H - drop)
    X, Y = np.meshgrid(xs, ys)
    points = np.c_[X[under], Y[under], H[under]]
    return _heightfield_solid(xs, ys, H, z_floor - 3e-3), points


def outside(points: NDArray, removed: Collection[NDArray]) -> NDArray[np.bool_]:
    """Which points lie outside every convex region of ``removed`` (hull equations,
    ``A x + b <= 0`` inside)."""
    keep = np.ones(len(points), bool)
    for eq in removed:
        keep &= np.max(points @ eq[:, :3].T + eq[:, 3], axis=1) > 1e-6
    return keep


def _manifold(mesh: trimesh.Trimesh) -> mf.Manifold:
    return mf.Manifold(
        mf.Mesh(
            vert_properties=np.asarray(mesh.vertices, np.float32),
            tri_verts=np.asarray(mesh.faces, np.uint32),
        )
    )


def _box(lo: NDArray, hi: NDArray) -> mf.Manifold:
    return mf.Manifold.cube(list(map(float, hi - lo))).translate(list(map(float, lo)))


def finger_sweep_points(
    robot: Robot, T_world_tcp: Mat4, aperture: float, buffer: float, up: float
) -> list[NDArray]:
    """Per hand and finger box at this width, inflated by ``buffer``: its corners and
    the same raised by ``up`` (16 points whose hull is the box swept up)."""
    out = []
    for _, geom, T in robot.gripper_geometry_in_tcp(aperture):
        pts = _box_corners(geom, T_world_tcp @ T, buffer)
        out.append(np.vstack([pts, pts + np.array([0.0, 0.0, up])]))
    return out


def finger_sweeps(
    robot: Robot, T_world_tcp: Mat4, aperture: float, buffer: float, up: float
) -> list[mf.Manifold]:
    """Hand and finger bounding boxes at the release width, inflated, swept up along the
    vertical approach: the room the pickup motion needs."""
    return [
        mf.Manifold.hull_points(pts.tolist())
        for pts in finger_sweep_points(robot, T_world_tcp, aperture, buffer, up)
    ]


# --- the whole design --------------------------------------------------------------------


def design_fixture(
    assembly: Assembly,
    workcell: Workcell,
    order: list[str],
    grasps: dict[str, tuple[Mat4, float]],
    config: FixtureConfig | None = None,
    excluded_pickups: Collection[tuple[str, int]] = (),
    arms: Sequence[StepArms] = (),
) -> FixtureResult:
    """Fixture for parts picked in ``order`` with ``grasps[part] = (T_part_tcp, aperture)``;
    ``excluded_pickups`` lists (part, yaw index) pickup poses not to use; ``arms`` where
    the arms are at each insertion (see :func:`plan_layout`)."""
    c = config or FixtureConfig()
    t0 = time.perf_counter()
    layout = plan_layout(assembly, workcell, order, grasps, c, excluded_pickups, arms)
    mesh = mold(assembly, workcell.robot("assemble"), order, layout, c)
    clear = gripper_clearance(workcell, layout.placements, mesh)
    stats = {"seconds": time.perf_counter() - t0, **layout.stats, "gripper_clear_of_fixture": clear}
    return replace(layout, mesh=mesh, stats=stats)


def _region_mm(workcell: Workcell) -> tuple[int, int]:
    region = workcell.fixture_region
    max_w = int((region.x_range_m[1] - region.x_range_m[0]) * 1000) // PITCH_MM * PITCH_MM
    max_h = int((region.y_range_m[1] - region.y_range_m[0]) * 1000) // PITCH_MM * PITCH_MM
    return max_w, max_h


def _part_levels(
    assembly: Assembly, robot: Robot, opt: PickupOption, aperture_m: float, c: FixtureConfig
) -> tuple[float, float, float]:
    """(lift, pocket depth, height) of a part, metres: how far it is raised so that its
    pickup fingers clear the table (the mold below them is cut away by the finger sweeps),
    the smallest pocket depth in which it stands, and its height. A turn about the
    vertical changes none of them, so any of its pickup options gives them."""
    z_grip = min(
        gripper_lowest_z(robot, opt.T_local_tcp, ap) for ap in (aperture_m, aperture_m * 1.1)
    )
    lift = max(0.0, c.table_clearance_m - c.base_m - z_grip)
    part = assembly.part(opt.part)
    R, t = opt.T_local_part[:3, :3], opt.T_local_part[:3, 3]
    posed = part.mesh.copy().apply_transform(opt.T_local_part)
    height = float(posed.vertices[:, 2].max())
    fingers = [
        ConvexHull(pts).equations
        for ap in (aperture_m, aperture_m * 1.1)
        for pts in finger_sweep_points(robot, opt.T_local_tcp, ap, c.finger_buffer_m, 1.0)
    ]
    _, floor = pocket_floor(posed, c.floor_cell_m)
    floor = floor[outside(floor, fingers)]
    com = R @ part.mass.com_m + t
    depth = stable_depth(floor, com, c.min_depth_m, c.support_margin_m) if len(floor) else height
    return lift, depth, height


def plan_layout(
    assembly: Assembly,
    workcell: Workcell,
    order: list[str],
    grasps: dict[str, tuple[Mat4, float]],
    c: FixtureConfig,
    excluded_pickups: Collection[tuple[str, int]] = (),
    arms: Sequence[StepArms] = (),
) -> FixtureResult:
    """Each part's pickup yaw and place on the smallest board, with the room its pickup
    gripper needs clear of the parts still on the board and of the pads of those already
    picked (whose finger cavities would cut them): MaxRects on those rooms for a start,
    then CP-SAT over the yaws and places. The result has no mesh yet (:func:`mold` makes
    it); its stats hold each part's yaw, lift and options.

    ``arms[i]``, if given, says where the arms are while ``order[i]`` is inserted: every
    other part's footprint then keeps out of the shadow of each arm body (and of the
    carried part) below that part's top, or its pad's for a part picked already
    (:func:`arm_keep_outs`) when, in the smallest layout, one of them touches a part
    still waiting there (exact check): CP-SAT lays out again with those rectangles. If
    no layout keeps out, the smallest is kept and the motion stage's feedback moves what
    it must; stats name the parts left in the way.
    """
    robot = workcell.robot("assemble")
    max_w, max_h = _region_mm(workcell)
    excluded = set(excluded_pickups)
    opts: dict[str, list[PickupOption]] = {}
    for p in order:
        opts[p] = [
            o
            for o in pickup_options(assembly, p, grasps[p][0], c.yaw_steps, c.gap_m)
            if (p, o.yaw_index) not in excluded
        ]
        if not opts[p]:
            raise FixtureError(
                f"every pickup pose of part {p!r} with its planned grasp is excluded.",
                "Re-plan the sequence with another assembling grasp for it.",
            )
    levels = {p: _part_levels(assembly, robot, opts[p][0], grasps[p][1], c) for p in order}
    buffers = pickup_buffers(c)
    rooms: dict[tuple[str, int], dict[int, Rect | None]] = {}
    for i, p in enumerate(order):
        apertures = (grasps[p][1], grasps[p][1] * 1.1)
        for o in opts[p]:
            boxes = gripper_boxes(robot, o.T_local_tcp, apertures, buffers)
            rooms[p, o.yaw_index] = {}
            for j, q in enumerate(order):
                if j == i:
                    continue
                lift_q, depth_q, height_q = levels[q]
                # still on the board: the part itself; picked already: its pad
                top = lift_q + (height_q if j > i else depth_q)
                rooms[p, o.yaw_index][j] = shadow_below_mm(boxes, top - levels[p][0] + 1e-3)

    def room_area(o: PickupOption) -> int:
        r = _union([o.foot_mm, *rooms[o.part, o.yaw_index].values()])
        return (r[2] - r[0]) * (r[3] - r[1])

    # the pickup yaws that need the least room, for a small model
    for p in order:
        opts[p] = sorted(opts[p], key=lambda o: (room_area(o), o.yaw_index))[: c.pickup_options]
    foot = [[o.foot_mm for o in opts[p]] for p in order]
    shadows = {
        (i, j): [rooms[p, o.yaw_index][j] for o in opts[p]]
        for i, p in enumerate(order)
        for j in range(len(order))
        if j != i
    }
    region = workcell.fixture_region
    board_x_mm = 1000 * (region.x_range_m[0] + region.x_range_m[1]) / 2
    mr = layout_maxrects(foot, shadows, max_w, max_h)
    cp = layout_cpsat(foot, shadows, max_w, max_h, mr, c.cpsat_time_s)
    best = cp if cp is not None and (mr is None or cp.area_mm2 <= mr.area_mm2) else mr
    if best is None:
        raise _does_not_fit(order, foot, shadows, max_w, max_h)

    def place(layout: Layout) -> tuple[Mat4, dict[str, Placement]]:
        W = layout.board_mm[0]
        T_board = make_pose(
            translation=(board_x_mm / 1000 - W / 2000, region.y_range_m[0], workcell.table.top_z_m)
        )
        placements: dict[str, Placement] = {}
        for p, (X, Y), k in zip(order, layout.origins_mm, layout.choices, strict=True):
            o = opts[p][k]
            lift, depth, _ = levels[p]
            T = make_pose(
                translation=T_board[:3, 3] + np.array([X / 1000, Y / 1000, c.base_m + lift])
            )
            x0, y0, x1, y1 = o.foot_mm
            placements[p] = Placement(
                p,
                T @ o.T_local_part,
                T @ o.T_local_tcp,
                grasps[p][1],
                (X + x0, Y + y0, x1 - x0, y1 - y0),
                depth,
                o.yaw_index,
                lift,
            )
        return T_board, placements

    T_board, placements = place(best)
    in_the_way = _arms_hitting_parts(workcell, assembly, order, arms, placements)
    keep: dict[int, list[Rect]] = {}
    if in_the_way:  # a part stands where an arm will be: lay out again, keeping out
        keep = arm_keep_outs(workcell, assembly, order, arms, levels, c)
        again = layout_cpsat(foot, shadows, max_w, max_h, best, c.cpsat_time_s, keep, board_x_mm)
        if again is not None:
            best = cp = again
            T_board, placements = place(best)
            in_the_way = _arms_hitting_parts(workcell, assembly, order, arms, placements)
    hit = _pickups_hitting_neighbours(robot, order, placements, assembly, c)
    if hit:  # the rectangles bound the geometry, so this is a defect, not an input problem
        raise FixtureError(
            f"internal: the pickup gripper of {hit} hits a neighbouring part in a layout "
            "whose rectangles are clear.",
            "Report this with the assembly; meanwhile raise gap_m.",
        )
    stats = {
        "pickup_yaw_deg": {
            p: round(float(np.degrees(opts[p][k].yaw_rad)), 3)
            for p, k in zip(order, best.choices, strict=True)
        },
        "pickup_options": {p: len(opts[p]) for p in order},
        "layout_solver": "cpsat" if best is cp else "maxrects",
        "arm_keep_outs": sum(len(v) for v in keep.values()),
        "parts_in_the_arms_way": [list(x) for x in in_the_way],
        "lift_m": {p: levels[p][0] for p in order},
    }
    return FixtureResult(
        placements,
        best.board_mm,
        T_board,
        None if mr is None else mr.area_mm2,
        None if cp is None else cp.area_mm2,
        None,
        stats,
    )


def arm_keep_outs(
    workcell: Workcell,
    assembly: Assembly,
    order: list[str],
    arms: Sequence[StepArms],
    levels: dict[str, tuple[float, float, float]],
    c: FixtureConfig,
) -> dict[int, list[Rect]]:
    """Per part index ``j`` in ``order``, the rectangles (mm, world x and y from the
    fixture region's near side) its footprint must stay out of: while ``order[i]`` is
    inserted (``arms[i]``), the shadow of each arm body and of the carried part below
    the top of part ``j`` if it still waits on the board, or of its pad if it was
    picked already (boxes inflated by the hand buffer). Shadows outside the fixture
    region are left out."""
    region = workcell.fixture_region
    x_lo, x_hi = (1000 * v for v in region.x_range_m)
    y0 = 1000 * region.y_range_m[0]
    y_hi = 1000 * region.y_range_m[1]
    board_z = workcell.table.top_z_m + c.base_m
    out: dict[int, list[Rect]] = {}
    for i, step in enumerate(arms):
        boxes = step_arm_boxes(workcell, assembly, step, HAND_BUFFER_M)
        for j, q in enumerate(order):
            if j == i:
                continue
            lift, depth, height = levels[q]
            top = board_z + lift + (height if j > i else depth) + 1e-3
            for C in boxes:
                r = shadow_below_mm([C], top)
                if r is None or r[2] < x_lo or r[0] > x_hi or r[3] < y0 or r[1] > y_hi:
                    continue
                out.setdefault(j, []).append(
                    (r[0], int(np.floor(r[1] - y0)), r[2], int(np.ceil(r[3] - y0)))
                )
    return {j: sorted(set(v)) for j, v in out.items()}


def _arms_hitting_parts(
    workcell: Workcell,
    assembly: Assembly,
    order: list[str],
    arms: Sequence[StepArms],
    placements: dict[str, Placement],
) -> list[tuple[str, str]]:
    """(inserted part, part on the board) where an arm body or the carried part, at a
    configuration of ``arms`` for that insertion, touches a part still waiting on the
    board (exact, no buffer: the motion stage's last resort)."""
    checker = CollisionChecker({})
    out = []
    for i, step in enumerate(arms):
        waiting = order[i + 1 :]
        if not waiting:
            continue
        parts = BodyGroup.of_class(
            "part", {q: assembly.part(q).collision_geometry for q in waiting}
        )
        poses = np.stack([placements[q].T_world_part for q in waiting])
        hits: set[str] = set()
        for role, q, aperture in step.configs:
            robot = workcell.robot(role)
            P = checker.robot_poses(robot, q, aperture)
            found = checker.group_vs_group(checker.robot_group(robot), P, parts, poses)
            hits |= {h.b for h in found}
        if step.carried is not None and step.T_world_carried:
            body = BodyGroup.of_class(
                "part", {step.carried: assembly.part(step.carried).collision_geometry}
            )
            for T in step.T_world_carried:
                hits |= {h.b for h in checker.group_vs_group(body, T[None], parts, poses)}
        out += [(order[i], q) for q in waiting if q in hits]
    return out


def _does_not_fit(
    order: list[str],
    foot: list[list[Rect]],
    shadows: dict[tuple[int, int], list[Rect | None]],
    max_w: int,
    max_h: int,
) -> FixtureError:
    """Why the parts do not fit the region, by how much, and the ways out."""
    need = sum(min((r[2] - r[0]) * (r[3] - r[1]) for r in options) for options in foot)
    have = max_w * max_h
    deep = layout_maxrects(foot, shadows, max_w, 100 * max(max_w, max_h, PITCH_MM))
    wide = layout_maxrects(foot, shadows, 100 * max(max_w, max_h, PITCH_MM), max_h)
    sizes = [f"{L.board_mm[0]} × {L.board_mm[1]} mm" for L in (deep, wide) if L is not None]
    if need > have:
        why = (
            f"the {len(order)} parts need at least {need / 100:.0f} cm² of board (their "
            f"footprints with gap_m) and the fixture region holds {have / 100:.0f} cm² "
            f"({max_w} × {max_h} mm)"
        )
    else:
        why = (
            f"the {len(order)} parts' footprints ({need / 100:.0f} cm²) fit the fixture "
            f"region's {have / 100:.0f} cm² ({max_w} × {max_h} mm) by area, but not with the "
            "room their pickup gripper needs beside the parts still on the board"
        )
    return FixtureError(
        f"{why}.",
        "Enlarge the workcell's fixture_region within both arms' reach"
        + (f" (a layout that keeps every pickup clear needs {' or '.join(sizes)})" if sizes else "")
        + ", reduce gap_m, or split the parts over a second board.",
    )


def _pickups_hitting_neighbours(
    robot: Robot,
    order: list[str],
    placements: dict[str, Placement],
    assembly: Assembly,
    c: FixtureConfig,
) -> list[str]:
    """The parts whose pickup gripper hits a part still on the board, along the vertical
    approach (exact check, the fixture's buffers)."""
    checker = CollisionChecker({**pickup_buffers(c), "part": 0.0})
    poses = {p: placements[p].T_world_part for p in order}
    hit: list[str] = []
    for i, p in enumerate(order):
        later = order[i + 1 :]
        if not later:
            continue
        sub = BodyGroup.of_class("part", {q: assembly.part(q).collision_geometry for q in later})
        sub_poses = np.stack([poses[q] for q in later])
        pl = placements[p]
        for dz in (0.0, 0.02, 0.05, c.approach_m):
            T = make_pose(translation=(0, 0, dz)) @ pl.T_world_tcp
            apertures = (pl.aperture_m, pl.aperture_m * 1.1)
            if any(checker.gripper_vs_bodies(robot, T, ap, sub, sub_poses) for ap in apertures):
                hit.append(p)
                break
    return hit


def mold(
    assembly: Assembly, robot: Robot, order: list[str], layout: FixtureResult, c: FixtureConfig
) -> trimesh.Trimesh:
    """The mold (metres, world frame): base plate, a pad per part cut to its stable pocket
    depth (of its placement), finger cavities and four countersunk holes. Watertight in
    the STL's float32 millimetres: where a floor's grid happens to meet the geometry
    exactly (solids touching along an edge), the floors are made again on a shifted grid."""
    T_board = layout.T_world_board
    W, H = layout.board_mm
    pieces = []
    for p in order:
        pl = layout.placements[p]
        x, y, w, h = pl.rect_mm
        # pads 0.05 mm inside their rectangles: neighbours never share an edge or a corner
        # (which would make the union non-manifold there)
        inset = np.array([5e-5, 5e-5, 0.0])
        lo = T_board[:3, 3] + np.array([x / 1000, y / 1000, 0.0]) + inset
        hi = lo - 2 * inset + np.array([w / 1000, h / 1000, c.base_m + pl.lift_m + pl.depth_m])
        pieces.append(_box(lo, hi))
    base = _box(T_board[:3, 3], T_board[:3, 3] + np.array([W / 1000, H / 1000, c.base_m]))
    solid = mf.Manifold.batch_boolean([base, *pieces], mf.OpType.Add)
    holes = _mounting_holes(T_board, W, H, c)
    for phase in _FLOOR_PHASES:
        cavities = [
            m
            for p in order
            for m in _pocket_cavities(assembly, robot, layout.placements[p], c, phase)
        ]
        out = mf.Manifold.batch_boolean([solid, *cavities, *holes], mf.OpType.Subtract).to_mesh()
        V, F = np.asarray(out.vert_properties)[:, :3], np.asarray(out.tri_verts)
        if trimesh.Trimesh((V * 1e3).astype(np.float32), F).is_watertight:
            break
    return trimesh.Trimesh(V, F, process=True)


def _pocket_cavities(
    assembly: Assembly,
    robot: Robot,
    pl: Placement,
    c: FixtureConfig,
    phase: float = _FLOOR_PHASES[0],
) -> list[mf.Manifold]:
    """The room of the part above its lower envelope (a floor that fits its underside,
    walls along its silhouette) and of its pickup fingers (closing on it and releasing
    it)."""
    posed = assembly.part(pl.part).mesh.copy().apply_transform(pl.T_world_part)
    # simplify (10 µm): projections can carry degenerate sliver contours, which act as
    # holes and leave a thin wall of material standing inside the part
    shadow = _manifold(posed).project().simplify(1e-5)
    z_floor = float(posed.vertices[:, 2].min())
    floor, _ = pocket_floor(posed, c.floor_cell_m, phase)
    out = [mf.Manifold.extrude(shadow, 1.0).translate([0.0, 0.0, z_floor - 5e-4]) - floor]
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
