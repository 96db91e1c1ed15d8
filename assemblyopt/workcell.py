"""Dual-arm workcells: two arms by role, a table, where the assembly stands, a fixture region.

Roles are ``assemble`` (inserts parts) and ``hold`` (holds the partial assembly). Named
presets follow the reference setups; a YAML or JSON file describes a custom cell.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml

from assemblyopt.errors import ConfigError, UnknownRobot, UnknownWorkcell, WorkcellError
from assemblyopt.geometry import (
    Mat4,
    make_pose,
    matrix_from_quat_wxyz,
    pose_to_json,
    rot_z,
    rpy_matrix,
)
from assemblyopt.robots import (
    GenericGripperGeometry,
    GripperSpec,
    Robot,
    RobotSpec,
    generic_gripper,
    preset_robot_specs,
)

Role = Literal["assemble", "hold"]
ROLES: tuple[Role, Role] = ("assemble", "hold")


def other_arm(role: str) -> Role:
    """The other arm of a two-arm cell, by role name ("assemble" <-> "hold")."""
    return "hold" if role == "assemble" else "assemble"


#: collision buffers per body class, metres (finger 2.5 mm, hand and arm 1 cm)
DEFAULT_BUFFERS_M: dict[str, float] = {
    "finger": 0.0025,
    "hand": 0.01,
    "arm": 0.01,
    "base": 0.0,
    "part": 0.0,
    "table": 0.0,
    "fixture": 0.0,
}


@dataclass(frozen=True)
class Table:
    """Axis-aligned table slab whose top face is at ``top_z_m`` (metres)."""

    size_m: tuple[float, float, float] = (1.6, 1.0, 0.05)
    center_xy_m: tuple[float, float] = (0.0, 0.0)
    top_z_m: float = 0.0

    @property
    def T_world_table(self) -> Mat4:
        """Pose of the slab's centre."""
        return make_pose(translation=(*self.center_xy_m, self.top_z_m - self.size_m[2] / 2))


@dataclass(frozen=True)
class FixtureRegion:
    """Rectangle on the table where the pickup fixture may go (world metres)."""

    x_range_m: tuple[float, float] = (-0.30, 0.30)
    y_range_m: tuple[float, float] = (0.10, 0.45)

    def contains_xy(self, x: float, y: float) -> bool:
        return (
            self.x_range_m[0] <= x <= self.x_range_m[1]
            and self.y_range_m[0] <= y <= self.y_range_m[1]
        )


@dataclass(frozen=True)
class ArmSpec:
    """One arm of a cell: which robot, and its base pose in the world."""

    role: Role
    robot: RobotSpec
    T_world_base: Mat4


@dataclass(frozen=True)
class WorkcellSpec:
    """A workcell description; :meth:`build` loads the robots."""

    name: str
    arms: tuple[ArmSpec, ArmSpec]
    table: Table = field(default_factory=Table)
    #: where the assembly's origin (xy-centre of its footprint, z=0) is placed
    T_world_assembly: Mat4 = field(default_factory=lambda: make_pose(translation=(0, -0.15, 0)))
    fixture_region: FixtureRegion = field(default_factory=FixtureRegion)
    buffers_m: Mapping[str, float] = field(default_factory=lambda: dict(DEFAULT_BUFFERS_M))
    source: str = "preset"

    def build(self) -> Workcell:
        robots = {a.role: Robot.build(a.robot, a.T_world_base) for a in self.arms}
        return Workcell(spec=self, robots=robots)


