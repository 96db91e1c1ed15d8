"""Precedence planning benchmark over the bundled and the shared Fabrica assemblies.

Writes ``experiments/results/precedence.json`` and ``precedence.md``: per assembly the
tiers, edges, path lengths, wall time (median of ``--repeats`` runs) and how many parts
needed the compliant search.

    .venv/bin/python experiments/bench_precedence.py [--jobs 2] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from common import RESULTS, benchmark_sources, markdown_table, write_results

from assemblyopt.assembly import load_assembly
from assemblyopt.solvers.precedence import plan_precedence


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    rows = []
    for src, units in benchmark_sources():
        asm = load_assembly(src, units=units)
        times, graph = [], None
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            graph = plan_precedence(asm, jobs=args.jobs)
            times.append(time.perf_counter() - t0)
        assert graph is not None
        lengths = [graph.paths[p].length_m * 1e3 for p in graph.parts]
        rows.append(
            {
                "assembly": asm.name,
                "parts": len(asm),
                "disassembled": sorted(graph.parts) == sorted(asm.part_ids),
                "tiers": [list(t) for t in graph.tiers],
                "edges": [list(e) for e in graph.edges],
                "raw_edges": len(graph.raw_edges),
                "path_length_mm": {p: round(graph.paths[p].length_m * 1e3, 1) for p in graph.parts},
                "path_length_mm_median": statistics.median(lengths),
                "compliant_parts": list(graph.stats["compliant_parts"]),
                "wall_s": times,
                "wall_s_median": statistics.median(times),
                "jobs": args.jobs,
            }
        )
        print(f"{asm.name}: {statistics.median(times):.2f} s, tiers {rows[-1]['tiers']}")
    columns = ("assembly", "parts", "tiers", "edges (raw)", "median path (mm)", "compliant")
    cells = [
        (
            r["assembly"],
            r["parts"],
            " / ".join(",".join(t) for t in r["tiers"]),
            f"{len(r['edges'])} ({r['raw_edges']})",
            f"{r['path_length_mm_median']:.1f}",
            len(r["compliant_parts"]),
            f"{r['wall_s_median']:.2f}",
        )
        for r in rows
    ]
    title = f"Precedence planning ({args.jobs} jobs, median of {args.repeats} runs)"
    lines = markdown_table(title, (*columns, "wall (s)"), cells)
    write_results(args.out, "precedence", {"rows": rows}, lines)


if __name__ == "__main__":
    main()
