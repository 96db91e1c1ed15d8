"""Run a sweep and summarise it: ``DIR/<assembly>/<workcell>/<seed>/`` per cell, then
``DIR/summary.json``, ``summary.md``, ``sweep_seconds.png`` and ``sweep_success.png``.

A cell whose ``cell.json`` matches its digest is finished and is not run again, so an
interrupted sweep resumes where it stopped; a cell that was half done resumes inside its
plan from the stage cache.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from assemblyopt import __version__
from assemblyopt.io import write_bytes_atomic, write_json_atomic, write_text_atomic
from assemblyopt.sweep.cell import finished
from assemblyopt.sweep.engines import run_local, run_ray
from assemblyopt.sweep.spec import Cell, SweepSpec

#: (event, cell, record): event is "skipped" (finished before), "done" or "error"
SweepProgress = Callable[[str, Cell, dict[str, Any]], None]


def run_sweep(
    spec: SweepSpec,
    out: Path | str,
    jobs: int = 1,
    address: str | None = None,
    progress: SweepProgress | None = None,
) -> dict[str, Any]:
    """Run every unfinished cell of ``spec`` into ``out`` (the local pool of ``jobs``
    CPUs, or Ray at ``address``), then write and return the summary."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    say = progress or (lambda _e, _c, _r: None)
    t0 = time.perf_counter()
    cells = spec.cells()
    records: dict[str, dict[str, Any]] = {}
    attempts: dict[str, int] = {}
    todo = []
    for cell in cells:
        record = finished(cell, out / cell.key)
        if record is None:
            todo.append(cell)
        else:
            records[cell.key] = record
            say("skipped", cell, record)

    def on_end(cell: Cell, record: dict[str, Any], tries: int) -> None:
        records[cell.key] = record
        attempts[cell.key] = tries
        say("error" if "error" in record else "done", cell, record)

    jobs = max(1, jobs)
    if todo:
        if address:
            run_ray(todo, out, address, jobs, spec.retries, on_end)
        else:
            run_local(todo, out, jobs, spec.retries, on_end)
    run = {
        "engine": f"ray ({address})" if address else f"local pool ({jobs} CPUs)",
        "wall_s": round(time.perf_counter() - t0, 2),
        "ran": len(todo),
        "skipped": len(cells) - len(todo),
        "attempts": attempts,
    }
    summary = summarise(spec, cells, records, run)
    write_summary(out, summary)
    return summary


def summarise(
    spec: SweepSpec, cells: list[Cell], records: dict[str, dict[str, Any]], run: dict[str, Any]
) -> dict[str, Any]:
    """``cells``: one entry per cell in grid order with its status and results (the same
    whichever engine ran it); ``seconds``: wall-clock figures per cell; ``run``: this
    invocation (engine, wall time, cells run and skipped, attempts)."""
    rows, seconds = [], {}
    for cell in cells:
        record = records.get(cell.key, {"error": "not run"})
        entry: dict[str, Any] = {
            "key": cell.key,
            "assembly": cell.assembly.name,
            "workcell": cell.workcell,
            "seed": cell.seed,
        }
        if "error" in record:
            entry.update(status="error", error=record["error"].strip().splitlines()[-1])
        else:
            entry.update(record["results"])
            seconds[cell.key] = record["seconds"]
        rows.append(entry)
    counts = {s: sum(r["status"] == s for r in rows) for s in ("ok", "failed", "error")}
    return {
        "created_by": __version__,
        "commands": list(spec.commands),
        "options": spec.options,
        "counts": {"cells": len(rows), **counts},
        "cells": rows,
        "seconds": seconds,
        "run": run,
    }


def _fmt(value: Any, spec: str = ".3g") -> str:
    return "–" if value is None else format(value, spec)


def summary_table(summary: dict[str, Any]) -> list[str]:
    """The summary as Markdown lines."""
    cols = ["assembly", "workcell", "seed", "status", "f1", "f2", "f3", "f4", "robot s"]
    cols += ["plan s", "simulate: plan / step success", "train: open → trained", "note"]
    lines = [
        f"# Sweep: {summary['counts']['cells']} cells, {summary['counts']['ok']} ok, "
        f"{summary['counts']['failed']} failed, {summary['counts']['error']} errors "
        f"({summary['run']['engine']}, {summary['run']['wall_s']:.0f} s wall, "
        f"{summary['run']['ran']} run, {summary['run']['skipped']} already done)",
        "",
        "| " + " | ".join(cols) + " |",
        "|" + "---|" * len(cols),
    ]
    for r in summary["cells"]:
        plan = r.get("plan", {})
        terms = plan.get("objectives", {})
        f = [next((v for k, v in terms.items() if k[:3] == f"f{i}_"), None) for i in range(1, 5)]
        sec = summary["seconds"].get(r["key"], {})
        sim, train = r.get("simulate"), r.get("train")
        cells = [r["assembly"], r["workcell"], r["seed"], r["status"]]
        cells += [_fmt(v) for v in f] + [_fmt(plan.get("robot_motion_s"), ".1f")]
        cells += [_fmt(sec.get("plan"), ".1f")]
        cells += [
            f"{sim['plan_success_rate']:.0%} / {sim['step_success_rate']:.0%}" if sim else "–",
            f"{train['open_loop_success']:.0%} → {train['trained_success']:.0%}" if train else "–",
            (r.get("reason") or r.get("error") or "")[:80].replace("|", "/"),
        ]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return lines


def write_summary(out: Path, summary: dict[str, Any]) -> None:
    """summary.json, summary.md and the two charts (atomic writes)."""
    from assemblyopt.report.charts import sweep_seconds_png, sweep_success_png

    write_json_atomic(out / "summary.json", summary)
    write_text_atomic(out / "summary.md", "\n".join(summary_table(summary)) + "\n")
    write_bytes_atomic(out / "sweep_seconds.png", sweep_seconds_png(summary))
    write_bytes_atomic(out / "sweep_success.png", sweep_success_png(summary))


def load_summary(out: Path | str) -> dict[str, Any]:
    return json.loads((Path(out) / "summary.json").read_text())
