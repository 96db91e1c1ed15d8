"""Independent re-check of a plan from its files alone (``assemblyopt validate OUT``).

Reads ``plan.json``, the part meshes it names, the robots' URDFs and ``fixture.stl``;
replays the trajectories in the order they start, both arms over time (an arm's motions
follow one another; the two arms' may overlap; grips, releases and arrivals take effect
when their trajectory ends), and checks, as ../shared/PLAN_FORMAT.md asks:

- collisions at ≤ ``max_joint_step_rad`` / ≤ ``max_tcp_step_m`` spacing along every
  trajectory (the rows are re-interpolated here, whatever their spacing; where the other
  arm moves too, at its checking instants as well): each arm against itself
  (SRDF-filtered pairs), the other arm where it is at that instant, the table, the
  fixture and every part; the carried part against everything but the fingers holding
  it. Geometry is exact (Coal, no safety margin). The only contacts allowed: the fingers
  of an arm on the part it grips, and a carried part on the fixture, the table or an
  assembled part up to a penetration of ``contact_tolerance_m`` beyond what the pair
  already has in its reference poses (assembled, or on the fixture), measured by signed
  distances in both directions (4,000 surface samples and every vertex of each part,
  20,000 and every vertex of the fixture), which decide those pairs;
- every grasp: the TCP by forward kinematics within ``grasp_tolerance_m`` /
  ``grasp_tolerance_rad`` of the part pose × the planned grasp when the gripper closes, and
  every part released within the same tolerance of its assembled pose;
- joint position limits at every row, velocity limits between rows, acceleration limits
  (the robot's published ones, else twice the velocity limits) by second differences of
  the rows within ``acceleration_tolerance``, continuous trajectories (each starts where
  its arm stopped), increasing time, the trajectories listed in the order they start and
  no arm starting a motion before its last one ends;
- the sequence: parts assembled in the order of the steps, that order respecting the
  precedence edges, the step's held part gripped by the holding arm during its insertion,
  and both arms home at the end; parts pre-placed by hand (``sequence.pre_placed``) are
  the first steps, have no place on the fixture, rest on the table top at their assembled
  pose and are there from the start; a screwed part (its step states the screw) may be
  let go of on its way in only where its screw puts it, and regripped only at the grasps
  its step lists; a part pushed home (its step states the push) may be let go of only on
  the straight stretch its push states, and a ``push`` trajectory starts with the closed
  jaw's fingers on it (within ``grasp_tolerance_m``, at the stated push pose), moves it
  with the TCP along that stretch towards its goal, never back, and ends with it there.
- gravity, where the plan's stability block says the sequence required it: every state
  the replay passes through (the parts in place, and the ones of them an arm grips, after
  every trajectory's end) stands under gravity with the plan's friction, each gripped
  part in turn fixed (its own convex program, :class:`_Gravity`, on the assembly as the
  plan turned it, gravity in the plan's world frame).

It shares no planning code: collision queries go to Coal directly, kinematics to Pinocchio
through the robot models rebuilt from the URDFs named in the plan.
"""

from __future__ import annotations

import bisect
import heapq
import itertools
import json
import time
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path
from typing import Any

import coal
import numpy as np
import trimesh
from numpy.typing import NDArray

from assemblyopt.coal_utils import bvh_from_mesh, to_coal
from assemblyopt.errors import ConfigError
from assemblyopt.geometry import (
    Mat4,
    pose_from_json,
    rotation_distance,
    screw_poses,
    transform_points,
)
from assemblyopt.parallel import fork_map
from assemblyopt.plan import INSERTING, assembling_arm
from assemblyopt.workcell import other_arm

__all__ = ["ValidationReport", "Violation", "validate_plan"]


@dataclass(frozen=True)
class Violation:
    """One failed check: where (trajectory index, row) and what."""

    check: str
    message: str
    trajectory: int | None = None
    row: int | None = None

    def __str__(self) -> str:
        where = "" if self.trajectory is None else f"trajectory {self.trajectory}"
        if self.row is not None:
            where += f" row {self.row}"
        return f"[{self.check}] {where + ': ' if where else ''}{self.message}"


@dataclass
class ValidationReport:
    violations: list[Violation] = field(default_factory=list)
    trajectories: int = 0
    configurations: int = 0
    #: carried-part overlaps (a sample of one body inside the other) and the deepest (m)
    contacts: int = 0
    max_contact_depth_m: float = 0.0
    #: largest joint acceleration found, as a fraction of its limit
    max_acceleration_ratio: float = 0.0
    #: distinct (parts in place, parts gripped) states checked for gravity stability
    stability_states: int = 0
    seconds: float = 0.0
    truncated: bool = False

    @property
    def ok(self) -> bool:
        return not self.violations

    def to_json(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "violations": [str(v) for v in self.violations],
            "trajectories": self.trajectories,
            "configurations_checked": self.configurations,
            "contacts_measured": self.contacts,
            "max_contact_depth_m": self.max_contact_depth_m,
            "max_acceleration_ratio": self.max_acceleration_ratio,
            "stability_states_checked": self.stability_states,
            "seconds": self.seconds,
            "truncated": self.truncated,
        }


#: triangles longer than this are split for the signed-distance tree (queries 6-9x faster
#: on a fixture; distances unchanged)
_SDF_MAX_EDGE_M = 0.01


#: configurations per checking task (consecutive ones share the contact-depth memo)
_CONFIG_CHUNK = 250


def _check_configs(
    replay: _Replay, chunk: tuple[int, int]
) -> list[tuple[Violation | None, int, float]]:
    return replay.check_configs(*chunk)


def _sphere(geom: coal.CollisionGeometry) -> tuple[NDArray, float]:
    """Bounding sphere (centre in the body frame, radius) from the local AABB."""
    geom.computeLocalAABB()
    lo, hi = np.asarray(geom.aabb_local.min_), np.asarray(geom.aabb_local.max_)
    return (lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2)


@dataclass(eq=False)
class _Body:
    """A rigid body the validator checks: Coal geometry, bounding sphere, and (for contact
    depth) a signed-distance function and surface samples in the body frame."""

    name: str
    kind: str  # "part", "table", "fixture"
    geometry: coal.CollisionGeometry
    mesh: trimesh.Trimesh | None = None
    centre: NDArray = field(init=False)
    radius: float = field(init=False)
    _sdf: Any = None
    _samples: NDArray | None = None

    def __post_init__(self) -> None:
        self.centre, self.radius = _sphere(self.geometry)
        #: a box's half sides (m): spheres are tested against the box itself
        self.box_half = (
            np.asarray(self.geometry.halfSide, float)
            if isinstance(self.geometry, coal.Box)
            else None
        )

    def near(self, T: Mat4, centres: NDArray, radii: NDArray) -> NDArray[np.bool_]:
        """Which spheres (world centres (n, 3), radii (n,), m) may touch the body at pose
        ``T``: they reach its bounding sphere, or, for a box, the box (the distance from
        the centre to the box against the radius). Spheres that bound bodies: a body
        that is not near does not touch."""
        if self.box_half is None:
            c = T[:3, :3] @ self.centre + T[:3, 3]
            return np.linalg.norm(centres - c, axis=1) <= radii + self.radius
        local = (centres - T[:3, 3]) @ T[:3, :3]  # in the box frame
        outside = np.maximum(np.abs(local) - self.box_half, 0.0)
        return np.linalg.norm(outside, axis=1) <= radii + 1e-9

    def sdf(self, points: NDArray) -> NDArray:
        if self._sdf is None:
            from assemblyopt.sdf import MeshSDF

            self._sdf = MeshSDF(self.mesh, max_edge_m=_SDF_MAX_EDGE_M)
        return self._sdf(points)

    def samples(self) -> NDArray:
        if self._samples is None:
            n = 20000 if self.kind == "fixture" else 4000
            pts, _ = trimesh.sample.sample_surface(self.mesh, n, seed=11)
            self._samples = np.vstack([pts, self.mesh.vertices])
        return self._samples


