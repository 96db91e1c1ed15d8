"""Command line: ``assemblyopt COMMAND ...``. Errors print one line and exit non-zero.

Stage commands read an assembly (folder or ``bundled:NAME``, with ``--units``) and write
into ``--out DIR``; later stages read earlier stages' outputs from that folder.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich.console import Console
from rich.table import Table

from assemblyopt import __version__
from assemblyopt.assembly import AssemblyWarning
from assemblyopt.errors import AssemblyOptError, ConfigError
from assemblyopt.formulations.insertion import LR_SCHEDULES, POLICY_ACTIONS, POLICY_KEEPS
from assemblyopt.workcell import DEFAULT_WORKCELL

if TYPE_CHECKING:
    from assemblyopt.execute.run import ExecuteConfig

EXIT_OK, EXIT_ERROR, EXIT_USAGE = 0, 1, 2

console = Console(highlight=False, width=None if sys.stdout.isatty() else 120)
err_console = Console(stderr=True, highlight=False, width=None if sys.stderr.isatty() else 400)


def _add_assembly_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("assembly", help="folder with one mesh per part, or bundled:NAME")
    p.add_argument(
        "--units",
        default="m",
        help="unit of the mesh files: m (default), cm (Fabrica), mm, in, or metres per unit",
    )


def _units(text: str) -> str | float:
    try:
        return float(text)
    except ValueError:
        return text


def _given(**options: Any) -> dict[str, Any]:
    """The options given on the command line (the config objects hold the defaults)."""
    return {k: v for k, v in options.items() if v is not None}


def cmd_inspect(args: argparse.Namespace) -> int:
    from assemblyopt.assembly import load_assembly
    from assemblyopt.io import write_json_atomic

    t0 = time.perf_counter()
    asm = load_assembly(args.assembly, units=_units(args.units))
    seconds = time.perf_counter() - t0
    ext = asm.extent_m * 1e3
    console.print(
        f"[bold]{asm.name}[/bold]  {len(asm)} parts  extent {ext[0]:.1f} × {ext[1]:.1f} × "
        f"{ext[2]:.1f} mm  mass {asm.total_mass_kg * 1e3:.1f} g  "
        f"(contact_eps {asm.contact_eps_m * 1e3:.2f} mm, loaded in {seconds:.2f} s)"
    )
    parts = Table(title="parts", title_justify="left")
    for col in ("id", "faces", "size x × y × z (mm)", "volume (cm³)", "mass (g)", "contacts"):
        parts.add_column(col, justify="right" if col != "id" else "left")
    for pid, p in asm.parts.items():
        e = p.extent_m * 1e3
        parts.add_row(
            pid,
            str(len(p.mesh.faces)),
            f"{e[0]:.1f} × {e[1]:.1f} × {e[2]:.1f}",
            f"{p.mass.volume_m3 * 1e6:.2f}",
            f"{p.mass.mass_kg * 1e3:.1f}",
            ", ".join(asm.contacts.neighbours(pid)) or "-",
        )
    console.print(parts)
    pairs = Table(title=f"contact pairs ({len(asm.contacts.contacts)})", title_justify="left")
    for col in ("a", "b", "gap (mm)", "points"):
        pairs.add_column(col, justify="right")
    for a, b in asm.contacts.pairs():
        c = asm.contacts.contacts[(a, b)]
        pairs.add_row(a, b, f"{c.distance_m * 1e3:.3f}", str(len(c.points_m)))
    console.print(pairs)
    if args.out:
        data: dict[str, Any] = {
            "format": "assemblyopt.assembly/1",
            "created_by": __version__,
            **asm.summary(),
            "contact_details": asm.contacts.to_json(),
        }
        path = write_json_atomic(Path(args.out) / "assembly.json", data)
        console.print(f"wrote {path}")
    return EXIT_OK


def cmd_workcells(args: argparse.Namespace) -> int:
    from assemblyopt.workcell import PRESETS, load_workcell

    names = [args.name] if args.name else sorted(PRESETS)
    table = Table(title="workcells", title_justify="left")
    for col in (
        "name",
        "role",
        "robot",
        "dof",
        "gripper",
        "aperture (mm)",
        "base xyz (m)",
        "self pairs",
    ):
        table.add_column(col)
    for name in names:
        wc = load_workcell(name)
        for role, info in wc.summary()["arms"].items():
            lo, hi = info["aperture_range_m"]
            table.add_row(
                name,
                role,
                info["robot"],
                str(info["dof"]),
                info["gripper"],
                f"{lo * 1e3:.0f}–{hi * 1e3:.0f}",
                ", ".join(f"{v:.2f}" for v in info["base_xyz_m"]),
                str(info["self_collision_pairs"]),
            )
    console.print(table)
    if not args.name:
        for name, (desc, _) in sorted(PRESETS.items()):
            console.print(f"  {name}: {desc}")
    return EXIT_OK


def cmd_bundled(args: argparse.Namespace) -> int:
    from assemblyopt.bundled import BUNDLED, bundled_meshes, write_bundled

    if args.name is None:
        for name, (desc, _) in sorted(BUNDLED.items()):
            console.print(f"bundled:{name}  {desc}")
        return EXIT_OK
    if args.out is None:
        bundled_meshes(args.name)  # validates the name
        console.print("pass --out DIR to write the meshes")
        return EXIT_USAGE
    files = write_bundled(args.name, args.out)
    console.print(f"wrote {len(files)} meshes (metres) to {args.out}")
    return EXIT_OK


def cmd_precedence(args: argparse.Namespace) -> int:
    from assemblyopt.assembly import load_assembly
    from assemblyopt.pipeline.stages import precedence_stage
    from assemblyopt.solvers.disassembly import DisassemblyConfig

    out = Path(args.out)
    asm = load_assembly(args.assembly, units=_units(args.units))
    config = DisassemblyConfig(**_given(max_pushes=args.max_pushes, seed=args.seed))
    console.print(f"[bold]{asm.name}[/bold]: {len(asm)} parts, planning with {args.jobs} job(s)")
    graph, data = precedence_stage(
        asm,
        out,
        config,
        jobs=args.jobs,
        **_given(friction=args.friction),
        progress=lambda m: console.print("  " + m),
    )
    stability = data.get("stability")
    table = Table(title="tiers (removed first = 0)", title_justify="left")
    for col in ("tier", "part", "method", "direction", "length (mm)", "time (s)"):
        table.add_column(col)
    for k, tier in enumerate(graph.tiers):
        for p in tier:
            path = graph.paths[p]
            d = " → ".join("(" + ", ".join(f"{v:+.2f}" for v in s) + ")" for s in path.directions)
            table.add_row(
                str(k), p, path.method, d, f"{path.length_m * 1e3:.1f}", f"{path.seconds:.2f}"
            )
    console.print(table)
    if stability is not None:
        unstable = [s for s in stability["steps"] if not s["stands_alone"]]
        if unstable:
            for s in unstable:
                holders = ", ".join(s["stands_if_holding"]) or "no single part"
                console.print(
                    f"step {s['step']} (+{s['part']}) does not stand alone; holding {holders} "
                    "makes it stand"
                )
        else:
            console.print(
                f"every partial assembly of the order {' '.join(stability['order'])} stands "
                f"without holding (μ = {stability['friction']})"
            )
    edges = ", ".join(f"{u}→{v}" for u, v in graph.edges)
    console.print(f"edges (u assembled before v): {edges or 'none'}")
    console.print(
        f"{len(graph.tiers)} tiers, {len(graph.edges)} edges ({len(graph.raw_edges)} before "
        f"reduction) in {graph.stats['seconds']:.2f} s; wrote {out / 'precedence.json'} and "
        f"{out / 'precedence.png'}"
    )
    return EXIT_OK


def cmd_grasps(args: argparse.Namespace) -> int:
    from assemblyopt.assembly import load_assembly
    from assemblyopt.pipeline.stages import grasps_stage, load_or_plan_precedence
    from assemblyopt.solvers.grasps import GraspConfig
    from assemblyopt.workcell import load_workcell

    out = Path(args.out)
    asm = load_assembly(args.assembly, units=_units(args.units))
    workcell = load_workcell(args.workcell)
    say = lambda m: console.print("  " + m)  # noqa: E731
    graph, reused = load_or_plan_precedence(asm, out, jobs=args.jobs, progress=say)
    console.print(
        f"[bold]{asm.name}[/bold] in {workcell.name}: precedence "
        f"{'read from ' + str(out / 'precedence.json') if reused else 'planned'}; grasps with "
        f"{args.jobs} job(s)"
    )
    config = GraspConfig(
        **_given(max_grasps=args.grasps, surface_points=args.points, seed=args.seed)
    )
    result, _ = grasps_stage(asm, workcell, graph, out, config, jobs=args.jobs, progress=say)
    table = Table(title="grasps per part", title_justify="left")
    for col in (
        "part",
        "candidates",
        "assembling",
        "holding",
        "pairs (as assembled)",
        "time (s)",
        "note",
    ):
        table.add_column(col)
    for p, r in result.parts.items():
        n_pairs = sum(len(v) for (a, _), v in result.pairs.items() if a == p)
        note = "; ".join(x for x in (r.explanation("assemble"), r.explanation("hold")) if x)
        table.add_row(
            p,
            str(len(r.candidates)),
            str(len(r.assembling)),
            str(len(r.holding)),
            str(n_pairs),
            f"{r.seconds:.1f}",
            note,
        )
    console.print(table)
    console.print(
        f"{result.stats['pairs']} grasp pairs; {result.stats['seconds']:.1f} s; "
        f"wrote {out / 'grasps.json'}"
    )
    return EXIT_OK


def cmd_sequence(args: argparse.Namespace) -> int:
    from assemblyopt.pipeline import SequenceConfig
    from assemblyopt.pipeline.stages import sequence_stage

    out = Path(args.dir)
    config = SequenceConfig(
        **_given(
            solver=args.solver,
            max_assembling=args.assembling_grasps,
            max_holding=args.holding_grasps,
            stability_friction=args.stability,
        )
    )
    _, _, data = sequence_stage(out, config)
    table = Table(title="sequence (insertion order)", title_justify="left")
    levels = data["objective"]["levels"]
    for col in ("step", "part", "grasp", "held", "hold grasp", *levels):
        table.add_column(col)
    for i, s in enumerate(data["steps"]):
        table.add_row(
            str(i),
            s["part"],
            str(s["assembling_grasp"]["id"]),
            s["held"] or "-",
            "-" if s["holding_grasp"] is None else str(s["holding_grasp"]["id"]),
            *(f"{v:.3g}" for v in s["objective"]),
        )
    console.print(table)
    totals = ", ".join(
        f"{n} {v:.4g}" for n, v in zip(levels, data["objective"]["totals"], strict=True)
    )
    st = data["solver"]
    console.print(
        f"{st['id']} ({st['status']}) in {st['seconds']:.2f} s; totals: {totals}; "
        f"wrote {out / 'sequence.json'}"
    )
    return EXIT_OK


def cmd_fixture(args: argparse.Namespace) -> int:
    from assemblyopt.pipeline.stages import fixture_stage

    out = Path(args.dir)
    result, data = fixture_stage(out, args.workcell)
    table = Table(title="pickup fixture", title_justify="left")
    for col in ("part", "rect x, y, w, h (mm)", "pocket depth (mm)", "grasp centre (world, m)"):
        table.add_column(col)
    for p, pl in result.placements.items():
        table.add_row(
            p,
            ", ".join(map(str, pl.rect_mm)),
            f"{pl.depth_m * 1e3:.1f}",
            ", ".join(f"{v:.3f}" for v in pl.T_world_tcp[:3, 3]),
        )
    console.print(table)
    W, H = data["board_mm"]
    console.print(
        f"board {W} × {H} mm (MaxRects {data['maxrects_area_mm2']} mm², CP-SAT "
        f"{data['cpsat_area_mm2']} mm²), material {data['material_volume_m3'] * 1e6:.0f} cm³, "
        f"watertight {result.mesh.is_watertight}; "
        f"wrote {out / 'fixture.stl'}, pickup.json, fixture.png"
    )
    return EXIT_OK


def _stage_table(stats: dict[str, Any]) -> Table:
    table = Table(title="stages", title_justify="left")
    for col in ("stage", "result", "time (s)", "peak RSS (MB)", "figures"):
        table.add_column(col)
    for name in stats["stages"]:  # in the order they ran
        st = stats["stages"][name]
        counts = st.get("counts", {})
        figures = ", ".join(
            f"{k} {v}"
            for k, v in counts.items()
            if not isinstance(v, dict | list) and v is not None
        )
        result = "reused" if st.get("reused") else ("ok" if st.get("success") else "FAILED")
        table.add_row(
            name, result, f"{st.get('seconds', 0):.2f}", str(st.get("peak_rss_mb")), figures
        )
    return table


def cmd_plan(args: argparse.Namespace) -> int:
    from assemblyopt.pipeline import run_plan

    out = Path(args.out)
    console.print(
        f"[bold]assemblyopt plan[/bold] {args.assembly} → {out} "
        f"({args.workcell}, seed {args.seed}, {args.jobs} job(s))"
    )
    import dataclasses

    from assemblyopt.pipeline.stages import PlanConfig

    config = PlanConfig.seeded(args.seed)
    if args.fixed_base is not None:
        sequence = dataclasses.replace(config.sequence, fixed_base=args.fixed_base)
        config = dataclasses.replace(config, sequence=sequence)
    if args.orientations is not None:
        if args.orientations < 1:
            err_console.print("error: --orientations must be at least 1.")
            return EXIT_USAGE
        config = dataclasses.replace(config, orientations=args.orientations)
    if args.stability is not None:
        if args.stability < 0:
            err_console.print("error: --stability must be a friction coefficient ≥ 0.")
            return EXIT_USAGE
        sequence = dataclasses.replace(config.sequence, stability_friction=args.stability)
        config = dataclasses.replace(config, sequence=sequence)
    if args.one_arm_at_a_time:
        motion = dataclasses.replace(config.motion, concurrent=False)
        config = dataclasses.replace(config, motion=motion)
    if args.swap_roles:
        config = dataclasses.replace(
            config, grasps=dataclasses.replace(config.grasps, swap_roles=True)
        )
    if args.fixed_roles:
        if args.swap_roles:
            err_console.print("error: --swap-roles and --fixed-roles exclude each other.")
            return EXIT_USAGE
        config = dataclasses.replace(config, free_roles_when_stuck=False)
    try:
        stats = run_plan(
            args.assembly,
            out,
            units=_units(args.units),
            workcell_name=args.workcell,
            seed=args.seed,
            jobs=args.jobs,
            progress=lambda m: console.print("  " + m),
            config=config,
        )
    except AssemblyOptError:
        stats_path = out / "stats.json"
        if stats_path.is_file():
            import json

            console.print(_stage_table(json.loads(stats_path.read_text())))
        raise
    console.print(_stage_table(stats))
    for v in stats["stages"]["validate"]["violations"]:
        console.print(f"  {v}", soft_wrap=True)
    if not stats["success"]:
        err_console.print(
            f"error: the plan fails validation ({stats['stages']['validate']['reason']}); "
            f"see {out / 'stats.json'}. Re-run with another --seed, or report it.",
            soft_wrap=True,
        )
        return EXIT_ERROR
    motion = stats["stages"]["motion"]["counts"]
    if stats.get("roles_freed"):
        console.print(
            "with the arms' roles fixed no sequence exists "
            f"({stats['roles_freed'][0]['reason']}); each step chose which arm inserts",
            soft_wrap=True,
        )
    if stats["orientations_tried"]:
        console.print(
            f"the assembly is built {stats['orientation']['label']} (orientation "
            f"{stats['orientation']['index']}): as given it failed in the "
            f"{stats['orientations_tried'][0]['stage']} stage"
        )
    both = ""
    if motion.get("sequential_duration_s", motion["plan_duration_s"]) > motion["plan_duration_s"]:
        both = f" (both arms at once; {motion['sequential_duration_s']:.1f} s one at a time)"
    console.print(
        f"valid plan: {motion['trajectories']} trajectories, "
        f"{motion['plan_duration_s']:.1f} s of robot motion{both}, planned in "
        f"{stats['total_seconds']:.1f} s; wrote {out / 'plan.json'}, stats.json, fixture.stl, "
        "viewer.html, steps/, gantt.png"
    )
    return EXIT_OK


def cmd_validate(args: argparse.Namespace) -> int:
    from assemblyopt.validate import validate_plan

    out = Path(args.dir)
    report = validate_plan(out, max_violations=args.max_violations, jobs=args.jobs)
    for v in report.violations:
        console.print(str(v), soft_wrap=True)
    summary = (
        f"{report.trajectories} trajectories, {report.configurations} configurations, "
        f"{report.contacts} contacts measured (deepest {report.max_contact_depth_m * 1e3:.3f} mm) "
        f"in {report.seconds:.1f} s"
    )
    if report.ok:
        console.print(f"valid: {summary}")
        return EXIT_OK
    more = " (stopped early)" if report.truncated else ""
    err_console.print(
        f"error: {len(report.violations)} violation(s){more}: {summary}", soft_wrap=True
    )
    return EXIT_ERROR


def cmd_simulate(args: argparse.Namespace) -> int:
    from assemblyopt.sim.run import Randomisation, SimConfig, write_simulation

    if args.controller.split(":")[0] == "policy":
        # a learned policy needs tries, back-offs and a clock of its own: the execution
        # layer runs it, in the same simulated workcell
        return _execute(Path(args.dir), _execute_config(args, advisor="none", runs=args.trials))

    rand = Randomisation(placement_m=args.noise / 1e3, yaw_deg=args.yaw)
    config = SimConfig(
        trials=args.trials,
        seed=args.seed,
        controller=args.controller,
        randomisation=rand,
        fixture=args.fixture,
        jobs=args.jobs,
    )
    out = Path(args.dir)
    last = [0.0]

    def progress(what: str, t: float) -> None:
        now = time.perf_counter()
        if now - last[0] > 2.0 or t == 0.0:
            console.print(f"  {what}" + (f": t = {t:.1f} s" if t else ""), soft_wrap=True)
            last[0] = now

    result = write_simulation(out, config, progress)
    summary = result.sim["summary"]
    table = Table(title=f"simulation of {out} ({summary['trials']} trial(s), {args.controller})")
    for col in ("step", "part", "success rate", "trial 0"):
        table.add_column(col)
    first = {s["step"]: s for s in result.sim["trials"][0]["steps"]}
    for s in summary["steps"]:
        f = first[s["step"]]
        note = "ok" if f["success"] else f["failure"]
        table.add_row(str(s["step"]), s["part"], f"{s['success_rate']:.0%}", note)
    console.print(table)
    agree = summary["stability_agreement"]
    console.print(
        f"plan success {summary['plan_success_rate']:.0%}; stability model vs simulation: "
        f"{agree['agreement_rate']:.0%} agree ({agree['not_tested']} states never left "
        f"unheld, {agree['not_as_planned']} not reached as planned); real-time factor "
        f"{result.stats['real_time_factor_median']:.2f}; wrote "
        f"{out / 'sim.json'}, sim_stats.json, sim.html",
        soft_wrap=True,
    )
    return EXIT_OK if summary["plan_success_rate"] > 0 else EXIT_ERROR


def cmd_execute(args: argparse.Namespace) -> int:

    from assemblyopt.execute.run import replay_check

    out = Path(args.dir)
    if args.replay is not None:
        check = replay_check(out, args.replay)
        console.print(
            f"replayed {check['ticks']} ticks of {args.replay} in simulation: final part poses "
            f"{'match' if check['same'] else 'differ'} (largest difference "
            f"{check['max_difference_m'] * 1e3:.3g} mm)",
            soft_wrap=True,
        )
        return EXIT_OK if check["same"] else EXIT_ERROR
    record = None
    if args.backend.startswith("record:"):
        record = args.backend[len("record:") :]
        if not record:
            raise ConfigError("--backend record: names no file.", "Give it as record:FILE.")
    elif args.backend != "sim":
        raise ConfigError(
            f"unknown backend {args.backend!r}.",
            "Use sim or record:FILE (the simulation, recorded).",
        )
    return _execute(out, _execute_config(args, args.advisor, args.runs), record)


def _execute_config(args: argparse.Namespace, advisor: str, runs: int) -> ExecuteConfig:
    """The ExecuteConfig of ``execute``'s (or ``simulate --controller policy``'s) options."""
    from assemblyopt.execute.run import ExecuteConfig
    from assemblyopt.sim.run import Randomisation

    controller, _, policy_path = args.controller.partition(":")
    return ExecuteConfig(
        controller=controller,
        policy_path=policy_path or None,
        policy_actions=args.policy_actions,
        tries=args.tries,
        advisor=advisor,
        runs=runs,
        seed=args.seed,
        randomisation=Randomisation(placement_m=args.noise / 1e3, yaw_deg=args.yaw),
        jobs=args.jobs,
    )


def _execute(out: Path, config: ExecuteConfig, record: str | None = None) -> int:
    """Run, write and print an execution (progress, per-step table, summary line)."""
    from rich.progress import Progress

    from assemblyopt.execute.run import execute_plan, write_execution

    def log(line: str) -> None:
        console.print(line, soft_wrap=True, markup=False)

    with Progress(console=console, transient=True) as bar:
        task = bar.add_task("runs", total=config.runs)
        execution = execute_plan(
            out, config, record, log, lambda done, total: bar.update(task, completed=done)
        )
    path, md = write_execution(out, execution)
    s = execution["summary"]
    controller = config.controller + (f":{config.policy_path}" if config.policy_path else "")
    table = Table(
        title=f"execution of {out} ({controller}, {config.tries} tries, "
        f"advisor {config.advisor}, {s['runs']} runs)"
    )
    for col in ("step", "part", "mode", "without intervention", "placed", "mean tries"):
        table.add_column(col)
    for e in s["steps"]:
        table.add_row(
            str(e["step"]),
            e["part"],
            e["mode"],
            f"{e['without_intervention']:.0%}",
            f"{e['placed']:.0%}",
            f"{e['mean_tries']:g}",
        )
    console.print(table)
    console.print(
        f"insertion steps without intervention: {s['steps_without_intervention']:.1%} "
        f"(placed: {s['steps_placed']:.1%}); real-time factor "
        f"{execution['stats']['real_time_factor_median']:.2f}; wrote {path}, {md.name}"
        + (f", {record}" if record else ""),
        soft_wrap=True,
    )
    return EXIT_OK


def cmd_train(args: argparse.Namespace) -> int:
    try:
        from assemblyopt.sim.learn import PPOSettings, TrainConfig, train_plan
    except ImportError as exc:
        raise ConfigError(
            f"training needs the learn extra ({exc.name} is not installed).",
            "pip install 'assemblyopt[learn]' (torch CPU build, stable-baselines3, gymnasium).",
        ) from exc
    from rich.progress import Progress

    from assemblyopt.formulations.insertion import GoalOffset
    from assemblyopt.sim.insertion import InsertionEnvConfig

    env = InsertionEnvConfig(
        frame=args.frame,
        action=args.action,
        goal_offset=GoalOffset(args.noise / 1e3),
        backend=args.physics,
    )
    config = TrainConfig(
        steps=args.steps,
        seed=args.seed,
        n_envs=args.envs,
        threads=args.jobs,
        env=env,
        ppo=PPOSettings(lr_schedule=args.lr_schedule, keep=args.keep),
    )
    out = Path(args.dir)
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task(f"training {args.frame}/{args.action}", total=args.steps)

        def progress(done: int, total: int) -> None:
            bar.update(task, completed=min(done, total))

        record = train_plan(out, config, args.eval, progress)
    table = Table(title=f"insertion specialist for {out} ({args.frame}/{args.action})")
    for col in ("step", "open loop", "trained (sampled actions)", "trained (mean action)"):
        table.add_column(col)
    for name, rate in record["trained"]["per_step"].items():
        mean = record["trained_mean"]["per_step"][name]
        table.add_row(
            name, f"{record['open_loop']['per_step'][name]:.0%}", f"{rate:.0%}", f"{mean:.0%}"
        )
    console.print(table)
    console.print(
        f"{record['steps']} steps in {record['wall_s']:.0f} s "
        f"({record['steps_per_s']:.0f} steps/s); success over "
        f"{record['trained']['episodes']} randomised insertions (±{args.noise:g} mm): "
        f"open loop {record['open_loop']['success']:.0%}, trained "
        f"{record['trained']['success']:.0%} (sampled actions; mean action "
        f"{record['trained_mean']['success']:.0%}); wrote {record['policy']}",
        soft_wrap=True,
    )
    return EXIT_OK


def cmd_view(args: argparse.Namespace) -> int:
    from assemblyopt.report.viewer import plan_scene

    out = Path(args.dir)
    scene = plan_scene(out, fps=args.fps, paths=args.paths, grasps_of=args.grasps)
    if args.html:
        from assemblyopt.io import write_text_atomic

        write_text_atomic(Path(args.html), scene.static_html())
        console.print(f"wrote {args.html} ({scene.duration_s:.1f} s of plan, open it in a browser)")
        return EXIT_OK
    import meshcat

    vis = meshcat.Visualizer(zmq_url=args.zmq_url)  # starts a local server unless given one
    vis.delete()
    scene.send(vis)
    console.print(
        f"meshcat: {vis.url()}  ({scene.duration_s:.1f} s of plan; play, pause and scrub it in "
        "the Animations panel; Ctrl-C to stop)"
    )
    if args.no_wait:
        return EXIT_OK
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        return EXIT_OK


def cmd_sweep(args: argparse.Namespace) -> int:
    from rich.progress import Progress

    from assemblyopt.sweep import load_spec, run_sweep
    from assemblyopt.sweep.run import summary_table

    spec = load_spec(args.spec)
    if args.jobs < 1:
        raise ConfigError(f"--jobs {args.jobs}.", "Give at least one CPU.")
    cells = spec.cells()
    where = f"Ray at {args.address}" if args.address else f"a local pool of {args.jobs} CPU(s)"
    console.print(
        f"[bold]assemblyopt sweep[/bold] {args.spec} → {args.out}: {len(cells)} cells "
        f"({', '.join(spec.commands)}) on {where}"
    )
    with Progress(console=console) as bar:
        task = bar.add_task("cells", total=len(cells))

        def progress(event: str, cell: Any, record: dict[str, Any]) -> None:
            bar.advance(task)
            if event == "error":
                text = record["error"].strip().splitlines()[-1]
                bar.console.print(f"  [red]error[/red] {cell.key}: {text}", soft_wrap=True)
                return
            res = record["results"]
            note = res["status"] if res["status"] == "ok" else f"failed: {res['reason'][:100]}"
            spent = sum(record["seconds"].get(c, 0.0) for c in cell.commands)
            took = "" if event == "skipped" else f" in {spent:.0f} s"
            bar.console.print(
                f"  {'done before' if event == 'skipped' else 'done'} {cell.key}: {note}{took}",
                soft_wrap=True,
            )

        summary = run_sweep(spec, Path(args.out), args.jobs, args.address, progress)
    console.print("\n".join(summary_table(summary)[2:]), soft_wrap=True)
    counts = summary["counts"]
    console.print(
        f"{counts['ok']} of {counts['cells']} cells ok, {counts['failed']} failed, "
        f"{counts['error']} errors in {summary['run']['wall_s']:.0f} s; wrote "
        f"{Path(args.out) / 'summary.json'}, summary.md, sweep_seconds.png, sweep_success.png",
        soft_wrap=True,
    )
    return EXIT_OK if counts["error"] == 0 else EXIT_ERROR


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="assemblyopt", description="Dual-arm robotic assembly planning."
    )
    parser.add_argument("--version", action="version", version=f"assemblyopt {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("inspect", help="load an assembly; print parts, sizes, masses, contacts")
    _add_assembly_args(p)
    p.add_argument("--out", help="also write assembly.json into this folder")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("precedence", help="disassembly paths, tiers and precedence graph (Alg. 1)")
    _add_assembly_args(p)
    p.add_argument("--out", required=True, help="folder for precedence.json and precedence.png")
    p.add_argument("--jobs", type=int, default=1, help="processes for the parts of a tier")
    p.add_argument(
        "--max-pushes",
        type=int,
        help="work budget per part, in straight and compliant pushes (default 500)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--friction",
        type=float,
        help="friction coefficient for the gravity-stability report (default 0.5; 0: skip it)",
    )
    p.set_defaults(func=cmd_precedence)

    p = sub.add_parser("grasps", help="assembling and holding grasps, dual-arm pairs (Alg. 2-5)")
    _add_assembly_args(p)
    p.add_argument("--out", required=True, help="folder: reads precedence.json, writes grasps.json")
    p.add_argument("--workcell", default=DEFAULT_WORKCELL, help="preset name or workcell file")
    p.add_argument("--grasps", type=int, help="candidates kept per part (default 100)")
    p.add_argument("--points", type=int, help="surface points sampled per part (default 200)")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_grasps)

    p = sub.add_parser("sequence", help="optimal assembly-hold sequence and grasps (Alg. 6)")
    p.add_argument("dir", help="folder with precedence.json and grasps.json")
    p.add_argument("--solver", choices=["dp", "cpsat"], help="default dp")
    p.add_argument("--assembling-grasps", type=int, help="kept per part (lowest f3; default 10)")
    p.add_argument(
        "--holding-grasps",
        type=int,
        help="kept per part (fewest insertions obstructed, then most contacts; default 5)",
    )
    p.add_argument(
        "--stability",
        type=float,
        metavar="MU",
        help="every state the sequence passes through stands under gravity with friction MU "
        "(default 0.5; 0: no such constraint)",
    )
    p.set_defaults(func=cmd_sequence)

    p = sub.add_parser("fixture", help="pickup fixture: layout, mold STL (mm), pickup poses")
    p.add_argument("dir", help="folder with sequence.json and grasps.json")
    p.add_argument("--workcell", default=None, help="override the workcell recorded in grasps.json")
    p.set_defaults(func=cmd_fixture)

    p = sub.add_parser("plan", help="every stage end to end, then validate (writes plan.json)")
    _add_assembly_args(p)
    p.add_argument("--out", required=True, help="output folder (stage outputs are reused)")
    p.add_argument("--workcell", default=DEFAULT_WORKCELL, help="preset name or workcell file")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--jobs", type=int, default=1, help="processes for precedence, grasps and validation"
    )
    p.add_argument(
        "--fixed-base",
        metavar="PART",
        help="set this part on the table by hand before the robots start (default: only a "
        "part that must go first and that no grasp can place)",
    )
    p.add_argument(
        "--orientations",
        type=int,
        help="resting orientations of the assembly tried in turn until one plans "
        "(default 4; 1: only as given)",
    )
    p.add_argument(
        "--stability",
        type=float,
        metavar="MU",
        help="every state the plan passes through stands under gravity with friction MU "
        "(default 0.5; 0: not required, only reported)",
    )
    p.add_argument(
        "--one-arm-at-a-time",
        action="store_true",
        help="do not let the two arms' independent motions overlap in time",
    )
    p.add_argument(
        "--swap-roles",
        action="store_true",
        help="let each step decide which arm inserts and which holds (grasps are planned "
        "for both arms in both roles: about twice the grasp stage's time; by default only "
        "where fixed roles find no sequence)",
    )
    p.add_argument(
        "--fixed-roles",
        action="store_true",
        help="keep the arms' roles fixed even where that leaves no sequence",
    )
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("validate", help="re-check OUT/plan.json from its files alone")
    p.add_argument("dir", help="folder with plan.json and fixture.stl")
    p.add_argument("--max-violations", type=int, default=50)
    p.add_argument("--jobs", type=int, default=1, help="processes checking configurations")
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("simulate", help="execute OUT/plan.json in MuJoCo: per-step success")
    p.add_argument("dir", help="folder with plan.json and fixture.stl")
    p.add_argument("--trials", type=int, default=1, help="randomised trials (default 1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--noise", type=float, default=0.0, help="part placement noise on the fixture, ±mm"
    )
    p.add_argument(
        "--yaw", type=float, default=2.0, help="placement yaw noise, ±degrees (with --noise)"
    )
    p.add_argument(
        "--controller",
        default="open-loop",
        help="registered controller name, or policy[:FILE] (run by the execution layer, "
        "as `execute --controller policy`: writes execution.json)",
    )
    p.add_argument("--tries", type=int, default=1, help="tries per insertion (policy)")
    p.add_argument(
        "--policy-actions",
        choices=POLICY_ACTIONS,
        default="sample",
        help="a policy's actions: drawn from its Gaussian (seeded; default) or its mean",
    )
    p.add_argument(
        "--fixture",
        choices=("mould", "held"),
        default="mould",
        help="parts rest in the mould pockets (default) or stay put until gripped",
    )
    p.add_argument("--jobs", type=int, default=1, help="processes for trials after the first")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("train", help="train the insertion specialist of OUT/plan.json (PPO)")
    p.add_argument("dir", help="folder with plan.json")
    p.add_argument("--frame", choices=("path", "world"), default="path")
    p.add_argument("--action", choices=("residual", "nominal"), default="residual")
    p.add_argument("--steps", type=int, default=200_000, help="environment steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--envs", type=int, default=64, help="environments stepped together")
    p.add_argument("--noise", type=float, default=3.0, help="true goal offset, ±mm per axis")
    p.add_argument("--eval", type=int, default=256, help="randomised insertions to evaluate")
    p.add_argument("--jobs", type=int, default=1, help="threads stepping the physics")
    p.add_argument(
        "--lr-schedule",
        choices=LR_SCHEDULES,
        default="adaptive",
        help="PPO's learning rate: the method's KL-adaptive schedule (default), or fixed",
    )
    p.add_argument(
        "--keep",
        choices=POLICY_KEEPS,
        default="last",
        help="the policy saved: after the last update (default), or the best by the mean return "
        "of the last 100 training episodes (rl_games' best checkpoint)",
    )
    p.add_argument(
        "--physics",
        choices=("mujoco", "warp"),
        default="mujoco",
        help="MuJoCo on the CPU (default), or mujoco-warp (a GPU if there is one; the warp extra)",
    )
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "execute", help="run OUT/plan.json on a robot backend: retries, advice, interventions"
    )
    p.add_argument("dir", help="folder with plan.json (and policies/ for the policy)")
    p.add_argument(
        "--backend", default="sim", help="sim, or record:FILE (the simulation, commands recorded)"
    )
    p.add_argument(
        "--controller",
        default="open-loop",
        help="open-loop, or policy[:FILE] (default file OUT/policies/path_residual.pt)",
    )
    p.add_argument("--tries", type=int, default=1, help="tries per insertion before a person")
    p.add_argument(
        "--policy-actions",
        choices=POLICY_ACTIONS,
        default="sample",
        help="a policy's actions: drawn from its Gaussian (seeded; default) or its mean",
    )
    p.add_argument("--advisor", default="none", help="none, oracle, image or http:URL[#model]")
    p.add_argument("--runs", type=int, default=1, help="randomised runs of the whole plan")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", type=float, default=3.0, help="part placement noise, ±mm")
    p.add_argument("--yaw", type=float, default=2.0, help="placement yaw noise, ±degrees")
    p.add_argument("--jobs", type=int, default=1, help="processes for runs after the first")
    p.add_argument(
        "--replay", metavar="FILE", help="replay a recorded command stream in simulation instead"
    )
    p.set_defaults(func=cmd_execute)

    p = sub.add_parser("sweep", help="run a grid of assemblies × workcells × seeds (pool or Ray)")
    p.add_argument("spec", help="sweep spec (YAML): assemblies, workcells, seeds, commands")
    p.add_argument("--out", required=True, help="output folder: <assembly>/<workcell>/<seed>/")
    p.add_argument("--jobs", type=int, default=1, help="CPUs of the local pool (or local Ray)")
    p.add_argument(
        "--address",
        help="run on Ray: auto, HOST:PORT of a cluster, or local (a Ray instance here)",
    )
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("view", help="show a plan in meshcat (local server, or --html FILE)")
    p.add_argument("dir", help="folder with plan.json (and grasps.json for --grasps)")
    p.add_argument("--paths", action="store_true", help="draw the disassembly paths")
    p.add_argument("--grasps", metavar="PART", help="draw the grasp candidates of one part")
    p.add_argument("--fps", type=float, default=10.0, help="animation frames per second")
    p.add_argument("--html", metavar="FILE", help="write a static page instead of serving")
    p.add_argument("--zmq-url", default=None, help="an already running meshcat-server")
    p.add_argument("--no-wait", action="store_true", help="return once the scene is sent")
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("workcells", help="list workcell presets and their robots")
    p.add_argument("name", nargs="?", help="one preset or a workcell file")
    p.set_defaults(func=cmd_workcells)

    p = sub.add_parser("bundled", help="list bundled assemblies, or write one's meshes")
    p.add_argument("name", nargs="?", help="bundled assembly name")
    p.add_argument("--out", help="folder to write the meshes into")
    p.set_defaults(func=cmd_bundled)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            code = int(args.func(args))
        for w in caught:
            if issubclass(w.category, AssemblyWarning):
                err_console.print(f"warning: {w.message}", soft_wrap=True)
        return code
    except AssemblyOptError as exc:
        err_console.print(f"error: {exc}", soft_wrap=True)
        return EXIT_ERROR
    except KeyboardInterrupt:
        err_console.print("interrupted")
        return 130


if __name__ == "__main__":
    sys.exit(main())
