"""Solver interface: a solver says which problems it can take, then solves them."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

from assemblyopt.formulations.base import Capability, Problem, Result, Status, Term


class Solver(ABC):
    """Base of every solver. Subclasses set ``id`` and implement :meth:`_solve`.

    A solver declares the capabilities it lowers (``constraint_capabilities``,
    ``objective_capabilities``; None: it reads terms numerically and takes any) and may
    add structural checks (:meth:`unsupported_structure`). :meth:`unsupported` lists, by
    term name, why it cannot take a problem (e.g. "objective 'my_term' (MyTerm) does not
    implement cpsat_terms (cpsat)"); :meth:`solve` then returns an ``UNSUPPORTED`` result
    with those reasons instead of failing silently.
    """

    id: str = "solver"
    constraint_capabilities: ClassVar[frozenset[Capability] | None] = None
    objective_capabilities: ClassVar[frozenset[Capability] | None] = None
    #: what the refusal suggests instead (e.g. another solver)
    alternative: ClassVar[str] = ""

    def refusal(self, kind: str, term: Term, needs: frozenset[Capability]) -> str | None:
        """Why ``term`` cannot be taken (None: it can)."""
        if term.capabilities() & needs:
            return None
        cap = sorted(needs, key=lambda c: c.value)[0]
        why = f"{kind} {term.name!r} ({type(term).__name__}) {term.missing_lowering(cap)}"
        return f"{why}; {self.alternative}" if self.alternative else why

    def unsupported_structure(self, problem: Problem) -> list[str]:
        """Reasons beyond single terms (a missing objective, a term needed exactly once)."""
        return []

    def unsupported(self, problem: Problem) -> list[str]:
        """Reasons this solver cannot take ``problem`` (empty: it can)."""
        reasons: list[str] = []
        groups = (
            ("constraint", problem.constraints, self.constraint_capabilities),
            ("objective", problem.objective_leaves(), self.objective_capabilities),
        )
        for kind, terms, needs in groups:
            if needs is not None:
                reasons += [r for t in terms if (r := self.refusal(kind, t, needs)) is not None]
        return reasons + self.unsupported_structure(problem)

    def refused(self, problem: Problem) -> Result | None:
        """The ``UNSUPPORTED`` result for a problem this solver cannot take (None: it can)."""
        reasons = self.unsupported(problem)
        if reasons:
            return Result(Status.UNSUPPORTED, self.id, message="; ".join(reasons))
        return None

    def solve(self, problem: Problem, **options: Any) -> Result:
        refused = self.refused(problem)
        return refused if refused is not None else self._solve(problem, **options)

    @abstractmethod
    def _solve(self, problem: Problem, **options: Any) -> Result:
        """Solve a problem this solver supports."""
