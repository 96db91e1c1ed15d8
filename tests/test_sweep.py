"""Sweeps: the spec's checks, a 4-cell sweep on the local pool (interrupted, resumed, a
worker killed and retried) and the same sweep on a local Ray instance, which must give the
same summary; one cell that plans, simulates and trains."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from assemblyopt.errors import AssemblyOptError, ConfigError
from assemblyopt.pipeline.stages import PlanConfig
from assemblyopt.sweep import load_spec, run_sweep, spec_from_dict
from assemblyopt.sweep.cell import CELL_FILE, RUNNING_FILE, pack_folder, unpack_folder
from assemblyopt.sweep.spec import plan_settings

#: four cheap cells: plate_posts (4 parts) on dual_panda, four seeds, fewer grasps
SPEC = """\
assemblies: [bundled:plate_posts]
workcells: [dual_panda]
seeds: [0, 1, 2, 3]
commands: [plan]
cpus: 1
retries: 2
plan: {settings: {grasps.max_grasps: 30, grasps.min_candidates: 10}}
"""


def write_spec(folder: Path, text: str = SPEC) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "sweep.yaml"
    path.write_text(text)
    return path


def wait_for(predicate: Any, timeout_s: float, what: str) -> Any:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def cells_done(out: Path) -> list[Path]:
    return sorted(out.glob(f"*/*/*/{CELL_FILE}"))


def results_only(summary: dict[str, Any]) -> list[dict[str, Any]]:
    return summary["cells"]


# --- the spec -----------------------------------------------------------------------------


def test_spec_checks_name_the_problem(tmp_path: Path) -> None:
    spec = load_spec(write_spec(tmp_path))
    assert [c.key for c in spec.cells()] == [f"plate_posts/dual_panda/{s}" for s in range(4)]
    assert spec.cells()[0].digest != spec.cells()[1].digest
    base = {"assemblies": ["bundled:plate_posts"], "workcells": ["dual_panda"], "seeds": [0]}
    cases = [
        ({**base, "seed": [0]}, "unknown key"),
        ({**base, "assemblies": ["bundled:nope"]}, "no bundled assembly 'nope'"),
        ({**base, "assemblies": ["no/such/folder"]}, "does not exist"),
        ({**base, "assemblies": ["bundled:peg_beam", "bundled:peg_beam"]}, "appear twice"),
        ({**base, "workcells": ["dual_nothing"]}, "dual_nothing"),
        ({**base, "seeds": [0, "one"]}, "not all integers"),
        ({**base, "commands": ["plan", "dance"]}, "unknown command"),
        ({**base, "simulate": {"trails": 3}}, "unknown option simulate.trails"),
        ({**base, "simulate": {"trials": "3"}}, "is not a int"),
        ({**base, "plan": {"settings": {"grasps.max_grasp": 3}}}, "max_grasps"),
        ({**base, "plan": {"settings": {"grasp.max_grasps": 3}}}, "no field 'grasp'"),
        ({**base, "cpus": 0}, "cpus"),
    ]
    for data, words in cases:
        with pytest.raises(AssemblyOptError) as err:  # ConfigError, UnknownWorkcell
            spec_from_dict(data, tmp_path)
        assert words in str(err.value), (data, str(err.value))


def test_plan_settings_override_nested_fields() -> None:
    config = plan_settings(PlanConfig.seeded(3), {"grasps.max_grasps": 40, "motion.seed": 9})
    assert config.grasps.max_grasps == 40 and config.motion.seed == 9
    assert config.grasps.seed == 3  # untouched fields keep their values
    assert plan_settings(PlanConfig(), {"grasps.grasp_margin": 1}).grasps.grasp_margin == 1.0
    with pytest.raises(ConfigError, match="is a str, the setting a int"):
        plan_settings(PlanConfig(), {"grasps.max_grasps": "40"})
    with pytest.raises(ConfigError, match="is a group"):
        plan_settings(PlanConfig(), {"grasps": 3})


def test_pack_and_unpack_replace_a_folder(tmp_path: Path) -> None:
    src = tmp_path / "a"
    (src / "steps").mkdir(parents=True)
    (src / "plan.json").write_text("{}")
    (src / "steps" / "0.png").write_bytes(b"\x89PNG")
    (src / RUNNING_FILE).write_text("{}")  # never shipped
    dst = tmp_path / "b"
    dst.mkdir()
    (dst / "stale.txt").write_text("old")
    unpack_folder(pack_folder(src), dst)
    assert sorted(p.relative_to(dst).as_posix() for p in dst.rglob("*")) == [
        "plan.json",
        "steps",
        "steps/0.png",
    ]
    unpack_folder(pack_folder(tmp_path / "missing"), tmp_path / "c")
    assert (tmp_path / "c").is_dir() and not any((tmp_path / "c").iterdir())


def test_cli_reports_a_bad_spec_on_one_line(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "assemblies: [bundled:plate_posts]\nseeds: [0]\n")
    cmd = [sys.executable, "-m", "assemblyopt.cli", "sweep", str(spec), "--out", str(tmp_path)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert proc.stderr.strip().count("\n") == 0, proc.stderr
    assert "'workcells' is missing" in proc.stderr
    assert not (tmp_path / "summary.json").exists()


# --- a 4-cell sweep: local pool, interrupted, resumed, a worker killed ---------------------


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The sweep run by the CLI, interrupted after its first finished cell, run again
    with one of its workers killed mid-cell; returns what the test checks."""
    root = tmp_path_factory.mktemp("sweep_local")
    spec, out = write_spec(root), root / "out"
    cmd = [sys.executable, "-m", "assemblyopt.cli", "sweep", str(spec), "--out", str(out)]
    cmd += ["--jobs", "2"]
    first = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL)
    try:
        wait_for(lambda: cells_done(out), 600, "the first finished cell")
    finally:
        os.killpg(first.pid, signal.SIGKILL)  # the driver and its workers, mid-sweep
        first.wait()
    done_before = {p: p.stat().st_mtime_ns for p in cells_done(out)}
    assert 1 <= len(done_before) < 4 and not (out / "summary.json").exists()

    t_second = time.time()
    second = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed: dict[str, Any] = {}

    def kill_one_worker() -> None:
        def running() -> list[dict[str, Any]]:
            # written by this run (the first run's killed workers left theirs behind)
            live = []
            for path in out.glob(f"*/*/*/{RUNNING_FILE}"):
                try:
                    if path.stat().st_mtime >= t_second:
                        live.append(json.loads(path.read_text()))
                except (OSError, ValueError):
                    continue
            return live

        info = wait_for(running, 300, "a running cell")[0]
        time.sleep(1.0)  # well inside its plan
        os.kill(info["pid"], signal.SIGKILL)
        killed.update(info)

    killer = threading.Thread(target=kill_one_worker, daemon=True)
    killer.start()
    stdout, stderr = second.communicate(timeout=900)
    killer.join(timeout=5)
    return {
        "out": out,
        "returncode": second.returncode,
        "stdout": stdout,
        "stderr": stderr,
        "done_before": done_before,
        "killed": killed,
        "summary": json.loads((out / "summary.json").read_text()),
    }


