"""End-to-end benchmark: `assemblyopt plan` per assembly and workcell, 2 jobs.

For every assembly (bundled, then the shared Fabrica and extra ones) and workcell, runs the whole
pipeline from an empty folder in a fresh process (so memory and caches are per run) and
reports the wall time and success of each stage, the total, and the validator's verdict.
Writes ``experiments/results/plan.json`` and ``plan.md``; the plans themselves go to
``experiments/results/plans/<workcell>/<assembly>/``.

    .venv/bin/python experiments/bench_plan.py [--workcell dual_panda dual_ur5 dual_xarm]
        [--assembly beam car] [--jobs 2] [--seed 0] [--baseline DIR] [--swap-roles]

``--baseline DIR``: another checkout with its own ``.venv`` (for example
``git worktree add /tmp/base 210e1bb && make -C /tmp/base setup``) plans every
assembly too, just before the current code, so both are measured in one run under the
same load; ``plan_baseline.md`` then compares them (times, ratio, validity, f1-f4).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

from common import RESULTS, benchmark_sources, holdable_pairs, write_results

from assemblyopt.pipeline import STAGES
from assemblyopt.plan import assembling_arm


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workcell", nargs="+", default=["dual_panda"])
    parser.add_argument("--assembly", nargs="*", help="names to run (default: all)")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--baseline", type=Path, help="a checkout with its own .venv")
    parser.add_argument(
        "--swap-roles",
        action="store_true",
        help="plan with the arms' roles free per step (assemblyopt plan --swap-roles; the "
        "baseline as it is)",
    )
    args = parser.parse_args()
    exe = Path(sys.executable).parent / "assemblyopt"
    base_exe = None if args.baseline is None else args.baseline / ".venv" / "bin" / "assemblyopt"
    if base_exe is not None and not base_exe.is_file():
        raise SystemExit(f"{base_exe} is missing: run `make setup` in {args.baseline}")
    rows = []
    compared = []
    for cell in args.workcell:
        for src, units in benchmark_sources():
            name = src.split(":")[-1] if src.startswith("bundled:") else Path(src).name
            if args.assembly and name not in args.assembly:
                continue
            run = (src, units, cell, args.jobs, args.seed)
            if base_exe is not None:
                base_out = args.out / "plans_baseline" / cell / name
                _, base_wall, base_stats = _plan(base_exe, base_out, *run)
            out = args.out / "plans" / cell / name
            proc, wall, stats = _plan(exe, out, *run, swap_roles=args.swap_roles)
            stages = stats.get("stages", {})
            per_part = (stages.get("grasps", {}).get("counts") or {}).get("per_part") or {}
            row = {
                "assembly": name,
                "workcell": cell,
                "exit_code": proc.returncode,
                "wall_s": round(wall, 2),
                "success": bool(stats.get("success")),
                "stages": {
                    s: {
                        "seconds": stages[s].get("seconds"),
                        "success": stages[s].get("success"),
                        "reason": stages[s].get("reason"),
                        "peak_rss_mb": stages[s].get("peak_rss_mb"),
                    }
                    for s in STAGES
                    if s in stages
                },
                "motion": stages.get("motion", {}).get("counts"),
                "excluded_grasps": stages.get("motion", {}).get("excluded_grasps"),
                "feedback": stages.get("motion", {}).get("feedback"),
                "validate": stages.get("validate", {}).get("counts"),
                "error": proc.stderr.strip().splitlines()[-1:] if proc.returncode else [],
            }
            orientation = stats.get("orientation") or {}
            row["orientation"] = orientation.get("label", "–")
            row.update(_sequence_figures(out))
            # (a part set by hand has no candidates by design)
            placed = set(row.get("pre_placed") or [])
            row["candidates_min"] = min(
                (v["candidates"] for p, v in per_part.items() if p not in placed), default=None
            )
            rows.append(row)
            if base_exe is not None:
                compared.append(_compare(row, stats, base_wall, base_stats, base_out))
            status = "ok" if row["success"] else "FAILED"
            if proc.returncode:  # a valid plan whose report then failed still exits non-zero
                status += f" (exit {proc.returncode}: {' '.join(row['error'])})"
            print(f"{cell} {name}: {status} in {wall:.1f} s")
    lines = [
        f"End-to-end `assemblyopt plan`, {args.jobs} jobs, seed {args.seed}; seconds per stage "
        "(✗ = failed there).",
        "",
        "| workcell | assembly | "
        + " | ".join(STAGES)
        + " | total (s) | valid | robot time (s): one arm at a time → both (at most: "
        "the busier arm's own motion time) | max accel / limit "
        "| fewest candidates | feedback attempts | timing fallbacks | peak RSS (MB) "
        "| f1 | f2 | f3 | f4 | steps held | steps with the roles swapped "
        "| part pairs with a grasp pair, of those the "
        "precedence allows (of all ordered pairs) "
        "| smallest stability margin | built | pre-placed | screwed / pushed home |",
        "|---|---|" + "---|" * len(STAGES) + "---|---|---|---|---|---|---|---|" + "---|" * 11,
    ]
    for r in rows:
        cells = []
        for s in STAGES:
            st = r["stages"].get(s)
            if st is None:
                cells.append("–")
            else:
                mark = "" if st["success"] else " ✗"
                cells.append(f"{st['seconds']:.1f}{mark}")
        motion = r["motion"] or {}
        ratio = (r["validate"] or {}).get("max_acceleration_ratio")
        accel = "–" if ratio is None else f"{ratio:.3f}"  # (1.00 would hide 1.0006)
        rss = max((st.get("peak_rss_mb") or 0) for st in r["stages"].values()) if r["stages"] else 0
        lines.append(
            f"| {r['workcell']} | {r['assembly']} | "
            + " | ".join(cells)
            + f" | {r['wall_s']:.1f} | {'yes' if r['success'] else 'no'} | "
            f"{_robot_time(motion, r.get('busiest_arm_s'))} | {accel} | {r['candidates_min']} | "
            f"{(r['feedback'] or {}).get('attempts', '–')} | "
            f"{motion.get('timing_fallbacks', '–')} | {rss:.0f} | "
            + " | ".join(_fmt(v) for v in r.get("objective") or ["–"] * 4)
            + f" | {r.get('steps_held', '–')} | {r.get('role_swaps', '–')} "
            f"| {r.get('pair_coverage', '–')} | "
            f"{_fmt(r.get('smallest_margin', '–'))} | {r['orientation']} | "
            f"{', '.join(r.get('pre_placed') or []) or '–'} | {r.get('how') or '–'} |"
        )
    failures = [r for r in rows if not r["success"]]
    if failures:
        lines += ["", "Failures:"]
        lines += [f"- {r['workcell']} {r['assembly']}: {' '.join(r['error'])}" for r in failures]
    write_results(args.out, "plan", {"jobs": args.jobs, "seed": args.seed, "runs": rows}, lines)
    if compared:
        _write_comparison(args, compared)


def _plan(
    exe: Path,
    out: Path,
    src: str,
    units: str,
    cell: str,
    jobs: int,
    seed: int,
    swap_roles: bool = False,
) -> tuple[subprocess.CompletedProcess, float, dict]:
    """One `assemblyopt plan` from an empty folder: (process, wall seconds, stats.json)."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [str(exe), "plan", src, "--units", units, "--out", str(out)]
    cmd += ["--workcell", cell, "--jobs", str(jobs), "--seed", str(seed)]
    cmd += ["--swap-roles"] if swap_roles else []
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    stats_path = out / "stats.json"
    stats = json.loads(stats_path.read_text()) if stats_path.is_file() else {}
    return proc, wall, stats


