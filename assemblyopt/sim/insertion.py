"""The insertion training environment: a part in a compliant floating hand against the
parts already assembled, many environments per process (the method's training task,
App. D; ``../shared/notes/insertion-learning.md``).

One MuJoCo model per insertion step (:class:`InsertionScene`): the assembled parts are
fixed at their assembled poses (convex pieces, as in ``simulate``), the table boxes of the
workcell, and a hand body at the TCP carrying the inserted part at its planned grasp and
the gripper's hand and finger geometry at the planned aperture. The hand moves on three
world slides and three small-angle hinges at the TCP, each a position servo: that is the
method's Cartesian impedance τ = Jᵀ(Kp·e − Kd·v) for a floating hand (Kp = 1000 N/m and
50 N·m/rad, Kd = 63.2 and 1.41, forces within ±100), orientation held by the hinge
servos at zero, weight compensated (as the robot's payload setting does).

The true goal is the modelled one; the robot believes it is off by the drawn offset
(:class:`~assemblyopt.formulations.insertion.GoalOffset`): it starts from the free end
of the believed path and observes the believed goal. That is the method's "true goal
offset, observed at the nominal value", without recompiling anything per episode.

:class:`InsertionBatch` steps ``n`` environments (round-robin over the tasks) at the
policy rate (30 Hz; each policy step is ``substeps`` physics steps done in C by
``mj_step(..., nstep)``, threads over the environments since MuJoCo releases the GIL);
:class:`WarpInsertionBatch` steps them on mujoco-warp instead (``backend="warp"``;
:func:`insertion_batch` picks the class). :class:`InsertionEnv` is one of them behind the
gymnasium API.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np
from numpy.typing import NDArray

from assemblyopt.errors import ConfigError
from assemblyopt.formulations.insertion import (
    ACTIONS,
    FRAMES,
    GoalDistance,
    GoalObservation,
    GoalOffset,
    Inserted,
    InsertionAction,
    InsertionState,
    InsertionTask,
    insertion_tasks,
)
from assemblyopt.geometry import Mat4, pose_from_json, quat_wxyz_from_matrix
from assemblyopt.plan import PlanFolder
from assemblyopt.robots import Robot
from assemblyopt.sim.decompose import ConvexPieces, DecompositionConfig, convex_pieces
from assemblyopt.sim.scene import (
    PhysicsConfig,
    _add_mesh_geom,
    _set_group,
    add_coal_geom,
    add_servo,
    add_table_boxes,
    set_contact_parameters,
)

_FIXED, _HAND = 1, 2
#: physics backends of the training environment (:attr:`InsertionEnvConfig.backend`)
BACKENDS: tuple[str, ...] = ("mujoco", "warp")


@dataclass(frozen=True)
class InsertionEnvConfig:
    """Settings of the training task (SI units; defaults are the method's)."""

    frame: str = "path"
    action: str = "residual"
    #: metres per unit action (the increment's length in the scaled frame)
    action_step_m: float = 0.005
    policy_hz: float = 30.0
    episode_steps: int = 128
    #: physics steps per policy step (150 Hz; the method's Isaac Gym ran 120 Hz): 10 gave
    #: the same open-loop outcomes on peg_beam at 0.6x the speed, 3 let parts pass
    substeps: int = 5
    #: Cartesian impedance of the floating hand: translation (N/m, N·s/m), rotation
    #: (N·m/rad, N·m·s/rad), force/torque limit
    kp_translation: float = 1000.0
    kd_translation: float = 63.2
    kp_rotation: float = 50.0
    kd_rotation: float = 1.41
    force_limit: float = 100.0
    #: mass of the hand without the part (kg; a Panda hand with fingers is ~0.73 kg)
    hand_mass_kg: float = 0.73
    goal_offset: GoalOffset = field(default_factory=GoalOffset)
    #: actor and critic inputs are multiplied by this (1/m): O(1) inputs for the network
    observation_scale: float = 100.0
    #: the reward handed to the learner is the method's reward times this
    reward_scale: float = 0.01
    #: what steps the physics (:data:`BACKENDS`): MuJoCo's C on the CPU, or mujoco-warp
    #: (a GPU where there is one; the ``warp`` extra)
    backend: str = "mujoco"
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)

    @property
    def timestep_s(self) -> float:
        return 1.0 / (self.policy_hz * self.substeps)

    def __post_init__(self) -> None:
        if self.substeps < 1 or self.episode_steps < 1 or self.policy_hz <= 0:
            raise ConfigError(
                f"substeps {self.substeps}, episode_steps {self.episode_steps}, "
                f"policy_hz {self.policy_hz}.",
                "Give positive numbers.",
            )
        if self.action not in ACTIONS:
            raise ConfigError(
                f"unknown action mode {self.action!r}.", f"Use one of {', '.join(ACTIONS)}."
            )
        if self.frame not in FRAMES:
            raise ConfigError(f"unknown frame {self.frame!r}.", f"Use one of {', '.join(FRAMES)}.")
        if self.backend not in BACKENDS:
            raise ConfigError(
                f"unknown physics backend {self.backend!r}.", f"Use one of {', '.join(BACKENDS)}."
            )


