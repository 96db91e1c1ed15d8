"""Forward kinematics and Jacobians as CasADi expressions, transcribed from a Pinocchio model.

The PyPI ``pin`` wheels have no ``pinocchio.casadi``, so the kinematic tree (parents,
joint placements, joint axes, frame placements) is copied once into CasADi. The
expressions work on any CasADi symbol (SX or MX), so IK and trajectory NLPs can embed them.

Supported joints: revolute (X/Y/Z and unaligned) and prismatic (X/Y/Z and unaligned),
i.e. every joint with nq = nv = 1. Others raise :class:`UnsupportedJoint`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Literal

import casadi as ca
import numpy as np
import pinocchio as pin

from assemblyopt.errors import AssemblyOptError, FrameNotFound

Reference = Literal["local_world_aligned", "world", "local"]


class UnsupportedJoint(AssemblyOptError):
    """A joint type that the CasADi transcription does not handle."""


@dataclass(frozen=True)
class _Joint:
    name: str
    parent: int
    idx_q: int
    kind: Literal["revolute", "prismatic"]
    axis: np.ndarray
    R_placement: np.ndarray
    p_placement: np.ndarray


_AXES = {
    "X": np.array([1.0, 0.0, 0.0]),
    "Y": np.array([0.0, 1.0, 0.0]),
    "Z": np.array([0.0, 0.0, 1.0]),
}


def _joint_kind(jm: pin.JointModel) -> tuple[Literal["revolute", "prismatic"], np.ndarray]:
    short = jm.shortname()
    if short in ("JointModelRX", "JointModelRY", "JointModelRZ"):
        return "revolute", _AXES[short[-1]]
    if short in ("JointModelPX", "JointModelPY", "JointModelPZ"):
        return "prismatic", _AXES[short[-1]]
    if short == "JointModelRevoluteUnaligned":
        return "revolute", np.asarray(jm.extract().axis, float)
    if short == "JointModelPrismaticUnaligned":
        return "prismatic", np.asarray(jm.extract().axis, float)
    raise UnsupportedJoint(
        f"joint type {short} is not supported by the CasADi transcription.",
        "Use revolute or prismatic joints (continuous joints: give them position limits).",
    )


def _axis_rotation(axis: np.ndarray, angle: ca.SX | ca.MX) -> ca.SX | ca.MX:
    """Rodrigues' formula; exact zeros kept for the principal axes."""
    c, s = ca.cos(angle), ca.sin(angle)
    x, y, z = (float(a) for a in axis)
    if (x, y, z) == (1.0, 0.0, 0.0):
        return ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c, -s), ca.horzcat(0, s, c))
    if (x, y, z) == (0.0, 1.0, 0.0):
        return ca.vertcat(ca.horzcat(c, 0, s), ca.horzcat(0, 1, 0), ca.horzcat(-s, 0, c))
    if (x, y, z) == (0.0, 0.0, 1.0):
        return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))
    K = ca.DM(np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]]))
    return ca.DM.eye(3) + s * K + (1 - c) * ca.mtimes(K, K)


