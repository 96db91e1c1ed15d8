"""Gravity-stability benchmark: solve times of the SOCP over partial assemblies.

For each assembly, every prefix of up to ``--orders`` valid insertion orders (from the
precedence graph) is checked with nothing held and with each present part held. Reports
the median and 95th-percentile time of one Clarabel solve (first solve of a problem,
which includes cvxpy's compilation, and re-solves of a cached problem with new
parameters, as in the min-friction bisection), and the share of unstable partial
assemblies. Writes ``experiments/results/stability.json`` and ``stability.md``.

    .venv/bin/python experiments/bench_stability.py [--orders 20]
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import time
from pathlib import Path

import numpy as np
from common import RESULTS, benchmark_sources, markdown_table, write_results

from assemblyopt.assembly import load_assembly
from assemblyopt.formulations.precedence import orders_respecting
from assemblyopt.formulations.stability import StabilityData
from assemblyopt.solvers.precedence import plan_precedence
from assemblyopt.solvers.stability import StabilitySolver


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--orders", type=int, default=20)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    sources = benchmark_sources()
    rows = []
    for src, units in sources:
        asm = load_assembly(src, units=units)
        graph = plan_precedence(asm, jobs=2)
        t0 = time.perf_counter()
        data = StabilityData.from_assembly(asm)
        build_s = time.perf_counter() - t0
        solver = StabilitySolver(data)
        shapes = set()
        for order in itertools.islice(orders_respecting(graph), args.orders):
            for i in range(len(order)):
                present = frozenset(order[: i + 1])
                for held in (None, *sorted(present)):
                    shapes.add((present, held))
        unstable = 0
        for present, held in sorted(shapes, key=lambda s: (len(s[0]), sorted(s[0]), s[1] or "")):
            unstable += not solver.check(present, held).stable
        cold = list(solver.solve_seconds)
        n_cold = len(cold)
        for present, held in sorted(shapes, key=lambda s: (len(s[0]), sorted(s[0]), s[1] or ""))[
            :60
        ]:
            solver.check(present, held, margin=True)
        warm = solver.solve_seconds[n_cold:]
        rows.append(
            {
                "assembly": asm.name,
                "contact_points": len(data.contacts),
                "data_build_s": build_s,
                "shapes": len(shapes),
                "unstable_share": unstable / max(1, len(shapes)),
                "first_solve_ms_median": 1e3 * statistics.median(cold),
                "first_solve_ms_p95": 1e3 * float(np.percentile(cold, 95)),
                "resolve_ms_median": 1e3 * statistics.median(warm) if warm else None,
                "resolve_ms_p95": 1e3 * float(np.percentile(warm, 95)) if warm else None,
                "solves": solver.solves,
            }
        )
        r = rows[-1]
        print(
            f"{asm.name}: {r['shapes']} shapes, "
            f"median first solve {r['first_solve_ms_median']:.1f} ms"
        )
    columns = ("assembly", "contact points", "partial assemblies × held", "unstable")
    columns += ("first solve median / p95 (ms)", "re-solve median / p95 (ms)")
    cells = [
        (
            r["assembly"],
            r["contact_points"],
            r["shapes"],
            f"{100 * r['unstable_share']:.0f} %",
            f"{r['first_solve_ms_median']:.1f} / {r['first_solve_ms_p95']:.1f}",
            f"{r['resolve_ms_median']:.1f} / {r['resolve_ms_p95']:.1f}",
        )
        for r in rows
    ]
    lines = markdown_table("Gravity stability (cvxpy + Clarabel), per solve", columns, cells)
    write_results(args.out, "stability", {"rows": rows}, lines)


if __name__ == "__main__":
    main()
