"""Plans executed in MuJoCo: open-loop success per step under placement noise, the
stability program against the physics, and the real-time factor.

    python experiments/bench_simulate.py [--assembly beam ...] [--trials 50]
        [--noise 1,3] [--workcell dual_panda] [--jobs 2] [--out DIR]

Plans each assembly (or reuses ``OUT/plans/<name>``, the stage cache resumes), then per
noise level runs ``--trials`` randomised trials (placement ±noise mm and ±2°, friction
×[0.8, 1.2], masses ×[0.9, 1.1]; trial 0 in process, the rest over ``--jobs``). Writes
``simulate.json`` and ``simulate.md``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from common import RESULTS, markdown_table, source_of, write_results

from assemblyopt.errors import AssemblyOptError
from assemblyopt.pipeline.run import run_plan
from assemblyopt.sim.run import Randomisation, SimConfig, simulate_plan

DEFAULT = ("beam", "plumbers_block", "car", "cooling_manifold")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--assembly", nargs="+", default=list(DEFAULT))
    ap.add_argument("--workcell", default="dual_panda")
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--noise", default="1,3", help="placement noise levels, ±mm")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--fixture", choices=("mould", "held"), default="mould")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    noises = [float(x) for x in args.noise.split(",")]
    rows: list[dict[str, Any]] = []
    for name in args.assembly:
        source, units = source_of(name)
        plan_dir = args.out / "plans" / f"{Path(source).name}_{args.workcell}"
        t0 = time.perf_counter()
        try:
            run_plan(source, plan_dir, units=units, workcell_name=args.workcell, jobs=args.jobs)
        except AssemblyOptError as exc:
            rows.append({"assembly": name, "error": str(exc)})
            continue
        plan_s = time.perf_counter() - t0
        for noise in noises:
            config = SimConfig(
                trials=args.trials,
                seed=args.seed,
                randomisation=Randomisation(placement_m=noise / 1e3),
                fixture=args.fixture,
                jobs=args.jobs,
            )
            t1 = time.perf_counter()

            def done(what: str, t: float, name: str = name, noise: float = noise) -> None:
                if what.startswith("trial ") and " of " in what:  # a trial finished
                    print(f"  {name} ±{noise:g} mm: {what} done", flush=True)

            result = simulate_plan(plan_dir, config, done)
            row = {
                "assembly": name,
                "noise_mm": noise,
                "fixture": args.fixture,
                "trials": args.trials,
                "plan_s": round(plan_s, 1),
                "simulate_s": round(time.perf_counter() - t1, 1),
                "summary": result.sim["summary"],
                "pieces": {p: d["pieces"] for p, d in result.stats["decomposition"].items()},
                "hull_fallbacks": {
                    p: d["hull_fallbacks"] for p, d in result.stats["decomposition"].items()
                },
                "decomposition_s": {
                    p: d["seconds"] for p, d in result.stats["decomposition"].items()
                },
                "real_time_factor_median": result.stats["real_time_factor_median"],
                "first_trial": result.sim["trials"][0]["steps"],
            }
            rows.append(row)
            print(name, noise, row["summary"]["steps"], flush=True)
    lines = markdown_table(
        f"Open-loop execution in MuJoCo ({args.workcell}, fixture {args.fixture}, "
        f"{args.trials} trials per noise level)",
        [
            "assembly",
            "noise ±mm",
            "success rate per step",
            "whole plan",
            "stability agreement (ss/sf/fs/ff; untested, not as planned)",
            "RTF",
            "pieces",
        ],
        [
            [
                r["assembly"],
                r.get("noise_mm", "-"),
                ", ".join(f"{s['part']} {s['success_rate']:.0%}" for s in r["summary"]["steps"])
                if "summary" in r
                else r["error"],
                f"{r['summary']['plan_success_rate']:.0%}" if "summary" in r else "-",
                (
                    "{stands_stood}/{stands_fell}/{falls_stood}/{falls_fell}; {not_tested}, "
                    "{not_as_planned}".format(**r["summary"]["stability_agreement"])
                    if "summary" in r
                    else "-"
                ),
                round(r["real_time_factor_median"], 2) if "summary" in r else "-",
                sum(r.get("pieces", {}).values()) or "-",
            ]
            for r in rows
        ],
    )
    write_results(args.out, "simulate", rows, lines)


if __name__ == "__main__":
    main()
