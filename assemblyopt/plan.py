"""The executable plan: time-parametrised trajectories of both arms, in the order they start.

A :class:`Trajectory` is one motion (or gripper action) of one arm; the two arms'
trajectories may overlap in time (each arm's follow one another). ``plan.json``
(``assemblyopt.plan/2``, schema in ``assemblyopt/schemas/plan.schema.json``) holds them
with everything needed to re-check the plan from the files alone
(:mod:`assemblyopt.validate`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import trimesh
from numpy.typing import NDArray

from assemblyopt.assembly import Assembly, load_assembly
from assemblyopt.errors import ConfigError
from assemblyopt.geometry import Mat4, pose_from_json
from assemblyopt.robots import Robot, resolve_urdf
from assemblyopt.workcell import workcell_spec

PLAN_FORMAT = "assemblyopt.plan/2"

Kind = Literal["transit", "transfer", "insert", "push", "retract", "regrasp", "gripper"]
KINDS: tuple[str, ...] = (
    "transit",
    "transfer",
    "insert",
    "push",
    "retract",
    "regrasp",
    "gripper",
)
#: kinds that move a part into its assembled pose (the last of a step's ends there)
INSERTING: tuple[str, ...] = ("insert", "push")
#: kinds during which the arm moves a part with it (gripped, or pushed by the closed jaw)
MOVING_A_PART: tuple[str, ...] = ("transfer", *INSERTING)


@dataclass
class Trajectory:
    """One arm's motion: rows of (time s, joint vector rad, gripper aperture m)."""

    arm: str
    kind: Kind
    #: the part carried (transfer, insert), pushed home by the closed jaw (push), or
    #: gripped / released (gripper); else None
    part: str | None
    #: parts in their assembled pose when the motion starts
    assembled: tuple[str, ...]
    t: NDArray[np.float64]
    q: NDArray[np.float64]
    aperture_m: NDArray[np.float64]
    #: index of the sequence step this motion serves (-1: final return home)
    step: int = -1
    stats: dict[str, Any] = field(default_factory=dict)
    #: where the part it moves (transfer, insert) is in the TCP frame; kept in memory
    #: for re-timing the plan (plan.json's readers get it from the grasps)
    T_tcp_carried: Mat4 | None = field(default=None, compare=False, repr=False)

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])

    def shifted(self, t0: float, assembled: tuple[str, ...] | None = None) -> Trajectory:
        """The same motion starting at time ``t0`` (with the parts ``assembled`` then)."""
        return Trajectory(
            self.arm,
            self.kind,
            self.part,
            self.assembled if assembled is None else assembled,
            self.t - self.t[0] + t0,
            self.q,
            self.aperture_m,
            self.step,
            self.stats,
            self.T_tcp_carried,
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


def assembling_arm(step: dict[str, Any]) -> str:
    """The workcell arm that inserts a step's part (a sequence.json or plan.json step;
    files written before the roles could swap have no such field: the assembling arm)."""
    return str(step.get("assembling_arm", "assemble"))


def robots_from_plan(plan: dict[str, Any]) -> dict[str, Any]:
    """Both arms of a plan, rebuilt from the URDFs and base poses it names (by role).

    A preset robot's URDF is found by its ``urdf_ref`` (package-relative), so a plan copied
    to another machine or kept after its venv moved still loads.

    Raises a typed error when a URDF is missing or its joints differ from the plan's.
    """
    wc = plan["workcell"]
    spec = workcell_spec(wc["name"] if wc["source"] == "preset" else wc["source"])
    specs = {a.role: a.robot for a in spec.arms}
    robots = {}
    for role, a in wc["arms"].items():
        rs = specs[role]
        # a preset robot's URDF by its place in example-robot-data (the planning machine's
        # absolute path need not exist here); other URDFs by their path
        urdf = resolve_urdf(a["urdf_ref"]) if a.get("urdf_ref") else Path(a["urdf"])
        if not urdf.is_file() or Path(rs.urdf).resolve() != urdf.resolve():
            raise ConfigError(
                f"the {role} arm's URDF {urdf} is not the workcell's or is missing.",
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


@dataclass
class PlanFolder:
    """A plan folder as the report wing reads it: plan.json, both robots rebuilt from it,
    the assembly and the fixture mesh (metres, world frame; None if the plan has none).

    The validator keeps its own loading (it must stay independent of this one).
    """

    out: Path
    plan: dict[str, Any]
    robots: dict[str, Robot]
    assembly: Assembly
    fixture: trimesh.Trimesh | None

    @classmethod
    def load(cls, out: Path | str, assembly: Assembly | None = None) -> PlanFolder:
        """Read ``out/plan.json`` and what it names; ``assembly``: the plan's assembly,
        already in memory (otherwise loaded from the plan's record)."""
        out = Path(out)
        path = out / "plan.json"
        if not path.is_file():
            raise ConfigError(f"{path} does not exist.", "Run `assemblyopt plan` first.")
        plan = json.loads(path.read_text())
        rec = plan["assembly"]
        if assembly is None:
            assembly = load_assembly(rec["source"], units=rec["unit_scale"])
        fixture = None
        for ob in plan["workcell"]["obstacles"]:
            if ob["kind"] == "mesh":
                fixture = trimesh.load(out / ob["file"], file_type="stl", force="mesh")
                fixture.apply_scale(float(ob["scale"]))
                fixture.apply_transform(pose_from_json(ob["pose"]))
        return cls(out, plan, robots_from_plan(plan), assembly, fixture)

    @classmethod
    def of(cls, plan: PlanFolder | Path | str) -> PlanFolder:
        """``plan`` itself if it is already read, else :meth:`load` of that folder."""
        return plan if isinstance(plan, PlanFolder) else cls.load(plan)


@dataclass
class Frame:
    """The plan at one time: joints and apertures per arm, pose and state per part."""

    t: float
    q: dict[str, NDArray]
    aperture: dict[str, float]
    poses: dict[str, Mat4]
    #: per part: "fixture", "carried", "placed" (let go of partway in), "held" or "assembled"
    states: dict[str, str]


def timeline(plan: dict[str, Any], robots: dict[str, Any], times: Any) -> list[Frame]:
    """Frames of the plan at the given (increasing) times, from plan.json alone: both
    arms where their trajectories have them at that instant (they may move at once)."""
    rec = plan["assembly"]
    wc = plan["workcell"]
    times = np.asarray(times, float)
    goal = {p: pose_from_json(v["T_world_goal"]) for p, v in rec["parts"].items()}
    pose = {p: pose_from_json(v["T_world_part"]) for p, v in plan["fixture"]["parts"].items()}
    state = dict.fromkeys(pose, "fixture")
    for p in plan["sequence"].get("pre_placed", []):  # in place from the start
        pose[p], state[p] = goal[p], "assembled"
    grasp = {
        s["part"]: np.linalg.inv(pose_from_json(s["assembling_grasp"]["T_part_tcp"]))
        for s in plan["sequence"]["steps"]
        if s["assembling_grasp"] is not None
    }
    screwed = {s["part"] for s in plan["sequence"]["steps"] if s.get("screw")}
    # a part pushed home moves with the closed jaw as the step's push puts it
    pushed = {
        s["part"]: np.linalg.inv(pose_from_json(s["push"]["T_part_tcp"]))
        for s in plan["sequence"]["steps"]
        if s.get("push")
    }
    let_go = screwed | set(pushed)  # (let go of partway in)
    q = {role: np.asarray(a["home_q"], float) for role, a in wc["arms"].items()}
    ap = dict.fromkeys(q, 0.04)
    for role in q:  # grippers start as their first motion has them
        first = next((tr for tr in plan["trajectories"] if tr["arm"] == role), None)
        if first is not None:
            ap[role] = float(first["aperture_m"][0])
    trajs = []
    for tr in plan["trajectories"]:
        t = np.asarray(tr["t"], float)
        trajs.append((tr, t, np.asarray(tr["q"], float).reshape(len(t), -1), tr["aperture_m"]))
    # starts and ends in time order; at one instant an end comes first
    events = sorted(
        [(float(t[0]), 1, k) for k, (_, t, _, _) in enumerate(trajs)]
        + [(float(t[-1]), 0, k) for k, (_, t, _, _) in enumerate(trajs)]
    )
    active: dict[str, int] = {}  # per arm, its trajectory last started

    def carried_of(tr: dict[str, Any]) -> str | None:
        return tr["part"] if tr["kind"] in MOVING_A_PART else None

    def T_tcp_part(tr: dict[str, Any], part: str) -> Mat4:
        return pushed[part] if tr["kind"] == "push" else grasp[part]

    def start(k: int) -> None:
        tr, _, Q, A = trajs[k]
        role = tr["arm"]
        active[role] = k
        if tr["kind"] == "gripper" and tr["part"] is not None and role == "hold":
            state[tr["part"]] = "held" if A[-1] < A[0] else "assembled"
        if tr["kind"] == "gripper" and tr["part"] in screwed and role == "assemble":
            if A[-1] < A[0]:  # regripped (after a wrist turn): the grasp it closes on
                grasp[tr["part"]] = np.linalg.inv(robots[role].fk(Q[-1])) @ pose[tr["part"]]
            else:
                state[tr["part"]] = "placed"
        elif (
            tr["kind"] == "gripper" and tr["part"] in pushed and role == "assemble" and A[-1] > A[0]
        ):
            state[tr["part"]] = "placed"

    def end(k: int) -> None:
        tr, _, Q, A = trajs[k]
        role, carried = tr["arm"], carried_of(tr)
        q[role], ap[role] = Q[-1].copy(), float(A[-1])
        if carried is not None:
            pose[carried] = robots[role].fk(q[role]) @ T_tcp_part(tr, carried)
            state[carried] = "carried"
        if tr["kind"] in INSERTING and tr["part"] is not None:
            at = pose[tr["part"]]
            if tr["part"] in let_go and np.linalg.norm(at[:3, 3] - goal[tr["part"]][:3, 3]) > 1e-3:
                return  # partway in: it stays where the wrist turned it to or was let go
            pose[tr["part"]] = goal[tr["part"]]
            state[tr["part"]] = "held" if state.get(tr["part"]) == "held" else "assembled"

    frames: list[Frame] = []
    e = 0
    for tau in times:
        tau = float(tau)
        while e < len(events) and (
            events[e][0] < tau - 1e-9 or (events[e][1] == 1 and events[e][0] <= tau + 1e-9)
        ):
            (start if events[e][1] == 1 else end)(events[e][2])
            e += 1
        for role, k in active.items():
            tr, t, Q, A = trajs[k]
            if not t[0] - 1e-9 <= tau <= t[-1] + 1e-9:
                continue  # ended: where its end left the arm
            if len(t) > 1:
                i = int(np.clip(np.searchsorted(t, tau), 1, len(t) - 1))
                s = float(np.clip((tau - t[i - 1]) / max(t[i] - t[i - 1], 1e-12), 0, 1))
                q[role] = Q[i - 1] + s * (Q[i] - Q[i - 1])
                ap[role] = float(A[i - 1] + s * (A[i] - A[i - 1]))
            carried = carried_of(tr)
            if carried is not None:
                pose[carried] = robots[role].fk(q[role]) @ T_tcp_part(tr, carried)
                state[carried] = "carried"
        frames.append(Frame(tau, dict(q), dict(ap), dict(pose), dict(state)))
    return frames
