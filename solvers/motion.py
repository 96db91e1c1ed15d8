"""Joint-space motion for one arm: collision checking along motions, RRT-Connect,
shortcut smoothing, and time parametrisation within velocity and acceleration limits.

The building blocks of the transit/transfer motions (Sec. 3.5). Motions are checked at
the validator's resolution: consecutive checked configurations differ by at most
``max_joint_step_rad`` per joint and move the TCP by at most ``max_tcp_step_m``.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from assemblyopt.coal_utils import to_coal
from assemblyopt.collision import BodyGroup, CollisionChecker
from assemblyopt.geometry import Mat4
from assemblyopt.robots import Robot


@dataclass(frozen=True)
class Attached:
    """A body carried by the gripper (the part being assembled), rigidly at ``T_tcp_body``."""

    group: BodyGroup
    T_tcp_body: Mat4
    #: obstacle names the carried body may touch on this motion (lifting out of the fixture
    #: pocket, sliding into the assembly); checked with a penetration tolerance elsewhere
    may_touch: frozenset[str] = frozenset()


@dataclass
class ArmScene:
    """What one arm must avoid: bodies at fixed poses, the other arm, and what it carries."""

    robot: Robot
    checker: CollisionChecker
    obstacles: list[tuple[BodyGroup, NDArray[np.float64]]] = field(default_factory=list)
    other: tuple[Robot, NDArray[np.float64], float] | None = None
    aperture_m: float = 0.04
    attached: Attached | None = None
    max_joint_step_rad: float = 0.02
    max_tcp_step_m: float = 0.005
    checks: int = 0
    #: obstacle names the robot itself may touch (none by default)
    robot_may_touch: frozenset[str] = frozenset()

    _static: tuple[BodyGroup, NDArray[np.float64]] | None = field(
        default=None, init=False, repr=False
    )
    #: static bodies without some names (see _static_except), by the names left out
    _without: dict[frozenset[str], tuple[BodyGroup, NDArray[np.float64]]] = field(
        default_factory=dict, init=False, repr=False
    )

    def static_bodies(self) -> tuple[BodyGroup, NDArray[np.float64]]:
        """Every obstacle and the other arm (its bodies named ``other arm ...``) as one
        group with world poses, built once: one broad phase per query."""
        if self._static is None:
            names: list[str] = []
            classes: list[str] = []
            geoms: list = []
            poses: list[NDArray] = []
            for group, group_poses in self.obstacles:
                names += group.names
                classes += group.classes
                geoms += group.geometries
                poses += list(np.asarray(group_poses).reshape(-1, 4, 4))
            if self.other is not None:
                o, q_o, ap_o = self.other
                g = self.checker.robot_group(o)
                names += [f"other arm {n}" for n in g.names]
                classes += g.classes
                geoms += g.geometries
                poses += list(self.checker.robot_poses(o, q_o, ap_o))
            group = BodyGroup(names, classes, geoms)
            self._static = (group, np.stack(poses) if poses else np.zeros((0, 4, 4)))
        return self._static

    def _static_except(self, names: frozenset[str]) -> tuple[BodyGroup, NDArray[np.float64]]:
        """:meth:`static_bodies` without the bodies ``names`` (built once per set)."""
        static, poses = self.static_bodies()
        if not names:
            return static, poses
        cache = self._without
        if names not in cache:
            keep = [i for i, n in enumerate(static.names) if n not in names]
            cache[names] = (
                BodyGroup(
                    [static.names[i] for i in keep],
                    [static.classes[i] for i in keep],
                    [static.geometries[i] for i in keep],
                ),
                poses[keep] if len(keep) else np.zeros((0, 4, 4)),
            )
        return cache[names]

    def collisions(self, q: NDArray[np.float64], first_only: bool = True) -> list[str]:
        """What is in collision at ``q`` (``"limits"``, ``"self"``, or ``"a/b"`` pairs)."""
        self.checks += 1
        r = self.robot
        if np.any(q < r.lower_limits - 1e-9) or np.any(q > r.upper_limits + 1e-9):
            return ["limits"]
        poses = self.checker.robot_poses(r, q, self.aperture_m)
        if self.checker.self_collisions(r, q, self.aperture_m, poses):
            return ["self"]
        static, static_poses = self.static_bodies()
        own = self.checker.robot_group(r)
        quick = first_only and not self.robot_may_touch
        hits = self.checker.group_vs_group(own, poses, static, static_poses, first_only=quick)
        out = [f"{h.a}/{h.b}" for h in hits if h.b not in self.robot_may_touch]
        if out and first_only:
            return out
        a = self.attached
        if a is not None:
            T_body = (r.fk(q) @ a.T_tcp_body)[None]
            # (the bodies it may touch are left out, not enumerated and filtered)
            others, other_poses = self._static_except(a.may_touch)
            hits = self.checker.group_vs_group(
                a.group, T_body, others, other_poses, first_only=first_only
            )
            out += [f"{h.a}/{h.b}" for h in hits]
            if out and first_only:
                return out
            # the carried body against its own arm and hand (the fingers hold it)
            hits = self.checker.group_vs_group(
                own, poses, a.group, T_body, exclude_classes_a={"finger"}, first_only=first_only
            )
            out += [f"{h.a}/{h.b}" for h in hits]
        return out

    def is_free(self, q: NDArray[np.float64]) -> bool:
        """No self-collision, no collision with obstacles or the other arm, within limits."""
        return not self.collisions(q, first_only=True)

    def first_colliding(self, qs: Sequence[NDArray[np.float64]]) -> int:
        """Index of the first configuration of ``qs`` that :meth:`collisions` would find in
        collision, or -1: the same checks, in bulk. Configurations go in chunks of 1, 2,
        4, ... 32; per chunk the arm's link placements and every broad phase (arm against
        the scene, the carried body against the scene and the arm) are computed at once in
        numpy, then Coal's narrow phase runs on the overlapping pairs only, configuration by
        configuration, stopping at the first hit."""
        r, ck = self.robot, self.checker
        static, static_poses = self.static_bodies()
        own = ck.robot_group(r)
        lo_s, hi_s = static.world_aabbs(static_poses) if len(static) else (None, None)
        tf_s = [to_coal(T) for T in static_poses]  # the scene's poses, converted once
        table = ck.pair_table(own, static)
        may_touch = [i for i, n in enumerate(static.names) if n in self.robot_may_touch]
        a = self.attached
        if a is not None:
            others, other_poses = self._static_except(a.may_touch)
            lo_o, hi_o = others.world_aabbs(other_poses) if len(others) else (None, None)
            tf_o = [to_coal(T) for T in other_poses]
            t_att = ck.pair_table(a.group, others)
            t_arm = ck.pair_table(own, a.group, {"finger"})
        start, size = 0, 1
        while start < len(qs):
            chunk = [np.asarray(q, float) for q in qs[start : start + size]]
            qa = np.asarray(chunk)
            bad = np.any((qa < r.lower_limits - 1e-9) | (qa > r.upper_limits + 1e-9), axis=1)
            P = r.geometry_placements_many(qa, self.aperture_m)
            near_self = ck.self_pairs_near(r, P)
            lo, hi = own.world_aabbs(P)
            near = (
                table.overlapping(lo, hi, lo_s, hi_s)
                if lo_s is not None
                else np.zeros((len(chunk), len(own), 0), bool)
            )
            if may_touch:
                near[:, :, may_touch] = False
            if a is not None:
                T_att = (r.fk_many(qa) @ a.T_tcp_body)[:, None]
                lo_b, hi_b = a.group.world_aabbs(T_att)
                near_att = (
                    t_att.overlapping(lo_b, hi_b, lo_o, hi_o)
                    if lo_o is not None
                    else np.zeros((len(chunk), len(a.group), 0), bool)
                )
                near_arm = t_arm.overlapping(lo, hi, lo_b, hi_b)
            for k, q in enumerate(chunk):
                self.checks += 1
                if bad[k] or (near_self[k] and ck.self_collisions(r, q, self.aperture_m)):
                    return start + k
                for i, j in zip(*np.nonzero(near[k]), strict=True):
                    if ck.collide(
                        own.geometries[i],
                        P[k, i],
                        static.geometries[j],
                        tf_s[j],
                        float(table.margin[i, j]),
                    ):
                        return start + k
                if a is None or not (near_att[k].any() or near_arm[k].any()):
                    continue
                tf_att = to_coal(T_att[k, 0])
                for i, j in zip(*np.nonzero(near_att[k]), strict=True):
                    if ck.collide(
                        a.group.geometries[i],
                        tf_att,
                        others.geometries[j],
                        tf_o[j],
                        float(t_att.margin[i, j]),
                    ):
                        return start + k
                for i, j in zip(*np.nonzero(near_arm[k]), strict=True):
                    if ck.collide(
                        own.geometries[i],
                        P[k, i],
                        a.group.geometries[j],
                        tf_att,
                        float(t_arm.margin[i, j]),
                    ):
                        return start + k
            start += len(chunk)
            size = min(2 * size, 32)
        return -1

    def interpolate(
        self, q0: NDArray[np.float64], q1: NDArray[np.float64]
    ) -> list[NDArray[np.float64]]:
        """Configurations from q0 to q1 (both included) at the checking resolution."""
        fk = self.robot.fk
        dq = float(np.max(np.abs(q1 - q0)))
        dp = float(np.linalg.norm(fk(q1)[:3, 3] - fk(q0)[:3, 3]))
        n = max(1, int(np.ceil(max(dq / self.max_joint_step_rad, dp / self.max_tcp_step_m))))
        grid = q0 + (q1 - q0) * np.linspace(0.0, 1.0, n + 1)[:, None]
        # a straight joint line can bow in Cartesian space: refine where the TCP jumps
        tcp = self.robot.fk_many(grid)[:, :3, 3]
        jumps = np.linalg.norm(np.diff(tcp, axis=0), axis=1)
        ks = np.maximum(1, np.ceil(jumps / self.max_tcp_step_m).astype(int))
        a, b = grid[:-1], grid[1:]
        if np.all(ks == 1):
            return [grid[0], *(a + (b - a))]  # what the linspace below gives, bit for bit
        refined = [grid[0]]
        for a_i, b_i, k in zip(a, b, ks, strict=True):
            refined += [a_i + (b_i - a_i) * s for s in np.linspace(0.0, 1.0, k + 1)[1:]]
        return refined

    def segment_free(self, q0: NDArray[np.float64], q1: NDArray[np.float64]) -> bool:
        """Every configuration of the straight joint segment is free (end included, start
        not), checked coarse to fine so that blocked segments fail early."""
        steps = self.interpolate(q0, q1)[1:]
        return self.first_colliding([steps[i] for i in _bisection_order(len(steps))]) < 0

    def path_collisions(self, path: Sequence[NDArray[np.float64]]) -> list[str]:
        """What the first colliding configuration along the path (start excluded) hits."""
        for a, b in itertools.pairwise(path):
            for q in self.interpolate(a, b)[1:]:
                hits = self.collisions(q)
                if hits:
                    return hits
        return []

    def path_free(self, path: Sequence[NDArray[np.float64]]) -> bool:
        """Start configuration and every segment of a piecewise-linear path are free."""
        return self.is_free(path[0]) and all(
            self.segment_free(a, b) for a, b in itertools.pairwise(path)
        )


def _bisection_order(n: int) -> list[int]:
    """Indices 0..n-1, the last first, then midpoints of ever finer halves."""
    if n <= 0:
        return []
    order, seen = [n - 1], {n - 1}
    spans = [(0, n - 1)]
    while spans:
        nxt = []
        for lo, hi in spans:
            mid = (lo + hi) // 2
            if mid not in seen:
                seen.add(mid)
                order.append(mid)
            if mid - lo > 0:
                nxt.append((lo, mid))
            if hi - mid > 1:
                nxt.append((mid + 1, hi))
        spans = nxt
    order += [i for i in range(n) if i not in seen]
    return order


def path_length(path: Sequence[NDArray[np.float64]]) -> float:
    """Sum of joint-space distances (radians, Euclidean per segment)."""
    return float(sum(np.linalg.norm(b - a) for a, b in itertools.pairwise(path)))


def rrt_connect(
    scene: ArmScene,
    q_start: NDArray[np.float64],
    q_goal: NDArray[np.float64],
    seed: int = 0,
    max_iterations: int = 4000,
    step_rad: float = 0.3,
) -> list[NDArray[np.float64]] | None:
    """Bidirectional RRT (Kuffner & LaValle 2000) with CONNECT extension; deterministic."""
    if not scene.is_free(q_start) or not scene.is_free(q_goal):
        return None
    if scene.segment_free(q_start, q_goal):
        return [q_start, q_goal]
    rng = np.random.default_rng(seed)
    r = scene.robot
    lo = np.maximum(r.lower_limits, -np.pi)
    hi = np.minimum(r.upper_limits, np.pi)
    trees = [([q_start], [-1]), ([q_goal], [-1])]

    def nearest(tree, q):
        nodes = np.asarray(tree[0])
        return int(np.argmin(np.linalg.norm(nodes - q, axis=1)))

    def extend(tree, q_target) -> tuple[str, int]:
        i = nearest(tree, q_target)
        q_near = tree[0][i]
        d = q_target - q_near
        dist = float(np.linalg.norm(d))
        q_new = q_target if dist <= step_rad else q_near + d * (step_rad / dist)
        if not scene.segment_free(q_near, q_new):
            return "trapped", i
        tree[0].append(q_new)
        tree[1].append(i)
        return ("reached" if dist <= step_rad else "advanced"), len(tree[0]) - 1

    def branch(tree, i):
        out = []
        while i != -1:
            out.append(tree[0][i])
            i = tree[1][i]
        return out

    for it in range(max_iterations):
        a, b = trees[it % 2], trees[(it + 1) % 2]
        q_rand = rng.uniform(lo, hi)
        status, i_new = extend(a, q_rand)
        if status == "trapped":
            continue
        q_new = a[0][i_new]
        while True:  # CONNECT the other tree towards q_new
            status_b, j = extend(b, q_new)
            if status_b != "advanced":
                break
        if status_b == "reached":
            pa, pb = branch(a, i_new), branch(b, j)
            path = pa[::-1] + pb[1:]
            if it % 2 == 1:  # tree a grew from the goal
                path = path[::-1]
            return path
    return None


def shortcut(
    scene: ArmScene, path: list[NDArray[np.float64]], iterations: int = 100, seed: int = 0
) -> list[NDArray[np.float64]]:
    """Random shortcutting: replace a sub-path by a straight segment when it is free.

    A segment between two waypoints found blocked stays blocked (the waypoints are kept
    as they are), so it is not checked again, and once every remaining shortcut is known
    to be blocked the rest of the draws can change nothing: the same path as checking
    every draw (beam: 644 segment checks -> the distinct ones), for a fraction of them."""
    rng = np.random.default_rng(seed)
    path = list(path)
    blocked: set[tuple[int, int]] = set()  # by the waypoints' identities
    for _ in range(iterations):
        n = len(path)
        if n < 3 or len(blocked) >= (n - 1) * (n - 2) // 2:  # (the pairs two or more apart)
            break
        i, j = sorted(rng.choice(n, size=2, replace=False))
        if j - i < 2:
            continue
        key = (id(path[i]), id(path[j]))
        if key in blocked:
            continue
        if scene.segment_free(path[i], path[j]):
            path = path[: i + 1] + path[j:]
            ids = {id(q) for q in path}
            blocked = {k for k in blocked if k[0] in ids and k[1] in ids}
        else:
            blocked.add(key)
    return path


def _profile(length: float, v: float, a: float) -> tuple[float, float, float, float]:
    """Trapezoidal (or triangular) profile over ``length`` with speed ``v`` and acceleration
    ``a``: (duration, acceleration time, cruise time, peak speed)."""
    if v * v / a >= length:  # triangular: never reaches v
        t_acc = float(np.sqrt(length / a))
        return 2 * t_acc, t_acc, 0.0, a * t_acc
    t_acc = v / a
    t_cruise = (length - v * t_acc) / v
    return 2 * t_acc + t_cruise, t_acc, t_cruise, v


def _trapezoid(
    t: float, T: float, t_acc: float, t_cruise: float, acc: float, peak: float, length: float = 1.0
) -> float:
    """Position s(t) in [0, length] of a trapezoidal profile of duration T."""
    if t < t_acc:
        return 0.5 * acc * t * t
    if t < t_acc + t_cruise:
        return 0.5 * acc * t_acc * t_acc + peak * (t - t_acc)
    rem = T - t
    return length - 0.5 * acc * rem * rem


def time_parametrize(
    path: Sequence[NDArray[np.float64]],
    v_max: NDArray[np.float64],
    a_max: NDArray[np.float64],
    dt: float = 0.01,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Times and configurations along a piecewise-linear path, stopping at each waypoint.

    Each segment follows a synchronised trapezoidal (or triangular) velocity profile, so
    every joint stays within ``v_max`` and ``a_max``. Returns (t (n,), q (n, dof)) sampled
    at ``dt`` with every waypoint included.
    """
    ts, qs = [0.0], [np.asarray(path[0], float)]
    t0 = 0.0
    for a, b in itertools.pairwise(path):
        a, b = np.asarray(a, float), np.asarray(b, float)
        d = np.abs(b - a)
        if float(d.max()) < 1e-12:
            continue
        # the segment parameter s in [0, 1]: limits on ds/dt and d2s/dt2
        with np.errstate(divide="ignore"):
            sv = float(np.min(np.where(d > 0, v_max / d, np.inf)))
            sa = float(np.min(np.where(d > 0, a_max / d, np.inf)))
        T, t_acc, t_cruise, peak = _profile(1.0, sv, sa)

        n = max(1, int(np.ceil(T / dt)))
        for k in range(1, n + 1):
            t = min(T, k * T / n)
            ts.append(t0 + t)
            qs.append(a + (b - a) * _trapezoid(t, T, t_acc, t_cruise, sa, peak))
        t0 += T
    return np.array(ts), np.stack(qs)