def _compare(row: dict, stats: dict, base_wall: float, base_stats: dict, base_out: Path) -> dict:
    """The current run beside the baseline's: wall and stage seconds, validity, f1-f4."""

    def seconds(st: dict) -> dict:
        return {k: v.get("seconds") for k, v in st.get("stages", {}).items()}

    base_fig = _sequence_figures(base_out)
    return {
        "workcell": row["workcell"],
        "assembly": row["assembly"],
        "baseline_wall_s": round(base_wall, 2),
        "wall_s": row["wall_s"],
        "ratio": round(base_wall / row["wall_s"], 2) if row["wall_s"] else None,
        "baseline_success": bool(base_stats.get("success")),
        "success": row["success"],
        "baseline_stages": seconds(base_stats),
        "stages": seconds(stats),
        "baseline_objective": base_fig.get("objective"),
        "objective": row.get("objective"),
        "baseline_validate": base_stats.get("stages", {}).get("validate", {}).get("counts"),
    }


def _write_comparison(args: argparse.Namespace, compared: list[dict]) -> None:
    shown = ("grasps", "motion", "validate")
    lines = [
        f"`assemblyopt plan` against the baseline in {args.baseline} (each assembly planned "
        f"by the baseline, then by this code, in one run), {args.jobs} jobs, seed "
        f"{args.seed}; seconds.",
        "",
        "| workcell | assembly | baseline (s) | now (s) | ratio | "
        + " | ".join(f"{s}: baseline → now" for s in shown)
        + " | valid: baseline → now | f1–f4 baseline | f1–f4 now |",
        "|---|---|---|---|---|" + "---|" * len(shown) + "---|---|---|",
    ]
    for c in compared:
        stage_cells = []
        for s in shown:
            a, b = c["baseline_stages"].get(s), c["stages"].get(s)
            stage_cells.append(f"{_fmt_s(a)} → {_fmt_s(b)}")
        lines.append(
            f"| {c['workcell']} | {c['assembly']} | {c['baseline_wall_s']:.1f} | "
            f"{c['wall_s']:.1f} | {c['ratio']} | "
            + " | ".join(stage_cells)
            + f" | {'yes' if c['baseline_success'] else 'no'} → {'yes' if c['success'] else 'no'}"
            f" | {' / '.join(_fmt(v) for v in c['baseline_objective'] or ['–'])}"
            f" | {' / '.join(_fmt(v) for v in c['objective'] or ['–'])} |"
        )
    ratios = [c["ratio"] for c in compared if c["ratio"]]
    if ratios:
        lines += ["", f"Median ratio baseline / now: {statistics.median(ratios):.2f}."]
    write_results(
        args.out, "plan_baseline", {"baseline": str(args.baseline), "runs": compared}, lines
    )


