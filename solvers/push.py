"""Finishing an insertion with a push: the geometry of it (Sec. 3 of issue 16's grasps).

Where every grasp of a part would bring the gripper into the parts around its goal (a
headed bolt seated on a bracket, a shaft that ends flush), the assembling arm may let go
of the part short of its goal on a straight last stretch of its path, where the parts
already assembled hold it laterally, back off, close its jaw and push it home with the
fingertips on its back face (the face the insertion direction points away from), the
push line through its centre of mass. This module finds where such a release can be
(:func:`release_points`), whether the part stays put there (:func:`laterally_held`) and
the TCP pose of the push (:func:`push_contact`). All poses are in the assembly frame
unless named ``world``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import coal
import numpy as np
import trimesh
from numpy.typing import NDArray

from assemblyopt.collision import CollisionChecker
from assemblyopt.geometry import Mat4, make_pose, rot_z, rotation_distance
from assemblyopt.robots import Robot

__all__ = ["ReleasePoint", "laterally_held", "push_contact", "release_points"]


@dataclass(frozen=True)
class ReleasePoint:
    """Where on a part's dense disassembly path it may be let go to be pushed home."""

    #: index into the dense path (goal = 0): the part is let go at that pose
    index: int
    #: straight-line distance from the goal, m
    distance_m: float
    #: unit direction the part leaves along on the stretch (assembly frame)
    direction: NDArray[np.float64]


def release_points(
    path: Sequence[Mat4], max_m: float, straight_tol_m: float = 1e-5
) -> list[ReleasePoint]:
    """The poses of ``path`` (dense, goal first, assembly frame) on its first straight,
    non-turning stretch from the goal, no farther than ``max_m``, nearest first."""
    if len(path) < 2:
        return []
    p0, R0 = path[0][:3, 3], path[0][:3, :3]
    out: list[ReleasePoint] = []
    u: NDArray | None = None
    for i in range(1, len(path)):
        T = path[i]
        if rotation_distance(T[:3, :3], R0) > 1e-6:
            break
        v = T[:3, 3] - p0
        d = float(np.linalg.norm(v))
        if d > max_m + 1e-9:
            break
        if d < 1e-9:
            continue
        if u is None:
            u = v / d
        if float(np.linalg.norm(v - (v @ u) * u)) > straight_tol_m:
            break
        out.append(ReleasePoint(i, d, u.copy()))
    return out


def _perpendicular(u: NDArray) -> tuple[NDArray, NDArray]:
    a = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    v1 = np.cross(u, a)
    v1 /= np.linalg.norm(v1)
    return v1, np.cross(u, v1)


def laterally_held(
    geometry: coal.CollisionGeometry,
    T_world_part: Mat4,
    direction_world: NDArray,
    obstacles: Sequence[tuple[coal.CollisionGeometry, Mat4]],
    shift_m: float,
) -> bool:
    """True if the part, at ``T_world_part`` on its path, cannot move ``shift_m`` across
    ``direction_world`` in any of four directions without meeting one of ``obstacles``
    (exact geometry): the parts around it keep it on its line until it is pushed."""
    checker = CollisionChecker({})
    for v in _perpendicular(np.asarray(direction_world, float)):
        for sign in (1.0, -1.0):
            T = T_world_part.copy()
            T[:3, 3] += sign * shift_m * v
            if not any(checker.collide(geometry, T, g, T_o) for g, T_o in obstacles):
                return False
    return True


def push_contact(
    robot: Robot,
    mesh: trimesh.Trimesh,
    geometry: coal.CollisionGeometry,
    com_m: NDArray,
    direction: NDArray,
    yaw_rad: float,
    aperture_m: float,
    gap_m: float = 2e-5,
    start_m: float = 0.05,
) -> Mat4 | None:
    """The TCP pose (part frame) that pushes the part along ``-direction`` with the closed
    jaw (``aperture_m``): TCP axis along the push, through the centre of mass, turned
    ``yaw_rad`` about it, moved in from ``start_m`` beyond the part's back face until the
    gripper is within ``gap_m`` of the part (conservative advancement: each step is the
    exact distance, so it never passes through). None if what touches first is not a
    finger, or the push line misses the part."""
    u = np.asarray(direction, float)
    u = u / np.linalg.norm(u)
    hits, _, _ = mesh.ray.intersects_location([com_m], [u])
    if len(hits) == 0:
        return None
    back = float(np.max((hits - com_m) @ u))
    z = -u
    x0 = np.cross(z, [0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0])
    x0 /= np.linalg.norm(x0)
    R = np.column_stack([x0, np.cross(z, x0), z]) @ rot_z(yaw_rad)
    bodies = [
        (robot.body_classes[i], g, T) for i, g, T in robot.gripper_geometry_in_tcp(aperture_m)
    ]
    s = back + start_m  # TCP this far from the centre of mass along u
    closest = ""
    for _ in range(200):
        T_part_tcp = make_pose(R, com_m + s * u)
        dists = [
            (CollisionChecker.distance(g, T_part_tcp @ T, geometry, np.eye(4)), cls)
            for cls, g, T in bodies
        ]
        d, closest = min(dists, key=lambda x: x[0])
        if d <= 0.0:
            return None
        if d <= gap_m:
            break
        s -= d - 0.5 * gap_m
    else:
        return None
    return T_part_tcp if closest == "finger" else None
