"""Looking at a plan: a meshcat scene of the workcell, the parts and the whole plan animated.

:func:`plan_scene` builds the scene from a plan folder alone (plan.json, the part meshes,
the robots' URDFs, fixture.stl) as a list of meshcat commands; :meth:`Scene.static_html`
packs them with meshcat's viewer script into one self-contained page (``viewer.html``,
no server needed), and :meth:`Scene.send` replays them into a live meshcat server.

Robots are drawn with the collision meshes of their URDFs (light, and what the planner and
validator check). Parts are coloured by state over time through the animation: grey on the
fixture, orange carried, blue held by the holding arm, green assembled.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import meshcat.geometry as mg
import msgpack
import numpy as np
import umsgpack
from meshcat.animation import Animation
from meshcat.commands import SetAnimation, SetObject, SetProperty, SetTransform
from meshcat.path import Path as MPath
from numpy.typing import NDArray

from assemblyopt.assembly import Orientation
from assemblyopt.coal_utils import bvh_triangles
from assemblyopt.errors import ConfigError, PartNotFound
from assemblyopt.geometry import Mat4, pose_from_json, quat_wxyz_from_matrix
from assemblyopt.io import write_text_atomic
from assemblyopt.plan import Frame, PlanFolder, timeline

ROOT = "assemblyopt"
COLOURS = {
    "fixture": 0xB0B0B0,
    "carried": 0xFF8C1A,
    "placed": 0xF6B26B,
    "held": 0x3C78D8,
    "assembled": 0x43A047,
    "table": 0xD9CBB0,
    "robot": 0xE8E8E8,
    "fixture_board": 0x8D6E63,
}
#: colour per part state as an RGB triple in [0, 1] for animation tracks
STATE_RGB = {
    s: [((COLOURS[s] >> 16) & 255) / 255, ((COLOURS[s] >> 8) & 255) / 255, (COLOURS[s] & 255) / 255]
    for s in ("fixture", "carried", "placed", "held", "assembled")
}


def _path(*names: str) -> MPath:
    return MPath((ROOT, *names))


@dataclass
class Scene:
    """Recorded meshcat commands (objects, transforms, properties, one animation)."""

    commands: list[Any] = field(default_factory=list)
    nodes: list[str] = field(default_factory=list)
    duration_s: float = 0.0

    def add(self, path: MPath, geometry: Any, colour: int, opacity: float = 1.0) -> None:
        material = mg.MeshLambertMaterial(color=colour, opacity=opacity, transparent=opacity < 1)
        self.commands.append(SetObject(geometry, material, path))
        self.nodes.append(path.lower())

    def add_line(self, path: MPath, points: NDArray, colour: int) -> None:
        """A polyline through ``points`` (n, 3)."""
        geom = mg.PointsGeometry(np.asarray(points, np.float32).T)
        self.commands.append(
            SetObject(mg.Line(geom, mg.LineBasicMaterial(color=colour)), path=path)
        )
        self.nodes.append(path.lower())

    def add_segments(self, path: MPath, segments: NDArray, colour: int) -> None:
        """Separate line segments, ``segments`` (n, 2, 3)."""
        pts = np.asarray(segments, np.float32).reshape(-1, 3).T
        obj = mg.LineSegments(mg.PointsGeometry(pts), mg.LineBasicMaterial(color=colour))
        self.commands.append(SetObject(obj, path=path))
        self.nodes.append(path.lower())

    def transform(self, path: MPath, T: Mat4) -> None:
        self.commands.append(SetTransform(np.asarray(T, float), path))

    def packed(self) -> list[bytes]:
        """The commands as meshcat sends them: msgpack, floats in single precision (0.1 µm
        at a metre, and half the page size). Packed by msgpack's C extension: the same
        bytes as meshcat's own umsgpack (beam's page: 3.5 MB, identical), 20x faster."""

        def ext(obj: Any) -> msgpack.ExtType:
            if isinstance(obj, umsgpack.Ext):  # meshcat's typed arrays
                return msgpack.ExtType(obj.type, obj.data)
            raise TypeError(f"cannot pack {type(obj).__name__}")

        return [msgpack.packb(c.lower(), use_single_float=True, default=ext) for c in self.commands]

    def static_html(self, title: str = "assemblyopt plan") -> str:
        """A self-contained page: meshcat's viewer script and every command inline."""
        import meshcat

        script = (Path(meshcat.__file__).parent / "viewer" / "dist" / "main.min.js").read_text()
        blobs = json.dumps([base64.b64encode(b).decode("ascii") for b in self.packed()])
        return f"""<!DOCTYPE html>
<html>
<head><meta charset="utf-8"><title>{title}</title>
<script>
window.__errors = [];
window.addEventListener("error", function (e) {{ window.__errors.push(String(e.message)); }});
</script>
</head>
<body>
<div id="meshcat-pane"></div>
<script>{script}</script>
<script>
var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
var blobs = {blobs};
for (var i = 0; i < blobs.length; i++) {{
  var raw = atob(blobs[i]);
  var bytes = new Uint8Array(raw.length);
  for (var k = 0; k < raw.length; k++) bytes[k] = raw.charCodeAt(k);
  viewer.handle_command_bytearray(bytes);
}}
window.assemblyopt = {{viewer: viewer, duration: {self.duration_s:.3f}, commands: blobs.length}};
// viewer.html#t=12.5 opens the plan paused at 12.5 s (the animation controls still work)
var m = location.hash.match(/t=([0-9.]+)/);
if (m) {{
  viewer.animator.play();
  viewer.animator.pause();
  viewer.animator.seek(parseFloat(m[1]));
}}
document.title = "{title} | errors " + window.__errors.length;
</script>
<style>body {{margin: 0;}} #meshcat-pane {{width: 100vw; height: 100vh; overflow: hidden;}}</style>
</body>
</html>
"""

    def send(self, vis: Any) -> None:
        """Replay the commands into a live ``meshcat.Visualizer``."""
        for c in self.commands:
            vis.window.send(c)


