"""Insertion specialists: PPO with an asymmetric critic on the insertion environment.

The learner is Stable-Baselines3's PPO (a maintained library; torch, CPU build). What the
method needs beyond it is small and lives here:

- :class:`InsertionVecEnv`: :class:`~assemblyopt.sim.insertion.InsertionBatch` behind
  SB3's ``VecEnv`` (one process, many environments);
- :class:`AsymmetricPolicy`: the critic sees the actor's 3 numbers and the true goal
  offset (3 more); the actor's input is the same vector with the critic-only entries
  masked to zero (a parameter-free extractor), so its output cannot depend on them;
- :func:`train_specialist`: the method's PPO settings (App. D.3) as defaults, a learning
  curve, the policy saved alone (:class:`InsertionPolicy`, a few hundred kB);
- :class:`KLAdaptiveRate`: the method's learning-rate schedule (rl_games' adaptive one, set
  by its KL threshold), which SB3 does not have: its ``target_kl`` stops an update's epochs
  early instead;
- :func:`evaluate_insertions`: randomised insertions, success per step.

Needs the ``learn`` extra: ``pip install assemblyopt[learn]``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from numpy.typing import NDArray
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import VecEnv
from torch import nn

from assemblyopt.errors import ConfigError
from assemblyopt.formulations.insertion import (
    LR_SCHEDULES,
    POLICY_ACTIONS,
    POLICY_KEEPS,
    check_policy_actions,
)
from assemblyopt.io import write_json_atomic
from assemblyopt.sim.insertion import (
    InsertionBatch,
    InsertionEnvConfig,
    InsertionScene,
    insertion_batch,
    insertion_scenes,
    observation_space,
)

POLICY_FORMAT = "assemblyopt.insertion-policy/1"
ACTOR_INPUTS = 3


class InsertionVecEnv(VecEnv):
    """An :class:`InsertionBatch` as an SB3 vectorised environment. Observations are the
    critic's 6 numbers (the actor's 3 first); rewards are scaled by the config's
    ``reward_scale``; episodes end by time only (``TimeLimit.truncated``)."""

    def __init__(self, batch: InsertionBatch):
        self.batch = batch
        self.render_mode = None
        super().__init__(batch.n, *_spaces())
        self._actions: NDArray | None = None
        #: success and return (the method's reward, summed) of every finished episode, in
        #: order (read by the training callback)
        self.finished: list[bool] = []
        self.returns: list[float] = []
        self._return = np.zeros(self.num_envs)

    def reset(self) -> NDArray[np.float32]:
        _, critic = self.batch.reset(self._seeds[0] if self._seeds else None)
        self._reset_seeds()
        self._return[:] = 0.0  # (every episode starts again)
        return critic.astype(np.float32)

    def step_async(self, actions: NDArray) -> None:
        self._actions = actions

    def step_wait(self):
        assert self._actions is not None
        _, critic, reward, done, success, info = self.batch.step(self._actions)
        self._return += reward
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for i in np.nonzero(done)[0]:
            infos[i] = {
                "terminal_observation": info["final_critic"][i].astype(np.float32),
                "TimeLimit.truncated": True,
                "is_success": bool(success[i]),
            }
            self.finished.append(bool(success[i]))
            self.returns.append(float(self._return[i]))
            self._return[i] = 0.0
        r = (reward * self.batch.config.reward_scale).astype(np.float32)
        return critic.astype(np.float32), r, done.copy(), infos

    def close(self) -> None:
        self.batch.close()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        owner = self if attr_name in self.__dict__ else self.batch
        return [getattr(owner, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self.batch, attr_name, value)

    def env_method(self, method_name: str, *args: Any, indices: Any = None, **kw: Any) -> list:
        return [getattr(self.batch, method_name)(*args, **kw)] * len(self._get_indices(indices))

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False] * len(self._get_indices(indices))


class ActorInputs(BaseFeaturesExtractor):
    """The observation with every entry after the first ``keep`` set to zero."""

    def __init__(self, observation_space: spaces.Box, keep: int = ACTOR_INPUTS):
        super().__init__(observation_space, int(np.prod(observation_space.shape)))
        mask = torch.zeros(self.features_dim)
        mask[:keep] = 1.0
        self.register_buffer("mask", mask)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return observations.flatten(1) * self.mask


class AsymmetricPolicy(ActorCriticPolicy):
    """Actor on the first :data:`ACTOR_INPUTS` numbers, critic on all of them."""

    def __init__(self, *args: Any, **kwargs: Any):
        kwargs["share_features_extractor"] = False
        super().__init__(*args, **kwargs)
        self.pi_features_extractor = ActorInputs(self.observation_space)


@dataclass(frozen=True)
class PPOSettings:
    """The method's PPO settings (App. D.3, Table 1) in SB3's terms."""

    net_arch: tuple[int, ...] = (256, 128, 64)
    learning_rate: float = 1e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    ent_coef: float = 0.003
    max_grad_norm: float = 1.0
    n_steps: int = 32
    batch_size: int = 512
    n_epochs: int = 8
    vf_coef: float = 2.0
    kl_threshold: float = 0.016
    clip_range: float = 0.2
    #: :data:`~assemblyopt.formulations.insertion.LR_SCHEDULES`: "adaptive" (the method's,
    #: :class:`KLAdaptiveRate` from ``learning_rate``), "fixed" (``learning_rate``
    #: throughout, ``kl_threshold`` as SB3's ``target_kl``, which stops an update's epochs
    #: early: this project's training until 2026-12)
    lr_schedule: str = "adaptive"
    #: :data:`~assemblyopt.formulations.insertion.POLICY_KEEPS`: the policy after the last
    #: update, or the best one (:class:`BestPolicy`)
    keep: str = "last"
    #: "best": the mean return of this many of the last training episodes (rl_games' 100)
    best_window: int = 100

    def __post_init__(self) -> None:
        if self.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(
                f"unknown learning-rate schedule {self.lr_schedule!r}.",
                f"Use one of {', '.join(LR_SCHEDULES)}.",
            )
        if self.keep not in POLICY_KEEPS:
            raise ConfigError(
                f"unknown policy to keep {self.keep!r}.", f"Use one of {', '.join(POLICY_KEEPS)}."
            )
        if self.best_window < 1:
            raise ConfigError(f"best_window {self.best_window}.", "Give a positive number.")


@dataclass
class BestPolicy:
    """rl_games' best checkpoint: after each rollout (before the update that follows it),
    the mean return (the method's reward summed over an episode) of the last ``window``
    finished training episodes (once there are that many); the state of the policy that
    played the rollout when that is the highest so far (strictly: the earlier of equals),
    with the step it was reached at. The return, not the success: success saturates at 1
    over 100 episodes early in a residual policy's training, which would keep the first
    such policy. The episodes are those the training rollouts finished, never an
    evaluation's; a training that finishes fewer than ``window`` keeps its last policy."""

    window: int
    mean_return: float = -np.inf
    steps: int = -1
    state: dict[str, Any] | None = None

    def offer(self, steps: int, returns: Sequence[float], policy: torch.nn.Module) -> bool:
        """Keep ``policy``'s state if the last ``window`` of ``returns`` beat the best."""
        if len(returns) < self.window:
            return False
        mean = float(np.mean(returns[-self.window :]))
        if mean <= self.mean_return:
            return False
        self.mean_return, self.steps = mean, int(steps)
        self.state = {k: v.detach().clone() for k, v in policy.state_dict().items()}
        return True


@dataclass
class KLAdaptiveRate:
    """rl_games' adaptive learning rate, the method's schedule (rates in SB3's units).

    After each epoch of an update, the epoch's KL divergence of the policy from the
    rollout's (SB3's estimator on each minibatch as the epoch reaches it, before its
    step, averaged: rl_games' "standard" schedule) sets the rate for what follows:
    divided by ``factor`` above ``2 × kl_threshold``, multiplied by it below
    ``kl_threshold / 2``, kept within [``min_rate``, ``max_rate``]. ``history`` keeps
    (KL, rate before, rate after) per epoch.
    """

    rate: float
    kl_threshold: float
    factor: float = 1.5
    min_rate: float = 1e-6
    max_rate: float = 1e-2
    history: list[tuple[float, float, float]] = field(default_factory=list)

    def update(self, kl: float) -> float:
        """The rate after an epoch whose minibatches were ``kl`` from the rollout's policy."""
        before = self.rate
        if kl > 2.0 * self.kl_threshold:
            self.rate = max(self.rate / self.factor, self.min_rate)
        elif kl < 0.5 * self.kl_threshold:
            self.rate = min(self.rate * self.factor, self.max_rate)
        self.history.append((float(kl), before, self.rate))
        return self.rate

    def attach(self, model: PPO) -> None:
        """Drive ``model``'s rate: its schedule reads :attr:`rate`, and its rollout buffer's
        epoch pass (``get``, one call per epoch) measures each minibatch's KL as it hands
        it out and ends with an :meth:`update` and the new rate set on the optimiser."""
        model.lr_schedule = lambda _progress: self.rate
        one_pass = model.rollout_buffer.get

        def epoch(batch_size: int | None = None):  # type: ignore[no-untyped-def]
            kls = []
            for batch in one_pass(batch_size):
                with torch.no_grad():
                    dist = model.policy.get_distribution(batch.observations)
                    log_ratio = dist.log_prob(batch.actions) - batch.old_log_prob
                    kls.append(float(torch.mean(torch.exp(log_ratio) - 1.0 - log_ratio)))
                yield batch
            rate = self.update(float(np.mean(kls)))
            for group in model.policy.optimizer.param_groups:
                group["lr"] = rate

        model.rollout_buffer.get = epoch  # type: ignore[method-assign]


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 200_000
    seed: int = 0
    n_envs: int = 64
    threads: int = 1
    env: InsertionEnvConfig = field(default_factory=InsertionEnvConfig)
    ppo: PPOSettings = field(default_factory=PPOSettings)

    def __post_init__(self) -> None:
        if self.steps < 1 or self.n_envs < 1:
            raise ConfigError(
                f"steps {self.steps}, n_envs {self.n_envs}.", "Give positive numbers."
            )


class InsertionPolicy:
    """A trained actor, alone: ``act(actor_obs[, rng]) -> action`` (the mean, or a draw), with the
    environment settings it was trained under. Saved with :meth:`save` as one torch file
    (state of the actor's layers and a JSON header)."""

    def __init__(self, policy: AsymmetricPolicy, env: InsertionEnvConfig, meta: dict[str, Any]):
        self.policy = policy
        self.env = env
        self.meta = meta

    @torch.no_grad()
    def act(
        self, actor_obs: NDArray, rng: np.random.Generator | None = None
    ) -> NDArray[np.float64]:
        """Actions (n, 3) in [-1, 1] for actor observations (n, 3) (already scaled): the
        Gaussian's mean, or with ``rng`` a draw from the Gaussian (its learned spread, the
        policy PPO optimised), clipped to the action box as in training."""
        obs = np.zeros((len(actor_obs), 2 * ACTOR_INPUTS), np.float32)
        obs[:, :ACTOR_INPUTS] = actor_obs
        x = torch.as_tensor(obs)
        latent = self.policy.mlp_extractor.forward_actor(self.policy.pi_features_extractor(x))
        a = self.policy.action_net(latent).numpy().astype(np.float64)
        if rng is not None:
            std = np.exp(self.policy.log_std.numpy().astype(np.float64))
            a = a + std * rng.standard_normal(a.shape)
        return np.clip(a, -1.0, 1.0)

    @classmethod
    def untrained(
        cls, env: InsertionEnvConfig, ppo: PPOSettings | None = None, seed: int = 0
    ) -> InsertionPolicy:
        """The policy before any training (``seed`` draws its initial weights; torch's
        global generator is left as it was): a mean close to zero (SB3 initialises the
        action layer with gain 0.01) and a spread of 1, the exploration noise alone."""
        ppo = ppo or PPOSettings()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            net = make_policy(ppo)
        return cls(net, env, {"net_arch": list(ppo.net_arch), "untrained_seed": seed})

    def save(self, path: Path | str) -> Path:
        path = Path(path)
        keep = ("mlp_extractor.policy_net.", "action_net.", "log_std")
        state = {k: v for k, v in self.policy.state_dict().items() if k.startswith(keep)}
        header = {"format": POLICY_FORMAT, "env": _env_json(self.env), **self.meta}
        tmp = path.with_suffix(path.suffix + ".tmp")
        torch.save({"header": json.dumps(header, sort_keys=True), "state": state}, tmp)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: Path | str) -> InsertionPolicy:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"no policy file {path}.", "Train one with `assemblyopt train`.")
        blob = torch.load(path, map_location="cpu", weights_only=True)
        header = json.loads(blob["header"])
        if header.get("format") != POLICY_FORMAT:
            raise ConfigError(
                f"{path} is not an insertion policy ({header.get('format')!r}).",
                f"Give a file written by `assemblyopt train` ({POLICY_FORMAT}).",
            )
        env = _env_from_json(header["env"])
        policy = make_policy(PPOSettings(net_arch=tuple(header["net_arch"])))
        missing = policy.load_state_dict(blob["state"], strict=False)
        if missing.unexpected_keys:
            raise ConfigError(f"{path}: unexpected entries {missing.unexpected_keys}.", "Retrain.")
        meta = {k: v for k, v in header.items() if k not in ("format", "env")}
        return cls(policy, env, meta)


