"""A finished job's result files, written into the data directory by the service (whatever ran the job).

The job function returns the files as bytes (service.jobs.worker.JobOutput.files); here each one is written
atomically (temp file, fsync, rename: see service.files.atomic) to DATA_DIR/jobs/<id>/, named by kind
(service.files.layout.RESULT_FILES).
"""
from __future__ import annotations

from pathlib import Path

from ..files.atomic import atomic_write_bytes
from ..files.layout import DataLayout


def write_results(layout: DataLayout, job_id: str, files: dict[str, bytes]) -> tuple[dict[str, str], int]:
    """Write every file; returns (SHA-256 ETag by kind, total bytes). Blocking: call from a thread."""
    remove_stale_temp_files(layout.job_dir(job_id))
    etags = {kind: atomic_write_bytes(layout.result_path(job_id, kind), data) for kind, data in files.items()}
    return etags, sum(len(data) for data in files.values())


def remove_stale_temp_files(job_dir: Path) -> None:
    """Temp files of an earlier write of this job's results that died midway (see service.files.atomic)."""
    if job_dir.is_dir():
        for stale in job_dir.glob(".result.*.tmp"):
            stale.unlink(missing_ok=True)
