"""Convex decomposition of part meshes for the physics scene (CoACD), cached by digest.

MuJoCo collides meshes as their convex hulls, so a part with a hole must be split into
convex pieces for the hole to exist in simulation. :func:`convex_pieces` runs ``coacd``
once per (mesh, settings) and keeps the pieces in the user cache folder
(``$ASSEMBLYOPT_CACHE``, else ``$XDG_CACHE_HOME/assemblyopt``, else
``~/.cache/assemblyopt``), under ``coacd/<digest>.npz``.

CoACD has no bound on its own work and, on some inputs, keeps splitting pieces without end
(a 40 × 30 × 35 mm cell of cooling_manifold's plate: its waiting pool doubles every
iteration, while the mirror-image cell 0.2 mm away finishes in 6 s). Each run is therefore
made in a child process whose progress log is read and which is stopped once it has
examined ``DecompositionConfig.max_pieces_examined`` pieces; a cell that exceeds the budget
is halved across its longest edge and each half decomposed (at most ``max_splits`` times),
and a cell still over budget then is kept as its convex hull. The budget counts work, not
seconds, so the result does not depend on the machine's load.

CoACD's pieces are not within the part: on the shared assemblies they stick out by
0.2-0.4 mm (a piece's hull bridges the curve of a bore), as much as the parts' clearances,
so pegs jammed in holes that the CAD leaves open. Each piece is therefore measured against
the part (:func:`excess_m`: the outside distance of its surface samples) and, when it
sticks out by more than ``max_excess_m``, replaced by the hulls of the two parts of the
material under it, cut where that helps most (:func:`_refine`), recursively. CoACD's raw
pieces and the refined ones are cached apart, so a change of tolerance does not rerun it.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path
from typing import TYPE_CHECKING

import igl
import numpy as np
import trimesh
from numpy.typing import NDArray

from assemblyopt.io import write_bytes_atomic

if TYPE_CHECKING:
    import manifold3d as mf


def cache_dir() -> Path:
    """The user cache folder of assemblyopt (created on first write)."""
    env = os.environ.get("ASSEMBLYOPT_CACHE")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "assemblyopt"


@dataclass(frozen=True)
class DecompositionConfig:
    """CoACD settings (see the coacd README). ``threshold`` is the largest concavity a
    piece may keep, relative to the bounding-box diagonal of what is decomposed."""

    threshold: float = 0.02
    #: the part is first cut into cells of at most this edge (m), each decomposed on its
    #: own: CoACD's threshold is relative to the size of what it decomposes, so a long
    #: part would otherwise keep concavities (filled holes) of its length × threshold
    cell_m: float = 0.05
    max_hulls: int = -1
    preprocess_resolution: int = 50
    max_hull_vertices: int = 64
    #: CoACD's manifold preprocessing remeshes on a voxel grid: off for watertight parts
    #: (the domain guarantees it), so that holes are not first blurred by the voxels
    preprocess: str = "off"
    seed: int = 0
    #: CoACD's work budget per run: pieces it may examine (the sum of its waiting pools;
    #: the cells of the shared assemblies' parts that finish take 1-163)
    max_pieces_examined: int = 400
    #: how many times a cell over budget may be halved before it is kept as its hull
    max_splits: int = 3
    #: a piece may stick out of the part by at most this (m): CoACD's pieces reached
    #: 0.2-0.4 mm out of the shared parts, into holes of 0.2-0.25 mm clearance; a piece
    #: further out is replaced by the hulls of the halves of the material under it
    max_excess_m: float = 5e-5
    #: how many times a piece may be halved so
    max_refinements: int = 4


@dataclass(frozen=True)
class ConvexPieces:
    """A mesh as convex pieces (vertices (n, 3) m, faces (m, 3)), in the mesh's frame."""

    pieces: tuple[tuple[NDArray[np.float64], NDArray[np.int32]], ...]
    digest: str
    #: seconds CoACD took when the pieces were made (0 if the pieces predate timing)
    seconds: float
    cached: bool
    #: cells halved because CoACD exceeded its budget on them
    splits: int
    #: cells kept as their convex hull (over budget after ``max_splits`` halvings)
    hull_fallbacks: int
    #: pieces that stuck out of the part and were replaced by their halves' hulls
    refined: int

    def __len__(self) -> int:
        return len(self.pieces)


