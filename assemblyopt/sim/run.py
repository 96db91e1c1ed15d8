"""Execute a finished plan in MuJoCo: trials, per-step outcomes, stability against the model.

:func:`simulate_plan` reads a plan folder, builds the scene once per trial (each trial
draws its own part placement on the fixture, friction and masses from the seed), runs
the chosen controller through the whole plan at the physics rate, and measures per step:

- success: the inserted part ends (after release and retract) within 1 mm and 2° of its
  assembled pose;
- the largest displacement of the parts already assembled during the step;
- the peak contact force on the inserted part from anything but the gripper's fingers;
- the slip of the part in the hand just before it is let go (against the planned grasp);
- whether the sub-assembly stood while no arm held it, next to the stability program's
  verdict for that state (``plan.json`` ``stability``).

Results are deterministic for a seed (MuJoCo is, on one thread); wall-clock figures go to
a separate record (``sim_stats.json``) so that ``sim.json`` is byte-identical across runs.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from assemblyopt.assembly import Assembly, MassProperties
from assemblyopt.errors import ConfigError
from assemblyopt.geometry import Mat4, make_pose, pose_from_json, rot_z, rotation_distance
from assemblyopt.io import write_json_atomic
from assemblyopt.plan import Frame, PlanFolder, timeline
from assemblyopt.sim.controllers import controller_class, make_controller
from assemblyopt.sim.decompose import ConvexPieces, DecompositionConfig, convex_pieces
from assemblyopt.sim.reference import PlanReference, StepWindow, plan_reference
from assemblyopt.sim.scene import (
    FixtureModel,
    GripStiction,
    PhysicsConfig,
    SimScene,
    WristCameraMount,
    build_scene,
)

SIM_FORMAT = "assemblyopt.sim/1"


@dataclass(frozen=True)
class Randomisation:
    """Per-trial variation (uniform draws). Placement: each part's pad (with the part in
    it) is off its planned place by a shift in x and y (±``placement_m``) and a turn about
    the vertical through the part's centre of mass (±``yaw_deg``, only if placement_m > 0):
    the part is where its pocket is, and the robot does not know it."""

    placement_m: float = 0.0
    yaw_deg: float = 2.0
    friction_scale: tuple[float, float] = (0.8, 1.2)
    mass_scale: tuple[float, float] = (0.9, 1.1)


@dataclass(frozen=True)
class SimConfig:
    trials: int = 1
    seed: int = 0
    controller: str = "open-loop"
    randomisation: Randomisation = field(default_factory=Randomisation)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    decomposition: DecompositionConfig = field(default_factory=DecompositionConfig)
    success_position_m: float = 1e-3
    success_angle_deg: float = 2.0
    #: a sub-assembly "stood" if no assembled part moved more than this while unheld
    stand_position_m: float = 2e-3
    stand_angle_deg: float = 2.0
    #: simulated time before the plan starts (parts settle on the fixture)
    settle_s: float = 0.5
    #: simulated time after the plan's end
    tail_s: float = 1.0
    record_dt_s: float = 0.02
    #: "mould": parts rest in the fixture's pockets by contact; "held": each part stays
    #: at its placement until the fingers squeeze it (an ideal fixture: isolates the
    #: execution from how well the mould holds the parts)
    fixture: str = "mould"
    jobs: int = 1

    def __post_init__(self) -> None:
        if self.trials < 1:
            raise ConfigError(f"trials = {self.trials}.", "Ask for at least one trial.")
        controller_class(self.controller)  # a typed error listing the valid names
        if self.fixture not in ("mould", "held"):
            raise ConfigError(f"unknown fixture model {self.fixture!r}.", "Use 'mould' or 'held'.")
        if self.randomisation.placement_m < 0:
            raise ConfigError("negative placement noise.", "Give the noise as a magnitude.")


@dataclass
class TrialVariation:
    friction_scale: float
    mass_scale: dict[str, float]
    placement: dict[str, list[float]]  # per part [dx m, dy m, dyaw rad]

    @classmethod
    def draw(cls, parts: list[str], r: Randomisation, rng: np.random.Generator) -> TrialVariation:
        f = float(rng.uniform(*r.friction_scale))
        mass = {p: float(rng.uniform(*r.mass_scale)) for p in parts}
        place = {}
        for p in parts:
            if r.placement_m > 0:
                dx, dy = rng.uniform(-r.placement_m, r.placement_m, 2)
                yaw = np.deg2rad(rng.uniform(-r.yaw_deg, r.yaw_deg))
            else:
                dx = dy = yaw = 0.0
            place[p] = [float(dx), float(dy), float(yaw)]
        return cls(f, mass, place)


@dataclass
class Recording:
    """What one trial recorded: times (s, plan clock), poses (n, parts, 4, 4),
    arm joint vectors and apertures per role, per-step peak forces."""

    t: NDArray[np.float64]
    poses: NDArray[np.float64]
    q: dict[str, NDArray[np.float64]]
    aperture: dict[str, NDArray[np.float64]]
    #: per physics step and part: normal force from non-finger contacts (N)
    force: NDArray[np.float64]
    #: per release time: (T_world_tcp, T_world_part) just before the fingers open
    release: dict[float, tuple[Mat4, Mat4]]
    part_ids: list[str]
    sim_s: float
    wall_s: float


def pose_error(A: Mat4, B: Mat4, point: NDArray | None = None) -> tuple[float, float]:
    """(distance m, angle rad) between two poses of a body: the distance between the two
    places of ``point`` (body frame; default its origin), and the angle between them.

    Measured at a part's centre of mass, not at its frame's origin (the assembly's,
    possibly far away, where a small turn would read as a large shift)."""
    p = np.zeros(3) if point is None else np.asarray(point, float)
    d = (A[:3, :3] @ p + A[:3, 3]) - (B[:3, :3] @ p + B[:3, 3])
    return float(np.linalg.norm(d)), rotation_distance(A[:3, :3], B[:3, :3])


#: symmetry axes found in this process, by a digest of the mesh, centre of mass and inertia
_SYMMETRY: dict[str, NDArray[np.float64] | None] = {}


def symmetry_axis(mesh: Any, com_m: NDArray, inertia: NDArray) -> NDArray[np.float64] | None:
    """The part's axis of rotational symmetry (unit, part frame, through its centre of
    mass), if it has one: the principal axis of inertia about which a turn of 5° moves no
    vertex off the part's surface by more than 2 % of its radius about that axis (0.1 mm
    at least; a faceted 16-gon cylinder moves 0.8 %, a square prism 9 %). None if no axis
    is such. Kept per process by content (every run of a plan asks for the same parts)."""
    V = np.asarray(mesh.vertices, float)
    F = np.asarray(mesh.faces, np.int64)
    c = np.asarray(com_m, float)
    h = hashlib.sha256()
    for a in (V, F, c, np.asarray(inertia, float)):
        h.update(np.ascontiguousarray(a).tobytes())
    key = h.hexdigest()
    if key not in _SYMMETRY:
        _SYMMETRY[key] = _symmetry_axis(V, F, c, np.asarray(inertia, float))
    axis = _SYMMETRY[key]
    return None if axis is None else axis.copy()


def _symmetry_axis(V: NDArray, F: NDArray, c: NDArray, inertia: NDArray) -> NDArray | None:
    """The search of :func:`symmetry_axis` (vertices, faces, centre of mass, inertia)."""
    import igl

    _, axes = np.linalg.eigh(np.asarray(inertia, float))
    for k in range(3):
        a = axes[:, k]
        radius = float(np.linalg.norm(np.cross(V - c, a), axis=1).max())
        turned = (V - c) @ Rotation.from_rotvec(np.deg2rad(5.0) * a).as_matrix().T + c
        off = np.abs(igl.signed_distance(turned, V, F)[0]).max()
        if off <= max(1e-4, 0.02 * radius):
            return a
    return None


def angle_error(A: Mat4, B: Mat4, axis: NDArray | None) -> float:
    """The angle (rad) between two orientations of a part; for a part with an axis of
    rotational symmetry, the swing of that axis only (a turn about it changes nothing)."""
    if axis is None:
        return rotation_distance(A[:3, :3], B[:3, :3])
    a1, a2 = A[:3, :3] @ axis, B[:3, :3] @ axis
    # atan2 of sine and cosine: exact near 0 (arccos of a dot product rounded to 1 - 1 ulp
    # gives 1.5e-8 rad for axes that are the same)
    return float(np.arctan2(np.linalg.norm(np.cross(a1, a2)), np.dot(a1, a2)))


def _misplacement(placement: list[float], com_world: NDArray) -> Mat4:
    """The world transform of a misplaced pad (and the part in it): a turn of ``yaw`` rad
    about the vertical through the part's centre of mass, then a shift (dx, dy) m."""
    dx, dy, yaw = placement
    to_com = make_pose(translation=com_world[:3])
    return (
        make_pose(translation=(dx, dy, 0.0))
        @ to_com
        @ make_pose(rot_z(yaw))
        @ np.linalg.inv(to_com)
    )


