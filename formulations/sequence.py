"""Sequence-grasp optimisation (Alg. 6) as a program: variables, constraints, objectives.

A candidate is a :class:`SequencePlan`: the insertion order, each part's assembling
grasp, and at each step the part the holding arm holds (or none) with its grasp, and which
arm does which (``Step.swapped``). The data (:class:`SequenceData`) comes from the
precedence and grasp stages, or is built directly (small random instances in tests); when
it carries options for both role assignments (``SequenceData.swapped``), the roles are a
decision of the program like the order and the grasps, and a hold handed to the other arm
counts as a hold switch (f2).

Every term is step-wise (:mod:`assemblyopt.formulations.steps`), so the dynamic programme
in :mod:`assemblyopt.solvers.sequence` takes any user term of that kind. The built-in terms
also lower themselves to the CP-SAT model (``add_to_cpsat``, ``cpsat_terms``); a user's
subclass inherits that lowering unless it changes the term's meaning, and CP-SAT names any
term it cannot take.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from assemblyopt.errors import AssemblyOptError
from assemblyopt.formulations.base import Constraint, Lexicographic, Maximize, Problem
from assemblyopt.formulations.precedence import PrecedenceConstraint
from assemblyopt.formulations.stability import StabilityConstraint, StabilityOracle
from assemblyopt.formulations.steps import SequencePlan, Step, StepConstraint, StepObjective
from assemblyopt.geometry import rotation_distance

#: assembling grasps (lowest torque score) and holding grasps (most pad contacts) per part
#: that the sequence search keeps by default
MAX_ASSEMBLING_GRASPS = 10
MAX_HOLDING_GRASPS = 5
#: the "assembling grasp" of a part that is set in place before the robots start
PRE_PLACED = -1


class InfeasibleSequence(AssemblyOptError):
    """No sequence satisfies the constraints; names the step and part that fails."""

    #: the parts ready at the deepest state the search reached, none with a valid step
    stuck: tuple[str, ...] = ()


@dataclass(frozen=True)
class GraspOption:
    """One feasible grasp of a part for one arm role, reduced to what sequencing needs."""

    id: int
    #: parts the arm would hit if they are already assembled
    collides_with: frozenset[str] = frozenset()
    #: holding: parts whose insertion this hold obstructs
    blocks: frozenset[str] = frozenset()
    #: assembling: approximate torque score, Eq. 4
    torque: float = 0.0
    #: world rotation of the TCP with the part at its assembled pose
    R_world_tcp: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))
    #: number of contact points under the finger pads (N_hold in Eq. 5)
    contacts: int = 0
    #: holding: the arm reaches across the fixture region (FeasibleGrasp.across_fixture)
    across_fixture: bool = False


@dataclass(frozen=True)
class RoleOptions:
    """The grasp options of one role assignment: which grasps the inserting arm can
    assemble each part with, which the other arm can hold each part with, and the pairs."""

    assembling: Mapping[str, tuple[GraspOption, ...]]
    holding: Mapping[str, tuple[GraspOption, ...]]
    #: (inserted part, held part) -> allowed (assembling grasp id, holding grasp id)
    pairs: Mapping[tuple[str, str], frozenset[tuple[int, int]]]


@dataclass(frozen=True)
class SequenceData:
    """Everything the sequence search needs, per part.

    ``assembling`` / ``holding`` / ``pairs`` are the options with the workcell's roles (its
    assembling arm inserts, its holding arm holds); ``swapped``, if given, the options with
    the roles exchanged, and the search then decides the roles per step
    (:attr:`Step.swapped`).
    """

    parts: tuple[str, ...]
    #: parts that must already be assembled when a part is inserted (precedence)
    before: Mapping[str, frozenset[str]]
    assembling: Mapping[str, tuple[GraspOption, ...]]
    holding: Mapping[str, tuple[GraspOption, ...]]
    #: (inserted part, held part) -> allowed (assembling grasp id, holding grasp id)
    pairs: Mapping[tuple[str, str], frozenset[tuple[int, int]]]
    #: the options with the arms' roles exchanged (None: the roles are fixed)
    swapped: RoleOptions | None = None

    def __post_init__(self) -> None:
        roles = {False: RoleOptions(self.assembling, self.holding, self.pairs)}
        if self.swapped is not None:
            roles[True] = self.swapped
        object.__setattr__(self, "_roles", roles)
        index = {
            r: (
                {p: {g.id: g for g in v} for p, v in o.assembling.items()},
                {p: {g.id: g for g in v} for p, v in o.holding.items()},
            )
            for r, o in roles.items()
        }
        object.__setattr__(self, "_index", index)

    @property
    def roles(self) -> tuple[bool, ...]:
        """The role assignments the search may use (``swapped`` values): (False,) when the
        roles are fixed, (False, True) when they can swap."""
        return tuple(self._roles)  # type: ignore[attr-defined]

    def options(self, swapped: bool = False) -> RoleOptions:
        """The grasp options of one role assignment."""
        return self._roles[swapped]  # type: ignore[attr-defined]

    def assembling_of(self, part: str, swapped: bool = False) -> tuple[GraspOption, ...]:
        return self.options(swapped).assembling.get(part, ())

    def holding_of(self, part: str, swapped: bool = False) -> tuple[GraspOption, ...]:
        return self.options(swapped).holding.get(part, ())

    def pairs_of(self, part: str, held: str, swapped: bool = False) -> frozenset[tuple[int, int]]:
        return self.options(swapped).pairs.get((part, held), frozenset())

    def with_pre_placed(self, parts: Sequence[str]) -> SequenceData:
        """The same data with ``parts`` set in place before the robots start: each has one
        assembling option, :data:`PRE_PLACED` (no grasp, no torque, hits nothing), with
        the workcell's roles (a pre-placed step is never swapped)."""
        placed = GraspOption(id=PRE_PLACED)
        sw = self.swapped
        return SequenceData(
            parts=self.parts,
            before=self.before,
            assembling={p: (placed,) if p in parts else v for p, v in self.assembling.items()},
            holding=self.holding,
            pairs={k: v for k, v in self.pairs.items() if k[0] not in parts},
            swapped=None
            if sw is None
            else RoleOptions(
                {p: () if p in parts else v for p, v in sw.assembling.items()},
                sw.holding,
                {k: v for k, v in sw.pairs.items() if k[0] not in parts},
            ),
        )

    def assembling_option(self, part: str, gid: int, swapped: bool = False) -> GraspOption | None:
        return self._index[swapped][0].get(part, {}).get(gid)  # type: ignore[attr-defined]

    def holding_option(self, part: str, gid: int, swapped: bool = False) -> GraspOption | None:
        return self._index[swapped][1].get(part, {}).get(gid)  # type: ignore[attr-defined]

    @classmethod
    def from_stages(
        cls,
        assembly: Any,
        graph: Any,
        grasps: Mapping[str, Any],
        T_world_assembly: NDArray | None = None,
        max_assembling: int = MAX_ASSEMBLING_GRASPS,
        max_holding: int = MAX_HOLDING_GRASPS,
        swapped_grasps: Mapping[str, Any] | None = None,
    ) -> SequenceData:
        """From an Assembly, its PrecedenceGraph and the grasp stage's ``grasps.json`` data
        (and, to let the roles swap, the grasp stage's data with the arms' roles exchanged,
        ``swapped_grasps``).

        Keeps the ``max_assembling`` assembling grasps of lowest torque score (and the
        lowest of each conditional set that is not a superset of a kept one's: a grasp
        that meets fewer parts stays possible) and the
        ``max_holding`` holding grasps that do not reach across the fixture region (where
        the assembling arm picks the parts), then obstruct fewest insertions (one hold can
        then serve many steps: f2), then with the most pad contacts, per part, and for every
        (inserted, held) part pair whose grasp pairs those miss, the two grasps of its best
        pair (one with a hold already kept if there is one, then by the sum of their
        ranks): every part pair that can be held for stays possible. The search is exact
        over what is kept. The same per role assignment.
        """
        args = (assembly, graph, T_world_assembly, max_assembling, max_holding)
        own = _role_options(grasps, *args)
        return cls(
            parts=tuple(assembly.part_ids),
            before={p: frozenset(graph.assembled_before(p)) for p in assembly.part_ids},
            assembling=own.assembling,
            holding=own.holding,
            pairs=own.pairs,
            swapped=None if swapped_grasps is None else _role_options(swapped_grasps, *args),
        )