def _solid(V: NDArray, F: NDArray) -> mf.Manifold:
    """The closed mesh (V, F) as a manifold3d solid."""
    import manifold3d as mf

    # fresh C-ordered copies: manifold3d refused (TypeError) the arrays its own to_mesh returned
    V32, F32 = np.array(V, np.float32, order="C"), np.array(F, np.uint32, order="C")
    mesh = mf.Mesh(vert_properties=V32, tri_verts=F32)
    return mf.Manifold(mesh)


def _arrays(solid: mf.Manifold) -> tuple[NDArray, NDArray] | None:
    """A manifold3d solid as (vertices, faces), None if it is empty."""
    mesh = solid.to_mesh()
    if len(mesh.tri_verts) == 0:
        return None
    return np.asarray(mesh.vert_properties[:, :3], float), np.asarray(mesh.tri_verts)


def _cells(mesh: trimesh.Trimesh, cell_m: float) -> list[tuple[NDArray, NDArray]]:
    """The mesh cut into the cells of a grid over its bounds (edges ≤ ``cell_m``),
    each cell's piece as a closed mesh (manifold3d booleans)."""
    import manifold3d as mf

    V = np.asarray(mesh.vertices, np.float64)
    F = np.asarray(mesh.faces, np.uint32)
    solid = _solid(V, F)
    if solid.status() != mf.Error.NoError or solid.is_empty():
        return [(V, F.astype(np.int32))]  # not a manifold to cut: decompose it whole
    lo, hi = mesh.bounds
    n = np.maximum(np.ceil((hi - lo) / cell_m - 1e-9).astype(int), 1)
    edges = [np.linspace(lo[k] - 1e-4, hi[k] + 1e-4, n[k] + 1) for k in range(3)]
    out = []
    for i in range(n[0]):
        for j in range(n[1]):
            for k in range(n[2]):
                a = np.array([edges[0][i], edges[1][j], edges[2][k]])
                b = np.array([edges[0][i + 1], edges[1][j + 1], edges[2][k + 1]])
                box = mf.Manifold.cube((b - a).tolist()).translate(a.tolist())
                piece = _arrays(solid ^ box)
                if piece is not None:
                    out.append(piece)
    return out


_REFINEMENT = ("max_excess_m", "max_refinements")
#: the refinement's own version, digested with its settings: change it with its code
_REFINE_VERSION = 7


def _settings_key(config: DecompositionConfig, refined: bool) -> str:
    """The settings as digested: CoACD's own alone (the cache of its raw pieces, as it was
    before refinement existed), or all of them."""
    fields = [f for f in config.__dataclass_fields__ if refined or f not in _REFINEMENT]
    key = f"DecompositionConfig({', '.join(f'{f}={getattr(config, f)!r}' for f in fields)})"
    return key + f"; refinement {_REFINE_VERSION}" if refined else key


def mesh_digest(mesh: trimesh.Trimesh, config: DecompositionConfig, refined: bool = True) -> str:
    """Digest of the mesh's geometry (to 0.1 µm), the settings and the coacd version
    (``refined=False``: CoACD's settings only, the key of its raw pieces)."""
    h = hashlib.sha256()
    h.update(np.round(np.asarray(mesh.vertices, float), 7).tobytes())
    h.update(np.asarray(mesh.faces, np.int64).tobytes())
    h.update(_settings_key(config, refined).encode())
    h.update(version("coacd").encode())
    return h.hexdigest()[:32]


def _load_pieces(path: Path, digest: str) -> ConvexPieces:
    with np.load(path) as z:
        n = int(z["count"])
        pieces = tuple((z[f"v{i}"], z[f"f{i}"]) for i in range(n))
        splits, hulls = int(z["splits"]), int(z["hulls"])
        refined = int(z["refined"]) if "refined" in z else 0
        return ConvexPieces(pieces, digest, float(z["seconds"]), True, splits, hulls, refined)


