"""Parts and assemblies: meshes in the assembled pose, mass properties, the contact graph.

An assembly is loaded from a folder with one mesh per part (the file stem is the part id),
already in the assembled pose, or from a generator of the project (``bundled:NAME``).
Inside, everything is in SI metres; ``units`` converts on load.

Each part's frame is the assembly frame: its mesh vertices are given in assembly
coordinates, so a part's goal pose is the assembly's pose ``T_world_assembly`` and a pose
along a disassembly path is a rigid motion applied to those vertices.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import coal
import numpy as np
import trimesh
from numpy.typing import NDArray

from assemblyopt.coal_utils import bvh_from_mesh
from assemblyopt.contacts import Contact, ContactGraph, compute_contacts, natural_key
from assemblyopt.errors import (
    AssemblyNotFound,
    ConfigError,
    MeshReadError,
    NoMeshesFound,
    NonWatertightMesh,
    PartNotFound,
    PartsInterpenetrate,
)
from assemblyopt.geometry import Mat4, make_pose, pose_from_json, pose_to_json, rotation_aligning
from assemblyopt.sdf import MeshSDF

UNIT_SCALES: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}
MESH_SUFFIXES: tuple[str, ...] = (".obj", ".stl", ".ply", ".off")
#: PLA, the usual material of 3D-printed benchmark parts (kg/m³)
DEFAULT_DENSITY_KG_M3 = 1240.0
#: distance under which two parts count as touching (Fabrica's default, 0.1 cm)
DEFAULT_CONTACT_EPS_M = 1e-3
#: the assembly's largest extent outside which its scale is suspect (metres)
PLAUSIBLE_EXTENT_M = (0.005, 2.0)


class AssemblyWarning(UserWarning):
    """A problem with an assembly that the loader worked around (repair, odd scale)."""


def unit_scale(units: str | float) -> float:
    """Metres per file unit for ``"m"``, ``"cm"``, ``"mm"``, ``"in"`` or a positive number."""
    if isinstance(units, int | float) and not isinstance(units, bool):
        if units <= 0:
            raise ConfigError(f"units scale {units} is not positive.", "Pass e.g. units='cm'.")
        return float(units)
    key = str(units).strip().lower()
    if key not in UNIT_SCALES:
        raise ConfigError(
            f"unknown units {units!r}.", f"Use one of {', '.join(UNIT_SCALES)} or a number."
        )
    return UNIT_SCALES[key]


# --- parts -----------------------------------------------------------------------------


@dataclass(frozen=True)
class MassProperties:
    """Uniform-density mass properties; CoM and inertia in the part (assembly) frame."""

    mass_kg: float
    volume_m3: float
    density_kg_m3: float
    com_m: NDArray[np.float64]
    #: inertia tensor about the centre of mass, kg·m²
    inertia_kg_m2: NDArray[np.float64]

    @classmethod
    def of_mesh(cls, mesh: trimesh.Trimesh, density_kg_m3: float) -> MassProperties:
        props = mesh.mass_properties  # unit density
        volume = float(props["volume"])
        return cls(
            mass_kg=volume * density_kg_m3,
            volume_m3=volume,
            density_kg_m3=density_kg_m3,
            com_m=np.asarray(props["center_mass"], float),
            inertia_kg_m2=np.asarray(props["inertia"], float) * density_kg_m3,
        )

    def transformed(self, T: Mat4) -> MassProperties:
        """The same body moved by the rigid motion ``T``."""
        R = T[:3, :3]
        return MassProperties(
            self.mass_kg,
            self.volume_m3,
            self.density_kg_m3,
            R @ self.com_m + T[:3, 3],
            R @ self.inertia_kg_m2 @ R.T,
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "mass_kg": self.mass_kg,
            "volume_m3": self.volume_m3,
            "density_kg_m3": self.density_kg_m3,
            "com_m": self.com_m.tolist(),
            "inertia_kg_m2": self.inertia_kg_m2.tolist(),
        }


@dataclass(frozen=True, eq=False)
class Part:
    """One rigid part: a watertight mesh in metres, in the assembled pose."""

    id: str
    mesh: trimesh.Trimesh
    mass: MassProperties
    source: Path | None = None

    @property
    def bounds_m(self) -> NDArray[np.float64]:
        """(2, 3) axis-aligned bounds in the assembled pose."""
        return np.asarray(self.mesh.bounds, float)

    @property
    def extent_m(self) -> NDArray[np.float64]:
        return self.bounds_m[1] - self.bounds_m[0]

    @cached_property
    def collision_geometry(self) -> coal.BVHModelOBBRSS:
        """Coal BVH of the mesh, built once."""
        return bvh_from_mesh(self.mesh.vertices, self.mesh.faces)

    @cached_property
    def sdf(self) -> MeshSDF:
        """Exact signed distance to the mesh (part frame), built once."""
        return MeshSDF(self.mesh)


# --- assemblies ------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Orientation:
    """How the assembly rests on the table while it is built.

    ``T_planned_source`` maps the mesh files' frame (scaled to metres) to the frame the
    plan is made in: a rotation, then a shift that keeps the lowest point and the centre
    of the footprint where they were. Index 0 is the assembly as given.
    """

    index: int = 0
    T_planned_source: Mat4 = field(default_factory=lambda: np.eye(4))
    #: e.g. "as given", "turned 180° about x"
    label: str = "as given"
    #: tan of the tipping angle: how far the centre of mass is inside the support face
    #: (to its nearest edge) over its height above it; None where not computed
    stability: float | None = None

    @property
    def is_given(self) -> bool:
        return bool(np.allclose(self.T_planned_source, np.eye(4)))

    def to_json(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "label": self.label,
            "T_planned_source": pose_to_json(self.T_planned_source),
            "stability": self.stability,
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any] | None) -> Orientation:
        if not data:
            return cls()
        return cls(
            int(data["index"]),
            pose_from_json(data["T_planned_source"]),
            str(data["label"]),
            data.get("stability"),
        )


@dataclass(frozen=True, eq=False)
class Assembly:
    """Parts in their assembled pose, in metres, with their contact graph."""

    name: str
    parts: Mapping[str, Part]
    contacts: ContactGraph
    contact_eps_m: float
    source: str
    unit_scale: float = 1.0
    warnings: tuple[str, ...] = field(default=())
    orientation: Orientation = field(default_factory=Orientation)

    @property
    def part_ids(self) -> list[str]:
        return list(self.parts)

    def part(self, part_id: str) -> Part:
        """The part with this id; raises :class:`PartNotFound` listing the valid ids."""
        if part_id not in self.parts:
            raise PartNotFound(part_id, self.parts, f"assembly {self.name!r}")
        return self.parts[part_id]

    def __len__(self) -> int:
        return len(self.parts)

    @property
    def bounds_m(self) -> NDArray[np.float64]:
        b = np.array([p.bounds_m for p in self.parts.values()])
        return np.array([b[:, 0].min(axis=0), b[:, 1].max(axis=0)])

    @property
    def extent_m(self) -> NDArray[np.float64]:
        return self.bounds_m[1] - self.bounds_m[0]

    def resting_on_ground(self) -> list[str]:
        """Parts whose lowest point is within ``contact_eps`` of the assembly's lowest point
        (the table top when the assembly stands on it)."""
        z0 = float(self.bounds_m[0][2])
        return [
            p for p, part in self.parts.items() if part.bounds_m[0][2] <= z0 + self.contact_eps_m
        ]

    @property
    def total_mass_kg(self) -> float:
        return sum(p.mass.mass_kg for p in self.parts.values())

    @property
    def com_m(self) -> NDArray[np.float64]:
        """Centre of mass of all parts together."""
        masses = np.array([p.mass.mass_kg for p in self.parts.values()])
        coms = np.array([p.mass.com_m for p in self.parts.values()])
        return (masses @ coms) / masses.sum()

    def reoriented(self, orientation: Orientation) -> Assembly:
        """This assembly (as given) turned to rest as ``orientation`` says: meshes, mass
        properties and contacts moved by its ``T_planned_source``."""
        if not self.orientation.is_given:
            raise ConfigError(
                f"assembly {self.name!r} is already reoriented ({self.orientation.label}).",
                "Reorient the assembly as loaded.",
            )
        T = orientation.T_planned_source
        R = T[:3, :3]
        parts = {}
        for pid, p in self.parts.items():
            mesh = p.mesh.copy()
            mesh.apply_transform(T)
            parts[pid] = Part(pid, mesh, p.mass.transformed(T), p.source)
        contacts = {
            k: Contact(c.a, c.b, c.distance_m, c.points_m @ R.T + T[:3, 3], c.normals @ R.T)
            for k, c in self.contacts.contacts.items()
        }
        return Assembly(
            name=self.name,
            parts=parts,
            contacts=ContactGraph(self.contacts.part_ids, contacts),
            contact_eps_m=self.contact_eps_m,
            source=self.source,
            unit_scale=self.unit_scale,
            warnings=self.warnings,
            orientation=orientation,
        )

    def resting_orientations(
        self, max_count: int = 4, min_stability: float = 0.1
    ) -> list[Orientation]:
        """The orientations it can rest in on a table: the given one first, then up to
        ``max_count - 1`` others, most stable first.

        Each other one puts a face of the convex hull of all parts on the table, one whose
        polygon has the centre of mass above it with ``min_stability`` (the tangent of
        the tipping angle, margin to the nearest edge over the height) to spare; faces
        within 1° of each other count once.
        """
        from scipy.spatial import ConvexHull

        points = np.vstack([p.mesh.vertices for p in self.parts.values()])
        hull = trimesh.convex.convex_hull(points)
        com = self.com_m
        lo, hi = self.bounds_m
        anchor = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
        faces = [list(f) for f in hull.facets]
        in_facet = {int(i) for f in hull.facets for i in f}
        faces += [[i] for i in range(len(hull.faces)) if i not in in_facet]
        found: list[tuple[float, NDArray, NDArray]] = []  # (stability, normal, rotation)
        for group in faces:
            n = hull.face_normals[group[0]]
            verts = hull.vertices[np.unique(hull.faces[group])]
            R = rotation_aligning(n, [0.0, 0.0, -1.0])
            flat = verts @ R.T
            c = R @ com
            height = c[2] - flat[:, 2].min()
            if height <= 0 or len(flat) < 3:
                continue
            try:
                outline = ConvexHull(flat[:, :2])
            except Exception:  # a degenerate (collinear) face
                continue
            margin = -float(np.max(outline.equations[:, :2] @ c[:2] + outline.equations[:, 2]))
            if margin > 0:
                found.append((float(margin / height), n, R))
        found.sort(key=lambda e: (-round(e[0], 9), tuple(np.round(e[1], 9))))
        given = next((s for s, n, _ in found if n[2] < -np.cos(np.radians(1.0))), None)
        out = [Orientation(0, np.eye(4), "as given", given)]
        kept = [np.array([0.0, 0.0, -1.0])]
        for stab, n, R in found:
            if len(out) >= max_count or stab < min_stability:
                break
            if any(float(n @ k) > np.cos(np.radians(1.0)) for k in kept):
                continue
            kept.append(n)
            moved = points @ R.T
            shift = anchor - np.array(
                [
                    (moved[:, 0].min() + moved[:, 0].max()) / 2,
                    (moved[:, 1].min() + moved[:, 1].max()) / 2,
                    moved[:, 2].min(),
                ]
            )
            out.append(Orientation(len(out), make_pose(R, shift), _turn_label(R), stab))
        return out

    @classmethod
    def from_meshes(
        cls,
        name: str,
        meshes: Mapping[str, trimesh.Trimesh],
        *,
        source: str,
        unit_scale: float = 1.0,
        contact_eps_m: float = DEFAULT_CONTACT_EPS_M,
        density_kg_m3: float = DEFAULT_DENSITY_KG_M3,
        max_penetration_m: float | None = None,
        mesh_sources: Mapping[str, Path] | None = None,
    ) -> Assembly:
        """Validate meshes (in file units), scale them to metres, build parts and contacts.

        Raises :class:`NonWatertightMesh` for an open mesh trimesh cannot close and
        :class:`PartsInterpenetrate` for two parts overlapping deeper than
        ``max_penetration_m`` (default: ``contact_eps_m``).
        """
        if not meshes:
            raise NoMeshesFound(f"assembly {name!r} has no parts.", "Give at least one mesh.")
        notes: list[str] = []
        parts: dict[str, Part] = {}
        for pid in sorted(meshes, key=natural_key):
            mesh = meshes[pid].copy()
            if unit_scale != 1.0:
                mesh.apply_scale(unit_scale)
            mesh, note = _ensure_volume(mesh, pid, (mesh_sources or {}).get(pid))
            if note:
                notes.append(note)
            src = (mesh_sources or {}).get(pid)
            parts[pid] = Part(pid, mesh, MassProperties.of_mesh(mesh, density_kg_m3), src)
        extent = float(
            np.max(
                np.max([p.bounds_m[1] for p in parts.values()], axis=0)
                - np.min([p.bounds_m[0] for p in parts.values()], axis=0)
            )
        )
        lo, hi = PLAUSIBLE_EXTENT_M
        if not lo <= extent <= hi:
            hint = "units='cm' or units='mm'" if extent > hi else "units='m' with a larger scale"
            notes.append(
                f"assembly {name!r} is {extent:.4g} m across after scaling by {unit_scale:g}; "
                f"if that is not intended, pass {hint}."
            )
        graph = compute_contacts(parts, contact_eps_m)
        tolerance = contact_eps_m if max_penetration_m is None else max_penetration_m
        for contact in graph.contacts.values():
            if contact.penetration_m > tolerance:
                raise PartsInterpenetrate((contact.a, contact.b), contact.penetration_m, tolerance)
        for note in notes:
            warnings.warn(note, AssemblyWarning, stacklevel=2)
        return cls(
            name=name,
            parts=parts,
            contacts=graph,
            contact_eps_m=contact_eps_m,
            source=source,
            unit_scale=unit_scale,
            warnings=tuple(notes),
        )

    def summary(self) -> dict[str, Any]:
        """Plain-data description: parts (sizes, mass) and contact pairs."""
        return {
            "name": self.name,
            "source": self.source,
            "unit_scale": self.unit_scale,
            "contact_eps_m": self.contact_eps_m,
            "extent_m": self.extent_m.tolist(),
            "total_mass_kg": self.total_mass_kg,
            "parts": {
                pid: {
                    "mesh": str(p.source) if p.source else None,
                    "faces": len(p.mesh.faces),
                    "extent_m": p.extent_m.tolist(),
                    "mass": p.mass.to_json(),
                }
                for pid, p in self.parts.items()
            },
            "contacts": [
                {
                    "parts": [c.a, c.b],
                    "distance_m": c.distance_m,
                    "points": len(c.points_m),
                }
                for c in (self.contacts.contacts[k] for k in self.contacts.pairs())
            ],
            "warnings": list(self.warnings),
        }


def _turn_label(R: NDArray[np.float64]) -> str:
    """A rotation in words: "turned 180° about x", or its angle about an axis."""
    angle = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))
    w, V = np.linalg.eig(R)
    axis = np.real(V[:, int(np.argmin(np.abs(w - 1.0)))])
    axis = axis / np.linalg.norm(axis)
    if abs(angle - 180.0) > 1e-6:  # the sign of the axis follows the rotation's sense
        skew = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        axis = skew / np.linalg.norm(skew)
    names = {0: "x", 1: "y", 2: "z"}
    k = int(np.argmax(np.abs(axis)))
    if abs(abs(axis[k]) - 1.0) < 1e-3:
        sign = "-" if axis[k] < 0 and abs(angle - 180.0) > 1e-6 else ""
        return f"turned {angle:.0f}° about {sign}{names[k]}"
    return f"turned {angle:.0f}° about ({axis[0]:.2f}, {axis[1]:.2f}, {axis[2]:.2f})"


def _ensure_volume(
    mesh: trimesh.Trimesh, pid: str, path: Path | None
) -> tuple[trimesh.Trimesh, str | None]:
    """Return a watertight, outward-facing mesh, repairing it when trimesh can."""
    where = f"part {pid!r}" + (f" ({path})" if path else "")
    note = None
    if not mesh.is_watertight:
        fixed = mesh.copy()
        fixed.merge_vertices()
        fixed.update_faces(fixed.nondegenerate_faces())
        fixed.remove_unreferenced_vertices()
        trimesh.repair.fill_holes(fixed)
        trimesh.repair.fix_normals(fixed)
        if not fixed.is_watertight:
            raise NonWatertightMesh(
                f"{where} is not watertight ({len(mesh.faces)} faces, open edges remain "
                "after repair).",
                "Close the mesh in a CAD or mesh tool (every edge shared by two faces).",
            )
        mesh = fixed
        note = f"{where} was not watertight; repaired by merging vertices and filling holes."
    if mesh.volume < 0.0:
        mesh.invert()
    if mesh.volume <= 0.0:
        raise NonWatertightMesh(f"{where} encloses no volume.", "Check the mesh.")
    return mesh, note


def read_mesh(path: Path) -> trimesh.Trimesh:
    """Read one mesh file; raises :class:`MeshReadError` naming the file."""
    try:
        loaded = trimesh.load(path, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise MeshReadError(
            f"cannot read mesh {path}: {exc}.", "Check that the file is a valid OBJ/STL/PLY/OFF."
        ) from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MeshReadError(
            f"mesh {path} holds no triangles.", "Check that the file is a valid OBJ/STL/PLY/OFF."
        )
    return loaded


def read_assembly_config(folder: Path) -> dict[str, Any]:
    """``config.json`` of an assembly folder (``{}`` if absent)."""
    path = folder / "config.json"
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"cannot parse {path}: {exc}.", "Fix its JSON syntax.") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path} must hold a JSON object.", 'Write e.g. {"contact_eps": 0.1}.')
    known = {"contact_eps"}
    unknown = sorted(set(data) - known)
    if unknown:
        warnings.warn(f"{path}: ignoring unknown keys {unknown}", AssemblyWarning, stacklevel=2)
    eps = data.get("contact_eps")
    if eps is not None and (not isinstance(eps, int | float) or eps <= 0):
        raise ConfigError(
            f"{path}: contact_eps must be a positive number.", "E.g. 0.1 (file units)."
        )
    return data


def load_assembly(
    source: str | Path,
    units: str | float = "m",
    *,
    density_kg_m3: float = DEFAULT_DENSITY_KG_M3,
    contact_eps_m: float | None = None,
    max_penetration_m: float | None = None,
) -> Assembly:
    """Load an assembly from a mesh folder or ``bundled:NAME``.

    Args:
        source: folder with one mesh per part (OBJ/STL/PLY/OFF; stem = part id) and an
            optional ``config.json`` (``contact_eps`` in the files' units), or
            ``bundled:NAME`` for an assembly generated by the project.
        units: unit of the mesh files (``"m"``, ``"cm"``, ``"mm"``, ``"in"`` or metres per
            unit). The Fabrica benchmark is in ``"cm"``.
        density_kg_m3: uniform density for mass properties.
        contact_eps_m: overrides config.json; default 1 mm.
        max_penetration_m: deepest tolerated overlap of two parts; default ``contact_eps``.
    """
    text = str(source)
    if text.startswith("bundled:"):
        from assemblyopt.bundled import bundled_meshes

        name = text.split(":", 1)[1]
        meshes = bundled_meshes(name)
        return Assembly.from_meshes(
            name,
            meshes,
            source=text,
            unit_scale=1.0,
            contact_eps_m=contact_eps_m or DEFAULT_CONTACT_EPS_M,
            density_kg_m3=density_kg_m3,
            max_penetration_m=max_penetration_m,
        )
    folder = Path(source)
    if not folder.exists():
        raise AssemblyNotFound(
            f"assembly folder {folder} does not exist.",
            "Pass a folder with one mesh per part, or bundled:NAME (see `assemblyopt bundled`).",
        )
    if not folder.is_dir():
        raise AssemblyNotFound(f"{folder} is not a folder.", "Pass the folder holding the meshes.")
    files = sorted(
        (p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES and p.is_file()),
        key=lambda p: natural_key(p.stem),
    )
    if not files:
        raise NoMeshesFound(
            f"no mesh files ({', '.join(MESH_SUFFIXES)}) in {folder}.",
            "Put one mesh per part in the folder; the file stem is the part id.",
        )
    stems = [p.stem for p in files]
    dupes = sorted({s for s in stems if stems.count(s) > 1})
    if dupes:
        raise ConfigError(
            f"part ids {dupes} appear in more than one file in {folder}.",
            "Keep one mesh file per part id.",
        )
    scale = unit_scale(units)
    config = read_assembly_config(folder)
    eps = contact_eps_m
    if eps is None:
        eps = (
            float(config["contact_eps"]) * scale
            if "contact_eps" in config
            else DEFAULT_CONTACT_EPS_M
        )
    meshes = {p.stem: read_mesh(p) for p in files}
    return Assembly.from_meshes(
        folder.resolve().name,
        meshes,
        source=str(folder.resolve()),
        unit_scale=scale,
        contact_eps_m=eps,
        density_kg_m3=density_kg_m3,
        max_penetration_m=max_penetration_m,
        mesh_sources={p.stem: p.resolve() for p in files},
    )
