"""Seconds per named stage of a solve."""
from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager


class Timings(dict):
    """A dict of seconds per stage name; `stage` adds a block's wall time to its name, `cpu` its process time (the
    CPU time of all the process's threads, time.process_time)."""

    @contextmanager
    def stage(self, name: str, clock: Callable[[], float] = time.perf_counter) -> Iterator[None]:
        start = clock()
        try:
            yield
        finally:
            self[name] = self.get(name, 0.0) + clock() - start

    def cpu(self, name: str):
        """A context manager adding the block's process time to `name` (blocks may nest in `stage` blocks)."""
        return self.stage(name, clock=time.process_time)