def _save_pieces(path: Path, p: ConvexPieces) -> None:
    buf = io.BytesIO()
    arrays = {f"v{i}": V for i, (V, _) in enumerate(p.pieces)}
    arrays |= {f"f{i}": F for i, (_, F) in enumerate(p.pieces)}
    np.savez_compressed(
        buf,
        count=len(p.pieces),
        seconds=p.seconds,
        splits=p.splits,
        hulls=p.hull_fallbacks,
        refined=p.refined,
        **arrays,
    )
    write_bytes_atomic(path, buf.getvalue())


def excess_m(mesh: trimesh.Trimesh, V: NDArray, F: NDArray) -> float:
    """How far (m) the convex piece (V, F) sticks out of ``mesh``: the largest outside
    distance of its vertices, face centres and surface samples (one per mm², 200-2000)."""
    return _excess(mesh, V, F)[0]


def _excess(mesh: trimesh.Trimesh, V: NDArray, F: NDArray) -> tuple[float, NDArray]:
    """(excess m, the point furthest out)."""
    piece = trimesh.Trimesh(np.asarray(V, float), np.asarray(F, np.int64), process=False)
    n = int(np.clip(piece.area / 1e-6, 200, 2000))
    samples, _ = trimesh.sample.sample_surface(piece, n, seed=0)
    points = np.vstack([piece.vertices, samples, piece.triangles_center])
    outside = outside_m(mesh, points)
    k = int(np.argmax(outside))
    return float(max(0.0, outside[k])), points[k]


def outside_m(mesh: trimesh.Trimesh, points: NDArray) -> NDArray[np.float64]:
    """Signed distance (m) of ``points`` to the closed ``mesh``, > 0 outside: libigl's
    exact distance with pseudonormal signs (45x trimesh's)."""
    return igl.signed_distance(
        np.asarray(points, float),
        np.asarray(mesh.vertices, float),
        np.asarray(mesh.faces, np.int64),
        igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_PSEUDONORMAL,
    )[0]


def _hull(V: NDArray) -> tuple[NDArray, NDArray] | None:
    hull = trimesh.Trimesh(np.asarray(V, float)).convex_hull
    if hull.volume <= 0.0 or len(hull.vertices) < 4:
        return None  # a flat sliver: no volume to collide with
    return np.asarray(hull.vertices, float), np.asarray(hull.faces, np.int32)


def _refine(
    mesh: trimesh.Trimesh,
    material: mf.Manifold,
    piece: tuple[NDArray, NDArray],
    config: DecompositionConfig,
    depth: int,
    counts: list[int],
    excess: tuple[float, NDArray] | None = None,
) -> list[tuple[NDArray, NDArray]]:
    """``piece`` (the hull of ``material``, the part's material it stands for) if it lies
    within the part to ``max_excess_m``; else the refined hulls of the two parts of the
    material cut by whichever of six planes (normal to each axis, through the point
    furthest out or the middle) leaves them sticking out least (``counts[2]`` gains the
    cuts; a cut that does not lower the excess yet may let the next one). The material is
    cut as a solid, never rebuilt from a hull, so no volume is lost."""
    ex, worst = excess if excess is not None else _excess(mesh, *piece)
    if depth == 0 or ex <= config.max_excess_m:
        return [piece]
    arrays = _arrays(material)
    if arrays is None:
        return [piece]
    lo, hi = arrays[0].min(axis=0), arrays[0].max(axis=0)
    best: tuple[float, list] | None = None
    for axis in range(3):
        for at in (worst[axis], 0.5 * (lo[axis] + hi[axis])):
            if not lo[axis] + 1e-5 < at < hi[axis] - 1e-5:
                continue
            scored = []
            for sign in (1.0, -1.0):
                normal = [0.0, 0.0, 0.0]
                normal[axis] = sign
                part = material.trim_by_plane(normal, sign * at)
                part_arrays = _arrays(part)
                hull = None if part_arrays is None else _hull(part_arrays[0])
                if hull is not None:
                    scored.append((part, hull, _excess(mesh, *hull)))
            if len(scored) < 2:
                continue  # a cut that loses a side (a sliver without volume) is no cut
            top = max(e[0] for _, _, e in scored)
            if best is None or top < best[0] - 1e-9:
                best = (top, scored)
    if best is None:
        return [piece]
    counts[2] += 1
    out = []
    for part, hull, e in best[1]:
        out += _refine(mesh, part, hull, config, depth - 1, counts, e)
    return out


