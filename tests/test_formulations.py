import numpy as np
import pytest

from assemblyopt.formulations.base import (
    Constraint,
    Lexicographic,
    Maximize,
    Objective,
    Problem,
    Result,
    Status,
)
from assemblyopt.solvers.base import Solver


class AtMost(Constraint):
    def __init__(self, bound: float, name: str) -> None:
        super().__init__(name)
        self.bound = bound

    def evaluate(self, x):
        return np.asarray(x, float) - self.bound

    def labels(self, x):
        return [f"x{i}" for i in range(len(x))]


class SumIs(Constraint):
    sense = "=="

    def __init__(self, total: float) -> None:
        super().__init__("sum_is")
        self.total = total

    def evaluate(self, x):
        return np.array([np.sum(x) - self.total])


class Coord(Objective):
    def __init__(self, i: int) -> None:
        super().__init__(f"x{i}")
        self.i = i

    def evaluate(self, x):
        return float(x[self.i])


def test_constraint_residuals_and_violations():
    c = AtMost(1.0, "cap")
    assert np.allclose(c.evaluate([0.5, 1.5]), [-0.5, 0.5])
    assert c.violation([0.5, 1.5]) == pytest.approx(0.5)
    assert not c.is_satisfied([0.5, 1.5]) and c.is_satisfied([1.0, 0.2])
    assert c.explain([0.5, 1.5]) == ["cap[x1]: violated by 0.5"]
    eq = SumIs(2.0)
    assert eq.violation([0.5, 1.0]) == pytest.approx(0.5)
    assert eq.is_satisfied([1.0, 1.0])


def test_objective_algebra():
    f, g = Coord(0), Coord(1)
    x = [2.0, 3.0]
    assert (f + g).evaluate(x) == 5.0
    assert (2 * f + g).evaluate(x) == 7.0
    assert (f * 0.5).evaluate(x) == 1.0
    assert (-f).evaluate(x) == -2.0
    assert Maximize(g).evaluate(x) == -3.0 and Maximize(g).name == "max x1"
    assert (f + f).terms() == [(2.0, f)]


def test_lexicographic_order_and_weighted_scalarisation():
    lex = Lexicographic([Coord(0), Maximize(Coord(1))])
    a, b, c = [1.0, 5.0], [1.0, 7.0], [0.0, 0.0]
    ranked = sorted([a, b, c], key=lambda x: lex.key(lex.evaluate(x)))
    assert ranked == [c, b, a]
    assert lex.better(lex.evaluate(b), lex.evaluate(a))
    assert lex.weighted([10.0, 1.0]).evaluate(a) == pytest.approx(10.0 - 5.0)


def test_problem_composition_is_immutable():
    base = Problem(Coord(0))
    p = base + AtMost(1.0, "cap") + Coord(1)
    assert base.constraints == () and len(p.constraints) == 1
    assert p.objective.evaluate([1.0, 2.0]) == 3.0
    lex = Problem(Lexicographic([Coord(0)])) + Coord(1)
    assert [o.name for o in lex.objective.objectives] == ["x0", "x1"]
    merged = p + Problem(None, (SumIs(1.0),))
    ev = merged.evaluate([0.5, 2.0])
    assert ev.violations == {"cap": pytest.approx(1.0), "sum_is": pytest.approx(1.5)}
    assert not ev.feasible and ev.objective_terms == {"x0": 0.5, "x1": 2.0}
    assert len(merged.explain([0.5, 2.0])) == 2
    assert merged.without("cap").constraints == (merged.constraints[1],)
    assert p.with_objective(None).objective is None
    with pytest.raises(ValueError, match="unique"):
        Problem(None, (AtMost(1.0, "cap"), AtMost(2.0, "cap")))


class BruteForce(Solver):
    """Toy solver over a finite candidate list; refuses equality constraints."""

    id = "brute"

    def __init__(self, candidates):
        self.candidates = candidates

    def unsupported(self, problem):
        return [
            f"constraint {c.name!r} is an equality" for c in problem.constraints if c.sense == "=="
        ]

    def _solve(self, problem, **options):
        feasible = [x for x in self.candidates if problem.evaluate(x).feasible]
        if not feasible:
            return Result(Status.INFEASIBLE, self.id)
        best = min(feasible, key=problem.objective.evaluate)
        return Result(Status.OPTIMAL, self.id, best, problem.objective.evaluate(best))


def test_solver_result_and_unsupported_reason():
    grid = [[a, b] for a in (0.0, 1.0, 2.0) for b in (0.0, 1.0, 2.0)]
    prob = Problem(Maximize(Coord(0) + Coord(1)), (AtMost(1.0, "cap"),))
    res = BruteForce(grid).solve(prob)
    assert res.success and res.solution == [1.0, 1.0] and res.cost == -2.0
    assert res.to_json()["status"] == "optimal"
    refused = BruteForce(grid).solve(prob + SumIs(1.0))
    assert refused.status is Status.UNSUPPORTED and "sum_is" in refused.message
