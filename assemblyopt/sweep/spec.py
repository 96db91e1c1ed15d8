"""A sweep as data: assemblies × workcells × seeds, and what to run in each cell.

A spec is a YAML (or JSON) file::

    assemblies:                       # folders (relative to this file) or bundled:NAME
      - bundled:peg_beam
      - {source: ../shared/assemblies/fabrica/beam, units: cm}
    workcells: [dual_panda, dual_ur5]  # presets or workcell files
    seeds: [0, 1]
    commands: [plan, simulate]         # plan, then any of simulate, train (in this order)
    cpus: 1                            # per cell: the plan's --jobs, Ray's num_cpus
    retries: 2                         # re-runs of a cell whose worker died
    plan: {orientations: 4, settings: {grasps.max_grasps: 50}}
    simulate: {trials: 10, noise_mm: 1.0}
    train: {steps: 20000, envs: 16, eval: 64, noise_mm: 3.0}

Every cell is one task; :func:`load_spec` checks everything before anything runs and
names the key at fault.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from assemblyopt import __version__
from assemblyopt.errors import ConfigError

#: what a cell can run, in the order it runs them
COMMANDS = ("plan", "simulate", "train")
_OPTIONS: dict[str, dict[str, type]] = {
    "plan": {"orientations": int, "settings": dict},
    "simulate": {
        "trials": int,
        "noise_mm": float,
        "yaw_deg": float,
        "controller": str,
        "fixture": str,
    },
    "train": {
        "steps": int,
        "envs": int,
        "eval": int,
        "noise_mm": float,
        "frame": str,
        "action": str,
        "lr_schedule": str,
        "keep": str,
    },
}
_TOP = {"assemblies", "workcells", "seeds", "commands", "cpus", "retries", *COMMANDS}


@dataclass(frozen=True)
class AssemblySource:
    """One assembly of the sweep: ``name`` is its folder in the output."""

    name: str
    source: str
    units: str = "m"


@dataclass(frozen=True)
class Cell:
    """One task: an assembly on a workcell with a seed, and the commands to run."""

    assembly: AssemblySource
    workcell: str
    seed: int
    commands: tuple[str, ...]
    options: dict[str, dict[str, Any]]
    cpus: int = 1

    @property
    def key(self) -> str:
        """``<assembly>/<workcell>/<seed>``: the cell's folder under the sweep's output."""
        return f"{self.assembly.name}/{Path(self.workcell).stem}/{self.seed}"

    def to_json(self) -> dict[str, Any]:
        return {
            "assembly": dataclasses.asdict(self.assembly),
            "workcell": self.workcell,
            "seed": self.seed,
            "commands": list(self.commands),
            "options": self.options,
            "cpus": self.cpus,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Cell:
        return cls(
            AssemblySource(**data["assembly"]),
            data["workcell"],
            int(data["seed"]),
            tuple(data["commands"]),
            data["options"],
            int(data["cpus"]),
        )

    @property
    def digest(self) -> str:
        """What the cell's results depend on (with the package version): a finished cell
        whose digest matches is not run again."""
        text = json.dumps({"cell": self.to_json(), "version": __version__}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class SweepSpec:
    """The grid: every assembly × workcell × seed runs ``commands``."""

    assemblies: tuple[AssemblySource, ...]
    workcells: tuple[str, ...]
    seeds: tuple[int, ...]
    commands: tuple[str, ...] = ("plan",)
    options: dict[str, dict[str, Any]] = field(default_factory=dict)
    cpus: int = 1
    retries: int = 2

    def cells(self) -> list[Cell]:
        """The cells in grid order (assembly, then workcell, then seed)."""
        return [
            Cell(a, w, s, self.commands, self.options, self.cpus)
            for a in self.assemblies
            for w in self.workcells
            for s in self.seeds
        ]


def _bad(problem: str, fix: str) -> ConfigError:
    return ConfigError(f"sweep spec: {problem}", fix)


def _list(data: dict[str, Any], key: str) -> list[Any]:
    """``data[key]`` as a non-empty list (a single value is a list of one)."""
    value = data.get(key)
    if value is None:
        raise _bad(f"'{key}' is missing.", f"Add a list under '{key}'.")
    value = value if isinstance(value, list) else [value]
    if not value or any(v is None for v in value):
        raise _bad(f"'{key}' must be a non-empty list.", f"Write '{key}: [...]'.")
    return value


def _assembly(item: Any, base: Path) -> AssemblySource:
    if isinstance(item, str):
        item = {"source": item}
    if not isinstance(item, dict) or "source" not in item:
        raise _bad(
            f"assembly entry {item!r} has no source.",
            "Give a folder, bundled:NAME, or {source: FOLDER, units: cm, name: NAME}.",
        )
    unknown = set(item) - {"source", "units", "name"}
    if unknown:
        raise _bad(
            f"assembly entry has unknown key(s) {sorted(unknown)}.", "Use source, units, name."
        )
    source = str(item["source"])
    if source.startswith("bundled:"):
        from assemblyopt.bundled import bundled_names

        name = source.split(":", 1)[1]
        if name not in bundled_names():
            raise _bad(
                f"no bundled assembly {name!r}.", f"Choose one of {', '.join(bundled_names())}."
            )
        default_name, units = name, str(item.get("units", "m"))
    else:
        path = Path(source).expanduser()
        path = path if path.is_absolute() else (base / path)
        if not path.is_dir():
            raise _bad(
                f"assembly folder {source!r} does not exist (looked in {path}).",
                "Paths are relative to the spec file's folder.",
            )
        source, default_name = str(path.resolve()), path.resolve().name
        units = str(item.get("units", "m"))
    return AssemblySource(str(item.get("name", default_name)), source, units)


def _options(data: dict[str, Any], command: str) -> dict[str, Any]:
    given = data.get(command) or {}
    if not isinstance(given, dict):
        raise _bad(f"'{command}' must be a mapping of options.", f"Write '{command}: {{...}}'.")
    allowed = _OPTIONS[command]
    out: dict[str, Any] = {}
    for key, value in given.items():
        if key not in allowed:
            raise _bad(
                f"unknown option {command}.{key}.",
                f"Options of {command}: {', '.join(sorted(allowed))}.",
            )
        want = allowed[key]
        if want is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, want) or (want is int and isinstance(value, bool)):
            raise _bad(
                f"{command}.{key} = {value!r} is not a {want.__name__}.",
                f"Give {command}.{key} as a {want.__name__}.",
            )
        out[key] = value
    if command == "plan" and "settings" in out:
        from assemblyopt.pipeline.stages import PlanConfig

        plan_settings(PlanConfig(), out["settings"])  # names checked now, not in a worker
    return out


def load_spec(path: str | Path) -> SweepSpec:
    """Read and check a sweep spec (YAML or JSON); relative folders are relative to it."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"sweep spec {path} does not exist.", "Give the path of a YAML file.")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise _bad(f"{path} is not valid YAML ({exc}).", "Fix the file's syntax.") from exc
    if not isinstance(data, dict):
        raise _bad(f"{path} holds no mapping.", "Write assemblies, workcells, seeds, commands.")
    return spec_from_dict(data, path.parent)


