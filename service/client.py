"""A typed HTTP client for the service (httpx): upload, submit, wait with progress, download, cancel, delete.

    from service.client import Client

    with Client("http://127.0.0.1:8000", api_key=None) as client:
        source, target = client.upload("source.ply"), client.upload("target.obj")
        job = client.wait(client.submit(source, target).id, on_progress=lambda j: print(j.status.value, j.progress))
        client.download(job.id, "glb", "result.glb"), client.download(job.id, "json", "result.json")
        client.delete_job(job.id)                  # the finished job and its results go

        frames = [client.upload(f) for f in ("frame0.ply", "frame1.ply", "frame2.ply")]   # a sequence
        seq = client.wait_sequence(client.submit_sequence(frames).id)
        client.download_sequence(seq.id, "glb", "animation.glb")

Every error the server answers is application/problem+json; it is raised as the
ProblemError subclass of its status, carrying the problem's fields. The tree:

    ServiceError                    anything this client raises
    ├── TransportError              no answer: connection refused or broken, timeout
    ├── JobFailed                   wait(..., raise_on_failure=True): the job failed or was cancelled
    └── ProblemError                the server answered 4xx/5xx (.status .title .detail .errors .retry_after)
        ├── BadRequest              400  a malformed upload
        ├── Unauthorized            401  no API key, or a wrong one
        ├── NotFound                404  no such job or geometry (or not yours, or deleted)
        ├── Conflict                409  no result yet, cancel() of a finished job, geometry in use, key reused
        ├── Gone                    410  the result expired
        ├── PayloadTooLarge         413
        ├── UnsupportedMediaType    415  a file format the service does not read
        ├── InvalidRequest          422  the request or the geometry did not validate
        ├── TooManyRequests         429  a per-key limit; see retry_after
        ├── ServiceUnavailable      503  the queue is full; see retry_after
        └── InsufficientStorage     507  a per-key storage quota
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, BinaryIO, Literal

import httpx

from .jobs.records import JobStatus

TERMINAL = tuple(s.value for s in JobStatus if s.is_terminal)
ResultKind = Literal["glb", "json"]


# ---------------------------------------------------------------------------- errors
class ServiceError(Exception):
    """The base of everything this client raises."""

    def __init__(self, message: str, status: int | None = None):
        super().__init__(message)
        self.status = status


class TransportError(ServiceError):
    """The server could not be reached, or the connection broke before an answer."""


class JobFailed(ServiceError):
    """A waited-for job ended without a result (failed or cancelled); `.job` is its last state."""

    def __init__(self, job: Job):
        detail = f": {job.error.detail}" if job.error else ""
        super().__init__(f"job {job.id} {job.status.value}{detail}")
        self.job = job


class ProblemError(ServiceError):
    """The server answered with an error; the fields are those of its problem+json body."""

    def __init__(self, status: int, title: str, detail: str, *, type: str = "about:blank",
                 errors: list[dict[str, Any]] | None = None, retry_after: float | None = None):
        super().__init__(f"{status} {title}: {detail}" if detail else f"{status} {title}", status)
        self.status: int = status
        self.title = title
        self.detail = detail
        self.type = type
        self.errors = errors
        self.retry_after = retry_after


class BadRequest(ProblemError):
    """400: the request is not a usable upload."""


class Unauthorized(ProblemError):
    """401: no API key, or one the server does not know."""


class NotFound(ProblemError):
    """404: no such job or geometry (or it belongs to another key)."""


class Conflict(ProblemError):
    """409: no result yet, the job already finished, a geometry in use, an Idempotency-Key reused."""


class Gone(ProblemError):
    """410: the result was deleted after the retention period."""


class PayloadTooLarge(ProblemError):
    """413: the upload or body is over the limit."""


class UnsupportedMediaType(ProblemError):
    """415: a file format the service does not read."""


class InvalidRequest(ProblemError):
    """422: the request or the geometry did not validate (see .errors)."""


class TooManyRequests(ProblemError):
    """429: a per-key limit; retry after .retry_after seconds."""


class ServiceUnavailable(ProblemError):
    """503: the queue is full; retry after .retry_after seconds."""


class InsufficientStorage(ProblemError):
    """507: the key's storage quota is used up."""