@dataclass
class InsertionScene:
    """A compiled model of one insertion task and where the hand is in it."""

    task: InsertionTask
    model: mujoco.MjModel
    #: world position of the TCP at qpos = 0 (the true goal)
    tcp_goal_m: NDArray[np.float64]


def build_insertion_scene(
    task: InsertionTask,
    pieces: dict[str, ConvexPieces],
    robot: Robot,
    table_boxes: list[tuple[Mat4, NDArray]],
    config: InsertionEnvConfig,
) -> InsertionScene:
    """Compile the floating-hand model of ``task`` (see the module docstring)."""
    cfg = config
    ph = cfg.physics
    spec = mujoco.MjSpec()
    spec.modelname = f"insertion_{task.assembly}_{task.step}"
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    spec.compiler.autolimits = True
    opt = spec.option
    opt.timestep = cfg.timestep_s
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.impratio = ph.impratio
    opt.iterations = 50
    add_table_boxes(spec, table_boxes, _FIXED, ph.friction_table)
    for p in task.assembled:
        T = task.T_world_goal[p]
        body = spec.worldbody.add_body()
        body.name = f"fixed/{p}"
        body.pos, body.quat = T[:3, 3], quat_wxyz_from_matrix(T[:3, :3])
        for k, (V, F) in enumerate(pieces[p].pieces):
            geom = _add_mesh_geom(spec, body, f"fixed/{p}/{k}", V, F)
            _set_group(geom, _FIXED, ph.friction_part)
    # the hand: a body at the goal TCP, on world slides and TCP hinges
    T_goal = task.T_world_tcp_goal
    hand = spec.worldbody.add_body()
    hand.name = "hand"
    hand.pos, hand.quat = T_goal[:3, 3], quat_wxyz_from_matrix(T_goal[:3, :3])
    hand.gravcomp = 1.0
    T_tcp_part = np.linalg.inv(task.T_part_tcp)
    for k, (V, F) in enumerate(pieces[task.part].pieces):
        geom = _add_mesh_geom(spec, hand, f"hand/part/{k}", V, F, T_tcp_part)
        _set_group(geom, _HAND, ph.friction_part)
    for i, geo, T in robot.gripper_geometry_in_tcp(task.aperture_m):
        geom = add_coal_geom(spec, hand, f"hand/gripper/{i}", geo, T)
        _set_group(geom, _HAND, ph.friction_finger)
    hand.explicitinertial = True
    hand.mass = cfg.hand_mass_kg + task.part_mass_kg
    hand.ipos = [0.0, 0.0, 0.0]
    hand.inertia = [2e-3, 2e-3, 2e-3]
    R_world_tcp = T_goal[:3, :3]
    for i, axis in enumerate("xyz"):
        j = hand.add_joint()
        j.name = f"slide_{axis}"
        j.type = mujoco.mjtJoint.mjJNT_SLIDE
        j.axis = R_world_tcp.T[:, i]  # world axis i in the hand frame
        j.armature = 0.0
    for axis in "xyz":
        j = hand.add_joint()
        j.name = f"hinge_{axis}"
        j.type = mujoco.mjtJoint.mjJNT_HINGE
        j.axis = np.eye(3)["xyz".index(axis)]
    gains = [(cfg.kp_translation, cfg.kd_translation)] * 3 + [
        (cfg.kp_rotation, cfg.kd_rotation)
    ] * 3
    names = [f"slide_{a}" for a in "xyz"] + [f"hinge_{a}" for a in "xyz"]
    for name, (kp, kd) in zip(names, gains, strict=True):
        add_servo(spec, name, name, kp, kd, cfg.force_limit)
    model = spec.compile()
    # contacts as soft as the policy step allows (time constant ≥ 2 physics steps)
    solref = (max(ph.contact_solref[0], 2.0 * cfg.timestep_s), 1.0)
    set_contact_parameters(model, solref, ph.contact_solimp)
    # the hand touches the fixed things only
    return InsertionScene(
        task=task,
        model=model,
        tcp_goal_m=T_goal[:3, 3].copy(),
    )


