"""A full disk answers 507 and an unwritable data directory 503, with nothing half-stored.

The faults are injected in-process (the app with its lifespan, over httpx's ASGI transport):
the OS error or SQLite error is raised at the seam where the write happens. Afterwards the
service still answers, the earlier data is intact and no orphan file is left.
"""
from __future__ import annotations

import asyncio
import errno
import sqlite3

import httpx
import pytest

from service.files import uploads
from service.jobs.store import JobStore
from service.settings import Settings

from .helpers import FAST, PROBLEM_JSON, ply_bytes, run_app, sphere

PLY = ply_bytes(sphere(2))


async def _upload(client: httpx.AsyncClient) -> httpx.Response:
    return await client.post("/v1/geometries", files={"file": ("m.ply", PLY)})


def _problem(r: httpx.Response, status: int) -> dict:
    assert r.status_code == status, (r.status_code, r.text)
    assert r.headers["content-type"].startswith(PROBLEM_JSON)
    return r.json()


def _oserror(code: int):
    def fail(*args, **kwargs):
        raise OSError(code, errno.errorcode[code])
    return fail


def _sqlite_error(message: str):
    def fail(*args, **kwargs):
        raise sqlite3.OperationalError(message)
    return fail


FAULTS = {
    # name: (what to patch, replacement, expected status)
    "disk full while receiving the upload": ((uploads.tempfile, "mkstemp"), _oserror(errno.ENOSPC), 507),
    "read-only data directory": ((uploads.tempfile, "mkstemp"), _oserror(errno.EROFS), 503),
    "data directory not writable": ((uploads.tempfile, "mkstemp"), _oserror(errno.EACCES), 503),
    "database full on insert": ((JobStore, "insert_geometry"), _sqlite_error("database or disk is full"), 507),
    "database read-only on insert": ((JobStore, "insert_geometry"),
                                     _sqlite_error("attempt to write a readonly database"), 503),
}


@pytest.mark.parametrize("name", list(FAULTS))
def test_upload_storage_faults(tmp_path, monkeypatch, name):
    (target, attr), replacement, status = FAULTS[name]

    async def scenario(client: httpx.AsyncClient) -> None:
        first = await _upload(client)
        assert first.status_code == 201
        before = sorted((tmp_path / "data" / "geometries").iterdir())
        with monkeypatch.context() as m:
            m.setattr(target, attr, replacement)
            body = _problem(await _upload(client), status)
            assert "data directory" in body["detail"]
            assert (await client.get("/healthz")).status_code == 200
        # nothing half-stored: no new geometry file, no temp file; the earlier upload is intact
        assert sorted((tmp_path / "data" / "geometries").iterdir()) == before
        assert not list((tmp_path / "data" / "tmp").iterdir())
        assert (await client.get(f"/v1/geometries/{first.json()['id']}")).status_code == 200
        assert (await _upload(client)).status_code == 201  # and it works again once the fault is gone

    run_app(tmp_path, scenario)
    with sqlite3.connect(tmp_path / "data" / "jobs.sqlite3") as db:
        assert db.execute("PRAGMA integrity_check").fetchone() == ("ok",)


@pytest.mark.parametrize("message,status", [("database or disk is full", 507),
                                            ("attempt to write a readonly database", 503)])
def test_job_submission_storage_faults(tmp_path, monkeypatch, message, status):
    async def scenario(client: httpx.AsyncClient) -> None:
        src = (await _upload(client)).json()["id"]
        with monkeypatch.context() as m:
            m.setattr(JobStore, "create_job", _sqlite_error(message))
            _problem(await client.post("/v1/jobs", json={"source": src, "target": src, "params": FAST}), status)
        assert (await client.get("/v1/jobs")).json()["items"] == []
        r = await client.post("/v1/jobs", json={"source": src, "target": src, "params": FAST})
        assert r.status_code == 202

    run_app(tmp_path, scenario)


