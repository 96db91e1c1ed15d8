"""Grasp candidates of a part (Alg. 2, sampling): antipodal point pairs found by casting a
ray from surface samples along the inward normal, several rolls about the finger axis and
contact depths along the finger, widths within the gripper's range, finger room checked with
the gripper alone (a pair whose grasp line meets the part inside a finger is dropped before
any roll is checked); ranked, taken round-robin over the pairs, capped. Where few survive,
:func:`sample_until` samples again along :data:`SAMPLING_LADDER` (more surface points, rolls
and depths).
"""

from __future__ import annotations

import functools
import weakref
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from typing import Any

import coal
import numpy as np
import trimesh
from numpy.typing import NDArray

from assemblyopt.assembly import Assembly
from assemblyopt.collision import BodyGroup, CollisionChecker
from assemblyopt.contacts import face_samples
from assemblyopt.geometry import make_pose, screw_poses
from assemblyopt.grasp import GRIPPER_STEP_M, Grasp
from assemblyopt.robots import Robot


@dataclass(frozen=True)
class GraspConfig:
    """Parameters of grasp generation and filtering (metres, radians)."""

    surface_points: int = 200
    antipodal_threshold: float = 0.95
    rolls: int = 10
    #: contact depths along the finger pad, from its centre to 2 mm from the fingertip
    depths: int = 2
    max_grasps: int = 100
    #: fewer survivors than this (or than max_grasps): sample again, denser (SAMPLING_LADDER)
    min_candidates: int = 50
    #: grasp options (contact pair × roll × depth) evaluated per part over all rounds: a
    #: denser round whose expected work would exceed it is not started (deterministic)
    sampling_budget: int = 30000
    #: grasp options checked next to the candidates found when the densest round still
    #: has fewer than min_candidates (:func:`refine_grasps`), besides sampling_budget
    refine_budget: int = 3000
    #: jaw opening for the checks while holding: width × (1 + grasp_margin), at most
    #: halfway to the release opening (see :meth:`openings`)
    grasp_margin: float = 0.05
    #: jaw opening at release and retract: width × (1 + release_margin), at most the
    #: gripper's widest
    release_margin: float = 0.10
    #: a grasp wider than the gripper's widest less this cannot be released (both
    #: fingers together, m)
    min_release_clearance_m: float = 4e-3
    path_step_m: float = 5e-3
    path_step_rad: float = 0.05
    retract_m: float = 0.05
    max_joint_step_rad: float = 0.35
    #: grasps per part and role whose every combination is checked for pairs (first first)
    pair_grasps: int = 25
    #: a part pair with no free combination among those: pairs sought among the rest
    pair_extra: int = 5
    #: where a grasp is let go, the jaw's opening is checked at the rows the motion stage
    #: will check it at: this many metres apart at most (MotionConfig.gripper_step_m)
    opening_step_m: float = GRIPPER_STEP_M
    #: the holding arm's way into the air above the fixture (FeasibleGrasp.pickups_blocked)
    #: is probed at pickups this far apart over the fixture region, with the TCP this high
    #: above the table
    pickup_probe_spacing_m: float = 0.1
    pickup_probe_height_m: float = 0.05
    #: a part with no assembling grasp to its goal may be let go this far short of it at
    #: most and pushed home (FeasibleGrasp.push), if the parts assembled before it keep it
    #: from moving push_lateral_m across its line there; the push is tried with the jaw
    #: turned push_yaws ways about its axis (over half a turn)
    push_max_m: float = 0.025
    push_lateral_m: float = 1e-3
    push_yaws: int = 4
    #: parts given grasps that push them home besides those that reach their goal (the
    #: pipeline names the parts a sequence was stuck on: every grasp of theirs meets a
    #: part already there)
    push_parts: tuple[str, ...] = ()
    #: also plan every grasp and pair with the arms' roles exchanged (the workcell's
    #: holding arm inserting, its assembling arm holding), so that the sequence search
    #: decides the roles per step (about twice the grasp stage's work)
    swap_roles: bool = False
    seed: int = 0

    def openings(self, width_m: float, max_aperture_m: float) -> tuple[float, float] | None:
        """Jaw openings (while holding, at release) for a grasp ``width_m`` wide with a
        gripper that opens to ``max_aperture_m`` (m); None if it cannot release the part
        with :attr:`min_release_clearance_m` to spare."""
        if width_m + self.min_release_clearance_m > max_aperture_m:
            return None
        release = width_m * (1 + self.release_margin)
        holding = width_m * (1 + self.grasp_margin)
        if release > max_aperture_m:  # a wide part: open as far as the gripper goes
            release = max_aperture_m
            holding = min(holding, width_m + 0.5 * (release - width_m))
        return holding, release


