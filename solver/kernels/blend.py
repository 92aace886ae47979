"""Blends of node transforms at points: f(v) = Σ_k w_k [R_k (v - g_k) + g_k + t_k], arms a_k = R_k (v - g_k), and
normals turned by the blended rotation Σ_k w_k R_k (solver.deformation)."""
from __future__ import annotations

import numba
import numpy as np


def deform(rotations, translations, nodes, points, point_nodes, point_weights) -> tuple[np.ndarray, np.ndarray]:
    """arms (N, K, 3) and deformed points (N, 3) of points (N, 3) with blend nodes / weights (N, K), for node
    rotations (M, 3, 3), translations (M, 3) and positions (M, 3)."""
    arms = np.empty(point_nodes.shape + (3,))
    moved = np.empty((len(points), 3))
    _deform(_f(rotations), _f(translations), _f(nodes), _f(points), _i(point_nodes), _f(point_weights), arms, moved,
            True)
    return arms, moved


def apply(rotations, translations, nodes, points, point_nodes, point_weights) -> np.ndarray:
    """The deformed points (N, 3) of `deform`, without keeping the arms."""
    moved = np.empty((len(points), 3))
    _deform(_f(rotations), _f(translations), _f(nodes), _f(points), _i(point_nodes), _f(point_weights),
            np.empty((0, 0, 3)), moved, False)
    return moved


def rotate_normals(rotations, normals, point_nodes, point_weights) -> np.ndarray:
    """(N, 3) normals (N, 3) turned by Σ_k w_k R_k and normalized (a zero result stays zero)."""
    out = np.empty((len(normals), 3))
    _rotate_normals(_f(rotations), _f(normals), _i(point_nodes), _f(point_weights), out)
    return out


def _f(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def _i(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.int64)


@numba.njit(cache=True, nogil=True)
def _deform(rotations, translations, nodes, points, point_nodes, point_weights, arms, moved, keep_arms):
    n, k = point_nodes.shape
    for u in range(n):
        m0 = 0.0
        m1 = 0.0
        m2 = 0.0
        for b in range(k):
            j = point_nodes[u, b]
            w = point_weights[u, b]
            o0 = points[u, 0] - nodes[j, 0]
            o1 = points[u, 1] - nodes[j, 1]
            o2 = points[u, 2] - nodes[j, 2]
            a0 = rotations[j, 0, 0] * o0 + rotations[j, 0, 1] * o1 + rotations[j, 0, 2] * o2
            a1 = rotations[j, 1, 0] * o0 + rotations[j, 1, 1] * o1 + rotations[j, 1, 2] * o2
            a2 = rotations[j, 2, 0] * o0 + rotations[j, 2, 1] * o1 + rotations[j, 2, 2] * o2
            if keep_arms:
                arms[u, b, 0] = a0
                arms[u, b, 1] = a1
                arms[u, b, 2] = a2
            m0 += w * (a0 + nodes[j, 0] + translations[j, 0])
            m1 += w * (a1 + nodes[j, 1] + translations[j, 1])
            m2 += w * (a2 + nodes[j, 2] + translations[j, 2])
        moved[u, 0] = m0
        moved[u, 1] = m1
        moved[u, 2] = m2


@numba.njit(cache=True, nogil=True)
def _rotate_normals(rotations, normals, point_nodes, point_weights, out):
    n, k = point_nodes.shape
    for u in range(n):
        x0 = normals[u, 0]
        x1 = normals[u, 1]
        x2 = normals[u, 2]
        y0 = 0.0
        y1 = 0.0
        y2 = 0.0
        for b in range(k):
            j = point_nodes[u, b]
            w = point_weights[u, b]
            y0 += w * (rotations[j, 0, 0] * x0 + rotations[j, 0, 1] * x1 + rotations[j, 0, 2] * x2)
            y1 += w * (rotations[j, 1, 0] * x0 + rotations[j, 1, 1] * x1 + rotations[j, 1, 2] * x2)
            y2 += w * (rotations[j, 2, 0] * x0 + rotations[j, 2, 1] * x1 + rotations[j, 2, 2] * x2)
        length = np.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
        if length > 0:
            out[u, 0] = y0 / length
            out[u, 1] = y1 / length
            out[u, 2] = y2 / length
        else:
            out[u, 0] = 0.0
            out[u, 1] = 0.0
            out[u, 2] = 0.0
