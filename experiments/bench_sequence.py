"""Sequence benchmark: DP vs CP-SAT per assembly (time, objective, search size).

Runs precedence and grasps (2 jobs) per assembly, then solves the same sequence program
with both solvers. Writes ``experiments/results/sequence.json`` and ``sequence.md``.

    .venv/bin/python experiments/bench_sequence.py [--assembling 10] [--holding 5]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from common import RESULTS, benchmark_sources, markdown_table, write_results

from assemblyopt.assembly import load_assembly
from assemblyopt.formulations.sequence import (
    MAX_ASSEMBLING_GRASPS,
    MAX_HOLDING_GRASPS,
    SequenceData,
    sequence_problem,
)
from assemblyopt.solvers.grasps import plan_grasps
from assemblyopt.solvers.precedence import plan_precedence
from assemblyopt.solvers.sequence import CpSatSequencer, SequenceDP
from assemblyopt.workcell import load_workcell


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--assembling",
        type=int,
        default=MAX_ASSEMBLING_GRASPS,
        help="assembling grasps kept per part",
    )
    parser.add_argument(
        "--holding", type=int, default=MAX_HOLDING_GRASPS, help="holding grasps kept per part"
    )
    parser.add_argument("--workcell", default="dual_panda")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    sources = benchmark_sources()
    cell = load_workcell(args.workcell)
    rows = []
    for src, units in sources:
        asm = load_assembly(src, units=units)
        graph = plan_precedence(asm, jobs=2)
        grasps = plan_grasps(asm, cell, graph, jobs=2)
        data = SequenceData.from_stages(
            asm, graph, grasps.to_json(), cell.T_world_assembly, args.assembling, args.holding
        )
        problem = sequence_problem(data)
        dp = SequenceDP().solve(problem)
        cp = CpSatSequencer().solve(problem)
        same = bool(
            dp.success and cp.success and np.allclose(dp.cost, cp.cost, rtol=1e-6, atol=1e-9)
        )
        rows.append(
            {
                "assembly": asm.name,
                "parts": len(asm),
                "dp_status": dp.status.value,
                "dp_s": dp.stats.get("seconds"),
                "dp_states": dp.stats.get("states"),
                "dp_edges": dp.stats.get("edges"),
                "dp_cost": None if dp.cost is None else [float(v) for v in dp.cost],
                "cpsat_status": cp.status.value,
                "cpsat_s": cp.stats.get("seconds"),
                "cpsat_variables": cp.stats.get("variables"),
                "cpsat_cost": None if cp.cost is None else [float(v) for v in cp.cost],
                "same_objective": same,
                "order": None if dp.solution is None else list(dp.solution.order),
            }
        )
        r = rows[-1]
        print(f"{asm.name}: dp {r['dp_s']:.2f} s, cpsat {r['cpsat_s']:.2f} s, same {same}")
    columns = ("assembly", "parts", "DP (s)", "DP states / edges", "CP-SAT (s)", "CP-SAT vars")
    cells = [
        (
            r["assembly"],
            r["parts"],
            f"{r['dp_s']:.2f}",
            f"{r['dp_states']} / {r['dp_edges']}",
            f"{r['cpsat_s']:.2f}",
            r["cpsat_variables"],
            "yes" if r["same_objective"] else "NO",
            ", ".join(f"{v:.4g}" for v in (r["dp_cost"] or [])),
        )
        for r in rows
    ]
    title = (
        f"Sequence: DP vs CP-SAT ({args.assembling} assembling / {args.holding} holding "
        "grasps per part)"
    )
    lines = markdown_table(title, (*columns, "same optimum", "f1, f2, f3, f4 (costs)"), cells)
    write_results(args.out, "sequence", {"rows": rows}, lines)


if __name__ == "__main__":
    main()
