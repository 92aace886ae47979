"""The app factory. `create_app(settings)` builds the FastAPI app; its lifespan opens the data
directory, the store, the upload parser pool and the runner, and closes them in reverse order.

    uvicorn --factory service.api.app:create_app      (settings from DEFORMREG_* variables)
"""
from __future__ import annotations

import asyncio
import logging
import shutil
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from importlib.metadata import PackageNotFoundError, version

from fastapi import Depends, FastAPI

from ..files.layout import DataLayout
from ..files.parser_pool import ParserPool
from ..jobs.runner import Runner
from ..jobs.store import JobStore
from ..processes import start_forkserver
from ..settings import Settings
from . import problems
from .body_limit import BodyLimitMiddleware
from .deps import Services, require_api_key
from .routes import docs, files, geometries, health, home, jobs, sequences, viewer

log = logging.getLogger("deformreg")

DESCRIPTION = """Non-rigid 3D registration as a service.

Upload the source and the target (`POST /v1/geometries`), submit a job (`POST /v1/jobs`), poll it
(`GET /v1/jobs/{id}`), then download `result.glb` (the deformed source, same vertices in the same order)
and `result.json` (vertices, correspondences, metrics). Errors are `application/problem+json`.

A whole animation: upload its frames, submit `POST /v1/sequence-jobs` (a template, or none, and the
frame ids in time order), poll `GET /v1/sequence-jobs/{id}` (progress counts frames), then download
`result.glb` (the template with a morph target per frame and an animation) and `result.json`.

See a result in the browser at `/viewer/jobs/{id}` (source, target, deformed result, residual heat map,
metrics; an API key is typed into the page), or as a picture at `GET /v1/jobs/{id}/preview.png`.
"""


def _version() -> str:
    try:
        return version("deformreg")
    except PackageNotFoundError:
        return "0.0.0"


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings if settings is not None else Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        layout = DataLayout(settings.data_dir.resolve())
        layout.create()
        shutil.rmtree(layout.tmp_dir, ignore_errors=True)  # half-received uploads of an earlier run
        layout.tmp_dir.mkdir()
        store = JobStore(layout.db_path)
        await asyncio.to_thread(start_forkserver, settings.solver_blas_threads)
        parser = ParserPool(settings.parse_workers, memory_mb=settings.worker_memory_mb,
                            timeout_s=settings.parse_timeout_s, express_bytes=settings.parse_express_bytes)
        parser.start()
        runner = Runner(store, layout, settings)
        await runner.start()
        app.state.stop_taking_jobs = runner.stop_taking_jobs  # at SIGTERM (serving.run_server)
        app.state.services = Services(settings=settings, layout=layout, store=store, runner=runner,
                                      parser=parser, api_key_hashes=settings.api_key_hashes)
        log.info("data in %s, %d workers", layout.root, settings.workers)
        try:
            yield
        finally:
            await runner.stop(grace_s=settings.shutdown_grace_s)
            await asyncio.to_thread(parser.stop)
            # nothing writes any more: the temp files left now are of uploads the shutdown cut off (uvicorn cancels
            # a connection still open at the end of the grace, and the loop can end before its own cleanup runs)
            try:
                await runner.remove_orphans(0.0)
            except Exception as exc:  # a failing disk or store: the next start's sweep takes them
                log.warning("leftover files not deleted at shutdown: %s", exc)
            store.close()

    app = FastAPI(title="deformreg", version=_version(), description=DESCRIPTION, lifespan=lifespan,
                  docs_url=None, redoc_url=None)  # docs.install serves both without a CDN
    problems.install(app)
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_request_bytes,
                       body_timeout_s=settings.body_timeout_s, max_uploads=settings.max_concurrent_uploads,
                       max_uploads_per_key=settings.max_concurrent_uploads_per_key if settings.api_keys else 0)
    app.include_router(health.router)
    secured = [Depends(require_api_key)]
    app.include_router(geometries.router, prefix="/v1", dependencies=secured)
    app.include_router(jobs.router, prefix="/v1", dependencies=secured)
    app.include_router(sequences.router, prefix="/v1", dependencies=secured)
    app.include_router(files.geometry_router, prefix="/v1", dependencies=secured)
    app.include_router(files.job_router, prefix="/v1", dependencies=secured)
    docs.install(app)
    viewer.install(app)
    home.install(app)
    return app
