"""Part-pair coverage two ways: the ordered part pairs (inserted, held) with at least one
grasp pair, among those the precedence allows (the planner's count, which the sequence can
use) and among all ordered pairs (the method's count: its release seeks pairs for every
ordered pair; on beam it found 18 of 20).

    python experiments/pair_coverage.py [--assembly beam ...] [--workcell dual_panda ...]
        [--jobs 2] [--seed 0] [--out DIR]

Per assembly (as given, not turned) and workcell: the precedence and the grasp stage as
``assemblyopt plan`` runs them, then the same pair check (``GraspPlanner.pairs`` with
``any_order``) on the pairs the precedence rules out. Writes ``pair_coverage.json`` and
``.md``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from common import RESULTS, holdable_pairs, markdown_table, source_of, write_results

from assemblyopt.assembly import load_assembly
from assemblyopt.pipeline.stages import load_or_plan_precedence
from assemblyopt.solvers.grasps import GraspConfig, GraspPlanner, plan_grasps
from assemblyopt.workcell import load_workcell

DEFAULT = ("beam", "plumbers_block", "car", "cooling_manifold")
#: the method's public release, run on this machine (issue 15): ordered pairs covered
METHOD = {"beam": "18 of 20"}


def coverage(name: str, cell: str, jobs: int, seed: int) -> dict:
    src, units = source_of(name)
    asm = load_assembly(src, units=units)
    workcell = load_workcell(cell)
    with tempfile.TemporaryDirectory() as tmp:
        graph, _ = load_or_plan_precedence(asm, Path(tmp), jobs=jobs)
    config = GraspConfig(seed=seed)
    t0 = time.perf_counter()
    result = plan_grasps(asm, workcell, graph, config, jobs=jobs)
    seconds = time.perf_counter() - t0
    ids = asm.part_ids
    ordered = [(a, h) for a in ids for h in ids if a != h]
    allowed = holdable_pairs(graph, ids)
    covered = {pair for pair, lst in result.pairs.items() if lst}
    planner = GraspPlanner(asm, workcell, graph, config)
    ruled_out = {}
    for a, h in ordered:
        if (a, h) not in allowed:
            found = planner.pairs(result.parts[a], result.parts[h], any_order=True)
            ruled_out[f"{a}->{h}"] = len(found)
            if found:
                covered.add((a, h))
    return {
        "assembly": name,
        "workcell": cell,
        "parts": len(ids),
        "ordered_pairs": len(ordered),
        "allowed_pairs": len(allowed),
        "covered_allowed": sum(p in covered for p in allowed),
        "covered_all": len(covered),
        "grasp_pairs_ruled_out_pairs": ruled_out,
        "uncovered": sorted(f"{a}->{h}" for a, h in ordered if (a, h) not in covered),
        "grasp_seconds": round(seconds, 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--assembly", nargs="+", default=list(DEFAULT))
    ap.add_argument("--workcell", nargs="+", default=["dual_panda"])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    rows = [coverage(n, c, args.jobs, args.seed) for c in args.workcell for n in args.assembly]
    lines = markdown_table(
        f"Part pairs (inserted, held) with a grasp pair, seed {args.seed}",
        [
            "workcell",
            "assembly",
            "of those the precedence allows",
            "of all ordered pairs (the method's count)",
            "the method's release",
            "not covered",
        ],
        (
            [
                r["workcell"],
                r["assembly"],
                f"{r['covered_allowed']} of {r['allowed_pairs']}",
                f"{r['covered_all']} of {r['ordered_pairs']}",
                METHOD.get(r["assembly"], "–"),
                ", ".join(r["uncovered"]) or "–",
            ]
            for r in rows
        ),
    )
    write_results(args.out, "pair_coverage", {"seed": args.seed, "rows": rows}, lines)


if __name__ == "__main__":
    main()
