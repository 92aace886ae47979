"""The runner: a dispatcher that hands queued jobs to solver processes and records what happened.

Each of the WORKERS slots owns a ProcessPoolExecutor with one process (forkserver start
method where available, else spawn). One pool per slot means a process that dies breaks
only its own pool (BrokenProcessPool): that one job is retried or failed, that pool alone
is rebuilt, and the jobs in the other slots keep running.

    queued --claim--> running --outcome--> succeeded | failed | cancelled
                        |  worker died, attempts left --> queued (error notes why)
                        |  cancel / timeout flag -> the solver stops at its next iteration;
                        |  still running kill_grace_s later -> its process is killed

The dispatcher wakes on `notify()` (a new job, a cancel) and every TICK_S to enforce timeouts.
All store calls run in threads; the event loop only awaits.
"""
from __future__ import annotations

import asyncio
import logging
import os
import multiprocessing.context
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field

import solver

from . import worker
from .layout import DataLayout
from .metrics import Histogram
from .processes import child_init, kill, mp_context, shutdown_pool
from .records import JobError, JobRecord, JobStatus, StopReason
from .settings import Settings
from .storage_errors import classify
from .store import JobStore

log = logging.getLogger("deformreg.runner")

TICK_S = 0.5
"""How often the dispatcher checks deadlines even when nothing woke it."""
RECONCILE_S = 10.0
"""How often the dispatcher looks for jobs the store says are running but no slot runs (a store write
that failed, e.g. on a full disk, after the job's outcome); they are queued again."""
MAX_LOST_BEFORE_START = 3
"""Times a job is handed to a process that turns out dead (killed while idle) before that counts as an attempt."""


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


@dataclass
class _Running:
    job: JobRecord
    slot: _Slot
    started: float = field(default_factory=time.monotonic)
    stop_seen: float | None = None
    killed_for: StopReason | None = None


