"""Disassembly paths for one part: straight escapes first, then compliant multi-segment pushes.

Contact tolerance works the way physics-based planners treat touching CAD faces: for each
pair, the allowed penetration is its initial penetration plus ``penetration_eps_m``.
Penetration is measured exactly with signed distances (libigl) of dense surface samples
of each part against the other part, in both directions, at every pose along the motion
(steps ≤ ``step_m``). Sliding along a mating face keeps the depth at zero; moving into a
neighbour raises it and is rejected. The table (z = 0 plane) is an obstacle too.

A part is free once it is ``clearance_m`` from every remaining part (Coal distance).
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import coal
import numpy as np
from numpy.typing import NDArray

from assemblyopt.assembly import Assembly
from assemblyopt.coal_utils import to_coal
from assemblyopt.contacts import pitch_estimate, revolution_axis, screw_axis, surface_samples
from assemblyopt.geometry import Mat4, make_pose, screw_poses
from assemblyopt.precedence import DisassemblyPath, Screw
from assemblyopt.sdf import MeshSDF

GROUND = "<ground>"


@dataclass(frozen=True)
class DisassemblyConfig:
    """Parameters of the disassembly search (metres, seconds)."""

    step_m: float = 5e-4
    clearance_m: float = 5e-3
    penetration_eps_m: float = 2e-4
    samples_per_part: int = 3000
    #: how far a push may go before giving up; default: the assembly's diagonal + clearance
    max_travel_m: float | None = None
    #: work budget per part and obstacle set, in pushes (straight and compliant): a
    #: deterministic bound, unlike wall seconds, so results do not depend on the machine
    max_pushes: int = 500
    compliant: bool = True
    compliant_max_segments: int = 3
    compliant_min_segment_m: float = 1e-3
    #: screw (helical) motions for a part no straight push frees, before the compliant
    #: search: about axes fitted to its contacts, pitch from the thread flanks, then from
    #: a geometric grid of pitches (metres per turn) between these, ``pitch_ratio`` apart
    helical: bool = True
    pitch_range_m: tuple[float, float] = (5e-4, 3e-2)
    pitch_ratio: float = 1.1
    #: grid pitches tried: within this log-ratio of the flanks' estimate (ln 2: ×/÷ 2)
    pitch_window: float = 0.6931
    max_turns: float = 8.0
    ground: bool = True
    seed: int = 0


@dataclass(frozen=True)
class Violation:
    """First pose at which a motion penetrates an obstacle too deeply."""

    index: int
    obstacle: str
    depth_m: float
    #: outward normal of the obstacle at the deepest point (assembly frame)
    normal: NDArray[np.float64]


@dataclass(frozen=True)
class ScrewSearch:
    """A screw search (:meth:`DisassemblyPlanner._helical`) that found no way out: among
    which obstacles, the blockers it recorded and the pushes it spent. A later call among
    the same obstacles skips the search with the same outcome (the search is deterministic
    and outside the push budget's checks)."""

    obstacles: tuple[str, ...]
    blockers: dict[str, list[str]]
    pushes: int


@dataclass
class PartResult:
    """Outcome of planning one part: its path, or what blocked each direction."""

    part: str
    path: DisassemblyPath | None
    blockers: dict[str, list[str]] = field(default_factory=dict)  # direction label -> obstacles
    directions_tried: int = 0
    compliant_used: bool = False
    seconds: float = 0.0
    #: the screw search that found nothing, to hand to a later call (``known_screw``)
    screw_search: ScrewSearch | None = None

    @property
    def success(self) -> bool:
        return self.path is not None


def _translation(p: NDArray) -> Mat4:
    return make_pose(translation=p)


class DisassemblyPlanner:
    """Plans how each part leaves a set of remaining parts (assembly frame, parts static)."""

    def __init__(self, assembly: Assembly, config: DisassemblyConfig | None = None) -> None:
        self.assembly = assembly
        self.config = config or DisassemblyConfig()
        c = self.config
        self._samples = {
            pid: surface_samples(assembly.part(pid).mesh, c.samples_per_part, c.seed + k)
            for k, pid in enumerate(assembly.part_ids)
        }
        self._d0: dict[tuple[str, str], float] = {}
        diag = float(np.linalg.norm(assembly.extent_m))
        self.max_travel_m = c.max_travel_m or diag + 2 * c.clearance_m
        #: pushes made by the current :meth:`plan` call (the budget is ``max_pushes``)
        self._pushes = 0

    # --- penetration ---------------------------------------------------------------

    def initial_penetration(self, a: str, b: str) -> float:
        """Penetration depth (≥ 0) between two parts at their assembled poses."""
        key = (a, b) if a <= b else (b, a)
        if key not in self._d0:
            if b == GROUND or a == GROUND:
                part = b if a == GROUND else a
                depth = max(0.0, -float(self._samples[part][:, 2].min()))
            else:
                A, B = self.assembly.part(a), self.assembly.part(b)
                d_ab = B.sdf(self._samples[a]).min()
                d_ba = A.sdf(self._samples[b]).min()
                depth = max(0.0, -float(min(d_ab, d_ba)))
            self._d0[key] = depth
        return self._d0[key]

    def first_violation(
        self,
        part: str,
        poses: NDArray[np.float64],
        obstacles: Iterable[str],
        chunk: int = 24,
        stride: int = 1,
    ) -> Violation | None:
        """Earliest pose (index into ``poses``) penetrating an obstacle beyond tolerance;
        ``stride`` > 1 uses every stride-th surface sample only (a coarse search)."""
        obstacles = list(obstacles)
        for start in range(0, len(poses), chunk):
            found = self._violations_in(
                part, poses[start : start + chunk], obstacles, first=True, stride=stride
            )
            if found:
                v = min(found, key=lambda x: (x.index, x.obstacle))
                return Violation(start + v.index, v.obstacle, v.depth_m, v.normal)
        return None

    def colliding_obstacles(
        self, part: str, poses: NDArray[np.float64], obstacles: Iterable[str], chunk: int = 24
    ) -> set[str]:
        """Every obstacle penetrated beyond tolerance anywhere along ``poses``."""
        remaining = set(obstacles)
        hit: set[str] = set()
        for start in range(0, len(poses), chunk):
            if not remaining:
                break
            for v in self._violations_in(
                part, poses[start : start + chunk], sorted(remaining), False
            ):
                hit.add(v.obstacle)
            remaining -= hit
        return hit

    def _violations_in(
        self,
        part: str,
        poses: NDArray[np.float64],
        obstacles: Sequence[str],
        first: bool,
        stride: int = 1,
    ) -> list[Violation]:
        c = self.config
        P = self.assembly.part(part)
        S = self._samples[part][::stride]
        R = poses[:, :3, :3]
        t = poses[:, :3, 3]
        translation_only = bool(np.allclose(R, np.eye(3), atol=1e-12))
        # world AABB swept by the moving part over the chunk (conservative for rotations)
        if translation_only:
            sweep_lo, sweep_hi = P.bounds_m[0] + t.min(0), P.bounds_m[1] + t.max(0)
        else:
            corners = np.array(list(itertools.product(*zip(*P.bounds_m, strict=True))))
            W = np.einsum("kij,nj->kni", R, corners) + t[:, None]
            sweep_lo, sweep_hi = W.min(axis=(0, 1)), W.max(axis=(0, 1))

        def to_world(pts: NDArray) -> NDArray:  # (n,3) part frame -> (K,n,3) world
            if translation_only:
                return pts[None] + t[:, None]
            return np.einsum("kij,nj->kni", R, pts) + t[:, None]

        def to_part(pts: NDArray) -> NDArray:  # (n,3) world -> (K,n,3) moving part frame
            if translation_only:
                return pts[None] - t[:, None]
            return np.einsum("kij,kni->knj", R, pts[None] - t[:, None])

        out: list[Violation] = []
        for ob in obstacles:
            if ob == GROUND:
                continue
            thr = -(self.initial_penetration(part, ob) + c.penetration_eps_m)
            Ob = self.assembly.part(ob)
            lo, hi = Ob.bounds_m[0] - thr, Ob.bounds_m[1] + thr  # deeper than |thr|: bounds shrunk
            if np.any(sweep_lo > hi) or np.any(lo > sweep_hi):
                continue
            # samples of the moving part inside the obstacle
            span_lo, span_hi = lo - t.max(0), hi - t.min(0)  # part-frame box that can reach O
            Sp = S[np.all((span_lo < S) & (span_hi > S), axis=1)] if translation_only else S
            best = _first_deep(Ob.sdf, to_world(Sp), lo, hi, thr) if len(Sp) else None
            # samples of the obstacle inside the moving part (in the part's moved frame)
            So = self._samples[ob][::stride]
            So = So[np.all((So > sweep_lo - thr) & (So < sweep_hi + thr), axis=1)]
            if len(So):
                lo_p, hi_p = P.bounds_m[0] - thr, P.bounds_m[1] + thr
                rev = _first_deep(P.sdf, to_part(So), lo_p, hi_p, thr)
                if rev is not None and (best is None or rev[0] < best[0]):
                    # the part's outward normal, in the world, points at the obstacle
                    best = (rev[0], rev[1], -(R[rev[0]] @ rev[2]))
            if best is not None:
                out.append(Violation(best[0], ob, best[1], best[2]))
        if c.ground and GROUND in obstacles:
            thr = -(self.initial_penetration(part, GROUND) + c.penetration_eps_m)
            zmin = P.bounds_m[0][2] + t[:, 2] if translation_only else to_world(S)[:, :, 2].min(1)
            bad = zmin < thr
            if bad.any():
                k = int(np.nonzero(bad)[0][0])
                # refine with the samples (the AABB bottom may be lower than the mesh's)
                z = to_world(S[S[:, 2] < P.bounds_m[0][2] + 0.01])[:, :, 2].min(1)
                bad = z < thr
                if bad.any():
                    k = int(np.nonzero(bad)[0][0])
                    out.append(Violation(k, GROUND, float(-z[k]), np.array([0.0, 0.0, 1.0])))
        if first and out:
            k_min = min(v.index for v in out)
            out = [v for v in out if v.index == k_min]
        return out

    # --- freedom -------------------------------------------------------------------

    def is_free(self, part: str, T: Mat4, obstacles: Iterable[str]) -> bool:
        """True if the part at ``T`` is at least ``clearance_m`` from every obstacle part."""
        c = self.config
        P = self.assembly.part(part)
        corners = np.array(list(itertools.product(*zip(*P.bounds_m, strict=True))))
        pts = corners @ T[:3, :3].T + T[:3, 3]
        lo, hi = pts.min(0), pts.max(0)
        identity = coal.Transform3s()
        Tc = to_coal(T)
        for ob in obstacles:
            if ob == GROUND:
                continue
            Ob = self.assembly.part(ob)
            gap = np.maximum(Ob.bounds_m[0] - hi, lo - Ob.bounds_m[1])
            if np.max(gap) >= c.clearance_m:
                continue
            req, res = coal.DistanceRequest(), coal.DistanceResult()
            d = coal.distance(P.collision_geometry, Tc, Ob.collision_geometry, identity, req, res)
            if d < c.clearance_m:
                return False
        return True

    # --- pushes --------------------------------------------------------------------

    def candidate_directions(self, part: str, obstacles: Iterable[str]) -> list[NDArray]:
        """±x, ±y, ±z of the assembly's own frame (its mesh files' axes, turned with it
        when it is planned in another resting orientation), ±z of the table when that
        differs, then mating directions of the part's contacts with ``obstacles``.

        Per contact: the mean normal of each large planar patch (normals within 10° of one
        another, ≥ 10 % of the points), ±axis where the normals all lie in a plane
        (prismatic slides, pins in through holes), and ±axis of a cylindrical or conical
        surface among the contact's faces (:func:`revolution_axis`: a tilted or tapered
        tenon in a blind bore). Over all contacts: ±the direction along which every
        contact face allows sliding, if there is one.
        """
        R_planned_source = self.assembly.orientation.T_planned_source[:3, :3]
        dirs: list[NDArray] = [
            R_planned_source @ np.array(v, float)
            for v in ((0, 0, 1), (0, 0, -1), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0))
        ]

        def add(d: NDArray) -> None:
            d = d / np.linalg.norm(d)
            if all(float(d @ e) < 0.995 for e in dirs):
                dirs.append(d)

        add(np.array([0.0, 0.0, 1.0]))  # straight up off the table
        add(np.array([0.0, 0.0, -1.0]))

        normals: list[NDArray] = []
        for ob in sorted(set(obstacles) - {GROUND}):
            contact = self.assembly.contacts.between(part, ob)
            if contact is None or len(contact.normals) == 0:
                continue
            N = np.asarray(contact.normals, float)
            left = np.ones(len(N), bool)
            while left.any():  # greedy clustering, largest patch first
                seed = N[left][np.argmax((N[left] @ N[left].T > np.cos(np.radians(10))).sum(1))]
                members = left & (N @ seed > np.cos(np.radians(10)))
                if members.sum() < max(3, 0.1 * len(N)):
                    break
                add(-N[members].mean(axis=0))  # away from the neighbour
                left &= ~members
            if len(N) >= 6:
                _, sv, Vt = np.linalg.svd(N, full_matrices=False)
                if sv[1] > 0.3 * sv[0] and sv[2] < 0.1 * sv[0]:  # normals fan out in a plane
                    add(Vt[-1])  # (a prism's or a pin's faces all slide along it)
                    add(-Vt[-1])
            axis = revolution_axis(N, seed=self.config.seed)  # cylinders and cones
            if axis is not None:
                add(axis)
                add(-axis)
            normals.append(N)
        if len(normals) > 1:  # the direction along which every contact face slides
            N = np.vstack(normals)
            _, sv, Vt = np.linalg.svd(N, full_matrices=False)
            if sv[1] > 0.3 * sv[0] and sv[2] < 0.1 * sv[0]:
                add(Vt[-1])
                add(-Vt[-1])
        return dirs

    def push(
        self,
        part: str,
        start: NDArray,
        direction: NDArray,
        obstacles: Sequence[str],
        limit_m: float,
    ) -> tuple[float, bool, Violation | None]:
        """Move from translation ``start`` along ``direction``: (travel, free, violation)."""
        c = self.config
        self._pushes += 1
        step = c.step_m
        n_max = int(np.ceil(limit_m / step))
        check_every = max(1, round(2e-3 / step))  # freedom check every 2 mm
        k = 0
        chunk = 2  # most blocked pushes fail in the first steps: grow the chunk geometrically
        while k < n_max:
            chunk = min(2 * chunk, 32)
            ks = np.arange(k + 1, min(n_max, k + chunk) + 1)
            poses = np.repeat(np.eye(4)[None], len(ks), axis=0)
            poses[:, :3, 3] = start + np.outer(ks * step, direction)
            v = self.first_violation(part, poses, obstacles, chunk=len(ks))
            last_ok = len(ks) if v is None else v.index
            for idx in range(check_every - 1, last_ok, check_every):
                if self.is_free(part, poses[idx], obstacles):
                    return float(ks[idx] * step), True, None
            if v is not None:
                return float((ks[v.index] - 1) * step), False, v
            k = int(ks[-1])
        return (
            float(n_max * step),
            self.is_free(part, _translation(start + n_max * step * direction), obstacles),
            None,
        )

    def plan(
        self,
        part: str,
        obstacles: Iterable[str],
        known_blockers: dict[str, list[str]] | None = None,
        compliant: bool | None = None,
        known_screw: ScrewSearch | None = None,
    ) -> PartResult:
        """Disassembly path of ``part`` out of ``obstacles`` (+ the ground), or the blockers.

        Straight pushes along every candidate direction are tried and the shortest free
        one wins. ``known_blockers`` (direction label -> obstacles, from an earlier call)
        skips directions whose first blocker is still present: with fewer obstacles a push
        can only get farther, and the same blocker stops it at the same place. If no
        straight push frees the part, a screw (:meth:`_helical`; skipped with the outcome
        of ``known_screw`` when that searched among the same obstacles), then, with
        ``compliant`` (default: the config), a bounded multi-segment search.
        """
        c = self.config
        t0 = time.perf_counter()
        self._pushes = 0
        obs = sorted(set(obstacles) - {part}) + ([GROUND] if c.ground else [])
        present = set(obs)
        dirs = self.candidate_directions(part, obs)
        result = PartResult(part, None)
        best: tuple[float, int] | None = None
        blocked: list[tuple[NDArray, Violation, float]] = []
        for i, d in enumerate(dirs):
            label = _label(d)
            prior = (known_blockers or {}).get(label)
            if prior and prior[0] in present:
                result.blockers[label] = list(prior)
                continue
            if self._pushes >= c.max_pushes:
                break
            limit = self.max_travel_m if best is None else min(self.max_travel_m, best[0])
            travel, free, v = self.push(part, np.zeros(3), d, obs, limit)
            result.directions_tried += 1
            if free:
                if best is None or travel < best[0] - 1e-9:
                    best = (travel, i)
            elif v is not None:
                result.blockers[label] = [v.obstacle]
                blocked.append((d, v, travel))
        path: DisassemblyPath | None = None
        if best is not None:
            d = dirs[best[1]]
            path = DisassemblyPath(
                part,
                (np.eye(4), _translation(best[0] * d)),
                "straight",
                (tuple(float(x) for x in d),),
                tuple(o for o in obs if o != GROUND),
            )
        if path is None and c.helical:
            if known_screw is not None and known_screw.obstacles == tuple(obs):
                result.blockers.update(known_screw.blockers)
                self._pushes += known_screw.pushes  # (the compliant budget sees the same)
                result.screw_search = known_screw
            else:
                pushes, before = self._pushes, set(result.blockers)
                path = self._helical(part, obs, result)
                if path is None:
                    added = {k: v for k, v in result.blockers.items() if k not in before}
                    result.screw_search = ScrewSearch(tuple(obs), added, self._pushes - pushes)
        if path is None and (c.compliant if compliant is None else compliant):
            result.compliant_used = True
            if not blocked:  # all directions known blocked: re-run them for the contact normals
                for d in dirs:
                    travel, free, v = self.push(part, np.zeros(3), d, obs, self.max_travel_m)
                    if v is not None:
                        blocked.append((d, v, travel))
            path = self._compliant(part, obs, dirs, blocked)
        result.seconds = time.perf_counter() - t0
        if path is not None:
            result.path = dataclasses.replace(path, seconds=result.seconds)
        return result

    # --- screws --------------------------------------------------------------------

    def _helical(self, part: str, obs: Sequence[str], result: PartResult) -> DisassemblyPath | None:
        """A screw motion that frees ``part`` from the other parts, or None.

        Axes: :func:`screw_axis` of each contact whose thread flanks give a pitch
        (:func:`pitch_estimate`; a plain pin, bore or cone gives none). Pitches: the grid
        within ``pitch_window`` of that estimate, nearest first, the estimate's hand
        first, each swept over one turn (coarse: 2 mm per pose at the part's largest
        radius, a quarter of the samples) to see whether the thread lets it through. The
        window of such pitches around the first found is narrowed by bisection and its
        (geometric) middle taken, then swept until free with every sample at 1 mm per pose
        (0.5 mm where the part is half as far from the axis). A screw the table alone
        blocks is recorded as a blocker (``<ground>``), not taken. No screw is searched
        about an axis the part slides out along straight (either way), clear of the other
        parts: engaged threads stop a straight push both ways (that one met the table).
        Nor about any axis of a part threaded on two (a turn about one would carry the
        other's thread across its mate).
        """
        c = self.config
        parts_only = [o for o in obs if o != GROUND]
        lines: list[tuple[NDArray, NDArray, float | None, str]] = []
        for ob in parts_only:
            contact = self.assembly.contacts.between(part, ob)
            if contact is None:
                continue
            fit = screw_axis(contact.points_m, contact.normals)
            if fit is None:
                continue
            u, p = fit
            if any(
                abs(float(u @ v)) > np.cos(np.radians(1.0))
                and np.linalg.norm(np.cross(p - q, v)) < 1e-3
                for v, q, _, _ in lines
            ):
                continue
            lines.append((u, p, pitch_estimate(contact.points_m, contact.normals, u, p), ob))
        S = self._samples[part]
        lo, hi = c.pitch_range_m
        grid = lo * c.pitch_ratio ** np.arange(int(np.log(hi / lo) / np.log(c.pitch_ratio)) + 1)
        if sum(guess is not None and abs(guess) >= lo for _, _, guess, _ in lines) > 1:
            # threaded onto two screws on different axes (a table top on its legs): a turn
            # about one would carry the other's thread across its mate, so neither frees it
            return None
        for u, p, guess, mate in lines:
            if guess is None or abs(guess) < lo:  # no thread: a plain pin, bore or cone
                continue
            radius = float(np.linalg.norm(np.cross(S - p, u), axis=1).max()) + 1e-3
            hands = (1.0, -1.0) if guess > 0 else (-1.0, 1.0)
            near = [
                i for i in range(len(grid)) if abs(np.log(grid[i] / abs(guess))) < c.pitch_window
            ]
            order = sorted(near, key=lambda i: abs(np.log(grid[i] / abs(guess))))
            if any(
                self.push(part, np.zeros(3), d, parts_only, self.max_travel_m)[1] for d in (u, -u)
            ):
                continue  # it slides out along the axis, so no thread holds it there
            for d in (u, -u):
                for hand in hands:
                    got = self._screw_pitch(part, p, d, hand, grid, order, obs, radius)
                    if got is None:
                        continue
                    pitch, turned, table = got
                    if table:  # free of the parts, but for the table
                        result.blockers[f"screw {_label(d)}"] = [GROUND]
                        continue
                    angles = np.linspace(0.0, turned, int(np.ceil(turned / np.radians(3.0))) + 1)
                    poses = screw_poses(p, d, pitch, angles)
                    return DisassemblyPath(
                        part,
                        tuple(poses),
                        "helical",
                        (tuple(float(x) for x in d),),
                        tuple(parts_only),
                        screw=Screw(
                            tuple(float(x) for x in p),  # type: ignore[arg-type]
                            tuple(float(x) for x in d),  # type: ignore[arg-type]
                            pitch,
                            float(turned / (2.0 * np.pi)),
                            mate,
                        ),
                    )
        return None

    def _screw_pitch(
        self,
        part: str,
        point: NDArray,
        d: NDArray,
        hand: float,
        grid: NDArray,
        order: Sequence[int],
        obstacles: Sequence[str],
        radius_m: float,
    ) -> tuple[float, float, bool] | None:
        """The pitch of one hand (sign) that frees the part from the other parts along
        ``d``, the angle it turns to be free, and whether the table (in ``obstacles`` as
        ``<ground>``) is in the way; None if no pitch does (see :meth:`_helical`)."""
        coarse, fine = 4.0 * self.config.step_m / radius_m, 2.0 * self.config.step_m / radius_m
        parts = [o for o in obstacles if o != GROUND]

        def frees(pitch: float) -> bool:  # no thread interference over the first turn
            _, free, v = self._screw(part, point, d, hand * pitch, parts, coarse, 4, 1.0)
            return free or v is None

        found = next((i for i in order if frees(float(grid[i]))), None)
        if found is None:
            return None
        if GROUND in obstacles:
            # the table in the way within a quarter turn (a part standing on it, screwed
            # down into it), where the thread still holds it: the window is not refined
            pitch = hand * float(grid[found])
            first = screw_poses(point, d, pitch, fine * np.arange(1, int(np.pi / 2 / fine) + 2))
            v = self.first_violation(part, first, [GROUND])
            if v is not None:
                return pitch, float(v.index * fine), True
        low, high = found, found  # the run of freeing grid pitches
        while low > 0 and frees(float(grid[low - 1])):
            low -= 1
        while high + 1 < len(grid) and frees(float(grid[high + 1])):
            high += 1
        edges = []
        for ok, bad in (
            (float(grid[low]), float(grid[low - 1]) if low else None),
            (float(grid[high]), float(grid[high + 1]) if high + 1 < len(grid) else None),
        ):
            for _ in range(3 if bad is not None else 0):  # bisect the window's edge
                mid = float(np.sqrt(ok * bad))  # type: ignore[operator]
                ok, bad = (mid, bad) if frees(mid) else (ok, mid)
            edges.append(ok)
        for pitch in (hand * float(np.sqrt(edges[0] * edges[1])), hand * float(grid[found])):
            turned, free, v = self._screw(part, point, d, pitch, obstacles, fine)
            if free or (v is not None and v.obstacle == GROUND):
                return pitch, turned, not free
        return None

    def _screw(
        self,
        part: str,
        point: NDArray,
        direction: NDArray,
        pitch_m: float,
        obstacles: Sequence[str],
        step_rad: float,
        stride: int = 1,
        turns: float | None = None,
    ) -> tuple[float, bool, Violation | None]:
        """Turn ``part`` along the screw until an obstacle blocks it, it is free, or it
        has turned ``turns`` (default ``max_turns``): (angle reached, rad; free; what
        blocked it). ``stride``: see :meth:`first_violation`."""
        c = self.config
        self._pushes += 1
        n_max = int(np.ceil((turns or c.max_turns) * 2.0 * np.pi / step_rad))
        check_every = max(1, round(0.3 / step_rad))  # freedom check every 0.3 rad
        k, chunk = 0, 2
        while k < n_max:
            chunk = min(2 * chunk, 32)
            ks = np.arange(k + 1, min(n_max, k + chunk) + 1)
            poses = screw_poses(point, direction, pitch_m, ks * step_rad)
            v = self.first_violation(part, poses, obstacles, chunk=len(ks), stride=stride)
            last_ok = len(ks) if v is None else v.index
            for idx in range(last_ok):
                if ks[idx] % check_every == 0 and self.is_free(part, poses[idx], obstacles):
                    return float(ks[idx] * step_rad), True, None
            if v is not None:
                return float((ks[v.index] - 1) * step_rad), False, v
            k = int(ks[-1])
        return float(n_max * step_rad), False, None

    def _compliant(
        self,
        part: str,
        obs: Sequence[str],
        dirs: list[NDArray],
        blocked: list[tuple[NDArray, Violation, float]],
    ) -> DisassemblyPath | None:
        """Breadth-first search over piecewise-linear pushes that slide along contacts.

        From each reached position, push along every candidate direction and along each
        blocked push projected onto the tangent plane of the contact that stopped it;
        keep segments ≥ ``compliant_min_segment_m``; stop at the first free position.
        """
        c = self.config
        queue: deque[tuple[NDArray, list[NDArray], list[NDArray]]] = deque()
        seen = {(0, 0, 0)}

        def expand(pos: NDArray, verts: list[NDArray], segs: list[NDArray], blocks) -> None:
            options = list(dirs)
            for d, v, _ in blocks:
                n = v.normal / (np.linalg.norm(v.normal) or 1.0)
                t = d - float(d @ n) * n
                if np.linalg.norm(t) > 1e-3:
                    options.append(t / np.linalg.norm(t))
            for d in options:
                if segs and float(d @ segs[-1]) < -0.999:
                    continue  # no immediate reversal
                queue.append((pos, verts, [*segs, d]))

        expand(np.zeros(3), [np.zeros(3)], [], blocked)
        while queue:
            if self._pushes >= c.max_pushes:
                return None
            pos, verts, segs = queue.popleft()
            d = segs[-1]
            travel, free, v = self.push(part, pos, d, obs, self.max_travel_m)
            if travel < c.compliant_min_segment_m and not free:
                continue
            new = pos + travel * d
            if free:
                poses = tuple(_translation(p) for p in [*verts, new])
                return DisassemblyPath(
                    part,
                    poses,
                    "compliant",
                    tuple(tuple(map(float, s)) for s in segs),
                    tuple(o for o in obs if o != GROUND),
                )
            key = tuple(np.round(new / 1e-3).astype(int))
            if key in seen or len(segs) >= c.compliant_max_segments:
                continue
            seen.add(key)
            expand(new, [*verts, new], segs, [(d, v, travel)] if v is not None else [])
        return None


