"""Sequence-grasp optimisation: DP vs brute force (and CP-SAT) on random instances."""

import hashlib
import itertools
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from assemblyopt.formulations.base import Lexicographic, Maximize, Status
from assemblyopt.formulations.sequence import (
    GraspOption,
    SequenceData,
    StepObjective,
    default_objective,
    sequence_problem,
)
from assemblyopt.solvers.sequence import BruteForceSequencer, CpSatSequencer, SequenceDP


def random_instance(seed: int, n_parts: int = 4) -> SequenceData:
    rng = np.random.default_rng(seed)
    parts = tuple(f"p{i}" for i in range(n_parts))
    before = {p: set() for p in parts}
    for i, j in itertools.combinations(range(n_parts), 2):
        if rng.random() < 0.3:
            before[parts[j]].add(parts[i])
    for p in parts:  # transitive closure
        stack = list(before[p])
        while stack:
            q = stack.pop()
            for r in before[q] - before[p]:
                before[p].add(r)
                stack.append(r)
    rots = Rotation.random(4 * n_parts, random_state=seed).as_matrix()
    before = {p: frozenset(v) for p, v in before.items()}
    o = random_options(rng, rots, parts, before, 0, lambda: 2)
    return SequenceData(parts, before, o.assembling, o.holding, o.pairs)


def random_options(
    rng: np.random.Generator,
    rots: np.ndarray,
    parts: tuple[str, ...],
    before: dict[str, frozenset[str]],
    first_id: int,
    n_assembling,
):
    """Random grasp options of one role assignment: ``n_assembling()`` assembling grasps
    (ids from ``first_id``) and 2 holds (ids from ``first_id + 10``) per part, 70 % of
    their combinations paired."""
    from assemblyopt.formulations.sequence import RoleOptions

    k = iter(range(len(rots)))
    assembling, holding = {}, {}
    for p in parts:
        others = [q for q in parts if q != p and q not in before[p]]
        assembling[p] = tuple(
            GraspOption(
                first_id + g,
                frozenset(q for q in others if rng.random() < 0.25),
                torque=float(rng.integers(0, 5)),
                R_world_tcp=rots[next(k)],
            )
            for g in range(n_assembling())
        )
        holding[p] = tuple(
            GraspOption(
                first_id + 10 + g,
                frozenset(q for q in others if rng.random() < 0.15),
                blocks=frozenset(q for q in parts if q != p and rng.random() < 0.15),
                R_world_tcp=rots[next(k)],
                contacts=int(rng.integers(1, 20)),
            )
            for g in range(2)
        )
    pairs = {
        (a, h): frozenset(
            (ga.id, gh.id) for ga in assembling[a] for gh in holding[h] if rng.random() < 0.7
        )
        for a in parts
        for h in parts
        if a != h
    }
    return RoleOptions(assembling, holding, pairs)


def with_swapped_roles(data: SequenceData, seed: int) -> SequenceData:
    """``data`` plus random options for the exchanged roles (other grasp ids, torques and
    pairs than the workcell's roles have; an arm may not reach a part at all)."""
    rng = np.random.default_rng(1000 + seed)
    rots = Rotation.random(4 * len(data.parts), random_state=1000 + seed).as_matrix()
    swapped = random_options(
        rng, rots, data.parts, dict(data.before), 20, lambda: int(rng.integers(0, 3))
    )
    return replace(data, swapped=swapped)


@pytest.mark.parametrize("seed", range(8))
def test_dp_matches_brute_force(seed):
    data = random_instance(seed)
    problem = sequence_problem(data)
    dp = SequenceDP().solve(problem)
    bf = BruteForceSequencer().solve(problem)
    cp = CpSatSequencer().solve(problem)
    assert dp.status == bf.status
    assert cp.success == dp.success
    if dp.success:
        assert np.allclose(dp.cost, bf.cost, atol=1e-9)
        assert np.allclose(cp.cost, dp.cost, atol=1e-5)  # CP-SAT costs scaled to 1e-6
        assert problem.evaluate(dp.solution).feasible
        assert dp.stats["states"] > 0 and dp.stats["edges"] > 0


