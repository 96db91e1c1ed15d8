"""C_prec: the precedence constraint of an assembly sequence (Eq. 3a).

A candidate is an :class:`AssemblySequence`: the parts in insertion order and, optionally,
the part the holding arm holds at each step. The constraint's residual has one entry per
precedence edge and one per step:

- edge ``[u, v]`` (u assembled before v): ``pos(u) - pos(v) + 1 <= 0``;
- step ``i``: the number of pieces of the partial assembly (parts 1..i, connected through
  their contacts) that are anchored neither on the table (a part resting on it) nor by
  the holding arm (the held part) — must be 0.

Stability under gravity is a separate constraint that composes with this one.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import networkx as nx
import numpy as np
from numpy.typing import NDArray

from assemblyopt.assembly import ContactGraph
from assemblyopt.errors import AssemblyOptError
from assemblyopt.formulations.base import Constraint
from assemblyopt.precedence import PrecedenceGraph


class InvalidCandidate(AssemblyOptError):
    """A candidate that does not describe the assembly (missing or unknown parts)."""


@dataclass(frozen=True)
class AssemblySequence:
    """Insertion order of the parts, and what the holding arm holds at each step."""

    order: tuple[str, ...]
    #: per step, the held part (None: nothing held); None means never holding
    held: tuple[str | None, ...] | None = None

    def __post_init__(self) -> None:
        if self.held is not None and len(self.held) != len(self.order):
            raise InvalidCandidate(
                f"held has {len(self.held)} entries for {len(self.order)} steps.",
                "Give one held part (or None) per step.",
            )

    def held_at(self, step: int) -> str | None:
        return None if self.held is None else self.held[step]


class PrecedenceConstraint(Constraint):
    """Precedence edges respected and every partial assembly anchored (C_prec)."""

    def __init__(
        self,
        graph: PrecedenceGraph,
        contacts: ContactGraph,
        resting_on_ground: Iterable[str],
        connectivity: bool = True,
        name: str = "C_prec",
    ) -> None:
        super().__init__(name)
        self.graph = graph
        self.contacts = contacts
        self.ground = set(resting_on_ground)
        self.connectivity = connectivity
        self._contact_graph = contacts.to_networkx()
        self._edges = list(graph.edges)

    def _positions(self, seq: AssemblySequence) -> dict[str, int]:
        parts = set(self.graph.parts)
        order = list(seq.order)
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

    def unanchored_pieces(self, seq: AssemblySequence, step: int) -> list[set[str]]:
        """Pieces of the partial assembly after ``step`` with no table or arm anchor."""
        present = list(seq.order[: step + 1])
        held = seq.held_at(step)
        sub = self._contact_graph.subgraph(present)
        return [
            set(c)
            for c in nx.connected_components(sub)
            if not (c & self.ground) and (held is None or held not in c)
        ]

    def evaluate(self, candidate: AssemblySequence) -> NDArray[np.float64]:
        pos = self._positions(candidate)
        edge_res = [pos[u] - pos[v] + 1.0 for u, v in self._edges]
        step_res = (
            [float(len(self.unanchored_pieces(candidate, i))) for i in range(len(candidate.order))]
            if self.connectivity
            else []
        )
        return np.array(edge_res + step_res, dtype=float)

    def labels(self, candidate: AssemblySequence) -> list[str]:
        edges = [f"{u} before {v}" for u, v in self._edges]
        steps = (
            [f"step {i} ({p}) anchored" for i, p in enumerate(candidate.order)]
            if self.connectivity
            else []
        )
        return edges + steps


def orders_respecting(graph: PrecedenceGraph) -> Sequence[tuple[str, ...]]:
    """Every insertion order allowed by the edges (for small instances and tests)."""
    return [tuple(o) for o in nx.all_topological_sorts(graph.to_networkx())]
