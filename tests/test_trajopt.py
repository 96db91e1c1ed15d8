"""Trajectory optimisation: the sphere model against Pinocchio, and a path around a block."""

from __future__ import annotations

import itertools

import numpy as np

from assemblyopt.solvers.motion import path_length, rrt_connect, shortcut
from assemblyopt.solvers.trajopt import (
    LinkSpheres,
    TrajOptConfig,
    geometry_points,
    optimize_path,
    voxel_spheres,
)
from tests.test_motion import _scene


def test_link_spheres_cover_every_vertex_and_match_casadi(any_workcell) -> None:
    robot = any_workcell.robot("assemble")
    ap = 0.04
    spheres = LinkSpheres.of_robot(robot, ap)
    fn = spheres.function(robot)
    rng = np.random.default_rng(4)
    for _ in range(5):
        q = robot.random_q(rng)
        W = spheres.world(robot, q)
        # CasADi transcription vs Pinocchio forward kinematics
        assert np.abs(np.asarray(fn(q)) - W).max() < 1e-9
        # every vertex of every moving body lies in some sphere (independent placements)
        P = robot.geometry_placements(q, ap)
        for i, obj in enumerate(robot.geometry.geometryObjects):
            if robot.body_classes[i] == "base":
                continue
            pts = geometry_points(obj.geometry) @ P[i][:3, :3].T + P[i][:3, 3]
            d = np.linalg.norm(pts[:, None] - W[None], axis=2) - spheres.radii[None]
            assert d.min(axis=1).max() < 1e-6, obj.name


def test_voxel_spheres_cover_their_points() -> None:
    pts = np.random.default_rng(0).uniform(-0.1, 0.1, (500, 3))
    c, r = voxel_spheres(pts, 0.02)
    d = np.linalg.norm(pts[:, None] - c[None], axis=2) - r[None]
    assert d.min(axis=1).max() <= 1e-12
    assert len(c) < len(pts)


def test_optimised_path_around_a_block_is_shorter_and_free(dual_panda) -> None:
    scene, q0, q1 = _scene(dual_panda)
    raw = rrt_connect(scene, q0, q1, seed=1)
    assert raw is not None
    path = shortcut(scene, raw, iterations=60, seed=2)
    robot = scene.robot
    spheres = LinkSpheres.of_robot(robot, scene.aperture_m)
    # obstacles: the block and the other arm as voxel spheres, the table as a plane
    pts = []
    for group, poses in scene.obstacles:
        for g, T in zip(group.geometries, np.asarray(poses).reshape(-1, 4, 4), strict=True):
            if group.names[0] == "table":
                continue
            pts.append(geometry_points(g) @ T[:3, :3].T + T[:3, 3])
    centres, radii = voxel_spheres(np.vstack(pts), 0.02)
    config = TrajOptConfig()
    X, stats = optimize_path(
        robot,
        spheres,
        spheres.function(robot),
        path,
        centres,
        radii,
        dual_panda.table.top_z_m,
        config,
    )
    assert stats["status"] == "Solve_Succeeded" and X is not None
    assert np.allclose(X[0], q0) and np.allclose(X[-1], q1)
    assert path_length(list(X)) <= path_length(path) * 1.05
    # the sphere model keeps its clearance at the waypoints (numeric re-check)
    for q in X[2:-2]:
        W = spheres.world(robot, q)
        gap = np.linalg.norm(W[:, None] - centres[None], axis=2) - spheres.radii[:, None] - radii
        assert gap.min() > -1e-4
    assert np.all(robot.lower_limits - 1e-9 <= X) and np.all(robot.upper_limits + 1e-9 >= X)
    # and the exact check decides whether it is kept (here it should be free)
    fine, _, _ = _scene(dual_panda)
    assert all(fine.segment_free(a, b) for a, b in itertools.pairwise(list(X)))
