"""/v1/sequence-jobs: a template tracked through an ordered list of frames (solver.register_sequence).

Sequence jobs share the job queue, the solver processes, cancellation, retries, quotas and retention
with registration jobs (one `jobs` table, kind "sequence"); this router only speaks their shape:
a template (or none) and frames in, per-frame progress, and results as an animated GLB (a morph
target per frame) and JSON (per frame, plus the node trajectories), and the fused template when there is one.
"""
from __future__ import annotations

import asyncio
import hashlib
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request, Response

from ...files.layout import new_id
from ...jobs.records import JobStatus, NewJob
from ..deps import OwnerDep, SequenceJobDep, ServicesDep
from ..downloads import result_response
from ..job_requests import DELETE_DESCRIPTION, CancelOnly, list_page, queue_job, stop_or_delete
from ..problems import ProblemError
from ..schemas import Problem, SequenceJobCreate, SequenceJobList, SequenceJobOut
from ..validation import checked_sequence_landmarks, existing

router = APIRouter(prefix="/sequence-jobs", tags=["sequence jobs"])

_PROBLEMS = {code: {"model": Problem, "content": {"application/problem+json": {}}}
             for code in (401, 404, 409, 410, 413, 422, 429, 503, 507)}


def _retry_header(response: Response, job: SequenceJobOut, retry_after: int) -> None:
    if not job.status.is_terminal:
        response.headers["Retry-After"] = str(retry_after)


@router.post("", status_code=202, response_model=SequenceJobOut, responses=_PROBLEMS,
             summary="Submit a sequence job: a template deformed into every frame",
             description="The frames (uploaded geometry ids, in time order; one may repeat) and a template, or none "
                         "(the first frame is the template, or with params.urshape one built from all frames; "
                         "urshape with a template is a 422). Limits (422): at most MAX_FRAMES frames, "
                         "MAX_SEQUENCE_VALUES template vertices x frames (an urshape counted as at most twice the "
                         "largest frame), MAX_SEQUENCE_INPUT_VERTICES vertices in the template and the frames "
                         "together (a frame listed twice counts twice).")
async def create_sequence_job(
    body: SequenceJobCreate, response: Response, services: ServicesDep, owner: OwnerDep,
    idempotency_key: Annotated[str | None, Header(max_length=200, description=(
        "Resubmitting with the same key returns the first job instead of a new one."))] = None,
) -> SequenceJobOut:
    store, settings = services.store, services.settings
    if len(body.frames) > settings.max_frames:
        raise ProblemError(422, f"frames: {len(body.frames)} frames exceed the limit of {settings.max_frames}",
                           title="Too many frames")
    wanted = list(dict.fromkeys([*([body.template] if body.template else []), *body.frames]))
    found = await asyncio.gather(*(asyncio.to_thread(store.get_geometry, g, owner=owner) for g in wanted))
    geometries = {g: existing("template" if g == body.template else "frame", g, rec) for g, rec in zip(wanted, found)}
    if body.template is not None and body.params.urshape:
        raise ProblemError(422, "params.urshape builds the template from the frames: submit no template with it, "
                                "or leave urshape false to track the given template", title="Template and urshape")
    distinct = [geometries[g].num_vertices for g in dict.fromkeys(body.frames)]
    inputs = sum(geometries[g].num_vertices for g in body.frames) + (
        geometries[body.template].num_vertices if body.template else 0)
    if inputs > settings.max_sequence_input_vertices:
        raise ProblemError(422, f"the template and the frames hold {inputs} vertices, over the limit of "
                                f"{settings.max_sequence_input_vertices} (what one solver process holds); use fewer "
                                "or smaller frames", title="Sequence too large")
    template_vertices = geometries[body.template or body.frames[0]].num_vertices
    if body.template is None and body.params.urshape:   # solver.sequence.urshape keeps at most 2 x the largest
        template_vertices = min(sum(distinct), 2 * max(distinct))
    values = template_vertices * len(body.frames)
    if values > settings.max_sequence_values:
        raise ProblemError(422, f"{template_vertices} template vertices x {len(body.frames)} frames = {values} "
                                f"exceeds the limit of {settings.max_sequence_values} (the result's size); use "
                                "fewer frames or a smaller template", title="Sequence too large")
    landmarks = checked_sequence_landmarks(body.landmarks, geometries[body.template or body.frames[0]].num_vertices,
                                           len(body.frames), settings.max_landmarks,
                                           body.template is None and body.params.urshape)
    request_hash = hashlib.sha256(body.model_dump_json().encode()).hexdigest()
    job, created = await queue_job(services, NewJob(
        job_id=new_id(), source_id=body.template or "", target_id="", params=body.params.model_dump(mode="json"),
        landmarks=landmarks, idempotency_key=idempotency_key, request_hash=request_hash, owner=owner,
        kind="sequence", frame_ids=list(body.frames), frame_rate=body.frame_rate))
    if not created:
        response.headers["Idempotent-Replayed"] = "true"
    out = SequenceJobOut.of(job)
    response.headers["Location"] = out.links.self
    _retry_header(response, out, settings.retry_after_s)
    return out


