"""deformreg's web service: the HTTP API, the jobs behind it, file intake, result exports and the CLI.

    api/            the FastAPI app: create_app, dependencies, error bodies, request and response schemas,
                    one router per resource (routes/)
    jobs/           a job's life: the SQLite store and its rows, the runner (dispatcher), the job function,
                    result files, where jobs run (executors/)
    files/          the data directory: its paths, uploads, parsing and validation in child processes,
                    allocation-bomb checks, atomic writes, storage failures
    exports/        what results are written as: GLB and JSON, the animated GLB, preview.png
    cli/            the deformreg command, its sequence commands, the progress line, the built-in demo
    static/viewer/  the built result viewer (source in viewer/, `npm ci && npm run build`)
    settings.py     Settings: DEFORMREG_* environment variables
    client.py       the typed HTTP client (errors from problem+json)
    processes.py    how child processes start (forkserver or spawn), their watchdog, kills
    metrics.py      Prometheus text; logs.py: text/JSON log lines
"""
