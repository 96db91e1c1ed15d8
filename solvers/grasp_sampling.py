"""Grasp candidates of a part (Alg. 2, sampling): antipodal point pairs found by casting a
ray from surface samples along the inward normal, several rolls about the finger axis and
contact depths along the finger, widths within the gripper's range, finger room checked with
the gripper alone; ranked, taken round-robin over the pairs, capped. Where few survive,
:func:`sample_until` samples again along :data:`SAMPLING_LADDER` (more surface points, rolls
and depths).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from assemblyopt.assembly import Assembly
from assemblyopt.collision import BodyGroup, CollisionChecker
from assemblyopt.contacts import face_samples
from assemblyopt.geometry import make_pose
from assemblyopt.grasp import Grasp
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
    #: jaw opening for the checks while holding: width × (1 + grasp_margin)
    grasp_margin: float = 0.05
    #: jaw opening at release and retract: width × (1 + release_margin)
    release_margin: float = 0.10
    path_step_m: float = 5e-3
    path_step_rad: float = 0.05
    retract_m: float = 0.05
    max_joint_step_rad: float = 0.35
    #: grasps per part and role whose every combination is checked for pairs (first first)
    pair_grasps: int = 25
    #: a part pair with no free combination among those: pairs sought among the rest
    pair_extra: int = 5
    seed: int = 0


#: (surface points ×, rolls ×, depths) of each denser round of :func:`sample_until`
SAMPLING_LADDER: tuple[tuple[int, int, int], ...] = ((1, 1, 2), (4, 1, 2), (4, 2, 3))


def sample_until(
    assembly: Assembly,
    part: str,
    robot: Robot,
    config: GraspConfig,
    keep: Callable[[Grasp, float], bool] | None = None,
    axis: tuple[NDArray, NDArray] | None = None,
) -> tuple[list[Grasp], dict[str, int]]:
    """:func:`sample_grasps`, denser round after round of :data:`SAMPLING_LADDER` until at
    least ``min(min_candidates, max_grasps)`` candidates are found. Every round's new
    candidates are added after the earlier ones (the first round's come first, so a denser
    round never loses one), up to ``max_grasps``. Returns (candidates, the rejection counts
    of the last round and its settings)."""
    want = min(config.min_candidates, config.max_grasps)
    found: list[Grasp] = []
    seen: set[bytes] = set()  # the TCP poses found so far (rounded to 1 µm)
    counts: dict[str, int] = {}
    spent, last = 0, None
    for level, (points, rolls, depths) in enumerate(SAMPLING_LADDER):
        cfg = replace(
            config,
            surface_points=points * config.surface_points,
            rolls=rolls * config.rolls,
            depths=max(depths, config.depths),
        )
        if last is not None:  # the work of this round, scaled from the last one's
            prev_cfg, prev_work = last
            scale = (cfg.surface_points * cfg.rolls * cfg.depths) / (
                prev_cfg.surface_points * prev_cfg.rolls * prev_cfg.depths
            )
            if spent + scale * prev_work > config.sampling_budget:
                counts["budget_stopped_round"] = level
                break
        counts = {}
        new = sample_grasps(assembly, part, robot, cfg, keep, counts, axis)
        work = _options_evaluated(counts)
        spent += work
        last = (cfg, work)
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
    counts["kept"] = len(found)
    return found, counts


def _options_evaluated(counts: dict[str, int]) -> int:
    """Grasp options a sampling round checked (rejected after the pair filters, or kept)."""
    return sum(v for k, v in counts.items() if k not in ("not antipodal", "width out of range"))


def sample_grasps(
    assembly: Assembly,
    part: str,
    robot: Robot,
    config: GraspConfig,
    keep: Callable[[Grasp, float], bool] | None = None,
    stats: dict[str, int] | None = None,
    axis: tuple[NDArray, NDArray] | None = None,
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
    """
    P = assembly.part(part)
    mesh = P.mesh
    counts = stats if stats is not None else {}
    pts, normals = face_samples(mesh, config.surface_points, config.seed)
    pairs = _antipodal_pairs(P, pts, normals, robot.spec.gripper.aperture_range_m, config, counts)
    pad_w, pad_l = robot.spec.gripper.finger_pad_m
    dense, _ = face_samples(mesh, 6000, config.seed + 1)
    checker = CollisionChecker({})  # the grasped part itself: no buffer, fingers may touch
    part_group = BodyGroup([part], ["part"], [P.collision_geometry])
    identity = np.eye(4)[None]
    # roll order 0, 3, 6, 9, 2, ...: successive picks spread around the finger axis
    rolls = sorted(range(config.rolls), key=lambda k: ((k * 3) % config.rolls, k))
    # depth: contacts at the pad centre, or near the fingertips (shallow, for small
    # features such as a peg's head above the parts around it)
    depths = np.linspace(0.0, max(0.0, pad_l / 2 - 2e-3), max(1, config.depths))

    def options(width: float, p: NDArray, q: NDArray, quality: float):
        """The pair's surviving grasps, lazily, in roll/depth order."""
        y = (q - p) / width
        centre = 0.5 * (p + q)
        helper = np.array([1.0, 0.0, 0.0]) if abs(y[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = np.cross(y, helper)
        u /= np.linalg.norm(u)
        w = np.cross(y, u)
        ap_release = width * (1 + config.release_margin)
        for depth in depths:
            for k in rolls:
                a = 2 * np.pi * k / config.rolls
                z = np.cos(a) * u + np.sin(a) * w
                R = np.column_stack([np.cross(y, z), y, z])
                T = make_pose(R, centre - depth * z)
                # finger room: the gripper alone, open at the release width, clears the
                # part (at the grasp width only the pads touch it; the hand is the same)
                if checker.gripper_vs_bodies(robot, T, ap_release, part_group, identity):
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
        for depth in depths:
            T = make_pose(np.column_stack([x, y, z]), centre - shift - depth * z)
            if checker.gripper_vs_bodies(
                robot, T, width * (1 + config.release_margin), part_group, identity
            ):
                continue
            grasp = Grasp(-1, part, T, width, np.vstack([p, q]) - shift, np.zeros((0, 3)), quality)
            if keep is None or keep(grasp, width * (1 + config.release_margin)):
                yield grasp

    # round-robin over the pairs (best first): the r-th survivor of every pair, then the
    # (r+1)-th, ... until the cap; candidates beyond the cap are never evaluated
    live = [options(width, p, q, quality) for _, _, _, width, p, q, quality in pairs]
    chosen = _round_robin(live, config.max_grasps)
    if axis is not None:
        turning = _round_robin(
            [on_axis(width, p, q, quality) for _, _, _, width, p, q, quality in pairs],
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
    antipodality)."""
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
        for _, q, t in crossings[0:6:2]:
            p, n_p = pts[r], normals[r]
            quality = -float(n_p @ mesh.face_normals[t])
            width = float(np.linalg.norm(q - p))
            if quality < config.antipodal_threshold:
                counts["not antipodal"] = counts.get("not antipodal", 0) + 1
                continue
            if width * (1 + config.release_margin) > hi_ap or width < max(lo_ap, 2e-3):
                counts["width out of range"] = counts.get("width out of range", 0) + 1
                continue
            dist_com = float(np.linalg.norm(0.5 * (p + q) - P.mass.com_m))
            pairs.append((-round(quality, 2), round(dist_com, 4), r, width, p, q, quality))
    pairs.sort(key=lambda x: x[:3])
    return pairs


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
