"""The physics scene of a plan: both arms, the parts, the fixture and the table in MuJoCo.

Robots are built body by body from the Pinocchio model of the plan's own URDFs (the same
model the planner and validator use): joint placements, axes, limits, inertias and the
collision geometry, so MuJoCo's kinematics equal Pinocchio's by construction (a test
checks the TCP to 1e-6 m). MuJoCo's own URDF compiler is not used because the preset
URDFs name ``package://`` meshes in formats it does not read, and a generic gripper
(UR, xArm) exists only in the project's Pinocchio model.

Arms follow position servos (stiffness and damping per joint, torques within the URDF's
effort limits) with gravity compensated; each finger is a force-limited servo (the
gripper's rated grip force) and the two fingers are coupled like the real mimic joint.
Parts are free bodies made of convex pieces (:mod:`assemblyopt.sim.decompose`) with the
domain's mass properties; the fixture is its top surface sampled as a height field (a
pickup mould is carved from above, so its surface is one height per point, and a height
field keeps every cavity, where a convex decomposition would fill the shallow ones), one
per part's pad so that a trial can misplace a pad with its part, and built as boxes: the
field's cells merged into rectangles of one height (a step of ``fixture_level_m``).
MuJoCo's own height fields are not used: it keeps at most 50 contacts per geom pair
(mjMAXCONPAIR), taken in grid order, so a flat-bottomed part on a 1 mm field was held
along its first rows only and tipped over them (car's part 2, 7.5° before the pick).

Contacts: parts touch everything; the table and fixture touch parts and hands; an arm
touches parts and the other arm; an arm does not touch itself (the plan is
self-collision free and the validator checks it) nor the table it stands on.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np
import pinocchio as pin
import trimesh
from numpy.typing import NDArray
from scipy.ndimage import grey_erosion

from assemblyopt.assembly import Assembly, MassProperties
from assemblyopt.coal_utils import bvh_triangles
from assemblyopt.geometry import Mat4, make_pose, matrix_from_quat_wxyz, quat_wxyz_from_matrix
from assemblyopt.robots import Robot
from assemblyopt.sim.decompose import ConvexPieces

# contact groups: a pair collides iff (ct1 & ca2) | (ct2 & ca1)
_ENV, _PART = 1, 2
_ARM = {"assemble": 4, "hold": 8}
_HAND = {"assemble": 16, "hold": 32}


def _affinity(bit: int) -> int:
    other = {"assemble": "hold", "hold": "assemble"}
    if bit == _ENV:
        return _PART | _HAND["assemble"] | _HAND["hold"]
    if bit == _PART:
        return 63
    for role, b in _ARM.items():
        if bit == b:
            return _PART | _ARM[other[role]] | _HAND[other[role]]
    for role, b in _HAND.items():
        if bit == b:
            return _ENV | _PART | _ARM[other[role]] | _HAND[other[role]]
    raise ValueError(bit)


#: part colours (RGB) in a scene with cameras, in part order: saturated hues far apart in
#: chromaticity, so that a part can be told from another by colour alone
PART_COLOURS: tuple[tuple[float, float, float], ...] = (
    (0.85, 0.15, 0.15),
    (0.15, 0.35, 0.85),
    (0.15, 0.7, 0.2),
    (0.85, 0.75, 0.1),
    (0.6, 0.2, 0.75),
    (0.1, 0.7, 0.75),
    (0.9, 0.45, 0.1),
    (0.85, 0.2, 0.55),
)


def _look_at(eye: NDArray, target: NDArray, up: NDArray) -> Mat4:
    """A camera pose at ``eye`` looking at ``target`` (MuJoCo cameras look along their
    −z, image up along +y), ``up`` roughly the image's up."""
    z = np.asarray(eye, float) - np.asarray(target, float)
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    return make_pose(np.column_stack([x, np.cross(z, x), z]), eye)