class Trial:
    """One run of the plan in a freshly built scene (``cameras``: wrist cameras per arm
    role, for the execution layer's advisors)."""

    def __init__(
        self,
        folder: PlanFolder,
        pieces: dict[str, ConvexPieces],
        config: SimConfig,
        variation: TrialVariation,
        cameras: dict[str, WristCameraMount] | None = None,
    ):
        self.folder = folder
        self.config = config
        self.variation = variation
        plan = folder.plan
        asm = folder.assembly
        masses = {}
        for p in asm.part_ids:
            m = asm.part(p).mass
            s = variation.mass_scale[p]
            masses[p] = MassProperties(
                m.mass_kg * s, m.volume_m3, m.density_kg_m3 * s, m.com_m, m.inertia_kg_m2 * s
            )
        tables = [
            (pose_from_json(o["pose"]), np.asarray(o["size_m"], float))
            for o in plan["workcell"]["obstacles"]
            if o["kind"] == "box"
        ]
        pick = {p: pose_from_json(v["T_world_part"]) for p, v in plan["fixture"]["parts"].items()}
        self.pad_error = {
            p: _misplacement(variation.placement[p], pick[p] @ np.r_[asm.part(p).mass.com_m, 1])
            for p in pick
        }
        fixture = None
        if folder.fixture is not None:
            fixture = FixtureModel(folder.fixture, pick, self.pad_error)
        self.scene: SimScene = build_scene(
            folder.robots,
            asm,
            pieces,
            tables,
            fixture,
            config.physics,
            masses,
            variation.friction_scale,
            cameras=cameras,
        )
        self.ref: PlanReference = plan_reference(plan, config.physics.timestep_s, config.tail_s)
        self.controller = make_controller(config.controller, self.scene, self.ref)

    def initial_state(self, data: mujoco.MjData) -> None:
        plan, sc = self.folder.plan, self.scene
        for role, arm in sc.arms.items():
            data.qpos[arm.qpos] = self.ref.arms[role].q[0]
            data.qpos[arm.finger_qpos] = self.ref.arms[role].aperture[0] / 2
        pre = set(plan["sequence"].get("pre_placed", []))
        goal = {p: pose_from_json(v["T_world_goal"]) for p, v in plan["assembly"]["parts"].items()}
        pick = {p: pose_from_json(v["T_world_part"]) for p, v in plan["fixture"]["parts"].items()}
        for p in sc.parts:
            if p in pre or p not in pick:
                sc.set_part_pose(data, p, goal[p])
                continue
            sc.set_part_pose(data, p, self.pad_error[p] @ pick[p])
        mujoco.mj_forward(sc.model, data)
        # a part that would overlap the fixture (a finger cavity of a neighbour's
        # misplaced pad, ...) rests on it, not inside it
        part_geoms = frozenset().union(*(h.geoms for h in sc.parts.values()))
        for p in sc.parts:
            if p in pre:
                continue
            for _ in range(60):
                depth = _depth(sc.parts[p].geoms, part_geoms, data)
                if depth < 2e-4:
                    break
                data.qpos[sc.parts[p].qpos + 2] += depth + 1e-4
                mujoco.mj_forward(sc.model, data)

    def run(self, progress: Callable[[float], None] | None = None) -> Recording:
        sc, ref, cfg = self.scene, self.ref, self.config
        model = sc.model
        data = sc.new_data()
        self.initial_state(data)
        dt = model.opt.timestep
        parts = list(sc.parts)
        n_parts = len(parts)
        # geom -> part index (-1: not a part); finger geoms
        owner = np.full(model.ngeom, -1, np.int64)
        for i, p in enumerate(parts):
            owner[list(sc.parts[p].geoms)] = i
        finger = np.zeros(model.ngeom, bool)
        for arm in sc.arms.values():
            finger[list(arm.finger_geoms)] = True
        every = max(1, round(cfg.record_dt_s / dt))
        n_rec = ref.n_steps // every + 1
        rec_t = np.zeros(n_rec)
        rec_pose = np.zeros((n_rec, n_parts, 4, 4))
        rec_q = {r: np.zeros((n_rec, len(a.qpos))) for r, a in sc.arms.items()}
        rec_ap = {r: np.zeros(n_rec) for r in sc.arms}
        force = np.zeros((ref.n_steps, n_parts))
        # physics step -> (release time, part, the arm letting go)
        releases: dict[int, tuple[float, str, str]] = {}
        for w in ref.steps:
            for t_rel in w.releases:
                releases[max(ref.index(t_rel) - 1, 0)] = (t_rel, w.part, w.arm)
        release_snap: dict[float, tuple[Mat4, Mat4]] = {}
        # fixture "held": each part stays at its placement until the fingers squeeze it
        pinned: list[tuple[slice, slice, NDArray, int]] = []
        if cfg.fixture == "held":
            pre = set(self.folder.plan["sequence"].get("pre_placed", []))
            inserter = {w.part: w.arm for w in ref.steps}
            for p in parts:
                grips = [g for g in ref.grips if g.part == p and g.role == inserter.get(p)]
                if p in pre or not grips:
                    continue
                h = sc.parts[p]
                qs, vs = slice(h.qpos, h.qpos + 7), slice(h.qvel, h.qvel + 6)
                pinned.append((qs, vs, data.qpos[qs].copy(), ref.index(grips[0].t_start)))
        stiction = GripStiction(sc)
        start = time.perf_counter()
        for _ in range(round(cfg.settle_s / dt)):
            self.controller.apply(0, data)
            mujoco.mj_step(model, data)
            stiction.update(data)
            for qs, vs, q0, _ in pinned:
                data.qpos[qs], data.qvel[vs] = q0, 0.0
        j = 0
        for k in range(ref.n_steps):
            self.controller.apply(k, data)
            mujoco.mj_step(model, data)
            stiction.update(data)
            for qs, vs, q0, until in pinned:
                if k < until:
                    data.qpos[qs], data.qvel[vs] = q0, 0.0
            nc = data.ncon
            if nc:
                geom = data.contact.geom[:nc]
                fn = data.efc_force[data.contact.efc_address[:nc]]
                fn = np.where(data.contact.efc_address[:nc] >= 0, fn, 0.0)
                for side, other in ((0, 1), (1, 0)):
                    who = owner[geom[:, side]]
                    ok = (who >= 0) & ~finger[geom[:, other]]
                    if ok.any():
                        force[k] += np.bincount(who[ok], weights=fn[ok], minlength=n_parts)
            if k in releases:
                t_rel, part, arm = releases[k]
                release_snap[t_rel] = (sc.tcp_pose(data, arm), sc.part_pose(data, part))
            if k % every == 0:
                rec_t[j] = ref.t(k)
                for i, p in enumerate(parts):
                    rec_pose[j, i] = sc.part_pose(data, p)
                for r, a in sc.arms.items():
                    rec_q[r][j] = data.qpos[a.qpos]
                    rec_ap[r][j] = sc.aperture(data, r)
                j += 1
                if progress is not None and j % 50 == 0:
                    progress(ref.t(k))
        wall = time.perf_counter() - start
        sim_s = (ref.n_steps + round(cfg.settle_s / dt)) * dt
        return Recording(
            t=rec_t[:j],
            poses=rec_pose[:j],
            q={r: v[:j] for r, v in rec_q.items()},
            aperture={r: v[:j] for r, v in rec_ap.items()},
            force=force,
            release=release_snap,
            part_ids=parts,
            sim_s=sim_s,
            wall_s=wall,
        )


