"""Solver interface: a solver says which problems it can take, then solves them."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

from assemblyopt.formulations.base import Problem, Result, Status


class Solver(ABC):
    """Base of every solver. Subclasses set ``id`` and implement :meth:`_solve`.

    :meth:`unsupported` lists, by term name, why the solver cannot take a problem (e.g.
    "objective 'my_term' has no linear lowering"); :meth:`solve` returns an
    ``UNSUPPORTED`` result with those reasons instead of failing silently.
    """

    id: str = "solver"

    def unsupported(self, problem: Problem) -> list[str]:
        """Reasons this solver cannot take ``problem`` (empty: it can)."""
        return []

    def solve(self, problem: Problem, **options: Any) -> Result:
        reasons = self.unsupported(problem)
        if reasons:
            return Result(Status.UNSUPPORTED, self.id, message="; ".join(reasons))
        return self._solve(problem, **options)

    @abstractmethod
    def _solve(self, problem: Problem, **options: Any) -> Result:
        """Solve a problem this solver supports."""