def _mesh_geometry(vertices: NDArray, faces: NDArray) -> mg.TriangularMeshGeometry:
    return mg.TriangularMeshGeometry(np.asarray(vertices, float), np.asarray(faces, np.int32))


def _robot_shapes(robot: Any) -> list[tuple[int, Any, Mat4]]:
    """(geometry index, meshcat geometry, T_geom_shape) for every collision body."""
    import coal

    out = []
    for i, obj in enumerate(robot.geometry.geometryObjects):
        g = obj.geometry
        if isinstance(g, coal.Box):
            out.append((i, mg.Box(list(2 * np.asarray(g.halfSide, float))), np.eye(4)))
        elif hasattr(g, "num_vertices"):
            out.append((i, _mesh_geometry(*bvh_triangles(g)), np.eye(4)))
        elif isinstance(g, coal.Cylinder):
            T = np.eye(4)
            T[:3, :3] = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)  # y-up in three.js
            out.append((i, mg.Cylinder(2 * g.halfLength, g.radius), T))
        elif isinstance(g, coal.Sphere):
            out.append((i, mg.Sphere(g.radius), np.eye(4)))
    return out


def plan_scene(
    plan: PlanFolder | Path | str,
    fps: float = 10.0,
    paths: bool = False,
    grasps_of: str | None = None,
    frames: Sequence[Frame] | None = None,
) -> Scene:
    """The scene and animation of a plan folder (built from the plan's files alone), or of
    one already read (:class:`PlanFolder`). ``frames`` replaces the plan's own timeline
    (e.g. a simulation's recorded poses, at ``fps``).

    ``paths`` adds each part's disassembly path (its centroid, as a line); ``grasps_of``
    adds the grasp candidates of one part from ``out/grasps.json`` at its assembled pose
    (approach axis and jaw, green if feasible for assembling, red if not).
    """
    folder = PlanFolder.of(plan)
    out, plan, asm, robots = folder.out, folder.plan, folder.assembly, folder.robots
    scene = Scene()
    wc = plan["workcell"]
    for ob in wc["obstacles"]:
        if ob["kind"] == "box":
            scene.add(_path(ob["name"]), mg.Box(ob["size_m"]), COLOURS["table"])
            scene.transform(_path(ob["name"]), pose_from_json(ob["pose"]))
    if folder.fixture is not None:
        mesh = folder.fixture
        scene.add(
            _path("fixture"), _mesh_geometry(mesh.vertices, mesh.faces), COLOURS["fixture_board"]
        )
    for p in plan["assembly"]["parts"]:
        m = asm.part(p).mesh
        scene.add(
            _path("parts", p, "shape"), _mesh_geometry(m.vertices, m.faces), COLOURS["fixture"]
        )
    shapes = {role: _robot_shapes(r) for role, r in robots.items()}
    for role, items in shapes.items():
        for i, geom, T in items:
            node = _path(role, str(i), "shape")
            scene.add(node, geom, COLOURS["robot"])
            scene.transform(node, T)
        # the TCP (grasp) frame: x red, y green, z (approach) blue, 5 cm
        for axis, colour in zip("xyz", (0xE53935, 0x43A047, 0x1E88E5), strict=True):
            tip = np.zeros((2, 3))
            tip[1, "xyz".index(axis)] = 0.05
            scene.add_line(_path(f"{role}_tcp", axis), tip, colour)
    # the animation: both arms and every part at fps over the whole plan
    anim = Animation(default_framerate=fps)
    end_t = max((tr["t"][-1] for tr in plan["trajectories"]), default=0.0)
    if frames is None:
        frames = timeline(plan, robots, np.arange(0.0, end_t + 1e-9, 1.0 / fps))
    frames = [(f.t, f.q, f.aperture, f.poses, f.states) for f in frames]
    for k, (_, qk, apk, posek, statek) in enumerate(frames):
        for role, robot in robots.items():
            P = robot.geometry_placements(qk[role], apk[role])
            for i, _, _ in shapes[role]:
                _animate_pose(anim.at_frame(_Anchor(_path(role, str(i))), k), P[i])
            _animate_pose(anim.at_frame(_Anchor(_path(f"{role}_tcp")), k), robot.fk(qk[role]))
        for p, T in posek.items():
            _animate_pose(anim.at_frame(_Anchor(_path("parts", p)), k), T)
            # meshcat keeps the mesh itself in the child "<object>" of the node it was set at
            anim.at_frame(_Anchor(_path("parts", p, "shape", "<object>")), k).set_property(
                "material.color", "color", STATE_RGB[statek[p]]
            )
    # the first frame's poses also as static transforms (a page opened without playing)
    if frames:
        _, q0, ap0, pose0, _ = frames[0]
        for role, robot in robots.items():
            P = robot.geometry_placements(q0[role], ap0[role])
            for i, _, _ in shapes[role]:
                scene.transform(_path(role, str(i)), P[i])
        for p, T in pose0.items():
            scene.transform(_path("parts", p), T)
    if paths:
        for p, poses in plan["precedence"]["paths"].items():
            c = asm.part(p).mass.com_m
            pts = np.array(
                [pose_from_json(T)[:3, :3] @ c + pose_from_json(T)[:3, 3] for T in poses]
            )
            scene.add_line(_path("precedence", p), pts, 0xD81B60)
    if grasps_of is not None:
        _add_grasps(scene, out, plan, grasps_of)
    # the camera: in front of the assembly (opposite the arms), 1.4 m away, looking at it
    # ("rotated" is meshcat's y-up frame: [x, y, z] there is [x, -z, y] in the world)
    centre = pose_from_json(wc["T_world_assembly"])[:3, 3] + np.array([0.0, 0.15, 0.1])
    scene.commands.append(SetTransform(_translation(centre), MPath(("Cameras", "default"))))
    scene.commands.append(
        SetProperty(
            "position", [0.5, 0.75, 1.05], MPath(("Cameras", "default", "rotated", "<object>"))
        )
    )
    scene.commands.append(SetAnimation(anim, play=False, repetitions=1))
    scene.duration_s = frames[-1][0] if frames else 0.0
    return scene


