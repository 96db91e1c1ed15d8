"""Gravity stability: cases with hand-computed answers, and the C_prec plug-in."""

import numpy as np
import pytest
import trimesh

from assemblyopt.assembly import Assembly
from assemblyopt.formulations.stability import (
    StabilityConstraint,
    StabilityData,
    farthest_point_indices,
    support_points,
)
from assemblyopt.formulations.steps import SequencePlan
from assemblyopt.geometry import make_pose, rot_y
from assemblyopt.solvers.stability import StabilitySolver


def _box(lo, hi):
    lo, hi = np.asarray(lo, float) * 1e-3, np.asarray(hi, float) * 1e-3
    return trimesh.creation.box(extents=hi - lo, transform=make_pose(translation=(lo + hi) / 2))


def _solver(meshes, **kw):
    asm = Assembly.from_meshes("case", meshes, source="test")
    return StabilitySolver(StabilityData.from_assembly(asm), **kw), asm


def _slope(theta_deg):
    th = np.radians(theta_deg)
    L, W = 0.15, 0.06
    h = L * np.tan(th)
    verts = [(x, y, z) for y in (-W / 2, W / 2) for x, z in ((0, 0), (L, 0), (0, h))]
    ramp = trimesh.convex.convex_hull(np.array(verts))
    x0 = 0.075
    T = make_pose(rot_y(th), (x0, 0.0, (L - x0) * np.tan(th)))  # z' = slope normal
    block = trimesh.creation.box(
        extents=(0.02, 0.02, 0.02), transform=T @ make_pose(translation=(0, 0, 0.01))
    )
    return {"ramp": ramp, "block": block}


def test_block_on_table_stands_without_friction():
    solver, _ = _solver({"block": _box((-10, -10, 0), (10, 10, 20))})
    v = solver.check({"block"}, margin=True)
    assert v.stable and v.min_friction == 0.0 and v.margin == pytest.approx(0.5)


@pytest.mark.parametrize(("theta", "stable"), [(20.0, True), (35.0, False)])
def test_block_on_a_slope_needs_friction_tan_theta(theta, stable):
    solver, asm = _solver(_slope(theta), friction=0.5)
    assert asm.contacts.between("ramp", "block") is not None
    v = solver.check({"ramp", "block"}, margin=True)
    assert v.stable is stable
    assert v.min_friction == pytest.approx(np.tan(np.radians(theta)), abs=3e-3)
    # the ramp alone stands; holding the block makes it stand at any slope
    assert solver.check({"ramp"}).stable
    assert solver.check({"ramp", "block"}, held="block").stable


def test_beam_on_two_posts_stands_and_cantilever_does_not():
    posts = {
        "post_a": _box((-70, -10, 0), (-50, 10, 40)),
        "post_b": _box((50, -10, 0), (70, 10, 40)),
    }
    bridge = {**posts, "beam": _box((-75, -10, 40), (75, 10, 50))}
    solver, _ = _solver(bridge)
    v = solver.check({"post_a", "post_b", "beam"}, margin=True)
    assert v.stable and v.min_friction == 0.0
    # without post_b the beam's centre of mass (x=0) lies outside post_a's support
    v = solver.check({"post_a", "beam"}, margin=True)
    assert not v.stable and v.min_friction is None
    assert solver.check({"post_a", "beam"}, held="beam").stable
    assert not solver.check({"post_a", "beam"}, held="post_a").stable
    # a bounded grip (force at most 10 % of the weight) holds it only with enough torque:
    # the post then carries >= 90 % of the weight >= 50 mm from the centre of mass
    asm = Assembly.from_meshes("c", bridge, source="test")
    w = asm.part("beam").mass.mass_kg * 9.81
    data = StabilityData.from_assembly(asm)
    weak = StabilitySolver(data, grip_force_n=0.1 * w, grip_torque_nm=0.04 * w)
    strong = StabilitySolver(data, grip_force_n=0.1 * w, grip_torque_nm=0.07 * w)
    assert not weak.check({"post_a", "beam"}, held="beam").stable
    assert strong.check({"post_a", "beam"}, held="beam").stable


