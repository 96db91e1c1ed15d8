"""Where and why insertions fail: for each step of each assembly, the path / residual
specialist of an ablation run (and, beside it, the same design before training) over
randomised insertions at ±3 mm, one try, sampled actions; how far the failed insertions
got along the path and how far their true goal was off sideways, against the successful
ones, and success by the sideways offset.

    python experiments/insertion_failures.py --ablation DIR [--assembly beam ...]
        [--episodes 1024] [--noise 3] [--seed 0] [--out DIR]

``--ablation DIR`` is the ``--out`` of ``ablation_insertion.py``: its plans
(``DIR/plans/<name>_dual_panda``) and policies (``DIR/policies/<name>/path_residual.pt``).
Writes ``insertion_failures.json`` (every insertion: step, success, true offset and end,
in the path frame) and ``insertion_failures.md``.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np
from common import RESULTS, markdown_table, source_of, write_results

from assemblyopt.formulations.insertion import GoalOffset
from assemblyopt.sim.insertion import insertion_scenes
from assemblyopt.sim.learn import InsertionPolicy, evaluate_insertions

DEFAULT = ("beam", "plumbers_block", "car", "cooling_manifold")
#: sideways (across the path) true offset bins, mm
BINS_MM = (0.0, 1.0, 2.0, 3.0, 4.3)


def _median(x: np.ndarray) -> str:
    return f"{np.median(x):.1f}" if len(x) else "–"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--ablation", type=Path, required=True)
    ap.add_argument("--assembly", nargs="+", default=list(DEFAULT))
    ap.add_argument("--episodes", type=int, default=1024)
    ap.add_argument("--noise", type=float, default=3.0, help="true goal offset, ±mm per axis")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    rows: list[list[Any]] = []
    bins: list[list[Any]] = []
    data: dict[str, Any] = {"noise_mm": args.noise, "episodes": args.episodes, "assemblies": {}}
    for name in args.assembly:
        plan_dir = args.ablation / "plans" / f"{Path(source_of(name)[0]).name}_dual_panda"
        policy_file = args.ablation / "policies" / name / "path_residual.pt"
        if not policy_file.is_file():
            print(f"{name}: no {policy_file}, left out")
            continue
        trained = InsertionPolicy.load(policy_file)
        # the environment the policy was trained in, at this noise
        env = replace(trained.env, goal_offset=GoalOffset(args.noise / 1e3))
        scenes = insertion_scenes(plan_dir, env)
        record: dict[str, Any] = {}
        for label, policy in (
            ("trained", trained),
            ("untrained", InsertionPolicy.untrained(env, seed=args.seed)),
        ):
            start = time.perf_counter()
            r = evaluate_insertions(
                scenes, env, policy, args.episodes, args.seed + 1, actions="sample", details=True
            )
            print(name, label, f"{r['success']:.3f}", f"{time.perf_counter() - start:.0f} s")
            record[label] = r
            ins = r["insertions"]
            step = np.array([x["step"] for x in ins])
            ok = np.array([x["success"] for x in ins])
            off = np.array([x["offset_mm"] for x in ins])
            end = np.array([x["end_mm"] for x in ins])
            side = np.linalg.norm(off[:, :2], axis=1)
            for s, scene in enumerate(scenes):
                m = step == s
                f, g = m & ~ok, m & ok
                short = end[f, 2]  # how far short of the goal along the path
                rows.append(
                    [
                        name,
                        scene.task.name,
                        label,
                        f"{100 * ok[m].mean():.1f}",
                        f"{scene.task.length_m * 1e3:.1f}",
                        _median(short),
                        _median(np.linalg.norm(end[f, :2], axis=1)),
                        _median(side[f]),
                        _median(side[g]),
                    ]
                )
            cells = []
            for lo, hi in pairwise(BINS_MM):
                b = (side >= lo) & (side < hi)
                cells.append(f"{100 * ok[b].mean():.1f} ({b.sum()})" if b.any() else "–")
            bins.append([name, label, *cells])
        data["assemblies"][name] = record
    lines = markdown_table(
        f"Insertion failures: one try, sampled actions, {args.episodes} randomised insertions "
        f"per assembly (±{args.noise:g} mm true goal offset); lengths and medians in mm; "
        "'short' is how far a failed insertion ended from the goal along the path, 'sideways' "
        "across it",
        [
            "assembly",
            "step",
            "policy",
            "success %",
            "path length",
            "failed: short",
            "failed: sideways end",
            "failed: sideways offset",
            "succeeded: sideways offset",
        ],
        rows,
    )
    lines += [
        "",
        *markdown_table(
            "Success % by the true goal's sideways offset (insertions in the bin)",
            [
                "assembly",
                "policy",
                *[f"{lo:g}–{hi:g} mm" for lo, hi in pairwise(BINS_MM)],
            ],
            bins,
        ),
    ]
    write_results(args.out, "insertion_failures", data, lines)


if __name__ == "__main__":
    main()