#: (surface points ×, rolls ×, depths) of each denser round of :func:`sample_until`
SAMPLING_LADDER: tuple[tuple[int, int, int], ...] = ((1, 1, 2), (4, 1, 2), (4, 2, 3), (16, 2, 3))


@dataclass(frozen=True)
class LineObstacles:
    """What the gripper must clear besides the grasped part, in the part's frame: boxes
    (``T_part_box`` of the centre, full size in metres) and closed meshes. Only used to
    drop grasp options early: a finger that is solid where a box or a mesh is on the
    grasp line collides at every roll."""

    boxes: tuple[tuple[NDArray, NDArray], ...] = ()
    meshes: tuple[trimesh.Trimesh, ...] = ()

    @functools.cached_property
    def _merged(self) -> trimesh.Trimesh:
        """The meshes as one, with its ray accelerator (built once, for every round)."""
        return self.meshes[0] if len(self.meshes) == 1 else trimesh.util.concatenate(self.meshes)

    def crossings(self, origins: NDArray, dirs: NDArray) -> list[list[tuple[float, float]]]:
        """Per ray (unit ``dirs``): stretches ``(t_in, t_out)`` along it inside a box, and
        ``(t, t)`` where it crosses a mesh's surface (``t`` ≥ 0.1 mm, metres)."""
        out: list[list[tuple[float, float]]] = [[] for _ in range(len(origins))]
        for T, size in self.boxes:
            o = (origins - T[:3, 3]) @ T[:3, :3]
            d = dirs @ T[:3, :3]
            half = 0.5 * np.asarray(size, float)
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (-half - o) / d, (half - o) / d
            # a ray parallel to a slab: always inside it, or never
            parallel, within = np.abs(d) < 1e-12, np.abs(o) <= half
            t1 = np.where(parallel, np.where(within, -np.inf, np.inf), t1)
            t2 = np.where(parallel, np.inf, t2)
            t_in = np.minimum(t1, t2).max(axis=1)
            t_out = np.maximum(t1, t2).min(axis=1)
            for k in np.nonzero((t_in < t_out) & (t_out > 0))[0]:
                out[k].append((float(t_in[k]), float(t_out[k])))
        if self.meshes and len(origins):
            hits, ray_idx, _ = self._merged.ray.intersects_location(
                origins, dirs, multiple_hits=True
            )
            for h, r in zip(hits, ray_idx, strict=True):
                t = float(np.linalg.norm(h - origins[r]))
                if t >= 1e-4:
                    out[r].append((t, t))
        return out


