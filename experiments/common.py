"""Shared by the benchmark scripts: which assemblies to run, and how results are written."""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from assemblyopt.bundled import bundled_names
from assemblyopt.io import write_json_atomic, write_text_atomic

ROOT = Path(__file__).resolve().parent
RESULTS = ROOT / "results"
SHARED = ROOT.parents[1] / "shared" / "assemblies" / "fabrica"


def benchmark_sources() -> list[tuple[str, str]]:
    """(source, units): the bundled assemblies, then the shared Fabrica ones and the other
    shared ones (``extra/``) if present."""
    out = [(f"bundled:{name}", "m") for name in bundled_names()]
    for folder in (SHARED, SHARED.parent / "extra"):
        if folder.is_dir():
            out += [(str(p), "cm") for p in sorted(folder.iterdir()) if p.is_dir()]
    return out


def source_of(name: str) -> tuple[str, str]:
    """(source, units) of an assembly named on a benchmark's command line: ``bundled:…``,
    or a folder name of the shared Fabrica or extra assemblies."""
    if name.startswith("bundled:"):
        return name, "m"
    for folder in (SHARED, SHARED.parent / "extra"):
        if (folder / name).is_dir():
            return str(folder / name), "cm"
    raise SystemExit(f"unknown assembly {name!r}")


def holdable_pairs(graph: Any, parts: Sequence[str]) -> list[tuple[str, str]]:
    """Ordered part pairs (inserted, held) the precedence allows: a part can be held while
    another goes in only if it may be assembled first (``graph``: a PrecedenceGraph)."""
    return [(a, h) for a in parts for h in parts if a != h and a not in graph.assembled_before(h)]


def markdown_table(title: str, columns: Sequence[str], rows: Iterable[Sequence[Any]]) -> list[str]:
    """A titled Markdown table: one row per item of ``rows`` (cells formatted already)."""
    lines = [f"# {title}", "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return lines


def write_results(out: Path, name: str, data: Any, lines: list[str]) -> str:
    """Write ``name``.json and ``name``.md (the Markdown lines) atomically; print the table."""
    write_json_atomic(out / f"{name}.json", data)
    md = "\n".join(lines) + "\n"
    write_text_atomic(out / f"{name}.md", md)
    print(md)
    return md


def kept_plan(
    source: str, plan_dir: Path, units: str, workcell: str, jobs: int, replan: bool = False
) -> dict[str, Any]:
    """The stats of the plan in ``plan_dir``: the one an earlier run left there (when it
    exists, unless ``replan``), else a new one. Experiments that cache work per plan (by
    its digest) keep their plans: a plan re-made by changed code voids all of it."""
    from assemblyopt.pipeline.run import run_plan

    done = plan_dir / "stats.json"
    if done.is_file() and (plan_dir / "plan.json").is_file() and not replan:
        return json.loads(done.read_text())
    return run_plan(source, plan_dir, units=units, workcell_name=workcell, jobs=jobs)