def _depth(geoms: frozenset[int], all_parts: frozenset[int], data: mujoco.MjData) -> float:
    """Deepest penetration (m) of the part made of ``geoms`` into anything but a part
    (``all_parts``: the geoms of every part)."""
    depth = 0.0
    for c in data.contact[: data.ncon]:
        a, b = int(c.geom[0]), int(c.geom[1])
        if (a in geoms and b not in all_parts) or (b in geoms and a not in all_parts):
            depth = max(depth, -float(c.dist))
    return depth


def _r(x: float, nd: int = 6) -> float:
    return float(round(float(x), nd))


def _mean_displacement(Ds: list[Mat4]) -> Mat4:
    """The mean of small rigid displacements (translations averaged, rotations by their
    mean rotation vector); identity for none."""
    D = np.eye(4)
    if Ds:
        D[:3, :3] = Rotation.from_rotvec(
            np.mean([Rotation.from_matrix(X[:3, :3]).as_rotvec() for X in Ds], axis=0)
        ).as_matrix()
        D[:3, 3] = np.mean([X[:3, 3] for X in Ds], axis=0)
    return D


def mates_displacement(poses: dict[str, Mat4], goal: dict[str, Mat4], mates: list[str]) -> Mat4:
    """Where the parts a part mates with are against their goals: the mean rigid
    displacement ``poses[p] · goal[p]⁻¹`` over ``mates`` (identity for none). The part's
    assembled pose is ``D · goal[part]``: where its mates actually are."""
    return _mean_displacement([poses[p] @ np.linalg.inv(goal[p]) for p in mates])


