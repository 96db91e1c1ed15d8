"""The robot interface the execution layer drives, and its backends.

A backend is anything that implements :class:`RobotBackend`: read each arm's joint
state and TCP pose; stream joint targets, or Cartesian impedance targets with their
stiffness and damping; open and close the gripper with a force; set the payload; give a
wrist camera's image; and advance one control period (:meth:`RobotBackend.tick`). The
executor (:mod:`assemblyopt.execute.run`) only talks to this interface, so the same
plan runs in simulation today and on a robot tomorrow.

Backends here:

- :class:`MujocoBackend`: the MuJoCo scene of ``assemblyopt simulate`` (both arms, the
  parts in the fixture, the table), stepped at the physics rate. Its Cartesian
  impedance is what a robot's own controller does at its servo rate:
  ``τ = Jᵀ(K·e − D·v)`` plus a null-space posture term, with gravity and the payload
  compensated.
- :class:`RecordingBackend`: wraps another backend and writes every command, with the
  tick it was given at, to a JSON-lines file; :func:`replay` sends such a stream to a
  fresh backend (an offline check of a run, or a dry run re-executed in simulation).

A real robot plugs in as a class with these methods that forwards them to the vendor's
SDK (for example ``franky``/``libfranka`` for a Panda: joint position or Cartesian
impedance control at 1 kHz, ``setLoad`` for the payload, the gripper's ``grasp(width,
speed, force)``; ``ur_rtde`` for a UR; the xArm Python SDK's servo modes), ``tick``
waiting for the next control cycle. None ships here: nothing here could test it.
"""

from __future__ import annotations

import gzip
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TextIO

import mujoco
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from assemblyopt.errors import ConfigError
from assemblyopt.geometry import Mat4
from assemblyopt.sim.controllers import payload_torque
from assemblyopt.sim.scene import FingerDrive, GripStiction, SimScene, WristCameraMount

RECORD_FORMAT = "assemblyopt.commands/1"


@dataclass(frozen=True)
class JointState:
    q: NDArray[np.float64]  # rad (or m for a prismatic joint)
    qd: NDArray[np.float64]


@dataclass(frozen=True)
class ImpedanceTarget:
    """A Cartesian impedance target of the TCP: pose (world), stiffness and damping as
    6×6 world matrices (translation N/m, N·s/m; rotation N·m/rad, N·m·s/rad), and the
    largest force (N) and torque (N·m) the law may ask for."""

    T_world_tcp: Mat4
    stiffness: NDArray[np.float64]
    damping: NDArray[np.float64]
    force_limit_n: float = 100.0
    torque_limit_nm: float = 10.0


@dataclass(frozen=True)
class CameraImage:
    """One frame of a camera: colour (h, w, 3) uint8, depth (h, w) m along the optical
    axis, the pinhole intrinsics (3×3, pixels) and the camera's world pose (MuJoCo's
    convention: looking along its −z, image up along +y)."""

    rgb: NDArray[np.uint8]
    depth_m: NDArray[np.float32]
    K: NDArray[np.float64]
    T_world_camera: Mat4
    t_s: float


class RobotBackend(Protocol):
    """What the executor needs of a robot (two arms with grippers, by role)."""

    #: control periods per second (the rate :meth:`tick` advances at)
    rate_hz: float

    @property
    def roles(self) -> tuple[str, ...]: ...

    def time_s(self) -> float: ...

    def joint_state(self, role: str) -> JointState: ...

    def tcp_pose(self, role: str) -> Mat4: ...

    def command_joints(
        self, role: str, q: NDArray, qd: NDArray, qdd: NDArray | None = None
    ) -> None: ...

    def command_impedance(self, role: str, target: ImpedanceTarget) -> None: ...

    def gripper(self, role: str, width_m: float, force_n: float) -> None:
        """Move the fingers to ``width_m`` (``force_n`` = 0) or grasp: close on a part
        of that width and squeeze with ``force_n``."""
        ...

    def set_payload(self, role: str, mass_kg: float, com_tcp_m: NDArray) -> None: ...

    def camera_image(self, role: str) -> CameraImage: ...

    def tick(self) -> None:
        """Send the commands and advance one control period."""
        ...

    def request_intervention(self, reason: str, role: str, step: int) -> None:
        """Stop and ask a person to finish step ``step`` (one-line ``reason``)."""
        ...


