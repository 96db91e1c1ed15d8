"""Adding an objective in a few lines: "the holding arm holds the heaviest part in place".

Runs the chain on a bundled assembly (precedence, grasps, sequence), then re-solves with a
user objective put first in the lexicographic order, and prints both plans side by side.

    .venv/bin/python experiments/custom_objective.py [bundled:peg_beam]
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from typing import Any

from assemblyopt import load_assembly, load_workcell
from assemblyopt.formulations.base import Lexicographic
from assemblyopt.formulations.sequence import (
    SequenceData,
    StepObjective,
    default_objective,
    sequence_problem,
)
from assemblyopt.solvers.grasps import GraspConfig, plan_grasps
from assemblyopt.solvers.precedence import plan_precedence
from assemblyopt.solvers.sequence import SequenceDP


class HoldHeaviest(StepObjective):
    """One unit of cost for each step whose held part is not the heaviest part in place."""

    def __init__(self, data: Any, mass_kg: Mapping[str, float], name: str = "hold_heaviest"):
        super().__init__(data, name)
        self.mass_kg = mass_kg

    def step_cost(self, assembled, prev, step):
        if not assembled:
            return 0.0
        heaviest = max(sorted(assembled), key=lambda p: self.mass_kg[p])
        return float(step.held != heaviest)


def rows(result) -> list[str]:
    out = []
    for s in result.solution.steps:
        held = f"holds {s.held} ({s.hold_grasp})" if s.held else "holds nothing"
        out.append(f"{s.part:<11} g{s.grasp:<3} {held}")
    return out


def main() -> None:
    source = sys.argv[1] if len(sys.argv) > 1 else "bundled:peg_beam"
    asm = load_assembly(source)
    cell = load_workcell("dual_panda")
    graph = plan_precedence(asm, jobs=2)
    grasps = plan_grasps(asm, cell, graph, GraspConfig(max_grasps=40), jobs=2)
    data = SequenceData.from_stages(asm, graph, grasps.to_json(), cell.T_world_assembly)

    default = SequenceDP().solve(sequence_problem(data))
    heavy = HoldHeaviest(data, {p: asm.part(p).mass.mass_kg for p in asm.part_ids})
    objective = Lexicographic([heavy, *default_objective(data).objectives])
    user = SequenceDP().solve(sequence_problem(data, objective))

    left, right = rows(default), rows(user)
    width = max(len(r) for r in left) + 4
    print(f"{'default objective (f1..f4)':<{width}}hold_heaviest first, then f1..f4")
    for a, b in zip(left, right, strict=True):
        print(f"{a:<{width}}{b}")
    for title, result in (("default", default), ("hold_heaviest first", user)):
        values = ", ".join(f"{k} {v:.4g}" for k, v in result.values.items())
        print(f"{title}: {result.status.value}; {values}")
    print(f"hold_heaviest of the default plan: {heavy.evaluate(default.solution):g}")


if __name__ == "__main__":
    main()
