"""IK solvers for :func:`assemblyopt.formulations.ik.ik_problem` programs.

- :class:`PinocchioIK` (the planner's): box-constrained Levenberg–Marquardt on the pose
  residual, its Jacobian from Pinocchio's frame Jacobian.
- :class:`CasadiIK`: the same Levenberg–Marquardt on the pose residual,
  with the residual and its exact Jacobian generated once per robot frame by CasADi from
  the transcribed Pinocchio model. Posture regularisation steers the first iterations and
  is dropped for the final convergence, so the target is met exactly.
- :class:`IpoptIK`: the same kinematics as an NLP solved by IPOPT (posture cost, pose
  equality constraints, joint bounds); slower, an independent cross-check.
- :class:`DampedLeastSquaresIK`: Pinocchio's closed-loop IK (damped least squares on
  ``log6``), the usual baseline.
- :class:`PlacoIK`: placo's QP-based differential IK behind the same interface.

All start from several initial guesses (the given ones, the rest pose, then random ones
drawn from ``seed``) and
return a :class:`Result` whose solution is the joint vector.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Generator, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TypeVar

import casadi as ca
import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from assemblyopt.formulations.base import Capability, Problem, Result, Status, Term
from assemblyopt.formulations.ik import PoseTarget, ik_problem, pose_error
from assemblyopt.formulations.kinematics import CasadiKinematics
from assemblyopt.geometry import Mat4, interpolate_poses
from assemblyopt.robots import Robot
from assemblyopt.solvers.base import Solver

_T = TypeVar("_T")


@dataclass
class _IKSpec:
    task: PoseTarget
    q_ref: NDArray[np.float64]
    posture_weight: float
    lower: NDArray[np.float64]
    upper: NDArray[np.float64]

    @property
    def robot(self) -> Robot:
        return self.task.robot


@dataclass(frozen=True)
class PoseRequest:
    """One TCP pose query of :meth:`_IKBase.solve_poses` (the arguments of
    :meth:`_IKBase.solve_pose`)."""

    robot: Robot
    T_target: Mat4
    initial_guesses: Sequence[NDArray] | None = None
    q_prev: NDArray | None = None
    max_step: float | None = None

    @property
    def tracking(self) -> bool:
        """Along a path: the given guesses alone are tried (see :meth:`_IKBase.solve_pose`)."""
        return self.q_prev is not None and self.max_step is not None and bool(self.initial_guesses)

    def program(self) -> Problem:
        """The request as an :func:`ik_problem`."""
        return ik_problem(self.robot, self.T_target, q_prev=self.q_prev, max_step=self.max_step)


def _offering(terms: Sequence[Term], capability: Capability) -> list[Any]:
    return [t for t in terms if capability in t.capabilities()]


def _parse(problem: Problem) -> _IKSpec:
    """The program as one pose target, a posture and joint bounds (every term offers one
    of them: :meth:`_IKBase.unsupported` checked it)."""
    leaves = problem.objective_leaves()
    task = _offering(leaves, Capability.FRAME_POSE)[0].pose_target()
    postures = [t.posture() for t in _offering(leaves, Capability.POSTURE)]
    robot = task.robot
    lower, upper = robot.lower_limits, robot.upper_limits
    for c in problem.constraints:
        lo, hi = c.joint_bounds()  # type: ignore[attr-defined]
        lower, upper = np.maximum(lower, lo), np.minimum(upper, hi)
    # a previous solution just outside the limit margin: keep the interval non-empty
    lower = np.minimum(lower, upper)
    q_ref, w = postures[0] if postures else (robot.rest_q, 0.0)
    return _IKSpec(task, q_ref, w, lower, upper)


def _initial_guesses(
    spec: _IKSpec,
    given: Sequence[NDArray] | None,
    n_random: int,
    rng_seed: int,
    only_given: bool = False,
) -> Iterator[NDArray]:
    """The given guesses, the rest pose, then ``n_random`` uniform draws from ``rng_seed``
    (``only_given`` and some given: those alone), clipped to the bounds; made as they are
    asked for (most solves need the first)."""
    for s in given or []:
        yield np.clip(np.asarray(s, float), spec.lower, spec.upper)
    if only_given and given:
        return
    yield np.clip(spec.robot.rest_q, spec.lower, spec.upper)
    if n_random:
        rng = np.random.default_rng(rng_seed)
        hi = np.maximum(np.minimum(spec.upper, np.pi), spec.lower)
        lo = np.minimum(np.maximum(spec.lower, -np.pi), hi)
        for _ in range(n_random):
            yield np.clip(rng.uniform(lo, hi), spec.lower, spec.upper)


class _IKBase(Solver):
    """Shared seed loop and result building."""

    constraint_capabilities = frozenset({Capability.JOINT_BOX})
    objective_capabilities = frozenset({Capability.FRAME_POSE, Capability.POSTURE})

    def __init__(
        self,
        position_tol_m: float = 1e-4,
        orientation_tol_rad: float = 1e-3,
        random_starts: int = 8,
        seed: int = 0,
    ) -> None:
        self.position_tol_m = position_tol_m
        self.orientation_tol_rad = orientation_tol_rad
        self.random_starts = random_starts
        self.seed = seed

    def unsupported_structure(self, problem: Problem) -> list[str]:
        n = len(_offering(problem.objective_leaves(), Capability.FRAME_POSE))
        if n != 1:
            return [f"IK needs exactly one FramePoseTask (a frame_pose term), got {n}"]
        return []

    def _solve(
        self,
        problem: Problem,
        initial_guesses: Sequence[NDArray] | None = None,
        only_given: bool = False,
        **_: Any,
    ) -> Result:
        """``only_given``: try the given initial guesses alone (no rest pose, no random
        starts)."""
        spec = _parse(problem)
        guesses = _initial_guesses(spec, initial_guesses, self.random_starts, self.seed, only_given)
        return self._solve_specs([spec], [guesses])[0]

    def _solve_specs(
        self, specs: Sequence[_IKSpec], guesses: Sequence[Iterator[NDArray]]
    ) -> list[Result]:
        """Each program from its guesses in turn until one reaches the target: the first
        guesses of all programs as one batch (:meth:`_from_seeds`), then the next guesses
        of those not solved."""
        t0 = time.perf_counter()
        m = len(specs)
        results: list[Result | None] = [None] * m
        best: list[tuple[float, NDArray] | None] = [None] * m
        iterations, tried = [0] * m, [0] * m
        pending = []
        for i, spec in enumerate(specs):  # a target out of the arm's reach fails at once
            ball = spec.robot.reach_ball(spec.task.frame)
            if ball is not None and spec.task.position_weight > 0:
                gap = np.linalg.norm(spec.task.T_target[:3, 3] - ball[0]) - ball[1]
                if gap > self.position_tol_m:
                    res = self._result(Status.INFEASIBLE, spec.q_ref, spec, t0, 0, 0, None)
                    results[i] = replace(res, message=f"the target is {gap:.3f} m beyond reach")
                    continue
            pending.append(i)
        while pending:
            rows, starts = [], []
            for i in pending:
                q0 = next(guesses[i], None)
                if q0 is None:
                    q_best = best[i][1]  # type: ignore[index]  (every program has a guess)
                    results[i] = self._result(
                        Status.INFEASIBLE, q_best, specs[i], t0, iterations[i], tried[i], None
                    )
                else:
                    rows.append(i)
                    starts.append(q0)
            if not rows:
                break
            Q, its = self._from_seeds([specs[i] for i in rows], np.array(starts))
            pending = []
            for i, q, n_its in zip(rows, Q, its, strict=True):
                tried[i] += 1
                iterations[i] += int(n_its)
                dp, dr = specs[i].task.errors(q)
                if dp <= self.position_tol_m and dr <= self.orientation_tol_rad:
                    results[i] = self._result(
                        Status.OPTIMAL, q, specs[i], t0, iterations[i], tried[i], tried[i] - 1
                    )
                    continue
                score = dp + 0.1 * dr
                if best[i] is None or score < best[i][0]:  # type: ignore[index]
                    best[i] = (score, q)
                pending.append(i)
        return results  # type: ignore[return-value]

    def _result(self, status, q, spec, t0, iterations, tried, start_index) -> Result:
        dp, dr = spec.task.errors(q)
        return Result(
            status=status,
            solver=self.id,
            solution=q if status is Status.OPTIMAL else None,
            cost=float(dp),
            values={"position_error_m": dp, "orientation_error_rad": dr},
            stats={
                "seconds": time.perf_counter() - t0,
                "iterations": iterations,
                "starts_tried": tried,
                "start_index": start_index,
                "closest_q": q.tolist(),
            },
            message=""
            if status is Status.OPTIMAL
            else "no seed reached the target within tolerance",
        )

    def _from_seed(self, spec: _IKSpec, q0: NDArray) -> tuple[NDArray, int]:
        """One program from one start: (joint vector, iterations)."""
        raise NotImplementedError

    def _from_seeds(self, specs: Sequence[_IKSpec], Q0: NDArray) -> tuple[NDArray, NDArray]:
        """:meth:`_from_seed` for each row (a backend may run the rows as one batch)."""
        out = [self._from_seed(spec, q0) for spec, q0 in zip(specs, Q0, strict=True)]
        return np.array([q for q, _ in out]), np.array([its for _, its in out], int)

    def solve_pose(
        self,
        robot: Robot,
        T_target: Mat4,
        initial_guesses: Sequence[NDArray] | None = None,
        q_prev: NDArray | None = None,
        max_step: float | None = None,
    ) -> Result:
        """Convenience: build :func:`ik_problem` for the TCP and solve it.

        Tracking (``q_prev`` and ``max_step`` given, as along a path) tries the given
        initial guesses only: the rest pose and random starts, clipped into the joint-step
        box around ``q_prev``, never reached a target the previous solution did not (0 of
        2,127 tracking solves of beam's grasps) and made each failure 6x dearer."""
        request = PoseRequest(robot, T_target, initial_guesses, q_prev, max_step)
        return self.solve_poses([request])[0]

    def solve_poses(self, requests: Sequence[PoseRequest]) -> list[Result]:
        """:meth:`solve_pose` for each request, in order: the programs of one robot frame
        go to :meth:`_solve_specs` together; each result is the one its request gets
        alone."""
        results: list[Result | None] = [None] * len(requests)
        groups: dict[tuple[int, str], list[tuple[int, _IKSpec, Iterator[NDArray]]]] = {}
        for i, request in enumerate(requests):
            # ik_problem's terms are all ones every IK backend takes: no refusal to look for
            spec = _parse(request.program())
            guesses = _initial_guesses(
                spec, request.initial_guesses, self.random_starts, self.seed, request.tracking
            )
            groups.setdefault((id(spec.robot), spec.task.frame), []).append((i, spec, guesses))
        for members in groups.values():
            solved = self._solve_specs([m[1] for m in members], [m[2] for m in members])
            for (i, _, _), res in zip(members, solved, strict=True):
                results[i] = res
        return results  # type: ignore[return-value]


class _LevenbergMarquardtIK(_IKBase):
    """Box-constrained Levenberg–Marquardt on the stacked residual
    ``[√w_p (p - p*); √w_o vec(R - R*); √w_q (q - q_ref)]``; subclasses give the residuals
    and their Jacobians.

    Many programs of one robot frame are solved as one batch (:meth:`solve_poses`): every
    row iterates on its own (its damping, its stopping test), the arithmetic is row-wise
    numpy, so a row's result is the one it gets alone, for a fraction of the Python
    overhead per iteration that one program at a time pays."""

    def __init__(self, max_iterations: int = 60, **kw: Any) -> None:
        super().__init__(**kw)
        self.max_iterations = max_iterations

    def residuals(
        self, specs: Sequence[_IKSpec]
    ) -> Callable[[NDArray, NDArray, NDArray], tuple[NDArray, NDArray]]:
        """``(rows, Q, w_q) -> (r, J)`` for programs of one robot frame: the residuals
        (m, 12 + n) and their Jacobians (m, 12 + n, n) of ``specs[rows]`` at the joint
        vectors ``Q`` (m, n) with posture weights ``w_q`` (m)."""
        raise NotImplementedError

    @staticmethod
    def _steps(
        J: NDArray, r: NDArray, lam: NDArray, q: NDArray, lo: NDArray, hi: NDArray
    ) -> NDArray:
        """Damped Gauss-Newton steps, one per row, with joints at a bound that would leave
        it frozen (projected LM), each scaled to at most 0.5 rad."""
        n = q.shape[1]
        Jt = J.transpose(0, 2, 1)
        A = Jt @ J
        diag = np.arange(n)
        A[:, diag, diag] += lam[:, None]
        g = (Jt @ r[:, :, None])[:, :, 0]
        step = -np.linalg.solve(A, g[:, :, None])[:, :, 0]
        at_lo, at_hi = q <= lo + 1e-12, q >= hi - 1e-12
        out = (at_lo & (step < 0)) | (at_hi & (step > 0))
        todo = np.flatnonzero(out.any(axis=1))
        if todo.size:
            free = np.ones((len(todo), n), bool)
            out = out[todo]
            for _ in range(n):
                free &= ~out
                stuck = ~free.any(axis=1)
                step[todo[stuck]] = 0.0
                todo, out, free = todo[~stuck], out[~stuck], free[~stuck]
                if not todo.size:
                    break
                # the free joints' block of A, identity elsewhere: the frozen joints get 0
                A_f = np.where(free[:, :, None] & free[:, None, :], A[todo], np.eye(n))
                g_f = np.where(free, g[todo], 0.0)
                step[todo] = x = -np.linalg.solve(A_f, g_f[:, :, None])[:, :, 0]
                out = (at_lo[todo] & (x < 0)) | (at_hi[todo] & (x > 0))
                keep = out.any(axis=1)
                todo, out, free = todo[keep], out[keep], free[keep]
                if not todo.size:
                    break
        norm = np.sqrt((step * step).sum(axis=1))
        big = norm > 0.5
        step[big] *= (0.5 / norm[big])[:, None]
        return step

    def _from_seeds(self, specs: Sequence[_IKSpec], Q0: NDArray) -> tuple[NDArray, NDArray]:
        """Levenberg–Marquardt from ``Q0[i]`` for ``specs[i]``, all rows at once: (final
        joint vectors, iterations per row). The working arrays hold the rows still
        iterating; a row that stops is written out and dropped from them."""
        m = len(specs)
        evaluate = self.residuals(specs)
        Q_out, its_out = Q0.astype(float, copy=True), np.zeros(m, int)
        live = np.arange(m)  # the rows still iterating, in the working arrays' order
        Q = Q_out.copy()
        lo = np.stack([s.lower for s in specs])
        hi = np.stack([s.upper for s in specs])
        # the stopping test on squared norms: the orientation residual's norm is
        # √(2 w_o) times the angle's chord
        wo = np.array([s.task.orientation_weight for s in specs])
        ori_tol2 = (0.2 * self.orientation_tol_rad) ** 2 * 2 * wo
        pos_tol2 = (0.2 * self.position_tol_m) ** 2
        lam = np.full(m, 1e-2)
        # the posture only regularises (it must not compete with the task): tiny weight,
        # and none at all for the final convergence
        wq = np.array([min(s.posture_weight, 1e-6) for s in specs])
        r, J = evaluate(live, Q, wq)
        cost = (r * r).sum(axis=1)
        its = 0
        while live.size and its < self.max_iterations:
            its += 1
            task = r[:, :12]
            sq_task = task * task
            stop = (sq_task[:, :3].sum(axis=1) < pos_tol2) & (sq_task[:, 3:].sum(axis=1) < ori_tol2)
            if stop.any():  # converged: out with the iteration that found it so
                Q_out[live[stop]], its_out[live[stop]] = Q[stop], its
                keep = ~stop
                live, Q, r, J, cost = live[keep], Q[keep], r[keep], J[keep], cost[keep]
                lo, hi, ori_tol2, lam, wq = lo[keep], hi[keep], ori_tol2[keep], lam[keep], wq[keep]
                if not live.size:
                    break
                task = r[:, :12]
            near = (wq > 0) & ((task * task).sum(axis=1) < 1e-6)
            if near.any():  # close to the target: converge on the task alone
                wq[near] = 0.0
                r[near], J[near] = evaluate(live[near], Q[near], wq[near])
                cost[near] = (r[near] * r[near]).sum(axis=1)
            step = self._steps(J, r, lam, Q, lo, hi)
            Q_try = np.clip(Q + step, lo, hi)
            r_try, J_try = evaluate(live, Q_try, wq)
            cost_try = (r_try * r_try).sum(axis=1)
            better = cost_try < cost
            if better.all():
                Q, r, J, cost = Q_try, r_try, J_try, cost_try
                lam = np.maximum(lam * 0.3, 1e-7)
            elif not better.any():
                lam = lam * 10.0
            else:
                Q = np.where(better[:, None], Q_try, Q)
                r = np.where(better[:, None], r_try, r)
                J = np.where(better[:, None, None], J_try, J)
                cost = np.where(better, cost_try, cost)
                lam = np.where(better, np.maximum(lam * 0.3, 1e-7), lam * 10.0)
            stop = lam > 1e8
            if stop.any():  # damping exhausted
                Q_out[live[stop]], its_out[live[stop]] = Q[stop], its
                keep = ~stop
                live, Q, r, J, cost = live[keep], Q[keep], r[keep], J[keep], cost[keep]
                lo, hi, ori_tol2, lam, wq = lo[keep], hi[keep], ori_tol2[keep], lam[keep], wq[keep]
        Q_out[live], its_out[live] = Q, its
        return Q_out, its_out


class PinocchioIK(_LevenbergMarquardtIK):
    """The LM of :class:`CasadiIK` with the residual's Jacobian from Pinocchio's frame
    Jacobian (``dR/dq_i = [ω_i]× R``), about 30x cheaper per evaluation than a CasADi
    function call from Python (8 µs against 240 µs on the Panda); the default of the
    grasp and motion stages."""

    id = "pinocchio-lm"

    def residuals(
        self, specs: Sequence[_IKSpec]
    ) -> Callable[[NDArray, NDArray, NDArray], tuple[NDArray, NDArray]]:
        robot, frame = specs[0].robot, specs[0].task.frame
        model, data = robot.arm_model, robot.arm_model.createData()
        fid = robot.frame_id(frame)
        p_t = np.stack([s.task.T_target[:3, 3] for s in specs])
        # vec_F(R*): R*ᵀ flattened row by row
        R_t = np.stack([s.task.T_target[:3, :3].T.reshape(9) for s in specs])
        so = np.sqrt([s.task.orientation_weight for s in specs])
        q_ref = np.stack([s.q_ref for s in specs])
        n = model.nq
        eye = np.eye(n)

        def evaluate(rows: NDArray, Q: NDArray, wq: NDArray) -> tuple[NDArray, NDArray]:
            m = len(rows)
            p, R, Jw = np.empty((m, 3)), np.empty((m, 3, 3)), np.empty((m, 6, n))
            for k, q in enumerate(Q):
                pin.computeJointJacobians(model, data, q)
                pin.updateFramePlacements(model, data)
                M = data.oMf[fid]
                R[k], p[k] = M.rotation, M.translation
                Jw[k] = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
            sq = np.sqrt(wq)
            so_r = so[rows]
            vecR = R.transpose(0, 2, 1).reshape(m, 9)
            r = np.concatenate(
                [
                    p - p_t[rows],
                    so_r[:, None] * (vecR - R_t[rows]),
                    sq[:, None] * (Q - q_ref[rows]),
                ],
                axis=1,
            )
            wx, wy, wz = Jw[:, 3], Jw[:, 4], Jw[:, 5]  # angular velocity columns (m, n)
            S = np.zeros((m, n, 3, 3))
            S[:, :, 0, 1], S[:, :, 0, 2], S[:, :, 1, 2] = -wz, wy, -wx
            S[:, :, 1, 0], S[:, :, 2, 0], S[:, :, 2, 1] = wz, -wy, wx
            # d vec_F(R)/dq_i = vec_F([ω_i]× R)
            dR = (S @ R[:, None]).transpose(0, 1, 3, 2).reshape(m, n, 9).transpose(0, 2, 1)
            J = np.concatenate(
                [Jw[:, :3], so_r[:, None, None] * dR, sq[:, None, None] * eye[None]], axis=1
            )
            return r, J

        return evaluate


class CasadiIK(_LevenbergMarquardtIK):
    """Box-constrained Levenberg–Marquardt with CasADi-generated residual and Jacobian."""

    id = "casadi-lm"

    def __init__(self, **kw: Any) -> None:
        super().__init__(**kw)
        self._functions: dict[tuple[int, str], ca.Function] = {}

    def residual_function(self, robot: Robot, frame: str) -> ca.Function:
        """``(q, p*, R*, w_p, w_o, w_q, q_ref) -> (r, J)``, built once per robot frame."""
        key = (id(robot), frame)
        if key not in self._functions:
            kin = CasadiKinematics.from_pinocchio(robot.arm_model)
            q = kin.q
            p_t, R_t = ca.SX.sym("p_t", 3), ca.SX.sym("R_t", 3, 3)
            wp, wo, wq = ca.SX.sym("wp"), ca.SX.sym("wo"), ca.SX.sym("wq")
            q_ref = ca.SX.sym("q_ref", kin.nq)
            R, p = kin.frame_pose(frame, q)
            # chordal orientation error ‖R - R*‖_F = 2√2 sin(θ/2): monotonic on [0, π], so
            # no spurious minimum at θ = π (which the sin θ "vee" error has)
            e_o = ca.reshape(R - R_t, 9, 1)
            r = ca.vertcat(ca.sqrt(wp) * (p - p_t), ca.sqrt(wo) * e_o, ca.sqrt(wq) * (q - q_ref))
            self._functions[key] = ca.Function(
                f"ik_res_{frame}", [q, p_t, R_t, wp, wo, wq, q_ref], [r, ca.jacobian(r, q)]
            )
        return self._functions[key]

    def residuals(
        self, specs: Sequence[_IKSpec]
    ) -> Callable[[NDArray, NDArray, NDArray], tuple[NDArray, NDArray]]:
        f = self.residual_function(specs[0].robot, specs[0].task.frame)

        def evaluate(rows: NDArray, Q: NDArray, wq: NDArray) -> tuple[NDArray, NDArray]:
            rs, Js = [], []
            for i, q, w in zip(rows, Q, wq, strict=True):
                spec = specs[i]
                T = spec.task.T_target
                r, J = f(q, T[:3, 3], T[:3, :3], 1.0, spec.task.orientation_weight, w, spec.q_ref)
                rs.append(np.asarray(r).ravel())
                Js.append(np.asarray(J))
            return np.array(rs), np.array(Js)

        return evaluate


class IpoptIK(_IKBase):
    """IPOPT: minimise posture subject to the pose equalities and joint bounds."""

    id = "casadi-ipopt"

    def __init__(self, **kw: Any) -> None:
        super().__init__(**kw)
        self._solvers: dict[tuple[int, str], ca.Function] = {}

    def _nlp(self, robot: Robot, frame: str) -> ca.Function:
        key = (id(robot), frame)
        if key not in self._solvers:
            kin = CasadiKinematics.from_pinocchio(robot.arm_model)
            q = kin.q
            P = ca.SX.sym("P", 3 + 9 + kin.nq + 1)
            p_t, R_t = P[:3], ca.reshape(P[3:12], 3, 3)
            q_ref, wq = P[12 : 12 + kin.nq], P[-1]
            R, p = kin.frame_pose(frame, q)
            M = ca.mtimes(R_t.T, R)
            e_o = 0.5 * ca.vertcat(M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1])
            # sin θ = 0 also at θ = π: keep cos θ >= 0 to exclude that branch
            g = ca.vertcat(p - p_t, e_o, ca.trace(M) - 1.0)
            nlp = {"x": q, "p": P, "f": wq * ca.sumsqr(q - q_ref), "g": g}
            opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-10}
            self._solvers[key] = ca.nlpsol(f"ik_ipopt_{frame}", "ipopt", nlp, opts)
        return self._solvers[key]

    def _from_seed(self, spec: _IKSpec, q0: NDArray) -> tuple[NDArray, int]:
        solver = self._nlp(spec.robot, spec.task.frame)
        T = spec.task.T_target
        P = np.concatenate(
            [T[:3, 3], T[:3, :3].ravel(order="F"), spec.q_ref, [max(spec.posture_weight, 1e-8)]]
        )
        lbg = np.zeros(7)
        ubg = np.array([0.0] * 6 + [np.inf])
        sol = solver(x0=q0, p=P, lbx=spec.lower, ubx=spec.upper, lbg=lbg, ubg=ubg)
        its = int(solver.stats().get("iter_count", 0))
        return np.clip(np.asarray(sol["x"]).ravel(), spec.lower, spec.upper), its


