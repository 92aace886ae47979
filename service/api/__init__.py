"""The HTTP API: the FastAPI app and what its routes share.

    app.py           create_app(settings): the ASGI app; its lifespan owns the store, the parser pool, the runner
    deps.py          Annotated dependencies (services, API key -> owner, valid ids of the caller's own rows)
    schemas.py       request and response bodies (pydantic)
    validation.py    checks of a job request against the stored geometries
    job_requests.py  what every job kind's routes share: submit under the limits, list a page, cancel
    downloads.py     a finished job's result files: 409/410 before there are any, streamed with an ETag
    assets.py        large static scripts (viewer, Swagger UI, ReDoc), gzip-compressed once
    problems.py      every error as application/problem+json
    body_limit.py    request bodies: the cap on JSON bodies, the idle timeout (408), the cap on uploads in flight
    serving.py       `deformreg serve` under uvicorn: SIGTERM stops dispatching at once, SHUTDOWN_GRACE_S for the rest
    openapi_spec.py  the OpenAPI document as committed in openapi/openapi.json
    routes/          one router per resource; no route module imports another
"""
