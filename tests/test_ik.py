"""IK: success on reachable targets, agreement of two solvers, limits, continuity."""

import numpy as np
import pytest

from assemblyopt.formulations.base import Objective, Problem, Status
from assemblyopt.formulations.ik import FramePoseTask, JointLimits, ik_problem, pose_error
from assemblyopt.solvers.ik import (
    CasadiIK,
    DampedLeastSquaresIK,
    IpoptIK,
    PinocchioIK,
    PlacoIK,
    PoseRequest,
    solve_along,
)


def _targets(robot, n, seed=0):
    rng = np.random.default_rng(seed)
    lim = JointLimits(robot, 0.05)
    return [robot.fk(rng.uniform(lim.lower, lim.upper)) for _ in range(n)]


def test_casadi_ik_reaches_random_reachable_targets(any_workcell):
    robot = any_workcell.robot("assemble")
    ik = CasadiIK()
    results = [ik.solve_pose(robot, T) for T in _targets(robot, 25)]
    assert sum(r.success for r in results) >= 24
    for r, T in zip(results, _targets(robot, 25), strict=True):
        if r.success:
            dp, dr = pose_error(robot.fk(r.solution), T)
            assert dp <= 1e-4 and dr <= 1e-3
            assert JointLimits(robot, 0.02).is_satisfied(r.solution, tol=1e-9)


def test_ipopt_and_lm_agree_from_the_same_seed():
    """Non-redundant UR5: the solution near a seed is unique, so both give the same joints.
    Redundant Panda: both meet the pose; IPOPT, which minimises the posture cost, ends no
    farther from the rest pose than LM."""
    from assemblyopt.workcell import load_workcell

    rng = np.random.default_rng(3)
    for name in ("dual_ur5", "dual_panda"):
        robot = load_workcell(name).robot("hold")
        for _ in range(5):
            q_true = robot.rest_q + rng.normal(0, 0.3, robot.dof)
            T = robot.fk(q_true)
            seed = q_true + rng.normal(0, 0.05, robot.dof)
            a = CasadiIK(random_starts=0).solve_pose(robot, T, initial_guesses=[seed])
            b = IpoptIK(random_starts=0).solve_pose(robot, T, initial_guesses=[seed])
            assert a.success and b.success
            assert pose_error(robot.fk(a.solution), robot.fk(b.solution))[0] < 2e-4
            if robot.dof == 6:
                assert np.max(np.abs(a.solution - b.solution)) < 1e-3
            else:
                rest = robot.rest_q
                assert np.linalg.norm(b.solution - rest) <= np.linalg.norm(a.solution - rest) + 1e-6


def test_dls_baseline_and_unreachable_target(dual_panda):
    robot = dual_panda.robot("assemble")
    T = _targets(robot, 1, seed=5)[0]
    assert DampedLeastSquaresIK().solve_pose(robot, T).success
    far = T.copy()
    far[:3, 3] += [3.0, 0.0, 0.0]  # 3 m away: out of reach
    res = CasadiIK(random_starts=2).solve_pose(robot, far)
    assert res.status is Status.INFEASIBLE and res.solution is None
    assert res.values["position_error_m"] > 1.0


def test_joint_step_bounds_the_motion_along_a_path(dual_panda):
    robot = dual_panda.robot("assemble")
    q0 = robot.rest_q
    T0 = robot.fk(q0)
    path = []
    for k in range(10):
        T = T0.copy()
        T[:3, 3] += [0.0, 0.0, 0.005 * (k + 1)]  # 5 cm straight up
        path.append(T)
    qs, bad = solve_along(CasadiIK(), robot, path, q_start=q0, max_step_rad=0.05)
    assert bad == -1 and len(qs) == 10
    steps = np.abs(np.diff(np.vstack([q0, *qs]), axis=0))
    assert steps.max() <= 0.05 + 1e-9
    for q, T in zip(qs, path, strict=True):
        assert pose_error(robot.fk(q), T)[0] <= 1e-4


def test_unsupported_term_is_named(dual_panda):
    class Elbow(Objective):
        def evaluate(self, q):
            return float(q[3])

    robot = dual_panda.robot("assemble")
    problem = ik_problem(robot, robot.fk(robot.rest_q)) + Elbow("elbow_up")
    res = CasadiIK().solve(problem)
    assert res.status is Status.UNSUPPORTED and "elbow_up" in res.message
    assert "FramePoseTask" in CasadiIK().solve(Problem(Elbow("only"))).message


