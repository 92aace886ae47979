"""Blends of node transforms at points: f(v) = Σ_k w_k [R_k (v - g_k) + g_k + t_k], arms a_k = R_k (v - g_k), and
normals turned by the blended rotation Σ_k w_k R_k (solver.deformation). The same blend of affine nodes
(solver.affine: R_k any 3x3 matrix A_k) turns normals by the cofactor of Σ_k w_k A_k instead (`cofactor_normals`).

The inputs are passed to the kernels as read-only arrays, so each kernel has one compiled version whichever
caller's arrays (writable or not) it gets."""
from __future__ import annotations

import numba
import numpy as np


def deform(rotations, translations, nodes, points, point_nodes, point_weights,
           affine: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """arms (N, K, 3) and deformed points (N, 3) of points (N, 3) with blend nodes / weights (N, K), for node
    rotations (M, 3, 3) (or, affine, any matrices), translations (M, 3) and positions (M, 3)."""
    arms = np.empty(point_nodes.shape + (3,))
    moved = np.empty((len(points), 3))
    _deform(_f(rotations), _f(translations), _f(nodes), _f(points), _i(point_nodes), _f(point_weights), arms, moved,
            True, bool(affine))
    return arms, moved


def apply(rotations, translations, nodes, points, point_nodes, point_weights, affine: bool = False) -> np.ndarray:
    """The deformed points (N, 3) of `deform`, without keeping the arms."""
    moved = np.empty((len(points), 3))
    _deform(_f(rotations), _f(translations), _f(nodes), _f(points), _i(point_nodes), _f(point_weights),
            np.empty((0, 0, 3)), moved, False, bool(affine))
    return moved


def rotate_normals(rotations, normals, point_nodes, point_weights) -> np.ndarray:
    """(N, 3) normals (N, 3) turned by Σ_k w_k R_k and normalized (a zero result stays zero)."""
    out = np.empty((len(normals), 3))
    _rotate_normals(_f(rotations), _f(normals), _i(point_nodes), _f(point_weights), out)
    return out


def cofactor_normals(matrices, normals, point_nodes, point_weights) -> np.ndarray:
    """(N, 3) normals (N, 3) turned by the cofactor of the blended matrix Σ_k w_k A_k (det(A) A⁻ᵀ, from cross
    products of its columns) and normalized (a zero result stays zero), for node matrices (M, 3, 3)."""
    out = np.empty((len(normals), 3))
    _cofactor_normals(_f(matrices), _f(normals), _i(point_nodes), _f(point_weights), out)
    return out


def _f(a) -> np.ndarray:
    return _read_only(np.ascontiguousarray(a, dtype=np.float64))


def _i(a) -> np.ndarray:
    return _read_only(np.ascontiguousarray(a, dtype=np.int64))


def _read_only(a: np.ndarray) -> np.ndarray:
    if not a.flags.writeable:
        return a
    view = a.view()
    view.flags.writeable = False
    return view


@numba.njit(cache=True, nogil=True, inline="always")
def _row_times(m, j, r, x0, x1, x2, affine):
    """Row r of m[j] times x: in the order 0, 1, 2 for rotations; for affine nodes, (0 + 2) + 1, the order of the
    np.einsum these kernels replaced there (so that the affine path's results did not change)."""
    if affine:
        return (m[j, r, 0] * x0 + m[j, r, 2] * x2) + m[j, r, 1] * x1
    return m[j, r, 0] * x0 + m[j, r, 1] * x1 + m[j, r, 2] * x2


@numba.njit(cache=True, nogil=True)
def _deform(rotations, translations, nodes, points, point_nodes, point_weights, arms, moved, keep_arms, affine):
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
            a0 = _row_times(rotations, j, 0, o0, o1, o2, affine)
            a1 = _row_times(rotations, j, 1, o0, o1, o2, affine)
            a2 = _row_times(rotations, j, 2, o0, o1, o2, affine)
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


@numba.njit(cache=True, nogil=True, inline="always")
def _write_unit(out, u, y0, y1, y2):
    """out[u] = (y0, y1, y2) / its length, or 0 for a zero vector."""
    length = np.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
    if length > 0:
        out[u, 0] = y0 / length
        out[u, 1] = y1 / length
        out[u, 2] = y2 / length
    else:
        out[u, 0] = 0.0
        out[u, 1] = 0.0
        out[u, 2] = 0.0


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
        _write_unit(out, u, y0, y1, y2)


@numba.njit(cache=True, nogil=True)
def _cofactor_normals(matrices, normals, point_nodes, point_weights, out):
    n, k = point_nodes.shape
    a = np.empty((3, 3))
    cof3 = np.empty((1, 3, 3))
    cof = cof3[0]
    for u in range(n):
        a[:] = 0.0
        for b in range(k):
            j = point_nodes[u, b]
            w = point_weights[u, b]
            for r in range(3):
                for c in range(3):
                    a[r, c] += w * matrices[j, r, c]
        for r in range(3):                      # cof(A) = [c1 x c2, c2 x c0, c0 x c1], c: A's columns
            s = (r + 1) % 3
            t = (r + 2) % 3
            cof[0, r] = a[1, s] * a[2, t] - a[2, s] * a[1, t]
            cof[1, r] = a[2, s] * a[0, t] - a[0, s] * a[2, t]
            cof[2, r] = a[0, s] * a[1, t] - a[1, s] * a[0, t]
        y0 = _row_times(cof3, 0, 0, normals[u, 0], normals[u, 1], normals[u, 2], True)
        y1 = _row_times(cof3, 0, 1, normals[u, 0], normals[u, 1], normals[u, 2], True)
        y2 = _row_times(cof3, 0, 2, normals[u, 0], normals[u, 1], normals[u, 2], True)
        _write_unit(out, u, y0, y1, y2)