def test_pegs_in_holes_stand(peg_beam):
    solver = StabilitySolver(StabilityData.from_assembly(peg_beam))
    assert solver.check(set(peg_beam.part_ids)).stable
    assert solver.check({"post_left", "post_right", "beam"}).stable
    assert not solver.check({"beam"}).stable  # the beam alone is not on the table
    needs = solver.holding_needs(["post_left", "post_right", "beam", "peg_left", "peg_right"])
    assert all(n["stands_alone"] for n in needs)


def test_shelf_frame_holding_report(shelf_frame):
    solver = StabilitySolver(StabilityData.from_assembly(shelf_frame))
    order = ["base", "upright_left", "upright_right", "shelf", "pin_left", "pin_right", "top"]
    needs = solver.holding_needs(order)
    assert [n["stands_alone"] for n in needs] == [True] * 7
    # one upright in its pocket with nothing else: the tenon pocket keeps it up
    assert solver.check({"base", "upright_left"}).stable
    # a pin alone floats
    v = solver.check({"pin_left"})
    assert not v.stable
    assert solver.check({"pin_left"}, held="pin_left").stable


def test_cached_and_reused_problems(shelf_frame):
    solver = StabilitySolver(StabilityData.from_assembly(shelf_frame))
    present = frozenset(shelf_frame.part_ids)
    first = solver.check(present)
    n = solver.solves
    assert solver.check(present) is first and solver.solves == n  # verdict cache
    solver.check(present, margin=True)  # re-solves the same cvxpy problem with new mu
    assert len(solver._programs) == 1


def test_c_prec_stability_term(shelf_frame):
    solver = StabilitySolver(StabilityData.from_assembly(shelf_frame))
    c = StabilityConstraint(solver)
    good = SequencePlan.of(
        ("base", "upright_left", "upright_right", "shelf", "pin_left", "pin_right", "top")
    )
    assert c.is_satisfied(good)
    bad = SequencePlan.of(("top", *[p for p in good.order if p != "top"]))
    # the top alone falls: found when the next part is on its way (the top unheld)
    assert c.explain(bad)[0].startswith("C_stab[step 1 (base) stands]")


def test_support_points_spread_over_a_patch():
    g = np.stack(np.meshgrid(np.linspace(0, 1, 11), np.linspace(0, 1, 11)), -1).reshape(-1, 2)
    P = np.column_stack([g, np.zeros(len(g))])
    N = np.tile([0.0, 0.0, 1.0], (len(P), 1))
    Q, n = support_points(P, N, k=4)
    corners = {(0.0, 0.0), (0.0, 1.0), (1.0, 0.0), (1.0, 1.0)}
    assert {tuple(q[:2]) for q in Q} == corners and np.allclose(n, [0, 0, 1])
    assert len(farthest_point_indices(P, 200)) == len(P)


def _sliding_margin(mu, theta=0.0):
    """A block on a plane tilted by theta, pushed in the worst direction (in the plane
    of the slope's normal and its fall line): (mu cos(theta) - sin(theta)) / sqrt(1 + mu^2)."""
    return (mu * np.cos(theta) - np.sin(theta)) / np.sqrt(1 + mu**2)


def test_disturbance_margin_of_a_block_sliding_on_the_table():
    solver, _ = _solver({"block": _box((-10, -10, 0), (10, 10, 20))}, friction=0.5)
    m = solver.disturbance_margin({"block"})
    assert m.stands and m.fraction == pytest.approx(_sliding_margin(0.5), rel=0.01)
    assert m.direction[2] > 0  # lifting while pushing sideways is the worst


