"""The local shape descriptors' histogram blocks (solver.descriptors), compiled: per point, the normal of its
neighbourhood, the three pair features against each neighbour and their histogram, then the FPFH weighting, in one
pass without the (P, k, 3) temporaries of the numpy version (a FAUST body's 1979 voxel samples: k = 96 0.19 s ->
4 ms, k = 24 38 -> 2 ms).

The numpy version's sums are kept where they decide a bin or enter the result: the histograms are counts over k,
the neighbours' mean sums their histograms in neighbour order, as numpy's mean over that axis does. The normal is
the smallest eigenvector of the neighbours' covariance by Jacobi rotations (solver.kernels.planes) instead of
LAPACK's eigh. Where the smallest eigenvalue is distinct the two agree to rounding and the features take absolute
values, so a feature changes its bin only within rounding of a bin edge (no histogram differed on the test shapes,
the FAUST samples or the benchmark's cases); where a neighbourhood is collinear its normal is any vector across the
line, and the two pick different ones.

numba's disk cache keys `_histogram_block` on this file only: after an edit to solver.kernels.planes._jacobi_eigen,
which it calls, clear solver/kernels/__pycache__."""
from __future__ import annotations

import numba
import numpy as np

from .planes import _jacobi_eigen


def histogram_block(points: np.ndarray, neighbors: np.ndarray, bins: int) -> np.ndarray:
    """(P, 3 bins) FPFH-weighted histograms of the pair features of points (P, 3) over neighbors (P, k) (indices,
    self left out), each feature's histogram summing to 1 (solver.descriptors explains the features)."""
    pts = np.ascontiguousarray(points, dtype=np.float64)
    idx = np.ascontiguousarray(neighbors, dtype=np.int64)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
        raise ValueError("points must be finite, (P, 3)")
    if int(bins) < 1:
        raise ValueError(f"bins must be at least 1, got {bins}")
    if idx.ndim != 2 or len(idx) != len(pts):
        raise ValueError("neighbors must be (P, k) for P points")
    if idx.size and (idx.min() < 0 or idx.max() >= len(pts)):
        raise ValueError("neighbor indices out of range")
    if idx.shape[1] == 0:
        raise ValueError("at least one neighbour per point")
    return _histogram_block(pts, idx, int(bins))


@numba.njit(cache=True, nogil=True)
def _histogram_block(points, idx, bins):
    n, k = idx.shape
    normals = np.empty((n, 3))
    cov = np.empty((3, 3))
    vec = np.empty((3, 3))
    val = np.empty(3)
    for i in range(n):
        m0 = 0.0
        m1 = 0.0
        m2 = 0.0
        for a in range(k):
            j = idx[i, a]
            m0 += points[j, 0] - points[i, 0]
            m1 += points[j, 1] - points[i, 1]
            m2 += points[j, 2] - points[i, 2]
        m0 /= k
        m1 /= k
        m2 /= k
        s00 = s01 = s02 = s11 = s12 = s22 = 0.0
        for a in range(k):
            j = idx[i, a]
            d0 = points[j, 0] - points[i, 0] - m0
            d1 = points[j, 1] - points[i, 1] - m1
            d2 = points[j, 2] - points[i, 2] - m2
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
        normals[i, 0] = vec[0, 0]
        normals[i, 1] = vec[1, 0]
        normals[i, 2] = vec[2, 0]
    simple = np.zeros((n, 3 * bins))
    for i in range(n):
        for a in range(k):
            j = idx[i, a]
            o0 = points[j, 0] - points[i, 0]
            o1 = points[j, 1] - points[i, 1]
            o2 = points[j, 2] - points[i, 2]
            length = max(np.sqrt(o0 * o0 + o1 * o1 + o2 * o2), 1e-12)
            o0 /= length
            o1 /= length
            o2 /= length
            f0 = abs(normals[i, 0] * o0 + normals[i, 1] * o1 + normals[i, 2] * o2)
            f1 = abs(normals[j, 0] * o0 + normals[j, 1] * o1 + normals[j, 2] * o2)
            f2 = abs(normals[i, 0] * normals[j, 0] + normals[i, 1] * normals[j, 1] + normals[i, 2] * normals[j, 2])
            simple[i, min(int(f0 * bins), bins - 1)] += 1.0
            simple[i, bins + min(int(f1 * bins), bins - 1)] += 1.0
            simple[i, 2 * bins + min(int(f2 * bins), bins - 1)] += 1.0
        for s in range(3 * bins):
            simple[i, s] /= k
    out = np.empty((n, 3 * bins))
    acc = np.empty(3 * bins)
    for i in range(n):
        for s in range(3 * bins):
            acc[s] = 0.0
        for a in range(k):
            j = idx[i, a]
            for s in range(3 * bins):
                acc[s] += simple[j, s]
        for s in range(3 * bins):
            out[i, s] = 0.5 * (simple[i, s] + acc[s] / k)
    return out
