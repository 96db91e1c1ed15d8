"""Trajectory optimisation of a joint-space path (CasADi + IPOPT) with sphere clearance.

After RRT-Connect and shortcutting, a path is resampled into ``waypoints`` configurations
and optimised: minimise its squared length plus a smoothness term (squared second
differences), endpoints fixed, within joint limits, keeping every link sphere (and the
spheres of a carried part) at least ``margin_m`` away from obstacle spheres and above the
table plane. Only sphere–obstacle pairs within ``activation_m`` of each other near the
initial path enter the program. The result is then checked with the exact meshes at the
validator's resolution; the caller keeps the original path when that check fails.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import coal
import numpy as np
import pinocchio as pin
from assemblyopt.formulations.kinematics import CasadiKinematics
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from assemblyopt.geometry import Mat4
from assemblyopt.robots import Robot


@dataclass(frozen=True)
class TrajOptConfig:
    """Settings of the path optimisation (metres, radians)."""

    waypoints: int = 12
    #: clearance kept between the sphere models, beyond their radii
    margin_m: float = 0.01
    #: sphere-obstacle pairs closer than this near the initial path enter the program
    activation_m: float = 0.08
    smooth_weight: float = 2.0
    max_iterations: int = 80
    #: obstacle surfaces are reduced to one sphere per voxel of this size
    voxel_m: float = 0.02
    #: obstacle spheres constrained per link sphere and evaluation point (the closest)
    nearest: int = 2
    #: where inside each segment clearance is also imposed (fractions of the segment)
    segment_checks: tuple[float, ...] = (1 / 3, 2 / 3)


def geometry_points(geom: coal.CollisionGeometry, spacing_m: float = 0.01) -> NDArray:
    """Points on a Coal geometry in its own frame: mesh vertices, or a box's surface grid."""
    if isinstance(geom, coal.Box):
        h = np.asarray(geom.halfSide, float)
        axes = [np.linspace(-x, x, max(2, int(np.ceil(2 * x / spacing_m)) + 1)) for x in h]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        on_face = np.any(np.isclose(np.abs(grid), h, atol=1e-12), axis=1)
        return grid[on_face]
    if hasattr(geom, "num_vertices"):
        return np.asarray(geom.vertices(), float)
    geom.computeLocalAABB()
    lo, hi = np.asarray(geom.aabb_local.min_), np.asarray(geom.aabb_local.max_)
    return np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )


def voxel_spheres(points: NDArray, voxel_m: float) -> tuple[NDArray, NDArray]:
    """One sphere per occupied voxel: centre = voxel centre, radius = half its diagonal."""
    if len(points) == 0:
        return np.zeros((0, 3)), np.zeros(0)
    keys = np.unique(np.floor(points / voxel_m).astype(np.int64), axis=0)
    centres = (keys + 0.5) * voxel_m
    return centres, np.full(len(centres), voxel_m * np.sqrt(3) / 2)