def step_outcomes(
    plan: dict[str, Any],
    ref: PlanReference,
    rec: Recording,
    config: SimConfig,
    neighbours: dict[str, list[str]],
    symmetry: dict[str, NDArray | None] | None = None,
) -> list[dict[str, Any]]:
    """Per sequence step: success, errors, forces, slip, stood vs the stability model.
    ``neighbours``: per part the parts it touches when assembled; ``symmetry``: per part
    its axis of rotational symmetry or None (:func:`symmetry_axis`): the angle error of
    such a part is the swing of its axis."""
    symmetry = symmetry or {}
    com = {p: np.asarray(v["mass"]["com_m"], float) for p, v in plan["assembly"]["parts"].items()}
    goal = {p: pose_from_json(v["T_world_goal"]) for p, v in plan["assembly"]["parts"].items()}
    seq = plan["sequence"]["steps"]
    index = {p: i for i, p in enumerate(rec.part_ids)}
    verdicts = {int(s["step"]): s for s in plan.get("stability", {}).get("steps", [])}
    pre = list(plan["sequence"].get("pre_placed", []))
    out = []
    windows = ref.steps
    as_planned = True
    for n, w in enumerate(windows):
        k_end = int(np.searchsorted(rec.t, w.t_end + 1e-9))
        k_end = min(k_end, len(rec.t) - 1)
        k_start = min(int(np.searchsorted(rec.t, w.t_start)), len(rec.t) - 1)
        T_end = rec.poses[k_end, index[w.part]]
        before = pre + [s["part"] for s in seq[: w.step] if not s.get("pre_placed")]
        # the assembled pose where the parts it mates with actually are (their mean
        # rigid displacement from their own goals; the world if none is in place yet)
        mates = [p for p in neighbours.get(w.part, []) if p in before]
        D = mates_displacement({p: rec.poses[k_end, index[p]] for p in mates}, goal, mates)
        c = com[w.part]
        pos_err, _ = pose_error(T_end, D @ goal[w.part], c)
        world_err, _ = pose_error(T_end, goal[w.part], c)
        ang_err = angle_error(T_end, D @ goal[w.part], symmetry.get(w.part))
        world_ang = angle_error(T_end, goal[w.part], symmetry.get(w.part))
        ok = pos_err <= config.success_position_m and np.rad2deg(ang_err) <= (
            config.success_angle_deg
        )
        disp, rot = 0.0, 0.0
        for p in before:
            P = rec.poses[k_start : k_end + 1, index[p]]
            c = np.r_[com[p], 1.0]
            d = np.linalg.norm((P @ c)[:, :3] - (P[0] @ c)[:3], axis=1).max()
            a = max(rotation_distance(P[0, :3, :3], R) for R in P[:, :3, :3])
            disp, rot = max(disp, float(d)), max(rot, a)
        i0, i1 = ref.index(w.insert_start or w.t_start), ref.index(w.t_end)
        peak = float(rec.force[i0 : i1 + 1, index[w.part]].max()) if i1 >= i0 else 0.0
        slip_mm = slip_deg = None
        if w.releases and w.releases[-1] in rec.release:
            T_tcp, T_part = rec.release[w.releases[-1]]
            planned = pose_from_json(seq[w.step]["assembling_grasp"]["T_part_tcp"])
            # where the part is in the hand against where the plan holds it (at its CoM)
            got = np.linalg.inv(T_tcp) @ T_part
            e_p, e_a = pose_error(got, np.linalg.inv(planned), com[w.part])
            slip_mm, slip_deg = _r(e_p * 1e3, 3), _r(np.rad2deg(e_a), 3)
            # a screwed part is regripped: its grasp at the last release is another one
            if seq[w.step].get("screw"):
                slip_mm = slip_deg = None
        as_planned = as_planned and bool(ok)
        nxt = windows[n + 1] if n + 1 < len(windows) else None
        stood = _stood(ref, rec, w, nxt, before, config, com)
        verdict = verdicts.get(w.step, {}).get("without_hold", {}).get("stands")
        failure = None
        if not ok:
            failure = (
                f"{w.part} ended {pos_err * 1e3:.2f} mm and {np.rad2deg(ang_err):.2f}° from its "
                f"assembled pose on {', '.join(mates) or 'the table'} (limits "
                f"{config.success_position_m * 1e3:g} mm, {config.success_angle_deg:g}°)"
            )
        out.append(
            {
                "step": w.step,
                "part": w.part,
                "held": seq[w.step]["held"],
                "success": bool(ok),
                "position_error_mm": _r(pos_err * 1e3, 3),
                "angle_error_deg": _r(np.rad2deg(ang_err), 3),
                "world_position_error_mm": _r(world_err * 1e3, 3),
                "world_angle_error_deg": _r(np.rad2deg(world_ang), 3),
                "assembled_displacement_mm": _r(disp * 1e3, 3),
                "assembled_rotation_deg": _r(np.rad2deg(rot), 3),
                "peak_contact_force_n": _r(peak, 2),
                "slip_mm": slip_mm,
                "slip_deg": slip_deg,
                "stood_unheld": stood,
                "stability_model_stands": verdict,
                "as_planned": as_planned,
                "failure": failure,
            }
        )
    return out