@pytest.mark.parametrize("seed", range(6))
def test_dp_cpsat_and_brute_force_agree_when_the_roles_can_swap(seed):
    """With options for both role assignments the three solvers find the same optimum,
    which is never worse than the one with fixed roles."""
    data = with_swapped_roles(random_instance(seed, n_parts=3), seed)
    assert data.roles == (False, True)
    problem = sequence_problem(data)
    dp = SequenceDP().solve(problem)
    bf = BruteForceSequencer().solve(problem)
    cp = CpSatSequencer().solve(problem)
    assert dp.status == bf.status and cp.success == dp.success
    fixed = SequenceDP().solve(sequence_problem(replace(data, swapped=None)))
    assert dp.success or not fixed.success
    if dp.success:
        assert np.allclose(dp.cost, bf.cost, atol=1e-9)
        assert np.allclose(cp.cost, dp.cost, atol=1e-5)
        assert problem.evaluate(dp.solution).feasible and problem.evaluate(cp.solution).feasible
        if fixed.success:  # lexicographically no worse: the fixed plans are still allowed
            key = problem.objective.key
            assert key(tuple(dp.cost)) <= key(tuple(fixed.cost))


def test_only_a_role_swap_makes_the_plan_feasible():
    """b can be inserted only by the workcell's holding arm (its assembling arm has no
    grasp of it) and must be held against while it goes in: with fixed roles there is no
    plan; with swappable roles the plan inserts b with the roles exchanged, a held by the
    workcell's assembling arm, and the three solvers agree."""
    from assemblyopt.formulations.sequence import RoleOptions

    R = np.eye(3)
    a0 = GraspOption(0, torque=1.0, R_world_tcp=R)
    h0 = GraspOption(10, R_world_tcp=R, contacts=4)
    data = SequenceData(
        parts=("a", "b"),
        before={"a": frozenset(), "b": frozenset({"a"})},
        assembling={"a": (a0,), "b": ()},
        holding={"a": (h0,), "b": (h0,)},
        pairs={},
        swapped=RoleOptions(
            assembling={"a": (), "b": (GraspOption(5, torque=2.0, R_world_tcp=R),)},
            holding={"a": (GraspOption(11, R_world_tcp=R, contacts=6),), "b": ()},
            pairs={("b", "a"): frozenset({(5, 11)})},
        ),
    )

    def problem(d):
        return sequence_problem(d, screwed={"b": "a"})

    fixed = SequenceDP().solve(problem(replace(data, swapped=None)))
    assert fixed.status is Status.INFEASIBLE
    results = [s().solve(problem(data)) for s in (SequenceDP, CpSatSequencer, BruteForceSequencer)]
    for res in results:
        assert res.success, res.message
        a, b = res.solution.steps
        assert (a.part, a.swapped, a.held) == ("a", False, None)
        assert (b.part, b.grasp, b.swapped, b.held, b.hold_grasp) == ("b", 5, True, "a", 11)
        assert (b.assembling_arm, b.holding_arm) == ("hold", "assemble")
        assert np.allclose(res.cost, results[0].cost)
    assert results[0].values["f1_supportive_holds"] == 1.0


def test_handing_the_hold_to_the_other_arm_is_a_hold_switch():
    """f2 counts a step whose held part and grasp are the same but held by the other arm
    (a handover), and not a role swap with nothing held."""
    from assemblyopt.formulations.sequence import HoldSwitches
    from assemblyopt.formulations.steps import SequencePlan, Step

    f2 = HoldSwitches(None)
    same_arm = SequencePlan((Step("a", 0), Step("b", 0, "a", 1), Step("c", 0, "a", 1)))
    handover = SequencePlan((Step("a", 0), Step("b", 0, "a", 1), Step("c", 0, "a", 1, True)))
    empty_swap = SequencePlan((Step("a", 0), Step("b", 0, swapped=True), Step("c", 0)))
    assert f2.evaluate(same_arm) == 1.0
    assert f2.evaluate(handover) == 2.0
    assert f2.evaluate(empty_swap) == 0.0


