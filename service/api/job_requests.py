"""What the routes of every job kind (/v1/jobs, /v1/sequence-jobs) do the same way: submit a job under
the service's limits, list one page of them, cancel or delete one."""
from __future__ import annotations

import asyncio
import logging
import shutil
from pathlib import Path
from typing import Annotated

from fastapi import Query, Response

from ..jobs.records import JobRecord, JobStatus, NewJob
from ..jobs.store import GeometryGone, IdempotencyConflict, QueueFull, TooManyJobs
from .problems import ProblemError, not_found

log = logging.getLogger("deformreg.api")


async def queue_job(services, job: NewJob):
    """Insert a queued job (any kind) under the service's limits; the store's refusals as problems.
    Returns (job record, created); wakes the runner for a new job."""
    settings = services.settings
    try:
        record, created = await asyncio.to_thread(
            services.store.create_job, job, max_queued=settings.max_queued_jobs,
            max_active=settings.max_active_jobs_per_key)
    except IdempotencyConflict as exc:
        raise ProblemError(409, f"Idempotency-Key was already used for job {exc.job_id} with a different "
                                "request body", title="Idempotency key reused") from None
    except GeometryGone as exc:
        raise ProblemError(404, f"no geometry with id '{exc.geometry_id}'", title="Unknown geometry") from None
    except QueueFull:
        raise ProblemError(503, f"{settings.max_queued_jobs} jobs are already queued; retry later",
                           headers={"Retry-After": "30"}) from None
    except TooManyJobs as exc:
        raise ProblemError(429, f"this API key already has {exc.limit} queued or running jobs; wait for one "
                                "to finish", title="Too many jobs", headers={"Retry-After": "30"}) from None
    if created:
        services.runner.notify()
    return record, created


async def list_page(services, owner: str, kind: str, limit: int, cursor: str | None, status: JobStatus | None):
    """One page of an owner's jobs of a kind, newest first: (records, next_cursor or None)."""
    jobs = await asyncio.to_thread(services.store.list_jobs, limit=limit + 1, kind=kind,
                                   before_seq=int(cursor) if cursor else None, status=status, owner=owner)
    page = jobs[:limit]
    return page, (str(page[-1].seq) if len(jobs) > limit else None)


_FINISHED = {JobStatus.SUCCEEDED: "has already succeeded", JobStatus.FAILED: "has already failed",
             JobStatus.CANCELLED: "was already cancelled"}

DELETE_DESCRIPTION = (
    "A queued job is cancelled at once (200, the job); a running one is flagged and stops at its next "
    "iteration (202, the job, with Retry-After: poll it until it is cancelled). A finished job (succeeded, "
    "failed or cancelled) is deleted with its result files (204): then GET answers 404, and its "
    "Idempotency-Key is free again (the same key submits a new job). With cancel_only=true a finished job "
    "is kept and answered 409. The job's geometries stay: DELETE /v1/geometries/{id} removes one (409 while "
    "a queued or running job uses it; finished jobs keep their results when their geometries go).")

CancelOnly = Annotated[bool, Query(description=(
    "Only cancel: a finished job is kept and answered 409 instead of being deleted."))]


async def stop_or_delete(job: JobRecord, response: Response, services, cancel_only: bool) -> JobRecord | Response:
    """DELETE of any job kind (`job`: the caller's, of the route's kind): 200 and the job when a queued job is
    cancelled at once, 202 when a running one is flagged (it stops at its next iteration), 204 when a finished
    one is deleted with its result files; 409 for a finished one with `cancel_only`. Decided on the job's status
    in one store transaction, so a job finishing meanwhile is deleted, not cancelled."""
    updated, outcome = await asyncio.to_thread(services.store.stop_or_delete, job.id, owner=job.owner,
                                               delete_finished=not cancel_only)
    if updated is None:  # deleted meanwhile (by another request)
        raise not_found("job" if job.kind == "registration" else "sequence job", job.id)
    if outcome == "deleted":
        await asyncio.to_thread(_remove_files, services.layout.job_dir(job.id), job.id)
        return Response(status_code=204)
    if outcome == "finished":
        raise ProblemError(409, f"the job {_FINISHED[updated.status]}; nothing to cancel (DELETE without "
                                "cancel_only deletes it)", title="Job finished")
    services.runner.notify()
    if outcome == "cancelled":
        response.status_code = 200
    else:
        response.status_code = 202
        response.headers["Retry-After"] = str(services.settings.retry_after_s)
    return updated


def _remove_files(job_dir: Path, job_id: str) -> None:
    """A deleted job's result files (its row is gone already; a failure leaves only files, logged)."""
    try:
        shutil.rmtree(job_dir)
    except FileNotFoundError:
        pass
    except OSError as exc:
        log.warning("job %s was deleted but its files could not be: %s", job_id, exc,
                    extra={"job_id": job_id, "event": "deleted"})
    else:
        log.info("job deleted", extra={"job_id": job_id, "event": "deleted"})
