"""The job function that runs in a solver process (never in the service's event loop).

run_job(spec) loads the stored geometries, calls solver.register (or, for a SequenceJobSpec,
solver.register_sequence) with a progress callback
that writes throttled progress to the store and stops the solve when the service has
flagged the job (cancel or timeout), then writes result.glb and result.json atomically
and returns their ETags and the metrics. The service changes the job's status.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import solver

from . import export
from .ingest import load_stored
from .records import StopReason
from .store import JobStore


@dataclass(frozen=True)
class JobSpec:
    """Everything a solver process needs for one job (picklable, paths as strings)."""

    job_id: str
    db_path: str
    source_path: str
    target_path: str
    params: dict[str, Any]
    landmarks: dict[str, Any] | None
    glb_path: str
    json_path: str
    progress_interval_s: float


@dataclass(frozen=True)
class SequenceJobSpec:
    """A sequence job: the template (None: from the frames) and the frames, in time order."""

    job_id: str
    db_path: str
    template_path: str | None
    frame_paths: tuple[str, ...]
    params: dict[str, Any]
    frame_rate: float
    landmarks: dict[str, Any] | None
    glb_path: str
    json_path: str
    progress_interval_s: float


@dataclass(frozen=True)
class JobOutcome:
    metrics: dict[str, Any]
    etags: dict[str, str]
    result_bytes: int = 0
    """Size of result.glb plus result.json (counted against the owner's storage quota)."""


class JobStopped(solver.RegistrationCancelled):
    """The service asked this job to stop; args[0] is the StopReason value."""

    @property
    def reason(self) -> StopReason:
        return StopReason(self.args[0])


def warm_up() -> int:
    """Run once per new solver process so the first job does not pay for the imports."""
    return os.getpid()


def run_job(spec: JobSpec | SequenceJobSpec) -> JobOutcome:
    """Run one job of either kind in this process; its outcome, or the solver's typed exception."""
    store = JobStore(Path(spec.db_path), create=False)
    try:
        store.set_worker_pid(spec.job_id, os.getpid())
        _remove_stale_temp_files(Path(spec.glb_path).parent)
        if isinstance(spec, SequenceJobSpec):
            return _run_sequence(spec, store)
        return _run_registration(spec, store)
    finally:
        store.close()


def _run_sequence(spec: SequenceJobSpec, store: JobStore) -> JobOutcome:
    template = load_stored(Path(spec.template_path)) if spec.template_path else None
    frames = [load_stored(Path(p)) for p in spec.frame_paths]
    params = solver.SequenceParams.model_validate(spec.params)
    landmarks = None
    if spec.landmarks is not None:  # rows of null (frames without landmarks) become NaN rows
        count = len(spec.landmarks["template_indices"])
        points = np.array([np.full((count, 3), np.nan) if row is None else row for row in spec.landmarks["points"]],
                          dtype=np.float64)
        landmarks = (np.asarray(spec.landmarks["template_indices"], dtype=np.int64), points)
    reporter = _SequenceProgressReporter(store, spec.job_id, spec.progress_interval_s)
    result = solver.register_sequence(template, frames, params, landmarks=landmarks, progress=reporter)
    reporter.final()
    metrics = export.json_safe(result.metrics())
    etags = export.write_sequence_results(Path(spec.glb_path), Path(spec.json_path), result, metrics,
                                          spec.frame_rate)
    size = Path(spec.glb_path).stat().st_size + Path(spec.json_path).stat().st_size
    return JobOutcome(metrics=metrics, etags=etags, result_bytes=size)


def _run_registration(spec: JobSpec, store: JobStore) -> JobOutcome:
    source = load_stored(Path(spec.source_path))
    target = load_stored(Path(spec.target_path))
    params = solver.RegistrationParams.model_validate(spec.params)
    landmarks = None
    if spec.landmarks is not None:
        landmarks = (np.asarray(spec.landmarks["source_indices"], dtype=np.int64),
                     np.asarray(spec.landmarks["target_points"], dtype=np.float64))
    reporter = _ProgressReporter(store, spec.job_id, spec.progress_interval_s)
    result = solver.register(source, target, params=params, landmarks=landmarks, progress=reporter)
    reporter.final()
    metrics = export.json_safe(result.metrics())
    glb_etag = export.write_glb(Path(spec.glb_path), result.vertices, source.faces)
    json_etag = export.write_result_json(Path(spec.json_path), result.vertices, result.target_points,
                                         result.weights, metrics)
    size = Path(spec.glb_path).stat().st_size + Path(spec.json_path).stat().st_size
    return JobOutcome(metrics=metrics, etags={"glb": glb_etag, "json": json_etag}, result_bytes=size)


class _ProgressReporter:
    """solver's progress callback: checks for a stop request every step, writes progress at most every interval."""

    def __init__(self, store: JobStore, job_id: str, interval_s: float):
        self._store = store
        self._job_id = job_id
        self._interval = interval_s
        self._last_write = -float("inf")
        self._latest: dict[str, Any] | None = None

    def __call__(self, p: solver.Progress) -> None:
        reason = self._store.stop_reason(self._job_id)
        if reason is not None:
            raise JobStopped(reason.value)
        self._latest = {
            "stage": p.stage, "stage_index": int(p.stage_index), "num_stages": int(p.num_stages),
            "iteration": int(p.iteration), "energy": export.json_safe(float(p.energy)),
            "fraction": float(min(max(p.fraction, 0.0), 1.0)),
        }
        self._write_throttled()

    def _write_throttled(self) -> None:
        now = time.monotonic()
        if now - self._last_write >= self._interval:
            self._store.set_progress(self._job_id, self._latest)
            self._last_write = now

    def final(self) -> None:
        if self._latest is not None:
            self._store.set_progress(self._job_id, {**self._latest, "fraction": 1.0})


class _SequenceProgressReporter(_ProgressReporter):
    """register_sequence's progress callback: the same stop check and throttling, progress counted in frames."""

    def __call__(self, p: solver.SequenceProgress) -> None:
        reason = self._store.stop_reason(self._job_id)
        if reason is not None:
            raise JobStopped(reason.value)
        tracking = p.stage in ("first", "track")
        self._latest = {
            "stage": p.stage, "num_frames": int(p.num_frames),
            "frames_done": int(p.frame) + 1 if tracking else int(p.num_frames),
            "refine_pass": int(p.frame) if p.stage == "refine" else None,
            "iteration": int(p.iteration), "energy": export.json_safe(float(p.energy)),
            "fraction": float(min(max(p.fraction, 0.0), 1.0)),
        }
        self._write_throttled()


def _remove_stale_temp_files(job_dir: Path) -> None:
    """Temp files of an earlier run of this job that died mid-write (see service.atomic)."""
    if job_dir.is_dir():
        for stale in job_dir.glob(".result.*.tmp"):
            stale.unlink(missing_ok=True)
