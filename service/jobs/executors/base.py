"""What the runner needs from wherever jobs run: an Executor that takes (job function, payload) and gives a
JobHandle to await, stop and kill; and the JobChannel a job function talks to while it runs.

    runner --submit(job_id, fn, payload)--> Executor --runs fn(payload, channel)--> solver process / Dask worker
           <------- JobHandle.result() --- the function's return value, its exception, or WorkerLost

The payload is any picklable object (a registration spec, a sequence spec, ...); the executor never looks
inside it. Inputs travel in the payload by value and outputs come back in the return value, so a job
function needs no access to the service's data directory: the channel is its only way out while it runs.
"""
from __future__ import annotations

import abc
from collections.abc import Callable
from typing import Any, Protocol, TypeVar

from ..records import StopReason

P = TypeVar("P")
R = TypeVar("R")


class WorkerLost(Exception):
    """The process (or the Dask worker) running the job died or left before the job ended; args[0] says how.

    The job function never raised this: its run simply ended without an outcome, so the runner may retry it.
    """

    @property
    def detail(self) -> str:
        return str(self.args[0]) if self.args else "the worker running this job was lost"


class JobChannel(Protocol):
    """A running job's line to the service: where it reports, and where it learns it should stop."""

    def started(self) -> None:
        """Once, when the job function begins (records which process runs it)."""

    def progress(self, progress: dict[str, Any]) -> None:
        """A JSON-safe progress dict (the job function throttles how often it calls this)."""

    def stop_reason(self) -> StopReason | None:
        """Called at every solver step; non-None once the service asked the job to stop."""


class JobHandle(abc.ABC):
    """One submitted run of a job."""

    job_id: str

    @abc.abstractmethod
    async def result(self) -> Any:
        """The job function's return value; raises its exception, or WorkerLost."""

    @abc.abstractmethod
    async def request_stop(self, reason: StopReason) -> None:
        """Make the job's channel report `reason` (the function stops at its next step). Idempotent."""

    @abc.abstractmethod
    async def kill(self) -> str | None:
        """Last resort for a job that ignores the stop request: end what runs it (result() then raises
        WorkerLost). Returns what was killed, for the log, or None when nothing could be."""


class Executor(abc.ABC):
    """Runs job functions somewhere; the runner decides which jobs and when."""

    @abc.abstractmethod
    async def start(self) -> None: ...

    @abc.abstractmethod
    async def stop(self) -> None:
        """End everything now (running jobs were already dealt with by the runner)."""

    @abc.abstractmethod
    def capacity(self) -> int:
        """How many jobs may run at once right now (solver slots; the Dask cluster's worker threads)."""

    @property
    @abc.abstractmethod
    def ready(self) -> bool:
        """Able to take jobs (for /readyz)."""

    @abc.abstractmethod
    async def submit(self, job_id: str, fn: Callable[[P, JobChannel], R], payload: P) -> JobHandle:
        """Start `fn(payload, channel)`; only called while fewer than capacity() jobs run."""

    def describe(self) -> str:
        return type(self).__name__
