"""The thread budget of a solve: how many cores the code running inside `thread_budget(n)` may keep busy.

A context variable, so concurrent solves in one process each keep their own, and code run on another thread sees
it only when started with a copy of the caller's context (solver.sequence.parallel does so). None: no budget,
each piece uses its own default (sized by the machine's cores).
"""
from __future__ import annotations

import contextvars
import os
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

_BUDGET: contextvars.ContextVar[int | None] = contextvars.ContextVar("deformreg_threads", default=None)


def current_budget() -> int | None:
    """The budget of the calling context (None: none set)."""
    return _BUDGET.get()


@contextmanager
def thread_budget(threads: int | None) -> Iterator[None]:
    """Within the block, at most `threads` (>= 1) busy threads; None keeps the budget already in force (if any)."""
    if threads is None:
        yield
        return
    if threads < 1:
        raise ValueError(f"threads must be at least 1, got {threads}")
    token = _BUDGET.set(threads)
    try:
        yield
    finally:
        _BUDGET.reset(token)


def available_threads() -> int:
    """The budget in force, or every core (os.cpu_count) when none is set."""
    budget = current_budget()
    return (os.cpu_count() or 1) if budget is None else budget


_POOL: tuple[ThreadPoolExecutor, int] | None = None
_POOL_LOCK = threading.Lock()


def shared_pool(threads: int) -> ThreadPoolExecutor:
    """The process's threads for splitting one piece of compiled work (a large KD-tree query's chunks, the geodesic
    distances' sources), grown to `threads` on demand; idle threads wait on a queue and take no CPU. Work given to
    it must not wait on other work given to it."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None or _POOL[1] < threads:
            _POOL = (ThreadPoolExecutor(max_workers=threads, thread_name_prefix="deformreg-worker"), threads)
        return _POOL[0]
