"""The job vocabulary: statuses, the rows the store hands out and the new job it takes in (frozen
dataclasses), and a stored sequence job's params as submitted."""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Any


class JobStatus(str, Enum):
    """Where a job is in its life. Terminal states never change again."""

    QUEUED = "queued"
    """Accepted and waiting for a free worker (also after a restart or a worker crash)."""
    RUNNING = "running"
    """Handed to a worker process; progress is reported while it runs."""
    SUCCEEDED = "succeeded"
    """Finished; result.glb and result.json are on disk."""
    FAILED = "failed"
    """Stopped by an error, a timeout or a worker that died too often; `error` says which."""
    CANCELLED = "cancelled"
    """Stopped by DELETE /v1/jobs/{id}."""

    @property
    def is_terminal(self) -> bool:
        return self in (JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED)


class StopReason(str, Enum):
    """Why the service asked a running job to stop (the `stop_requested` column)."""

    CANCEL = "cancel"
    TIMEOUT = "timeout"


@dataclass(frozen=True)
class GeometryRecord:
    id: str
    kind: str
    num_vertices: int
    num_faces: int
    bounds: list[list[float]]
    format: str
    filename: str
    size_bytes: int
    created_at: float
    owner: str = ""
    """The SHA-256 of the API key that uploaded it ('' when the service runs without keys)."""
    has_colors: bool = False
    """The stored arrays include per-vertex colors."""


@dataclass(frozen=True)
class JobRecord:
    id: str
    seq: int
    status: JobStatus
    source_id: str
    target_id: str
    params: dict[str, Any]
    landmarks: dict[str, Any] | None
    idempotency_key: str | None
    request_hash: str
    created_at: float
    started_at: float | None
    finished_at: float | None
    attempts: int
    progress: dict[str, Any] | None
    error: dict[str, Any] | None
    metrics: dict[str, Any] | None
    stop_requested: StopReason | None
    result_etags: dict[str, str] | None
    results_expired: bool
    owner: str = ""
    """The SHA-256 of the API key that submitted it ('' when the service runs without keys)."""
    kind: str = "registration"
    """"registration" (a source onto a target) or "sequence" (a template through frames)."""
    frame_ids: list[str] | None = None
    """A sequence job's frame geometries, in time order; its template is `source_id` ('' for none)."""
    frame_rate: float | None = None
    """A sequence job's animation speed in the result GLB, frames per second."""


@dataclass(frozen=True, kw_only=True)
class NewJob:
    """A job as submitted, before the store queues it (JobStore.create_job)."""

    job_id: str
    source_id: str
    """A sequence job's template ('' for none)."""
    target_id: str
    """'' for a sequence job."""
    params: dict[str, Any]
    landmarks: dict[str, Any] | None
    idempotency_key: str | None
    """As the client sent it; the store keeps it per owner."""
    request_hash: str
    """SHA-256 of the request body: a reused Idempotency-Key with another body is a conflict."""
    owner: str = ""
    kind: str = "registration"
    frame_ids: list[str] | None = None
    """A sequence job's frames, in time order."""
    frame_rate: float | None = None
    """A sequence job's animation speed, frames per second."""


@dataclass(frozen=True)
class JobError:
    """A job's failure, as stored and shown: a stable `code` and a sentence for people."""

    code: str
    detail: str

    def as_dict(self) -> dict[str, str]:
        return {"code": self.code, "detail": self.detail}


def as_submitted(sequence_params: dict[str, Any]) -> dict[str, Any]:
    """A stored sequence job's params with the defaults it was submitted under: a job stored before
    urshape_method existed built its urshape by "hierarchical" merging (the default is now "grown")."""
    if sequence_params.get("urshape") and "urshape_method" not in sequence_params:
        return {**sequence_params, "urshape_method": "hierarchical"}
    return sequence_params
