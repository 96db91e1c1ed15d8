"""Collision queries with Coal: an AABB broad phase in numpy, then Coal's narrow phase.

Geometry is built once (:class:`BodyGroup`), narrow-phase functors are cached per
geometry pair, and only placements change between calls. Every body has a class
(``arm``, ``hand``, ``finger``, ``part``, ``table``, ``fixture``); two bodies count as
colliding when closer than the larger of their class buffers (Coal's security margin).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field

import coal
import numpy as np
from numpy.typing import NDArray

from assemblyopt.coal_utils import bvh_from_mesh, to_coal
from assemblyopt.geometry import Mat4, interpolate_poses, quat_wxyz_from_matrix
from assemblyopt.robots import Robot

__all__ = [
    "BodyGroup",
    "CollisionChecker",
    "GripperSweep",
    "Hit",
    "HitMemo",
    "PairTable",
    "bvh_from_mesh",
    "densify_path",
    "to_coal",
]


def _local_corners(geom: coal.CollisionGeometry) -> NDArray[np.float64]:
    geom.computeLocalAABB()
    lo, hi = np.asarray(geom.aabb_local.min_), np.asarray(geom.aabb_local.max_)
    return np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )


@dataclass(eq=False)
class BodyGroup:
    """Named collision geometries of one kind of object, built once.

    ``names[i]``, ``classes[i]`` and ``geometries[i]`` describe body ``i``; placements are
    passed per query as an (n, 4, 4) array of world poses.
    """

    names: list[str]
    classes: list[str]
    geometries: list[coal.CollisionGeometry]
    corners: NDArray[np.float64] = field(init=False, repr=False)
    #: centres and half extents (n, 3) of the local AABBs
    centres: NDArray[np.float64] = field(init=False, repr=False)
    half_extents: NDArray[np.float64] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not (len(self.names) == len(self.classes) == len(self.geometries)):
            raise ValueError("names, classes and geometries must have equal lengths")
        self.corners = (
            np.stack([_local_corners(g) for g in self.geometries])
            if self.geometries
            else np.zeros((0, 8, 3))
        )
        lo, hi = self.corners.min(axis=1), self.corners.max(axis=1)
        self.centres, self.half_extents = (lo + hi) / 2, (hi - lo) / 2

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def world_aabbs(self, poses: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
        """(lo, hi), each (..., n, 3): world AABBs of the bodies at ``poses`` (..., n, 4, 4)
        (a leading axis checks many configurations at once). The box of a box turned by
        R is its centre moved, half extents |R| h: exactly the box of its eight corners
        (grown by 1 nm against rounding)."""
        R = poses[..., :3, :3]
        centre = (R @ self.centres[..., None])[..., 0] + poses[..., :3, 3]
        half = (np.abs(R) @ self.half_extents[..., None])[..., 0] + 1e-9
        return centre - half, centre + half

    @classmethod
    def of_class(
        cls, body_class: str, geometries: Mapping[str, coal.CollisionGeometry]
    ) -> BodyGroup:
        """Group of bodies of one class: ``{name: geometry}``, in that order."""
        return cls(list(geometries), [body_class] * len(geometries), list(geometries.values()))

    @classmethod
    def boxes(cls, named: Mapping[str, tuple[str, Sequence[float]]]) -> BodyGroup:
        """Group of boxes: ``{name: (body_class, (sx, sy, sz))}``, each centred at its pose."""
        return cls(
            names=list(named),
            classes=[c for c, _ in named.values()],
            geometries=[coal.Box(*map(float, size)) for _, size in named.values()],
        )


@dataclass(frozen=True)
class Hit:
    """One colliding pair of bodies, by name and class."""

    a: str
    b: str
    class_a: str
    class_b: str


@dataclass
class HitMemo:
    """The pair of bodies (index in A, index in B) that collided last in the queries
    sharing this memo. A query with ``first_only`` checks that pair first: consecutive
    queries (neighbouring configurations, the combinations of two grasp lists) mostly
    collide where the last one did. It changes which hit is reported, never whether
    there is one."""

    pair: tuple[int, int] | None = None

    def order(self, near: NDArray[np.bool_]) -> list[tuple[int, int]]:
        """The pairs (i, j) a broad-phase matrix keeps, row by row, the remembered pair
        first if it is among them."""
        pairs = [(int(i), int(j)) for i, j in zip(*np.nonzero(near), strict=True)]
        if self.pair is not None and self.pair in pairs:
            pairs.remove(self.pair)
            pairs.insert(0, self.pair)
        return pairs


#: meshes with at least this many triangles are first checked by their convex hulls: on
#: beam's grasp checks (dual_panda) a GJK call on two hulls took 6.6 µs against 39 µs for
#: Coal's BVH check of a Panda link's mesh against a part's, and 74 % of the pairs the
#: broad phase kept had hulls apart
HULL_MIN_TRIANGLES = 64
#: hulls are checked at the pair's margin plus this (m)
HULL_SLACK_M = 1e-6


def _hull_of(geom: coal.CollisionGeometry) -> coal.CollisionGeometry | None:
    """What stands for ``geom`` in the pre-check of :meth:`CollisionChecker.collide`: a
    convex shape itself; a triangle mesh of ``HULL_MIN_TRIANGLES`` or more its convex hull
    (built once, kept on the mesh); None for a smaller mesh or a flat one (Coal's Qhull
    call crashes the process on coplanar points)."""
    if isinstance(geom, coal.ShapeBase):
        return geom
    if not isinstance(geom, coal.BVHModelBase) or geom.num_tris < HULL_MIN_TRIANGLES:
        return None
    if geom.convex is None:
        V = np.asarray(geom.vertices(), float)
        if len(V) < 4:
            return None
        spread = np.linalg.svd(V - V.mean(axis=0), compute_uv=False)
        if spread[2] <= 1e-9 * max(spread[0], 1e-300):
            return None
        geom.buildConvexHull(False, "Qt")
    return geom.convex


def stack_poses(poses: Sequence[Mat4] | NDArray) -> NDArray[np.float64]:
    arr = np.asarray(poses, dtype=float)
    return arr.reshape(-1, 4, 4)


@dataclass(eq=False)
class PairTable:
    """Per pair of bodies (i in ``a``, j in ``b``): the security margin (the larger of the
    two class buffers, m: :meth:`CollisionChecker.margin`) and whether the pair is checked
    at all (ignored class pairs and excluded classes of ``a`` are not)."""

    a: BodyGroup
    b: BodyGroup
    margin: NDArray[np.float64]  # (n_a, n_b)
    checked: NDArray[np.bool_]  # (n_a, n_b)

    def overlapping(self, lo_a: NDArray, hi_a: NDArray, lo_b: NDArray, hi_b: NDArray) -> NDArray:
        """Checked pairs whose AABBs, grown by the margin, overlap: (..., n_a, n_b) for
        AABBs (..., n_a, 3) of ``a`` and (..., n_b, 3) of ``b``."""
        pad = self.margin[..., None]
        lo_a, hi_a = lo_a[..., :, None, :], hi_a[..., :, None, :]
        lo_b, hi_b = lo_b[..., None, :, :], hi_b[..., None, :, :]
        return np.all((lo_a - pad <= hi_b) & (lo_b - pad <= hi_a), axis=-1) & self.checked


class CollisionChecker:
    """Reusable collision queries with per-class buffers (metres)."""

    #: class pairs never checked: a robot's base is bolted to the table
    IGNORED_CLASS_PAIRS: frozenset[frozenset[str]] = frozenset({frozenset({"base", "table"})})

    def __init__(self, buffers_m: Mapping[str, float] | None = None) -> None:
        self.buffers_m: dict[str, float] = dict(buffers_m or {})
        self._functors: dict[
            tuple[int, int], tuple[coal.ComputeCollision, coal.ComputeCollision | None]
        ] = {}
        self._robot_groups: dict[int, BodyGroup] = {}
        self._gripper_groups: dict[tuple[int, float], tuple[BodyGroup, NDArray]] = {}
        self._pair_tables: dict[tuple[int, int, frozenset[str]], PairTable] = {}
        self._self_pairs: dict[int, tuple[NDArray[np.int64], NDArray[np.int64]]] = {}
        self._request = coal.CollisionRequest()
        self._result = coal.CollisionResult()
        self.narrow_phase_calls = 0

    # --- primitives ------------------------------------------------------------------

    def margin(self, class_a: str, class_b: str) -> float:
        """Security margin of a pair: the larger of the two class buffers. A class's
        buffer is the distance its bodies keep from anything, a static obstacle (whose
        buffer is 0) or the other arm's bodies alike; summing the two would keep the
        arms twice as far from each other as from a part (2 cm between two hands, which
        rules out most holds next to the part going in)."""
        return max(self.buffers_m.get(class_a, 0.0), self.buffers_m.get(class_b, 0.0))

    def collide(
        self,
        geom_a: coal.CollisionGeometry,
        T_a: Mat4 | coal.Transform3s,
        geom_b: coal.CollisionGeometry,
        T_b: Mat4 | coal.Transform3s,
        margin_m: float = 0.0,
    ) -> bool:
        """Narrow phase: True if the two geometries are closer than ``margin_m``. Poses
        as 4×4 arrays or as Coal transforms (a caller checking one pose against many
        converts it once)."""
        tf_a = T_a if isinstance(T_a, coal.Transform3s) else to_coal(T_a)
        tf_b = T_b if isinstance(T_b, coal.Transform3s) else to_coal(T_b)
        return self._narrow(geom_a, tf_a, geom_b, tf_b, margin_m)

    def _narrow(
        self,
        geom_a: coal.CollisionGeometry,
        tf_a: coal.Transform3s,
        geom_b: coal.CollisionGeometry,
        tf_b: coal.Transform3s,
        margin_m: float,
    ) -> bool:
        key = (id(geom_a), id(geom_b))
        fns = self._functors.get(key)
        if fns is None:
            hull_a, hull_b = _hull_of(geom_a), _hull_of(geom_b)
            # (two convex shapes: Coal's check is a GJK call already)
            pre = not (hull_a is None or hull_b is None or (hull_a is geom_a and hull_b is geom_b))
            fns = self._functors[key] = (
                coal.ComputeCollision(geom_a, geom_b),
                coal.ComputeCollision(hull_a, hull_b) if pre else None,
            )
        fn, hull_fn = fns
        self.narrow_phase_calls += 1
        if hull_fn is not None:
            # the convex hulls contain the meshes: hulls apart (by the margin and 1 µm
            # more, against GJK's tolerance) means meshes apart, at a fraction of the cost
            self._request.security_margin = margin_m + HULL_SLACK_M
            self._result.clear()
            if not hull_fn(tf_a, tf_b, self._request, self._result):
                return False
        self._request.security_margin = margin_m
        self._result.clear()
        return bool(fn(tf_a, tf_b, self._request, self._result))

    @staticmethod
    def distance(
        geom_a: coal.CollisionGeometry, T_a: Mat4, geom_b: coal.CollisionGeometry, T_b: Mat4
    ) -> float:
        """Minimum distance in metres (0 or below when the geometries intersect)."""
        req, res = coal.DistanceRequest(), coal.DistanceResult()
        return float(coal.distance(geom_a, to_coal(T_a), geom_b, to_coal(T_b), req, res))

    def group_vs_group(
        self,
        A: BodyGroup,
        poses_a: NDArray,
        B: BodyGroup,
        poses_b: NDArray,
        skip: set[tuple[int, int]] | None = None,
        first_only: bool = False,
        exclude_classes_a: frozenset[str] | set[str] = frozenset(),
        memo: HitMemo | None = None,
        first_per_b: bool = False,
    ) -> list[Hit]:
        """All colliding pairs (i in A, j in B): AABB broad phase, then narrow phase.

        Bodies of A whose class is in ``exclude_classes_a`` are not checked. With
        ``first_only``, the first hit found (the pair in ``memo`` first, if it overlaps);
        ``memo`` then remembers it. With ``first_per_b``, one hit per body of B (which
        bodies of B are hit, with fewer narrow-phase checks).
        """
        if len(A) == 0 or len(B) == 0:
            return []
        poses_a, poses_b = stack_poses(poses_a), stack_poses(poses_b)
        lo_a, hi_a = A.world_aabbs(poses_a)
        lo_b, hi_b = B.world_aabbs(poses_b)
        pairs = self.pair_table(A, B, exclude_classes_a)
        overlap = pairs.overlapping(lo_a, hi_a, lo_b, hi_b)
        return self.narrow_phase(
            pairs, poses_a, poses_b, overlap, skip, first_only, memo, first_per_b
        )

    def narrow_phase(
        self,
        table: PairTable,
        poses_a: NDArray,
        poses_b: NDArray,
        overlap: NDArray[np.bool_],
        skip: set[tuple[int, int]] | None = None,
        first_only: bool = False,
        memo: HitMemo | None = None,
        first_per_b: bool = False,
    ) -> list[Hit]:
        """The narrow phase of :meth:`group_vs_group`: the pairs of ``table.a`` at
        ``poses_a`` and ``table.b`` at ``poses_b`` that a broad phase kept (``overlap``,
        (n_a, n_b), from ``table.overlapping``; ``table`` from :meth:`pair_table`). For
        callers that run the broad phase of many queries at once."""
        A, B, margin = table.a, table.b, table.margin
        hits: list[Hit] = []
        tf_a: dict[int, coal.Transform3s] = {}  # each body's pose converted once
        tf_b: dict[int, coal.Transform3s] = {}
        # (without first_only every pair is checked: the order does not matter)
        memo = memo if first_only and memo is not None else HitMemo()
        hit_b: set[int] = set()
        for i, j in memo.order(overlap):
            if skip and (i, j) in skip:
                continue
            if j in hit_b:
                continue
            if i not in tf_a:
                tf_a[i] = to_coal(poses_a[i])
            if j not in tf_b:
                tf_b[j] = to_coal(poses_b[j])
            m = float(margin[i, j])
            if self._narrow(A.geometries[i], tf_a[i], B.geometries[j], tf_b[j], m):
                hits.append(Hit(A.names[i], B.names[j], A.classes[i], B.classes[j]))
                if first_only:
                    memo.pair = (i, j)
                    break
                if first_per_b:
                    hit_b.add(j)
        return hits

    def first_colliding_placement(
        self, A: BodyGroup, poses_a: NDArray, B: BodyGroup, placements_b: NDArray
    ) -> int:
        """Index of the first of the placements ``placements_b`` (m, n_b, 4, 4) of ``B`` at
        which it collides with ``A`` at ``poses_a``, or -1: :meth:`group_vs_group` for every
        placement, one broad phase for all of them."""
        for k in self._colliding_placements(A, poses_a, B, placements_b):
            return k
        return -1

    def colliding_placements(
        self, A: BodyGroup, poses_a: NDArray, B: BodyGroup, placements_b: NDArray
    ) -> NDArray[np.bool_]:
        """(m,) whether ``B`` at each of the placements ``placements_b`` (m, n_b, 4, 4)
        collides with ``A`` at ``poses_a``: one broad phase for all of them."""
        out = np.zeros(len(placements_b), bool)
        for k in self._colliding_placements(A, poses_a, B, placements_b):
            out[k] = True
        return out

    def _colliding_placements(
        self, A: BodyGroup, poses_a: NDArray, B: BodyGroup, placements_b: NDArray
    ) -> Iterator[int]:
        """The indices of the colliding placements, in order (see the two above)."""
        if len(A) == 0 or len(B) == 0 or len(placements_b) == 0:
            return
        poses_a = stack_poses(poses_a)
        lo_a, hi_a = A.world_aabbs(poses_a)
        lo_b, hi_b = B.world_aabbs(np.asarray(placements_b, float))
        table = self.pair_table(A, B)
        near = table.overlapping(lo_a, hi_a, lo_b, hi_b)  # (m, n_a, n_b)
        for k in np.nonzero(near.any(axis=(1, 2)))[0]:
            for i, j in zip(*np.nonzero(near[k]), strict=True):
                m = float(table.margin[i, j])
                if self.collide(
                    A.geometries[i], poses_a[i], B.geometries[j], placements_b[k, j], m
                ):
                    yield int(k)
                    break

    def pair_table(
        self, A: BodyGroup, B: BodyGroup, exclude_classes_a: frozenset[str] | set[str] = frozenset()
    ) -> PairTable:
        """Margins and checked pairs of two groups (built once per pair of groups)."""
        key = (id(A), id(B), frozenset(exclude_classes_a))
        table = self._pair_tables.get(key)
        if table is None or table.a is not A or table.b is not B:
            margin = np.array(
                [[self.margin(ca, cb) for cb in B.classes] for ca in A.classes], dtype=float
            ).reshape(len(A), len(B))
            checked = np.array(
                [
                    [
                        ca not in exclude_classes_a
                        and frozenset((ca, cb)) not in self.IGNORED_CLASS_PAIRS
                        for cb in B.classes
                    ]
                    for ca in A.classes
                ],
                dtype=bool,
            ).reshape(len(A), len(B))
            table = self._pair_tables[key] = PairTable(A, B, margin, checked)
        return table

    # --- robots ----------------------------------------------------------------------

    def robot_group(self, robot: Robot) -> BodyGroup:
        """The robot's collision geometries as a group (built once per robot)."""
        group = self._robot_groups.get(id(robot))
        if group is None:
            objs = robot.geometry.geometryObjects
            group = BodyGroup(
                names=[f"{robot.name}/{o.name}" for o in objs],
                classes=list(robot.body_classes),
                geometries=[o.geometry for o in objs],
            )
            self._robot_groups[id(robot)] = group
        return group

    @staticmethod
    def robot_poses(robot: Robot, q: NDArray, aperture_m: float) -> NDArray[np.float64]:
        return robot.geometry_placements(q, aperture_m)

    def self_pairs_near(self, robot: Robot, robot_poses: NDArray) -> NDArray[np.bool_]:
        """Whether any active self-collision pair's world AABBs overlap, at the robot's
        geometry poses (..., n, 4, 4) (from :meth:`robot_poses` or
        ``Robot.geometry_placements_many``): shape (...). Where none overlap no pair can
        touch, and :meth:`self_collisions` is empty: the broad phase before Pinocchio's
        loop over the pairs (most configurations need no narrow phase at all)."""
        pairs = self._self_pairs.get(id(robot))
        if pairs is None:
            ij = np.array(robot.self_collision_pairs, dtype=np.int64).reshape(-1, 2)
            pairs = self._self_pairs[id(robot)] = (ij[:, 0], ij[:, 1])
        lo, hi = self.robot_group(robot).world_aabbs(np.asarray(robot_poses, float))
        i, j = pairs
        apart = np.any((lo[..., i, :] > hi[..., j, :]) | (lo[..., j, :] > hi[..., i, :]), axis=-1)
        return ~np.all(apart, axis=-1)

    def self_collisions(
        self, robot: Robot, q: NDArray, aperture_m: float, robot_poses: NDArray | None = None
    ) -> list[Hit]:
        """Colliding pairs among the robot's active self-collision pairs (SRDF-filtered).

        No buffer within one robot: adjacent-but-one links are close by design. With
        ``robot_poses`` (from :meth:`robot_poses` at the same ``q`` and aperture), a
        configuration whose pairs are all apart by their boxes (:meth:`self_pairs_near`)
        skips the narrow phase.
        """
        if robot_poses is not None and not self.self_pairs_near(robot, robot_poses):
            return []
        group = self.robot_group(robot)
        return [
            Hit(group.names[i], group.names[j], group.classes[i], group.classes[j])
            for i, j in robot.self_collisions_full(robot.q_full(q, aperture_m))
        ]

    def robot_vs_bodies(
        self,
        robot: Robot,
        q: NDArray,
        aperture_m: float,
        bodies: BodyGroup,
        poses: NDArray,
        exclude_classes: frozenset[str] | set[str] = frozenset(),
        robot_poses: NDArray | None = None,
        first_per_b: bool = False,
        first_only: bool = False,
    ) -> list[Hit]:
        """Robot (arm, hand, fingers; minus ``exclude_classes``) against other bodies.

        ``robot_poses`` (from :meth:`robot_poses`) skips recomputing the kinematics;
        ``first_per_b``: one hit per body hit, ``first_only``: the first hit only (see
        :meth:`group_vs_group`).
        """
        group = self.robot_group(robot)
        if robot_poses is None:
            robot_poses = self.robot_poses(robot, q, aperture_m)
        return self.group_vs_group(
            group,
            robot_poses,
            bodies,
            poses,
            exclude_classes_a=exclude_classes,
            first_per_b=first_per_b,
            first_only=first_only,
        )

    def robot_vs_robot(
        self,
        robot_a: Robot,
        q_a: NDArray,
        aperture_a_m: float,
        robot_b: Robot,
        q_b: NDArray,
        aperture_b_m: float,
    ) -> list[Hit]:
        """Every body of one robot against every body of the other."""
        return self.group_vs_group(
            self.robot_group(robot_a),
            self.robot_poses(robot_a, q_a, aperture_a_m),
            self.robot_group(robot_b),
            self.robot_poses(robot_b, q_b, aperture_b_m),
        )

    def gripper_group(self, robot: Robot, aperture_m: float) -> tuple[BodyGroup, NDArray]:
        """The hand and fingers at an aperture as a group, and their poses in the TCP
        frame (n, 4, 4) (built once per robot and aperture)."""
        key = (id(robot), round(float(aperture_m), 7))
        cached = self._gripper_groups.get(key)
        if cached is None:
            parts = robot.gripper_geometry_in_tcp(aperture_m)
            group = BodyGroup(
                names=[
                    f"{robot.name}/{robot.geometry.geometryObjects[i].name}" for i, _, _ in parts
                ],
                classes=[robot.body_classes[i] for i, _, _ in parts],
                geometries=[g for _, g, _ in parts],
            )
            cached = self._gripper_groups[key] = (group, np.stack([T for _, _, T in parts]))
        return cached

    def gripper_vs_bodies(
        self,
        robot: Robot,
        T_world_tcp: Mat4,
        aperture_m: float,
        bodies: BodyGroup,
        poses: NDArray,
        exclude_classes: frozenset[str] | set[str] = frozenset(),
        first_only: bool = False,
    ) -> list[Hit]:
        """Hand and fingers alone, with the TCP at ``T_world_tcp`` (no arm, no IK)."""
        group, T_tcp_geoms = self.gripper_group(robot, aperture_m)
        grip_poses = np.einsum("ij,njk->nik", T_world_tcp, T_tcp_geoms)
        return self.group_vs_group(
            group,
            grip_poses,
            bodies,
            poses,
            first_only=first_only,
            exclude_classes_a=exclude_classes,
        )

    def gripper_sweep(
        self,
        robot: Robot,
        T_world_tcps: NDArray,
        aperture_m: float,
        bodies: BodyGroup,
        poses: NDArray,
    ) -> GripperSweep:
        """:meth:`gripper_vs_bodies` for many TCP poses (m, 4, 4) at once: one broad phase
        for all of them now, each pose's narrow phase when it is asked for."""
        group, T_tcp_geoms = self.gripper_group(robot, aperture_m)
        # (m, n, 4, 4), as gripper_vs_bodies computes each
        grip = np.einsum("mij,njk->mnik", np.asarray(T_world_tcps, float), T_tcp_geoms)
        poses = stack_poses(poses)
        table = self.pair_table(group, bodies)
        lo_a, hi_a = group.world_aabbs(grip)
        lo_b, hi_b = bodies.world_aabbs(poses)
        near = table.overlapping(lo_a, hi_a, lo_b[None], hi_b[None])  # (m, n_a, n_b)
        return GripperSweep(self, group, grip, bodies, poses, table, near)

    # --- moving bodies ---------------------------------------------------------------

    def motion_collisions(
        self,
        moving: BodyGroup,
        index: int,
        path: Sequence[Mat4],
        others: BodyGroup,
        poses_others: NDArray,
        margin_m: float = 0.0,
        ignore: set[str] | None = None,
    ) -> dict[str, int]:
        """First waypoint at which body ``index`` of ``moving`` hits each body of ``others``.

        ``path`` should already be dense enough (see :func:`densify_path`). Returns
        ``{other name: first colliding waypoint index}``.
        """
        geom = moving.geometries[index]
        poses_others = stack_poses(poses_others)
        first: dict[str, int] = {}
        lo_o, hi_o = others.world_aabbs(poses_others)
        corners = moving.corners[index]
        for k, T in enumerate(path):
            pts = corners @ T[:3, :3].T + T[:3, 3]
            lo, hi = pts.min(0) - margin_m, pts.max(0) + margin_m
            near = np.nonzero(np.all((lo <= hi_o) & (lo_o <= hi), axis=1))[0]
            for j in near:
                name = others.names[j]
                if name in first or (ignore and name in ignore):
                    continue
                if self.collide(geom, T, others.geometries[j], poses_others[j], margin_m):
                    first[name] = k
        return first


