"""Files made from stored data: a geometry as GLB (for the viewer), and a job's preview.png.

    GET /v1/geometries/{id}/file.glb      the stored source or target, as binary glTF
    GET /v1/jobs/{id}/preview.png         the deformed result coloured by residual (service/exports/preview.py)

Both are rendered in the parser's child processes, off the event loop, and carry an ETag
(a geometry never changes; a preview changes only with its result and its size).
"""
from __future__ import annotations

import asyncio
import math
from typing import Annotated

from fastapi import APIRouter, Query, Request, Response

from ...exports import export, preview
from ...files import ingest
from ...files.parser_pool import ParserCrashed, ParserLost, ParseTimeout
from ..deps import GeometryDep, JobDep, ServicesDep
from ..downloads import require_results
from ..problems import ProblemError
from ..schemas import Problem

geometry_router = APIRouter(prefix="/geometries", tags=["geometries"])
job_router = APIRouter(prefix="/jobs", tags=["jobs"])

_PROBLEMS = {code: {"model": Problem, "content": {"application/problem+json": {}}}
             for code in (401, 404, 409, 410, 422, 503)}
PREVIEW_VERSION = "1"
"""Part of a preview's ETag: bump it when the rendering changes."""


def stored_glb(npz_path: str) -> bytes:
    """A stored geometry (`<id>.npz`) as GLB, vertices in their stored order (runs in a child process)."""
    surface = ingest.load_stored(npz_path)
    return export.glb_bytes(surface.vertices, surface.faces, surface.colors)


def _cached(request: Request, etag: str) -> tuple[dict[str, str], bool]:
    headers = {"ETag": etag, "Cache-Control": "private, max-age=0, must-revalidate"}
    given = request.headers.get("if-none-match")
    hit = bool(given) and any(t.strip().removeprefix("W/") in (etag, "*") for t in given.split(","))
    return headers, hit


@geometry_router.get("/{geometry_id}/file.glb", response_class=Response, responses={
    **_PROBLEMS, 200: {"content": {"model/gltf-binary": {}}, "description": "The geometry as binary glTF."},
    304: {"description": "Not modified (If-None-Match)"}}, summary="A stored geometry as GLB")
async def geometry_file(geometry: GeometryDep, request: Request, services: ServicesDep) -> Response:
    headers, hit = _cached(request, f'"geometry-{geometry.id}"')
    if hit:
        return Response(status_code=304, headers=headers)
    path = services.layout.geometry_path(geometry.id)
    if not await asyncio.to_thread(path.exists):
        raise ProblemError(410, "the geometry's file is gone from the data directory", title="Geometry missing")
    data = await _in_child(services, "writing the geometry as GLB", stored_glb, str(path))
    headers["Content-Disposition"] = f'attachment; filename="deformreg-geometry-{geometry.id}.glb"'
    return Response(data, media_type="model/gltf-binary", headers=headers)


@job_router.get("/{job_id}/preview.png", response_class=Response, responses={
    **_PROBLEMS, 200: {"content": {"image/png": {}},
                       "description": "The deformed result coloured by residual, in % of the source diagonal."},
    304: {"description": "Not modified (If-None-Match)"}}, summary="A picture of the result, coloured by residual")
async def job_preview(
    job: JobDep, request: Request, services: ServicesDep,
    width: Annotated[int, Query(ge=preview.MIN_SIZE, le=preview.MAX_SIZE)] = 640,
    height: Annotated[int, Query(ge=preview.MIN_SIZE, le=preview.MAX_SIZE)] = 480,
) -> Response:
    require_results(job, services, "a preview exists")
    diagonal = await _source_diagonal(job, services)  # the colour scale's unit: part of the picture's identity
    headers, hit = _cached(request, f'"preview-{PREVIEW_VERSION}-{job.result_etags["glb"][:32]}-{width}x{height}'
                                    f'-{diagonal:.9g}"')
    if hit:
        return Response(status_code=304, headers=headers)
    glb, doc = services.layout.result_path(job.id, "glb"), services.layout.result_path(job.id, "json")
    if not (await asyncio.to_thread(glb.exists) and await asyncio.to_thread(doc.exists)):
        raise ProblemError(410, "the result file is gone from the data directory", title="Result missing")
    data = await _in_child(services, "rendering the preview", preview.job_preview, str(glb), str(doc), diagonal,
                           width, height)
    return Response(data, media_type="image/png", headers=headers)


async def _in_child(services, what: str, fn, *args) -> bytes:
    try:
        return await services.parser.run(fn, *args, what=what)
    except (ParserCrashed, MemoryError):
        raise ProblemError(503, f"{what} needed more memory than this server's child processes may use",
                           title="Too large to render here") from None
    except (ParserLost, ParseTimeout) as exc:
        raise ProblemError(503, f"{what}: {exc.detail}", title="Renderer unavailable",
                           headers={"Retry-After": str(ParserLost.retry_after_s)}) from None


async def _source_diagonal(job, services) -> float:
    """The source's bounding-box diagonal (the solver's unit); the result's when the source was deleted."""
    source = await asyncio.to_thread(services.store.get_geometry, job.source_id)
    if source is not None:
        lo, hi = source.bounds
        return math.dist(lo, hi) or 1.0
    return 0.0  # job_preview falls back to the deformed result's own diagonal