PROBLEM_CLASSES: dict[int, type[ProblemError]] = {
    400: BadRequest, 401: Unauthorized, 404: NotFound, 409: Conflict, 410: Gone, 413: PayloadTooLarge,
    415: UnsupportedMediaType, 422: InvalidRequest, 429: TooManyRequests, 503: ServiceUnavailable,
    507: InsufficientStorage,
}


def problem_from_response(response: httpx.Response) -> ProblemError:
    """The typed error for an error response (its body need not be problem+json)."""
    status = response.status_code
    title, detail, type_, errors = response.reason_phrase or "Error", "", "about:blank", None
    try:
        body = response.json()
    except ValueError:
        body = None
    if isinstance(body, dict):
        title = str(body.get("title") or title)
        detail = str(body.get("detail") or "")
        type_ = str(body.get("type") or type_)
        errors = body.get("errors") if isinstance(body.get("errors"), list) else None
    cls = PROBLEM_CLASSES.get(status, ProblemError)
    return cls(status, title, detail, type=type_, errors=errors, retry_after=_retry_after(response, None))


def _retry_after(response: httpx.Response, default: float | None) -> float | None:
    try:
        return float(response.headers["retry-after"])
    except (KeyError, ValueError):
        return default


# ----------------------------------------------------------------------------- types
@dataclass(frozen=True)
class Geometry:
    id: str
    kind: Literal["mesh", "points"]
    num_vertices: int
    num_faces: int
    bounds: list[list[float]]
    format: str
    filename: str
    size_bytes: int
    created_at: datetime
    has_colors: bool = False

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Geometry:
        return cls(id=d["id"], kind=d["kind"], num_vertices=d["num_vertices"], num_faces=d["num_faces"],
                   bounds=d["bounds"], format=d["format"], filename=d["filename"], size_bytes=d["size_bytes"],
                   created_at=_datetime(d["created_at"]), has_colors=bool(d.get("has_colors", False)))


@dataclass(frozen=True)
class Progress:
    """A registration job's latest step (the API's ProgressOut): stage_index and level count from 0, iteration
    from 1; stage_name says where the solve is in words ("level 1/2, stiffness stage 3/5"; None from an older
    server)."""

    stage: str
    stage_index: int
    num_stages: int
    iteration: int
    energy: float | None
    fraction: float
    stage_name: str | None = None
    level: int | None = None
    num_levels: int | None = None
    phase: str | None = None

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Progress:
        return cls(stage=d["stage"], stage_index=d["stage_index"], num_stages=d["num_stages"],
                   iteration=d["iteration"], energy=d.get("energy"), fraction=d["fraction"],
                   stage_name=d.get("stage_name"), level=d.get("level"), num_levels=d.get("num_levels"),
                   phase=d.get("phase"))


@dataclass(frozen=True)
class JobError:
    code: str
    detail: str


@dataclass(frozen=True, kw_only=True)
class _JobState:
    """What every job kind shows."""

    id: str
    status: JobStatus
    params: dict[str, Any]
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    attempts: int
    cancel_requested: bool
    error: JobError | None
    metrics: dict[str, Any] | None
    results_expired: bool
    links: dict[str, str] = field(default_factory=dict)
    retry_after: float = 1.0
    """The server's Retry-After when the job was read (seconds; 1 when it sent none)."""

    @property
    def done(self) -> bool:
        return self.status.is_terminal


