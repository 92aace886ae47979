"""Jobs: stored, dispatched, run and their results written.

    records.py   JobStatus, StopReason and the rows (frozen dataclasses)
    store.py     JobStore: the SQLite (WAL) store of geometries and jobs
    runner.py    the dispatcher: claims jobs, hands them to the executor, timeouts, crash recovery, graceful stop,
                 retention sweep
    worker.py    run_job(spec, channel): the job function, inputs by value, result files returned as bytes
    results.py   writes a finished job's returned result files into the data directory
    executors/   where jobs run (DEFORMREG_EXECUTOR): local solver processes or a Dask cluster
"""
