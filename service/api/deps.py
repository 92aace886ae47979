"""FastAPI dependencies as Annotated aliases, so routes read as plain signatures.

The app's lifespan puts its `Services` on `app.state.services`; nothing here is global.
"""
from __future__ import annotations

import asyncio
import hmac
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Path, Request, Security
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from ..files.layout import DataLayout, is_id
from ..files.parser_pool import ParserPool
from ..jobs.records import GeometryRecord, JobRecord
from ..jobs.runner import Runner
from ..jobs.store import JobStore
from ..settings import Settings, hash_api_key
from .problems import ProblemError, not_found


@dataclass(frozen=True)
class Services:
    """What the lifespan built: one of each per app."""

    settings: Settings
    layout: DataLayout
    store: JobStore
    runner: Runner
    parser: ParserPool
    api_key_hashes: tuple[str, ...]


def get_services(request: Request) -> Services:
    return request.app.state.services


ServicesDep = Annotated[Services, Depends(get_services)]

_api_key_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="An API key (or use Bearer).")
_bearer = HTTPBearer(auto_error=False, description="An API key as a bearer token.")


OPEN_OWNER = ""
"""The owner of everything when the service runs without API keys."""


async def require_api_key(
    services: ServicesDep,
    header_key: Annotated[str | None, Security(_api_key_header)] = None,
    bearer: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)] = None,
) -> str:
    """The caller's owner id: the SHA-256 of its key (OPEN_OWNER when no keys are configured).

    The key's hash must match one of the configured hashes, compared in constant time.
    """
    if not services.api_key_hashes:
        return OPEN_OWNER
    given = header_key or (bearer.credentials if bearer else None)
    if given:
        digest = hash_api_key(given)
        ok = False
        for expected in services.api_key_hashes:  # compare against all, in constant time each
            ok |= hmac.compare_digest(digest, expected)
        if ok:
            return digest
    raise ProblemError(401, "a valid API key is required (header X-API-Key, or Authorization: Bearer)",
                       headers={"WWW-Authenticate": "Bearer"})


OwnerDep = Annotated[str, Depends(require_api_key)]
"""Who is calling: rows of another owner are answered as if they did not exist (404)."""


async def _job_of_kind(kind: str, job_id: str, services: Services, owner: str) -> JobRecord:
    job = await asyncio.to_thread(services.store.get_job, job_id, owner=owner, kind=kind) if is_id(job_id) else None
    if job is None:
        raise not_found("job" if kind == "registration" else "sequence job", job_id)
    return job


async def valid_job(job_id: Annotated[str, Path(description="A job id.")], services: ServicesDep,
                    owner: OwnerDep) -> JobRecord:
    return await _job_of_kind("registration", job_id, services, owner)


async def valid_sequence_job(job_id: Annotated[str, Path(description="A sequence job id.")], services: ServicesDep,
                             owner: OwnerDep) -> JobRecord:
    return await _job_of_kind("sequence", job_id, services, owner)


async def valid_geometry(geometry_id: Annotated[str, Path(description="A geometry id.")],
                         services: ServicesDep, owner: OwnerDep) -> GeometryRecord:
    geom = await asyncio.to_thread(services.store.get_geometry, geometry_id, owner=owner) \
        if is_id(geometry_id) else None
    if geom is None:
        raise not_found("geometry", geometry_id)
    return geom


JobDep = Annotated[JobRecord, Depends(valid_job)]
SequenceJobDep = Annotated[JobRecord, Depends(valid_sequence_job)]
GeometryDep = Annotated[GeometryRecord, Depends(valid_geometry)]