def _penetration(
    a: _Body, T_a: Mat4, b: _Body, T_b: Mat4, memo: dict[tuple[str, str], Any] | None = None
) -> float:
    """Deepest penetration between two bodies (m), from signed distances both ways: the
    samples of each inside the other.

    ``memo`` carries, per direction, each sample's last position in the other body's frame
    and a lower bound of its signed distance there. The signed distance is 1-Lipschitz, so
    a sample that moved by less than that bound is still outside and is not queried: along
    a motion only the samples near the other surface are (exact, and what makes a screw's
    thousands of configurations in thread contact affordable)."""
    T_ba = np.linalg.inv(T_b) @ T_a
    depth = 0.0
    for x, y, T_yx in ((a, b, T_ba), (b, a, np.linalg.inv(T_ba))):
        P = transform_points(T_yx, x.samples())
        key = (x.name, y.name)
        last = None if memo is None else memo.get(key)
        if last is None:
            # outside y's bounding box: at least that far from its surface, and outside
            lo, hi = np.asarray(y.mesh.bounds[0]), np.asarray(y.mesh.bounds[1])
            bound = np.linalg.norm(np.maximum(lo - P, 0.0) + np.maximum(P - hi, 0.0), axis=1)
        else:
            P_last, d_last = last
            bound = d_last - np.linalg.norm(P - P_last, axis=1)
        ask = bound <= 1e-9
        if ask.any():
            d = y.sdf(P[ask])
            bound[ask] = d
            depth = max(depth, float(-d.min()))
        if memo is not None:
            memo[key] = (P, bound)
    return depth


@dataclass(eq=False)
class _Arm:
    role: str
    robot: Any
    names: list[str]
    classes: list[str]
    geometries: list[coal.CollisionGeometry]
    centres: NDArray
    radii: NDArray
    home: NDArray
    vmax: NDArray
    amax: NDArray


_REQUEST = coal.CollisionRequest()
_RESULT = coal.CollisionResult()


def _collide(
    g_a: Any, T_a: Mat4 | coal.Transform3s, g_b: Any, T_b: Mat4 | coal.Transform3s
) -> bool:
    """Exact Coal collision, no margin (one request reused: one per process)."""
    _RESULT.clear()
    t_a = T_a if isinstance(T_a, coal.Transform3s) else to_coal(T_a)
    t_b = T_b if isinstance(T_b, coal.Transform3s) else to_coal(T_b)
    return coal.collide(g_a, t_a, g_b, t_b, _REQUEST, _RESULT) > 0


class _Transforms:
    """Coal transforms of an (n, 4, 4) stack of poses, converted when first asked for."""

    def __init__(self, poses: NDArray) -> None:
        self.poses = poses
        self._tf: dict[int, coal.Transform3s] = {}

    def __getitem__(self, i: int) -> coal.Transform3s:
        tf = self._tf.get(i)
        if tf is None:
            tf = self._tf[i] = to_coal(self.poses[i])
        return tf


@dataclass
class _State:
    """What the replay knows between two state changes."""

    grips: dict[str, str | None]
    T_tcp_part: dict[str, Mat4]
    part_pose: dict[str, Mat4]
    assembled: list[str]

    def copy(self) -> _State:
        return _State(
            dict(self.grips), dict(self.T_tcp_part), dict(self.part_pose), list(self.assembled)
        )


@dataclass
class _Run:
    """One trajectory as replayed: its rows, checking samples and the state it starts in."""

    k: int
    role: str
    kind: str
    part: str | None
    t: NDArray
    q: NDArray
    ap: NDArray
    moving: bool
    #: (row, q, aperture, time) at the checking resolution
    dense: list[tuple[int, NDArray, float, float]]
    start: _State


class _ArmTimeline:
    """Where one arm is at any time: in a trajectory (its rows, linear in time), or
    standing where its last one ended (at home with its first aperture before any).
    (The planner's schedule and the report's timeline have their own: the validator
    shares no code with what it checks.)"""

    def __init__(self, runs: list[_Run], q0: NDArray, ap0: float) -> None:
        self.runs = runs
        self.starts = [float(x.t[0]) for x in runs]
        self.q0, self.ap0 = q0, ap0

    def at(self, tau: float) -> tuple[NDArray, float, _Run | None, tuple[int, bool]]:
        """(q, aperture, the run ``tau`` is strictly inside or None, a key that is the same
        wherever the arm stands still: (index of the run last started, at its end))."""
        i = bisect.bisect_right(self.starts, tau + 1e-9) - 1
        if i < 0:
            return self.q0, self.ap0, None, (-1, True)
        x = self.runs[i]
        t = x.t
        if len(t) < 2 or tau >= t[-1] - 1e-9:
            return x.q[-1], float(x.ap[-1]), None, (i, True)
        if tau <= t[0] + 1e-9:
            return x.q[0], float(x.ap[0]), None, (i, False)
        j = int(np.clip(np.searchsorted(t, tau, side="right") - 1, 0, len(t) - 2))
        s = (tau - t[j]) / (t[j + 1] - t[j])
        q = x.q[j] + (x.q[j + 1] - x.q[j]) * s
        return q, float(x.ap[j] + (x.ap[j + 1] - x.ap[j]) * s), x, (i, False)

    def sample_times(self, t0: float, t1: float) -> list[float]:
        """The checking times of this arm's runs strictly between ``t0`` and ``t1``."""
        out: list[float] = []
        i0 = max(0, bisect.bisect_right(self.starts, t0) - 1)
        for x in self.runs[i0:]:
            if x.t[0] >= t1:
                break
            if x.t[-1] > t0:
                out += [d[3] for d in x.dense if t0 + 1e-9 < d[3] < t1 - 1e-9]
        return out