def _rotvec(R: NDArray) -> NDArray[np.float64]:
    return Rotation.from_matrix(R).as_rotvec()


class MujocoBackend:
    """The simulated workcell (see the module docstring). ``scene`` and ``data`` are a
    compiled scene of :func:`assemblyopt.sim.scene.build_scene` (with wrist cameras for
    :meth:`camera_image`) and its state; one tick is one physics step.

    ``on_intervention(role, step)`` is what a person does when asked (the executor's
    simulation puts the part at its goal); without it an intervention is refused."""

    def __init__(
        self,
        scene: SimScene,
        data: mujoco.MjData,
        cameras: dict[str, WristCameraMount] | None = None,
        null_stiffness_nm_rad: float = 20.0,
        on_intervention: Any = None,
    ):
        self.scene = scene
        self.data = data
        self.model = scene.model
        self.rate_hz = 1.0 / float(self.model.opt.timestep)
        self.cameras = cameras or {}
        self.null_stiffness = null_stiffness_nm_rad
        self.on_intervention = on_intervention
        self.interventions: list[tuple[int, str]] = []
        self._k = 0
        nv = self.model.nv
        self._jacp = np.zeros((3, nv))
        self._jacr = np.zeros((3, nv))
        self._jac3 = np.zeros((3, nv))
        self._tau = np.zeros(nv)
        self._qdd = np.zeros(nv)
        self._mode: dict[str, str] = {}
        self._joint: dict[str, tuple[NDArray, NDArray, NDArray | None]] = {}
        self._impedance: dict[str, ImpedanceTarget] = {}
        self._posture: dict[str, NDArray] = {}
        self._payload: dict[str, tuple[float, NDArray]] = {}
        k = scene.config.finger_stiffness_n_m
        self._finger_k = k
        self._grip: dict[str, tuple[float, float]] = {}
        for role, arm in scene.arms.items():
            q = data.qpos[arm.qpos].copy()
            self._mode[role] = "joint"
            self._joint[role] = (q, np.zeros_like(q), None)
            self._payload[role] = (0.0, np.zeros(3))
            self._grip[role] = (float(data.qpos[arm.finger_qpos].sum()), 0.0)
        self._renderer: mujoco.Renderer | None = None
        self._stiction = GripStiction(scene)
        self._fingers = FingerDrive(scene, data)
        self._effort = {
            role: self.model.actuator_forcerange[arm.actuators, 1].copy()
            for role, arm in scene.arms.items()
        }

    # -- state --------------------------------------------------------------------------
    @property
    def roles(self) -> tuple[str, ...]:
        return tuple(self.scene.arms)

    def time_s(self) -> float:
        return self._k / self.rate_hz

    def joint_state(self, role: str) -> JointState:
        arm = self.scene.arms[role]
        return JointState(self.data.qpos[arm.qpos].copy(), self.data.qvel[arm.qvel].copy())

    def tcp_pose(self, role: str) -> Mat4:
        return self.scene.tcp_pose(self.data, role)

    # -- commands -----------------------------------------------------------------------
    def command_joints(
        self, role: str, q: NDArray, qd: NDArray, qdd: NDArray | None = None
    ) -> None:
        self._mode[role] = "joint"
        self._joint[role] = (np.asarray(q, float), np.asarray(qd, float), qdd)

    def command_impedance(self, role: str, target: ImpedanceTarget) -> None:
        if self._mode[role] != "impedance":
            self._posture[role] = self.data.qpos[self.scene.arms[role].qpos].copy()
        self._mode[role] = "impedance"
        self._impedance[role] = target

    def gripper(self, role: str, width_m: float, force_n: float) -> None:
        self._grip[role] = (float(width_m), float(force_n))

    def set_payload(self, role: str, mass_kg: float, com_tcp_m: NDArray) -> None:
        self._payload[role] = (float(mass_kg), np.asarray(com_tcp_m, float))

    def request_intervention(self, reason: str, role: str, step: int) -> None:
        if self.on_intervention is None:
            raise RuntimeError(f"intervention needed at step {step}: {reason}")
        self.interventions.append((step, reason))
        self.on_intervention(role, step)

    def set_state(self, qpos: NDArray, qvel: NDArray) -> None:
        """Put the simulated world in a state (what a person did, replayed)."""
        self.data.qpos[:] = qpos
        self.data.qvel[:] = qvel
        self.scene.release_grips(self.data)
        mujoco.mj_forward(self.model, self.data)

    # -- the servo loop -----------------------------------------------------------------
    def _impedance_torque(self, role: str) -> NDArray[np.float64]:
        arm, model, data = self.scene.arms[role], self.model, self.data
        tgt = self._impedance[role]
        mujoco.mj_jacSite(model, data, self._jacp, self._jacr, arm.tcp_site)
        J = np.vstack([self._jacp[:, arm.qvel], self._jacr[:, arm.qvel]])
        T = self.tcp_pose(role)
        e = np.r_[tgt.T_world_tcp[:3, 3] - T[:3, 3], _rotvec(tgt.T_world_tcp[:3, :3] @ T[:3, :3].T)]
        qd = data.qvel[arm.qvel]
        F = tgt.stiffness @ e - tgt.damping @ (J @ qd)
        f, m = F[:3], F[3:]
        nf, nm = np.linalg.norm(f), np.linalg.norm(m)
        if nf > tgt.force_limit_n:
            f = f * (tgt.force_limit_n / nf)
        if nm > tgt.torque_limit_nm:
            m = m * (tgt.torque_limit_nm / nm)
        tau = J.T @ np.r_[f, m]
        # null space: a joint spring to the posture the arm had when impedance began
        J_pinv = J.T @ np.linalg.inv(J @ J.T + 1e-4 * np.eye(6))
        N = np.eye(len(qd)) - J.T @ J_pinv.T
        k = self.null_stiffness
        q = data.qpos[arm.qpos]
        tau += N @ (k * (self._posture[role] - q) - 2.0 * np.sqrt(k) * qd)
        return tau

    def tick(self) -> None:
        model, data = self.model, self.data
        self._qdd[:] = 0.0
        for role, arm in self.scene.arms.items():
            if self._mode[role] == "joint":
                q, qd, qdd = self._joint[role]
                data.ctrl[arm.actuators] = q + (arm.kv / arm.kp) * qd
                if qdd is not None:
                    self._qdd[arm.qvel] = qdd
            else:  # the servos give nothing; the impedance law's torques go on directly
                data.ctrl[arm.actuators] = (
                    data.qpos[arm.qpos] + (arm.kv / arm.kp) * (data.qvel[arm.qvel])
                )
            width, force = self._grip[role]
            half = width / 2.0
            if force > 0.0:  # squeeze: a target inside the width, the force limit binds
                squeeze = 1.5 * arm.finger_max_force_n if force >= arm.finger_max_force_n else force
                half -= squeeze / self._finger_k
            self._fingers.command(data, role, half)
        mujoco.mj_mulM(model, data, self._tau, self._qdd)
        for role, arm in self.scene.arms.items():
            if self._mode[role] == "joint":  # the planned acceleration's inertial torque
                tau = self._tau[arm.qvel].copy()
            else:
                tau = self._impedance_torque(role)
            mass, com = self._payload[role]
            tau = tau + payload_torque(self.scene, data, role, mass, com, self._jac3)
            lim = self._effort[role]
            data.qfrc_applied[arm.qvel] = np.clip(tau, -lim, lim)
        mujoco.mj_step(model, data)
        self._stiction.update(data)  # (judged on the step's contacts and poses)
        # the state a robot reports is the present one: MuJoCo's poses after a step are
        # those the step began from
        mujoco.mj_kinematics(model, data)
        self._k += 1

    # -- camera -------------------------------------------------------------------------
    def camera_image(self, role: str) -> CameraImage:
        return render_wrist_camera(self, role, self.data, self.time_s())

    def close(self) -> None:
        """Free the renderer (its OpenGL context) now, not at interpreter exit."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def render_wrist_camera(
    backend: MujocoBackend, role: str, data: mujoco.MjData, t_s: float
) -> CameraImage:
    """The wrist camera of ``role`` on the state ``data`` of ``backend``'s model."""
    mount = backend.cameras.get(role)
    if mount is None:
        raise ConfigError(
            f"the simulated arm {role!r} has no wrist camera.",
            "Build the scene with cameras (the executor does when an advisor is used).",
        )
    model = backend.model
    if backend._renderer is None:
        try:
            backend._renderer = mujoco.Renderer(model, mount.height_px, mount.width_px)
        except Exception as err:  # no OpenGL context (EGL/OSMesa) on this machine
            raise ConfigError(
                f"offscreen rendering is not available ({type(err).__name__}: {err}).",
                "Install Mesa's EGL (Debian: libegl1 libgl1-mesa-dri); set MUJOCO_GL=egl "
                "(or osmesa) before mujoco is first imported.",
            ) from err
    r = backend._renderer
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, f"{role}/wrist")
    if data is not backend.data:  # a state set by hand (an expected view): its kinematics
        mujoco.mj_kinematics(model, data)
        mujoco.mj_camlight(model, data)
    r.update_scene(data, camera=cam)
    rgb = r.render().copy()
    r.enable_depth_rendering()
    r.update_scene(data, camera=cam)
    depth = r.render().astype(np.float32)
    r.disable_depth_rendering()
    f = 0.5 * mount.height_px / np.tan(np.deg2rad(mount.fovy_deg) / 2.0)
    K = np.array([[f, 0.0, mount.width_px / 2.0], [0.0, f, mount.height_px / 2.0], [0, 0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = data.cam_xmat[cam].reshape(3, 3)
    T[:3, 3] = data.cam_xpos[cam]
    return CameraImage(rgb, depth, K, T, t_s)


# -- recording and replay -----------------------------------------------------------------


def _open(path: Path, mode: str, gz: bool) -> TextIO:
    if gz:
        return gzip.open(path, mode + "t", encoding="utf-8")  # type: ignore[return-value]
    return open(path, mode, encoding="utf-8")


def _list(x: Any) -> Any:
    return None if x is None else np.asarray(x, float).tolist()


class RecordingBackend:
    """Forwards every call to ``inner`` and writes each command, with the tick number it
    took effect at, to ``path`` (JSON lines; gzip if the name ends in ``.gz``). The first
    line is a header (``format``, ``rate_hz``, ``meta``); the file is written to a
    temporary name and moved into place by :meth:`close`."""

    def __init__(self, inner: RobotBackend, path: Path | str, meta: dict[str, Any] | None = None):
        self.inner = inner
        self.rate_hz = inner.rate_hz
        self.path = Path(path)
        self._tmp = self.path.with_name(self.path.name + ".tmp")
        self._f = _open(self._tmp, "w", self.path.suffix == ".gz")
        self._last_joints: dict[str, tuple] = {}
        self._tick = 0
        self._write({"format": RECORD_FORMAT, "rate_hz": self.rate_hz, "meta": meta or {}})

    def _write(self, row: dict[str, Any]) -> None:
        self._f.write(json.dumps(row, separators=(",", ":")) + "\n")

    def __getattr__(self, name: str) -> Any:  # anything else (scene, data, ...) as inner's
        return getattr(self.inner, name)

    @property
    def roles(self) -> tuple[str, ...]:
        return self.inner.roles

    def time_s(self) -> float:
        return self.inner.time_s()

    def joint_state(self, role: str) -> JointState:
        return self.inner.joint_state(role)

    def tcp_pose(self, role: str) -> Mat4:
        return self.inner.tcp_pose(role)

    def camera_image(self, role: str) -> CameraImage:
        return self.inner.camera_image(role)

    def command_joints(
        self, role: str, q: NDArray, qd: NDArray, qdd: NDArray | None = None
    ) -> None:
        row = {"cmd": "joints", "role": role, "q": _list(q), "qd": _list(qd)}
        if qdd is not None:
            row["qdd"] = _list(qdd)
        if self._last_joints.get(role) != row:  # a robot keeps its last command: say it once
            self._write({"k": self._tick, **row})
            self._last_joints[role] = row
        self.inner.command_joints(role, q, qd, qdd)

    def command_impedance(self, role: str, target: ImpedanceTarget) -> None:
        self._last_joints.pop(role, None)
        self._write(
            {
                "k": self._tick,
                "cmd": "impedance",
                "role": role,
                "T_world_tcp": _list(target.T_world_tcp),
                "stiffness": _list(target.stiffness),
                "damping": _list(target.damping),
                "force_limit_n": target.force_limit_n,
                "torque_limit_nm": target.torque_limit_nm,
            }
        )
        self.inner.command_impedance(role, target)

    def gripper(self, role: str, width_m: float, force_n: float) -> None:
        self._write(
            {
                "k": self._tick,
                "cmd": "gripper",
                "role": role,
                "width_m": width_m,
                "force_n": force_n,
            }
        )
        self.inner.gripper(role, width_m, force_n)

    def set_payload(self, role: str, mass_kg: float, com_tcp_m: NDArray) -> None:
        self._write(
            {
                "k": self._tick,
                "cmd": "payload",
                "role": role,
                "mass_kg": mass_kg,
                "com_tcp_m": _list(com_tcp_m),
            }
        )
        self.inner.set_payload(role, mass_kg, com_tcp_m)

    def request_intervention(self, reason: str, role: str, step: int) -> None:
        self._write({"k": self._tick, "cmd": "intervention", "role": role, "step": step})
        self.inner.request_intervention(reason, role, step)

    def tick(self) -> None:
        self.inner.tick()
        self._tick += 1

    def note_state(self, qpos: NDArray, qvel: NDArray) -> None:
        """What a person did to the simulated world (not a command: its result, so that
        a replay can do it too)."""
        self._write({"k": self._tick, "cmd": "person", "qpos": _list(qpos), "qvel": _list(qvel)})

    def close(self, final: dict[str, Any] | None = None) -> Path:
        """Finish the file (its last line: the tick the run ended at, and ``final``:
        what the run ended with, for a replay to compare)."""
        self._write({"k": self._tick, "cmd": "end", "final": final or {}})
        self._f.close()
        self._tmp.replace(self.path)
        return self.path


def read_commands(path: Path | str) -> tuple[dict[str, Any], Iterator[dict[str, Any]]]:
    """A recorded command stream: (header, the commands in order)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"no command recording {path}.", "Record one with --backend record:FILE.")
    with open(path, "rb") as raw:
        gz = raw.read(2) == b"\x1f\x8b"
    f = _open(path, "r", gz)
    try:
        header = json.loads(f.readline())
    except (json.JSONDecodeError, OSError, UnicodeDecodeError) as err:
        f.close()
        raise ConfigError(
            f"{path} is not a command recording ({err}).", "Record it again."
        ) from err
    if header.get("format") != RECORD_FORMAT:
        f.close()
        raise ConfigError(
            f"{path} is not a command recording ({header.get('format')!r}).",
            f"Give a file written by the recording backend ({RECORD_FORMAT}).",
        )

    def rows() -> Iterator[dict[str, Any]]:
        with f:
            for line in f:
                yield json.loads(line)

    return header, rows()


def replay(path: Path | str, backend: RobotBackend) -> tuple[int, dict[str, Any]]:
    """Send a recorded command stream to ``backend``, tick for tick, open loop (no
    feedback: what the recording's run read from its robot is not read again). Returns
    the number of ticks and the recording's ``final`` record."""
    header, rows = read_commands(path)
    if abs(header["rate_hz"] - backend.rate_hz) > 1e-6:
        raise ConfigError(
            f"the recording runs at {header['rate_hz']} Hz, the backend at {backend.rate_hz} Hz.",
            "Replay on a backend with the recording's control rate.",
        )
    k = 0
    for row in rows:
        while k < row["k"]:
            backend.tick()
            k += 1
        cmd, role = row["cmd"], row.get("role")
        if cmd == "joints":
            qdd = row.get("qdd")
            backend.command_joints(
                role,
                np.array(row["q"]),
                np.array(row["qd"]),
                None if qdd is None else np.array(qdd),
            )
        elif cmd == "impedance":
            backend.command_impedance(
                role,
                ImpedanceTarget(
                    np.array(row["T_world_tcp"]),
                    np.array(row["stiffness"]),
                    np.array(row["damping"]),
                    row["force_limit_n"],
                    row["torque_limit_nm"],
                ),
            )
        elif cmd == "gripper":
            backend.gripper(role, row["width_m"], row["force_n"])
        elif cmd == "payload":
            backend.set_payload(role, row["mass_kg"], np.array(row["com_tcp_m"]))
        elif cmd == "intervention":
            pass  # what the person did follows as a "person" row
        elif cmd == "person":
            set_state = getattr(backend, "set_state", None)
            if set_state is None:
                raise ConfigError(
                    f"{path} has a person's intervention, which only a simulation can replay.",
                    "Replay it on the simulated backend.",
                )
            set_state(np.array(row["qpos"]), np.array(row["qvel"]))
        elif cmd == "end":
            return k, row.get("final", {})
        else:
            raise ConfigError(f"unknown command {cmd!r} in {path}.", "Record it again.")
    raise ConfigError(f"{path} ends without its end line (cut short?).", "Record it again.")
