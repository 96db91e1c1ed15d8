"""Execute a plan through a robot backend: planned joint motions for transit, each
insertion open loop or by a learned policy under path-frame impedance, with retries,
failure detection, alignment advice and intervention (the method's App. D.4, E.2, F).

:class:`Executor` walks the plan's trajectories in the order they start, streaming the
plan's samples from where it stopped (the two arms' trajectories may overlap; an insertion
has the cell to itself). A motion or gripper action is streamed to the backend at its
rate (the plan sampled by :func:`assemblyopt.sim.reference.plan_reference`: joint targets
with velocity and acceleration feed-forward, the planned aperture, a squeeze with the
rated force while gripping, the carried part's weight as payload). An insertion is:

- ``open-loop``: the planned joint motion, as ``assemblyopt simulate`` runs it;
- ``policy``: the trained specialist at 30 Hz; its increments go through the leaky
  integrator into a Cartesian impedance target (stiffer across the path than along it),
  orientation held at the assembled one. A try succeeds when the hand is within 3 mm of
  the goal along the path (the robot's own test, against the goal it believes in); it
  fails on stagnation, joint deviation or time-out. After a failure the hand backs off
  along the path, an advisor (if any) looks at the try's key frames and may move the
  believed goal 2 mm across the path, and the next try starts. After ``tries`` failures
  the executor asks for a person (in simulation: the part is put at its goal and the step
  counts as needing intervention).

After a policy insertion the hand is where the part fits, not where the plan had it: the
arm keeps that joint offset while the grippers act and sheds it over its next motion.
"""

from __future__ import annotations

import json
import multiprocessing
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from assemblyopt.errors import ConfigError
from assemblyopt.execute.advisor import Advice, AdviceContext, Advisor, lateral_moves, make_advisor
from assemblyopt.execute.backend import (
    CameraImage,
    ImpedanceTarget,
    MujocoBackend,
    RecordingBackend,
    RobotBackend,
    render_wrist_camera,
)
from assemblyopt.execute.control import (
    FailureMonitor,
    FailureRules,
    ImpedanceGains,
    LeakyActionIntegrator,
    path_impedance,
)
from assemblyopt.formulations.insertion import (
    GoalObservation,
    InsertionAction,
    InsertionState,
    InsertionTask,
    check_policy_actions,
    insertion_tasks,
)
from assemblyopt.geometry import Mat4, make_pose, pose_from_json
from assemblyopt.io import file_digest, inputs_key, write_json_atomic, write_text_atomic
from assemblyopt.plan import PlanFolder, assembling_arm
from assemblyopt.sim.reference import PlanReference, plan_reference
from assemblyopt.sim.run import (
    Randomisation,
    SimConfig,
    Trial,
    TrialVariation,
    angle_error,
    decompose_parts,
    mates_displacement,
    pose_error,
    symmetry_axis,
)
from assemblyopt.sim.scene import WristCameraMount

EXECUTION_FORMAT = "assemblyopt.execution/1"
CONTROLLERS: tuple[str, ...] = ("open-loop", "policy")


@dataclass(frozen=True)
class ExecuteConfig:
    """How to execute (SI units; defaults are the method's where it states them)."""

    controller: str = "open-loop"
    #: the policy file for ``policy`` (default: OUT/policies/path_residual.pt)
    policy_path: str | None = None
    #: how the policy acts: "sample" (draws from its Gaussian, seeded by the seed and the
    #: run) or "mean" (:data:`~assemblyopt.formulations.insertion.POLICY_ACTIONS`)
    policy_actions: str = "sample"
    tries: int = 1
    advisor: str = "none"
    runs: int = 1
    seed: int = 0
    #: per-run placement error of each part on the fixture, as ``simulate --noise``
    randomisation: Randomisation = field(default_factory=lambda: Randomisation(0.003))
    #: the insertion's impedance; None: the one the policy was trained under (its hand's
    #: translation and rotation stiffness, damping 2√K). The method's real-robot one
    #: (800 across, 400 along the path) is ``ImpedanceGains()``.
    gains: ImpedanceGains | None = None
    rules: FailureRules = field(default_factory=FailureRules)
    policy_hz: float = 30.0
    #: the leaky integrator: metres per unit action (None: the policy's training step,
    #: 5 mm; the method's real robot used 1 mm), band around the hand (path frame)
    action_scale_m: float | None = None
    band_m: tuple[float, float, float] = (0.01, 0.01, 0.02)
    #: an advisor's move (m, across the path)
    advice_step_m: float = 0.002
    backoff_s: float = 1.0
    #: camera frames per second kept during a try (10 key frames go to the advisor)
    camera_hz: float = 5.0
    settle_s: float = 0.5
    tail_s: float = 0.5
    #: the simulation's success test of a step (as ``simulate``'s)
    success_position_m: float = 1e-3
    success_angle_deg: float = 2.0
    jobs: int = 1

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ConfigError(
                f"unknown controller {self.controller!r}.", f"Use one of {', '.join(CONTROLLERS)}."
            )
        if self.tries < 1 or self.runs < 1:
            raise ConfigError(
                f"tries = {self.tries}, runs = {self.runs}.", "Ask for at least one of each."
            )
        make_advisor(self.advisor)  # a typed error naming the valid advisors
        check_policy_actions(self.policy_actions)


