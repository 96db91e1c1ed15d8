"""Step-by-step pictures of a plan, rendered offscreen with matplotlib (no browser, no GPU).

One PNG per sequence step, at the moment its part is fully inserted (both arms, the fixture
with the parts still on it, the assembly so far, parts coloured by state), and a contact
sheet of all steps: the qualitative figure of the paper, from the plan's files alone.
"""

from __future__ import annotations

import io
from collections.abc import Callable
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import trimesh
from mpl_toolkits.mplot3d.art3d import Poly3DCollection
from numpy.typing import NDArray

from assemblyopt.coal_utils import bvh_triangles
from assemblyopt.geometry import pose_from_json
from assemblyopt.io import write_bytes_atomic
from assemblyopt.plan import INSERTING, Frame, PlanFolder, timeline

STATE_COLOURS = {
    "fixture": "#B0B0B0",
    "carried": "#FF8C1A",
    "placed": "#F6B26B",
    "held": "#3C78D8",
    "assembled": "#43A047",
}


#: triangles per robot body in the pictures (the xArm's collision meshes have up to 8,000)
BODY_FACES = 600


def body_triangles(robot: Any, faces: int = BODY_FACES) -> list[tuple[int, NDArray, NDArray]]:
    """(geometry index, vertices, faces) of every collision body of a robot, in the body
    frame (boxes as 12 triangles; meshes decimated to at most ``faces`` for drawing)."""
    import coal

    out = []
    for i, obj in enumerate(robot.geometry.geometryObjects):
        g = obj.geometry
        if isinstance(g, coal.Box):
            box = trimesh.creation.box(2 * np.asarray(g.halfSide, float))
            out.append((i, np.asarray(box.vertices), np.asarray(box.faces)))
        elif hasattr(g, "num_vertices"):
            mesh = _simplify(trimesh.Trimesh(*bvh_triangles(g), process=False), faces)
            out.append((i, np.asarray(mesh.vertices), np.asarray(mesh.faces)))
    return out


def _simplify(mesh: trimesh.Trimesh, faces: int) -> trimesh.Trimesh:
    """At most ``faces`` triangles (libigl edge-collapse decimation), for drawing only."""
    if len(mesh.faces) <= faces:
        return mesh
    import igl

    V, F, _, _ = igl.decimate(
        np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64), faces
    )
    F = np.asarray(F)
    if F.ndim != 2 or len(F) == 0:  # decimation gives up on a mesh that is not closed
        return _clustered(mesh, faces)
    return trimesh.Trimesh(V, F, process=False)


def _for_drawing(mesh: trimesh.Trimesh, faces: int, pieces: int = 4) -> trimesh.Trimesh:
    """At most ``faces`` triangles (:func:`_simplify`), then no edge longer than the
    mesh's bounding-box diagonal / ``pieces``: matplotlib draws faces in the order of their
    centroids' depth, and a long sliver (a plate's face with holes, as CAD and boolean
    tools triangulate it) is then drawn in front of what it passes behind."""
    mesh = _simplify(mesh, faces)
    longest = float(np.linalg.norm(np.ptp(np.asarray(mesh.vertices), axis=0))) / pieces
    V, F = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, longest)
    return trimesh.Trimesh(V, F, process=False)


def _clustered(mesh: trimesh.Trimesh, faces: int) -> trimesh.Trimesh:
    """About ``faces`` triangles by vertex clustering on a grid (any mesh, drawing only):
    the vertices of a cell merged at their mean, the triangles that collapse dropped."""
    V = np.asarray(mesh.vertices, float)
    cell = np.sqrt(2.0 * float(mesh.area) / faces)  # about two triangles per cell
    _, cluster, counts = np.unique(
        np.floor(V / cell).astype(np.int64), axis=0, return_inverse=True, return_counts=True
    )
    cluster = cluster.ravel()
    centres = np.zeros((len(counts), 3))
    np.add.at(centres, cluster, V)
    centres /= counts[:, None]
    F = cluster[np.asarray(mesh.faces)]
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]
    return trimesh.Trimesh(centres, F, process=False)


_LIGHT = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])


class _Canvas:
    """Collects shaded triangles, then draws them as one collection so that matplotlib's
    painter's algorithm sorts all faces together (it sorts collections separately)."""

    def __init__(self) -> None:
        self.tris: list[NDArray] = []
        self.rgba: list[NDArray] = []

    def add(self, V: NDArray, F: NDArray, colour: str, alpha: float = 1.0) -> None:
        """Triangles with Lambert shading from a fixed light (matplotlib has no lighting)."""
        from matplotlib.colors import to_rgb

        tri = V[F]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        shade = 0.45 + 0.55 * np.abs(n @ _LIGHT)
        rgb = np.clip(np.asarray(to_rgb(colour))[None] * shade[:, None], 0, 1)
        self.tris.append(tri)
        self.rgba.append(np.c_[rgb, np.full(len(rgb), alpha)])

    def draw(self, ax: Any) -> None:
        poly = Poly3DCollection(
            np.concatenate(self.tris), facecolors=np.concatenate(self.rgba), edgecolor="none"
        )
        poly.set_linewidth(0)
        ax.add_collection3d(poly)


