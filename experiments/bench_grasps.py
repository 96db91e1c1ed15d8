"""Grasp benchmark: counts and wall time per assembly and workcell (Alg. 2-5).

Per assembly: candidates, feasible assembling / holding grasps per part (min, total),
parts without grasps (and why), pairs, wall time with ``--jobs``. Writes
``experiments/results/grasps.json`` and ``grasps.md``.

    .venv/bin/python experiments/bench_grasps.py [--jobs 2] [--workcell dual_panda ...]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from common import RESULTS, benchmark_sources, markdown_table, write_results

from assemblyopt.assembly import load_assembly
from assemblyopt.solvers.grasps import GraspConfig, plan_grasps
from assemblyopt.solvers.precedence import plan_precedence
from assemblyopt.workcell import load_workcell


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--workcell", nargs="+", default=["dual_panda"])
    parser.add_argument("--points", type=int, default=200)
    parser.add_argument("--grasps", type=int, default=100)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    sources = benchmark_sources()
    config = GraspConfig(surface_points=args.points, max_grasps=args.grasps)
    rows = []
    for name in args.workcell:
        workcell = load_workcell(name)
        for src, units in sources:
            asm = load_assembly(src, units=units)
            graph = plan_precedence(asm, jobs=args.jobs)
            t0 = time.perf_counter()
            result = plan_grasps(asm, workcell, graph, config, jobs=args.jobs)
            wall = time.perf_counter() - t0
            parts = result.parts
            missing = {
                p: {
                    role: r.explanation(role)
                    for role in ("assemble", "hold")
                    if r.explanation(role)
                }
                for p, r in parts.items()
                if not (r.assembling and r.holding)
            }
            rows.append(
                {
                    "workcell": name,
                    "assembly": asm.name,
                    "parts": len(asm),
                    "candidates": sum(len(r.candidates) for r in parts.values()),
                    "assembling": {p: len(r.assembling) for p, r in parts.items()},
                    "holding": {p: len(r.holding) for p, r in parts.items()},
                    "pairs": result.stats["pairs"],
                    "parts_without_grasps": missing,
                    "wall_s": wall,
                    "pair_s": result.stats["pair_seconds"],
                    "jobs": args.jobs,
                }
            )
            print(f"{name} {asm.name}: {wall:.1f} s, missing {list(missing)}")
    columns = ("workcell", "assembly", "parts", "candidates", "assembling min / total")
    columns += ("holding min / total", "pairs", "parts without grasps", "wall (s)")
    cells = [
        (
            r["workcell"],
            r["assembly"],
            r["parts"],
            r["candidates"],
            f"{min(r['assembling'].values())} / {sum(r['assembling'].values())}",
            f"{min(r['holding'].values())} / {sum(r['holding'].values())}",
            r["pairs"],
            ", ".join(r["parts_without_grasps"]) or "-",
            f"{r['wall_s']:.1f}",
        )
        for r in rows
    ]
    title = (
        f"Grasps ({args.points} surface points, ≤ {args.grasps} grasps per part, {args.jobs} jobs)"
    )
    lines = markdown_table(title, columns, cells)
    write_results(args.out, "grasps", {"rows": rows, "config": dict(config.__dict__)}, lines)


if __name__ == "__main__":
    main()