def spec_from_dict(data: dict[str, Any], base: Path | None = None) -> SweepSpec:
    """A spec from its mapping (as :func:`load_spec` reads it)."""
    base = base or Path.cwd()
    unknown = set(data) - _TOP
    if unknown:
        raise _bad(f"unknown key(s) {sorted(unknown)}.", f"Keys: {', '.join(sorted(_TOP))}.")
    assemblies = tuple(_assembly(a, base) for a in _list(data, "assemblies"))
    names = [a.name for a in assemblies]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise _bad(f"assembly name(s) {twice} appear twice.", "Give each a distinct 'name'.")
    from assemblyopt.workcell import load_workcell

    # presets by name, workcell files relative to the spec
    workcells = tuple(
        str(w) if not Path(str(w)).suffix else str((base / str(w)).resolve())
        for w in _list(data, "workcells")
    )
    for w in workcells:
        load_workcell(w)
    seeds = _list(data, "seeds")
    if not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise _bad(f"seeds {seeds} are not all integers.", "Write seeds: [0, 1, 2].")
    commands = data.get("commands", ["plan"])
    commands = [commands] if isinstance(commands, str) else commands
    bad = [c for c in commands if c not in COMMANDS]
    if bad or not commands:
        raise _bad(f"unknown command(s) {bad}.", f"Commands: {', '.join(COMMANDS)}.")
    ordered = tuple(c for c in COMMANDS if c in commands or c == "plan")
    cpus, retries = data.get("cpus", 1), data.get("retries", 2)
    if not isinstance(cpus, int) or cpus < 1 or not isinstance(retries, int) or retries < 0:
        raise _bad(f"cpus {cpus!r}, retries {retries!r}.", "cpus ≥ 1 and retries ≥ 0, integers.")
    options = {c: _options(data, c) for c in COMMANDS}
    return SweepSpec(assemblies, workcells, tuple(seeds), ordered, options, cpus, retries)


def plan_settings(config: Any, settings: dict[str, Any]) -> Any:
    """``config`` (a dataclass, e.g. :class:`PlanConfig`) with dotted-name overrides:
    ``{"grasps.max_grasps": 50, "motion.seed": 3}``. An unknown name raises a
    :class:`ConfigError` listing the valid names at that level."""
    for dotted, value in sorted(settings.items()):
        config = _replace(config, str(dotted).split("."), value, str(dotted))
    return config


def _replace(obj: Any, names: list[str], value: Any, dotted: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(obj)} if dataclasses.is_dataclass(obj) else {}
    head = names[0]
    if head not in fields:
        where = dotted[: len(dotted) - len(".".join(names))].rstrip(".") or type(obj).__name__
        raise _bad(
            f"plan setting {dotted!r}: {where} has no field {head!r}.",
            f"Fields there: {', '.join(sorted(fields)) or '(none: not a settings group)'}.",
        )
    current = getattr(obj, head)
    if len(names) > 1:
        return dataclasses.replace(obj, **{head: _replace(current, names[1:], value, dotted)})
    if dataclasses.is_dataclass(current):
        raise _bad(f"plan setting {dotted!r} is a group.", "Set one of its fields (a.b).")
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if isinstance(current, tuple) and isinstance(value, list):
        value = tuple(value)
    if current is not None and type(value) is not type(current):
        raise _bad(
            f"plan setting {dotted!r} = {value!r} is a {type(value).__name__}, "
            f"the setting a {type(current).__name__}.",
            f"Give a {type(current).__name__} (now {current!r}).",
        )
    return dataclasses.replace(obj, **{head: value})