def _role_options(
    grasps: Mapping[str, Any],
    assembly: Any,
    graph: Any,
    T_world_assembly: NDArray | None,
    max_assembling: int,
    max_holding: int,
) -> RoleOptions:
    """The kept options of one grasp-stage result (see :meth:`SequenceData.from_stages`)."""
    from assemblyopt.grasp import Grasp, across_fixture

    T0 = np.eye(4) if T_world_assembly is None else np.asarray(T_world_assembly)
    assembling, holding = {}, {}
    for p in assembly.part_ids:
        entry = grasps["parts"][p]
        cands = {c["id"]: Grasp.from_json(c) for c in entry["candidates"]}
        d = graph.paths[p].insertion_direction
        opts = []
        for f in entry["assembling"]:
            g = cands[f["grasp"]]
            opts.append(
                GraspOption(
                    id=g.id,
                    collides_with=frozenset(f["collides_with"]),
                    torque=torque_score(assembly, p, g.pad_points_m, d, graph),
                    R_world_tcp=(T0 @ g.T_part_tcp)[:3, :3],
                    contacts=len(g.pad_points_m),
                )
            )
        assembling[p] = tuple(sorted(opts, key=lambda g: (round(g.torque, 9), g.id)))
        hopts = []
        for f in entry["holding"]:
            g = cands[f["grasp"]]
            hopts.append(
                GraspOption(
                    id=g.id,
                    collides_with=frozenset(f["collides_with"]),
                    blocks=frozenset(f["blocks_insertion_of"]),
                    R_world_tcp=(T0 @ g.T_part_tcp)[:3, :3],
                    contacts=len(g.pad_points_m),
                    across_fixture=across_fixture(f.get("pickups_blocked", 0.0)),
                )
            )
        holding[p] = tuple(
            sorted(hopts, key=lambda g: (g.across_fixture, len(g.blocks), -g.contacts, g.id))
        )
    kept_a = {p: {g.id for g in v[:max_assembling]} for p, v in assembling.items()}
    for p, v in assembling.items():
        # and the best grasp of each conditional set not covered by one kept (not a
        # superset of a kept grasp's): the parts it must go in before stay possible
        sets = [g.collides_with for g in v if g.id in kept_a[p]]
        for g in v:
            if not any(g.collides_with >= c for c in sets):
                kept_a[p].add(g.id)
                sets.append(g.collides_with)
    kept_h = {p: {g.id for g in v[:max_holding]} for p, v in holding.items()}
    rank_a = {p: {g.id: i for i, g in enumerate(v)} for p, v in assembling.items()}
    rank_h = {p: {g.id: i for i, g in enumerate(v)} for p, v in holding.items()}
    for e in sorted(grasps["pairs"], key=lambda e: (e["assemble"], e["hold"])):
        a, h = e["assemble"], e["hold"]
        # a hold already kept first (the same hold can serve several steps), then ranks
        usable = [
            (gh not in kept_h[h], rank_a[a][ga] + rank_h[h][gh], ga, gh)
            for ga, gh in e["grasps"]
            if ga in rank_a[a] and gh in rank_h[h]
        ]
        if usable and not any(ga in kept_a[a] and gh in kept_h[h] for *_, ga, gh in usable):
            *_, ga, gh = min(usable)
            kept_a[a].add(ga)
            kept_h[h].add(gh)
    return RoleOptions(
        assembling={p: tuple(g for g in v if g.id in kept_a[p]) for p, v in assembling.items()},
        holding={p: tuple(g for g in v if g.id in kept_h[p]) for p, v in holding.items()},
        pairs={
            (e["assemble"], e["hold"]): frozenset(
                (ga, gh)
                for ga, gh in e["grasps"]
                if ga in kept_a[e["assemble"]] and gh in kept_h[e["hold"]]
            )
            for e in grasps["pairs"]
        },
    )


