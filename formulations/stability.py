"""Quasi-static stability under gravity: the data of the convex program and its constraint.

A partial assembly (the parts present, one of them possibly held by the holding arm) is
stable if contact forces inside friction cones balance gravity on every free part (force
and torque about its centre of mass). The program is a second-order-cone feasibility
problem; :mod:`assemblyopt.solvers.stability` lowers it to cvxpy + Clarabel.

This module holds the solver-free parts: the reduction of contact patches to a few
well-spread points (:func:`support_points`), the problem data (:class:`StabilityData`),
and :class:`StabilityConstraint`, which plugs into C_prec through any object with a
``check(present, held)`` method (the solver's oracle).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from assemblyopt.assembly import Assembly
from assemblyopt.contacts import surface_samples
from assemblyopt.formulations.steps import SequencePlan, Step, StepConstraint, walk

GRAVITY_M_S2 = 9.81
#: Coulomb friction coefficient between parts (and with the table) unless one is given
DEFAULT_FRICTION = 0.5
TABLE = "<table>"


def farthest_point_indices(features: NDArray[np.float64], k: int) -> NDArray[np.int64]:
    """Deterministic farthest-point sampling: ``k`` well-spread rows of ``features``."""
    n = len(features)
    if n <= k:
        return np.arange(n)
    centre = features.mean(axis=0)
    chosen = [int(np.argmax(np.linalg.norm(features - centre, axis=1)))]
    dist = np.linalg.norm(features - features[chosen[0]], axis=1)
    for _ in range(k - 1):
        j = int(np.argmax(dist))
        chosen.append(j)
        dist = np.minimum(dist, np.linalg.norm(features - features[j], axis=1))
    return np.array(sorted(chosen))


def support_points(
    points: NDArray[np.float64], normals: NDArray[np.float64], k: int = 12
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """At most ``k`` points of a contact spread over its extent and its normal directions.

    Farthest-point sampling on (position / contact size, normal): on a flat patch it picks
    the hull corners first; on a curved one it also spreads over the normal directions.
    """
    P, N = np.asarray(points, float), np.asarray(normals, float)
    size = float(np.linalg.norm(P.max(axis=0) - P.min(axis=0))) or 1.0
    idx = farthest_point_indices(np.hstack([P / size, N]), k)
    n = N[idx] / np.linalg.norm(N[idx], axis=1, keepdims=True)
    return P[idx], n


@dataclass(frozen=True)
class ContactPoint:
    """A point contact: force on ``b`` from ``a`` is ``λ n + t`` with ``‖t‖ ≤ μ λ``."""

    a: str  # part id or TABLE
    b: str
    point_m: NDArray[np.float64]
    #: unit normal from a into b
    normal: NDArray[np.float64]


@dataclass(frozen=True)
class StabilityData:
    """Per-assembly data: every candidate contact point, masses and centres of mass."""

    parts: tuple[str, ...]
    contacts: tuple[ContactPoint, ...]
    mass_kg: Mapping[str, float]
    com_m: Mapping[str, NDArray[np.float64]]

    @classmethod
    def from_assembly(
        cls, assembly: Assembly, points_per_contact: int = 12, points_on_table: int = 8
    ) -> StabilityData:
        """Contacts between parts (from the contact graph) and with the table (z = z_min)."""
        pts: list[ContactPoint] = []
        for a, b in assembly.contacts.pairs():
            c = assembly.contacts.contacts[(a, b)]
            P, N = support_points(c.points_m, c.normals, points_per_contact)
            pts += [ContactPoint(a, b, p, n) for p, n in zip(P, N, strict=True)]
        z0 = float(assembly.bounds_m[0][2])
        up = np.array([0.0, 0.0, 1.0])
        for pid in assembly.resting_on_ground():
            S = surface_samples(assembly.part(pid).mesh, 2000, seed=7)
            base = S[S[:, 2] <= z0 + assembly.contact_eps_m]
            if len(base) == 0:
                continue
            idx = farthest_point_indices(base[:, :2], points_on_table)
            pts += [ContactPoint(TABLE, pid, np.array([*base[i, :2], z0]), up) for i in idx]
        return cls(
            parts=tuple(assembly.part_ids),
            contacts=tuple(pts),
            mass_kg={p: assembly.part(p).mass.mass_kg for p in assembly.part_ids},
            com_m={p: assembly.part(p).mass.com_m for p in assembly.part_ids},
        )

    def active(self, present: Iterable[str]) -> list[int]:
        """Indices of the contact points between present parts (or a present part and the table)."""
        have = set(present) | {TABLE}
        return [i for i, c in enumerate(self.contacts) if c.a in have and c.b in have]


@dataclass(frozen=True)
class StabilityVerdict:
    """Outcome of one stability check."""

    stable: bool
    #: smallest friction coefficient at which it is stable (None: unstable at any friction
    #: up to the search bound, or not computed)
    min_friction: float | None
    #: μ - min_friction (≥ 0 when stable), or None
    margin: float | None
    solve_seconds: float
    status: str


@dataclass(frozen=True)
class DisturbanceMargin:
    """How hard a state can be pushed and still stand: the largest disturbance force,
    as a fraction of the weight of the parts free to move (applied to each in proportion
    to its mass), that it resists in the worst direction found."""

    stands: bool
    #: None when nothing is free to move (every part present is held)
    fraction: float | None
    #: the worst direction found (unit vector, assembly frame)
    direction: tuple[float, float, float] | None

    def to_json(self) -> dict[str, object]:
        return {
            "stands": self.stands,
            "disturbance_fraction": self.fraction,
            "worst_direction": None if self.direction is None else list(self.direction),
        }


class StabilityOracle(Protocol):
    """Anything that can tell whether a partial assembly stands (a solver provides it)."""

    def check(self, present: frozenset[str], held: str | None) -> StabilityVerdict: ...


class StabilityConstraint(StepConstraint):
    """Every state a sequence passes through stands under gravity (part of C_prec).

    With P_k the parts in place after step k: before each insertion, the assembly with
    the step's hold while its part is on the way (P_(k-1) with ``step.held``); between two
    steps whose holds differ, while the hold switches: P_k unheld (the switch after the
    assembling arm let go), or else P_k held by the part just inserted (the switch while
    that arm still grips it: the new hold is taken before it lets go, which a swap of roles
    with a hold next rules out, as that arm is to take the new hold); after the last step,
    the whole assembly with its hold and with none (the arms let go). (Between two steps
    with the same hold, the assembly stands with it: the next step's state before its
    insertion.) Residual per step: how many of these do not stand.

    CP-SAT takes it as lazy cuts (:meth:`cpsat_cuts`): a state found unstable in a
    solution is excluded from every step where it could occur (a hold switch nothing keeps
    up: that hold, let go after that part, with those parts in place), and the model is
    solved again, until a solution passes.
    """

    #: the hold switch depends on the part the previous step inserted
    READS_PREVIOUS_PART = True

    def __init__(
        self, oracle: StabilityOracle, name: str = "C_stab", parts: Iterable[str] | None = None
    ) -> None:
        super().__init__(name)
        self.oracle = oracle
        #: every part of the assembly (None: the states after the last step are not known)
        self.parts = None if parts is None else frozenset(parts)

    def states(
        self, assembled: frozenset[str], step: Step
    ) -> list[tuple[str, frozenset[str], str | None]]:
        """The (kind, parts present, held part) states ``step`` passes through that it
        alone decides: "before" its insertion (none at the first step); after it, if it is
        the last, "last" (with its hold) and "end" (with none)."""
        after = assembled | {step.part}
        out: list[tuple[str, frozenset[str], str | None]] = []
        if assembled and (step.held is None or step.held in assembled):
            out.append(("before", assembled, step.held))
        if self.parts is not None and after == self.parts:
            if step.held is not None:
                out.append(("last", after, step.held))
            out.append(("end", after, None))
        return out

    def switch_falls(self, assembled: frozenset[str], prev: Step | None, step: Step) -> str | None:
        """Why the hold switch between ``prev`` and ``step`` (``assembled``: the parts in
        place after ``prev``) drops the assembly; None: the holds are the same, or something
        keeps it up. "unheld": it stands neither unheld nor on the part just inserted;
        "roles": it stands only on that part, and the arm gripping it is to take the new
        hold."""
        if prev is None or not prev.part or prev.hold_state == step.hold_state:
            return None
        if self._stands((assembled, None)):
            return None
        if not self._stands((assembled, prev.part)):
            return "unheld"
        if step.swapped != prev.swapped and step.held is not None:
            return "roles"
        return None

    def _stands(self, state: tuple[frozenset[str], str | None]) -> bool:
        return self.oracle.check(*state).stable

    def step_residual(self, assembled: frozenset[str], prev: Step | None, step: Step) -> float:
        falls = sum(not self._stands((S, h)) for _, S, h in self.states(assembled, step))
        return float(falls + (self.switch_falls(assembled, prev, step) is not None))

    def labels(self, candidate: SequencePlan) -> list[str]:
        return [f"step {i} ({p}) stands" for i, p in enumerate(candidate.order)]

    def cpsat_cuts(self, plan: SequencePlan) -> list[tuple[Any, ...]]:
        """What of ``plan`` does not stand, in order, as cuts (see :meth:`add_cpsat_cut`):
        a state (kind, parts present, held part) of :meth:`states`, or ("switch", parts
        present, the part just inserted, its step's hold state or None, its roles, why)."""
        out: list[tuple[Any, ...]] = []
        for assembled, prev, step in walk(plan):
            for cut in self.states(assembled, step):
                if cut not in out and not self._stands(cut[1:]):
                    out.append(cut)
            why = self.switch_falls(assembled, prev, step)
            if why is not None:
                assert prev is not None
                out.append(("switch", assembled, prev.part, prev.hold_state, prev.swapped, why))
        return out

    def add_cpsat_cut(self, v: Any, cut: tuple[Any, ...]) -> None:
        """Exclude a cut of :meth:`cpsat_cuts` from the model of ``v``.

        "before" (parts ``S``, hold ``h``): the first |S| steps inserting ``S`` and the
        next holding ``h``; "last": the last step holding ``h``; "end": every plan. A
        switch: ``S`` in place after step k = |S|-1, ``last`` inserted at k with that hold
        (or none), and at k+1 another hold (or, with none at k, any), or ("roles") a hold
        by the other role assignment."""
        kind, present = cut[0], cut[1]
        n, k = len(v.parts), len(present) - 1
        if kind == "end":
            v.model.add_bool_or([])  # the whole assembly does not stand unheld
            return
        if any(p not in v.parts for p in present):
            return  # (a state of parts the model does not have: nothing to exclude)
        done = sum(v.at(p, j) for p in sorted(present) for j in range(k + 1))
        if kind in ("before", "last"):
            step = k + 1 if kind == "before" else k
            held = cut[2]
            if step < n:
                hold = v.held(step, held) if held is not None else 1 - v.any_hold(step)
                v.model.add(done + hold <= len(present))
            return
        _, _, last, hold_state, swapped, why = cut
        if k + 1 >= n:
            return
        if hold_state is None:
            lits, same = done + v.at(last, k) + (1 - v.any_hold(k)), 1 - v.any_hold(k + 1)
            if why == "roles":  # (without a hold, the roles are the step's own)
                lits = lits + (v.swapped(k) if swapped else 1 - v.swapped(k)) - 1
        else:
            q, g, r = hold_state
            lits, same = done + v.at(last, k) + v.holds[(k, q, g, r)], v.holds[(k + 1, q, g, r)]
        if why == "unheld":
            v.model.add(lits - same <= len(present) + 1)
        else:
            other = sum(h for (kk, _, _, rr), h in v.holds.items() if kk == k + 1 and rr != swapped)
            v.model.add(lits + other <= len(present) + 2)