def _env_json(env: InsertionEnvConfig) -> dict[str, Any]:
    d = asdict(env)
    d.pop("physics")
    return d


def _env_from_json(d: dict[str, Any]) -> InsertionEnvConfig:
    from assemblyopt.formulations.insertion import GoalOffset

    d = dict(d)
    d["goal_offset"] = GoalOffset(**d["goal_offset"])
    return InsertionEnvConfig(**d)


def _spaces() -> tuple[spaces.Box, spaces.Box]:
    return (
        observation_space(),
        spaces.Box(-1.0, 1.0, (3,), np.float32),
    )


def _policy_kwargs(ppo: PPOSettings) -> dict[str, Any]:
    arch = list(ppo.net_arch)
    return {"net_arch": {"pi": arch, "vf": arch}, "activation_fn": nn.ELU}


def make_policy(ppo: PPOSettings) -> AsymmetricPolicy:
    """A fresh (untrained) policy of the given architecture."""
    obs, act = _spaces()
    return AsymmetricPolicy(obs, act, lambda _: ppo.learning_rate, **_policy_kwargs(ppo))


class _Curve(BaseCallback):
    """Success rate of the episodes finished in each rollout, and a progress callback."""

    def __init__(
        self,
        env: InsertionVecEnv,
        total: int,
        progress: Callable[[int, int], None],
        best: BestPolicy | None = None,
    ):
        super().__init__()
        self.env = env
        self.total = total
        self.progress = progress
        self.best = best
        self.rows: list[dict[str, float]] = []
        self._seen = 0

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        new = self.env.finished[self._seen :]
        returns = self.env.returns[self._seen :]
        self._seen = len(self.env.finished)
        if new:
            row = {"steps": int(self.num_timesteps), "success": float(np.mean(new)), "n": len(new)}
            row["return"] = float(np.mean(returns))
            # the rate the last update ended with (SB3 sets the callback's model)
            row["learning_rate"] = float(self.model.policy.optimizer.param_groups[0]["lr"])
            self.rows.append(row)
        if self.best is not None:  # (before the update: the policy that played them)
            self.best.offer(int(self.num_timesteps), self.env.returns, self.model.policy)
        self.progress(int(self.num_timesteps), self.total)


@dataclass
class TrainResult:
    policy: InsertionPolicy
    curve: list[dict[str, float]]
    steps: int
    wall_s: float

    @property
    def steps_per_s(self) -> float:
        return self.steps / max(self.wall_s, 1e-9)


def train_specialist(
    scenes: list[InsertionScene],
    config: TrainConfig,
    progress: Callable[[int, int], None] | None = None,
) -> TrainResult:
    """Train one specialist on every scene (the steps of one assembly)."""
    torch.manual_seed(config.seed)
    torch.set_num_threads(1)  # small networks: one thread is fastest and deterministic
    batch = insertion_batch(scenes, config.n_envs, config.env, config.seed, config.threads)
    venv = InsertionVecEnv(batch)
    venv.seed(config.seed)
    p = config.ppo
    model = PPO(
        AsymmetricPolicy,
        venv,
        learning_rate=p.learning_rate,
        n_steps=p.n_steps,
        batch_size=min(p.batch_size, p.n_steps * config.n_envs),
        n_epochs=p.n_epochs,
        gamma=p.gamma,
        gae_lambda=p.gae_lambda,
        clip_range=p.clip_range,
        ent_coef=p.ent_coef,
        vf_coef=p.vf_coef,
        max_grad_norm=p.max_grad_norm,
        target_kl=p.kl_threshold if p.lr_schedule == "fixed" else None,
        policy_kwargs=_policy_kwargs(p),
        seed=config.seed,
        device="cpu",
        verbose=0,
    )
    # SB3's default logger makes a folder SB3-<date> in the temporary directory per run
    model.set_logger(Logger(folder=None, output_formats=[]))
    if p.lr_schedule == "adaptive":
        KLAdaptiveRate(p.learning_rate, p.kl_threshold).attach(model)
    best = BestPolicy(p.best_window) if p.keep == "best" else None
    curve = _Curve(venv, config.steps, progress or (lambda a, b: None), best)
    start = time.perf_counter()
    model.learn(total_timesteps=config.steps, callback=curve)
    wall = time.perf_counter() - start
    venv.close()
    meta: dict[str, Any] = {
        "net_arch": list(p.net_arch),
        "steps": int(model.num_timesteps),
        "seed": config.seed,
        "tasks": [s.task.name for s in scenes],
        "kept": {"policy": "last", "steps": int(model.num_timesteps)},
    }
    if best is not None and best.state is not None:
        model.policy.load_state_dict(best.state)
        meta["kept"] = {
            "policy": "best",
            "steps": best.steps,
            "training_return": best.mean_return,
            "window": best.window,
        }
    return TrainResult(
        InsertionPolicy(model.policy, config.env, meta), curve.rows, int(model.num_timesteps), wall
    )


