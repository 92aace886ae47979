"""DEFORMREG_EXECUTOR=local: jobs run in solver processes on this machine.

Each of the WORKERS slots owns a ProcessPoolExecutor with one process (forkserver start method where
available, else spawn). One pool per slot means a process that dies breaks only its own pool
(BrokenProcessPool): that one job's handle raises WorkerLost, that pool alone is rebuilt, and the jobs in
the other slots keep running. In the solver process the job's channel is the SQLite store itself
(StoreChannel): progress and the process id are written there, stop requests are read from there.
"""
from __future__ import annotations

import asyncio
import logging
import multiprocessing.context
import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from ...processes import child_init, kill, mp_context, shutdown_pool
from .. import worker
from ..records import StopReason
from ..store import JobStore
from .base import Executor, JobChannel, JobHandle, WorkerLost

log = logging.getLogger("deformreg.runner")


class StoreChannel:
    """The channel of a job in a local solver process: the store on the same disk."""

    def __init__(self, db_path: str, job_id: str):
        self._store = JobStore(Path(db_path), create=False)
        self._job_id = job_id

    def started(self) -> None:
        self._store.set_worker_pid(self._job_id, os.getpid())

    def progress(self, progress: dict[str, Any]) -> None:
        self._store.set_progress(self._job_id, progress)

    def stop_reason(self) -> StopReason | None:
        return self._store.stop_reason(self._job_id)

    def close(self) -> None:
        self._store.close()


def run_in_solver_process(fn: Callable[[Any, JobChannel], Any], job_id: str, db_path: str, payload: Any) -> Any:
    """What a slot's process runs: `fn(payload, channel)` with the store as the channel."""
    channel = StoreChannel(db_path, job_id)
    try:
        return fn(payload, channel)
    finally:
        channel.close()


class _Slot:
    """One solver process behind its own single-worker ProcessPoolExecutor."""

    def __init__(self, index: int, ctx: multiprocessing.context.BaseContext, memory_mb: int = 0):
        self.index = index
        self._ctx = ctx
        self._memory_mb = memory_mb
        self.executor: ProcessPoolExecutor | None = None
        self.pid_future: asyncio.Future[int] | None = None
        self.job_id: str | None = None

    def start(self) -> None:
        self.executor = ProcessPoolExecutor(max_workers=1, mp_context=self._ctx,
                                            initializer=child_init, initargs=(os.getpid(), self._memory_mb))
        self.pid_future = asyncio.wrap_future(self.executor.submit(worker.warm_up))
        self.pid_future.add_done_callback(lambda f: f.exception())  # a dead warm-up is seen at submit

    def rebuild(self) -> None:
        """Replace a broken pool (called on the event loop: does not wait for the old one)."""
        if self.executor is not None:
            shutdown_pool(self.executor, wait=False)
        self.start()

    def shutdown(self) -> None:
        """Blocking: call from a thread."""
        if self.executor is None:
            return
        shutdown_pool(self.executor, wait=True)
        self.executor = None

    async def pid(self) -> int | None:
        if self.pid_future is None:
            return None
        try:
            return await asyncio.wait_for(asyncio.shield(self.pid_future), timeout=5)
        except (BrokenProcessPool, asyncio.TimeoutError, asyncio.CancelledError):
            return None


class _LocalHandle(JobHandle):
    def __init__(self, job_id: str, slot: _Slot, future: asyncio.Future, store: JobStore):
        self.job_id = job_id
        self._slot = slot
        self._future = future
        self._store = store

    async def result(self) -> Any:
        try:
            return await self._future
        except BrokenProcessPool:
            self._slot.rebuild()
            raise WorkerLost(f"the solver process of slot {self._slot.index} died unexpectedly") from None
        finally:
            if self._slot.job_id == self.job_id:
                self._slot.job_id = None

    async def request_stop(self, reason: StopReason) -> None:
        """Nothing to forward: the solver process reads the stop request from the store itself."""

    async def kill(self) -> str | None:
        pid = await asyncio.to_thread(self._store.worker_pid, self.job_id) or await self._slot.pid()
        if pid is None or self._slot.job_id != self.job_id:
            return None
        kill(pid)
        return f"pid {pid}"


class LocalExecutor(Executor):
    """WORKERS single-process pools on this machine."""

    def __init__(self, store: JobStore, db_path: Path, workers: int, memory_mb: int = 0):
        self._store = store
        self._db_path = str(db_path)
        self._workers = workers
        self._memory_mb = memory_mb
        self._slots: list[_Slot] = []

    async def start(self) -> None:
        ctx = mp_context()
        self._slots = [_Slot(i, ctx, self._memory_mb) for i in range(self._workers)]
        for slot in self._slots:
            slot.start()

    async def stop(self) -> None:
        await asyncio.gather(*(asyncio.to_thread(slot.shutdown) for slot in self._slots))

    def capacity(self) -> int:
        return len(self._slots)

    @property
    def ready(self) -> bool:
        return bool(self._slots) and all(slot.executor is not None for slot in self._slots)

    async def submit(self, job_id: str, fn: Callable[[Any, JobChannel], Any], payload: Any) -> JobHandle:
        slot = next(s for s in self._slots if s.job_id is None)
        args = (run_in_solver_process, fn, job_id, self._db_path, payload)
        try:
            future = slot.executor.submit(*args)
        except BrokenProcessPool:  # killed while idle: a new pool, and the job goes there
            log.warning("solver slot %d: its process died while idle; pool rebuilt", slot.index)
            slot.rebuild()
            future = slot.executor.submit(*args)
        slot.job_id = job_id
        return _LocalHandle(job_id, slot, asyncio.wrap_future(future), self._store)

    def describe(self) -> str:
        return f"{self._workers} local solver processes"
