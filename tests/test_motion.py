"""Joint-space planning around an obstacle, shortcutting, time parametrisation."""

import itertools

import numpy as np

from assemblyopt.collision import BodyGroup, CollisionChecker
from assemblyopt.geometry import make_pose
from assemblyopt.solvers.motion import (
    ArmScene,
    path_length,
    rrt_connect,
    shortcut,
    time_parametrize,
)


def _scene(dual_panda, with_block=True):
    robot = dual_panda.robot("assemble")
    checker = CollisionChecker(dual_panda.buffers_m)
    table = BodyGroup.boxes({"table": ("table", dual_panda.table.size_m)})
    obstacles = [(table, dual_panda.table.T_world_table[None])]
    q0 = robot.rest_q.copy()
    q1 = q0.copy()
    q1[0] += 1.2  # swing the arm about its base
    if with_block:
        # a tall block where the hand passes when swinging straight
        mid = q0.copy()
        mid[0] += 0.6
        p = robot.fk(mid)[:3, 3]
        block = BodyGroup.boxes({"block": ("part", (0.04, 0.04, 0.3))})
        obstacles.append((block, make_pose(translation=(p[0], p[1], 0.5))[None]))
    other = dual_panda.robot("hold")
    return ArmScene(robot, checker, obstacles, (other, other.rest_q, 0.04)), q0, q1


def test_rrt_connect_finds_a_free_path_around_a_block(dual_panda):
    scene, q0, q1 = _scene(dual_panda)
    assert not scene.segment_free(q0, q1)  # the straight swing hits the block
    path = rrt_connect(scene, q0, q1, seed=1)
    assert path is not None
    assert np.allclose(path[0], q0) and np.allclose(path[-1], q1)
    # independent re-check at a finer resolution with a fresh checker
    fine, _, _ = _scene(dual_panda)
    fine.max_joint_step_rad, fine.max_tcp_step_m = 0.005, 0.002
    assert all(fine.segment_free(a, b) for a, b in itertools.pairwise(path))
    smooth = shortcut(scene, path, iterations=60, seed=2)
    assert path_length(smooth) <= path_length(path) + 1e-9
    assert all(fine.segment_free(a, b) for a, b in itertools.pairwise(smooth))
    # same seed, same path
    again = rrt_connect(_scene(dual_panda)[0], q0, q1, seed=1)
    assert len(again) == len(path) and all(
        np.allclose(a, b) for a, b in zip(again, path, strict=True)
    )


def test_free_straight_motion_is_one_segment(dual_panda):
    scene, q0, q1 = _scene(dual_panda, with_block=False)
    assert rrt_connect(scene, q0, q1) == [q0, q1]
    steps = scene.interpolate(q0, q1)
    dq = np.abs(np.diff(np.array(steps), axis=0)).max()
    dp = max(
        np.linalg.norm(scene.robot.fk(b)[:3, 3] - scene.robot.fk(a)[:3, 3])
        for a, b in itertools.pairwise(steps)
    )
    assert dq <= 0.02 + 1e-12 and dp <= 0.005 + 1e-9


def test_time_parametrisation_respects_limits(dual_panda):
    robot = dual_panda.robot("assemble")
    rng = np.random.default_rng(0)
    path = [robot.rest_q + rng.normal(0, 0.4, robot.dof) for _ in range(4)]
    v = robot.velocity_limits
    a = np.full(robot.dof, 5.0)
    t, q = time_parametrize(path, v, a, dt=0.002)
    assert np.all(np.diff(t) > 0)
    for w in path:  # every waypoint is passed (and stopped at)
        assert np.min(np.linalg.norm(q - w, axis=1)) < 1e-9
    vel = np.diff(q, axis=0) / np.diff(t)[:, None]
    assert np.all(np.abs(vel) <= v * 1.001 + 1e-9)
    acc = np.diff(vel, axis=0) / np.diff(t)[1:, None]
    assert np.percentile(np.abs(acc) / a, 99) <= 1.05  # finite differences at the kinks aside