@dataclass(eq=False)
class Workcell:
    """A built workcell: robots by role, ready for kinematics and collision queries."""

    spec: WorkcellSpec
    robots: dict[Role, Robot]

    @property
    def name(self) -> str:
        return self.spec.name

    def robot(self, role: str) -> Robot:
        if role not in self.robots:
            raise WorkcellError(
                f"unknown arm role {role!r}.", f"Valid roles: {', '.join(self.robots)}."
            )
        return self.robots[role]  # type: ignore[index]

    @property
    def gripper_names(self) -> frozenset[str]:
        """The grippers the arms carry (one name: the roles can swap, the fixture's
        pockets being cut for one gripper)."""
        return frozenset(r.spec.gripper.name for r in self.robots.values())

    def swapped(self) -> Workcell:
        """The same cell with the arms' roles exchanged: ``robot("assemble")`` is this
        cell's holding arm and ``robot("hold")`` its assembling arm (the same Robot
        objects)."""
        return Workcell(
            spec=self.spec,
            robots={"assemble": self.robots["hold"], "hold": self.robots["assemble"]},
        )

    @property
    def table(self) -> Table:
        return self.spec.table

    @property
    def T_world_assembly(self) -> Mat4:
        return self.spec.T_world_assembly

    @property
    def fixture_region(self) -> FixtureRegion:
        return self.spec.fixture_region

    @property
    def buffers_m(self) -> Mapping[str, float]:
        return self.spec.buffers_m

    def summary(self) -> dict[str, Any]:
        """Plain-data description (for the CLI and plan files)."""
        out: dict[str, Any] = {
            "name": self.name,
            "source": self.spec.source,
            "T_world_assembly": pose_to_json(self.T_world_assembly),
            "arms": {},
        }
        for role, r in self.robots.items():
            g = r.spec.gripper
            out["arms"][role] = {
                "robot": r.name,
                "urdf": str(r.spec.urdf),
                "dof": r.dof,
                "joint_names": list(r.joint_names),
                "tcp_frame": r.tcp_frame,
                "gripper": g.name,
                "aperture_range_m": list(g.aperture_range_m),
                "base_xyz_m": [float(v) for v in r.T_world_base[:3, 3]],
                "collision_bodies": len(r.geometry.geometryObjects),
                "self_collision_pairs": len(r.self_collision_pairs),
            }
        return out


# --- presets ---------------------------------------------------------------------------


def _base(x: float, y: float, yaw: float = -np.pi / 2) -> Mat4:
    return make_pose(rot_z(yaw), (x, y, 0.0))


def _dual(name: str, robot: str) -> WorkcellSpec:
    spec = preset_robot_specs()[robot]
    return WorkcellSpec(
        name=name,
        arms=(
            ArmSpec("assemble", spec, _base(0.45, 0.20)),
            ArmSpec("hold", spec, _base(-0.45, 0.20)),
        ),
    )


PRESETS: dict[str, tuple[str, Callable[[], WorkcellSpec]]] = {
    "dual_panda": (
        "two Franka Panda arms with the Franka hand (reference setup)",
        lambda: _dual("dual_panda", "panda"),
    ),
    "dual_ur5": (
        "two UR5 arms with a generic 85 mm parallel-jaw gripper",
        lambda: _dual("dual_ur5", "ur5"),
    ),
    "dual_xarm": (
        "two xArm7 arms with a generic 85 mm parallel-jaw gripper",
        lambda: _dual("dual_xarm", "xarm7"),
    ),
}
DEFAULT_WORKCELL = "dual_panda"


def preset_names() -> list[str]:
    return sorted(PRESETS)


def workcell_spec(name_or_path: str | Path = DEFAULT_WORKCELL) -> WorkcellSpec:
    """A preset by name, or a workcell file (``.yaml``/``.yml``/``.json``)."""
    text = str(name_or_path)
    if text in PRESETS:
        return PRESETS[text][1]()
    path = Path(text)
    if path.suffix.lower() in (".yaml", ".yml", ".json") or path.exists():
        return read_workcell_file(path)
    raise UnknownWorkcell(text, PRESETS, "presets (or pass a .yaml/.json workcell file)")


def load_workcell(name_or_path: str | Path = DEFAULT_WORKCELL) -> Workcell:
    """Build a workcell from a preset name or a workcell file."""
    return workcell_spec(name_or_path).build()


# --- workcell files --------------------------------------------------------------------


def _pose_from_mapping(data: Any, what: str) -> Mat4:
    if data is None:
        return np.eye(4)
    if not isinstance(data, Mapping):
        raise ConfigError(
            f"{what}: a pose must be a mapping.", "Write {xyz: [x, y, z], rpy: [r, p, y]}."
        )
    xyz = data.get("xyz", [0.0, 0.0, 0.0])
    if "quat_wxyz" in data:
        R = matrix_from_quat_wxyz(data["quat_wxyz"])
    else:
        R = rpy_matrix(*data.get("rpy", [0.0, 0.0, 0.0]))
    if len(xyz) != 3:
        raise ConfigError(f"{what}: xyz needs 3 numbers.", "Write xyz: [x, y, z] in metres.")
    return make_pose(R, xyz)


def _path(value: Any, root: Path) -> Path:
    p = Path(str(value)).expanduser()
    return p if p.is_absolute() else (root / p).resolve()