@pytest.mark.parametrize("seed", range(4))
def test_allowed_holds_keep_every_hold_the_constraints_accept(seed):
    """The stepwise solvers check only the holds ValidGrasps.allowed_holds names: every
    hold whose step has a zero residual is among them, in every state."""
    from assemblyopt.formulations.sequence import ValidGrasps
    from assemblyopt.formulations.steps import Step

    data = random_instance(seed, n_parts=5)
    valid = ValidGrasps(data)
    holds = [(h, g.id) for h in data.parts for g in data.holding[h]]
    checked = 0
    for r in range(len(data.parts)):
        for assembled in map(frozenset, itertools.combinations(data.parts, r)):
            for p in set(data.parts) - assembled:
                for ga in data.assembling[p]:
                    allowed = valid.allowed_holds(assembled, p, ga.id)
                    for h, gh in holds:
                        if valid.step_residual(assembled, None, Step(p, ga.id, h, gh)) <= 0:
                            assert (h, gh) in allowed
                            checked += 1
    assert checked > 50


def test_user_objective_changes_the_solution():
    """ "Keep holding one part all the way": penalise every change of the held part."""

    class KeepHolding(StepObjective):
        def step_cost(self, assembled, prev, step):
            if prev is None or prev.held is None:
                return 0.0
            return float(step.held != prev.held)

    for seed in range(30):
        data = random_instance(seed)
        base = default_objective(data)
        plain = SequenceDP().solve(sequence_problem(data, base))
        if not plain.success:
            continue
        keep = KeepHolding(data, "keep_holding")
        if keep.evaluate(plain.solution) == 0:
            continue
        lex = Lexicographic([keep, *base.objectives])
        steady = SequenceDP().solve(sequence_problem(data, lex))
        assert steady.success
        assert keep.evaluate(steady.solution) < keep.evaluate(plain.solution)
        assert steady.cost[0] == BruteForceSequencer().solve(sequence_problem(data, lex)).cost[0]
        return
    pytest.skip("no random instance where the default plan switches the held part")


def test_infeasible_instance_names_step_and_part():
    data = random_instance(1, n_parts=3)
    # p1 can only be inserted with a grasp that hits every other part
    blocked = tuple(
        GraspOption(g.id, frozenset(data.parts) - {"p1"}) for g in data.assembling["p1"]
    )
    data = SequenceData(
        data.parts,
        {"p0": frozenset(), "p1": frozenset({"p0"}), "p2": frozenset()},
        {**data.assembling, "p1": blocked},
        data.holding,
        data.pairs,
    )
    res = SequenceDP().solve(sequence_problem(data))
    assert res.status is Status.INFEASIBLE
    assert "p1" in res.message and "step" in res.message
    # and which constraint ruled the candidate steps out there
    assert "by constraint: grasps" in res.message and res.stats["rejected_by"]["grasps"] > 0


def test_weighted_sum_and_unsupported_term():
    data = random_instance(3)
    objective = default_objective(data)
    weighted = objective.weighted([100.0, 10.0, 1.0, 0.1])
    res = SequenceDP().solve(sequence_problem(data, weighted))
    assert res.success

    from assemblyopt.formulations.base import Objective

    class NotStepwise(Objective):
        def evaluate(self, plan):
            return 0.0

    bad = SequenceDP().solve(sequence_problem(data, Maximize(NotStepwise("global_term"))))
    assert bad.status is Status.UNSUPPORTED and "global_term" in bad.message

    # a user step objective: DP takes it, CP-SAT says it has no linear lowering
    class Custom(StepObjective):
        def step_cost(self, assembled, prev, step):
            return 0.0

    refused = CpSatSequencer().solve(sequence_problem(data, Custom(data, "my_term")))
    assert refused.status is Status.UNSUPPORTED and "my_term" in refused.message
    assert SequenceDP().solve(sequence_problem(data, Custom(data, "my_term"))).success


class HashedStability:
    """A toy stability oracle: a state stands or not by a hash of (parts present, held
    part), a fixed share of them standing (and the first part alone and the whole assembly
    of ``n`` parts always)."""

    def __init__(self, share: float, n: int, salt: int = 0) -> None:
        self.share, self.n, self.salt = share, n, salt

    def check(self, present, held):
        from assemblyopt.formulations.stability import StabilityVerdict

        key = f"{self.salt}:{','.join(sorted(present))}:{held}".encode()
        ok = int(hashlib.sha256(key).hexdigest()[:8], 16) / 16**8 < self.share
        return StabilityVerdict(ok or len(present) in (1, self.n), None, None, 0.0, "toy")