class DampedLeastSquaresIK(_IKBase):
    """Pinocchio CLIK: ``v = -Jᵀ (J Jᵀ + λ I)⁻¹ e`` on ``log6`` of the frame error."""

    id = "pinocchio-dls"

    def __init__(
        self, max_iterations: int = 1000, damping: float = 1e-6, dt: float = 0.1, **kw: Any
    ) -> None:
        super().__init__(**kw)
        self.max_iterations = max_iterations
        self.damping = damping
        self.dt = dt

    def _from_seed(self, spec: _IKSpec, q0: NDArray) -> tuple[NDArray, int]:
        model = spec.robot.arm_model
        data = model.createData()
        fid = model.getFrameId(spec.task.frame)
        target = pin.SE3(spec.task.T_target[:3, :3], spec.task.T_target[:3, 3])
        q = q0.copy()
        its = 0
        while its < self.max_iterations:
            its += 1
            pin.framesForwardKinematics(model, data, q)
            iMd = data.oMf[fid].actInv(target)
            err = pin.log6(iMd).vector
            if (
                np.linalg.norm(err[:3]) < 0.2 * self.position_tol_m
                and np.linalg.norm(err[3:]) < 0.2 * self.orientation_tol_rad
            ):
                break
            J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL)
            J = -pin.Jlog6(iMd.inverse()) @ J
            v = -J.T @ np.linalg.solve(J @ J.T + self.damping * np.eye(6), err)
            q = np.clip(pin.integrate(model, q, v * self.dt), spec.lower, spec.upper)
        return q, its