def torque_score(
    assembly: Any, part: str, grasp_points: NDArray, direction: NDArray, graph: Any
) -> float:
    """Eq. 4: ‖τ_part + τ_grasp‖ / N_grasp about the part's centre of mass.

    τ_part sums (r_i - c) × d / N_part over the part's contact points with the parts
    assembled before it (where the insertion pushes), τ_grasp sums (r_j - c) × (-d) / N_grasp
    over the grasp's pad contact points; d is the insertion direction.
    """
    c = assembly.part(part).mass.com_m
    d = np.asarray(direction, float)
    pts = [
        contact.points_m
        for other in sorted(graph.assembled_before(part))  # a fixed order: same sums
        if (contact := assembly.contacts.between(part, other)) is not None
    ]
    tau = np.zeros(3)
    if pts:
        P = np.vstack(pts)
        tau += np.cross(P - c, d).sum(axis=0) / len(P)
    G = np.asarray(grasp_points, float).reshape(-1, 3)
    if len(G) == 0:
        return float(np.linalg.norm(tau))
    tau += np.cross(G - c, -d).sum(axis=0) / len(G)
    return float(np.linalg.norm(tau) / len(G))


# --- constraints -----------------------------------------------------------------------


class ValidGrasps(StepConstraint):
    """The assembling grasp is feasible with the parts present (conditional set), the held
    part is assembled and its grasp feasible, and the two grasps form a valid pair, all
    with the step's role assignment (a swapped step only if the data has swapped roles)."""

    def __init__(self, data: SequenceData, name: str | None = None) -> None:
        super().__init__(name)
        self.data = data
        # (inserted part, its grasp id, swapped) -> {(held part, holding grasp id)}
        holds: dict[tuple[str, int, bool], set[tuple[str, int]]] = {}
        for r in data.roles:
            for (p, h), pairs in data.options(r).pairs.items():
                for ga, gh in pairs:
                    holds.setdefault((p, ga, r), set()).add((h, gh))
        self._pair_holds = {k: frozenset(v) for k, v in holds.items()}

    def allowed_holds(
        self, assembled: frozenset[str], part: str, grasp: int, swapped: bool = False
    ) -> frozenset[tuple[str, int]]:
        """The holds that form a grasp pair with the assembling grasp (a step with any
        other hold has a residual of 1 or more; one of a part not assembled too)."""
        return self._pair_holds.get((part, grasp, swapped), frozenset())

    def step_residual(self, assembled: frozenset[str], prev: Step | None, step: Step) -> float:
        d, r = self.data, step.swapped
        if r not in d.roles:
            return 1.0
        a = d.assembling_option(step.part, step.grasp, r)  # type: ignore[arg-type]
        if a is None:
            return 1.0
        bad = float(len(a.collides_with & assembled))
        if step.held is None:
            return bad
        h = (
            d.holding_option(step.held, int(step.hold_grasp), r)
            if step.hold_grasp is not None
            else None
        )
        if step.held not in assembled or h is None:
            return bad + 1.0
        bad += len(h.collides_with & (assembled | {step.part})) + (step.part in h.blocks)
        if (step.grasp, step.hold_grasp) not in d.pairs_of(step.part, step.held, r):
            bad += 1.0
        return bad

    def add_to_cpsat(self, v: Any) -> None:
        d, m = self.data, v.model
        for r in d.roles:
            for p in v.parts:  # conditional collisions of the assembling grasps
                for g in d.assembling_of(p, r):
                    for q in sorted(g.collides_with):
                        m.add_bool_or([v.uses(p, g.id, r).Not(), v.before(q, p).Not()])
        for (k, q, gid, r), hold in v.holds.items():
            g = d.holding_option(q, gid, r)
            assert g is not None
            m.add(v.position(q) <= k - 1).only_enforce_if(hold)
            for o in sorted(g.collides_with):
                m.add(v.position(o) >= k + 1).only_enforce_if(hold)
            for p in v.parts:
                if p == q:
                    continue
                pairs = sorted(d.pairs_of(p, q, r))
                valid = [] if p in g.blocks else [v.uses(p, ga, r) for ga, gh in pairs if gh == gid]
                m.add_bool_or([hold.Not(), v.at(p, k).Not(), *valid])


