"""Adding an objective in a few lines: "keep holding the same part all the way".

Runs the whole chain on a bundled assembly (precedence, grasps, sequence), then re-solves
with a user objective put first in the lexicographic order, and prints both plans.

    .venv/bin/python experiments/custom_objective.py [bundled:peg_beam]
"""

from __future__ import annotations

import sys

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


class KeepHolding(StepObjective):
    """One unit of cost each time the holding arm lets go of a part or takes another."""

    def step_cost(self, assembled, prev, step):
        return float(prev is not None and prev.held is not None and step.held != prev.held)


def show(title: str, result) -> None:
    print(f"{title}: {result.status.value}, {result.values}")
    for s in result.solution.steps:
        held = f"holding {s.held} (grasp {s.hold_grasp})" if s.held else "nothing held"
        print(f"  insert {s.part:<12} grasp {s.grasp:<4} {held}")


def main() -> None:
    source = sys.argv[1] if len(sys.argv) > 1 else "bundled:peg_beam"
    asm = load_assembly(source)
    cell = load_workcell("dual_panda")
    graph = plan_precedence(asm, jobs=2)
    grasps = plan_grasps(asm, cell, graph, GraspConfig(max_grasps=40), jobs=2)
    data = SequenceData.from_stages(asm, graph, grasps.to_json(), cell.T_world_assembly)

    default = SequenceDP().solve(sequence_problem(data))
    show("default objective (f1..f4)", default)

    keep = KeepHolding(data, "keep_holding")
    objective = Lexicographic([keep, *default_objective(data).objectives])
    steady = SequenceDP().solve(sequence_problem(data, objective))
    show("keep holding first", steady)


if __name__ == "__main__":
    main()
