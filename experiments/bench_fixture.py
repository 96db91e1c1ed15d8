"""Fixture benchmark: board area (MaxRects vs CP-SAT), material volume, wall time.

Runs precedence, grasps and the sequence per assembly, then the fixture design, and
writes ``experiments/results/fixture.json`` and ``fixture.md``.

    .venv/bin/python experiments/bench_fixture.py
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from common import RESULTS, benchmark_sources, markdown_table, write_results

from assemblyopt.assembly import load_assembly
from assemblyopt.pipeline.stages import (
    fixture_stage,
    grasps_stage,
    precedence_stage,
    sequence_stage,
)
from assemblyopt.workcell import load_workcell


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workcell", default="dual_panda")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    sources = benchmark_sources()
    cell = load_workcell(args.workcell)
    rows = []
    for src, units in sources:
        asm = load_assembly(src, units=units)
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp)
            graph, _ = precedence_stage(asm, out, jobs=2)
            grasps_stage(asm, cell, graph, out, jobs=2)
            sequence_stage(out)
            t0 = time.perf_counter()
            result, data = fixture_stage(out, args.workcell)
            wall = time.perf_counter() - t0
        rows.append(
            {
                "assembly": asm.name,
                "parts": len(asm),
                "board_mm": data["board_mm"],
                "maxrects_area_mm2": data["maxrects_area_mm2"],
                "cpsat_area_mm2": data["cpsat_area_mm2"],
                "material_cm3": data["material_volume_m3"] * 1e6,
                "watertight": bool(result.mesh.is_watertight),
                "layout_solver": data["stats"]["layout_solver"],
                "wall_s": wall,
            }
        )
        r = rows[-1]
        print(f"{asm.name}: {r['board_mm']} mm, {r['wall_s']:.1f} s")
    columns = ("assembly", "parts", "board (mm)", "MaxRects area (cm²)", "CP-SAT area (cm²)")
    columns += ("material (cm³)", "watertight", "layout by", "wall (s)")
    cells = [
        (
            r["assembly"],
            r["parts"],
            f"{r['board_mm'][0]} × {r['board_mm'][1]}",
            f"{r['maxrects_area_mm2'] / 100:.0f}",
            f"{r['cpsat_area_mm2'] / 100:.0f}",
            f"{r['material_cm3']:.0f}",
            r["watertight"],
            r["layout_solver"],
            f"{r['wall_s']:.1f}",
        )
        for r in rows
    ]
    lines = markdown_table(f"Pickup fixture ({args.workcell})", columns, cells)
    write_results(args.out, "fixture", {"rows": rows}, lines)


if __name__ == "__main__":
    main()