def sample_until(
    assembly: Assembly,
    part: str,
    robot: Robot,
    config: GraspConfig,
    keep: Callable[[Grasp, float], bool] | None = None,
    axis: tuple[NDArray, NDArray] | None = None,
    obstacles: LineObstacles | None = None,
) -> tuple[list[Grasp], dict[str, int]]:
    """:func:`sample_grasps`, denser round after round of :data:`SAMPLING_LADDER` until at
    least ``min(min_candidates, max_grasps)`` candidates are found or
    ``config.sampling_budget`` grasp options have been checked over all rounds (a round cut
    short by the budget keeps what it found; options dropped on the grasp line cost
    nothing). Every round's new candidates are added after the earlier ones (the first
    round's come first, so a denser round never loses one), up to ``max_grasps``. If the
    densest round still leaves fewer than wanted, :func:`refine_grasps` looks next to the
    ones found (``config.refine_budget`` options more; their count is ``refined``).
    Returns (candidates, the rejection counts of the last round and its settings)."""
    want = min(config.min_candidates, config.max_grasps)
    found: list[Grasp] = []
    seen: set[bytes] = set()  # the TCP poses found so far (rounded to 1 µm)
    counts: dict[str, int] = {}
    spent = 0
    for level, (points, rolls, depths) in enumerate(SAMPLING_LADDER):
        if spent >= config.sampling_budget:
            counts["budget_stopped_round"] = level
            break
        cfg = replace(
            config,
            surface_points=points * config.surface_points,
            rolls=rolls * config.rolls,
            depths=max(depths, config.depths),
        )
        counts = {}
        new = sample_grasps(
            assembly,
            part,
            robot,
            cfg,
            keep,
            counts,
            axis,
            config.sampling_budget - spent,
            obstacles,
        )
        spent += _options_evaluated(counts)
        if counts.pop("budget_stopped", 0):
            counts["budget_stopped_round"] = level
        counts.update(
            round=level, surface_points=cfg.surface_points, rolls=cfg.rolls, depths=cfg.depths
        )
        for g in new:
            key = np.round(g.T_part_tcp, 6).tobytes()
            if len(found) < config.max_grasps and key not in seen:
                seen.add(key)
                found.append(replace(g, id=len(found)))
        if len(found) >= want:
            break
    if found and len(found) < want:
        # few survive even at the densest: the feasible grasps are a narrow set, so look
        # next to the ones found (finer rolls and depths) rather than everywhere again
        refined = refine_grasps(assembly, part, robot, cfg, found, keep, want, config.refine_budget)
        counts["refined"] = len(refined)
        for g in refined:
            if len(found) < config.max_grasps:
                found.append(replace(g, id=len(found)))
    counts["kept"] = len(found)
    return found, counts


def refine_grasps(
    assembly: Assembly,
    part: str,
    robot: Robot,
    config: GraspConfig,
    seeds: list[Grasp],
    keep: Callable[[Grasp, float], bool] | None,
    want: int,
    budget: int,
) -> list[Grasp]:
    """New grasps next to ``seeds`` (their contacts kept): each turned about its closing
    axis through the contacts' midpoint by ±½ and ±¼ of ``config``'s roll step, and moved
    along its approach by ±½ of the depth step, each through the finger-room and ``keep``
    checks of :func:`sample_grasps`. The grasps found are refined in turn, at half the
    steps, until ``len(seeds) + found`` reaches ``want``, nothing new survives, or
    ``budget`` options have been checked. Deterministic; no pose is returned twice or
    equals a seed's (to 1 µm)."""
    hi_ap = robot.spec.gripper.aperture_range_m[1]
    pad_w, pad_l = robot.spec.gripper.finger_pad_m
    dense, checker, part_group = _finger_room(assembly, part, config.seed)
    identity = np.eye(4)[None]
    max_depth = max_contact_depth_m(robot)
    roll_step = 2 * np.pi / config.rolls
    depth_step = max_depth / max(1, config.depths - 1)
    seen = {np.round(g.T_part_tcp, 6).tobytes() for g in seeds}
    out: list[Grasp] = []
    spent = 0
    frontier = list(seeds)
    while frontier and len(seeds) + len(out) < want and spent < budget:
        found_now: list[Grasp] = []
        for g in frontier:
            T0 = g.T_part_tcp
            y, z0 = T0[:3, 1], T0[:3, 2]
            centre = 0.5 * (g.contacts_m[0] + g.contacts_m[1])
            depth0 = float((centre - T0[:3, 3]) @ z0)
            # turned about the closing axis through the contacts' midpoint
            turns = screw_poses(centre, y, 0.0, np.array([0.5, -0.5, 0.25, -0.25]) * roll_step)
            poses = list(turns @ T0)
            for shift in (0.5, -0.5):
                depth = depth0 + shift * depth_step
                if depth_step > 0 and -1e-9 <= depth <= max_depth + 1e-9:
                    poses.append(make_pose(T0[:3, :3], centre - depth * z0))
            fresh = []
            for T in poses:
                key = np.round(T, 6).tobytes()
                if key not in seen:
                    seen.add(key)
                    fresh.append(T)
            if not fresh:
                continue
            ap_release = config.openings(g.width_m, hi_ap)[1]  # type: ignore[index]
            room = checker.gripper_sweep(robot, np.array(fresh), ap_release, part_group, identity)
            for r, T in enumerate(fresh):
                if spent >= budget or len(seeds) + len(out) >= want:
                    break
                spent += 1
                if room.collides(r):
                    continue
                grasp = Grasp(
                    -1, part, T, g.width_m, g.contacts_m, np.zeros((0, 3)), g.antipodality
                )
                if keep is not None and not keep(grasp, ap_release):
                    continue
                out.append(_with_pad_points(grasp, -1, dense, pad_w, pad_l))
                found_now.append(grasp)
        frontier = found_now
        roll_step /= 2
        depth_step /= 2
    return out