@pytest.mark.parametrize("seed", range(12))
def test_stability_in_dp_cpsat_and_brute_force(seed):
    """With a stability oracle, DP, brute force (3 parts) and CP-SAT (lazy cuts) agree, with
    fixed and free roles; every state of the plan stands: before each insertion with its
    hold, during each hold switch (unheld, or on the part just inserted), and the whole
    assembly with its last hold and unheld."""
    n = 3 if seed < 6 else 5
    data = random_instance(seed, n_parts=n)
    if seed % 2:
        data = with_swapped_roles(data, seed)
    oracle = HashedStability(0.6, n, salt=seed)
    problem = sequence_problem(data, stability=oracle)
    dp = SequenceDP().solve(problem)
    cp = CpSatSequencer().solve(problem)
    if n == 3:
        bf = BruteForceSequencer().solve(problem)
        assert bf.status == dp.status and (not bf.success or np.allclose(dp.cost, bf.cost))
    assert cp.success == dp.success, (dp.message, cp.message)
    free = SequenceDP().solve(sequence_problem(data))
    assert free.success or not dp.success
    if not dp.success:
        return
    assert np.allclose(cp.cost, dp.cost, atol=1e-5)
    assert problem.evaluate(cp.solution).feasible
    stands = lambda present, held: oracle.check(present, held).stable  # noqa: E731
    assembled, prev = frozenset(), None
    for s in cp.solution.steps:
        if prev is not None:
            assert stands(assembled, s.held)  # its part on the way
            if prev.hold_state != s.hold_state:  # the switch: unheld, or on the last part
                swap_needs_grip = s.swapped != prev.swapped and s.held is not None
                assert stands(assembled, None) or (
                    stands(assembled, prev.part) and not swap_needs_grip
                )
        assembled, prev = assembled | {s.part}, s
    assert stands(assembled, prev.held) and stands(assembled, None)


@pytest.mark.parametrize("seed", [5, 13, 27])
def test_no_hold_switch_drops_the_assembly(seed):
    """A toy world where a partial assembly of two parts or more stands only with its
    first part (by name) held: a switch away from that hold must not happen, since
    nothing (neither no hold nor the part just inserted) keeps it up meanwhile. DP, brute
    force and CP-SAT (its switch cuts) agree; without the switch check the optimum differs
    and has such a switch."""
    from assemblyopt.formulations.base import Problem
    from assemblyopt.formulations.stability import StabilityConstraint, StabilityVerdict
    from assemblyopt.formulations.steps import walk

    class FirstHeld:
        def check(self, present, held):
            ok = len(present) in (1, 3) or held == min(present)
            return StabilityVerdict(ok, None, None, 0.0, "toy")

    class WithoutSwitchCheck(StabilityConstraint):
        def switch_falls(self, assembled, prev, step):
            return None

    data = with_swapped_roles(random_instance(seed, n_parts=3), seed)
    problem = sequence_problem(data, stability=FirstHeld())
    dp = SequenceDP().solve(problem)
    bf = BruteForceSequencer().solve(problem)
    cp = CpSatSequencer().solve(problem)
    assert dp.status == bf.status and cp.success == dp.success
    stab = next(c for c in problem.constraints if isinstance(c, StabilityConstraint))
    weak = Problem(
        problem.objective,
        tuple(
            WithoutSwitchCheck(c.oracle, c.name, c.parts) if c is stab else c
            for c in problem.constraints
        ),
    )
    loose = SequenceDP().solve(weak)
    assert loose.success
    assert any(stab.switch_falls(*state) for state in walk(loose.solution))
    if dp.success:
        assert np.allclose(dp.cost, bf.cost) and np.allclose(cp.cost, dp.cost, atol=1e-5)
        assert not any(stab.switch_falls(*state) for state in walk(cp.solution))
        assert problem.evaluate(cp.solution).feasible


