"""Parallel-jaw grasps of a part, and their feasibility records.

A grasp is a TCP pose in the part frame (``T_part_tcp``: z = approach, y = finger axis)
and the jaw opening at the contacts. Feasibility records carry the arm's joint solutions
and the *conditional* collision sets of Alg. 2–4: parts that only matter if present.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from assemblyopt.geometry import Mat4, pose_from_json, pose_to_json

#: a gripper opens or closes in steps of this much between checked rows (m): the motion
#: stage's gripper actions, and the grasp stage's check of a release, use the same ones
GRIPPER_STEP_M = 1e-3


def gripper_rows(ap_from: float, ap_to: float, step_m: float = GRIPPER_STEP_M) -> NDArray:
    """The jaw openings (m) of a gripper action from ``ap_from`` to ``ap_to``, both ends
    included, at most ``step_m`` apart: the rows the motion stage emits and checks."""
    n = max(2, int(np.ceil(abs(ap_to - ap_from) / step_m)) + 1)
    return np.linspace(ap_from, ap_to, n)


@dataclass(frozen=True)
class Grasp:
    """An antipodal grasp candidate of one part (part frame, metres)."""

    id: int
    part: str
    T_part_tcp: Mat4
    #: distance between the two contact points (jaw opening at the grasp)
    width_m: float
    #: the two antipodal contact points
    contacts_m: NDArray[np.float64]
    #: part surface points under the finger pads (the grasp's contact points for f3/f4)
    pad_points_m: NDArray[np.float64]
    #: |n_p · n_q| of the contact normals (1 = perfectly antipodal)
    antipodality: float

    @property
    def approach(self) -> NDArray[np.float64]:
        return self.T_part_tcp[:3, 2]

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "part": self.part,
            "T_part_tcp": pose_to_json(self.T_part_tcp),
            "width_m": self.width_m,
            "contacts_m": np.round(self.contacts_m, 9).tolist(),
            "pad_points_m": np.round(self.pad_points_m, 9).tolist(),
            "antipodality": self.antipodality,
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Grasp:
        return cls(
            id=int(data["id"]),
            part=str(data["part"]),
            T_part_tcp=pose_from_json(data["T_part_tcp"]),
            width_m=float(data["width_m"]),
            contacts_m=np.asarray(data["contacts_m"], float).reshape(-1, 3),
            pad_points_m=np.asarray(data["pad_points_m"], float).reshape(-1, 3),
            antipodality=float(data["antipodality"]),
        )


#: a hold in the way of more than this fraction of the probed pickups over the fixture
#: region reaches across it (on cooling_manifold with dual_panda the base's holds are in
#: the way of 0-21 % or of 67-71 %; a hold of the second kind cost the motion stage 4
#: feedback attempts)
MAX_PICKUPS_BLOCKED = 0.5


def across_fixture(pickups_blocked: float) -> bool:
    """Whether a hold in the way of this fraction of the probed pickups reaches across the
    fixture region (:data:`MAX_PICKUPS_BLOCKED`)."""
    return pickups_blocked > MAX_PICKUPS_BLOCKED


@dataclass(frozen=True)
class Push:
    """Assembling by a push (issue 16): the assembling arm lets go of the part
    ``distance_m`` short of its goal on the straight last stretch of its path (where the
    parts assembled before it keep it on its line), backs off, closes its jaw and pushes
    it home with the fingertips on its back face (see :mod:`assemblyopt.solvers.push`)."""

    #: index into the part's dense disassembly path (goal = 0) where it is let go
    release_index: int
    distance_m: float
    #: unit direction of the straight stretch, the way out (assembly frame): the part is
    #: let go at its goal shifted by ``distance_m`` along it
    direction: NDArray[np.float64]
    #: the TCP while pushing, in the part frame (z along the push)
    T_part_tcp: Mat4
    #: the jaw's opening while pushing (closed), m
    aperture_m: float
    #: joint vectors along the push, the goal first (to the release pose)
    q_path: tuple[NDArray[np.float64], ...]
    #: backed off ``retract_m`` along the TCP axis from the push's start, and its end
    q_approach: NDArray[np.float64]
    q_retract: NDArray[np.float64]

    def to_json(self) -> dict[str, Any]:
        return {
            "release_index": self.release_index,
            "distance_m": self.distance_m,
            "direction": np.round(self.direction, 12).tolist(),
            "T_part_tcp": pose_to_json(self.T_part_tcp),
            "aperture_m": self.aperture_m,
            "q_path": [np.round(q, 9).tolist() for q in self.q_path],
            "q_approach": np.round(self.q_approach, 9).tolist(),
            "q_retract": np.round(self.q_retract, 9).tolist(),
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Push:
        return cls(
            int(data["release_index"]),
            float(data["distance_m"]),
            np.asarray(data["direction"], float),
            pose_from_json(data["T_part_tcp"]),
            float(data["aperture_m"]),
            tuple(np.asarray(q, float) for q in data["q_path"]),
            np.asarray(data["q_approach"], float),
            np.asarray(data["q_retract"], float),
        )


@dataclass(frozen=True)
class FeasibleGrasp:
    """A grasp that passed the assembling (Alg. 3) or holding (Alg. 4) checks."""

    grasp: Grasp
    role: str  # "assemble" or "hold"
    aperture_m: float
    #: joint vector at the goal (assembled) pose (pushed home: where it is let go)
    q_goal: NDArray[np.float64]
    #: assembling: joint vectors along the disassembly path (goal first; pushed home:
    #: from where it is let go) and at retract
    q_path: tuple[NDArray[np.float64], ...] = ()
    q_retract: NDArray[np.float64] | None = None
    #: parts that collide with the arm or gripper (must not be present when used)
    collides_with: frozenset[str] = field(default_factory=frozenset)
    #: holding: parts whose insertion path the holding arm obstructs
    blocks_insertion_of: frozenset[str] = field(default_factory=frozenset)
    #: screwing: indices i of ``q_path`` after which the wrist regrasps (q_path[i] and
    #: q_path[i + 1] hold the part at one pose, the wrist turned by whole symmetry turns)
    regrasp_after: tuple[int, ...] = ()
    #: jaw opening at release (assembling) or on the approach (holding), m
    release_m: float = 0.0
    #: holding: the fraction of probe pickups over the workcell's fixture region at which
    #: the holding arm is in the assembling arm's way (see GraspPlanner.pickups_blocked)
    pickups_blocked: float = 0.0
    #: assembling: let go short of the goal and pushed home (None: let go at the goal)
    push: Push | None = None

    @property
    def across_fixture(self) -> bool:
        """Holding: the arm reaches across the air above the fixture (it is in the way of
        more than :data:`MAX_PICKUPS_BLOCKED` of the probed pickups); such holds are
        ranked after every other."""
        return across_fixture(self.pickups_blocked)

    def to_json(self) -> dict[str, Any]:
        out = {
            "grasp": self.grasp.id,
            "role": self.role,
            "aperture_m": self.aperture_m,
            "q_goal": np.round(self.q_goal, 9).tolist(),
            "q_path": [np.round(q, 9).tolist() for q in self.q_path],
            "q_retract": None if self.q_retract is None else np.round(self.q_retract, 9).tolist(),
            "collides_with": sorted(self.collides_with),
            "blocks_insertion_of": sorted(self.blocks_insertion_of),
            "regrasp_after": list(self.regrasp_after),
            "release_m": self.release_m,
            "pickups_blocked": self.pickups_blocked,
        }
        if self.push is not None:  # (only where there is one: older files stay the same)
            out["push"] = self.push.to_json()
        return out


@dataclass
class PartGrasps:
    """Everything about one part's grasps: candidates, feasible ones, rejections."""

    part: str
    candidates: list[Grasp]
    assembling: list[FeasibleGrasp] = field(default_factory=list)
    holding: list[FeasibleGrasp] = field(default_factory=list)
    #: reason -> count, per role ("assemble"/"hold")
    rejected: dict[str, dict[str, int]] = field(default_factory=dict)
    seconds: float = 0.0

    def reject(self, role: str, reason: str) -> None:
        counts = self.rejected.setdefault(role, {})
        counts[reason] = counts.get(reason, 0) + 1

    def explanation(self, role: str) -> str:
        """Why no grasp of this role survived (empty if some did)."""
        feasible = self.assembling if role == "assemble" else self.holding
        if feasible:
            return ""
        if not self.candidates:
            counts = self.rejected.get("sampling", {})
            why = ", ".join(
                f"{n} × {r}"
                for r, n in sorted(counts.items(), key=lambda x: -x[1])
                if r not in _SAMPLING_SETTINGS
            )
            return f"no candidate survived sampling ({why or 'no surface pairs'})"
        counts = self.rejected.get(role, {})
        parts = ", ".join(f"{n} × {r}" for r, n in sorted(counts.items(), key=lambda x: -x[1]))
        return f"all {len(self.candidates)} candidates rejected: {parts}"


#: keys of a part's sampling record that are settings, not rejection counts
_SAMPLING_SETTINGS = (
    "kept",
    "round",
    "surface_points",
    "rolls",
    "depths",
    "budget_stopped_round",
    "on the axis",
    "refined",
)


def grasp_table(items: Sequence[FeasibleGrasp]) -> dict[int, FeasibleGrasp]:
    return {f.grasp.id: f for f in items}
