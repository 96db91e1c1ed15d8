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
