"""One router per resource.

    health.py      /healthz, /readyz, /metrics (no API key)
    geometries.py  /v1/geometries: upload, inspect, delete
    jobs.py        /v1/jobs: registration jobs and their results
    sequences.py   /v1/sequence-jobs: sequence jobs and their results
    files.py       a geometry as GLB, a job's preview.png
    docs.py        /docs and /redoc, their assets served offline
    viewer.py      /viewer/jobs/{id} and /viewer/sequence-jobs/{id}: the result viewer
"""
