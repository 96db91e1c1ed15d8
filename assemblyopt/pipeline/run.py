"""``run_plan``: every stage into one folder, reusing what is unchanged, then the validator
and the report.

A stage is an object with its files (``outputs``), the stages whose files it reads
(``upstream``), what else its reuse key covers (``inputs``), how it is made (``compute``)
and the figures stats.json reports for it (``counts``). :data:`STAGES` lists them in the
order they run.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import resource
import time
from pathlib import Path
from typing import Any, ClassVar

from assemblyopt import __version__
from assemblyopt.assembly import Assembly, Orientation, load_assembly
from assemblyopt.errors import AssemblyOptError, DisassemblyError
from assemblyopt.formulations.sequence import InfeasibleSequence
from assemblyopt.io import file_digest, inputs_key, write_bytes_atomic, write_json_atomic
from assemblyopt.parallel import ForkedCall
from assemblyopt.pipeline.cache import StageCache, code_digest
from assemblyopt.pipeline.records import assembly_record
from assemblyopt.pipeline.stages import (
    PlanConfig,
    Progress,
    fixture_stage,
    grasps_stage,
    held_steps,
    motion_stage,
    precedence_stage,
    report_friction,
    sequence_stage,
    stability_report,
)
from assemblyopt.plan import PlanFolder
from assemblyopt.precedence import PrecedenceGraph
from assemblyopt.report.charts import gantt_png, stage_timing_png
from assemblyopt.report.pictures import StepDrawing, step_pictures, write_step_pictures
from assemblyopt.report.viewer import write_viewer
from assemblyopt.solvers.arm_motions import MotionError
from assemblyopt.solvers.fixture import FixtureError
from assemblyopt.solvers.plan import culprit_name, culprit_role
from assemblyopt.solvers.precedence import paths_through_table
from assemblyopt.validate import validate_plan
from assemblyopt.workcell import DEFAULT_WORKCELL, Workcell, load_workcell


class PlanRun:
    """One ``plan`` run: the folder, what is in memory, the settings, what was excluded."""

    def __init__(
        self,
        out: Path,
        assembly: Assembly,
        workcell: Workcell,
        workcell_name: str,
        config: PlanConfig,
        jobs: int,
        progress: Progress,
    ) -> None:
        self.out = out
        self.assembly = assembly
        self.workcell = workcell
        self.workcell_name = workcell_name
        self.config = config
        self.jobs = jobs
        self.say = progress
        self.cache = StageCache(out)
        self.code = code_digest()
        #: grasps the motion stage could not execute, as (role, part, grasp id)
        self.excluded: list[tuple[str, str, int]] = []
        #: pickup poses it could not pick from, as (part, assembling grasp id, yaw index)
        self.excluded_pickups: list[tuple[str, int, int]] = []
        #: what the motion stage's feedback changed, one entry per attempt
        self.feedback: list[dict[str, Any]] = []
        #: the motion planner's figures with wall seconds, when it ran in this run
        self.motion_stats: dict[str, Any] | None = None
        #: the stability report of the sequence's steps (key: their parts and holds, and
        #: the friction),
        #: made beside the fixture stage
        self.stability: tuple[Any, ForkedCall] | None = None

    def start_stability_report(self) -> None:
        """Start the stability report of sequence.json's steps in a forked process (with
        more than one job), for the motion stage: it depends on the sequence only, and
        the fixture stage's layout search leaves the other core idle."""
        sequence = self._json("sequence.json")
        steps, friction = sequence["steps"], report_friction(sequence)
        key = (held_steps(steps), friction)
        if self.stability is not None:
            if self.stability[0] == key:
                return
            self.stability[1].cancel()
        asm = self.assembly
        call = ForkedCall(
            lambda: stability_report(asm, steps, friction, jobs=1), enabled=self.jobs > 1
        )
        self.stability = (key, call)

    def prepared_stability(self) -> dict[str, Any] | None:
        """The report :meth:`start_stability_report` started, or None."""
        return None if self.stability is None else self.stability[1].result()

    def _json(self, name: str) -> dict[str, Any]:
        return json.loads((self.out / name).read_text())