@dataclass(frozen=True)
class WristCameraMount:
    """A camera fixed to the hand (TCP frame: z along the approach, y along the finger
    opening): beside the hand, behind the fingertips, looking just past them where the
    held part meets what it goes into; image up along the finger opening (TCP y)."""

    eye_tcp_m: tuple[float, float, float] = (0.09, 0.0, -0.06)
    look_at_tcp_m: tuple[float, float, float] = (0.0, 0.0, 0.03)
    fovy_deg: float = 60.0
    width_px: int = 320
    height_px: int = 240

    @property
    def T_tcp_camera(self) -> Mat4:
        return _look_at(np.array(self.eye_tcp_m), np.array(self.look_at_tcp_m), [0.0, 1.0, 0.0])


@dataclass(frozen=True)
class PhysicsConfig:
    """Simulation settings (SI units). Friction coefficients as in the method's
    simulation (arm 1.0, parts 0.5, table 0.3); servo gains follow the effort limits."""

    timestep_s: float = 0.002
    friction_finger: float = 1.0
    friction_part: float = 0.5
    friction_table: float = 0.3
    #: joint stiffness = effort limit / this error (N·m/rad): full torque at 10 mrad
    servo_full_torque_error_rad: float = 0.01
    #: joint damping ratio: kv = 2ζ√(kp·M_jj), M at the robot's rest configuration
    servo_damping_ratio: float = 1.0
    joint_armature: float = 0.1
    joint_damping: float = 1.0
    finger_stiffness_n_m: float = 2000.0
    finger_damping_n_s_m: float = 100.0
    finger_armature_kg: float = 0.5
    #: height-field cell size of the fixture (m)
    fixture_cell_m: float = 0.001
    #: the fixture's boxes are the field's cells rounded down to a multiple of this (m)
    fixture_level_m: float = 1e-4
    #: contact solver softness (time constant s, damping ratio): stiffer than MuJoCo's
    #: default 0.02 s so that a 70 N grip sinks well under a millimetre
    contact_solref: tuple[float, float] = (0.005, 1.0)
    #: constraint impedance (dmin, dmax, width m, midpoint, power): close to 1, contacts
    #: and friction are hard (a frictional grip creeps less)
    contact_solimp: tuple[float, float, float, float, float] = (0.95, 0.99, 0.001, 0.5, 2.0)
    #: elliptic friction cones and impratio > 1 keep a frictional grip from creeping
    impratio: float = 10.0
    solver_iterations: int = 100
    #: MuJoCo's no-slip pass after the main solver: keeps a grip from creeping
    noslip_iterations: int = 0
    #: MuJoCo's sleeping islands: bodies at rest (parts waiting on the fixture) skip the
    #: dynamics until something touches them (3x faster on peg_beam, same outcomes)
    sleep: bool = True


@dataclass
class ArmHandles:
    """Indices of one arm in the compiled model."""

    qpos: NDArray[np.int64]
    qvel: NDArray[np.int64]
    actuators: NDArray[np.int64]
    finger_qpos: NDArray[np.int64]
    finger_actuators: NDArray[np.int64]
    tcp_site: int
    #: geom ids of the fingers (their contacts with a part are the grip)
    finger_geoms: frozenset[int]
    kp: NDArray[np.float64]
    kv: NDArray[np.float64]
    finger_max_force_n: float


@dataclass
class PartHandles:
    qpos: int  # first of the 7 free-joint coordinates
    qvel: int
    geoms: frozenset[int]
    #: its colour in rendered images (RGB in [0, 1])
    rgb: tuple[float, float, float] = (0.5, 0.5, 0.5)


@dataclass
class SimScene:
    """A compiled MuJoCo model of a plan and where everything is in it."""

    model: mujoco.MjModel
    arms: dict[str, ArmHandles]
    parts: dict[str, PartHandles]
    config: PhysicsConfig

    def new_data(self) -> mujoco.MjData:
        return mujoco.MjData(self.model)

    def part_pose(self, data: mujoco.MjData, part: str) -> Mat4:
        h = self.parts[part]
        quat = matrix_from_quat_wxyz(data.qpos[h.qpos + 3 : h.qpos + 7])
        return make_pose(quat, data.qpos[h.qpos : h.qpos + 3])

    def set_part_pose(self, data: mujoco.MjData, part: str, T: Mat4) -> None:
        h = self.parts[part]
        data.qpos[h.qpos : h.qpos + 3] = T[:3, 3]
        data.qpos[h.qpos + 3 : h.qpos + 7] = quat_wxyz_from_matrix(T[:3, :3])
        data.qvel[h.qvel : h.qvel + 6] = 0.0

    def tcp_pose(self, data: mujoco.MjData, role: str) -> Mat4:
        s = self.arms[role].tcp_site
        T = np.eye(4)
        T[:3, :3] = data.site_xmat[s].reshape(3, 3)
        T[:3, 3] = data.site_xpos[s]
        return T

    def aperture(self, data: mujoco.MjData, role: str) -> float:
        return float(data.qpos[self.arms[role].finger_qpos].sum())