def _translation(p: NDArray) -> Mat4:
    T = np.eye(4)
    T[:3, 3] = p
    return T


def _add_grasps(scene: Scene, out: Path, plan: dict[str, Any], part: str) -> None:
    path = out / "grasps.json"
    if not path.is_file():
        raise ConfigError(f"{path} does not exist.", "Run `assemblyopt plan` first.")
    grasps = json.loads(path.read_text())
    if part not in grasps["parts"]:
        raise PartNotFound(part, list(grasps["parts"]), "grasps.json")
    entry = grasps["parts"][part]
    feasible = {f["grasp"] for f in entry["assembling"]}
    # grasps.json's part frame is the planned (possibly turned) assembly's
    turn = Orientation.from_json(plan["assembly"].get("orientation")).T_planned_source
    T_goal = pose_from_json(plan["assembly"]["parts"][part]["T_world_goal"]) @ np.linalg.inv(turn)
    ok, bad = [], []
    for c in entry["candidates"]:
        T = T_goal @ pose_from_json(c["T_part_tcp"])
        o, z, y = T[:3, 3], T[:3, 2], T[:3, 1]
        half = 0.5 * float(c.get("width_m", 0.02))
        segs = [(o - 0.04 * z, o), (o - half * y, o + half * y)]
        (ok if c["id"] in feasible else bad).extend(segs)
    for name, segs, colour in (("feasible", ok, 0x2E7D32), ("rejected", bad, 0xC62828)):
        if segs:
            scene.add_segments(_path("grasps", part, name), np.array(segs), colour)


def _animate_pose(frame: Any, T: Mat4) -> None:
    """An animation frame's pose: what meshcat's ``set_transform`` sets (position and
    quaternion x, y, z, w), with the quaternion by Shepperd's method rather than meshcat's
    eigen-decomposition (the viewer's slowest step)."""
    w, x, y, z = quat_wxyz_from_matrix(T[:3, :3])
    frame.set_property("position", "vector3", [float(v) for v in T[:3, 3]])
    frame.set_property("quaternion", "quaternion", [float(x), float(y), float(z), float(w)])


@dataclass
class _Anchor:
    """What ``Animation.at_frame`` needs of a visualizer: a path."""

    path: MPath


def write_viewer(
    plan: PlanFolder | Path | str,
    fps: float = 10.0,
    frames: Sequence[Frame] | None = None,
    name: str = "viewer.html",
) -> Path:
    """Write ``name`` (default ``viewer.html``) into the plan folder (atomic) and return
    its path; ``frames``: another timeline to show (a simulation's)."""
    folder = PlanFolder.of(plan)
    scene = plan_scene(folder, fps, frames=frames)
    target = folder.out / name
    write_text_atomic(target, scene.static_html())
    return target
