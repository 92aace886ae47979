"""DEFORMREG_EXECUTOR=dask://HOST:PORT: jobs run on the workers of a Dask distributed cluster.

The same job function as the local executor (service.jobs.worker.run_job) is submitted as a Dask task; its
inputs travel in the task by value and its outputs come back as its return value, which the runner writes
into the data directory. The worker cannot reach the service's SQLite store, so the job's channel
(DaskChannel) goes through Dask:

- progress and "started" (worker address, pid): `Worker.log_event` on the topic TOPIC; the service
  subscribes to it (`Client.subscribe_topic`) and writes the latest progress of each job to the store;
- stop requests: the service sets the task's Dask event (`distributed.Event` on the scheduler) for the
  reason, cancel or timeout; the worker's event loop waits for them (a long poll renewed every STOP_WAIT_S),
  never the solver's thread, which reads what the wait found at each step. The job also stops at its next step when its
  task is no longer wanted (the worker marks it cancelled: the service cancelled it, or the service's
  client went away), so a crashed service leaves no solve running on the cluster;
- a worker lost mid-job: with the scheduler's `allowed-failures` at 0 the task errs with KilledWorker;
  with a higher value the scheduler starts the task again elsewhere, which the second "started" event
  reveals; either way the handle raises WorkerLost and the runner retries or fails the job against its
  own max_attempts;
- a job that ignores its stop request past kill_grace_s: its task is cancelled and its worker restarted
  (through the worker's nanny).

The cluster's worker threads are the slots: capacity() is their total, refreshed every MONITOR_S.
"""
from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import uuid
from collections.abc import Callable
from typing import Any

from distributed import Client, WorkerPlugin, get_worker
from distributed.client import FutureCancelledError
from distributed.scheduler import KilledWorker

from ..records import StopReason
from ..store import JobStore
from .base import Executor, JobChannel, JobHandle, WorkerLost

log = logging.getLogger("deformreg.runner")

TOPIC = "deformreg-jobs"
"""The event topic the jobs' channels log to."""
STOP_WAIT_S = 5.0
"""How long one wait of a running job for its stop events lasts on the scheduler before it is renewed (a
long poll: a stop request reaches the job as soon as it is set)."""
MONITOR_S = 1.0
"""How often the service reconnects to a lost scheduler and refreshes the cluster's thread count."""
CLEANUP_TIMEOUT_S = 5.0
RESTART_TIMEOUT_S = 60.0


def _stop_event(key: str, reason: StopReason) -> str:
    return f"{key}-stop-{reason.value}"


# ---------------------------------------------------------------------------- on the worker
class DaskChannel:
    """The channel of a job running as the Dask task `key`.

    Stop requests are awaited off the solver's thread: coroutines on the worker's event loop wait on the
    scheduler for the task's stop events, and the solver's thread only reads what they found (and the
    worker's own state of the task), so a solver step never waits on the network.
    """

    def __init__(self, job_id: str, key: str):
        self._worker = get_worker()
        self._job_id = job_id
        self._key = key
        self._found: StopReason | None = None
        self._open = True
        for reason in StopReason:
            self._worker.loop.add_callback(self._wait_for_stop, reason)  # thread-safe

    def _send(self, kind: str, **fields: Any) -> None:
        self._worker.log_event(TOPIC, {"job_id": self._job_id, "key": self._key, "kind": kind, **fields})

    def started(self) -> None:
        self._send("started", worker=self._worker.address, pid=os.getpid())

    def progress(self, progress: dict[str, Any]) -> None:
        self._send("progress", progress=progress)

    def stop_reason(self) -> StopReason | None:
        if self._found is None and self._released():
            self._found = StopReason.CANCEL
        return self._found

    def close(self) -> None:
        self._open = False

    async def _wait_for_stop(self, reason: StopReason) -> None:
        """Long-poll the scheduler for the stop event of `reason` until it is set or the job ends."""
        name = _stop_event(self._key, reason)
        while self._open and self._found is None:
            try:
                if await self._worker.scheduler.event_wait(name=name, timeout=STOP_WAIT_S):
                    self._found = self._found or reason
                    return
            except Exception as exc:  # the scheduler is away for a moment: ask again shortly
                log.debug("waiting for %s failed: %s", name, exc)
                await asyncio.sleep(STOP_WAIT_S)

    def _released(self) -> bool:
        """The scheduler no longer wants this task (cancelled, or its client is gone): the worker's own state,
        no round trip."""
        task = self._worker.state.tasks.get(self._key)
        return task is None or task.state == "cancelled"


