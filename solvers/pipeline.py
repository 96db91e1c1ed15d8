"""The staged pipeline: each stage reads the earlier stages' files from the output folder
when they match the inputs, computes what is missing, and writes its own files atomically.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from assemblyopt import __version__
from assemblyopt.assembly import Assembly
from assemblyopt.plan import STAGES
from assemblyopt.precedence import PrecedenceGraph
from assemblyopt.solvers.disassembly import DisassemblyConfig
from assemblyopt.solvers.precedence import plan_precedence

Progress = Callable[[str], None]


def read_stages(out: Path, names: tuple[str, ...]) -> dict[str, Any]:
    """The JSON of earlier stages from ``out``; a typed error names the missing ones."""
    from assemblyopt.errors import ConfigError

    files = {name: out / f"{name}.json" for name in names}
    missing = [name for name, p in files.items() if not p.is_file()]
    if missing:
        raise ConfigError(
            f"missing stage outputs in {out}: {', '.join(f'{m}.json' for m in missing)}.",
            "Run "
            + ", then ".join(f"`assemblyopt {m}`" for m in missing)
            + f" with --out {out} first.",
        )
    try:
        return {name: json.loads(p.read_text()) for name, p in files.items()}
    except json.JSONDecodeError as exc:
        raise ConfigError(
            f"a stage file in {out} is not valid JSON: {exc}.", "Re-run that stage."
        ) from exc


def assembly_record(asm: Assembly) -> dict[str, Any]:
    """What identifies the assembly in every stage file."""
    return {
        "name": asm.name,
        "source": asm.source,
        "unit_scale": asm.unit_scale,
        "contact_eps_m": asm.contact_eps_m,
        "resting_on_ground": asm.resting_on_ground(),
    }


def precedence_stage(
    asm: Assembly,
    out: Path,
    config: DisassemblyConfig | None = None,
    jobs: int = 1,
    friction: float = 0.5,
    progress: Progress | None = None,
) -> tuple[PrecedenceGraph, dict[str, Any]]:
    """Plan precedence (and the holding report) and write precedence.json / .png."""
    from assemblyopt.charts import precedence_graph_png
    from assemblyopt.io import write_bytes_atomic, write_json_atomic

    config = config or DisassemblyConfig()
    graph = plan_precedence(asm, config, jobs=jobs, progress=progress)
    data: dict[str, Any] = {
        "created_by": __version__,
        "assembly": assembly_record(asm),
        "config": dict(config.__dict__),
        **graph.to_json(contacts=asm.contacts.to_json()),
    }
    if friction > 0:
        from assemblyopt.formulations.stability import StabilityData
        from assemblyopt.solvers.stability import StabilitySolver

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


def grasps_stage(
    asm: Assembly,
    workcell: Any,
    graph: PrecedenceGraph,
    out: Path,
    config: Any = None,
    jobs: int = 1,
    progress: Progress | None = None,
) -> tuple[Any, dict[str, Any]]:
    """Grasp generation and filtering; writes grasps.json."""
    from assemblyopt.io import write_json_atomic
    from assemblyopt.solvers.grasps import GraspConfig, plan_grasps

    config = config or GraspConfig()
    result = plan_grasps(asm, workcell, graph, config, jobs=jobs, progress=progress)
    data = {
        "format": "assemblyopt.grasps/1",
        "created_by": __version__,
        "assembly": assembly_record(asm),
        "workcell": workcell.summary(),
        "config": dict(config.__dict__),
        **result.to_json(),
    }
    write_json_atomic(out / "grasps.json", data)
    return result, data


def sequence_stage(
    out: Path,
    solver_name: str = "dp",
    max_assembling: int = 10,
    max_holding: int = 5,
    friction: float = 0.0,
    exclude: Sequence[tuple[str, str, int]] = (),
) -> tuple[Any, Any, dict[str, Any]]:
    """Read precedence.json and grasps.json from ``out``; solve; write sequence.json.

    ``exclude`` lists grasps, as (role, part, grasp id), to leave out of the search (the
    motion stage names them when it cannot execute them). Returns (problem, result, data
    written).
    """
    from assemblyopt.assembly import load_assembly
    from assemblyopt.errors import ConfigError
    from assemblyopt.formulations.sequence import SequenceData, sequence_problem
    from assemblyopt.geometry import pose_from_json
    from assemblyopt.io import write_json_atomic
    from assemblyopt.solvers.sequence import CpSatSequencer, SequenceDP, infeasible_error

    stages = read_stages(out, ("precedence", "grasps"))
    grasps = stages["grasps"]
    for role, part, gid in exclude:
        key = "assembling" if role == "assemble" else "holding"
        entry = grasps["parts"][part]
        entry[key] = [f for f in entry[key] if f["grasp"] != gid]
    graph = PrecedenceGraph.from_json(stages["precedence"])
    record = grasps["assembly"]
    asm = load_assembly(record["source"], units=record["unit_scale"])
    base = grasps["workcell"].get("T_world_assembly")
    T_world_asm = None if base is None else pose_from_json(base)
    data = SequenceData.from_stages(asm, graph, grasps, T_world_asm, max_assembling, max_holding)
    oracle = None
    if friction > 0:
        from assemblyopt.formulations.stability import StabilityData
        from assemblyopt.solvers.stability import StabilitySolver

        oracle = StabilitySolver(StabilityData.from_assembly(asm), friction=friction)
    problem = sequence_problem(data, stability=oracle)
    solvers = {"dp": SequenceDP, "cpsat": CpSatSequencer}
    if solver_name not in solvers:
        raise ConfigError(f"unknown solver {solver_name!r}.", f"Use one of {', '.join(solvers)}.")
    result = solvers[solver_name]().solve(problem)
    if result.status.value == "unsupported":
        raise ConfigError(
            f"solver {solver_name!r} cannot take this program: {result.message}.",
            "Use --solver dp.",
        )
    if not result.success:
        raise infeasible_error(result)
    plan = result.solution
    lex = problem.objective
    steps = []
    assembled: frozenset[str] = frozenset()
    prev = None
    cands = {p: {c["id"]: c for c in v["candidates"]} for p, v in grasps["parts"].items()}
    feas_a = {p: {f["grasp"]: f for f in v["assembling"]} for p, v in grasps["parts"].items()}
    feas_h = {p: {f["grasp"]: f for f in v["holding"]} for p, v in grasps["parts"].items()}
    for s in plan.steps:
        vector = [
            sum(w * t.step_cost(assembled, prev, s) for w, t in level.terms())
            for level in lex.objectives
        ]
        steps.append(
            {
                "part": s.part,
                "assembling_grasp": {
                    "id": s.grasp,
                    "T_part_tcp": cands[s.part][s.grasp]["T_part_tcp"],
                    "aperture_m": feas_a[s.part][s.grasp]["aperture_m"],
                },
                "held": s.held,
                "holding_grasp": None
                if s.held is None
                else {
                    "id": s.hold_grasp,
                    "T_part_tcp": cands[s.held][s.hold_grasp]["T_part_tcp"],
                    "aperture_m": feas_h[s.held][s.hold_grasp]["aperture_m"],
                },
                "objective": vector,
            }
        )
        assembled, prev = assembled | {s.part}, s
    written = {
        "format": "assemblyopt.sequence/1",
        "created_by": __version__,
        "assembly": record,
        "objective": {
            "combination": "lexicographic",
            "levels": [o.name for o in lex.objectives],
            "totals": [float(v) for v in result.cost],
            "terms": dict(result.values),
        },
        "steps": steps,
        "solver": {"id": result.solver, "status": result.status.value, **result.stats},
        "caps": {"assembling_grasps": max_assembling, "holding_grasps": max_holding},
        "stability_friction": friction if friction > 0 else None,
        "excluded_grasps": [list(e) for e in exclude],
    }
    write_json_atomic(out / "sequence.json", written)
    return problem, result, written


def fixture_stage(
    out: Path, workcell_name: str | None = None, config: Any = None
) -> tuple[Any, dict[str, Any]]:
    """Read sequence.json (and grasps.json for the workcell); write fixture.stl (mm),
    pickup.json and fixture.png."""
    from assemblyopt.assembly import load_assembly
    from assemblyopt.charts import fixture_layout_png
    from assemblyopt.geometry import pose_from_json, pose_to_json
    from assemblyopt.io import write_bytes_atomic, write_json_atomic
    from assemblyopt.solvers.fixture import FixtureConfig, design_fixture
    from assemblyopt.workcell import load_workcell

    stages = read_stages(out, ("sequence", "grasps"))
    seq, grasps_data = stages["sequence"], stages["grasps"]
    record = seq["assembly"]
    asm = load_assembly(record["source"], units=record["unit_scale"])
    wc_record = grasps_data["workcell"]
    name = workcell_name or (
        wc_record["name"] if wc_record["source"] == "preset" else wc_record["source"]
    )
    workcell = load_workcell(name)
    order = [s["part"] for s in seq["steps"]]
    grasps = {
        s["part"]: (
            pose_from_json(s["assembling_grasp"]["T_part_tcp"]),
            s["assembling_grasp"]["aperture_m"],
        )
        for s in seq["steps"]
    }
    config = config or FixtureConfig()
    result = design_fixture(asm, workcell, order, grasps, config)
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
            }
            for p, pl in result.placements.items()
        },
        "order": order,
        "stats": {k: v for k, v in result.stats.items()},
    }
    write_json_atomic(out / "pickup.json", data)
    write_bytes_atomic(
        out / "fixture.png", fixture_layout_png(result, f"{asm.name}: pickup fixture")
    )
    return result, data


# --- motion and the whole plan -------------------------------------------------------


def workcell_record(workcell: Any) -> dict[str, Any]:
    """The plan's ``workcell`` section: arms with everything needed to rebuild them."""
    from assemblyopt.geometry import pose_to_json
    from assemblyopt.robots import robot_data_share_dir

    arms = {}
    for role, r in workcell.robots.items():
        g = r.spec.gripper
        arms[role] = {
            "robot": r.name,
            "urdf": str(r.spec.urdf),
            "package_root": str(
                r.spec.package_dirs[0] if r.spec.package_dirs else robot_data_share_dir()
            ),
            "T_world_base": pose_to_json(r.T_world_base),
            "joint_names": list(r.joint_names),
            "tcp_frame": r.tcp_frame,
            "gripper": {
                "name": g.name,
                "kind": g.kind,
                "aperture_range_m": list(g.aperture_range_m),
            },
            "home_q": r.rest_q.tolist(),
            "lower_limits": r.lower_limits.tolist(),
            "upper_limits": r.upper_limits.tolist(),
            "velocity_limits": r.velocity_limits.tolist(),
        }
    table = workcell.table
    return {
        "name": workcell.name,
        "source": workcell.spec.source,
        "T_world_assembly": pose_to_json(workcell.T_world_assembly),
        "arms": arms,
        "obstacles": [
            {
                "name": "table",
                "kind": "box",
                "size_m": list(table.size_m),
                "pose": pose_to_json(table.T_world_table),
            },
            {
                "name": "fixture",
                "kind": "mesh",
                "file": "fixture.stl",
                "scale": 0.001,
                "pose": pose_to_json(np.eye(4)),
            },
        ],
    }


