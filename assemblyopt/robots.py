"""Robots and grippers: Pinocchio models with Coal collision geometry, placed in the world.

A :class:`Robot` is one arm with its parallel-jaw gripper. It holds two Pinocchio models:

- ``model``: every joint, fingers included; used for collision geometry at an aperture.
- ``arm_model``: the fingers locked; its configuration is the arm's joint vector ``q``
  (the one IK, trajectories and plan files use). The TCP frame exists in both.

Both are built with the base pose folded into the root joint placement, so every frame
placement they compute is in the world frame.
"""

from __future__ import annotations

import itertools
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Literal

import coal
import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from assemblyopt.coal_utils import to_coal
from assemblyopt.errors import FrameNotFound, JointNotFound, WorkcellError
from assemblyopt.geometry import Mat4

BodyClass = Literal["base", "arm", "hand", "finger"]
#: fewer configurations than this go through Pinocchio one by one (faster than numpy's
#: per-call overhead); more through the batched forward kinematics
BATCH_MIN = 4


def robot_data_share_dir() -> Path:
    """``<site-packages>/cmeel.prefix/share``: the package root of example-robot-data URDFs."""
    for entry in sys.path:
        share = Path(entry) / "cmeel.prefix" / "share"
        if (share / "example-robot-data" / "robots").is_dir():
            return share
    raise WorkcellError(
        "the example-robot-data robot descriptions were not found on sys.path.",
        "Install the project's dependencies (`make setup`) or pass a URDF path.",
    )


#: the package whose share folder holds the preset robots' URDFs
ROBOT_DATA_PACKAGE = "example-robot-data"


def portable_urdf(urdf: Path | str) -> dict[str, str] | None:
    """A URDF inside example-robot-data as ``{"package", "path"}`` relative to the package's
    share folder (the same on every machine), or None for a URDF elsewhere."""
    try:
        rel = Path(urdf).resolve().relative_to(robot_data_share_dir().resolve())
    except (ValueError, WorkcellError):
        return None
    return {"package": ROBOT_DATA_PACKAGE, "path": rel.as_posix()}


def resolve_urdf(ref: dict[str, str]) -> Path:
    """The URDF a :func:`portable_urdf` reference names, on this machine."""
    if ref.get("package") != ROBOT_DATA_PACKAGE:
        raise WorkcellError(
            f"unknown robot package {ref.get('package')!r} in the plan.",
            f"Plans refer to URDFs of {ROBOT_DATA_PACKAGE!r} or by absolute path.",
        )
    return robot_data_share_dir() / ref["path"]


def robot_data_dir() -> Path:
    """Folder holding example-robot-data's ``*_description`` folders."""
    return robot_data_share_dir() / "example-robot-data" / "robots"


# --- descriptions (plain data, serialisable) -------------------------------------------


@dataclass(frozen=True)
class GenericGripperGeometry:
    """Box model of a parallel-jaw gripper for robots whose URDF has none (metres).

    Gripper frame at the mount: z along the approach, y along the finger opening.
    """

    palm_size_m: tuple[float, float, float] = (0.06, 0.12, 0.08)
    finger_size_m: tuple[float, float, float] = (0.022, 0.012, 0.05)
    #: TCP distance from the mount along z: between the finger pads, 1 cm from the tips.
    tcp_offset_m: float = 0.12


@dataclass(frozen=True)
class GripperSpec:
    """A parallel-jaw gripper.

    ``finger_joints`` are prismatic joints that each open by half the aperture. For a
    ``generic`` gripper they are created by the project and attached at ``mount_frame``.
    """

    name: str
    aperture_range_m: tuple[float, float]
    tcp_frame: str
    finger_joints: tuple[str, ...]
    hand_links: tuple[str, ...] = ()
    finger_links: tuple[str, ...] = ()
    kind: Literal["urdf", "generic"] = "urdf"
    mount_frame: str | None = None
    generic: GenericGripperGeometry | None = None
    #: finger pad (width across the finger, length along the approach), for grasp sampling
    finger_pad_m: tuple[float, float] = (0.0175, 0.0185)
    max_force_n: float = 70.0
    #: each finger's top speed (m/s; the Franka Hand's 50 mm/s)
    finger_speed_m_s: float = 0.05

    def __post_init__(self) -> None:
        lo, hi = self.aperture_range_m
        if not 0.0 <= lo < hi:
            raise WorkcellError(
                f"gripper {self.name!r}: aperture range {self.aperture_range_m} is not "
                "0 ≤ min < max.",
                "Give the finger opening range in metres, e.g. [0.0, 0.08].",
            )
        if self.kind == "generic" and (self.mount_frame is None or self.generic is None):
            raise WorkcellError(
                f"generic gripper {self.name!r} needs a mount_frame and its geometry.",
                "Name the arm's flange frame as mount_frame.",
            )


