"""The HTTP API's bodies (pydantic). Requests forbid unknown fields; `params` is the solver's own model."""
from __future__ import annotations

import math
from datetime import datetime, timezone
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from solver import RegistrationParams, SequenceParams
from solver.geometry import MAX_COORDINATE

from ..exports.gltf_animation import MAX_FRAME_RATE, MIN_FRAME_RATE
from ..jobs.records import GeometryRecord, JobRecord, JobStatus, as_submitted


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _usable_point(p) -> bool:
    """A landmark point the solver takes: finite and within the geometry's coordinate bound."""
    return all(math.isfinite(c) and abs(c) <= MAX_COORDINATE for c in p)


class LandmarksIn(_Request):
    """Fixed pairs: source vertex `source_indices[i]` should land on `target_points[i]`."""

    source_indices: list[int] = Field(min_length=1, description="Source vertex indices (L,).")
    target_points: list[tuple[float, float, float]] = Field(min_length=1, description="Target points (L, 3).")

    @field_validator("target_points")
    @classmethod
    def _finite(cls, points: list[tuple[float, float, float]]) -> list[tuple[float, float, float]]:
        for i, p in enumerate(points):
            if not _usable_point(p):
                raise ValueError(f"target_points[{i}] is not finite, or beyond ±{MAX_COORDINATE:.0e}")
        return points

    @model_validator(mode="after")
    def _same_length(self) -> LandmarksIn:
        if len(self.source_indices) != len(self.target_points):
            raise ValueError(f"{len(self.source_indices)} source_indices but {len(self.target_points)} target_points")
        return self


class JobCreate(_Request):
    source: str = Field(description="Geometry id of the surface to deform.")
    target: str = Field(description="Geometry id of the surface to deform onto.")
    params: RegistrationParams = Field(default_factory=RegistrationParams)
    landmarks: LandmarksIn | None = None


class SequenceLandmarksIn(_Request):
    """Fixed pairs per frame: template vertex `template_indices[i]` should land on `points[t][i]` in frame t;
    a null row leaves frame t without landmarks."""

    template_indices: list[int] = Field(min_length=1, description="Template vertex indices (L,).")
    points: list[list[tuple[float, float, float]] | None] = Field(
        min_length=1, description="One row per frame (T rows): L points (L, 3), or null.")

    @model_validator(mode="after")
    def _rows(self) -> SequenceLandmarksIn:
        count = len(self.template_indices)
        for t, row in enumerate(self.points):
            if row is None:
                continue
            if len(row) != count:
                raise ValueError(f"points[{t}] has {len(row)} points for {count} template_indices")
            for i, p in enumerate(row):
                if not _usable_point(p):
                    raise ValueError(f"points[{t}][{i}] is not finite, or beyond ±{MAX_COORDINATE:.0e}")
        return self


class SequenceJobCreate(_Request):
    """A template tracked through an ordered list of frames (solver.register_sequence)."""

    template: str | None = Field(None, description=(
        "Geometry id of the template to deform into every frame; null takes the first frame, or, with "
        "params.urshape, builds an urshape from all frames (params.urshape_method)."))
    frames: list[str] = Field(min_length=1, description="Geometry ids of the frames, in time order (ids may repeat).")
    params: SequenceParams = Field(default_factory=SequenceParams)
    frame_rate: float = Field(10.0, ge=MIN_FRAME_RATE, le=MAX_FRAME_RATE,
                              description="Frames per second of the animation in result.glb.")
    landmarks: SequenceLandmarksIn | None = Field(None, description=(
        "Template vertices with known positions in some frames (needs a template, or the first frame as it; "
        "not with an urshape)."))


class GeometryOut(BaseModel):
    id: str
    kind: Literal["mesh", "points"]
    num_vertices: int
    num_faces: int
    bounds: list[list[float]] = Field(description="[[xmin, ymin, zmin], [xmax, ymax, zmax]]")
    format: str
    filename: str = Field(description="The uploaded file's base name, cleaned; for display only.")
    size_bytes: int
    created_at: datetime
    has_colors: bool = Field(False, description=(
        "The file had per-vertex colors (vertex colors, or a texture sampled at the vertices' UVs); "
        "a job's result.glb then carries them as COLOR_0."))

    @classmethod
    def of(cls, rec: GeometryRecord) -> GeometryOut:
        return cls(id=rec.id, kind=rec.kind, num_vertices=rec.num_vertices, num_faces=rec.num_faces,
                   bounds=rec.bounds, format=rec.format, filename=rec.filename, size_bytes=rec.size_bytes,
                   created_at=_time(rec.created_at), has_colors=rec.has_colors)