def _assembly_box(plan: dict[str, Any], part_meshes: dict[str, trimesh.Trimesh]) -> NDArray:
    """World bounds (2, 3) of the assembled parts at their goal poses, 3 cm around."""
    pts = []
    for p, mesh in part_meshes.items():
        T = pose_from_json(plan["assembly"]["parts"][p]["T_world_goal"])
        pts.append(np.asarray(mesh.bounds) @ T[:3, :3].T + T[:3, 3])
    b = np.concatenate(pts)
    lo, hi = b.min(axis=0) - 0.03, b.max(axis=0) + 0.03
    lo[2] = max(lo[2], -0.005)
    return np.array([lo, hi])


def _draw(
    ax: Any,
    canvas: _Canvas,
    lo: NDArray,
    hi: NDArray,
    title: str,
) -> None:
    # the table as a fine grid over the view (one big quad would sort badly against parts)
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 13), np.linspace(lo[1], hi[1], 13))
    grid = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    idx = np.arange(169).reshape(13, 13)
    quads = np.c_[
        idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    ]
    table = _Canvas()
    table.add(grid, np.r_[quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]], "#E8DCC4")
    both = _Canvas()
    both.tris, both.rgba = canvas.tris + table.tris, canvas.rgba + table.rgba
    both.draw(ax)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(tuple(hi - lo))
    ax.view_init(elev=35, azim=-72)
    ax.set_axis_off()
    ax.set_title(title, fontsize=10)


def render_frame(
    plan: dict[str, Any],
    out: Path,
    robots: dict[str, Any],
    frame: Any,
    title: str,
    shapes: dict[str, list] | None = None,
    part_meshes: dict[str, trimesh.Trimesh] | None = None,
    fixture: trimesh.Trimesh | None = None,
    size_px: tuple[int, int] = (900, 700),
    close_up: bool = True,
) -> bytes:
    """One picture of the plan at a :class:`assemblyopt.plan.Frame`, as PNG bytes: the
    working area (arms, fixture, assembly) and, with ``close_up``, beside it the assembly
    alone, framed on its parts."""
    width = size_px[0] * (2 if close_up else 1)
    fig = plt.figure(figsize=(width / 100, size_px[1] / 100), dpi=100)
    shapes = shapes or {r: body_triangles(rb) for r, rb in robots.items()}
    canvas = _Canvas()
    for role, robot in robots.items():
        P = robot.geometry_placements(frame.q[role], frame.aperture[role])
        shade = "#D0D0D0" if role == "assemble" else "#B8C4D0"
        for i, V, F in shapes[role]:
            if robot.body_classes[i] == "base":
                continue
            Vw = V @ P[i][:3, :3].T + P[i][:3, 3]
            canvas.add(Vw, F, shade)
    if fixture is not None:
        canvas.add(np.asarray(fixture.vertices), np.asarray(fixture.faces), "#8D6E63")
    for p, mesh in (part_meshes or {}).items():
        T = frame.poses[p]
        Vw = np.asarray(mesh.vertices) @ T[:3, :3].T + T[:3, 3]
        canvas.add(Vw, np.asarray(mesh.faces), STATE_COLOURS[frame.states[p]])
    # the working area: assembly, fixture and the arms' reach above the table
    centre = pose_from_json(plan["workcell"]["T_world_assembly"])[:3, 3]
    lo = centre + np.array([-0.32, -0.2, 0.0])
    hi = centre + np.array([0.32, 0.55, 0.45])
    ax = fig.add_subplot(1, 2 if close_up else 1, 1, projection="3d")
    ax.set_proj_type("persp", focal_length=0.3)
    _draw(ax, canvas, lo, hi, title)
    if close_up and part_meshes:
        box = _assembly_box(plan, part_meshes)
        near = _Canvas()
        for tri, rgba in zip(canvas.tris, canvas.rgba, strict=True):
            keep = np.all((tri.max(axis=1) >= box[0]) & (tri.min(axis=1) <= box[1]), axis=1)
            if keep.any():
                near.tris.append(tri[keep])
                near.rgba.append(rgba[keep])
        ax2 = fig.add_subplot(1, 2, 2, projection="3d")
        ax2.set_proj_type("persp", focal_length=0.3)
        _draw(ax2, near, box[0], box[1], "close-up of the assembly")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