@dataclass(eq=False)
class GripperSweep:
    """Gripper-alone checks of many TCP poses against fixed bodies
    (:meth:`CollisionChecker.gripper_sweep`): the broad phase of all poses is done,
    :meth:`collides` runs one pose's narrow phase to the first hit (the last hit's
    pair first, then the others in the order :meth:`CollisionChecker.group_vs_group`
    takes them)."""

    checker: CollisionChecker
    group: BodyGroup
    grip_poses: NDArray  # (m, n_a, 4, 4)
    bodies: BodyGroup
    poses: NDArray  # (n_b, 4, 4)
    table: PairTable
    near: NDArray  # (m, n_a, n_b)

    memo: HitMemo = field(default_factory=HitMemo)

    def collides(self, k: int) -> bool:
        """Does the gripper at the ``k``-th pose touch a body (within the margins)? The
        pair that collided at the last pose asked is tried first (:class:`HitMemo`)."""
        for i, j in self.memo.order(self.near[k]):
            if self.checker.collide(
                self.group.geometries[i],
                self.grip_poses[k, i],
                self.bodies.geometries[j],
                self.poses[j],
                float(self.table.margin[i, j]),
            ):
                self.memo.pair = (i, j)
                return True
        return False


def densify_path(
    path: Sequence[Mat4], max_step_m: float = 5e-4, max_step_rad: float = 0.01
) -> list[Mat4]:
    """Insert poses so that consecutive ones differ by ≤ ``max_step_m`` and ≤ ``max_step_rad``.

    Translation is interpolated linearly, rotation by quaternion slerp.
    """
    out: list[Mat4] = [np.asarray(path[0], float)]
    for T0, T1 in itertools.pairwise(path):
        T0, T1 = np.asarray(T0, float), np.asarray(T1, float)
        dp = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
        q0, q1 = quat_wxyz_from_matrix(T0[:3, :3]), quat_wxyz_from_matrix(T1[:3, :3])
        angle = 2.0 * float(np.arccos(np.clip(abs(np.dot(q0, q1)), -1.0, 1.0)))
        n = max(1, int(np.ceil(max(dp / max_step_m, angle / max_step_rad))))
        out += interpolate_poses(T0, T1, np.linspace(0.0, 1.0, n + 1)[1:])
    return out