@pytest.mark.parametrize("code,expected", [(errno.ENOSPC, "storage_full"), (errno.EROFS, "storage_unwritable"),
                                           (errno.EISDIR, "storage_error")])
def test_results_that_cannot_be_written_fail_the_job_clearly(tmp_path, monkeypatch, code, expected):
    """The service's write of a finished job's result files raises: the job fails with a storage error code,
    not as a solver error, and the runner carries on."""
    from types import SimpleNamespace

    from service.files.layout import DataLayout
    from service.jobs import results
    from service.jobs.records import GeometryRecord, JobStatus, NewJob
    from service.jobs.runner import Runner
    from service.jobs.worker import JobOutput

    layout = DataLayout(tmp_path / "data")
    layout.create()
    store = JobStore(layout.db_path)
    store.insert_geometry(GeometryRecord(id="a" * 32, kind="points", num_vertices=4, num_faces=0,
                                         bounds=[[0, 0, 0], [1, 1, 1]], format="xyz", filename="p.xyz",
                                         size_bytes=10, created_at=0.0))
    store.create_job(NewJob(job_id="b" * 32, source_id="a" * 32, target_id="a" * 32, params={}, landmarks=None,
                            idempotency_key=None, request_hash="h"), max_queued=10)
    job = store.claim_next()
    runner = Runner(store, layout, Settings(_env_file=None, data_dir=layout.root, workers=1))
    monkeypatch.setattr(results, "atomic_write_bytes", _oserror(code))

    async def finished() -> JobOutput:
        return JobOutput(metrics={}, files={"glb": b"glTF", "json": b"{}"})

    asyncio.run(runner._await_job(job, SimpleNamespace(job_id=job.id, result=finished)))
    done = store.get_job(job.id)
    assert done.status is JobStatus.FAILED and done.error["code"] == expected, done.error
    assert "could not be written" in done.error["detail"]
    store.close()


def test_readyz_is_503_when_the_data_directory_cannot_be_written(tmp_path, monkeypatch):
    from service.api.routes import health

    async def scenario(client: httpx.AsyncClient) -> None:
        assert (await client.get("/readyz")).status_code == 200
        with monkeypatch.context() as m:
            m.setattr(health.tempfile, "NamedTemporaryFile", _oserror(errno.EROFS))
            body = _problem(await client.get("/readyz"), 503)
            assert "data directory" in body["detail"]
            assert (await client.get("/healthz")).status_code == 200  # alive, not ready
        with monkeypatch.context() as m:
            m.setattr(JobStore, "ping", _sqlite_error("disk I/O error"))
            _problem(await client.get("/readyz"), 503)
        assert (await client.get("/readyz")).status_code == 200

    run_app(tmp_path, scenario)


def test_a_job_whose_outcome_could_not_be_stored_is_stored_later(tmp_path, monkeypatch):
    """The store refuses the write of a job's outcome (disk full): the job is not left 'running' forever;
    the runner keeps the outcome and writes it once the store takes writes (the job is not run again)."""
    from service.jobs import runner as runner_module

    monkeypatch.setattr(runner_module, "RECONCILE_S", 0.2)
    real_finish = JobStore.finish
    failures = []

    def finish_once_full(self, job_id, status, **kw):
        if not failures:
            failures.append(job_id)
            raise sqlite3.OperationalError("database or disk is full")
        return real_finish(self, job_id, status, **kw)

    monkeypatch.setattr(JobStore, "finish", finish_once_full)

    async def scenario(client: httpx.AsyncClient) -> None:
        src = (await _upload(client)).json()["id"]
        job = (await client.post("/v1/jobs", json={"source": src, "target": src, "params": FAST})).json()
        for _ in range(600):
            status = (await client.get(f"/v1/jobs/{job['id']}")).json()
            if status["status"] == "succeeded":
                break
            await asyncio.sleep(0.05)
        assert failures == [job["id"]]
        assert status["status"] == "succeeded" and status["attempts"] == 1, status

    run_app(tmp_path, scenario)
