"""Operations, never behind an API key: /healthz (live), /readyz (ready for work), /metrics (Prometheus text)."""
from __future__ import annotations

import asyncio
import os
import tempfile

from fastapi import APIRouter
from fastapi.responses import PlainTextResponse

from ... import metrics
from ...jobs.records import JobStatus
from ..deps import ServicesDep
from ..problems import ProblemError
from ..schemas import Health, Problem, Ready

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="Liveness: the process answers")
async def healthz(services: ServicesDep) -> Health:
    counts = await asyncio.to_thread(services.store.counts)
    return Health(status="ok", workers=services.runner.num_workers, busy_workers=services.runner.busy_workers,
                  jobs=counts)


def _probe_storage(services) -> None:
    """Read the store and write a scratch file in the data directory; raises on failure."""
    services.store.ping()
    with tempfile.NamedTemporaryFile(dir=services.layout.tmp_dir, prefix=".ready-") as fh:
        fh.write(b"ok")
        fh.flush()
        os.fsync(fh.fileno())


@router.get("/readyz", response_model=Ready, summary="Readiness: the store answers, the data directory "
            "takes writes and the executor can take jobs (every solver process, or the Dask scheduler)",
            responses={503: {"model": Problem, "content": {"application/problem+json": {}}}})
async def readyz(services: ServicesDep) -> Ready:
    try:
        await asyncio.to_thread(_probe_storage, services)
    except Exception as exc:  # any failure of the probe means "not ready"; the reason is in the detail
        raise ProblemError(503, f"the store or the data directory is not usable ({type(exc).__name__}: {exc})",
                           title="Not ready", headers={"Retry-After": "5"}) from None
    if not services.runner.ready or not services.parser.ready:
        raise ProblemError(503, "the job runner or the upload parser is not running (starting or stopping)",
                           title="Not ready", headers={"Retry-After": "5"})
    return Ready(status="ready")


@router.get("/metrics", response_class=PlainTextResponse, summary="Prometheus metrics (text format 0.0.4)",
            responses={200: {"content": {"text/plain": {}}}})
async def prometheus_metrics(services: ServicesDep) -> PlainTextResponse:
    counts = await asyncio.to_thread(services.store.counts)
    by_state = {s.value: counts.get(s.value, 0) for s in JobStatus}
    runner = services.runner
    lines = [
        *metrics.gauge("deformreg_jobs", "Jobs in the store, by state.", by_state, "state"),
        *metrics.gauge("deformreg_queue_length", "Jobs waiting for a worker.", by_state[JobStatus.QUEUED.value]),
        *metrics.gauge("deformreg_workers", "Solver slots.", runner.num_workers),
        *metrics.gauge("deformreg_busy_workers", "Solver slots running a job.", runner.busy_workers),
        *runner.durations.render("deformreg_job_duration_seconds", "status",
                                 "Seconds from start to outcome of the jobs this process ran, by outcome."),
    ]
    return PlainTextResponse("\n".join(lines) + "\n", media_type=metrics.CONTENT_TYPE)
