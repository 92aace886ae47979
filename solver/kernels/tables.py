"""Per-vertex tables of a mesh's faces (solver.target.vertex_face_table), by a counting sort in one pass."""
from __future__ import annotations

import numba
import numpy as np


def vertex_faces(num_vertices: int, faces: np.ndarray) -> np.ndarray:
    """(V, D) indices of the faces around each vertex, in increasing face order, padded with -1 (D = the largest
    valence, at least 1); faces (F, 3) with indices in [0, V)."""
    faces = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    if faces.size and (faces.min() < 0 or faces.max() >= num_vertices):
        raise ValueError(f"face indices must lie in [0, {num_vertices})")
    counts = np.bincount(faces.ravel(), minlength=num_vertices)
    width = max(int(counts.max()) if len(counts) else 0, 1)
    table = np.full((num_vertices, width), -1, dtype=np.int64)
    _fill(faces, np.zeros(num_vertices, dtype=np.int64), table)
    return table


@numba.njit(cache=True, nogil=True)
def _fill(faces, filled, table):
    for f in range(len(faces)):
        for j in range(3):
            v = faces[f, j]
            table[v, filled[v]] = f
            filled[v] += 1
