"""The runner: a dispatcher that hands queued jobs to an executor and records what happened.

Where jobs run is the executor's business (service/jobs/executors/: `local` solver processes, or a Dask
cluster, chosen by DEFORMREG_EXECUTOR); the runner only submits `worker.run_job(spec, channel)`, awaits the
handle, writes the returned result files atomically into the data directory, and maps outcomes and
exceptions to job states:

    queued --claim--> running --outcome--> succeeded | failed | cancelled
                        |  worker lost (WorkerLost), attempts left --> queued (error notes why)
                        |  cancel / timeout flag -> forwarded to the job's channel; the solver stops at its
                        |  next iteration; still running kill_grace_s later -> handle.kill()

The dispatcher wakes on `notify()` (a new job, a cancel) and every TICK_S to enforce timeouts.
All store calls and file writes run in threads; the event loop only awaits.
"""
from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass, field

import solver

from ..files import orphans
from ..files.layout import RESULT_FILES, DataLayout
from ..files.storage_errors import classify
from ..metrics import Histogram
from ..settings import Settings
from . import worker
from .executors import Executor, JobHandle, WorkerLost, make_executor
from .records import JobError, JobRecord, JobStatus, StopReason, as_submitted
from .results import write_results
from .store import JobStore

log = logging.getLogger("deformreg.runner")

TICK_S = 0.5
"""How often the dispatcher checks deadlines even when nothing woke it."""
RECONCILE_S = 10.0
"""How often the dispatcher looks for jobs the store says are running but no slot runs (a store write
that failed, e.g. on a full disk, after the job's outcome); they are queued again."""
ORPHAN_SWEEP_S = 300.0
"""How often files a crash left behind (no row refers to them; temp files older than STALE_FILE_S) are looked for."""
MAX_LOST_BEFORE_START = 3
"""Times a job is handed to a process that turns out dead (killed while idle) before that counts as an attempt."""


@dataclass
class _Running:
    job: JobRecord
    handle: JobHandle
    started: float = field(default_factory=time.monotonic)
    stop_seen: float | None = None
    stop_sent: StopReason | None = None
    killed_for: StopReason | None = None


