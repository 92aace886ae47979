"""Small helpers for nearest-neighbour queries."""
from __future__ import annotations

PARALLEL_QUERY_MIN = 20000
"""Below this many queries a KD-tree query runs on one thread: starting threads costs more than it saves."""


def query_workers(num_queries: int) -> int:
    """The `workers` argument for cKDTree.query: all cores for large batches, one thread otherwise."""
    return -1 if num_queries >= PARALLEL_QUERY_MIN else 1
