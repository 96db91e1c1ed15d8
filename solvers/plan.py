"""Motions of both arms for a planned sequence (Sec. 3.5), composed step by step.

For each step: the holding arm (re)grasps the part the sequence holds, the assembling arm
moves to the part on the fixture (transit: RRT-Connect, then a straight approach), closes,
lifts it out of its pocket, carries it to the free end of its disassembly path (transfer,
the part attached as a collision body), inserts it along the reversed path, releases and
retracts. When the hold changes between steps, the holding arm regrasps while the assembling
arm still grips the part it just inserted, so the assembly is never left unsupported by both.
Both arms return home at the end. The idle arm, assembled parts, parts still on the fixture,
the fixture and the table are obstacles.

The motion primitives (scenes, free and Cartesian motions, gripper actions) are in
:mod:`assemblyopt.solvers.arm_motions`.
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray

from assemblyopt.assembly import Assembly
from assemblyopt.geometry import Mat4, make_pose, pose_from_json
from assemblyopt.grasp import Push
from assemblyopt.plan import Trajectory, assembling_arm
from assemblyopt.solvers.arm_motions import (
    ArmMotions,
    MotionConfig,
    MotionError,
    MotionState,
    Progress,
    restore,
    snapshot,
)
from assemblyopt.workcell import Workcell, other_arm

#: how a culprit names a grasp of the exchanged roles: "<role>:swapped"
SWAPPED_SUFFIX = ":swapped"


def role_grasps(grasps: dict[str, Any], swapped: bool) -> dict[str, Any]:
    """The grasp stage's data of one role assignment: grasps.json itself, or its
    ``swapped`` part (the arms' roles exchanged)."""
    if not swapped:
        return grasps
    if "swapped" not in grasps:
        raise MotionError(
            "a step has the arms' roles exchanged, but grasps.json has no grasps for that.",
            "Plan the grasps again with the roles free (assemblyopt plan --swap-roles).",
        )
    return grasps["swapped"]


def culprit_name(role: str, swapped: bool) -> str:
    """A culprit's role name: ``role`` ("assemble", "hold", "pickup"), with
    :data:`SWAPPED_SUFFIX` for a grasp of the exchanged roles (:func:`culprit_role` reads
    it back)."""
    return role + SWAPPED_SUFFIX if swapped else role


def culprit_role(culprit: str) -> tuple[str, bool]:
    """(role, swapped) of a culprit's role name ("assemble", "hold", "pickup", each
    optionally with :data:`SWAPPED_SUFFIX`)."""
    if culprit.endswith(SWAPPED_SUFFIX):
        return culprit[: -len(SWAPPED_SUFFIX)], True
    return culprit, False


@dataclass
class StepInput:
    """What one sequence step asks of the arms (from sequence.json and grasps.json)."""

    index: int
    part: str
    grasp_id: int
    T_part_tcp: Mat4
    aperture_m: float
    release_m: float
    q_path: list[NDArray[np.float64]]  # goal first
    held: str | None
    hold_T_part_tcp: Mat4 | None
    hold_aperture_m: float | None
    hold_release_m: float | None
    hold_q: NDArray[np.float64] | None
    hold_grasp_id: int | None = None
    #: the joint vector the grasp stage backed off to from the goal, if any
    q_retract: NDArray[np.float64] | None = None
    #: screwing: indices of q_path after which the wrist regrasps (see FeasibleGrasp)
    regrasp_after: tuple[int, ...] = ()
    #: let go short of the goal (where q_path starts) and pushed home (see FeasibleGrasp)
    push: Push | None = None
    #: the workcell arm that inserts ("hold": the roles are exchanged at this step)
    arm: str = "assemble"

    @property
    def hold_arm(self) -> str:
        """The workcell arm that holds at this step."""
        return other_arm(self.arm)

    @property
    def swapped(self) -> bool:
        return self.arm == "hold"

    def _culprit(self, role: str) -> str:
        return culprit_name(role, self.swapped)

    @property
    def assembling_culprit(self) -> tuple[str, str, int]:
        return (self._culprit("assemble"), self.part, self.grasp_id)

    @property
    def hold_culprits(self) -> list[tuple[str, str, int]]:
        if self.held is None or self.hold_grasp_id is None:
            return []
        return [(self._culprit("hold"), self.held, self.hold_grasp_id)]


def _blames(role: str) -> Callable[[Callable[..., None]], Callable[..., None]]:
    """Name the grasp most likely at fault when a motion of step ``s`` fails."""

    def deco(fn: Callable[..., None]) -> Callable[..., None]:
        @functools.wraps(fn)
        def wrapper(self: MotionPlanner, state: MotionState, s: StepInput, *args: Any) -> None:
            try:
                fn(self, state, s, *args)
            except MotionError as exc:
                if not exc.culprits:
                    if role == "hold":
                        exc.culprits = s.hold_culprits
                    else:
                        exc.culprits = self._other_arm_culprits(state, str(exc)) or [
                            s.assembling_culprit
                        ]
                raise

        return wrapper

    return deco


def steps_from_stages(sequence: dict[str, Any], grasps: dict[str, Any]) -> list[StepInput]:
    """The per-step motion inputs from sequence.json and grasps.json."""
    out = []
    for i, s in enumerate(sequence["steps"]):
        if s.get("pre_placed"):  # in place before the robots start
            continue
        p = s["part"]
        ag = s["assembling_grasp"]
        arm = assembling_arm(s)
        role = role_grasps(grasps, arm == "hold")
        feas = {f["grasp"]: f for f in role["parts"][p]["assembling"]}
        if ag["id"] not in feas:
            raise MotionError(
                f"step {i}: grasp {ag['id']} of part {p!r} is not among the feasible "
                "assembling grasps of grasps.json.",
                "Re-run `assemblyopt sequence` on this output folder.",
            )
        hg = s.get("holding_grasp")
        hold_q = None
        if s["held"] is not None:
            hfeas = {f["grasp"]: f for f in role["parts"][s["held"]]["holding"]}
            hold_q = np.asarray(hfeas[hg["id"]]["q_goal"], float)
        out.append(
            StepInput(
                index=i,
                part=p,
                grasp_id=int(ag["id"]),
                T_part_tcp=pose_from_json(ag["T_part_tcp"]),
                aperture_m=float(ag["aperture_m"]),
                release_m=float(feas[ag["id"]]["release_m"]),
                q_path=[np.asarray(q, float) for q in feas[ag["id"]]["q_path"]],
                held=s["held"],
                hold_T_part_tcp=None if hg is None else pose_from_json(hg["T_part_tcp"]),
                hold_aperture_m=None if hg is None else float(hg["aperture_m"]),
                hold_release_m=None if hg is None else float(hfeas[hg["id"]]["release_m"]),
                hold_q=hold_q,
                hold_grasp_id=None if hg is None else int(hg["id"]),
                regrasp_after=tuple(feas[ag["id"]].get("regrasp_after", ())),
                q_retract=None
                if feas[ag["id"]].get("q_retract") is None
                else np.asarray(feas[ag["id"]]["q_retract"], float),
                push=Push.from_json(feas[ag["id"]]["push"]) if feas[ag["id"]].get("push") else None,
                arm=arm,
            )
        )
    return out


@dataclass(frozen=True)
class SwitchSupport:
    """What holds up the assembly after a step while the hold switches to the next one's."""

    #: its disturbance margin with no hold (a fraction of its weight; None: it does not
    #: stand, or nothing is free to move)
    unheld_margin: float | None
    #: it stands held by nothing (the switch may come after the assembling arm let go)
    stands_unheld: bool
    #: it stands held only by the part just inserted (the switch while the assembling arm
    #: still grips it)
    stands_gripped: bool


class MotionPlanner:
    """Plans every trajectory of a sequence; see the module docstring for the order."""

    def __init__(
        self,
        assembly: Assembly,
        workcell: Workcell,
        steps: Sequence[StepInput],
        pickup_poses: dict[str, Mat4],
        fixture_mesh: trimesh.Trimesh | None,
        config: MotionConfig | None = None,
        progress: Progress | None = None,
        pre_placed: Sequence[str] = (),
        switch_support: Mapping[int, SwitchSupport] | None = None,
    ) -> None:
        """``steps``: the robots' steps; ``pre_placed``: parts in place from the start;
        ``switch_support``: per step, what holds up its assembly during a hold switch
        (a step without an entry: anything, as if it stood unheld)."""
        self.workcell = workcell
        self.switch_support = dict(switch_support or {})
        #: per step (its index), the order of the hold switch before it, by name
        self.switch_orders: dict[int, str] = {}
        self.steps = list(steps)
        self.pre_placed = list(pre_placed)
        self.pickup = pickup_poses
        self.config = config or MotionConfig()
        self.progress = progress
        self.arms = ArmMotions(assembly, workcell, pickup_poses, fixture_mesh, self.config)
        self.stats = self.arms.stats
        #: per screwed step, the grasps its wrist regrasps take (T_part_tcp, in order)
        self.regrasps: dict[int, list[Mat4]] = {}

    def _release_hold(self, state: MotionState, step: int, go_home: bool) -> None:
        assert state.hold is not None
        part, _, release_m, _ = state.hold
        arm = state.holder
        self.arms.gripper(state, arm, release_m, part, step)
        state.hold = None
        robot = self.workcell.robot(arm)
        scene = self.arms.scene(state, arm, True)
        path, why = self.arms.backoff(scene, state.q[arm], self.config.retract_m)
        if path is None:
            raise MotionError(f"step {step}: holding arm cannot retract ({why}).", "")
        self.arms.emit(
            state, arm, "retract", None, path, self.config.cartesian_speed, True, step, scene
        )
        if go_home:
            path, stats, free = self.arms.free(state, arm, robot.rest_q, None, step)
            self.arms.emit(
                state,
                arm,
                "transit",
                None,
                path,
                self.config.free_speed,
                False,
                step,
                free,
                stats,
            )

    @_blames("hold")
    def _take_hold(self, state: MotionState, s: StepInput) -> None:
        c = self.config
        arm = s.hold_arm
        assert s.hold_q is not None and s.hold_release_m is not None and s.held is not None
        assert state.hold is None, "the old hold is released first"
        if abs(state.aperture[arm] - s.hold_release_m) > 1e-9:
            self.arms.gripper(state, arm, s.hold_release_m, None, s.index)
        # approach backwards from the holding configuration
        probe = copy.copy(state)
        probe.q = dict(state.q)
        probe.q[arm] = s.hold_q
        scene = self.arms.scene(probe, arm, exact=True)
        hits = scene.collisions(s.hold_q)
        if hits:
            raise MotionError(
                f"step {s.index}: the holding configuration for {s.held!r} collides ({hits[0]}).",
                "Re-plan grasps.",
            )
        back, why = self.arms.backoff(scene, s.hold_q, c.retract_m)
        if back is None:
            raise MotionError(f"step {s.index}: no approach to the hold of {s.held!r} ({why}).", "")
        path, stats, free = self.arms.free(state, arm, back[-1], None, s.index)
        self.arms.emit(state, arm, "regrasp", None, path, c.free_speed, False, s.index, free, stats)
        self.arms.emit(
            state, arm, "regrasp", None, back[::-1], c.cartesian_speed, True, s.index, scene
        )
        self.arms.gripper(state, arm, s.hold_aperture_m, s.held, s.index)  # type: ignore[arg-type]
        state.hold = (s.held, s.hold_T_part_tcp, s.hold_release_m, s.hold_grasp_id)  # type: ignore[assignment]
        state.holder = arm

    def _switch_hold(self, state: MotionState, s: StepInput | None, step: int) -> None:
        """Make the step's holding arm grip what step ``s`` needs (nothing at the end)."""
        want = None if s is None else s.held
        if s is not None and not self._needs_switch(state, s):
            return
        if state.hold is not None:
            self._release_hold(state, step, go_home=want is None)
        if want is not None and s is not None:
            self._take_hold(state, s)

    # --- assembling arm --------------------------------------------------------------

    @_blames("assemble")
    def _pick(self, state: MotionState, s: StepInput) -> None:
        """Transit to the part on the fixture, approach, close, lift it out of its pocket."""
        c = self.config
        arm = s.arm
        robot = self.workcell.robot(arm)
        assert state.hold is None or state.holder != arm, "the old hold is released first"
        p = s.part
        T_pick_part = self.pickup[p]
        T_pick = T_pick_part @ s.T_part_tcp
        T_tcp_part = np.linalg.inv(s.T_part_tcp)
        if abs(state.aperture[arm] - s.release_m) > 1e-9:
            self.arms.gripper(state, arm, s.release_m, None, s.index)
        # pick configurations (exact scene: the hand reaches into the fixture cavities)
        probe = copy.copy(state)
        probe.aperture = {**state.aperture, arm: s.release_m}
        pick_scene = self.arms.scene(probe, arm, exact=True)
        guesses = [s.q_path[-1], state.q[arm], robot.rest_q]
        picks, hits = self.arms.ik_free(pick_scene, T_pick, guesses, c.pick_ik_tries)
        T_pre = T_pick @ make_pose(translation=(0, 0, -c.approach_m))
        failure = "no collision-free IK at the pickup pose" + (
            f": {', '.join(sorted(set(hits)))}" if hits else ""
        )
        for q_pick in picks:
            up, why = self.arms.cartesian(pick_scene, q_pick, T_pre)
            if up is None:
                failure = f"approach: {why}"
                continue
            # lift with the part, exact scene, touching the fixture pocket allowed
            lift_state = copy.copy(state)
            lift_state.q = {**state.q, arm: q_pick}
            lift_state.aperture = {**state.aperture, arm: s.aperture_m}
            lift_state.on_fixture = [x for x in state.on_fixture if x != p]
            lift_scene = self.arms.scene(
                lift_state, arm, True, (p, T_tcp_part), frozenset({"fixture"})
            )
            T_lift = make_pose(translation=(0, 0, c.lift_m)) @ T_pick
            lift, why = self.arms.cartesian(lift_scene, q_pick, T_lift)
            if lift is None:
                failure = f"lift: {why}"
                continue
            break
        else:
            raise MotionError(
                f"step {s.index}: cannot pick {p!r} from the fixture ({failure}).",
                "",
                [(s._culprit("pickup"), p, s.grasp_id), *self._other_arm_culprits(state, failure)],
            )
        self.arms.come_down(state, arm, "transit", up, s.index, pick_scene)
        self.arms.gripper(state, arm, s.aperture_m, p, s.index)
        state.on_fixture = [x for x in state.on_fixture if x != p]
        self.arms.emit(
            state, arm, "transfer", p, lift, c.cartesian_speed, True, s.index, lift_scene
        )

    @staticmethod
    def _other_arm_culprits(state: MotionState, failure: str) -> list[tuple[str, str, int]]:
        """The hold, when the failure is a collision with the holding arm."""
        if "other arm" in failure and state.hold is not None:
            role = culprit_name("hold", state.holder != "hold")
            return [(role, state.hold[0], state.hold[3])]
        return []

    @_blames("assemble")
    def _transfer(self, state: MotionState, s: StepInput) -> None:
        """Carry the part to the free end of its disassembly path."""
        c = self.config
        p = s.part
        T_tcp_part = np.linalg.inv(s.T_part_tcp)
        path, stats, free = self.arms.free(state, s.arm, s.q_path[-1], (p, T_tcp_part), s.index)
        self.arms.emit(state, s.arm, "transfer", p, path, c.free_speed, False, s.index, free, stats)

    @_blames("assemble")
    def _insert(self, state: MotionState, s: StepInput) -> None:
        """Insert the part along the reversed disassembly path."""
        if s.regrasp_after:
            self._screw_in(state, s)
            return
        self._carry_in(state, s, s.T_part_tcp, s.q_path[::-1], self.config.insert_speed)
        if s.push is not None:
            self._push_home(state, s, s.push)
        state.assembled = [*state.assembled, s.part]

    def _push_home(self, state: MotionState, s: StepInput, push: Push) -> None:
        """The part is where its grasp lets go of it, short of its goal: let go (the
        parts around it keep it on its line), back off, close the jaw, come down onto its
        back face and push it along the straight stretch to its goal."""
        c = self.config
        p = s.part
        robot = self.workcell.robot(s.arm)
        state.placed[p] = robot.fk(state.q[s.arm]) @ np.linalg.inv(s.T_part_tcp)
        self._let_go(state, s, True)
        self.arms.gripper(state, s.arm, push.aperture_m, None, s.index)
        scene = self.arms.scene(state, s.arm, True)
        # (the push's joint vectors run from the goal: its start is the last)
        down, why = self.arms.backoff(scene, push.q_path[-1], c.retract_m)
        if down is None:
            raise MotionError(f"step {s.index}: cannot come down to push {p!r} ({why}).", "")
        self.arms.come_down(state, s.arm, "transit", down, s.index, scene)
        del state.placed[p]
        touch = frozenset(state.assembled) | {"table"}
        T_tcp_part = np.linalg.inv(push.T_part_tcp)
        scene = self.arms.scene(state, s.arm, True, (p, T_tcp_part), touch)
        path = list(push.q_path[::-1])
        hits = scene.path_collisions(path)
        if hits:
            raise MotionError(f"step {s.index}: pushing {p!r} home collides ({hits[0]}).", "")
        self.arms.emit(state, s.arm, "push", p, path, c.insert_speed, True, s.index, scene)

    def _carry_in(
        self,
        state: MotionState,
        s: StepInput,
        T_part_tcp: Mat4,
        path: Sequence[NDArray],
        speed: float,
    ) -> None:
        """One insert motion of the part held at ``T_part_tcp`` along ``path`` (touching
        the assembly is expected)."""
        touch = frozenset(state.assembled) | {"table"}
        scene = self.arms.scene(state, s.arm, True, (s.part, np.linalg.inv(T_part_tcp)), touch)
        hits = scene.path_collisions(path)
        if hits:
            raise MotionError(
                f"step {s.index}: inserting {s.part!r} collides ({hits[0]}).",
                "Re-plan grasps (the holding arm may block the insertion).",
            )
        self.arms.emit(state, s.arm, "insert", s.part, path, speed, True, s.index, scene)

    def _screw_in(self, state: MotionState, s: StepInput) -> None:
        """Screw the part in along the reversed screw, in the segments its wrist's range
        allows. Between two: let go (the part stays in the thread; the jaw opens 2 cm
        wider than at release), back off along the TCP axis, turn the wrist back, come
        down onto the same part at the turned grasp, close."""
        c = self.config
        p = s.part
        robot = self.workcell.robot(s.arm)
        inward = s.q_path[::-1]  # free end first
        cuts = sorted(len(s.q_path) - 2 - i for i in s.regrasp_after)
        bounds = [0, *[j + 1 for j in cuts], len(inward)]
        T_part_tcp = s.T_part_tcp
        taken: list[Mat4] = []
        for k in range(len(bounds) - 1):
            segment = inward[bounds[k] : bounds[k + 1]]
            if k > 0:
                T_world_part = robot.fk(state.q[s.arm]) @ np.linalg.inv(T_part_tcp)
                state.placed[p] = T_world_part
                # open wide: the fingers turn back about the TCP, not about the part
                wide = min(robot.spec.gripper.aperture_range_m[1], s.release_m + 0.02)
                self.arms.gripper(state, s.arm, wide, p, s.index)
                scene = self.arms.scene(state, s.arm, True)
                up, why = self.arms.backoff(scene, state.q[s.arm], c.retract_m)
                down, why_down = self.arms.backoff(scene, segment[0], c.retract_m)
                if up is None or down is None:
                    raise MotionError(
                        f"step {s.index}: no wrist regrasp while screwing {p!r} in "
                        f"({why or why_down}).",
                        "",
                    )
                self.arms.emit(
                    state, s.arm, "regrasp", None, up, c.cartesian_speed, True, s.index, scene
                )
                self.arms.come_down(state, s.arm, "regrasp", down, s.index, scene)
                self.arms.gripper(state, s.arm, s.aperture_m, p, s.index)
                T_part_tcp = np.linalg.inv(T_world_part) @ robot.fk(state.q[s.arm])
                del state.placed[p]
                taken.append(T_part_tcp)
            self._carry_in(state, s, T_part_tcp, segment, c.screw_speed)
        state.assembled = [*state.assembled, p]
        self.regrasps[s.index] = taken

    @_blames("assemble")
    def _leave(self, state: MotionState, s: StepInput) -> None:
        """Release the inserted part and retract."""
        self._let_go(state, s, s.push is None)  # (a part pushed home is not gripped)

    def _let_go(self, state: MotionState, s: StepInput, release: bool) -> None:
        """Open the jaw on the step's part (if ``release``) and retract."""
        c = self.config
        if release:
            self.arms.gripper(state, s.arm, s.release_m, s.part, s.index)
        scene = self.arms.scene(state, s.arm, True)
        back, why = self.arms.backoff(scene, state.q[s.arm], c.retract_m)
        if back is None:
            raise MotionError(f"step {s.index}: cannot retract from {s.part!r} ({why}).", "")
        self.arms.emit(state, s.arm, "retract", None, back, c.cartesian_speed, True, s.index, scene)

    def _between(self, state: MotionState, s: StepInput, nxt: StepInput) -> None:
        """Leave step ``s`` and pick the part of step ``nxt``, switching the hold on the way.

        The hold switches, in order of preference: while the assembling arm still grips the
        part it inserted (the assembly stays supported); after it retracted; after it went
        home; after it picked the next part; after it carried the next part to the start of
        its insertion; last, the holding arm lets go and goes home before the assembling
        arm leaves and picks, and takes the new hold after the pick (its old hold out of
        the way of the pick). Where the assembly stands unheld with a margin (and the arms
        may move at once), after the retract comes first. The first variant with which the
        next pick also succeeds is kept.
        """
        if not self._needs_switch(state, nxt):
            self._leave(state, s)
            self._pick(state, nxt)
            return
        variants = {
            "while gripping": lambda: (
                self._switch_hold(state, nxt, s.index),
                self._leave(state, s),
                self._pick(state, nxt),
            ),
            "after retract": lambda: (
                self._leave(state, s),
                self._switch_hold(state, nxt, s.index),
                self._pick(state, nxt),
            ),
            "after home": lambda: (
                self._leave(state, s),
                self.arms.home(state, s.arm, s.index),
                self._switch_hold(state, nxt, s.index),
                self._pick(state, nxt),
            ),
            "after next pick": lambda: (
                self._leave(state, s),
                self._pick(state, nxt),
                self._switch_hold(state, nxt, nxt.index),
            ),
            "after next transfer": lambda: (
                self._leave(state, s),
                self._pick(state, nxt),
                self._transfer(state, nxt),
                self._switch_hold(state, nxt, nxt.index),
            ),
        }
        if nxt.arm != s.arm:
            # the roles swap: the arm that inserted holds next, the one that held inserts.
            # It cannot take the new hold while it grips the part it inserted, nor can the
            # other pick while it still holds the old one
            if nxt.held is not None:
                del variants["while gripping"]
            if state.hold is not None:
                del variants["after next pick"], variants["after next transfer"]
        if state.hold is not None:  # the old hold out of the way of the next pick
            variants["holding arm home first"] = lambda: (
                self._release_hold(state, s.index, go_home=True),
                self._leave(state, s),
                self._pick(state, nxt),
                self._switch_hold(state, nxt, nxt.index),
            )
        support = self.switch_support.get(s.index)
        if support is not None and not support.stands_unheld:
            # a switch lets the assembly go unheld (the old hold let go before the new one
            # is taken, or the part just inserted let go before the first): only the
            # assembling arm's grip on the part it inserted can keep it up meanwhile
            keep = ("while gripping",) if support.stands_gripped else ()
            variants = {name: run for name, run in variants.items() if name in keep}
            if not variants:
                why = (
                    "nor held by the part just inserted"
                    if not support.stands_gripped
                    else "and the switch while gripping is ruled out by the arms' roles"
                )
                raise MotionError(
                    f"step {nxt.index}: the assembly after step {s.index} does not stand while "
                    f"the hold switches (not unheld, {why}).",
                    "Re-plan the sequence with other holding grasps.",
                    nxt.hold_culprits or [nxt.assembling_culprit],
                )
        margin = None if support is None else support.unheld_margin
        if (
            self.config.concurrent
            and margin is not None
            and margin >= self.config.unheld_switch_margin
        ):
            # the assembly stands unheld: let go first, and fetch the next part while the
            # holding arm switches (the two arms' motions then overlap)
            variants = {"after retract": variants.pop("after retract"), **variants}
        saved = snapshot(state)
        errors = []
        named: list[tuple[str, str, int]] = []  # what the variants' failures name
        for name, run in variants.items():
            try:
                run()
                state.transferred = name == "after next transfer"
                self.switch_orders[nxt.index] = name
                self.stats.setdefault("hold_switches", {}).setdefault(name, 0)
                self.stats["hold_switches"][name] += 1
                return
            except MotionError as exc:
                errors.append(f"{name}: {exc.args[0] if exc.args else exc}")
                named += [c for c in exc.culprits if c not in named]
                restore(state, saved)
                saved = snapshot(state)
        # another place on the fixture is the cheapest change, then the new hold
        pickups = [c for c in named if culprit_role(c[0])[0] == "pickup"]
        rest = [c for c in named if c not in pickups and c not in nxt.hold_culprits]
        raise MotionError(
            f"step {nxt.index}: no order of the hold switch works ({'; '.join(errors)}).",
            "Try another --seed, or re-plan the sequence with other holding grasps.",
            pickups + nxt.hold_culprits + rest or [nxt.assembling_culprit],
        )

    def _needs_switch(self, state: MotionState, s: StepInput) -> bool:
        if state.hold is None:
            return s.held is not None
        return not (
            s.held == state.hold[0]
            and state.holder == s.hold_arm
            and s.hold_T_part_tcp is not None
            and np.allclose(state.hold[1], s.hold_T_part_tcp)
        )

    # --- the whole plan --------------------------------------------------------------

    def plan(self) -> list[Trajectory]:
        """Every trajectory, in execution order; raises :class:`MotionError` on failure."""
        wc = self.workcell
        a, h = wc.robot("assemble"), wc.robot("hold")
        first = self.steps[0] if self.steps else None
        state = MotionState(
            q={"assemble": a.rest_q.copy(), "hold": h.rest_q.copy()},
            aperture={
                first.arm if first else "assemble": first.release_m if first else 0.04,
                first.hold_arm if first else "hold": (first.hold_release_m or 0.04)
                if first
                else 0.04,
            },
            assembled=list(self.pre_placed),
            on_fixture=[s.part for s in self.steps],
        )
        if first is not None:
            if self._needs_switch(state, first):
                self._switch_hold(state, first, 0)
            self._pick(state, first)
        for k, s in enumerate(self.steps):
            if self.progress:
                self.progress(f"motion: step {k + 1}/{len(self.steps)} ({s.part})")
            if not state.transferred:
                self._transfer(state, s)
            self._insert(state, s)
            state.transferred = False
            if k + 1 < len(self.steps):
                self._between(state, s, self.steps[k + 1])
            else:
                self._leave(state, s)
        end = self.steps[-1].index + 1 if self.steps else len(self.pre_placed)
        if state.hold is not None:
            self._release_hold(state, end, go_home=True)
        self.arms.home(state, "assemble", -1)
        self.arms.home(state, "hold", -1)
        self.stats["trajectories"] = len(state.trajectories)
        self.stats["duration_s"] = state.t
        return state.trajectories