@dataclass(frozen=True)
class RobotSpec:
    """Where a robot's description lives and how to use it."""

    name: str
    urdf: Path
    arm_joints: tuple[str, ...]
    rest_q: tuple[float, ...]
    gripper: GripperSpec
    srdf: Path | None = None
    package_dirs: tuple[Path, ...] = ()
    #: extra link pairs never checked against each other (beyond SRDF and adjacency)
    disabled_link_pairs: tuple[tuple[str, str], ...] = ()
    #: the maker's joint acceleration limits (rad/s², per arm joint); None where none are
    #: published: :attr:`Robot.acceleration_limits` then assumes 2 × the velocity limits
    acceleration_limits: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.acceleration_limits is not None and len(self.acceleration_limits) != len(
            self.arm_joints
        ):
            raise WorkcellError(
                f"robot {self.name!r}: {len(self.acceleration_limits)} acceleration limits "
                f"for {len(self.arm_joints)} arm joints.",
                "Give one acceleration limit (rad/s²) per arm joint, or none.",
            )
        if len(self.rest_q) != len(self.arm_joints):
            raise WorkcellError(
                f"robot {self.name!r}: rest_q has {len(self.rest_q)} values for "
                f"{len(self.arm_joints)} arm joints.",
                "Give one rest value per arm joint, in the order of arm_joints.",
            )


def generic_gripper(mount_frame: str, name: str = "generic_2f85") -> GripperSpec:
    """A Robotiq-2F-85-sized parallel-jaw gripper (aperture 0–85 mm) of boxes."""
    return GripperSpec(
        name=name,
        aperture_range_m=(0.0, 0.085),
        tcp_frame="gripper_tcp",
        finger_joints=("gripper_finger_left_joint", "gripper_finger_right_joint"),
        hand_links=("gripper_palm",),
        finger_links=("gripper_finger_left", "gripper_finger_right"),
        kind="generic",
        mount_frame=mount_frame,
        generic=GenericGripperGeometry(),
        finger_pad_m=(0.022, 0.02),
        max_force_n=85.0,
        finger_speed_m_s=0.075,  # the 2F-85's 150 mm/s of aperture
    )


def preset_robot_specs() -> dict[str, RobotSpec]:
    """Robots from the example-robot-data wheel, by name."""
    root = robot_data_dir()
    share = robot_data_share_dir()
    panda_gripper = GripperSpec(
        name="franka_hand",
        aperture_range_m=(0.0, 0.08),
        tcp_frame="panda_hand_tcp",
        finger_joints=("panda_finger_joint1", "panda_finger_joint2"),
        hand_links=("panda_hand", "panda_hand_tcp"),
        finger_links=("panda_leftfinger", "panda_rightfinger"),
        finger_pad_m=(0.0175, 0.0185),
        max_force_n=70.0,
    )
    return {
        "panda": RobotSpec(
            name="panda",
            urdf=root / "panda_description/urdf/panda.urdf",
            srdf=root / "panda_description/srdf/panda.srdf",
            package_dirs=(share,),
            arm_joints=tuple(f"panda_joint{i}" for i in range(1, 8)),
            rest_q=(0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4),
            gripper=panda_gripper,
            # Franka Emika's published joint limits (FCI documentation, "Limits for Panda")
            acceleration_limits=(15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0),
        ),
        "ur5": RobotSpec(
            name="ur5",
            urdf=root / "ur_description/urdf/ur5_robot.urdf",
            srdf=root / "ur_description/srdf/ur5.srdf",
            package_dirs=(share,),
            arm_joints=(
                "shoulder_pan_joint",
                "shoulder_lift_joint",
                "elbow_joint",
                "wrist_1_joint",
                "wrist_2_joint",
                "wrist_3_joint",
            ),
            rest_q=(0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0),
            gripper=generic_gripper("tool0"),
        ),
        "xarm7": RobotSpec(
            name="xarm7",
            urdf=root / "xarm_description/urdf/xarm7.urdf",
            srdf=root / "xarm_description/srdf/xarm7.srdf",
            package_dirs=(share,),
            arm_joints=tuple(f"joint{i}" for i in range(1, 8)),
            rest_q=(0.0, -0.4, 0.0, 0.6, 0.0, 1.0, 0.0),
            gripper=generic_gripper("link_eef"),
        ),
    }


