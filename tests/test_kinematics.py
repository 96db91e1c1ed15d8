"""CasADi transcription vs Pinocchio, and vs CasADi's own autodiff and finite differences."""

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest

from assemblyopt.formulations.kinematics import CasadiKinematics, UnsupportedJoint

REFS = {
    "local_world_aligned": pin.LOCAL_WORLD_ALIGNED,
    "world": pin.WORLD,
    "local": pin.LOCAL,
}


@pytest.mark.parametrize("role", ["assemble", "hold"])
def test_fk_and_jacobians_match_pinocchio_on_100_configurations(any_workcell, role):
    robot = any_workcell.robot(role)
    for model in (robot.arm_model, robot.model):  # arm only, and with finger joints
        kin = CasadiKinematics.from_pinocchio(model)
        data = model.createData()
        rng = np.random.default_rng(7)
        frames = [robot.tcp_frame, model.frames[model.nframes // 2].name]
        worst = 0.0
        for _ in range(100):
            lo = np.maximum(model.lowerPositionLimit, -np.pi)
            hi = np.minimum(model.upperPositionLimit, np.pi)
            q = rng.uniform(lo, hi)
            pin.framesForwardKinematics(model, data, q)
            for frame in frames:
                fid = model.getFrameId(frame)
                worst = max(
                    worst, np.abs(kin.pose_numeric(frame, q) - data.oMf[fid].homogeneous).max()
                )
                for ref, pref in REFS.items():
                    J = pin.computeFrameJacobian(model, data, q, fid, pref)
                    worst = max(worst, np.abs(kin.jacobian_numeric(frame, q, ref) - J).max())
        assert worst < 1e-10, (any_workcell.name, model.nq, worst)


def test_position_jacobian_matches_autodiff_and_finite_differences(dual_panda):
    robot = dual_panda.robot("assemble")
    kin = CasadiKinematics.from_pinocchio(robot.arm_model)
    _, p = kin.frame_pose(robot.tcp_frame, kin.q)
    autodiff = ca.Function("jp", [kin.q], [ca.jacobian(p, kin.q)])
    q = robot.rest_q + 0.1
    J = kin.jacobian_numeric(robot.tcp_frame, q)
    assert np.allclose(np.asarray(autodiff(q)), J[:3], atol=1e-12)
    h = 1e-6
    fd = np.column_stack(
        [
            (
                kin.pose_numeric(robot.tcp_frame, q + h * e)[:3, 3]
                - kin.pose_numeric(robot.tcp_frame, q - h * e)[:3, 3]
            )
            / (2 * h)
            for e in np.eye(robot.dof)
        ]
    )
    assert np.allclose(fd, J[:3], atol=1e-8)


def test_expressions_work_with_mx_symbols(dual_panda):
    robot = dual_panda.robot("hold")
    kin = CasadiKinematics.from_pinocchio(robot.arm_model)
    q = ca.MX.sym("q", robot.dof)
    _, p = kin.frame_pose(robot.tcp_frame, q)
    f = ca.Function("f", [q], [p])
    assert np.allclose(
        np.asarray(f(robot.rest_q)).ravel(), robot.fk(robot.rest_q)[:3, 3], atol=1e-12
    )


def test_unknown_frame_and_unsupported_joint(dual_panda):
    kin = CasadiKinematics.from_pinocchio(dual_panda.robot("assemble").arm_model)
    with pytest.raises(KeyError, match="panda_hand_tcp"):
        kin.fk("nope")
    model = pin.Model()
    model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "floating")
    with pytest.raises(UnsupportedJoint, match="floating"):
        CasadiKinematics.from_pinocchio(model)


@pytest.mark.parametrize("role", ["assemble", "hold"])
def test_batched_forward_kinematics_matches_pinocchio_config_by_config(any_workcell, role):
    robot = any_workcell.robot(role)
    rng = np.random.default_rng(3)
    qs = np.array([robot.random_q(rng) for _ in range(40)])
    apertures = rng.uniform(0.0, 0.08, len(qs))
    P = robot.geometry_placements_many(qs, apertures)
    ref = np.stack([robot.geometry_placements(q, a) for q, a in zip(qs, apertures, strict=True)])
    assert P.shape == ref.shape and np.abs(P - ref).max() < 1e-12
    one = robot.geometry_placements_many(qs, 0.03)  # one aperture for all
    assert np.abs(one[5] - robot.geometry_placements(qs[5], 0.03)).max() < 1e-12
    T = robot.fk_many(qs)
    assert np.abs(T - np.stack([robot.fk(q) for q in qs])).max() < 1e-12
    # fewer configurations than BATCH_MIN go through Pinocchio: the same numbers
    assert np.abs(robot.geometry_placements_many(qs[:2], 0.03) - one[:2]).max() < 1e-12


def test_self_collision_broad_phase_never_hides_a_self_collision(any_workcell):
    from assemblyopt.collision import CollisionChecker

    robot, checker = any_workcell.robot("assemble"), CollisionChecker()
    rng = np.random.default_rng(5)
    qs = np.array([robot.random_q(rng) for _ in range(600)])
    P = robot.geometry_placements_many(qs, 0.02)
    near = checker.self_pairs_near(robot, P)
    hit = np.array([bool(robot.self_collisions_full(robot.q_full(q, 0.02))) for q in qs])
    assert hit.sum() >= 10 and (~near).sum() >= 10  # both cases are met
    assert not np.any(hit & ~near)
    for k in range(0, 600, 37):  # with the poses given, the same verdict as without
        with_poses = checker.self_collisions(robot, qs[k], 0.02, P[k])
        assert with_poses == checker.self_collisions(robot, qs[k], 0.02)
