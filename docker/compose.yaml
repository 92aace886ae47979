# Run from the repository root:  docker compose -f docker/compose.yaml up --build
# Results, uploads and the job database live in the named volume `deformreg-data`,
# so jobs and results survive `docker compose down` / `up` (use `down -v` to drop them).
services:
  deformreg:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: deformreg:latest
    ports:
      - "${DEFORMREG_PORT:-8000}:8000"
    environment:
      DEFORMREG_DATA_DIR: /data
      DEFORMREG_WORKERS: "${DEFORMREG_WORKERS:-2}"
      DEFORMREG_API_KEYS: "${DEFORMREG_API_KEYS:-[]}"
      DEFORMREG_MAX_UPLOAD_BYTES: "${DEFORMREG_MAX_UPLOAD_BYTES:-268435456}"
      DEFORMREG_JOB_TIMEOUT_S: "${DEFORMREG_JOB_TIMEOUT_S:-3600}"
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

volumes:
  deformreg-data:
