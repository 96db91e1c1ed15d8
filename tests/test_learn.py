"""Learned insertion: the path-centric frame, the actions, the training environment, PPO.

The frame is checked against an independent construction (a rotation found by SVD of
the path direction's complement); the residual action with a zero policy against
open-loop tracking of the planned line computed here; training against the untrained
policy on the bundled peg_beam (fixed seeds, a few seconds of PPO).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from assemblyopt.errors import ConfigError
from assemblyopt.formulations.insertion import (
    GoalDistance,
    GoalOffset,
    Inserted,
    InsertionAction,
    InsertionState,
    PathFrame,
    insertion_tasks,
    resample_path,
)

DIRECTIONS = [
    (1, 0, 0),
    (-1, 0, 0),
    (0, 1, 0),
    (0, -1, 0),
    (0, 0, 1),  # the naive formula divides by zero here
    (0, 0, -1),
    (1, 1, 1),
    (0.3, -0.2, 0.9),
    (1e-9, 0.0, 1.0),  # within 1e-9 of +z
    (-0.5, 0.1, -0.8),
]


@pytest.mark.parametrize("direction", DIRECTIONS)
def test_path_frame_maps_the_insertion_to_minus_z_scaled_to_2_cm(direction):
    d = np.asarray(direction, float)
    d /= np.linalg.norm(d)
    free = np.array([0.1, -0.2, 0.3])
    length = 0.037
    assembled = free + length * d
    frame = PathFrame.along(free, assembled)
    R = frame.R_frame_world
    assert np.all(np.isfinite(R))
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
    assert frame.scale == pytest.approx(length / 0.02)
    u = frame.to_frame(assembled - free)
    assert np.allclose(u, [0.0, 0.0, -0.02], atol=1e-12)
    # lateral directions keep their length; the mapping inverts
    lateral = np.linalg.svd(d[None])[2][1:]  # an independent basis of the normal plane
    for v in lateral:
        w = frame.to_frame(v)
        assert abs(w[2]) < 1e-12 and np.linalg.norm(w) == pytest.approx(1.0)
    v = np.random.default_rng(0).normal(size=(5, 3))
    assert np.allclose(frame.from_frame(frame.to_frame(v)), v, atol=1e-12)


def test_world_frame_is_identity_and_bad_names_are_typed_errors():
    f = PathFrame.world()
    v = np.array([[0.1, 0.2, 0.3]])
    assert np.array_equal(f.to_frame(v), v)
    with pytest.raises(ConfigError, match="path, world"):
        PathFrame.named("tool", np.zeros(3), np.ones(3))
    with pytest.raises(ConfigError, match="residual, nominal"):
        InsertionAction(f, "delta")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="zero length"):
        PathFrame.along(np.zeros(3), np.zeros(3))


def test_reward_and_success_terms_evaluate_in_the_scaled_frame():
    free, goal = np.array([0.0, 0.0, 0.05]), np.zeros(3)  # 5 cm: scale 2.5
    frame = PathFrame.along(free, goal)
    at = InsertionState(np.array([[0.0, 0.0, 0.01], [0.004, 0.0, 0.0]]), goal, goal)
    cost = GoalDistance(frame)
    assert np.allclose(cost.values(at), [1000 * 0.01 / 2.5, 1000 * 0.004])
    far = InsertionState(np.array([0.0, 0.2, 0.0]), goal, goal)
    assert cost.evaluate(far) == pytest.approx(30.0)  # capped at 3 cm
    ok = Inserted(frame)
    assert ok.evaluate(at).tolist() == pytest.approx([0.004 - 0.005, 0.004 - 0.005])
    assert ok.is_satisfied(InsertionState(np.array([0.0, 0.0, 0.012]), goal, goal))
    assert not ok.is_satisfied(InsertionState(np.array([0.0, 0.006, 0.0]), goal, goal))


def test_residual_with_a_zero_policy_tracks_the_planned_line_to_the_goal():
    """Targets of a zero residual policy, against the planned line stepped here: each
    target is one 5 mm step (scaled frame) from the TCP along the line, the last lands on
    the goal; the nominal mode with a zero policy stays put."""
    free, goal = np.array([0.02, 0.01, 0.08]), np.array([0.0, 0.0, 0.0])
    frame = PathFrame.along(free, goal)
    act = InsertionAction(frame, "residual")
    tcp = free.copy()
    line = (goal - free) / np.linalg.norm(goal - free)
    step_world = 0.005 * frame.scale  # along the path, the scaled step is this long
    for _ in range(40):
        target = act.target(InsertionState(tcp, goal, goal), np.zeros(3))
        expect = tcp + line * min(step_world, np.linalg.norm(goal - tcp))
        assert np.allclose(target, expect, atol=1e-12)
        tcp = target  # a perfect tracker
    assert np.allclose(tcp, goal, atol=1e-12)
    nominal = InsertionAction(frame, "nominal")
    assert np.array_equal(nominal.target(InsertionState(free, goal, goal), np.zeros(3)), free)


def test_resample_path_is_even_by_arc_length():
    P = np.array([[0, 0, 0], [0, 0, 1.0], [0, 1.0, 1.0]])
    Q = resample_path(P, 5)
    assert np.allclose(Q[[0, -1]], P[[0, -1]])
    assert np.allclose(np.linalg.norm(np.diff(Q, axis=0), axis=1), 0.5)


def test_goal_offset_draws_within_its_range():
    off = GoalOffset(0.003).draw(np.random.default_rng(0), 1000)
    assert off.shape == (1000, 3) and np.abs(off).max() <= 0.003
    assert np.abs(off).max() > 0.0029


# --- environments and training on a plan of bundled:peg_beam ------------------------------


@pytest.fixture(scope="module")
def scenes(planned: Path):
    from assemblyopt.sim.insertion import InsertionEnvConfig, insertion_scenes

    return insertion_scenes(planned, InsertionEnvConfig())


def test_insertion_tasks_of_a_plan(planned: Path):
    plan = json.loads((planned / "plan.json").read_text())
    tasks = insertion_tasks(plan)
    order = [s["part"] for s in plan["sequence"]["steps"]]
    assert [t.part for t in tasks] == order[1:]  # every step after the first placement
    for t in tasks:
        k = order.index(t.part)
        assert t.assembled == tuple(order[:k])
        assert np.allclose(t.path_tcp_m[0], t.T_world_tcp_goal[:3, 3], atol=1e-9)
        assert len(t.path_tcp_m) == 10 and t.length_m > 0.0


def test_exact_insertions_succeed_open_loop_and_offsets_make_them_fail(scenes):
    from assemblyopt.sim.insertion import InsertionEnvConfig
    from assemblyopt.sim.learn import evaluate_insertions

    exact = InsertionEnvConfig(goal_offset=GoalOffset(0.0))
    r = evaluate_insertions(scenes, exact, None, episodes=len(scenes), seed=0)
    assert r["success"] == 1.0, r  # the pegs go into their bores through the beam
    off = evaluate_insertions(scenes, InsertionEnvConfig(), None, episodes=64, seed=0)
    pegs = [v for k, v in off["per_step"].items() if "peg" in k]
    assert max(pegs) < 0.5, off  # ±3 mm offsets: open loop jams on the 0.2 mm clearance
    # the details of each insertion, in the path frame: the true offset as drawn (within
    # the box), a success ends within 5 mm of the true goal, a jammed one short of it
    d = evaluate_insertions(scenes, InsertionEnvConfig(), None, episodes=64, seed=0, details=True)
    assert {k: v for k, v in d.items() if k != "insertions"} == off
    ins = d["insertions"]
    assert len(ins) == 64 and [x["step"] for x in ins] == [i % len(scenes) for i in range(64)]
    for x in ins:
        task = scenes[x["step"]].task
        R = task.frame("path").R_frame_world
        assert np.abs(R.T @ np.array(x["offset_mm"])).max() <= 3.0 + 1e-3
        end = np.array(x["end_mm"])
        if x["success"]:  # the success test is 5 mm in the scaled frame (z / scale)
            assert np.linalg.norm(end * [1, 1, 1 / task.frame("path").scale]) < 5.0 + 1e-3
        elif "peg" in task.name:
            assert end[2] > 1.0  # stopped short of the goal, back along the path (+z)


def test_the_warp_backend_steps_the_same_insertions(scenes, monkeypatch):
    """mujoco-warp (here on warp's CPU device) against MuJoCo's C: the exact insertions
    tracked open loop, the same TCP to 10 µm at every policy step, through the contact of
    the pegs in their bores (contact that jams and slides diverges in time: float32 and
    another solver); an environment left out of ``active`` keeps its state on both."""
    import sys
    from dataclasses import replace

    from assemblyopt.sim.insertion import InsertionEnvConfig, insertion_batch

    with pytest.raises(ConfigError, match=r"unknown physics backend 'gpu'.*mujoco, warp"):
        InsertionEnvConfig(backend="gpu")
    pytest.importorskip("mujoco_warp", reason="the warp extra is not installed")
    cpu = InsertionEnvConfig(goal_offset=GoalOffset(0.0))
    n = len(scenes)
    batches = [
        insertion_batch(scenes, n, cfg, 3, auto_reset=False)
        for cfg in (cpu, replace(cpu, backend="warp"))
    ]
    for b in batches:
        b.reset()
    active = np.ones(n, bool)
    success = np.zeros((2, n), bool)
    a = np.zeros((n, 3))
    for k in range(30):
        active[0] = not 3 <= k < 8  # environment 0 sits out five steps
        before = [b.tcp[0].copy() for b in batches]
        for j, b in enumerate(batches):
            success[j] |= b.step(a, active)[4]
        assert np.abs(batches[0].tcp - batches[1].tcp).max() < 1e-5, k
        if not active[0]:
            assert all(np.array_equal(b.tcp[0], p) for b, p in zip(batches, before, strict=True))
    assert success[0].all() and np.array_equal(success[0], success[1])
    monkeypatch.setitem(sys.modules, "mujoco_warp", None)
    with pytest.raises(ConfigError, match=r"needs mujoco-warp.*warp"):
        insertion_batch(scenes, 1, replace(cpu, backend="warp"))


def test_gymnasium_api(scenes):
    from gymnasium.utils.env_checker import check_env

    from assemblyopt.sim.insertion import InsertionEnv, InsertionEnvConfig

    env = InsertionEnv(scenes, InsertionEnvConfig(episode_steps=8))
    check_env(env, skip_render_check=True)
    env.reset(seed=3)
    total, end = 0.0, {}
    for _ in range(8):
        _, r, terminated, truncated, end = env.step(np.zeros(3, np.float32))
        total += r
    assert truncated and not terminated and "is_success" in end and total < 0.0


def test_a_policy_acts_by_its_mean_or_by_seeded_draws_from_its_gaussian():
    """Checked against SB3's own action distribution of the same network."""
    import torch

    from assemblyopt.sim.insertion import InsertionEnvConfig
    from assemblyopt.sim.learn import InsertionPolicy, PPOSettings, make_policy

    torch.manual_seed(0)
    net = make_policy(PPOSettings())
    with torch.no_grad():
        net.log_std.copy_(torch.log(torch.tensor([0.05, 0.1, 0.2])))
    policy = InsertionPolicy(net, InsertionEnvConfig(), {"net_arch": [256, 128, 64]})
    x = np.random.default_rng(1).normal(size=(4, 3))
    obs = torch.as_tensor(np.hstack([x, 100.0 * np.ones((4, 3))]), dtype=torch.float32)
    with torch.no_grad():
        dist = net.get_distribution(obs).distribution  # the critic-only inputs are ignored
        mean = dist.mean.numpy()
        std = dist.stddev.numpy()
    assert np.allclose(policy.act(x), np.clip(mean, -1, 1), atol=1e-6)
    drawn = policy.act(x, np.random.default_rng(7))
    assert np.array_equal(drawn, policy.act(x, np.random.default_rng(7)))  # seeded
    assert not np.allclose(drawn, policy.act(x))
    # many draws at one observation: the Gaussian's mean and spread (clipped to the box)
    one = np.repeat(x[:1], 20_000, axis=0)
    draws = policy.act(one, np.random.default_rng(3))
    assert np.all(np.abs(draws) <= 1.0)
    inside = np.abs(mean[0]) + 4 * std[0] < 1.0
    assert inside.any()
    assert np.allclose(draws.mean(0)[inside], mean[0][inside], atol=4 * std[0][inside] / 140)
    assert np.allclose(draws.std(0)[inside], std[0][inside], rtol=0.03)


def test_training_improves_on_the_untrained_policy_and_the_saved_policy_acts_alike(
    scenes, tmp_path: Path
):
    """Nominal actions in the world frame (the hardest design to start from: an untrained
    policy barely moves). A few seconds of PPO at ±3 mm must beat it on fixed seeds."""
    from assemblyopt.sim.insertion import InsertionEnvConfig
    from assemblyopt.sim.learn import (
        InsertionPolicy,
        TrainConfig,
        evaluate_insertions,
        train_specialist,
    )

    env = InsertionEnvConfig(frame="world", action="nominal")
    config = TrainConfig(steps=24_576, seed=0, n_envs=32, env=env)
    untrained = InsertionPolicy.untrained(env, config.ppo, seed=0)
    before = evaluate_insertions(scenes, env, untrained, episodes=128, seed=5)
    result = train_specialist(scenes, config)
    after = evaluate_insertions(scenes, env, result.policy, episodes=128, seed=5)
    assert after["success"] >= before["success"] + 0.1, (before, after)
    assert result.curve and result.steps >= 24_576
    path = result.policy.save(tmp_path / "p.pt")
    assert path.stat().st_size < 1_000_000
    loaded = InsertionPolicy.load(path)
    x = np.random.default_rng(1).normal(size=(64, 3))
    assert np.array_equal(loaded.act(x), result.policy.act(x))
    assert loaded.env == env
    with pytest.raises(ConfigError, match="no policy file"):
        InsertionPolicy.load(tmp_path / "missing.pt")


def test_kl_adaptive_rate_follows_the_rl_games_rule():
    from assemblyopt.sim.learn import KLAdaptiveRate, PPOSettings

    s = KLAdaptiveRate(1e-4, 0.016)
    assert s.update(0.05) == pytest.approx(1e-4 / 1.5)  # over 2 × threshold: slower
    assert s.update(0.02) == pytest.approx(1e-4 / 1.5)  # within the band: kept
    assert s.update(0.001) == pytest.approx(1e-4)  # under half the threshold: faster
    for _ in range(40):
        s.update(0.0)
    assert s.rate == 1e-2  # capped
    for _ in range(60):
        s.update(1.0)
    assert s.rate == 1e-6
    assert len(s.history) == 103 and s.history[0] == (0.05, 1e-4, pytest.approx(1e-4 / 1.5))
    with pytest.raises(ConfigError, match="learning-rate schedule"):
        PPOSettings(lr_schedule="cosine")


def test_the_adaptive_rate_drives_the_optimiser_after_every_epoch(scenes):
    """The rate the optimiser ends each update with moves under "adaptive" and stays at
    the given one under "fixed" (the rule itself: the test above)."""
    from dataclasses import replace

    from assemblyopt.sim.insertion import InsertionEnvConfig
    from assemblyopt.sim.learn import PPOSettings, TrainConfig, train_specialist

    env = InsertionEnvConfig()
    # 8 updates of 8 epochs; each env's second episode ends with the last rollout
    config = TrainConfig(steps=4096, seed=0, n_envs=16, env=env)
    adaptive = train_specialist(scenes, config)
    rates = [row["learning_rate"] for row in adaptive.curve]
    fixed = train_specialist(scenes, replace(config, ppo=PPOSettings(lr_schedule="fixed")))
    assert len(rates) == 2 and [row["learning_rate"] for row in fixed.curve] == [1e-4] * 2
    assert rates != [1e-4] * 2  # it moved (32 and 64 epochs in)


def test_best_policy_keeps_the_first_highest_window_return():
    """rl_games' best checkpoint: the mean return of the last ``window`` training
    episodes, offered after each rollout; the first of equals kept, a copy of the state."""
    import torch

    from assemblyopt.sim.learn import BestPolicy, PPOSettings

    net = torch.nn.Linear(2, 1)
    best = BestPolicy(window=4)
    assert not best.offer(10, [-1.0, -2.0, -3.0], net)  # fewer episodes than the window
    assert best.offer(20, [-9.0, -1.0, -2.0, -3.0, -2.0], net) and best.mean_return == -2.0
    kept = {k: v.clone() for k, v in net.state_dict().items()}
    with torch.no_grad():
        net.weight.add_(1.0)  # an update: the kept state must not follow it
    assert not best.offer(30, [-4.0, -2.0, -1.0, -1.0], net)  # -2.0 again
    assert all(torch.equal(best.state[k], v) for k, v in kept.items())
    assert best.offer(40, [-1.0, -1.0, -2.0, -0.5], net) and best.steps == 40
    assert best.mean_return == -1.125 and torch.equal(best.state["weight"], net.weight)
    with pytest.raises(ConfigError, match="policy to keep"):
        PPOSettings(keep="median")


def test_training_keeps_the_policy_of_its_best_rollout(scenes):
    """With ``keep="best"`` and a window of one rollout's episodes, the policy kept is
    the one that played the first rollout of the highest mean return on the learning
    curve."""
    from assemblyopt.sim.insertion import InsertionEnvConfig
    from assemblyopt.sim.learn import PPOSettings, TrainConfig, train_specialist

    # 16 envs, 128-step episodes, 32-step rollouts: 16 episodes end every 4th rollout
    ppo = PPOSettings(keep="best", best_window=16)
    config = TrainConfig(steps=8192, seed=0, n_envs=16, env=InsertionEnvConfig(), ppo=ppo)
    result = train_specialist(scenes, config)
    kept = result.policy.meta["kept"]
    rows = result.curve
    assert len(rows) == 4 and all(r["n"] == 16 for r in rows)
    first_best = max(rows, key=lambda r: r["return"])  # (max returns the first of equals)
    assert kept["policy"] == "best" and kept["window"] == 16
    assert kept["steps"] == first_best["steps"]
    assert kept["training_return"] == pytest.approx(first_best["return"])


def test_the_untrained_policy_is_seeded_and_leaves_torch_alone() -> None:
    """The ablation's control: the same weights for the same seed, whatever torch's
    global generator did before, and that generator unchanged; its spread is 1."""
    import torch

    from assemblyopt.sim.insertion import InsertionEnvConfig
    from assemblyopt.sim.learn import InsertionPolicy

    env = InsertionEnvConfig()
    torch.manual_seed(123)
    before = torch.get_rng_state()
    a = InsertionPolicy.untrained(env, seed=3)
    assert torch.equal(torch.get_rng_state(), before)
    torch.rand(5)
    b = InsertionPolicy.untrained(env, seed=3)
    c = InsertionPolicy.untrained(env, seed=4)
    x = np.random.default_rng(0).normal(size=(16, 3))
    assert np.array_equal(a.act(x), b.act(x))
    assert not np.array_equal(a.act(x), c.act(x))
    assert np.allclose(a.policy.log_std.detach().numpy(), 0.0)
    assert np.abs(a.act(x)).max() < 0.1  # SB3's action layer starts near zero