def _stood(
    ref: PlanReference,
    rec: Recording,
    w: StepWindow,
    nxt: StepWindow | None,
    assembled_before: list[str],
    config: SimConfig,
    com: dict[str, NDArray],
) -> bool | None:
    """Did the state after step ``w`` stand while no arm gripped any of its parts?
    None if it was never left unheld for 0.3 s."""
    parts = [*assembled_before, w.part]
    if not w.releases:
        return None
    t0 = w.releases[-1] + 0.3
    t1 = (nxt.insert_start if nxt is not None and nxt.insert_start else rec.t[-1]) - 1e-9
    index = {p: i for i, p in enumerate(rec.part_ids)}
    ks = [k for k in range(len(rec.t)) if t0 <= rec.t[k] <= t1]
    unheld = [k for k in ks if not (ref.gripped(rec.t[k]) & set(parts))]
    if len(unheld) * (rec.t[1] - rec.t[0] if len(rec.t) > 1 else 0.0) < 0.3:
        return None
    worst_p, worst_a = 0.0, 0.0
    run_start = None
    prev = None
    for k in unheld:
        if prev is None or k != prev + 1:
            run_start = k
        for p in parts:
            e_p, e_a = pose_error(rec.poses[k, index[p]], rec.poses[run_start, index[p]], com[p])
            worst_p, worst_a = max(worst_p, e_p), max(worst_a, e_a)
        prev = k
    return bool(
        worst_p <= config.stand_position_m and np.rad2deg(worst_a) <= config.stand_angle_deg
    )


