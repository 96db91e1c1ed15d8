"""The stages of a plan, each a function from the output folder (and what is already in
memory) to its files, written atomically.

Every stage function takes the assembly and workcell when the caller has them in memory
(one ``plan`` run loads them once) and otherwise reads them from the records of the
earlier stages' files (a stage command resumed from disk).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from assemblyopt import __version__
from assemblyopt.assembly import Assembly
from assemblyopt.errors import ConfigError
from assemblyopt.formulations.sequence import (
    MAX_ASSEMBLING_GRASPS,
    MAX_HOLDING_GRASPS,
    PRE_PLACED,
    InfeasibleSequence,
    SequenceData,
    sequence_problem,
)
from assemblyopt.formulations.stability import (
    DEFAULT_FRICTION,
    DisturbanceMargin,
    StabilityData,
)
from assemblyopt.geometry import make_pose, pose_from_json, pose_to_json
from assemblyopt.io import write_bytes_atomic, write_json_atomic
from assemblyopt.parallel import fork_map
from assemblyopt.pipeline.records import (
    assembling_grasps,
    assembly_of,
    assembly_record,
    read_stages,
    without_wall_clock,
    workcell_name_of,
    workcell_record,
)
from assemblyopt.plan import PLAN_FORMAT
from assemblyopt.precedence import PrecedenceGraph
from assemblyopt.report.charts import fixture_layout_png, precedence_graph_png
from assemblyopt.solvers.arm_motions import MotionConfig
from assemblyopt.solvers.disassembly import DisassemblyConfig
from assemblyopt.solvers.fixture import FixtureConfig, FixtureResult, StepArms, design_fixture
from assemblyopt.solvers.grasps import GraspConfig, GraspResult, plan_grasps
from assemblyopt.solvers.plan import (
    MotionPlanner,
    StepInput,
    SwitchSupport,
    culprit_role,
    role_grasps,
    steps_from_stages,
)
from assemblyopt.solvers.precedence import plan_precedence
from assemblyopt.solvers.schedule import ScheduleConfig, concurrent_schedule
from assemblyopt.solvers.sequence import SOLVERS, infeasible_error
from assemblyopt.solvers.stability import StabilitySolver
from assemblyopt.workcell import Workcell, load_workcell

Progress = Callable[[str], None]


@dataclass(frozen=True)
class SequenceConfig:
    """The sequence stage: which solver, how many grasps per part it may choose from, and
    the friction of the gravity-stability constraint (every state the sequence passes
    through stands; 0: no such constraint)."""

    solver: str = "dp"
    max_assembling: int = MAX_ASSEMBLING_GRASPS
    max_holding: int = MAX_HOLDING_GRASPS
    stability_friction: float = DEFAULT_FRICTION
    #: a part set in place on the table before the robots start (None: see ``auto_base``)
    fixed_base: str | None = None
    #: without ``fixed_base``, pre-place the parts that must be first and that no grasp
    #: can place (resting on the table, nothing assembled before them, no assembling grasp)
    auto_base: bool = True


@dataclass(frozen=True)
class PlanConfig:
    """Every stage's settings; :meth:`seeded` routes one seed to every stage."""

    disassembly: DisassemblyConfig = field(default_factory=DisassemblyConfig)
    #: friction of the precedence stage's holding report (0: no report)
    report_friction: float = DEFAULT_FRICTION
    grasps: GraspConfig = field(default_factory=GraspConfig)
    sequence: SequenceConfig = field(default_factory=SequenceConfig)
    fixture: FixtureConfig = field(default_factory=FixtureConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    #: re-plans (of the fixture, or of the sequence and the fixture) when a motion fails
    max_feedback_attempts: int = 10
    #: other pickup yaws tried for a part and grasp before that grasp is given up
    max_pickup_changes: int = 2
    #: resting orientations of the assembly tried in turn until one plans (1: as given)
    orientations: int = 4
    #: where no sequence exists with the arms' roles fixed, plan the grasps of both role
    #: assignments and let the sequence choose per step (as ``GraspConfig.swap_roles``),
    #: before another orientation is tried (both arms must carry the same gripper)
    free_roles_when_stuck: bool = True

    @classmethod
    def seeded(cls, seed: int) -> PlanConfig:
        return cls(
            disassembly=DisassemblyConfig(seed=seed),
            grasps=GraspConfig(seed=seed),
            fixture=FixtureConfig(seed=seed),
            motion=MotionConfig(seed=seed),
        )


def _stage_assembly(record: dict[str, Any], assembly: Assembly | None) -> Assembly:
    return assembly or assembly_of(record)


# --- precedence --------------------------------------------------------------------------


def precedence_stage(
    asm: Assembly,
    out: Path,
    config: DisassemblyConfig | None = None,
    jobs: int = 1,
    friction: float = DEFAULT_FRICTION,
    progress: Progress | None = None,
) -> tuple[PrecedenceGraph, dict[str, Any]]:
    """Plan precedence (and the holding report) and write precedence.json / .png."""
    config = config or DisassemblyConfig()
    graph = plan_precedence(asm, config, jobs=jobs, progress=progress)
    data: dict[str, Any] = {
        "created_by": __version__,
        "assembly": assembly_record(asm),
        "config": dict(config.__dict__),
        **graph.to_json(contacts=asm.contacts.to_json()),
    }
    if friction > 0:
        order = [p for tier in reversed(graph.tiers) for p in tier]
        solver = StabilitySolver(StabilityData.from_assembly(asm), friction=friction)
        data["stability"] = {
            "friction": friction,
            "order": order,
            "steps": solver.holding_needs(order),
        }
    write_json_atomic(out / "precedence.json", data)
    write_bytes_atomic(
        out / "precedence.png", precedence_graph_png(graph, f"{asm.name}: precedence")
    )
    return graph, data


def load_or_plan_precedence(
    asm: Assembly, out: Path, jobs: int = 1, progress: Progress | None = None
) -> tuple[PrecedenceGraph, bool]:
    """precedence.json from ``out`` if it was made for this assembly, else plan it.

    Returns (graph, reused).
    """
    path = out / "precedence.json"
    if path.is_file():
        try:
            data = json.loads(path.read_text())
            record = data.get("assembly", {})
            if record.get("source") == asm.source and record.get("unit_scale") == asm.unit_scale:
                return PrecedenceGraph.from_json(data), True
        except (json.JSONDecodeError, KeyError, ValueError):
            pass
        if progress:
            progress(f"{path} is for another assembly or unreadable; planning precedence again")
    graph, _ = precedence_stage(asm, out, jobs=jobs, progress=progress)
    return graph, False


# --- grasps ------------------------------------------------------------------------------


def grasps_stage(
    asm: Assembly,
    workcell: Workcell,
    graph: PrecedenceGraph,
    out: Path,
    config: GraspConfig | None = None,
    jobs: int = 1,
    progress: Progress | None = None,
) -> tuple[GraspResult, dict[str, Any]]:
    """Grasp generation and filtering; writes grasps.json. With ``config.swap_roles``, the
    same again with the arms' roles exchanged, under its ``swapped`` key (the same fields
    as the top level's parts, pairs and stats)."""
    config = config or GraspConfig()
    grippers = workcell.gripper_names
    if config.swap_roles and len(grippers) > 1:
        raise ConfigError(
            f"the arms' roles can swap only when both carry the same gripper (the pickup "
            f"fixture's pockets are cut for one); this workcell has {sorted(grippers)}.",
            "Plan with fixed roles (no --swap-roles), or give both arms the same gripper.",
        )
    result = plan_grasps(asm, workcell, graph, config, jobs=jobs, progress=progress)
    data = {
        "format": "assemblyopt.grasps/1",
        "created_by": __version__,
        "assembly": assembly_record(asm),
        "workcell": workcell.summary(),
        "config": dict(config.__dict__),
        **result.to_json(),
    }
    if config.swap_roles:
        say = progress or (lambda _m: None)
        say("grasps with the arms' roles exchanged (the holding arm inserting)")
        swapped = plan_grasps(asm, workcell.swapped(), graph, config, jobs=jobs, progress=progress)
        data["swapped"] = swapped.to_json()
    write_json_atomic(out / "grasps.json", data)
    return result, data


# --- sequence ----------------------------------------------------------------------------


def sequence_stage(
    out: Path,
    config: SequenceConfig | None = None,
    exclude: Sequence[tuple[str, str, int]] = (),
    assembly: Assembly | None = None,
) -> tuple[Any, Any, dict[str, Any]]:
    """Read precedence.json and grasps.json from ``out``; solve; write sequence.json.

    ``exclude`` lists grasps, as (role, part, grasp id), to leave out of the search (the
    motion stage names them when it cannot execute them). Returns (problem, result, data
    written).
    """
    config = config or SequenceConfig()
    if config.solver not in SOLVERS:
        raise ConfigError(f"unknown solver {config.solver!r}.", f"Use one of {', '.join(SOLVERS)}.")
    stages = read_stages(out, ("precedence", "grasps"))
    grasps = stages["grasps"]
    for culprit, part, gid in exclude:
        role, swapped = culprit_role(culprit)
        key = "assembling" if role == "assemble" else "holding"
        entry = role_grasps(grasps, swapped)["parts"][part]
        entry[key] = [f for f in entry[key] if f["grasp"] != gid]
    graph = PrecedenceGraph.from_json(stages["precedence"])
    asm = _stage_assembly(grasps["assembly"], assembly)
    base = grasps["workcell"].get("T_world_assembly")
    T_world_asm = None if base is None else pose_from_json(base)
    data = SequenceData.from_stages(
        asm,
        graph,
        grasps,
        T_world_asm,
        config.max_assembling,
        config.max_holding,
        swapped_grasps=grasps.get("swapped"),  # (planned with GraspConfig.swap_roles)
    )
    pre_placed, why = pre_placed_parts(asm, data, config)
    if pre_placed:
        data = data.with_pre_placed(pre_placed)
    oracle = None
    if config.stability_friction > 0:
        oracle = StabilitySolver(
            StabilityData.from_assembly(asm), friction=config.stability_friction
        )
    screwed = {
        p: graph.paths[p].screw.mate  # type: ignore[union-attr]
        for p in data.parts
        if graph.paths[p].screw is not None and graph.paths[p].screw.mate  # type: ignore[union-attr]
    }
    # what holds a screw's mate against the torque: the holding arm, or (no grasp can)
    # its being set in place by hand, or the table it lies on
    on_table = set(asm.resting_on_ground())
    torque_by = {
        p: "pre-placed"
        if m in pre_placed
        else "holding arm"
        if any(data.pairs_of(p, m, r) for r in data.roles) or m not in on_table
        else "the table it lies on (no hold of it pairs with a screwing grasp)"
        for p, m in screwed.items()
    }
    exempt = [m for p, m in screwed.items() if torque_by[p] != "holding arm"]
    problem = sequence_problem(
        data,
        stability=oracle,
        pre_placed=pre_placed,
        screwed={p: m for p, m in screwed.items() if m not in exempt},
    )
    result = SOLVERS[config.solver]().solve(problem)
    if result.status.value == "unsupported":
        raise ConfigError(
            f"solver {config.solver!r} cannot take this program: {result.message}.",
            "Use --solver dp.",
        )
    if not result.success:
        raise infeasible_error(result)
    written = {
        "format": "assemblyopt.sequence/1",
        "created_by": __version__,
        "assembly": grasps["assembly"],
        "objective": {
            "combination": "lexicographic",
            "levels": [o.name for o in problem.objective.objectives],
            "totals": [float(v) for v in result.cost],
            "terms": dict(result.values),
        },
        "steps": _sequence_steps(problem, result.solution, grasps),
        "solver": {"id": result.solver, "status": result.status.value, **result.stats},
        "caps": {"assembling_grasps": config.max_assembling, "holding_grasps": config.max_holding},
        "stability_friction": config.stability_friction if config.stability_friction > 0 else None,
        "excluded_grasps": [list(e) for e in exclude],
        "pre_placed": {"parts": pre_placed, "reason": why},
        "screwed": {p: {"into": m, "torque_held_by": torque_by[p]} for p, m in screwed.items()},
    }
    write_json_atomic(out / "sequence.json", written)
    return problem, result, written


def pre_placed_parts(
    asm: Assembly, data: SequenceData, config: SequenceConfig
) -> tuple[list[str], str | None]:
    """The parts set in place before the robots start, and why (None: no such part).

    ``config.fixed_base`` if given (it must rest on the table with nothing assembled
    before it); otherwise, with ``config.auto_base``, every part that rests on the table,
    needs nothing before it and has no assembling grasp at all (so no robot can place it).
    """
    on_table = set(asm.resting_on_ground())
    if config.fixed_base is not None:
        base = asm.part(config.fixed_base).id  # PartNotFound lists the valid ids
        if base not in on_table:
            # (in another resting orientation than the given one, that orientation fails)
            kind = ConfigError if asm.orientation.is_given else InfeasibleSequence
            raise kind(
                f"the fixed base {base!r} does not rest on the table with the assembly "
                f"{asm.orientation.label}; the parts on the table are {sorted(on_table)}.",
                "Pick one of those parts, or let the planner choose (no --fixed-base).",
            )
        if data.before[base]:
            raise ConfigError(
                f"the fixed base {base!r} cannot go first: {sorted(data.before[base])} must "
                "be assembled before it.",
                "Pick a part that the others are assembled onto.",
            )
        return [base], "given (--fixed-base)"
    if not config.auto_base:
        return [], None
    auto = [
        p
        for p in data.parts
        if p in on_table
        and not data.before[p]
        and not any(data.assembling_of(p, r) for r in data.roles)
    ]
    if not auto:
        return [], None
    return auto, "no assembling grasp can place it, and it must go first"


def _sequence_steps(problem: Any, plan: Any, grasps: dict[str, Any]) -> list[dict[str, Any]]:
    """sequence.json's steps: grasps with their poses and apertures, per-step objectives."""
    lex = problem.objective

    def grasp(part: str, gid: int, role: str, swapped: bool) -> dict[str, Any] | None:
        if gid == PRE_PLACED:
            return None
        entry = role_grasps(grasps, swapped)["parts"][part]
        cand = next(c for c in entry["candidates"] if c["id"] == gid)
        feasible = next(f for f in entry[role] if f["grasp"] == gid)
        return {"id": gid, "T_part_tcp": cand["T_part_tcp"], "aperture_m": feasible["aperture_m"]}

    steps = []
    assembled: frozenset[str] = frozenset()
    prev = None
    for s in plan.steps:
        vector = [
            sum(w * t.step_cost(assembled, prev, s) for w, t in level.terms())
            for level in lex.objectives
        ]
        steps.append(
            {
                "part": s.part,
                "pre_placed": s.grasp == PRE_PLACED,
                "assembling_arm": s.assembling_arm,
                "assembling_grasp": grasp(s.part, s.grasp, "assembling", s.swapped),
                "held": s.held,
                "holding_grasp": None
                if s.held is None
                else grasp(s.held, s.hold_grasp, "holding", s.swapped),
                "objective": vector,
            }
        )
        assembled, prev = assembled | {s.part}, s
    return steps


# --- fixture -----------------------------------------------------------------------------


def step_arms(steps: Sequence[StepInput], workcell: Workcell) -> list[StepArms]:
    """Per step picked from the fixture, where the arms are while it is inserted: the
    assembling arm at the start, middle and end of its insertion path and at its retract,
    carrying the part, and at the goal with its jaws opened to let go; the holding arm at
    its hold (each the step's: the roles may be exchanged)."""
    out = []
    for s in steps:
        robot = workcell.robot(s.arm)
        path = s.q_path
        qs = [path[0], path[len(path) // 2], path[-1]]
        if s.q_retract is not None:
            qs.append(s.q_retract)
        configs = [(s.arm, q, s.aperture_m) for q in qs]
        if s.release_m:  # it lets go at the goal with the jaws opened to this
            configs.append((s.arm, path[0], s.release_m))
        if s.push is not None:  # (short of the goal) and pushes it home, the jaw closed
            push = s.push
            configs += [(s.arm, q, push.aperture_m) for q in (push.q_path[0], push.q_approach)]
        if s.hold_q is not None and s.hold_aperture_m is not None:
            configs.append((s.hold_arm, s.hold_q, s.hold_aperture_m))
        T_tcp_part = np.linalg.inv(s.T_part_tcp)
        out.append(StepArms(tuple(configs), s.part, tuple(robot.fk(q) @ T_tcp_part for q in qs)))
    return out


def fixture_stage(
    out: Path,
    workcell_name: str | None = None,
    config: FixtureConfig | None = None,
    assembly: Assembly | None = None,
    workcell: Workcell | None = None,
    exclude: Sequence[tuple[str, int, int]] = (),
) -> tuple[FixtureResult, dict[str, Any]]:
    """Read sequence.json (and grasps.json for the workcell); write fixture.stl (mm),
    pickup.json and fixture.png.

    ``exclude`` lists pickup poses, as (part, assembling grasp id, yaw index), not to use
    (the motion stage names them when it cannot pick a part there); those of grasps the
    sequence no longer uses do not matter.
    """
    stages = read_stages(out, ("sequence", "grasps"))
    seq, grasps_data = stages["sequence"], stages["grasps"]
    record = seq["assembly"]
    asm = _stage_assembly(record, assembly)
    name = workcell_name or workcell_name_of(grasps_data["workcell"])
    workcell = workcell or load_workcell(name)
    order = [s["part"] for s in seq["steps"] if not s.get("pre_placed")]
    grasp_ids = {
        s["part"]: int(s["assembling_grasp"]["id"]) for s in seq["steps"] if not s.get("pre_placed")
    }
    excluded = sorted(e for e in exclude if grasp_ids.get(e[0]) == e[1])  # this grasp's
    arms = step_arms(steps_from_stages(seq, grasps_data), workcell)
    result = design_fixture(
        asm,
        workcell,
        order,
        assembling_grasps(seq),
        config,
        [(p, k) for p, _, k in excluded],
        arms,
    )
    mesh_mm = result.mesh.copy()
    mesh_mm.apply_scale(1000.0)
    write_bytes_atomic(out / "fixture.stl", mesh_mm.export(file_type="stl"))
    data = {
        "format": "assemblyopt.pickup/1",
        "created_by": __version__,
        "assembly": record,
        "workcell": name,
        "fixture_stl": "fixture.stl",
        "stl_units": "mm",
        "board_mm": list(result.board_mm),
        "T_world_board": pose_to_json(result.T_world_board),
        "maxrects_area_mm2": result.maxrects_area_mm2,
        "cpsat_area_mm2": result.cpsat_area_mm2,
        "material_volume_m3": float(result.mesh.volume),
        "parts": {
            p: {
                "T_world_part": pose_to_json(pl.T_world_part),
                "T_world_tcp": pose_to_json(pl.T_world_tcp),
                "aperture_m": pl.aperture_m,
                "rect_mm": list(pl.rect_mm),
                "pocket_depth_m": pl.depth_m,
                "grasp": grasp_ids[p],
                "yaw_index": pl.yaw_index,
            }
            for p, pl in result.placements.items()
        },
        "order": order,
        "excluded_pickups": [list(e) for e in excluded],
        "stats": {k: v for k, v in result.stats.items()},
    }
    write_json_atomic(out / "pickup.json", data)
    write_bytes_atomic(
        out / "fixture.png", fixture_layout_png(result, f"{asm.name}: pickup fixture")
    )
    return result, data


# --- motion ------------------------------------------------------------------------------


def _margin(solver: StabilitySolver, state: tuple[frozenset[str], str | None]) -> DisturbanceMargin:
    return solver.disturbance_margin(*state)


def held_steps(steps: Sequence[dict[str, Any]]) -> list[tuple[str, str | None]]:
    """(part, held part) of each step: all of a sequence the stability report reads."""
    return [(s["part"], s["held"]) for s in steps]


def stability_report(
    asm: Assembly,
    steps: Sequence[dict[str, Any]],
    friction: float = DEFAULT_FRICTION,
    jobs: int = 1,
) -> dict[str, Any]:
    """Per step, the states the plan can pass through, each with whether it stands under
    gravity and its disturbance margin (:meth:`StabilitySolver.disturbance_margin`): the
    assembly before the insertion with the step's hold (the part on its way), after it
    with the hold, after it with no hold (a hold switch after the assembling arm let go),
    and, where that falls, held only by the part just inserted (a switch while the
    assembling arm still grips it). The states are shared out over ``jobs`` processes
    (each state's programs are solved in the same order either way: the same report)."""
    solver = StabilitySolver(StabilityData.from_assembly(asm), friction=friction)
    presents = [frozenset(t["part"] for t in steps[: k + 1]) for k in range(len(steps))]
    before = [presents[k - 1] if k else frozenset() for k in range(len(steps))]

    def margins(states: list[tuple[frozenset[str], str | None]]) -> dict[Any, Any]:
        states = list(dict.fromkeys(states))  # (each once)
        return dict(zip(states, fork_map(_margin, solver, states, jobs), strict=True))

    asked = [(p, h) for p, s in zip(presents, steps, strict=True) for h in (s["held"], None)]
    asked += [(b, s["held"]) for b, s in zip(before, steps, strict=True) if b]
    margin = margins(asked)
    gripped = margins(
        [(p, s["part"]) for p, s in zip(presents, steps, strict=True) if not margin[p, None].stands]
    )
    out = []
    for k, (present, s) in enumerate(zip(presents, steps, strict=True)):
        grip = gripped.get((present, s["part"]))
        out.append(
            {
                "step": k,
                "part": s["part"],
                "held": s["held"],
                "before_insertion": margin[before[k], s["held"]].to_json() if k else None,
                "with_hold": margin[present, s["held"]].to_json(),
                "without_hold": margin[present, None].to_json(),
                "gripping_inserted": None if grip is None else grip.to_json(),
            }
        )
    fractions = [
        e[w]["disturbance_fraction"]
        for e in out
        for w in ("before_insertion", "with_hold", "without_hold")
        if e[w] is not None and e[w]["disturbance_fraction"] is not None
    ]  # (None where it does not stand or nothing is free)
    return {
        "friction": friction,
        "meaning": "per step: before_insertion (the step's hold, its part on the way), "
        "with_hold (after the insertion), without_hold (after it, held by nothing, as in a "
        "hold switch after the assembling arm let go), gripping_inserted (where that falls: "
        "held only by the part just inserted, as in a hold switch while the assembling arm "
        "still grips it); disturbance_fraction: the largest force, as a fraction of the "
        "weight of the parts free to move, resisted in the worst direction found",
        "smallest_margin": min(fractions, default=None),
        "steps": out,
    }


def report_friction(sequence: dict[str, Any]) -> float:
    """The friction of a sequence's stability report: its constraint's, else the default."""
    return float(sequence.get("stability_friction") or DEFAULT_FRICTION)


def switch_support(stability: dict[str, Any]) -> dict[int, SwitchSupport]:
    """Per step, what holds up its assembly during a hold switch after it (from
    :func:`stability_report`)."""
    out = {}
    for e in stability["steps"]:
        grip = e.get("gripping_inserted")
        unheld = e["without_hold"]
        out[e["step"]] = SwitchSupport(
            unheld_margin=unheld["disturbance_fraction"],
            stands_unheld=unheld["stands"],
            stands_gripped=unheld["stands"] if grip is None else grip["stands"],
        )
    return out


def motion_stage(
    out: Path,
    config: MotionConfig | None = None,
    progress: Progress | None = None,
    assembly: Assembly | None = None,
    workcell: Workcell | None = None,
    jobs: int = 1,
    stability: dict[str, Any] | None = None,
) -> tuple[list[Any], dict[str, Any]]:
    """Read every earlier stage from ``out``, plan the motions, write plan.json (the
    stability report over ``jobs`` processes, unless ``stability`` is that of the
    sequence's steps, from :func:`stability_report`, made beforehand).

    Returns (trajectories, motion stats with their wall seconds, which plan.json leaves
    out). Raises :class:`MotionError` when a step has no motion (plan.json is then not
    written).
    """
    config = config or MotionConfig()
    stages = read_stages(out, ("precedence", "grasps", "sequence", "pickup"))
    seq, grasps, pickup = stages["sequence"], stages["grasps"], stages["pickup"]
    asm = _stage_assembly(seq["assembly"], assembly)
    workcell = workcell or load_workcell(workcell_name_of(grasps["workcell"]))
    mesh = trimesh.load(out / pickup["fixture_stl"], file_type="stl", force="mesh")
    mesh.apply_scale(0.001)
    steps = steps_from_stages(seq, grasps)
    poses = {p: pose_from_json(v["T_world_part"]) for p, v in pickup["parts"].items()}
    placed = [s["part"] for s in seq["steps"] if s.get("pre_placed")]
    friction = report_friction(seq)
    if (
        stability is None
        or held_steps(stability["steps"]) != held_steps(seq["steps"])
        or stability["friction"] != friction
    ):
        stability = stability_report(asm, seq["steps"], friction, jobs=jobs)
    planner = MotionPlanner(
        asm,
        workcell,
        steps,
        poses,
        mesh,
        config,
        progress,
        placed,
        switch_support=switch_support(stability),
    )
    trajectories, planner.stats["schedule"] = concurrent_schedule(
        planner.plan(),
        workcell,
        {p: asm.part(p).collision_geometry for p in asm.part_ids},
        placed,
        ScheduleConfig(
            concurrent=config.concurrent,
            max_joint_step_rad=config.max_joint_step_rad,
            max_tcp_step_m=config.max_tcp_step_m,
        ),
    )
    planner.stats["duration_s"] = planner.stats["schedule"]["robot_time_s"]
    graph = PrecedenceGraph.from_json(stages["precedence"])
    T_asm = workcell.T_world_assembly
    # plan.json's part frames are the mesh files' (scaled to metres): a part pose planned
    # for the turned assembly is followed by the turn, a pose in the part frame preceded
    # by its inverse
    T_ps = asm.orientation.T_planned_source
    T_sp = np.linalg.inv(T_ps)

    def in_part(grasp: dict[str, Any] | None) -> dict[str, Any] | None:
        if grasp is None or asm.orientation.is_given:
            return grasp
        return {**grasp, "T_part_tcp": pose_to_json(T_sp @ pose_from_json(grasp["T_part_tcp"]))}

    def screw_record(k: int, part: str) -> dict[str, Any]:
        """A screwed step's screw (world axis), turns and the grasps of its regrasps."""
        screw = graph.paths[part].screw
        if screw is None or k not in planner.regrasps:
            return {}
        return {
            "screw": {
                "axis_point_world_m": (T_asm[:3, :3] @ screw.point_m + T_asm[:3, 3]).tolist(),
                "axis_direction_world": (T_asm[:3, :3] @ screw.direction).tolist(),
                "pitch_m": screw.pitch_m,
                "handedness": "right" if screw.pitch_m > 0 else "left",
                "turns": screw.turns,
                "regrasps": [
                    pose_to_json(T if asm.orientation.is_given else T_sp @ T)
                    for T in planner.regrasps[k]
                ],
            }
        }

    pushes = {s.part: s for s in steps if s.push is not None}

    def push_record(part: str) -> dict[str, Any]:
        """A step pushed home: where it is let go, how far from its goal, along what."""
        s = pushes.get(part)
        if s is None or s.push is None:
            return {}
        out = s.push.distance_m * s.push.direction  # the stretch: a shift, no turn
        T_release = T_asm @ make_pose(translation=out)
        return {
            "push": {
                "distance_m": s.push.distance_m,
                "direction_world": (T_asm[:3, :3] @ -s.push.direction).tolist(),
                "T_world_release": pose_to_json(T_release @ T_ps),
                "T_part_tcp": pose_to_json(T_sp @ s.push.T_part_tcp),
                "aperture_m": s.push.aperture_m,
            }
        }

    data = {
        "format": PLAN_FORMAT,
        "seed": config.seed,
        "created_by": __version__,
        "assembly": {
            **assembly_record(asm),
            "parts": {
                p: {
                    "mesh": str(asm.part(p).source) if asm.part(p).source else f"{asm.source}#{p}",
                    "T_world_goal": pose_to_json(T_asm @ T_ps),
                    "mass": asm.part(p).mass.transformed(T_sp).to_json(),
                }
                for p in asm.part_ids
            },
        },
        "workcell": workcell_record(workcell),
        "precedence": {
            "tiers": [list(t) for t in graph.tiers],
            "edges": [list(e) for e in graph.edges],
            "edge_meaning": "[u, v]: v is removed before u (u is assembled before v)",
            "paths": {
                p: [pose_to_json(T_asm @ T @ T_ps) for T in graph.paths[p].poses]
                for p in graph.parts
            },
        },
        "sequence": {
            "steps": [
                {
                    **s,
                    "assembling_grasp": in_part(s["assembling_grasp"]),
                    "holding_grasp": in_part(s["holding_grasp"]),
                    **screw_record(k, s["part"]),
                    **push_record(s["part"]),
                    **(
                        {"hold_switch": planner.switch_orders[k]}
                        if k in planner.switch_orders
                        else {}
                    ),
                }
                for k, s in enumerate(seq["steps"])
            ],
            "pre_placed": placed,
        },
        "stability": {**stability, "required": seq.get("stability_friction") is not None},
        "objective": seq["objective"],
        "fixture": {
            "stl": pickup["fixture_stl"],
            "units": pickup["stl_units"],
            "parts": {
                p: {
                    "T_world_part": v["T_world_part"]
                    if asm.orientation.is_given
                    else pose_to_json(pose_from_json(v["T_world_part"]) @ T_ps)
                }
                for p, v in pickup["parts"].items()
            },
        },
        "validation": {
            "max_joint_step_rad": config.max_joint_step_rad,
            "max_tcp_step_m": config.max_tcp_step_m,
            "contact_tolerance_m": 0.0005,
            "grasp_tolerance_m": 0.001,
            "grasp_tolerance_rad": 0.01,
            "velocity_tolerance": 0.02,
            "acceleration_tolerance": 0.05,
        },
        "motion": {
            "config": dataclasses.asdict(config),
            "stats": without_wall_clock(planner.stats),
        },
        "trajectories": [without_wall_clock(t.to_json()) for t in trajectories],
    }
    write_json_atomic(out / "plan.json", data)
    return trajectories, planner.stats
