"""/v1/jobs: submit, inspect, list, cancel and delete registration jobs, and download their results."""
from __future__ import annotations

import asyncio
import hashlib
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request, Response

from ...files.layout import new_id
from ...jobs.records import JobStatus, NewJob
from ..deps import JobDep, OwnerDep, ServicesDep
from ..downloads import result_response
from ..job_requests import DELETE_DESCRIPTION, CancelOnly, list_page, queue_job, stop_or_delete
from ..schemas import JobCreate, JobList, JobOut, Problem
from ..validation import checked_landmarks, existing

router = APIRouter(prefix="/jobs", tags=["jobs"])

_PROBLEMS = {code: {"model": Problem, "content": {"application/problem+json": {}}}
             for code in (401, 404, 409, 410, 413, 422, 429, 503, 507)}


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


@router.get("", response_model=JobList, responses=_PROBLEMS, summary="List jobs, newest first")
async def list_jobs(
    services: ServicesDep, owner: OwnerDep,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    cursor: Annotated[str | None,
                      Query(pattern=r"^[0-9]{1,18}$", description="next_cursor of the previous page")] = None,
    status: JobStatus | None = None,
) -> JobList:
    page, next_cursor = await list_page(services, owner, "registration", limit, cursor, status)
    return JobList(items=[JobOut.of(j) for j in page], next_cursor=next_cursor)


@router.get("/{job_id}", response_model=JobOut, responses=_PROBLEMS, summary="A job's status and progress")
async def get_job(job: JobDep, response: Response, services: ServicesDep) -> JobOut:
    out = JobOut.of(job)
    _status_headers(response, out, services.settings.retry_after_s)
    return out


@router.delete("/{job_id}", response_model=JobOut, responses={
    **_PROBLEMS, 202: {"model": JobOut, "description": "A running job, flagged: it stops at its next iteration."},
    204: {"description": "A finished job, deleted with its result files."}},
    summary="Cancel a job (queued: 200, running: 202), or delete a finished one (204)",
    description=DELETE_DESCRIPTION)
async def cancel_job(job: JobDep, response: Response, services: ServicesDep,
                     cancel_only: CancelOnly = False) -> Response | JobOut:
    outcome = await stop_or_delete(job, response, services, cancel_only)
    return outcome if isinstance(outcome, Response) else JobOut.of(outcome)


def _result(kind: str):
    async def download(job: JobDep, request: Request, services: ServicesDep) -> Response:
        return await result_response(job, kind, request, services)
    return download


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