def test_user_terms_with_an_ik_capability_work_in_every_backend(dual_panda):
    """A term lowers itself: a user's bound on one joint (joint_bounds) is honoured by
    every IK backend, and a subclass of JointLimits that changes evaluate is refused."""
    from assemblyopt.formulations.base import Constraint

    robot = dual_panda.robot("assemble")

    class ElbowAbove(Constraint):  # q[3] >= -1.0
        def evaluate(self, q):
            return np.array([-1.0 - q[3]])

        def joint_bounds(self):
            lo = np.full(robot.dof, -np.inf)
            lo[3] = -1.0
            return lo, np.full(robot.dof, np.inf)

    q_goal = robot.rest_q.copy()
    q_goal[3] = -0.6
    T = robot.fk(q_goal)
    problem = ik_problem(robot, T) + ElbowAbove("elbow_above")
    for ik in (CasadiIK(), IpoptIK(), DampedLeastSquaresIK(), PlacoIK()):
        res = ik.solve(problem, initial_guesses=[robot.rest_q])
        assert res.success, ik.id
        assert problem.evaluate(res.solution).violations["elbow_above"] <= 1e-9

    class Stricter(JointLimits):
        def evaluate(self, q):
            return super().evaluate(q) + 0.1

    refused = CasadiIK().solve(ik_problem(robot, T) + Stricter(robot, name="stricter"))
    assert refused.status is Status.UNSUPPORTED and "stricter" in refused.message


def test_lm_residual_jacobian_matches_finite_differences():
    from assemblyopt.workcell import load_workcell

    robot = load_workcell("dual_ur5").robot("assemble")
    f = CasadiIK().residual_function(robot, robot.tcp_frame)
    T = robot.fk(robot.rest_q + 0.3)
    q = robot.rest_q
    args = (T[:3, 3], T[:3, :3], 1.0, 0.1, 1e-4, robot.rest_q)
    _, J = (np.asarray(v) for v in f(q, *args))
    h = 1e-6
    fd = np.column_stack(
        [
            (np.asarray(f(q + h * e, *args)[0]) - np.asarray(f(q - h * e, *args)[0])).ravel()
            / (2 * h)
            for e in np.eye(robot.dof)
        ]
    )
    assert np.allclose(fd, J, atol=1e-7)
    assert FramePoseTask(robot, T).evaluate(robot.rest_q + 0.3) == pytest.approx(0.0, abs=1e-20)


@pytest.mark.parametrize("name", ["dual_panda", "dual_ur5"])
def test_placo_backend_agrees_with_casadi(name):
    """Same interface, same targets: both reach them; on the 6-dof UR5 from the same seed
    they find the same joints."""
    from assemblyopt.workcell import load_workcell

    robot = load_workcell(name).robot("assemble")
    rng = np.random.default_rng(11)
    for _ in range(5):
        q_true = robot.rest_q + rng.normal(0, 0.3, robot.dof)
        T = robot.fk(q_true)
        seed = q_true + rng.normal(0, 0.03, robot.dof)
        a = CasadiIK(random_starts=0).solve_pose(robot, T, initial_guesses=[seed])
        b = PlacoIK(random_starts=2).solve_pose(robot, T, initial_guesses=[seed])
        assert a.success and b.success
        assert pose_error(robot.fk(b.solution), T)[0] <= 1e-4
        if robot.dof == 6 and b.stats["start_index"] == 0:
            assert np.max(np.abs(a.solution - b.solution)) < 1e-3


@pytest.mark.parametrize("name", ["dual_panda", "dual_ur5", "dual_xarm"])
def test_pinocchio_residual_equals_casadi_residual(name):
    """Two independent computations of the LM residual and its Jacobian: CasADi's
    symbolic differentiation of the transcribed model and Pinocchio's frame Jacobian
    (dR/dq_i = [w_i]x R); both then solve the same targets from the same seeds."""
    from assemblyopt.solvers.ik import _parse
    from assemblyopt.workcell import load_workcell

    robot = load_workcell(name).robot("assemble")
    rng = np.random.default_rng(5)
    T = robot.fk(robot.rest_q + 0.3)
    spec = _parse(ik_problem(robot, T, q_prev=robot.rest_q, max_step=0.4))
    a, b = CasadiIK().residuals([spec]), PinocchioIK().residuals([spec])
    rows = np.zeros(5, int)
    Q = robot.rest_q + rng.normal(0, 0.5, (5, robot.dof))
    for wq in (0.0, 1e-4):
        w = np.full(5, wq)
        (ra, Ja), (rb, Jb) = a(rows, Q, w), b(rows, Q, w)
        assert ra.shape == (5, 12 + robot.dof) and Ja.shape == (5, 12 + robot.dof, robot.dof)
        assert np.allclose(ra, rb, atol=1e-12)
        assert np.allclose(Ja, Jb, atol=1e-10)
    for _ in range(5):
        q_true = robot.rest_q + rng.normal(0, 0.3, robot.dof)
        seed = q_true + rng.normal(0, 0.03, robot.dof)
        T = robot.fk(q_true)
        ra = CasadiIK(random_starts=0).solve_pose(robot, T, initial_guesses=[seed])
        rb = PinocchioIK(random_starts=0).solve_pose(robot, T, initial_guesses=[seed])
        assert ra.success and rb.success
        assert np.max(np.abs(ra.solution - rb.solution)) < 1e-6


