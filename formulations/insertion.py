"""One insertion of a plan as a learning problem: task, frame, observation, action, reward.

The method trains one policy per assembly on every insertion step of it (its App. D).
An :class:`InsertionTask` is one step: the inserted part held at its planned grasp, the
parts already assembled around it (all of them), and the planned insertion line from the
free end of the disassembly path to the assembled pose. The policy moves the part's
tool-centre point (TCP) by position increments, orientation held.

The terms are numeric, like every term of the project, and vectorised: an
:class:`InsertionState` holds any number of states (arrays ``(..., 3)``), and each term's
``values`` gives one number (or vector) per state; ``evaluate`` is the same for a single
state. Positions are the TCP's, in metres, in the world frame of the plan:

- :class:`PathFrame`: world, or path-centric (the insertion line onto −z, its length
  scaled to a common 2 cm);
- :class:`GoalObservation`: the observed goal minus the TCP, in the frame (the actor's
  input); the critic's input adds the true goal minus the TCP;
- :class:`InsertionAction`: a policy output (3 numbers) to the next TCP target, nominal
  or residual on top of the step toward the goal along the path;
- :class:`GoalDistance` (objective; reward = −cost) and :class:`Inserted` (constraint:
  the success test);
- :class:`GoalOffset`: the randomisation, the true goal off the nominal one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from assemblyopt.errors import ConfigError
from assemblyopt.formulations.base import Constraint, Objective
from assemblyopt.geometry import Mat4, pose_from_json, rotation_aligning, transform_points
from assemblyopt.plan import assembling_arm

FrameName = Literal["path", "world"]
ActionMode = Literal["residual", "nominal"]
FRAMES: tuple[str, ...] = ("path", "world")
ACTIONS: tuple[str, ...] = ("residual", "nominal")
#: how a trained Gaussian policy acts: "sample" draws from it (what PPO optimised: the goal
#: offset is hidden from the actor, and a memoryless policy that cannot see it may need
#: its spread to get out of a jam), "mean" takes its mean
POLICY_ACTIONS: tuple[str, ...] = ("sample", "mean")
#: how a specialist's PPO sets its learning rate (assemblyopt.sim.learn.PPOSettings):
#: "adaptive" (the method's KL-adaptive schedule), "fixed"
LR_SCHEDULES: tuple[str, ...] = ("adaptive", "fixed")
#: which of a training run's policies a specialist keeps (assemblyopt.sim.learn.PPOSettings):
#: "last" (the policy after the last update), "best" (rl_games' best checkpoint: the policy
#: that played the rollout with the highest mean return over the last 100 training episodes)
POLICY_KEEPS: tuple[str, ...] = ("last", "best")


def check_policy_actions(actions: str) -> None:
    """A typed error unless ``actions`` is one of :data:`POLICY_ACTIONS`."""
    if actions not in POLICY_ACTIONS:
        raise ConfigError(
            f"unknown policy actions {actions!r}.", f"Use one of {', '.join(POLICY_ACTIONS)}."
        )


@dataclass(frozen=True)
class PathFrame:
    """Coordinates in which the policy sees and acts: ``u = S · R · v`` for a world
    vector ``v``, with ``R`` a rotation and ``S = diag(1, 1, 1/scale)``.

    Path-centric (:meth:`along`): ``R`` takes the insertion direction (free end →
    assembled) onto −z, and ``scale = length / common_length_m`` so that every insertion
    looks ``common_length_m`` long. World (:meth:`world`): identity, scale 1.
    """

    name: FrameName
    R_frame_world: NDArray[np.float64]
    scale: float

    @classmethod
    def world(cls) -> PathFrame:
        return cls("world", np.eye(3), 1.0)

    @classmethod
    def along(
        cls, p_free_m: NDArray, p_assembled_m: NDArray, common_length_m: float = 0.02
    ) -> PathFrame:
        """The path-centric frame of the straight line from ``p_free_m`` to
        ``p_assembled_m`` (any direction, +z included: see :func:`rotation_aligning`)."""
        d = np.asarray(p_assembled_m, float) - np.asarray(p_free_m, float)
        length = float(np.linalg.norm(d))
        if length < 1e-9:
            raise ConfigError(
                "an insertion path of zero length has no path-centric frame.",
                "Give the free end and the assembled position of a real insertion.",
            )
        R = rotation_aligning(d / length, [0.0, 0.0, -1.0])
        return cls("path", R, length / common_length_m)

    @classmethod
    def named(cls, name: str, p_free_m: NDArray, p_assembled_m: NDArray) -> PathFrame:
        if name == "world":
            return cls.world()
        if name == "path":
            return cls.along(p_free_m, p_assembled_m)
        raise ConfigError(f"unknown frame {name!r}.", f"Use one of {', '.join(FRAMES)}.")

    @property
    def _s(self) -> NDArray[np.float64]:
        return np.array([1.0, 1.0, 1.0 / self.scale])

    def to_frame(self, v_world: NDArray) -> NDArray[np.float64]:
        """World vectors ``(..., 3)`` (m) in the frame's scaled coordinates."""
        return (np.asarray(v_world, float) @ self.R_frame_world.T) * self._s

    def from_frame(self, u: NDArray) -> NDArray[np.float64]:
        """Scaled frame vectors ``(..., 3)`` back to world vectors (m)."""
        return (np.asarray(u, float) / self._s) @ self.R_frame_world


