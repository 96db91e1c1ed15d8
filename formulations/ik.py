"""Inverse kinematics as a program: pose task, posture task, joint limits, joint step bound.

A candidate is an arm joint vector ``q`` (the robot's ``arm_model`` order). Each term
evaluates any ``q`` numerically with Pinocchio, so a solution from any backend can be
checked the same way. The solvers in :mod:`assemblyopt.solvers.ik` take terms by
capability: a frame's target pose (``pose_target()``), a posture (``posture()``) and joint
bounds (``joint_bounds()``), so a user's term that offers one of them works in every
backend.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from assemblyopt.formulations.base import Constraint, Objective, Problem
from assemblyopt.geometry import Mat4
from assemblyopt.robots import Robot


def pose_error(T_actual: Mat4, T_target: Mat4) -> tuple[float, float]:
    """(position error in metres, geodesic orientation error in radians)."""
    dp = float(np.linalg.norm(T_actual[:3, 3] - T_target[:3, 3]))
    R = T_target[:3, :3].T @ T_actual[:3, :3]
    angle = float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
    return dp, angle


@dataclass(frozen=True)
class PoseTarget:
    """What an IK backend needs of a pose task: the frame, its target and the weights."""

    robot: Robot
    frame: str
    T_target: Mat4
    position_weight: float
    orientation_weight: float

    def errors(self, q: NDArray[np.float64]) -> tuple[float, float]:
        """(position error m, orientation error rad) of the frame at ``q``."""
        return pose_error(self.robot.fk(q, self.frame), self.T_target)


class FramePoseTask(Objective):
    """``w_p ‖p(q) - p*‖² + w_o ‖log(R*ᵀ R(q))‖²`` for one frame of the robot."""

    def __init__(
        self,
        robot: Robot,
        T_target: Mat4,
        frame: str | None = None,
        position_weight: float = 1.0,
        orientation_weight: float = 0.1,
        name: str = "pose",
    ) -> None:
        super().__init__(name)
        self.robot = robot
        self.frame = frame or robot.tcp_frame
        robot.frame_id(self.frame)  # raises FrameNotFound listing the valid names
        self.T_target = np.asarray(T_target, float)
        self.position_weight = position_weight
        self.orientation_weight = orientation_weight

    def errors(self, q: NDArray[np.float64]) -> tuple[float, float]:
        return self.pose_target().errors(q)

    def pose_target(self) -> PoseTarget:
        return PoseTarget(
            self.robot, self.frame, self.T_target, self.position_weight, self.orientation_weight
        )

    def evaluate(self, candidate: NDArray[np.float64]) -> float:
        T = self.robot.fk(candidate, self.frame)
        dp = T[:3, 3] - self.T_target[:3, 3]
        w = pin.log3(self.T_target[:3, :3].T @ T[:3, :3])
        return float(self.position_weight * dp @ dp + self.orientation_weight * w @ w)


class PostureTask(Objective):
    """``½ w ‖q - q_ref‖²``: keeps the solution near a reference (e.g. the rest pose)."""

    def __init__(
        self, q_ref: NDArray[np.float64], weight: float = 1e-4, name: str = "posture"
    ) -> None:
        super().__init__(name)
        self.q_ref = np.asarray(q_ref, float)
        self.weight = weight

    def evaluate(self, candidate: NDArray[np.float64]) -> float:
        d = np.asarray(candidate, float) - self.q_ref
        return float(0.5 * self.weight * d @ d)

    def posture(self) -> tuple[NDArray[np.float64], float]:
        """(reference configuration, weight)."""
        return self.q_ref, self.weight


class JointLimits(Constraint):
    """``lower + margin <= q <= upper - margin`` (radians or metres per joint)."""

    def __init__(self, robot: Robot, margin: float = 0.02, name: str = "joint_limits") -> None:
        super().__init__(name)
        self.robot = robot
        self.margin = margin
        lo, hi = robot.lower_limits, robot.upper_limits
        self.lower = np.minimum(lo + margin, (lo + hi) / 2)
        self.upper = np.maximum(hi - margin, (lo + hi) / 2)

    def evaluate(self, candidate: NDArray[np.float64]) -> NDArray[np.float64]:
        q = np.asarray(candidate, float)
        return np.concatenate([self.lower - q, q - self.upper])

    def joint_bounds(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return self.lower, self.upper

    def labels(self, candidate: NDArray[np.float64]) -> list[str]:
        names = self.robot.joint_names
        return [f"{n} >= lower" for n in names] + [f"{n} <= upper" for n in names]


class JointStep(Constraint):
    """``|q - q_prev| <= max_step`` per joint: continuity along a path (no flips)."""

    def __init__(
        self, q_prev: NDArray[np.float64], max_step: float, name: str = "joint_step"
    ) -> None:
        super().__init__(name)
        self.q_prev = np.asarray(q_prev, float)
        self.max_step = float(max_step)

    def evaluate(self, candidate: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.abs(np.asarray(candidate, float) - self.q_prev) - self.max_step

    def joint_bounds(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return self.q_prev - self.max_step, self.q_prev + self.max_step


def ik_problem(
    robot: Robot,
    T_target: Mat4,
    q_ref: NDArray[np.float64] | None = None,
    limit_margin: float = 0.02,
    q_prev: NDArray[np.float64] | None = None,
    max_step: float | None = None,
    frame: str | None = None,
    posture_weight: float = 1e-4,
) -> Problem:
    """The standard IK program: reach ``T_target`` with ``frame`` (default: the TCP)."""
    objective = FramePoseTask(robot, T_target, frame) + PostureTask(
        robot.rest_q if q_ref is None else q_ref, posture_weight
    )
    constraints: list[Constraint] = [JointLimits(robot, limit_margin)]
    if q_prev is not None and max_step is not None:
        constraints.append(JointStep(q_prev, max_step))
    return Problem(objective, tuple(constraints))
