"""Solvers of the sequence-grasp program (Alg. 6): dynamic programming, CP-SAT, brute force.

- :class:`SequenceDP`: exact optimum of any combination of step objectives. The state is
  (parts assembled, current hold); from each state every precedence-ready part, each of
  its assembling grasps and each hold (none, or a grasp of an assembled part) is tried,
  every step constraint is checked, and the lexicographic (or weighted) cost-to-go is
  memoised. The optimum of a lexicographic sum decomposes stage-wise because vector
  addition preserves the lexicographic order.
- :class:`BruteForceSequencer`: enumerates every plan (tiny instances, for tests).
- :class:`CpSatSequencer`: the same program in OR-Tools CP-SAT (see its docstring).
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator
from typing import Any

from assemblyopt.formulations.base import Lexicographic, Problem, Result, Status
from assemblyopt.formulations.sequence import (
    InfeasibleSequence,
    SequenceData,
    SequencePlan,
    Step,
    StepConstraint,
    StepObjective,
    level_terms,
)
from assemblyopt.solvers.base import Solver

Cost = tuple[float, ...]


def _data_of(problem: Problem) -> SequenceData:
    for term in [*problem.constraints, *problem.objective_leaves()]:
        data = getattr(term, "data", None)
        if isinstance(data, SequenceData):
            return data
    raise ValueError("the problem has no term carrying SequenceData")


def _step_unsupported(problem: Problem) -> list[str]:
    reasons = [
        f"constraint {c.name!r} ({type(c).__name__}) is not a StepConstraint"
        for c in problem.constraints
        if not isinstance(c, StepConstraint)
    ]
    reasons += [
        f"objective {t.name!r} ({type(t).__name__}) is not a StepObjective"
        for t in problem.objective_leaves()
        if not isinstance(t, StepObjective)
    ]
    if problem.objective is None:
        reasons.append("the problem has no objective")
    return reasons


class _StepModel:
    """Enumerates valid steps and their cost vectors for a problem."""

    def __init__(self, problem: Problem, tol: float = 1e-9) -> None:
        self.problem = problem
        self.data = _data_of(problem)
        self.levels = level_terms(problem.objective)
        self.constraints = [c for c in problem.constraints if isinstance(c, StepConstraint)]
        self.tol = tol
        self.lex = problem.objective if isinstance(problem.objective, Lexicographic) else None

    def holds(self, assembled: frozenset[str]) -> Iterator[tuple[str, int] | None]:
        yield None
        for h in sorted(assembled):
            for g in self.data.holding.get(h, ()):
                yield (h, g.id)

    def steps(self, assembled: frozenset[str], prev: Step | None) -> Iterator[tuple[Step, Cost]]:
        d = self.data
        for p in d.parts:
            if p in assembled or not d.before[p] <= assembled:
                continue
            for ga in d.assembling.get(p, ()):
                if ga.collides_with & assembled:
                    continue
                for hold in self.holds(assembled):
                    step = Step(p, ga.id, *(hold or (None, None)))
                    if any(
                        c.step_residual(assembled, prev, step) > self.tol for c in self.constraints
                    ):
                        continue
                    yield step, self.cost(assembled, prev, step)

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


class SequenceDP(Solver):
    """Exact dynamic programming over (assembled parts, current hold)."""

    id = "dp"

    def __init__(self, max_states: int = 2_000_000) -> None:
        self.max_states = max_states

    def unsupported(self, problem: Problem) -> list[str]:
        return _step_unsupported(problem)

    def _solve(self, problem: Problem, **_: Any) -> Result:
        t0 = time.perf_counter()
        model = _StepModel(problem)
        data = model.data
        n = len(data.parts)
        memo: dict[
            tuple[frozenset[str], tuple[str, int] | None], tuple[Cost, Step | None] | None
        ] = {}
        dead: dict[int, tuple[frozenset[str], list[str]]] = {}
        edges = 0
        zero: Cost = tuple(0.0 for _ in model.levels)

        def best(assembled: frozenset[str], hold: tuple[str, int] | None):
            nonlocal edges
            key = (assembled, hold)
            if key in memo:
                return memo[key]
            if len(memo) > self.max_states:
                raise MemoryError(f"more than {self.max_states} DP states; lower the grasp caps")
            if len(assembled) == n:
                memo[key] = (zero, None)
                return memo[key]
            # no previous step at the root; later, a stand-in carrying the previous hold
            prev = None if not assembled else Step("", -1, *(hold or (None, None)))
            choice: tuple[Cost, Step] | None = None
            for step, cost in model.steps(assembled, prev):
                edges += 1
                tail = best(assembled | {step.part}, step.hold)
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
                    dead[len(assembled)] = (assembled, ready)
            memo[key] = choice
            return choice

        root = best(frozenset(), None)
        stats = {"seconds": time.perf_counter() - t0, "states": len(memo), "edges": edges}
        if root is None:
            depth = max(dead)
            assembled, ready = dead[depth]
            return _result(
                self,
                problem,
                None,
                stats,
                f"step {depth}: no valid assembling grasp / grasp pair for "
                f"{', '.join(ready) or 'any part'} with {sorted(assembled) or 'nothing'} assembled",
            )
        steps, assembled, hold = [], frozenset(), None
        while len(assembled) < n:
            entry = memo[(assembled, hold)]
            assert entry is not None and entry[1] is not None
            step = entry[1]
            steps.append(step)
            assembled, hold = assembled | {step.part}, step.hold
        return _result(self, problem, SequencePlan(tuple(steps)), stats)


class BruteForceSequencer(Solver):
    """Every plan, enumerated (orders × grasps × holds): only for tiny instances."""

    id = "brute-force"

    def unsupported(self, problem: Problem) -> list[str]:
        return _step_unsupported(problem)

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
                holds = list(model.holds(assembled))
                per_step.append([(p, ga.id, h) for ga in data.assembling.get(p, ()) for h in holds])
                assembled = assembled | {p}
            for combo in itertools.product(*per_step):
                count += 1
                plan = SequencePlan(tuple(Step(p, g, *(h or (None, None))) for p, g, h in combo))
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


class CpSatSequencer(Solver):
    """The sequence program in OR-Tools CP-SAT, lexicographic levels solved in order.

    Booleans ``x[p,k]`` (part p at step k), ``a[p,g]`` (assembling grasp), ``h[k,q,g]``
    (hold at step k); precedence on the positions; conditional collisions, blocking and
    grasp pairs as implications; f1, f2 and f4 through product booleans. Each level is
    minimised with the earlier levels fixed at their optimum. Each level's costs are scaled
    to integers, its largest coefficient to ``scale`` (integral costs stay exact). Only the
    built-in terms have a linear lowering; any other term is refused by name.
    """

    id = "cpsat"
    LOWERED = ("SupportiveHolds", "HoldSwitches", "AssemblingTorque", "HoldContactRotation")

    def __init__(self, time_limit_s: float = 30.0, workers: int = 2, scale: float = 1e7) -> None:
        self.time_limit_s = time_limit_s
        self.workers = workers
        self.scale = scale

    def unsupported(self, problem: Problem) -> list[str]:
        from assemblyopt.formulations.sequence import OrderRespectsPrecedence, ValidGrasps

        reasons = [
            f"constraint {c.name!r} ({type(c).__name__}) has no CP-SAT lowering"
            for c in problem.constraints
            if not isinstance(c, OrderRespectsPrecedence | ValidGrasps)
        ]
        reasons += [
            f"objective {t.name!r} ({type(t).__name__}) has no linear lowering for CP-SAT; "
            "use SequenceDP"
            for t in problem.objective_leaves()
            if type(t).__name__ not in self.LOWERED
        ]
        if problem.objective is None:
            reasons.append("the problem has no objective")
        return reasons

    def _solve(self, problem: Problem, **_: Any) -> Result:
        from ortools.sat.python import cp_model

        t0 = time.perf_counter()
        d = _data_of(problem)
        parts = list(d.parts)
        n = len(parts)
        m = cp_model.CpModel()
        K = range(n)
        x = {(p, k): m.NewBoolVar(f"x[{p},{k}]") for p in parts for k in K}
        a = {
            (p, g.id): m.NewBoolVar(f"a[{p},{g.id}]")
            for p in parts
            for g in d.assembling.get(p, ())
        }
        h = {
            (k, q, g.id): m.NewBoolVar(f"h[{k},{q},{g.id}]")
            for k in K
            for q in parts
            for g in d.holding.get(q, ())
        }
        pos = {p: sum(k * x[(p, k)] for k in K) for p in parts}
        for p in parts:
            m.AddExactlyOne(x[(p, k)] for k in K)
            options = [a[(p, g.id)] for g in d.assembling.get(p, ())]
            if not options:
                return _result(
                    self, problem, None, {"seconds": 0.0}, f"no assembling grasp for {p}"
                )
            m.AddExactlyOne(options)
            for u in d.before[p]:
                m.Add(pos[u] < pos[p])
        for k in K:
            m.AddExactlyOne(x[(p, k)] for p in parts)
            m.AddAtMostOne(v for (kk, _, _), v in h.items() if kk == k)
        order: dict[tuple[str, str], Any] = {}

        def before_lit(r: str, p: str):
            if (r, p) not in order:
                o = m.NewBoolVar(f"o[{r}<{p}]")
                m.Add(pos[r] < pos[p]).OnlyEnforceIf(o)
                m.Add(pos[r] > pos[p]).OnlyEnforceIf(o.Not())
                order[(r, p)] = o
            return order[(r, p)]

        for p in parts:
            for g in d.assembling.get(p, ()):
                for r in g.collides_with:
                    m.AddBoolOr([a[(p, g.id)].Not(), before_lit(r, p).Not()])
        for (k, q, gid), v in h.items():
            g = d.holding_option(q, gid)
            assert g is not None
            m.Add(pos[q] <= k - 1).OnlyEnforceIf(v)
            for r in g.collides_with:
                m.Add(pos[r] >= k + 1).OnlyEnforceIf(v)
            for p in parts:
                if p == q:
                    continue
                if p in g.blocks:
                    m.AddBoolOr([v.Not(), x[(p, k)].Not()])
                    continue
                valid = [
                    a[(p, ga)]
                    for ga, gh in d.pairs.get((p, q), frozenset())
                    if gh == gid and (p, ga) in a
                ]
                if valid:
                    m.AddBoolOr([v.Not(), x[(p, k)].Not(), *valid])
                else:
                    m.AddBoolOr([v.Not(), x[(p, k)].Not()])
        held_q = {
            (k, q): sum(v for (kk, qq, _), v in h.items() if kk == k and qq == q)
            for k in K
            for q in parts
        }
        cache: dict[str, list[tuple[float, Any]]] = {}

        def lowered(term: StepObjective) -> list[tuple[float, Any]]:
            """The term as (float coefficient, boolean) pairs."""
            name = type(term).__name__
            if name in cache:
                return cache[name]
            pairs: list[tuple[float, Any]] = []
            if name == "AssemblingTorque":
                pairs = [(g.torque, a[(p, g.id)]) for p in parts for g in d.assembling[p]]
            elif name == "SupportiveHolds":
                for k in K:
                    for p in parts:
                        for q in d.before[p]:
                            y = m.NewBoolVar("")
                            m.Add(y <= x[(p, k)])
                            m.Add(y <= held_q[(k, q)])
                            m.Add(y >= x[(p, k)] + held_q[(k, q)] - 1)
                            pairs.append((1.0, y))
            elif name == "HoldSwitches":
                for k in range(1, n):
                    sw = m.NewBoolVar(f"switch[{k}]")
                    for (kk, q, gid), v in h.items():
                        if kk == k:  # any hold that is not the same at k-1 and k
                            m.Add(sw >= v - h[(k - 1, q, gid)])
                            m.Add(sw >= h[(k - 1, q, gid)] - v)
                    pairs.append((1.0, sw))
            else:  # HoldContactRotation
                from assemblyopt.geometry import rotation_distance

                for (k, q, gid), v in h.items():
                    gh = d.holding_option(q, gid)
                    assert gh is not None
                    for p in parts:
                        if p == q:
                            continue
                        for ga in d.assembling.get(p, ()):
                            c = gh.contacts * rotation_distance(gh.R_world_tcp, ga.R_world_tcp)
                            if c == 0.0:
                                continue
                            z = m.NewBoolVar("")
                            m.Add(z <= v)
                            m.Add(z <= x[(p, k)])
                            m.Add(z <= a[(p, ga.id)])
                            m.Add(z >= v + x[(p, k)] + a[(p, ga.id)] - 2)
                            pairs.append((c, z))
            cache[name] = pairs
            return pairs

        levels = level_terms(problem.objective)
        solver = cp_model.CpSolver()
        solver.parameters.num_workers = self.workers
        solver.parameters.max_time_in_seconds = self.time_limit_s
        status_names = []
        optimal = True
        for level in levels:
            weighted = [(w * c, v) for w, t in level for c, v in lowered(t)]
            # integer coefficients: the largest maps to `scale`, integral costs stay exact
            biggest = max((abs(c) for c, _ in weighted), default=0.0)
            integral = all(float(c).is_integer() for c, _ in weighted)
            factor = 1.0 if integral or biggest == 0.0 else self.scale / biggest
            obj = sum(round(factor * c) * v for c, v in weighted)
            m.Minimize(obj)
            status = solver.Solve(m)
            status_names.append(solver.StatusName(status))
            if status not in (cp_model.OPTIMAL, cp_model.FEASIBLE):
                stats = {"seconds": time.perf_counter() - t0, "levels": status_names}
                return _result(self, problem, None, stats, f"CP-SAT: {solver.StatusName(status)}")
            optimal &= status == cp_model.OPTIMAL
            value = round(solver.ObjectiveValue())
            m.Add(obj <= value)  # keep this level's optimum while optimising the next
            hint_vars = list(x.values()) + list(a.values()) + list(h.values())
            m.ClearHints()
            for var in hint_vars:
                m.AddHint(var, solver.Value(var))
        steps = []
        for k in K:
            p = next(p for p in parts if solver.Value(x[(p, k)]))
            g = next(g.id for g in d.assembling[p] if solver.Value(a[(p, g.id)]))
            hold = next(
                ((q, gid) for (kk, q, gid), v in h.items() if kk == k and solver.Value(v)), None
            )
            steps.append(Step(p, g, *(hold or (None, None))))
        stats = {
            "seconds": time.perf_counter() - t0,
            "levels": status_names,
            "variables": len(m.Proto().variables),
            "constraints": len(m.Proto().constraints),
        }
        res = _result(self, problem, SequencePlan(tuple(steps)), stats)
        if not optimal:
            res = Result(
                Status.FEASIBLE,
                res.solver,
                res.solution,
                res.cost,
                res.values,
                res.stats,
                "time limit",
            )
        return res


#: the sequence solvers by the name the CLI and the pipeline's SequenceConfig use
SOLVERS: dict[str, type[Solver]] = {"dp": SequenceDP, "cpsat": CpSatSequencer}


def infeasible_error(result: Result) -> InfeasibleSequence:
    """The typed error for an infeasible sequence result."""
    return InfeasibleSequence(
        f"no feasible assembly sequence: {result.message}.",
        "Allow more grasps per part (--grasps), check the workcell's reach, or relax "
        "the constraints.",
    )


__all__ = ["SOLVERS", "BruteForceSequencer", "CpSatSequencer", "SequenceDP", "infeasible_error"]
