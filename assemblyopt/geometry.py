"""Rigid transforms as 4×4 numpy arrays, and their JSON form.

Frames are named in variables: ``T_world_part`` maps part coordinates to world coordinates.
Quaternions are (w, x, y, z), unit norm, with w ≥ 0 in JSON so that the text is canonical.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

Mat4 = NDArray[np.float64]
Mat3 = NDArray[np.float64]


def make_pose(rotation: ArrayLike | None = None, translation: ArrayLike | None = None) -> Mat4:
    """4×4 pose from a 3×3 rotation (default identity) and a translation in metres."""
    T = np.eye(4)
    if rotation is not None:
        T[:3, :3] = np.asarray(rotation, dtype=float)
    if translation is not None:
        T[:3, 3] = np.asarray(translation, dtype=float)
    return T


def rot_x(angle_rad: float) -> Mat3:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> Mat3:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> Mat3:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy_matrix(roll: float, pitch: float, yaw: float) -> Mat3:
    """URDF convention: R = Rz(yaw) · Ry(pitch) · Rx(roll)."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def rotation_aligning(a: ArrayLike, b: ArrayLike) -> Mat3:
    """The smallest rotation taking unit direction ``a`` onto ``b``. Within 1e-6 of
    opposite directions (where Rodrigues' formula divides by ~0) it is a half turn about
    an axis normal to ``b`` (made with the coordinate axis least aligned with it) after
    the small rotation taking ``a`` onto ``-b``: exact, not the smallest."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    v, c = np.cross(a, b), float(np.dot(a, b))
    if c < -1.0 + 1e-6:
        # near-opposite: a half turn about an axis normal to b (b -> -b) after the
        # well-conditioned rotation a -> -b
        axis = np.cross(b, np.eye(3)[int(np.argmin(np.abs(b)))])
        axis /= np.linalg.norm(axis)
        half = 2.0 * np.outer(axis, axis) - np.eye(3)
        return half @ rotation_aligning(a, -b)
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + K + K @ K / (1.0 + c)


def screw_poses(
    point: ArrayLike, direction: ArrayLike, pitch_m: float, angles_rad: ArrayLike
) -> NDArray[np.float64]:
    """(K, 4, 4) rigid motions turning by each angle about the line through ``point``
    along ``direction`` (right-hand rule) while advancing ``pitch_m`` per turn along it
    (positive: a right-handed screw)."""
    u = np.asarray(direction, float) / np.linalg.norm(direction)
    p = np.asarray(point, float)
    th = np.asarray(angles_rad, float)
    K = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    R = np.eye(3) + np.sin(th)[:, None, None] * K + (1 - np.cos(th))[:, None, None] * (K @ K)
    out = np.repeat(np.eye(4)[None], len(th), axis=0)
    out[:, :3, :3] = R
    out[:, :3, 3] = p - R @ p + np.outer(th * pitch_m / (2.0 * np.pi), u)
    return out


def invert_pose(T: Mat4) -> Mat4:
    """Inverse of a rigid transform (no general matrix inverse)."""
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def transform_points(T: Mat4, points: ArrayLike) -> NDArray[np.float64]:
    """Apply T to an (N, 3) array of points."""
    P = np.asarray(points, dtype=float)
    return P @ T[:3, :3].T + T[:3, 3]


def quat_wxyz_from_matrix(R: ArrayLike) -> NDArray[np.float64]:
    """Unit quaternion (w, x, y, z) with w ≥ 0 of a rotation matrix (Shepperd's method)."""
    M = np.asarray(R, dtype=float)
    tr = np.trace(M)
    if tr > 0.0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array(
            [0.25 * s, (M[2, 1] - M[1, 2]) / s, (M[0, 2] - M[2, 0]) / s, (M[1, 0] - M[0, 1]) / s]
        )
    elif M[0, 0] > M[1, 1] and M[0, 0] > M[2, 2]:
        s = 2.0 * np.sqrt(1.0 + M[0, 0] - M[1, 1] - M[2, 2])
        q = np.array(
            [(M[2, 1] - M[1, 2]) / s, 0.25 * s, (M[0, 1] + M[1, 0]) / s, (M[0, 2] + M[2, 0]) / s]
        )
    elif M[1, 1] > M[2, 2]:
        s = 2.0 * np.sqrt(1.0 + M[1, 1] - M[0, 0] - M[2, 2])
        q = np.array(
            [(M[0, 2] - M[2, 0]) / s, (M[0, 1] + M[1, 0]) / s, 0.25 * s, (M[1, 2] + M[2, 1]) / s]
        )
    else:
        s = 2.0 * np.sqrt(1.0 + M[2, 2] - M[0, 0] - M[1, 1])
        q = np.array(
            [(M[1, 0] - M[0, 1]) / s, (M[0, 2] + M[2, 0]) / s, (M[1, 2] + M[2, 1]) / s, 0.25 * s]
        )
    q /= np.linalg.norm(q)
    return -q if q[0] < 0.0 else q


def matrix_from_quat_wxyz(q: ArrayLike) -> Mat3:
    """Rotation matrix of a quaternion (w, x, y, z); the quaternion is normalised first."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_angle(R: ArrayLike) -> float:
    """Geodesic angle of a rotation in radians, in [0, π] (angle of its axis-angle form)."""
    c = (np.trace(np.asarray(R, dtype=float)) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def rotation_distance(R_a: ArrayLike, R_b: ArrayLike) -> float:
    """Geodesic distance between two rotations, in radians: angle of R_aᵀ R_b."""
    return rotation_angle(np.asarray(R_a).T @ np.asarray(R_b))


def interpolate_poses(T_a: Mat4, T_b: Mat4, fractions: ArrayLike) -> list[Mat4]:
    """The poses at ``fractions`` of the way from ``T_a`` to ``T_b``: the position on the
    straight line, the rotation by quaternion slerp (the shorter arc)."""
    T_a, T_b = np.asarray(T_a, float), np.asarray(T_b, float)
    q0, q1 = quat_wxyz_from_matrix(T_a[:3, :3]), quat_wxyz_from_matrix(T_b[:3, :3])
    if np.dot(q0, q1) < 0.0:
        q1 = -q1
    out = []
    for s in np.asarray(fractions, float).ravel():
        T = np.eye(4)
        T[:3, 3] = (1 - s) * T_a[:3, 3] + s * T_b[:3, 3]
        T[:3, :3] = matrix_from_quat_wxyz(_slerp(q0, q1, float(s)))
        out.append(T)
    return out


def _slerp(q0: NDArray, q1: NDArray, s: float) -> NDArray:
    d = float(np.clip(np.dot(q0, q1), -1.0, 1.0))
    if d > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(d)
    return (np.sin((1 - s) * theta) * q0 + np.sin(s * theta) * q1) / np.sin(theta)


def pose_to_json(T: Mat4, decimals: int = 12) -> dict[str, list[float]]:
    """``{"xyz": [3], "quat_wxyz": [4]}``, rounded so that the text is stable."""
    xyz = np.round(np.asarray(T)[:3, 3], decimals) + 0.0  # + 0.0 turns -0.0 into 0.0
    q = np.round(quat_wxyz_from_matrix(np.asarray(T)[:3, :3]), decimals) + 0.0
    return {"xyz": [float(v) for v in xyz], "quat_wxyz": [float(v) for v in q]}


def pose_from_json(data: Mapping[str, Any]) -> Mat4:
    """Inverse of :func:`pose_to_json`; raises ``ValueError`` naming a missing key."""
    for key in ("xyz", "quat_wxyz"):
        if key not in data:
            raise ValueError(f"pose needs keys 'xyz' and 'quat_wxyz', got {sorted(data)}")
    xyz: Sequence[float] = data["xyz"]
    quat: Sequence[float] = data["quat_wxyz"]
    if len(xyz) != 3 or len(quat) != 4:
        raise ValueError("pose 'xyz' needs 3 numbers and 'quat_wxyz' needs 4")
    return make_pose(matrix_from_quat_wxyz(quat), xyz)


def grid_envelope(
    triangles: ArrayLike,
    xs: ArrayLike,
    ys: ArrayLike,
    spacing_m: float,
    lowest: bool = True,
    chunk_pairs: int = 2_000_000,
) -> NDArray[np.float64]:
    """Per point of the grid ``xs`` × ``ys`` (spaced ``spacing_m`` apart) the lowest (or highest)
    height of the triangles ``(n, 3, 3)`` above or below it: a ray cast up from below (or
    down from above), rasterised: each triangle's height at the grid points inside its xy
    projection, the least (or greatest) kept; nan where no triangle is. Vertical
    triangles (no xy area) are skipped. Returns heights (len(ys), len(xs)); works in
    chunks of about ``chunk_pairs`` (triangle, grid point) pairs to bound the memory."""
    T = np.asarray(triangles, float)
    xs, ys = np.asarray(xs, float), np.asarray(ys, float)
    nx, ny = len(xs), len(ys)
    dx = dy = spacing_m
    e1, e2 = T[:, 1, :2] - T[:, 0, :2], T[:, 2, :2] - T[:, 0, :2]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    T, det = T[np.abs(det) > 1e-18], det[np.abs(det) > 1e-18]
    i0 = np.clip(np.ceil((T[:, :, 0].min(1) - xs[0]) / dx), 0, nx).astype(np.int64)
    i1 = np.clip(np.floor((T[:, :, 0].max(1) - xs[0]) / dx), -1, nx - 1).astype(np.int64)
    j0 = np.clip(np.ceil((T[:, :, 1].min(1) - ys[0]) / dy), 0, ny).astype(np.int64)
    j1 = np.clip(np.floor((T[:, :, 1].max(1) - ys[0]) / dy), -1, ny - 1).astype(np.int64)
    w, h = np.maximum(i1 - i0 + 1, 0), np.maximum(j1 - j0 + 1, 0)
    n = w * h  # grid points in each triangle's bounding box
    sign = 1.0 if lowest else -1.0  # the highest height is the least of the negated
    Z = np.full(nx * ny, np.inf)
    chunk = (np.cumsum(n) - n) // chunk_pairs
    for sel in np.split(np.arange(len(n)), np.flatnonzero(np.diff(chunk)) + 1):
        m = n[sel]
        tri = np.repeat(sel, m)
        k = np.arange(m.sum()) - np.repeat(np.cumsum(m) - m, m)
        ii = i0[tri] + k % np.maximum(w[tri], 1)
        jj = j0[tri] + k // np.maximum(w[tri], 1)
        A, B, C, d = T[tri, 0], T[tri, 1], T[tri, 2], det[tri]
        px, py = xs[ii] - A[:, 0], ys[jj] - A[:, 1]
        l1 = (px * (C[:, 1] - A[:, 1]) - (C[:, 0] - A[:, 0]) * py) / d
        l2 = ((B[:, 0] - A[:, 0]) * py - px * (B[:, 1] - A[:, 1])) / d
        l0 = 1.0 - l1 - l2
        inside = (l0 >= -1e-12) & (l1 >= -1e-12) & (l2 >= -1e-12)
        z = l0 * A[:, 2] + l1 * B[:, 2] + l2 * C[:, 2]
        np.minimum.at(Z, (jj * nx + ii)[inside], sign * z[inside])
    Z[np.isinf(Z)] = np.nan
    return sign * Z.reshape(ny, nx)