def test_disturbance_margin_of_a_tall_block_that_tips():
    """Tipping before sliding: w / sqrt(w^2 + h^2) with half-width w = 10 mm and the centre
    of mass h = 50 mm high."""
    solver, _ = _solver({"block": _box((-10, -10, 0), (10, 10, 100))}, friction=0.5)
    m = solver.disturbance_margin({"block"})
    assert m.fraction == pytest.approx(10 / np.hypot(10, 50), rel=0.03)
    assert m.fraction < _sliding_margin(0.5)


def test_disturbance_margin_on_a_held_slope():
    """The block on a 10° ramp the other arm holds (fixed): it slides first."""
    solver, _ = _solver(_slope(10.0), friction=0.5)
    m = solver.disturbance_margin({"ramp", "block"}, held="ramp")
    assert m.fraction == pytest.approx(_sliding_margin(0.5, np.radians(10.0)), rel=0.02)
    # a steeper ramp than friction allows: it does not stand, there is no margin
    steep, _ = _solver(_slope(35.0), friction=0.5)
    assert not steep.disturbance_margin({"ramp", "block"}, held="ramp").stands
    # nothing free to move
    assert solver.disturbance_margin({"block"}, held="block").fraction is None


def test_stability_report_is_the_same_over_two_processes(shelf_frame):
    """The plan's stability report (each step's state with and without its hold) computed
    over two processes equals the one computed in this one, margin for margin."""
    from assemblyopt.pipeline.stages import stability_report

    order = ["base", "upright_left", "upright_right", "shelf"]
    steps = [{"part": p, "held": "upright_left" if k >= 1 else None} for k, p in enumerate(order)]
    one = stability_report(shelf_frame, steps)
    two = stability_report(shelf_frame, steps, jobs=2)
    assert one == two
    assert [e["step"] for e in one["steps"]] == [0, 1, 2, 3]
    assert any(e["with_hold"] != e["without_hold"] for e in one["steps"])


def test_a_state_that_stands_unheld_stands_with_any_hold(shelf_frame):
    """check() answers a held state from the unheld one where that stands (a fixed part
    only adds support): the same verdicts as solving each held program, on every prefix of
    an order with every hold."""
    solver = StabilitySolver(StabilityData.from_assembly(shelf_frame))
    direct = StabilitySolver(StabilityData.from_assembly(shelf_frame))
    good = ("base", "upright_left", "upright_right", "shelf", "pin_left", "pin_right", "top")
    bad = ("top", "pin_left", "shelf", "base")  # (the top alone falls)
    stands = []
    for order in (good, bad):
        for k in range(1, len(order) + 1):
            present = frozenset(order[:k])
            for held in sorted(present):
                by_program = direct._feasible(direct._program(present, held), direct.friction)[0]
                assert solver.check(present, held).stable == by_program, (present, held)
                stands.append(solver.check(present).stable)
    assert any(stands) and not all(stands) and solver.solves < direct.solves


@pytest.mark.parametrize("name", ["bundled:peg_beam", "bundled:shelf_frame"])
def test_the_validators_gravity_check_agrees_with_the_planners_program(name):
    """The validator's own stability test (its contact points and program, no planning
    code) and StabilitySolver give the same verdict on every subset of parts with every
    part or none held (shelf_frame: 575 states, some that fall)."""
    import itertools

    from assemblyopt.assembly import load_assembly
    from assemblyopt.validate import _Gravity

    asm = load_assembly(name)
    gravity = _Gravity(asm, np.array([0.0, 0.0, -9.81]))
    solver = StabilitySolver(StabilityData.from_assembly(asm), friction=0.5)
    parts, verdicts = sorted(asm.part_ids), []
    for k in range(1, len(parts) + 1):
        for present in map(frozenset, itertools.combinations(parts, k)):
            for held in (None, *sorted(present)):
                ours = gravity.stands(present, held, 0.5)
                assert ours == solver.check(present, held).stable, (sorted(present), held)
                verdicts.append(ours)
    assert any(verdicts) and not all(verdicts)