@dataclass
class TryRecord:
    outcome: str  # "success" or "failure"
    reason: str
    duration_s: float
    advice: dict[str, Any] | None = None


@dataclass
class StepRecord:
    step: int
    part: str
    mode: str  # "policy", "open-loop" or "placement" (the first part, pre-placed, ...)
    tries: list[TryRecord] = field(default_factory=list)
    intervention: bool = False
    intervention_reason: str | None = None
    #: the robot took the insertion for done but it was not (seen by ``inspect``)
    unnoticed_failure: bool = False
    #: the simulation's test at the step's end (None on a backend without ground truth)
    placed: bool | None = None
    position_error_mm: float | None = None
    angle_error_deg: float | None = None


class Executor:
    """Runs one plan on one backend (see the module docstring). ``truth`` (simulation
    only) gives, for a step's task and the believed TCP goal, the true misalignment (the
    oracle's input); ``expected_view`` renders what the robot's model expects its wrist
    camera to see (the image advisor's input); ``colours``: each part's colour in the
    camera's images; ``grip_force_n``: per arm the force it squeezes a part with;
    ``inspect`` (simulation: a person watching) says at the end of each step what is
    wrong with it, or None, and fixes it: a step the robot took for done that is not is
    an unnoticed failure, and it needed an intervention too."""

    def __init__(
        self,
        plan: dict[str, Any],
        backend: RobotBackend,
        config: ExecuteConfig,
        policy: Any = None,
        advisor: Advisor | None = None,
        truth: Callable[[InsertionTask, NDArray], NDArray] | None = None,
        expected_view: Callable[[InsertionTask, CameraImage], CameraImage] | None = None,
        colours: dict[str, tuple[float, float, float]] | None = None,
        log: Callable[[str], None] | None = None,
        grip_force_n: dict[str, float] | None = None,
        inspect: Callable[[StepRecord], str | None] | None = None,
        draws: np.random.Generator | None = None,
    ):
        self.plan = plan
        #: the policy's action draws (``policy_actions`` "sample"; None: a fixed seed)
        self.draws = draws if draws is not None else np.random.default_rng([config.seed, 0, 1])
        self.backend = backend
        self.config = config
        self.policy = policy
        self.advisor = advisor
        self.truth = truth
        self.expected_view = expected_view
        self.colours = colours or {}
        self.inspect = inspect
        self.log = log or (lambda s: None)
        self.ref: PlanReference = plan_reference(plan, 1.0 / backend.rate_hz, config.tail_s)
        self.tasks = {t.step: t for t in insertion_tasks(plan)}
        self.ticks_per_action = max(1, round(backend.rate_hz / config.policy_hz))
        self._offset: dict[str, NDArray | None] = dict.fromkeys(backend.roles)
        self._grip: dict[str, tuple[float, float] | None] = dict.fromkeys(backend.roles)
        self._payload: dict[str, float | None] = dict.fromkeys(backend.roles)
        #: the squeeze while gripping (N; the gripper's rated force)
        self._max_force = grip_force_n or dict.fromkeys(backend.roles, 70.0)

    @property
    def gains(self) -> ImpedanceGains:
        """The insertion's impedance: the configured one, else the policy's training hand
        (the same stiffness across and along the path)."""
        if self.config.gains is not None:
            return self.config.gains
        env = self.policy.env
        return ImpedanceGains(
            across_n_m=env.kp_translation,
            along_n_m=env.kp_translation,
            rotation_nm_rad=env.kp_rotation,
            force_limit_n=env.force_limit,
        )

    # -- streaming the plan -------------------------------------------------------------
    def _send_tick(self, k: int, ramp: dict[str, float] | None = None) -> None:
        ref, b = self.ref, self.backend
        for role in b.roles:
            r = ref.arms[role]
            q = r.q[k]
            off = self._offset[role]
            if off is not None:
                q = q + off * (ramp or {}).get(role, 1.0)
            b.command_joints(role, q, r.qd[k], r.qdd[k])
            grip = (float(r.aperture[k]), self._max_force[role] if r.squeeze[k] else 0.0)
            if grip != self._grip[role]:
                b.gripper(role, *grip)
                self._grip[role] = grip
            m = float(r.payload_kg[k])
            if m != self._payload[role]:
                b.set_payload(role, m, r.payload_com_tcp[k])
                self._payload[role] = m
        b.tick()

    def _stream(self, k0: int, k1: int, arm: str, kind: str) -> None:
        """Plan samples k0 … k1 − 1; an arm's motion sheds that arm's joint offset."""
        shed = kind != "gripper" and self._offset.get(arm) is not None
        n = max(k1 - k0, 1)
        for i, k in enumerate(range(k0, k1)):
            ramp = {arm: 1.0 - (i + 1) / n} if shed else None
            self._send_tick(k, ramp)
        if shed:
            self._offset[arm] = None

    def hold(self, seconds: float, k: int = 0) -> None:
        """Stand at plan sample ``k`` for ``seconds`` (settling before the plan)."""
        for _ in range(round(seconds * self.backend.rate_hz)):
            self._send_tick(k)

    # -- one insertion by the policy ----------------------------------------------------
    def _insert(self, task: InsertionTask, k0: int, k1: int, rec: StepRecord) -> None:
        cfg, b, role = self.config, self.backend, task.arm
        env = self.policy.env
        frame = task.frame(env.frame)  # the policy's frame
        pframe = task.frame("path")  # impedance, band and success: always along the path
        R_pf = pframe.R_frame_world
        gains = self.gains
        K, D = path_impedance(pframe, gains)
        obs_term = GoalObservation(frame)
        scale = env.action_step_m if cfg.action_scale_m is None else cfg.action_scale_m
        action = InsertionAction(frame, env.action, step_m=scale)
        integ = LeakyActionIntegrator(pframe, cfg.band_m)
        monitor = FailureMonitor(cfg.rules, cfg.policy_hz)
        R_goal = task.T_world_tcp_goal[:3, :3]
        goal = task.path_tcp_m[0].copy()  # the goal the robot believes in (m, world)
        back = task.path_tcp_m[-1] - task.path_tcp_m[0]
        length = float(np.linalg.norm(back))
        q_plan = self.ref.arms[role].q[k0 : k1 + 1]
        every = max(1, round(cfg.policy_hz / cfg.camera_hz))
        for n_try in range(cfg.tries):
            tcp = b.tcp_pose(role)[:3, 3]
            integ.reset(tcp)
            monitor.reset()
            left0 = -float((R_pf @ (goal - tcp))[2])
            frames: list[CameraImage] = []
            t0 = b.time_s()
            outcome = reason = None
            n = 0
            while outcome is None:
                state = InsertionState(tcp[None], goal[None], goal[None])
                obs = obs_term.values(state) * env.observation_scale
                sample = self.config.policy_actions == "sample"
                a = self.policy.act(obs, self.draws if sample else None)
                increment = action.target(state, a)[0] - tcp
                target = integ.update(tcp, increment)
                imp = ImpedanceTarget(
                    make_pose(R_goal, target), K, D, gains.force_limit_n, gains.torque_limit_nm
                )
                b.command_impedance(role, imp)
                for _ in range(self.ticks_per_action):
                    b.tick()
                n += 1
                tcp = b.tcp_pose(role)[:3, 3]
                left = -float((R_pf @ (goal - tcp))[2])
                s = float(np.clip((left0 - left) / max(length, 1e-9), 0.0, 1.0))
                q_exp = q_plan[min(round(s * (len(q_plan) - 1)), len(q_plan) - 1)]
                end = monitor.update(b.time_s(), left, b.joint_state(role).q, q_exp)
                if end is not None:
                    outcome, reason = end
                    break
                if self.advisor is not None and n % every == 0:
                    frames.append(b.camera_image(role))
            tr = TryRecord(outcome, reason, round(b.time_s() - t0, 3))
            rec.tries.append(tr)
            self.log(f"  step {task.step} ({task.part}) try {n_try + 1}: {outcome}, {reason}")
            if outcome == "success":
                self._offset[role] = b.joint_state(role).q - self.ref.arms[role].q[k1]
                return
            if n_try + 1 < cfg.tries:
                if self.advisor is not None and frames:
                    advice = self._advise(task, frames, goal)
                    tr.advice = asdict(advice)
                    goal = goal + self._advice_move(advice, frames[-1], back)
                self._back_off(role, goal, back, R_goal, K, D)
        self._intervene(task, rec, k1, f"{cfg.tries} failed tries; last: {rec.tries[-1].reason}")

    def _intervene(self, task: InsertionTask, rec: StepRecord, k1: int, reason: str) -> None:
        b = self.backend
        rec.intervention = True
        rec.intervention_reason = reason
        self.log(f"  step {task.step} ({task.part}): intervention ({reason})")
        b.request_intervention(reason, task.arm, task.step)
        self._offset[task.arm] = None
        # the person left the arm at the planned end of the insertion
        for r in b.roles:
            q = self.ref.arms[r].q[k1]
            b.command_joints(r, q, np.zeros_like(q))

    def _advise(self, task: InsertionTask, frames: list[CameraImage], goal: NDArray) -> Advice:
        assert self.advisor is not None
        direction = task.path_tcp_m[0] - task.path_tcp_m[-1]
        expected = []
        if self.expected_view is not None:
            expected = [self.expected_view(task, f) for f in frames]
        ctx = AdviceContext(
            frames=frames,
            path_direction=direction,
            expected=expected,
            held_colour=self.colours.get(task.part),
            mating_colours=[self.colours[p] for p in task.assembled if p in self.colours],
            true_offset_m=None if self.truth is None else self.truth(task, goal),
        )
        advice = self.advisor.advise(ctx)
        self.log(f"  advice ({advice.advisor}): {advice.action}, {advice.reason}")
        return advice

    def _advice_move(self, advice: Advice, frame: CameraImage, back: NDArray) -> NDArray:
        if advice.action == "hold":
            return np.zeros(3)
        moves = lateral_moves(frame.T_world_camera[:3, :3], -back)
        if advice.action not in moves:  # that image direction runs along the path
            return np.zeros(3)
        return self.config.advice_step_m * moves[advice.action]

    def _back_off(
        self, role: str, goal: NDArray, back: NDArray, R_goal: NDArray, K: NDArray, D: NDArray
    ) -> None:
        """Back along the path to its free end (of the believed goal), the target moved
        there over ``backoff_s``."""
        b, cfg = self.backend, self.config
        start = b.tcp_pose(role)[:3, 3]
        end = goal + back
        n = max(1, round(cfg.backoff_s * b.rate_hz))
        for i in range(n):
            s = min(1.0, 2.0 * (i + 1) / n)  # there in half the time, then settle
            p = start + s * (end - start)
            b.command_impedance(
                role,
                ImpedanceTarget(
                    make_pose(R_goal, p), K, D, self.gains.force_limit_n, self.gains.torque_limit_nm
                ),
            )
            b.tick()

    # -- the whole plan ----------------------------------------------------------------
    def run(self, step_done: Callable[[StepRecord], None] | None = None) -> list[StepRecord]:
        plan, ref = self.plan, self.ref
        seq = plan["sequence"]["steps"]
        records: dict[int, StepRecord] = {}
        trajs = plan["trajectories"]
        # a step's motions interleave with the next one's (the hold switch): it ends
        # with its last trajectory
        last = {int(tr["step"]): i for i, tr in enumerate(trajs)}
        done = 0  # plan samples streamed so far (the two arms' trajectories may overlap)
        for i, tr in enumerate(trajs):
            k0, k1 = ref.index(tr["t"][0]), ref.index(tr["t"][-1])
            k0, k1 = max(k0, done), max(k1, done)
            step = int(tr["step"])
            if 0 <= step < len(seq) and step not in records and not seq[step].get("pre_placed"):
                mode = "policy" if step in self.tasks and self.policy is not None else "open-loop"
                if step not in self.tasks and not (seq[step].get("screw") or seq[step].get("push")):
                    mode = "placement"  # (nothing to insert into; screwed and pushed steps are
                    # insertions the robot makes open loop, judged by the simulation's test)
                records[step] = StepRecord(step, seq[step]["part"], mode)
            rec = records.get(step)
            task = self.tasks.get(step)
            if (
                tr["kind"] == "insert"
                and rec is not None
                and task is not None
                and tr["part"] == task.part
                and rec.mode == "policy"
            ):
                self._insert(task, k0, k1, rec)
            else:
                self._stream(k0, k1, tr["arm"], tr["kind"])
                if tr["kind"] == "insert" and rec is not None and task is not None:
                    self._open_loop_test(task, rec, k1)
            done = k1
            if last[step] == i and rec is not None:
                self._inspect(rec)
                if step_done is not None:
                    step_done(rec)
        self._stream(done, ref.n_steps, "assemble", "gripper")
        return [records[k] for k in sorted(records)]

    def _inspect(self, rec: StepRecord) -> None:
        why = None if self.inspect is None else self.inspect(rec)
        if why is None:
            return
        if rec.mode == "placement":  # (not an insertion step: no try, but a person's help)
            rec.intervention = True
            rec.intervention_reason = why
            return
        if not rec.intervention:
            rec.unnoticed_failure = True
            rec.intervention = True
            rec.intervention_reason = f"the robot took it for done, but {why}"
        self.log(f"  step {rec.step} ({rec.part}): {why}; put right by a person")

    def _open_loop_test(self, task: InsertionTask, rec: StepRecord, k1: int) -> None:
        """The robot's test after an open-loop insertion; a failure asks for a person."""
        b = self.backend
        pframe = task.frame("path")
        tcp = b.tcp_pose(task.arm)[:3, 3]
        left = -float((pframe.R_frame_world @ (task.path_tcp_m[0] - tcp))[2])
        ok = left < self.config.rules.success_along_m
        why = f"{1000 * left:.1f} mm from the goal along the path"
        rec.tries.append(TryRecord("success" if ok else "failure", why, 0.0))
        if not ok:
            self._intervene(task, rec, k1, f"open-loop insertion ended {why}")