class Stage:
    """A stage of the pipeline (see the module docstring)."""

    name: ClassVar[str]
    outputs: ClassVar[tuple[str, ...]]
    upstream: ClassVar[tuple[str, ...]] = ()

    def inputs(self, run: PlanRun) -> dict[str, Any]:
        return {}

    def key(self, run: PlanRun) -> str:
        files = {f: file_digest(run.out / f) for n in self.upstream for f in OUTPUTS[n]}
        return inputs_key({"code": run.code, **files, **self.inputs(run)})

    def compute(self, run: PlanRun) -> None:
        raise NotImplementedError

    def counts(self, run: PlanRun) -> dict[str, Any]:
        return {}


class PrecedenceStage(Stage):
    name = "precedence"
    outputs = ("precedence.json",)

    def inputs(self, run: PlanRun) -> dict[str, Any]:
        asm = run.assembly
        meshes = {
            p: file_digest(asm.part(p).source) if asm.part(p).source else __version__
            for p in asm.part_ids
        }
        return {
            "assembly": assembly_record(asm),
            "meshes": meshes,
            "config": run.config.disassembly,
            "friction": run.config.report_friction,
        }

    def compute(self, run: PlanRun) -> None:
        c = run.config
        precedence_stage(run.assembly, run.out, c.disassembly, run.jobs, c.report_friction, run.say)

    def counts(self, run: PlanRun) -> dict[str, Any]:
        d = run._json("precedence.json")
        methods = [p["method"] for p in d["paths"].values()]
        return {
            "tiers": len(d["tiers"]),
            "edges": len(d["edges"]),
            "edges_before_reduction": len(d["raw_edges"]),
            "compliant_paths": sum(m == "compliant" for m in methods),
        }


class GraspsStage(Stage):
    name = "grasps"
    outputs = ("grasps.json",)
    upstream = ("precedence",)

    def inputs(self, run: PlanRun) -> dict[str, Any]:
        return {"workcell": run.workcell.summary(), "config": run.config.grasps}

    def compute(self, run: PlanRun) -> None:
        graph = PrecedenceGraph.from_json(run._json("precedence.json"))
        grasps_stage(
            run.assembly, run.workcell, graph, run.out, run.config.grasps, run.jobs, run.say
        )

    def counts(self, run: PlanRun) -> dict[str, Any]:
        d = run._json("grasps.json")
        parts = {
            p: {
                "candidates": len(v["candidates"]),
                "assembling": len(v["assembling"]),
                "holding": len(v["holding"]),
            }
            for p, v in d["parts"].items()
        }
        return {"per_part": parts, "grasp_pairs": d.get("stats", {}).get("pairs")}


class SequenceStage(Stage):
    name = "sequence"
    outputs = ("sequence.json",)
    upstream = ("precedence", "grasps")

    def inputs(self, run: PlanRun) -> dict[str, Any]:
        return {"config": run.config.sequence}

    def compute(self, run: PlanRun) -> None:
        _, _, written = sequence_stage(run.out, run.config.sequence, run.excluded, run.assembly)
        placed = written["pre_placed"]
        if placed["parts"] and not run.excluded:  # (said once, not on every re-plan)
            run.say(
                f"sequence: {', '.join(placed['parts'])} set on the table by hand before the "
                f"robots start ({placed['reason']})"
            )

    def counts(self, run: PlanRun) -> dict[str, Any]:
        d = run._json("sequence.json")
        solver = d["solver"]
        return {
            "steps": len(d["steps"]),
            "pre_placed": d["pre_placed"]["parts"],
            "solver": solver["id"],
            "dp_states": solver.get("states"),
            "dp_edges": solver.get("edges"),
            "objective_totals": d["objective"]["totals"],
        }


class FixtureStage(Stage):
    name = "fixture"
    outputs = ("pickup.json", "fixture.stl")
    upstream = ("sequence", "grasps")

    def inputs(self, run: PlanRun) -> dict[str, Any]:
        return {"config": run.config.fixture}

    def compute(self, run: PlanRun) -> None:
        run.start_stability_report()
        fixture_stage(
            run.out,
            run.workcell_name,
            run.config.fixture,
            run.assembly,
            run.workcell,
            run.excluded_pickups,
        )

    def counts(self, run: PlanRun) -> dict[str, Any]:
        d = run._json("pickup.json")
        return {
            "board_mm": d["board_mm"],
            "area_mm2": d["cpsat_area_mm2"],
            "maxrects_area_mm2": d["maxrects_area_mm2"],
            "material_cm3": round(d["material_volume_m3"] * 1e6, 1),
        }