# --- SRDF ------------------------------------------------------------------------------


def read_srdf_disabled_pairs(srdf: Path) -> set[frozenset[str]]:
    """Link pairs of ``<disable_collisions link1= link2=>`` in an SRDF file."""
    try:
        root = ET.parse(srdf).getroot()
    except (OSError, ET.ParseError) as exc:
        raise WorkcellError(f"cannot read SRDF {srdf}: {exc}.", "Check the SRDF path.") from exc
    pairs: set[frozenset[str]] = set()
    for node in root.iter("disable_collisions"):
        a, b = node.get("link1"), node.get("link2")
        if a and b:
            pairs.add(frozenset((a, b)))
    return pairs


# --- building the Pinocchio models -----------------------------------------------------


def _generic_gripper_model(g: GripperSpec) -> tuple[pin.Model, pin.GeometryModel]:
    assert g.generic is not None
    geo = g.generic
    model = pin.Model()
    geom = pin.GeometryModel()
    palm_x, palm_y, palm_z = geo.palm_size_m
    fx, fy, fz = geo.finger_size_m
    lo, hi = g.aperture_range_m
    palm = model.addFrame(pin.Frame("gripper_palm", 0, 0, pin.SE3.Identity(), pin.FrameType.BODY))
    model.addFrame(
        pin.Frame(
            g.tcp_frame,
            0,
            palm,
            pin.SE3(np.eye(3), np.array([0.0, 0.0, geo.tcp_offset_m])),
            pin.FrameType.OP_FRAME,
        )
    )
    geom.addGeometryObject(
        pin.GeometryObject(
            "gripper_palm_0",
            0,
            palm,
            pin.SE3(np.eye(3), np.array([0.0, 0.0, palm_z / 2])),
            coal.Box(palm_x, palm_y, palm_z),
        )
    )
    # each finger's joint origin is its inner pad face at aperture 0; q = aperture / 2
    for side, sign in (("left", 1.0), ("right", -1.0)):
        axis = np.array([0.0, sign, 0.0])
        joint = model.addJoint(
            0,
            pin.JointModelPrismaticUnaligned(axis),
            pin.SE3(np.eye(3), np.array([0.0, 0.0, palm_z])),
            f"gripper_finger_{side}_joint",
            np.array([100.0]),
            np.array([0.2]),
            np.array([lo / 2]),
            np.array([hi / 2]),
        )
        joint_frame = model.addJointFrame(joint, palm)
        model.appendBodyToJoint(joint, pin.Inertia.FromBox(0.05, fx, fy, fz), pin.SE3.Identity())
        frame = model.addBodyFrame(f"gripper_finger_{side}", joint, pin.SE3.Identity(), joint_frame)
        geom.addGeometryObject(
            pin.GeometryObject(
                f"gripper_finger_{side}_0",
                joint,
                frame,
                pin.SE3(np.eye(3), np.array([0.0, sign * fy / 2, fz / 2])),
                coal.Box(fx, fy, fz),
            )
        )
    return model, geom