def _first_deep(
    sdf: MeshSDF, X: NDArray, lo: NDArray, hi: NDArray, thr: float
) -> tuple[int, float, NDArray] | None:
    """Earliest pose k at which a point of ``X`` (K, n, 3) lies deeper than ``-thr`` inside
    the mesh: (k, depth, outward normal at the deepest such point of pose k).

    A point is queried where it first enters the box (``lo``, ``hi``), then only at the
    poses where it may have gone deep since its last query: the signed distance is
    1-Lipschitz, so while its distance then, less how far it has moved, stays above
    ``thr`` it cannot be. The answer is that of querying every pose in the box; points
    clear of the surface are queried every few poses, not at each."""
    mask = np.all((lo < X) & (hi > X), axis=2)
    if not mask.any():
        return None
    live = np.nonzero(mask.any(axis=0))[0]
    Xl, Ml = X[:, live], mask[:, live]
    pose_index = np.arange(len(X))[:, None]
    cur = np.argmax(Ml, axis=0)  # each point's next pose to query
    todo = np.arange(len(live))
    earliest = len(X)  # the earliest pose found deep so far
    found: list[tuple[NDArray, NDArray, NDArray]] = []  # (poses, distances, normals)
    while len(todo):
        at = cur[todo]
        sd, _, N = sdf.query(Xl[at, todo])
        deep = sd < thr
        if deep.any():
            found.append((at[deep], sd[deep], N[deep]))
            earliest = min(earliest, int(at[deep].min()))
        # a point found deep needs no later pose; the others, the first later pose (not
        # past the earliest deep one) where the bound no longer rules it out
        t, c, s = todo[~deep], at[~deep], sd[~deep]
        moved = np.linalg.norm(Xl[:, t] - Xl[c, t][None], axis=2)
        need = Ml[:, t] & (pose_index > c) & (pose_index <= earliest) & (s - moved < thr + 1e-12)
        more = need.any(axis=0)
        cur[t[more]] = np.argmax(need[:, more], axis=0)
        todo = t[more]
    if not found:
        return None
    ks = np.concatenate([f[0] for f in found])
    sds = np.concatenate([f[1] for f in found])
    Ns = np.concatenate([f[2] for f in found])
    j = int(np.argmin(np.where(ks == earliest, sds, np.inf)))
    return earliest, float(-sds[j]), Ns[j]


def _label(d: NDArray) -> str:
    names = {
        (0, 0, 1): "+z",
        (0, 0, -1): "-z",
        (1, 0, 0): "+x",
        (-1, 0, 0): "-x",
        (0, 1, 0): "+y",
        (0, -1, 0): "-y",
    }
    key = tuple(int(np.rint(v)) for v in d)
    if np.allclose(d, key) and key in names:
        return names[key]
    return "(" + ", ".join(f"{v:.3f}" for v in d) + ")"
