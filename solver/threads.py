"""The thread budget of a solve: how many cores the code running inside `thread_budget(n)` may keep busy.

A context variable, so concurrent solves in one process each keep their own, and code run on another thread sees
it only when started with a copy of the caller's context (solver.sequence.parallel does so). None: no budget,
each piece uses its own default (sized by the machine's cores).
"""
from __future__ import annotations

import contextvars
from collections.abc import Iterator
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