def motion_stage(
    out: Path,
    config: Any = None,
    progress: Progress | None = None,
) -> tuple[list[Any], dict[str, Any]]:
    """Read every earlier stage from ``out``, plan the motions, write plan.json.

    Returns (trajectories, motion stats). Raises :class:`MotionError` when a step has no
    motion (plan.json is then not written).
    """
    import trimesh

    from assemblyopt.assembly import load_assembly
    from assemblyopt.geometry import pose_from_json, pose_to_json
    from assemblyopt.io import write_json_atomic
    from assemblyopt.plan import PLAN_FORMAT
    from assemblyopt.solvers.plan import MotionConfig, MotionPlanner, steps_from_stages
    from assemblyopt.workcell import load_workcell

    config = config or MotionConfig()
    stages = read_stages(out, ("precedence", "grasps", "sequence", "pickup"))
    seq, grasps, pickup = stages["sequence"], stages["grasps"], stages["pickup"]
    record = seq["assembly"]
    asm = load_assembly(record["source"], units=record["unit_scale"])
    wc_record = grasps["workcell"]
    workcell = load_workcell(
        wc_record["name"] if wc_record["source"] == "preset" else wc_record["source"]
    )
    stl = out / pickup["fixture_stl"]
    mesh = trimesh.load(stl, file_type="stl", force="mesh")
    mesh.apply_scale(0.001)
    steps = steps_from_stages(seq, grasps)
    poses = {p: pose_from_json(v["T_world_part"]) for p, v in pickup["parts"].items()}
    planner = MotionPlanner(asm, workcell, steps, poses, mesh, config, progress)
    trajectories = planner.plan()
    graph = PrecedenceGraph.from_json(stages["precedence"])
    T_asm = workcell.T_world_assembly
    data = {
        "format": PLAN_FORMAT,
        "seed": config.seed,
        "created_by": __version__,
        "assembly": {
            **assembly_record(asm),
            "parts": {
                p: {
                    "mesh": str(asm.part(p).source) if asm.part(p).source else f"{asm.source}#{p}",
                    "T_world_goal": pose_to_json(T_asm),
                    "mass": asm.part(p).mass.to_json(),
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
                p: [pose_to_json(T_asm @ T) for T in graph.paths[p].poses] for p in graph.parts
            },
        },
        "sequence": {"steps": seq["steps"]},
        "objective": seq["objective"],
        "fixture": {
            "stl": pickup["fixture_stl"],
            "units": pickup["stl_units"],
            "parts": {p: {"T_world_part": v["T_world_part"]} for p, v in pickup["parts"].items()},
        },
        "validation": {
            "max_joint_step_rad": config.max_joint_step_rad,
            "max_tcp_step_m": config.max_tcp_step_m,
            "contact_tolerance_m": 0.0005,
            "grasp_tolerance_m": 0.001,
            "grasp_tolerance_rad": 0.01,
            "velocity_tolerance": 0.02,
        },
        "motion": {"config": dataclasses.asdict(config), "stats": planner.stats},
        "trajectories": [t.to_json() for t in trajectories],
    }
    write_json_atomic(out / "plan.json", data)
    return trajectories, planner.stats


# --- end to end ------------------------------------------------------------------------


def _digest(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def _key(inputs: Any) -> str:
    import hashlib

    text = json.dumps(inputs, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _code_digest() -> str:
    """Digest of the package's own source files: outputs of another build are not reused."""
    import hashlib

    import assemblyopt
    from assemblyopt import formulations, solvers

    h = hashlib.sha256()
    for pkg in (assemblyopt, formulations, solvers):
        for f in sorted(Path(pkg.__file__).parent.glob("*.py")):
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def _peak_rss_mb() -> float:
    """Peak resident memory of this process and its finished children, MB (Linux)."""
    import resource

    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return round(max(own, kids) / 1024.0, 1)


def _counts(name: str, out: Path) -> dict[str, Any]:
    """The figures stats.json reports for a stage, read from the stage's own files."""
    if name == "precedence":
        d = json.loads((out / "precedence.json").read_text())
        methods = [p["method"] for p in d["paths"].values()]
        return {
            "tiers": len(d["tiers"]),
            "edges": len(d["edges"]),
            "edges_before_reduction": len(d["raw_edges"]),
            "compliant_paths": sum(m == "compliant" for m in methods),
        }
    if name == "grasps":
        d = json.loads((out / "grasps.json").read_text())
        parts = {
            p: {
                "candidates": len(v["candidates"]),
                "assembling": len(v["assembling"]),
                "holding": len(v["holding"]),
            }
            for p, v in d["parts"].items()
        }
        return {"per_part": parts, "grasp_pairs": d.get("stats", {}).get("pairs")}
    if name == "sequence":
        d = json.loads((out / "sequence.json").read_text())
        solver = d["solver"]
        return {
            "steps": len(d["steps"]),
            "solver": solver["id"],
            "dp_states": solver.get("states"),
            "dp_edges": solver.get("edges"),
            "objective_totals": d["objective"]["totals"],
        }
    if name == "fixture":
        d = json.loads((out / "pickup.json").read_text())
        return {
            "board_mm": d["board_mm"],
            "area_mm2": d["cpsat_area_mm2"],
            "maxrects_area_mm2": d["maxrects_area_mm2"],
            "material_cm3": round(d["material_volume_m3"] * 1e6, 1),
        }
    if name == "motion":
        d = json.loads((out / "plan.json").read_text())
        st = d["motion"]["stats"]
        return {
            "trajectories": len(d["trajectories"]),
            "rrt_calls": st["rrt_calls"],
            "rrt_seconds": round(st["rrt_seconds"], 3),
            "path_length_rrt_rad": round(st["path_length_rrt_rad"], 3),
            "path_length_shortcut_rad": round(st["path_length_shortcut_rad"], 3),
            "path_length_smoothed_rad": round(st["path_length_smoothed_rad"], 3),
            "trajopt_calls": st["trajopt_calls"],
            "trajopt_kept": st["trajopt_kept"],
            "trajopt_seconds": round(st["trajopt_seconds"], 3),
            "plan_duration_s": round(st["duration_s"], 2),
        }
    return {}


def run_plan(
    source: str,
    out: Path,
    units: str | float = "m",
    workcell_name: str = "dual_panda",
    seed: int = 0,
    jobs: int = 1,
    progress: Progress | None = None,
    max_feedback_rounds: int = 4,
) -> dict[str, Any]:
    """Every stage into ``out``, reusing stage outputs whose inputs have not changed.

    Writes stats.json (after every stage, so a failure leaves its reason) and returns it.
    Raises the failing stage's typed error; the plan is a success only if it validates.
    """
    import time

    from assemblyopt.assembly import load_assembly
    from assemblyopt.errors import AssemblyOptError
    from assemblyopt.io import write_json_atomic
    from assemblyopt.solvers.disassembly import DisassemblyConfig
    from assemblyopt.solvers.grasps import GraspConfig
    from assemblyopt.solvers.plan import MotionConfig
    from assemblyopt.validate import validate_plan
    from assemblyopt.workcell import load_workcell

    say = progress or (lambda _m: None)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    asm = load_assembly(source, units=units)
    workcell = load_workcell(workcell_name)
    record_path = out / "stages.json"
    try:
        records: dict[str, Any] = json.loads(record_path.read_text())
    except (OSError, json.JSONDecodeError):
        records = {}
    stats: dict[str, Any] = {
        "format": "assemblyopt.stats/1",
        "created_by": __version__,
        "assembly": asm.name,
        "source": asm.source,
        "workcell": workcell.name,
        "seed": seed,
        "jobs": jobs,
        "stages": {},
        "success": False,
    }
    mesh_digests = {
        p: _digest(asm.part(p).source) if asm.part(p).source else __version__ for p in asm.part_ids
    }
    d_cfg = DisassemblyConfig(seed=seed)
    g_cfg = GraspConfig(seed=seed)
    m_cfg = MotionConfig(seed=seed)
    outputs = {
        "precedence": ("precedence.json",),
        "grasps": ("grasps.json",),
        "sequence": ("sequence.json",),
        "fixture": ("pickup.json", "fixture.stl"),
        "motion": ("plan.json",),
    }

    def upstream(*names: str) -> dict[str, str]:
        return {f: _digest(out / f) for n in names for f in outputs[n]}

    code = _code_digest()

    def inputs(name: str) -> Any:
        return {"code": code, **stage_inputs(name)}

    def stage_inputs(name: str) -> Any:
        if name == "precedence":
            return {
                "assembly": assembly_record(asm),
                "meshes": mesh_digests,
                "config": d_cfg.__dict__,
                "friction": 0.5,
            }
        if name == "grasps":
            return {
                **upstream("precedence"),
                "workcell": workcell.summary(),
                "config": g_cfg.__dict__,
            }
        if name == "sequence":
            return {**upstream("precedence", "grasps"), "solver": "dp", "caps": [10, 5]}
        if name == "fixture":
            return upstream("sequence", "grasps")
        return {**upstream("sequence", "grasps", "fixture"), "config": dataclasses.asdict(m_cfg)}

    def compute(name: str) -> None:
        if name == "precedence":
            precedence_stage(asm, out, d_cfg, jobs=jobs, progress=say)
        elif name == "grasps":
            graph = PrecedenceGraph.from_json(json.loads((out / "precedence.json").read_text()))
            grasps_stage(asm, workcell, graph, out, g_cfg, jobs=jobs, progress=say)
        elif name == "sequence":
            sequence_stage(out)
        elif name == "fixture":
            fixture_stage(out, workcell_name)
        else:
            motion_with_feedback()

    excluded: list[tuple[str, str, int]] = []

    def motion_with_feedback() -> None:
        """Motion; when a grasp cannot be executed, re-plan the sequence (and the fixture)
        without it and try again."""
        from assemblyopt.solvers.plan import MotionError

        for round_ in range(max_feedback_rounds + 1):
            try:
                motion_stage(out, m_cfg, progress=say)
                return
            except MotionError as exc:
                new = [c for c in exc.culprits if c not in excluded]
                if not new or round_ == max_feedback_rounds:
                    raise
                excluded.extend(new)
                say(
                    f"motion: {exc.problem} Re-planning the sequence without "
                    + ", ".join(f"{r} grasp {g} of {p}" for r, p, g in new)
                )
                sequence_stage(out, exclude=excluded)
                fixture_stage(out, workcell_name)
                for n in ("sequence", "fixture"):
                    records[n]["files"] = {f: _digest(out / f) for f in outputs[n]}

    def save() -> None:
        stats["total_seconds"] = round(time.perf_counter() - t_all, 3)
        write_json_atomic(out / "stats.json", stats)
        write_json_atomic(record_path, records)

    for name in STAGES[:-2]:
        t0 = time.perf_counter()
        key = _key(inputs(name))
        files = outputs[name]
        rec = records.get(name, {})
        reused = (
            rec.get("key") == key
            and all((out / f).is_file() for f in files)
            and all(rec.get("files", {}).get(f) == _digest(out / f) for f in files)
        )
        entry: dict[str, Any] = {"reused": reused}
        stats["stages"][name] = entry
        if reused:
            say(f"{name}: inputs unchanged, reusing {', '.join(files)}")
        else:
            say(f"{name}: running")
            records.pop(name, None)
            try:
                compute(name)
            except AssemblyOptError as exc:
                entry.update(
                    success=False,
                    reason=str(exc),
                    seconds=round(time.perf_counter() - t0, 3),
                    peak_rss_mb=_peak_rss_mb(),
                )
                save()
                raise
            # (inputs again: the motion stage may have re-planned its upstream stages)
            records[name] = {
                "key": _key(inputs(name)),
                "files": {f: _digest(out / f) for f in files},
            }
        entry.update(
            success=True,
            seconds=round(time.perf_counter() - t0, 3),
            peak_rss_mb=_peak_rss_mb(),
            counts=_counts(name, out),
        )
        if name == "motion" and not reused:
            entry["excluded_grasps"] = [list(e) for e in excluded]
        save()
    t0 = time.perf_counter()
    say("validate: re-checking plan.json from the files")
    report = validate_plan(out)
    stats["stages"]["validate"] = {
        "reused": False,
        "success": report.ok,
        "reason": None if report.ok else f"{len(report.violations)} violation(s)",
        "seconds": round(time.perf_counter() - t0, 3),
        "peak_rss_mb": _peak_rss_mb(),
        "counts": {
            k: v for k, v in report.to_json().items() if k not in ("ok", "seconds", "violations")
        },
        "violations": [str(v) for v in report.violations],
    }
    stats["success"] = report.ok
    save()
    if report.ok:
        from assemblyopt.charts import gantt_png, stage_timing_png
        from assemblyopt.io import write_bytes_atomic
        from assemblyopt.pictures import step_pictures
        from assemblyopt.viewer import write_viewer

        t0 = time.perf_counter()
        say("viewer: viewer.html, step pictures, charts")
        page = write_viewer(out)
        pictures = step_pictures(out)
        plan_data = json.loads((out / "plan.json").read_text())
        write_bytes_atomic(
            out / "gantt.png", gantt_png(plan_data["trajectories"], f"{asm.name}: both arms")
        )
        stats["stages"]["viewer"] = {
            "reused": False,
            "success": True,
            "seconds": round(time.perf_counter() - t0, 3),
            "peak_rss_mb": _peak_rss_mb(),
            "counts": {
                "viewer_html_mb": round(page.stat().st_size / 1e6, 2),
                "pictures": len(pictures),
            },
        }
        stats["total_seconds"] = round(time.perf_counter() - t_all, 3)
        write_bytes_atomic(out / "stages.png", stage_timing_png(stats, f"{asm.name}: stages"))
        save()
    return stats
