"""Integer grid cells of 3D points: one int64 key per cell, and the first of each distinct row.

Sorting one int64 per row is what makes these fast: np.unique(rows, axis=0) sorts (N, 3) rows through a structured
view, 2.2-2.5 s on a million points, against 0.2 s for folded int64 keys and 0.7 s for a stable lexsort of float
rows (bench/PROFILE.md).
"""
from __future__ import annotations

import numpy as np

MAX_KEYS = 2.0**62
"""cell_keys is one-to-one while the grid has fewer cells than this."""


def cell_keys(cells: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """(...,) int64 keys (i d1 + j) d2 + k of integer cells (..., 3) in a grid of dims (3,) cells: one key per cell
    while d0 d1 d2 < MAX_KEYS (fits_keys)."""
    return (cells[..., 0] * dims[1] + cells[..., 1]) * dims[2] + cells[..., 2]


def fits_keys(dims: np.ndarray) -> bool:
    """Whether a grid of dims (3,) cells has fewer than MAX_KEYS cells (so cell_keys is one-to-one)."""
    return float(dims[0]) * float(dims[1]) * float(dims[2]) < MAX_KEYS


def first_of_each(rows: np.ndarray) -> np.ndarray:
    """Sorted indices (S,) of the first occurrence of each distinct row of rows (N, 3): what
    np.sort(np.unique(rows, axis=0, return_index=True)[1]) gives, by a stable lexsort (3x faster on floats)."""
    if len(rows) == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.lexsort((rows[:, 2], rows[:, 1], rows[:, 0]))
    ordered = rows[order]
    starts = np.concatenate([[True], np.any(ordered[1:] != ordered[:-1], axis=1)])
    return np.sort(order[starts])