@router.get("", response_model=SequenceJobList, responses=_PROBLEMS, summary="List sequence jobs, newest first")
async def list_sequence_jobs(
    services: ServicesDep, owner: OwnerDep,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    cursor: Annotated[str | None,
                      Query(pattern=r"^[0-9]{1,18}$", description="next_cursor of the previous page")] = None,
    status: JobStatus | None = None,
) -> SequenceJobList:
    page, next_cursor = await list_page(services, owner, "sequence", limit, cursor, status)
    return SequenceJobList(items=[SequenceJobOut.of(j) for j in page], next_cursor=next_cursor)


@router.get("/{job_id}", response_model=SequenceJobOut, responses=_PROBLEMS,
            summary="A sequence job's status and progress (frames done)")
async def get_sequence_job(job: SequenceJobDep, response: Response, services: ServicesDep) -> SequenceJobOut:
    out = SequenceJobOut.of(job)
    _retry_header(response, out, services.settings.retry_after_s)
    return out


@router.delete("/{job_id}", response_model=SequenceJobOut, responses={
    **_PROBLEMS, 202: {"model": SequenceJobOut, "description": "A running job, flagged: it stops at its next step."},
    204: {"description": "A finished job, deleted with its result files."}},
    summary="Cancel a sequence job (queued: 200, running: 202), or delete a finished one (204)",
    description=DELETE_DESCRIPTION)
async def cancel_sequence_job(job: SequenceJobDep, response: Response, services: ServicesDep,
                              cancel_only: CancelOnly = False) -> Response | SequenceJobOut:
    outcome = await stop_or_delete(job, response, services, cancel_only)
    return outcome if isinstance(outcome, Response) else SequenceJobOut.of(outcome)


@router.get("/{job_id}/result.glb", response_class=Response, responses={
    **_PROBLEMS, 200: {"content": {"model/gltf-binary": {}}, "description": (
        "The template (its vertices in their order) with one morph target per frame and an animation "
        "'sequence' that plays the frames at frame_rate; plays in any glTF 2.0 viewer. When a point-cloud template "
        "was meshed (metrics.template_mesh), that mesh is a second node, 'template_mesh', played alike.")},
    304: {"description": "Not modified (If-None-Match)"}}, summary="The animated result as GLB")
async def sequence_result_glb(job: SequenceJobDep, request: Request, services: ServicesDep) -> Response:
    return await result_response(job, "glb", request, services)


@router.get("/{job_id}/result.json", response_class=Response, responses={
    **_PROBLEMS, 200: {"content": {"application/json": {}}, "description": (
        '{"template": {"vertices", "origin" (an urshape\'s: [frame, vertex] of each point), "mesh" '
        '({"vertices", "faces"}: a point-cloud template meshed, params.mesh_template)}, "frames": '
        '[{"vertices", "correspondences": {"target_points", "weights"}, "metrics"}], "node_trajectories" (T, M, 3), '
        '"node_rest" (M, 3), "metrics"}')},
    304: {"description": "Not modified (If-None-Match)"}}, summary="Per-frame results and node trajectories")
async def sequence_result_json(job: SequenceJobDep, request: Request, services: ServicesDep) -> Response:
    return await result_response(job, "json", request, services)


NO_FUSED_TEMPLATE = ("this sequence job has no fused template (metrics.fused_template is false): the template is "
                     "fused when none is given and the frames are noisy, or with params.fuse_template 'on'")


@router.get("/{job_id}/fused_template.glb", response_class=Response, responses={
    **_PROBLEMS, 200: {"content": {"model/gltf-binary": {}}, "description": (
        "The template's vertices refitted to the data of all frames (params.fuse_template), in the template's pose "
        "and vertex order: a mesh with the template's faces, else points. 404 when the job has none "
        "(metrics.fused_template false; links.fused_template_glb null).")},
    304: {"description": "Not modified (If-None-Match)"}}, summary="The fused template as GLB")
async def sequence_fused_template_glb(job: SequenceJobDep, request: Request, services: ServicesDep) -> Response:
    return await result_response(job, "fused_template", request, services, absent=NO_FUSED_TEMPLATE)


NO_TEMPLATE_MESH = ("this sequence job has no template mesh (metrics.template_mesh is null, or says why its points "
                    "gave none): a point-cloud template is meshed when none is given (frame 0's points or an "
                    "urshape), or with params.mesh_template 'on'; a mesh template is not meshed again")


@router.get("/{job_id}/template_mesh.glb", response_class=Response, responses={
    **_PROBLEMS, 200: {"content": {"model/gltf-binary": {}}, "description": (
        "The point-cloud template meshed (params.mesh_template; through the fused template's points when fused), "
        "in the template's pose, with a morph target per frame and an animation over them like result.glb's (the "
        "mesh moved by each frame's deformation), and the template points' colors when they have them. 404 when "
        "the job has none (metrics.template_mesh null; links.template_mesh_glb null).")},
    304: {"description": "Not modified (If-None-Match)"}}, summary="The template meshed, as GLB")
async def sequence_template_mesh_glb(job: SequenceJobDep, request: Request, services: ServicesDep) -> Response:
    return await result_response(job, "template_mesh", request, services, absent=NO_TEMPLATE_MESH)