def evaluate_insertions(
    scenes: list[InsertionScene],
    env: InsertionEnvConfig,
    policy: InsertionPolicy | None,
    episodes: int = 1024,
    seed: int = 1,
    threads: int = 1,
    tries: int = 1,
    actions: str = "sample",
    details: bool = False,
) -> dict[str, Any]:
    """``episodes`` randomised insertions, spread evenly over the scenes (the steps),
    with ``policy`` (None: a zero action, i.e. open-loop tracking with ``residual``) acting
    as ``actions`` says (:data:`POLICY_ACTIONS`; the draws are seeded), with up to
    ``tries`` tries each (back off along the path and retry, the same true goal).
    Success per step and overall (the share of successful steps), after each try. With
    ``details``, also ``"insertions"``: per insertion its step's index, whether it
    succeeded, the true goal offset and where it ended (TCP − true goal), both in the
    path frame unscaled (mm; +z points back along the path to its free end)."""
    check_policy_actions(actions)
    draws = np.random.default_rng([seed, 1]) if actions == "sample" else None
    n = max(episodes, len(scenes))
    batch = insertion_batch(scenes, n, env, seed, threads, auto_reset=False)
    actor, _ = batch.reset()
    success = np.zeros(n, bool)
    after: list[NDArray] = []
    for k in range(tries):
        if k:
            batch.back_off(np.nonzero(~success)[0])
            actor, _ = batch.observe()
        for _ in range(env.episode_steps):
            if success.all():
                break
            # the policy sees every row (one batch shape: the same actions as stepping all)
            a = np.zeros((n, 3)) if policy is None else policy.act(actor, draws)
            actor, _, _, _, ok, _ = batch.step(a, ~success)  # a success is final
            success |= ok
        after.append(success.copy())
    batch.close()
    insertions = []
    if details:
        R = np.stack([s.task.frame("path").R_frame_world for s in scenes])[batch.scene_of]
        offset_mm = 1e3 * np.einsum("nij,nj->ni", R, batch.offset)
        end_mm = 1e3 * np.einsum("nij,nj->ni", R, batch.tcp - batch.goal_true)
        for i in range(n):
            insertions.append(
                {
                    "step": int(batch.scene_of[i]),
                    "success": bool(success[i]),
                    "offset_mm": [round(float(x), 4) for x in offset_mm[i]],
                    "end_mm": [round(float(x), 4) for x in end_mm[i]],
                }
            )

    def rates(ok: NDArray) -> dict[str, float]:
        return {s.task.name: float(ok[batch.scene_of == i].mean()) for i, s in enumerate(scenes)}

    return {
        "episodes": n,
        "success": float(success.mean()),
        "per_step": rates(success),
        "success_by_tries": [float(ok.mean()) for ok in after],
        "per_step_by_tries": [rates(ok) for ok in after],
    } | ({"insertions": insertions} if details else {})


