import numpy as np
import pytest

from assemblyopt.collision import BodyGroup, CollisionChecker
from assemblyopt.errors import (
    ConfigError,
    FrameNotFound,
    UnknownRobot,
    UnknownWorkcell,
    WorkcellError,
)
from assemblyopt.robots import robot_data_dir
from assemblyopt.workcell import load_workcell, preset_names


def test_presets_are_listed_in_unknown_name_errors():
    with pytest.raises(UnknownWorkcell) as info:
        load_workcell("dual_kuka")
    for name in preset_names():
        assert name in str(info.value)


def test_rest_pose_is_free_of_self_table_and_other_arm_collisions(any_workcell):
    wc = any_workcell
    checker = CollisionChecker(wc.buffers_m)
    table = BodyGroup.boxes({"table": ("table", wc.table.size_m)})
    a, h = wc.robot("assemble"), wc.robot("hold")
    for r in (a, h):
        aperture = r.spec.gripper.aperture_range_m[1]
        assert checker.self_collisions(r, r.rest_q, aperture) == []
        assert checker.robot_vs_bodies(r, r.rest_q, aperture, table, wc.table.T_world_table) == []
        assert np.all(r.rest_q >= r.lower_limits) and np.all(r.rest_q <= r.upper_limits)
        # the gripper points down at rest, in front of the base
        T = r.fk(r.rest_q)
        assert T[2, 2] < -0.9
        assert T[2, 3] > 0.1
    assert checker.robot_vs_robot(a, a.rest_q, 0.04, h, h.rest_q, 0.04) == []


def test_fk_of_arm_model_matches_full_model(any_workcell):
    import pinocchio as pin

    r = any_workcell.robot("assemble")
    rng = np.random.default_rng(4)
    data = r.model.createData()
    fid = r.model.getFrameId(r.tcp_frame)
    for _ in range(20):
        q = r.random_q(rng)
        pin.framesForwardKinematics(r.model, data, r.q_full(q, 0.03))
        assert np.allclose(r.fk(q), data.oMf[fid].homogeneous, atol=1e-12)


def test_base_pose_is_applied(dual_panda):
    a = dual_panda.robot("assemble")
    base = a.fk(a.rest_q, "panda_link0")
    assert np.allclose(base[:3, 3], [0.45, 0.20, 0.0])
    assert np.allclose(base[:3, 0], [0.0, -1.0, 0.0], atol=1e-12)  # yawed -pi/2


def test_unknown_frame_lists_valid_frames(dual_panda):
    with pytest.raises(FrameNotFound, match="panda_hand_tcp"):
        dual_panda.robot("assemble").fk(np.zeros(7), "panda_tool")


def test_fingers_follow_the_aperture(any_workcell):
    r = any_workcell.robot("assemble")
    fingers = [i for i, c in enumerate(r.body_classes) if c == "finger"]
    assert fingers
    lo, hi = r.spec.gripper.aperture_range_m
    closed = r.gripper_geometry_in_tcp(lo)
    opened = r.gripper_geometry_in_tcp(hi)
    moved = [
        np.linalg.norm(To[:3, 3] - Tc[:3, 3])
        for (i, _, Tc), (_, _, To) in zip(closed, opened, strict=True)
        if i in fingers
    ]
    assert np.allclose(moved, (hi - lo) / 2, atol=1e-9)


def test_workcell_file_with_presets_and_custom_urdf(tmp_path):
    urdf = robot_data_dir() / "panda_description/urdf/panda.urdf"
    (tmp_path / "cell.yaml").write_text(
        f"""
name: custom
arms:
  assemble:
    robot: ur5
    base: {{xyz: [0.5, 0.2, 0.0], rpy: [0, 0, -1.5707963267948966]}}
  hold:
    urdf: {urdf}
    package_dirs: [{robot_data_dir().parents[1]}]
    arm_joints: [panda_joint1, panda_joint2, panda_joint3, panda_joint4,
                 panda_joint5, panda_joint6, panda_joint7]
    rest_q: [0, -0.785, 0, -2.356, 0, 1.571, 0.785]
    gripper:
      aperture_range_m: [0.0, 0.08]
      tcp_frame: panda_hand_tcp
      finger_joints: [panda_finger_joint1, panda_finger_joint2]
      hand_links: [panda_hand]
      finger_links: [panda_leftfinger, panda_rightfinger]
    base: {{xyz: [-0.5, 0.2, 0.0]}}
fixture_region: {{x_range_m: [-0.2, 0.2], y_range_m: [0.1, 0.4]}}
"""
    )
    wc = load_workcell(tmp_path / "cell.yaml")
    assert wc.robot("assemble").name == "ur5" and wc.robot("hold").dof == 7
    assert np.allclose(wc.robot("hold").T_world_base[:3, 3], [-0.5, 0.2, 0.0])
    assert wc.fixture_region.contains_xy(0.0, 0.2)


def test_bad_workcell_files(tmp_path):
    (tmp_path / "bad.yaml").write_text("arms: {assemble: {robot: kuka}, hold: {robot: panda}}")
    with pytest.raises(UnknownRobot, match="panda"):
        load_workcell(tmp_path / "bad.yaml")
    (tmp_path / "half.yaml").write_text("arms: {assemble: {robot: panda}}")
    with pytest.raises(ConfigError, match="hold"):
        load_workcell(tmp_path / "half.yaml")
    (tmp_path / "syntax.json").write_text("{arms: ")
    with pytest.raises(ConfigError, match="parse"):
        load_workcell(tmp_path / "syntax.json")
    (tmp_path / "nourdf.yaml").write_text(
        "arms: {assemble: {robot: panda}, hold: {urdf: missing.urdf, arm_joints: [a], rest_q: [0],"
        " gripper: {aperture_range_m: [0, 0.08], tcp_frame: t, finger_joints: [f]}}}"
    )
    with pytest.raises(WorkcellError, match="does not exist"):
        load_workcell(tmp_path / "nourdf.yaml")