class PrePlacedFirst(StepConstraint):
    """The pre-placed parts are the first steps: the robots start with them in place."""

    def __init__(self, parts: Sequence[str], name: str | None = None) -> None:
        super().__init__(name)
        self.parts = frozenset(parts)

    def step_residual(self, assembled: frozenset[str], prev: Step | None, step: Step) -> float:
        if step.part in self.parts:
            return float(len(assembled - self.parts))
        return float(len(self.parts - assembled))

    def add_to_cpsat(self, v: Any) -> None:
        for p in sorted(self.parts):
            v.model.add(v.position(p) < len(self.parts))


class HoldAgainstTorque(StepConstraint):
    """A part being screwed in has the part it screws into held by the holding arm
    (against the screwing torque), except where that part is ``exempt`` (pre-placed: fixed
    on the table by hand)."""

    def __init__(
        self, mates: Mapping[str, str], exempt: Sequence[str] = (), name: str | None = None
    ) -> None:
        super().__init__(name)
        self.mates = {p: m for p, m in mates.items() if m not in set(exempt)}

    def step_residual(self, assembled: frozenset[str], prev: Step | None, step: Step) -> float:
        mate = self.mates.get(step.part)
        return 0.0 if mate is None else float(step.held != mate)

    def add_to_cpsat(self, v: Any) -> None:
        for p, mate in sorted(self.mates.items()):
            for k in v.steps:
                v.model.add(v.held(k, mate) == 1).only_enforce_if(v.at(p, k))


