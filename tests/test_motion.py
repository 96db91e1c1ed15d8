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
    time_parametrize_through,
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


def _second_differences(t, q):
    dt = np.diff(t)
    vel = np.diff(q, axis=0) / dt[:, None]
    return vel, np.diff(vel, axis=0) / (0.5 * (dt[1:] + dt[:-1]))[:, None]


def test_through_parametrisation_stays_within_velocity_and_acceleration_limits(dual_panda):
    """toppra along a dense curve and along a polyline with a sharp corner: uniform rows,
    at rest at both ends, every joint within its limits by finite differences (as the
    validator measures), ends exact; the rows stay near the polyline."""
    robot = dual_panda.robot("assemble")
    v = 0.5 * robot.velocity_limits
    a = np.minimum(2.0 * robot.velocity_limits, robot.acceleration_limits)
    s = np.linspace(0.0, 1.0, 120)[:, None]
    curve = robot.rest_q + 0.4 * np.sin(3.0 * s + np.arange(robot.dof))
    corner = [robot.rest_q, robot.rest_q + 0.3, robot.rest_q + 0.3 - 0.3 * np.eye(robot.dof)[0]]
    corner_dense = np.vstack(
        [np.linspace(p, q, 30, endpoint=False) for p, q in itertools.pairwise(corner)]
        + [corner[-1][None]]
    )
    for path in (curve, corner_dense):
        rows = time_parametrize_through(list(path), v, a, dt=0.02)
        assert rows is not None
        t, q = rows
        assert np.allclose(np.diff(t), np.diff(t)[0]) and np.all(np.diff(t) > 0)
        assert np.allclose(q[0], path[0]) and np.allclose(q[-1], path[-1])
        vel, acc = _second_differences(t, q)
        assert np.all(np.abs(vel) <= v * 1.02)
        assert np.all(np.abs(acc) <= a * 1.05)
        assert np.abs(vel[0]).max() <= a.max() * 0.02 * 1.05  # starts from rest
        # every row lies near the densified polyline (the spline's deviation is small)
        lin = np.vstack([np.linspace(p, q, 10) for p, q in itertools.pairwise(path)])
        gap = np.min(np.linalg.norm(q[:, None, :] - lin[None], axis=2), axis=1)
        assert gap.max() < 0.01


def test_bulk_check_agrees_with_one_configuration_at_a_time(dual_panda):
    """first_colliding (chunks, broad phases in numpy) finds exactly the configurations
    collisions() finds one by one: with the other arm, a carried box, bodies the arm or
    the carried box may touch, and configurations outside the joint limits."""
    from assemblyopt.solvers.motion import Attached

    scene, q0, _ = _scene(dual_panda)
    robot = scene.robot
    box = BodyGroup.boxes({"carried": ("part", (0.05, 0.05, 0.12))})
    rng = np.random.default_rng(2)
    variants = [
        {},
        {"attached": Attached(box, make_pose(translation=(0, 0, 0.07)))},
        {
            "attached": Attached(box, make_pose(translation=(0, 0, 0.07)), frozenset({"table"})),
            "robot_may_touch": frozenset({"block"}),
        },
    ]
    for kw in variants:
        s = ArmScene(robot, scene.checker, scene.obstacles, scene.other, **kw)
        qs = [q0 + rng.normal(0.0, 0.9, robot.dof) for _ in range(150)]
        one_by_one = [bool(s.collisions(q)) for q in qs]
        assert 10 < sum(one_by_one) < 140  # both kinds are there
        for i in range(0, 150, 7):
            expected = next((k for k, hit in enumerate(one_by_one[i:]) if hit), -1)
            assert s.first_colliding(qs[i:]) == expected


def test_shortcut_skips_known_blocked_segments_and_gives_the_plain_result(dual_panda):
    """Shortcutting with its memo of blocked segments gives exactly the path of the plain
    algorithm (every draw checked), with fewer segment checks."""
    scene, q0, q1 = _scene(dual_panda)
    path = rrt_connect(scene, q0, q1, seed=3)
    assert path is not None and len(path) >= 4
    checks, counts = [], []
    free = scene.segment_free

    def counted(a, b):
        checks.append(1)
        return free(a, b)

    scene.segment_free = counted
    for seed in range(3):
        checks.clear()
        fast = shortcut(scene, path, iterations=200, seed=seed)
        n_fast = len(checks)
        # the plain algorithm
        rng = np.random.default_rng(seed)
        plain, n_plain = list(path), 0
        for _ in range(200):
            if len(plain) < 3:
                break
            i, j = sorted(rng.choice(len(plain), size=2, replace=False))
            if j - i < 2:
                continue
            n_plain += 1
            if free(plain[i], plain[j]):
                plain = plain[: i + 1] + plain[j:]
        assert len(fast) == len(plain) and all(a is b for a, b in zip(fast, plain, strict=True))
        assert n_fast <= n_plain
        counts.append((n_fast, n_plain))
    assert any(a < b for a, b in counts), counts


def test_stored_rows_of_a_motion_at_the_limit_stay_within_it(dual_panda):
    """A UR5's acceleration limit is the one its motions are planned at (no published
    per-joint figures: twice the velocity limits). Stored as plan.json stores rows (times
    to 1 µs after the start time of the motion, joints to 1 nrad), profiles planned at the
    limit read up to 0.06 % over it; planned within MotionConfig.acceleration_margin of it,
    they read within it, as the validator measures them."""
    from assemblyopt.solvers.arm_motions import MotionConfig
    from assemblyopt.solvers.motion import rate_ratios, time_parametrize
    from assemblyopt.workcell import load_workcell

    robot = load_workcell("dual_ur5").robot("assemble")
    rng = np.random.default_rng(0)
    worst = {}
    for margin in (1.0, MotionConfig().acceleration_margin):
        a = np.minimum(2.0 * robot.velocity_limits, margin * robot.acceleration_limits)
        ratios = []
        for _ in range(30):
            path = [robot.rest_q + rng.normal(0.0, 0.5, robot.dof) for _ in range(4)]
            t, q = time_parametrize(path, 0.5 * robot.velocity_limits, a, dt=0.02)
            t, q = np.round(t + 7.123456789, 6), np.round(q, 9)
            ratios.append(rate_ratios(t, q, robot.velocity_limits, robot.acceleration_limits)[1])
        worst[margin] = max(ratios)
    assert worst[1.0] > 1.0  # the rounding alone reads over the limit
    assert worst[MotionConfig().acceleration_margin] <= 1.0