def _body_inertia(body: mujoco.MjsBody, mass: float, com: NDArray, inertia: NDArray) -> None:
    body.explicitinertial = True
    body.mass = max(float(mass), 1e-3)
    body.ipos = np.asarray(com, float)
    J = np.asarray(inertia, float)
    floor = 1e-7
    body.fullinertia = [
        max(J[0, 0], floor),
        max(J[1, 1], floor),
        max(J[2, 2], floor),
        J[0, 1],
        J[0, 2],
        J[1, 2],
    ]


def _add_mesh_geom(
    spec: mujoco.MjSpec,
    body: mujoco.MjsBody,
    name: str,
    V: NDArray,
    F: NDArray,
    T: Mat4 | None = None,
) -> mujoco.MjsGeom:
    mesh = spec.add_mesh()
    mesh.name = name
    mesh.uservert = np.asarray(V, float).ravel().tolist()
    mesh.userface = np.asarray(F, np.int32).ravel().tolist()
    mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
    geom = body.add_geom()
    geom.name = name
    geom.type = mujoco.mjtGeom.mjGEOM_MESH
    geom.meshname = name
    if T is not None:
        geom.pos = T[:3, 3]
        geom.quat = quat_wxyz_from_matrix(T[:3, :3])
    return geom


def add_coal_geom(
    spec: mujoco.MjSpec, body: mujoco.MjsBody, name: str, geo: object, T: Mat4
) -> mujoco.MjsGeom:
    """A Coal collision geometry (box, sphere, cylinder, capsule; anything else as its
    triangles) as a geom of ``body`` at pose ``T`` in the body's frame."""
    kind = type(geo).__name__
    if kind not in ("Box", "Sphere", "Cylinder", "Capsule"):
        V, F = bvh_triangles(geo)
        return _add_mesh_geom(spec, body, name, V, F, T)
    geom = body.add_geom()
    geom.name = name
    if kind == "Box":
        geom.type = mujoco.mjtGeom.mjGEOM_BOX
        geom.size = np.asarray(geo.halfSide, float)  # type: ignore[attr-defined]
    elif kind == "Sphere":
        geom.type = mujoco.mjtGeom.mjGEOM_SPHERE
        geom.size = [geo.radius, 0, 0]  # type: ignore[attr-defined]
    else:
        geom.type = (
            mujoco.mjtGeom.mjGEOM_CYLINDER if kind == "Cylinder" else mujoco.mjtGeom.mjGEOM_CAPSULE
        )
        geom.size = [geo.radius, geo.halfLength, 0]  # type: ignore[attr-defined]
    geom.pos, geom.quat = T[:3, 3], quat_wxyz_from_matrix(T[:3, :3])
    return geom


def set_contact_parameters(
    model: mujoco.MjModel, solref: Sequence[float], solimp: Sequence[float]
) -> None:
    """Give every geom of a compiled model the scene's contact softness and no margin.
    MuJoCo mixes two geoms' equal values into the same, so every contact gets these,
    while its friction stays the larger of the two geoms' own (part 0.5, table 0.3,
    fingers 1.0, and a trial's friction scale). MuJoCo's global override
    (``mjENBL_OVERRIDE``) would set every contact's friction to ``opt.o_friction``
    (1.0) as well, and mujoco-warp does not take it."""
    model.geom_solref[:] = solref
    model.geom_solimp[:] = solimp
    model.geom_margin[:] = 0.0
    model.geom_gap[:] = 0.0


