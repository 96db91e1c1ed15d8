"""Where parts touch in the assembled pose (the contact graph), and the surface samples
that find it.

Two parts are in contact where surface samples of one lie within ``contact_eps`` of the
other with facing normals; each contact keeps its points and normals (for stability and
torque scores) and the gap or estimated penetration depth.
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import coal
import networkx as nx
import numpy as np
import trimesh
from numpy.typing import NDArray

from assemblyopt.errors import PartNotFound

if TYPE_CHECKING:
    from assemblyopt.assembly import Part


def natural_key(text: str) -> list[Any]:
    """Sort key so that part '2' comes before part '10'."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", text)]


@dataclass(frozen=True)
class Contact:
    """Where two parts touch (within ``contact_eps``) in the assembled pose.

    ``normals[k]`` is the unit normal at ``points_m[k]`` pointing from part ``a`` into part
    ``b`` (the direction in which ``a`` pushes ``b``). ``distance_m`` is the gap (≥ 0) or,
    when negative, the estimated penetration depth.
    """

    a: str
    b: str
    distance_m: float
    points_m: NDArray[np.float64]
    normals: NDArray[np.float64]

    @property
    def penetration_m(self) -> float:
        return max(0.0, -self.distance_m)

    def oriented(self, a: str) -> Contact:
        """The same contact seen from part ``a`` (normals flipped if needed)."""
        if a == self.a:
            return self
        if a != self.b:
            raise PartNotFound(a, (self.a, self.b), "this contact")
        return Contact(self.b, self.a, self.distance_m, self.points_m, -self.normals)

    def to_json(self) -> dict[str, Any]:
        return {
            "parts": [self.a, self.b],
            "distance_m": self.distance_m,
            "points_m": np.round(self.points_m, 9).tolist(),
            "normals": np.round(self.normals, 9).tolist(),
        }


@dataclass(frozen=True)
class ContactGraph:
    """Which parts touch. Keys are (a, b) in natural order of the ids."""

    part_ids: tuple[str, ...]
    contacts: Mapping[tuple[str, str], Contact]

    def pairs(self) -> list[tuple[str, str]]:
        return sorted(self.contacts, key=lambda p: (natural_key(p[0]), natural_key(p[1])))

    def between(self, a: str, b: str) -> Contact | None:
        """The contact between two parts, oriented from ``a`` to ``b``, or None."""
        c = self.contacts.get((a, b)) or self.contacts.get((b, a))
        return None if c is None else c.oriented(a)

    def neighbours(self, part_id: str) -> list[str]:
        if part_id not in self.part_ids:
            raise PartNotFound(part_id, self.part_ids)
        out = [b if a == part_id else a for a, b in self.contacts if part_id in (a, b)]
        return sorted(out, key=natural_key)

    def to_networkx(self) -> nx.Graph:
        g = nx.Graph()
        g.add_nodes_from(self.part_ids)
        g.add_edges_from(self.contacts)
        return g

    def is_connected(self, subset: Iterable[str]) -> bool:
        """True if the parts in ``subset`` form one connected piece (empty and single: True)."""
        nodes = list(subset)
        if len(nodes) <= 1:
            return True
        return nx.is_connected(self.to_networkx().subgraph(nodes))

    def to_json(self) -> list[dict[str, Any]]:
        return [self.contacts[p].to_json() for p in self.pairs()]


def revolution_axis(
    normals: NDArray[np.float64],
    tol_rad: float = np.radians(1.0),
    min_inliers: float = 0.3,
    trials: int = 200,
    seed: int = 0,
) -> NDArray[np.float64] | None:
    """The axis of a cylindrical or conical surface among contact normals, or None.

    The normals of a surface of revolution make one angle with its axis (90° on a
    cylinder, 90° minus the half-angle on a cone): their tips lie on a circle, in a plane
    normal to the axis. RANSAC over triples of normals (seeded: deterministic) finds the
    plane that the most tips lie within ``tol_rad`` of (mesh facets give exact normals);
    the axis is refitted to those inliers (the least-variance direction of their centred
    tips), twice. Other faces in the same
    contact (a bore's bottom, a shoulder) are outliers. Accepted only if the inliers are
    at least ``min_inliers`` of the normals (and 6) and fan out around the axis (not one
    flat patch). The sign of the axis is arbitrary.
    """
    N = np.asarray(normals, float)
    if len(N) < 6:
        return None
    rng = np.random.default_rng(seed)
    best: NDArray[np.bool_] | None = None
    sin_tol = np.sin(tol_rad)
    for _ in range(trials):
        i, j, k = rng.choice(len(N), 3, replace=False)
        a = np.cross(N[j] - N[i], N[k] - N[i])
        if np.linalg.norm(a) < 1e-3:  # tips (nearly) on a line: one patch or two
            continue
        a /= np.linalg.norm(a)
        inliers = np.abs(N @ a - float(N[i] @ a)) < sin_tol
        if best is None or inliers.sum() > best.sum():
            best = inliers
    if best is None or best.sum() < max(6, min_inliers * len(N)):
        return None
    for _ in range(2):  # refit to the inliers, then take the inliers of the refit
        tips = N[best] - N[best].mean(axis=0)
        _, sv, Vt = np.linalg.svd(tips, full_matrices=False)
        if sv[1] < 0.3 * sv[0] or sv[2] > 0.1 * sv[0]:  # an arc too short, or no plane
            return None
        a = Vt[-1]
        best = np.abs(N @ a - float(np.median(N[best] @ a))) < sin_tol
        if best.sum() < max(6, min_inliers * len(N)):
            return None
    return a


