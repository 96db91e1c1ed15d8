"""The building blocks of a formulation: terms, constraints, objectives, problems, results.

Modelled on cvxpy and Drake's MathematicalProgram:

- a :class:`Constraint` evaluates a candidate to a residual array (``<= 0`` or ``== 0``)
  and reports its violation, so any plan can be checked by any constraint;
- an :class:`Objective` evaluates a candidate to a scalar cost to *minimise*;
  ``f + g``, ``2.0 * f``, ``-f`` and :func:`Maximize` compose them, and
  :class:`Lexicographic` orders several by priority;
- a :class:`Problem` is immutable: ``problem + constraint``, ``problem + objective`` and
  :meth:`Problem.with_objective` return new problems;
- solvers (in ``assemblyopt.solvers``) return a :class:`Result`;
- every term declares what it can be lowered to (:meth:`Term.capabilities`, a small
  vocabulary, :class:`Capability`, like Drake's program attributes); a solver takes the
  terms whose capabilities it supports and explains, by name, why it refuses the others.

A *candidate* is whatever the terms of a problem agree on (a sequence, a plan, a joint
vector); the base classes do not look inside it.
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar, Literal, TypeVar

import numpy as np
from numpy.typing import NDArray

Candidate = Any
F = TypeVar("F", bound=Callable[..., Any])


class Capability(enum.Enum):
    """What a term can be lowered to, beyond its numeric :meth:`Term.evaluate`."""

    #: a sum (objective) or check (constraint) over sequence steps, through
    #: ``step_cost`` / ``step_residual`` of (parts assembled, previous step, step): DP
    STEPWISE = "stepwise"
    #: linear over the boolean variables of the sequence's CP-SAT model (``cpsat_terms`` for
    #: objectives, ``add_to_cpsat`` for constraints)
    CPSAT = "cpsat"
    #: checked on each CP-SAT solution: the constraint names what the solution violates
    #: (``cpsat_cuts``) and excludes it from the model (``add_cpsat_cut``), which is solved
    #: again (lazy constraints)
    CPSAT_CUTS = "cpsat_cuts"
    #: a frame's target pose for IK (``pose_target()``)
    FRAME_POSE = "frame_pose"
    #: a quadratic pull to a reference configuration (``posture()``)
    POSTURE = "posture"
    #: bounds on each joint value (``joint_bounds()``)
    JOINT_BOX = "joint_box"


def placeholder(method: F) -> F:
    """Mark a base class's lowering method as not implemented (no capability)."""
    method.__placeholder__ = True  # type: ignore[attr-defined]
    return method


def _owner(cls: type, name: str) -> type | None:
    return next((k for k in cls.__mro__ if name in k.__dict__), None)


class Term(ABC):
    """Anything of a problem with a name that can be evaluated on a candidate.

    ``LOWERINGS`` maps each capability a class may offer to the method that lowers the term
    to it; ``MEANING`` names the methods that define what the term is. A lowering counts
    only where it is implemented at least as deep in the class tree as the meaning, so a
    subclass that changes ``step_cost`` does not inherit a lowering of its parent's cost.
    """

    name: str
    LOWERINGS: ClassVar[Mapping[Capability, str]] = {}
    MEANING: ClassVar[tuple[str, ...]] = ("evaluate",)

    @abstractmethod
    def evaluate(self, candidate: Candidate) -> Any:
        """Numeric value of the term at ``candidate``."""

    def capabilities(self) -> frozenset[Capability]:
        """The capabilities this term's class implements (see the class docstring)."""
        cls = type(self)
        out = set()
        for cap, method in self.LOWERINGS.items():
            owner = _owner(cls, method)
            if owner is None or getattr(owner.__dict__[method], "__placeholder__", False):
                continue
            meaning = [o for m in self.MEANING if (o := _owner(cls, m)) is not None]
            if all(issubclass(owner, o) for o in meaning):
                out.add(cap)
        return frozenset(out)

    def missing_lowering(self, capability: Capability) -> str:
        """Why the term lacks ``capability``, in one phrase."""
        method = self.LOWERINGS.get(capability)
        if method is None:
            return f"has no {capability.value} lowering"
        owner = _owner(type(self), method)
        if owner is not None and not getattr(owner.__dict__[method], "__placeholder__", False):
            changed = [m for m in self.MEANING if _owner(type(self), m) is not owner]
            return f"overrides {', '.join(changed)} but not {method} ({capability.value})"
        return f"does not implement {method} ({capability.value})"

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r})"