class _Replay:
    def __init__(self, plan: dict[str, Any], out: Path, report: ValidationReport, limit: int):
        from assemblyopt.assembly import load_assembly

        self.plan, self.out, self.report, self.limit = plan, out, report, limit
        v = plan["validation"]
        self.dq_max = float(v["max_joint_step_rad"])
        self.dp_max = float(v["max_tcp_step_m"])
        self.tol = float(v["contact_tolerance_m"])
        self.grasp_m = float(v["grasp_tolerance_m"])
        self.grasp_rad = float(v["grasp_tolerance_rad"])
        self.v_tol = float(v["velocity_tolerance"])
        # plans written before the acceleration check: none is asked of them
        self.a_tol = float(v.get("acceleration_tolerance", np.inf))
        rec = plan["assembly"]
        asm = load_assembly(rec["source"], units=rec["unit_scale"])
        self.assembly = asm  # (as given; turned for the stability check)
        if sorted(asm.part_ids) != sorted(rec["parts"]):
            raise ConfigError(
                f"the meshes in {rec['source']} are {sorted(asm.part_ids)}, the plan has "
                f"{sorted(rec['parts'])}.",
                "Validate against the assembly folder the plan was made from.",
            )
        self.parts = {
            p: _Body(p, "part", asm.part(p).collision_geometry, asm.part(p).mesh)
            for p in rec["parts"]
        }
        self.goal = {p: pose_from_json(v["T_world_goal"]) for p, v in rec["parts"].items()}
        # the environment
        wc = plan["workcell"]
        self.static: list[tuple[_Body, Mat4]] = []
        for ob in wc["obstacles"]:
            if ob["kind"] == "box":
                mesh = trimesh.creation.box(ob["size_m"])
                body = _Body(ob["name"], ob["name"], coal.Box(*ob["size_m"]), mesh)
            else:
                path = out / ob["file"]
                if not path.is_file():
                    raise ConfigError(f"{path} is missing.", "Re-run `assemblyopt plan`.")
                mesh = trimesh.load(path, file_type="stl", force="mesh")
                mesh.apply_scale(float(ob["scale"]))
                body = _Body(ob["name"], ob["name"], bvh_from_mesh(mesh.vertices, mesh.faces), mesh)
            self.static.append((body, pose_from_json(ob["pose"])))
        # the arms, rebuilt from the URDFs the plan names
        from assemblyopt.plan import robots_from_plan

        self.arms: dict[str, _Arm] = {}
        for role, robot in robots_from_plan(plan).items():
            objs = robot.geometry.geometryObjects
            spheres = [_sphere(o.geometry) for o in objs]
            self.arms[role] = _Arm(
                role,
                robot,
                [o.name for o in objs],
                list(robot.body_classes),
                [o.geometry for o in objs],
                np.array([c for c, _ in spheres]),
                np.array([r for _, r in spheres]),
                np.asarray(wc["arms"][role]["home_q"], float),
                robot.velocity_limits,
                robot.acceleration_limits,
            )
        self.steps = plan["sequence"]["steps"]
        self.fixture_pose = {
            p: pose_from_json(v["T_world_part"]) for p, v in plan["fixture"]["parts"].items()
        }
        self._reference: dict[tuple[str, str], float] = {}
        #: per (body, other body): samples' last positions and distance bounds (_penetration)
        self._depth_memo: dict[tuple[str, str], Any] = {}
        self._mated: dict[tuple[str, str], bool] = {}
        self.screwed = {s["part"] for s in self.steps if s.get("screw")}
        self.pushed = {s["part"]: s["push"] for s in self.steps if s.get("push")}
        #: what the replay found, in order: violations, and configurations to check
        #: (indices into ``configs``, checked by :meth:`settle`)
        self.events: list[Violation | int] = []
        self.configs: list[tuple[Any, ...]] = []
        #: per trajectory: what its start found and its configurations; what its end found
        self._pre: dict[int, list[Violation | int]] = {}
        self._post: dict[int, list[Violation | int]] = {}
        self._bucket: list[Violation | int] = self._post.setdefault(-1, [])
        self._records: list[tuple[float, int, str, _State]] = []
        self._record_times: list[float] = []
        self._start_record: dict[int, int] = {}

    def _check_acceleration(self, role: str, arm: _Arm, t: NDArray, q: NDArray, k: int) -> None:
        """Second differences of the rows: every joint within its acceleration limit."""
        dt = np.maximum(np.diff(t), 1e-12)
        vel = np.diff(q, axis=0) / dt[:, None]
        acc = np.abs(np.diff(vel, axis=0)) / (0.5 * (dt[1:] + dt[:-1]))[:, None]
        ratio = acc / arm.amax
        self.report.max_acceleration_ratio = max(
            self.report.max_acceleration_ratio, float(ratio.max())
        )
        over = np.nonzero(np.any(ratio > 1 + self.a_tol, axis=1))[0]
        if len(over):
            row = int(over[0])
            joint = int(np.argmax(ratio[row]))
            self.fail(
                "acceleration",
                f"{role} arm joint {arm.robot.joint_names[joint]} at {acc[row, joint]:.2f} rad/s², "
                f"limit {arm.amax[joint]:.2f}",
                k,
                row + 1,
            )

    # --- reporting -------------------------------------------------------------------

    def fail(self, check: str, message: str, k: int | None = None, row: int | None = None) -> None:
        self._bucket.append(Violation(check, message, k, row))

    def settle(self, jobs: int) -> None:
        """Check the configurations the replay met (in ``jobs`` processes, each taking
        consecutive ones) and report the violations in replay order, up to the limit."""
        n = len(self.configs)
        chunks = [(i, min(i + _CONFIG_CHUNK, n)) for i in range(0, n, _CONFIG_CHUNK)]
        pieces = fork_map(_check_configs, self, chunks, jobs)
        checked = [r for piece in pieces for r in piece]
        R = self.report
        for event in self.events:
            if isinstance(event, int):
                violation, contacts, deepest = checked[event]
                R.contacts += contacts
                R.max_contact_depth_m = max(R.max_contact_depth_m, deepest)
                if violation is None:
                    continue
                event = violation
            if len(R.violations) >= self.limit:
                R.truncated = True
                break
            R.violations.append(event)

    def check_configs(self, start: int, stop: int) -> list[tuple[Violation | None, int, float]]:
        return [self.check_config(*args) for args in self.configs[start:stop]]

    # --- geometry --------------------------------------------------------------------

    def reference_depth(self, part: str, other: _Body, T_other: Mat4) -> float:
        """Penetration the pair already has as given: two parts, or a part and the table,
        in their assembled poses (user meshes may overlap a little). Against the fixture it
        is zero: the fixture is designed around the parts."""
        if other.kind == "fixture":
            return 0.0
        key = (part, other.name)
        if key not in self._reference:
            body = self.parts[part]
            T = self.goal[part]
            T_o = self.goal[other.name] if other.kind == "part" else T_other
            self._reference[key] = (
                _penetration(body, T, other, T_o)
                if _collide(body.geometry, T, other.geometry, T_o)
                else 0.0
            )
        return self._reference[key]

    def mated(self, a: str, b: str) -> bool:
        """The two parts touch (within 1 mm) in their assembled poses."""
        key = (min(a, b), max(a, b))
        if key not in self._mated:
            A, B = self.parts[a], self.parts[b]
            T_ba = np.linalg.inv(self.goal[b]) @ self.goal[a]
            near = np.abs(B.sdf(transform_points(T_ba, A.samples()))).min() < 1e-3
            self._mated[key] = bool(near)
        return self._mated[key]

    def arm_poses(self, arm: _Arm, q: NDArray, ap: float) -> NDArray:
        return arm.robot.geometry_placements(q, ap)

    def check_config(
        self,
        k: int,
        row: int,
        role: str,
        q: NDArray,
        ap: float,
        other_poses: NDArray,
        grips: dict[str, str | None],
        T_tcp_part: dict[str, Mat4],
        part_pose: dict[str, Mat4],
        touch_ok: str | None,
    ) -> tuple[Violation | None, int, float]:
        """Collisions at one configuration: (the first violation or None, carried-part
        contacts measured, the deepest of them in m). Pure but for memos that do not change
        results, so configurations can be checked in any order and in several processes."""
        contacts, deepest = 0, 0.0
        arm = self.arms[role]
        other = self.arms[other_arm(role)]
        robot = arm.robot
        if robot.self_collisions_full(robot.q_full(q, ap), stop_at_first=True):
            pairs = robot.self_collisions_full(robot.q_full(q, ap))
            i, j = pairs[0]
            return (
                Violation(
                    "collision", f"{role} arm self-collision {arm.names[i]}/{arm.names[j]}", k, row
                ),
                contacts,
                deepest,
            )
        P = self.arm_poses(arm, q, ap)
        tf_P, tf_o = _Transforms(P), _Transforms(other_poses)
        C = np.einsum("nij,nj->ni", P[:, :3, :3], arm.centres) + P[:, :3, 3]
        P_o = other_poses
        C_o = np.einsum("nij,nj->ni", P_o[:, :3, :3], other.centres) + P_o[:, :3, 3]
        # arm vs other arm
        near = (
            np.linalg.norm(C[:, None] - C_o[None], axis=2) <= arm.radii[:, None] + other.radii[None]
        )
        for i, j in zip(*np.nonzero(near), strict=True):
            if _collide(arm.geometries[i], tf_P[i], other.geometries[j], tf_o[j]):
                return (
                    Violation(
                        "collision",
                        f"{role} {arm.names[i]} hits the other arm's {other.names[j]}",
                        k,
                        row,
                    ),
                    contacts,
                    deepest,
                )
        gripped = grips[role]
        bodies: list[tuple[_Body, Mat4]] = list(self.static)
        bodies += [(self.parts[p], part_pose[p]) for p in self.parts if p != gripped]
        for body, T in bodies:
            near_i = np.nonzero(body.near(T, C, arm.radii))[0]
            tf_T = to_coal(T) if len(near_i) else None
            for i in near_i:
                cls = arm.classes[i]
                if cls == "base" and body.kind == "table":
                    continue
                if cls == "finger" and body.name in (grips[role], touch_ok):
                    continue
                if _collide(arm.geometries[i], tf_P[i], body.geometry, tf_T):
                    why = f"{role} {arm.names[i]} hits {body.name}"
                    return Violation("collision", why, k, row), contacts, deepest
        if gripped is None:
            return None, contacts, deepest
        # the carried part
        part = self.parts[gripped]
        T_p = robot.fk(q) @ T_tcp_part[role]
        c = T_p[:3, :3] @ part.centre + T_p[:3, 3]
        for body, T in bodies:
            if not body.near(T, c[None], np.array([part.radius]))[0]:
                continue
            # a screwed part against the parts it mates with: signed distances decide
            # (Coal's mesh-mesh test is exact but takes up to a second for a thread in its
            # thread, surfaces close over a large area); elsewhere Coal says if they touch
            threaded = gripped in self.screwed and body.kind == "part"
            if not (threaded and self.mated(gripped, body.name)) and not _collide(
                part.geometry, T_p, body.geometry, T
            ):
                continue
            depth = _penetration(part, T_p, body, T, self._depth_memo)
            if depth <= 0.0:
                continue
            contacts += 1
            deepest = max(deepest, depth)
            allowed = self.tol + self.reference_depth(gripped, body, T)
            if depth > allowed:
                return (
                    Violation(
                        "collision",
                        f"carried {gripped} penetrates {body.name} by {depth * 1e3:.2f} mm "
                        f"(allowed {allowed * 1e3:.2f} mm)",
                        k,
                        row,
                    ),
                    contacts,
                    deepest,
                )
        tf_p = to_coal(T_p)
        other_role = other_arm(role)
        for arm_x, tf_x, own in ((other, tf_o, False), (arm, tf_P, True)):
            C_x = C_o if arm_x is other else C
            near_i = np.nonzero(np.linalg.norm(C_x - c, axis=1) <= arm_x.radii + part.radius)[0]
            # the fingers gripping the part: this arm's, and the other arm's when both
            # grip it at once (one arm takes the part over before the other lets go)
            grips_it = own or grips[other_role] == gripped
            for i in near_i:
                if grips_it and arm_x.classes[i] == "finger":
                    continue
                if _collide(arm_x.geometries[i], tf_x[i], part.geometry, tf_p):
                    who = role if own else other_role
                    return (
                        Violation(
                            "collision",
                            f"carried {gripped} hits the {who} arm's {arm_x.names[i]}",
                            k,
                            row,
                        ),
                        contacts,
                        deepest,
                    )
        return None, contacts, deepest

    # --- replay ----------------------------------------------------------------------

    def dense(
        self, arm: _Arm, t: NDArray, q: NDArray, ap: NDArray
    ) -> list[tuple[int, NDArray, float, float]]:
        """(row index, q, aperture, time s) at the checking resolution between every pair
        of rows (rows are linear in time between them)."""
        robot = arm.robot
        out = [(0, q[0], float(ap[0]), float(t[0]))]
        tcp = [robot.fk(x)[:3, 3] for x in q]
        for i in range(len(q) - 1):
            dq = float(np.abs(q[i + 1] - q[i]).max())
            dp = float(np.linalg.norm(tcp[i + 1] - tcp[i]))
            da = abs(float(ap[i + 1] - ap[i]))
            n = max(1, int(np.ceil(max(dq / self.dq_max, dp / self.dp_max, da / 0.001) - 1e-9)))
            while True:
                ss = np.linspace(0.0, 1.0, n + 1)[1:]
                qs = [q[i] + (q[i + 1] - q[i]) * s for s in ss]
                pts = [tcp[i]] + [robot.fk(x)[:3, 3] for x in qs]
                if (
                    max(np.linalg.norm(b - a) for a, b in itertools.pairwise(pts)) <= self.dp_max
                    or n > 4096
                ):
                    break
                n *= 2
            out += [
                (
                    i + 1 if s == 1.0 else i,
                    x,
                    float(ap[i] + (ap[i + 1] - ap[i]) * s),
                    float(t[i] + (t[i + 1] - t[i]) * s),
                )
                for s, x in zip(ss, qs, strict=True)
            ]
        return out

    def run(self) -> None:
        """Replay the trajectories in the order they start. An arm's motions follow one
        another; the two arms' may overlap in time. State changes (grips, releases,
        arrivals) happen when a trajectory ends; each configuration is checked with the
        other arm where it is at that instant (and the part it carries), at the union of
        both arms' checking times where both move."""
        plan, R = self.plan, self.report
        q_cur = {r: a.home.copy() for r, a in self.arms.items()}
        ap_cur: dict[str, float | None] = dict.fromkeys(self.arms)
        for tr in plan["trajectories"]:  # grippers start as their first motion has them
            if tr["arm"] in ap_cur and ap_cur[tr["arm"]] is None and tr["aperture_m"]:
                ap_cur[tr["arm"]] = float(tr["aperture_m"][0])
        home_ap = {r: (a if a is not None else 0.04) for r, a in ap_cur.items()}
        st = _State(dict.fromkeys(self.arms), {}, dict(self.fixture_pose), [])
        self._bucket = self._pre.setdefault(-1, [])
        st.assembled = self.check_pre_placed(st.part_pose)
        self._records = [(-np.inf, -1, "", st.copy())]
        runs: list[_Run] = []
        ends: list[tuple[float, int]] = []  # (end time, index): state changes still due
        t_start_prev = -np.inf
        arm_free_at = dict.fromkeys(self.arms, -np.inf)
        step_of = {s["part"]: i for i, s in enumerate(self.steps)}
        for k, tr in enumerate(plan["trajectories"]):
            R.trajectories += 1
            role = tr["arm"]
            self._bucket = self._pre.setdefault(k, [])
            if role not in self.arms:
                self.fail("format", f"unknown arm {role!r}", k)
                continue
            arm = self.arms[role]
            t = np.asarray(tr["t"], float)
            q = np.asarray(tr["q"], float).reshape(len(t), -1)
            ap = np.asarray(tr["aperture_m"], float)
            if len(q) != len(t) or len(ap) != len(t) or q.shape[1] != len(arm.home):
                self.fail("format", "t, q and aperture_m rows differ or q has the wrong width", k)
                continue
            while ends and ends[0][0] <= t[0] + 1e-9:
                _, j = heapq.heappop(ends)
                self._end(runs[j], st)
            self._bucket = self._pre[k]
            if np.abs(q[0] - q_cur[role]).max() > 1e-6:
                self.fail(
                    "continuity",
                    f"{role} arm starts {np.abs(q[0] - q_cur[role]).max():.4f} rad from "
                    "where it stopped",
                    k,
                )
            if ap_cur[role] is not None and abs(ap[0] - ap_cur[role]) > 1e-6:
                self.fail(
                    "continuity",
                    f"{role} gripper starts at {ap[0]:.4f} m, was {ap_cur[role]:.4f} m",
                    k,
                )
            if np.any(np.diff(t) <= 0):
                self.fail("time", "times do not increase", k)
            elif t[0] < t_start_prev - 1e-9:
                self.fail("time", "the trajectories are not in the order they start", k)
            elif t[0] < arm_free_at[role] - 1e-9:
                self.fail("time", f"the {role} arm starts before its last motion ends", k)
            t_start_prev = max(t_start_prev, float(t[0]))
            arm_free_at[role] = max(arm_free_at[role], float(t[-1]))
            lo, hi = arm.robot.lower_limits, arm.robot.upper_limits
            bad = np.nonzero(np.any((q < lo - 1e-9) | (q > hi + 1e-9), axis=1))[0]
            if len(bad):
                self.fail("joint limits", f"{role} arm outside its joint limits", k, int(bad[0]))
            if len(t) > 1:
                vel = np.abs(np.diff(q, axis=0)) / np.maximum(np.diff(t), 1e-12)[:, None]
                over = np.nonzero(np.any(vel > arm.vmax * (1 + self.v_tol), axis=1))[0]
                if len(over):
                    self.fail(
                        "velocity", f"{role} arm exceeds its velocity limits", k, int(over[0])
                    )
            if len(t) > 2 and np.isfinite(self.a_tol):
                self._check_acceleration(role, arm, t, q, k)
            if sorted(tr["assembled"]) != sorted(st.assembled):
                self.fail(
                    "state",
                    f"says assembled {sorted(tr['assembled'])}, replay has {sorted(st.assembled)}",
                    k,
                )
            kind = tr["kind"]
            part = tr["part"]
            if kind in ("transfer", "insert") and part != st.grips[role]:
                self.fail(
                    "state", f"{kind} of {part!r} but the {role} arm grips {st.grips[role]!r}", k
                )
            if kind in INSERTING and part in step_of:
                s = self.steps[step_of[part]]
                if s["held"] is not None and st.grips[holding_arm(s)] != s["held"]:
                    self.fail("sequence", f"{part} inserted while {s['held']} is not held", k)
            if kind == "push":
                self.start_push(k, role, part, q, float(ap[0]), st)
            moving = bool(np.abs(q - q[0]).max() > 1e-9)
            self._start_record[k] = len(self._records) - 1
            runs.append(
                _Run(k, role, kind, part, t, q, ap, moving, self.dense(arm, t, q, ap), st.copy())
            )
            heapq.heappush(ends, (float(t[-1]), len(runs) - 1))
            q_cur[role], ap_cur[role] = q[-1].copy(), float(ap[-1])
        while ends:
            _, j = heapq.heappop(ends)
            self._end(runs[j], st)
        self._bucket = self._post.setdefault(-1, [])
        self._record_times = [r[0] for r in self._records]
        # every configuration, with the other arm where it is at that instant
        timelines = {
            r: _ArmTimeline([x for x in runs if x.role == r], q0=a.home, ap0=home_ap[r])
            for r, a in self.arms.items()
        }
        for x in runs:
            self._bucket = self._pre[x.k]
            self._configs_of(x, timelines, first=x is not runs[0])
        # the end
        self._bucket = self._post[-1]
        order = [s["part"] for s in self.steps]
        if st.assembled != order:
            self.fail(
                "sequence",
                f"parts were assembled in the order {st.assembled}, the steps say {order}",
            )
        pos = {p: i for i, p in enumerate(st.assembled)}
        for u, v in plan["precedence"]["edges"]:
            if u in pos and v in pos and pos[u] > pos[v]:
                self.fail("precedence", f"{v} is assembled before {u}, against edge [{u}, {v}]")
        missing = sorted(set(self.parts) - set(st.assembled))
        if missing:
            self.fail("sequence", f"never assembled: {', '.join(missing)}")
        for role, arm in self.arms.items():
            if np.abs(q_cur[role] - arm.home).max() > 1e-6:
                self.fail("home", f"the {role} arm does not end at home")
            if st.grips[role] is not None:
                self.fail("home", f"the {role} arm still grips {st.grips[role]}")
        self.check_stability()
        # the events in replay order: each trajectory's own findings and configurations,
        # then what its end found; last, the whole plan's
        self.events += self._pre[-1]
        for k in range(len(plan["trajectories"])):
            self.events += self._pre.get(k, []) + self._post.get(k, [])
        self.events += self._post[-1]

    def check_stability(self) -> None:
        """Every state after a trajectory's end stands under gravity (where the plan's
        stability block says the sequence required it): :class:`_Gravity`, not the
        planner's program."""
        block = self.plan.get("stability") or {}
        if not block.get("required"):
            return
        from assemblyopt.assembly import Orientation

        orientation = Orientation.from_json(self.plan["assembly"].get("orientation"))
        asm = self.assembly if orientation.is_given else self.assembly.reoriented(orientation)
        # the world frame of the turned assembly: any part's goal, less the turn
        part = next(iter(self.goal))
        T_world_asm = self.goal[part] @ np.linalg.inv(orientation.T_planned_source)
        gravity = _Gravity(asm, T_world_asm[:3, :3].T @ np.array([0.0, 0.0, -9.81]))
        friction = float(block["friction"])
        seen: set[tuple[frozenset[str], tuple[str, ...]]] = set()
        for _, k, _, st in self._records:
            present = frozenset(st.assembled)
            gripped = tuple(sorted({g for g in st.grips.values() if g in present}))
            if not present or (present, gripped) in seen:
                continue
            seen.add((present, gripped))
            self.report.stability_states += 1
            if any(gravity.stands(present, h, friction) for h in (gripped or (None,))):
                continue
            self._bucket = self._post.setdefault(k, []) if k >= 0 else self._pre[-1]
            held = f"{' or '.join(gripped)} gripped" if gripped else "nothing gripped"
            self.fail(
                "stability",
                f"{', '.join(sorted(present))} in place ({held}) do not stand under gravity "
                f"(friction {friction})",
                k if k >= 0 else None,
            )

    def _end(self, x: _Run, st: _State) -> None:
        """The state changes trajectory ``x`` makes when it ends (recorded)."""
        self._bucket = self._post.setdefault(x.k, [])
        arm, role, part, k = self.arms[x.role], x.role, x.part, x.k
        if st.grips[role] is not None and x.moving:
            st.part_pose[st.grips[role]] = arm.robot.fk(x.q[-1]) @ st.T_tcp_part[role]
        if (
            x.kind in INSERTING
            and part is not None
            and part == st.grips[role]
            and not self.on_its_way(k, part, st.part_pose)
        ):
            self.arrive(k, part, st.part_pose, st.assembled)
        if x.kind == "push" and part is not None and st.grips[role] == part:
            st.grips[role] = None  # (the jaw was never closed on it)
        if x.kind == "gripper" and part is not None:
            closing = x.ap[-1] < x.ap[0]
            if closing:
                self.grasp(k, role, part, x.q[-1], st.part_pose)
                st.grips[role] = part
                st.T_tcp_part[role] = np.linalg.inv(arm.robot.fk(x.q[-1])) @ st.part_pose[part]
            else:
                if st.grips[role] != part:
                    self.fail("state", f"{role} arm releases {part} it does not grip", k)
                st.grips[role] = None
                if part not in st.assembled and not self.on_its_way(k, part, st.part_pose):
                    self.arrive(k, part, st.part_pose, st.assembled)
        self._records.append((float(x.t[-1]), k, role, st.copy()))

    def _state_at(self, x: _Run, tau: float) -> _State:
        """The state run ``x``'s configuration at time ``tau`` is checked in: its own arm's
        grip as it started, the rest as the other arm's ends have left it by ``tau``."""
        recs = self._records
        i = bisect.bisect_right(self._record_times, tau + 1e-9) - 1
        # (not this run's own end, nor a later one of its arm: both come after it)
        while i > 0 and recs[i][2] == x.role and recs[i][1] >= x.k:
            i -= 1
        rec = recs[i][3]
        if rec is x.start or i <= self._start_record[x.k]:
            return x.start
        other = other_arm(x.role)
        T_tcp_part = {r: T for r, T in x.start.T_tcp_part.items() if r == x.role}
        if other in rec.T_tcp_part:
            T_tcp_part[other] = rec.T_tcp_part[other]
        return _State(
            {x.role: x.start.grips[x.role], other: rec.grips[other]},
            T_tcp_part,
            rec.part_pose,
            rec.assembled,
        )

    def _configs_of(self, x: _Run, timelines: dict[str, _ArmTimeline], first: bool) -> None:
        """Queue the configurations of run ``x``: its own checking samples and, while the
        other arm moves, the other arm's checking times too; each with the other arm, the
        part it carries and the state as they are at that instant."""
        R = self.report
        role, k, t = x.role, x.k, x.t
        other = other_arm(role)
        samples = list(x.dense[1:] if first else x.dense)
        extra = timelines[other].sample_times(float(t[0]), float(t[-1]))
        if extra and len(t) > 1:
            own = {d[3] for d in samples}
            for tau in extra:
                if tau in own:
                    continue
                i = int(np.clip(np.searchsorted(t, tau, side="right") - 1, 0, len(t) - 2))
                s = (tau - t[i]) / (t[i + 1] - t[i])
                q = x.q[i] + (x.q[i + 1] - x.q[i]) * s
                samples.append((i, q, float(x.ap[i] + (x.ap[i + 1] - x.ap[i]) * s), tau))
            samples.sort(key=lambda d: d[3])
        robot_o = self.arms[other].robot
        placed: dict[tuple[int, bool], NDArray] = {}
        touch = x.part if x.kind == "gripper" else None
        warned = False
        for row, q, a, tau in samples:
            st = self._state_at(x, tau)
            q_o, ap_o, active, key = timelines[other].at(tau)
            if active is None:
                if key not in placed:
                    placed[key] = robot_o.geometry_placements(q_o, ap_o)
                P_o = placed[key]
            else:
                P_o = robot_o.geometry_placements(q_o, ap_o)
            part_pose = st.part_pose
            carried = st.grips[other]
            if active is not None and active.moving and carried is not None:
                part_pose = {**part_pose, carried: robot_o.fk(q_o) @ st.T_tcp_part[other]}
            gripped = st.grips[role]
            if x.moving and gripped is not None and gripped == carried and not warned:
                self.fail("state", f"{role} arm moves {gripped} while the other arm grips it", k)
                warned = True
            R.configurations += 1
            self._bucket.append(len(self.configs))
            self.configs.append(
                (k, row, role, q, a, P_o, st.grips, st.T_tcp_part, part_pose, touch)
            )

    def check_pre_placed(self, part_pose: dict[str, Mat4]) -> list[str]:
        """The parts in place before the robots start: the first steps, flagged so and
        listed, not on the fixture, resting on the table top at their assembled pose.
        Returns them (the replay starts with them assembled)."""
        listed = list(self.plan["sequence"].get("pre_placed", []))
        flagged = [s["part"] for s in self.steps if s.get("pre_placed")]
        if flagged != listed or [s["part"] for s in self.steps[: len(listed)]] != listed:
            self.fail(
                "sequence",
                f"pre-placed parts {listed} are not the first steps flagged so ({flagged})",
            )
        table = next((ob for ob in self.plan["workcell"]["obstacles"] if ob["kind"] == "box"), None)
        for p in listed:
            if p in part_pose:
                self.fail("sequence", f"pre-placed part {p} also has a place on the fixture")
            if p not in self.parts:
                self.fail("sequence", f"pre-placed part {p} is not a part of the assembly")
                continue
            if table is not None:
                top = pose_from_json(table["pose"])[2, 3] + table["size_m"][2] / 2
                low = float(transform_points(self.goal[p], self.parts[p].mesh.vertices)[:, 2].min())
                if abs(low - top) > self.tol + 1e-3:
                    self.fail(
                        "sequence",
                        f"pre-placed part {p} is {(low - top) * 1e3:.2f} mm from the table top",
                    )
            part_pose[p] = self.goal[p]
        for p in self.parts:
            if p not in part_pose:  # (replayed from its goal pose, to go on checking)
                self.fail("fixture", f"{p} has no place on the fixture and is not pre-placed")
                part_pose[p] = self.goal[p]
        return [p for p in listed if p in self.parts]

    def on_its_way(self, k: int, part: str, part_pose: dict[str, Mat4]) -> bool:
        """True if ``part`` is let go of (or left) partway in, where its step allows it:
        on its screw or on its push's stretch (a violation if off them)."""
        return self.on_its_screw(k, part, part_pose) or self.on_its_push(k, part, part_pose)

    def on_its_push(self, k: int, part: str, part_pose: dict[str, Mat4]) -> bool:
        """True if ``part`` is pushed home (its step states a push), not yet at its goal
        and on the push's straight stretch: its goal pose shifted back against the push
        direction by up to the push's distance, within the grasp tolerance; a part pushed
        home let go of elsewhere is a violation."""
        push = self.pushed.get(part)
        if push is None:
            return False
        P, G = part_pose[part], self.goal[part]
        err = _pose_error(P, G)
        if err[0] <= self.grasp_m and err[1] <= self.grasp_rad:
            return False  # at the goal: it arrives
        off = self.push_offset(part, P)
        if off is not None:
            self.fail("grasp", f"{part} is let go {off} its push stretch", k)
        return True

    def push_offset(self, part: str, P: Mat4, back_m: float = np.inf) -> str | None:
        """How the part pose ``P`` is off its push's stretch (None if on it): farther out
        than the push's distance, beyond its goal, across the stretch, turned, or more
        than ``back_m`` out (pushed backwards)."""
        push = self.pushed[part]
        s, across, turned = self.push_coordinates(part, P)
        if across > self.grasp_m or turned > self.grasp_rad:
            return f"{across * 1e3:.2f} mm / {turned:.4f} rad off"
        if s > float(push["distance_m"]) + self.grasp_m or s < -self.grasp_m:
            return f"{s * 1e3:.2f} mm out, beyond the {float(push['distance_m']) * 1e3:.1f} mm of"
        if s > back_m + 1e-6:
            return f"pushed back {(s - back_m) * 1e3:.3f} mm along"
        return None

    def push_coordinates(self, part: str, P: Mat4) -> tuple[float, float, float]:
        """The part pose ``P`` against its push's stretch: how far out along it from the
        goal (m), how far across it (m), how far turned from the goal (rad)."""
        G = self.goal[part]
        u = -np.asarray(self.pushed[part]["direction_world"], float)  # the way out
        v = P[:3, 3] - G[:3, 3]
        out = float(v @ u)
        across = float(np.linalg.norm(v - out * u))
        return out, across, float(rotation_distance(P[:3, :3], G[:3, :3]))

    def start_push(
        self, k: int, role: str, part: str | None, q: NDArray, ap0: float, st: _State
    ) -> None:
        """A push trajectory (rows ``q``, jaw opening ``ap0`` at its start) starts: the part
        is its step's, let go of on its stretch (not gripped), the TCP at the stated push
        pose on it with a finger within the grasp tolerance of it; the part then moves with
        the TCP (``st`` says it is gripped), and every row keeps it on the stretch, never
        back out."""
        push = self.pushed.get(part) if part is not None else None
        if push is None or part is None:
            self.fail("state", f"push of {part!r}, whose step states no push", k)
            return
        if part in st.assembled or any(g == part for g in st.grips.values()):
            self.fail("state", f"push of {part}, which is assembled or gripped", k)
            return
        arm = self.arms[role]
        P = st.part_pose[part]
        T_tcp = arm.robot.fk(q[0])
        err = _pose_error(T_tcp, P @ pose_from_json(push["T_part_tcp"]))
        if err[0] > self.grasp_m or err[1] > self.grasp_rad:
            self.fail(
                "grasp",
                f"{role} TCP is {err[0] * 1e3:.2f} mm / {err[1]:.4f} rad from the push pose "
                f"of {part}",
                k,
            )
        body = self.parts[part]
        P_arm = self.arm_poses(arm, q[0], ap0)
        gap = min(
            coal.distance(
                arm.geometries[i],
                to_coal(P_arm[i]),
                body.geometry,
                to_coal(P),
                coal.DistanceRequest(),
                coal.DistanceResult(),
            )
            for i in range(len(arm.geometries))
            if arm.classes[i] == "finger"
        )
        if gap > self.grasp_m:
            self.fail("grasp", f"the {role} fingers start {gap * 1e3:.2f} mm from {part}", k)
        T_tcp_part = np.linalg.inv(T_tcp) @ P
        out = np.inf
        for row, x in enumerate(q):
            P_row = arm.robot.fk(x) @ T_tcp_part
            why = self.push_offset(part, P_row, out)
            if why is not None:
                self.fail("push", f"{part} is pushed {why} its stretch", k, row)
                break
            out = min(out, self.push_coordinates(part, P_row)[0])
        st.grips[role] = part
        st.T_tcp_part[role] = T_tcp_part

    def on_its_screw(self, k: int, part: str, part_pose: dict[str, Mat4]) -> bool:
        """True if ``part`` is screwed in (its step states a screw), not yet at its goal
        and where the stated screw puts it, within the grasp tolerance (it rests in its
        thread between wrist regrasps); a screwed part off its screw is a violation."""
        step = next((s for s in self.steps if s["part"] == part), None)
        screw = None if step is None else step.get("screw")
        if screw is None:
            return False
        P, G = part_pose[part], self.goal[part]
        err = _pose_error(P, G)
        if err[0] <= self.grasp_m and err[1] <= self.grasp_rad:
            return False  # at the goal: it arrives
        a = np.asarray(screw["axis_point_world_m"], float)
        u = np.asarray(screw["axis_direction_world"], float)
        pitch = float(screw["pitch_m"])
        D = P @ np.linalg.inv(G)  # the motion from the goal, world
        theta = 2.0 * np.pi * float((D[:3, 3] - a + D[:3, :3] @ a) @ u) / pitch
        off = _pose_error(P, screw_poses(a, u, pitch, [theta])[0] @ G)
        if off[0] > self.grasp_m or off[1] > self.grasp_rad:
            self.fail(
                "grasp",
                f"{part} is let go {off[0] * 1e3:.2f} mm / {off[1]:.4f} rad off its screw",
                k,
            )
        return True

    def arrive(self, k: int, part: str, part_pose: dict[str, Mat4], assembled: list[str]) -> None:
        """The part reached (inserted or released at) its assembled pose."""
        err = _pose_error(part_pose[part], self.goal[part])
        if err[0] > self.grasp_m or err[1] > self.grasp_rad:
            self.fail(
                "grasp",
                f"{part} ends {err[0] * 1e3:.2f} mm / {err[1]:.4f} rad from its assembled pose",
                k,
            )
        part_pose[part] = self.goal[part]
        assembled.append(part)

    def grasp(self, k: int, role: str, part: str, q: NDArray, part_pose: dict[str, Mat4]) -> None:
        """The TCP at gripper closing against the part pose × the planned grasp."""
        candidates = []
        for s in self.steps:
            inserts = role == assembling_arm(s)
            if inserts and s["part"] == part and s["assembling_grasp"] is not None:
                candidates.append(s["assembling_grasp"])
                regrasps = (s.get("screw") or {}).get("regrasps", [])
                candidates += [{"T_part_tcp": T} for T in regrasps]
            if not inserts and s["held"] == part and s["holding_grasp"] is not None:
                candidates.append(s["holding_grasp"])
        if not candidates:
            self.fail("grasp", f"the {role} arm grips {part}, which no step grips with it", k)
            return
        T_tcp = self.arms[role].robot.fk(q)
        errs = [
            _pose_error(T_tcp, part_pose[part] @ pose_from_json(g["T_part_tcp"]))
            for g in candidates
        ]
        best = min(errs, key=lambda e: e[0] / self.grasp_m + e[1] / self.grasp_rad)
        if best[0] > self.grasp_m or best[1] > self.grasp_rad:
            self.fail(
                "grasp",
                f"{role} TCP is {best[0] * 1e3:.2f} mm / {best[1]:.4f} rad from the planned "
                f"grasp of {part}",
                k,
            )


