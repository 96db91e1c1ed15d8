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
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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
        t0 = time.perf_counter()
        iterations = 0
        best: tuple[float, NDArray] | None = None
        tried = 0
        guesses = _initial_guesses(spec, initial_guesses, self.random_starts, self.seed, only_given)
        for k, q0 in enumerate(guesses):
            tried += 1
            q, its = self._from_seed(spec, q0)
            iterations += its
            dp, dr = spec.task.errors(q)
            if dp <= self.position_tol_m and dr <= self.orientation_tol_rad:
                return self._result(Status.OPTIMAL, q, spec, t0, iterations, tried, k)
            score = dp + 0.1 * dr
            if best is None or score < best[0]:
                best = (score, q)
        assert best is not None
        return self._result(Status.INFEASIBLE, best[1], spec, t0, iterations, tried, None)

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
        raise NotImplementedError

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
        problem = ik_problem(robot, T_target, q_prev=q_prev, max_step=max_step)
        tracking = q_prev is not None and max_step is not None and bool(initial_guesses)
        return self.solve(problem, initial_guesses=initial_guesses, only_given=tracking)


class _LevenbergMarquardtIK(_IKBase):
    """Box-constrained Levenberg–Marquardt on the stacked residual
    ``[√w_p (p - p*); √w_o vec(R - R*); √w_q (q - q_ref)]``; subclasses give the residual
    and its Jacobian."""

    def __init__(self, max_iterations: int = 60, **kw: Any) -> None:
        super().__init__(**kw)
        self.max_iterations = max_iterations

    def residual(self, spec: _IKSpec) -> Callable[[NDArray, float], tuple[NDArray, NDArray]]:
        """``(q, w_q) -> (r, J)`` for the program's target and weights."""
        raise NotImplementedError

    @staticmethod
    def _step(J: NDArray, r: NDArray, lam: float, q: NDArray, spec: _IKSpec) -> NDArray:
        """Damped Gauss-Newton step with joints at a bound that would leave it frozen
        (projected LM), scaled to at most 0.5 rad."""
        n = len(q)
        A = J.T @ J
        A[np.diag_indices(n)] += lam
        g = J.T @ r
        step = -np.linalg.solve(A, g)
        at_lo, at_hi = q <= spec.lower + 1e-12, q >= spec.upper - 1e-12
        out = (at_lo & (step < 0)) | (at_hi & (step > 0))
        if out.any():
            free = np.ones(n, bool)
            for _ in range(n):
                free &= ~out
                if not free.any():
                    return np.zeros(n)
                step = np.zeros(n)
                step[free] = -np.linalg.solve(A[np.ix_(free, free)], g[free])
                out = (at_lo & (step < 0)) | (at_hi & (step > 0))
                if not out.any():
                    break
        norm = float(np.linalg.norm(step))
        return step * (0.5 / norm) if norm > 0.5 else step

    def _from_seed(self, spec: _IKSpec, q0: NDArray) -> tuple[NDArray, int]:
        eval_at = self.residual(spec)
        wo = spec.task.orientation_weight
        q = q0.copy()
        lam = 1e-2
        # the posture only regularises (it must not compete with the task): tiny weight,
        # and none at all for the final convergence
        wq = min(spec.posture_weight, 1e-6)
        r, J = eval_at(q, wq)
        cost = float(r @ r)
        its = 0
        while its < self.max_iterations:
            its += 1
            task = r[:12]
            if np.linalg.norm(task[:3]) < 0.2 * self.position_tol_m and np.linalg.norm(
                task[3:12]
            ) < 0.2 * self.orientation_tol_rad * np.sqrt(2 * wo):
                break
            if wq and float(task @ task) < 1e-6:
                wq = 0.0  # close to the target: converge on the task alone
                r, J = eval_at(q, wq)
                cost = float(r @ r)
            step = self._step(J, r, lam, q, spec)
            q_try = np.clip(q + step, spec.lower, spec.upper)
            r_try, J_try = eval_at(q_try, wq)
            cost_try = float(r_try @ r_try)
            if cost_try < cost:
                q, r, J, cost = q_try, r_try, J_try, cost_try
                lam = max(lam * 0.3, 1e-7)
            else:
                lam *= 10.0
                if lam > 1e8:
                    break
        return q, its


class PinocchioIK(_LevenbergMarquardtIK):
    """The LM of :class:`CasadiIK` with the residual's Jacobian from Pinocchio's frame
    Jacobian (``dR/dq_i = [ω_i]× R``), about 30x cheaper per evaluation than a CasADi
    function call from Python (8 µs against 240 µs on the Panda); the default of the
    grasp and motion stages."""

    id = "pinocchio-lm"

    def residual(self, spec: _IKSpec) -> Callable[[NDArray, float], tuple[NDArray, NDArray]]:
        robot = spec.robot
        model, data = robot.arm_model, robot.arm_model.createData()
        fid = robot.frame_id(spec.task.frame)
        T = spec.task.T_target
        p_t, R_t = T[:3, 3], T[:3, :3]
        sp, so = 1.0, float(np.sqrt(spec.task.orientation_weight))
        q_ref, n = spec.q_ref, model.nq
        S, eye = np.zeros((n, 3, 3)), np.eye(n)

        def eval_at(q: NDArray, wq: float) -> tuple[NDArray, NDArray]:
            pin.computeJointJacobians(model, data, q)
            pin.updateFramePlacements(model, data)
            M = data.oMf[fid]
            R, p = M.rotation, M.translation
            Jw = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
            sq = float(np.sqrt(wq))
            r = np.concatenate([sp * (p - p_t), so * (R - R_t).ravel(order="F"), sq * (q - q_ref)])
            wx, wy, wz = Jw[3], Jw[4], Jw[5]  # angular velocity columns
            S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -wz, wy, -wx
            S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = wz, -wy, wx
            # d vec_F(R)/dq_i = vec_F([ω_i]× R)
            dR = (S @ R).transpose(0, 2, 1).reshape(n, 9).T
            J = np.vstack([sp * Jw[:3], so * dR, sq * eye])
            return r, J

        return eval_at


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

    def residual(self, spec: _IKSpec) -> Callable[[NDArray, float], tuple[NDArray, NDArray]]:
        f = self.residual_function(spec.robot, spec.task.frame)
        T = spec.task.T_target
        wo = spec.task.orientation_weight

        def eval_at(q: NDArray, wq: float) -> tuple[NDArray, NDArray]:
            r, J = f(q, T[:3, 3], T[:3, :3], 1.0, wo, wq, spec.q_ref)
            return np.asarray(r).ravel(), np.asarray(J)

        return eval_at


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