# -- simulation runs ----------------------------------------------------------------------


class SimWorld:
    """The simulation's side of a run: ground truth for the oracle and the step test,
    the intervention, and the expected camera view."""

    def __init__(self, folder: PlanFolder, trial: Trial, backend: MujocoBackend):
        self.folder, self.trial, self.backend = folder, trial, backend
        plan = folder.plan
        self.goal = {
            p: pose_from_json(v["T_world_goal"]) for p, v in plan["assembly"]["parts"].items()
        }
        contacts = folder.assembly.contacts
        self.neighbours = {p: contacts.neighbours(p) for p in folder.assembly.part_ids}
        self.tasks = {t.step: t for t in insertion_tasks(plan)}
        self.ref = plan_reference(plan, 1.0 / backend.rate_hz)
        self._twin = mujoco.MjData(backend.model)
        self._snapshots: dict[float, NDArray] = {}
        #: where a person's actions are written (a recorded run)
        self.recorder: RecordingBackend | None = None

    def _person_done(self) -> None:
        d = self.backend.data
        self.trial.scene.release_grips(d)  # the grips are judged again from now on
        mujoco.mj_forward(self.backend.model, d)
        if self.recorder is not None:
            self.recorder.note_state(d.qpos, d.qvel)

    def _poses(self) -> dict[str, Mat4]:
        sc, d = self.trial.scene, self.backend.data
        return {p: sc.part_pose(d, p) for p in sc.parts}

    def assembled_goal(self, part: str, assembled: list[str]) -> Mat4:
        """The part's goal where its assembled mates actually are."""
        mates = [p for p in self.neighbours.get(part, []) if p in assembled]
        return mates_displacement(self._poses(), self.goal, mates) @ self.goal[part]

    def true_offset(self, task: InsertionTask, believed_goal_m: NDArray) -> NDArray:
        sc, d = self.trial.scene, self.backend.data
        T_part = sc.part_pose(d, task.part)
        T_part_tcp = np.linalg.inv(T_part) @ sc.tcp_pose(d, task.arm)  # the actual grasp
        true_tcp_goal = self.assembled_goal(task.part, list(task.assembled)) @ T_part_tcp
        return true_tcp_goal[:3, 3] - np.asarray(believed_goal_m, float)

    def intervene(self, role: str, step: int) -> None:
        """A person puts the part at its goal, in the hand at the planned grasp, the arm
        at the planned end of the insertion."""
        task = self.tasks[step]
        sc, d = self.trial.scene, self.backend.data
        k1 = self.ref.index(self._insert_end(step))
        for r, arm in sc.arms.items():
            d.qpos[arm.qpos] = self.ref.arms[r].q[k1]
            d.qvel[arm.qvel] = 0.0
        sc.set_part_pose(d, task.part, self.assembled_goal(task.part, list(task.assembled)))
        self._person_done()

    def _insert_end(self, step: int) -> float:
        for tr in self.folder.plan["trajectories"]:
            if int(tr["step"]) == step and tr["kind"] == "insert":
                return float(tr["t"][-1])
        raise ValueError(f"step {step} has no insertion")

    def expected_view(self, task: InsertionTask, frame: CameraImage) -> CameraImage:
        """What the robot's model expects the wrist camera to see at ``frame``'s
        instant: the arm where it is, the held part at the planned grasp, the assembled
        parts at their planned poses (whatever goal the advice has moved it to)."""
        b, sc = self.backend, self.trial.scene
        snap = self._snapshots[frame.t_s]
        self._twin.qpos[:] = snap
        mujoco.mj_kinematics(b.model, self._twin)
        T_tcp = sc.tcp_pose(self._twin, task.arm)
        sc.set_part_pose(self._twin, task.part, T_tcp @ np.linalg.inv(task.T_part_tcp))
        for p in task.assembled:
            sc.set_part_pose(self._twin, p, self.goal[p])
        return render_wrist_camera(b, task.arm, self._twin, frame.t_s)

    def inspect(self, rec: StepRecord, config: ExecuteConfig, symmetry: dict) -> str | None:
        """A person looking at the step's end: is the part within the simulation's test
        of its goal (where its mates are)? If not, they put it there; the reason."""
        seq = self.folder.plan["sequence"]["steps"]
        pre = list(self.folder.plan["sequence"].get("pre_placed", []))
        before = pre + [s["part"] for s in seq[: rec.step] if not s.get("pre_placed")]
        sc, d = self.trial.scene, self.backend.data
        T = sc.part_pose(d, rec.part)
        G = self.assembled_goal(rec.part, before)
        com = self.folder.assembly.part(rec.part).mass.com_m
        e_p, _ = pose_error(T, G, com)
        e_a = float(np.rad2deg(angle_error(T, G, symmetry.get(rec.part))))
        rec.position_error_mm = round(e_p * 1e3, 3)
        rec.angle_error_deg = round(e_a, 3)
        rec.placed = bool(e_p <= config.success_position_m and e_a <= config.success_angle_deg)
        if rec.placed:
            return None
        sc.set_part_pose(d, rec.part, G)
        self._person_done()
        return f"{rec.part} is {1000 * e_p:.1f} mm and {e_a:.1f} deg off its goal"