class MotionStage(Stage):
    """Motion, with feedback: when a motion fails, what it names is changed and the
    stages it depends on are planned again, at most ``max_feedback_attempts`` times. A
    part that cannot be picked where it sits gets another pickup yaw (and so another place
    on the board) first, up to ``max_pickup_changes`` per grasp; then, as for any other
    failure, the grasp named (assembling or holding) is left out of the sequence search."""

    name = "motion"
    outputs = ("plan.json",)
    upstream = ("sequence", "grasps", "fixture")

    def inputs(self, run: PlanRun) -> dict[str, Any]:
        return {"config": run.config.motion}

    def compute(self, run: PlanRun) -> None:
        c = run.config
        while True:
            try:
                _, run.motion_stats = motion_stage(
                    run.out,
                    c.motion,
                    run.say,
                    run.assembly,
                    run.workcell,
                    run.jobs,
                    run.prepared_stability(),
                )
                return
            except MotionError as exc:
                if len(run.feedback) >= c.max_feedback_attempts:
                    raise
                remedy = self._remedy(run, exc)
                if remedy is None:
                    raise
                change, stages = remedy
                replanned = [s.name for s in stages]
                run.feedback.append(
                    {"failure": exc.problem, "change": change, "replanned": replanned}
                )
                run.say(f"motion: {exc.problem} Re-planning {', '.join(replanned)} {change}.")
                for stage in stages:
                    stage.compute(run)
                    run.cache.refresh_files(stage.name, stage.outputs)

    @staticmethod
    def _remedy(run: PlanRun, exc: MotionError) -> tuple[str, tuple[Stage, ...]] | None:
        """The next change for a failure (recorded in ``run``), and the stages to re-plan."""
        pickup = run._json("pickup.json")
        for role, part, gid in exc.culprits:
            if culprit_role(role)[0] == "pickup":
                tried = [e for e in run.excluded_pickups if e[:2] == (part, gid)]
                if len(tried) < run.config.max_pickup_changes:
                    k = int(pickup["parts"][part]["yaw_index"])
                    run.excluded_pickups.append((part, gid, k))
                    yaw = 180.0 * k / run.config.fixture.yaw_steps
                    return f"with a pickup yaw for {part} other than {yaw:g}°", (FixtureStage(),)
                continue
            if (role, part, gid) not in run.excluded:
                run.excluded.append((role, part, gid))
                return f"without {role} grasp {gid} of {part}", (SequenceStage(), FixtureStage())
        # the pickups of these grasps are exhausted: leave the grasps out
        for role, part, gid in exc.culprits:
            base, swapped = culprit_role(role)
            grasp = (culprit_name("assemble", swapped), part, gid)
            if base == "pickup" and grasp not in run.excluded:
                run.excluded.append(grasp)
                return f"without {grasp[0]} grasp {gid} of {part}", (
                    SequenceStage(),
                    FixtureStage(),
                )
        return None

    def counts(self, run: PlanRun) -> dict[str, Any]:
        d = run._json("plan.json")
        st = d["motion"]["stats"]
        counts = {
            "trajectories": len(d["trajectories"]),
            "rrt_calls": st["rrt_calls"],
            "path_length_rrt_rad": round(st["path_length_rrt_rad"], 3),
            "path_length_shortcut_rad": round(st["path_length_shortcut_rad"], 3),
            "path_length_smoothed_rad": round(st["path_length_smoothed_rad"], 3),
            "trajopt_calls": st["trajopt_calls"],
            "trajopt_kept": st["trajopt_kept"],
            "timing_fallbacks": st.get("timing_fallbacks"),
            "plan_duration_s": round(st["duration_s"], 2),
        }
        sched = st.get("schedule")
        if sched is not None:
            counts["sequential_duration_s"] = round(sched["robot_time_sequential_s"], 2)
            counts["overlapping_pairs"] = sched.get("overlapping_pairs", 0)
        if run.motion_stats is not None:  # planned in this run (plan.json has no seconds)
            counts["rrt_seconds"] = round(run.motion_stats["rrt_seconds"], 3)
            counts["trajopt_seconds"] = round(run.motion_stats["trajopt_seconds"], 3)
        return counts