class StepDrawing:
    """What a plan's step pictures are drawn from, prepared once: the end of each step's
    insertion and the frame there (``frames_at`` gives the frames at those times;
    default: the plan's own timeline, a simulation gives its own), the parts, fixture
    and robot bodies simplified for drawing. :meth:`pngs` draws any of them (a forked
    process inherits the preparation)."""

    def __init__(
        self,
        plan: PlanFolder | Path | str,
        size_px: tuple[int, int] = (800, 620),
        frames_at: Callable[[list[float]], list[Frame]] | None = None,
    ) -> None:
        folder = PlanFolder.of(plan)
        self.folder, self.size_px = folder, size_px
        # the end of each step's insertion (a screwed part's comes in several segments, a
        # part pushed home ends with its push)
        last: dict[int, dict] = {}
        for t in folder.plan["trajectories"]:
            if t["kind"] in INSERTING:
                last[int(t["step"])] = t
        self.inserts = [last[k] for k in sorted(last)]
        self.frames: list[Frame] = []
        self.parts: dict[str, trimesh.Trimesh] = {}
        self.fixture: trimesh.Trimesh | None = None
        self.shapes: dict[str, list[tuple[int, NDArray, NDArray]]] = {}
        if not self.inserts:
            return
        plan_data, robots = folder.plan, folder.robots
        self.parts = {
            p: _for_drawing(folder.assembly.part(p).mesh, 1500)
            for p in plan_data["assembly"]["parts"]
        }
        self.fixture = None if folder.fixture is None else _simplify(folder.fixture, 4000)
        times = [t["t"][-1] for t in self.inserts]
        self.frames = timeline(plan_data, robots, times) if frames_at is None else frames_at(times)
        self.shapes = {r: body_triangles(rb) for r, rb in robots.items()}

    def pngs(self, which: slice = slice(None)) -> list[tuple[int, bytes]]:
        """(step number from 1, PNG bytes) of the insertions ``which`` selects, in
        sequence order: the working area and a close-up of the assembly."""
        folder = self.folder
        steps = folder.plan["sequence"]["steps"]
        out = []
        for tr, frame in list(zip(self.inserts, self.frames, strict=True))[which]:
            n = int(tr["step"])  # the step's index in the sequence
            held = f", holding {steps[n]['held']}" if steps[n]["held"] else ""
            title = f"step {n + 1}: {tr['part']} inserted{held} (t = {frame.t:.1f} s)"
            png = render_frame(
                folder.plan,
                folder.out,
                folder.robots,
                frame,
                title,
                self.shapes,
                self.parts,
                self.fixture,
                self.size_px,
            )
            out.append((n + 1, png))
        return out


def write_step_pictures(
    plan: PlanFolder | Path | str, pngs: list[tuple[int, bytes]], subdir: str = "steps"
) -> list[Path]:
    """Write ``<subdir>/step_NN.png`` per picture of :meth:`StepDrawing.pngs` and
    ``<subdir>/contact_sheet.png`` of them all into the plan folder."""
    steps_dir = PlanFolder.of(plan).out / subdir
    written = []
    for n, png in pngs:
        target = steps_dir / f"step_{n:02d}.png"
        write_bytes_atomic(target, png)
        written.append(target)
    if pngs:
        write_bytes_atomic(steps_dir / "contact_sheet.png", contact_sheet([b for _, b in pngs]))
        written.append(steps_dir / "contact_sheet.png")
    return written


def step_pictures(
    plan: PlanFolder | Path | str,
    size_px: tuple[int, int] = (800, 620),
    frames_at: Callable[[list[float]], list[Frame]] | None = None,
    subdir: str = "steps",
) -> list[Path]:
    """Write ``<subdir>/step_NN.png`` per step (the working area and a close-up of the
    assembly) and ``<subdir>/contact_sheet.png`` into the plan folder (a path, or a
    :class:`PlanFolder` already read): :class:`StepDrawing` of every step, then
    :func:`write_step_pictures`."""
    folder = PlanFolder.of(plan)
    return write_step_pictures(folder, StepDrawing(folder, size_px, frames_at).pngs(), subdir)


def contact_sheet(
    images: list[bytes], columns: int = 4, scale: float = 0.5, gap_px: int = 6
) -> bytes:
    """The step pictures, each scaled by ``scale``, in a grid ``columns`` wide on white
    (PNG bytes)."""
    from PIL import Image

    tiles = []
    for b in images:
        t = Image.open(io.BytesIO(b)).convert("RGB")
        size = (max(1, round(t.width * scale)), max(1, round(t.height * scale)))
        tiles.append(t.resize(size, Image.Resampling.LANCZOS))
    w, h = max(t.width for t in tiles), max(t.height for t in tiles)
    cols = min(columns, len(tiles))
    rows = -(-len(tiles) // cols)
    size = (cols * w + (cols - 1) * gap_px, rows * h + (rows - 1) * gap_px)
    sheet = Image.new("RGB", size, "white")
    for k, t in enumerate(tiles):
        r, c = divmod(k, cols)
        sheet.paste(t, (c * (w + gap_px), r * (h + gap_px)))
    buf = io.BytesIO()
    sheet.save(buf, format="PNG")
    return buf.getvalue()
