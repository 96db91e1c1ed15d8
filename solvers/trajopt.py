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
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from assemblyopt.formulations.kinematics import CasadiKinematics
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
    max_iterations: int = 50
    #: obstacle surfaces are reduced to one sphere per voxel of this size
    voxel_m: float = 0.02
    #: obstacle spheres constrained per link sphere and evaluation point (the closest)
    nearest: int = 2
    #: where inside each segment clearance is also imposed (fractions of the segment)
    segment_checks: tuple[float, ...] = (1 / 3, 2 / 3)
    #: re-solves with the pairs a solution brought into contact
    outer_rounds: int = 1
    #: paths at most this much longer than the straight joint segment are left as they are
    min_gain: float = 0.05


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


def _active_pairs(
    tree: cKDTree | None,
    W0: list[NDArray],
    radii: NDArray,
    obstacle_radii: NDArray,
    c: TrajOptConfig,
) -> set[tuple[int, int, int]]:
    """(evaluation point, link sphere, obstacle sphere) within ``activation_m`` on the
    initial path, among each link sphere's ``nearest`` obstacle spheres."""
    pairs: set[tuple[int, int, int]] = set()
    if tree is None:
        return pairs
    kq = min(c.nearest, tree.n)
    for ei, W in enumerate(W0):
        dist, idx = tree.query(W, k=kq)
        dist, idx = dist.reshape(len(W), -1), idx.reshape(len(W), -1)
        for s_idx in range(len(W)):
            for d, o in zip(dist[s_idx], idx[s_idx], strict=True):
                if d - radii[s_idx] - obstacle_radii[o] < c.activation_m:
                    pairs.add((ei, s_idx, int(o)))
    return pairs


def _new_contacts(
    tree: cKDTree | None,
    W_opt: list[NDArray],
    pairs: set[tuple[int, int, int]],
    gaps: Any,
    radii: NDArray,
    obstacle_radii: NDArray,
) -> set[tuple[int, int, int]]:
    """Pairs in contact at the solution's evaluation points that are not constrained."""
    new: set[tuple[int, int, int]] = set()
    if tree is None:
        return new
    for ei, W in enumerate(W_opt):
        for s_idx, near in enumerate(tree.query_ball_point(W, radii + float(obstacle_radii.max()))):
            for o in near:
                key = (ei, s_idx, int(o))
                if key not in pairs and gaps(W, s_idx, o) < 0.0:
                    new.add(key)
    return new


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

    Clearance is imposed at every free waypoint and at ``segment_checks`` inside every
    segment, for each link sphere against its ``nearest`` closest obstacle spheres within
    ``activation_m`` of the initial path. Pairs that the solution brings into contact
    although they were not constrained are added and the program solved again, warm
    started (up to ``outer_rounds`` times), so the result keeps every sphere clear at the
    evaluation points.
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
    # evaluation points (k, a): (1 - a) X[k] + a X[k + 1]
    evals = [(k, 0.0) for k in range(2, n - 2)]
    evals += [(k, a) for k in range(1, n - 2) for a in c.segment_checks]
    tree = cKDTree(obstacle_centres) if len(obstacle_centres) else None

    def at(X: NDArray, e: tuple[int, float]) -> NDArray:
        k, a = e
        return (1 - a) * X[k] + a * X[k + 1]

    W0 = [spheres.world(robot, at(X0, e)) for e in evals]

    def gaps(W: NDArray, s_idx: int, o: int) -> float:
        return float(
            np.linalg.norm(W[s_idx] - obstacle_centres[o])
            - spheres.radii[s_idx]
            - obstacle_radii[o]
        )

    pairs = _active_pairs(tree, W0, spheres.radii, obstacle_radii, c)
    floor_need = None
    if floor_z is not None:
        floor_need = [np.minimum(floor_z + spheres.radii + margin, W[:, 2]) for W in W0]
    lo = np.tile(robot.lower_limits, m)
    hi = np.tile(robot.upper_limits, m)
    d1 = [rows[k + 1] - rows[k] for k in range(n - 1)]
    d2 = [rows[k + 1] - 2 * rows[k] + rows[k - 1] for k in range(1, n - 1)]
    f = sum(ca.sumsqr(d) for d in d1) + c.smooth_weight * sum(ca.sumsqr(d) for d in d2)
    C_sym = {ei: None for ei in range(len(evals))}

    def centres(ei: int) -> Any:
        if C_sym[ei] is None:
            k, a = evals[ei]
            C_sym[ei] = centres_fn((1 - a) * rows[k] + a * rows[k + 1])
        return C_sym[ei]

    x_start = X0[2:-2].reshape(-1)
    X_opt = None
    stats: dict[str, Any] = {"waypoints": n, "margin_m": margin, "rounds": 0, "iterations": 0}
    for _ in range(1 + c.outer_rounds):
        stats["rounds"] += 1
        g, lbg = [], []
        for ei, s_idx, o in sorted(pairs):
            gap0 = gaps(W0[ei], s_idx, o)
            need = spheres.radii[s_idx] + obstacle_radii[o] + min(margin, max(gap0, 0.0))
            diff = ca.transpose(centres(ei)[s_idx, :]) - ca.DM(obstacle_centres[o])
            g.append(ca.sumsqr(diff))
            lbg.append(need**2)
        if floor_need is not None:
            for ei in range(len(evals)):
                g.append(centres(ei)[:, 2])
                lbg += list(floor_need[ei])
        G = ca.vertcat(*g) if g else ca.SX.zeros(0)
        solver = ca.nlpsol(
            "trajopt",
            "ipopt",
            {"x": x, "f": f, "g": G},
            {
                "print_time": False,
                "ipopt": {"print_level": 0, "max_iter": c.max_iterations, "sb": "yes", "tol": 1e-5},
            },
        )
        res = solver(x0=x_start, lbx=lo, ubx=hi, lbg=np.asarray(lbg, float), ubg=np.inf)
        st = solver.stats()
        stats["status"] = st["return_status"]
        stats["iterations"] += int(st.get("iter_count", 0))
        stats["pairs"] = len(pairs)
        if not st["success"]:
            X_opt = None
            break
        x_start = np.asarray(res["x"]).reshape(-1)
        X_opt = np.vstack([X0[:2], x_start.reshape(m, dof), X0[-2:]])
        # pairs the solution brought into contact that were not constrained
        W_opt = [spheres.world(robot, at(X_opt, e)) for e in evals] if tree is not None else []
        new = _new_contacts(tree, W_opt, pairs, gaps, spheres.radii, obstacle_radii)
        if not new:
            break
        pairs |= new
    stats["seconds"] = round(time.perf_counter() - t0, 4)
    return X_opt, stats
