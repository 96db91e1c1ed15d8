"""Dual-arm grasp generation and filtering (Alg. 2–5).

Candidates come from :mod:`assemblyopt.solvers.grasp_sampling`. Then, per part and arm
role:

- single pose (Alg. 2): gripper-only collision first (cheap), IK, then the whole arm; the
  grasped part, the parts that must already be assembled and the table are hard obstacles,
  every other part goes into the grasp's conditional set;
- assembling (Alg. 3): feasible at every pose of the part's disassembly path (≤ 5 mm /
  0.05 rad apart), IK continuous along it (bounded joint steps), release and retract at
  the goal;
- holding (Alg. 4): feasible at the goal; the parts whose insertion paths the holding arm
  obstructs are recorded;
- pairs (Alg. 5): assembling × holding grasps whose arms do not collide along the
  insertion.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from assemblyopt.assembly import Assembly
from assemblyopt.collision import BodyGroup, CollisionChecker, Hit, HitMemo, densify_path
from assemblyopt.contacts import surface_samples
from assemblyopt.geometry import Mat4, make_pose, rot_z, screw_poses
from assemblyopt.grasp import FeasibleGrasp, Grasp, PartGrasps, Push, gripper_rows
from assemblyopt.precedence import PrecedenceGraph
from assemblyopt.robots import Robot
from assemblyopt.solvers.grasp_sampling import (
    GraspConfig,
    LineObstacles,
    sample_grasps,
    sample_until,
)
from assemblyopt.solvers.ik import IKTask, PinocchioIK, PoseRequest, run_batched
from assemblyopt.solvers.push import ReleasePoint, laterally_held, push_contact, release_points
from assemblyopt.workcell import Workcell


class GraspPlanner:
    """Feasibility of grasps for both arms in a workcell, for one assembly and graph."""

    def __init__(
        self,
        assembly: Assembly,
        workcell: Workcell,
        graph: PrecedenceGraph,
        config: GraspConfig | None = None,
    ) -> None:
        self.assembly = assembly
        self.workcell = workcell
        self.graph = graph
        self.config = config or GraspConfig()
        self.checker = CollisionChecker(workcell.buffers_m)
        self.tight = CollisionChecker({})  # against the grasped part: contact is intended
        self.ik = PinocchioIK(random_starts=4, seed=self.config.seed)
        ids = assembly.part_ids
        self.parts = BodyGroup.of_class(
            "part", {p: assembly.part(p).collision_geometry for p in ids}
        )
        self.table = BodyGroup.boxes({"table": ("table", workcell.table.size_m)})
        self.T_world_table = workcell.table.T_world_table[None]
        self.T_world_asm = workcell.T_world_assembly
        self._dense_paths: dict[str, list[Mat4]] = {}
        self._placements: dict[str, NDArray] = {}
        self._surface: dict[str, NDArray] = {}  # dense surface samples (symmetry checks)
        self._groups: dict[tuple[str, ...], BodyGroup] = {}
        self._probes: tuple[NDArray, NDArray] | None = None  # see pickup_probes

    # --- helpers ---------------------------------------------------------------------

    def dense_path(self, part: str) -> list[Mat4]:
        """World poses of the part along its disassembly path (goal first)."""
        if part not in self._dense_paths:
            c = self.config
            path = densify_path(list(self.graph.paths[part].poses), c.path_step_m, c.path_step_rad)
            self._dense_paths[part] = [self.T_world_asm @ T for T in path]
        return self._dense_paths[part]

    def _path_placements(self, part: str) -> NDArray:
        """The part's dense disassembly path without its goal, as (m, 1, 4, 4) placements."""
        if part not in self._placements:
            self._placements[part] = np.asarray(self.dense_path(part)[1:], float)[:, None]
        return self._placements[part]

    def _group(self, names: Sequence[str]) -> BodyGroup:
        """Parts as a collision group, built once per set of names (hot path)."""
        key = tuple(names)
        group = self._groups.get(key)
        if group is None:
            group = self._groups[key] = BodyGroup.of_class(
                "part", {n: self.parts.geometries[self.parts.index(n)] for n in names}
            )
        return group

    def apertures(self, robot: Robot, g: Grasp) -> tuple[float, float] | None:
        """The jaw opening of ``robot``'s gripper while holding ``g`` and at its release (m);
        None if that gripper cannot let go of it (the candidates are sampled for the
        assembling arm's gripper: a holding arm with a narrower one cannot take them all)."""
        return self.config.openings(g.width_m, robot.spec.gripper.aperture_range_m[1])

    def _openings_or_reject(
        self, robot: Robot, g: Grasp, role: str, out: PartGrasps
    ) -> tuple[float, float] | None:
        openings = self.apertures(robot, g)
        if openings is None:
            out.reject(role, f"too wide for the {robot.spec.gripper.name} gripper")
        return openings

    def _checker(self, exact: bool) -> CollisionChecker:
        """The checker with the workcell's buffers, or (``exact``) without them."""
        return self.tight if exact else self.checker

    def _goal_poses(self, n: int) -> NDArray:
        return np.repeat(self.T_world_asm[None], n, axis=0)

    def _arm_vs_parts(
        self,
        robot: Robot,
        q: NDArray,
        aperture: float,
        parts: Sequence[str],
        poses: Any,
        exact: bool = False,
        **how: Any,
    ) -> list[Hit]:
        """The arm at ``q`` (body poses ``poses``) against ``parts`` at their assembled
        poses, buffered (``exact``: not); ``how``: ``first_only`` or ``first_per_b``."""
        if not parts:
            return []
        return self._checker(exact).robot_vs_bodies(
            robot,
            q,
            aperture,
            self._group(parts),
            self._goal_poses(len(parts)),
            robot_poses=poses,
            **how,
        )

    def _soft_hits(
        self,
        robot: Robot,
        q: NDArray,
        aperture: float,
        soft: Sequence[str],
        poses: Any,
        exact: bool = False,
    ) -> set[str]:
        """The parts of ``soft`` (at their assembled poses) the arm touches at ``q``: they
        go into the grasp's conditional collision set."""
        hits = self._arm_vs_parts(robot, q, aperture, soft, poses, exact, first_per_b=True)
        return {h.b for h in hits}

    def check_pose(
        self,
        robot: Robot,
        grasp: Grasp,
        T_world_part: Mat4,
        hard: Sequence[str],
        soft: Sequence[str],
        apertures: Sequence[float],
        initial_guesses: Sequence[NDArray] | None,
        q_prev: NDArray | None = None,
        exact: bool = False,
    ) -> IKTask[tuple[NDArray | None, str, set[str]]]:
        """Alg. 2 at one pose: (joint vector or None, rejection reason, soft hits).

        ``apertures``: the jaw openings checked; two (holding, release) mean the grasp
        is let go here, and the opening from one to the other is checked too
        (:meth:`opening`). ``exact``: without the workcell's buffers (a push, checked as
        exactly as the motion stage checks insertions)."""
        T_tcp = T_world_part @ grasp.T_part_tcp
        hard_g = self._group(hard)
        checker = self._checker(exact)
        # cheap gripper-only checks first
        for ap in apertures:
            if checker.gripper_vs_bodies(
                robot, T_tcp, ap, self.table, self.T_world_table, first_only=True
            ):
                return None, "gripper hits table", set()
            if hard and checker.gripper_vs_bodies(
                robot, T_tcp, ap, hard_g, self._goal_poses(len(hard)), first_only=True
            ):
                return None, "gripper hits a preceding part", set()
        if len(apertures) == 2:  # released here: the jaw opens from the first to the second
            why = self.opening(robot, T_tcp, *apertures, grasp.part, T_world_part, hard)
            if why:
                return None, why, set()
        if q_prev is None:
            res = yield PoseRequest(robot, T_tcp, initial_guesses)
        else:
            res = yield PoseRequest(robot, T_tcp, [q_prev], q_prev, self.config.max_joint_step_rad)
        if not res.success:
            return None, "ik", set()
        q = res.solution
        why, soft_hits = self.check_config(
            robot, q, grasp.part, T_world_part, hard, soft, apertures, exact
        )
        return (None, why, set()) if why else (q, "", soft_hits)

    def opening(
        self,
        robot: Robot,
        T_world_tcp: Mat4,
        ap_from: float,
        ap_to: float,
        part: str,
        T_world_part: Mat4,
        hard: Sequence[str],
    ) -> str:
        """The jaw opening from ``ap_from`` to ``ap_to`` (m) with the TCP at ``T_world_tcp``,
        at the rows between the two that the motion stage checks when it opens the jaw
        there (``opening_step_m`` apart at most; both ends are checked with the arm): the
        fingers against the part they let go, the table and the ``hard`` parts, exact (no
        buffer), as the motion stage checks them. A pad that cuts into the part at the
        holding opening (the part is wider under the pad than across the contact pair) is
        found here. Returns the rejection reason or ""."""
        own = self._group([part])
        hard_g = self._group(hard)
        for ap in gripper_rows(ap_from, ap_to, self.config.opening_step_m)[1:-1]:
            ap = float(ap)
            if self.tight.gripper_vs_bodies(
                robot, T_world_tcp, ap, own, T_world_part[None], first_only=True
            ):
                return "opening: a finger hits the grasped part"
            if self.tight.gripper_vs_bodies(
                robot, T_world_tcp, ap, self.table, self.T_world_table, first_only=True
            ):
                return "opening: gripper hits table"
            if hard and self.tight.gripper_vs_bodies(
                robot, T_world_tcp, ap, hard_g, self._goal_poses(len(hard)), first_only=True
            ):
                return "opening: gripper hits a preceding part"
        return ""

    def check_config(
        self,
        robot: Robot,
        q: NDArray,
        part: str,
        T_world_part: Mat4,
        hard: Sequence[str],
        soft: Sequence[str],
        apertures: Sequence[float],
        exact: bool = False,
    ) -> tuple[str, set[str]]:
        """The collision checks of Alg. 2 at a joint vector: (rejection reason or "", soft
        hits). The first aperture grips the part (the fingers may touch it); ``exact``:
        without the workcell's buffers."""
        own = self._group([part])
        soft_hits: set[str] = set()
        checker = self._checker(exact)
        for k, ap in enumerate(apertures):
            poses = self.checker.robot_poses(robot, q, ap)
            if checker.self_collisions(robot, q, ap, poses):
                return "self collision", set()
            if checker.robot_vs_bodies(
                robot, q, ap, self.table, self.T_world_table, robot_poses=poses, first_only=True
            ):
                return "arm hits table", set()
            if self._arm_vs_parts(robot, q, ap, hard, poses, exact, first_only=True):
                return "arm hits a preceding part", set()
            # the grasped part: the fingers hold it at the grasp width, clear it at release
            exclude = {"finger"} if k == 0 else set()
            if self.tight.robot_vs_bodies(
                robot,
                q,
                ap,
                own,
                T_world_part[None],
                exclude_classes=exclude,
                robot_poses=poses,
                first_only=True,
            ):
                return "arm hits the grasped part", set()
            soft_hits |= self._soft_hits(robot, q, ap, soft, poses, exact)
        return "", soft_hits

    def _back_off(
        self,
        robot: Robot,
        q0: NDArray,
        T_world_tcp: Mat4,
        aperture: float,
        part: str,
        T_world_part: Mat4,
        hard: Sequence[str],
        soft: Sequence[str],
        strict: bool,
        exact: bool = False,
    ) -> IKTask[tuple[NDArray | None, str, set[str]]]:
        """Back ``retract_m`` along the TCP axis from ``q0`` in 5 IK steps with continuity.

        Every step is checked against the gripped part (no buffer) and the ``hard`` parts;
        ``strict`` adds self-collision and the table; ``exact``: without the workcell's
        buffers. Parts of ``soft`` it touches are returned. Returns (final joint vector or
        None, "ik" / "collision", soft hits).
        """
        c = self.config
        q = q0
        own = self._group([part])
        soft_hits: set[str] = set()
        checker = self._checker(exact)
        for d in np.linspace(c.retract_m / 5, c.retract_m, 5):
            T = T_world_tcp @ make_pose(translation=(0.0, 0.0, -d))
            res = yield PoseRequest(robot, T, [q], q, c.max_joint_step_rad)
            if not res.success:
                return None, "ik", set()
            q = res.solution
            poses = self.checker.robot_poses(robot, q, aperture)
            if (
                (
                    strict
                    and (
                        checker.self_collisions(robot, q, aperture, poses)
                        or checker.robot_vs_bodies(
                            robot,
                            q,
                            aperture,
                            self.table,
                            self.T_world_table,
                            robot_poses=poses,
                            first_only=True,
                        )
                    )
                )
                or self.tight.robot_vs_bodies(
                    robot, q, aperture, own, T_world_part[None], robot_poses=poses, first_only=True
                )
                or self._arm_vs_parts(robot, q, aperture, hard, poses, exact, first_only=True)
            ):
                return None, "collision", set()
            unhit = [p for p in soft if p not in soft_hits]
            soft_hits |= self._soft_hits(robot, q, aperture, unhit, poses, exact)
        return q, "", soft_hits

    def pickup_probes(self) -> tuple[NDArray, NDArray]:
        """Where the assembling arm is when it picks a part from the fixture, probed: at
        the points of a grid (``pickup_probe_spacing_m``) over the workcell's fixture
        region, the TCP pointing straight down ``pickup_probe_height_m`` above the table
        and turned 0° and 90° about the vertical, one IK solution each (from the arm's
        rest configuration, as the motion stage starts), clear of the table and itself.
        Returns the world poses of the arm's bodies, (m, n_bodies, 4, 4), and the index of
        each one's grid point, (m,). Computed once per planner."""
        if self._probes is None:
            c = self.config
            robot = self.workcell.robot("assemble")
            region = self.workcell.fixture_region
            ap = robot.spec.gripper.aperture_range_m[1]
            z = self.workcell.table.top_z_m + c.pickup_probe_height_m

            def axis(lo: float, hi: float) -> NDArray:
                n = max(1, int(np.floor((hi - lo) / c.pickup_probe_spacing_m)) + 1)
                return (
                    lo
                    + (hi - lo - (n - 1) * c.pickup_probe_spacing_m) / 2
                    + np.arange(n) * c.pickup_probe_spacing_m
                )

            down = np.diag([1.0, -1.0, -1.0])
            rest = [np.asarray(robot.rest_q, float)]
            grid = [(x, y) for x in axis(*region.x_range_m) for y in axis(*region.y_range_m)]
            requests = [
                PoseRequest(robot, make_pose(rot_z(yaw) @ down, (x, y, z)), rest)
                for x, y in grid
                for yaw in (0.0, np.pi / 2)
            ]
            poses, points = [], []
            for k, res in enumerate(self.ik.solve_poses(requests)):
                if not res.success:
                    continue
                q = res.solution
                P = self.tight.robot_poses(robot, q, ap)
                if self.tight.self_collisions(robot, q, ap, P) or self.tight.robot_vs_bodies(
                    robot, q, ap, self.table, self.T_world_table, robot_poses=P
                ):
                    continue
                poses.append(P)
                points.append(k // 2)
            n_bodies = len(robot.geometry.geometryObjects)
            self._probes = (
                np.asarray(poses, float).reshape(-1, n_bodies, 4, 4),
                np.asarray(points, int),
            )
        return self._probes

    def pickups_blocked(self, robot: Robot, q: NDArray, aperture_m: float) -> float:
        """The fraction of the probed pickup points (:meth:`pickup_probes`) at which
        ``robot`` (the holding arm) at ``q`` collides with the assembling arm in every
        probed turn (exact geometry, as the motion stage picks): 0 when it keeps out of
        the air above the fixture, near 1 when it reaches across it."""
        probes, points = self.pickup_probes()
        if not len(points):
            return 0.0
        hit = self.tight.colliding_placements(
            self.tight.robot_group(robot),
            self.tight.robot_poses(robot, q, aperture_m),
            self.tight.robot_group(self.workcell.robot("assemble")),
            probes,
        )
        reachable = np.unique(points)
        free = np.unique(points[~hit])
        return round(1.0 - len(free) / len(reachable), 6)

    # --- Alg. 3 and 4 ----------------------------------------------------------------

    def plan_part(self, part: str) -> PartGrasps:
        """Alg. 3 and 4 for one part: its candidates, then each one checked for both
        roles."""
        sampled = self.sample_part(part)
        return merge_checked(sampled, [self.check_candidates(part, sampled.candidates)])

    def goal_filter(
        self, part: str, T_asm_part: Mat4 | None = None
    ) -> tuple[Callable[[Grasp, float], bool], LineObstacles]:
        """What a candidate of ``part`` must clear at its assembled pose (or at
        ``T_asm_part``, where it is let go), for sampling: ``keep(grasp, aperture)`` checks
        the gripper alone against the table and the parts that must already be assembled;
        the same bodies in the part's frame for the grasp-line test."""
        T_asm_part = np.eye(4) if T_asm_part is None else T_asm_part
        arm_a = self.workcell.robot("assemble")
        before = sorted(self.graph.assembled_before(part))
        hard = self._group(before)
        # the table and those parts as one group: one query per candidate
        scene = BodyGroup(
            [*self.table.names, *hard.names],
            [*self.table.classes, *hard.classes],
            [*self.table.geometries, *hard.geometries],
        )
        poses = np.concatenate([self.T_world_table, self._goal_poses(len(before))])

        T_world_part = self.T_world_asm @ T_asm_part

        def keep(g: Grasp, aperture: float) -> bool:
            T = T_world_part @ g.T_part_tcp
            return not self.checker.gripper_vs_bodies(
                arm_a, T, aperture, scene, poses, first_only=True
            )

        T_part_world = np.linalg.inv(T_world_part)
        T_part_asm = np.linalg.inv(T_asm_part)
        meshes = [self.assembly.part(p).mesh for p in before]
        if not np.allclose(T_part_asm, np.eye(4)):
            meshes = [m.copy().apply_transform(T_part_asm) for m in meshes]
        obstacles = LineObstacles(
            boxes=((T_part_world @ self.T_world_table[0], self.workcell.table.size_m),),
            meshes=tuple(meshes),
        )
        return keep, obstacles

    def sample_part(self, part: str) -> PartGrasps:
        """The part's grasp candidates (none checked yet); the sampling record under
        ``rejected["sampling"]``."""
        t0 = time.perf_counter()
        c = self.config
        arm_a = self.workcell.robot("assemble")
        keep, obstacles = self.goal_filter(part)
        screw = self.graph.paths[part].screw
        axis = None if screw is None else (np.asarray(screw.point_m), np.asarray(screw.direction))
        candidates, sampling = sample_until(self.assembly, part, arm_a, c, keep, axis, obstacles)
        out = PartGrasps(part, candidates)
        out.rejected["sampling"] = sampling
        out.seconds = time.perf_counter() - t0
        return out

    def check_candidates(self, part: str, candidates: Sequence[Grasp]) -> PartGrasps:
        """Alg. 3 and 4 for some of a part's candidates: the feasible assembling and holding
        grasps among them (in their order) and the rejections. A candidate's verdict does
        not depend on the others, so the candidates may be split and the pieces merged in
        order (:func:`merge_checked`)."""
        t0 = time.perf_counter()
        arm_a, arm_h = self.workcell.robot("assemble"), self.workcell.robot("hold")
        before = sorted(self.graph.assembled_before(part))
        others = [p for p in self.assembly.part_ids if p != part and p not in before]
        out = PartGrasps(part, list(candidates))

        def check(g: Grasp) -> IKTask[PartGrasps]:
            own = PartGrasps(part, [g])  # this candidate's verdicts and rejections
            fa = yield from self.assembling(arm_a, g, before, others, own)
            own.assembling += [fa] if fa is not None else []
            fh = yield from self.holding(arm_h, g, before, others, own)
            own.holding += [fh] if fh is not None else []
            return own

        # every candidate checked on its own; their IK queries answered in batches
        verdicts = run_batched(self.ik, [check(g) for g in candidates])
        merged = merge_checked(out, verdicts)
        merged.seconds = time.perf_counter() - t0
        return merged

    def assembling(
        self, robot: Robot, g: Grasp, before: list[str], others: list[str], out: PartGrasps
    ) -> IKTask[FeasibleGrasp | None]:
        if self.graph.paths[g.part].screw is not None:
            return (yield from self.screwing(robot, g, before, others, out))
        return (
            yield from self._carried_to(
                robot, g, self.dense_path(g.part), before, others, out, "goal"
            )
        )

    def _carried_to(
        self,
        robot: Robot,
        g: Grasp,
        path: Sequence[Mat4],
        before: list[str],
        others: list[str],
        out: PartGrasps,
        end: str,
    ) -> IKTask[FeasibleGrasp | None]:
        """Alg. 3's carrying part: the grasp at every pose of ``path`` (where it is let
        go first, then out to the free end; IK continuous along it), let go at
        ``path[0]`` (the jaw opening checked), then retracted along the approach. Returns
        the feasible grasp (the parts it meets its conditional set) or None (the
        rejection counted, the first pose named ``end``)."""
        openings = self._openings_or_reject(robot, g, "assemble", out)
        if openings is None:
            return None
        ap_grasp, ap_release = openings
        q, why, soft = yield from self.check_pose(
            robot, g, path[0], before, others, [ap_grasp, ap_release], None
        )
        if q is None:
            out.reject("assemble", f"{end}: {why}")
            return None
        qs = [q]
        for T in path[1:]:
            # (a part hit already is in the conditional set: not checked again)
            unhit = [p for p in others if p not in soft]
            q, why, hits = yield from self.check_pose(
                robot, g, T, before, unhit, [ap_grasp], None, q_prev=qs[-1]
            )
            if q is None:
                out.reject("assemble", f"path: {why}")
                return None
            soft |= hits
            qs.append(q)
        # let go there, then retract along the approach
        q_r, why, _ = yield from self._back_off(
            robot, qs[0], path[0] @ g.T_part_tcp, ap_release, g.part, path[0], before, [], False
        )
        if q_r is None:
            out.reject("assemble", f"retract: {why}")
            return None
        return FeasibleGrasp(
            g,
            "assemble",
            ap_grasp,
            qs[0],
            tuple(qs),
            q_r,
            frozenset(soft),
            frozenset(),
            release_m=ap_release,
        )

    def screwing(
        self, robot: Robot, g: Grasp, before: list[str], others: list[str], out: PartGrasps
    ) -> IKTask[FeasibleGrasp | None]:
        """Alg. 3 for a part that screws in: the arm turns it along the reversed screw,
        regrasping when its last joint runs out of range.

        The grasp must approach along the screw axis (within 3°) with the TCP near it
        (:data:`SCREW_TCP_OFFSET_M`), where the last joint turns the TCP about its own
        axis, and the part must look the same under the pads after a turn about the TCP's
        axis (its symmetry, :func:`symmetry_turn`): a regrasp opens the jaw, turns the
        wrist back by whole symmetry turns and closes again. Joints: IK at the free end
        with this grasp, IK every 30° along the screw for the TCP's position with that
        orientation, the last joint turned with the part; every joint vector is checked
        against the screw pose (1 mm) and as on any path. ``q_path`` holds
        them goal first, a regrasp as two joint vectors at one part pose
        (``regrasp_after``); at the goal the grasp is the one the last regrasp left
        (``T_part_tcp_goal``).
        """
        c = self.config
        screw = self.graph.paths[g.part].screw
        assert screw is not None
        T_asm = self.T_world_asm
        u = T_asm[:3, :3] @ np.asarray(screw.direction)  # the way out, world
        point = T_asm[:3, :3] @ np.asarray(screw.point_m) + T_asm[:3, 3]
        T_goal_tcp = T_asm @ g.T_part_tcp
        if float(T_goal_tcp[:3, 2] @ -u) < np.cos(np.radians(3.0)):
            out.reject("assemble", "screw: approach not along the axis")
            return None
        if np.linalg.norm(np.cross(T_goal_tcp[:3, 3] - point, u)) > SCREW_TCP_OFFSET_M:
            out.reject("assemble", "screw: TCP off the axis")
            return None
        if g.part not in self._surface:
            self._surface[g.part] = surface_samples(self.assembly.part(g.part).mesh, 20000, 0)
        # the wrist turns back about the TCP's own axis: the part must look the same there
        unit = symmetry_turn(
            self.assembly.part(g.part).sdf,
            self._surface[g.part],
            g.T_part_tcp[:3, 3],
            g.T_part_tcp[:3, 2],
            g.pad_points_m,
        )
        if unit is None:
            out.reject("assemble", "screw: no turn of the part looks the same to the fingers")
            return None
        openings = self._openings_or_reject(robot, g, "assemble", out)
        if openings is None:
            return None
        ap_grasp, ap_release = openings
        theta_end = 2.0 * np.pi * screw.turns
        travel = abs(screw.pitch_m) * screw.turns
        n = int(np.ceil(max(theta_end / c.path_step_rad, travel / c.path_step_m))) + 1
        thetas = np.linspace(0.0, theta_end, n)
        poses = T_asm @ screw_poses(screw.point_m, screw.direction, screw.pitch_m, thetas)
        q_free, why, soft = yield from self.check_pose(
            robot, g, poses[-1], before, others, [ap_grasp], None
        )
        if q_free is None:
            out.reject("assemble", f"screw free end: {why}")
            return None
        sign = wrist_turn_sign(robot, q_free)
        if sign is None:
            out.reject("assemble", "screw: the last joint does not turn the TCP about its axis")
            return None
        # joints for the TCP's positions along the screw (it circles the axis if it is off
        # it) with the free end's orientation, every 30° and 5 mm (free end first); the
        # last joint then turns the TCP about its own axis by the rest
        k = max(2, int(np.ceil(max(theta_end / 0.5, travel / c.path_step_m))) + 1)
        at = np.linspace(theta_end, 0.0, k)
        tcp = T_asm @ screw_poses(screw.point_m, screw.direction, screw.pitch_m, at)
        line = [q_free]
        for th, T_part in zip(at[1:], tcp[1:], strict=True):
            T = T_part @ g.T_part_tcp @ make_pose(rot_z(th - theta_end))
            res = yield PoseRequest(robot, T, [line[-1]], line[-1], c.max_joint_step_rad)
            if not res.success:
                out.reject("assemble", "screw: ik along the axis")
                return None
            line.append(res.solution)
        L = np.array(line)
        margin = 0.05
        lo, hi = robot.lower_limits[-1] + margin, robot.upper_limits[-1] - margin
        offset = 0.0
        inserted: list[NDArray] = []  # joint vectors, insertion order (free end first)
        pose_of: list[Mat4] = []  # the part's pose at each
        regrasp_at: list[int] = []
        for i in range(n - 1, -1, -1):
            base = np.array([np.interp(thetas[i], at[::-1], L[::-1, j]) for j in range(L.shape[1])])
            raw = base[-1] + sign * (theta_end - thetas[i])
            if not lo <= raw + offset <= hi:  # regrasp at the previous pose
                if not inserted:
                    out.reject("assemble", "screw: the wrist starts at its limit")
                    return None
                prev = inserted[-1][-1] - offset  # (the previous raw value)
                if raw + offset > hi:
                    m = int(np.floor((prev + offset - lo) / unit))
                    offset -= m * unit
                else:
                    m = int(np.floor((hi - prev - offset) / unit))
                    offset += m * unit
                if m < 1 or not lo <= raw + offset <= hi:
                    out.reject("assemble", "screw: a symmetry turn exceeds the wrist's range")
                    return None
                again = inserted[-1].copy()
                again[-1] = prev + offset
                regrasp_at.append(len(inserted) - 1)
                inserted.append(again)
                pose_of.append(pose_of[-1])
            q = base.copy()
            q[-1] = raw + offset
            inserted.append(q)
            pose_of.append(poses[i])
        # every joint vector against the scene, the part where the screw has it, and the
        # grasp it implies (the TCP turning with the part)
        for q, P in zip(inserted, pose_of, strict=True):
            T_tcp = robot.fk(q)
            R_err = (P @ g.T_part_tcp)[:3, :3].T @ T_tcp[:3, :3]
            if (
                np.linalg.norm((P @ g.T_part_tcp)[:3, 3] - T_tcp[:3, 3]) > 1e-3
                or abs(R_err[2, 2] - 1.0) > 1e-4
            ):
                out.reject("assemble", "screw: the wrist does not follow the screw")
                return None
            why, hits = self.check_config(robot, q, g.part, P, before, others, [ap_grasp])
            if why:
                out.reject("assemble", f"screw path: {why}")
                return None
            soft |= hits
        q_goal = inserted[-1]
        why = self.opening(robot, robot.fk(q_goal), ap_grasp, ap_release, g.part, poses[0], before)
        if why:
            out.reject("assemble", f"screw goal: {why}")
            return None
        why, hits = self.check_config(
            robot, q_goal, g.part, poses[0], before, others, [ap_grasp, ap_release]
        )
        if why:
            out.reject("assemble", f"screw goal: {why}")
            return None
        soft |= hits
        q_r, why, _ = yield from self._back_off(
            robot, q_goal, robot.fk(q_goal), ap_release, g.part, poses[0], before, [], False
        )
        if q_r is None:
            out.reject("assemble", f"retract: {why}")
            return None
        q_path = tuple(inserted[::-1])  # goal first
        regrasp_after = tuple(sorted(len(inserted) - 2 - r for r in regrasp_at))
        return FeasibleGrasp(
            g,
            "assemble",
            ap_grasp,
            q_goal,
            q_path,
            q_r,
            frozenset(soft),
            frozenset(),
            regrasp_after=regrasp_after,
            release_m=ap_release,
        )

    def holding(
        self, robot: Robot, g: Grasp, before: list[str], others: list[str], out: PartGrasps
    ) -> IKTask[FeasibleGrasp | None]:
        openings = self._openings_or_reject(robot, g, "hold", out)
        if openings is None:
            return None
        ap_grasp, ap_release = openings
        T_goal = self.T_world_asm
        q, why, soft = yield from self.check_pose(
            robot, g, T_goal, before, others, [ap_grasp, ap_release], None
        )
        if q is None:
            out.reject("hold", f"goal: {why}")
            return None
        # the arm must be able to come in: a straight approach along the TCP axis with the
        # jaw open, its end retract_m back (as the assembling arm's retract)
        unhit = [p for p in others if p not in soft]
        q_a, why, hits = yield from self._back_off(
            robot, q, T_goal @ g.T_part_tcp, ap_release, g.part, T_goal, before, unhit, True
        )
        if q_a is None:
            out.reject("hold", f"approach: {why}")
            return None
        soft |= hits
        # which other parts' insertion paths this holding configuration obstructs
        blocks: set[str] = set()
        poses = self.checker.robot_poses(robot, q, ap_grasp)
        robot_group = self.checker.robot_group(robot)
        for other in self.assembly.part_ids:
            if other == g.part:
                continue
            path = self._path_placements(other)
            if (
                self.checker.first_colliding_placement(
                    robot_group, poses, self._group([other]), path
                )
                >= 0
            ):
                blocks.add(other)
        return FeasibleGrasp(
            g,
            "hold",
            ap_grasp,
            q,
            (),
            None,
            frozenset(soft),
            frozenset(blocks),
            release_m=ap_release,
            pickups_blocked=self.pickups_blocked(robot, q, ap_grasp),
        )

    # --- pushed home (issue 16) -------------------------------------------------------

    def push_part(self, part: str, first_id: int) -> PartGrasps:
        """Assembling grasps that let go of ``part`` short of its goal and push it home,
        for a part none of whose grasps reaches its goal (a headed bolt whose gripper would
        meet the bracket it sits on): at the release points of its path's straight last
        stretch (:func:`~assemblyopt.solvers.push.release_points`)
        where the parts assembled before it keep it on its line and gravity does not pull
        it back out, candidates are sampled for the part there and checked
        (:meth:`pushing`), farthest first; the first release point with a feasible one is
        kept. Candidate ids start at ``first_id``; rejections are counted under
        ``"push"``."""
        t0 = time.perf_counter()
        c = self.config
        out = PartGrasps(part, [])
        counts = out.rejected.setdefault("push", {})
        if self.graph.paths[part].screw is not None:
            return out
        arm_a = self.workcell.robot("assemble")
        T_asm_world = np.linalg.inv(self.T_world_asm)
        world_path = self.dense_path(part)
        before = sorted(self.graph.assembled_before(part))
        others = [p for p in self.assembly.part_ids if p != part and p not in before]
        P = self.assembly.part(part)
        around = [(self.parts.geometries[self.parts.index(b)], self.T_world_asm) for b in before]
        ap_push = float(arm_a.spec.gripper.aperture_range_m[0])
        points = release_points([T_asm_world @ T for T in world_path], c.push_max_m)
        if points and (self.T_world_asm[:3, :3] @ points[0].direction)[2] < -1e-6:
            out.reject("push", "gravity pulls it back out")
            points = []
        held = [
            rp
            for rp in points
            if around
            and laterally_held(
                P.collision_geometry,
                world_path[rp.index],
                self.T_world_asm[:3, :3] @ rp.direction,
                around,
                c.push_lateral_m,
            )
        ]
        if points and not held:
            out.reject("push", "not held on its line where let go")
        pushes: list[Mat4] | None = None
        # farthest from the goal first: the gripper has most room there, and one sampling
        # round usually finds the grasps (nearer release points are tried if it does not)
        for rp in held[::-1]:
            if pushes is None:
                yaws = np.pi * np.arange(c.push_yaws) / c.push_yaws
                found = (
                    push_contact(
                        arm_a,
                        P.mesh,
                        P.collision_geometry,
                        P.mass.com_m,
                        rp.direction,
                        float(yaw),
                        ap_push,
                    )
                    for yaw in yaws
                )
                pushes = [T for T in found if T is not None]
                if not pushes:
                    out.reject("push", "no fingertip contact on its back face")
                    break
            keep, line = self.goal_filter(part, T_asm_world @ world_path[rp.index])
            candidates, sampling = sample_until(self.assembly, part, arm_a, c, keep, None, line)
            if not candidates:
                out.reject("push", f"no candidate {rp.distance_m * 1e3:.0f} mm out")
                continue
            n0 = first_id + len(out.candidates)
            candidates = [replace(g, id=n0 + i) for i, g in enumerate(candidates)]
            own = PartGrasps(part, candidates)
            tasks = [
                self.pushing(arm_a, g, rp, pushes, ap_push, before, others, own) for g in candidates
            ]
            feasible = [f for f in run_batched(self.ik, tasks) if f is not None]
            out.candidates += candidates
            for reason, n in own.rejected.get("assemble", {}).items():
                key = f"{rp.distance_m * 1e3:.0f} mm out: {reason}"
                counts[key] = counts.get(key, 0) + n
            if feasible:
                out.assembling = feasible
                out.rejected["push sampling"] = sampling
                break
        out.seconds = time.perf_counter() - t0
        return out

    def pushing(
        self,
        robot: Robot,
        g: Grasp,
        rp: ReleasePoint,
        pushes: Sequence[Mat4],
        ap_push: float,
        before: list[str],
        others: list[str],
        out: PartGrasps,
    ) -> IKTask[FeasibleGrasp | None]:
        """Alg. 3 for a grasp let go at release point ``rp`` and pushed home: the grasp
        along the path from its free end to there, let go and backed off there, then the
        closed jaw at one of ``pushes`` (TCP in the part frame): come down onto the part's
        back face, push it along the stretch to its goal (the fingers touch the part, no
        other contact), back off, all checked without the workcell's buffers (as the
        motion stage checks insertions: a slow straight motion whose fingers work next to
        the parts). Every part it meets goes into the conditional set."""
        full = self.dense_path(g.part)
        carried = yield from self._carried_to(
            robot, g, full[rp.index :], before, others, out, "release"
        )
        if carried is None:
            return None
        soft, q_r, q_let_go = set(carried.collides_with), carried.q_retract, carried.q_goal
        stretch = full[: rp.index + 1][::-1]  # where it is let go, then on to the goal
        failure = "push: no push"
        for T_push in pushes:
            tool = Grasp(-1, g.part, T_push, 0.0, np.zeros((0, 3)), np.zeros((0, 3)), 0.0)
            unhit = [p for p in others if p not in soft]
            q_p, why, hits = yield from self.check_pose(
                robot,
                tool,
                stretch[0],
                before,
                unhit,
                [ap_push],
                [q_r, q_let_go, robot.rest_q],
                exact=True,
            )
            if q_p is None:
                failure = f"push: {why}"
                continue
            pushed, push_soft = [q_p], set(hits)
            for T in stretch[1:]:
                unhit = [p for p in others if p not in soft | push_soft]
                q_p, why, hits = yield from self.check_pose(
                    robot, tool, T, before, unhit, [ap_push], None, q_prev=pushed[-1], exact=True
                )
                if q_p is None:
                    break
                push_soft |= hits
                pushed.append(q_p)
            if q_p is None:
                failure = f"push: {why}"
                continue
            ends = []
            for q_end, T_part in ((pushed[0], stretch[0]), (pushed[-1], stretch[-1])):
                unhit = [p for p in others if p not in soft | push_soft]
                q_b, why, hits = yield from self._back_off(
                    robot,
                    q_end,
                    T_part @ T_push,
                    ap_push,
                    g.part,
                    T_part,
                    before,
                    unhit,
                    True,
                    exact=True,
                )
                if q_b is None:
                    break
                push_soft |= hits
                ends.append(q_b)
            if len(ends) < 2:
                failure = f"push: back off {why}"
                continue
            push = Push(
                rp.index,
                rp.distance_m,
                rp.direction,
                T_push,
                ap_push,
                tuple(pushed[::-1]),
                ends[0],
                ends[1],
            )
            return replace(carried, collides_with=frozenset(soft | push_soft), push=push)
        out.reject("assemble", failure)
        return None

    # --- Alg. 5 ----------------------------------------------------------------------

    def pairs(self, a: PartGrasps, h: PartGrasps, any_order: bool = False) -> list[tuple[int, int]]:
        """(assembling grasp id of a, holding grasp id of h) whose arms do not collide.

        Every combination of the first ``pair_grasps`` grasps of each role (holds that do
        not reach across the fixture, then that obstruct fewest insertions, first); when
        none of those is free, the others in order of the sum of their positions, until
        ``pair_extra`` free ones are found (or none is left): a part pair that can be held
        for at all gets its grasp pairs without checking every combination.

        Part pairs the precedence rules out (``a`` goes in before ``h``) have none, unless
        ``any_order``: then the same check as for any other pair (the method's count of
        covered part pairs takes every ordered pair; no sequence can use those).
        """
        if a.part == h.part or (not any_order and a.part in self.graph.assembled_before(h.part)):
            return []
        c = self.config
        arm_a, arm_h = self.workcell.robot("assemble"), self.workcell.robot("hold")
        ga_list = a.assembling
        # holds that obstruct fewest insertions first: the same hold can then serve many
        # inserted parts, and the sequence need not switch it (f2)
        gh_list = sorted(
            (f for f in h.holding if a.part not in f.blocks_insertion_of),
            key=lambda f: (f.across_fixture, len(f.blocks_insertion_of)),
        )
        if not ga_list or not gh_list:
            return []
        group_a, group_h = self.checker.robot_group(arm_a), self.checker.robot_group(arm_h)
        table = self.checker.pair_table(group_a, group_h)
        n = c.pair_grasps
        # the broad phase in bulk: the boxes of every holding configuration at once, and
        # per assembling grasp (when first needed) its three configurations against the
        # first n holds (against all of them once the rest is searched); the narrow phase
        # then runs only on the pairs of bodies whose boxes overlap
        P_h = np.stack([self.checker.robot_poses(arm_h, f.q_goal, f.aperture_m) for f in gh_list])
        lo_h, hi_h = group_h.world_aabbs(P_h)  # (n_h, bodies, 3)
        P_a: dict[int, NDArray] = {}
        rows: dict[tuple[int, int], tuple[NDArray, NDArray]] = {}

        def row(i: int, j: int) -> tuple[NDArray, NDArray, NDArray]:
            if i not in P_a:
                fa = ga_list[i]
                path = (fa.q_path[0], fa.q_path[len(fa.q_path) // 2], fa.q_path[-1])
                qs = [(q, fa.aperture_m) for q in path]
                if fa.push is not None:  # and where it pushes the part home
                    qs.append((fa.push.q_path[0], fa.push.aperture_m))
                P_a[i] = np.stack([self.checker.robot_poses(arm_a, q, ap) for q, ap in qs])
            width = n if j < n else len(gh_list)
            if (i, width) not in rows:
                lo_a, hi_a = group_a.world_aabbs(P_a[i])  # (configurations, bodies, 3)
                near = table.overlapping(
                    lo_a[:, None], hi_a[:, None], lo_h[None, :width], hi_h[None, :width]
                )  # (configurations, width, bodies of a, bodies of h)
                rows[i, width] = (near, near.any(axis=(2, 3)))
            return (P_a[i], *rows[i, width])

        # combinations mostly collide where the last one did (the same wrist links at the
        # same one of the three configurations): try there first. Only the amount of work
        # changes, not the answer
        memo = HitMemo()
        last_k = 0

        def free(i: int, j: int) -> bool:
            nonlocal last_k
            P, near, any_near = row(i, j)
            first = last_k if last_k < len(P) else 0
            for k in (first, *(k for k in range(len(P)) if k != first)):
                if any_near[k, j] and self.checker.narrow_phase(
                    table, P[k], P_h[j], near[k, j], first_only=True, memo=memo
                ):
                    last_k = k
                    return False
            return True

        block = [(i, j) for i in range(min(n, len(ga_list))) for j in range(min(n, len(gh_list)))]
        out = [(i, j) for i, j in block if free(i, j)]
        if not out:
            rest = sorted(
                (i + j, i, j)
                for i in range(len(ga_list))
                for j in range(len(gh_list))
                if i >= n or j >= n
            )
            for _, i, j in rest:
                if free(i, j):
                    out.append((i, j))
                    if len(out) >= c.pair_extra:
                        break
        return [(ga_list[i].grasp.id, gh_list[j].grasp.id) for i, j in out]


# --- running it --------------------------------------------------------------------------

_PLANNER: GraspPlanner | None = None


def _sample_task(part: str) -> PartGrasps:
    assert _PLANNER is not None
    return _PLANNER.sample_part(part)


def _check_task(args: tuple[str, list[Grasp]]) -> PartGrasps:
    assert _PLANNER is not None
    return _PLANNER.check_candidates(*args)


def _push_task(args: tuple[str, int]) -> PartGrasps:
    assert _PLANNER is not None
    return _PLANNER.push_part(*args)


def merge_checked(sampled: PartGrasps, pieces: Sequence[PartGrasps]) -> PartGrasps:
    """A part's sampled candidates with the checked pieces of them, in order: the same
    record as checking them all at once (rejection counts summed in first-seen order)."""
    out = PartGrasps(sampled.part, sampled.candidates, rejected=dict(sampled.rejected))
    out.seconds = sampled.seconds
    for piece in pieces:
        out.assembling += piece.assembling
        out.holding += piece.holding
        for role, counts in piece.rejected.items():
            merged = out.rejected.setdefault(role, {})
            for reason, n in counts.items():
                merged[reason] = merged.get(reason, 0) + n
        out.seconds += piece.seconds
    return out


#: candidates per checking task: small enough that two workers stay busy to the end, large
#: enough for batched IK (beam, jobs 1: 10.5 s of IK at 10, 7.3 s at 25)
CHECK_CHUNK = 25


def _pair_task(args: tuple[PartGrasps, list[PartGrasps]]) -> dict[str, list[tuple[int, int]]]:
    assert _PLANNER is not None
    a, holds = args
    return {h.part: _PLANNER.pairs(a, h) for h in holds}


@dataclass
class GraspResult:
    """Per part grasps and the dual-arm pairs ``{(assembled part, held part): [(ga, gh)]}``."""

    parts: dict[str, PartGrasps]
    pairs: dict[tuple[str, str], list[tuple[int, int]]]
    stats: dict[str, Any]

    def to_json(self) -> dict[str, Any]:
        return {
            "parts": {
                p: {
                    "candidates": [g.to_json() for g in r.candidates],
                    "assembling": [f.to_json() for f in r.assembling],
                    "holding": [f.to_json() for f in r.holding],
                    "rejected": r.rejected,
                    "explanation": {role: r.explanation(role) for role in ("assemble", "hold")},
                    "seconds": r.seconds,
                }
                for p, r in self.parts.items()
            },
            "pairs": [
                {"assemble": a, "hold": h, "grasps": [list(x) for x in lst]}
                for (a, h), lst in sorted(self.pairs.items())
                if lst
            ],
            "stats": self.stats,
        }


def plan_grasps(
    assembly: Assembly,
    workcell: Workcell,
    graph: PrecedenceGraph,
    config: GraspConfig | None = None,
    jobs: int = 1,
    progress: Callable[[str], None] | None = None,
) -> GraspResult:
    """Alg. 5: feasible assembling and holding grasps per part, then the grasp pairs."""
    global _PLANNER
    t0 = time.perf_counter()
    planner = GraspPlanner(assembly, workcell, graph, config)
    _PLANNER = planner
    planner.pickup_probes()  # once, before the workers fork
    say = progress or (lambda _m: None)
    pool = mp.get_context("fork").Pool(jobs) if jobs > 1 else None
    try:
        ids = assembly.part_ids

        def mapper(f: Callable, xs: list) -> list:
            return pool.map(f, xs, chunksize=1) if pool is not None else [f(x) for x in xs]

        sampled = dict(zip(ids, mapper(_sample_task, ids), strict=True))
        # every part's candidates in chunks, so the work spreads evenly over the workers
        tasks = [
            (p, sampled[p].candidates[i : i + CHECK_CHUNK])
            for p in ids
            for i in range(0, len(sampled[p].candidates), CHECK_CHUNK)
        ]
        pieces = mapper(_check_task, tasks)
        parts = {
            p: merge_checked(
                sampled[p], [x for (q, _), x in zip(tasks, pieces, strict=True) if q == p]
            )
            for p in ids
        }
        # parts no grasp brings to their goal (or named): let go short of it, push them home
        short = [
            p
            for p in ids
            if graph.paths[p].screw is None
            and (not parts[p].assembling or p in planner.config.push_parts)
        ]
        for p, pushed in zip(
            short, mapper(_push_task, [(p, len(parts[p].candidates)) for p in short]), strict=True
        ):
            r = parts[p]
            r.candidates += pushed.candidates
            r.assembling += pushed.assembling
            r.rejected.update(pushed.rejected)
            r.seconds += pushed.seconds
        for p in ids:
            r = parts[p]
            pushed_home = sum(f.push is not None for f in r.assembling)
            how = f" ({pushed_home} pushed home)" if pushed_home else ""
            say(
                f"{p}: {len(r.candidates)} candidates, {len(r.assembling)} assembling{how}, "
                f"{len(r.holding)} holding ({r.seconds:.1f} s)"
            )
        t_pairs = time.perf_counter()
        # one task per (assembled, held) part pair: even work for the workers
        tasks = [(parts[a], [parts[h]]) for a in ids for h in ids if h != a]
        pair_maps = mapper(_pair_task, tasks)
        pairs = {
            (t[0].part, h): lst
            for t, m in zip(tasks, pair_maps, strict=True)
            for h, lst in m.items()
        }
    finally:
        if pool is not None:
            pool.close()
            pool.join()
        _PLANNER = None
    stats = {
        "seconds": time.perf_counter() - t0,
        "pair_seconds": time.perf_counter() - t_pairs,
        "jobs": jobs,
        "parts": {
            p: {
                "candidates": len(r.candidates),
                "assembling": len(r.assembling),
                "holding": len(r.holding),
                "seconds": r.seconds,
                "rejected": r.rejected,
            }
            for p, r in parts.items()
        },
        "pairs": sum(len(v) for v in pairs.values()),
    }
    return GraspResult(parts, pairs, stats)


__all__ = ["GraspConfig", "GraspPlanner", "GraspResult", "plan_grasps", "sample_grasps"]


#: how far a screwing grasp's TCP may be off the screw axis (the arm circles it there)
SCREW_TCP_OFFSET_M = 3e-3


def wrist_turn_sign(robot: Robot, q: NDArray) -> float | None:
    """+1 (or -1) if turning the last joint by δ turns the TCP by +δ (or -δ) about its own
    approach axis through its origin; None if that joint's axis is elsewhere."""
    d = 0.3
    T0 = robot.fk(q)
    dq = np.zeros(len(q))
    dq[-1] = d
    T1 = robot.fk(q + dq)
    for sign in (1.0, -1.0):
        if np.allclose(T1, T0 @ make_pose(rot_z(sign * d)), atol=1e-6):
            return sign
    return None


def symmetry_turn(
    sdf: Any,
    surface_m: NDArray,
    point: NDArray,
    direction: NDArray,
    pads_m: NDArray,
    reach_m: float = 0.003,
    tol_m: float = 1e-3,
    orders: Sequence[int] = (48, 24, 12, 8, 6, 4, 3, 2),
) -> float | None:
    """The smallest turn (rad) about the line through ``point`` along ``direction`` that
    maps the part's surface under the finger pads (the samples ``surface_m`` within
    ``reach_m`` of the pad points ``pads_m``) onto itself: every turned point within
    ``tol_m`` of the surface (``sdf``, the part's signed distance). 2π/n for the largest
    such n of ``orders``, or None. All in the part frame."""
    from scipy.spatial import cKDTree

    if len(pads_m) < 4:
        return None
    d, _ = cKDTree(pads_m).query(surface_m)
    near = np.vstack([pads_m, surface_m[d < reach_m]])
    for n in orders:
        T = screw_poses(point, direction, 0.0, [2.0 * np.pi / n])[0]
        moved = near @ T[:3, :3].T + T[:3, 3]
        if float(np.abs(sdf(moved)).max()) <= tol_m:
            return 2.0 * np.pi / n
    return None