def max_contact_depth_m(robot: Robot) -> float:
    """The deepest contact along the finger pad (m from its centre): 2 mm from the tip."""
    return max(0.0, robot.spec.gripper.finger_pad_m[1] / 2 - 2e-3)


def _finger_room(
    assembly: Assembly, part: str, seed: int
) -> tuple[NDArray, CollisionChecker, BodyGroup]:
    """What the finger-room check of one part needs: dense surface samples (for the
    points under the pads), a checker without buffers (the fingers may touch the part)
    and the part alone as a group."""
    P = assembly.part(part)
    dense, _ = face_samples(P.mesh, 6000, seed + 1)
    return dense, CollisionChecker({}), BodyGroup([part], ["part"], [P.collision_geometry])


#: rejections decided per contact pair, before any grasp option is built
PAIR_REJECTIONS = ("not antipodal", "width out of range", "finger on the grasp line")


def _options_evaluated(counts: dict[str, int]) -> int:
    """Grasp options a sampling round checked (rejected after the pair filters, or kept)."""
    return sum(v for k, v in counts.items() if k not in PAIR_REJECTIONS)


#: (id of the robot, depths) -> (the robot, weakly, its finger material)
_FINGER_MATERIAL: dict[tuple[int, tuple[float, ...]], tuple[weakref.ref, NDArray[np.float64]]] = {}


def finger_material_m(robot: Robot, depths: NDArray, step_m: float = 2.5e-4) -> NDArray:
    """Where each finger is solid on the closing axis: ``[depth, side, (start, end)]``, the
    first stretch of finger material crossed going outward along y from the TCP's centre
    line at contact depth ``z = depth`` (side 0: −y, side 1: +y), as distances beyond the
    jaw's half-opening (the pad face is at about 0; at any aperture ``a`` the stretch is
    ``a/2 + start … a/2 + end`` from the centre line, each finger opening by half the
    aperture); ``inf`` where none is found. Probed to ``step_m`` with a point against the
    finger geometries that Coal treats as solids (primitives and convex shapes; a triangle
    mesh is only a surface, so it shows no material and prunes nothing)."""
    key = (id(robot), tuple(float(d) for d in depths))
    cached = _FINGER_MATERIAL.get(key)
    if cached is not None and cached[0]() is robot:  # (an id can be reused after a robot)
        return cached[1]
    aperture = float(np.mean(robot.spec.gripper.aperture_range_m))
    fingers = [
        (g, T)
        for i, g, T in robot.gripper_geometry_in_tcp(aperture)
        if robot.body_classes[i] == "finger" and not isinstance(g, coal.BVHModelBase)
    ]
    checker = CollisionChecker({})
    probe = coal.Sphere(1e-6)
    ys = np.arange(0.0, robot.spec.gripper.aperture_range_m[1] / 2 + 0.05, step_m)
    out = np.full((len(depths), 2, 2), np.inf)
    for j, depth in enumerate(depths):
        for side, sign in enumerate((-1.0, 1.0)):
            inside = np.array(
                [
                    any(
                        checker.collide(probe, make_pose(np.eye(3), [0.0, sign * y, depth]), g, T)
                        for g, T in fingers
                    )
                    for y in ys
                ],
                bool,
            )
            if not inside.any():
                continue
            k0 = int(np.argmax(inside))
            rest = ~inside[k0:]
            k1 = k0 + int(np.argmax(rest)) if rest.any() else len(ys) - 1
            out[j, side] = (ys[k0] - aperture / 2, ys[k1 - 1] - aperture / 2)
    _FINGER_MATERIAL[key] = (weakref.ref(robot), out)
    return out


