"""Plane fits to k-nearest-neighbour patches (solver.normals.point_cloud_normals), compiled: each point's patch
covariance, its eigenvectors and the widest angular gap between neighbours in the tangent plane, in one pass
without the (N, k, 3) temporaries of the numpy version (300k points, k = 12: 0.3 s against 1.9 s); and the dot
products of normals along the edges of a graph, for their orientation (1.8M edges: 17 ms against 0.28 s gathered)."""
from __future__ import annotations

import numba
import numpy as np

from ..threads import shared_pool

PARALLEL_MIN_ROWS = 10_000
"""Each thread of a split plane fit takes at least this many rows (300k rows: 0.28 s on one thread)."""


def plane_fits(points: np.ndarray, neighbors: np.ndarray,
               threads: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """points (N, 3); neighbors (N, m) indices, each row the point itself first and then its neighbours; the rows
    split over up to `threads` threads (each row's fit is its own, so the result is the same on any count).

    Returns eigvals (N, 3) ascending, eigvecs (N, 3, 3) with eigvecs[:, :, j] the unit eigenvector of eigvals[:, j]
    of the covariance Σ_k (p_k - c)(p_k - c)ᵀ of the m points about their centroid c (as np.linalg.eigh, up to
    each vector's sign), and gap (N,) the widest angle between consecutive neighbours (the row's points after the
    first, offset from the first) around the point in the plane of the two largest eigenvectors."""
    pts = np.ascontiguousarray(points, dtype=np.float64)
    idx = np.ascontiguousarray(neighbors, dtype=np.int64)
    threads = max(1, min(int(threads), len(idx) // PARALLEL_MIN_ROWS))
    if threads == 1:
        return _plane_fits(pts, idx)
    bounds = np.linspace(0, len(idx), threads + 1).astype(np.int64)
    parts = list(shared_pool(threads).map(lambda a, b: _plane_fits(pts, idx[a:b]), bounds[:-1], bounds[1:]))
    return tuple(np.concatenate([part[i] for part in parts]) for i in range(3))


@numba.njit(cache=True, nogil=True)
def _plane_fits(points, idx):
    n, m = idx.shape
    eigvals = np.empty((n, 3))
    eigvecs = np.empty((n, 3, 3))
    gap = np.zeros(n)
    cov = np.empty((3, 3))
    vec = np.empty((3, 3))
    val = np.empty(3)
    angles = np.empty(max(m - 1, 1))
    for i in range(n):
        c0 = 0.0
        c1 = 0.0
        c2 = 0.0
        for a in range(m):
            j = idx[i, a]
            c0 += points[j, 0]
            c1 += points[j, 1]
            c2 += points[j, 2]
        c0 /= m
        c1 /= m
        c2 /= m
        s00 = s01 = s02 = s11 = s12 = s22 = 0.0
        for a in range(m):
            j = idx[i, a]
            d0 = points[j, 0] - c0
            d1 = points[j, 1] - c1
            d2 = points[j, 2] - c2
            s00 += d0 * d0
            s01 += d0 * d1
            s02 += d0 * d2
            s11 += d1 * d1
            s12 += d1 * d2
            s22 += d2 * d2
        cov[0, 0] = s00
        cov[0, 1] = s01
        cov[0, 2] = s02
        cov[1, 0] = s01
        cov[1, 1] = s11
        cov[1, 2] = s12
        cov[2, 0] = s02
        cov[2, 1] = s12
        cov[2, 2] = s22
        _jacobi_eigen(cov, val, vec)
        for r in range(3):
            eigvals[i, r] = val[r]
            for col in range(3):
                eigvecs[i, r, col] = vec[r, col]
        if m < 2:
            continue
        # angular gap in the tangent plane: u the largest eigenvector, v the middle one
        p0 = points[idx[i, 0], 0]
        p1 = points[idx[i, 0], 1]
        p2 = points[idx[i, 0], 2]
        for a in range(1, m):
            j = idx[i, a]
            d0 = points[j, 0] - p0
            d1 = points[j, 1] - p1
            d2 = points[j, 2] - p2
            du = d0 * vec[0, 2] + d1 * vec[1, 2] + d2 * vec[2, 2]
            dv = d0 * vec[0, 1] + d1 * vec[1, 1] + d2 * vec[2, 1]
            angles[a - 1] = np.arctan2(dv, du)
        for a in range(1, m - 1):           # insertion sort: m is small
            x = angles[a]
            b = a - 1
            while b >= 0 and angles[b] > x:
                angles[b + 1] = angles[b]
                b -= 1
            angles[b + 1] = x
        widest = angles[0] + 2.0 * np.pi - angles[m - 2]
        for a in range(1, m - 1):
            g = angles[a] - angles[a - 1]
            if g > widest:
                widest = g
        gap[i] = widest
    return eigvals, eigvecs, gap


@numba.njit(cache=True, nogil=True)
def _jacobi_eigen(cov, val, vec):
    """Eigen-decomposition of a symmetric 3x3 by cyclic Jacobi rotations (converges quadratically; stops when the
    off-diagonal is below 1e-30 of the diagonal's scale). cov is overwritten; val (3,) ascending, vec (3, 3) the
    eigenvectors as columns. solver.kernels.descriptors calls it too: numba's disk cache of that caller does not see
    an edit here (clear solver/kernels/__pycache__ after one)."""
    for r in range(3):
        for c in range(3):
            vec[r, c] = 1.0 if r == c else 0.0
    scale = abs(cov[0, 0]) + abs(cov[1, 1]) + abs(cov[2, 2])
    for _ in range(50):
        off = cov[0, 1] * cov[0, 1] + cov[0, 2] * cov[0, 2] + cov[1, 2] * cov[1, 2]
        if off <= 1e-30 * scale * scale:
            break
        for p in range(2):
            for q in range(p + 1, 3):
                apq = cov[p, q]
                if apq == 0.0:
                    continue
                theta = (cov[q, q] - cov[p, p]) / (2.0 * apq)
                t = 1.0 / (abs(theta) + np.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                cs = 1.0 / np.sqrt(t * t + 1.0)
                sn = t * cs
                for k in range(3):
                    akp = cov[k, p]
                    akq = cov[k, q]
                    cov[k, p] = cs * akp - sn * akq
                    cov[k, q] = sn * akp + cs * akq
                for k in range(3):
                    apk = cov[p, k]
                    aqk = cov[q, k]
                    cov[p, k] = cs * apk - sn * aqk
                    cov[q, k] = sn * apk + cs * aqk
                for k in range(3):
                    vkp = vec[k, p]
                    vkq = vec[k, q]
                    vec[k, p] = cs * vkp - sn * vkq
                    vec[k, q] = sn * vkp + cs * vkq
    d0 = cov[0, 0]
    d1 = cov[1, 1]
    d2 = cov[2, 2]
    # sort ascending, permuting the columns
    order0 = 0
    order1 = 1
    order2 = 2
    if d0 > d1:
        d0, d1 = d1, d0
        order0, order1 = order1, order0
    if d1 > d2:
        d1, d2 = d2, d1
        order1, order2 = order2, order1
    if d0 > d1:
        d0, d1 = d1, d0
        order0, order1 = order1, order0
    val[0] = d0
    val[1] = d1
    val[2] = d2
    for k in range(3):
        x0 = vec[k, order0]
        x1 = vec[k, order1]
        x2 = vec[k, order2]
        vec[k, 0] = x0
        vec[k, 1] = x1
        vec[k, 2] = x2


def edge_dots(vectors: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(E,) vectors[rows[e]] · vectors[cols[e]] for vectors (N, 3) and edges rows, cols (E,), in float64, summed in
    the order numpy's einsum("ij,ij->i", vectors[rows], vectors[cols]) sums float64 rows here, (x + z) + y, so the
    same bit for bit (tests/solver/test_kernels.py checks it on the installed numpy)."""
    vec = np.ascontiguousarray(vectors, dtype=np.float64)
    a = np.ascontiguousarray(rows, dtype=np.int64)
    b = np.ascontiguousarray(cols, dtype=np.int64)
    if len(a) != len(b):
        raise ValueError("rows and cols differ in length")
    if len(a) and (min(a.min(), b.min()) < 0 or max(a.max(), b.max()) >= len(vec)):
        raise ValueError("edge indices out of range")
    return _edge_dots(vec, a, b)


@numba.njit(cache=True, nogil=True)
def _edge_dots(vec, rows, cols):
    out = np.empty(len(rows))
    for e in range(len(rows)):
        i = rows[e]
        j = cols[e]
        out[e] = (vec[i, 0] * vec[j, 0] + vec[i, 2] * vec[j, 2]) + vec[i, 1] * vec[j, 1]
    return out