class SimBackend(MujocoBackend):
    """The simulated backend keeping the state at each camera frame (for the expected
    view rendered after the try)."""

    world: SimWorld

    def camera_image(self, role: str) -> CameraImage:
        img = super().camera_image(role)
        self.world._snapshots[img.t_s] = self.data.qpos.copy()
        return img


def _policy_path(folder: Path, config: ExecuteConfig) -> Path:
    """The policy file of the ``policy`` controller (default OUT/policies/path_residual.pt)."""
    default = folder / "policies" / "path_residual.pt"
    return Path(config.policy_path) if config.policy_path else default


def _load_policy(folder: Path, config: ExecuteConfig) -> Any:
    if config.controller != "policy":
        return None
    try:
        from assemblyopt.sim.learn import InsertionPolicy
    except ImportError as err:
        raise ConfigError(
            f"the policy controller needs the learn extra ({err.name} is missing).",
            "pip install 'assemblyopt[learn]'.",
        ) from err
    import torch

    torch.set_num_threads(1)  # a small network, one action at a time: one thread
    return InsertionPolicy.load(_policy_path(folder, config))


def simulated_workcell(
    folder: PlanFolder, config: ExecuteConfig, run: int
) -> tuple[Trial, SimBackend, SimWorld, dict[str, NDArray | None]]:
    """The simulated workcell of run ``run``: its trial scene (placement, friction and
    masses drawn from the seed and the run), backend, world (ground truth, a person's
    interventions, the expected camera view) and each part's symmetry axis."""
    sim_cfg = SimConfig(randomisation=config.randomisation, seed=config.seed)
    pieces = decompose_parts(folder.assembly, folder.assembly.part_ids, sim_cfg.decomposition)
    rng = np.random.default_rng([config.seed, run])
    variation = TrialVariation.draw(folder.assembly.part_ids, config.randomisation, rng)
    # a wrist camera on each arm that inserts a part
    inserters = sorted({assembling_arm(s) for s in folder.plan["sequence"]["steps"]})
    cameras = {a: WristCameraMount() for a in inserters} if config.advisor != "none" else None
    symmetry = {}
    for p in folder.assembly.part_ids:
        part = folder.assembly.part(p)
        symmetry[p] = symmetry_axis(part.mesh, part.mass.com_m, part.mass.inertia_kg_m2)
    trial = Trial(folder, pieces, sim_cfg, variation, cameras)
    data = trial.scene.new_data()
    trial.initial_state(data)
    backend = SimBackend(trial.scene, data, cameras)
    world = SimWorld(folder, trial, backend)
    backend.world = world
    backend.on_intervention = world.intervene
    return trial, backend, world, symmetry


