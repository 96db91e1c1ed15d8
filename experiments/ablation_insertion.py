"""The insertion ablation (the method's Table 2, in our simulator): world / path-centric
frame × nominal / residual actions, one specialist per assembly and design, the same
budget and seeds, evaluated on randomised insertions beside the open-loop baseline, with
1, 2 and 3 tries (the method's Table 3, in simulation).

    python experiments/ablation_insertion.py [--assembly beam ...] [--steps 200000]
        [--seed 0] [--episodes 1024] [--tries 3] [--envs 64] [--noise 3] [--jobs 2]
        [--designs path/residual ...] [--lr-schedule adaptive|fixed] [--out DIR] [--replan]

Plans each assembly (dual_panda; or keeps the valid plan in ``OUT/plans/<name>_dual_panda``
unless ``--replan``), measures the training environment's speed (environment steps per
second, 64 environments, 1 and 2 threads), then trains and evaluates the (assembly,
design) cells over ``--jobs`` processes (one thread each). Each policy is evaluated
acting both ways: sampled actions (drawn from its Gaussian, seeded: the policy PPO
optimised) and its mean action. A control beside them: the path / residual policy before
any training, sampled (its unit spread around the planned line: how much of the trained
policy's success is the exploration noise alone). Writes ``ablation_insertion.json`` and
``.md`` and the policies under ``OUT/policies/<assembly>/``.

Resumable: every finished training and evaluation (and each assembly's speed figure) is
kept in ``OUT/cells/`` under a key of its settings, its plan's digest and (evaluations)
its policy file's digest, and a rerun with the same settings takes it from there instead
of doing it again (the whole ablation is many core-hours; it can be run a piece at a
time). A cell's record is named by its assembly and design, not by its settings: a run
with another ``--steps`` (a budget study of some ``--designs``) belongs in another ``--out``
(copy ``OUT/plans`` there to keep the plans).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from common import RESULTS, kept_plan, markdown_table, source_of, write_results

from assemblyopt.formulations.insertion import (
    LR_SCHEDULES,
    POLICY_ACTIONS,
    POLICY_KEEPS,
    GoalOffset,
)
from assemblyopt.io import write_json_atomic
from assemblyopt.sim.insertion import InsertionEnvConfig, insertion_batch, insertion_scenes
from assemblyopt.sim.learn import (
    InsertionPolicy,
    PPOSettings,
    TrainConfig,
    evaluate_insertions,
    train_specialist,
)

DEFAULT = ("beam", "plumbers_block", "car", "cooling_manifold")
DESIGNS = (("world", "nominal"), ("world", "residual"), ("path", "nominal"), ("path", "residual"))
#: the method's Table 2 (% successful steps without intervention, 1,024 runs, Isaac Gym)
METHOD_TABLE_2 = {
    ("world", "nominal"): {"beam": 99.71, "plumbers_block": 49.32, "car": 73.24,
                           "cooling_manifold": 94.92},
    ("world", "residual"): {"beam": 99.71, "plumbers_block": 95.02, "car": 71.09,
                            "cooling_manifold": 95.02},
    ("path", "nominal"): {"beam": 99.71, "plumbers_block": 93.95, "car": 60.35,
                          "cooling_manifold": 92.58},
    ("path", "residual"): {"beam": 99.12, "plumbers_block": 97.46, "car": 70.12,
                           "cooling_manifold": 95.02},
}  # fmt: skip


def env_speed(plan_dir: Path, env: InsertionEnvConfig, threads: int) -> float:
    """Environment steps per second: 64 environments, zero actions, one episode."""
    scenes = insertion_scenes(plan_dir, env)
    batch = insertion_batch(scenes, 64, env, seed=0, threads=threads)
    batch.reset()
    start = time.perf_counter()
    for _ in range(env.episode_steps):
        batch.step(np.zeros((64, 3)))
    wall = time.perf_counter() - start
    batch.close()
    return 64 * env.episode_steps / wall


def cached(
    a: argparse.Namespace, plan_dir: Path, label: str, settings: dict[str, Any]
) -> tuple[Path, dict[str, Any], Any]:
    """The record file of one piece of work and its key: the settings and the plan."""
    digest = hashlib.sha256((plan_dir / "plan.json").read_bytes()).hexdigest()[:16]
    key = {"label": label, "plan": digest, **settings}
    path = a.out / "cells" / f"{label}.json"
    if path.exists():
        record = json.loads(path.read_text())
        if record.get("key") == key:
            return path, key, record["value"]
    return path, key, None


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16] if path.is_file() else ""


def trained(
    a: argparse.Namespace, name: str, plan_dir: Path, env: InsertionEnvConfig
) -> tuple[InsertionPolicy, dict[str, Any]]:
    """The specialist of one (assembly, design) and its training record: trained, or
    taken from an earlier run with the same training settings (its policy file intact)."""
    label = f"{name}_{env.frame}_{env.action}"
    policy_path = a.out / "policies" / name / f"{env.frame}_{env.action}.pt"
    settings = {k: getattr(a, k) for k in ("steps", "seed", "envs", "noise")}
    if a.lr_schedule != "fixed":  # (records made before the schedule existed are "fixed")
        settings["lr_schedule"] = a.lr_schedule
    if a.keep != "last":  # (and before the choice, "last")
        settings["keep"] = a.keep
    path, key, done = cached(a, plan_dir, f"{label}_train", settings)
    if done is not None and done["policy_digest"] == _digest(policy_path):
        return InsertionPolicy.load(policy_path), done
    scenes = insertion_scenes(plan_dir, env)
    ppo = PPOSettings(lr_schedule=a.lr_schedule, keep=a.keep)
    config = TrainConfig(steps=a.steps, seed=a.seed, n_envs=a.envs, env=env, ppo=ppo)
    result = train_specialist(scenes, config)
    policy_path.parent.mkdir(parents=True, exist_ok=True)
    result.policy.save(policy_path)
    record = {
        "steps": result.steps,
        "wall_s": round(result.wall_s, 1),
        "steps_per_s": round(result.steps_per_s, 1),
        "curve": result.curve,
        "policy_digest": _digest(policy_path),
    }
    write_json_atomic(path, {"key": key, "value": record})
    return result.policy, record


def evaluated(
    a: argparse.Namespace,
    label: str,
    plan_dir: Path,
    env: InsertionEnvConfig,
    policy: InsertionPolicy | None,
    policy_digest: str = "",
    actions: str = "sample",
) -> dict[str, Any]:
    """``a.episodes`` randomised insertions with up to ``a.tries`` tries, or their record
    from an earlier run with the same settings and policy file."""
    settings = {k: getattr(a, k) for k in ("episodes", "tries", "noise", "seed")}
    settings |= {"policy": policy_digest, "actions": actions}
    path, key, done = cached(a, plan_dir, label, settings)
    if done is not None:
        return done
    start = time.perf_counter()
    scenes = insertion_scenes(plan_dir, env)
    row = evaluate_insertions(scenes, env, policy, a.episodes, a.seed + 1, 1, a.tries, actions)
    row["wall_s"] = round(time.perf_counter() - start, 1)
    write_json_atomic(path, {"key": key, "value": row})
    return row


def cell(args: tuple[str, Path, str, str, argparse.Namespace]) -> dict[str, Any]:
    """Train and evaluate one (assembly, design) (each piece taken from its record when an
    earlier run did it with the same settings); ``frame`` "open-loop" (a zero residual) and
    "untrained" (the path / residual policy before training, sampled) only evaluate, a
    trained policy is evaluated acting both ways (sampled actions and its mean)."""
    name, plan_dir, frame, action, a = args
    row: dict[str, Any] = {"assembly": name, "frame": frame, "action": action}
    offset = GoalOffset(a.noise / 1e3)
    if frame == "open-loop":  # a zero residual: tracking the planned line
        env = InsertionEnvConfig(action="residual", goal_offset=offset)
        row["eval"] = evaluated(a, f"{name}_open-loop_eval", plan_dir, env, None)
        return row
    if frame == "untrained":  # the target design before training: its exploration noise
        env = InsertionEnvConfig(goal_offset=offset)
        policy = InsertionPolicy.untrained(env, seed=a.seed)
        digest = f"untrained-{a.seed}"
        row["eval"] = evaluated(a, f"{name}_untrained_eval", plan_dir, env, policy, digest)
        return row
    env = InsertionEnvConfig(frame=frame, action=action, goal_offset=offset)
    policy, row["train"] = trained(a, name, plan_dir, env)
    for actions in POLICY_ACTIONS:
        label = f"{name}_{frame}_{action}_eval_{actions}"
        digest = row["train"]["policy_digest"]
        result = evaluated(a, label, plan_dir, env, policy, digest, actions)
        row["eval" if actions == "sample" else f"eval_{actions}"] = result
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--assembly", nargs="+", default=list(DEFAULT))
    ap.add_argument("--steps", type=int, default=200_000, help="training budget per policy")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=1024)
    ap.add_argument("--tries", type=int, default=3)
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--noise", type=float, default=3.0, help="true goal offset, ±mm per axis")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument(
        "--designs",
        nargs="+",
        default=[f"{f}/{a}" for f, a in DESIGNS],
        choices=[f"{f}/{a}" for f, a in DESIGNS],
        help="frame/action designs to train and evaluate (default: all four)",
    )
    ap.add_argument(
        "--lr-schedule",
        default="adaptive",
        choices=LR_SCHEDULES,
        help="PPO's learning rate: the method's adaptive schedule (default), or fixed at 1e-4 "
        "with SB3's early stop at the KL threshold (the training before 2026-12)",
    )
    ap.add_argument(
        "--keep",
        default="last",
        choices=POLICY_KEEPS,
        help="the policy each training keeps: after its last update (default), or the best by "
        "the mean return of its last 100 training episodes (rl_games' best checkpoint)",
    )
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument(
        "--replan",
        action="store_true",
        help="plan the assemblies again with this code (default: keep a valid plan in OUT/plans: "
        "a new plan's digest differs, and every training and evaluation of it is redone)",
    )
    args = ap.parse_args()
    designs = [d for d in DESIGNS if f"{d[0]}/{d[1]}" in args.designs]
    target = ("path", "residual") in designs
    plans: dict[str, Path] = {}
    speed: dict[str, dict[str, float]] = {}
    for name in args.assembly:
        source, units = source_of(name)
        plan_dir = args.out / "plans" / f"{Path(source).name}_dual_panda"
        stats = kept_plan(source, plan_dir, units, "dual_panda", 2, args.replan)
        if not stats["success"]:
            print(f"{name}: no valid plan, left out")
            continue
        plans[name] = plan_dir
        path, key, known = cached(args, plan_dir, f"{name}_speed", {})
        if known is None:
            env = InsertionEnvConfig()
            known = {f"threads_{t}": round(env_speed(plan_dir, env, t), 1) for t in (1, 2)}
            write_json_atomic(path, {"key": key, "value": known})
        speed[name] = known
        print(name, "environment steps/s", speed[name], flush=True)
    # the open-loop baselines and the target design first (a partial run has them)
    order = sorted(designs, key=lambda d: d != ("path", "residual"))
    tasks = [(n, p, "open-loop", "", args) for n, p in plans.items()]
    if target:  # the control: how much of the target design's success is its noise
        tasks += [(n, p, "untrained", "", args) for n, p in plans.items()]
    tasks += [(n, p, f, a, args) for f, a in order for n, p in plans.items()]
    rows = []
    with ProcessPoolExecutor(args.jobs) as pool:
        for row in pool.map(cell, tasks):
            e = row["eval"]
            print(row["assembly"], row["frame"], row["action"], e["success_by_tries"], flush=True)
            rows.append(row)
    by = {(r["assembly"], r["frame"], r["action"]): r for r in rows}

    def pct(x: float) -> str:
        return f"{100 * x:.1f}"

    names = list(plans)

    def first(n: str, f: str, a: str, kind: str = "eval") -> str:
        return pct(by[(n, f, a)][kind]["success_by_tries"][0])

    lines = markdown_table(
        f"Insertion ablation: % successful steps without intervention (1 try), "
        f"{args.episodes} randomised insertions per assembly (±{args.noise:g} mm true goal "
        f"offset); each cell: ours with sampled actions / ours with the mean action / the "
        f"method's Table 2; {args.steps} training steps per policy ({args.lr_schedule} learning "
        f"rate, the {args.keep} policy kept), seed {args.seed}",
        ["frame / action", *names],
        [
            ["open loop (ours)", *[first(n, "open-loop", "") for n in names]],
            *(
                [
                    [
                        "path / residual untrained, sampled (ours)",
                        *[first(n, "untrained", "") for n in names],
                    ]
                ]
                if target
                else []
            ),
            *[
                [
                    f"{f} / {a}",
                    *[
                        f"{first(n, f, a)} / {first(n, f, a, 'eval_mean')} / "
                        f"{METHOD_TABLE_2[(f, a)].get(n, '–')}"
                        for n in names
                    ],
                ]
                for f, a in designs
            ],
        ],
    )

    def by_tries(n: str, f: str, a: str, kind: str) -> str:
        return " / ".join(pct(x) for x in by[(n, f, a)][kind]["success_by_tries"])

    tries = markdown_table(
        "Tries (the method's Table 3 in simulation): % steps successful within 1 / 2 / 3 tries",
        ["design", *names],
        [
            [label, *[by_tries(n, f, a, kind) for n in names]]
            for label, f, a, kind in (
                ("open loop", "open-loop", "", "eval"),
                ("path / residual untrained, sampled actions", "untrained", "", "eval"),
                ("path / residual, sampled actions", "path", "residual", "eval"),
                ("path / residual, mean action", "path", "residual", "eval_mean"),
            )
            if f == "open-loop" or target
        ],
    )
    budget = markdown_table(
        "Training budget per policy (2 cores, one process per policy)",
        [
            "assembly",
            "design",
            "steps",
            "wall s",
            "steps/s",
            "env steps/s (64 envs, 1 / 2 threads)",
        ],
        [
            [
                n,
                f"{f} / {a}",
                by[(n, f, a)]["train"]["steps"],
                by[(n, f, a)]["train"]["wall_s"],
                by[(n, f, a)]["train"]["steps_per_s"],
                f"{speed[n]['threads_1']:.0f} / {speed[n]['threads_2']:.0f}",
            ]
            for n in names
            for f, a in designs
        ],
    )

    def step_rate(n: str, f: str, a: str, kind: str, k: str) -> str:
        return pct(by[(n, f, a)][kind]["per_step_by_tries"][0][k])

    per_step = markdown_table(
        "Per step, after 1 try (ours)",
        ["assembly", "step", "open loop"]
        + (
            ["path / residual untrained", "path / residual, sampled", "path / residual, mean"]
            if target
            else []
        ),
        [
            [
                n,
                k,
                step_rate(n, "open-loop", "", "eval", k),
                *(
                    [
                        step_rate(n, "untrained", "", "eval", k),
                        step_rate(n, "path", "residual", "eval", k),
                        step_rate(n, "path", "residual", "eval_mean", k),
                    ]
                    if target
                    else []
                ),
            ]
            for n in names
            for k in by[(n, "open-loop", "")]["eval"]["per_step"]
        ],
    )
    lines += ["", *tries, "", *budget, "", *per_step]
    data = {
        "steps": args.steps,
        "designs": [f"{f}/{a}" for f, a in designs],
        "lr_schedule": args.lr_schedule,
        "keep": args.keep,
        "seed": args.seed,
        "episodes": args.episodes,
        "noise_mm": args.noise,
        "env_steps_per_s": speed,
        "rows": rows,
        "method_table_2": {f"{f}/{a}": v for (f, a), v in METHOD_TABLE_2.items()},
    }
    write_results(args.out, "ablation_insertion", data, lines)


if __name__ == "__main__":
    main()