@dataclass
class InsertionState:
    """Any number of insertion states: TCP positions, true and observed goals, ``(..., 3)``
    (m, world). The observed goal is where the robot believes the goal is (the plan's)."""

    tcp_m: NDArray[np.float64]
    goal_true_m: NDArray[np.float64]
    goal_observed_m: NDArray[np.float64]


@dataclass(frozen=True)
class InsertionTask:
    """One insertion step of a plan (see the module docstring). Poses are world poses
    of the plan (m); the path is the TCP's, resampled to ``len(path_tcp_m)`` points,
    ``path_tcp_m[0]`` assembled, ``path_tcp_m[-1]`` the free end."""

    assembly: str
    step: int
    part: str
    assembled: tuple[str, ...]
    T_world_goal: dict[str, Mat4]
    T_part_tcp: Mat4
    aperture_m: float
    path_tcp_m: NDArray[np.float64]
    #: the inserted part's mass (kg)
    part_mass_kg: float = 0.0
    #: the held part during this insertion (the holding arm's), or None
    held: str | None = None
    #: the workcell arm that inserts ("hold": the roles are exchanged at this step)
    arm: str = "assemble"

    @property
    def name(self) -> str:
        return f"step {self.step}: part {self.part}"

    @property
    def T_world_tcp_goal(self) -> Mat4:
        return self.T_world_goal[self.part] @ self.T_part_tcp

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(self.path_tcp_m[-1] - self.path_tcp_m[0]))

    def frame(self, name: str) -> PathFrame:
        return PathFrame.named(name, self.path_tcp_m[-1], self.path_tcp_m[0])


def resample_path(points: NDArray, n: int) -> NDArray[np.float64]:
    """``n`` points evenly spaced by arc length along the polyline ``points`` (m)."""
    P = np.asarray(points, float)
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    if s[-1] <= 0.0:
        return np.repeat(P[:1], n, axis=0)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, P[:, k]) for k in range(3)], axis=1)


def insertion_tasks(plan: dict[str, Any], n_path: int = 10) -> list[InsertionTask]:
    """Every insertion step of ``plan`` (a ``plan.json`` dict) that can be learned with
    the orientation held: the first step (a placement, nothing to insert into), pre-placed
    parts, screwed steps (a screw turns the part) and steps pushed home (let go short of
    the goal) are left out; they stay open loop.
    The path is the part's disassembly path reversed, the TCP's positions at the planned
    grasp, with the orientation of the assembled pose."""
    goals = {p: pose_from_json(v["T_world_goal"]) for p, v in plan["assembly"]["parts"].items()}
    paths = plan["precedence"]["paths"]
    out = []
    done: list[str] = []
    for k, step in enumerate(plan["sequence"]["steps"]):
        part = step["part"]
        if (
            not done
            or step.get("pre_placed")
            or step.get("screw")
            or step.get("push")
            or step["assembling_grasp"] is None
        ):
            done.append(part)
            continue
        grasp = step["assembling_grasp"]
        T_part_tcp = pose_from_json(grasp["T_part_tcp"])
        tcp_local = T_part_tcp[:3, 3]
        tcp = np.array([transform_points(pose_from_json(P), [tcp_local])[0] for P in paths[part]])
        out.append(
            InsertionTask(
                assembly=str(plan["assembly"].get("name", "assembly")),
                step=k,
                part=part,
                assembled=tuple(done),
                T_world_goal={p: goals[p] for p in [*done, part]},
                T_part_tcp=T_part_tcp,
                aperture_m=float(grasp["aperture_m"]),
                path_tcp_m=resample_path(tcp, n_path),
                part_mass_kg=float(plan["assembly"]["parts"][part]["mass"]["mass_kg"]),
                held=step.get("held"),
                arm=assembling_arm(step),
            )
        )
        done.append(part)
    return out


