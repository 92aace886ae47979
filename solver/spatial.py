"""Small helpers for nearest-neighbour queries."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .threads import current_budget

PARALLEL_QUERY_MIN = 2000
"""Below this many queries a KD-tree query runs on one thread: starting threads costs more than it saves. Measured
(k = 1 into 20k points, 2 cores): 500 queries 0.47 ms on one thread, 0.48 on two; 1000: 0.68 / 0.83; 2000:
2.1 / 1.2; 5000: 5.2 / 3.1; 20000: 25 / 11."""


def query_workers(num_queries: int) -> int:
    """The `workers` argument for cKDTree.query: all cores (or the thread budget in force, solver.threads) for
    large batches, one thread otherwise."""
    if num_queries < PARALLEL_QUERY_MIN:
        return 1
    budget = current_budget()
    return -1 if budget is None else budget


def spatial_order(points: np.ndarray) -> tuple[np.ndarray, cKDTree]:
    """A permutation (N,) of points (N, 3) that puts near points near in memory, and the KD-tree over points[order].

    The order is that of the points' Morton codes (Z-order: the bits of their coordinates on a 2^21 grid over the
    bounding box, interleaved), so it depends on the points and not on the order they came in (but for points
    closer than 2^-21 of the bounding box, which keep theirs). A point cloud's points often come in random order
    (sampled, thinned, merged scans); every k-NN query and every gather of per-point values then misses the cache.
    In Z-order, the plane fits of 300k points take 1.3 s instead of 2.1 s, and a k = 13 query of all of them
    0.24 s instead of 0.8 s."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return np.arange(0), cKDTree(points.reshape(0, 3))
    low = points.min(axis=0)
    extent = max(float((points.max(axis=0) - low).max()), 1e-300)
    grid = np.minimum((points - low) * ((1 << MORTON_BITS) / extent), (1 << MORTON_BITS) - 1).astype(np.uint64)
    code = _spread_bits(grid[:, 0]) | (_spread_bits(grid[:, 1]) << np.uint64(1)) | (
        _spread_bits(grid[:, 2]) << np.uint64(2))
    order = np.argsort(code, kind="stable")
    return order, cKDTree(points[order])


MORTON_BITS = 21
"""Bits per axis of the Morton code (3 x 21 = 63 bits)."""


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """(N,) uint64 with the low 21 bits of v moved to every third bit (bit i to bit 3i)."""
    v = v & np.uint64(0x1FFFFF)
    v = (v | (v << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x1249249249249249)
    return v
