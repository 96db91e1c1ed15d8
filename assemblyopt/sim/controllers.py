"""Controllers that turn the plan into actuator commands at the physics rate.

A controller is a class with ``name`` and ``apply(k, data)``: it writes ``data.ctrl`` for
physics step ``k``. Register new ones (a learned insertion policy, a task-space
impedance law) in :data:`CONTROLLERS`; ``assemblyopt simulate --controller NAME`` picks
one by name.
"""

from __future__ import annotations

from typing import Protocol

import mujoco
import numpy as np
from numpy.typing import NDArray

from assemblyopt.errors import UnknownController
from assemblyopt.geometry import transform_points
from assemblyopt.sim.reference import PlanReference
from assemblyopt.sim.scene import FingerDrive, SimScene


class Controller(Protocol):
    name: str

    def apply(self, k: int, data: mujoco.MjData) -> None: ...


class OpenLoopTracking:
    """Joint servo tracking of the planned (t, q), insertions included, with velocity
    and acceleration feed-forward (the method's "open-loop tracking" baseline). A servo
    target of q + (kv/kp)·q̇ makes the actuator force kp·(q_ref − q) + kv·(q̇_ref − q̇);
    the inertial torque M(q)·q̈_ref is applied on top (gravity is compensated, and so is
    the planned weight of a part the arm carries, at its planned place in the hand, as a
    robot's payload setting does: without it the servo sags 0.25 mm under car's part 1).

    The fingers follow the planned aperture, and squeeze with the rated force while
    gripping (a target far enough inside the planned width that the force limit binds).
    """

    name = "open-loop"

    def __init__(self, scene: SimScene, reference: PlanReference):
        self.scene = scene
        self.ref = reference
        k = scene.config.finger_stiffness_n_m
        self._squeeze = {r: 1.5 * a.finger_max_force_n / k for r, a in scene.arms.items()}
        self._lead = {role: arm.kv / arm.kp for role, arm in scene.arms.items()}
        self._qdd = np.zeros(scene.model.nv)  # only the arms' entries are ever set
        self._tau = np.zeros(scene.model.nv)
        self._jac = np.zeros((3, scene.model.nv))
        # the finger drive of the state being run (made on its first step)
        self._fingers: FingerDrive | None = None
        self._fingers_of: mujoco.MjData | None = None

    def apply(self, k: int, data: mujoco.MjData) -> None:
        for role, arm in self.scene.arms.items():
            r = self.ref.arms[role]
            data.ctrl[arm.actuators] = r.q[k] + self._lead[role] * r.qd[k]
            self._qdd[arm.qvel] = r.qdd[k]
            half = r.aperture[k] / 2.0
            if self._fingers is None or self._fingers_of is not data:
                self._fingers, self._fingers_of = FingerDrive(self.scene, data), data
            self._fingers.command(data, role, half - self._squeeze[role] if r.squeeze[k] else half)
        mujoco.mj_mulM(self.scene.model, data, self._tau, self._qdd)
        for role, arm in self.scene.arms.items():
            data.qfrc_applied[arm.qvel] = self._tau[arm.qvel]
            r = self.ref.arms[role]
            data.qfrc_applied[arm.qvel] += payload_torque(
                self.scene, data, role, r.payload_kg[k], r.payload_com_tcp[k], self._jac
            )


def payload_torque(
    scene: SimScene,
    data: mujoco.MjData,
    role: str,
    mass_kg: float,
    com_tcp_m: NDArray,
    jac: NDArray | None = None,
) -> NDArray[np.float64]:
    """Joint torques (N·m, the arm's joints) that carry the weight of a payload of
    ``mass_kg`` whose centre is at ``com_tcp_m`` in the TCP frame (a robot's payload
    setting); ``jac`` a (3, nv) work array."""
    arm = scene.arms[role]
    if mass_kg <= 0.0:
        return np.zeros(len(arm.qvel))
    model = scene.model
    jac = np.zeros((3, model.nv)) if jac is None else jac
    point = transform_points(scene.tcp_pose(data, role), [com_tcp_m])[0]
    mujoco.mj_jac(model, data, jac, None, point, model.site_bodyid[arm.tcp_site])
    lift = -mass_kg * np.asarray(model.opt.gravity, float)
    return jac[:, arm.qvel].T @ lift


CONTROLLERS: dict[str, type] = {OpenLoopTracking.name: OpenLoopTracking}


def controller_class(name: str) -> type:
    """The registered controller class ``name``; a typed error listing the valid names."""
    if name not in CONTROLLERS:
        raise UnknownController(name, CONTROLLERS)
    return CONTROLLERS[name]


def make_controller(name: str, scene: SimScene, reference: PlanReference) -> Controller:
    """The registered controller ``name`` for a scene and plan."""
    return controller_class(name)(scene, reference)