def decompose_parts(
    assembly: Assembly,
    parts: list[str],
    config: DecompositionConfig,
    progress: Callable[[str, float], None] | None = None,
) -> dict[str, ConvexPieces]:
    """The convex pieces of each of ``parts`` (cached by mesh digest)."""
    out = {}
    for p in parts:
        if progress is not None:
            progress(f"convex decomposition of {p}", 0.0)
        out[p] = convex_pieces(assembly.part(p).mesh, config)
    return out


def _run_trial(args: tuple[str, SimConfig, int]) -> tuple[dict[str, Any], dict[str, Any]]:
    out, config, trial = args
    folder = PlanFolder.load(out)
    pieces = decompose_parts(folder.assembly, folder.assembly.part_ids, config.decomposition)
    return run_trial(folder, pieces, config, trial)


def run_trial(
    folder: PlanFolder,
    pieces: dict[str, ConvexPieces],
    config: SimConfig,
    trial: int,
    progress: Callable[[float], None] | None = None,
    keep: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """One trial: (its sim.json record, its wall-clock record). ``keep`` receives the
    scene, reference and recording (for the viewer and pictures)."""
    rng = np.random.default_rng([config.seed, trial])
    variation = TrialVariation.draw(folder.assembly.part_ids, config.randomisation, rng)
    t_build = time.perf_counter()
    sim = Trial(folder, pieces, config, variation)
    build_s = time.perf_counter() - t_build
    rec = sim.run(progress)
    contacts = folder.assembly.contacts
    neighbours = {p: contacts.neighbours(p) for p in folder.assembly.part_ids}
    symmetry = {}
    for p in folder.assembly.part_ids:
        part = folder.assembly.part(p)
        symmetry[p] = symmetry_axis(part.mesh, part.mass.com_m, part.mass.inertia_kg_m2)
    steps = step_outcomes(folder.plan, sim.ref, rec, config, neighbours, symmetry)
    if keep is not None:
        keep.update(scene=sim.scene, reference=sim.ref, recording=rec)
    record = {
        "trial": trial,
        "variation": {
            "friction_scale": _r(variation.friction_scale),
            "mass_scale": {p: _r(v) for p, v in variation.mass_scale.items()},
            "placement": {p: [_r(x, 7) for x in v] for p, v in variation.placement.items()},
        },
        "success": all(s["success"] for s in steps),
        "steps": steps,
        "simulated_s": _r(rec.sim_s, 3),
    }
    stats = {
        "trial": trial,
        "build_s": round(build_s, 3),
        "wall_s": round(rec.wall_s, 3),
        "real_time_factor": round(rec.sim_s / max(rec.wall_s, 1e-9), 3),
    }
    return record, stats


def summarise(plan: dict[str, Any], trials: list[dict[str, Any]]) -> dict[str, Any]:
    """Success rate per step and the stability agreement table over all trials."""
    per_step: dict[int, dict[str, Any]] = {}
    agree = {"stands_stood": 0, "stands_fell": 0, "falls_stood": 0, "falls_fell": 0}
    untested = off_plan = 0
    for tr in trials:
        for s in tr["steps"]:
            e = per_step.setdefault(s["step"], {"step": s["step"], "part": s["part"], "ok": 0})
            e["ok"] += int(s["success"])
            model, sim = s["stability_model_stands"], s["stood_unheld"]
            if model is None or sim is None:
                untested += 1
                continue
            if not s["as_planned"]:  # the physics judged another state than the model
                off_plan += 1
                continue
            agree[f"{'stands' if model else 'falls'}_{'stood' if sim else 'fell'}"] += 1
    n = len(trials)
    steps = [
        {"step": e["step"], "part": e["part"], "success_rate": _r(e["ok"] / n, 4)}
        for e in sorted(per_step.values(), key=lambda e: e["step"])
    ]
    return {
        "trials": n,
        "plan_success_rate": _r(sum(t["success"] for t in trials) / n, 4),
        "steps": steps,
        "stability_agreement": {
            **agree,
            "agreement_rate": _r(
                (agree["stands_stood"] + agree["falls_fell"]) / max(sum(agree.values()), 1), 4
            ),
            "not_tested": untested,
            "not_as_planned": off_plan,
        },
    }


@dataclass
class SimulationResult:
    sim: dict[str, Any]
    stats: dict[str, Any]
    #: the plan folder as read, and trial 0's scene, reference and recording
    folder: PlanFolder
    keep: dict[str, Any] = field(default_factory=dict)


def simulate_plan(
    out: Path | str,
    config: SimConfig | None = None,
    progress: Callable[[str, float], None] | None = None,
) -> SimulationResult:
    """Run ``config.trials`` trials of the plan in folder ``out`` (trial 0 in this
    process, kept for the viewer; the others over ``config.jobs`` processes)."""
    config = config or SimConfig()
    folder = PlanFolder.load(out)
    t0 = time.perf_counter()
    pieces = decompose_parts(
        folder.assembly, folder.assembly.part_ids, config.decomposition, progress
    )
    decompose_s = time.perf_counter() - t0
    decomposition = {
        p: {
            "pieces": len(c),
            "splits": c.splits,
            "hull_fallbacks": c.hull_fallbacks,
            "refined": c.refined,
            "seconds": round(c.seconds, 2),
            "cached": c.cached,
        }
        for p, c in pieces.items()
    }
    keep: dict[str, Any] = {}

    def tick(t: float) -> None:
        if progress is not None:
            progress("trial 0", t)

    first = run_trial(folder, pieces, config, 0, tick, keep)
    results = [first]
    rest = list(range(1, config.trials))
    if rest and config.jobs > 1:
        with ProcessPoolExecutor(max_workers=config.jobs) as pool:
            for k, r in enumerate(pool.map(_run_trial, [(str(out), config, t) for t in rest])):
                results.append(r)
                if progress is not None:
                    progress(f"trial {k + 1} of {config.trials}", 0.0)
    else:
        for t in rest:
            results.append(run_trial(folder, pieces, config, t))
            if progress is not None:
                progress(f"trial {t} of {config.trials}", 0.0)
    trials = [r[0] for r in results]
    cfg = asdict(config)
    cfg.pop("jobs")
    sim = {
        "format": SIM_FORMAT,
        "plan": {
            "assembly": folder.plan["assembly"]["name"],
            "plan_json_sha256": hashlib.sha256((Path(out) / "plan.json").read_bytes()).hexdigest(),
        },
        "config": cfg,
        "model": {
            "timestep_s": config.physics.timestep_s,
            "parts": {
                p: {k: d[k] for k in ("pieces", "splits", "hull_fallbacks", "refined")}
                for p, d in decomposition.items()
            },
            "fixture": "boxes from a height field per pad" if folder.fixture is not None else None,
        },
        "summary": summarise(folder.plan, trials),
        "trials": trials,
    }
    stats = {
        "decomposition": decomposition,
        "decomposition_s": round(decompose_s, 2),
        "trials": [r[1] for r in results],
        "real_time_factor_median": float(np.median([r[1]["real_time_factor"] for r in results])),
    }
    return SimulationResult(sim, stats, folder, keep)


def recorded_frames(
    folder: PlanFolder, rec: Recording, fps: float = 10.0, times: list[float] | None = None
) -> list[Frame]:
    """The recording as viewer frames at ``fps`` (or at the recorded instants nearest
    ``times``): simulated arm joints, apertures and part poses; part states (colours) as
    the plan has them at that time."""
    if times is None:
        step = max(1, round(1.0 / (fps * (rec.t[1] - rec.t[0])))) if len(rec.t) > 1 else 1
        ks = list(range(0, len(rec.t), step))
    else:
        ks = [min(int(np.searchsorted(rec.t, t)), len(rec.t) - 1) for t in times]
    planned = timeline(folder.plan, folder.robots, rec.t[ks])
    out = []
    for k, f in zip(ks, planned, strict=True):
        out.append(
            Frame(
                t=float(rec.t[k]),
                q={r: rec.q[r][k].copy() for r in rec.q},
                aperture={r: float(rec.aperture[r][k]) for r in rec.aperture},
                poses={p: rec.poses[k, i].copy() for i, p in enumerate(rec.part_ids)},
                states=f.states,
            )
        )
    return out


def write_simulation(
    out: Path | str,
    config: SimConfig | None = None,
    progress: Callable[[str, float], None] | None = None,
) -> SimulationResult:
    """:func:`simulate_plan`, then write ``sim.json`` (deterministic), ``sim_stats.json``
    (wall-clock figures), ``sim.html`` (trial 0 replayed) and ``sim_steps/`` (trial 0 at
    the end of each insertion, with a close-up of the assembly) into ``out`` (atomic)."""
    from assemblyopt.report.pictures import step_pictures
    from assemblyopt.report.viewer import write_viewer

    out = Path(out)
    result = simulate_plan(out, config, progress)
    write_json_atomic(out / "sim.json", result.sim)
    write_json_atomic(out / "sim_stats.json", result.stats)
    folder = result.folder
    rec = result.keep["recording"]
    write_viewer(folder, frames=recorded_frames(folder, rec), name="sim.html")
    step_pictures(
        folder,
        frames_at=lambda times: recorded_frames(folder, rec, times=times),
        subdir="sim_steps",
    )
    return result


def settle(
    assembly: Assembly,
    present: list[str],
    seconds: float = 1.5,
    physics: PhysicsConfig | None = None,
    decomposition: DecompositionConfig | None = None,
) -> dict[str, tuple[float, float]]:
    """Let the parts ``present`` go at their assembled poses on a table (top at z = 0 in
    the assembly's frame) with no arm; per part, how far it moved in ``seconds``: (m at
    its centre of mass, rad). The physics' answer to "does this sub-assembly stand?"."""
    pieces = decompose_parts(assembly, present, decomposition or DecompositionConfig())
    lo, hi = assembly.bounds_m
    size = np.r_[(hi - lo)[:2] + 1.0, 0.05]
    table = (make_pose(translation=(*((lo + hi) / 2)[:2], -0.025)), size)
    scene = build_scene({}, assembly, pieces, [table], None, physics, parts=present)
    data = scene.new_data()
    for p in present:
        scene.set_part_pose(data, p, np.eye(4))
    for _ in range(round(seconds / scene.model.opt.timestep)):
        mujoco.mj_step(scene.model, data)
    return {
        p: pose_error(scene.part_pose(data, p), np.eye(4), assembly.part(p).mass.com_m)
        for p in present
    }