class Runner:
    """Owns the solver processes and moves jobs through their states."""

    def __init__(self, store: JobStore, layout: DataLayout, settings: Settings, executor: Executor | None = None):
        self._store = store
        self._layout = layout
        self._settings = settings
        self._executor = executor if executor is not None else make_executor(settings, store, layout)
        self._running: dict[str, _Running] = {}
        self._lost_before_start: dict[str, int] = {}
        self._unstored: dict[str, tuple[JobStatus, dict]] = {}
        """Outcomes the store refused (a full disk): written again at every dispatcher step until it takes them."""
        self._tasks: set[asyncio.Task] = set()
        self._wake = asyncio.Event()
        self._loop_task: asyncio.Task | None = None
        self._sweep_task: asyncio.Task | None = None
        self._orphan_task: asyncio.Task | None = None
        self._stopping = False
        """No job is claimed any more (set by stop_taking_jobs, at SIGTERM, or by stop)."""
        self._closing = False
        self._stop_began: float | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._last_reconcile = time.monotonic()
        self.durations = Histogram()
        """Seconds from start to outcome of the jobs this process ran, by outcome (for /metrics)."""

    # ---------------------------------------------------------------- lifecycle
    async def start(self) -> None:
        requeued, cancelled = await asyncio.to_thread(self._store.recover_interrupted)
        if requeued or cancelled:
            log.warning("after restart: %d jobs queued again, %d cancelled", len(requeued), len(cancelled))
        self._loop = asyncio.get_running_loop()
        await self.remove_orphans(min_age_s=0.0)  # nothing is being written yet: every leftover goes
        await self._executor.start()
        log.info("jobs run on %s", self._executor.describe())
        self._loop_task = asyncio.create_task(self._dispatch_loop(), name="deformreg-dispatcher")
        if self._settings.result_ttl_s > 0:
            self._sweep_task = asyncio.create_task(self._sweep_loop(), name="deformreg-ttl-sweeper")
        self._orphan_task = asyncio.create_task(self._orphan_loop(), name="deformreg-orphan-sweeper")

    def stop_taking_jobs(self) -> None:
        """The service is about to stop (SIGTERM): claim no job from now on. Running jobs go on (their
        cancels and timeouts still enforced) until stop(). Safe to call from a signal handler."""
        if self._stop_began is None:
            self._stop_began = time.monotonic()
        self._stopping = True
        if self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._wake.set)

    async def stop(self, grace_s: float = 0.0) -> None:
        """Graceful stop: take no new job, give running jobs up to `grace_s` (counted from
        stop_taking_jobs when it came first) to finish, queue the rest again (committed before the
        processes are killed; a run stopped this way is not counted against max_attempts), then end the
        solver processes."""
        self.stop_taking_jobs()
        grace_s = max(0.0, grace_s - (time.monotonic() - self._stop_began))
        self._closing = True
        self._wake.set()
        if self._loop_task is not None:  # it sees _closing at its next step; cancel only as a fallback
            done, _ = await asyncio.wait([self._loop_task], timeout=TICK_S * 4)
            if not done:
                self._loop_task.cancel()
        if grace_s > 0 and self._tasks:
            log.info("waiting up to %g s for %d running jobs", grace_s, len(self._tasks))
            await asyncio.wait(list(self._tasks), timeout=grace_s)
        interrupted = [job_id for job_id in self._running]
        for task in (self._sweep_task, self._orphan_task, *self._tasks):
            if task is not None:
                task.cancel()
        await asyncio.gather(*(t for t in (self._loop_task, self._sweep_task, self._orphan_task, *self._tasks)
                               if t), return_exceptions=True)
        for job_id in interrupted:
            await asyncio.to_thread(self._store.requeue, job_id, JobError(
                "interrupted", "the service stopped while this job ran; it was queued again (not counted as an "
                               "attempt)"), refund_attempt=True)
            log.info("job queued again at shutdown", extra={"job_id": job_id, "event": "requeued"})
        await self._executor.stop()

    @property
    def ready(self) -> bool:
        """Dispatching, with an executor able to take jobs (for /readyz)."""
        return (not self._stopping and self._loop_task is not None and not self._loop_task.done()
                and self._executor.ready)

    def notify(self) -> None:
        """Something changed (a job was queued or cancelled): look at the queue now."""
        self._wake.set()

    @property
    def busy_workers(self) -> int:
        return len(self._running)

    @property
    def num_workers(self) -> int:
        return self._executor.capacity()

    # --------------------------------------------------------------- dispatching
    async def _dispatch_loop(self) -> None:
        while not self._closing:
            try:
                await self._store_unstored()
                await self._fill()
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

    async def _fill(self) -> None:
        while not self._stopping and len(self._running) < self._executor.capacity():
            job = await asyncio.to_thread(self._store.claim_next)
            if job is None:
                return
            if self._stopping:  # claimed while the service began to stop: back to the queue, no attempt spent
                await asyncio.to_thread(self._store.requeue, job.id, JobError(
                    "interrupted", "the service stopped before this job started; queued again"), refund_attempt=True)
                return
            if not await self._submit(job):
                return

    async def _submit(self, job: JobRecord) -> bool:
        """Hand the claimed job to the executor; False when it could not take it (the job is queued again)."""
        try:
            spec = await asyncio.to_thread(self._spec, job)
            handle = await self._executor.submit(job.id, worker.run_job, spec)
        except FileNotFoundError as exc:  # an input vanished (it cannot while a job needs it; say so if it did)
            await self._finish(job.id, JobStatus.FAILED, error=JobError(
                "invalid_input", f"an input geometry of this job is missing from the data directory ({exc})"))
            return True
        except Exception as exc:  # the executor could not take it now (e.g. the cluster went away): later
            log.warning("job %s could not be submitted (%s); queued again", job.id, exc)
            await asyncio.to_thread(self._store.requeue, job.id, JobError(
                "interrupted", f"the job could not be handed to the executor ({type(exc).__name__}: {exc}); "
                               "queued again"), refund_attempt=True)
            return False
        self._running[job.id] = _Running(job=job, handle=handle)
        log.info("job started (attempt %d)", job.attempts,
                 extra={"job_id": job.id, "event": "started", "attempt": job.attempts})
        task = asyncio.create_task(self._await_job(job, handle))
        self._tasks.add(task)
        task.add_done_callback(self._task_done)
        return True

    def _spec(self, job: JobRecord) -> worker.JobSpec | worker.SequenceJobSpec:
        """The job's payload, inputs by value (blocking: reads the stored geometries)."""
        if job.kind == "sequence":
            # each distinct geometry read once: a frame listed many times is one bytes object, pickled once
            stored = {g: self._layout.geometry_path(g).read_bytes() for g in dict.fromkeys(job.frame_ids or ())}
            return worker.SequenceJobSpec(
                job_id=job.id,
                template_npz=self._layout.geometry_path(job.source_id).read_bytes() if job.source_id else None,
                frame_npzs=tuple(stored[g] for g in job.frame_ids or ()),
                params=as_submitted(job.params), frame_rate=job.frame_rate or 10.0, landmarks=job.landmarks,
                progress_interval_s=self._settings.progress_interval_s,
                threads=self._settings.sequence_threads_per_job,
            )
        return worker.JobSpec(
            job_id=job.id,
            source_npz=self._layout.geometry_path(job.source_id).read_bytes(),
            target_npz=self._layout.geometry_path(job.target_id).read_bytes(),
            params=job.params, landmarks=job.landmarks,
            progress_interval_s=self._settings.progress_interval_s,
        )

    def _task_done(self, task: asyncio.Task) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:  # retrieved here, so never "never retrieved"
            log.error("a job's outcome could not be handled", exc_info=task.exception())

    async def _await_job(self, job: JobRecord, handle: JobHandle) -> None:
        try:
            await self._outcome(job, handle)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # a store write after the outcome failed: reconcile() queues the job again
            log.error("job %s: its outcome could not be recorded (%s: %s); it is queued again once the store "
                      "takes writes", job.id, type(exc).__name__, exc, extra={"job_id": job.id})
        finally:
            self._running.pop(job.id, None)
            self._wake.set()

    async def _outcome(self, job: JobRecord, handle: JobHandle) -> None:
        try:
            output: worker.JobOutput = await handle.result()
        except worker.JobStopped as exc:
            await self._stopped(job, exc.reason)
        except solver.RegistrationCancelled:
            await self._stopped(job, StopReason.CANCEL)
        except WorkerLost as exc:
            await self._worker_died(job, exc.detail)
        except (solver.InvalidGeometryError, solver.InvalidLandmarksError) as exc:
            await self._finish(job.id, JobStatus.FAILED, error=JobError("invalid_input", str(exc)))
        except MemoryError:
            limit = self._settings.worker_memory_mb
            await self._finish(job.id, JobStatus.FAILED, error=JobError(
                "out_of_memory", "the job needed more memory than a solver process may use"
                                 + (f" (worker_memory_mb = {limit})" if limit else "")
                                 + "; use fewer points (max_data_points), fewer nodes, or a smaller upload"))
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # the solver's own error: recorded with its type, message and traceback
            failure = classify(exc)
            if failure is not None:  # the job's own writes (progress, its process id) hit a full disk
                log.error("job %s: the data directory refused a write (%s)", job.id, exc)
                await self._finish(job.id, JobStatus.FAILED, error=JobError(
                    failure.code, f"the job could not write to the data directory ({exc}); the data directory "
                                  "needs attention; submit it again once it has room"))
                return
            log.error("job %s failed", job.id, exc_info=exc)
            await self._finish(job.id, JobStatus.FAILED,
                               error=JobError("solver_error", f"{type(exc).__name__}: {exc}"))
        else:
            await self._store_results(job, output)

    async def _store_results(self, job: JobRecord, output: worker.JobOutput) -> None:
        try:
            etags, size = await asyncio.to_thread(write_results, self._layout, job.id, output.files)
        except OSError as exc:  # results could not be written: say so, rather than "solver_error"
            failure = classify(exc)
            log.error("job %s: %s", job.id, exc)
            await self._finish(job.id, JobStatus.FAILED, error=JobError(
                failure.code if failure else "storage_error",
                f"the results could not be written ({exc.strerror or exc}); the data directory needs attention"))
        else:
            await self._finish(job.id, JobStatus.SUCCEEDED, metrics=output.metrics, result_etags=etags,
                               result_bytes=size)

    async def _stopped(self, job: JobRecord, reason: StopReason) -> None:
        if reason is StopReason.TIMEOUT:
            await self._finish(job.id, JobStatus.FAILED, error=JobError(
                "timeout", f"the job ran longer than the limit of {self._settings.job_timeout_s:g} s"))
        else:
            await self._finish(job.id, JobStatus.CANCELLED)

    async def _worker_died(self, job: JobRecord, how: str) -> None:
        """The run ended without an outcome (`how`: what the executor saw): retry it, or fail the job."""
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
            log.warning("job %s: its solver process was gone before the job started (%s); queued again",
                        job.id, how)
            await asyncio.to_thread(self._store.requeue, job.id, JobError(
                "worker_died", "the solver process was gone before this job started; queued again"),
                refund_attempt=True)
            return
        self._lost_before_start.pop(job.id, None)
        cap = self._settings.worker_memory_mb
        why = f"killed, or over the memory cap of {cap} MiB per worker" if cap else "killed, or out of memory"
        detail = f"the solver process running this job died unexpectedly ({why}: {how})"
        if job.attempts < self._settings.max_attempts:
            log.warning("job %s: worker died on attempt %d (%s); queued again", job.id, job.attempts, how,
                        extra={"job_id": job.id, "event": "worker_died", "attempt": job.attempts})
            await asyncio.to_thread(self._store.requeue, job.id, JobError(
                "worker_died", f"{detail} on attempt {job.attempts} of {self._settings.max_attempts}; "
                               "queued again"))
        else:
            log.warning("job %s: worker died on attempt %d (%s); failed", job.id, job.attempts, how)
            await self._finish(job.id, JobStatus.FAILED, error=JobError(
                "worker_died", f"{detail}; gave up after {job.attempts} attempt(s)"))

    async def _finish(self, job_id: str, status: JobStatus, **fields) -> None:
        self._lost_before_start.pop(job_id, None)
        try:
            done = await asyncio.to_thread(self._store.finish, job_id, status, **fields)
        except Exception as exc:  # a full disk, a read-only store: keep the outcome, write it once it can be
            self._unstored[job_id] = (status, fields)
            log.error("job %s: its outcome (%s) could not be stored (%s: %s); written as soon as the store takes "
                      "writes", job_id, status.value, type(exc).__name__, exc,
                      extra={"job_id": job_id, "event": "outcome_unstored"})
            return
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
            if running.stop_sent is None:
                try:
                    await running.handle.request_stop(reason)
                    running.stop_sent = reason
                except Exception as exc:  # e.g. the cluster is unreachable: try again at the next tick
                    log.warning("job %s: the stop request could not be forwarded (%s: %s)", job_id,
                                type(exc).__name__, exc)
            if running.stop_seen is None:
                running.stop_seen = now
            elif now - running.stop_seen > self._settings.kill_grace_s:
                running.killed_for = reason
                what = await running.handle.kill()
                if what is None:
                    running.killed_for = None  # nothing to kill (yet): try again at the next tick
                else:
                    log.warning("job %s did not stop within %g s (%s); killing %s",
                                job_id, self._settings.kill_grace_s, reason.value, what)

    async def _store_unstored(self) -> None:
        """Write the outcomes the store refused earlier; those it still refuses wait for the next step."""
        for job_id, (status, fields) in list(self._unstored.items()):
            try:
                await asyncio.to_thread(self._store.finish, job_id, status, **fields)
            except Exception:
                return  # still refused: the store is not taking writes yet
            del self._unstored[job_id]
            log.info("job %s: its outcome (%s) is stored now", job_id, status.value,
                     extra={"job_id": job_id, "event": "finished", "status": status.value})

    async def reconcile(self) -> list[str]:
        """Queue again the jobs the store shows as running that this process does not run (nor holds an
        outcome for that waits to be stored)."""
        self._last_reconcile = time.monotonic()
        orphans = sorted(await asyncio.to_thread(self._store.running_ids) - set(self._running) - set(self._unstored))
        for job_id in orphans:
            log.warning("job %s is running in the store but not here; queued again", job_id,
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

    async def _orphan_loop(self) -> None:
        while not self._stopping:
            await asyncio.sleep(ORPHAN_SWEEP_S)
            try:
                await self.remove_orphans(self._settings.stale_file_s)
            except asyncio.CancelledError:
                raise
            except Exception:  # a busy or failing store or disk: try again at the next tick
                log.exception("sweep of leftover files failed")

    async def remove_orphans(self, min_age_s: float) -> int:
        """Delete geometry and result files no row refers to, and temp files, last changed `min_age_s` ago
        or earlier; returns how many went."""
        found = await asyncio.to_thread(orphans.find_orphans, self._layout, min_age_s)
        if found:
            freed = await asyncio.to_thread(orphans.remove, found)
            log.warning("deleted %d files no row refers to, or temp files (%d bytes), left by an interrupted "
                        "write: %s", len(found), freed, ", ".join(str(p.relative_to(self._layout.root))
                                                                 for p in found[:10]))
        return len(found)

    async def sweep(self, before: float) -> tuple[list[str], list[str]]:
        """Retention: delete results of jobs finished before `before`, and geometries created before it
        that no queued or running job uses (rows first, in one transaction each; then the files).
        Returns (job ids whose results went, geometry ids that went)."""
        expired = await asyncio.to_thread(self._store.expire_results, before)
        for job_id in expired:
            for kind in RESULT_FILES:
                await asyncio.to_thread(self._layout.result_path(job_id, kind).unlink, True)
        geometries = await asyncio.to_thread(self._store.expire_geometries, before)
        for geometry_id in geometries:
            await asyncio.to_thread(self._layout.geometry_path(geometry_id).unlink, True)
        if expired or geometries:
            log.info("retention: deleted results of %d jobs and %d geometries", len(expired), len(geometries))
        return expired, geometries