def cover_spheres(points: NDArray, max_radius_m: float = 0.05) -> tuple[NDArray, NDArray]:
    """A few spheres covering ``points``: bins along the principal axis, each bin's sphere
    centred on its bounding-box centre with the radius reaching its farthest point."""
    c = points.mean(0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    s = (points - c) @ vt[0]
    length = float(s.max() - s.min())
    k = max(1, int(np.ceil(length / (1.5 * max_radius_m))))
    edges = np.linspace(s.min(), s.max() + 1e-12, k + 1)
    centres, radii = [], []
    for a, b in itertools.pairwise(edges):
        pts = points[(s >= a) & (s <= b)]
        if len(pts) == 0:
            continue
        m = (pts.min(0) + pts.max(0)) / 2
        centres.append(m)
        radii.append(float(np.linalg.norm(pts - m, axis=1).max()))
    return np.array(centres), np.array(radii)


@dataclass
class LinkSpheres:
    """Spheres fixed to the arm model's joints: ``centres`` in their joint's frame."""

    joints: NDArray[np.int64]
    centres: NDArray[np.float64]
    radii: NDArray[np.float64]

    @classmethod
    def of_robot(
        cls, robot: Robot, aperture_m: float, extra: tuple[NDArray, Mat4] | None = None
    ) -> LinkSpheres:
        """Spheres of every moving body (arm, hand, fingers at ``aperture_m``), plus
        optionally points of a carried body (``extra = (points in body frame, T_tcp_body)``)."""
        am = robot.arm_model
        data = am.createData()
        q0 = robot.rest_q
        pin.forwardKinematics(am, data, q0)
        placements = robot.geometry_placements(q0, aperture_m)
        arm_index = {name: i for i, name in enumerate(am.names)}
        joints, centres, radii = [], [], []
        for gi, obj in enumerate(robot.geometry.geometryObjects):
            if robot.body_classes[gi] == "base":
                continue
            j = obj.parentJoint
            while robot.model.names[j] not in arm_index:  # finger joints hang off the hand
                j = robot.model.parents[j]
            ja = arm_index[robot.model.names[j]]
            T_joint_geom = np.linalg.inv(data.oMi[ja].homogeneous) @ placements[gi]
            pts = geometry_points(obj.geometry)
            pts = pts @ T_joint_geom[:3, :3].T + T_joint_geom[:3, 3]
            c, r = cover_spheres(pts)
            joints += [ja] * len(c)
            centres.append(c)
            radii.append(r)
        if extra is not None:
            pts_body, T_tcp_body = extra
            fid = am.getFrameId(robot.tcp_frame)
            frame = am.frames[fid]
            T_joint_body = frame.placement.homogeneous @ T_tcp_body
            pts = pts_body @ T_joint_body[:3, :3].T + T_joint_body[:3, 3]
            c, r = cover_spheres(pts, max_radius_m=0.03)
            joints += [int(frame.parentJoint)] * len(c)
            centres.append(c)
            radii.append(r)
        return cls(np.array(joints), np.vstack(centres), np.concatenate(radii))

    def world(self, robot: Robot, q: NDArray) -> NDArray:
        """Sphere centres in the world at ``q`` (numeric)."""
        am = robot.arm_model
        data = am.createData()
        pin.forwardKinematics(am, data, q)
        out = np.empty_like(self.centres)
        for j in np.unique(self.joints):
            M = data.oMi[int(j)]
            sel = self.joints == j
            out[sel] = self.centres[sel] @ np.asarray(M.rotation).T + np.asarray(M.translation)
        return out

    def function(self, robot: Robot) -> ca.Function:
        """CasADi function q -> (n, 3) sphere centres in the world."""
        kin = CasadiKinematics.from_pinocchio(robot.arm_model)
        q = ca.SX.sym("q", robot.dof)
        poses = kin.joint_poses(q, int(self.joints.max()))
        rows = []
        for j, c in zip(self.joints, self.centres, strict=True):
            R, p = poses[int(j)]
            rows.append(ca.transpose(p + ca.mtimes(R, ca.DM(c))))
        return ca.Function("sphere_centres", [q], [ca.vertcat(*rows)])


def resample(path: list[NDArray], n: int) -> NDArray:
    """``n`` configurations evenly spaced by joint-space arc length along the path."""
    P = np.asarray(path, float)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, P[:, j]) for j in range(P.shape[1])], axis=1)


