"""docker/: there is no Docker engine here, so check what the image would run, and run it without Docker.

The Dockerfile must install with `pip install .` (plus the dask extra) and start `deformreg serve --host 0.0.0.0`
(the README's commands); its health check command is run against a real server. compose.yaml's `dask` profile
(a scheduler, N workers and an API with DEFORMREG_EXECUTOR=dask://scheduler:8786, one image) is checked, and
its three commands are run here with the compose environment, the service names mapped to 127.0.0.1.
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from .helpers import FAST, child_env, free_port, submit, upload_pair, wait_for

REPO = Path(__file__).resolve().parents[2]
SCHEDULER = "scheduler:8786"
"""How the dask profile's services reach the scheduler (service name and port)."""


def _instructions() -> list[tuple[str, str]]:
    text = (REPO / "docker" / "Dockerfile").read_text()
    text = re.sub(r"\\\n", " ", text)
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def _healthcheck_argv() -> list[str]:
    rest = next(r for w, r in _instructions() if w == "HEALTHCHECK")
    return json.loads(rest[rest.index("CMD") + 3:].strip())


def test_dockerfile_runs_the_readme_commands():
    instr = _instructions()
    assert ("RUN", 'pip install ".[dask]"') in instr
    cmd = json.loads(next(r for w, r in instr if w == "CMD"))
    assert cmd == ["deformreg", "serve", "--host", "0.0.0.0"]
    env = " ".join(r for w, r in instr if w == "ENV")
    assert "DEFORMREG_DATA_DIR=/data" in env
    assert ("VOLUME", '["/data"]') in instr
    compose = (REPO / "docker" / "compose.yaml").read_text()
    assert "deformreg-data:/data" in compose and "dockerfile: docker/Dockerfile" in compose
    assert json.dumps(_healthcheck_argv()).replace(" ", "") in compose.replace(" ", "").replace("\"CMD\",", "")


def test_healthcheck_command_against_the_server(shared_server):
    argv = _healthcheck_argv()
    assert argv[0] == "python"
    code = argv[-1].replace("127.0.0.1:8000", f"127.0.0.1:{shared_server.port}")
    ok = subprocess.run([sys.executable, *argv[1:-1], code], timeout=30)
    assert ok.returncode == 0
    dead = subprocess.run([sys.executable, *argv[1:-1], argv[-1].replace("127.0.0.1:8000", "127.0.0.1:9")],
                          capture_output=True, timeout=30)
    assert dead.returncode != 0


def _compose() -> dict:
    if os.environ.get("CI") != "true":
        pytest.importorskip("distributed", reason="the dask profile needs the dask extra (pip install -e '.[dask]')")
    import yaml  # a dependency of dask

    return yaml.safe_load((REPO / "docker" / "compose.yaml").read_text())


def _default(value: str) -> str:
    """The default of a compose `${NAME:-default}` (or the value itself)."""
    match = re.fullmatch(r"\$\{\w+:-([^}]*)\}", str(value))
    return match.group(1) if match else str(value)


def test_compose_dask_profile_is_one_image_with_a_scheduler_workers_and_the_api():
    services = _compose()["services"]
    profile = {name for name, svc in services.items() if "dask" in svc.get("profiles", [])}
    assert profile == {"scheduler", "worker", "deformreg-dask"}
    assert "profiles" not in services["deformreg"]  # `docker compose up` alone is unchanged
    for svc in services.values():
        assert svc["image"] == "deformreg:latest" and svc["build"]["dockerfile"] == "docker/Dockerfile"
    assert services["scheduler"]["command"][:2] == ["dask", "scheduler"]
    assert services["scheduler"]["command"][services["scheduler"]["command"].index("--port") + 1] == "8786"
    assert services["scheduler"]["environment"]["DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES"] == "0"
    worker = services["worker"]
    assert worker["command"][:3] == ["dask", "worker", f"tcp://{SCHEDULER}"]
    assert worker["command"][worker["command"].index("--nthreads") + 1] == "1"  # one job per worker process
    assert int(_default(worker["deploy"]["replicas"])) >= 2
    api = services["deformreg-dask"]
    assert "command" not in api  # the image's CMD: deformreg serve --host 0.0.0.0
    assert api["environment"]["DEFORMREG_EXECUTOR"] == f"dask://{SCHEDULER}"
    assert api["volumes"] == ["deformreg-dask-data:/data"]  # never the local API's store
    assert api["environment"]["DEFORMREG_DATA_DIR"] == "/data"
    assert set(api["depends_on"]) == {"scheduler", "worker"}


def _here(argv: list[str], port: int) -> list[str]:
    """A container's command as run on this machine: `dask` from this interpreter, the scheduler on `port`."""
    argv = [a.replace(SCHEDULER, f"127.0.0.1:{port}") for a in argv]
    if "--port" in argv:
        argv[argv.index("--port") + 1] = str(port)
    assert argv[0] == "dask"
    return [sys.executable, "-m", "dask", *argv[1:]]


def test_compose_dask_profile_commands_run_a_job(make_server, tmp_path):
    services = _compose()["services"]
    port = free_port()
    replicas = int(_default(services["worker"]["deploy"]["replicas"]))
    started: list[subprocess.Popen] = []
    log = open(tmp_path / "dask.log", "ab")
    try:
        for name, count in (("scheduler", 1), ("worker", replicas)):
            env = child_env(**services[name].get("environment", {}))
            for _ in range(count):
                started.append(subprocess.Popen(_here(services[name]["command"], port), env=env, stdout=log,
                                                stderr=subprocess.STDOUT, start_new_session=True))
        api_env = {k: v.replace(SCHEDULER, f"127.0.0.1:{port}") for k, v in
                   services["deformreg-dask"]["environment"].items() if k != "DEFORMREG_DATA_DIR"}
        server = make_server(**{k: _default(v) for k, v in api_env.items()})
        with server.client() as c:
            deadline = time.monotonic() + 60
            while c.get("/healthz").json()["workers"] < replicas:
                assert time.monotonic() < deadline, (tmp_path / "dask.log").read_text()
                time.sleep(0.2)
            src, tgt = upload_pair(c)
            jobs = [submit(c, src, tgt, FAST)["id"] for _ in range(replicas)]
            assert [wait_for(c, j, timeout=60)["status"] for j in jobs] == ["succeeded"] * replicas
    finally:
        log.close()
        for proc in reversed(started):
            try:
                os.killpg(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        for proc in started:
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)