def time_parametrize_through(
    path: Sequence[NDArray[np.float64]],
    v_max: NDArray[np.float64],
    a_max: NDArray[np.float64],
    dt: float = 0.01,
) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """Time-optimal motion along a dense path without stopping between its waypoints, at
    rest at both ends, every joint within ``v_max`` and ``a_max`` (toppra: a cubic spline
    through the waypoints, velocity and acceleration constraints, constant acceleration
    between grid points). Returns (t (n,), q (n, dof)) sampled every ``dt`` (both ends
    exact), or None if toppra finds no parametrisation.

    The spline leaves the piecewise-linear path by a little between waypoints: the caller
    checks the rows (:meth:`ArmScene.path_collisions`) and falls back to
    :func:`time_parametrize`, which follows the path exactly, if they collide.
    """
    import toppra

    P = np.asarray(path, float)
    if len(P) < 2:
        return np.zeros(1), P[:1].copy()
    # path parameter: the slowest joint's time at its velocity limit (increasing)
    seg = np.max(np.abs(np.diff(P, axis=0)) / v_max, axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    P, seg = P[keep], seg[seg > 1e-9]
    if len(seg) == 0:
        return np.zeros(1), P[:1].copy()
    ss = np.concatenate([[0.0], np.cumsum(seg)])
    spline = toppra.SplineInterpolator(ss, P)
    # toppra meets the limits at its grid points; between them (and between the rows) the
    # spline's curvature can push a joint a little over: measure the rows as the validator
    # does and parametrise again with limits scaled down by the excess (a few rounds)
    v, a = np.asarray(v_max, float), np.asarray(a_max, float)
    for _ in range(4):
        rows = _toppra_rows(spline, v, a, dt, len(P))
        if rows is None:
            return None
        t, q = rows
        q[0], q[-1] = P[0], P[-1]
        v_ratio, a_ratio = rate_ratios(t, q, v_max, a_max)
        if v_ratio <= 1.0 and a_ratio <= 1.0:
            return t, q
        v = v / max(v_ratio, 1.0) * 0.99
        a = a / max(a_ratio, 1.0) * 0.97
    return None


def _toppra_rows(
    spline: Any, v: NDArray[np.float64], a: NDArray[np.float64], dt: float, n: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    import toppra.algorithm
    import toppra.constraint

    constraints = [
        toppra.constraint.JointVelocityConstraint(np.stack([-v, v], axis=1)),
        toppra.constraint.JointAccelerationConstraint(np.stack([-a, a], axis=1)),
    ]
    algorithm = toppra.algorithm.TOPPRA(
        constraints,
        spline,
        parametrizer="ParametrizeConstAccel",
        gridpt_min_nb_points=max(100, 2 * n),
    )
    trajectory = algorithm.compute_trajectory(0.0, 0.0)
    if trajectory is None:
        return None
    T = float(trajectory.duration)
    t = np.linspace(0.0, T, max(1, int(np.ceil(T / dt))) + 1)
    return t, np.asarray(trajectory(t), float)


def rate_ratios(
    t: NDArray[np.float64], q: NDArray[np.float64], v_max: NDArray, a_max: NDArray
) -> tuple[float, float]:
    """Largest joint velocity and acceleration of rows (finite differences) over limits."""
    if len(t) < 3:
        return 0.0, 0.0
    dt = np.diff(t)
    vel = np.diff(q, axis=0) / dt[:, None]
    acc = np.diff(vel, axis=0) / (0.5 * (dt[1:] + dt[:-1]))[:, None]
    return float((np.abs(vel) / v_max).max()), float((np.abs(acc) / a_max).max())
