"""The job function, run by an executor in a solver process or on a Dask worker (never in the event loop).

run_job(spec, channel) reads the geometries from the spec (they travel by value, as the .npz bytes the
service stored), calls solver.register (or, for a SequenceJobSpec, solver.register_sequence) with a
progress callback that reports throttled progress to the channel and stops the solve once the channel says
the service flagged the job (cancel or timeout), and returns the metrics and the result files as bytes.
The service writes the files (atomically) and changes the job's status; the function itself touches no
file, so it runs the same on any machine.
"""
from __future__ import annotations

import io
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

import solver

from ..exports import export
from ..files.ingest import load_stored
from .executors.base import JobChannel
from .records import StopReason


@dataclass(frozen=True)
class JobSpec:
    """Everything one registration job needs (picklable; the geometries as the stored .npz bytes)."""

    job_id: str
    source_npz: bytes
    target_npz: bytes
    params: dict[str, Any]
    landmarks: dict[str, Any] | None
    progress_interval_s: float


@dataclass(frozen=True)
class SequenceJobSpec:
    """A sequence job: the template (None: from the frames) and the frames in time order, as .npz bytes."""

    job_id: str
    template_npz: bytes | None
    frame_npzs: tuple[bytes, ...]
    params: dict[str, Any]
    frame_rate: float
    landmarks: dict[str, Any] | None
    progress_interval_s: float
    threads: int | None = None          # solver.register_sequence's thread budget (None: its default)


@dataclass(frozen=True)
class JobOutput:
    """What a job returns: its metrics, and its result files by kind ("glb", "json", and for a sequence job
    "fused_template" and "template_mesh" when it has them; service.files.layout.RESULT_FILES) as bytes."""

    metrics: dict[str, Any]
    files: dict[str, bytes]


class JobStopped(solver.RegistrationCancelled):
    """The service asked this job to stop; args[0] is the StopReason value."""

    @property
    def reason(self) -> StopReason:
        return StopReason(self.args[0])


def warm_up() -> int:
    """Run once per new solver process so the first job does not pay for the imports."""
    return os.getpid()


def run_job(spec: JobSpec | SequenceJobSpec, channel: JobChannel) -> JobOutput:
    """Run one job of either kind; its output, or the solver's typed exception (JobStopped when asked to stop)."""
    channel.started()
    if isinstance(spec, SequenceJobSpec):
        return _run_sequence(spec, channel)
    return _run_registration(spec, channel)


def _load(npz: bytes) -> solver.Surface:
    return load_stored(io.BytesIO(npz))


def _run_sequence(spec: SequenceJobSpec, channel: JobChannel) -> JobOutput:
    template = _load(spec.template_npz) if spec.template_npz is not None else None
    loaded: dict[int, solver.Surface] = {}       # a frame listed many times (one bytes object) is loaded once
    frames = [loaded[id(npz)] if id(npz) in loaded else loaded.setdefault(id(npz), _load(npz))
              for npz in spec.frame_npzs]
    params = solver.SequenceParams.model_validate(spec.params)
    landmarks = None
    if spec.landmarks is not None:  # rows of null (frames without landmarks) become NaN rows
        count = len(spec.landmarks["template_indices"])
        points = np.array([np.full((count, 3), np.nan) if row is None else row for row in spec.landmarks["points"]],
                          dtype=np.float64)
        landmarks = (np.asarray(spec.landmarks["template_indices"], dtype=np.int64), points)
    reporter = SequenceProgressReporter(channel, spec.progress_interval_s)
    result = solver.register_sequence(template, frames, params, landmarks=landmarks, progress=reporter,
                                      threads=spec.threads)
    reporter.final()
    metrics = export.json_safe(result.metrics())
    colors = export.template_colors(result, template, frames)
    return JobOutput(metrics=metrics, files=export.sequence_result_files(result, metrics, spec.frame_rate, colors))


def _run_registration(spec: JobSpec, channel: JobChannel) -> JobOutput:
    source = _load(spec.source_npz)
    target = _load(spec.target_npz)
    params = solver.RegistrationParams.model_validate(spec.params)
    landmarks = None
    if spec.landmarks is not None:
        landmarks = (np.asarray(spec.landmarks["source_indices"], dtype=np.int64),
                     np.asarray(spec.landmarks["target_points"], dtype=np.float64))
    reporter = ProgressReporter(channel, spec.progress_interval_s)
    result = solver.register(source, target, params=params, landmarks=landmarks, progress=reporter)
    reporter.final()
    metrics = export.json_safe(result.metrics())
    return JobOutput(metrics=metrics, files={
        "glb": export.glb_bytes(result.vertices, source.faces, source.colors),
        "json": export.result_json_bytes(result.vertices, result.target_points, result.weights, metrics),
    })


class ProgressReporter:
    """solver's progress callback: checks for a stop request every step, reports progress at most every interval."""

    def __init__(self, channel: JobChannel, interval_s: float):
        self._channel = channel
        self._interval = interval_s
        self._last_write = -float("inf")
        self._latest: dict[str, Any] | None = None

    def __call__(self, p: solver.Progress) -> None:
        self._check_stop()
        self._latest = {
            "stage": p.stage, "stage_index": int(p.stage_index), "num_stages": int(p.num_stages),
            "iteration": int(p.iteration), "energy": export.json_safe(float(p.energy)),
            "fraction": float(min(max(p.fraction, 0.0), 1.0)),
            "stage_name": p.stage_name, "level": int(p.level), "num_levels": int(p.num_levels), "phase": p.phase,
        }
        self._report_throttled()

    def _check_stop(self) -> None:
        reason = self._channel.stop_reason()
        if reason is not None:
            raise JobStopped(reason.value)

    def _report_throttled(self) -> None:
        now = time.monotonic()
        if now - self._last_write >= self._interval:
            self._channel.progress(self._latest)
            self._last_write = now

    def final(self) -> None:
        if self._latest is not None:
            self._channel.progress({**self._latest, "fraction": 1.0})


class SequenceProgressReporter(ProgressReporter):
    """register_sequence's progress callback: the same stop check and throttling, progress counted in frames."""

    def __call__(self, p: solver.SequenceProgress) -> None:
        self._check_stop()
        # "urshape" and "first" report before any frame is tracked, "track" after frame p.frame's fit; "refine",
        # "stretch", "retrack", "fuse" and "finalize" once all are
        done = (0 if p.stage in ("urshape", "first") else int(p.frame) + 1 if p.stage == "track"
                else int(p.num_frames))
        self._latest = {
            "stage": p.stage, "stage_name": p.stage_name, "num_frames": int(p.num_frames), "frames_done": done,
            "refine_pass": int(p.frame) if p.stage == "refine" else None,
            "iteration": int(p.iteration), "energy": export.json_safe(float(p.energy)),
            "fraction": float(min(max(p.fraction, 0.0), 1.0)),
        }
        self._report_throttled()
