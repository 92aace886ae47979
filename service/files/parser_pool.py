"""A small process pool that parses and validates uploads, off the event loop and off the GIL.

A parser process that dies on a hostile file (a crash, out of memory) costs that upload a
422 and the pool is rebuilt; the service itself is never taken down by a file.
"""
from __future__ import annotations

import asyncio
import os
import threading
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import solver

from ..processes import child_init, mp_context, shutdown_pool
from . import ingest


class ParserPool:
    def __init__(self, workers: int, memory_mb: int = 0):
        self._workers = workers
        self._memory_mb = memory_mb
        self._lock = threading.Lock()
        self._executor: ProcessPoolExecutor | None = None

    def start(self) -> None:
        self._executor = ProcessPoolExecutor(max_workers=self._workers, mp_context=mp_context(),
                                             initializer=child_init, initargs=(os.getpid(), self._memory_mb))

    @property
    def ready(self) -> bool:
        return self._executor is not None

    def stop(self) -> None:
        """Blocking: call from a thread."""
        with self._lock:
            if self._executor is not None:
                shutdown_pool(self._executor, wait=True)
                self._executor = None

    async def parse(self, upload: Path, file_type: str, out_path: Path, max_vertices: int) -> ingest.GeometryInfo:
        """Parse in a child process; raises solver.InvalidGeometryError for unusable files."""
        executor = self._executor
        try:
            future = executor.submit(ingest.ingest, str(upload), file_type, str(out_path), max_vertices)
            return await asyncio.wrap_future(future)
        except BrokenProcessPool:
            self._replace(executor)
            raise solver.InvalidGeometryError(
                f"upload: the {file_type.upper()} parser crashed on this file (corrupt or too large to parse)"
            ) from None
        except MemoryError:
            raise solver.InvalidGeometryError(
                f"upload: the {file_type.upper()} file needs more memory to parse than is available") from None

    async def run(self, fn, *args):
        """Run another CPU-bound task (a preview render) in the pool. A crashed child rebuilds the
        pool and raises BrokenProcessPool to the caller."""
        executor = self._executor
        try:
            return await asyncio.wrap_future(executor.submit(fn, *args))
        except BrokenProcessPool:
            self._replace(executor)
            raise

    def _replace(self, broken: ProcessPoolExecutor) -> None:
        with self._lock:
            if self._executor is broken:
                shutdown_pool(broken, wait=False)
                self.start()