def run_on_worker(fn: Callable[[Any, JobChannel], Any], job_id: str, key: str, payload: Any) -> Any:
    """What a Dask task runs: `fn(payload, channel)` with DaskChannel as the channel."""
    channel = DaskChannel(job_id, key)
    try:
        return fn(payload, channel)
    finally:
        channel.close()


class WarmUp(WorkerPlugin):
    """Import the solver on every worker (those that join later too), so a first job does not pay for it."""

    name = "deformreg-warm-up"

    def setup(self, worker) -> None:
        import service.jobs.worker  # noqa: F401  (imports solver)


# ---------------------------------------------------------------------------- in the service
class _DaskHandle(JobHandle):
    def __init__(self, executor: DaskExecutor, job_id: str, key: str, future):
        self.job_id = job_id
        self.key = key
        self._executor = executor
        self._future = future
        self.worker_address: str | None = None
        self.starts = 0
        self._lost: str | None = None
        self._stop_sent: StopReason | None = None

    async def result(self) -> Any:
        try:
            return await self._future
        except KilledWorker as exc:
            where = getattr(getattr(exc, "last_worker", None), "address", None) or self.worker_address or "?"
            raise WorkerLost(f"the Dask worker {where} running this job died") from None
        except FutureCancelledError as exc:
            raise WorkerLost(self._lost or f"the Dask scheduler dropped this job ({exc.reason})") from None
        finally:
            self._executor.forget(self)
            await self._cleanup()

    async def lose(self, detail: str) -> None:
        """The run is over as far as the service is concerned: cancel its task (result() raises WorkerLost)."""
        if self._lost is None:
            self._lost = detail
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self._future.cancel(reason="deformreg"), CLEANUP_TIMEOUT_S)

    async def request_stop(self, reason: StopReason) -> None:
        client = self._executor.client
        if client is None:
            return
        await client.scheduler.event_set(name=_stop_event(self.key, reason))
        self._stop_sent = reason

    async def kill(self) -> str | None:
        address = self.worker_address
        await self.lose("the job did not stop when asked; its Dask task was cancelled")
        if address is None:
            return "its Dask task (not started on a worker yet)"
        self._executor.restart_worker(address)
        return f"Dask worker {address} (restarted by its nanny)"

    async def _cleanup(self) -> None:
        client = self._executor.client
        if self._stop_sent is None or client is None or client.status != "running":
            return
        with contextlib.suppress(Exception):
            await asyncio.wait_for(client.scheduler.event_clear(name=_stop_event(self.key, self._stop_sent)),
                                   CLEANUP_TIMEOUT_S)


