"""One cell of a sweep, run in the process that calls :func:`run_cell`.

A cell folder holds the plan's files (the stage cache: a re-run reuses every stage whose
inputs are unchanged), the simulation's and the training's, and at the end ``cell.json``:
the cell, its digest, its results (deterministic: the same for the same inputs, whichever
engine ran it) and its wall-clock seconds (kept apart). While it runs, ``running.json``
names the process (pid and host), so a person or a test can find it.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import shutil
import socket
import tarfile
import time
from pathlib import Path
from typing import Any

from assemblyopt.errors import AssemblyOptError
from assemblyopt.io import write_json_atomic
from assemblyopt.sweep.spec import Cell, plan_settings

CELL_FILE = "cell.json"
RUNNING_FILE = "running.json"


def finished(cell: Cell, folder: Path) -> dict[str, Any] | None:
    """The record of ``folder/cell.json`` if it is this cell's (same digest), else None."""
    path = folder / CELL_FILE
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return record if record.get("digest") == cell.digest else None


def run_cell(cell: Cell, folder: Path) -> dict[str, Any]:
    """Run the cell's commands into ``folder`` and write ``cell.json``; return its record.

    A command that fails on its input (a typed :class:`AssemblyOptError`: the plan cannot
    be made, the plan is invalid, nothing to train) ends the cell with status "failed" and
    the reason; that is a result, and a re-run does not repeat it. Any other exception
    propagates (the engine retries or reports it) and leaves no ``cell.json``.
    """
    folder.mkdir(parents=True, exist_ok=True)
    (folder / CELL_FILE).unlink(missing_ok=True)
    write_json_atomic(
        folder / RUNNING_FILE, {"pid": os.getpid(), "host": socket.gethostname(), "cell": cell.key}
    )
    results: dict[str, Any] = {"status": "ok"}
    seconds: dict[str, float] = {}
    try:
        for command in cell.commands:
            t0 = time.perf_counter()
            try:
                results[command] = _COMMANDS[command](cell, folder, seconds)
            except AssemblyOptError as exc:
                results.update(status="failed", failed_command=command, reason=str(exc))
                break
            finally:
                seconds[command] = round(time.perf_counter() - t0, 3)
            if command == "plan" and not results["plan"]["valid"]:
                results.update(
                    status="failed", failed_command="plan", reason=results["plan"]["reason"]
                )
                break
    finally:
        (folder / RUNNING_FILE).unlink(missing_ok=True)
    record = {
        "cell": cell.to_json(),
        "key": cell.key,
        "digest": cell.digest,
        "results": results,
        "seconds": seconds,
    }
    write_json_atomic(folder / CELL_FILE, record)
    return record


def _plan(cell: Cell, folder: Path, seconds: dict[str, float]) -> dict[str, Any]:
    from assemblyopt.pipeline import run_plan
    from assemblyopt.pipeline.stages import PlanConfig

    options = cell.options.get("plan", {})
    config = plan_settings(PlanConfig.seeded(cell.seed), options.get("settings", {}))
    if "orientations" in options:
        config = dataclasses.replace(config, orientations=options["orientations"])
    try:
        stats = run_plan(
            cell.assembly.source,
            folder,
            units=cell.assembly.units,
            workcell_name=cell.workcell,
            seed=cell.seed,
            jobs=cell.cpus,
            config=config,
        )
    except AssemblyOptError:
        _stage_seconds(folder, seconds)
        raise
    _stage_seconds(folder, seconds)
    validate = stats["stages"]["validate"]
    out: dict[str, Any] = {"valid": bool(stats["success"]), "reason": validate.get("reason", "")}
    if stats["success"]:
        plan = json.loads((folder / "plan.json").read_text())
        motion = stats["stages"]["motion"]["counts"]
        out.update(
            objectives=plan["objective"]["terms"],
            steps=len(plan["sequence"]["steps"]),
            trajectories=motion["trajectories"],
            robot_motion_s=motion["plan_duration_s"],
            orientation=(stats.get("orientation") or {}).get("index", 0),
        )
    return out