class PlacoIK(_IKBase):
    """placo's QP-based differential IK (task-space frame task), iterated to convergence.

    placo loads the robot's URDF itself (``package://`` resolved against the robot's
    package dirs). Robots whose TCP is not in the URDF (generic grippers) are driven by
    their mount frame with the fixed mount-to-TCP offset. The base pose is applied to the
    targets, since placo's model stands at the origin.
    """

    id = "placo"

    def __init__(self, max_iterations: int = 300, **kw: Any) -> None:
        super().__init__(**kw)
        self.max_iterations = max_iterations
        self._robots: dict[int, tuple[Any, Any, str, Mat4]] = {}

    def _placo(self, robot: Robot) -> tuple[Any, Any, str, Mat4]:
        key = id(robot)
        if key not in self._robots:
            import placo

            text = Path(robot.spec.urdf).read_text()
            for d in robot.spec.package_dirs:
                text = text.replace("package://", f"{d}/")
            wrapper = placo.RobotWrapper("", placo.Flags.ignore_collisions, text)
            solver = placo.KinematicsSolver(wrapper)
            solver.mask_fbase(True)
            solver.enable_joint_limits(True)
            solver.enable_velocity_limits(False)
            g = robot.spec.gripper
            frame = g.tcp_frame if g.kind == "urdf" else str(g.mount_frame)
            q = robot.rest_q
            T_frame_tcp = np.linalg.inv(robot.fk(q, frame)) @ robot.fk(q)
            self._robots[key] = (wrapper, solver, frame, T_frame_tcp)
        return self._robots[key]

    def _from_seed(self, spec: _IKSpec, q0: NDArray) -> tuple[NDArray, int]:
        robot = spec.robot
        wrapper, solver, frame, T_frame_tcp = self._placo(robot)
        T = np.linalg.inv(robot.T_world_base) @ spec.task.T_target @ np.linalg.inv(T_frame_tcp)
        for name, v in zip(robot.joint_names, q0, strict=True):
            wrapper.set_joint(name, float(v))
        wrapper.update_kinematics()
        task = solver.add_frame_task(frame, T)
        task.configure("target", "soft", 1.0, 1.0)
        its = 0
        try:
            while its < self.max_iterations:
                its += 1
                solver.solve(True)
                wrapper.update_kinematics()
                dp, dr = pose_error(wrapper.get_T_world_frame(frame), T)
                if dp < 0.2 * self.position_tol_m and dr < 0.2 * self.orientation_tol_rad:
                    break
        finally:
            solver.remove_task(task)
        q = np.array([wrapper.get_joint(n) for n in robot.joint_names])
        return np.clip(q, spec.lower, spec.upper), its