def test_interrupted_sweep_resumes_without_redoing_finished_cells(
    local_sweep: dict[str, Any],
) -> None:
    assert local_sweep["returncode"] == 0, local_sweep["stderr"]
    summary = local_sweep["summary"]
    assert summary["counts"] == {"cells": 4, "ok": 4, "failed": 0, "error": 0}
    assert summary["run"]["skipped"] == len(local_sweep["done_before"])
    for path, mtime in local_sweep["done_before"].items():
        assert path.stat().st_mtime_ns == mtime, f"{path} was redone"
    for cell in summary["cells"]:
        assert cell["plan"]["valid"] and cell["plan"]["steps"] == 4
        assert set(cell["plan"]["objectives"]) >= {"f1_supportive_holds", "f3_torque"}
    for name in ("summary.md", "sweep_seconds.png", "sweep_success.png"):
        assert (local_sweep["out"] / name).stat().st_size > 100
    assert "4 of 4 cells ok" in local_sweep["stdout"]


def test_a_killed_worker_is_retried(local_sweep: dict[str, Any]) -> None:
    key = local_sweep["killed"].get("cell")
    assert key, "no worker was killed"
    assert local_sweep["summary"]["run"]["attempts"][key] == 2
    assert not list(local_sweep["out"].glob(f"*/*/*/{RUNNING_FILE}"))


