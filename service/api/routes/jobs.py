"""/v1/jobs: submit, inspect, list and cancel registration jobs, and download their results."""
from __future__ import annotations

import asyncio
import os
import hashlib
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request, Response
from fastapi.responses import StreamingResponse

from ...files.layout import new_id
from ...jobs.records import JobStatus, NewJob, StopReason
from ...jobs.store import GeometryGone, IdempotencyConflict, QueueFull, TooManyJobs
from ..deps import JobDep, OwnerDep, ServicesDep
from ..problems import ProblemError
from ..schemas import JobCreate, JobList, JobOut, Problem
from ..validation import checked_landmarks, existing

router = APIRouter(prefix="/jobs", tags=["jobs"])

_PROBLEMS = {code: {"model": Problem, "content": {"application/problem+json": {}}}
             for code in (401, 404, 409, 410, 413, 422, 429, 503, 507)}

MEDIA_TYPES = {"glb": "model/gltf-binary", "json": "application/json"}


def _status_headers(response: Response, job: JobOut, retry_after: int) -> None:
    if not job.status.is_terminal:
        response.headers["Retry-After"] = str(retry_after)


@router.post("", status_code=202, response_model=JobOut, responses=_PROBLEMS, summary="Submit a registration job")
async def create_job(
    body: JobCreate, response: Response, services: ServicesDep, owner: OwnerDep,
    idempotency_key: Annotated[str | None, Header(max_length=200, description=(
        "Resubmitting with the same key returns the first job instead of a new one."))] = None,
) -> JobOut:
    store, settings = services.store, services.settings
    source, target = await asyncio.gather(asyncio.to_thread(store.get_geometry, body.source, owner=owner),
                                          asyncio.to_thread(store.get_geometry, body.target, owner=owner))
    source = existing("source", body.source, source)
    target = existing("target", body.target, target)
    landmarks = checked_landmarks(body.landmarks, source, settings.max_landmarks)
    params = body.params.model_dump(mode="json")
    request_hash = hashlib.sha256(body.model_dump_json().encode()).hexdigest()
    job, created = await queue_job(services, NewJob(
        job_id=new_id(), source_id=source.id, target_id=target.id, params=params, landmarks=landmarks,
        idempotency_key=idempotency_key, request_hash=request_hash, owner=owner))
    if not created:
        response.headers["Idempotent-Replayed"] = "true"
    out = JobOut.of(job)
    response.headers["Location"] = out.links.self
    _status_headers(response, out, settings.retry_after_s)
    return out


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


@router.get("", response_model=JobList, responses=_PROBLEMS, summary="List jobs, newest first")
async def list_jobs(
    services: ServicesDep, owner: OwnerDep,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    cursor: Annotated[str | None, Query(pattern=r"^[0-9]{1,18}$", description="next_cursor of the previous page")] = None,
    status: JobStatus | None = None,
) -> JobList:
    page, next_cursor = await list_page(services, owner, "registration", limit, cursor, status)
    return JobList(items=[JobOut.of(j) for j in page], next_cursor=next_cursor)


async def list_page(services, owner: str, kind: str, limit: int, cursor: str | None, status: JobStatus | None):
    """One page of an owner's jobs of a kind, newest first: (records, next_cursor or None)."""
    jobs = await asyncio.to_thread(services.store.list_jobs, limit=limit + 1, kind=kind,
                                   before_seq=int(cursor) if cursor else None, status=status, owner=owner)
    page = jobs[:limit]
    return page, (str(page[-1].seq) if len(jobs) > limit else None)


@router.get("/{job_id}", response_model=JobOut, responses=_PROBLEMS, summary="A job's status and progress")
async def get_job(job: JobDep, response: Response, services: ServicesDep) -> JobOut:
    out = JobOut.of(job)
    _status_headers(response, out, services.settings.retry_after_s)
    return out


@router.delete("/{job_id}", response_model=JobOut, responses={**_PROBLEMS, 202: {"model": JobOut}},
               summary="Cancel a job: a queued one at once (200), a running one at its next iteration (202)")
async def cancel_job(job: JobDep, response: Response, services: ServicesDep) -> JobOut:
    return JobOut.of(await stop_job(job, response, services))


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


def _result(kind: str):
    async def download(job: JobDep, request: Request, services: ServicesDep) -> Response:
        return await result_response(job, kind, request, services)
    return download


def require_results(job, services, what: str = "results exist") -> None:
    """409 (with Retry-After while it may still succeed) before the job has succeeded; 410 once its
    results expired."""
    if job.status is not JobStatus.SUCCEEDED:
        headers = {"Retry-After": str(services.settings.retry_after_s)} if not job.status.is_terminal else None
        raise ProblemError(409, f"the job is {job.status.value}; {what} once it has succeeded",
                           title="No result yet" if headers else "No result", headers=headers)
    if job.results_expired:
        raise ProblemError(410, "the results were deleted after the retention period", title="Result expired")


async def result_response(job, kind: str, request: Request, services) -> Response:
    """A finished job's result file (any job kind), streamed, with its ETag; 409 before success, 410 when gone."""
    require_results(job, services)
    etag = f'"{job.result_etags[kind]}"'
    headers = {"ETag": etag, "Cache-Control": "private, max-age=0, must-revalidate"}
    if _etag_matches(request.headers.get("if-none-match"), etag):
        return Response(status_code=304, headers=headers)
    # Open first: an open file survives the retention sweep deleting it mid-download.
    handle = await asyncio.to_thread(_open_or_none, services.layout.result_path(job.id, kind))
    if handle is None:
        raise ProblemError(410, "the result file is gone from the data directory", title="Result missing")
    headers["Content-Length"] = str(os.fstat(handle.fileno()).st_size)
    headers["Content-Disposition"] = f'attachment; filename="deformreg-{job.id}.{kind}"'
    return StreamingResponse(_stream(handle), media_type=MEDIA_TYPES[kind], headers=headers)


DOWNLOAD_CHUNK = 1 << 20
"""Bytes read per step when streaming a result file."""


def _open_or_none(path):
    try:
        return open(path, "rb")
    except FileNotFoundError:
        return None


async def _stream(handle):
    """The file's bytes in chunks, read off the event loop; the handle is closed at the end."""
    try:
        while chunk := await asyncio.to_thread(handle.read, DOWNLOAD_CHUNK):
            yield chunk
    finally:
        handle.close()


def _etag_matches(header: str | None, etag: str) -> bool:
    if not header:
        return False
    candidates = [t.strip().removeprefix("W/") for t in header.split(",")]
    return "*" in candidates or etag in candidates


router.add_api_route("/{job_id}/result.glb", _result("glb"), methods=["GET"], responses={
    **_PROBLEMS, 200: {"content": {"model/gltf-binary": {}}, "description": "The deformed source as binary glTF."},
    304: {"description": "Not modified (If-None-Match)"}}, summary="The deformed source as GLB", name="result_glb",
    response_class=Response)
router.add_api_route("/{job_id}/result.json", _result("json"), methods=["GET"], responses={
    **_PROBLEMS, 200: {"content": {"application/json": {}},
                       "description": '{"vertices", "correspondences": {"target_points", "weights"}, "metrics"}'},
    304: {"description": "Not modified (If-None-Match)"}}, summary="Deformed vertices, correspondences, metrics",
    name="result_json",
    response_class=Response)