class _Gravity:
    """The validator's own test of whether parts stand under gravity: point contacts with
    Coulomb friction cones (second-order cones, cvxpy + Clarabel), each free part's force
    and torque about its centre of mass balanced. Contact points: per pair of touching
    parts, 48 points of its patch spread by farthest-point order from its centroid; on the
    table, the corners of the convex hull of each resting part's
    lowest vertices (no code shared with the planner's program)."""

    def __init__(self, asm: Any, gravity_m_s2: NDArray) -> None:
        from scipy.spatial import ConvexHull, QhullError

        self.asm, self.g = asm, np.asarray(gravity_m_s2, float)
        self.points: list[tuple[str | None, str, NDArray, NDArray]] = []  # (a, b, p, n a→b)
        for (a, b), c in asm.contacts.contacts.items():
            P, N = np.asarray(c.points_m, float), np.asarray(c.normals, float)
            if len(P) == 0:
                continue
            # spread over the patch (planar or not): the point nearest its centroid, then
            # each time the one farthest from those taken, 48 in all
            taken = [int(np.argmin(np.linalg.norm(P - P.mean(axis=0), axis=1)))]
            gap = np.linalg.norm(P - P[taken[0]], axis=1)
            while len(taken) < min(48, len(P)):
                taken.append(int(np.argmax(gap)))
                gap = np.minimum(gap, np.linalg.norm(P - P[taken[-1]], axis=1))
            for i in taken:
                self.points.append((a, b, P[i], N[i]))
        z0 = float(asm.bounds_m[0][2])
        up = np.array([0.0, 0.0, 1.0])
        for pid in asm.resting_on_ground():
            V = np.asarray(asm.part(pid).mesh.vertices, float)
            low = V[V[:, 2] <= z0 + asm.contact_eps_m]
            try:
                corners = low[ConvexHull(low[:, :2]).vertices] if len(low) >= 3 else low
            except QhullError:  # (collinear: a line contact)
                corners = low
            for q in corners:
                self.points.append((None, pid, np.array([q[0], q[1], z0]), up))

    def stands(self, present: frozenset[str], fixed: str | None, friction: float) -> bool:
        import cvxpy as cp

        free = sorted(p for p in present if p != fixed)
        if not free:
            return True
        row = {p: 6 * i for i, p in enumerate(free)}
        used = [
            c
            for c in self.points
            if c[1] in present
            and (c[0] is None or c[0] in present)
            and (c[0] in row or c[1] in row)
        ]
        A = np.zeros((6 * len(free), 3 * len(used)))
        for j, (a, b, point, _) in enumerate(used):
            for part, sign in ((b, 1.0), (a, -1.0)):
                if part not in row:
                    continue
                r = point - np.asarray(self.asm.part(part).mass.com_m, float)
                skew = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
                A[row[part] : row[part] + 3, 3 * j : 3 * j + 3] += sign * np.eye(3)
                A[row[part] + 3 : row[part] + 6, 3 * j : 3 * j + 3] += sign * skew
        weight = np.zeros(6 * len(free))
        for p, r0 in row.items():
            weight[r0 : r0 + 3] = self.asm.part(p).mass.mass_kg * self.g
        if not used:
            return False
        f = cp.Variable((len(used), 3))
        normals = np.array([c[3] for c in used])
        normal_part = cp.sum(cp.multiply(f, normals), axis=1)
        tangential = f - cp.multiply(cp.reshape(normal_part, (len(used), 1), order="C"), normals)
        cons = [A @ cp.reshape(f, (3 * len(used),), order="C") + weight == 0]
        cons.append(cp.SOC(friction * normal_part, tangential, axis=1))
        problem = cp.Problem(cp.Minimize(cp.sum(normal_part)), cons)
        try:
            problem.solve(solver=cp.CLARABEL)
        except cp.SolverError:
            return False
        return problem.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)