def test_a_second_run_skips_every_cell(local_sweep: dict[str, Any]) -> None:
    spec = load_spec(local_sweep["out"].parent / "sweep.yaml")
    summary = run_sweep(spec, local_sweep["out"], jobs=2)
    assert summary["run"]["ran"] == 0 and summary["run"]["skipped"] == 4
    assert results_only(summary) == results_only(local_sweep["summary"])


# --- the same sweep on Ray ------------------------------------------------------------------


def _ray_task_pids() -> list[int]:
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmdline = (proc / "cmdline").read_bytes()
        except OSError:
            continue
        if cmdline.startswith(b"ray::cell "):  # the task names itself "cell <key>"
            pids.append(int(proc.name))
    return pids


def test_ray_gives_the_same_summary_and_retries_a_killed_worker(
    local_sweep: dict[str, Any], tmp_path: Path
) -> None:
    ray = pytest.importorskip("ray", reason="Ray is the cluster extra (pip install '.[cluster]')")
    spec = load_spec(local_sweep["out"].parent / "sweep.yaml")
    out = tmp_path / "ray"
    # the local run's cell folders as the stage cache (each Ray task still runs its cell:
    # re-validates its plan, ships its folder both ways); one keeps its cell.json and is
    # skipped
    for i, cell in enumerate(local_sweep["summary"]["cells"]):
        shutil.copytree(local_sweep["out"] / cell["key"], out / cell["key"])
        if i > 0:
            (out / cell["key"] / CELL_FILE).unlink()
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=256 * 2**20)
    killed: list[int] = []

    def kill_one_task() -> None:
        pids = wait_for(_ray_task_pids, 300, "a Ray task")
        time.sleep(0.5)
        os.kill(pids[0], signal.SIGKILL)
        killed.append(pids[0])

    killer = threading.Thread(target=kill_one_task, daemon=True)
    killer.start()
    try:
        summary = run_sweep(spec, out, jobs=2, address="local")
    finally:
        ray.shutdown()
    killer.join(timeout=5)
    assert killed, "no Ray worker was killed"
    assert summary["run"]["skipped"] == 1 and summary["run"]["ran"] == 3
    assert summary["counts"]["ok"] == 4
    assert results_only(summary) == results_only(local_sweep["summary"])
    assert len(cells_done(out)) == 4 and (out / "summary.md").is_file()
    assert summary["seconds"][summary["cells"][1]["key"]]["plan.validate"] > 0  # it ran


# --- one cell: plan (from the stage cache), simulate, train ----------------------------------


def test_a_cell_plans_simulates_and_trains(planned: Path, tmp_path: Path) -> None:
    pytest.importorskip("stable_baselines3", reason="training needs the learn extra")
    spec_path = write_spec(
        tmp_path,
        "assemblies: [bundled:peg_beam]\nworkcells: [dual_panda]\nseeds: [0]\n"
        "commands: [plan, simulate, train]\n"
        "simulate: {trials: 1, noise_mm: 0}\n"
        "train: {steps: 64, envs: 2, eval: 4}\n",
    )
    out = tmp_path / "out"
    shutil.copytree(planned, out / "peg_beam" / "dual_panda" / "0")  # the stage cache
    summary = run_sweep(load_spec(spec_path), out, jobs=1)
    cell = summary["cells"][0]
    assert cell["status"] == "ok", cell
    assert cell["plan"]["valid"] and cell["simulate"]["trials"] == 1
    assert 0.0 <= cell["simulate"]["plan_success_rate"] <= 1.0
    assert cell["train"]["steps"] >= 64
    assert (out / "peg_beam/dual_panda/0" / cell["train"]["policy"]).is_file()
    assert "%" in (out / "summary.md").read_text()
