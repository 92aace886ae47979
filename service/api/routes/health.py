"""Operations: /healthz (live), /readyz (ready for work), /metrics (Prometheus text).

What they show without credentials: /healthz and /readyz their status, nothing more. The counts (solver
slots, busy slots, jobs by state) are aggregates over every API key, never one key's, and are shown by
/healthz and /metrics to the operator: any caller when the service runs without API keys (every caller
sees every job then anyway), else a request carrying DEFORMREG_OPERATOR_KEY (X-API-Key, or Authorization:
Bearer); /metrics answers 401 to anyone else, so a tenant's key does not show the other tenants' counts.
"""
from __future__ import annotations

import asyncio
import hmac
import os
import tempfile

from fastapi import APIRouter, Request
from fastapi.responses import PlainTextResponse

from ... import metrics
from ...jobs.records import JobStatus
from ..deps import ServicesDep
from ..problems import ProblemError
from ..schemas import Health, Problem, Ready

router = APIRouter(tags=["health"])


def _is_operator(request: Request, services) -> bool:
    """The caller may see the service-wide counts (see the module's docstring)."""
    if not services.api_key_hashes:
        return True
    expected = services.settings.operator_key
    if not expected:
        return False
    given = request.headers.get("x-api-key")
    auth = request.headers.get("authorization", "")
    if given is None and auth[:7].lower() == "bearer ":
        given = auth[7:].strip()
    return given is not None and hmac.compare_digest(given.encode(), expected.encode())


@router.get("/healthz", response_model=Health, response_model_exclude_none=True,
            summary="Liveness: the process answers",
            description="`status` for anyone; the solver slots and the job counts (all API keys together) for the "
                        "operator only: any caller without API keys configured, else a request with the operator "
                        "key (DEFORMREG_OPERATOR_KEY, as X-API-Key or Bearer).")
async def healthz(request: Request, services: ServicesDep) -> Health:
    if not _is_operator(request, services):
        return Health(status="ok")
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
            description="Aggregates over all API keys (jobs by state, slots, job durations), never per key. Open "
                        "when the service runs without API keys; else only with the operator key "
                        "(DEFORMREG_OPERATOR_KEY, as X-API-Key or Bearer), 401 otherwise.",
            responses={200: {"content": {"text/plain": {}}},
                       401: {"description": "Without the operator key (while API keys are configured)",
                             "content": {"application/problem+json": {
                                 "schema": {"$ref": "#/components/schemas/Problem"}}}}})
async def prometheus_metrics(request: Request, services: ServicesDep) -> PlainTextResponse:
    if not _is_operator(request, services):
        raise ProblemError(401, "the metrics need the operator key (DEFORMREG_OPERATOR_KEY) as X-API-Key or "
                                "Authorization: Bearer", title="Operator key required",
                           headers={"WWW-Authenticate": "Bearer"})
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