def _set_group(geom: mujoco.MjsGeom, bit: int, friction: float, condim: int = 3) -> None:
    geom.contype = bit
    geom.conaffinity = _affinity(bit)
    geom.friction = [friction, 0.005, 0.0001]
    geom.condim = condim
    geom.mass = 0.0
    geom.density = 0.0


def add_servo(
    spec: mujoco.MjSpec, name: str, joint: str, kp: float, kv: float, max_force: float
) -> None:
    """A position servo on ``joint``: force kp·(ctrl − q) − kv·q̇ within ±max_force."""
    act = spec.add_actuator()
    act.name = name
    act.target = joint
    act.trntype = mujoco.mjtTrn.mjTRN_JOINT
    act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
    act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
    act.gainprm = [kp] + [0.0] * 9
    act.biasprm = [0.0, -kp, -kv] + [0.0] * 7
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.forcerange = [-max_force, max_force]


def _add_robot(
    spec: mujoco.MjSpec, role: str, robot: Robot, cfg: PhysicsConfig, friction_scale: float
) -> dict:
    model = robot.model
    g = robot.spec.gripper
    arm_joints = set(robot.spec.arm_joints)
    bodies: dict[int, mujoco.MjsBody] = {0: spec.worldbody}
    joint_names: dict[int, str] = {}
    for j in range(1, model.njoints):
        M = model.jointPlacements[j]
        body = bodies[model.parents[j]].add_body()
        body.name = f"{role}/{model.names[j]}"
        body.pos = M.translation
        body.quat = quat_wxyz_from_matrix(M.rotation)
        Y = model.inertias[j]
        _body_inertia(body, Y.mass, Y.lever, Y.inertia)
        body.gravcomp = 1.0
        jm = model.joints[j]
        jd = jm.createData()
        jm.calc(jd, pin.neutral(model)[model.idx_qs[j] : model.idx_qs[j] + jm.nq])
        S = np.asarray(jd.S).reshape(6, -1)[:, 0]
        joint = body.add_joint()
        joint.name = f"{role}/{model.names[j]}"
        if np.linalg.norm(S[3:]) > 1e-9:
            joint.type = mujoco.mjtJoint.mjJNT_HINGE
            joint.axis = S[3:] / np.linalg.norm(S[3:])
        else:
            joint.type = mujoco.mjtJoint.mjJNT_SLIDE
            joint.axis = S[:3] / np.linalg.norm(S[:3])
        iq = model.idx_qs[j]
        lo, hi = float(model.lowerPositionLimit[iq]), float(model.upperPositionLimit[iq])
        if jm.nq == 1 and np.isfinite(lo) and np.isfinite(hi) and hi - lo < 1e3:
            joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
            joint.range = [lo, hi]
        finger = model.names[j] in g.finger_joints
        joint.armature = cfg.finger_armature_kg if finger else cfg.joint_armature
        joint.damping = [0.0 if finger else cfg.joint_damping, 0.0, 0.0]
        bodies[j] = body
        joint_names[j] = joint.name
        if model.names[j] not in arm_joints and not finger:
            raise ValueError(f"joint {model.names[j]} is neither an arm nor a finger joint")

    arm_bit, hand_bit = _ARM[role], _HAND[role]
    friction = cfg.friction_finger * friction_scale
    finger_geom_names = []
    for k, obj in enumerate(robot.geometry.geometryObjects):
        name = f"{role}/geom{k}_{obj.name}"
        geom = add_coal_geom(
            spec, bodies[obj.parentJoint], name, obj.geometry, obj.placement.homogeneous
        )
        cls_ = robot.body_classes[k]
        if cls_ == "finger":
            _set_group(geom, hand_bit, friction, condim=4)
            finger_geom_names.append(name)
        elif cls_ == "hand":
            _set_group(geom, hand_bit, friction)
        else:
            _set_group(geom, arm_bit, friction)

    # the TCP as a site
    fid = model.getFrameId(g.tcp_frame)
    frame = model.frames[fid]
    site = bodies[frame.parentJoint].add_site()
    site.name = f"{role}/tcp"
    site.pos = frame.placement.translation
    site.quat = quat_wxyz_from_matrix(frame.placement.rotation)

    # servos: arm joints (position, velocity feed-forward through the target), fingers
    kp: list[float] = []
    for name in robot.spec.arm_joints:
        j = model.getJointId(name)
        effort = float(model.effortLimit[model.idx_vs[j]])
        k = effort / cfg.servo_full_torque_error_rad
        # damping is set once compiled, from the joint's inertia
        add_servo(spec, f"{role}/servo/{name}", joint_names[j], k, 0.0, effort)
        kp.append(k)
    for name in g.finger_joints:
        j = model.getJointId(name)
        add_servo(
            spec,
            f"{role}/finger/{name}",
            joint_names[j],
            cfg.finger_stiffness_n_m,
            cfg.finger_damping_n_s_m,
            g.max_force_n,
        )
    # the fingers move together, as the real hand's mimic joint makes them
    first = joint_names[model.getJointId(g.finger_joints[0])]
    for name in g.finger_joints[1:]:
        eq = spec.add_equality()
        eq.type = mujoco.mjtEq.mjEQ_JOINT
        eq.name1 = joint_names[model.getJointId(name)]
        eq.name2 = first
        eq.data = [0.0, 1.0, 0, 0, 0] + [0.0] * (len(eq.data) - 5)
        eq.solref = [2 * cfg.timestep_s, 1.0]  # as stiff as the time step allows
    return {
        "joints": [joint_names[model.getJointId(n)] for n in robot.spec.arm_joints],
        "fingers": [joint_names[model.getJointId(n)] for n in g.finger_joints],
        "finger_geoms": finger_geom_names,
        "kp": np.array(kp),
        "max_force": g.max_force_n,
        "tcp_body": bodies[frame.parentJoint].name,
        "T_body_tcp": frame.placement.homogeneous,
    }


