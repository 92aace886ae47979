# deformreg's service: the same two commands as the README, `pip install .` (with the `dask` extra, so
# the one image also runs the Dask scheduler and workers of compose.yaml's `dask` profile) then
# `deformreg serve --host 0.0.0.0`, with the data directory on a volume.
#
#   docker compose -f docker/compose.yaml up --build        (from the repository root)
#   docker build -f docker/Dockerfile -t deformreg .        (the context is the repository root)
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    DEFORMREG_DATA_DIR=/data

WORKDIR /src
COPY . .
RUN pip install ".[dask]"

RUN useradd --create-home --uid 1000 deformreg \
    && mkdir -p /data \
    && chown deformreg:deformreg /data
USER deformreg
WORKDIR /home/deformreg
VOLUME ["/data"]
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"]

CMD ["deformreg", "serve", "--host", "0.0.0.0"]
