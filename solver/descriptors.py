"""Rotation-invariant local shape descriptors: a sign-invariant variant of the fast point feature histogram
(FPFH, Rusu, Blodow and Beetz 2009), for telling apart orientations that a distance cannot.

For a point p with unit normal n_p and a neighbour q with normal n_q, d = (q - p) / |q - p|, the pair features

    f1 = |n_p · d|,   f2 = |n_q · d|,   f3 = |n_p · n_q|

do not change under a rotation of the shape nor under the sign of either normal (a point cloud's fitted normals
have none). The simple histogram of a point (SPFH, (3 BINS,)) bins them over its k nearest neighbours; a block of
the descriptor is its own SPFH plus the mean of its neighbours' SPFHs (the FPFH weighting, which widens the support
at no extra pair count), each feature's histogram normalized to sum to 1; one block for each k in SCALES.

The points are a voxel sample (voxel_sample) at one voxel size for both shapes, so that a neighbourhood covers
the same area on a dense scan and on a coarse mesh of the same surface.
"""
from __future__ import annotations

import numpy as np

from .grid import cell_keys, first_of_each, fits_keys
from .kernels.descriptors import histogram_block
from .spatial import KDTree

BINS = 8
"""Histogram bins per feature."""
SCALES = (24, 96)
"""Neighbours per point in the pair features (on the voxel sample), one histogram block per entry: the small
neighbourhood sees the local shape, the large one stays readable under noise (0.3 % of the diagonal blurs the
directions between near neighbours)."""


def voxel_size_for(points: np.ndarray, count: int) -> float:
    """A voxel size whose voxel_sample of points (N, 3) keeps about `count` points (two refinements of a guess
    from the bounding box: a surface's sample count grows as 1/size²)."""
    size = float(np.linalg.norm(np.ptp(points, axis=0))) / np.sqrt(count) + 1e-12
    for _ in range(2):
        kept = len(voxel_sample(points, size))
        size *= np.sqrt(max(kept, 1) / count)
    return size


def voxel_sample(points: np.ndarray, size: float) -> np.ndarray:
    """Indices (S,) of one point per occupied voxel of edge `size` (the first in input order), sorted.

    Each voxel's three indices are folded into one int64 key (solver.grid), so np.unique sorts scalars; the same
    voxels and first points as a row-wise unique, which took 0.9 s on a million points."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    keys = np.floor((points - points.min(axis=0)) / size).astype(np.int64)
    dims = keys.max(axis=0) + 1
    if not fits_keys(dims):                               # more voxels than an int64 numbers: rows as they are
        return first_of_each(keys)
    _, first = np.unique(cell_keys(keys, dims), return_index=True)
    return np.sort(first)


def local_descriptors(points: np.ndarray) -> np.ndarray:
    """(P, 3 BINS x len(SCALES)) descriptors of points (P, 3): one block per neighbourhood size in SCALES. Each
    block's normals are fitted here, on its own neighbours (the smallest principal axis of each neighbourhood), so
    that a mesh and a point cloud of one surface get the same ones."""
    k_max = min(max(SCALES), len(points) - 1)
    if k_max < 3:
        return np.zeros((len(points), 3 * BINS * len(SCALES)))
    _, nearest = KDTree(points).query(points, k=k_max + 1)
    return np.hstack([_block(points, nearest[:, 1:min(k, k_max) + 1]) for k in SCALES])


def _block(points: np.ndarray, neighbors: np.ndarray) -> np.ndarray:
    """(P, 3 BINS) FPFH-weighted histograms of the pair features over neighbors (P, k) (self left out): each point's
    normal is the smallest principal axis of its neighbours' offsets, each feature's histogram sums to 1, and a
    block is half the point's own histogram plus half its neighbours' mean one (solver.kernels.descriptors)."""
    return histogram_block(points, neighbors, BINS)