def _stage_seconds(folder: Path, seconds: dict[str, float]) -> None:
    path = folder / "stats.json"
    if path.is_file():
        stages = json.loads(path.read_text()).get("stages", {})
        for name, stage in stages.items():
            seconds[f"plan.{name}"] = round(float(stage.get("seconds", 0.0)), 3)


def _simulate(cell: Cell, folder: Path, seconds: dict[str, float]) -> dict[str, Any]:
    from assemblyopt.sim.run import Randomisation, SimConfig, write_simulation

    o = cell.options.get("simulate", {})
    rand = Randomisation(placement_m=o.get("noise_mm", 1.0) / 1e3, yaw_deg=o.get("yaw_deg", 2.0))
    config = SimConfig(
        trials=o.get("trials", 1),
        seed=cell.seed,
        controller=o.get("controller", "open-loop"),
        randomisation=rand,
        fixture=o.get("fixture", "mould"),
        jobs=cell.cpus,
    )
    summary = write_simulation(folder, config).sim["summary"]
    return {
        "trials": summary["trials"],
        "noise_mm": o.get("noise_mm", 1.0),
        "plan_success_rate": summary["plan_success_rate"],
        "step_success_rate": _mean([s["success_rate"] for s in summary["steps"]]),
        "steps": {f"{s['step']}:{s['part']}": s["success_rate"] for s in summary["steps"]},
        "stability_agreement": summary["stability_agreement"].get("agreement_rate"),
    }


def _train(cell: Cell, folder: Path, seconds: dict[str, float]) -> dict[str, Any]:
    try:
        from assemblyopt.sim.learn import PPOSettings, TrainConfig, train_plan
    except ImportError as exc:
        from assemblyopt.errors import ConfigError

        raise ConfigError(
            f"the sweep's train command needs the learn extra ({exc.name} is missing).",
            "pip install 'assemblyopt[learn]'.",
        ) from exc
    from assemblyopt.formulations.insertion import GoalOffset
    from assemblyopt.sim.insertion import InsertionEnvConfig

    o = cell.options.get("train", {})
    env = InsertionEnvConfig(
        frame=o.get("frame", "path"),
        action=o.get("action", "residual"),
        goal_offset=GoalOffset(o.get("noise_mm", 3.0) / 1e3),
    )
    config = TrainConfig(
        steps=o.get("steps", 200_000),
        seed=cell.seed,
        n_envs=o.get("envs", 64),
        threads=cell.cpus,
        env=env,
        ppo=PPOSettings(lr_schedule=o.get("lr_schedule", "adaptive"), keep=o.get("keep", "last")),
    )
    record = train_plan(folder, config, o.get("eval", 256))
    return {
        "steps": record["steps"],
        "open_loop_success": record["open_loop"]["success"],
        "trained_success": record["trained"]["success"],
        "policy": Path(os.path.relpath(record["policy"], folder)).as_posix(),
    }


_COMMANDS = {"plan": _plan, "simulate": _simulate, "train": _train}


def _mean(values: list[float]) -> float | None:
    return round(sum(values) / len(values), 6) if values else None


# --- moving a cell folder between machines (a Ray cluster shares no file system) ---------


def pack_folder(folder: Path) -> bytes:
    """The files of ``folder`` as a gzipped tar (empty if there is no folder)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz", compresslevel=3) as tar:
        if folder.is_dir():
            for path in sorted(folder.rglob("*")):
                if path.is_file() and path.name != RUNNING_FILE:
                    tar.add(path, arcname=path.relative_to(folder).as_posix(), recursive=False)
    return buf.getvalue()


def unpack_folder(data: bytes, folder: Path) -> None:
    """Replace ``folder`` by the files of :func:`pack_folder`'s ``data`` (the new folder is
    complete before it takes the old one's place)."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    fresh = folder.with_name(f".{folder.name}.incoming")
    old = folder.with_name(f".{folder.name}.old")
    for p in (fresh, old):
        shutil.rmtree(p, ignore_errors=True)
    fresh.mkdir()
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
        tar.extractall(fresh, filter="data")
    if folder.exists():
        folder.rename(old)
    fresh.rename(folder)
    shutil.rmtree(old, ignore_errors=True)