# --- constraints -----------------------------------------------------------------------


class Constraint(Term):
    """``residual(candidate) <= 0`` (``sense="<="``) or ``== 0`` (``sense="=="``).

    Subclasses implement :meth:`evaluate` returning a 1-D residual array. They may
    override :meth:`labels` to name the residual entries (e.g. the violated edge).
    """

    sense: Literal["<=", "=="] = "<="
    LOWERINGS: ClassVar[Mapping[Capability, str]] = {Capability.JOINT_BOX: "joint_bounds"}

    def __init__(self, name: str | None = None) -> None:
        self.name = name or type(self).__name__

    @placeholder
    def joint_bounds(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(lower, upper) per joint, if the constraint is a box on the joint values."""
        raise NotImplementedError

    @abstractmethod
    def evaluate(self, candidate: Candidate) -> NDArray[np.float64]:
        """Residual array at ``candidate``."""

    def labels(self, candidate: Candidate) -> list[str] | None:
        """Optional names of the residual entries, in order (None: by index)."""
        return None

    def violations(self, candidate: Candidate) -> NDArray[np.float64]:
        """Per-entry violation (≥ 0): positive part for ``<=``, absolute value for ``==``."""
        r = np.atleast_1d(np.asarray(self.evaluate(candidate), dtype=float))
        return np.abs(r) if self.sense == "==" else np.maximum(r, 0.0)

    def violation(self, candidate: Candidate) -> float:
        """Largest violation (0.0 when satisfied or empty)."""
        v = self.violations(candidate)
        return float(v.max()) if v.size else 0.0

    def is_satisfied(self, candidate: Candidate, tol: float = 1e-9) -> bool:
        return self.violation(candidate) <= tol

    def explain(self, candidate: Candidate, tol: float = 1e-9) -> list[str]:
        """One line per violated entry: ``name[label]: violation``."""
        v = self.violations(candidate)
        labels = self.labels(candidate) or [str(i) for i in range(v.size)]
        return [f"{self.name}[{labels[i]}]: violated by {v[i]:.6g}" for i in np.nonzero(v > tol)[0]]


# --- objectives ------------------------------------------------------------------------


class Objective(Term):
    """A scalar cost to minimise. Subclasses implement :meth:`evaluate`.

    Compose with ``+`` (sum), scalar ``*`` (weight), unary ``-`` and :func:`Maximize`.
    """

    LOWERINGS: ClassVar[Mapping[Capability, str]] = {
        Capability.FRAME_POSE: "pose_target",
        Capability.POSTURE: "posture",
    }

    def __init__(self, name: str | None = None) -> None:
        self.name = name or type(self).__name__

    @placeholder
    def pose_target(self) -> Any:
        """The frame, target pose and weights, if the objective is an IK pose task."""
        raise NotImplementedError

    @placeholder
    def posture(self) -> tuple[NDArray[np.float64], float]:
        """(reference configuration, weight), if the objective is a posture task."""
        raise NotImplementedError

    @abstractmethod
    def evaluate(self, candidate: Candidate) -> float:
        """Cost at ``candidate`` (lower is better)."""

    def terms(self) -> list[tuple[float, Objective]]:
        """(weight, objective) leaves of this objective."""
        return [(1.0, self)]

    def __add__(self, other: Objective) -> Objective:
        if not isinstance(other, Objective):
            return NotImplemented
        return SumObjective([*self.terms(), *other.terms()])

    def __mul__(self, weight: float) -> Objective:
        if not isinstance(weight, int | float) or isinstance(weight, bool):
            return NotImplemented
        return SumObjective([(float(weight) * w, t) for w, t in self.terms()])

    __rmul__ = __mul__

    def __neg__(self) -> Objective:
        return -1.0 * self


class SumObjective(Objective):
    """Weighted sum ``Σ w_k f_k`` (built by ``+`` and ``*``; leaves are kept flat)."""

    def __init__(
        self, weighted: Sequence[tuple[float, Objective]], name: str | None = None
    ) -> None:
        merged: dict[int, list[Any]] = {}
        flat = [(w * w2, t2) for w, t in weighted for w2, t2 in t.terms()]
        for w, t in flat:
            key = id(t)
            if key in merged:
                merged[key][0] += w
            else:
                merged[key] = [w, t]
        self._terms = [(float(w), t) for w, t in merged.values()]
        label = " + ".join(f"{w:g}*{t.name}" if w != 1.0 else t.name for w, t in self._terms)
        super().__init__(name or label)

    def terms(self) -> list[tuple[float, Objective]]:
        return list(self._terms)

    def evaluate(self, candidate: Candidate) -> float:
        return float(sum(w * t.evaluate(candidate) for w, t in self._terms))


def Maximize(objective: Objective) -> Objective:
    """The cost whose minimisation maximises ``objective`` (i.e. ``-objective``)."""
    neg = -objective
    neg.name = f"max {objective.name}"
    return neg


class Lexicographic:
    """Several objectives by priority: compare the first, break ties with the next, ...

    ``evaluate`` gives the cost vector; :meth:`key` gives a tuple that sorts by it with
    ties within ``tol`` (relative to magnitude) treated as equal.
    """

    def __init__(
        self, objectives: Sequence[Objective], tol: float = 1e-9, name: str | None = None
    ) -> None:
        if not objectives:
            raise ValueError("Lexicographic needs at least one objective")
        self.objectives: tuple[Objective, ...] = tuple(objectives)
        self.tol = tol
        self.name = name or "lex(" + ", ".join(o.name for o in self.objectives) + ")"

    def evaluate(self, candidate: Candidate) -> NDArray[np.float64]:
        return np.array([o.evaluate(candidate) for o in self.objectives], dtype=float)

    def key(self, values: Sequence[float]) -> tuple[float, ...]:
        """Sort key of a cost vector, rounding each level to the tolerance grid."""
        return tuple(round(float(v) / self.tol) * self.tol for v in values)

    def better(self, a: Sequence[float], b: Sequence[float]) -> bool:
        """True if cost vector ``a`` is lexicographically strictly better than ``b``."""
        return self.key(a) < self.key(b)

    def then(self, objective: Objective) -> Lexicographic:
        """A new combinator with ``objective`` as the lowest priority."""
        return Lexicographic([*self.objectives, objective], self.tol)

    def weighted(self, weights: Sequence[float]) -> Objective:
        """The weighted-sum scalarisation ``Σ w_k f_k`` of the same objectives."""
        if len(weights) != len(self.objectives):
            raise ValueError(f"need {len(self.objectives)} weights, got {len(weights)}")
        return SumObjective(list(zip(map(float, weights), self.objectives, strict=True)))

    def __repr__(self) -> str:
        return f"Lexicographic({[o.name for o in self.objectives]})"


ObjectiveLike = Objective | Lexicographic


# --- problems --------------------------------------------------------------------------


@dataclass(frozen=True)
class Evaluation:
    """A candidate checked against every term of a problem."""

    objective: float | NDArray[np.float64] | None
    objective_terms: dict[str, float]
    violations: dict[str, float]
    tol: float

    @property
    def feasible(self) -> bool:
        return all(v <= self.tol for v in self.violations.values())


@dataclass(frozen=True)
class Problem:
    """``minimise objective s.t. constraints``; immutable, composed with ``+``."""

    objective: ObjectiveLike | None = None
    constraints: tuple[Constraint, ...] = ()

    def __post_init__(self) -> None:
        names = [c.name for c in self.constraints] + [t.name for t in self.objective_leaves()]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ValueError(f"term names must be unique in a problem; repeated: {dupes}")

    def objective_leaves(self) -> list[Objective]:
        if self.objective is None:
            return []
        objs = (
            self.objective.objectives
            if isinstance(self.objective, Lexicographic)
            else (self.objective,)
        )
        return [t for o in objs for _, t in o.terms()]

    @property
    def terms(self) -> dict[str, Term]:
        """Every named term (constraints and objective leaves) by name."""
        out: dict[str, Term] = {c.name: c for c in self.constraints}
        out.update({t.name: t for t in self.objective_leaves()})
        return out

    def __add__(self, other: Constraint | Objective | Problem | Iterable[Constraint]) -> Problem:
        """Add a constraint, an objective (summed, or the lowest lexicographic level), or a
        whole problem (objectives summed, constraints joined)."""
        if isinstance(other, Constraint):
            return replace(self, constraints=(*self.constraints, other))
        if isinstance(other, Objective):
            if self.objective is None:
                return replace(self, objective=other)
            if isinstance(self.objective, Lexicographic):
                return replace(self, objective=self.objective.then(other))
            return replace(self, objective=self.objective + other)
        if isinstance(other, Problem):
            merged = self
            if other.objective is not None:
                if isinstance(other.objective, Lexicographic):
                    for o in other.objective.objectives:
                        merged = merged + o
                else:
                    merged = merged + other.objective
            return replace(merged, constraints=(*merged.constraints, *other.constraints))
        if isinstance(other, Iterable):
            items = list(other)
            if all(isinstance(c, Constraint) for c in items):
                return replace(self, constraints=(*self.constraints, *items))
        return NotImplemented

    def with_objective(self, objective: ObjectiveLike | None) -> Problem:
        return replace(self, objective=objective)

    def without(self, name: str) -> Problem:
        """The problem minus the constraint called ``name``."""
        if name not in {c.name for c in self.constraints}:
            raise KeyError(
                f"no constraint {name!r}; constraints: {[c.name for c in self.constraints]}"
            )
        return replace(self, constraints=tuple(c for c in self.constraints if c.name != name))

    def evaluate(self, candidate: Candidate, tol: float = 1e-9) -> Evaluation:
        """Objective value(s) and every constraint's violation at ``candidate``."""
        value = None if self.objective is None else self.objective.evaluate(candidate)
        return Evaluation(
            objective=value,
            objective_terms={t.name: float(t.evaluate(candidate)) for t in self.objective_leaves()},
            violations={c.name: c.violation(candidate) for c in self.constraints},
            tol=tol,
        )

    def explain(self, candidate: Candidate, tol: float = 1e-9) -> list[str]:
        """Every violated constraint entry, one line each."""
        return [line for c in self.constraints for line in c.explain(candidate, tol)]


# --- results ---------------------------------------------------------------------------


class Status(enum.Enum):
    OPTIMAL = "optimal"
    FEASIBLE = "feasible"  # a solution, optimality not proven (time limit, heuristic)
    INFEASIBLE = "infeasible"
    TIMEOUT = "timeout"  # no solution within the limit
    UNSUPPORTED = "unsupported"  # the solver cannot take this problem (see message)
    ERROR = "error"

    @property
    def has_solution(self) -> bool:
        return self in (Status.OPTIMAL, Status.FEASIBLE)


@dataclass(frozen=True)
class Result:
    """What a solver returns: status, solution, its cost, per-term values, stats."""

    status: Status
    solver: str
    solution: Candidate = None
    cost: float | NDArray[np.float64] | None = None
    values: Mapping[str, float] = field(default_factory=dict)
    stats: Mapping[str, Any] = field(default_factory=dict)
    message: str = ""

    @property
    def success(self) -> bool:
        return self.status.has_solution

    def to_json(self) -> dict[str, Any]:
        cost = self.cost.tolist() if isinstance(self.cost, np.ndarray) else self.cost
        return {
            "status": self.status.value,
            "solver": self.solver,
            "cost": cost,
            "values": dict(self.values),
            "stats": dict(self.stats),
            "message": self.message,
        }