def _place_base(model: pin.Model, geom: pin.GeometryModel, T_world_base: Mat4) -> None:
    """Fold the base pose into everything attached to the universe joint (in place)."""
    M = pin.SE3(np.asarray(T_world_base[:3, :3]), np.asarray(T_world_base[:3, 3]))
    for j in range(1, model.njoints):
        if model.parents[j] == 0:
            model.jointPlacements[j] = M * model.jointPlacements[j]
    for f in range(model.nframes):
        if model.frames[f].parentJoint == 0:
            model.frames[f].placement = M * model.frames[f].placement
    for obj in geom.geometryObjects:
        if obj.parentJoint == 0:
            obj.placement = M * obj.placement


@dataclass(eq=False)
class Robot:
    """One arm with its gripper, placed at ``T_world_base``. Build with :meth:`build`."""

    spec: RobotSpec
    T_world_base: Mat4
    model: pin.Model
    geometry: pin.GeometryModel
    arm_model: pin.Model
    body_classes: tuple[BodyClass, ...]
    self_collision_pairs: tuple[tuple[int, int], ...]
    _arm_q_idx: NDArray[np.int64] = field(repr=False)
    _finger_q_idx: NDArray[np.int64] = field(repr=False)

    @classmethod
    def build(cls, spec: RobotSpec, T_world_base: Mat4 | None = None) -> Robot:
        """Load URDF (and SRDF), attach a generic gripper if needed, place at the base."""
        T_world_base = np.eye(4) if T_world_base is None else np.asarray(T_world_base, float)
        urdf = Path(spec.urdf)
        if not urdf.is_file():
            raise WorkcellError(
                f"robot {spec.name!r}: URDF {urdf} does not exist.",
                "Give an existing URDF path (relative paths are relative to the workcell file).",
            )
        dirs = [str(p) for p in spec.package_dirs] or [str(urdf.parent)]
        try:
            model = pin.buildModelFromUrdf(str(urdf))
            geom = pin.buildGeomFromUrdf(model, str(urdf), pin.COLLISION, package_dirs=dirs)
        except (RuntimeError, ValueError) as exc:
            raise WorkcellError(
                f"robot {spec.name!r}: cannot load {urdf}: {exc}.",
                "Check the URDF and that package_dirs resolve its package:// meshes.",
            ) from exc
        g = spec.gripper
        if g.kind == "generic":
            assert g.mount_frame is not None
            if not model.existFrame(g.mount_frame):
                raise FrameNotFound(g.mount_frame, [f.name for f in model.frames], spec.name)
            gmodel, ggeom = _generic_gripper_model(g)
            model, geom = pin.appendModel(
                model, gmodel, geom, ggeom, model.getFrameId(g.mount_frame), pin.SE3.Identity()
            )
        joint_names = list(model.names)
        for name in (*spec.arm_joints, *g.finger_joints):
            if name not in joint_names:
                raise JointNotFound(name, joint_names[1:], spec.name)
        if not model.existFrame(g.tcp_frame):
            raise FrameNotFound(g.tcp_frame, [f.name for f in model.frames], spec.name)
        _place_base(model, geom, T_world_base)

        arm_ids = {model.getJointId(n) for n in spec.arm_joints}
        lock = [j for j in range(1, model.njoints) if j not in arm_ids]
        q_ref = pin.neutral(model)
        arm_model = pin.buildReducedModel(model, lock, q_ref) if lock else model.copy()
        arm_q_idx = np.array([model.idx_qs[model.getJointId(n)] for n in spec.arm_joints])
        finger_q_idx = np.array([model.idx_qs[model.getJointId(n)] for n in g.finger_joints])
        if list(arm_model.names[1:]) != list(spec.arm_joints):
            raise WorkcellError(
                f"robot {spec.name!r}: arm_joints {list(spec.arm_joints)} are not in chain order "
                f"{list(arm_model.names[1:])}.",
                "List the arm joints from base to flange.",
            )

        link_of = [model.frames[o.parentFrame].name for o in geom.geometryObjects]
        classes: list[BodyClass] = []
        for link, obj in zip(link_of, geom.geometryObjects, strict=True):
            if obj.parentJoint == 0:
                classes.append("base")  # fixed to the mounting surface
            elif link in g.finger_links:
                classes.append("finger")
            elif link in g.hand_links:
                classes.append("hand")
            else:
                classes.append("arm")
        robot = cls(
            spec=spec,
            T_world_base=T_world_base,
            model=model,
            geometry=geom,
            arm_model=arm_model,
            body_classes=tuple(classes),
            self_collision_pairs=(),
            _arm_q_idx=arm_q_idx,
            _finger_q_idx=finger_q_idx,
        )
        robot.self_collision_pairs = robot._active_self_pairs(link_of)
        geom.removeAllCollisionPairs()
        for i, j in robot.self_collision_pairs:
            geom.addCollisionPair(pin.CollisionPair(i, j))
        robot.__dict__.pop("_geometry_data", None)  # rebuilt for the new pair list
        return robot

    def _active_self_pairs(self, link_of: list[str]) -> tuple[tuple[int, int], ...]:
        """Geometry pairs to check: all, minus SRDF-disabled, adjacent and default-colliding."""
        disabled: set[frozenset[str]] = set()
        if self.spec.srdf is not None:
            disabled |= read_srdf_disabled_pairs(Path(self.spec.srdf))
        disabled |= {frozenset(p) for p in self.spec.disabled_link_pairs}
        m = self.model
        joint_of = [o.parentJoint for o in self.geometry.geometryObjects]
        gripper_links = set(self.spec.gripper.hand_links) | set(self.spec.gripper.finger_links)
        n = len(link_of)
        candidates: list[tuple[int, int]] = []
        for i in range(n):
            for j in range(i + 1, n):
                a, b = link_of[i], link_of[j]
                if a == b or frozenset((a, b)) in disabled:
                    continue
                ja, jb = joint_of[i], joint_of[j]
                if ja == jb or m.parents[ja] == jb or m.parents[jb] == ja:
                    continue  # same body or adjacent bodies
                if a in gripper_links and b in gripper_links:
                    continue  # gripper internals: fingers slide on the hand by design
                candidates.append((i, j))
        # pairs touching at the rest pose (e.g. a gripper mounted on the flange) are "Default"
        q = self.q_full(np.asarray(self.spec.rest_q), self.spec.gripper.aperture_range_m[1])
        placements = self.geometry_placements_full(q)
        geoms = [o.geometry for o in self.geometry.geometryObjects]
        req, res = coal.CollisionRequest(), coal.CollisionResult()
        active = []
        for i, j in candidates:
            res.clear()
            Ti, Tj = to_coal(placements[i]), to_coal(placements[j])
            if not coal.collide(geoms[i], Ti, geoms[j], Tj, req, res):
                active.append((i, j))
        return tuple(active)

    # --- configuration ---------------------------------------------------------------

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.spec.arm_joints

    @property
    def dof(self) -> int:
        return self.arm_model.nq

    @property
    def lower_limits(self) -> NDArray[np.float64]:
        return np.asarray(self.arm_model.lowerPositionLimit, float).copy()

    @property
    def upper_limits(self) -> NDArray[np.float64]:
        return np.asarray(self.arm_model.upperPositionLimit, float).copy()

    @property
    def velocity_limits(self) -> NDArray[np.float64]:
        return np.asarray(self.arm_model.velocityLimit, float).copy()

    #: joint acceleration assumed per unit of velocity limit (1/s) where the maker
    #: publishes no acceleration limits
    ASSUMED_ACCEL_PER_VELOCITY: float = 2.0

    @property
    def acceleration_limits(self) -> NDArray[np.float64]:
        """Joint acceleration limits (rad/s²): the maker's, or 2 × the velocity limits."""
        if self.spec.acceleration_limits is not None:
            return np.asarray(self.spec.acceleration_limits, float)
        return self.ASSUMED_ACCEL_PER_VELOCITY * self.velocity_limits

    @property
    def rest_q(self) -> NDArray[np.float64]:
        return np.asarray(self.spec.rest_q, float)

    @property
    def tcp_frame(self) -> str:
        return self.spec.gripper.tcp_frame

    @cached_property
    def tcp_frame_id(self) -> int:
        return int(self.arm_model.getFrameId(self.tcp_frame))

    def frame_id(self, frame: str) -> int:
        """Frame index in ``arm_model``; raises :class:`FrameNotFound` listing valid names."""
        if not self.arm_model.existFrame(frame):
            raise FrameNotFound(frame, [f.name for f in self.arm_model.frames], self.name)
        return int(self.arm_model.getFrameId(frame))

    def random_q(self, rng: np.random.Generator) -> NDArray[np.float64]:
        """Uniform random joint vector within the limits (infinite limits capped at ±π)."""
        lo = np.maximum(self.lower_limits, -np.pi)
        hi = np.minimum(self.upper_limits, np.pi)
        return rng.uniform(lo, hi)

    def _finger_value(self, aperture_m: float | NDArray[np.float64]) -> NDArray[np.float64]:
        """Each finger joint's value (m) at the jaw opening ``aperture_m`` (one or many),
        clamped to the gripper's range."""
        lo, hi = self.spec.gripper.aperture_range_m
        return np.clip(aperture_m, lo, hi) / 2.0

    def finger_q(self, aperture_m: float) -> NDArray[np.float64]:
        """Finger joint values that open the jaws to ``aperture_m`` (clamped to the range)."""
        return np.full(len(self._finger_q_idx), float(self._finger_value(float(aperture_m))))

    def q_full(self, q_arm: NDArray[np.float64], aperture_m: float) -> NDArray[np.float64]:
        """Configuration of the full model from the arm joints and the jaw aperture."""
        q = pin.neutral(self.model)
        q[self._arm_q_idx] = q_arm
        q[self._finger_q_idx] = self.finger_q(aperture_m)
        return q

    # --- kinematics ------------------------------------------------------------------

    @cached_property
    def _arm_data(self) -> pin.Data:
        return self.arm_model.createData()

    @cached_property
    def _data(self) -> pin.Data:
        return self.model.createData()

    @cached_property
    def _geometry_data(self) -> pin.GeometryData:
        return pin.GeometryData(self.geometry)

    def fk(self, q: NDArray[np.float64], frame: str | None = None) -> Mat4:
        """World pose of ``frame`` (default: the TCP) at arm configuration ``q``."""
        fid = self.tcp_frame_id if frame is None else self.frame_id(frame)
        data = self._arm_data
        pin.forwardKinematics(self.arm_model, data, np.asarray(q, float))
        return pin.updateFramePlacement(self.arm_model, data, fid).homogeneous

    def reach_ball(self, frame: str | None = None) -> tuple[NDArray[np.float64], float] | None:
        """(centre, radius), world m, of a ball that ``frame`` (default: the TCP) never
        leaves, whatever the joints do: centred on the first joint of its chain, with the
        sum of the fixed distances between consecutive joint origins (each joint turns the
        next origin about an axis through its own) and from the last to the frame as its
        radius. None if a joint of the chain is not revolute (no such bound)."""
        fid = self.tcp_frame_id if frame is None else self.frame_id(frame)
        if fid not in self._reach_balls:  # (asked before every IK solve: once per frame)
            self._reach_balls[fid] = self._reach(fid)
        return self._reach_balls[fid]

    @cached_property
    def _reach_balls(self) -> dict[int, tuple[NDArray[np.float64], float] | None]:
        return {}

    def _reach(self, fid: int) -> tuple[NDArray[np.float64], float] | None:
        m = self.arm_model
        data = m.createData()
        pin.forwardKinematics(m, data, pin.neutral(m))
        pin.updateFramePlacements(m, data)
        chain, j = [], int(m.frames[fid].parentJoint)
        while j > 0:
            revolute = m.joints[j].shortname() in (
                "JointModelRX",
                "JointModelRY",
                "JointModelRZ",
                "JointModelRevoluteUnaligned",
            )
            if not revolute:
                return None
            chain.append(j)
            j = int(m.parents[j])
        if not chain:
            return None
        origins = [data.oMi[j].translation.copy() for j in reversed(chain)]
        origins.append(data.oMf[fid].translation.copy())
        radius = float(sum(np.linalg.norm(b - a) for a, b in itertools.pairwise(origins)))
        return origins[0], radius

    def frame_jacobian(self, q: NDArray[np.float64], frame: str | None = None) -> NDArray:
        """6×dof Jacobian (linear; angular) of ``frame`` in LOCAL_WORLD_ALIGNED."""
        fid = self.tcp_frame_id if frame is None else self.frame_id(frame)
        return pin.computeFrameJacobian(
            self.arm_model, self._arm_data, np.asarray(q, float), fid, pin.LOCAL_WORLD_ALIGNED
        )

    def self_collisions_full(
        self, q_full: NDArray[np.float64], stop_at_first: bool = False
    ) -> list[tuple[int, int]]:
        """Active self-collision pairs (geometry indices) in contact at ``q_full``.

        Runs Pinocchio's ``computeCollisions`` over the SRDF-filtered pairs (C++ loop).
        """
        gdata = self._geometry_data
        hit = pin.computeCollisions(
            self.model, self._data, self.geometry, gdata, q_full, stop_at_first
        )
        if not hit:
            return []
        return [
            self.self_collision_pairs[k]
            for k, res in enumerate(gdata.collisionResults)
            if res.isCollision()
        ]

    def geometry_placements_full(self, q_full: NDArray[np.float64]) -> NDArray[np.float64]:
        """World poses (n, 4, 4) of every collision geometry at a full-model configuration."""
        pin.updateGeometryPlacements(
            self.model, self._data, self.geometry, self._geometry_data, q_full
        )
        return np.stack([M.homogeneous for M in self._geometry_data.oMg])

    def geometry_placements(self, q: NDArray[np.float64], aperture_m: float) -> NDArray[np.float64]:
        """World poses (n, 4, 4) of every collision geometry at arm ``q`` and ``aperture_m``."""
        return self.geometry_placements_full(self.q_full(q, aperture_m))

    # --- kinematics of many configurations at once (numpy) ---------------------------

    @cached_property
    def _chain(self) -> tuple[tuple[int, int, NDArray, str, NDArray, NDArray, int], ...] | None:
        """Per joint of ``model``: (id, parent, joint placement 4×4, kind "R" or "P",
        unit axis u, and for "R" the two constant terms of Rodrigues' formula stacked
        ([u]×, u uᵀ), q index), for :meth:`joint_poses_many`; None if a joint is of a kind
        other than one-dof revolute or prismatic (then Pinocchio does every configuration)."""
        m, out = self.model, []
        aligned = {"X": (1.0, 0.0, 0.0), "Y": (0.0, 1.0, 0.0), "Z": (0.0, 0.0, 1.0)}
        for j in range(1, m.njoints):
            jm = m.joints[j]
            name = jm.shortname()
            if m.nqs[j] != 1:
                return None
            if name in ("JointModelRX", "JointModelRY", "JointModelRZ"):
                kind, axis = "R", np.array(aligned[name[-1]])
            elif name in ("JointModelPX", "JointModelPY", "JointModelPZ"):
                kind, axis = "P", np.array(aligned[name[-1]])
            elif name in ("JointModelRevoluteUnaligned", "JointModelPrismaticUnaligned"):
                kind, axis = name[10], np.asarray(jm.extract().axis, float).copy()
            else:
                return None
            K = np.array(
                [[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]]
            )
            terms = np.stack([K, np.outer(axis, axis)])
            M = m.jointPlacements[j].homogeneous.copy()
            out.append((j, int(m.parents[j]), M, kind, axis, terms, int(m.idx_qs[j])))
        return tuple(out)

    def q_full_many(
        self, qs: NDArray[np.float64], aperture_m: float | NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """(m, nq) full-model configurations of arm configurations ``qs`` (m, dof) at one
        jaw aperture or one per configuration (m,) (m): :meth:`q_full` of each."""
        qs = np.asarray(qs, float).reshape(-1, self.dof)
        Q = np.tile(pin.neutral(self.model), (len(qs), 1))
        Q[:, self._arm_q_idx] = qs
        aps = np.broadcast_to(np.asarray(aperture_m, float), len(qs))
        Q[:, self._finger_q_idx] = self._finger_value(aps)[:, None]
        return Q

    def joint_poses_many(self, Q: NDArray[np.float64]) -> NDArray[np.float64]:
        """World poses (m, njoints, 4, 4) of every joint of ``model`` at full
        configurations ``Q`` (m, nq): ``oMi`` of Pinocchio's forward kinematics for all of
        them at once (equal to it to rounding; tested)."""
        Q = np.asarray(Q, float).reshape(-1, self.model.nq)
        chain, n = self._chain, len(Q)
        out = np.empty((n, self.model.njoints, 4, 4))
        out[:, 0] = np.eye(4)
        if chain is None:
            data = self._data
            for k, q in enumerate(Q):
                pin.forwardKinematics(self.model, data, q)
                out[k, 1:] = [M.homogeneous for M in data.oMi[1:]]
            return out
        for j, parent, M, kind, axis, (K, uu), iq in chain:
            T = out[:, parent] @ M
            x = Q[:, iq]
            if kind == "P":
                T[:, :3, 3] += (T[:, :3, :3] @ axis) * x[:, None]
            else:
                c, s = np.cos(x), np.sin(x)
                R = (
                    c[:, None, None] * np.eye(3)
                    + s[:, None, None] * K
                    + (1.0 - c)[:, None, None] * uu
                )
                T[:, :3, :3] = T[:, :3, :3] @ R
            out[:, j] = T
        return out

    @cached_property
    def _geometry_frames(self) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """Each collision geometry's parent joint (n,) and placement in it (n, 4, 4)."""
        objs = self.geometry.geometryObjects
        return (
            np.array([o.parentJoint for o in objs], dtype=np.int64),
            np.stack([o.placement.homogeneous for o in objs]),
        )

    def geometry_placements_many(
        self, qs: NDArray[np.float64], aperture_m: float | NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """World poses (m, n, 4, 4) of every collision geometry at each arm configuration
        of ``qs`` (m, dof) and ``aperture_m`` (one, or one per configuration):
        :meth:`geometry_placements` for all at once."""
        qs = np.asarray(qs, float).reshape(-1, self.dof)
        if len(qs) < BATCH_MIN:
            aps = np.broadcast_to(np.asarray(aperture_m, float), len(qs))
            return np.stack([self.geometry_placements(q, a) for q, a in zip(qs, aps, strict=True)])
        oMi = self.joint_poses_many(self.q_full_many(qs, aperture_m))
        parent, placement = self._geometry_frames
        return oMi[:, parent] @ placement

    def fk_many(self, qs: NDArray[np.float64]) -> NDArray[np.float64]:
        """TCP world poses (m, 4, 4) at each arm configuration of ``qs`` (m, dof)."""
        qs = np.asarray(qs, float).reshape(-1, self.dof)
        if len(qs) < BATCH_MIN:
            return np.stack([self.fk(q) for q in qs])
        frame = self.model.frames[self.model.getFrameId(self.tcp_frame)]
        oMi = self.joint_poses_many(self.q_full_many(qs, self.spec.gripper.aperture_range_m[1]))
        return oMi[:, frame.parentJoint] @ frame.placement.homogeneous

    def gripper_geometry_in_tcp(
        self, aperture_m: float
    ) -> list[tuple[int, coal.CollisionGeometry, Mat4]]:
        """Hand and finger geometries as (index, geometry, T_tcp_geom) at an aperture.

        Independent of the arm: used for gripper-only checks before any IK.
        """
        q = self.q_full(self.rest_q, aperture_m)
        placements = self.geometry_placements_full(q)
        pin.framesForwardKinematics(self.model, self._data, q)
        T_world_tcp = self._data.oMf[self.model.getFrameId(self.tcp_frame)].homogeneous
        T_tcp_world = np.linalg.inv(T_world_tcp)
        out = []
        for i, (cls_, obj) in enumerate(
            zip(self.body_classes, self.geometry.geometryObjects, strict=True)
        ):
            if cls_ in ("hand", "finger"):
                T = T_tcp_world @ placements[i]
                out.append((i, obj.geometry, T))
        return out