def replay_check(out: Path | str, recording: Path | str) -> dict[str, Any]:
    """Replay a run's recorded command stream (``--backend record:FILE``) in a fresh
    simulation of the same run; whether it ends as the recorded run did."""
    from assemblyopt.execute.backend import read_commands, replay

    out = Path(out)
    header, _ = read_commands(recording)
    meta = header.get("meta", {})
    try:
        cfg = dict(meta["config"])
        cfg["randomisation"] = Randomisation(**cfg["randomisation"])
        cfg["gains"] = None if cfg["gains"] is None else ImpedanceGains(**cfg["gains"])
        cfg["rules"] = FailureRules(**cfg["rules"])
        cfg["band_m"] = tuple(cfg["band_m"])
        config = ExecuteConfig(**cfg)
        run = int(meta["run"])
    except (KeyError, TypeError) as err:
        raise ConfigError(
            f"{recording} does not say which run it recorded ({err}).",
            "Record it with `assemblyopt execute OUT --backend record:FILE`.",
        ) from err
    folder = PlanFolder.load(out)
    trial, backend, _, _ = simulated_workcell(folder, config, run)
    ticks, final = replay(recording, backend)
    diff = 0.0
    for p, T in final.get("part_poses", {}).items():
        got = trial.scene.part_pose(backend.data, p)
        diff = max(diff, float(np.abs(got - np.asarray(T)).max()))
    return {"ticks": ticks, "same": diff <= 1e-9, "max_difference_m": diff}