def _merge(
    mesh: trimesh.Trimesh, pieces: list[tuple[NDArray, NDArray]], config: DecompositionConfig
) -> tuple[list[tuple[NDArray, NDArray]], int]:
    """Greedy merging of touching pieces (bounding boxes within 0.01 mm) whose joint hull
    still lies within the part to ``max_excess_m``: fewer, larger pieces (the cost of
    MuJoCo's narrow phase grows with the pairs of pieces near each other). Returns the
    pieces and the number of merges."""
    out = [p for p in pieces]
    lo = np.array([p[0].min(axis=0) for p in out]).reshape(-1, 3)
    hi = np.array([p[0].max(axis=0) for p in out]).reshape(-1, 3)
    alive = np.ones(len(out), bool)
    merges = 0
    i = 0
    while i < len(out):
        if not alive[i]:
            i += 1
            continue
        grown = False
        near = np.all((lo <= hi[i] + 1e-5) & (hi >= lo[i] - 1e-5), axis=1) & alive
        near[: i + 1] = False
        for j in np.nonzero(near)[0]:
            hull = _hull(np.vstack([out[i][0], out[j][0]]))
            if hull is None or _excess(mesh, *hull)[0] > config.max_excess_m:
                continue
            out[i] = hull
            lo[i], hi[i] = hull[0].min(axis=0), hull[0].max(axis=0)
            alive[j] = False
            merges += 1
            grown = True
            break
        if not grown:
            i += 1
    return [p for p, a in zip(out, alive, strict=True) if a], merges


def convex_pieces(mesh: trimesh.Trimesh, config: DecompositionConfig | None = None) -> ConvexPieces:
    """The convex pieces of ``mesh`` (metres), from the cache or made now: CoACD's pieces
    (cached on their own), each then kept within the part (:func:`_refine`)."""
    config = config or DecompositionConfig()
    digest = mesh_digest(mesh, config)
    path = cache_dir() / "coacd" / f"{digest}.npz"
    if path.is_file():
        return _load_pieces(path, digest)
    raw_digest = mesh_digest(mesh, config, refined=False)
    raw_path = cache_dir() / "coacd" / f"{raw_digest}.npz"
    if raw_path.is_file():
        raw = _load_pieces(raw_path, raw_digest)
    else:
        start = time.perf_counter()
        found: list[tuple[NDArray, NDArray]] = []
        counts = [0, 0]  # splits, hull fallbacks
        for V, F in _cells(mesh, config.cell_m):
            found += _decompose_cell(V, F, config, config.max_splits, counts)
        hulls = [h for V, _ in found if (h := _hull(V)) is not None]
        raw = ConvexPieces(
            tuple(_ordered(hulls)), raw_digest, time.perf_counter() - start, False, *counts, 0
        )
        _save_pieces(raw_path, raw)
    start = time.perf_counter()
    solid = _solid(np.asarray(mesh.vertices, float), np.asarray(mesh.faces))
    counts = [raw.splits, raw.hull_fallbacks, 0]
    refined: list[tuple[NDArray, NDArray]] = []
    for piece in raw.pieces:
        material = solid ^ _solid(*piece)
        refined += _refine(mesh, material, piece, config, config.max_refinements, counts)
    refined, _ = _merge(mesh, _ordered(refined), config)
    seconds = raw.seconds + time.perf_counter() - start
    out = ConvexPieces(tuple(_ordered(refined)), digest, seconds, False, *counts)
    _save_pieces(path, out)
    return out