def screw_axis(
    points_m: NDArray[np.float64], normals: NDArray[np.float64], refit: bool = True
) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """The line of a screw motion that slides along contact faces: (unit direction, a
    point on it), or None if the best such motion is (nearly) a pure translation.

    A rigid velocity field v(x) = c + ω × x slides along a surface where n · v(x) = 0,
    i.e. ω · (x × n) + c · n = 0 at every contact point x with normal n (the surface is
    "kinematic", Pottmann & Randrup 1998). The unit 6-vector (ω, c) that best satisfies
    all of them is the smallest eigenvector of Σ q qᵀ, q = (x × n, n); its axis is the
    direction of ω through the point ω × c / |ω|². Threads, cylinders and cones all admit
    a screw about their axis, so the axis is found even where the pitch is not. With
    ``refit``, the fit is repeated without the faces across that axis (a head on its
    seat, a shoulder), which allow turning but not advancing.
    """
    P = np.asarray(points_m, float)
    N = np.asarray(normals, float)
    if len(P) < 12:
        return None
    centre = P.mean(axis=0)
    Q = np.hstack([np.cross(P - centre, N), N])
    _, V = np.linalg.eigh(Q.T @ Q)
    omega, c = V[:3, 0], V[3:, 0]
    size = float(np.linalg.norm(omega))
    if size < 0.5:  # mostly translation: a prism, not a screw
        return None
    axis = omega / size
    shoulder = np.abs(N @ axis) > 0.95  # faces across the axis allow turning, not screwing
    if refit and shoulder.any() and (~shoulder).sum() >= 12:
        return screw_axis(P[~shoulder], N[~shoulder], refit=False) or (
            axis,
            centre + np.cross(omega, c) / size**2,
        )
    return axis, centre + np.cross(omega, c) / size**2


def pitch_estimate(
    points_m: NDArray[np.float64],
    normals: NDArray[np.float64],
    axis: NDArray[np.float64],
    point: NDArray[np.float64],
    min_points: int = 12,
) -> float | None:
    """Signed pitch (metres of travel per turn along ``axis``, positive: right-handed) of
    the screw about the given line that the thread flanks among the contacts allow.

    On a helicoid, a screw of advance h per radian is tangent: n · (u × (x − p)) +
    h (n · u) = 0 at each point. Each flank point (normal neither along the axis, as on
    a shoulder, nor across it, as on a cylinder: 0.2 < |n · u| < 0.95) gives one h; the
    median is returned, or None with fewer than ``min_points`` flank points.
    """
    u = np.asarray(axis, float) / np.linalg.norm(axis)
    P, N = np.asarray(points_m, float), np.asarray(normals, float)
    nu = N @ u
    flank = (np.abs(nu) > 0.2) & (np.abs(nu) < 0.95)
    if flank.sum() < min_points:
        return None
    h = -np.einsum("ij,ij->i", N[flank], np.cross(u, P[flank] - point)) / nu[flank]
    return float(np.median(h) * 2.0 * np.pi)


def surface_samples(mesh: trimesh.Trimesh, count: int, seed: int) -> NDArray[np.float64]:
    """``count`` area-weighted surface samples plus up to ``count`` of the vertices (corners
    and edges matter for penetration), evenly strided when the mesh has more."""
    return np.vstack([_strided_vertices(mesh, count), face_samples(mesh, count, seed)[0]])


def _strided_vertices(mesh: trimesh.Trimesh, count: int) -> NDArray[np.float64]:
    verts = np.asarray(mesh.vertices)
    if len(verts) > count:
        verts = verts[np.linspace(0, len(verts) - 1, count).round().astype(int)]
    return verts


