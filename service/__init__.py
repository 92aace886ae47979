"""deformreg's web service: FastAPI app, job store, process-pool runner, exports and the CLI.

    app.py          create_app(settings): the ASGI app; its lifespan owns the store, the parser pool, the runner
    settings.py     Settings: DEFORMREG_* environment variables
    routes/         one router per resource: health, geometries, jobs (and results); files: geometry GLB and
                    preview.png; docs: /docs and /redoc offline; viewer: /viewer/jobs/{id}; assets: gzip
    deps.py         Annotated dependencies (services, API key -> owner, valid ids of the caller's own rows)
    schemas.py      request and response bodies; validation.py: checks against stored geometries
    problems.py     every error as application/problem+json; body_limit.py: cap on JSON bodies
    uploads.py      streaming multipart receiver (limit, hostile names)
    ingest.py       parse + validate an upload (runs in parser_pool.py's child process), store as .npz;
                    precheck.py: refuse allocation bombs by their headers before any parser runs
    records.py      JobStatus and the rows; store.py: SQLite (WAL) store; layout.py: paths in the data dir
    runner.py       dispatcher: claims jobs, hands them to the executor, timeouts, crash recovery, graceful stop,
                    retention sweep; results.py: writes returned result files; metrics.py: Prometheus text;
                    logs.py: text/JSON log lines
    executors/      where jobs run (DEFORMREG_EXECUTOR): local.py, one single-process pool per slot;
                    dask_cluster.py, a Dask distributed scheduler; base.py: the interface and the job channel
    storage_errors.py  disk full -> 507, unwritable data directory -> 503
    worker.py       run_job(spec, channel): the job function, inputs by value, result files returned as bytes;
                    processes.py: start method, watchdog, kills
    export.py       result.glb / result.json writers; atomic.py: temp file, fsync, rename
    preview.py      preview.png: a numpy rasterizer coloured by residual, and a PNG writer
    static/viewer/  the built result viewer (source in viewer/, `npm ci && npm run build`)
    cli.py          the deformreg command; client.py: the typed HTTP client (errors from problem+json)
    demo.py         the built-in demo problem; terminal.py: the progress line
"""
