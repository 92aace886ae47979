# Run from the repository root:  docker compose -f docker/compose.yaml up --build
# Results, uploads and the job database live in the named volume `deformreg-data`,
# so jobs and results survive `docker compose down` / `up` (use `down -v` to drop them).
#
# On a Dask cluster instead of local solver processes (profile `dask`, one image for all of it):
#   DASK_WORKERS=4 docker compose -f docker/compose.yaml --profile dask up --build deformreg-dask
# starts a Dask scheduler, DASK_WORKERS workers (one job at a time each) and the API on port
# ${DEFORMREG_DASK_PORT:-8001} with DEFORMREG_EXECUTOR=dask://scheduler:8786 and its own data volume.
# More workers later: docker compose -f docker/compose.yaml --profile dask up -d --scale worker=8
x-deformreg-image: &deformreg-image   # every service runs the one image (built once, from the cache after)
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: deformreg:latest

services:
  deformreg:
    <<: *deformreg-image
    ports:
      - "${DEFORMREG_PORT:-8000}:8000"
    environment:
      DEFORMREG_DATA_DIR: /data
      DEFORMREG_WORKERS: "${DEFORMREG_WORKERS:-2}"
      DEFORMREG_API_KEYS: "${DEFORMREG_API_KEYS:-[]}"
      DEFORMREG_OPERATOR_KEY: "${DEFORMREG_OPERATOR_KEY:-}"   # with API keys: the key of /metrics and /healthz's counts
      DEFORMREG_MAX_UPLOAD_BYTES: "${DEFORMREG_MAX_UPLOAD_BYTES:-268435456}"
      DEFORMREG_JOB_TIMEOUT_S: "${DEFORMREG_JOB_TIMEOUT_S:-3600}"
      # on `docker compose stop`: running jobs and open requests get 20 s, then jobs are queued again;
      # stop_grace_period (30 s) leaves the rest of the shutdown time before Docker's SIGKILL
      DEFORMREG_SHUTDOWN_GRACE_S: "${DEFORMREG_SHUTDOWN_GRACE_S:-20}"
    volumes:
      - deformreg-data:/data
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"]
      interval: 30s
      timeout: 5s
      start_period: 30s
      retries: 3
    restart: unless-stopped
    stop_grace_period: 30s

  # --- profile dask: the scheduler, its workers and an API that sends its jobs to them
  scheduler:
    <<: *deformreg-image
    profiles: ["dask"]
    command: ["dask", "scheduler", "--port", "8786", "--no-dashboard"]
    environment:
      # a worker lost mid-job fails the task at once; the API retries it under DEFORMREG_MAX_ATTEMPTS
      DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES: "0"
    restart: unless-stopped

  worker:
    <<: *deformreg-image
    profiles: ["dask"]
    command: ["dask", "worker", "tcp://scheduler:8786", "--nthreads", "1", "--nworkers", "1"]
    deploy:
      replicas: ${DASK_WORKERS:-2}
    depends_on:
      - scheduler
    restart: unless-stopped

  deformreg-dask:
    <<: *deformreg-image
    profiles: ["dask"]
    ports:
      - "${DEFORMREG_DASK_PORT:-8001}:8000"
    environment:
      DEFORMREG_DATA_DIR: /data
      DEFORMREG_EXECUTOR: dask://scheduler:8786
      DEFORMREG_API_KEYS: "${DEFORMREG_API_KEYS:-[]}"
      DEFORMREG_OPERATOR_KEY: "${DEFORMREG_OPERATOR_KEY:-}"   # with API keys: the key of /metrics and /healthz's counts
      DEFORMREG_MAX_UPLOAD_BYTES: "${DEFORMREG_MAX_UPLOAD_BYTES:-268435456}"
      DEFORMREG_JOB_TIMEOUT_S: "${DEFORMREG_JOB_TIMEOUT_S:-3600}"
      DEFORMREG_SHUTDOWN_GRACE_S: "${DEFORMREG_SHUTDOWN_GRACE_S:-20}"
    volumes:
      - deformreg-dask-data:/data
    depends_on:
      - scheduler
      - worker
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"]
      interval: 30s
      timeout: 5s
      start_period: 30s
      retries: 3
    restart: unless-stopped
    stop_grace_period: 30s

volumes:
  deformreg-data:
  deformreg-dask-data:
