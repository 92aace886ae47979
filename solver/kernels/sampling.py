"""Farthest-point sampling (solver.graph.sample_nodes): each next point is the one farthest from those chosen."""
from __future__ import annotations

import numba
import numpy as np


def farthest_points(points, first: int, limit: int, stop_spacing: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Indices (≤ limit,) into points (N, 3) chosen by farthest-point sampling from `first`, and each point's
    distance to its nearest chosen one (N,). With stop_spacing, stops before a point that lies within it of
    the chosen ones. Ties go to the lowest index (as np.argmax); distances are ‖p - c‖ as np.linalg.norm computes
    them, so the choice is that of the numpy loop it replaced."""
    pts = np.ascontiguousarray(points, dtype=np.float64)
    stop = stop_spacing is not None
    return _farthest_points(pts, int(first), int(limit), float(stop_spacing) if stop else 0.0, stop)


@numba.njit(cache=True, nogil=True)
def _farthest_points(points, first, limit, spacing, stop):
    n = len(points)
    chosen = np.empty(max(limit, 1), dtype=np.int64)
    chosen[0] = first
    count = 1
    min_d = np.empty(n)
    best = -1.0
    nxt = 0
    c0 = points[first, 0]
    c1 = points[first, 1]
    c2 = points[first, 2]
    for i in range(n):
        d0 = points[i, 0] - c0
        d1 = points[i, 1] - c1
        d2 = points[i, 2] - c2
        d = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        min_d[i] = d
        if d > best:
            best = d
            nxt = i
    while count < limit:
        if stop and min_d[nxt] <= spacing:
            break
        chosen[count] = nxt
        count += 1
        c0 = points[nxt, 0]
        c1 = points[nxt, 1]
        c2 = points[nxt, 2]
        best = -1.0
        for i in range(n):
            d0 = points[i, 0] - c0
            d1 = points[i, 1] - c1
            d2 = points[i, 2] - c2
            d = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            if d < min_d[i]:
                min_d[i] = d
            if min_d[i] > best:
                best = min_d[i]
                nxt = i
    return chosen[:count].copy(), min_d
