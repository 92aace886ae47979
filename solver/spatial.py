"""Small helpers for nearest-neighbour queries."""
from __future__ import annotations

from .threads import current_budget

PARALLEL_QUERY_MIN = 20000
"""Below this many queries a KD-tree query runs on one thread: starting threads costs more than it saves."""


def query_workers(num_queries: int) -> int:
    """The `workers` argument for cKDTree.query: all cores (or the thread budget in force, solver.threads) for
    large batches, one thread otherwise."""
    if num_queries < PARALLEL_QUERY_MIN:
        return 1
    budget = current_budget()
    return -1 if budget is None else budget