@dataclass(frozen=True, kw_only=True)
class Job(_JobState):
    """A registration job (a source onto a target)."""

    source: str
    target: str
    num_landmarks: int
    progress: Progress | None

    @classmethod
    def from_json(cls, d: dict[str, Any], retry_after: float = 1.0) -> Job:
        return cls(source=d["source"], target=d["target"], num_landmarks=d.get("num_landmarks", 0),
                   progress=Progress.from_json(d["progress"]) if d.get("progress") else None,
                   **_job_fields(d, retry_after))


@dataclass(frozen=True)
class SequenceProgress:
    """A sequence job's latest step (the API's SequenceProgressOut); stage_name says where the solve is in words
    ("tracking frame 4/10"; None from an older server)."""

    stage: str
    frames_done: int
    num_frames: int
    refine_pass: int | None
    iteration: int
    energy: float | None
    fraction: float
    stage_name: str | None = None

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> SequenceProgress:
        return cls(stage=d["stage"], frames_done=d["frames_done"], num_frames=d["num_frames"],
                   refine_pass=d.get("refine_pass"), iteration=d["iteration"], energy=d.get("energy"),
                   fraction=d["fraction"], stage_name=d.get("stage_name"))


@dataclass(frozen=True, kw_only=True)
class SequenceJob(_JobState):
    """A sequence job (a template through frames); progress counts frames."""

    template: str | None
    frames: list[str]
    frame_rate: float
    num_landmarks: int
    progress: SequenceProgress | None

    @classmethod
    def from_json(cls, d: dict[str, Any], retry_after: float = 1.0) -> SequenceJob:
        return cls(template=d.get("template"), frames=list(d["frames"]), frame_rate=d.get("frame_rate", 10.0),
                   num_landmarks=d.get("num_landmarks", 0),
                   progress=SequenceProgress.from_json(d["progress"]) if d.get("progress") else None,
                   **_job_fields(d, retry_after))


def _job_fields(d: dict[str, Any], retry_after: float) -> dict[str, Any]:
    """The fields every job kind has, from its JSON."""
    return dict(
        id=d["id"], status=JobStatus(d["status"]), params=d.get("params") or {},
        created_at=_datetime(d["created_at"]), started_at=_datetime(d.get("started_at")),
        finished_at=_datetime(d.get("finished_at")), attempts=d.get("attempts", 0),
        cancel_requested=bool(d.get("cancel_requested")),
        error=JobError(d["error"]["code"], d["error"]["detail"]) if d.get("error") else None,
        metrics=d.get("metrics"), results_expired=bool(d.get("results_expired")),
        links=dict(d.get("links") or {}), retry_after=retry_after)


def _datetime(text: str | None) -> datetime | None:
    return None if text is None else datetime.fromisoformat(text.replace("Z", "+00:00"))


