"""What the routes of every job kind (/v1/jobs, /v1/sequence-jobs) do the same way: submit a job under
the service's limits, list one page of them, cancel one."""
from __future__ import annotations

import asyncio

from fastapi import Response

from ..jobs.records import JobStatus, NewJob, StopReason
from ..jobs.store import GeometryGone, IdempotencyConflict, QueueFull, TooManyJobs
from .problems import ProblemError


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


async def stop_job(job, response: Response, services):
    """DELETE of any job kind: 200 when a queued job is cancelled at once, 202 when a running one is flagged
    (it stops at its next iteration); 409 when it has already finished. Returns the updated record."""
    if job.status.is_terminal:
        raise ProblemError(409, f"the job has already {job.status.value}; nothing to cancel", title="Job finished")
    updated = await asyncio.to_thread(services.store.request_stop, job.id, StopReason.CANCEL)
    services.runner.notify()
    if updated.status is JobStatus.CANCELLED:
        response.status_code = 200
    elif updated.status.is_terminal:
        raise ProblemError(409, f"the job has already {updated.status.value}; nothing to cancel",
                           title="Job finished")
    else:
        response.status_code = 202
        response.headers["Retry-After"] = str(services.settings.retry_after_s)
    return updated