#: the cached stages, in the order they run
PIPELINE: tuple[Stage, ...] = (
    PrecedenceStage(),
    GraspsStage(),
    SequenceStage(),
    FixtureStage(),
    MotionStage(),
)
OUTPUTS: dict[str, tuple[str, ...]] = {s.name: s.outputs for s in PIPELINE}
#: every stage of `assemblyopt plan` as stats.json reports them, in the order they run
STAGES: tuple[str, ...] = (*OUTPUTS, "validate", "viewer")


def peak_rss_mb() -> float:
    """Peak resident memory of this process and its finished children, MB (Linux)."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return round(max(own, kids) / 1024.0, 1)


def _elapsed(t0: float) -> dict[str, Any]:
    return {"seconds": round(time.perf_counter() - t0, 3), "peak_rss_mb": peak_rss_mb()}


def run_plan(
    source: str,
    out: Path,
    units: str | float = "m",
    workcell_name: str = DEFAULT_WORKCELL,
    seed: int = 0,
    jobs: int = 1,
    progress: Progress | None = None,
    config: PlanConfig | None = None,
) -> dict[str, Any]:
    """Every stage into ``out``, reusing stage outputs whose inputs have not changed.

    ``config`` (default: :meth:`PlanConfig.seeded` with ``seed``) holds every stage's
    settings. Writes stats.json (after every stage, so a failure leaves its reason) and
    returns it. Raises the failing stage's typed error; the plan is a success only if it
    validates.
    """
    t_all = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    given = load_assembly(source, units=units)
    workcell = load_workcell(workcell_name)
    config = config or PlanConfig.seeded(seed)
    say = progress or (lambda _m: None)
    pending = given.resting_orientations(max(1, config.orientations))
    tried: list[dict[str, Any]] = []
    ranking: list[dict[str, Any]] = []
    first_error: AssemblyOptError | None = None
    roles_freed: list[dict[str, Any]] = []  # where (and why) the roles were set free
    while pending:
        orientation = pending.pop(0)
        k = len(tried)  # (every orientation before this one failed)
        asm = given if orientation.is_given else given.reoriented(orientation)
        if tried:
            say(f"planning the assembly {orientation.label} (orientation {k})")
        run = PlanRun(out, asm, workcell, workcell_name, config, jobs, say)
        stats: dict[str, Any] = {
            "format": "assemblyopt.stats/1",
            "created_by": __version__,
            "assembly": asm.name,
            "source": asm.source,
            "workcell": workcell.name,
            "seed": config.motion.seed,
            "jobs": jobs,
            "orientation": orientation.to_json(),
            "orientations_tried": tried,
            "orientations_ranked": ranking,
            # parts given grasps that push them home because a sequence was stuck on them
            "push_parts": list(config.grasps.push_parts),
            # the orientation (and the reason) at which fixed roles found no sequence
            "roles_freed": roles_freed,
            "stages": {},
            "success": False,
        }

        def save(stats: dict[str, Any] = stats, run: PlanRun = run) -> None:
            stats["total_seconds"] = round(time.perf_counter() - t_all, 3)
            write_json_atomic(out / "stats.json", stats)
            run.cache.save()

        try:
            try:
                for stage in PIPELINE:
                    _run_stage(run, stage, stats, save)
            finally:  # (not asked for when the motion stage was reused or failed)
                if run.stability is not None:
                    run.stability[1].cancel()
        except ORIENTATION_DEPENDENT as exc:
            more = _to_push(run, exc) if isinstance(exc, InfeasibleSequence) else []
            if more:  # first, the stuck parts let go short of their goals, pushed home
                pushes = tuple(sorted({*config.grasps.push_parts, *more}))
                config = dataclasses.replace(
                    config, grasps=dataclasses.replace(config.grasps, push_parts=pushes)
                )
                say(f"sequence: {exc.problem} Adding grasps that push {', '.join(more)} home.")
                pending.insert(0, orientation)
                continue
            if isinstance(exc, InfeasibleSequence) and _may_free_roles(config, workcell):
                # then the roles free: the other arm may insert where this one cannot
                config = dataclasses.replace(
                    config, grasps=dataclasses.replace(config.grasps, swap_roles=True)
                )
                say(
                    f"sequence: {exc.problem} Planning the grasps of both arms' roles, "
                    "each step to choose which arm inserts."
                )
                roles_freed.append({"orientation": orientation.to_json(), "reason": exc.problem})
                pending.insert(0, orientation)
                continue
            first_error = first_error or exc
            stage = next(n for n, e in stats["stages"].items() if not e.get("success", True))
            tried.append(
                {"orientation": orientation.to_json(), "stage": stage, "reason": exc.problem}
            )
            if not pending or not _other_orientation_may_help(exc):
                if len(tried) > 1:
                    others = "; ".join(
                        f"{t['orientation']['label']}: {t['reason']}" for t in tried[1:]
                    )
                    first_error.args = (f"{first_error} (also tried {others})",)
                raise first_error from None
            say(f"{stage}: {exc.problem} Trying another resting orientation.")
            if orientation.is_given and stage != "precedence":
                pending, ranking[:] = _rank_orientations(given, run, pending)
                say(
                    "the others, fewest planned paths into the table first: "
                    + ", ".join(f"{r['label']} ({r['paths_through_table']})" for r in ranking)
                )
            continue
        if tried:
            say(f"planned with the assembly {orientation.label}")
        _validate(run, stats)
        overlaps = stats["stages"]["motion"]["counts"].get("overlapping_pairs")
        if not stats["success"] and overlaps:
            # the re-check is the judge: the same motions, one arm at a time, as planned
            say(
                "validate: with both arms moving at once the plan fails; timing it again "
                "one arm at a time"
            )
            failed = stats["stages"]["validate"]["violations"]
            run.config = dataclasses.replace(
                run.config, motion=dataclasses.replace(run.config.motion, concurrent=False)
            )
            _run_stage(run, MotionStage(), stats, save)
            _validate(run, stats)
            stats["stages"]["validate"]["concurrent_violations"] = failed
        save()
        if stats["success"]:
            _report(run, given, stats)
            save()
        return stats
    raise AssertionError("unreachable: the orientations list is never empty")


def _to_push(run: PlanRun, exc: InfeasibleSequence) -> list[str]:
    """The parts a failed sequence was stuck on that may still be pushed home: straight
    (not screwed), with assembling grasps (each meets a part already there; a part with
    none was tried for pushes already) and not tried for pushes yet."""
    grasps = run._json("grasps.json")["parts"]
    paths = run._json("precedence.json")["paths"]
    return [
        p
        for p in exc.stuck
        if p in grasps
        and p not in run.config.grasps.push_parts
        and paths[p].get("screw") is None
        and grasps[p]["assembling"]
        and "push" not in grasps[p]["rejected"]
    ]


#: failures another resting orientation of the assembly can remove (on the table, other
#: parts go first, others rest on the table, the arms reach other sides)
ORIENTATION_DEPENDENT = (DisassemblyError, InfeasibleSequence, FixtureError, MotionError)


def _may_free_roles(config: PlanConfig, workcell: Workcell) -> bool:
    """The roles are fixed, may be set free, and can be (both arms carry one gripper)."""
    one_gripper = len(workcell.gripper_names) == 1
    return config.free_roles_when_stuck and not config.grasps.swap_roles and one_gripper


def _other_orientation_may_help(exc: AssemblyOptError) -> bool:
    """A part that cannot be taken apart stays so in any orientation unless the table
    (the ground) is among what blocks it."""
    if isinstance(exc, DisassemblyError):
        return bool(exc.on_ground)
    return True


def _rank_orientations(
    given: Assembly, run: PlanRun, pending: list[Orientation]
) -> tuple[list[Orientation], list[dict[str, Any]]]:
    """``pending`` reordered by how many of the given orientation's disassembly paths
    (``run``'s precedence.json) would go into the table there, fewest first, then as
    they were (most stable first).

    An orientation no path goes into the table in keeps every path, so its precedence
    stage succeeds; one where a part must leave through the table often fails there after
    the longest search of all (car: 99 s on one, 3 s for the one it plans in).
    """
    graph = PrecedenceGraph.from_json(run._json("precedence.json"))
    eps = run.config.disassembly.penetration_eps_m
    counts = [len(paths_through_table(given, graph, o.T_planned_source, eps)) for o in pending]
    order = sorted(range(len(pending)), key=lambda i: (counts[i], i))
    ranked = [{"label": pending[i].label, "paths_through_table": counts[i]} for i in order]
    return [pending[i] for i in order], ranked


def _run_stage(run: PlanRun, stage: Stage, stats: dict[str, Any], save: Any) -> None:
    """One cached stage: reuse its files if its key and files match, else compute them."""
    t0 = time.perf_counter()
    key = stage.key(run)
    reused = run.cache.fresh(stage.name, key, stage.outputs)
    entry: dict[str, Any] = {"reused": reused}
    stats["stages"][stage.name] = entry
    if reused:
        run.say(f"{stage.name}: inputs unchanged, reusing {', '.join(stage.outputs)}")
    else:
        run.say(f"{stage.name}: running")
        run.cache.forget(stage.name)
        try:
            stage.compute(run)
        except AssemblyOptError as exc:
            entry.update(success=False, reason=str(exc), **_elapsed(t0))
            if isinstance(stage, MotionStage):
                entry.update(_feedback_record(run))
            save()
            raise
        # (the key again: the motion stage may have re-planned its upstream stages)
        run.cache.record(stage.name, stage.key(run), stage.outputs)
    entry.update(success=True, **_elapsed(t0), counts=stage.counts(run))
    if isinstance(stage, MotionStage) and not reused:
        entry.update(_feedback_record(run))
    save()


def _feedback_record(run: PlanRun) -> dict[str, Any]:
    """What the motion stage's feedback excluded and tried, for stats.json."""
    return {
        "excluded_grasps": [list(e) for e in run.excluded],
        "excluded_pickups": [list(e) for e in run.excluded_pickups],
        "feedback": {
            "attempts": len(run.feedback),
            "budget": run.config.max_feedback_attempts,
            "tried": run.feedback,
        },
    }


def _validate(run: PlanRun, stats: dict[str, Any]) -> None:
    """The independent validator on plan.json (it reloads everything from the files)."""
    t0 = time.perf_counter()
    run.say("validate: re-checking plan.json from the files")
    report = validate_plan(run.out, jobs=run.jobs)
    stats["stages"]["validate"] = {
        "reused": False,
        "success": report.ok,
        "reason": None if report.ok else f"{len(report.violations)} violation(s)",
        **_elapsed(t0),
        "counts": {
            k: v for k, v in report.to_json().items() if k not in ("ok", "seconds", "violations")
        },
        "violations": [str(v) for v in report.violations],
    }
    stats["success"] = report.ok


_REPORT_DRAWING: StepDrawing | None = None


def _pictures_task(which: slice) -> list[tuple[int, bytes]]:
    assert _REPORT_DRAWING is not None
    return _REPORT_DRAWING.pngs(which)


def _report(run: PlanRun, given: Assembly, stats: dict[str, Any]) -> None:
    """viewer.html, the step pictures and the charts of a valid plan (plan.json's part
    frames are the mesh files': ``given`` is the assembly as loaded)."""
    t0 = time.perf_counter()
    out, asm = run.out, given
    run.say("viewer: viewer.html, step pictures, charts")
    folder = PlanFolder.load(out, asm)  # read once for the page, the pictures and the chart
    if run.jobs > 1:
        # the first steps' pictures in a second process while this one writes the page
        # and draws the others (the page takes about as long as two pictures)
        # (prepared once, before the fork)
        global _REPORT_DRAWING
        _REPORT_DRAWING = drawing = StepDrawing(folder)
        split = (len(drawing.inserts) + 3) // 2
        try:
            with mp.get_context("fork").Pool(1) as pool:
                pending = pool.apply_async(_pictures_task, (slice(0, split),))
                page = write_viewer(folder)
                rest = drawing.pngs(slice(split, None))
                pictures = write_step_pictures(folder, pending.get() + rest)
        finally:
            _REPORT_DRAWING = None
    else:
        page = write_viewer(folder)
        pictures = step_pictures(folder)
    trajectories = folder.plan["trajectories"]
    write_bytes_atomic(out / "gantt.png", gantt_png(trajectories, f"{asm.name}: both arms"))
    stats["stages"]["viewer"] = {
        "reused": False,
        "success": True,
        **_elapsed(t0),
        "counts": {
            "viewer_html_mb": round(page.stat().st_size / 1e6, 2),
            "pictures": len(pictures),
        },
    }
    write_bytes_atomic(out / "stages.png", stage_timing_png(stats, f"{asm.name}: stages"))