# --- objectives ------------------------------------------------------------------------


class SupportiveHolds(StepObjective):
    """f1: steps whose held part precedes the inserted part (to be maximised)."""

    def step_cost(self, assembled, prev, step) -> float:
        return float(step.held is not None and step.held in self.data.before[step.part])

    def cpsat_terms(self, v: Any) -> list[tuple[float, Any]]:
        return [
            (1.0, v.conjunction([v.at(p, k), v.held(k, q)], f"supports[{k},{p},{q}]"))
            for k in v.steps
            for p in v.parts
            for q in sorted(self.data.before[p])
        ]


class HoldSwitches(StepObjective):
    """f2: consecutive steps whose holds differ (taking, releasing or changing the held
    part or grasp each count once; so does handing the hold to the other arm when the
    roles swap)."""

    def step_cost(self, assembled, prev, step) -> float:
        if prev is None:
            return 0.0
        return float(prev.hold_state != step.hold_state)

    def cpsat_terms(self, v: Any) -> list[tuple[float, Any]]:
        out = []
        for k in v.steps[1:]:
            switch = v.model.new_bool_var(f"switch[{k}]")
            for (kk, q, gid, r), hold in v.holds.items():
                if kk == k:  # any hold that is not the same at k-1 and k
                    v.model.add(switch >= hold - v.holds[(k - 1, q, gid, r)])
                    v.model.add(switch >= v.holds[(k - 1, q, gid, r)] - hold)
            out.append((1.0, switch))
        return out


class AssemblingTorque(StepObjective):
    """f3: the torque score (Eq. 4) of each step's assembling grasp."""

    def step_cost(self, assembled, prev, step) -> float:
        return self.data.assembling_option(step.part, step.grasp, step.swapped).torque

    def cpsat_terms(self, v: Any) -> list[tuple[float, Any]]:
        d = self.data
        return [
            (g.torque, v.uses(p, g.id, r))
            for r in d.roles
            for p in v.parts
            for g in d.assembling_of(p, r)
        ]