def _fmt_s(v: float | None) -> str:
    return "–" if v is None else f"{v:.1f}"


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return str(int(v)) if v.is_integer() else f"{v:.4g}"
    return str(v)


def _robot_time(motion: dict, busiest_arm_s: float | None = None) -> str:
    """Robot seconds one arm at a time → with both arms moving at once, and the bound the
    busier arm's own motion time puts on the overlap."""
    both = motion.get("plan_duration_s")
    if both is None:
        return "–"
    one = motion.get("sequential_duration_s", both)
    if not one:
        return "0"
    text = f"{one:.1f} → {both:.1f} ({100 * (1 - both / one):.0f} % less"
    if busiest_arm_s:
        text += f"; at most {max(0.0, 100 * (1 - busiest_arm_s / one)):.0f} %"
    return text + ")"


def _sequence_figures(out: Path) -> dict:
    """f1-f4 (their values, f1 and f4 to be maximised), steps held and part-pair coverage: the
    ordered (inserted, held) part pairs with at least one grasp pair in grasps.json, of
    those the precedence allows (the held part may be assembled before the inserted one)
    and of all ordered part pairs."""
    figures: dict = {}
    seq_path, grasps_path = out / "sequence.json", out / "grasps.json"
    if seq_path.is_file():
        seq = json.loads(seq_path.read_text())
        terms = seq["objective"]["terms"]
        figures["objective"] = [terms[k] for k in sorted(terms)]  # f1 ... f4
        figures["pre_placed"] = (seq.get("pre_placed") or {}).get("parts", [])
        held = sum(s["held"] is not None for s in seq["steps"])
        figures["steps_held"] = f"{held} of {len(seq['steps'])}"
        swapped = sum(assembling_arm(s) == "hold" for s in seq["steps"])
        figures["role_swaps"] = f"{swapped} of {len(seq['steps'])}"
    plan_path = out / "plan.json"
    if plan_path.is_file():
        plan = json.loads(plan_path.read_text())
        figures["smallest_margin"] = plan.get("stability", {}).get("smallest_margin")
        # each arm's own motion time: no re-timing that keeps the arms' roles and motions
        # can end sooner than the busier arm alone
        busy: dict[str, float] = {}
        for tr in plan.get("trajectories", []):
            busy[tr["arm"]] = busy.get(tr["arm"], 0.0) + tr["t"][-1] - tr["t"][0]
        # (rounded as the durations it is set against: it then never reads below them)
        figures["busiest_arm_s"] = round(max(busy.values()), 2) if busy else None
        steps = plan["sequence"]["steps"]
        figures["how"] = ", ".join(
            [
                f"{s['part']} screwed ({s['screw']['turns']:.1f} turns)"
                for s in steps
                if s.get("screw")
            ]
            + [
                f"{s['part']} pushed {s['push']['distance_m'] * 1e3:.0f} mm"
                for s in steps
                if s.get("push")
            ]
        )
    prec_path = out / "precedence.json"
    if grasps_path.is_file() and prec_path.is_file():
        from assemblyopt.precedence import PrecedenceGraph

        grasps = json.loads(grasps_path.read_text())
        graph = PrecedenceGraph.from_json(json.loads(prec_path.read_text()))
        parts = sorted(grasps["parts"])
        possible = holdable_pairs(graph, parts)
        # (with the roles free, a pair counts if either role assignment has a grasp pair)
        entries = grasps["pairs"] + (grasps.get("swapped") or {}).get("pairs", [])
        covered = len({(e["assemble"], e["hold"]) for e in entries if e["grasps"]})
        figures["pair_coverage"] = f"{covered} of {len(possible)} ({len(parts) * (len(parts) - 1)})"
    return figures


if __name__ == "__main__":
    main()
