"""Settings, API keys and result retention."""
from __future__ import annotations

import time

import httpx
import pytest
from pydantic import ValidationError

from service.settings import Settings

from .helpers import FAST, submit, upload_pair, wait_for


def test_settings_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("DEFORMREG_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("DEFORMREG_WORKERS", "3")
    monkeypatch.setenv("DEFORMREG_API_KEYS", '["a", "b"]')
    s = Settings()
    assert s.data_dir == tmp_path and s.workers == 3 and s.api_keys == ["a", "b"]
    assert len(s.api_key_hashes) == 2 and "a" not in s.api_key_hashes
    monkeypatch.delenv("DEFORMREG_WORKERS")
    assert Settings().workers >= 1


def test_api_keys_and_result_expiry(make_server):
    server = make_server(DEFORMREG_WORKERS=1, DEFORMREG_API_KEYS='["k1", "k2"]', DEFORMREG_RESULT_TTL_S=1)
    assert httpx.get(f"{server.url}/healthz").status_code == 200  # open
    with server.client() as anon:
        r = anon.get("/v1/jobs")
        assert r.status_code == 401 and r.headers["content-type"] == "application/problem+json"
        assert anon.get("/v1/jobs", headers={"X-API-Key": "wrong"}).status_code == 401
        assert anon.get("/v1/jobs", headers={"Authorization": "Bearer k2"}).status_code == 200
    with server.client(headers={"X-API-Key": "k1"}) as c:
        src, tgt = upload_pair(c)
        job = wait_for(c, submit(c, src, tgt, FAST)["id"])
        assert job["status"] == "succeeded"
        deadline = time.monotonic() + 10
        while c.get(job["links"]["result_glb"]).status_code != 410:
            assert time.monotonic() < deadline, "results did not expire"
            time.sleep(0.2)
        assert c.get(job["links"]["self"]).json()["results_expired"] is True
        assert not (server.data_dir / "jobs" / job["id"] / "result.glb").exists()


def test_executor_setting(monkeypatch):
    assert Settings(_env_file=None).executor == "local" and Settings(_env_file=None).dask_scheduler_address is None
    monkeypatch.setenv("DEFORMREG_EXECUTOR", "dask://scheduler:8786")
    assert Settings().dask_scheduler_address == "tcp://scheduler:8786"
    for bad in ("dask", "dask://host", "dask://host:port", "dask://:8786", "tcp://host:8786", "dask://h:99999",
                "dask://h:1/x", "local2"):
        monkeypatch.setenv("DEFORMREG_EXECUTOR", bad)
        with pytest.raises(ValidationError, match="dask://HOST:PORT"):
            Settings()


def _environment_of(pid: int) -> dict[str, str]:
    raw = open(f"/proc/{pid}/environ", "rb").read().split(b"\0")
    return dict(item.decode().split("=", 1) for item in raw if b"=" in item)


@pytest.mark.skipif(not __import__("os").path.exists("/proc/self/environ"), reason="needs /proc")
@pytest.mark.parametrize("threads, expected", [(None, "1"), (3, "3")])
def test_solver_processes_get_the_blas_thread_limit(make_server, threads, expected):
    """SOLVER_BLAS_THREADS (default 1) reaches the solver processes' BLAS/OpenMP variables."""
    from .helpers import ENDLESS, wait_running_with_progress

    env = {"DEFORMREG_WORKERS": 1, **({"DEFORMREG_SOLVER_BLAS_THREADS": threads} if threads else {})}
    server = make_server(**env)
    with server.client() as c:
        src, tgt = upload_pair(c)
        job = submit(c, src, tgt, ENDLESS)
        wait_running_with_progress(c, job["id"])
        solver_env = _environment_of(server.worker_pid(job["id"]))
        c.delete(f"/v1/jobs/{job['id']}")
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        assert solver_env.get(name) == expected, (name, solver_env.get(name))
