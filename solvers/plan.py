"""Motions of both arms for a planned sequence (Sec. 3.5), composed step by step.

For each step: the holding arm (re)grasps the part the sequence holds, the assembling arm
moves to the part on the fixture (transit: RRT-Connect, then a straight approach), closes,
lifts it out of its pocket, carries it to the free end of its disassembly path (transfer,
the part attached as a collision body), inserts it along the reversed path, releases and
retracts. When the hold changes between steps, the holding arm regrasps while the assembling
arm still grips the part it just inserted, so the assembly is never left unsupported by both.
Both arms return home at the end. The idle arm, assembled parts, parts still on the fixture,
the fixture and the table are obstacles.

Free motions are planned with the per-class collision buffers of the workcell; motions near
contact (approach, lift, insertion, retract) with exact geometry (no buffer), the carried
part being allowed to touch the fixture pocket while lifting and the assembly while
inserting (the validator bounds the penetration).
"""

from __future__ import annotations

import copy
import functools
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
from assemblyopt.geometry import Mat4, make_pose, pose_from_json
from assemblyopt.plan import Trajectory
from assemblyopt.solvers.ik import CasadiIK, solve_along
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
from assemblyopt.workcell import Workcell

Progress = Callable[[str], None]


class MotionError(AssemblyOptError):
    """No collision-free motion was found for a step of the plan.

    ``culprits`` names the grasps, as (role, part, grasp id), whose removal from the
    sequence search would most likely avoid the failure (the pipeline re-plans without them).
    """

    def __init__(
        self, problem: str, fix: str = "", culprits: Sequence[tuple[str, str, int]] = ()
    ) -> None:
        super().__init__(problem, fix)
        self.culprits = list(culprits)


@dataclass(frozen=True)
class MotionConfig:
    """Motion planning settings (metres, radians, seconds)."""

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
    #: checking resolution (the validator's)
    max_joint_step_rad: float = 0.02
    max_tcp_step_m: float = 0.005
    rrt_iterations: int = 3000
    rrt_step_rad: float = 0.3
    rrt_attempts: int = 3
    shortcut_iterations: int = 200
    #: fractions of each joint's velocity limit
    free_speed: float = 0.5
    cartesian_speed: float = 0.15
    insert_speed: float = 0.05
    #: acceleration limit per unit of velocity limit (1/s): a_max = this × v_max
    accel_per_velocity: float = 2.0
    gripper_s: float = 0.5
    #: aperture step between gripper-action rows
    gripper_step_m: float = 0.001
    dt_s: float = 0.02
    #: IK solutions tried at the pickup pose
    pick_ik_tries: int = 4
    #: CasADi path optimisation after shortcutting (None: off)
    trajopt: TrajOptConfig | None = field(default_factory=TrajOptConfig)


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

    @property
    def assembling_culprit(self) -> tuple[str, str, int]:
        return ("assemble", self.part, self.grasp_id)

    @property
    def hold_culprits(self) -> list[tuple[str, str, int]]:
        if self.held is None or self.hold_grasp_id is None:
            return []
        return [("hold", self.held, self.hold_grasp_id)]


@dataclass
class _State:
    q: dict[str, NDArray[np.float64]]
    aperture: dict[str, float]
    assembled: list[str]
    on_fixture: list[str]
    #: what the holding arm grips: (part, T_part_tcp, release aperture, grasp id)
    hold: tuple[str, Mat4, float, int] | None = None
    t: float = 0.0
    trajectories: list[Trajectory] = field(default_factory=list)
    #: the next part is already at the start of its insertion
    transferred: bool = False


def _blames(role: str) -> Callable[[Callable[..., None]], Callable[..., None]]:
    """Name the grasp most likely at fault when a motion of step ``s`` fails."""

    def deco(fn: Callable[..., None]) -> Callable[..., None]:
        @functools.wraps(fn)
        def wrapper(self: MotionPlanner, state: _State, s: StepInput, *args: Any) -> None:
            try:
                fn(self, state, s, *args)
            except MotionError as exc:
                if not exc.culprits:
                    if role == "hold":
                        exc.culprits = s.hold_culprits
                    elif "other arm" in str(exc) and state.hold is not None:
                        exc.culprits = [("hold", state.hold[0], state.hold[3])]
                    else:
                        exc.culprits = [s.assembling_culprit]
                raise

        return wrapper

    return deco


def _snapshot(state: _State) -> _State:
    return _State(
        dict(state.q),
        dict(state.aperture),
        list(state.assembled),
        list(state.on_fixture),
        state.hold,
        state.t,
        list(state.trajectories),
        state.transferred,
    )


