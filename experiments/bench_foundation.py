"""Foundation benchmark: assembly loading, kinematics and collision query speed.

Writes ``experiments/results/foundation.json`` and ``foundation.md``. Figures are medians
of repeated calls measured in one run (the machines are shared and noisy).

    .venv/bin/python experiments/bench_foundation.py [--repeats 2000]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
from common import RESULTS, benchmark_sources, write_results

from assemblyopt.assembly import load_assembly
from assemblyopt.collision import BodyGroup, CollisionChecker
from assemblyopt.formulations.kinematics import CasadiKinematics
from assemblyopt.workcell import load_workcell, preset_names


def median_us(fn, repeats: int) -> float:
    """Median wall time of one call, in microseconds (timed in batches of 10)."""
    samples = []
    for _ in range(max(1, repeats // 10)):
        t0 = time.perf_counter()
        for _ in range(10):
            fn()
        samples.append((time.perf_counter() - t0) / 10 * 1e6)
    return statistics.median(samples)


def bench_assemblies() -> list[dict]:
    sources = benchmark_sources()
    rows = []
    for src, units in sources:
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            asm = load_assembly(src, units=units)
            times.append(time.perf_counter() - t0)
        rows.append(
            {
                "assembly": asm.name,
                "parts": len(asm),
                "faces": sum(len(p.mesh.faces) for p in asm.parts.values()),
                "contact_pairs": len(asm.contacts.contacts),
                "extent_mm": [round(v * 1e3, 1) for v in asm.extent_m],
                "load_s_median": statistics.median(times),
            }
        )
    return rows


def bench_robot(name: str, asm, repeats: int) -> dict:
    """Per-call medians for the assembling arm of one workcell preset."""
    wc = load_workcell(name)
    robot, other = wc.robot("assemble"), wc.robot("hold")
    rng = np.random.default_rng(0)
    qs = [robot.random_q(rng) for _ in range(64)]
    counter = iter(range(10**9))

    def q_next():
        return qs[next(counter) % len(qs)]

    kin = CasadiKinematics.from_pinocchio(robot.arm_model)
    fk_casadi = kin.fk(robot.tcp_frame)
    jac_casadi = kin.jacobian(robot.tcp_frame)
    checker = CollisionChecker(wc.buffers_m)
    parts = BodyGroup(
        names=asm.part_ids,
        classes=["part"] * len(asm),
        geometries=[asm.part(p).collision_geometry for p in asm.part_ids],
    )
    part_poses = np.repeat(wc.T_world_assembly[None], len(asm), axis=0)
    return {
        "workcell": name,
        "robot": robot.name,
        "dof": robot.dof,
        "collision_bodies": len(robot.geometry.geometryObjects),
        "self_pairs": len(robot.self_collision_pairs),
        "fk_pinocchio_us": median_us(lambda: robot.fk(q_next()), repeats),
        "fk_casadi_us": median_us(lambda: fk_casadi(q_next()), repeats),
        "jacobian_pinocchio_us": median_us(lambda: robot.frame_jacobian(q_next()), repeats),
        "jacobian_casadi_us": median_us(lambda: jac_casadi(q_next()), repeats),
        "self_collision_us": median_us(
            lambda: checker.self_collisions(robot, q_next(), 0.04), repeats
        ),
        "robot_vs_7_parts_us": median_us(
            lambda: checker.robot_vs_bodies(robot, q_next(), 0.04, parts, part_poses), repeats
        ),
        "robot_vs_robot_us": median_us(
            lambda: checker.robot_vs_robot(robot, q_next(), 0.04, other, other.rest_q, 0.04),
            repeats,
        ),
    }


def bench_robots(repeats: int) -> list[dict]:
    asm = load_assembly("bundled:shelf_frame")
    return [bench_robot(name, asm, repeats) for name in preset_names()]


def markdown(assemblies: list[dict], robots: list[dict]) -> str:
    lines = ["# Foundation benchmark", "", "## Loading assemblies (median of 3)", ""]
    lines += [
        "| assembly | parts | faces | contact pairs | extent (mm) | load (s) |",
        "|---|---|---|---|---|---|",
    ]
    for r in assemblies:
        ext = " × ".join(f"{v:.1f}" for v in r["extent_mm"])
        lines.append(
            f"| {r['assembly']} | {r['parts']} | {r['faces']} | {r['contact_pairs']} | {ext} | "
            f"{r['load_s_median']:.2f} |"
        )
    lines += ["", "## Kinematics and collision queries (median µs per call)", ""]
    cols = [
        "fk_pinocchio_us",
        "fk_casadi_us",
        "jacobian_pinocchio_us",
        "jacobian_casadi_us",
        "self_collision_us",
        "robot_vs_7_parts_us",
        "robot_vs_robot_us",
    ]
    lines.append(
        "| workcell | robot | self pairs | "
        + " | ".join(c.removesuffix("_us") for c in cols)
        + " |"
    )
    lines.append("|---" * (3 + len(cols)) + "|")
    for r in robots:
        lines.append(
            f"| {r['workcell']} | {r['robot']} | {r['self_pairs']} | "
            + " | ".join(f"{r[c]:.1f}" for c in cols)
            + " |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2000)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    assemblies = bench_assemblies()
    robots = bench_robots(args.repeats)
    write_results(
        args.out,
        "foundation",
        {"assemblies": assemblies, "robots": robots},
        markdown(assemblies, robots).splitlines(),
    )


if __name__ == "__main__":
    main()
