"""The executable plan: time-parametrised trajectories of both arms, in execution order.

A :class:`Trajectory` is one motion (or gripper action) of one arm while the other arm
stands still. ``plan.json`` (``assemblyopt.plan/1``, schema in
``assemblyopt/schemas/plan.schema.json``) holds them with everything needed to re-check the
plan from the files alone (:mod:`assemblyopt.validate`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

PLAN_FORMAT = "assemblyopt.plan/1"

#: the stages of `assemblyopt plan`, in the order they run (and stats.json reports them)
STAGES: tuple[str, ...] = (
    "precedence",
    "grasps",
    "sequence",
    "fixture",
    "motion",
    "validate",
    "viewer",
)

Kind = Literal["transit", "transfer", "insert", "retract", "regrasp", "gripper"]
KINDS: tuple[str, ...] = ("transit", "transfer", "insert", "retract", "regrasp", "gripper")


@dataclass
class Trajectory:
    """One arm's motion: rows of (time s, joint vector rad, gripper aperture m)."""

    arm: str
    kind: Kind
    #: the part carried (transfer, insert), or gripped / released (gripper); else None
    part: str | None
    #: parts in their assembled pose when the motion starts
    assembled: tuple[str, ...]
    t: NDArray[np.float64]
    q: NDArray[np.float64]
    aperture_m: NDArray[np.float64]
    #: index of the sequence step this motion serves (-1: final return home)
    step: int = -1
    stats: dict[str, Any] = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])

    def shifted(self, t0: float) -> Trajectory:
        """The same motion starting at time ``t0``."""
        return Trajectory(
            self.arm,
            self.kind,
            self.part,
            self.assembled,
            self.t - self.t[0] + t0,
            self.q,
            self.aperture_m,
            self.step,
            self.stats,
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "arm": self.arm,
            "kind": self.kind,
            "part": self.part,
            "assembled": list(self.assembled),
            "step": self.step,
            "t": np.round(self.t, 6).tolist(),
            "q": np.round(self.q, 9).tolist(),
            "aperture_m": np.round(self.aperture_m, 9).tolist(),
            "stats": self.stats,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Trajectory:
        return cls(
            arm=data["arm"],
            kind=data["kind"],
            part=data["part"],
            assembled=tuple(data["assembled"]),
            t=np.asarray(data["t"], float),
            q=np.asarray(data["q"], float).reshape(len(data["t"]), -1),
            aperture_m=np.asarray(data["aperture_m"], float),
            step=int(data.get("step", -1)),
            stats=dict(data.get("stats", {})),
        )


def robots_from_plan(plan: dict[str, Any]) -> dict[str, Any]:
    """Both arms of a plan, rebuilt from the URDFs and base poses it names (by role).

    Raises a typed error when a URDF is missing or its joints differ from the plan's.
    """
    from pathlib import Path

    from assemblyopt.errors import ConfigError
    from assemblyopt.geometry import pose_from_json
    from assemblyopt.robots import Robot
    from assemblyopt.workcell import workcell_spec

    wc = plan["workcell"]
    spec = workcell_spec(wc["name"] if wc["source"] == "preset" else wc["source"])
    specs = {a.role: a.robot for a in spec.arms}
    robots = {}
    for role, a in wc["arms"].items():
        rs = specs[role]
        if str(rs.urdf) != a["urdf"] or not Path(a["urdf"]).is_file():
            raise ConfigError(
                f"the {role} arm's URDF {a['urdf']} is not the workcell's or is missing.",
                "Use a machine with the same example-robot-data install as the planner.",
            )
        robot = Robot.build(rs, pose_from_json(a["T_world_base"]))
        if list(robot.joint_names) != a["joint_names"]:
            raise ConfigError(
                f"the {role} arm's joints {list(robot.joint_names)} differ from the plan's.",
                "Use the robot the plan was made for.",
            )
        robots[role] = robot
    return robots