@dataclass(frozen=True)
class GoalObservation:
    """The actor's observation: observed goal − TCP in ``frame`` (scaled, m); the
    critic's (:meth:`privileged`) adds the true goal − TCP."""

    frame: PathFrame

    def values(self, state: InsertionState) -> NDArray[np.float64]:
        return self.frame.to_frame(state.goal_observed_m - state.tcp_m)

    def privileged(self, state: InsertionState) -> NDArray[np.float64]:
        true = self.frame.to_frame(state.goal_true_m - state.tcp_m)
        return np.concatenate([self.values(state), true], axis=-1)

    def evaluate(self, state: InsertionState) -> NDArray[np.float64]:
        return self.values(state)


@dataclass(frozen=True)
class InsertionAction:
    """A policy output ``a`` (3 numbers, scaled frame) to the next TCP target (world, m):
    ``target = tcp + from_frame(step_m · (a + r))``. Nominal: ``r = 0``. Residual:
    ``r`` is the unit vector toward the observed goal in the scaled frame, shortened to
    land on the goal when it is nearer than one step, so that a zero policy follows the
    planned line to the goal and stops there (open-loop tracking)."""

    frame: PathFrame
    mode: ActionMode = "residual"
    step_m: float = 0.005

    def __post_init__(self) -> None:
        if self.mode not in ACTIONS:
            raise ConfigError(
                f"unknown action mode {self.mode!r}.", f"Use one of {', '.join(ACTIONS)}."
            )

    def nominal_step(self, state: InsertionState) -> NDArray[np.float64]:
        """The residual's base ``r`` (scaled frame, in units of ``step_m``)."""
        to_goal = self.frame.to_frame(state.goal_observed_m - state.tcp_m)
        dist = np.linalg.norm(to_goal, axis=-1, keepdims=True)
        return to_goal / np.maximum(dist, self.step_m)

    def target(self, state: InsertionState, action: NDArray) -> NDArray[np.float64]:
        u = np.asarray(action, float)
        if self.mode == "residual":
            u = u + self.nominal_step(state)
        return state.tcp_m + self.frame.from_frame(self.step_m * u)


@dataclass
class GoalDistance(Objective):
    """The method's per-step cost ``1000 · min(dist, cap_m)``, dist = |true goal − TCP|
    in the scaled frame (m); the reward is its negative (no success bonus)."""

    frame: PathFrame
    cap_m: float = 0.03
    weight: float = 1000.0
    name: str = field(default="goal_distance")

    def values(self, state: InsertionState) -> NDArray[np.float64]:
        d = np.linalg.norm(self.frame.to_frame(state.goal_true_m - state.tcp_m), axis=-1)
        return self.weight * np.minimum(d, self.cap_m)

    def evaluate(self, state: InsertionState) -> float:
        return float(np.sum(self.values(state)))


@dataclass
class Inserted(Constraint):
    """Success: ``dist − tol_m <= 0``, dist = |true goal − TCP| in the scaled frame (the
    method's test, 5 mm; in the path frame a long insertion's depth counts less)."""

    frame: PathFrame
    tol_m: float = 0.005
    name: str = field(default="inserted")

    def evaluate(self, state: InsertionState) -> NDArray[np.float64]:
        d = np.linalg.norm(self.frame.to_frame(state.goal_true_m - state.tcp_m), axis=-1)
        return np.atleast_1d(d - self.tol_m)


@dataclass(frozen=True)
class GoalOffset:
    """The randomisation: the true goal is off the observed one by a uniform draw within
    ±``range_m`` per world axis (the parts are not where the plan has them)."""

    range_m: float = 0.003

    def draw(self, rng: np.random.Generator, n: int) -> NDArray[np.float64]:
        return rng.uniform(-self.range_m, self.range_m, size=(n, 3))
