"""What the stage files say: reading earlier stages, and the records they share.

Each stage file identifies its assembly (:func:`assembly_record`); plan.json also carries
the workcell (:func:`workcell_record`) with everything needed to rebuild both arms.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from assemblyopt.assembly import Assembly, Orientation, load_assembly
from assemblyopt.errors import ConfigError
from assemblyopt.geometry import Mat4, pose_from_json, pose_to_json
from assemblyopt.robots import portable_urdf, robot_data_share_dir
from assemblyopt.workcell import Workcell


def read_stages(out: Path, names: tuple[str, ...]) -> dict[str, Any]:
    """The JSON of earlier stages from ``out``; a typed error names the missing ones."""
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
        "orientation": asm.orientation.to_json(),
    }


def assembly_of(record: dict[str, Any]) -> Assembly:
    """The assembly a stage file's record names, loaded and turned to its orientation."""
    asm = load_assembly(record["source"], units=record["unit_scale"])
    orientation = Orientation.from_json(record.get("orientation"))
    return asm if orientation.is_given else asm.reoriented(orientation)


def without_wall_clock(value: Any) -> Any:
    """``value`` without the wall seconds measured while planning (keys ``seconds`` and
    ``*_seconds``, at any depth): plan.json holds only what the inputs and seed decide, so
    the same run gives the same bytes; stats.json keeps the timings."""
    if isinstance(value, dict):
        return {
            k: without_wall_clock(v)
            for k, v in value.items()
            if not (k == "seconds" or k.endswith("_seconds"))
        }
    if isinstance(value, list):
        return [without_wall_clock(v) for v in value]
    return value


def workcell_name_of(record: dict[str, Any]) -> str:
    """The preset name or workcell file a stage file's ``workcell`` record was made with."""
    return record["name"] if record["source"] == "preset" else record["source"]


def assembling_grasps(sequence: dict[str, Any]) -> dict[str, tuple[Mat4, float]]:
    """Per part of sequence.json the robots place, its assembling grasp as (T_part_tcp,
    aperture m)."""
    return {
        s["part"]: (
            pose_from_json(s["assembling_grasp"]["T_part_tcp"]),
            s["assembling_grasp"]["aperture_m"],
        )
        for s in sequence["steps"]
        if s["assembling_grasp"] is not None
    }


def workcell_record(workcell: Workcell) -> dict[str, Any]:
    """The plan's ``workcell`` section: arms with everything needed to rebuild them."""
    arms = {}
    for role, r in workcell.robots.items():
        g = r.spec.gripper
        arms[role] = {
            "robot": r.name,
            "urdf": str(r.spec.urdf),
            "urdf_ref": portable_urdf(r.spec.urdf),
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
            "acceleration_limits": r.acceleration_limits.tolist(),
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
