"""C_prec: the precedence constraint of an assembly sequence (Eq. 3a).

A candidate is a :class:`~assemblyopt.formulations.steps.SequencePlan` (for the order and
holds alone: ``SequencePlan.of(order, held)``). Evaluated on a whole plan, the residual has
one entry per precedence edge and, when the contacts are given, one per step:

- edge ``[u, v]`` (u assembled before v): ``pos(u) - pos(v) + 1 <= 0``;
- step ``i``: the number of pieces of the partial assembly (parts 1..i, connected through
  their contacts) that are anchored neither on the table (a part resting on it) nor by
  the holding arm (the held part) — must be 0.

Step by step (the DP's view) the residual of a step is the number of its part's
predecessors not yet assembled, plus its unanchored pieces. Both views agree on which plans
are feasible. Without contacts (no anchoring) the constraint has a CP-SAT lowering.
Stability under gravity is a separate constraint that composes with this one.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import networkx as nx
import numpy as np
from numpy.typing import NDArray

from assemblyopt.contacts import ContactGraph
from assemblyopt.formulations.base import Capability
from assemblyopt.formulations.steps import InvalidCandidate, SequencePlan, Step, StepConstraint
from assemblyopt.precedence import PrecedenceGraph

__all__ = ["InvalidCandidate", "PrecedenceConstraint", "orders_respecting"]


class PrecedenceConstraint(StepConstraint):
    """Precedence respected and, with ``contacts``, every partial assembly anchored.

    ``precedence``: a :class:`PrecedenceGraph`, or per part the parts that must be
    assembled before it.
    """

    def __init__(
        self,
        precedence: PrecedenceGraph | Mapping[str, Iterable[str]],
        contacts: ContactGraph | None = None,
        resting_on_ground: Iterable[str] = (),
        name: str = "C_prec",
    ) -> None:
        super().__init__(name)
        if isinstance(precedence, PrecedenceGraph):
            self.before = {p: frozenset(precedence.assembled_before(p)) for p in precedence.parts}
            self.edges = [tuple(e) for e in precedence.edges]
        else:
            self.before = {p: frozenset(b) for p, b in precedence.items()}
            self.edges = [(u, p) for p in sorted(self.before) for u in sorted(self.before[p])]
        self.ground = set(resting_on_ground)
        self.connectivity = contacts is not None
        self._contact_graph = None if contacts is None else contacts.to_networkx()

    def capabilities(self) -> frozenset[Capability]:
        caps = super().capabilities()
        return caps - {Capability.CPSAT} if self.connectivity else caps

    def _positions(self, plan: SequencePlan) -> dict[str, int]:
        parts = set(self.before)
        order = list(plan.order)
        unknown = sorted(set(order) - parts)
        missing = sorted(parts - set(order))
        dupes = sorted({p for p in order if order.count(p) > 1})
        if unknown or missing or dupes:
            raise InvalidCandidate(
                f"sequence is not a permutation of the parts (unknown {unknown}, missing "
                f"{missing}, repeated {dupes}).",
                f"Order all of {sorted(parts)} once each.",
            )
        return {p: i for i, p in enumerate(order)}

    def unanchored_pieces(self, present: Iterable[str], held: str | None) -> list[set[str]]:
        """Pieces of the parts ``present`` with no table or arm anchor."""
        if self._contact_graph is None:
            return []
        sub = self._contact_graph.subgraph(list(present))
        return [
            set(c)
            for c in nx.connected_components(sub)
            if not (c & self.ground) and (held is None or held not in c)
        ]

    def step_residual(self, assembled: frozenset[str], prev: Step | None, step: Step) -> float:
        missing = len(self.before[step.part] - assembled)
        return float(missing + len(self.unanchored_pieces(assembled | {step.part}, step.held)))

    def add_to_cpsat(self, v: Any) -> None:
        for p in v.parts:
            for u in self.before[p]:
                v.model.add(v.position(u) < v.position(p))

    def evaluate(self, candidate: SequencePlan) -> NDArray[np.float64]:
        pos = self._positions(candidate)
        edge_res = [pos[u] - pos[v] + 1.0 for u, v in self.edges]
        present: list[str] = []
        step_res = []
        for s in candidate.steps:
            present.append(s.part)
            step_res.append(float(len(self.unanchored_pieces(present, s.held))))
        return np.array(edge_res + (step_res if self.connectivity else []), dtype=float)

    def labels(self, candidate: SequencePlan) -> list[str]:
        edges = [f"{u} before {v}" for u, v in self.edges]
        steps = [f"step {i} ({p}) anchored" for i, p in enumerate(candidate.order)]
        return edges + (steps if self.connectivity else [])


def orders_respecting(graph: PrecedenceGraph) -> Sequence[tuple[str, ...]]:
    """Every insertion order allowed by the edges (for small instances and tests)."""
    return [tuple(o) for o in nx.all_topological_sorts(graph.to_networkx())]
