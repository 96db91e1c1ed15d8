"""Gravity stability of partial assemblies as second-order cone programs (cvxpy + Clarabel).

For the free parts (present and not held), find contact forces ``f_k = λ_k n_k + t_k``
with ``‖t_k‖ ≤ μ λ_k`` such that, on every free part, the contact forces balance gravity
(3 force rows) and their torques about its centre of mass vanish (3 torque rows). The held
part is fixed (its wrench is free), or, with grip limits, receives a grip wrench with
``‖F‖ ≤ F_max`` and ``‖τ‖ ≤ τ_max``.

One cvxpy problem is built per partial-assembly shape (present parts, held part) and then
re-solved with ``cp.Parameter`` values (friction, gravity) — DPP keeps re-solves cheap.
Verdicts are cached by (present parts, held part). The margin is the smallest friction
coefficient at which the configuration stands (bisection on the cached problem).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
from numpy.typing import NDArray

from assemblyopt.formulations.stability import (
    DEFAULT_FRICTION,
    TABLE,
    DisturbanceMargin,
    StabilityData,
    StabilityVerdict,
)


def _basis(n: NDArray) -> tuple[NDArray, NDArray]:
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, a)
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


def _skew(r: NDArray) -> NDArray:
    return np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])


@dataclass
class _Program:
    problem: cp.Problem | None
    mu: cp.Parameter | None
    gravity: cp.Parameter | None
    n_contacts: int
    n_free: int
    #: disturbance programs: its direction (a parameter) and size (maximised)
    direction: cp.Parameter | None = None
    alpha: cp.Variable | None = None


def _cube_directions() -> NDArray[np.float64]:
    """The 26 unit directions to the faces, edges and corners of a cube."""
    d = np.array(
        [
            (x, y, z)
            for x in (-1, 0, 1)
            for y in (-1, 0, 1)
            for z in (-1, 0, 1)
            if (x, y, z) != (0, 0, 0)
        ],
        float,
    )
    return d / np.linalg.norm(d, axis=1)[:, None]


def _around(d: NDArray, angle: float) -> list[NDArray]:
    """Eight unit directions ``angle`` (rad) away from ``d``, evenly around it."""
    u, v = _basis(d)
    return [
        np.cos(angle) * d + np.sin(angle) * (np.cos(a) * u + np.sin(a) * v)
        for a in np.arange(8) * np.pi / 4
    ]


class StabilitySolver:
    """Stability oracle for the partial assemblies of one assembly.

    Args:
        data: contact points, masses and centres of mass (:class:`StabilityData`).
        friction: Coulomb friction coefficient μ (default 0.5).
        grip_force_n, grip_torque_nm: if given, the held part is not fixed but receives a
            grip wrench within these bounds.
        gravity_m_s2: gravity vector in the assembly frame.
    """

    id = "cvxpy-clarabel"

    def __init__(
        self,
        data: StabilityData,
        friction: float = DEFAULT_FRICTION,
        grip_force_n: float | None = None,
        grip_torque_nm: float | None = None,
        gravity_m_s2: Sequence[float] = (0.0, 0.0, -9.81),
        max_friction: float = 2.0,
    ) -> None:
        self.data = data
        self.friction = float(friction)
        self.grip = (
            None if grip_force_n is None else (float(grip_force_n), float(grip_torque_nm or 1e9))
        )
        self.gravity = np.asarray(gravity_m_s2, float)
        self.max_friction = max_friction
        #: the largest disturbance searched, as a fraction of the weight
        self.max_disturbance = 10.0
        #: by (present, held, with a disturbance)
        self._programs: dict[tuple[frozenset[str], str | None, bool], _Program] = {}
        self._verdicts: dict[tuple[frozenset[str], str | None, bool], StabilityVerdict] = {}
        self._margins: dict[tuple[frozenset[str], str | None], DisturbanceMargin] = {}
        self.solves = 0
        self.solve_seconds: list[float] = []

    # --- building --------------------------------------------------------------------

    def _build(
        self, present: frozenset[str], held: str | None, disturbance: bool = False
    ) -> _Program:
        d = self.data
        fixed_held = held is not None and self.grip is None
        balanced = [p for p in d.parts if p in present and not (fixed_held and p == held)]
        row_of = {p: 6 * i for i, p in enumerate(balanced)}
        idx = [
            k for k in d.active(present) if d.contacts[k].a in row_of or d.contacts[k].b in row_of
        ]
        if not balanced:
            return _Program(None, None, None, 0, 0)
        K, R = len(idx), 6 * len(balanced)
        A = [np.zeros((R, K)) for _ in range(3)]  # columns for λ, t1, t2
        for col, k in enumerate(idx):
            c = d.contacts[k]
            u, v = _basis(c.normal)
            B = np.column_stack([c.normal, u, v])
            for part, sign in ((c.b, 1.0), (c.a, -1.0)):
                if part not in row_of:
                    continue
                r0 = row_of[part]
                arm = _skew(c.point_m - d.com_m[part])
                for j in range(3):
                    A[j][r0 : r0 + 3, col] += sign * B[:, j]
                    A[j][r0 + 3 : r0 + 6, col] += sign * arm @ B[:, j]
        M = np.zeros((R, 3))
        for p, r0 in row_of.items():
            M[r0 : r0 + 3] = -d.mass_kg[p] * np.eye(3)
        mu = cp.Parameter(nonneg=True, name="mu")
        gravity = cp.Parameter(3, name="gravity")
        lam = cp.Variable(K, nonneg=True, name="lambda") if K else None
        rhs = M @ gravity
        lhs = 0
        cons = []
        if K:
            t = cp.Variable((K, 2), name="t")
            lhs = A[0] @ lam + A[1] @ t[:, 0] + A[2] @ t[:, 1]
            cons.append(cp.SOC(mu * lam, t, axis=1))
        if held is not None and self.grip is not None:
            w = cp.Variable(6, name="grip")
            r0 = row_of[held]
            E = np.zeros((R, 6))
            E[r0 : r0 + 6] = np.eye(6)
            lhs = lhs + E @ w
            cons += [cp.norm(w[:3]) <= self.grip[0], cp.norm(w[3:]) <= self.grip[1]]
        if disturbance:  # a body force alpha |g| m_i along ``direction`` on every free part
            direction = cp.Parameter(3, name="direction")
            alpha = cp.Variable(nonneg=True, name="alpha")
            g = float(np.linalg.norm(self.gravity))
            cons += [lhs == rhs + g * (M @ direction) * alpha, alpha <= self.max_disturbance]
            problem = cp.Problem(cp.Maximize(alpha), cons)
            return _Program(problem, mu, gravity, K, len(balanced), direction, alpha)
        cons.append(lhs == rhs)
        objective = cp.Minimize(cp.sum(lam)) if K else cp.Minimize(0)
        return _Program(cp.Problem(objective, cons), mu, gravity, K, len(balanced))

    def _program(
        self, present: frozenset[str], held: str | None, disturbance: bool = False
    ) -> _Program:
        key = (present, held, disturbance)
        if key not in self._programs:
            self._programs[key] = self._build(present, held, disturbance)
        return self._programs[key]

    def _solve(self, prog: _Program, mu: float) -> tuple[bool, str, float]:
        """Solve a built program at friction ``mu``: (solved, status, seconds)."""
        assert prog.problem is not None and prog.mu is not None and prog.gravity is not None
        prog.mu.value = mu
        prog.gravity.value = self.gravity
        t0 = time.perf_counter()
        try:
            prog.problem.solve(solver=cp.CLARABEL)
            status = prog.problem.status
        except cp.SolverError:
            status = "solver_error"
        dt = time.perf_counter() - t0
        self.solves += 1
        self.solve_seconds.append(dt)
        return status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE), str(status), dt

    def _feasible(self, prog: _Program, mu: float) -> tuple[bool, str, float]:
        if prog.problem is None:
            return True, "trivial", 0.0
        return self._solve(prog, mu)

    # --- queries ---------------------------------------------------------------------

    def check(
        self, present: frozenset[str] | set[str], held: str | None = None, margin: bool = False
    ) -> StabilityVerdict:
        """Does the partial assembly ``present`` stand with ``held`` fixed (or gripped)?

        With ``margin``, also the smallest friction at which it stands (bisection, 1e-3).
        """
        present = frozenset(present)
        if held is not None and held not in present:
            raise ValueError(f"held part {held!r} is not among the present parts {sorted(present)}")
        key = (present, held, margin)
        if key in self._verdicts:
            return self._verdicts[key]
        if not margin and (present, held, True) in self._verdicts:
            return self._verdicts[(present, held, True)]
        if held is not None and not margin and self.grip is None:
            # a fixed part only adds support: what stands unheld stands held (one program
            # for every hold of a state that stands anyway)
            unheld = self.check(present)
            if unheld.stable:
                self._verdicts[key] = unheld
                return unheld
        prog = self._program(present, held)
        stable, status, seconds = self._feasible(prog, self.friction)
        mu_min = None
        if margin:
            mu_min, extra = self._min_friction(prog)
            seconds += extra
        verdict = StabilityVerdict(
            stable=stable,
            min_friction=mu_min,
            margin=(self.friction - mu_min) if (stable and mu_min is not None) else None,
            solve_seconds=seconds,
            status=status,
        )
        self._verdicts[key] = verdict
        return verdict

    def _min_friction(self, prog: _Program, tol: float = 1e-3) -> tuple[float | None, float]:
        spent = 0.0
        ok, _, dt = self._feasible(prog, 0.0)
        spent += dt
        if ok:
            return 0.0, spent
        ok, _, dt = self._feasible(prog, self.max_friction)
        spent += dt
        if not ok:
            return None, spent
        lo, hi = 0.0, self.max_friction
        while hi - lo > tol:
            mid = 0.5 * (lo + hi)
            ok, _, dt = self._feasible(prog, mid)
            spent += dt
            lo, hi = (lo, mid) if ok else (mid, hi)
        return hi, spent

    def _largest_push(self, prog: _Program, direction: NDArray) -> float:
        """The largest disturbance (fraction of the weight) along ``direction`` that the
        state resists; -1 when it does not stand at all."""
        assert prog.direction is not None and prog.alpha is not None
        prog.direction.value = np.asarray(direction, float)
        solved, _, _ = self._solve(prog, self.friction)
        if not solved or prog.alpha.value is None:
            return -1.0
        return float(prog.alpha.value)

    def disturbance_margin(
        self, present: frozenset[str] | set[str], held: str | None = None
    ) -> DisturbanceMargin:
        """The largest disturbance force (fraction of the free parts' weight) the state
        resists in every direction: the smallest over the 26 cube directions, then refined
        around the worst one (8 directions at 20°, 10° and 5° from it). The true worst
        direction may lie between samples: the fraction is an upper bound within a few
        percent (1 % on a block sliding on a table)."""
        key = (frozenset(present), held)
        if key not in self._margins:
            self._margins[key] = self._disturbance_margin(self._program(*key, disturbance=True))
        return self._margins[key]

    def _disturbance_margin(self, prog: _Program) -> DisturbanceMargin:
        if prog.problem is None:
            return DisturbanceMargin(True, None, None)
        best = min((self._largest_push(prog, d), tuple(d)) for d in _cube_directions())
        if best[0] < 0:
            return DisturbanceMargin(False, None, None)
        for angle in np.radians([20.0, 10.0, 5.0]):
            around = [
                (self._largest_push(prog, d), tuple(d)) for d in _around(np.array(best[1]), angle)
            ]
            best = min([best, *around])
        fraction, direction = best
        return DisturbanceMargin(
            True,
            round(max(fraction, 0.0), 6),
            tuple(round(float(v), 6) for v in direction),  # type: ignore[arg-type]
        )

    def holding_needs(self, order: Sequence[str]) -> list[dict[str, object]]:
        """For each step of an insertion order: does it stand alone, and which single held
        parts make it stand."""
        out = []
        for i, part in enumerate(order):
            present = frozenset(order[: i + 1])
            alone = self.check(present).stable
            holders = [] if alone else [p for p in order[: i + 1] if self.check(present, p).stable]
            out.append(
                {"step": i, "part": part, "stands_alone": alone, "stands_if_holding": holders}
            )
        return out


__all__ = ["TABLE", "StabilitySolver"]