class DaskExecutor(Executor):
    """Submits jobs to the Dask scheduler at `address` (tcp://HOST:PORT)."""

    def __init__(self, store: JobStore, address: str, connect_timeout_s: float = 10.0):
        self._store = store
        self._address = address
        self._connect_timeout_s = connect_timeout_s
        self.client: Client | None = None
        self._handles: dict[str, _DaskHandle] = {}
        self._threads = 0
        self._monitor: asyncio.Task | None = None
        self._writer: asyncio.Task | None = None
        self._progress: dict[str, dict] = {}
        self._pids: dict[str, int] = {}
        self._dirty = asyncio.Event()
        self._background: set[asyncio.Task] = set()
        self._scheduler_id: str | None = None

    async def start(self) -> None:
        self._monitor = asyncio.create_task(self._monitor_loop(), name="deformreg-dask-monitor")
        self._writer = asyncio.create_task(self._write_loop(), name="deformreg-dask-progress")

    async def stop(self) -> None:
        for handle in list(self._handles.values()):
            await handle.lose("the service stopped")
        tasks = [t for t in (self._monitor, self._writer, *self._background) if t is not None]
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if self.client is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self.client.close(), CLEANUP_TIMEOUT_S)
            self.client = None

    def capacity(self) -> int:
        return self._threads if self.ready else 0

    @property
    def ready(self) -> bool:
        """Connected, and subscribed to this scheduler's job events (a restarted scheduler is a new one: no job
        goes to it before the monitor has subscribed again, so none loses its progress)."""
        return (self.client is not None and self.client.status == "running"
                and self.client.scheduler_info().get("id") == self._scheduler_id)

    def describe(self) -> str:
        return f"the Dask scheduler at {self._address}"

    async def submit(self, job_id: str, fn: Callable[[Any, JobChannel], Any], payload: Any) -> JobHandle:
        if not self.ready:
            raise ConnectionError(f"not connected to the Dask scheduler at {self._address}")
        key = f"deformreg-{job_id}-{uuid.uuid4().hex[:8]}"
        future = self.client.submit(run_on_worker, fn, job_id, key, payload, key=key, retries=0)
        handle = _DaskHandle(self, job_id, key, future)
        self._handles[key] = handle
        return handle

    def restart_worker(self, address: str) -> None:
        """Restart a worker through its nanny, in the background (the dispatcher does not wait for it)."""
        async def restart() -> None:
            try:
                await self.client.restart_workers([address], timeout=RESTART_TIMEOUT_S, raise_for_error=True)
            except Exception as exc:  # no nanny, or it did not answer: the worker runs on until the solve ends
                log.warning("Dask worker %s could not be restarted (%s: %s)", address, type(exc).__name__, exc)

        if self.client is not None:
            task = asyncio.create_task(restart())
            self._background.add(task)
            task.add_done_callback(self._background.discard)

    def forget(self, handle: _DaskHandle) -> None:
        self._handles.pop(handle.key, None)

    # -------------------------------------------------------------- connection
    async def _monitor_loop(self) -> None:
        while True:
            try:
                if self.client is None:
                    await self._connect()
                elif self.client.status == "running":
                    if self.client.scheduler_info().get("id") != self._scheduler_id:  # it restarted: a new one
                        await self._subscribe(self.client)
                    threads = await asyncio.wait_for(self.client.nthreads(), self._connect_timeout_s)
                    self._threads = sum(threads.values())
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # the scheduler is not there (yet): try again
                log.warning("Dask scheduler at %s: %s: %s", self._address, type(exc).__name__, exc)
            await asyncio.sleep(MONITOR_S)

    async def _connect(self) -> None:
        client = await Client(self._address, asynchronous=True, timeout=self._connect_timeout_s,
                              set_as_default=False, name="deformreg-service")
        await self._subscribe(client)
        self._threads = sum((await client.nthreads()).values())
        self.client = client
        log.info("connected to the Dask scheduler at %s (%d worker threads)", self._address, self._threads)

    async def _subscribe(self, client: Client) -> None:
        """Subscribe to the jobs' events and install the warm-up on this scheduler (again after a scheduler
        restart: the client reconnects by itself, but a new scheduler knows neither)."""
        scheduler_id = client.scheduler_info().get("id")
        if self._scheduler_id is not None:
            log.info("the Dask scheduler at %s is a new one (%s): subscribing again", self._address, scheduler_id)
        self._scheduler_id = scheduler_id
        client.subscribe_topic(TOPIC, self._on_event)
        await asyncio.wait_for(client.register_plugin(WarmUp(), name=WarmUp.name), self._connect_timeout_s)

    # ------------------------------------------------------------ job events
    async def _on_event(self, event: tuple[float, dict]) -> None:
        _, msg = event
        handle = self._handles.get(msg.get("key")) if isinstance(msg, dict) else None
        if handle is None:  # another service's job, or a run this service already gave up
            return
        if msg["kind"] == "started":
            handle.starts += 1
            if handle.starts > 1:
                await handle.lose(f"the Dask worker {handle.worker_address} running this job was lost (the "
                                  f"scheduler started the job again on {msg['worker']})")
                return
            handle.worker_address = msg["worker"]
            self._pids[handle.job_id] = int(msg["pid"])
            log.info("job %s runs on Dask worker %s", handle.job_id, msg["worker"], extra={"job_id": handle.job_id})
        elif msg["kind"] == "progress":
            self._progress[handle.job_id] = msg["progress"]
        self._dirty.set()

    async def _write_loop(self) -> None:
        """Write the latest progress (and pid) of each job to the store, one batch at a time, in a thread."""
        while True:
            await self._dirty.wait()
            self._dirty.clear()
            pids, self._pids = self._pids, {}
            progress, self._progress = self._progress, {}
            try:
                await asyncio.to_thread(self._write, pids, progress)
            except asyncio.CancelledError:
                raise
            except Exception:  # a busy store: this batch's progress is dropped, the next one comes soon
                log.exception("progress of Dask jobs could not be stored")

    def _write(self, pids: dict[str, int], progress: dict[str, dict]) -> None:
        for job_id, pid in pids.items():
            self._store.set_worker_pid(job_id, pid)
        for job_id, p in progress.items():
            self._store.set_progress(job_id, p)
