"""Motion primitives of the arms (Sec. 3.5): the scene an arm moves in, free motions
(RRT-Connect, shortcutting, CasADi path optimisation), straight Cartesian motions and
back-offs, gripper actions, IK at a pose, and their time parametrisation into trajectories.

Free motions are planned with the per-class collision buffers of the workcell; motions near
contact (approach, lift, insertion, retract) with exact geometry (no buffer), the carried
part being allowed to touch what the caller names (the fixture pocket while lifting, the
assembly while inserting; the validator bounds the penetration).
:mod:`assemblyopt.solvers.plan` composes them into the motions of a whole sequence.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray

from assemblyopt.assembly import Assembly
from assemblyopt.coal_utils import bvh_from_mesh
from assemblyopt.collision import BodyGroup, CollisionChecker
from assemblyopt.errors import AssemblyOptError
from assemblyopt.geometry import Mat4, make_pose
from assemblyopt.grasp import GRIPPER_STEP_M, gripper_rows
from assemblyopt.plan import Trajectory
from assemblyopt.robots import Robot
from assemblyopt.solvers.ik import PinocchioIK, solve_along
from assemblyopt.solvers.motion import (
    ArmScene,
    Attached,
    path_length,
    rrt_connect,
    shortcut,
    time_parametrize,
    time_parametrize_through,
)
from assemblyopt.solvers.trajopt import (
    LinkSpheres,
    TrajOptConfig,
    geometry_points,
    optimize_path,
    voxel_spheres,
)
from assemblyopt.workcell import Workcell, other_arm

Progress = Callable[[str], None]


class MotionError(AssemblyOptError):
    """No collision-free motion was found for a step of the plan.

    ``culprits`` names what most likely caused the failure, as (role, part, grasp id):
    role "assemble" or "hold" for a grasp the sequence search should leave out, "pickup"
    for where the part sits on the fixture with that assembling grasp (the pipeline tries
    other pickup poses first, then leaves the grasp out); each with the suffix ":swapped"
    for a grasp of the exchanged roles.
    """

    def __init__(
        self, problem: str, fix: str = "", culprits: Sequence[tuple[str, str, int]] = ()
    ) -> None:
        super().__init__(problem, fix)
        self.culprits = list(culprits)


@dataclass(frozen=True)
class MotionConfig:
    """Motion planning settings (metres, radians, seconds)."""

    #: the plan's seed: RRT and shortcutting draw from it, the sphere models of parts and
    #: fixture from seed + 3
    seed: int = 0
    #: pre-grasp distance along the approach above the pickup pose
    approach_m: float = 0.08
    #: straight lift out of the fixture pocket, world +z
    lift_m: float = 0.08
    #: straight retract along the approach after release (and before a regrasp)
    retract_m: float = 0.05
    #: spacing of Cartesian IK targets
    cartesian_step_m: float = 0.005
    #: largest joint step between consecutive Cartesian IK solutions
    cartesian_max_joint_step_rad: float = 0.15
    #: a step out of that reach is taken in 2, 4, … 2^this sub-steps (see solve_along)
    cartesian_refine: int = 3
    #: checking resolution (the validator's)
    max_joint_step_rad: float = 0.02
    max_tcp_step_m: float = 0.005
    #: a through-timed motion on which the carried part may touch (a lift out of its
    #: pocket, an insertion) keeps its TCP this close to the checked path, or it stops at
    #: its waypoints instead (a spline through the waypoints bows off a straight line):
    #: half the contact depth the validator allows (plan.json validation, 0.5 mm)
    through_tcp_deviation_m: float = 2.5e-4
    rrt_iterations: int = 3000
    rrt_step_rad: float = 0.3
    rrt_attempts: int = 3
    shortcut_iterations: int = 200
    #: fractions of each joint's velocity limit
    free_speed: float = 0.5
    cartesian_speed: float = 0.15
    insert_speed: float = 0.05
    #: screwing a part in: the wrist turns at this fraction of its velocity limit
    screw_speed: float = 0.3
    #: acceleration limit per unit of velocity limit (1/s): a_max = this × v_max
    accel_per_velocity: float = 2.0
    #: motions are planned within this fraction of the robot's joint acceleration limits
    #: (the validator measures the stored rows against the limits themselves)
    acceleration_margin: float = 0.995
    gripper_s: float = 0.5
    #: aperture step between gripper-action rows (the grasp stage checks releases at them)
    gripper_step_m: float = GRIPPER_STEP_M
    dt_s: float = 0.02
    #: IK solutions tried at the pickup pose
    pick_ik_tries: int = 4
    #: CasADi path optimisation after shortcutting (None: off, the default: on the four
    #: shared assemblies it shortened no plan's robot time, by 0 to -0.5 s, and cost 3-14 s
    #: of planning each; ``TrajOptConfig()`` turns it on)
    trajopt: TrajOptConfig | None = None
    #: let the two arms' independent motions overlap in time
    #: (:func:`assemblyopt.solvers.schedule.concurrent_schedule`); False: one at a time
    concurrent: bool = True
    #: with ``concurrent``, a hold switch after a step whose assembly stands unheld with at
    #: least this disturbance margin (a fraction of its weight, in the worst direction) is
    #: first tried after the assembling arm let go and retracted (it then fetches the next
    #: part while the holding arm switches) instead of while it still grips
    unheld_switch_margin: float = 0.25


@dataclass
class MotionState:
    q: dict[str, NDArray[np.float64]]
    aperture: dict[str, float]
    assembled: list[str]
    on_fixture: list[str]
    #: what the holding arm grips: (part, T_part_tcp, release aperture, grasp id)
    hold: tuple[str, Mat4, float, int] | None = None
    #: the workcell arm that grips ``hold`` (the roles may be exchanged at a step)
    holder: str = "hold"
    t: float = 0.0
    trajectories: list[Trajectory] = field(default_factory=list)
    #: the next part is already at the start of its insertion
    transferred: bool = False
    #: parts let go of on their way in (a screw between wrist turns), with their poses
    placed: dict[str, Mat4] = field(default_factory=dict)


def snapshot(state: MotionState) -> MotionState:
    return MotionState(
        dict(state.q),
        dict(state.aperture),
        list(state.assembled),
        list(state.on_fixture),
        state.hold,
        state.holder,
        state.t,
        list(state.trajectories),
        state.transferred,
        dict(state.placed),
    )


def restore(state: MotionState, saved: MotionState) -> None:
    state.__dict__.update(saved.__dict__)


class ArmMotions:
    """The motions one arm makes at a time, in a scene of everything else (see the module
    docstring); each appends its trajectory to the state and moves the state on."""

    def __init__(
        self,
        assembly: Assembly,
        workcell: Workcell,
        pickup_poses: dict[str, Mat4],
        fixture_mesh: trimesh.Trimesh | None,
        config: MotionConfig | None = None,
    ) -> None:
        self.assembly = assembly
        self.workcell = workcell
        self.pickup = pickup_poses
        self.config = c = config or MotionConfig()
        self.buffered = CollisionChecker(workcell.buffers_m)
        self.exact = CollisionChecker({})
        self.ik = PinocchioIK(random_starts=6, seed=c.seed)
        self.T_world_asm = workcell.T_world_assembly
        self.table = BodyGroup.boxes({"table": ("table", workcell.table.size_m)})
        self.T_world_table = workcell.table.T_world_table[None]
        self.fixture = (
            None
            if fixture_mesh is None
            else BodyGroup(
                ["fixture"], ["fixture"], [bvh_from_mesh(fixture_mesh.vertices, fixture_mesh.faces)]
            )
        )
        self._part_geoms = {p: assembly.part(p).collision_geometry for p in assembly.part_ids}
        self._groups: dict[tuple[str, ...], BodyGroup] = {}
        self._spheres: dict[Any, tuple[LinkSpheres, Any]] = {}
        from assemblyopt.contacts import surface_samples

        self._part_points = {
            p: surface_samples(assembly.part(p).mesh, 2000, seed=c.seed + 3)
            for p in assembly.part_ids
        }
        self._fixture_points = (
            None
            if fixture_mesh is None
            else np.asarray(trimesh.sample.sample_surface(fixture_mesh, 30000, seed=c.seed + 3)[0])
        )
        self.stats: dict[str, Any] = {
            "rrt_calls": 0,
            "rrt_seconds": 0.0,
            "path_length_rrt_rad": 0.0,
            "path_length_shortcut_rad": 0.0,
            "path_length_smoothed_rad": 0.0,
            "trajopt_calls": 0,
            "trajopt_kept": 0,
            "trajopt_seconds": 0.0,
            "collision_checks": 0,
            #: through motions whose toppra rows collided (or failed): stopped at waypoints
            "timing_fallbacks": 0,
        }

    # --- scenes ----------------------------------------------------------------------

    def _parts(self, names: Sequence[str]) -> BodyGroup:
        key = tuple(names)
        if key not in self._groups:
            self._groups[key] = BodyGroup.of_class("part", {p: self._part_geoms[p] for p in key})
        return self._groups[key]

    def scene(
        self,
        state: MotionState,
        role: str,
        exact: bool,
        carried: tuple[str, Mat4] | None = None,
        may_touch: frozenset[str] = frozenset(),
    ) -> ArmScene:
        """The arm ``role`` against everything else at the state's configuration."""
        c = self.config
        other = other_arm(role)
        obstacles: list[tuple[BodyGroup, NDArray]] = [(self.table, self.T_world_table)]
        if self.fixture is not None:
            obstacles.append((self.fixture, np.eye(4)[None]))
        if state.assembled:
            group = self._parts(sorted(state.assembled))
            obstacles.append((group, np.repeat(self.T_world_asm[None], len(group), axis=0)))
        waiting = sorted(p for p in state.on_fixture if carried is None or p != carried[0])
        if waiting:
            obstacles.append((self._parts(waiting), np.stack([self.pickup[p] for p in waiting])))
        placed = sorted(p for p in state.placed if carried is None or p != carried[0])
        if placed:
            obstacles.append((self._parts(placed), np.stack([state.placed[p] for p in placed])))
        attached = None
        if carried is not None:
            attached = Attached(self._parts([carried[0]]), carried[1], may_touch)
        robot_other = self.workcell.robot(other)
        return ArmScene(
            robot=self.workcell.robot(role),
            checker=self.exact if exact else self.buffered,
            obstacles=obstacles,
            other=(robot_other, state.q[other], state.aperture[other]),
            aperture_m=state.aperture[role],
            attached=attached,
            max_joint_step_rad=c.max_joint_step_rad,
            max_tcp_step_m=c.max_tcp_step_m,
        )

    # --- motion primitives -----------------------------------------------------------

    def emit(
        self,
        state: MotionState,
        role: str,
        kind: str,
        part: str | None,
        path: Sequence[NDArray],
        speed: float,
        through: bool,
        step: int,
        scene: ArmScene,
        stats: dict[str, Any] | None = None,
    ) -> None:
        """Time-parametrise ``path`` (checked in ``scene``) and append it to the state.

        Through motions (Cartesian legs, optimised paths) pass their waypoints without
        stopping (toppra, within the velocity and acceleration limits); their rows are
        checked in ``scene`` again, and if they collide (the spline leaves the checked
        polyline a little) or toppra fails, the motion stops at every waypoint instead.
        """
        robot = self.workcell.robot(role)
        v = robot.velocity_limits * speed
        # where the robot's own limit binds, a margin below it: rows stored with times to
        # 1 µs read up to 0.06 % over a profile planned at the limit
        a = np.minimum(
            robot.velocity_limits * self.config.accel_per_velocity,
            robot.acceleration_limits * self.config.acceleration_margin,
        )
        # an optimised path is smooth: pass its waypoints without stopping
        through = through or bool(stats and stats.get("trajopt", {}).get("kept"))
        timing = "stop at waypoints"
        if through:
            dense = [path[0]]
            for k in range(len(path) - 1):
                dense += scene.interpolate(path[k], path[k + 1])[1:]
            rows = time_parametrize_through(dense, v, a, self.config.dt_s)
            if (
                rows is not None
                and not scene.path_collisions(list(rows[1]))
                and self._on_the_line(scene, dense, rows[1])
            ):
                t, q = rows
                timing = "through (toppra)"
            else:
                self.stats["timing_fallbacks"] += 1
        if timing == "stop at waypoints":
            t, q = time_parametrize(path, v, a, self.config.dt_s)
            # the fallback's rows, as the validator will check them. They lie on the checked
            # polyline, but sampled elsewhere along it, a thin contact between the planner's
            # samples shows (dual_ur5 car). Motions planned to stop at their waypoints have
            # the same exposure and are not re-checked here (the validator catches them).
            if through:
                hits = scene.path_collisions(list(q))
                if hits:
                    raise MotionError(
                        f"step {step}: the {kind} motion of the {role} arm collides between "
                        f"its checked configurations ({hits[0]}).",
                        "",
                    )
        traj = Trajectory(
            role,
            kind,  # type: ignore[arg-type]
            part,
            tuple(sorted(state.assembled)),
            t + state.t,
            q,
            np.full(len(t), state.aperture[role]),
            step,
            {**(stats or {}), "timing": timing},
            scene.attached.T_tcp_body if scene.attached is not None and part is not None else None,
        )
        state.trajectories.append(traj)
        state.t = float(traj.t[-1])
        state.q[role] = np.asarray(path[-1], float).copy()

    def come_down(
        self,
        state: MotionState,
        role: str,
        kind: str,
        approach: Sequence[NDArray],
        step: int,
        scene: ArmScene,
    ) -> None:
        """Free motion to the top of ``approach`` (a Cartesian path up from the target,
        checked in ``scene``), then down it to the target."""
        c = self.config
        path, stats, free = self.free(state, role, approach[-1], None, step)
        self.emit(state, role, kind, None, path, c.free_speed, False, step, free, stats)
        self.emit(state, role, kind, None, approach[::-1], c.cartesian_speed, True, step, scene)

    def gripper(
        self, state: MotionState, role: str, aperture: float, part: str | None, step: int
    ) -> None:
        a0 = state.aperture[role]
        if abs(aperture - a0) < 1e-9:
            return
        aps = gripper_rows(a0, aperture, self.config.gripper_step_m)
        n = len(aps)
        if aperture > a0:  # opening: the fingers must not hit anything on the way
            scene = self.scene(state, role, exact=True)
            for ap in aps[1:]:
                scene.aperture_m = float(ap)
                hits = scene.collisions(state.q[role])
                if hits:
                    raise MotionError(
                        f"step {step}: opening the {role} gripper hits {hits[0]}.",
                        "Increase release_margin of the grasps or choose another grasp.",
                    )
        t = state.t + np.linspace(0.0, self.config.gripper_s, n)
        state.trajectories.append(
            Trajectory(
                role,
                "gripper",
                part,
                tuple(sorted(state.assembled)),
                t,
                np.repeat(state.q[role][None], n, axis=0),
                aps,
                step,
            )
        )
        state.t = float(t[-1])
        state.aperture[role] = float(aperture)

    def cartesian(
        self,
        scene: ArmScene,
        q_start: NDArray,
        T_end: Mat4,
        world_frame: bool = False,
    ) -> tuple[list[NDArray] | None, str]:
        """A straight TCP motion from FK(q_start) to ``T_end`` (rotation held), IK with
        continuity at ``cartesian_step_m`` spacing, then checked at the scene's resolution."""
        c = self.config
        robot = scene.robot
        T0 = robot.fk(q_start)
        d = T_end[:3, 3] - T0[:3, 3]
        n = max(1, int(np.ceil(np.linalg.norm(d) / c.cartesian_step_m)))
        targets = []
        for s in np.linspace(0.0, 1.0, n + 1)[1:]:
            T = T0.copy()
            T[:3, 3] = T0[:3, 3] + s * d
            targets.append(T)
        qs, bad = solve_along(
            self.ik, robot, targets, q_start, c.cartesian_max_joint_step_rad, c.cartesian_refine
        )
        if qs is None:
            return None, f"ik fails {bad + 1} of {n} steps along the straight motion"
        path = self._straighten(robot, [q_start, *qs], T0[:3, 3], T_end[:3, 3])
        hits = scene.path_collisions(path)
        if hits:
            return None, f"collision {hits[0]}"
        return path, ""

    def _straighten(
        self, robot: Robot, path: list[NDArray], p0: NDArray, p1: NDArray, depth: int = 4
    ) -> list[NDArray]:
        """``path`` (IK solutions along the line p0 → p1, rotation held) with IK solutions
        added between two whose joint-linear motion takes the TCP more than
        ``through_tcp_deviation_m`` off the line (a wrist turning fast near a singularity
        bows it), halving such a stretch up to ``depth`` times."""
        tol = self.config.through_tcp_deviation_m
        d = p1 - p0
        L2 = max(float(d @ d), 1e-18)
        R = robot.fk(path[0])[:3, :3]

        def off(qa: NDArray, qb: NDArray) -> bool:
            mids = qa + np.linspace(0.0, 1.0, 6)[1:-1, None] * (qb - qa)
            P = robot.fk_many(mids)[:, :3, 3]
            s = np.clip((P - p0) @ d / L2, 0.0, 1.0)
            return bool(np.linalg.norm(P - (p0 + s[:, None] * d), axis=1).max() > tol)

        def split(qa: NDArray, qb: NDArray, k: int) -> list[NDArray]:
            if k == 0 or not off(qa, qb):
                return [qb]
            Pa, Pb = robot.fk(qa)[:3, 3], robot.fk(qb)[:3, 3]
            T = make_pose(R, 0.5 * (Pa + Pb))
            res = self.ik.solve_pose(
                robot, T, initial_guesses=[qa], q_prev=qa, max_step=float(np.abs(qb - qa).max())
            )
            if not res.success:
                return [qb]
            q = res.solution
            return [*split(qa, q, k - 1), *split(q, qb, k - 1)]

        out = [path[0]]
        for qa, qb in itertools.pairwise(path):
            out += split(qa, qb, depth)
        return out

    def backoff(
        self, scene: ArmScene, q: NDArray, distance_m: float
    ) -> tuple[list[NDArray] | None, str]:
        """A straight move of the TCP away from a grasp: back along the approach first,
        then straight up, then towards the robot's base, then sideways along the jaw."""
        robot = scene.robot
        T = robot.fk(q)
        base = robot.T_world_base[:3, 3] - T[:3, 3]
        base[2] = 0.0
        directions = [
            -T[:3, 2],
            np.array([0.0, 0.0, 1.0]),
            base / max(np.linalg.norm(base), 1e-9),
            T[:3, 0],
            -T[:3, 0],
        ]
        why = ""
        for d in directions:
            for dist in (distance_m, 0.6 * distance_m):
                T_end = T.copy()
                T_end[:3, 3] += dist * d
                path, why = self.cartesian(scene, q, T_end)
                if path is not None:
                    return path, ""
        return None, why

    def free(
        self,
        state: MotionState,
        role: str,
        q_goal: NDArray,
        carried: tuple[str, Mat4] | None,
        step: int,
    ) -> tuple[list[NDArray], dict[str, Any], ArmScene]:
        """RRT-Connect + shortcut between two configurations (buffered, else exact):
        (waypoints, figures, the scene they were checked in)."""
        c = self.config
        q_start = state.q[role]
        last = ""
        for exact in (False, True):
            scene = self.scene(state, role, exact=exact, carried=carried)
            if not scene.is_free(q_start) or not scene.is_free(q_goal):
                last = (
                    f"start {scene.collisions(q_start, False)[:2]} "
                    f"goal {scene.collisions(q_goal, False)[:2]}"
                )
                continue
            t0 = time.perf_counter()
            for attempt in range(c.rrt_attempts):
                seed = c.seed * 1000 + (step + 1) * 10 + attempt
                raw = rrt_connect(scene, q_start, q_goal, seed, c.rrt_iterations, c.rrt_step_rad)
                if raw is None:
                    last = f"no path after {c.rrt_iterations} iterations"
                    continue
                smooth = shortcut(scene, raw, c.shortcut_iterations, seed)
                secs = time.perf_counter() - t0
                stats = {
                    "planner": "rrt_connect+shortcut",
                    "buffered": not exact,
                    "seconds": round(secs, 4),
                    "waypoints_rrt": len(raw),
                    "waypoints": len(smooth),
                    "length_rrt_rad": round(path_length(raw), 6),
                    "length_shortcut_rad": round(path_length(smooth), 6),
                    "checks": scene.checks,
                }
                smooth = self._optimize(state, role, scene, smooth, carried, stats)
                stats["length_rad"] = round(path_length(smooth), 6)
                self.stats["rrt_calls"] += 1
                self.stats["rrt_seconds"] += secs
                self.stats["path_length_rrt_rad"] += path_length(raw)
                self.stats["path_length_shortcut_rad"] += stats["length_shortcut_rad"]
                self.stats["path_length_smoothed_rad"] += path_length(smooth)
                self.stats["collision_checks"] += scene.checks
                return smooth, stats, scene
        raise MotionError(
            f"step {step}: no collision-free {role} motion ({last}).",
            "Try another --seed, or re-plan grasps with a larger retract_m.",
        )

    def _optimize(
        self,
        state: MotionState,
        role: str,
        scene: ArmScene,
        path: list[NDArray],
        carried: tuple[str, Mat4] | None,
        stats: dict[str, Any],
    ) -> list[NDArray]:
        """CasADi trajectory optimisation of a shortcut path; kept only if it passes the
        exact check and is shorter."""
        c = self.config
        if c.trajopt is None or len(path) < 3:
            return path
        # little to gain where the path is already nearly the straight joint segment
        straight = float(np.linalg.norm(path[-1] - path[0]))
        if path_length(path) <= (1.0 + c.trajopt.min_gain) * straight:
            stats["trajopt"] = {"skipped": "within min_gain of the straight segment"}
            return path
        t0 = time.perf_counter()
        robot = scene.robot
        key = (role, round(scene.aperture_m, 6), None if carried is None else carried[0])
        if key not in self._spheres:
            extra = None
            if carried is not None:
                extra = (self._part_points[carried[0]], carried[1])
            spheres = LinkSpheres.of_robot(robot, scene.aperture_m, extra)
            self._spheres[key] = (spheres, spheres.function(robot))
        spheres, fn = self._spheres[key]
        centres, radii = self._obstacle_spheres(state, role, carried)
        kept = False
        # the sphere model is checked at waypoints and midpoints only: if the exact check
        # finds a collision in between, try once more with twice the margin
        for margin in (c.trajopt.margin_m, 2 * c.trajopt.margin_m):
            X, st = optimize_path(
                robot,
                spheres,
                fn,
                path,
                centres,
                radii,
                self.workcell.table.top_z_m,
                c.trajopt,
                margin,
            )
            if X is None:
                break
            cand = list(X)
            # smoother at (almost) the same length is worth keeping too
            if path_length(cand) > 1.05 * path_length(path):
                break
            if scene.path_free(cand):
                path, kept = cand, True
                break
        secs = time.perf_counter() - t0
        stats["trajopt"] = {**st, "kept": kept, "seconds": round(secs, 4)}
        self.stats["trajopt_calls"] += 1
        self.stats["trajopt_kept"] += int(kept)
        self.stats["trajopt_seconds"] += secs
        return path

    def _on_the_line(self, scene: ArmScene, dense: Sequence[NDArray], rows: NDArray) -> bool:
        """Whether a through motion's rows keep the TCP within
        ``MotionConfig.through_tcp_deviation_m`` of its checked polyline where the carried
        part may touch something (lifting out of its pocket, sliding in): the collision
        check lets those contacts pass at any depth, the validator bounds their depth."""
        if scene.attached is None or not scene.attached.may_touch:
            return True
        robot = scene.robot
        P = robot.fk_many(np.asarray(dense))[:, :3, 3]
        X = robot.fk_many(np.asarray(rows))[:, :3, 3]
        A, D = P[:-1], np.diff(P, axis=0)  # segments A + s D, s in [0, 1]
        L2 = np.maximum((D * D).sum(axis=1), 1e-18)
        S = np.clip(np.einsum("rsk,sk->rs", X[:, None, :] - A[None], D) / L2, 0.0, 1.0)
        gap = np.linalg.norm(X[:, None, :] - (A[None] + S[..., None] * D[None]), axis=2).min(axis=1)
        return bool(gap.max() <= self.config.through_tcp_deviation_m)

    def _obstacle_spheres(
        self, state: MotionState, role: str, carried: tuple[str, Mat4] | None
    ) -> tuple[NDArray, NDArray]:
        """Sphere model of everything the arm must avoid (the table is a plane)."""
        vox = self.config.trajopt.voxel_m if self.config.trajopt else 0.02
        pts = [self._fixture_points] if self._fixture_points is not None else []
        for p in state.assembled:
            pts.append(self._part_points[p] @ self.T_world_asm[:3, :3].T + self.T_world_asm[:3, 3])
        for p in state.on_fixture:
            if carried is not None and p == carried[0]:
                continue
            T = self.pickup[p]
            pts.append(self._part_points[p] @ T[:3, :3].T + T[:3, 3])
        other = other_arm(role)
        o = self.workcell.robot(other)
        P = o.geometry_placements(state.q[other], state.aperture[other])
        for i, obj in enumerate(o.geometry.geometryObjects):
            if o.body_classes[i] == "base":
                continue
            g = geometry_points(obj.geometry)
            pts.append(g @ P[i][:3, :3].T + P[i][:3, 3])
        return voxel_spheres(np.vstack(pts), vox) if pts else (np.zeros((0, 3)), np.zeros(0))

    def ik_free(
        self, scene: ArmScene, T: Mat4, guesses: Sequence[NDArray], tries: int
    ) -> tuple[list[NDArray], list[str]]:
        """Distinct collision-free IK solutions at ``T`` (from the given initial guesses
        first, then random ones), and what the colliding solutions hit."""
        out: list[NDArray] = []
        hits: list[str] = []
        rng = np.random.default_rng(self.config.seed)
        for k in range(tries):
            start = list(guesses) if k == 0 else [scene.robot.random_q(rng)]
            res = self.ik.solve_pose(scene.robot, T, initial_guesses=start)
            if not res.success:
                continue
            q = res.solution
            found = scene.collisions(q)
            if found:
                hits += found[:1]
            elif all(np.abs(q - o).max() > 1e-3 for o in out):
                out.append(q)
        return out, hits

    # --- holding arm -----------------------------------------------------------------

    def home(self, state: MotionState, role: str, step: int) -> None:
        robot = self.workcell.robot(role)
        if np.abs(state.q[role] - robot.rest_q).max() < 1e-9:
            return
        path, stats, scene = self.free(state, role, robot.rest_q, None, step)
        self.emit(
            state, role, "transit", None, path, self.config.free_speed, False, step, scene, stats
        )
