"""Solvers of the sequence-grasp program (Alg. 6): dynamic programming, CP-SAT, brute force.

- :class:`SequenceDP`: exact optimum of any combination of step objectives. The state is
  (parts assembled, current hold and the arm holding); from each state every
  precedence-ready part, each role assignment the data allows, each of its assembling
  grasps and each hold (none, or a grasp of an assembled part) is tried,
  every step constraint is checked, and the lexicographic (or weighted) cost-to-go is
  memoised. The optimum of a lexicographic sum decomposes stage-wise because vector
  addition preserves the lexicographic order.
- :class:`BruteForceSequencer`: enumerates every plan (tiny instances, for tests).
- :class:`CpSatSequencer`: the same program in OR-Tools CP-SAT, each term lowering itself
  to the model's variables (:class:`SequenceVariables`; see the docstrings).
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator, Sequence
from dataclasses import replace
from typing import Any

from assemblyopt.formulations.base import Capability, Lexicographic, Problem, Result, Status
from assemblyopt.formulations.sequence import (
    InfeasibleSequence,
    SequenceData,
    SequencePlan,
    Step,
    StepConstraint,
    StepObjective,
    level_terms,
)
from assemblyopt.geometry import rotation_distance  # noqa: F401  (kept for user lowerings)
from assemblyopt.solvers.base import Solver

Cost = tuple[float, ...]


def _data_of(problem: Problem) -> SequenceData:
    for term in [*problem.constraints, *problem.objective_leaves()]:
        data = getattr(term, "data", None)
        if isinstance(data, SequenceData):
            return data
    raise ValueError("the problem has no term carrying SequenceData")


class _StepwiseSolver(Solver):
    """A solver that reads every term step by step (DP, brute force)."""

    constraint_capabilities = frozenset({Capability.STEPWISE})
    objective_capabilities = frozenset({Capability.STEPWISE})

    def unsupported_structure(self, problem: Problem) -> list[str]:
        return [] if problem.objective is not None else ["the problem has no objective"]


class _StepModel:
    """Enumerates valid steps and their cost vectors for a problem."""

    def __init__(self, problem: Problem, tol: float = 1e-9) -> None:
        self.problem = problem
        self.data = _data_of(problem)
        self.levels = level_terms(problem.objective)
        self.constraints: list[StepConstraint] = list(problem.constraints)  # type: ignore[arg-type]
        self.tol = tol
        self.lex = problem.objective if isinstance(problem.objective, Lexicographic) else None

    def holds(
        self, assembled: frozenset[str], swapped: bool = False
    ) -> Iterator[tuple[str, int] | None]:
        yield None
        for h in sorted(assembled):
            for g in self.data.holding_of(h, swapped):
                yield (h, g.id)

    def candidates(self, assembled: frozenset[str], pruned: bool = True) -> Iterator[Step]:
        """Every step from ``assembled``: each ready part, role assignment, assembling
        grasp and hold (none, or a grasp of an assembled part). ``pruned``: without those
        that ValidGrasps' collisions or a constraint's :meth:`allowed_holds` rule out
        before any residual is asked."""
        d = self.data
        for p in d.parts:
            if p in assembled or not d.before[p] <= assembled:
                continue
            for r in d.roles:
                for ga in d.assembling_of(p, r):
                    if pruned and ga.collides_with & assembled:
                        continue
                    allowed = self.allowed_holds(assembled, p, ga.id, r) if pruned else None
                    for hold in self.holds(assembled, r):
                        if hold is not None and allowed is not None and hold not in allowed:
                            continue  # a constraint rules it out: no need to ask them all
                        yield Step(p, ga.id, *(hold or (None, None)), swapped=r)

    def steps(self, assembled: frozenset[str], prev: Step | None) -> Iterator[tuple[Step, Cost]]:
        """The valid steps from ``assembled`` after ``prev``, with their cost vectors."""
        for step in self.candidates(assembled):
            if any(c.step_residual(assembled, prev, step) > self.tol for c in self.constraints):
                continue
            yield step, self.cost(assembled, prev, step)

    def rejections(self, assembled: frozenset[str], prev: Step | None) -> dict[str, int]:
        """Per constraint, how many of the candidate steps from this state (every ready
        part, role, assembling grasp and hold) it rules out, most first: why a state has
        no valid step."""
        count = {c.name: 0 for c in self.constraints}
        for step in self.candidates(assembled, pruned=False):
            for c in self.constraints:
                if c.step_residual(assembled, prev, step) > self.tol:
                    count[c.name] += 1
        return dict(sorted(((k, v) for k, v in count.items() if v), key=lambda kv: -kv[1]))

    def allowed_holds(
        self, assembled: frozenset[str], part: str, grasp: int, swapped: bool = False
    ) -> frozenset[tuple[str, int]] | None:
        """The holds every constraint allows (:meth:`StepConstraint.allowed_holds`), or
        None if none narrows them."""
        allowed = None
        for c in self.constraints:
            a = c.allowed_holds(assembled, part, grasp, swapped)
            if a is not None:
                allowed = a if allowed is None else allowed & a
        return allowed

    def cost(self, assembled: frozenset[str], prev: Step | None, step: Step) -> Cost:
        return tuple(
            sum(w * t.step_cost(assembled, prev, step) for w, t in level) for level in self.levels
        )

    def key(self, cost: Cost) -> tuple[float, ...]:
        if self.lex is not None:
            return self.lex.key(cost)
        return tuple(round(c / 1e-9) * 1e-9 for c in cost)


def _result(
    solver: Solver,
    problem: Problem,
    plan: SequencePlan | None,
    stats: dict[str, Any],
    msg: str = "",
) -> Result:
    if plan is None:
        return Result(Status.INFEASIBLE, solver.id, None, None, {}, stats, msg)
    ev = problem.evaluate(plan)
    return Result(Status.OPTIMAL, solver.id, plan, ev.objective, ev.objective_terms, stats, msg)


class SequenceDP(_StepwiseSolver):
    """Exact dynamic programming over (assembled parts, current hold, arm holding; and the
    last part inserted where a term reads it: ``READS_PREVIOUS_PART``)."""

    id = "dp"

    def __init__(self, max_states: int = 2_000_000) -> None:
        self.max_states = max_states

    def _solve(self, problem: Problem, **_: Any) -> Result:
        t0 = time.perf_counter()
        model = _StepModel(problem)
        data = model.data
        n = len(data.parts)
        Hold = tuple[str, int | None, bool] | None
        Last = tuple[str, bool]  # the last step's part and roles, where a term reads them
        memo: dict[tuple[frozenset[str], Hold, Last], tuple[Cost, Step | None] | None] = {}
        dead: dict[int, tuple[frozenset[str], list[str], Step | None]] = {}
        edges = 0
        zero: Cost = tuple(0.0 for _ in model.levels)
        # a term that reads the previous step's part: the state keeps the last part too
        terms = [*model.constraints, *(t for level in model.levels for _, t in level)]
        keep_last = any(getattr(t, "READS_PREVIOUS_PART", False) for t in terms)

        def best(assembled: frozenset[str], hold: Hold, last: Last):
            nonlocal edges
            key = (assembled, hold, last)
            if key in memo:
                return memo[key]
            if len(memo) > self.max_states:
                raise MemoryError(f"more than {self.max_states} DP states; lower the grasp caps")
            if len(assembled) == n:
                memo[key] = (zero, None)
                return memo[key]
            # no previous step at the root; later, a stand-in carrying the previous hold
            # (and part, where a term reads it)
            prev = None if not assembled else _stand_in(hold, last)
            choice: tuple[Cost, Step] | None = None
            for step, cost in model.steps(assembled, prev):
                edges += 1
                after = (step.part, step.swapped) if keep_last else ("", False)
                tail = best(assembled | {step.part}, step.hold_state, after)
                if tail is None:
                    continue
                total = tuple(a + b for a, b in zip(cost, tail[0], strict=True))
                if choice is None or model.key(total) < model.key(choice[0]):
                    choice = (total, step)
            if choice is None:
                ready = [
                    p for p in data.parts if p not in assembled and data.before[p] <= assembled
                ]
                if len(assembled) >= max(dead, default=-1):
                    dead[len(assembled)] = (assembled, ready, prev)
            memo[key] = choice
            return choice

        root = best(frozenset(), None, ("", False))
        stats = {"seconds": time.perf_counter() - t0, "states": len(memo), "edges": edges}
        if root is None:
            depth = max(dead)
            assembled, ready, prev = dead[depth]
            stats["stuck"] = list(ready)  # (the parts ready there, none with a valid step)
            why = model.rejections(assembled, prev)
            stats["rejected_by"] = why
            causes = ", ".join(f"{name} {n}" for name, n in why.items())
            return _result(
                self,
                problem,
                None,
                stats,
                f"step {depth}: no valid assembling grasp / grasp pair for "
                f"{', '.join(ready) or 'any part'} with {sorted(assembled) or 'nothing'} assembled"
                + (f" (candidate steps ruled out there, by constraint: {causes})" if why else ""),
            )
        steps, assembled, hold, last = [], frozenset(), None, ("", False)
        while len(assembled) < n:
            entry = memo[(assembled, hold, last)]
            assert entry is not None and entry[1] is not None
            step = entry[1]
            steps.append(step)
            assembled, hold = assembled | {step.part}, step.hold_state
            last = (step.part, step.swapped) if keep_last else ("", False)
        return _result(self, problem, SequencePlan(tuple(steps)), stats)


def _stand_in(
    hold: tuple[str, int | None, bool] | None, last: tuple[str, bool] = ("", False)
) -> Step:
    """The previous step as the DP state knows it: its hold (and, with one, which arm
    holds), and where a term reads them its part and roles (``last``; else "" and, with
    no hold, False)."""
    part, swapped = last
    if hold is None:
        return Step(part, -1, swapped=swapped)
    return Step(part, -1, hold[0], hold[1], swapped=hold[2])


class BruteForceSequencer(_StepwiseSolver):
    """Every plan, enumerated (orders × grasps × holds): only for tiny instances."""

    id = "brute-force"

    def _solve(self, problem: Problem, **_: Any) -> Result:
        t0 = time.perf_counter()
        model = _StepModel(problem)
        data = model.data
        best: tuple[tuple[float, ...], SequencePlan] | None = None
        count = 0
        for order in itertools.permutations(data.parts):
            per_step = []
            assembled: frozenset[str] = frozenset()
            for p in order:
                per_step.append(
                    [
                        Step(p, ga.id, *(h or (None, None)), swapped=r)
                        for r in data.roles
                        for ga in data.assembling_of(p, r)
                        for h in model.holds(assembled, r)
                    ]
                )
                assembled = assembled | {p}
            for combo in itertools.product(*per_step):
                count += 1
                plan = SequencePlan(tuple(combo))
                ev = problem.evaluate(plan)
                if not ev.feasible:
                    continue
                cost = (
                    tuple(ev.objective)
                    if isinstance(problem.objective, Lexicographic)
                    else (ev.objective,)
                )
                if best is None or model.key(cost) < model.key(best[0]):
                    best = (cost, plan)
        stats = {"seconds": time.perf_counter() - t0, "plans": count}
        return _result(self, problem, None if best is None else best[1], stats)


class SequenceVariables:
    """The decision variables of the sequence program in a CP-SAT model, and the
    vocabulary terms lower themselves with (``add_to_cpsat``, ``cpsat_terms``).

    Booleans ``at(p, k)`` (part p at step k), ``uses(p, g, r)`` (its assembling grasp, with
    the role assignment r: ``swapped``), ``holds[(k, q, g, r)]`` (the hold at step k, by the
    arm that holds under r), ``swapped(k)`` (the roles at step k are exchanged); each part
    has one step and one assembling grasp, each step one part, one role assignment (its
    part's grasp's) and at most one hold (of that assignment). With fixed roles
    (``data.roles == (False,)``) every r is False.
    """

    def __init__(self, data: SequenceData) -> None:
        from ortools.sat.python import cp_model

        self.data = data
        self.model = m = cp_model.CpModel()
        self.parts = list(data.parts)
        self.steps = range(len(self.parts))
        self.roles = data.roles
        self._at = {(p, k): m.new_bool_var(f"at[{p},{k}]") for p in self.parts for k in self.steps}
        self._uses = {
            (p, g.id, r): m.new_bool_var(f"uses[{p},{g.id},{int(r)}]")
            for r in self.roles
            for p in self.parts
            for g in data.assembling_of(p, r)
        }
        self.holds = {
            (k, q, g.id, r): m.new_bool_var(f"holds[{k},{q},{g.id},{int(r)}]")
            for r in self.roles
            for k in self.steps
            for q in self.parts
            for g in data.holding_of(q, r)
        }
        self._swapped = {
            k: m.new_bool_var(f"swapped[{k}]") if True in self.roles else m.new_constant(0)
            for k in self.steps
        }
        self._position = {p: sum(k * self._at[(p, k)] for k in self.steps) for p in self.parts}
        self._held = {
            (k, q): sum(v for (kk, qq, _, _), v in self.holds.items() if kk == k and qq == q)
            for k in self.steps
            for q in self.parts
        }
        self._before: dict[tuple[str, str], Any] = {}
        for p in self.parts:
            m.add_exactly_one(v for (pp, _, _), v in self._uses.items() if pp == p)
            m.add_exactly_one(self._at[(p, k)] for k in self.steps)
        for k in self.steps:
            m.add_exactly_one(self._at[(p, k)] for p in self.parts)
            m.add_at_most_one(v for (kk, _, _, _), v in self.holds.items() if kk == k)
        if True in self.roles:
            for p in self.parts:  # a step's roles are those of its part's grasp
                part_swapped = sum(v for (pp, _, r), v in self._uses.items() if pp == p and r)
                for k in self.steps:
                    m.add(self._swapped[k] == part_swapped).only_enforce_if(self._at[(p, k)])
            for (k, _, _, r), hold in self.holds.items():  # and its hold's
                m.add(self._swapped[k] == int(r)).only_enforce_if(hold)

    def at(self, part: str, step: int) -> Any:
        return self._at[(part, step)]

    def uses(self, part: str, grasp: int, swapped: bool = False) -> Any:
        return self._uses[(part, grasp, swapped)]

    def swapped(self, step: int) -> Any:
        """True iff the roles are exchanged at ``step`` (a literal; the constant 0 when the
        roles are fixed)."""
        return self._swapped[step]

    def position(self, part: str) -> Any:
        """The step of ``part`` (a linear expression)."""
        return self._position[part]

    def held(self, step: int, part: str) -> Any:
        """1 if ``part`` is held at ``step`` (a linear expression of the hold booleans)."""
        return self._held[(step, part)]

    def any_hold(self, step: int) -> Any:
        """1 if anything is held at ``step`` (a linear expression of the hold booleans)."""
        return sum(self._held[(step, q)] for q in self.parts)

    def before(self, r: str, p: str) -> Any:
        """A boolean that is true iff ``r`` is inserted before ``p``."""
        if (r, p) not in self._before:
            o = self.model.new_bool_var(f"before[{r},{p}]")
            self.model.add(self._position[r] < self._position[p]).only_enforce_if(o)
            self.model.add(self._position[r] > self._position[p]).only_enforce_if(~o)
            self._before[(r, p)] = o
        return self._before[(r, p)]

    def conjunction(self, factors: Sequence[Any], name: str) -> Any:
        """A boolean equal to the product of 0/1 ``factors`` (literals or sums of them)."""
        y = self.model.new_bool_var(name)
        for f in factors:
            self.model.add(y <= f)
        self.model.add(y >= sum(factors) - (len(factors) - 1))
        return y

    def decision_literals(self) -> list[Any]:
        return [*self._at.values(), *self._uses.values(), *self.holds.values()]

    def plan(self, solver: Any) -> SequencePlan:
        """The plan of a solved model."""
        steps = []
        for k in self.steps:
            p = next(p for p in self.parts if solver.value(self._at[(p, k)]))
            g, r = next(
                (g, r) for (pp, g, r), v in self._uses.items() if pp == p and solver.value(v)
            )
            hold = next(
                (
                    (q, gid)
                    for (kk, q, gid, rr), v in self.holds.items()
                    if kk == k and rr == r and solver.value(v)
                ),
                None,
            )
            steps.append(Step(p, g, *(hold or (None, None)), swapped=r))
        return SequencePlan(tuple(steps))


class CpSatSequencer(Solver):
    """The sequence program in OR-Tools CP-SAT, lexicographic levels solved in order.

    The decision variables are :class:`SequenceVariables`; every constraint adds itself
    (``add_to_cpsat``) and every objective gives its linear form (``cpsat_terms``), so a
    user's subclass of a built-in term works here too; a term without a lowering is refused
    by name. A constraint with only a lazy lowering (``cpsat_cuts``, e.g. stability, whose
    states are checked by a convex program) is checked on each solution; what it rejects
    is cut from the model, which is solved again from the last solution (at most
    ``max_rounds`` models; stats ``rounds``, ``cuts``). Each level is minimised with the
    earlier levels fixed at their optimum; its costs are scaled to integers, its largest
    coefficient to ``scale`` (integral costs stay exact). Deterministic: ``workers``
    search workers (default 1) and a budget in CP-SAT's deterministic time, not wall
    seconds.
    """

    id = "cpsat"
    constraint_capabilities = frozenset({Capability.CPSAT, Capability.CPSAT_CUTS})
    objective_capabilities = frozenset({Capability.CPSAT})
    alternative = "use SequenceDP"

    def __init__(
        self,
        deterministic_time: float = 30.0,
        workers: int = 1,
        scale: float = 1e7,
        max_rounds: int = 200,
    ) -> None:
        self.deterministic_time = deterministic_time
        self.workers = workers
        self.scale = scale
        #: models solved at most for the lazy constraints' cuts (``cpsat_cuts``)
        self.max_rounds = max_rounds

    def unsupported_structure(self, problem: Problem) -> list[str]:
        return [] if problem.objective is not None else ["the problem has no objective"]

    def _solve(self, problem: Problem, **_: Any) -> Result:
        t0 = time.perf_counter()
        data = _data_of(problem)
        empty = [p for p in data.parts if not any(data.assembling_of(p, r) for r in data.roles)]
        if empty:
            msg = f"no assembling grasp for {empty[0]}"
            return _result(self, problem, None, {"seconds": 0.0}, msg)
        lazy = [
            c
            for c in problem.constraints
            if Capability.CPSAT not in c.capabilities()
            and Capability.CPSAT_CUTS in c.capabilities()
        ]
        cuts: list[tuple[StepConstraint, Any]] = []  # (constraint, cut), in order found
        hint: list[int] | None = None
        rounds = 0
        while True:
            rounds += 1
            v, solver, statuses, optimal = self._solve_model(problem, data, cuts, hint)
            stats = {"seconds": time.perf_counter() - t0, "levels": statuses}
            if lazy:
                stats |= {"rounds": rounds, "cuts": len(cuts)}
            if solver is None:
                return _result(self, problem, None, stats, f"CP-SAT: {statuses[-1]}")
            plan = v.plan(solver)
            found = [(c, cut) for c in lazy for cut in c.cpsat_cuts(plan)]
            if not found:
                break
            if any(f in cuts for f in found):
                raise RuntimeError(
                    f"{found[0][0].name}: a cut it asked for did not exclude the solution"
                )
            if rounds >= self.max_rounds:
                msg = f"{len(cuts) + len(found)} lazy cuts in {rounds} rounds, still violated"
                return _result(self, problem, None, stats, msg)
            cuts += found
            hint = [solver.value(lit) for lit in v.decision_literals()]
        stats |= {
            "variables": len(v.model.proto.variables),
            "constraints": len(v.model.proto.constraints),
        }
        res = _result(self, problem, plan, stats)
        if not optimal:
            res = replace(res, status=Status.FEASIBLE, message="deterministic time limit")
        return res

    def _solve_model(
        self,
        problem: Problem,
        data: SequenceData,
        cuts: Sequence[tuple[StepConstraint, Any]],
        hint: Sequence[int] | None,
    ) -> tuple[SequenceVariables, Any, list[str], bool]:
        """One model: the eager lowerings, the cuts so far, every level minimised.
        Returns (variables, solver or None when a level has no solution, level statuses,
        all levels optimal)."""
        from ortools.sat.python import cp_model

        v = SequenceVariables(data)
        for c in problem.constraints:
            if Capability.CPSAT in c.capabilities():
                c.add_to_cpsat(v)  # type: ignore[attr-defined]
        for c, cut in cuts:
            c.add_cpsat_cut(v, cut)
        if hint is not None:  # the last round's solution: the same variables, in order
            for lit, value in zip(v.decision_literals(), hint, strict=True):
                v.model.add_hint(lit, value)
        solver = cp_model.CpSolver()
        solver.parameters.num_workers = self.workers
        solver.parameters.max_deterministic_time = self.deterministic_time
        statuses, optimal = [], True
        for level in level_terms(problem.objective):
            status = self._minimise_level(v, solver, level)
            statuses.append(solver.status_name(status))
            if status not in (cp_model.OPTIMAL, cp_model.FEASIBLE):
                return v, None, statuses, False
            optimal &= status == cp_model.OPTIMAL
        return v, solver, statuses, optimal

    def _minimise_level(
        self, v: SequenceVariables, solver: Any, level: list[tuple[float, StepObjective]]
    ) -> Any:
        """Minimise one lexicographic level, then keep its optimum as a constraint and the
        solution as the hint of the next level."""
        weighted = [(w * c, lit) for w, t in level for c, lit in t.cpsat_terms(v)]
        # integer coefficients: the largest maps to `scale`, integral costs stay exact
        biggest = max((abs(c) for c, _ in weighted), default=0.0)
        integral = all(float(c).is_integer() for c, _ in weighted)
        factor = 1.0 if integral or biggest == 0.0 else self.scale / biggest
        objective = sum(round(factor * c) * lit for c, lit in weighted)
        v.model.minimize(objective)
        status = solver.solve(v.model)
        if status in _ok_statuses():
            v.model.add(objective <= round(solver.objective_value))
            v.model.clear_hints()
            for lit in v.decision_literals():
                v.model.add_hint(lit, solver.value(lit))
        return status


def _ok_statuses() -> tuple[Any, ...]:
    from ortools.sat.python import cp_model

    return (cp_model.OPTIMAL, cp_model.FEASIBLE)


#: the sequence solvers by the name the CLI and the pipeline's SequenceConfig use
SOLVERS: dict[str, type[Solver]] = {"dp": SequenceDP, "cpsat": CpSatSequencer}


def infeasible_error(result: Result) -> InfeasibleSequence:
    """The typed error for an infeasible sequence result (``stuck``: the parts ready where
    the search got deepest, none with a valid step, if the solver says)."""
    exc = InfeasibleSequence(
        f"no feasible assembly sequence: {result.message}.",
        "Allow more grasps per part (--grasps), check the workcell's reach, or relax "
        "the constraints.",
    )
    exc.stuck = tuple(result.stats.get("stuck", ()))
    return exc


__all__ = [
    "SOLVERS",
    "BruteForceSequencer",
    "CpSatSequencer",
    "SequenceDP",
    "SequenceVariables",
    "infeasible_error",
]
