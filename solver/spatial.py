"""Nearest-neighbour queries: the KD-tree of 3D points, how many threads a query takes, a cache-friendly order.

KDTree answers the solver's 3D queries with pykdtree (measured on a FAUST body, 6890 points, k = 1: 5000 queries in
2.2 ms on one thread against scipy's cKDTree's 8.3 ms, 1.1 ms on two against 4.4 ms; the same neighbours and
distances, but for exact ties, which pykdtree breaks towards the lower index). pykdtree's own OpenMP threads are
kept at one per calling thread (its idle team would spin-wait, on the cores other work needs: measured +11 % CPU
over the 18 real pairs); a large query is instead split over query_workers' count of threads of a small pool.
Without pykdtree, or when its OpenMP runtime cannot be reached to set the count, KDTree is scipy's cKDTree with
the same interface.
"""
from __future__ import annotations

import ctypes
import glob
import os

import numpy as np
from scipy.spatial import cKDTree

from .threads import current_budget, shared_pool

PARALLEL_QUERY_MIN = 2000
"""Below this many queries a KD-tree query runs on one thread: starting threads costs more than it saves. Measured
(k = 1 into 20k points, 2 cores): 500 queries 0.47 ms on one thread, 0.48 on two; 1000: 0.68 / 0.83; 2000:
2.1 / 1.2; 5000: 5.2 / 3.1; 20000: 25 / 11."""


def query_workers(num_queries: int) -> int:
    """The `workers` argument for KDTree.query (as cKDTree's): all cores (or the thread budget in force,
    solver.threads) for large batches, one thread otherwise."""
    if num_queries < PARALLEL_QUERY_MIN:
        return 1
    budget = current_budget()
    return -1 if budget is None else budget


def spatial_order(points: np.ndarray) -> tuple[np.ndarray, KDTree]:
    """A permutation (N,) of points (N, 3) that puts near points near in memory, and the KD-tree over points[order].

    The order is that of the points' Morton codes (Z-order: the bits of their coordinates on a 2^21 grid over the
    bounding box, interleaved), so it depends on the points and not on the order they came in (but for points
    closer than 2^-21 of the bounding box, which keep theirs). A point cloud's points often come in random order
    (sampled, thinned, merged scans); every k-NN query and every gather of per-point values then misses the cache.
    In Z-order, the plane fits of 300k points take 1.3 s instead of 2.1 s, and a k = 13 query of all of them
    0.24 s instead of 0.8 s."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return np.arange(0), KDTree(points.reshape(0, 3))
    low = points.min(axis=0)
    extent = max(float((points.max(axis=0) - low).max()), 1e-300)
    grid = np.minimum((points - low) * ((1 << MORTON_BITS) / extent), (1 << MORTON_BITS) - 1).astype(np.uint64)
    code = _spread_bits(grid[:, 0]) | (_spread_bits(grid[:, 1]) << np.uint64(1)) | (
        _spread_bits(grid[:, 2]) << np.uint64(2))
    order = np.argsort(code, kind="stable")
    return order, KDTree(points[order])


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


def _openmp_threads_setter():
    """omp_set_num_threads of the OpenMP runtime pykdtree was linked with (its wheel ships its own libgomp), or None
    when pykdtree or that runtime is missing."""
    try:
        import pykdtree.kdtree as kdtree_module
    except ImportError:
        return None
    package = os.path.dirname(os.path.dirname(kdtree_module.__file__))
    candidates = sorted(glob.glob(os.path.join(package, "pykdtree.libs", "libgomp*.so*")))
    candidates += ["libgomp.so.1"]               # built from source against the system's runtime
    for path in candidates:
        try:
            setter = ctypes.CDLL(path).omp_set_num_threads
        except (OSError, AttributeError):
            continue
        setter.argtypes = [ctypes.c_int]
        setter.restype = None
        return setter
    return None


_SET_THREADS = _openmp_threads_setter()
_MISSING = np.iinfo(np.uint32).max


class KDTree:
    """A KD-tree over points (N, 3), queried as scipy's cKDTree: query(x, k, workers) -> distances and indices
    ((M,) for k = 1, (M, k) otherwise; an index N and an infinite distance where fewer than k points exist).

    On pykdtree where it can set the threads (module docstring), else on cKDTree. `data` holds the points."""

    def __init__(self, points: np.ndarray):
        self.data = np.ascontiguousarray(points, dtype=np.float64)
        self.n = len(self.data)
        self._fast = _SET_THREADS is not None and self.n > 0 and self.data.ndim == 2
        if self._fast:
            from pykdtree.kdtree import KDTree as FastTree
            self._tree = FastTree(self.data)
        else:
            self._tree = cKDTree(self.data)

    def query(self, x, k: int = 1, workers: int = 1):
        if not self._fast:
            return self._tree.query(x, k=k, workers=workers)
        x = np.asarray(x, dtype=np.float64)
        single = x.ndim == 1
        queries = np.ascontiguousarray(x.reshape(-1, self.data.shape[1]))
        threads = min(_thread_count(workers), max(1, len(queries)))    # how many: query_workers' call
        if threads <= 1:
            dist, idx = self._one_thread(queries, k)
        else:
            chunks = np.array_split(queries, threads)
            parts = list(shared_pool(threads).map(self._one_thread, chunks, [k] * threads))
            dist = np.concatenate([d for d, _ in parts])
            idx = np.concatenate([i for _, i in parts])
        idx = idx.astype(np.intp)
        if k > self.n:
            missing = idx == _MISSING
            idx[missing] = self.n
            dist[missing] = np.inf
        if single:
            return dist[0], idx[0]
        return dist, idx

    def _one_thread(self, queries: np.ndarray, k: int):
        _SET_THREADS(1)                # OpenMP's count is the calling thread's: one, no team to spin-wait
        return self._tree.query(queries, k=k)


def _thread_count(workers: int) -> int:
    """cKDTree's `workers` as a thread count: -1 is every core (os.cpu_count)."""
    if workers is None or workers == 0:
        return 1
    return (os.cpu_count() or 1) if workers < 0 else int(workers)
