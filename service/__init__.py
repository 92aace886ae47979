"""deformreg's web service: FastAPI app, job store, process-pool runner, exports and the CLI.

    create_app(settings)  service.app        the ASGI app; its lifespan owns the store and the runner
    Settings              service.settings   DEFORMREG_* environment variables
    JobStore              service.store      SQLite (WAL) rows for geometries and jobs
    Runner                service.runner     dispatcher + process pool, timeouts, crash recovery
    run_job               service.worker     what runs in a child process
    write_glb / write_result_json  service.export
"""