# ---------------------------------------------------------------------------- client
class Client:
    """One server. `transport` is httpx's seam: pass httpx.MockTransport in tests."""

    def __init__(self, server: str, *, api_key: str | None = None, timeout: float = 60.0,
                 transport: httpx.BaseTransport | None = None):
        headers = {"X-API-Key": api_key} if api_key else {}
        self._http = httpx.Client(base_url=server.rstrip("/"), headers=headers, timeout=timeout,
                                  transport=transport)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _call(self, method: str, url: str, **kwargs: Any) -> httpx.Response:
        try:
            response = self._http.request(method, url, **kwargs)
        except httpx.HTTPError as exc:
            raise TransportError(f"{method} {url}: {exc}") from exc
        if response.status_code >= 400:
            raise problem_from_response(response)
        return response

    # ----------------------------------------------------------------- geometries
    def upload(self, file: str | Path | BinaryIO, filename: str | None = None) -> Geometry:
        """Upload a mesh or point cloud (a path, or an open binary file with `filename` for its format)."""
        if isinstance(file, (str, Path)):
            with open(file, "rb") as fh:
                return self.upload(fh, filename or Path(file).name)
        files = {"file": (filename or getattr(file, "name", "upload"), file)}
        return Geometry.from_json(self._call("POST", "/v1/geometries", files=files).json())

    def geometry(self, geometry_id: str) -> Geometry:
        return Geometry.from_json(self._call("GET", f"/v1/geometries/{geometry_id}").json())

    def delete_geometry(self, geometry_id: str) -> None:
        self._call("DELETE", f"/v1/geometries/{geometry_id}")

    # ----------------------------------------------------------------------- jobs
    def submit(self, source: str | Geometry, target: str | Geometry, params: dict[str, Any] | None = None,
               landmarks: dict[str, Any] | None = None, idempotency_key: str | None = None) -> Job:
        """Queue a job; `landmarks` is {"source_indices": [...], "target_points": [[x, y, z], ...]}."""
        body: dict[str, Any] = {"source": getattr(source, "id", source), "target": getattr(target, "id", target),
                                "params": params or {}}
        if landmarks is not None:
            body["landmarks"] = landmarks
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        response = self._call("POST", "/v1/jobs", json=body, headers=headers)
        return Job.from_json(response.json(), _retry_after(response, 1.0))

    def job(self, job_id: str) -> Job:
        response = self._call("GET", f"/v1/jobs/{job_id}")
        return Job.from_json(response.json(), _retry_after(response, 1.0))

    def cancel(self, job_id: str) -> Job:
        """Cancel: a queued job at once, a running one at its next iteration (wait() for the end).
        Conflict when it has finished already (it is kept: delete_job() removes it)."""
        response = self._call("DELETE", f"/v1/jobs/{job_id}", params={"cancel_only": "true"})
        return Job.from_json(response.json(), _retry_after(response, 1.0))

    def delete_job(self, job_id: str) -> Job | None:
        """Delete a finished job and its results (None; the job is then NotFound), or cancel an unfinished
        one as cancel() does (its state: wait() for the end, then delete it)."""
        response = self._call("DELETE", f"/v1/jobs/{job_id}")
        return None if response.status_code == 204 else Job.from_json(response.json(), _retry_after(response, 1.0))

    def wait(self, job_id: str, on_progress: Callable[[Job], None] | None = None, *, poll_s: float = 0.5,
             timeout: float | None = None, raise_on_failure: bool = False) -> Job:
        """Poll until the job is terminal (at most every `poll_s`, or the server's Retry-After if shorter);
        `on_progress` sees every state read. TimeoutError after `timeout` seconds; JobFailed with
        `raise_on_failure` when it ends without a result."""
        return _poll(self.job, job_id, on_progress, poll_s, timeout, raise_on_failure)

    # -------------------------------------------------------------- sequence jobs
    def submit_sequence(self, frames: list[str | Geometry], template: str | Geometry | None = None,
                        params: dict[str, Any] | None = None, *, frame_rate: float = 10.0,
                        landmarks: dict[str, Any] | None = None, idempotency_key: str | None = None) -> SequenceJob:
        """Queue a sequence job: `template` (None: the first frame, or an urshape with params["urshape"])
        deformed into every frame, in the order given; `params` holds SequenceParams fields; `landmarks` is
        {"template_indices": [...], "points": [[[x, y, z], ...] or None per frame]}."""
        body: dict[str, Any] = {"template": None if template is None else getattr(template, "id", template),
                                "frames": [getattr(f, "id", f) for f in frames], "params": params or {},
                                "frame_rate": frame_rate}
        if landmarks is not None:
            body["landmarks"] = landmarks
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        response = self._call("POST", "/v1/sequence-jobs", json=body, headers=headers)
        return SequenceJob.from_json(response.json(), _retry_after(response, 1.0))

    def sequence_job(self, job_id: str) -> SequenceJob:
        response = self._call("GET", f"/v1/sequence-jobs/{job_id}")
        return SequenceJob.from_json(response.json(), _retry_after(response, 1.0))

    def cancel_sequence(self, job_id: str) -> SequenceJob:
        """cancel() for a sequence job."""
        response = self._call("DELETE", f"/v1/sequence-jobs/{job_id}", params={"cancel_only": "true"})
        return SequenceJob.from_json(response.json(), _retry_after(response, 1.0))

    def delete_sequence_job(self, job_id: str) -> SequenceJob | None:
        """delete_job() for a sequence job."""
        response = self._call("DELETE", f"/v1/sequence-jobs/{job_id}")
        return None if response.status_code == 204 else SequenceJob.from_json(response.json(),
                                                                              _retry_after(response, 1.0))

    def wait_sequence(self, job_id: str, on_progress: Callable[[SequenceJob], None] | None = None, *,
                      poll_s: float = 0.5, timeout: float | None = None,
                      raise_on_failure: bool = False) -> SequenceJob:
        """wait() for a sequence job; its progress counts frames (progress.frames_done of num_frames)."""
        return _poll(self.sequence_job, job_id, on_progress, poll_s, timeout, raise_on_failure)

    def download_sequence(self, job_id: str, kind: ResultKind, out: str | Path) -> Path:
        """A sequence job's result.glb (animated: a morph target per frame) or result.json."""
        return self._stream(f"/v1/sequence-jobs/{job_id}/result.{kind}", Path(out))

    def download_fused_template(self, job_id: str, out: str | Path) -> Path:
        """A sequence job's fused template as GLB (the template refitted to all frames); NotFound when it has none
        (its metrics' fused_template is false)."""
        return self._stream(f"/v1/sequence-jobs/{job_id}/fused_template.glb", Path(out))

    def download_template_mesh(self, job_id: str, out: str | Path) -> Path:
        """A sequence job's point-cloud template meshed, as GLB (SequenceParams.mesh_template); NotFound when it has
        none (its metrics' template_mesh is null)."""
        return self._stream(f"/v1/sequence-jobs/{job_id}/template_mesh.glb", Path(out))

    # ------------------------------------------------------------------ downloads
    def download(self, job_id: str, kind: ResultKind, out: str | Path) -> Path:
        """Stream result.<kind> ("glb" or "json") to `out` (written to a temp name, then renamed)."""
        return self._stream(f"/v1/jobs/{job_id}/result.{kind}", Path(out))

    def download_geometry(self, geometry_id: str, out: str | Path) -> Path:
        """The stored geometry as GLB."""
        return self._stream(f"/v1/geometries/{geometry_id}/file.glb", Path(out))

    def preview(self, job_id: str, out: str | Path, *, width: int = 640, height: int = 480) -> Path:
        """The result rendered as PNG, coloured by residual."""
        return self._stream(f"/v1/jobs/{job_id}/preview.png?width={int(width)}&height={int(height)}", Path(out))

    def _stream(self, url: str, out: Path) -> Path:
        tmp = out.with_name(f".{out.name}.part")
        try:
            with self._http.stream("GET", url) as response:
                if response.status_code >= 400:
                    response.read()
                    raise problem_from_response(response)
                with open(tmp, "wb") as fh:
                    for chunk in response.iter_bytes():
                        fh.write(chunk)
            tmp.replace(out)
        except httpx.HTTPError as exc:
            raise TransportError(f"GET {url}: {exc}") from exc
        finally:
            tmp.unlink(missing_ok=True)
        return out


def _poll(fetch, job_id: str, on_progress, poll_s: float, timeout: float | None, raise_on_failure: bool):
    deadline = None if timeout is None else time.monotonic() + timeout
    while True:
        job = fetch(job_id)
        if on_progress is not None:
            on_progress(job)
        if job.done:
            if raise_on_failure and job.status is not JobStatus.SUCCEEDED:
                raise JobFailed(job)
            return job
        pause = min(poll_s, job.retry_after)
        if deadline is not None and time.monotonic() + pause > deadline:
            raise TimeoutError(f"job {job_id} still {job.status.value} after {timeout} s")
        time.sleep(pause)
