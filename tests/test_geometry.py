import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from assemblyopt.collision import densify_path
from assemblyopt.geometry import (
    invert_pose,
    make_pose,
    matrix_from_quat_wxyz,
    pose_from_json,
    pose_to_json,
    quat_wxyz_from_matrix,
    rotation_distance,
    rpy_matrix,
)


def test_quaternion_matches_scipy_on_random_rotations():
    for R in Rotation.random(200, random_state=3).as_matrix():
        q = quat_wxyz_from_matrix(R)
        x, y, z, w = Rotation.from_matrix(R).as_quat()
        ref = np.array([w, x, y, z]) * (1 if w >= 0 else -1)
        assert np.allclose(q, ref, atol=1e-12)
        assert q[0] >= 0
        assert np.allclose(matrix_from_quat_wxyz(q), R, atol=1e-12)


def test_pose_json_round_trip_and_inverse():
    T = make_pose(rpy_matrix(0.3, -1.2, 2.9), [0.1, -0.2, 0.3])
    back = pose_from_json(pose_to_json(T))
    assert np.allclose(back, T, atol=1e-11)
    assert np.allclose(invert_pose(T) @ T, np.eye(4), atol=1e-12)
    with pytest.raises(ValueError, match="quat_wxyz"):
        pose_from_json({"xyz": [0, 0, 0]})


def test_rotation_distance_is_geodesic_angle():
    R = rpy_matrix(0.0, 0.0, 0.7)
    assert rotation_distance(np.eye(3), R) == pytest.approx(0.7)
    assert rotation_distance(R, R) == pytest.approx(0.0, abs=1e-7)
    assert rotation_distance(np.eye(3), rpy_matrix(np.pi, 0, 0)) == pytest.approx(np.pi)


def test_densify_path_respects_step_bounds():
    T0 = np.eye(4)
    T1 = make_pose(rpy_matrix(0.0, 0.5, 0.0), [0.0, 0.0, 0.05])
    path = densify_path([T0, T1], max_step_m=1e-3, max_step_rad=0.01)
    assert np.allclose(path[0], T0) and np.allclose(path[-1], T1)
    for A, B in itertools.pairwise(path):
        assert np.linalg.norm(B[:3, 3] - A[:3, 3]) <= 1e-3 + 1e-12
        assert rotation_distance(A[:3, :3], B[:3, :3]) <= 0.01 + 1e-9
    assert len(path) >= 51
