"""Work of a sequence on a few threads: frames side by side, a tracking step split in two, frames prepared ahead.

Most of the time goes to numpy, scipy.sparse and cKDTree code that releases the GIL, so threads use the other
cores without copying frames to processes. Results are the same as one after the other: each piece is
independent, the order of results is kept, and sums are taken in a fixed order.

- map_frames: the refinement's per-frame matching and normal equations, and the final matching.
- Helper: one extra thread for the half of a tracking step that does not wait on the other half
  (backward matching; half of the data term's normal equations plus the ARAP terms), see tracking.fit_frame.
- Prefetch: frame t+1's target (normals, KD-tree, outlier filter) prepared while frame t is tracked.

How many threads: the module defaults below (from the machine's cores), or a `thread_budget` around the call
(solver.register_sequence(..., threads=n)).
"""
from __future__ import annotations

import contextvars
import os
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from typing import Self

from .. import threads as threads_module
from ..threads import current_budget

FRAME_THREADS = max(1, min(4, os.cpu_count() or 1))
"""Threads for per-frame work (1: in the calling thread)."""
STEP_THREADS = 2 if (os.cpu_count() or 1) >= 2 else 1
"""Threads of one tracking step (the caller and one helper; 1: in the calling thread)."""
PREFETCH_AHEAD = 2 if (os.cpu_count() or 1) >= 2 else 0
"""Frames whose targets are prepared ahead of the one being tracked (0: prepared when needed; on one core, as
there is no other core to prepare them on)."""


def thread_budget(threads: int | None):
    """solver.threads.thread_budget, as this module reads it: within the block (this thread, and the helper, prefetch
    and per-frame threads started in it), size the work for `threads` cores: per-frame work on min(threads, 4)
    threads; with threads >= 2 a tracking step on two threads and the next frames prepared on a third, lighter one
    (60 ms per 10k-point frame against ~200 ms of tracking); with 1 everything runs in the calling thread, KD-tree
    queries included (solver.spatial.query_workers). None keeps the budget in force, or the module defaults
    above (sized by the machine's cores). A service running several solver processes passes max(1, cores //
    processes)."""
    return threads_module.thread_budget(threads)


def frame_threads() -> int:
    budget = current_budget()
    return FRAME_THREADS if budget is None else min(4, budget)


def step_threads() -> int:
    budget = current_budget()
    return STEP_THREADS if budget is None else (2 if budget >= 2 else 1)


def prefetch_ahead() -> int:
    budget = current_budget()
    return PREFETCH_AHEAD if budget is None or budget >= 2 else 0


def map_frames(fn: Callable, *per_frame: Iterable) -> list:
    """[fn(a_t, b_t, ...) for each frame t], on frame_threads() threads."""
    items = list(zip(*per_frame))
    threads = frame_threads()
    if threads <= 1 or len(items) < 2:
        return [fn(*item) for item in items]
    contexts = [contextvars.copy_context() for _ in items]     # the caller's budget, one copy per item (a context
    with ThreadPoolExecutor(max_workers=min(threads, len(items))) as pool:      # is entered by one thread at a time)
        return list(pool.map(lambda ctx, item: ctx.run(fn, *item), contexts, items))


class _Done:
    """A finished result with the Future interface used here."""

    def __init__(self, value):
        self.value = value

    def result(self):
        return self.value


class _OneThread:
    """Owns an optional one-thread pool (self.pool, None to run in the caller); a context manager that
    shuts it down on exit, dropping work not started."""

    pool: ThreadPoolExecutor | None = None

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Helper(_OneThread):
    """One helper thread: submit(fn, *args) runs fn there (or at once in the caller when threads <= 1).

    Use as a context manager; the thread ends on exit."""

    def __init__(self, threads: int | None = None):
        threads = step_threads() if threads is None else threads
        self.pool = ThreadPoolExecutor(max_workers=1) if threads > 1 else None

    def submit(self, fn: Callable, *args):
        if self.pool is None:
            return _Done(fn(*args))
        return self.pool.submit(contextvars.copy_context().run, fn, *args)   # the caller's thread budget


class Prefetch(_OneThread):
    """get(i) = fn(i) for i = start .. count-1, asked for in increasing order; fn(i+1) .. fn(i+ahead) start on one
    background thread as soon as fn(i) is asked for. fn runs on that one thread only, in index order, so it may
    keep state from call to call (solver.sequence.tracking.TargetCache). An exception of fn(i) is raised by get(i).
    Use as a context manager: on exit, work not started is dropped."""

    def __init__(self, fn: Callable[[int], object], count: int, ahead: int | None = None, start: int = 0):
        self.fn = fn
        self.count = count
        self.ahead = prefetch_ahead() if ahead is None else ahead
        self.pool = ThreadPoolExecutor(max_workers=1) if self.ahead > 0 else None
        self.futures: dict = {}
        self.next = start

    def get(self, i: int):
        if self.pool is None:
            return self.fn(i)
        while self.next <= min(i + self.ahead, self.count - 1):
            self.futures[self.next] = self.pool.submit(contextvars.copy_context().run, self.fn, self.next)
            self.next += 1
        return self.futures.pop(i).result()