class Runner:
    """Owns the solver processes and moves jobs through their states."""

    def __init__(self, store: JobStore, layout: DataLayout, settings: Settings):
        self._store = store
        self._layout = layout
        self._settings = settings
        self._slots: list[_Slot] = []
        self._running: dict[str, _Running] = {}
        self._lost_before_start: dict[str, int] = {}
        self._tasks: set[asyncio.Task] = set()
        self._wake = asyncio.Event()
        self._loop_task: asyncio.Task | None = None
        self._sweep_task: asyncio.Task | None = None
        self._stopping = False
        self._last_reconcile = time.monotonic()
        self.durations = Histogram()
        """Seconds from start to outcome of the jobs this process ran, by outcome (for /metrics)."""

    # ---------------------------------------------------------------- lifecycle
    async def start(self) -> None:
        requeued, cancelled = await asyncio.to_thread(self._store.recover_interrupted)
        if requeued or cancelled:
            log.warning("after restart: %d jobs queued again, %d cancelled", len(requeued), len(cancelled))
        ctx = mp_context()
        self._slots = [_Slot(i, ctx, self._settings.worker_memory_mb) for i in range(self._settings.workers)]
        for slot in self._slots:
            slot.start()
        self._loop_task = asyncio.create_task(self._dispatch_loop(), name="deformreg-dispatcher")
        if self._settings.result_ttl_s > 0:
            self._sweep_task = asyncio.create_task(self._sweep_loop(), name="deformreg-ttl-sweeper")

    async def stop(self, grace_s: float = 0.0) -> None:
        """Graceful stop: take no new job, give running jobs up to `grace_s` to finish, queue the rest
        again (committed before the processes are killed), then end the solver processes."""
        self._stopping = True
        self._wake.set()
        if self._loop_task is not None:  # it sees _stopping at its next step; cancel only as a fallback
            done, _ = await asyncio.wait([self._loop_task], timeout=TICK_S * 4)
            if not done:
                self._loop_task.cancel()
        if grace_s > 0 and self._tasks:
            log.info("waiting up to %g s for %d running jobs", grace_s, len(self._tasks))
            await asyncio.wait(list(self._tasks), timeout=grace_s)
        interrupted = [job_id for job_id in self._running]
        for task in (self._sweep_task, *self._tasks):
            if task is not None:
                task.cancel()
        await asyncio.gather(*(t for t in (self._loop_task, self._sweep_task, *self._tasks) if t),
                             return_exceptions=True)
        for job_id in interrupted:
            await asyncio.to_thread(self._store.requeue, job_id, JobError(
                "interrupted", "the service stopped while this job ran; it was queued again"))
            log.info("job queued again at shutdown", extra={"job_id": job_id, "event": "requeued"})
        await asyncio.gather(*(asyncio.to_thread(slot.shutdown) for slot in self._slots))

    @property
    def ready(self) -> bool:
        """Dispatching, with a process pool in every slot (for /readyz)."""
        return (not self._stopping and self._loop_task is not None and not self._loop_task.done()
                and all(slot.executor is not None for slot in self._slots))

    def notify(self) -> None:
        """Something changed (a job was queued or cancelled): look at the queue now."""
        self._wake.set()

    @property
    def busy_workers(self) -> int:
        return len(self._running)

    @property
    def num_workers(self) -> int:
        return len(self._slots)

    # --------------------------------------------------------------- dispatching
    async def _dispatch_loop(self) -> None:
        while not self._stopping:
            try:
                await self._fill_slots()
                await self._enforce_deadlines()
                if time.monotonic() - self._last_reconcile > RECONCILE_S:
                    await self.reconcile()
            except asyncio.CancelledError:
                raise
            except Exception:  # keep dispatching; the failure is logged with its traceback
                log.exception("dispatcher step failed")
            try:
                await asyncio.wait_for(self._wake.wait(), timeout=TICK_S)
            except asyncio.TimeoutError:
                pass
            self._wake.clear()

    async def _fill_slots(self) -> None:
        for slot in self._slots:
            if self._stopping:
                return
            if slot.job_id is not None:
                continue
            job = await asyncio.to_thread(self._store.claim_next)
            if job is None:
                return
            if self._stopping:  # claimed while the service began to stop: back to the queue, no attempt spent
                await asyncio.to_thread(self._store.requeue, job.id, JobError(
                    "interrupted", "the service stopped before this job started; queued again"), refund_attempt=True)
                return
            self._submit(slot, job)

    def _submit(self, slot: _Slot, job: JobRecord) -> None:
        spec = self._spec(job)
        try:
            future = slot.executor.submit(worker.run_job, spec)
        except BrokenProcessPool:
            log.warning("solver slot %d: its process died while idle; pool rebuilt", slot.index)
            slot.rebuild()
            future = slot.executor.submit(worker.run_job, spec)
        slot.job_id = job.id
        self._running[job.id] = _Running(job=job, slot=slot)
        log.info("job started on slot %d (attempt %d)", slot.index, job.attempts,
                 extra={"job_id": job.id, "event": "started", "attempt": job.attempts})
        task = asyncio.create_task(self._await_job(job, slot, asyncio.wrap_future(future)))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _spec(self, job: JobRecord) -> worker.JobSpec | worker.SequenceJobSpec:
        if job.kind == "sequence":
            return worker.SequenceJobSpec(
                job_id=job.id, db_path=str(self._layout.db_path),
                template_path=str(self._layout.geometry_path(job.source_id)) if job.source_id else None,
                frame_paths=tuple(str(self._layout.geometry_path(g)) for g in job.frame_ids or ()),
                params=job.params, frame_rate=job.frame_rate or 10.0, landmarks=job.landmarks,
                glb_path=str(self._layout.result_path(job.id, "glb")),
                json_path=str(self._layout.result_path(job.id, "json")),
                progress_interval_s=self._settings.progress_interval_s,
            )
        return worker.JobSpec(
            job_id=job.id, db_path=str(self._layout.db_path),
            source_path=str(self._layout.geometry_path(job.source_id)),
            target_path=str(self._layout.geometry_path(job.target_id)),
            params=job.params, landmarks=job.landmarks,
            glb_path=str(self._layout.result_path(job.id, "glb")),
            json_path=str(self._layout.result_path(job.id, "json")),
            progress_interval_s=self._settings.progress_interval_s,
        )

    async def _await_job(self, job: JobRecord, slot: _Slot, future: asyncio.Future) -> None:
        try:
            outcome: worker.JobOutcome = await future
        except worker.JobStopped as exc:
            await self._stopped(job, exc.reason)
        except solver.RegistrationCancelled:
            await self._stopped(job, StopReason.CANCEL)
        except BrokenProcessPool:
            slot.rebuild()
            await self._worker_died(job)
        except (solver.InvalidGeometryError, solver.InvalidLandmarksError) as exc:
            await self._finish(job.id, JobStatus.FAILED, error=JobError("invalid_input", str(exc)))
        except MemoryError:
            limit = self._settings.worker_memory_mb
            await self._finish(job.id, JobStatus.FAILED, error=JobError(
                "out_of_memory", "the job needed more memory than a solver process may use"
                                 + (f" (worker_memory_mb = {limit})" if limit else "")
                                 + "; use fewer points (max_data_points), fewer nodes, or a smaller upload"))
        except OSError as exc:  # results could not be written: say so, rather than "solver_error"
            failure = classify(exc)
            log.error("job %s: %s", job.id, exc)
            await self._finish(job.id, JobStatus.FAILED, error=JobError(
                failure.code if failure else "storage_error",
                f"the results could not be written ({exc.strerror or exc}); the data directory needs attention"))
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # the solver's own error: recorded with its type, message and traceback
            log.error("job %s failed", job.id, exc_info=exc)
            await self._finish(job.id, JobStatus.FAILED,
                               error=JobError("solver_error", f"{type(exc).__name__}: {exc}"))
        else:
            await self._finish(job.id, JobStatus.SUCCEEDED, metrics=outcome.metrics, result_etags=outcome.etags,
                               result_bytes=outcome.result_bytes)
        finally:
            self._running.pop(job.id, None)
            if slot.job_id == job.id:
                slot.job_id = None
            self._wake.set()

    async def _stopped(self, job: JobRecord, reason: StopReason) -> None:
        if reason is StopReason.TIMEOUT:
            await self._finish(job.id, JobStatus.FAILED, error=JobError(
                "timeout", f"the job ran longer than the limit of {self._settings.job_timeout_s:g} s"))
        else:
            await self._finish(job.id, JobStatus.CANCELLED)

    async def _worker_died(self, job: JobRecord) -> None:
        running = self._running.get(job.id)
        if running is not None and running.killed_for is not None:
            await self._stopped(job, running.killed_for)
            return
        pending = await asyncio.to_thread(self._store.stop_reason, job.id)
        if pending is not None:  # it was being cancelled or timed out anyway: do not run it again
            await self._stopped(job, pending)
            return
        started = await asyncio.to_thread(self._store.worker_pid, job.id) is not None
        lost = self._lost_before_start.get(job.id, 0)
        if not started and lost < MAX_LOST_BEFORE_START:
            self._lost_before_start[job.id] = lost + 1
            log.warning("job %s: its solver process was gone before the job started; queued again", job.id)
            await asyncio.to_thread(self._store.requeue, job.id, JobError(
                "worker_died", "the solver process was gone before this job started; queued again"),
                refund_attempt=True)
            return
        self._lost_before_start.pop(job.id, None)
        cap = self._settings.worker_memory_mb
        why = f"killed, or over the memory cap of {cap} MiB per worker" if cap else "killed, or out of memory"
        detail = f"the solver process running this job died unexpectedly ({why})"
        if job.attempts < self._settings.max_attempts:
            log.warning("job %s: worker died on attempt %d; queued again", job.id, job.attempts,
                        extra={"job_id": job.id, "event": "worker_died", "attempt": job.attempts})
            await asyncio.to_thread(self._store.requeue, job.id, JobError(
                "worker_died", f"{detail} on attempt {job.attempts} of {self._settings.max_attempts}; "
                               "queued again"))
        else:
            log.warning("job %s: worker died on attempt %d; failed", job.id, job.attempts)
            await self._finish(job.id, JobStatus.FAILED, error=JobError(
                "worker_died", f"{detail}; gave up after {job.attempts} attempt(s)"))

    async def _finish(self, job_id: str, status: JobStatus, **fields) -> None:
        self._lost_before_start.pop(job_id, None)
        done = await asyncio.to_thread(self._store.finish, job_id, status, **fields)
        running = self._running.get(job_id)
        seconds = time.monotonic() - running.started if running is not None else None
        if done is not None and seconds is not None:
            self.durations.observe(status.value, seconds)
        error = fields.get("error")
        log.info("job %s%s", status.value, f" ({error.code}: {error.detail})" if error else "",
                 extra={"job_id": job_id, "event": "finished", "status": status.value,
                        "duration_s": None if seconds is None else round(seconds, 3)})

    # ------------------------------------------------------- timeouts and kills
    async def _enforce_deadlines(self) -> None:
        now = time.monotonic()
        for job_id, running in list(self._running.items()):
            if running.killed_for is not None:
                continue
            if now - running.started > self._settings.job_timeout_s:
                await asyncio.to_thread(self._store.request_stop, job_id, StopReason.TIMEOUT)
            reason = await asyncio.to_thread(self._store.stop_reason, job_id)
            if reason is None:
                continue
            if running.stop_seen is None:
                running.stop_seen = now
            elif now - running.stop_seen > self._settings.kill_grace_s:
                pid = await asyncio.to_thread(self._store.worker_pid, job_id) or await running.slot.pid()
                if pid is not None and running.slot.job_id == job_id:
                    log.warning("job %s did not stop within %g s (%s); killing pid %d",
                                job_id, self._settings.kill_grace_s, reason.value, pid)
                    running.killed_for = reason
                    kill(pid)

    async def reconcile(self) -> list[str]:
        """Queue again the jobs the store shows as running that no slot of this process runs."""
        self._last_reconcile = time.monotonic()
        orphans = sorted(await asyncio.to_thread(self._store.running_ids) - set(self._running))
        for job_id in orphans:
            log.warning("job %s is running in the store but in no slot; queued again", job_id,
                        extra={"job_id": job_id, "event": "orphan_requeued"})
            await asyncio.to_thread(self._store.requeue, job_id, JobError(
                "interrupted", "the service lost track of this run (its outcome could not be stored); queued again"))
        return orphans

    async def _sweep_loop(self) -> None:
        ttl = self._settings.result_ttl_s
        while not self._stopping:
            await asyncio.sleep(min(60.0, max(1.0, ttl / 2)))
            try:
                await self.sweep(time.time() - ttl)
            except asyncio.CancelledError:
                raise
            except Exception:  # a busy or failing store: try again at the next tick
                log.exception("retention sweep failed")

    async def sweep(self, before: float) -> tuple[list[str], list[str]]:
        """Retention: delete results of jobs finished before `before`, and geometries created before it
        that no queued or running job uses (rows first, in one transaction each; then the files).
        Returns (job ids whose results went, geometry ids that went)."""
        expired = await asyncio.to_thread(self._store.expire_results, before)
        for job_id in expired:
            for kind in ("glb", "json"):
                await asyncio.to_thread(self._layout.result_path(job_id, kind).unlink, True)
        geometries = await asyncio.to_thread(self._store.expire_geometries, before)
        for geometry_id in geometries:
            await asyncio.to_thread(self._layout.geometry_path(geometry_id).unlink, True)
        if expired or geometries:
            log.info("retention: deleted results of %d jobs and %d geometries", len(expired), len(geometries))
        return expired, geometries