class InsertionBatch:
    """``n`` insertion environments, round-robin over ``scenes``, stepped together.

    :meth:`reset` and :meth:`step` return actor observations ``(n, 3)`` and critic
    observations ``(n, 6)`` (both × ``observation_scale``); :meth:`step` also returns the
    method's reward ``(n,)``, and per environment whether the episode ended and whether
    it succeeded (at any step of it). Finished environments are reset automatically."""

    def __init__(
        self,
        scenes: list[InsertionScene],
        n_envs: int,
        config: InsertionEnvConfig,
        seed: int = 0,
        threads: int = 1,
        auto_reset: bool = True,
    ):
        if not scenes:
            raise ConfigError(
                "no insertion step to train on.",
                "Plan an assembly whose steps are insertions (not only pre-placed parts).",
            )
        self.scenes = scenes
        self.auto_reset = auto_reset
        self.n = int(n_envs)
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.scene_of = np.arange(self.n) % len(scenes)
        self.data = [mujoco.MjData(scenes[i].model) for i in self.scene_of]
        self.frames = [s.task.frame(config.frame) for s in scenes]
        self.observation = [GoalObservation(f) for f in self.frames]
        self.action = [
            InsertionAction(f, config.action, config.action_step_m)  # type: ignore[arg-type]
            for f in self.frames
        ]
        # reward and success are measured in the path frame whatever frame the policy
        # sees and acts in (the designs of the ablation are judged alike)
        measure = [s.task.frame("path") for s in scenes]
        self.cost = [GoalDistance(f) for f in measure]
        self.success_test = [Inserted(f) for f in measure]
        self.tcp = np.zeros((self.n, 3))
        self.goal_true = np.stack([scenes[i].tcp_goal_m for i in self.scene_of])
        self.offset = np.zeros((self.n, 3))
        self.t = np.zeros(self.n, np.int64)
        self.succeeded = np.zeros(self.n, bool)
        self._pool = ThreadPoolExecutor(threads) if threads > 1 else None
        self._threads = max(threads, 1)

    @property
    def goal_observed(self) -> NDArray[np.float64]:
        return self.goal_true + self.offset

    def _state(self, idx: NDArray) -> list[tuple[int, NDArray, InsertionState]]:
        out = []
        for s in range(len(self.scenes)):
            sel = idx[self.scene_of[idx] == s]
            if sel.size:
                st = InsertionState(self.tcp[sel], self.goal_true[sel], self.goal_observed[sel])
                out.append((s, sel, st))
        return out

    def _read_tcp(self, i: int) -> None:
        # the hand sits at the goal TCP at qpos = 0 and its slides run along the world
        # axes (the hinges turn about its origin): its position is the goal + the slides,
        # as of the state now (``xpos`` after mj_step is of the state one step before)
        self.tcp[i] = self.scenes[self.scene_of[i]].tcp_goal_m + self.data[i].qpos[:3]

    def _reset_env(self, i: int) -> None:
        scene = self.scenes[self.scene_of[i]]
        d = self.data[i]
        mujoco.mj_resetData(scene.model, d)
        self.offset[i] = self.config.goal_offset.draw(self.rng, 1)[0]
        start = scene.task.path_tcp_m[-1] + self.offset[i]
        d.qpos[:3] = start - scene.tcp_goal_m
        d.ctrl[:3] = d.qpos[:3]
        mujoco.mj_forward(scene.model, d)
        self._read_tcp(i)
        self.t[i] = 0
        self.succeeded[i] = False

    def observe(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        actor = np.zeros((self.n, 3))
        critic = np.zeros((self.n, 6))
        for s, sel, st in self._state(np.arange(self.n)):
            critic[sel] = self.observation[s].privileged(st)
            actor[sel] = critic[sel, :3]
        k = self.config.observation_scale
        return actor * k, critic * k

    def reset(self, seed: int | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        for i in range(self.n):
            self._reset_env(i)
        return self.observe()

    def _physics(self, idx: NDArray) -> None:
        nsub = self.config.substeps
        for i in idx:
            mujoco.mj_step(self.scenes[self.scene_of[i]].model, self.data[i], nsub)

    def step(
        self, actions: NDArray, active: NDArray | None = None
    ) -> tuple[
        NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray, NDArray, dict
    ]:
        """Apply ``actions`` (n, 3); (actor obs, critic obs, reward, done, success so far
        in the episode, info). With ``auto_reset`` the observations of finished
        environments are of their new episodes; the last ones are in
        ``info["final_actor"]`` and ``info["final_critic"]``. With ``active`` (n booleans)
        only those environments move on (the others keep their state, time and success:
        an evaluation stops simulating an insertion once it has succeeded)."""
        a = np.clip(np.asarray(actions, float).reshape(self.n, 3), -1.0, 1.0)
        idx = np.arange(self.n) if active is None else np.nonzero(active)[0]
        for s, sel, st in self._state(idx):
            target = self.action[s].target(st, a[sel])
            for j, i in enumerate(sel):
                self.data[i].ctrl[:3] = target[j] - self.scenes[s].tcp_goal_m
        if self._pool is None:
            self._physics(idx)
        else:
            list(self._pool.map(self._physics, np.array_split(idx, self._threads)))
        for i in idx:
            self._read_tcp(i)
        reward = np.zeros(self.n)
        for s, sel, st in self._state(np.arange(self.n)):
            reward[sel] = -self.cost[s].values(st)
        for s, sel, st in self._state(idx):
            self.succeeded[sel] |= self.success_test[s].evaluate(st) <= 0.0
        self.t[idx] += 1
        done = self.t >= self.config.episode_steps
        success = self.succeeded.copy()
        info: dict[str, Any] = {}
        if done.any() and self.auto_reset:
            info["final_actor"], info["final_critic"] = self.observe()
            for i in np.nonzero(done)[0]:
                self._reset_env(i)
        actor, critic = self.observe()
        return actor, critic, reward, done, success, info

    def back_off(self, idx: NDArray, steps: int = 15) -> None:
        """Retry environments ``idx`` (the method's retry): the hand backs off along the
        path by its length, from wherever it is, for ``steps`` policy steps; then a new
        try starts there (time and success reset, the same true goal)."""
        idx = np.asarray(idx, np.int64)
        for i in idx:
            task = self.scenes[self.scene_of[i]].task
            back = task.path_tcp_m[-1] - task.path_tcp_m[0]
            self.data[i].ctrl[:3] = self.tcp[i] + back - self.scenes[self.scene_of[i]].tcp_goal_m
        for _ in range(steps):
            self._physics(idx)
        for i in idx:
            self._read_tcp(i)
        self.t[idx] = 0
        self.succeeded[idx] = False

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()


def _mujoco_warp() -> Any:
    """mujoco-warp and warp, or a typed error saying how to install them."""
    try:
        import mujoco_warp
        import warp
    except ImportError as err:
        raise ConfigError(
            f"the warp physics backend needs mujoco-warp ({err.name} is missing).",
            "pip install 'assemblyopt[warp]', or use the default backend 'mujoco'.",
        ) from err
    warp.config.quiet = True
    warp.init()
    return mujoco_warp


class WarpInsertionBatch(InsertionBatch):
    """:class:`InsertionBatch` stepped by mujoco-warp (MJWarp): the environments of each
    scene are one batch of worlds on a warp device (``device``: a GPU where there is one,
    so that thousands of environments step together; warp's CPU device otherwise, where
    it runs but far slower than MuJoCo's C, useful to check the path). The MjData of
    each environment stays on the host as its mirror (resets, targets, the TCP read from
    the slides); the device holds the state that is stepped. Environments left out of
    ``active`` are stepped with their world and put back, so they keep their state."""

    def __init__(
        self,
        scenes: list[InsertionScene],
        n_envs: int,
        config: InsertionEnvConfig,
        seed: int = 0,
        threads: int = 1,
        auto_reset: bool = True,
        device: str | None = None,
    ):
        self._mjw = _mujoco_warp()
        import warp as wp

        self._wp = wp
        self.device = device or str(wp.get_preferred_device())
        super().__init__(scenes, n_envs, config, seed, 1, auto_reset)
        self._stale = np.ones(self.n, bool)  # host state not yet on the device
        #: per scene: its environments (in world order), model and data on the device
        self._worlds = [np.nonzero(self.scene_of == s)[0] for s in range(len(scenes))]
        self._world_of = np.zeros(self.n, np.int64)
        self._models, self._datas = [], []
        with wp.ScopedDevice(self.device):
            for s, envs in enumerate(self._worlds):
                self._world_of[envs] = np.arange(len(envs))
                m = scenes[s].model
                self._models.append(self._mjw.put_model(m))
                self._datas.append(
                    self._mjw.make_data(m, nworld=max(len(envs), 1), nconmax=512, njmax=2048)
                )

    def _reset_env(self, i: int) -> None:
        super()._reset_env(i)
        self._stale[i] = True

    def _push(self, s: int, envs: NDArray) -> None:
        """The host state of environments ``envs`` of scene ``s`` onto the device."""
        wp, d = self._wp, self._datas[s]
        w = self._world_of[envs]
        mask = np.zeros(d.nworld, bool)
        mask[w] = True
        self._mjw.reset_data(self._models[s], d, reset=wp.array(mask, dtype=bool))
        for name in ("qpos", "qvel", "ctrl"):
            arr = getattr(d, name).numpy()
            arr[w] = np.stack([getattr(self.data[i], name) for i in envs])
            getattr(d, name).assign(arr)
        self._stale[envs] = False

    def _physics(self, idx: NDArray) -> None:
        wp = self._wp
        with wp.ScopedDevice(self.device):
            for s, envs in enumerate(self._worlds):
                moving = envs[np.isin(envs, idx)]
                if not moving.size:
                    continue
                stale = envs[self._stale[envs]]
                if stale.size:
                    self._push(s, stale)
                d = self._datas[s]
                keep = envs[~np.isin(envs, idx)]
                saved = (
                    {f: getattr(d, f).numpy().copy() for f in ("qpos", "qvel", "qacc_warmstart")}
                    if keep.size
                    else {}
                )
                ctrl = d.ctrl.numpy()
                ctrl[self._world_of[envs]] = np.stack([self.data[i].ctrl for i in envs])
                d.ctrl.assign(ctrl)
                for _ in range(self.config.substeps):
                    self._mjw.step(self._models[s], d)
                qpos, qvel = d.qpos.numpy(), d.qvel.numpy()
                for i in moving:
                    self.data[i].qpos[:] = qpos[self._world_of[i]]
                    self.data[i].qvel[:] = qvel[self._world_of[i]]
                if keep.size:
                    for f, before in saved.items():
                        now = getattr(d, f).numpy()
                        now[self._world_of[keep]] = before[self._world_of[keep]]
                        getattr(d, f).assign(now)


def insertion_batch(
    scenes: list[InsertionScene],
    n_envs: int,
    config: InsertionEnvConfig,
    seed: int = 0,
    threads: int = 1,
    auto_reset: bool = True,
) -> InsertionBatch:
    """The batch of ``config.backend``: :class:`InsertionBatch` (MuJoCo) or
    :class:`WarpInsertionBatch` (mujoco-warp)."""
    if config.backend == "warp":
        return WarpInsertionBatch(scenes, n_envs, config, seed, threads, auto_reset)
    return InsertionBatch(scenes, n_envs, config, seed, threads, auto_reset)


def observation_space() -> gym.spaces.Box:
    """The critic's 6 numbers (the actor's 3 first), scaled: a TCP 3 cm from its goal in
    the scaled frame reads 3; the bounds are far beyond anything an episode reaches."""
    return gym.spaces.Box(-1e3, 1e3, (6,), np.float32)


class InsertionEnv(gym.Env):
    """One insertion environment behind the gymnasium API: observation = actor (3) and
    critic (3) numbers (see :class:`InsertionBatch`), action in [-1, 1]³; the episode is
    truncated after ``episode_steps``; ``info["is_success"]`` at its end."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, scenes: list[InsertionScene], config: InsertionEnvConfig, seed: int = 0):
        self.batch = insertion_batch(scenes, 1, config, seed)
        self.observation_space = observation_space()
        self.action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        _, critic = self.batch.reset(seed)
        return critic[0].astype(np.float32), {}

    def step(self, action):
        _, critic, reward, done, success, info = self.batch.step(np.asarray(action)[None])
        obs = info["final_critic"][0] if done[0] else critic[0]
        return (
            obs.astype(np.float32),
            float(reward[0] * self.batch.config.reward_scale),
            False,
            bool(done[0]),
            {"is_success": bool(success[0])} if done[0] else {},
        )


def insertion_scenes(
    folder: PlanFolder | Path | str,
    config: InsertionEnvConfig,
    decomposition: DecompositionConfig | None = None,
) -> list[InsertionScene]:
    """The training scene of every learnable insertion step of a plan folder (the
    assembling arm's gripper; the convex pieces from the cache or CoACD)."""
    folder = PlanFolder.of(folder)
    plan = folder.plan
    tasks = insertion_tasks(plan)
    dec = decomposition or DecompositionConfig()
    needed = sorted({p for t in tasks for p in (t.part, *t.assembled)})
    pieces = {p: convex_pieces(folder.assembly.part(p).mesh, dec) for p in needed}
    tables = [
        (pose_from_json(o["pose"]), np.asarray(o["size_m"], float))
        for o in plan["workcell"]["obstacles"]
        if o["kind"] == "box"
    ]
    return [build_insertion_scene(t, pieces, folder.robots[t.arm], tables, config) for t in tasks]
