"""The sequence candidate and the step-wise term bases shared by every sequence term.

A candidate is a :class:`SequencePlan`: per step the part inserted, its assembling grasp,
the part the holding arm holds (or none) with its grasp, and whether the two arms have
exchanged their roles at that step (``swapped``: the workcell's holding arm inserts and its
assembling arm holds). Grasps may be left out
(``None``) where only the order and the holds matter (:meth:`SequencePlan.of`).

Every sequence term is step-wise: a :class:`StepConstraint` checks each step by
:meth:`~StepConstraint.step_residual`, a :class:`StepObjective` sums
:meth:`~StepObjective.step_cost` over the steps, both from (parts assembled before the
step, previous step, step) — the state of the dynamic programme. Terms with a CP-SAT
lowering implement ``add_to_cpsat`` / ``cpsat_terms`` against the solver's variables
(:class:`assemblyopt.solvers.sequence.SequenceVariables`).
"""

from __future__ import annotations

from collections.abc import Hashable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from assemblyopt.errors import AssemblyOptError
from assemblyopt.formulations.base import Capability, Constraint, Objective, placeholder
from assemblyopt.workcell import other_arm


class InvalidCandidate(AssemblyOptError):
    """A candidate that does not describe the assembly (missing or unknown parts)."""


@dataclass(frozen=True)
class Step:
    part: str
    grasp: int | None = None
    held: str | None = None
    hold_grasp: int | None = None
    #: the arms exchange their roles at this step: the workcell's holding arm inserts the
    #: part, its assembling arm holds (grasp ids then refer to the exchanged roles' options)
    swapped: bool = False

    @property
    def hold(self) -> tuple[str, int | None] | None:
        """(held part, holding grasp id), or None; whichever arm holds."""
        if self.held is None:
            return None
        return (self.held, None if self.hold_grasp is None else int(self.hold_grasp))

    @property
    def hold_state(self) -> tuple[str, int | None, bool] | None:
        """(held part, holding grasp id, swapped), or None: the hold as the next step
        sees it (the same part and grasp in the other arm is a different hold)."""
        if self.held is None:
            return None
        return (*self.hold, self.swapped)  # type: ignore[return-value]

    @property
    def assembling_arm(self) -> str:
        """The workcell role name of the arm that inserts at this step."""
        return "hold" if self.swapped else "assemble"

    @property
    def holding_arm(self) -> str:
        """The workcell role name of the arm that holds (or would hold) at this step."""
        return other_arm(self.assembling_arm)


@dataclass(frozen=True)
class SequencePlan:
    steps: tuple[Step, ...]

    @classmethod
    def of(cls, order: Sequence[str], held: Sequence[str | None] | None = None) -> SequencePlan:
        """The insertion ``order`` with, per step, the held part (grasps left out)."""
        if held is not None and len(held) != len(order):
            raise InvalidCandidate(
                f"held has {len(held)} entries for {len(order)} steps.",
                "Give one held part (or None) per step.",
            )
        holds = held if held is not None else [None] * len(order)
        return cls(tuple(Step(p, held=h) for p, h in zip(order, holds, strict=True)))

    @property
    def order(self) -> tuple[str, ...]:
        return tuple(s.part for s in self.steps)

    def to_json(self) -> list[dict[str, Any]]:
        return [
            {
                "part": s.part,
                "grasp": s.grasp,
                "held": s.held,
                "hold_grasp": s.hold_grasp,
                "swapped": s.swapped,
            }
            for s in self.steps
        ]


def walk(plan: SequencePlan) -> Iterator[tuple[frozenset[str], Step | None, Step]]:
    """(parts assembled before, previous step, step) for every step of ``plan``."""
    assembled: frozenset[str] = frozenset()
    prev = None
    for s in plan.steps:
        yield assembled, prev, s
        assembled, prev = assembled | {s.part}, s


class StepConstraint(Constraint):
    """A constraint checked step by step: :meth:`step_residual` ≤ 0 for each step."""

    LOWERINGS: ClassVar = {
        Capability.STEPWISE: "step_residual",
        Capability.CPSAT: "add_to_cpsat",
        Capability.CPSAT_CUTS: "cpsat_cuts",
    }
    MEANING: ClassVar = ("step_residual",)
    #: ``step_residual`` reads the previous step's part (``prev.part``; and, without a hold,
    #: its ``swapped``), not only its hold: stepwise solvers then keep them in their state
    READS_PREVIOUS_PART: ClassVar[bool] = False

    @placeholder
    def step_residual(self, assembled: frozenset[str], prev: Step | None, step: Step) -> float:
        raise NotImplementedError

    @placeholder
    def add_to_cpsat(self, v: Any) -> None:
        """Add the constraint to the CP-SAT model of ``v`` (a ``SequenceVariables``)."""
        raise NotImplementedError

    @placeholder
    def cpsat_cuts(self, plan: SequencePlan) -> list[Hashable]:
        """Lazy lowering: what ``plan`` violates, as cuts (hashable; the solver hands each
        to :meth:`add_cpsat_cut` in every later model); an empty list when it passes."""
        raise NotImplementedError

    def add_cpsat_cut(self, v: Any, cut: Hashable) -> None:
        """Exclude ``cut`` (from :meth:`cpsat_cuts`) from the CP-SAT model of ``v``."""
        raise NotImplementedError

    def allowed_holds(
        self, assembled: frozenset[str], part: str, grasp: int, swapped: bool = False
    ) -> frozenset[tuple[str, int]] | None:
        """Optional, for speed: the holds (held part, holding grasp id) that can have a
        zero :meth:`step_residual` when ``part`` is inserted with assembling grasp
        ``grasp`` onto ``assembled`` with the role assignment ``swapped`` (a superset is
        fine; None: any). Stepwise solvers
        then check only those holds (and no hold). Never changes the answer."""
        return None

    def evaluate(self, candidate: SequencePlan) -> NDArray[np.float64]:
        return np.array([self.step_residual(*state) for state in walk(candidate)], dtype=float)

    def labels(self, candidate: SequencePlan) -> list[str]:
        return [f"step {i} ({s.part})" for i, s in enumerate(candidate.steps)]


class StepObjective(Objective):
    """An objective that is a sum over steps of :meth:`step_cost` (to minimise).

    ``step_cost(assembled, prev, step)`` may use the parts assembled before the step, the
    step itself and, of the previous step, its hold (``prev.held``, ``prev.hold_grasp``,
    ``prev.swapped`` when something is held: ``prev.hold_state``): that is the state of the
    dynamic programme. A class that also reads the previous step's part (or, without a
    hold, its ``swapped``) sets ``READS_PREVIOUS_PART`` (the programme then keeps them in
    its state).
    """

    LOWERINGS: ClassVar = {Capability.STEPWISE: "step_cost", Capability.CPSAT: "cpsat_terms"}
    MEANING: ClassVar = ("step_cost",)
    #: ``step_cost`` reads ``prev.part`` (see the class docstring)
    READS_PREVIOUS_PART: ClassVar[bool] = False

    def __init__(self, data: Any, name: str | None = None) -> None:
        super().__init__(name)
        self.data = data

    @placeholder
    def step_cost(self, assembled: frozenset[str], prev: Step | None, step: Step) -> float:
        raise NotImplementedError

    @placeholder
    def cpsat_terms(self, v: Any) -> list[tuple[float, Any]]:
        """The objective as (coefficient, boolean literal) pairs of ``v``'s CP-SAT model."""
        raise NotImplementedError

    def evaluate(self, candidate: SequencePlan) -> float:
        return float(sum(self.step_cost(*state) for state in walk(candidate)))
