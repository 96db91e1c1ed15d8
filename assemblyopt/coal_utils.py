"""Conversions between numpy and Coal: transforms and triangle-mesh BVHs."""

from __future__ import annotations

import coal
import numpy as np
from numpy.typing import NDArray

from assemblyopt.geometry import Mat4


def to_coal(T: Mat4) -> coal.Transform3s:
    """Coal transform of a 4×4 pose."""
    return coal.Transform3s(np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]))


def bvh_from_mesh(vertices: NDArray, faces: NDArray) -> coal.BVHModelOBBRSS:
    """Coal BVH (OBB+RSS) of a triangle mesh given as vertices (n, 3) and faces (m, 3)."""
    bvh = coal.BVHModelOBBRSS()
    bvh.beginModel(len(faces), len(vertices))
    bvh.addVertices(np.ascontiguousarray(vertices, dtype=float))
    bvh.addTriangles(np.ascontiguousarray(faces, dtype=np.int32))
    bvh.endModel()
    bvh.computeLocalAABB()
    return bvh


def bvh_triangles(bvh: coal.BVHModelBase) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Vertices (n, 3) and triangles (m, 3) of a Coal BVH mesh (the inverse of
    :func:`bvh_from_mesh`)."""
    V = np.asarray(bvh.vertices(), float)
    F = np.array([[t[0], t[1], t[2]] for t in (bvh.tri_indices(k) for k in range(bvh.num_tris))])
    return V, F.reshape(-1, 3).astype(np.int64)
