"""IK benchmark: success rate and solve time on reachable random targets, per robot.

Targets are FK of random joint vectors inside the limits (5 cm/rad margin); every solver
gets the same targets in one run. Writes ``experiments/results/ik.json`` and ``ik.md``.

    .venv/bin/python experiments/bench_ik.py [--targets 500]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from common import RESULTS, markdown_table, write_results

from assemblyopt.formulations.ik import JointLimits
from assemblyopt.solvers.ik import CasadiIK, DampedLeastSquaresIK, IpoptIK, PinocchioIK, PlacoIK
from assemblyopt.workcell import load_workcell, preset_names


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", type=int, default=500)
    parser.add_argument("--ipopt-targets", type=int, default=100, help="IPOPT is slower")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    rows = []
    for name in preset_names():
        robot = load_workcell(name).robot("assemble")
        rng = np.random.default_rng(0)
        lim = JointLimits(robot, 0.05)
        targets = [robot.fk(rng.uniform(lim.lower, lim.upper)) for _ in range(args.targets)]
        for solver, n in (
            (PinocchioIK(), args.targets),
            (CasadiIK(), args.targets),
            (DampedLeastSquaresIK(), args.targets),
            (PlacoIK(), args.targets),
            (IpoptIK(), args.ipopt_targets),
        ):
            times, ok = [], 0
            for T in targets[:n]:
                t0 = time.perf_counter()
                res = solver.solve_pose(robot, T)
                times.append(time.perf_counter() - t0)
                ok += res.success
            ms = 1e3 * np.array(times)
            rows.append(
                {
                    "workcell": name,
                    "robot": robot.name,
                    "solver": solver.id,
                    "targets": n,
                    "success_rate": ok / n,
                    "median_ms": float(np.median(ms)),
                    "p95_ms": float(np.percentile(ms, 95)),
                }
            )
            r = rows[-1]
            print(
                f"{name} {solver.id}: {100 * r['success_rate']:.1f} %, "
                f"median {r['median_ms']:.2f} ms"
            )
    cells = [
        (
            r["robot"],
            r["solver"],
            r["targets"],
            f"{100 * r['success_rate']:.1f} %",
            f"{r['median_ms']:.2f}",
            f"{r['p95_ms']:.2f}",
        )
        for r in rows
    ]
    lines = markdown_table(
        "IK on reachable random targets (tolerance 0.1 mm, 1 mrad; up to 9 initial guesses)",
        ("robot", "solver", "targets", "success", "median (ms)", "p95 (ms)"),
        cells,
    )
    write_results(args.out, "ik", {"rows": rows}, lines)


if __name__ == "__main__":
    main()
