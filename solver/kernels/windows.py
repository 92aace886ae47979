"""Gaussian-window moments of a scalar field on samples (solver.color_guides' descriptors): at each centre p,

    S0 = Σ_i w_i,   μ = Σ_i w_i L_i / S0,   g = ‖Σ_i w_i (L_i - μ)(x_i - p)‖ / (σ S0),

over the samples x_i within `radius` of p, with w_i = a_i exp(-‖x_i - p‖² / 2σ²) (a_i the area a sample stands
for). The samples are bucketed once in a grid of cells `radius` wide (sorted by cell; wider where a huge extent
would overflow the int64 cell keys), so each centre visits the 27 cells around its own; the sums run in one pass,
Σ w (L - μ)(x - p) = Σ w L (x - p) - μ Σ w (x - p).
"""
from __future__ import annotations

import numba
import numpy as np

from ..grid import cell_keys, fits_keys


def window_moments(centers: np.ndarray, points: np.ndarray, values: np.ndarray, areas: np.ndarray, sigma: float,
                   radius: float) -> np.ndarray:
    """(Q, 2): μ and g (above) at centers (Q, 3) over the samples points (S, 3) with values L (S,) and areas a (S,);
    a centre with no sample within radius gets μ = g = 0."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    out = np.zeros((len(centers), 2))
    if len(points) == 0 or len(centers) == 0:
        return out
    lo = points.min(axis=0)
    cell = float(radius)
    while not fits_keys(np.floor(np.ptp(points, axis=0) / cell) + 1):
        cell *= 2.0                # wider cells still hold every sample within radius among the 27 around a centre
    cells = np.floor((points - lo) / cell).astype(np.int64)
    dims = cells.max(axis=0) + 1
    keys = cell_keys(cells, dims)
    order = np.argsort(keys, kind="stable")
    keys = keys[order]
    starts = np.flatnonzero(np.concatenate([[True], keys[1:] != keys[:-1]]))     # each cell's run in the sorted keys
    unique = keys[starts]
    ends = np.append(starts[1:], len(keys))
    _window_moments(np.ascontiguousarray(centers, dtype=np.float64), points[order],
                    np.ascontiguousarray(values, dtype=np.float64)[order],
                    np.ascontiguousarray(areas, dtype=np.float64)[order], lo, dims, unique, starts.astype(np.int64),
                    ends.astype(np.int64), float(sigma), float(radius), cell, out)
    return out


@numba.njit(cache=True, nogil=True)
def _window_moments(centers, points, values, areas, lo, dims, unique, starts, ends, sigma, radius, cell, out):
    r2 = radius * radius
    inv2s2 = 1.0 / (2.0 * sigma * sigma)
    for q in range(len(centers)):
        px = centers[q, 0]
        py = centers[q, 1]
        pz = centers[q, 2]
        cx = int(np.floor((px - lo[0]) / cell))
        cy = int(np.floor((py - lo[1]) / cell))
        cz = int(np.floor((pz - lo[2]) / cell))
        s0 = 0.0
        s1 = 0.0
        v0x = 0.0
        v0y = 0.0
        v0z = 0.0
        v1x = 0.0
        v1y = 0.0
        v1z = 0.0
        for ix in range(max(cx - 1, 0), min(cx + 2, dims[0])):
            for iy in range(max(cy - 1, 0), min(cy + 2, dims[1])):
                for iz in range(max(cz - 1, 0), min(cz + 2, dims[2])):
                    key = (ix * dims[1] + iy) * dims[2] + iz
                    k = np.searchsorted(unique, key)
                    if k >= len(unique) or unique[k] != key:
                        continue
                    for i in range(starts[k], ends[k]):
                        dx = points[i, 0] - px
                        dy = points[i, 1] - py
                        dz = points[i, 2] - pz
                        d2 = dx * dx + dy * dy + dz * dz
                        if d2 > r2:
                            continue
                        w = areas[i] * np.exp(-d2 * inv2s2)
                        wl = w * values[i]
                        s0 += w
                        s1 += wl
                        v0x += w * dx
                        v0y += w * dy
                        v0z += w * dz
                        v1x += wl * dx
                        v1y += wl * dy
                        v1z += wl * dz
        if s0 > 0.0:
            mean = s1 / s0
            fx = v1x - mean * v0x
            fy = v1y - mean * v0y
            fz = v1z - mean * v0z
            out[q, 0] = mean
            out[q, 1] = np.sqrt(fx * fx + fy * fy + fz * fz) / (sigma * s0)