def _robot_from_mapping(data: Mapping[str, Any], root: Path, what: str) -> RobotSpec:
    presets = preset_robot_specs()
    if "robot" in data:
        name = str(data["robot"])
        if name not in presets:
            raise UnknownRobot(name, presets, what)
        return presets[name]
    for key in ("urdf", "arm_joints", "rest_q", "gripper"):
        if key not in data:
            raise ConfigError(
                f"{what}: missing key {key!r}.",
                "Give either `robot: <preset>` or urdf, arm_joints, rest_q and gripper.",
            )
    g = data["gripper"]
    if not isinstance(g, Mapping):
        raise ConfigError(f"{what}: gripper must be a mapping.", "See README, 'Workcell files'.")
    if g.get("kind", "urdf") == "generic":
        if "mount_frame" not in g:
            raise ConfigError(
                f"{what}: generic gripper needs mount_frame.", "Name the flange frame."
            )
        gripper = generic_gripper(str(g["mount_frame"]))
        if "aperture_range_m" in g or "geometry" in g:
            geo = g.get("geometry", {})
            gripper = GripperSpec(
                **{
                    **gripper.__dict__,
                    "aperture_range_m": tuple(g.get("aperture_range_m", gripper.aperture_range_m)),
                    "generic": GenericGripperGeometry(**geo) if geo else gripper.generic,
                }
            )
    else:
        try:
            gripper = GripperSpec(
                name=str(g.get("name", "gripper")),
                aperture_range_m=tuple(g["aperture_range_m"]),
                tcp_frame=str(g["tcp_frame"]),
                finger_joints=tuple(g["finger_joints"]),
                hand_links=tuple(g.get("hand_links", ())),
                finger_links=tuple(g.get("finger_links", ())),
                finger_pad_m=tuple(g.get("finger_pad_m", (0.02, 0.02))),
            )
        except KeyError as exc:
            raise ConfigError(
                f"{what}: gripper misses {exc}.",
                "A URDF gripper needs aperture_range_m, tcp_frame and finger_joints.",
            ) from exc
    return RobotSpec(
        name=str(data.get("name", Path(str(data["urdf"])).stem)),
        urdf=_path(data["urdf"], root),
        srdf=_path(data["srdf"], root) if data.get("srdf") else None,
        package_dirs=tuple(_path(p, root) for p in data.get("package_dirs", [])),
        arm_joints=tuple(str(j) for j in data["arm_joints"]),
        rest_q=tuple(float(v) for v in data["rest_q"]),
        gripper=gripper,
        acceleration_limits=(
            tuple(float(v) for v in data["acceleration_limits"])
            if data.get("acceleration_limits") is not None
            else None
        ),
    )


def read_workcell_file(path: Path) -> WorkcellSpec:
    """Parse a workcell file. Relative paths inside are relative to the file's folder."""
    path = Path(path)
    if not path.is_file():
        raise UnknownWorkcell(str(path), PRESETS, "presets; no such workcell file either")
    try:
        text = path.read_text()
        data = json.loads(text) if path.suffix.lower() == ".json" else yaml.safe_load(text)
    except (OSError, json.JSONDecodeError, yaml.YAMLError) as exc:
        raise ConfigError(f"cannot parse workcell file {path}: {exc}.", "Fix its syntax.") from exc
    if not isinstance(data, Mapping) or not isinstance(data.get("arms"), Mapping):
        raise ConfigError(
            f"workcell file {path} has no 'arms' mapping.",
            "Give arms: {assemble: {...}, hold: {...}}.",
        )
    root = path.parent.resolve()
    arms = []
    for role in ROLES:
        if role not in data["arms"]:
            raise ConfigError(f"workcell file {path}: arm {role!r} missing.", "Define both arms.")
        arm = data["arms"][role]
        robot = _robot_from_mapping(arm, root, f"{path}: arms.{role}")
        arms.append(ArmSpec(role, robot, _pose_from_mapping(arm.get("base"), f"arms.{role}.base")))
    try:
        table = Table(**data["table"]) if "table" in data else Table()
        region = (
            FixtureRegion(**{k: tuple(v) for k, v in data["fixture_region"].items()})
            if "fixture_region" in data
            else FixtureRegion()
        )
    except (TypeError, AttributeError) as exc:
        raise ConfigError(
            f"workcell file {path}: bad table or fixture_region: {exc}.",
            "table takes size_m, center_xy_m, top_z_m; fixture_region takes x_range_m, y_range_m.",
        ) from exc
    buffers = {**DEFAULT_BUFFERS_M, **{k: float(v) for k, v in data.get("buffers_m", {}).items()}}
    return WorkcellSpec(
        name=str(data.get("name", path.stem)),
        arms=(arms[0], arms[1]),
        table=table,
        T_world_assembly=_pose_from_mapping(
            data.get("assembly_origin", {"xyz": [0.0, -0.15, 0.0]}), "assembly_origin"
        ),
        fixture_region=region,
        buffers_m=buffers,
        source=str(path),
    )