def _ordered(pieces: list[tuple[NDArray, NDArray]]) -> list[tuple[NDArray, NDArray]]:
    """A stable order whatever order CoACD returns them in: by centroid."""
    return sorted(pieces, key=lambda p: tuple(np.round(p[0].mean(axis=0), 6)))


_POOL = re.compile(rb"waiting pool: (\d+)")


def _coacd_within_budget(
    V: NDArray, F: NDArray, config: DecompositionConfig
) -> list[tuple[NDArray, NDArray]] | None:
    """CoACD's pieces of one closed mesh, or None if it examined more than
    ``config.max_pieces_examined`` pieces (the child process is then stopped)."""
    kwargs = {
        "threshold": config.threshold,
        "max_convex_hull": config.max_hulls,
        "resolution": 2000,
        "preprocess_mode": config.preprocess,
        "preprocess_resolution": config.preprocess_resolution,
        "max_ch_vertex": config.max_hull_vertices,
        "seed": config.seed,
    }
    with tempfile.TemporaryDirectory(prefix="assemblyopt-coacd-") as tmp:
        src, dst, err = Path(tmp, "in.npz"), Path(tmp, "out.npz"), Path(tmp, "stderr")
        np.savez(src, V=np.asarray(V, float), F=np.asarray(F, np.int64), kwargs=json.dumps(kwargs))
        with open(err, "wb") as err_fh:
            proc = subprocess.Popen(
                [sys.executable, "-m", "assemblyopt.sim.coacd_worker", str(src), str(dst)],
                stdout=subprocess.PIPE,
                stderr=err_fh,
            )
            examined = 0
            assert proc.stdout is not None
            for line in proc.stdout:
                m = _POOL.search(line)
                if m:
                    examined += int(m.group(1))
                    if examined > config.max_pieces_examined:
                        proc.kill()
                        proc.wait()
                        return None
            code = proc.wait()
        if code != 0:
            tail = err.read_text(errors="replace").strip().splitlines()[-3:]
            raise RuntimeError(f"coacd failed (exit {code}): {' | '.join(tail)}")
        with np.load(dst) as z:
            return [(z[f"v{i}"], z[f"f{i}"]) for i in range(int(z["count"]))]


def _cut(V: NDArray, F: NDArray, axis: int, at: float) -> list[tuple[NDArray, NDArray]]:
    """The closed mesh (V, F) cut in two by the plane ``x[axis] = at``."""
    solid = _solid(V, F)
    out = []
    for sign in (1.0, -1.0):
        normal = [0.0, 0.0, 0.0]
        normal[axis] = sign
        piece = _arrays(solid.trim_by_plane(normal, sign * at))
        if piece is not None:
            out.append(piece)
    return out


def _halves(V: NDArray, F: NDArray) -> list[tuple[NDArray, NDArray]]:
    """The closed mesh (V, F) cut in two across the middle of its longest edge."""
    lo, hi = V.min(axis=0), V.max(axis=0)
    axis = int(np.argmax(hi - lo))
    return _cut(V, F, axis, 0.5 * (lo[axis] + hi[axis]))


def _decompose_cell(
    V: NDArray, F: NDArray, config: DecompositionConfig, splits_left: int, counts: list[int]
) -> list[tuple[NDArray, NDArray]]:
    """Convex pieces of one cell: CoACD within budget, else the cell's halves, else its hull
    (``counts`` gains the splits and hull fallbacks made)."""
    raw = _coacd_within_budget(V, F, config)
    if raw is not None:
        return raw
    if splits_left > 0:
        counts[0] += 1
        out = []
        for hv, hf in _halves(V, F):
            out += _decompose_cell(hv, hf, config, splits_left - 1, counts)
        return out
    counts[1] += 1
    hull = trimesh.Trimesh(np.asarray(V, float), np.asarray(F, np.int64)).convex_hull
    return [(np.asarray(hull.vertices), np.asarray(hull.faces))]
