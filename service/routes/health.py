"""GET /healthz: liveness and a glance at the queue; never needs an API key."""
from __future__ import annotations

import asyncio

from fastapi import APIRouter

from ..deps import ServicesDep
from ..schemas import Health

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health)
async def healthz(services: ServicesDep) -> Health:
    counts = await asyncio.to_thread(services.store.counts)
    return Health(status="ok", workers=services.runner.num_workers, busy_workers=services.runner.busy_workers,
                  jobs=counts)