class ProgressOut(BaseModel):
    """The solve's latest step (written at most every PROGRESS_INTERVAL_S). Indexes (stage_index, level) count from
    0, counts (iteration) from 1; stage_name says it all in words, counted from 1."""

    stage: str = Field(description='"rigid" (the rigid pre-alignment, done), "deform" (a deformable ICP step), '
                                   '"global" (the global matching\'s geodesic check) or "finalize"')
    stage_index: int = Field(description="0-based stiffness stage within the level's schedule (0 outside deform).")
    num_stages: int = Field(description="Stiffness stages in the level's schedule (a coarse graph level runs the stiff "
                                        "half of stiffness_stages, the polish guided_polish_stages).")
    iteration: int = Field(description="1-based: steps taken in this stage, the latest included (rigid: the rigid "
                                       "steps; finalize: all deformation steps of the solve kept).")
    energy: float | None = Field(description="Total energy after the step (null outside deform and finalize).")
    fraction: float = Field(ge=0, le=1, description="Rough overall completion.")
    stage_name: str | None = Field(None, description='In words: "rigid", "level 1/2, stiffness stage 3/5", "global '
                                                     'check", "guided solve, level 2/2, stiffness stage 1/5", "polish, '
                                                     'stiffness stage 1/2", "finalize" (a single level is not named).')
    level: int | None = Field(None, description="0-based graph level of a deform step (coarse to fine).")
    num_levels: int | None = Field(None, description="Graph levels of the solve.")
    phase: str | None = Field(None, description='The solve a deform step belongs to: "" the first, "guided" (global '
                                                'matching\'s guided solve) or "polish".')


class JobErrorOut(BaseModel):
    code: str = Field(description="invalid_input, solver_error, timeout, out_of_memory, worker_died, interrupted, "
                                  "storage_full, storage_unwritable or storage_error")
    detail: str


class JobLinks(BaseModel):
    self: str
    result_glb: str
    result_json: str
    preview_png: str = Field(description="The result rendered as PNG, coloured by residual.")
    viewer: str = Field(description="A page that shows the result in the browser (enter the API key there).")


class JobOut(BaseModel):
    id: str
    status: JobStatus
    source: str
    target: str
    params: RegistrationParams
    num_landmarks: int
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    attempts: int = Field(description="Runs started so far (a run is repeated when its worker dies).")
    cancel_requested: bool
    progress: ProgressOut | None
    error: JobErrorOut | None = Field(description="Why the job failed, or why an earlier run was repeated.")
    metrics: dict[str, Any] | None
    results_expired: bool
    links: JobLinks

    @classmethod
    def of(cls, rec: JobRecord) -> JobOut:
        base = f"/v1/jobs/{rec.id}"
        return cls(
            source=rec.source_id, target=rec.target_id, params=stored_params(rec.params),
            num_landmarks=len(rec.landmarks["source_indices"]) if rec.landmarks else 0,
            progress=ProgressOut.model_validate(rec.progress) if rec.progress else None, **_record_fields(rec),
            links=JobLinks(self=base, result_glb=f"{base}/result.glb", result_json=f"{base}/result.json",
                           preview_png=f"{base}/preview.png", viewer=f"/viewer/jobs/{rec.id}"),
        )


class SequenceProgressOut(BaseModel):
    """The sequence solve's latest step (written at most every PROGRESS_INTERVAL_S); stage_name says it in words,
    counted from 1."""

    stage: str = Field(description='"urshape" (building one from the frames), "first" (the full registration '
                                   'of the first frame), "track", "refine", "stretch" (the elastic refinement, '
                                   'refine_stretch; only when it runs), "retrack" (a stretching shape tracked '
                                   'again; only when it runs), "fuse" (the template refitted to all '
                                   'frames, as it starts; only when it runs) or "finalize"')
    stage_name: str | None = Field(None, description=(
        'In words: "building the urshape", "first frame, level 1/2, stiffness stage 3/5" (the first frame\'s '
        'registration\'s own stage), "tracking frame 4/10", "refinement pass 2/10" (of at most refine_iterations), '
        '"stretch refinement pass 1/5" (of at most stretch_passes), "tracking again for the stretch, tracking frame '
        '4/10", "fusing the template", "finalize".'))
    frames_done: int = Field(description="Frames tracked so far (0 while the first frame registers; all of them "
                                         "once the refinement runs).")
    num_frames: int
    refine_pass: int | None = Field(description='The 0-based refinement pass, during stage "refine".')
    iteration: int = Field(description="1-based: steps taken in the current frame fit (urshape, first, track) or "
                                       "refinement passes so far (refine); 0 for finalize.")
    energy: float | None = Field(description="Energy after the step (null when not measured).")
    fraction: float = Field(ge=0, le=1, description="Rough overall completion.")


class SequenceJobLinks(BaseModel):
    self: str
    result_glb: str = Field(description="The template with a morph target per frame and an animation over them "
                                        "(and a point-cloud template's mesh as a second node, animated alike).")
    result_json: str = Field(description="Per frame: vertices, correspondences, metrics; the node trajectories.")
    viewer: str = Field(description="A page that plays the result in the browser (enter the API key there).")
    fused_template_glb: str | None = Field(None, description=(
        "The fused template (the template refitted to all frames) as GLB, once the job succeeded with one "
        "(metrics.fused_template); null otherwise."))
    template_mesh_glb: str | None = Field(None, description=(
        "The point-cloud template meshed (params.mesh_template: through the fused template's points when fused), "
        "animated over the frames like result_glb, once the job succeeded with one (metrics.template_mesh); null "
        "otherwise."))