def _restore(state: _State, saved: _State) -> None:
    state.__dict__.update(saved.__dict__)


def steps_from_stages(sequence: dict[str, Any], grasps: dict[str, Any]) -> list[StepInput]:
    """The per-step motion inputs from sequence.json and grasps.json."""
    cfg = grasps.get("config", {})
    release_factor = (1 + cfg.get("release_margin", 0.1)) / (1 + cfg.get("grasp_margin", 0.05))
    out = []
    for i, s in enumerate(sequence["steps"]):
        p = s["part"]
        ag = s["assembling_grasp"]
        feas = {f["grasp"]: f for f in grasps["parts"][p]["assembling"]}
        if ag["id"] not in feas:
            raise MotionError(
                f"step {i}: grasp {ag['id']} of part {p!r} is not among the feasible "
                "assembling grasps of grasps.json.",
                "Re-run `assemblyopt sequence` on this output folder.",
            )
        hg = s.get("holding_grasp")
        hold_q = None
        if s["held"] is not None:
            hfeas = {f["grasp"]: f for f in grasps["parts"][s["held"]]["holding"]}
            hold_q = np.asarray(hfeas[hg["id"]]["q_goal"], float)
        out.append(
            StepInput(
                index=i,
                part=p,
                grasp_id=int(ag["id"]),
                T_part_tcp=pose_from_json(ag["T_part_tcp"]),
                aperture_m=float(ag["aperture_m"]),
                release_m=float(ag["aperture_m"]) * release_factor,
                q_path=[np.asarray(q, float) for q in feas[ag["id"]]["q_path"]],
                held=s["held"],
                hold_T_part_tcp=None if hg is None else pose_from_json(hg["T_part_tcp"]),
                hold_aperture_m=None if hg is None else float(hg["aperture_m"]),
                hold_release_m=None if hg is None else float(hg["aperture_m"]) * release_factor,
                hold_q=hold_q,
                hold_grasp_id=None if hg is None else int(hg["id"]),
            )
        )
    return out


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
    ) -> None:
        self.assembly = assembly
        self.workcell = workcell
        self.steps = list(steps)
        self.pickup = pickup_poses
        self.config = c = config or MotionConfig()
        self.progress = progress
        self.buffered = CollisionChecker(workcell.buffers_m)
        self.exact = CollisionChecker({})
        self.ik = CasadiIK(random_seeds=6, seed=c.seed)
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
        from assemblyopt.assembly import surface_samples

        self._part_points = {
            p: surface_samples(assembly.part(p).mesh, 2000, seed=3) for p in assembly.part_ids
        }
        self._fixture_points = (
            None
            if fixture_mesh is None
            else np.asarray(trimesh.sample.sample_surface(fixture_mesh, 30000, seed=3)[0])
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
        }

    # --- scenes ----------------------------------------------------------------------

    def _parts(self, names: Sequence[str]) -> BodyGroup:
        key = tuple(names)
        if key not in self._groups:
            self._groups[key] = BodyGroup(
                list(key), ["part"] * len(key), [self._part_geoms[p] for p in key]
            )
        return self._groups[key]

    def scene(
        self,
        state: _State,
        role: str,
        exact: bool,
        carried: tuple[str, Mat4] | None = None,
        may_touch: frozenset[str] = frozenset(),
    ) -> ArmScene:
        """The arm ``role`` against everything else at the state's configuration."""
        c = self.config
        other = "hold" if role == "assemble" else "assemble"
        obstacles: list[tuple[BodyGroup, NDArray]] = [(self.table, self.T_world_table)]
        if self.fixture is not None:
            obstacles.append((self.fixture, np.eye(4)[None]))
        if state.assembled:
            group = self._parts(sorted(state.assembled))
            obstacles.append((group, np.repeat(self.T_world_asm[None], len(group), axis=0)))
        waiting = sorted(p for p in state.on_fixture if carried is None or p != carried[0])
        if waiting:
            obstacles.append((self._parts(waiting), np.stack([self.pickup[p] for p in waiting])))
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

    def _emit(
        self,
        state: _State,
        role: str,
        kind: str,
        part: str | None,
        path: Sequence[NDArray],
        speed: float,
        through: bool,
        step: int,
        stats: dict[str, Any] | None = None,
    ) -> None:
        robot = self.workcell.robot(role)
        v = robot.velocity_limits * speed
        a = robot.velocity_limits * self.config.accel_per_velocity
        # an optimised path is smooth: pass its waypoints without stopping
        through = through or bool(stats and stats.get("trajopt", {}).get("kept"))
        if through:
            scene = self.scene(state, role, exact=True)
            dense = [path[0]]
            for k in range(len(path) - 1):
                dense += scene.interpolate(path[k], path[k + 1])[1:]
            t, q = time_parametrize_through(dense, v, a, self.config.dt_s)
        else:
            t, q = time_parametrize(path, v, a, self.config.dt_s)
        traj = Trajectory(
            role,
            kind,  # type: ignore[arg-type]
            part,
            tuple(sorted(state.assembled)),
            t + state.t,
            q,
            np.full(len(t), state.aperture[role]),
            step,
            stats or {},
        )
        state.trajectories.append(traj)
        state.t = float(traj.t[-1])
        state.q[role] = np.asarray(path[-1], float).copy()

    def _gripper(
        self, state: _State, role: str, aperture: float, part: str | None, step: int
    ) -> None:
        a0 = state.aperture[role]
        if abs(aperture - a0) < 1e-9:
            return
        n = max(2, int(np.ceil(abs(aperture - a0) / self.config.gripper_step_m)) + 1)
        aps = np.linspace(a0, aperture, n)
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

    def _cartesian(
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
        qs, bad = solve_along(self.ik, robot, targets, q_start, c.cartesian_max_joint_step_rad)
        if qs is None:
            return None, f"ik fails {bad + 1} of {n} steps along the straight motion"
        path = [q_start, *qs]
        hits = scene.path_collisions(path)
        if hits:
            return None, f"collision {hits[0]}"
        return path, ""

    def _backoff(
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
                path, why = self._cartesian(scene, q, T_end)
                if path is not None:
                    return path, ""
        return None, why

    def _free(
        self, state: _State, role: str, q_goal: NDArray, carried: tuple[str, Mat4] | None, step: int
    ) -> tuple[list[NDArray], dict[str, Any]]:
        """RRT-Connect + shortcut between two configurations (buffered, else exact)."""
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
                return smooth, stats
        raise MotionError(
            f"step {step}: no collision-free {role} motion ({last}).",
            "Try another --seed, or re-plan grasps with a larger retract_m.",
        )

    def _optimize(
        self,
        state: _State,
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

    def _obstacle_spheres(
        self, state: _State, role: str, carried: tuple[str, Mat4] | None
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
        other = "hold" if role == "assemble" else "assemble"
        o = self.workcell.robot(other)
        P = o.geometry_placements(state.q[other], state.aperture[other])
        for i, obj in enumerate(o.geometry.geometryObjects):
            if o.body_classes[i] == "base":
                continue
            g = geometry_points(obj.geometry)
            pts.append(g @ P[i][:3, :3].T + P[i][:3, 3])
        return voxel_spheres(np.vstack(pts), vox) if pts else (np.zeros((0, 3)), np.zeros(0))

    def _ik_free(
        self, scene: ArmScene, T: Mat4, seeds: Sequence[NDArray], tries: int
    ) -> tuple[list[NDArray], list[str]]:
        """Distinct collision-free IK solutions at ``T`` (seeded first, then random), and
        what the colliding solutions hit."""
        out: list[NDArray] = []
        hits: list[str] = []
        rng = np.random.default_rng(self.config.seed)
        for k in range(tries):
            start = list(seeds) if k == 0 else [scene.robot.random_q(rng)]
            res = self.ik.solve_pose(scene.robot, T, seeds=start)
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

    def _release_hold(self, state: _State, step: int, go_home: bool) -> None:
        assert state.hold is not None
        part, _, release_m, _ = state.hold
        self._gripper(state, "hold", release_m, part, step)
        state.hold = None
        robot = self.workcell.robot("hold")
        scene = self.scene(state, "hold", True)
        path, why = self._backoff(scene, state.q["hold"], self.config.retract_m)
        if path is None:
            raise MotionError(f"step {step}: holding arm cannot retract ({why}).", "")
        self._emit(state, "hold", "retract", None, path, self.config.cartesian_speed, True, step)
        if go_home:
            path, stats = self._free(state, "hold", robot.rest_q, None, step)
            self._emit(
                state, "hold", "transit", None, path, self.config.free_speed, False, step, stats
            )

    @_blames("hold")
    def _take_hold(self, state: _State, s: StepInput) -> None:
        c = self.config
        assert s.hold_q is not None and s.hold_release_m is not None and s.held is not None
        if abs(state.aperture["hold"] - s.hold_release_m) > 1e-9:
            self._gripper(state, "hold", s.hold_release_m, None, s.index)
        # approach backwards from the holding configuration
        probe = copy.copy(state)
        probe.q = dict(state.q)
        probe.q["hold"] = s.hold_q
        scene = self.scene(probe, "hold", exact=True)
        hits = scene.collisions(s.hold_q)
        if hits:
            raise MotionError(
                f"step {s.index}: the holding configuration for {s.held!r} collides ({hits[0]}).",
                "Re-plan grasps.",
            )
        back, why = self._backoff(scene, s.hold_q, c.retract_m)
        if back is None:
            raise MotionError(f"step {s.index}: no approach to the hold of {s.held!r} ({why}).", "")
        path, stats = self._free(state, "hold", back[-1], None, s.index)
        self._emit(state, "hold", "regrasp", None, path, c.free_speed, False, s.index, stats)
        self._emit(state, "hold", "regrasp", None, back[::-1], c.cartesian_speed, True, s.index)
        self._gripper(state, "hold", s.hold_aperture_m, s.held, s.index)  # type: ignore[arg-type]
        state.hold = (s.held, s.hold_T_part_tcp, s.hold_release_m, s.hold_grasp_id)  # type: ignore[assignment]

    def _switch_hold(self, state: _State, s: StepInput | None, step: int) -> None:
        """Make the holding arm grip what step ``s`` needs (nothing at the end)."""
        want = None if s is None else s.held
        if (
            state.hold is not None
            and s is not None
            and want == state.hold[0]
            and s.hold_T_part_tcp is not None
            and np.allclose(state.hold[1], s.hold_T_part_tcp)
        ):
            return
        if state.hold is not None:
            self._release_hold(state, step, go_home=want is None)
        if want is not None and s is not None:
            self._take_hold(state, s)

    # --- assembling arm --------------------------------------------------------------

    @_blames("assemble")
    def _pick(self, state: _State, s: StepInput) -> None:
        """Transit to the part on the fixture, approach, close, lift it out of its pocket."""
        c = self.config
        robot = self.workcell.robot("assemble")
        p = s.part
        T_pick_part = self.pickup[p]
        T_pick = T_pick_part @ s.T_part_tcp
        T_tcp_part = np.linalg.inv(s.T_part_tcp)
        if abs(state.aperture["assemble"] - s.release_m) > 1e-9:
            self._gripper(state, "assemble", s.release_m, None, s.index)
        # pick configurations (exact scene: the hand reaches into the fixture cavities)
        probe = copy.copy(state)
        probe.aperture = {**state.aperture, "assemble": s.release_m}
        pick_scene = self.scene(probe, "assemble", exact=True)
        seeds = [s.q_path[-1], state.q["assemble"], robot.rest_q]
        picks, hits = self._ik_free(pick_scene, T_pick, seeds, c.pick_ik_tries)
        T_pre = T_pick @ make_pose(translation=(0, 0, -c.approach_m))
        failure = "no collision-free IK at the pickup pose" + (
            f": {', '.join(sorted(set(hits)))}" if hits else ""
        )
        for q_pick in picks:
            up, why = self._cartesian(pick_scene, q_pick, T_pre)
            if up is None:
                failure = f"approach: {why}"
                continue
            # lift with the part, exact scene, touching the fixture pocket allowed
            lift_state = copy.copy(state)
            lift_state.q = {**state.q, "assemble": q_pick}
            lift_state.aperture = {**state.aperture, "assemble": s.aperture_m}
            lift_state.on_fixture = [x for x in state.on_fixture if x != p]
            lift_scene = self.scene(
                lift_state, "assemble", True, (p, T_tcp_part), frozenset({"fixture"})
            )
            T_lift = make_pose(translation=(0, 0, c.lift_m)) @ T_pick
            lift, why = self._cartesian(lift_scene, q_pick, T_lift)
            if lift is None:
                failure = f"lift: {why}"
                continue
            break
        else:
            raise MotionError(
                f"step {s.index}: cannot pick {p!r} from the fixture ({failure}).", ""
            )
        path, stats = self._free(state, "assemble", up[-1], None, s.index)
        self._emit(state, "assemble", "transit", None, path, c.free_speed, False, s.index, stats)
        self._emit(state, "assemble", "transit", None, up[::-1], c.cartesian_speed, True, s.index)
        self._gripper(state, "assemble", s.aperture_m, p, s.index)
        state.on_fixture = [x for x in state.on_fixture if x != p]
        self._emit(state, "assemble", "transfer", p, lift, c.cartesian_speed, True, s.index)

    @_blames("assemble")
    def _transfer(self, state: _State, s: StepInput) -> None:
        """Carry the part to the free end of its disassembly path."""
        c = self.config
        p = s.part
        T_tcp_part = np.linalg.inv(s.T_part_tcp)
        path, stats = self._free(state, "assemble", s.q_path[-1], (p, T_tcp_part), s.index)
        self._emit(state, "assemble", "transfer", p, path, c.free_speed, False, s.index, stats)

    @_blames("assemble")
    def _insert(self, state: _State, s: StepInput) -> None:
        """Insert the part along the reversed disassembly path."""
        c = self.config
        p = s.part
        T_tcp_part = np.linalg.inv(s.T_part_tcp)
        # insert along the reversed disassembly path; touching the assembly is expected
        touch = frozenset(state.assembled) | {"table"}
        ins_scene = self.scene(state, "assemble", True, (p, T_tcp_part), touch)
        insert = s.q_path[::-1]
        hits = ins_scene.path_collisions(insert)
        if hits:
            raise MotionError(
                f"step {s.index}: inserting {p!r} collides ({hits[0]}).",
                "Re-plan grasps (the holding arm may block the insertion).",
            )
        self._emit(state, "assemble", "insert", p, insert, c.insert_speed, True, s.index)
        state.assembled = [*state.assembled, p]

    @_blames("assemble")
    def _leave(self, state: _State, s: StepInput) -> None:
        """Release the inserted part and retract."""
        c = self.config
        self._gripper(state, "assemble", s.release_m, s.part, s.index)
        scene = self.scene(state, "assemble", True)
        back, why = self._backoff(scene, state.q["assemble"], c.retract_m)
        if back is None:
            raise MotionError(f"step {s.index}: cannot retract from {s.part!r} ({why}).", "")
        self._emit(state, "assemble", "retract", None, back, c.cartesian_speed, True, s.index)

    def _home(self, state: _State, role: str, step: int) -> None:
        robot = self.workcell.robot(role)
        if np.abs(state.q[role] - robot.rest_q).max() < 1e-9:
            return
        path, stats = self._free(state, role, robot.rest_q, None, step)
        self._emit(state, role, "transit", None, path, self.config.free_speed, False, step, stats)

    def _between(self, state: _State, s: StepInput, nxt: StepInput) -> None:
        """Leave step ``s`` and pick the part of step ``nxt``, switching the hold on the way.

        The hold switches, in order of preference: while the assembling arm still grips the
        part it inserted (the assembly stays supported); after it retracted; after it went
        home; after it picked the next part; after it carried the next part to the start of
        its insertion. The first variant with which the next pick also succeeds is kept.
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
                self._home(state, "assemble", s.index),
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
        saved = _snapshot(state)
        errors = []
        for name, run in variants.items():
            try:
                run()
                state.transferred = name == "after next transfer"
                self.stats.setdefault("hold_switches", {}).setdefault(name, 0)
                self.stats["hold_switches"][name] += 1
                return
            except MotionError as exc:
                errors.append(f"{name}: {exc.args[0] if exc.args else exc}")
                _restore(state, saved)
                saved = _snapshot(state)
        raise MotionError(
            f"step {nxt.index}: no order of the hold switch works ({'; '.join(errors)}).",
            "Try another --seed, or re-plan the sequence with other holding grasps.",
            nxt.hold_culprits or [nxt.assembling_culprit],
        )

    def _needs_switch(self, state: _State, s: StepInput) -> bool:
        if state.hold is None:
            return s.held is not None
        return not (
            s.held == state.hold[0]
            and s.hold_T_part_tcp is not None
            and np.allclose(state.hold[1], s.hold_T_part_tcp)
        )

    # --- the whole plan --------------------------------------------------------------

    def plan(self) -> list[Trajectory]:
        """Every trajectory, in execution order; raises :class:`MotionError` on failure."""
        wc = self.workcell
        a, h = wc.robot("assemble"), wc.robot("hold")
        first = self.steps[0] if self.steps else None
        state = _State(
            q={"assemble": a.rest_q.copy(), "hold": h.rest_q.copy()},
            aperture={
                "assemble": first.release_m if first else 0.04,
                "hold": (first.hold_release_m or 0.04) if first else 0.04,
            },
            assembled=[],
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
        end = len(self.steps)
        if state.hold is not None:
            self._release_hold(state, end, go_home=True)
        self._home(state, "assemble", -1)
        self._home(state, "hold", -1)
        self.stats["trajectories"] = len(state.trajectories)
        self.stats["duration_s"] = state.t
        return state.trajectories