class CasadiKinematics:
    """FK and Jacobians of every frame of a Pinocchio model as CasADi functions.

    Build with :meth:`from_pinocchio`. ``q`` is the model's configuration vector (nq).
    """

    def __init__(
        self, joints: list[_Joint], frames: dict[str, tuple[int, np.ndarray]], nq: int
    ) -> None:
        self._joints = joints
        self._frames = frames
        self.nq = nq
        self.q = ca.SX.sym("q", nq)

    @classmethod
    def from_pinocchio(cls, model: pin.Model) -> CasadiKinematics:
        """Transcribe ``model`` (joint tree and frames; inertias are not used)."""
        joints: list[_Joint] = [
            _Joint("universe", -1, -1, "revolute", np.zeros(3), np.eye(3), np.zeros(3))
        ]
        for i in range(1, model.njoints):
            jm = model.joints[i]
            if jm.nq != 1 or jm.nv != 1:
                raise UnsupportedJoint(
                    f"joint {model.names[i]!r} has nq={jm.nq}, nv={jm.nv}.",
                    "Only 1-dof revolute and prismatic joints are supported.",
                )
            kind, axis = _joint_kind(jm)
            M = model.jointPlacements[i]
            joints.append(
                _Joint(
                    model.names[i],
                    int(model.parents[i]),
                    int(jm.idx_q),
                    kind,
                    axis,
                    np.asarray(M.rotation, float).copy(),
                    np.asarray(M.translation, float).copy(),
                )
            )
        frames = {
            f.name: (int(f.parentJoint), np.asarray(f.placement.homogeneous, float).copy())
            for f in model.frames
        }
        return cls(joints, frames, model.nq)

    @property
    def frame_names(self) -> list[str]:
        return list(self._frames)

    def _frame(self, frame: str) -> tuple[int, np.ndarray]:
        if frame not in self._frames:
            raise FrameNotFound(frame, self._frames, "the CasADi kinematics")
        return self._frames[frame]

    def _support(self, joint: int) -> list[int]:
        chain = []
        while joint > 0:
            chain.append(joint)
            joint = self._joints[joint].parent
        return chain[::-1]

    def joint_poses(self, q: ca.SX | ca.MX, upto: int) -> dict[int, tuple]:
        """World (R, p) of every joint on the chain to joint ``upto``, for symbol ``q``."""
        poses: dict[int, tuple] = {0: (ca.DM.eye(3), ca.DM.zeros(3))}
        for j in self._support(upto):
            J = self._joints[j]
            R_par, p_par = poses[J.parent]
            R0 = ca.mtimes(R_par, ca.DM(J.R_placement))
            p0 = p_par + ca.mtimes(R_par, ca.DM(J.p_placement))
            qj = q[J.idx_q]
            if J.kind == "revolute":
                poses[j] = (ca.mtimes(R0, _axis_rotation(J.axis, qj)), p0)
            else:
                poses[j] = (R0, p0 + ca.mtimes(R0, ca.DM(J.axis)) * qj)
        return poses

    def frame_pose(self, frame: str, q: ca.SX | ca.MX) -> tuple:
        """(R, p): world rotation (3×3) and position (3) of ``frame`` as expressions of ``q``."""
        joint, M = self._frame(frame)
        R_j, p_j = self.joint_poses(q, joint)[joint]
        R = ca.mtimes(R_j, ca.DM(M[:3, :3]))
        p = p_j + ca.mtimes(R_j, ca.DM(M[:3, 3]))
        return R, p

    def frame_jacobian_expr(
        self, frame: str, q: ca.SX | ca.MX, reference: Reference = "local_world_aligned"
    ) -> ca.SX | ca.MX:
        """Geometric 6×nq Jacobian (linear rows first, then angular), like Pinocchio's."""
        joint, M = self._frame(frame)
        poses = self.joint_poses(q, joint)
        R_j, p_j = poses[joint]
        R_f = ca.mtimes(R_j, ca.DM(M[:3, :3]))
        p_f = p_j + ca.mtimes(R_j, ca.DM(M[:3, 3]))
        zero = ca.SX.zeros(6, 1) if isinstance(q, ca.SX) else ca.MX.zeros(6, 1)
        cols = [zero] * self.nq
        for j in self._support(joint):
            J = self._joints[j]
            R, p = poses[j]
            a = ca.mtimes(R, ca.DM(J.axis))
            if J.kind == "revolute":
                lin = ca.cross(a, p_f - p) if reference != "world" else ca.cross(p, a)
                ang = a
            else:
                lin, ang = a, ca.DM.zeros(3)
            if reference == "local":
                lin, ang = ca.mtimes(R_f.T, lin), ca.mtimes(R_f.T, ang)
            cols[J.idx_q] = ca.vertcat(lin, ang)
        return ca.horzcat(*cols)

    @cache  # noqa: B019 - one Function per frame and object, on purpose
    def fk(self, frame: str) -> ca.Function:
        """``q -> T`` (4×4 world pose of ``frame``)."""
        R, p = self.frame_pose(frame, self.q)
        T = ca.vertcat(ca.horzcat(R, p), ca.DM([[0, 0, 0, 1]]))
        return ca.Function(f"fk_{frame}", [self.q], [T], ["q"], ["T"])

    @cache  # noqa: B019
    def jacobian(self, frame: str, reference: Reference = "local_world_aligned") -> ca.Function:
        """``q -> J`` (6×nq), in Pinocchio's reference-frame conventions."""
        if reference not in ("local_world_aligned", "world", "local"):
            raise ValueError(
                f"reference must be local_world_aligned, world or local, not {reference!r}"
            )
        J = self.frame_jacobian_expr(frame, self.q, reference)
        return ca.Function(f"jac_{frame}_{reference}", [self.q], [J], ["q"], ["J"])

    def pose_numeric(self, frame: str, q: np.ndarray) -> np.ndarray:
        """Evaluate :meth:`fk` at a numeric ``q`` (4×4 numpy array)."""
        return np.asarray(self.fk(frame)(np.asarray(q, float)), float)

    def jacobian_numeric(
        self, frame: str, q: np.ndarray, reference: Reference = "local_world_aligned"
    ) -> np.ndarray:
        return np.asarray(self.jacobian(frame, reference)(np.asarray(q, float)), float)
