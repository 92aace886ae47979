"""Service settings, read from `DEFORMREG_*` environment variables (pydantic-settings).

Nothing is read at import time: build a `Settings()` where it is needed (the app factory, the CLI).
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


def _default_workers() -> int:
    return max(1, os.cpu_count() or 1)


def hash_api_key(key: str) -> str:
    """SHA-256 hex digest of an API key; only digests are kept in memory and compared."""
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


class Settings(BaseSettings):
    """Every knob of the service, each with a default that runs on a laptop."""

    model_config = SettingsConfigDict(env_prefix="DEFORMREG_", extra="ignore")

    data_dir: Path = Field(Path("data"), description="Holds jobs.sqlite3, uploaded geometry and results.")
    workers: int = Field(default_factory=_default_workers, ge=1, le=256,
                         description="Solver processes running jobs at the same time (default: core count).")
    max_upload_bytes: int = Field(256 * 1024 * 1024, ge=1, description="Largest accepted upload, in bytes.")
    max_request_bytes: int = Field(16 * 1024 * 1024, ge=1024,
                                   description="Largest accepted JSON request body (uploads have their own limit).")
    max_vertices: int = Field(2_000_000, ge=4, description="Most vertices (or points) an uploaded geometry may have.")
    max_landmarks: int = Field(10_000, ge=0, description="Most landmark pairs in one job.")
    max_frames: int = Field(500, ge=1, description="Most frames in one sequence job.")
    max_sequence_values: int = Field(20_000_000, ge=1, description=(
        "Most template vertices x frames in one sequence job (bounds the result's size: about 12 bytes in the "
        "GLB and 150 in the JSON per value; the solver process building the JSON holds about 300-500 bytes per "
        "value)."))
    max_sequence_input_vertices: int = Field(20_000_000, ge=4, description=(
        "Most vertices of a sequence job's template plus its frames (a frame listed twice counts twice: the solver "
        "prepares each listed frame): what its solver process holds."))
    max_queued_jobs: int = Field(1000, ge=1, description="Queued jobs beyond which new submissions get 503.")
    job_timeout_s: float = Field(3600.0, gt=0, description="A running job is stopped after this many seconds.")
    kill_grace_s: float = Field(10.0, ge=0,
                                description="After a timeout or a cancel, seconds to wait for the solver to "
                                            "stop at its next iteration before its process is killed.")
    max_attempts: int = Field(2, ge=1, le=10,
                              description="Runs a job gets when its worker process dies (1 = no retry).")
    result_ttl_s: float = Field(7 * 24 * 3600.0, ge=0,
                                description="Results of finished jobs are deleted after this many seconds (0 = keep).")
    api_keys: list[str] = Field(default_factory=list,
                                description='JSON list of accepted API keys, e.g. ["k1","k2"]; empty = open.')
    operator_key: str = Field("", description=(
        "With API_KEYS set: the key (as X-API-Key or Bearer) that shows the service-wide counts, aggregates over "
        "all API keys: /metrics (401 without it) and the slots and job counts of /healthz (status only without "
        "it). Without API_KEYS both are open (every caller sees every job then). Empty: nobody sees them."))
    retry_after_s: int = Field(1, ge=1, description="Retry-After sent while a job is queued or running.")
    progress_interval_s: float = Field(0.2, ge=0, description="Shortest interval between progress writes of a job.")
    body_timeout_s: float = Field(30.0, ge=0, description=(
        "Seconds a request body (an upload's included) may go without a byte arriving; then the request is "
        "answered 408 and its connection closed (an upload's temp file goes with it). 0 = no limit."))
    max_concurrent_uploads: int = Field(32, ge=1, description=(
        "Uploads being received or parsed at the same time, in all; beyond: 503 with Retry-After."))
    max_concurrent_uploads_per_key: int = Field(8, ge=1, description=(
        "Uploads being received or parsed at the same time under one API key; beyond: 429 with Retry-After "
        "(no such cap when the service runs without API keys: MAX_CONCURRENT_UPLOADS alone applies)."))
    parse_workers: int = Field(1, ge=1, le=64, description=(
        "Processes that parse and validate uploads and render previews, one file each at a time. A process that "
        "dies takes down only the file it was on; that file is run again alone on a fresh process and refused "
        "(422) only when it takes that one down too (503 with Retry-After when both ends were a SIGKILL)."))
    parse_express_bytes: int = Field(1024 * 1024, ge=0, description=(
        "Uploads of at most this many bytes may also parse in one more process of their own, so a small upload "
        "never waits behind a large one; 0 = no such process."))
    parse_timeout_s: float = Field(300.0, ge=0, description=(
        "Seconds one upload may take to parse (or one preview to render) before its process is killed and the "
        "file refused (422; a preview gets 503); 0 = no limit."))
    max_active_jobs_per_key: int = Field(100, ge=1, description="Queued plus running jobs one API key may have "
                                                                 "(beyond: 429).")
    max_stored_bytes_per_key: int = Field(10 * 1024**3, ge=1, description="Bytes of uploads and results one API "
                                                                          "key may keep stored (beyond: 507).")
    solver_blas_threads: int = Field(1, ge=0, le=256, description=(
        "BLAS/OpenMP threads in each solver and parser process (OPENBLAS_NUM_THREADS, OMP_NUM_THREADS, "
        "MKL_NUM_THREADS); every worker is its own process, so 1 avoids oversubscribing the cores; 0 keeps the "
        "library's default."))
    sequence_threads: int = Field(0, ge=0, le=64, description=(
        "Cores one sequence job may keep busy inside its solver process (frames side by side, a tracking step "
        "split in two, frames prepared ahead; the results are the same for any value). 0: the solver's default, "
        "up to 4 by the machine's cores. Set it to max(1, cores // WORKERS) on a machine with many workers per "
        "core; with a Dask executor it applies on every Dask worker, whatever its cores. BLAS threads: "
        "SOLVER_BLAS_THREADS."))
    worker_memory_mb: int = Field(0, ge=0, description="Address-space cap (RLIMIT_AS) of every solver and parser "
                                                       "process, in MiB; a job over it fails (0 = no cap).")
    stale_file_s: float = Field(3600.0, gt=0, description=(
        "Files a crash left in the data directory (a geometry or result file no row refers to, a temp file of a "
        "write or an upload) are deleted at startup, and every 5 minutes once they are this many seconds old: "
        "longer than any upload takes to arrive and parse. Until then an upload's temp file counts against its "
        "key's storage quota."))
    shutdown_grace_s: float = Field(0.0, ge=0, description=(
        "On SIGTERM no job is claimed any more; running jobs and open connections (a stalled upload's included) "
        "get this many seconds, counted from the signal (connections at least 1 s); then the connections are "
        "closed and the jobs still running are queued again (not counted as an attempt). A supervisor's stop "
        "timeout (Docker's stop_grace_period) should be this plus about 5 s."))
    executor: str = Field("local", description="Where jobs run: `local` (WORKERS solver processes on this machine) "
                                               "or `dask://HOST:PORT` (a Dask distributed scheduler; needs the "
                                               "`dask` extra; the cluster's worker threads are the slots).")
    dask_connect_timeout_s: float = Field(10.0, gt=0, description="With a Dask executor: seconds one attempt to "
                                                                  "reach the scheduler may take (retried until "
                                                                  "it answers; /readyz is 503 meanwhile).")
    log_format: Literal["text", "json"] = Field("text", description="Service log lines: text, or one JSON "
                                                                    "object per line (with job_id where known).")

    @field_validator("api_keys")
    @classmethod
    def _no_empty_keys(cls, keys: list[str]) -> list[str]:
        if any(not k for k in keys):
            raise ValueError("API keys must not be empty strings")
        return keys

    @field_validator("executor")
    @classmethod
    def _known_executor(cls, value: str) -> str:
        value = value.strip()
        if value == "local":
            return value
        scheme, sep, rest = value.partition("://")
        host, colon, port = rest.rpartition(":")
        if scheme != "dask" or not sep or not colon or not host or "/" in rest or not port.isdigit() \
                or not 0 < int(port) < 65536:
            raise ValueError(f"expected `local` or `dask://HOST:PORT`, got {value!r}")
        return value

    @property
    def sequence_threads_per_job(self) -> int | None:
        """The thread budget of a sequence job (None: the solver's default)."""
        return self.sequence_threads or None

    @property
    def dask_scheduler_address(self) -> str | None:
        """The scheduler's address as Dask spells it (tcp://HOST:PORT), or None for the local executor."""
        if self.executor == "local":
            return None
        return "tcp://" + self.executor.removeprefix("dask://")

    @property
    def api_key_hashes(self) -> tuple[str, ...]:
        return tuple(hash_api_key(k) for k in self.api_keys)