def test_tracking_tries_only_the_previous_solution(dual_panda):
    """Along a path (q_prev and a joint step given) the solver starts from the given guess
    alone; without a step bound the rest pose and random starts follow it."""
    robot = dual_panda.robot("assemble")
    far = robot.fk(robot.rest_q + 0.8)
    ik = PinocchioIK(random_starts=3)
    tracked = ik.solve_pose(
        robot, far, initial_guesses=[robot.rest_q], q_prev=robot.rest_q, max_step=0.05
    )
    assert not tracked.success and tracked.stats["starts_tried"] == 1
    # out of reach, but inside the reach ball (no arm configuration gets there)
    centre, radius = robot.reach_ball()
    unreachable = far.copy()
    unreachable[:3, 3] = centre + np.array([0.0, -1.0, 0.0]) * (radius - 0.05)
    cold = ik.solve_pose(robot, unreachable, initial_guesses=[robot.rest_q])
    assert not cold.success and cold.stats["starts_tried"] == 1 + 1 + 3  # given, rest, random
    # beyond the ball: failed at once, with no start tried
    unreachable[:3, 3] = centre + np.array([0.0, -1.0, 0.0]) * (radius + 0.5)
    out = ik.solve_pose(robot, unreachable, initial_guesses=[robot.rest_q])
    assert not out.success and out.stats["starts_tried"] == 0 and "beyond reach" in out.message


@pytest.mark.parametrize("workcell", ["dual_panda", "dual_ur5", "dual_xarm"])
def test_the_reach_ball_holds_every_sampled_tcp(workcell):
    """No configuration (20,000 random ones, FK by Pinocchio) takes the TCP out of the
    ball; the ball is not loose by more than the chain's offsets (within 40 % of the
    farthest sample)."""
    from assemblyopt.workcell import load_workcell

    robot = load_workcell(workcell).robot("assemble")
    centre, radius = robot.reach_ball()
    rng = np.random.default_rng(0)
    Q = np.array([robot.random_q(rng) for _ in range(20_000)])
    far = np.linalg.norm(robot.fk_many(Q)[:, :3, 3] - centre, axis=1).max()
    assert far <= radius + 1e-9
    assert radius < 1.4 * far


def test_a_step_out_of_reach_is_refined_and_a_jump_still_fails(dual_panda):
    """Waypoints 2 cm apart with a 0.05 rad joint bound: one step cannot reach the next,
    2-8 sub-steps can (each within the bound, on the straight line); a 30 cm jump stays
    out of reach at any refinement."""
    robot = dual_panda.robot("assemble")
    ik = PinocchioIK()
    q0 = robot.rest_q
    T0 = robot.fk(q0)
    path = []
    for k in range(4):
        T = T0.copy()
        T[:3, 3] += [0.0, 0.0, 0.02 * (k + 1)]
        path.append(T)
    qs, bad = solve_along(ik, robot, path, q_start=q0, max_step_rad=0.05)
    assert qs is None and bad == 0
    qs, bad = solve_along(ik, robot, path, q_start=q0, max_step_rad=0.05, refine=3)
    assert bad == -1 and len(qs) > len(path)
    assert np.abs(np.diff(np.vstack([q0, *qs]), axis=0)).max() <= 0.05 + 1e-9
    tcp = np.array([robot.fk(q)[:3, 3] for q in qs])
    assert np.allclose(tcp[:, :2], T0[:2, 3], atol=1e-4)  # on the vertical line
    assert np.all(np.diff(tcp[:, 2]) > 0)  # in order
    hits = [min(pose_error(robot.fk(q), T)[0] for q in qs) for T in path]
    assert max(hits) <= 1e-4  # every waypoint is among the solutions
    far = T0.copy()
    far[:3, 3] += [0.3, 0.0, 0.0]
    assert solve_along(ik, robot, [far], q_start=q0, max_step_rad=0.05, refine=3) == (None, 0)


@pytest.mark.parametrize("solver", [PinocchioIK, CasadiIK])
def test_a_batch_of_poses_gives_each_request_its_own_result(dual_panda, solver):
    """solve_poses on a mixed batch (both arms, cold starts, tracking steps, targets out
    of reach, joints pressed against their limits) returns what each request gets alone:
    the same verdict, seeds tried and joints."""
    rng = np.random.default_rng(2)
    requests = []
    for role in ("assemble", "hold"):
        robot = dual_panda.robot(role)
        lim = JointLimits(robot, 0.0)
        for k in range(6):
            q = rng.uniform(lim.lower, lim.upper)
            if k % 3 == 0:
                q[[1, 3]] = lim.upper[[1, 3]]  # at the bounds: the projected step
            T = robot.fk(q)
            if k == 4:
                T[:3, 3] += 3.0  # out of reach: every seed is tried
            requests.append(PoseRequest(robot, T))
            q_prev = q + rng.normal(0, 0.05, robot.dof)
            requests.append(PoseRequest(robot, T, [q_prev], q_prev, 0.3))
    ik = solver(random_starts=2)
    batch = ik.solve_poses(requests)
    alone = [ik.solve_poses([r])[0] for r in requests]
    assert sum(r.success for r in alone) >= 12 and sum(not r.success for r in alone) >= 2
    for b, a in zip(batch, alone, strict=True):
        assert b.status is a.status
        assert b.stats["starts_tried"] == a.stats["starts_tried"]
        assert b.stats["iterations"] == a.stats["iterations"]
        assert np.allclose(b.stats["closest_q"], a.stats["closest_q"], atol=1e-12, rtol=0)
