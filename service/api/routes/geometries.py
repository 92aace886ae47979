"""POST/GET/DELETE /v1/geometries: uploads, streamed to disk, parsed and validated in a child process."""
from __future__ import annotations

import asyncio
import time

from fastapi import APIRouter, Request, Response

import solver

from ...files.ingest import choose_format
from ...files.layout import new_id
from ...files.parser_pool import ParserLost
from ...files.uploads import FILE_FIELD, UploadError, pending_bytes, receive_file, temp_tag
from ...jobs.records import GeometryRecord
from ...jobs.store import GeometryInUse
from ..deps import GeometryDep, OwnerDep, ServicesDep
from ..problems import ProblemError
from ..schemas import GeometryOut, Problem

router = APIRouter(prefix="/geometries", tags=["geometries"])

_PROBLEMS = {code: {"model": Problem, "content": {"application/problem+json": {}}}
             for code in (400, 401, 404, 409, 413, 415, 422, 503, 507)}

_UPLOAD_BODY = {
    "requestBody": {
        "required": True,
        "content": {"multipart/form-data": {"schema": {
            "type": "object", "required": [FILE_FIELD],
            "properties": {FILE_FIELD: {
                "type": "string", "format": "binary",
                "description": "PLY, OBJ, OFF, STL, GLB/glTF, or XYZ text (points). The extension decides "
                               "the format; without one, the content does."}},
        }}},
    }
}


@router.post("", status_code=201, response_model=GeometryOut, responses=_PROBLEMS, openapi_extra=_UPLOAD_BODY,
             summary="Upload a mesh or point cloud")
async def upload_geometry(request: Request, response: Response, services: ServicesDep,
                          owner: OwnerDep) -> GeometryOut:
    settings, layout = services.settings, services.layout
    await _check_quota(services, owner, 0)
    try:
        received = await receive_file(request.headers.get("content-type"), request.headers.get("content-length"),
                                      request.stream(), tmp_dir=layout.tmp_dir,
                                      max_bytes=settings.max_upload_bytes, tag=temp_tag(owner))
    except UploadError as exc:
        raise ProblemError(exc.status, exc.detail, title=exc.title) from None
    try:
        await _check_quota(services, owner, received.size, exclude=received.path)
        try:
            file_type = choose_format(received.extension, received.head)
        except solver.UnsupportedFormatError as exc:
            raise ProblemError(415, str(exc), title="Unsupported file type") from None
        geometry_id = new_id()
        out_path = layout.geometry_path(geometry_id)
        try:
            info = await services.parser.parse(received.path, file_type, out_path, settings.max_vertices)
        except solver.InvalidGeometryError as exc:
            raise ProblemError(422, str(exc), title="Invalid geometry") from None
        except ParserLost as exc:
            raise ProblemError(503, f"upload: {exc.detail}", title="Parser unavailable",
                               headers={"Retry-After": str(exc.retry_after_s)}) from None
        rec = GeometryRecord(id=geometry_id, kind=info.kind, num_vertices=info.num_vertices,
                             num_faces=info.num_faces, bounds=info.bounds, format=file_type,
                             filename=received.filename, size_bytes=received.size, created_at=time.time(),
                             owner=owner, has_colors=info.has_colors)
        try:
            await asyncio.to_thread(services.store.insert_geometry, rec)
        except BaseException:  # no row, so no file either (a full disk, a read-only store)
            await asyncio.to_thread(out_path.unlink, True)
            raise
    finally:
        await asyncio.to_thread(received.path.unlink, True)
    response.headers["Location"] = f"/v1/geometries/{geometry_id}"
    return GeometryOut.of(rec)


async def _check_quota(services, owner: str, incoming: int, exclude=None) -> None:
    """507 when the owner's stored bytes plus the new upload would pass max_stored_bytes_per_key (stored:
    its rows, and the temp files of its uploads, this one's included, until they go)."""
    limit = services.settings.max_stored_bytes_per_key
    used = await asyncio.to_thread(services.store.stored_bytes, owner)
    used += await asyncio.to_thread(pending_bytes, services.layout.tmp_dir, temp_tag(owner), exclude)
    if used + incoming > limit:
        raise ProblemError(507, f"this API key stores {used} bytes; with this upload of {incoming} bytes it would "
                                f"pass its quota of {limit} bytes; delete geometries or wait for results to expire",
                           title="Storage quota exceeded")


@router.get("/{geometry_id}", response_model=GeometryOut, responses=_PROBLEMS, summary="Describe a geometry")
async def get_geometry(geometry: GeometryDep) -> GeometryOut:
    return GeometryOut.of(geometry)


@router.delete("/{geometry_id}", status_code=204, responses=_PROBLEMS, summary="Delete a geometry",
               description="Deletes the geometry and its file (204). While a queued or running job uses it (as a "
                           "source, target, template or frame) it stays: 409, naming the job (cancel it, or wait). "
                           "Finished jobs that used it keep their records and results; a job submitted with it "
                           "afterwards is a 404.")
async def delete_geometry(geometry: GeometryDep, services: ServicesDep) -> Response:
    try:
        await asyncio.to_thread(services.store.delete_geometry, geometry.id)
    except GeometryInUse as exc:
        raise ProblemError(409, f"job {exc.job_id} is queued or running on this geometry; "
                                "cancel it or wait for it to finish", title="Geometry in use") from None
    await asyncio.to_thread(services.layout.geometry_path(geometry.id).unlink, True)
    return Response(status_code=204)
