"""The physics scene of a plan: both arms, the parts, the fixture and the table in MuJoCo.

Robots are built body by body from the Pinocchio model of the plan's own URDFs (the same
model the planner and validator use): joint placements, axes, limits, inertias and the
collision geometry, so MuJoCo's kinematics equal Pinocchio's by construction (a test
checks the TCP to 1e-6 m). MuJoCo's own URDF compiler is not used because the preset
URDFs name ``package://`` meshes in formats it does not read, and a generic gripper
(UR, xArm) exists only in the project's Pinocchio model.

Arms follow position servos (stiffness and damping per joint, torques within the URDF's
effort limits) with gravity compensated; each finger is a force-limited servo (the
gripper's rated grip force) whose target moves at the hand's top speed
(:class:`FingerDrive`), and the two fingers are coupled like the real mimic joint. A grip
has static friction (:class:`GripStiction`): MuJoCo's regularised friction has none.
Parts are free bodies made of convex pieces (:mod:`assemblyopt.sim.decompose`) with the
domain's mass properties. The fixture is its top surface, sampled every half cell (a
pickup mould is carved from above, so its surface is one height per point, and sampling
it keeps every cavity, where a convex decomposition would fill the shallow ones), one
pad per part so that a trial can misplace a pad with its part, built of convex pieces
under the surface: per cell the plane of its samples (a flat top at its lowest sample
where a wall or a crease crosses it), and the cells of one plane merged into rectangles
(:func:`surface_pieces`): boxes where flat, prisms with a sloped top where not. (Boxes
at one height per cell, the field eroded by a cell so that they stayed under the
surface, lowered a sloped floor by up to a cell: beam's posts, which lie on two slanted
faces, sank 5 mm into the widened trough and tipped 7° before the pick.) MuJoCo's own
height fields are not used: it keeps at most 50 contacts per geom pair (mjMAXCONPAIR),
taken in grid order, so a flat-bottomed part on a 1 mm field was held along its first
rows only and tipped over them (car's part 2, 7.5° before the pick).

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

from assemblyopt.assembly import Assembly, MassProperties
from assemblyopt.coal_utils import bvh_triangles
from assemblyopt.geometry import (
    Mat4,
    grid_envelope,
    make_pose,
    matrix_from_quat_wxyz,
    quat_wxyz_from_matrix,
)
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
    #: cell of the fixture's pieces (m; its surface is sampled every half cell)
    fixture_cell_m: float = 0.001
    #: flat pieces' tops are rounded down to a multiple of this, sloped ones' heights
    #: are grouped by it (m)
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
    #: static friction of the grips (:class:`GripStiction`): MuJoCo's friction is
    #: regularised, with no state of rest, so a part held far inside its friction cone
    #: still creeps through the fingers (beam's part 1: 3 mm over a 3 s transfer, whatever
    #: the friction coefficient, impratio or no-slip iterations)
    grip_stiction: bool = True
    #: a grip holds when each finger presses the part with this share of its rated force
    grip_min_force_share: float = 0.3
    #: a slipping grip sticks again below this relative speed at its contacts (m/s)
    grip_stick_speed_m_s: float = 1e-3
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
    #: each finger's top speed (m/s)
    finger_speed_m_s: float = 0.05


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
    #: per (arm role, part) the weld of :class:`GripStiction` (inactive at first)
    grip_welds: dict[tuple[str, str], int] = field(default_factory=dict)

    def new_data(self) -> mujoco.MjData:
        return mujoco.MjData(self.model)

    def release_grips(self, data: mujoco.MjData, part: str | None = None) -> None:
        """Let go of the static friction of every grip (of ``part``'s): after a state
        was set by hand, the grips are judged again from their contacts."""
        for (_, p), i in self.grip_welds.items():
            if part is None or p == part:
                data.eq_active[i] = 0

    def part_pose(self, data: mujoco.MjData, part: str) -> Mat4:
        h = self.parts[part]
        quat = matrix_from_quat_wxyz(data.qpos[h.qpos + 3 : h.qpos + 7])
        return make_pose(quat, data.qpos[h.qpos : h.qpos + 3])

    def set_part_pose(self, data: mujoco.MjData, part: str, T: Mat4) -> None:
        h = self.parts[part]
        data.qpos[h.qpos : h.qpos + 3] = T[:3, 3]
        data.qpos[h.qpos + 3 : h.qpos + 7] = quat_wxyz_from_matrix(T[:3, :3])
        data.qvel[h.qvel : h.qvel + 6] = 0.0
        self.release_grips(data, part)

    def tcp_pose(self, data: mujoco.MjData, role: str) -> Mat4:
        s = self.arms[role].tcp_site
        T = np.eye(4)
        T[:3, :3] = data.site_xmat[s].reshape(3, 3)
        T[:3, 3] = data.site_xpos[s]
        return T

    def aperture(self, data: mujoco.MjData, role: str) -> float:
        return float(data.qpos[self.arms[role].finger_qpos].sum())


def _cross(a: NDArray, b: NDArray) -> NDArray:
    """a × b over the last axis (numpy's cross costs 20 µs a call, ten times this)."""
    a, b = np.broadcast_arrays(np.asarray(a, float), np.asarray(b, float))
    return np.stack(
        [
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ],
        axis=-1,
    )


class FingerDrive:
    """The grippers' finger servos, as fast as the real hands and no faster: each
    finger's servo target moves toward its command at its top speed (with the servo's
    velocity lead), so a closing hand meets a part at that speed (a step of the target
    slammed the fingers into beam's part 2 at 0.3 m/s, 1.5 mm deep, and turned it 4.5°
    in its socket); once the fingers are held back by what they grip (the target
    ``stall_m`` past them), the target goes to the command and the force limit
    squeezes."""

    def __init__(self, scene: SimScene, data: mujoco.MjData, stall_m: float = 1e-3):
        self.scene = scene
        self.stall_m = stall_m
        self.dt = float(scene.model.opt.timestep)
        cfg = scene.config
        self.lead_s = cfg.finger_damping_n_s_m / cfg.finger_stiffness_n_m  # the servo's kv/kp
        self.target = {r: data.qpos[a.finger_qpos].copy() for r, a in scene.arms.items()}

    def command(self, data: mujoco.MjData, role: str, half_width_m: float) -> None:
        """Drive ``role``'s fingers toward ``half_width_m`` each (m, a target inside
        the part for a squeeze) for one physics step."""
        arm = self.scene.arms[role]
        step = arm.finger_speed_m_s * self.dt
        s = self.target[role]
        q = data.qpos[arm.finger_qpos]
        moved = np.clip(half_width_m - s, -step, step)
        s = s + moved
        held = np.abs(s - q) > self.stall_m
        s = np.where(held, half_width_m, s)
        self.target[role] = s
        lead = np.where(held, 0.0, self.lead_s * moved / self.dt)
        data.ctrl[arm.finger_actuators] = s + lead


class GripStiction:
    """Static friction for the grips of a scene (MuJoCo's friction has none: a part held
    far inside its friction cone creeps through the fingers at a speed that grows with
    the load). After each physics step, :meth:`update` judges each arm's grip on each
    part from the finger contacts of that step:

    - a part that both fingers press with at least ``grip_min_force_share`` of their
      rated force, and that does not slip, is held by a weld to the hand at the pose it
      is in (its ``grip_welds`` entry, activated);
    - the weld lets go when a finger's force drops below that share (the hand opens) or
      when the load it carries leaves the grip's friction limit: its force across the
      closing direction over μ ΣN and its torque about the contacts' centre over
      μ Σ Nᵢ ρᵢ (ρᵢ: each contact's distance from that centre), combined as an ellipse
      (the limit surface of a pad's patch); the part then slides under MuJoCo's
      friction, and sticks again once it moves less than ``grip_stick_speed_m_s``
      against the hand at its contacts.

    Everything is read from the simulation's state, so a run is the same whether its
    commands come live or from a recording."""

    def __init__(self, scene: SimScene):
        m, cfg = scene.model, scene.config
        self.scene = scene
        self.roles = list(scene.arms)
        self.part_ids = list(scene.parts)
        # geom -> (arm index, finger side); geom -> part index
        self.side = np.full(m.ngeom, -1, np.int64)
        for a, role in enumerate(self.roles):
            geoms = sorted(scene.arms[role].finger_geoms)
            bodies = sorted({int(m.geom_bodyid[g]) for g in geoms})
            for g in geoms:
                self.side[g] = 2 * a + min(bodies.index(int(m.geom_bodyid[g])), 1)
        self.part_of = np.full(m.ngeom, -1, np.int64)
        for k, p in enumerate(self.part_ids):
            self.part_of[list(scene.parts[p].geoms)] = k
        self.min_force = np.array(
            [cfg.grip_min_force_share * scene.arms[r].finger_max_force_n for r in self.roles]
        )
        self.weld = np.full((len(self.roles), len(self.part_ids)), -1, np.int64)
        for (role, p), i in scene.grip_welds.items():
            self.weld[self.roles.index(role), self.part_ids.index(p)] = i
        self.friction = np.asarray(m.geom_friction[:, 0], float)
        self._v = np.zeros(6)
        self._w = np.zeros(6)

    def update(self, data: mujoco.MjData) -> None:
        """Judge the grips after a physics step (see the class docstring)."""
        if not self.scene.grip_welds:
            return
        nc = data.ncon
        exists = self.weld >= 0
        active = np.zeros(self.weld.shape, bool)
        active[exists] = data.eq_active[self.weld[exists]] > 0
        if nc == 0:
            if active.any():
                self.scene.release_grips(data)
            return
        geom = data.contact.geom[:nc]
        side = np.where(self.side[geom[:, 0]] >= 0, self.side[geom[:, 0]], self.side[geom[:, 1]])
        part = np.where(
            self.part_of[geom[:, 0]] >= 0, self.part_of[geom[:, 0]], self.part_of[geom[:, 1]]
        )
        grip = (side >= 0) & (part >= 0)
        if not grip.any() and not active.any():
            return
        adr = data.contact.efc_address[:nc]
        fn = np.where(adr >= 0, data.efc_force[np.maximum(adr, 0)], 0.0)
        grip &= fn > 0
        N = np.zeros((2 * len(self.roles), len(self.part_ids)))
        np.add.at(N, (side[grip], part[grip]), fn[grip])
        squeezed = np.minimum(N[0::2], N[1::2]) >= self.min_force[:, None]
        for a, k in zip(*np.nonzero((squeezed | active) & exists), strict=True):
            i = int(self.weld[a, k])
            if not squeezed[a, k]:
                data.eq_active[i] = 0  # the hand opened
                continue
            sel = np.flatnonzero(grip & (part == k) & (side // 2 == a))
            if active[a, k] and self._slips(data, i, sel, fn):
                data.eq_active[i] = 0
            elif not active[a, k] and self._sticks(data, int(a), int(k), sel):
                w = fn[sel]
                self._hold(data, i, (w[:, None] * data.contact.pos[sel]).sum(0) / w.sum())

    def _limits(
        self, data: mujoco.MjData, sel: NDArray, fn: NDArray
    ) -> tuple[float, float, NDArray, NDArray]:
        """The grip's friction limits (force N, torque N·m), its contacts' centre and mean
        normal (world)."""
        c = data.contact
        g = c.geom[sel]
        mu = np.maximum(self.friction[g[:, 0]], self.friction[g[:, 1]])
        w = fn[sel]
        pos = c.pos[sel]
        centre = (w[:, None] * pos).sum(0) / w.sum()
        # each normal from its finger into the part, those of the second finger turned
        finger_first = self.side[g[:, 0]] >= 0
        parity = np.where(finger_first, self.side[g[:, 0]], self.side[g[:, 1]]) % 2
        sign = np.where(finger_first, 1.0, -1.0) * np.where(parity == 0, 1.0, -1.0)
        n = (c.frame[sel, :3] * sign[:, None]).sum(0)
        n = n / max(float(np.linalg.norm(n)), 1e-12)
        rho = np.linalg.norm(_cross(pos - centre, n), axis=1)
        return float((mu * w).sum()), float((mu * w * rho).sum()), centre, n

    def _slips(self, data: mujoco.MjData, i: int, sel: NDArray, fn: NDArray) -> bool:
        rows = np.flatnonzero(data.efc_id[: data.ne] == i)  # (equality rows come first)
        if len(rows) < 6 or len(sel) == 0:
            return False
        # the weld's wrench on the hand: its force (world), its torque (its rows are
        # half the rotation error in body 2's frame)
        body = self.scene.model.eq_obj2id[i]
        f = data.efc_force[rows[:3]]
        tau = 0.5 * data.xmat[body].reshape(3, 3) @ data.efc_force[rows[3:6]]
        F_cap, T_cap, centre, n = self._limits(data, sel, fn)
        anchor = data.xpos[body] + data.xmat[body].reshape(3, 3) @ self.scene.model.eq_data[i, :3]
        tau_c = tau + _cross(anchor - centre, f)
        f_t = f - (f @ n) * n
        load = (np.linalg.norm(f_t) / max(F_cap, 1e-12)) ** 2
        load += (np.linalg.norm(tau_c) / max(T_cap, 1e-12)) ** 2
        return bool(load > 1.0)

    def _sticks(self, data: mujoco.MjData, a: int, k: int, sel: NDArray) -> bool:
        """Whether the part moves less than the sticking speed against the hand at the
        grip's contacts."""
        m = self.scene.model
        i = int(self.weld[a, k])
        hand, body = int(m.eq_obj1id[i]), int(m.eq_obj2id[i])
        mujoco.mj_objectVelocity(m, data, mujoco.mjtObj.mjOBJ_BODY, hand, self._v, 0)
        mujoco.mj_objectVelocity(m, data, mujoco.mjtObj.mjOBJ_BODY, body, self._w, 0)
        pos = data.contact.pos[sel]
        # velocities at the contacts (world): v + ω × (x − body origin), part minus hand
        vp = self._w[3:] + _cross(self._w[:3], pos - data.xpos[body])
        vh = self._v[3:] + _cross(self._v[:3], pos - data.xpos[hand])
        return bool(np.linalg.norm(vp - vh, axis=1).max() < self.scene.config.grip_stick_speed_m_s)

    def _hold(self, data: mujoco.MjData, i: int, centre: NDArray) -> None:
        """Weld the part to the hand as they are now, at the grip's centre (world): the
        anchor there in both bodies' frames, body 2's orientation in body 1's."""
        m = self.scene.model
        b1, b2 = int(m.eq_obj1id[i]), int(m.eq_obj2id[i])
        R1, R2 = data.xmat[b1].reshape(3, 3), data.xmat[b2].reshape(3, 3)
        q, q1n = np.zeros(4), np.zeros(4)
        mujoco.mju_negQuat(q1n, data.xquat[b1])
        mujoco.mju_mulQuat(q, q1n, data.xquat[b2])
        m.eq_data[i, :3] = R2.T @ (centre - data.xpos[b2])  # in body 2
        m.eq_data[i, 3:6] = R1.T @ (centre - data.xpos[b1])  # in body 1
        m.eq_data[i, 6:10] = q
        m.eq_data[i, 10] = 1.0
        data.eq_active[i] = 1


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


#: the faces of a prism's 8 vertices (bottom 0-3, top 4-7, both anticlockwise from above)
_PRISM_FACES = np.array(
    [
        [0, 2, 1],
        [0, 3, 2],
        [4, 5, 6],
        [4, 6, 7],
        [0, 1, 5],
        [0, 5, 4],
        [1, 2, 6],
        [1, 6, 5],
        [2, 3, 7],
        [2, 7, 6],
        [3, 0, 4],
        [3, 4, 7],
    ]
)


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


@dataclass(frozen=True)
class PadPieces:
    """The convex pieces of one pad of the fixture, in the pad's frame (m; its grid
    centred on the origin, heights from z = 0): boxes (centre, half extents) where the
    surface is flat, and prisms (8 vertices: a rectangle on z = 0 and, above it, the
    same rectangle on a plane) where it slopes."""

    boxes: list[tuple[NDArray[np.float64], NDArray[np.float64]]]
    prisms: list[NDArray[np.float64]]


def fixture_surface(
    mesh: trimesh.Trimesh, cell_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], float]:
    """The fixture's top surface on a grid of cells with a border of empty ones, sampled
    at every cell's corners, edge midpoints and centre (a point every half cell: cell
    (r, c) has the samples [2r : 2r + 3, 2c : 2c + 3]); returns (samples (2 nrow + 1,
    2 ncol + 1), m above the mould's lowest point, 0 off it; the cell centres' x, y;
    z_min). Exact (the highest triangle above each point, rasterised)."""
    lo, hi = mesh.bounds
    nx = int(np.ceil((hi[0] - lo[0]) / cell_m)) + 3
    ny = int(np.ceil((hi[1] - lo[1]) / cell_m)) + 3
    cx, cy = (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2
    xs = cx + (np.arange(nx) - (nx - 1) / 2) * cell_m
    ys = cy + (np.arange(ny) - (ny - 1) / 2) * cell_m
    half = cell_m / 2
    sx = xs[0] - half + np.arange(2 * nx + 1) * half
    sy = ys[0] - half + np.arange(2 * ny + 1) * half
    T = np.asarray(mesh.vertices, float)[np.asarray(mesh.faces)]
    S = grid_envelope(T, sx, sy, half, lowest=False) - lo[2]
    return np.clip(np.nan_to_num(S, nan=0.0), 0.0, None), xs, ys, float(lo[2])


def cell_planes(
    S: NDArray[np.float64], cell_m: float, planar_tol_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Per cell of the samples ``S`` (:func:`fixture_surface`) a plane z = c + a u + b v
    (u, v from the cell's centre) under all nine of its samples and touching one: the
    least-squares plane lowered, where the samples lie within ``planar_tol_m`` of one
    plane; else (a wall or a crease runs through the cell) level at the lowest sample.
    Returns (a, b, c), each (nrow, ncol)."""
    W = np.lib.stride_tricks.sliding_window_view(S, (3, 3))[::2, ::2]
    h = cell_m / 2
    u = np.array([-h, 0.0, h])
    a = (W * u[None, None, None, :]).sum((2, 3)) / (6 * h * h)
    b = (W * u[None, None, :, None]).sum((2, 3)) / (6 * h * h)
    c = W.mean((2, 3))
    R = W - (c[..., None, None] + a[..., None, None] * u + b[..., None, None] * u[:, None])
    planar = R.max((2, 3)) - R.min((2, 3)) <= planar_tol_m
    c = np.where(planar, c + R.min((2, 3)), W.min((2, 3)))
    return np.where(planar, a, 0.0), np.where(planar, b, 0.0), c


def _merged_rectangles(labels: NDArray[np.int64]) -> list[tuple[int, int, int, int, int]]:
    """Rectangles of equal nonzero labels (rows r0..r1, columns c0..c1, label): per row
    the runs of one label, each merged with the identical runs of the rows after it."""
    ny, nx = labels.shape
    rects: list[tuple[int, int, int, int, int]] = []
    open_runs: dict[tuple[int, int, int], int] = {}  # (c0, c1, label) -> first row
    for r in range(ny + 1):
        runs: list[tuple[int, int, int]] = []
        if r < ny:
            row = labels[r]
            edges = np.flatnonzero(np.diff(row)) + 1
            for c0, c1 in zip(np.r_[0, edges], np.r_[edges, nx] - 1, strict=True):
                if row[c0] != 0:
                    runs.append((int(c0), int(c1), int(row[c0])))
        still = {run: open_runs.pop(run) for run in runs if run in open_runs}
        for (c0, c1, q), r0 in open_runs.items():
            rects.append((r0, r - 1, c0, c1, q))
        open_runs = still | {run: r for run in runs if run not in still}
    return sorted(rects)


def surface_pieces(
    S: NDArray[np.float64],
    cell_m: float,
    level_m: float,
    mask: NDArray[np.bool_] | None = None,
    planar_tol_m: float = 1e-4,
    slope_step: float = 5e-4,
) -> PadPieces:
    """Convex pieces standing on z = 0 under the sampled surface ``S`` (its cells, those
    of ``mask``; frame: the grid centred on the origin), none above any sample: each
    cell's plane (:func:`cell_planes`); a cell whose plane rises less than ``level_m``
    across it is flat, at its lowest corner rounded down to a multiple of ``level_m``;
    runs of flat cells of one level, and of sloped cells of one plane (slopes rounded to
    ``slope_step``, heights to ``level_m``), are merged into rectangles, as a box or as a
    prism whose top plane is lowered to touch the highest of its samples it must stay
    under. Cells lower than one level get no piece."""
    ny, nx = (S.shape[0] - 1) // 2, (S.shape[1] - 1) // 2
    a, b, c = cell_planes(S, cell_m, planar_tol_m)
    h = cell_m / 2
    rise = (np.abs(a) + np.abs(b)) * h  # from the centre to the highest corner
    flat = 2 * rise < level_m
    level = np.floor((c - rise) / level_m + 1e-9).astype(np.int64)
    labels = np.where(flat & (level > 0), level, 0)
    x = (np.arange(nx) - (nx - 1) / 2) * cell_m
    y = (np.arange(ny) - (ny - 1) / 2) * cell_m
    # sloped cells: a label per plane (its slopes and its height at the origin)
    qa, qb = np.round(a / slope_step), np.round(b / slope_step)
    qd = np.round((c - a * x[None, :] - b * y[:, None]) / level_m)
    sloped = ~flat & (c + rise > level_m)
    if mask is not None:
        labels = np.where(mask, labels, 0)
        sloped &= mask
    offset = int(labels.max()) + 1
    keys = np.stack([qa[sloped], qb[sloped], qd[sloped]], axis=1)
    planes: NDArray = np.zeros((0, 3))
    if len(keys):
        planes, inverse = np.unique(keys, axis=0, return_inverse=True)
        labels[sloped] = offset + inverse.ravel()
    sx = (np.arange(2 * nx + 1) - nx) * h
    sy = (np.arange(2 * ny + 1) - ny) * h
    boxes, prisms = [], []
    for r0, r1, c0, c1, q in _merged_rectangles(labels):
        xlo, xhi = x[c0] - h, x[c1] + h
        ylo, yhi = y[r0] - h, y[r1] + h
        if q < offset:
            half = np.array([(xhi - xlo) / 2, (yhi - ylo) / 2, q * level_m / 2])
            boxes.append((np.array([(xlo + xhi) / 2, (ylo + yhi) / 2, half[2]]), half))
            continue
        pa, pb = planes[q - offset, 0] * slope_step, planes[q - offset, 1] * slope_step
        Sr = S[2 * r0 : 2 * r1 + 3, 2 * c0 : 2 * c1 + 3]
        X, Y = np.meshgrid(sx[2 * c0 : 2 * c1 + 3], sy[2 * r0 : 2 * r1 + 3])
        d = float((Sr - pa * X - pb * Y).min())  # the plane under every sample
        cx = np.array([xlo, xhi, xhi, xlo])
        cy = np.array([ylo, ylo, yhi, yhi])
        top = np.maximum(d + pa * cx + pb * cy, 1e-5)
        if top.max() <= level_m:
            continue
        prisms.append(np.r_[np.c_[cx, cy, np.zeros(4)], np.c_[cx, cy, top]])
    return PadPieces(boxes, prisms)


def pad_pieces(
    mesh: trimesh.Trimesh,
    footprints: dict[str, tuple[NDArray, NDArray]],
    cell_m: float,
    level_m: float,
) -> dict[str, tuple[PadPieces, Mat4]]:
    """The fixture's surface split into one pad per part (the cells nearer that part's
    xy footprint (lo, hi) than any other's), each cropped to its cells, as convex pieces
    (:func:`surface_pieces`), so that a pad can be moved with its part; per part (its
    pieces, the world pose of its grid's centre at the mould's lowest point)."""
    S, xs, ys, z0 = fixture_surface(mesh, cell_m)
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
        r0, r1 = max(rows.min() - 1, 0), min(rows.max() + 2, len(ys))
        c0, c1 = max(cols.min() - 1, 0), min(cols.max() + 2, len(xs))
        mask = (label == k)[r0:r1, c0:c1]
        crop = S[2 * r0 : 2 * r1 + 1, 2 * c0 : 2 * c1 + 1]
        centre = ((xs[c0] + xs[c1 - 1]) / 2, (ys[r0] + ys[r1 - 1]) / 2, z0)
        out[p] = (surface_pieces(crop, cell_m, level_m, mask), make_pose(translation=centre))
    return out


_PAD_CACHE: dict[str, dict[str, tuple[PadPieces, Mat4]]] = {}


def _pad_pieces(
    fixture: FixtureModel, assembly: Assembly | None, cfg: PhysicsConfig
) -> dict[str, tuple[PadPieces, Mat4]]:
    """Per part its pad's pieces and the pad's planned pose (:func:`pad_pieces`),
    computed once per process for a fixture, its pickup poses and the grid settings
    (the trials of a plan only move the pads)."""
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
        _PAD_CACHE[key] = pad_pieces(
            fixture.mesh, footprints, cfg.fixture_cell_m, cfg.fixture_level_m
        )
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
        friction = cfg.friction_table * friction_scale
        for p, (pad_geo, T_centre) in _pad_pieces(fixture, assembly, cfg).items():
            pad = spec.worldbody.add_body()
            pad.name = f"fixture/{p}"
            T = fixture.pad_error.get(p, np.eye(4)) @ T_centre
            pad.pos, pad.quat = T[:3, 3], quat_wxyz_from_matrix(T[:3, :3])
            for k, (centre, half) in enumerate(pad_geo.boxes):
                geom = pad.add_geom()
                geom.name = f"fixture/{p}/{k}"
                geom.type = mujoco.mjtGeom.mjGEOM_BOX
                geom.size, geom.pos = half, centre
                _set_group(geom, _ENV, friction)
            for k, V in enumerate(pad_geo.prisms, start=len(pad_geo.boxes)):
                geom = _add_mesh_geom(spec, pad, f"fixture/{p}/{k}", V, _PRISM_FACES)
                _set_group(geom, _ENV, friction)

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

    weld_names: dict[tuple[str, str], str] = {}
    if cfg.grip_stiction:
        for role, h in handles.items():
            for pid in part_geoms:
                eq = spec.add_equality()
                eq.name = weld_names[role, pid] = f"{role}/grip/{pid}"
                eq.type = mujoco.mjtEq.mjEQ_WELD
                eq.objtype = mujoco.mjtObj.mjOBJ_BODY
                eq.name1, eq.name2 = h["tcp_body"], f"part/{pid}"
                eq.active = False
                # as stiff as the step allows, and harder than the finger contacts: it
                # carries what they push the part with (a squeeze on faces that are not
                # quite parallel)
                eq.solref = [2 * cfg.timestep_s, 1.0]
                eq.solimp = [0.99, 0.999, 0.001, 0.5, 2.0]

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
            finger_speed_m_s=float(spec_r.gripper.finger_speed_m_s),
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
    welds = {
        k: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, n) for k, n in weld_names.items()
    }
    return SimScene(model=model, arms=arms, parts=parts, config=cfg, grip_welds=welds)