def face_samples(
    mesh: trimesh.Trimesh, count: int, seed: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``count`` area-weighted surface samples and the outward normal of each one's face."""
    pts, face = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(pts), np.asarray(mesh.face_normals[face], float)


def _downsample(
    points: NDArray, normals: NDArray, voxel_m: float, cap: int
) -> tuple[NDArray, NDArray]:
    keys = np.floor(points / voxel_m).astype(np.int64)
    _, idx = np.unique(keys, axis=0, return_index=True)
    idx = np.sort(idx)
    if len(idx) > cap:
        idx = idx[np.linspace(0, len(idx) - 1, cap).round().astype(int)]
    n = normals[idx]
    return points[idx], n / np.linalg.norm(n, axis=1, keepdims=True)


def compute_contacts(
    parts: Mapping[str, Part],
    contact_eps_m: float,
    samples_per_part: int = 4000,
    max_points_per_contact: int = 256,
    seed: int = 0,
) -> ContactGraph:
    """Contact graph of parts at their assembled poses.

    Pairs with overlapping AABBs are tested with Coal's distance; pairs within
    ``contact_eps_m`` get contact points from dense surface samples of both parts that lie
    within ``contact_eps_m`` of (or inside) the other part (exact signed distance), reduced
    on a voxel grid. A contact point's normal is that of the face it was sampled on (not
    the other part's edge pseudonormal, which would tilt normals at patch borders). The
    penetration depth is measured independently of those contact points: the deepest
    vertex or surface sample of either part inside the other (signed distance).
    """
    ids = list(parts)
    on_faces = {
        pid: face_samples(parts[pid].mesh, samples_per_part, seed + k) for k, pid in enumerate(ids)
    }
    # the same points as surface_samples(), without sampling the faces a second time
    samples = {
        pid: np.vstack([_strided_vertices(parts[pid].mesh, samples_per_part), on_faces[pid][0]])
        for pid in ids
    }
    identity = coal.Transform3s()
    contacts: dict[tuple[str, str], Contact] = {}
    voxel = max(2.0 * contact_eps_m, 0.002)
    for a, b in itertools.combinations(ids, 2):
        A, B = parts[a], parts[b]
        if np.any(A.bounds_m[0] > B.bounds_m[1] + contact_eps_m) or np.any(
            B.bounds_m[0] > A.bounds_m[1] + contact_eps_m
        ):
            continue
        dreq, dres = coal.DistanceRequest(), coal.DistanceResult()
        gap = float(
            coal.distance(
                A.collision_geometry, identity, B.collision_geometry, identity, dreq, dres
            )
        )
        if gap > contact_eps_m:
            continue
        pts_list, nrm_list = [], []
        depth = 0.0
        for src, dst, sign in ((A, B, 1.0), (B, A, -1.0)):
            lo, hi = dst.bounds_m[0] - contact_eps_m, dst.bounds_m[1] + contact_eps_m
            P = samples[src.id]
            P = P[np.all((lo <= P) & (hi >= P), axis=1)]
            if len(P):
                depth = max(depth, -float(dst.sdf(P).min()))
            Q, Nq = on_faces[src.id]
            keep = np.all((lo <= Q) & (hi >= Q), axis=1)
            Q, Nq = Q[keep], Nq[keep]
            if len(Q) == 0:
                continue
            sd, _, n_dst, on_face = dst.sdf.query_features(Q)
            # facing surfaces only: a sample beside a coplanar face of the other part (or
            # on a side face next to its edge) is no contact
            opposed = np.einsum("ij,ij->i", Nq, n_dst) < -0.5
            near = (sd <= contact_eps_m) & opposed
            # the normal of the face in contact: dst's where the closest point is inside one
            # of its faces (an edge of src touching it), else src's own (src's face touching
            # an edge of dst). From a to b: src's +n or dst's -n for src = a.
            n = np.where(on_face[:, None], -n_dst, Nq)
            pts_list.append(Q[near])
            nrm_list.append(sign * n[near])
        if pts_list and sum(len(p) for p in pts_list):
            pts, nrm = _downsample(
                np.vstack(pts_list), np.vstack(nrm_list), voxel, max_points_per_contact
            )
        else:
            # no facing samples: a tiny contact the sampling missed, or an overlap whose
            # surfaces do not face each other (coplanar sides, a plate sunk into a block).
            # Coal's nearest points stand for the contact; the depth measured above from
            # the samples and vertices inside the other part is kept either way
            p1, p2 = np.asarray(dres.getNearestPoint1()), np.asarray(dres.getNearestPoint2())
            pts = ((p1 + p2) / 2.0)[None]
            n = np.asarray(dres.normal, float)
            nrm = (n / (np.linalg.norm(n) or 1.0))[None]
        distance = -depth if depth > 0.0 else max(gap, 0.0)
        contacts[(a, b)] = Contact(a, b, distance, pts, nrm)
    return ContactGraph(tuple(ids), contacts)