def test_a_state_that_never_stands_makes_the_program_infeasible_in_every_solver():
    """The whole assembly does not stand unheld: no plan (the arms must let go)."""
    data = random_instance(3, n_parts=3)

    class EndFalls:
        def check(self, present, held):
            from assemblyopt.formulations.stability import StabilityVerdict

            ok = not (len(present) == 3 and held is None)
            return StabilityVerdict(ok, None, None, 0.0, "toy")

    problem = sequence_problem(data, stability=EndFalls())
    for solver in (SequenceDP(), BruteForceSequencer(), CpSatSequencer()):
        assert not solver.solve(problem).success


def test_subclass_of_a_built_in_term_keeps_its_cpsat_lowering_unless_it_changes_the_cost():
    """Terms lower themselves: a renamed subclass works in CP-SAT as its parent does; one
    that redefines step_cost is refused by name (its parent's lowering would be wrong)."""
    from assemblyopt.formulations.base import Capability
    from assemblyopt.formulations.sequence import AssemblingTorque, HoldSwitches

    class MyTorque(AssemblingTorque):
        """The user's own f3 (same cost, another class)."""

    class SquaredTorque(AssemblingTorque):
        def step_cost(self, assembled, prev, step):
            return super().step_cost(assembled, prev, step) ** 2

    assert Capability.CPSAT in MyTorque(None).capabilities()
    assert SquaredTorque(None).capabilities() == {Capability.STEPWISE}
    for seed in range(4):
        data = random_instance(seed)
        lex = Lexicographic([MyTorque(data, "mine"), HoldSwitches(data, "f2")])
        dp = SequenceDP().solve(sequence_problem(data, lex))
        cp = CpSatSequencer().solve(sequence_problem(data, lex))
        assert cp.success == dp.success
        if dp.success:
            assert np.allclose(cp.cost, dp.cost, atol=1e-5)
    refused = CpSatSequencer().solve(sequence_problem(data, SquaredTorque(data, "sq")))
    assert refused.status is Status.UNSUPPORTED
    assert (
        "'sq'" in refused.message and "overrides step_cost but not cpsat_terms" in refused.message
    )


def test_precedence_step_residuals_agree_with_the_edge_residuals():
    """The DP's step view and the whole-plan edge view of C_prec accept the same orders."""
    from assemblyopt.formulations.precedence import PrecedenceConstraint
    from assemblyopt.formulations.steps import SequencePlan, walk

    for seed in range(6):
        data = random_instance(seed, n_parts=4)
        c = PrecedenceConstraint(data.before)
        for order in itertools.permutations(data.parts):
            plan = SequencePlan.of(order)
            by_steps = all(c.step_residual(*state) <= 0 for state in walk(plan))
            assert by_steps == c.is_satisfied(plan)


@pytest.mark.parametrize("caps", [(1, 1), (3, 2)])
def test_grasp_caps_keep_every_part_pair_that_can_be_held_for(planned, caps):
    """The grasps passed to the search keep, beside the best few per part, a grasp pair for
    every (inserted, held) part pair that has one in grasps.json."""
    import json

    from assemblyopt import load_assembly
    from assemblyopt.precedence import PrecedenceGraph

    grasps = json.loads((planned / "grasps.json").read_text())
    graph = PrecedenceGraph.from_json(json.loads((planned / "precedence.json").read_text()))
    asm = load_assembly("bundled:peg_beam")
    full = SequenceData.from_stages(asm, graph, grasps, None, 1000, 1000)
    data = SequenceData.from_stages(asm, graph, grasps, None, *caps)
    for p in asm.part_ids:
        assert [g.id for g in data.assembling[p][: caps[0]]] == [
            g.id for g in full.assembling[p][: caps[0]]
        ]
        assert {g.id for g in data.assembling[p]} <= {g.id for g in full.assembling[p]}
    held_for = {k for k, v in full.pairs.items() if v}
    assert held_for and held_for == {k for k, v in data.pairs.items() if v}
    for (a, h), allowed in data.pairs.items():
        assert allowed <= full.pairs[a, h]
        ids_a = {g.id for g in data.assembling[a]}
        ids_h = {g.id for g in data.holding[h]}
        assert all(ga in ids_a and gh in ids_h for ga, gh in allowed)
