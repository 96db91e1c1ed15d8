"""Plans executed through the execution layer in simulation: % of insertion steps done
without a person, open loop against the learned specialist with 1, 2, 3 tries and with
the image advisor, at ±3 mm placement noise (the method's Table 3, in simulation).

    python experiments/bench_execute.py [--assembly beam ...] [--runs 100] [--noise 3]
        [--policies DIR] [--train-steps 50000] [--workcell dual_panda] [--jobs 2]
        [--out DIR] [--replan]

Per assembly: plans it (or keeps the plan in ``OUT/plans/<name>_<workcell>`` unless
``--replan``: the kept runs are keyed by the plan), takes its
path-centric residual specialist from ``--policies DIR/<name>/path_residual.pt`` or the
plan's ``policies/`` (training one of ``--train-steps`` if there is none), then runs
``--runs`` randomised runs of the whole plan (placement ±noise mm and ±2°, friction and
masses as ``simulate``'s; run r of every design sees the same draw) for: open loop (one
try), the policy with up to 3 tries (the 1- and 2-try figures from the same runs), and
the policy with 3 tries and the image advisor. Writes ``execute.json`` and
``execute.md``.

Resumable: every finished run is kept in ``OUT/runs/`` (``execute_plan(keep_runs=)``,
keyed by the settings, the plan and the policy file), and a rerun takes the runs it finds
there (100 runs of four assemblies and three designs are many core-hours).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from common import RESULTS, kept_plan, markdown_table, source_of, write_results

from assemblyopt.errors import AssemblyOptError
from assemblyopt.execute.run import ExecuteConfig, execute_plan
from assemblyopt.sim.insertion import InsertionEnvConfig
from assemblyopt.sim.learn import TrainConfig, train_plan
from assemblyopt.sim.run import Randomisation

DEFAULT = ("beam", "plumbers_block", "car", "cooling_manifold")
#: the method's Table 3 (real robot, % steps without intervention): open loop, 1/2/3 tries
METHOD_REAL = {
    "beam": (42, 58, 67, 75),
    "plumbers_block": (25, 58, 58, 67),
    "car": (20, 60, 80, 87),
    "cooling_manifold": (17, 67, 67, 83),
}
DESIGNS = (
    ("open loop", "open-loop", 1, "none"),
    ("policy", "policy", 3, "none"),
    ("policy + image advisor", "policy", 3, "image"),
)


def _policy(plan_dir: Path, name: str, policies: Path | None, steps: int, seed: int) -> Path:
    if policies is not None and (policies / name / "path_residual.pt").is_file():
        return policies / name / "path_residual.pt"
    own = plan_dir / "policies" / "path_residual.pt"
    if not own.is_file():
        train_plan(plan_dir, TrainConfig(steps=steps, seed=seed, env=InsertionEnvConfig()))
    return own


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--assembly", nargs="+", default=list(DEFAULT))
    ap.add_argument("--workcell", default="dual_panda")
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--noise", type=float, default=3.0, help="placement noise, ±mm")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policies", type=Path, default=None)
    ap.add_argument("--train-steps", type=int, default=50_000)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument(
        "--replan", action="store_true", help="plan again (default: keep OUT/plans' plans)"
    )
    args = ap.parse_args()
    rows: list[dict[str, Any]] = []
    for name in args.assembly:
        source, units = source_of(name)
        plan_dir = args.out / "plans" / f"{Path(source).name}_{args.workcell}"
        try:
            stats = kept_plan(source, plan_dir, units, args.workcell, args.jobs, args.replan)
            if not stats["success"]:
                raise AssemblyOptError(f"no valid plan ({stats['stages']['validate']['reason']})")
        except AssemblyOptError as exc:
            rows.append({"assembly": name, "error": str(exc)})
            continue
        policy = _policy(plan_dir, Path(source).name, args.policies, args.train_steps, args.seed)
        row: dict[str, Any] = {"assembly": name, "runs": args.runs, "policy": str(policy)}
        for label, controller, tries, advisor in DESIGNS:
            config = ExecuteConfig(
                controller=controller,
                policy_path=str(policy) if controller == "policy" else None,
                tries=tries,
                advisor=advisor,
                runs=args.runs,
                seed=args.seed,
                randomisation=Randomisation(placement_m=args.noise / 1e3),
                jobs=args.jobs,
            )
            t0 = time.perf_counter()
            ex = execute_plan(plan_dir, config, keep_runs=args.out / "runs")
            s = ex["summary"]
            row[label] = {
                "without_intervention": s["steps_without_intervention"],
                "by_tries": s["steps_without_intervention_by_tries"],
                "placed": s["steps_placed"],
                "steps": s["steps"],
                "wall_s": round(time.perf_counter() - t0, 1),
                "real_time_factor_median": round(ex["stats"]["real_time_factor_median"], 3),
            }
            print(f"{name} {label}: {s['steps_without_intervention_by_tries']}", flush=True)
        rows.append(row)

    def pct(x: float) -> str:
        return f"{100 * x:.1f}"

    table = []
    for r in rows:
        if "error" in r:
            table.append([r["assembly"], "–", r["error"], "", "", "", "", ""])
            continue
        ol, po, im = r["open loop"], r["policy"], r["policy + image advisor"]
        m = METHOD_REAL.get(r["assembly"])
        table.append(
            [
                r["assembly"],
                r["runs"],
                pct(ol["by_tries"][0]),
                " / ".join(pct(x) for x in po["by_tries"]),
                pct(im["by_tries"][-1]),
                pct(po["placed"]),
                f"{m[0]} · {m[1]}/{m[2]}/{m[3]}" if m else "–",
                f"{ol['wall_s'] + po['wall_s'] + im['wall_s']:.0f}",
            ]
        )
    lines = markdown_table(
        f"Insertion steps without intervention (%), ±{args.noise:g} mm placement noise, "
        f"{args.workcell}, seed {args.seed}",
        [
            "assembly",
            "runs",
            "open loop",
            "policy, 1 / 2 / 3 tries",
            "policy + image advisor (3 tries)",
            "placed (policy)",
            "method, real robot: open loop · 1/2/3 tries",
            "wall s",
        ],
        table,
    )
    write_results(args.out, "execute", {"noise_mm": args.noise, "rows": rows}, lines)


if __name__ == "__main__":
    main()