class SequenceJobOut(BaseModel):
    id: str
    status: JobStatus
    template: str | None
    frames: list[str]
    params: SequenceParams
    frame_rate: float
    num_landmarks: int = Field(description="Landmark template vertices (0 without landmarks).")
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    attempts: int = Field(description="Runs started so far (a run is repeated when its worker dies).")
    cancel_requested: bool
    progress: SequenceProgressOut | None
    error: JobErrorOut | None = Field(description="Why the job failed, or why an earlier run was repeated.")
    metrics: dict[str, Any] | None = Field(description=(
        "num_frames, num_nodes, timings, energy_history, first_frame_global_matching, frame_noise (the frames' "
        "noise, null when not measurable: a single frame without a template, or under 3 points per graph node), "
        "frame_stiffness, threads (the threads per-frame work ran on, SEQUENCE_THREADS), fused_template (whether the "
        "template was refitted to all frames: links.fused_template_glb), template_mesh (null, the vertex and face "
        "counts of the point-cloud template meshed: links.template_mesh_glb, or {error}: why its points gave none), "
        "color (the photometric "
        "term: used, and when used whether the refinement ran it and per frame its pairs, gain and offset; it runs "
        "when the template and every frame carry colors), stretch (the elastic refinement of stretching shapes: "
        "kept, passes, score_arap, score_elastic, first_pass_ratio, retrack), and per frame: residuals, matched "
        "fraction, energies."))
    results_expired: bool
    links: SequenceJobLinks

    @classmethod
    def of(cls, rec: JobRecord) -> SequenceJobOut:
        base = f"/v1/sequence-jobs/{rec.id}"
        return cls(
            template=rec.source_id or None, frames=list(rec.frame_ids or []),
            params=stored_params(as_submitted(rec.params), SequenceParams), frame_rate=rec.frame_rate or 10.0,
            num_landmarks=len(rec.landmarks["template_indices"]) if rec.landmarks else 0,
            progress=SequenceProgressOut.model_validate(rec.progress) if rec.progress else None, **_record_fields(rec),
            links=SequenceJobLinks(self=base, result_glb=f"{base}/result.glb", result_json=f"{base}/result.json",
                                   viewer=f"/viewer/sequence-jobs/{rec.id}",
                                   fused_template_glb=f"{base}/fused_template.glb"
                                   if "fused_template" in (rec.result_etags or {}) else None,
                                   template_mesh_glb=f"{base}/template_mesh.glb"
                                   if "template_mesh" in (rec.result_etags or {}) else None),
        )


class SequenceJobList(BaseModel):
    items: list[SequenceJobOut]
    next_cursor: str | None = Field(description="Pass as ?cursor= for the next (older) page; null on the last.")


class JobList(BaseModel):
    items: list[JobOut]
    next_cursor: str | None = Field(description="Pass as ?cursor= for the next (older) page; null on the last.")


class Health(BaseModel):
    status: Literal["ok"]
    workers: int | None = Field(None, description="Solver slots (for the operator only, see /healthz).")
    busy_workers: int | None = Field(None, description="Solver slots running a job (for the operator only).")
    jobs: dict[str, int] | None = Field(None, description="Jobs by state, all API keys together (for the operator "
                                                           "only).")


class Ready(BaseModel):
    status: Literal["ready"]


class Problem(BaseModel):
    """RFC 9457 problem details, the body of every error (application/problem+json)."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str
    errors: list[dict[str, Any]] | None = None


def stored_params(params: dict[str, Any], model: type[BaseModel] = RegistrationParams):
    """A job's params as stored at submission; a job stored by an older solver version still shows: fields the
    solver no longer has, or no longer accepts, are dropped (in nested parameter models too, as a sequence job's
    `registration`) and take their defaults, rather than failing the whole response (or a whole list page)."""
    try:
        return model.model_validate(params)
    except ValidationError:
        pass
    known: dict[str, Any] = {}
    for name, field in model.model_fields.items():
        if name not in params:
            continue
        value = params[name]
        nested = field.annotation
        if isinstance(nested, type) and issubclass(nested, BaseModel) and isinstance(value, dict):
            value = stored_params(value, nested)
        known[name] = value
    try:
        return model.model_validate(known)
    except ValidationError as exc:
        rejected = {error["loc"][0] for error in exc.errors() if error["loc"]}
    try:
        return model.model_validate({k: v for k, v in known.items() if k not in rejected})
    except ValidationError:                 # a rule across fields fails: the defaults
        return model()


def _record_fields(rec: JobRecord) -> dict[str, Any]:
    """The fields every job kind shows, from its stored row."""
    return dict(id=rec.id, status=rec.status, created_at=_time(rec.created_at), started_at=_time(rec.started_at),
                finished_at=_time(rec.finished_at), attempts=rec.attempts,
                cancel_requested=rec.stop_requested is not None and not rec.status.is_terminal,
                error=JobErrorOut.model_validate(rec.error) if rec.error else None,
                metrics=rec.metrics, results_expired=rec.results_expired)


def _time(ts: float | None) -> datetime | None:
    return None if ts is None else datetime.fromtimestamp(ts, tz=timezone.utc)
