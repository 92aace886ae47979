"""A finished job's result files over HTTP (every job kind): the checks before there is a result, and
the download itself, streamed, with its ETag."""
from __future__ import annotations

import asyncio
import os

from fastapi import Request, Response
from fastapi.responses import StreamingResponse

from ..files.layout import RESULT_FILES
from ..jobs.records import JobStatus
from .problems import ProblemError

MEDIA_TYPES = {".glb": "model/gltf-binary", ".json": "application/json"}
"""By the result file's extension (service.files.layout.RESULT_FILES)."""


def require_results(job, services, what: str = "results exist") -> None:
    """409 (with Retry-After while it may still succeed) before the job has succeeded; 410 once its
    results expired."""
    if job.status is not JobStatus.SUCCEEDED:
        headers = {"Retry-After": str(services.settings.retry_after_s)} if not job.status.is_terminal else None
        raise ProblemError(409, f"the job is {job.status.value}; {what} once it has succeeded",
                           title="No result yet" if headers else "No result", headers=headers)
    if job.results_expired:
        raise ProblemError(410, "the results were deleted after the retention period", title="Result expired")


async def result_response(job, kind: str, request: Request, services, absent: str | None = None) -> Response:
    """A finished job's result file (any job kind), streamed, with its ETag; 409 before success, 410 when gone;
    404 when the job succeeded without a file of that kind (an optional one: `absent` says why)."""
    require_results(job, services)
    if kind not in (job.result_etags or {}):
        raise ProblemError(404, absent or f"this job has no {RESULT_FILES[kind]}", title="No such result")
    etag = f'"{job.result_etags[kind]}"'
    headers = {"ETag": etag, "Cache-Control": "private, max-age=0, must-revalidate"}
    if _etag_matches(request.headers.get("if-none-match"), etag):
        return Response(status_code=304, headers=headers)
    # Open first: an open file survives the retention sweep deleting it mid-download.
    handle = await asyncio.to_thread(_open_or_none, services.layout.result_path(job.id, kind))
    if handle is None:
        raise ProblemError(410, "the result file is gone from the data directory", title="Result missing")
    headers["Content-Length"] = str(os.fstat(handle.fileno()).st_size)
    headers["Content-Disposition"] = f'attachment; filename="{download_name(job.id, kind)}"'
    return StreamingResponse(_stream(handle), media_type=MEDIA_TYPES[os.path.splitext(RESULT_FILES[kind])[1]],
                             headers=headers)


def download_name(job_id: str, kind: str) -> str:
    """The file name a download suggests: deformreg-<id>.glb / .json, deformreg-<id>-fused_template.glb,
    deformreg-<id>-template_mesh.glb."""
    name = RESULT_FILES[kind]
    return f"deformreg-{job_id}{name.removeprefix('result')}" if name.startswith("result.") else \
        f"deformreg-{job_id}-{name}"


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