def run_once(
    out: Path | str,
    config: ExecuteConfig,
    run: int,
    record_path: Path | str | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """One randomised run of the plan in folder ``out`` on the simulated backend."""
    out = Path(out)
    folder = PlanFolder.load(out)
    advisor = make_advisor(config.advisor)
    trial, backend, world, symmetry = simulated_workcell(folder, config, run)
    data = backend.data
    b: RobotBackend = backend
    if record_path is not None:
        meta = {"plan": str(out), "run": run, "config": _config_json(config)}
        b = world.recorder = RecordingBackend(backend, record_path, meta)
    policy = _load_policy(out, config)
    ex = Executor(
        folder.plan,
        b,
        config,
        policy,
        advisor,
        truth=world.true_offset,
        expected_view=world.expected_view,
        colours={p: h.rgb for p, h in trial.scene.parts.items()},
        log=log,
        grip_force_n={r: rb.spec.gripper.max_force_n for r, rb in folder.robots.items()},
        inspect=lambda rec: world.inspect(rec, config, symmetry),
        draws=np.random.default_rng([config.seed, run, 1]),
    )
    start = time.perf_counter()
    ex.hold(config.settle_s)
    steps = ex.run()
    wall = time.perf_counter() - start
    backend.close()
    final = {p: trial.scene.part_pose(data, p) for p in trial.scene.parts}
    if world.recorder is not None:
        world.recorder.close({"part_poses": {p: T.tolist() for p, T in final.items()}})
    return {
        "run": run,
        "steps": [_step_json(s) for s in steps],
        "simulated_s": round(backend.time_s(), 3),
        "wall_s": round(wall, 3),
        "final_poses": {p: np.round(T, 9).tolist() for p, T in final.items()},
    }


def _step_json(s: StepRecord) -> dict[str, Any]:
    d = asdict(s)
    d["without_intervention"] = not s.intervention
    return d


def _config_json(config: ExecuteConfig) -> dict[str, Any]:
    d = asdict(config)
    d.pop("jobs")
    return d


def _run_args(args: tuple[str, ExecuteConfig, int]) -> dict[str, Any]:
    return run_once(args[0], args[1], args[2])


def _done_within(s: dict[str, Any], k: int) -> bool:
    """A step done without a person within its first ``k`` tries: a try among them
    succeeded, and the step was right (no failure the robot missed); a step the robot
    has no test for (screwed or pushed in open loop: no tries), if it needed no person."""
    if not s["tries"]:
        return bool(s["without_intervention"])
    first = next((i for i, t in enumerate(s["tries"]) if t["outcome"] == "success"), None)
    return first is not None and first < k and not s["unnoticed_failure"]


def summarise_runs(runs: list[dict[str, Any]], max_tries: int = 3) -> dict[str, Any]:
    """Per step and over the insertion steps: the share without intervention (and within
    1 … ``max_tries`` tries, from the same runs: a step that needed its third try counts
    as needing a person with one or two), the share placed (the simulation's test), the
    mean number of tries."""
    per: dict[int, dict[str, Any]] = {}
    for r in runs:
        for s in r["steps"]:
            e = per.setdefault(
                s["step"],
                {
                    "step": s["step"],
                    "part": s["part"],
                    "mode": s["mode"],
                    "n": 0,
                    "free": 0,
                    "placed": 0,
                    "tries": 0,
                    "within": [0] * max_tries,
                },
            )
            e["n"] += 1
            e["free"] += int(s["without_intervention"])
            e["placed"] += int(bool(s["placed"]))
            e["tries"] += len(s["tries"])
            for k in range(max_tries):
                e["within"][k] += int(_done_within(s, k + 1))
    steps = []
    for e in sorted(per.values(), key=lambda e: e["step"]):
        steps.append(
            {
                "step": e["step"],
                "part": e["part"],
                "mode": e["mode"],
                "without_intervention": round(e["free"] / e["n"], 4),
                "placed": round(e["placed"] / e["n"], 4),
                "mean_tries": round(e["tries"] / e["n"], 3) if e["tries"] else 0.0,
            }
        )
    ins = [e for e in per.values() if e["mode"] != "placement"]
    n = max(sum(e["n"] for e in ins), 1)
    return {
        "runs": len(runs),
        "insertion_steps": len(ins),
        "steps_without_intervention": round(sum(e["free"] for e in ins) / n, 4),
        "steps_without_intervention_by_tries": [
            round(sum(e["within"][k] for e in ins) / n, 4) for k in range(max_tries)
        ],
        "steps_placed": round(sum(e["placed"] for e in ins) / n, 4),
        "steps": steps,
    }


def _runs_key(out: Path, config: ExecuteConfig) -> str:
    """What a run's outcome depends on: the settings (but the run count and the
    processes), the plan and the policy file."""
    settings = {k: v for k, v in _config_json(config).items() if k != "runs"}
    policy = file_digest(_policy_path(out, config)) if config.controller == "policy" else ""
    return inputs_key(
        {"settings": settings, "plan": file_digest(out / "plan.json"), "policy": policy}
    )


def execute_plan(
    out: Path | str,
    config: ExecuteConfig,
    record_path: Path | str | None = None,
    log: Callable[[str], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
    keep_runs: Path | str | None = None,
) -> dict[str, Any]:
    """``config.runs`` randomised runs of the plan in ``out`` in simulation (run 0 here,
    logged and recorded if asked; the others over ``config.jobs`` processes); the
    ``execution.json`` record (deterministic for a seed: wall times kept apart).

    ``keep_runs``: a folder where every finished run's record is kept, under a key of the
    settings, the plan and the policy file; a later call with the same ones takes the
    runs it finds there instead of running them again (a run is the same whatever else
    is asked for: runs 0 … 19 of 100 are those of 20), so many runs can be done a
    piece at a time. Run 0 is always run when it is recorded (``record_path``). The code
    is not part of the key: empty the folder after changing the simulation."""
    out = Path(out)
    _load_policy(out, config)  # a missing policy fails now, not in a worker
    kept = Path(keep_runs) if keep_runs is not None else None
    key = _runs_key(out, config) if kept is not None else ""
    by_run: dict[int, dict[str, Any]] = {}
    if kept is not None:
        for r in range(1 if record_path is not None else 0, config.runs):
            path = kept / f"{key}_{r}.json"
            if path.is_file():
                by_run[r] = json.loads(path.read_text())

    def done(r: int, record: dict[str, Any]) -> None:
        by_run[r] = record
        if kept is not None:
            write_json_atomic(kept / f"{key}_{r}.json", record)
        if progress is not None:
            progress(len(by_run), config.runs)

    if 0 not in by_run:
        done(0, run_once(out, config, 0, record_path, log))
    rest = [(str(out), config, r) for r in range(1, config.runs) if r not in by_run]
    if rest and config.jobs > 1:
        # spawned, not forked: a forked child of a process that has run torch hangs in
        # torch's thread pool
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=config.jobs, mp_context=ctx) as pool:
            for a, record in zip(rest, pool.map(_run_args, rest), strict=True):
                done(a[2], record)
    else:
        for a in rest:
            done(a[2], _run_args(a))
    runs = [dict(by_run[r]) for r in range(config.runs)]
    walls = [r.pop("wall_s") for r in runs]
    sim_s = [r["simulated_s"] for r in runs]
    return {
        "format": EXECUTION_FORMAT,
        "plan": json.loads((out / "plan.json").read_text())["assembly"]["name"],
        "config": _config_json(config),
        "summary": summarise_runs(runs),
        "runs": runs,
        "stats": {
            "wall_s": walls,
            "real_time_factor_median": float(np.median(np.array(sim_s) / np.maximum(walls, 1e-9))),
        },
    }


def summary_table(execution: dict[str, Any]) -> str:
    """The execution's summary as a Markdown table."""
    s = execution["summary"]
    c = execution["config"]
    lines = [
        f"# Execution of {execution['plan']}: {c['controller']}, {c['tries']} tries, "
        f"advisor {c['advisor']}, {s['runs']} runs",
        "",
        "| step | part | mode | without intervention | placed | mean tries |",
        "|---|---|---|---|---|---|",
    ]
    for e in s["steps"]:
        lines.append(
            f"| {e['step']} | {e['part']} | {e['mode']} | {100 * e['without_intervention']:.1f} % "
            f"| {100 * e['placed']:.1f} % | {e['mean_tries']} |"
        )
    lines += [
        "",
        f"Insertion steps without intervention: {100 * s['steps_without_intervention']:.1f} % "
        f"(placed within the simulation's test: {100 * s['steps_placed']:.1f} %).",
    ]
    return "\n".join(lines) + "\n"


def write_execution(out: Path | str, execution: dict[str, Any]) -> tuple[Path, Path]:
    """OUT/execution.json (without the wall-clock stats, so a seed gives the same bytes),
    OUT/execution_stats.json and OUT/execution.md."""
    out = Path(out)
    body = {k: v for k, v in execution.items() if k != "stats"}
    p = write_json_atomic(out / "execution.json", body)
    write_json_atomic(out / "execution_stats.json", execution["stats"])
    md = write_text_atomic(out / "execution.md", summary_table(execution))
    return p, md