#: a computation that asks for IK solutions along the way: it yields
#: :class:`PoseRequest` s, is sent each one's :class:`Result` and returns its value
IKTask = Generator[PoseRequest, Result, _T]


def run_batched(ik: _IKBase, tasks: Sequence[IKTask[_T]]) -> list[_T]:
    """Run IK tasks side by side: each round, the requests of every task waiting for one
    go to :meth:`_IKBase.solve_poses` as one batch (in task order). Each task sees the
    results it would alone; their return values, in order."""
    values: list[Any] = [None] * len(tasks)
    waiting: dict[int, PoseRequest] = {}

    def advance(i: int, answer: Result | None) -> None:
        try:
            waiting[i] = tasks[i].send(answer)  # type: ignore[arg-type]
        except StopIteration as done:
            values[i] = done.value

    for i in range(len(tasks)):
        advance(i, None)
    while waiting:
        order = sorted(waiting)
        answers = ik.solve_poses([waiting.pop(i) for i in order])
        for i, answer in zip(order, answers, strict=True):
            advance(i, answer)
    return values


def run_now(ik: _IKBase, task: IKTask[_T]) -> _T:
    """One IK task's value (:func:`run_batched` of one)."""
    return run_batched(ik, [task])[0]


def solve_along(
    ik: _IKBase,
    robot: Robot,
    targets: Sequence[Mat4],
    q_start: NDArray | None = None,
    max_step_rad: float = 0.3,
    refine: int = 0,
) -> tuple[list[NDArray] | None, int]:
    """IK at each waypoint, seeded from the previous solution, joint motion bounded per step.

    With ``refine`` = k, a waypoint out of one step's reach from the last is approached
    through 2, 4, … 2^k evenly spaced poses between them (first that works): a steep but
    continuous stretch (an elbow folding near its limit needs more joint motion per
    metre) then passes, while a branch flip, whose jump does not shrink with the step,
    still fails. The intermediate solutions are returned in order among the waypoints'.

    Returns (joint vectors, -1) or (None, index of the first waypoint without a solution).
    """

    def track(q_prev: NDArray, T: Mat4) -> NDArray | None:
        res = ik.solve_pose(
            robot, T, initial_guesses=[q_prev], q_prev=q_prev, max_step=max_step_rad
        )
        return res.solution if res.success else None

    qs: list[NDArray] = []
    q_prev = q_start
    T_prev = None if q_start is None else robot.fk(q_start)
    for i, T in enumerate(targets):
        if q_prev is None:
            res = ik.solve_pose(robot, T)
            if not res.success:
                return None, i
            q_prev = res.solution
            qs.append(q_prev)
            T_prev = T
            continue
        # one step to the waypoint, else 2, 4, … 2^refine sub-steps
        for k in range(refine + 1):
            n, q, steps = 2**k, q_prev, []
            for T_j in [*interpolate_poses(T_prev, T, np.arange(1, n) / n), T]:
                q = track(q, T_j)
                if q is None:
                    break
                steps.append(q)
            if q is not None:
                break
        else:
            return None, i
        qs.extend(steps)
        q_prev, T_prev = steps[-1], T
    return qs, -1