def write_learning_curve(path: Path, curve: list[dict[str, float]], title: str) -> None:
    """The learning curve (episode success per rollout against environment steps), PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    ax.plot([r["steps"] for r in curve], [100 * r["success"] for r in curve], lw=1.5)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episodes successful (%)")
    ax.set_ylim(-2, 102)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, metadata={"Software": None})
    plt.close(fig)
    tmp.replace(path)


def write_training(out: Path, result: TrainResult, name: str, extra: dict[str, Any]) -> Path:
    """``out/<name>.pt`` (the policy), ``<name>_curve.png`` and ``<name>.json``."""
    path = result.policy.save(out / f"{name}.pt")
    write_learning_curve(out / f"{name}_curve.png", result.curve, name)
    write_json_atomic(
        out / f"{name}.json",
        {
            "policy": path.name,
            "steps": result.steps,
            "wall_s": round(result.wall_s, 2),
            "steps_per_s": round(result.steps_per_s, 1),
            "curve": result.curve,
            **extra,
        },
    )
    return path


def train_plan(
    out: Path | str,
    config: TrainConfig,
    evaluation_episodes: int = 256,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Train the specialist of the plan in ``out`` and write it to
    ``out/policies/<frame>_<action>{.pt,.json,_curve.png}``; the record (also in the JSON)
    has the open-loop and trained success over ``evaluation_episodes`` randomised
    insertions (seed ``config.seed + 1``, apart from the training seeds)."""
    out = Path(out)
    scenes = insertion_scenes(out, config.env)
    if not scenes:
        raise ConfigError(
            f"the plan in {out} has no insertion step to learn (every step is a first "
            "placement, pre-placed or screwed).",
            "Train on a plan with parts inserted into others.",
        )
    open_loop_env = replace(config.env, action="residual")
    before = evaluate_insertions(
        scenes, open_loop_env, None, evaluation_episodes, config.seed + 1, config.threads
    )
    result = train_specialist(scenes, config, progress)
    after = {
        actions: evaluate_insertions(
            scenes,
            config.env,
            result.policy,
            evaluation_episodes,
            config.seed + 1,
            config.threads,
            actions=actions,
        )
        for actions in POLICY_ACTIONS
    }
    name = f"{config.env.frame}_{config.env.action}"
    folder = out / "policies"
    folder.mkdir(exist_ok=True)
    record = {
        "frame": config.env.frame,
        "action": config.env.action,
        "seed": config.seed,
        "n_envs": config.n_envs,
        "goal_offset_m": config.env.goal_offset.range_m,
        "ppo": {**asdict(config.ppo), "net_arch": list(config.ppo.net_arch)},
        "open_loop": before,
        "trained": after["sample"],
        "trained_mean": after["mean"],
    }
    path = write_training(folder, result, name, record)
    return {
        **record,
        "policy": str(path),
        "steps": result.steps,
        "wall_s": result.wall_s,
        "steps_per_s": result.steps_per_s,
    }