def sample_grasps(
    assembly: Assembly,
    part: str,
    robot: Robot,
    config: GraspConfig,
    keep: Callable[[Grasp, float], bool] | None = None,
    stats: dict[str, int] | None = None,
    axis: tuple[NDArray, NDArray] | None = None,
    budget: int | None = None,
    obstacles: LineObstacles | None = None,
) -> list[Grasp]:
    """Antipodal candidates of one part for ``robot``'s gripper, ranked and capped.

    ``keep(grasp, aperture)`` is an optional cheap filter (e.g. the gripper alone against
    the table and the parts that must already be assembled). The survivors are taken
    round-robin over contact pairs (best antipodality first) so that the cap keeps many
    distinct pairs, and within a pair the rolls in a spread order.

    With ``axis`` (a point and the direction the part leaves along, e.g. a screw's), the
    grasps that can turn it come first: for every pair across the axis (its centre within
    3 mm of it across the jaw), the jaw closing normal to it, the TCP moved onto the axis
    within the pads' plane and the approach along it (towards the part).

    ``obstacles`` are what ``keep`` checks the gripper against, for the grasp-line test
    (a finger that enters one on the grasp line is not checked further).

    With ``budget``, no grasp option is checked once that many have been (the gripper
    against the part, then ``keep``), in the round-robin's order: the same options are
    checked on every machine.
    """
    P = assembly.part(part)
    mesh = P.mesh
    counts = stats if stats is not None else {}
    pts, normals = face_samples(mesh, config.surface_points, config.seed)
    pairs = _antipodal_pairs(P, pts, normals, robot.spec.gripper.aperture_range_m, config, counts)
    pad_w, pad_l = robot.spec.gripper.finger_pad_m
    dense, checker, part_group = _finger_room(assembly, part, config.seed)
    identity = np.eye(4)[None]
    # roll order 0, 3, 6, 9, 2, ...: successive picks spread around the finger axis
    rolls = sorted(range(config.rolls), key=lambda k: ((k * 3) % config.rolls, k))
    # depth: contacts at the pad centre, or near the fingertips (shallow, for small
    # features such as a peg's head above the parts around it)
    depths = np.linspace(0.0, max_contact_depth_m(robot), max(1, config.depths))

    # a finger stretch that meets the part on the grasp line (past p along its outward
    # normal, past q along the ray), or enters what the gripper must clear at the goal,
    # collides at every roll: such depths are not tried
    material = finger_material_m(robot, depths)
    clearance = np.full(len(pts), np.inf)
    used = np.unique(np.array([pair[2] for pair in pairs], dtype=np.int64))
    clearance[used] = _outward_clearance(mesh, pts[used], normals[used])
    p_side = np.array([pair[4] for pair in pairs]).reshape(-1, 3)
    out_dir = np.array([normals[pair[2]] for pair in pairs]).reshape(-1, 3)
    # each pair's rays: from p outward (k), from q onward (len(pairs) + k)
    origins = np.vstack([p_side, np.array([pair[5] for pair in pairs]).reshape(-1, 3)])
    obstacle_hits = (obstacles or LineObstacles()).crossings(
        origins, np.vstack([out_dir, -out_dir])
    )
    tol = 5e-4

    hi_ap = robot.spec.gripper.aperture_range_m[1]

    def release_of(width: float) -> float:
        """The jaw opening at release of a pair ``width`` apart (in range: see the pairs)."""
        return config.openings(width, hi_ap)[1]  # type: ignore[index]

    def line_blocked(k: int, width: float, ray: int, beyond_q: float) -> NDArray[np.bool_]:
        """Per contact depth: does a finger of pair ``k``, open at the release width, meet
        the part or an obstacle on the grasp line?"""
        pad = (release_of(width) - width) / 2  # the pad face's distance past the contact
        blocked = np.zeros(len(depths), bool)
        for side, first in ((0, clearance[ray]), (1, beyond_q)):
            lo = pad + material[:, side, 0] + tol
            hi = pad + material[:, side, 1] - tol
            # the finger's stretch (lo, hi) meets a surface crossing or a box's stretch
            for t_in, t_out in [(first, first), *obstacle_hits[side * len(pairs) + k]]:
                blocked |= (t_in < hi) & (t_out > lo) & (lo < hi)
        return blocked

    work = [0]  # grasp options checked so far (all pairs)

    def options(
        k: int, width: float, p: NDArray, q: NDArray, quality: float, ray: int, beyond_q: float
    ):
        """The pair's surviving grasps, lazily, in roll/depth order."""
        blocked = line_blocked(k, width, ray, beyond_q)
        y = (q - p) / width
        centre = 0.5 * (p + q)
        helper = np.array([1.0, 0.0, 0.0]) if abs(y[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = np.cross(y, helper)
        u /= np.linalg.norm(u)
        w = np.cross(y, u)
        ap_release = release_of(width)
        for depth, on_line in zip(depths, blocked, strict=True):
            if on_line:
                counts["finger on the grasp line"] = (
                    counts.get("finger on the grasp line", 0) + config.rolls
                )
                continue
            poses = []
            for k in rolls:
                a = 2 * np.pi * k / config.rolls
                z = np.cos(a) * u + np.sin(a) * w
                poses.append(make_pose(np.column_stack([np.cross(y, z), y, z]), centre - depth * z))
            # finger room: the gripper alone, open at the release width, clears the part
            # (at the grasp width only the pads touch it; the hand is the same): the broad
            # phase of every roll at once, each roll's narrow phase when it comes up
            room = checker.gripper_sweep(robot, np.array(poses), ap_release, part_group, identity)
            for r, T in enumerate(poses):
                if budget is not None and work[0] >= budget:
                    counts["budget_stopped"] = 1
                    return
                work[0] += 1
                if room.collides(r):
                    counts["no finger room"] = counts.get("no finger room", 0) + 1
                    continue
                grasp = Grasp(-1, part, T, width, np.vstack([p, q]), np.zeros((0, 3)), quality)
                if keep is not None and not keep(grasp, ap_release):
                    counts["gripper collides at the goal"] = (
                        counts.get("gripper collides at the goal", 0) + 1
                    )
                    continue
                yield grasp

    def on_axis(width: float, p: NDArray, q: NDArray, quality: float):
        """The pair's grasp that turns the part about ``axis``, if it has one."""
        point, d = axis  # type: ignore[misc]
        y = (q - p) / width
        if abs(float(y @ d)) > np.sin(np.radians(2.0)):
            return
        z = -np.asarray(d, float)
        x = np.cross(y, z)
        centre = 0.5 * (p + q)
        # slide the pads along their faces (normal to y) until the TCP is on the axis
        off = centre - point - float((centre - point) @ d) * d
        shift = off - float(off @ y) * y
        if float(np.linalg.norm(off - shift)) > 3e-3 or float(np.linalg.norm(shift)) > 5e-3:
            return  # the pair is not across the axis, or too far off it
        ap_release = release_of(width)
        for depth in depths:
            T = make_pose(np.column_stack([x, y, z]), centre - shift - depth * z)
            if checker.gripper_vs_bodies(robot, T, ap_release, part_group, identity):
                continue
            grasp = Grasp(-1, part, T, width, np.vstack([p, q]) - shift, np.zeros((0, 3)), quality)
            if keep is None or keep(grasp, ap_release):
                yield grasp

    # round-robin over the pairs (best first): the r-th survivor of every pair, then the
    # (r+1)-th, ... until the cap; candidates beyond the cap are never evaluated
    live = [
        options(k, width, p, q, quality, r, bq)
        for k, (_, _, r, width, p, q, quality, bq) in enumerate(pairs)
    ]
    chosen = _round_robin(live, config.max_grasps)
    if axis is not None:
        turning = _round_robin(
            [on_axis(width, p, q, quality) for _, _, _, width, p, q, quality, _ in pairs],
            config.max_grasps // 2,
        )
        counts["on the axis"] = len(turning)
        chosen = (turning + chosen)[: config.max_grasps]
    out = [_with_pad_points(g, gid, dense, pad_w, pad_l) for gid, g in enumerate(chosen)]
    counts["kept"] = len(out)
    return out


def _antipodal_pairs(
    P: Any,
    pts: NDArray,
    normals: NDArray,
    aperture_range_m: tuple[float, float],
    config: GraspConfig,
    counts: dict[str, int],
) -> list[tuple[Any, ...]]:
    """Contact pairs (p, q) across the part, antipodal and within the gripper's range,
    best first: (-antipodality, distance of the centre to the CoM, ray, width, p, q,
    antipodality, distance past q to the part's next surface along the ray)."""
    mesh = P.mesh
    lo_ap, hi_ap = aperture_range_m
    origins = pts - 1e-6 * normals
    hits, ray_idx, tri = mesh.ray.intersects_location(origins, -normals, multiple_hits=True)
    # where each inward ray leaves the solid: the 1st, 3rd, 5th surface crossing (the
    # 1st is the far side of a wall; later ones reach across holes, e.g. a tube's diameter)
    along: dict[int, list[tuple[float, NDArray, int]]] = {}
    for h, r, t in zip(hits, ray_idx, tri, strict=True):
        d = float(np.linalg.norm(h - pts[r]))
        if d >= 1e-4:
            along.setdefault(int(r), []).append((d, h, int(t)))
    pairs = []
    for r in sorted(along):
        crossings = sorted(along[r], key=lambda x: x[0])
        for k in range(0, min(6, len(crossings)), 2):
            d_q, q, t = crossings[k]
            # how far past q the ray meets the part again (where q's finger would be)
            beyond_q = crossings[k + 1][0] - d_q if k + 1 < len(crossings) else np.inf
            p, n_p = pts[r], normals[r]
            quality = -float(n_p @ mesh.face_normals[t])
            width = float(np.linalg.norm(q - p))
            if quality < config.antipodal_threshold:
                counts["not antipodal"] = counts.get("not antipodal", 0) + 1
                continue
            if config.openings(width, hi_ap) is None or width < max(lo_ap, 2e-3):
                counts["width out of range"] = counts.get("width out of range", 0) + 1
                continue
            dist_com = float(np.linalg.norm(0.5 * (p + q) - P.mass.com_m))
            pairs.append(
                (-round(quality, 2), round(dist_com, 4), r, width, p, q, quality, beyond_q)
            )
    pairs.sort(key=lambda x: x[:3])
    return pairs


def _outward_clearance(mesh: Any, pts: NDArray, normals: NDArray) -> NDArray:
    """Distance (m) from each surface sample along its outward normal to where that ray
    first meets the part again (``inf`` if never)."""
    out = np.full(len(pts), np.inf)
    if len(pts) == 0:
        return out
    hits, ray_idx, _ = mesh.ray.intersects_location(
        pts + 1e-6 * normals, normals, multiple_hits=True
    )
    for h, r in zip(hits, ray_idx, strict=True):
        d = float(np.linalg.norm(h - pts[r]))
        if 1e-4 <= d < out[r]:
            out[r] = d
    return out


def _round_robin(live: list[Iterator[Grasp]], cap: int) -> list[Grasp]:
    """The first item of every iterator, then the second, ... until ``cap`` items."""
    chosen: list[Grasp] = []
    while live and len(chosen) < cap:
        still = []
        for gen in live:
            if len(chosen) >= cap:
                break
            g = next(gen, None)
            if g is not None:
                chosen.append(g)
                still.append(gen)
        live = still
    return chosen


def _with_pad_points(g: Grasp, gid: int, dense: NDArray, pad_w: float, pad_l: float) -> Grasp:
    """The grasp numbered ``gid``, with the dense surface samples under its finger pads."""
    local = (dense - g.T_part_tcp[:3, 3]) @ g.T_part_tcp[:3, :3]
    on_pads = (
        (np.abs(local[:, 0]) <= pad_w / 2)
        & (np.abs(local[:, 2]) <= pad_l / 2)
        & (np.abs(local[:, 1]) >= g.width_m / 2 - 1e-3)
    )
    return Grasp(
        gid, g.part, g.T_part_tcp, g.width_m, g.contacts_m, dense[on_pads][:64], g.antipodality
    )