def holding_arm(step: dict[str, Any]) -> str:
    """The workcell arm that holds at a plan.json step (the other one inserts)."""
    return other_arm(assembling_arm(step))


def _pose_error(A: Mat4, B: Mat4) -> tuple[float, float]:
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3])), float(
        rotation_distance(A[:3, :3], B[:3, :3])
    )


def validate_plan(out: Path | str, max_violations: int = 50, jobs: int = 1) -> ValidationReport:
    """Re-check ``out/plan.json`` from the files alone; see the module docstring. The
    configurations are checked in ``jobs`` processes (the same report for any number)."""
    import jsonschema

    out = Path(out)
    t0 = time.perf_counter()
    path = out / "plan.json"
    if not path.is_file():
        raise ConfigError(
            f"{path} does not exist.", "Run `assemblyopt plan ASSEMBLY --out DIR` first."
        )
    try:
        plan = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(
            f"{path} is not valid JSON: {exc}.", "Re-run `assemblyopt plan`."
        ) from exc
    report = ValidationReport()
    schema = json.loads(files("assemblyopt").joinpath("schemas/plan.schema.json").read_text())
    errors = sorted(
        jsonschema.Draft202012Validator(schema).iter_errors(plan), key=lambda e: list(e.path)
    )
    if errors:
        for e in errors[:max_violations]:
            where = "/".join(map(str, e.path))
            report.violations.append(Violation("format", f"{where}: {e.message}"))
        report.seconds = time.perf_counter() - t0
        return report
    replay = _Replay(plan, out, report, max_violations)
    replay.run()
    replay.settle(jobs)
    report.seconds = time.perf_counter() - t0
    return report