def optimize_path(
    robot: Robot,
    spheres: LinkSpheres,
    centres_fn: ca.Function,
    path: list[NDArray],
    obstacle_centres: NDArray,
    obstacle_radii: NDArray,
    floor_z: float | None,
    config: TrajOptConfig,
    margin_m: float | None = None,
) -> tuple[NDArray | None, dict[str, Any]]:
    """Optimise ``path``; returns (waypoints or None, stats). Not yet checked exactly.

    Clearance is imposed at every free waypoint and at ``segment_checks`` inside every segment,
    for each link sphere against its ``nearest`` closest obstacle spheres within
    ``activation_m``.
    """
    c = config
    margin = c.margin_m if margin_m is None else margin_m
    t0 = time.perf_counter()
    X0 = resample(path, c.waypoints)
    n, dof = X0.shape
    # the first and last segments stay on the original path (they leave and reach tight
    # spots, where the conservative spheres cannot tell free from blocked)
    m = n - 4
    x = ca.SX.sym("x", m * dof)
    rows = (
        [ca.DM(X0[0]), ca.DM(X0[1])]
        + [x[k * dof : (k + 1) * dof] for k in range(m)]
        + [ca.DM(X0[-2]), ca.DM(X0[-1])]
    )
    # evaluation points: the free waypoints and three points inside every segment
    # that touches one
    evals = [(rows[k], X0[k]) for k in range(2, n - 2)]
    for k in range(1, n - 2):
        for a in config.segment_checks:
            evals.append(((1 - a) * rows[k] + a * rows[k + 1], (1 - a) * X0[k] + a * X0[k + 1]))
    tree = cKDTree(obstacle_centres) if len(obstacle_centres) else None
    g, lbg = [], []
    pairs = 0
    for q_sym, q_num in evals:
        W = spheres.world(robot, q_num)
        C = None
        if tree is not None:
            dist, idx = tree.query(W, k=min(c.nearest, len(obstacle_centres)))
            dist, idx = np.atleast_2d(dist.T).T, np.atleast_2d(idx.T).T
            for s_idx in range(len(W)):
                for d, o in zip(dist[s_idx], idx[s_idx], strict=True):
                    gap = d - spheres.radii[s_idx] - obstacle_radii[o]
                    if gap >= c.activation_m:
                        continue
                    if C is None:
                        C = centres_fn(q_sym)
                    need = spheres.radii[s_idx] + obstacle_radii[o] + min(margin, max(gap, 0.0))
                    diff = ca.transpose(C[s_idx, :]) - ca.DM(obstacle_centres[o])
                    g.append(ca.sumsqr(diff))
                    lbg.append(need**2)
                    pairs += 1
        if floor_z is not None:
            z_need = np.minimum(floor_z + spheres.radii + margin, W[:, 2])
            if C is None:
                C = centres_fn(q_sym)
            g.append(C[:, 2])
            lbg += list(z_need)
    d1 = [rows[k + 1] - rows[k] for k in range(n - 1)]
    d2 = [rows[k + 1] - 2 * rows[k] + rows[k - 1] for k in range(1, n - 1)]
    f = sum(ca.sumsqr(d) for d in d1) + c.smooth_weight * sum(ca.sumsqr(d) for d in d2)
    G = ca.vertcat(*g) if g else ca.SX.zeros(0)
    t_build = time.perf_counter()
    solver = ca.nlpsol(
        "trajopt",
        "ipopt",
        {"x": x, "f": f, "g": G},
        {
            "print_time": False,
            "ipopt": {
                "print_level": 0,
                "max_iter": c.max_iterations,
                "sb": "yes",
                "tol": 1e-5,
            },
        },
    )
    lo = np.tile(robot.lower_limits, m)
    hi = np.tile(robot.upper_limits, m)
    res = solver(x0=X0[2:-2].reshape(-1), lbx=lo, ubx=hi, lbg=np.asarray(lbg, float), ubg=np.inf)
    t_solve = time.perf_counter()
    status = solver.stats()["return_status"]
    stats: dict[str, Any] = {
        "pairs": pairs,
        "waypoints": n,
        "margin_m": margin,
        "status": status,
        "iterations": int(solver.stats().get("iter_count", 0)),
        "build_seconds": round(t_build - t0, 4),
        "nlpsol_seconds": round(t_solve - t_build, 4),
    }
    X_opt = None
    if solver.stats()["success"]:
        X_opt = np.vstack([X0[:2], np.asarray(res["x"]).reshape(m, dof), X0[-2:]])
    stats["seconds"] = round(time.perf_counter() - t0, 4)
    return X_opt, stats
