"""Frames side by side: the refinement's per-frame work (matching, normal equations) on a few threads.

The frames' pieces are independent, and most of their time goes to numpy, scipy.sparse and cKDTree
code that releases the GIL, so threads use the other cores without copying frames to processes.
Results are the same as one after the other (each frame's work is its own; the order is kept).
"""
from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor

FRAME_THREADS = max(1, min(4, os.cpu_count() or 1))
"""Threads for per-frame work (1: in the calling thread)."""


def map_frames(fn: Callable, *per_frame: Iterable) -> list:
    """[fn(a_t, b_t, ...) for each frame t], on FRAME_THREADS threads."""
    items = list(zip(*per_frame))
    if FRAME_THREADS <= 1 or len(items) < 2:
        return [fn(*item) for item in items]
    with ThreadPoolExecutor(max_workers=min(FRAME_THREADS, len(items))) as pool:
        return list(pool.map(lambda item: fn(*item), items))
