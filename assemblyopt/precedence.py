"""The precedence graph: tiers of removable parts, edges, and each part's disassembly path.

Edges follow the plan format: ``[u, v]`` means *v must be removed before u*, equivalently
*u is assembled before v*. Poses along a path are ``T_assembly_part``: the rigid motion of
the part from its assembled pose (identity) to free.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Literal

import networkx as nx
import numpy as np
from numpy.typing import NDArray

from assemblyopt.errors import ConfigError, PartNotFound
from assemblyopt.geometry import Mat4, pose_from_json, pose_to_json

PRECEDENCE_FORMAT = "assemblyopt.precedence/1"


@dataclass(frozen=True)
class Screw:
    """A helical motion: turning about a line while advancing along it (a screw's way
    out; reversed, its way in)."""

    #: a point on the axis and its unit direction (the way out), assembly frame
    point_m: tuple[float, float, float]
    direction: tuple[float, float, float]
    #: travel per turn along ``direction``, metres; positive: a right-handed thread
    pitch_m: float
    #: turns from assembled to free
    turns: float
    #: the part it screws into (whose thread the axis was fitted to)
    mate: str = ""

    def to_json(self) -> dict[str, Any]:
        return {
            "point_m": list(self.point_m),
            "direction": list(self.direction),
            "pitch_m": self.pitch_m,
            "turns": self.turns,
            "handedness": "right" if self.pitch_m > 0 else "left",
            "mate": self.mate,
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Screw:
        return cls(
            tuple(map(float, data["point_m"])),  # type: ignore[arg-type]
            tuple(map(float, data["direction"])),  # type: ignore[arg-type]
            float(data["pitch_m"]),
            float(data["turns"]),
            str(data.get("mate", "")),
        )


@dataclass(frozen=True)
class DisassemblyPath:
    """How one part leaves the assembly: poses from assembled (identity) to free."""

    part: str
    poses: tuple[Mat4, ...]
    method: Literal["straight", "compliant", "helical"]
    #: unit directions of the path's linear segments (assembly frame); for a helical
    #: path, its axis (the way out)
    directions: tuple[tuple[float, float, float], ...]
    #: parts present when the path was planned
    obstacles: tuple[str, ...]
    seconds: float = 0.0
    #: the helical motion of a helical path (its poses sample it every few degrees)
    screw: Screw | None = None

    @property
    def length_m(self) -> float:
        p = np.array([T[:3, 3] for T in self.poses])
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0

    @property
    def insertion_direction(self) -> NDArray[np.float64]:
        """Unit direction of the last approach when the path is reversed (assembling)."""
        return -np.asarray(self.directions[0], float)

    def to_json(self) -> dict[str, Any]:
        return {
            "part": self.part,
            "method": self.method,
            "directions": [list(map(float, d)) for d in self.directions],
            "obstacles": list(self.obstacles),
            "length_m": self.length_m,
            "seconds": self.seconds,
            "screw": None if self.screw is None else self.screw.to_json(),
            "poses": [pose_to_json(T) for T in self.poses],
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> DisassemblyPath:
        return cls(
            part=str(data["part"]),
            poses=tuple(pose_from_json(p) for p in data["poses"]),
            method=data["method"],
            directions=tuple(tuple(map(float, d)) for d in data["directions"]),  # type: ignore[misc]
            obstacles=tuple(data["obstacles"]),
            seconds=float(data.get("seconds", 0.0)),
            screw=Screw.from_json(data["screw"]) if data.get("screw") else None,
        )


@dataclass(frozen=True)
class PrecedenceGraph:
    """Tiers (removed first = tier 0), edges and paths of an assembly."""

    tiers: tuple[tuple[str, ...], ...]
    edges: tuple[tuple[str, str], ...]
    paths: Mapping[str, DisassemblyPath]
    #: edges found before transitive reduction (kept for inspection)
    raw_edges: tuple[tuple[str, str], ...] = ()
    stats: Mapping[str, Any] = field(default_factory=dict)

    @property
    def parts(self) -> list[str]:
        return [p for tier in self.tiers for p in tier]

    def tier_of(self, part: str) -> int:
        for k, tier in enumerate(self.tiers):
            if part in tier:
                return k
        raise PartNotFound(part, self.parts, "the precedence graph")

    def to_networkx(self) -> nx.DiGraph:
        """Directed graph with edges u -> v meaning u is assembled before v."""
        g = nx.DiGraph()
        g.add_nodes_from(self.parts)
        g.add_edges_from(self.edges)
        return g

    @cached_property
    def _digraph(self) -> nx.DiGraph:
        return self.to_networkx()

    def assembled_before(self, part: str) -> set[str]:
        """Parts that must already be assembled when ``part`` is inserted."""
        if part not in self.paths:
            raise PartNotFound(part, self.parts, "the precedence graph")
        return set(nx.ancestors(self._digraph, part))

    def assembled_after(self, part: str) -> set[str]:
        """Parts that can only be inserted once ``part`` is in."""
        if part not in self.paths:
            raise PartNotFound(part, self.parts, "the precedence graph")
        return set(nx.descendants(self._digraph, part))

    def is_valid_order(self, order: Sequence[str]) -> bool:
        pos = {p: i for i, p in enumerate(order)}
        return all(pos[u] < pos[v] for u, v in self.edges if u in pos and v in pos)

    def to_json(self, contacts: Iterable[Mapping[str, Any]] = ()) -> dict[str, Any]:
        return {
            "format": PRECEDENCE_FORMAT,
            "tiers": [list(t) for t in self.tiers],
            "edges": [list(e) for e in self.edges],
            "raw_edges": [list(e) for e in self.raw_edges],
            "paths": {p: self.paths[p].to_json() for p in self.parts},
            "contacts": list(contacts),
            "stats": dict(self.stats),
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> PrecedenceGraph:
        if data.get("format") != PRECEDENCE_FORMAT:
            raise ConfigError(
                f"not a precedence file (format {data.get('format')!r}).",
                f"Expected {PRECEDENCE_FORMAT!r}; re-run `assemblyopt precedence`.",
            )
        return cls(
            tiers=tuple(tuple(t) for t in data["tiers"]),
            edges=tuple((str(u), str(v)) for u, v in data["edges"]),
            paths={p: DisassemblyPath.from_json(v) for p, v in data["paths"].items()},
            raw_edges=tuple((str(u), str(v)) for u, v in data.get("raw_edges", [])),
            stats=dict(data.get("stats", {})),
        )
