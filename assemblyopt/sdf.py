"""Exact signed distance to a closed triangle mesh (libigl AABB tree + pseudonormal sign).

The AABB tree is built once per mesh; each query is a vectorised call. The sign comes from
the angle-weighted pseudonormal of the closest feature (face, edge or vertex), which is
exact for closed, consistently oriented meshes (Bærentzen & Aanæs, 2005).
"""

from __future__ import annotations

import igl
import numpy as np
import trimesh
from numpy.typing import NDArray


class MeshSDF:
    """Signed distance to one mesh in its own frame: negative inside, metres."""

    def __init__(self, mesh: trimesh.Trimesh, max_edge_m: float | None = None) -> None:
        """The closest-point tree is built over the triangles split until no edge is longer
        than ``max_edge_m`` (the surface, and so every distance, is unchanged; signs come
        from the original mesh's features); None: a length of the mesh's own
        (:func:`_split_for_tree`). A mesh with slivers across its extent (a fixture's flat
        top beside millimetre pocket walls, the fan of triangles from a threaded hole to a
        block's corners) otherwise gives a tree whose boxes overlap where the queries are:
        2-9x slower."""
        self.V = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
        self.F = np.ascontiguousarray(mesh.faces, dtype=np.int64)
        self.bounds = np.asarray(mesh.bounds, float)
        self._tree = igl.AABB()
        self._tree_V, self._tree_F = self.V, self.F
        self._tree_face: NDArray | None = None  # tree triangle -> original face
        if max_edge_m is None:
            V, F, idx = _split_for_tree(self.V, self.F)
        else:
            V, F, idx = trimesh.remesh.subdivide_to_size(
                self.V, self.F, max_edge=max_edge_m, return_index=True
            )
        if len(F) > len(self.F):
            self._tree_V = np.ascontiguousarray(V, dtype=np.float64)
            self._tree_F = np.ascontiguousarray(F, dtype=np.int64)
            self._tree_face = np.asarray(idx, dtype=np.int64)
        self._tree.init(self._tree_V, self._tree_F)
        self._FN = np.ascontiguousarray(mesh.face_normals, dtype=np.float64)
        self._VN = igl.per_vertex_normals(
            self.V, self.F, igl.PER_VERTEX_NORMALS_WEIGHTING_TYPE_ANGLE
        )
        self._EN, _, self._EMAP = igl.per_edge_normals(
            self.V, self.F, igl.PER_EDGE_NORMALS_WEIGHTING_TYPE_UNIFORM
        )

    def __call__(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """Signed distances of ``points`` (n, 3)."""
        return self.query(points)[0]

    def query(self, points: NDArray[np.float64]) -> tuple[NDArray, NDArray, NDArray]:
        """(signed distance, closest point, outward pseudonormal at it) for each point."""
        sd, C, N, _ = self.query_features(points)
        return sd, C, N

    def query_features(
        self, points: NDArray[np.float64]
    ) -> tuple[NDArray, NDArray, NDArray, NDArray[np.bool_]]:
        """Like :meth:`query`, plus whether the closest point lies inside a face (not on an
        edge or a vertex)."""
        P = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        if len(P) == 0:
            return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, bool)
        sqr, face, C = self._tree.squared_distance(self._tree_V, self._tree_F, P)
        if self._tree_face is not None:
            face = self._tree_face[face]
        tri = self.V[self.F[face]]  # (n, 3, 3)
        bary = _barycentric(C, tri)
        zero = bary <= 1e-6
        n_zero = zero.sum(axis=1)
        N = self._FN[face].copy()
        on_edge = n_zero == 1
        if on_edge.any():
            k = np.argmax(zero[on_edge], axis=1)  # the edge opposite vertex k
            N[on_edge] = self._EN[self._EMAP[face[on_edge] + k * len(self.F)]]
        on_vertex = n_zero >= 2
        if on_vertex.any():
            j = np.argmax(bary[on_vertex], axis=1)
            N[on_vertex] = self._VN[self.F[face[on_vertex], j]]
        side = np.einsum("ij,ij->i", P - C, N)
        dist = np.sqrt(np.maximum(sqr, 0.0))
        return np.where(side < 0.0, -dist, dist), C, N, n_zero == 0


#: :func:`_split_for_tree`: slivers are split to this many times the median edge, ...
TREE_EDGE_FACTOR = 4.0
#: ... or a longer length (doubled until) the tree has at most this many times the faces
TREE_FACE_GROWTH = 3.0


def _split_for_tree(V: NDArray, F: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """The triangles the closest-point tree is built over: the mesh's, with every edge
    longer than ``TREE_EDGE_FACTOR`` × the median edge split, that length doubled until
    the faces grow at most ``TREE_FACE_GROWTH``-fold (a fine mesh's few long slivers are
    split to a few median edges; a mesh of long triangles throughout, such as a coarse
    cylinder, at a longer length), and the original face of each."""
    if len(F) == 0:
        return V, F, np.arange(0)
    edges = np.linalg.norm(V[F[:, [1, 2, 0]]] - V[F], axis=2)
    longest = edges.max(axis=1)
    length = TREE_EDGE_FACTOR * float(np.median(edges))
    if not length > 0.0:
        return V, F, np.arange(len(F))
    while length < longest.max():
        # each split quarters a face and halves its edges: 4^k faces for 2^k too long
        halvings = np.ceil(np.log2(np.maximum(longest / length, 1.0)))
        if float(np.sum(4.0**halvings)) <= TREE_FACE_GROWTH * len(F):
            Vs, Fs, idx = trimesh.remesh.subdivide_to_size(V, F, max_edge=length, return_index=True)
            return Vs, Fs, np.asarray(idx)
        length *= 2.0
    return V, F, np.arange(len(F))


def _barycentric(p: NDArray, tri: NDArray) -> NDArray:
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) < 1e-300, 1e-300, den)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    return np.column_stack([1.0 - v - w, v, w])