class HoldContactRotation(StepObjective):
    """f4: N_hold × geodesic angle between holding and assembling grasps (Eq. 5), to be
    maximised."""

    def __init__(self, data: SequenceData, name: str | None = None) -> None:
        super().__init__(data, name)
        self._memo: dict[tuple[str, int, str, int | None, bool], float] = {}

    def step_cost(self, assembled, prev, step) -> float:
        if step.held is None:
            return 0.0
        key = (step.part, step.grasp, step.held, step.hold_grasp, step.swapped)
        if key not in self._memo:  # (the DP asks for the same two grasps in many states)
            r = step.swapped
            a = self.data.assembling_option(step.part, step.grasp, r)
            h = self.data.holding_option(step.held, int(step.hold_grasp), r)  # type: ignore[arg-type]
            self._memo[key] = h.contacts * rotation_distance(h.R_world_tcp, a.R_world_tcp)
        return self._memo[key]

    def cpsat_terms(self, v: Any) -> list[tuple[float, Any]]:
        out = []
        for (k, q, gid, r), hold in v.holds.items():
            gh = self.data.holding_option(q, gid, r)
            assert gh is not None
            for p in v.parts:
                if p == q:
                    continue
                for ga in self.data.assembling_of(p, r):
                    c = gh.contacts * rotation_distance(gh.R_world_tcp, ga.R_world_tcp)
                    if c == 0.0:
                        continue
                    lits = [hold, v.at(p, k), v.uses(p, ga.id, r)]
                    name = f"hold_rotation[{k},{q},{gid},{int(r)},{p},{ga.id}]"
                    out.append((c, v.conjunction(lits, name)))
        return out


def default_objective(data: SequenceData) -> Lexicographic:
    """Φ of Eq. 2: max f1, then min f2, then min f3, then max f4."""
    return Lexicographic(
        [
            Maximize(SupportiveHolds(data, "f1_supportive_holds")),
            HoldSwitches(data, "f2_hold_switches"),
            AssemblingTorque(data, "f3_torque"),
            Maximize(HoldContactRotation(data, "f4_hold_contact_rotation")),
        ],
        tol=1e-9,
    )


def sequence_problem(
    data: SequenceData,
    objective: Any = None,
    stability: StabilityOracle | None = None,
    pre_placed: Sequence[str] = (),
    screwed: Mapping[str, str] | None = None,
) -> Problem:
    """The sequence-grasp program with its standard constraints; with a ``stability``
    oracle, every state the sequence passes through must also stand under gravity (the
    whole assembly unheld at the end); ``pre_placed`` parts
    (whose only assembling option in ``data`` is :data:`PRE_PLACED`) come first;
    ``screwed`` (part -> the part it screws into) are screwed in with their mate held."""
    constraints: list[Constraint] = [
        PrecedenceConstraint(data.before, name="precedence"),
        ValidGrasps(data, "grasps"),
    ]
    if pre_placed:
        constraints.append(PrePlacedFirst(pre_placed, "pre_placed"))
    if screwed:
        constraints.append(HoldAgainstTorque(screwed, pre_placed, "hold_against_torque"))
    if stability is not None:
        constraints.append(StabilityConstraint(stability, "stability", parts=data.parts))
    return Problem(default_objective(data) if objective is None else objective, tuple(constraints))


def level_terms(objective: Any) -> list[list[tuple[float, StepObjective]]]:
    """Per lexicographic level, its weighted step objectives."""
    levels = objective.objectives if isinstance(objective, Lexicographic) else (objective,)
    return [[(w, t) for w, t in level.terms()] for level in levels]  # type: ignore[misc]


__all__: Sequence[str] = [
    "PRE_PLACED",
    "AssemblingTorque",
    "GraspOption",
    "HoldAgainstTorque",
    "HoldContactRotation",
    "HoldSwitches",
    "InfeasibleSequence",
    "PrePlacedFirst",
    "RoleOptions",
    "SequenceData",
    "SequencePlan",
    "Step",
    "StepConstraint",
    "StepObjective",
    "SupportiveHolds",
    "ValidGrasps",
    "default_objective",
    "level_terms",
    "sequence_problem",
]