@dataclass(frozen=True)
class FixtureModel:
    """The fixture for the physics: its mould (metres, world frame), each part's pickup
    pose, and per part the error of the pad it sits in (a rigid world transform applied
    to that pad and, by the trial, to its part; missing: where the plan put it)."""

    mesh: trimesh.Trimesh
    T_world_pickup: dict[str, Mat4]
    pad_error: dict[str, Mat4] = field(default_factory=dict)


def fixture_heightfield(
    mesh: trimesh.Trimesh, cell_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], float]:
    """Top-surface heights of a fixture mesh on a grid (rows along y), with a border of
    zero height; returns (heights (nrow, ncol) m above z_min, cell centres' x, y, z_min)."""
    lo, hi = mesh.bounds
    nx = int(np.ceil((hi[0] - lo[0]) / cell_m)) + 3
    ny = int(np.ceil((hi[1] - lo[1]) / cell_m)) + 3
    cx, cy = (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2
    xs = cx + (np.arange(nx) - (nx - 1) / 2) * cell_m
    ys = cy + (np.arange(ny) - (ny - 1) / 2) * cell_m
    X, Y = np.meshgrid(xs, ys)
    origins = np.c_[X.ravel(), Y.ravel(), np.full(X.size, hi[2] + 0.01)]
    dirs = np.tile([0.0, 0.0, -1.0], (len(origins), 1))
    caster = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
    loc, idx, _ = caster.intersects_location(origins, dirs, multiple_hits=False)
    H = np.zeros(X.size)
    H[idx] = loc[:, 2] - lo[2]
    # each cell at the lowest of its neighbours: a height field interpolates across a
    # cell, which would slant a vertical cavity wall inwards and lift a curved floor into
    # the part; eroded, a cavity is at most one cell wider than the mould's, never narrower
    H = grey_erosion(H.reshape(ny, nx), size=(3, 3))
    H[0, :] = H[-1, :] = H[:, 0] = H[:, -1] = 0.0
    return np.clip(H, 0.0, None), xs, ys, float(lo[2])


def pad_heightfields(
    mesh: trimesh.Trimesh, footprints: dict[str, tuple[NDArray, NDArray]], cell_m: float
) -> dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """The fixture's height field split into one per part (the cells nearer that part's
    xy footprint (lo, hi) than any other's), each cropped to its cells with a border of
    zero height, so that a pad can be moved with its part; per part (heights m above the
    mould's lowest point, the world pose of the field's centre at that height)."""
    H, xs, ys, z0 = fixture_heightfield(mesh, cell_m)
    X, Y = np.meshgrid(xs, ys)
    names = sorted(footprints)
    dist = np.stack(
        [
            np.hypot(
                np.maximum(np.maximum(footprints[p][0][0] - X, X - footprints[p][1][0]), 0.0),
                np.maximum(np.maximum(footprints[p][0][1] - Y, Y - footprints[p][1][1]), 0.0),
            )
            for p in names
        ]
    )
    label = np.argmin(dist, axis=0)
    out = {}
    for k, p in enumerate(names):
        rows, cols = np.nonzero(label == k)
        r0, r1 = max(rows.min() - 1, 0), min(rows.max() + 2, H.shape[0])
        c0, c1 = max(cols.min() - 1, 0), min(cols.max() + 2, H.shape[1])
        Hk = np.where(label == k, H, 0.0)[r0:r1, c0:c1]
        Hk[0, :] = Hk[-1, :] = Hk[:, 0] = Hk[:, -1] = 0.0
        centre = ((xs[c0] + xs[c1 - 1]) / 2, (ys[r0] + ys[r1 - 1]) / 2, z0)
        out[p] = (Hk, make_pose(translation=centre))
    return out


def height_field_boxes(
    H: NDArray[np.float64], cell_m: float, level_m: float
) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """Boxes (centre, half extents; m, in the field's frame: its grid centred on the
    origin, heights from z = 0) standing on z = 0 whose tops are the field ``H`` (rows
    along y) rounded down to a multiple of ``level_m``: per row the runs of cells of
    one level, each run merged with the identical runs of the rows after it. Cells lower
    than one level get no box."""
    ny, nx = H.shape
    Q = np.floor(H / level_m + 1e-9).astype(np.int64)
    rects: list[tuple[int, int, int, int, int]] = []  # rows r0..r1, columns c0..c1, level
    open_runs: dict[tuple[int, int, int], int] = {}  # (c0, c1, level) -> first row
    for r in range(ny + 1):
        runs: list[tuple[int, int, int]] = []
        if r < ny:
            row = Q[r]
            edges = np.flatnonzero(np.diff(row)) + 1
            for c0, c1 in zip(np.r_[0, edges], np.r_[edges, nx] - 1, strict=True):
                if row[c0] > 0:
                    runs.append((int(c0), int(c1), int(row[c0])))
        still = {run: open_runs.pop(run) for run in runs if run in open_runs}
        for (c0, c1, q), r0 in open_runs.items():
            rects.append((r0, r - 1, c0, c1, q))
        open_runs = still | {run: r for run in runs if run not in still}
    boxes = []
    for r0, r1, c0, c1, q in sorted(rects):
        half = np.array([(c1 - c0 + 1) * cell_m / 2, (r1 - r0 + 1) * cell_m / 2, q * level_m / 2])
        centre = np.array(
            [
                ((c0 + c1) / 2 - (nx - 1) / 2) * cell_m,
                ((r0 + r1) / 2 - (ny - 1) / 2) * cell_m,
                half[2],
            ]
        )
        boxes.append((centre, half))
    return boxes


_PAD_CACHE: dict[str, dict[str, tuple[list[tuple[NDArray, NDArray]], Mat4]]] = {}


def _pad_boxes(
    fixture: FixtureModel, assembly: Assembly | None, cfg: PhysicsConfig
) -> dict[str, tuple[list[tuple[NDArray, NDArray]], Mat4]]:
    """Per part its pad's boxes and the pad's planned pose (:func:`pad_heightfields`,
    :func:`height_field_boxes`), computed once per process for a fixture, its pickup
    poses and the grid settings (the trials of a plan only move the pads)."""
    assert assembly is not None
    h = hashlib.sha256()
    h.update(np.asarray(fixture.mesh.vertices, float).tobytes())
    h.update(np.asarray(fixture.mesh.faces, np.int64).tobytes())
    footprints = {}
    for p, T in sorted(fixture.T_world_pickup.items()):
        V = np.asarray(assembly.part(p).mesh.vertices) @ T[:3, :3].T + T[:3, 3]
        footprints[p] = (V[:, :2].min(0), V[:, :2].max(0))
        h.update(p.encode() + np.asarray(footprints[p]).tobytes())
    h.update(repr((cfg.fixture_cell_m, cfg.fixture_level_m)).encode())
    key = h.hexdigest()
    if key not in _PAD_CACHE:
        _PAD_CACHE.clear()  # one fixture at a time
        _PAD_CACHE[key] = {
            p: (height_field_boxes(H, cfg.fixture_cell_m, cfg.fixture_level_m), T_centre)
            for p, (H, T_centre) in pad_heightfields(
                fixture.mesh, footprints, cfg.fixture_cell_m
            ).items()
        }
    return _PAD_CACHE[key]


def add_table_boxes(
    spec: mujoco.MjSpec, boxes: list[tuple[Mat4, NDArray]], group: int, friction: float
) -> None:
    """The workcell's table boxes ((centre pose, full size m)) as static geoms."""
    for k, (T, size) in enumerate(boxes):
        geom = spec.worldbody.add_geom()
        geom.name = f"table{k}"
        geom.type = mujoco.mjtGeom.mjGEOM_BOX
        geom.size = np.asarray(size, float) / 2
        geom.pos, geom.quat = T[:3, 3], quat_wxyz_from_matrix(T[:3, :3])
        _set_group(geom, group, friction)


def build_scene(
    robots: dict[str, Robot],
    assembly: Assembly | None,
    pieces: dict[str, ConvexPieces],
    table_boxes: list[tuple[Mat4, NDArray]],
    fixture: FixtureModel | None,
    config: PhysicsConfig | None = None,
    masses: dict[str, MassProperties] | None = None,
    friction_scale: float = 1.0,
    parts: list[str] | None = None,
    cameras: dict[str, WristCameraMount] | None = None,
) -> SimScene:
    """Compile the scene. ``pieces``: per part its convex pieces (part frame);
    ``table_boxes``: (centre pose, full size m); ``masses`` overrides the domain's mass
    properties per part; ``friction_scale`` multiplies every friction coefficient;
    ``parts``: the parts in the scene (default all), coloured by :data:`PART_COLOURS` in
    this order; ``cameras``: a wrist camera per arm role (named ``<role>/wrist``)."""
    cfg = config or PhysicsConfig()
    spec = mujoco.MjSpec()
    spec.modelname = f"assemblyopt_{assembly.name if assembly is not None else 'robots'}"
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    spec.compiler.autolimits = True
    spec.compiler.degree = False  # joint ranges in radians
    opt = spec.option
    opt.timestep = cfg.timestep_s
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.impratio = cfg.impratio
    opt.iterations = cfg.solver_iterations
    opt.noslip_iterations = cfg.noslip_iterations
    if cfg.sleep:
        opt.enableflags |= mujoco.mjtEnableBit.mjENBL_SLEEP
    spec.nconmax = 2000
    spec.njmax = 6000
    if cameras:
        spec.visual.global_.offwidth = max(c.width_px for c in cameras.values())
        spec.visual.global_.offheight = max(c.height_px for c in cameras.values())
        spec.visual.headlight.ambient = [0.5, 0.5, 0.5]
        spec.visual.headlight.diffuse = [0.5, 0.5, 0.5]

    add_table_boxes(spec, table_boxes, _ENV, cfg.friction_table * friction_scale)
    if fixture is not None:
        for p, (boxes, T_centre) in _pad_boxes(fixture, assembly, cfg).items():
            pad = spec.worldbody.add_body()
            pad.name = f"fixture/{p}"
            T = fixture.pad_error.get(p, np.eye(4)) @ T_centre
            pad.pos, pad.quat = T[:3, 3], quat_wxyz_from_matrix(T[:3, :3])
            for k, (centre, half) in enumerate(boxes):
                geom = pad.add_geom()
                geom.name = f"fixture/{p}/{k}"
                geom.type = mujoco.mjtGeom.mjGEOM_BOX
                geom.size, geom.pos = half, centre
                _set_group(geom, _ENV, cfg.friction_table * friction_scale)

    handles = {role: _add_robot(spec, role, r, cfg, friction_scale) for role, r in robots.items()}
    for role, mount in (cameras or {}).items():
        if role not in handles:
            raise ValueError(f"no arm {role!r} to mount a camera on")
        cam = spec.body(handles[role]["tcp_body"]).add_camera()
        cam.name = f"{role}/wrist"
        T = handles[role]["T_body_tcp"] @ mount.T_tcp_camera
        cam.pos, cam.quat = T[:3, 3], quat_wxyz_from_matrix(T[:3, :3])
        cam.fovy = mount.fovy_deg

    part_geoms: dict[str, list[str]] = {}
    part_rgb: dict[str, tuple[float, float, float]] = {}
    if parts is None:
        parts = [] if assembly is None else assembly.part_ids
    for pid in parts:
        assert assembly is not None
        mass = (masses or {}).get(pid, assembly.part(pid).mass)
        body = spec.worldbody.add_body()
        body.name = f"part/{pid}"
        _body_inertia(body, mass.mass_kg, mass.com_m, mass.inertia_kg_m2)
        fj = body.add_freejoint()
        fj.name = f"part/{pid}"
        names = []
        colour = part_rgb[pid] = PART_COLOURS[len(part_geoms) % len(PART_COLOURS)]
        for k, (V, F) in enumerate(pieces[pid].pieces):
            name = f"part/{pid}/{k}"
            geom = _add_mesh_geom(spec, body, name, V, F)
            _set_group(geom, _PART, cfg.friction_part * friction_scale)
            geom.rgba = [*colour, 1.0]
            names.append(name)
        part_geoms[pid] = names

    model = spec.compile()
    set_contact_parameters(model, cfg.contact_solref, cfg.contact_solimp)

    def gid(name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)

    def ids(kind: mujoco.mjtObj, names: list[str]) -> NDArray[np.int64]:
        return np.array([mujoco.mj_name2id(model, kind, n) for n in names], np.int64)

    arms = {}
    for role, h in handles.items():
        jids = ids(mujoco.mjtObj.mjOBJ_JOINT, h["joints"])
        fids = ids(mujoco.mjtObj.mjOBJ_JOINT, h["fingers"])
        spec_r = robots[role].spec
        arms[role] = ArmHandles(
            qpos=model.jnt_qposadr[jids],
            qvel=model.jnt_dofadr[jids],
            actuators=ids(
                mujoco.mjtObj.mjOBJ_ACTUATOR, [f"{role}/servo/{n}" for n in spec_r.arm_joints]
            ),
            finger_qpos=model.jnt_qposadr[fids],
            finger_actuators=ids(
                mujoco.mjtObj.mjOBJ_ACTUATOR,
                [f"{role}/finger/{n}" for n in spec_r.gripper.finger_joints],
            ),
            tcp_site=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"{role}/tcp"),
            finger_geoms=frozenset(gid(n) for n in h["finger_geoms"]),
            kp=h["kp"],
            kv=np.zeros(len(jids)),
            finger_max_force_n=float(h["max_force"]),
        )
    # servo damping: critical for each joint's own inertia at the rest configuration
    data = mujoco.MjData(model)
    for role, arm in arms.items():
        data.qpos[arm.qpos] = robots[role].rest_q
    mujoco.mj_forward(model, data)
    M = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, M)
    for arm in arms.values():
        arm.kv = 2.0 * cfg.servo_damping_ratio * np.sqrt(arm.kp * np.diag(M)[arm.qvel])
        model.actuator_biasprm[arm.actuators, 2] = -arm.kv
    parts = {}
    for pid, names in part_geoms.items():
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"part/{pid}")
        j = model.body_jntadr[b]
        parts[pid] = PartHandles(
            qpos=int(model.jnt_qposadr[j]),
            qvel=int(model.jnt_dofadr[j]),
            geoms=frozenset(gid(n) for n in names),
            rgb=part_rgb[pid],
        )
    return SimScene(
        model=model,
        arms=arms,
        parts=parts,
        config=cfg,
    )
