"""DELETE of a finished job (pair or sequence) removes it and its result files (204); of a queued or running
one it cancels (200 / 202, as before); another key's DELETE is a 404; a second DELETE is a 404; a job deleted
while its results are written neither comes back nor leaves files."""
from __future__ import annotations

import asyncio
import io
import threading
import time

import httpx
import pytest

from service import client as sc
from service.jobs import runner as runner_module
from service.jobs.records import JobStatus, NewJob, StopReason
from service.jobs.store import JobStore

from .helpers import (
    ENDLESS,
    FAST,
    PROBLEM_JSON,
    files_under,
    ply_bytes,
    run_app,
    sphere,
    squashed,
    submit,
    upload,
    upload_pair,
    wait_for,
    wait_running_with_progress,
)
from .test_sequence_jobs import SEQ_FAST, _pose
from .test_tenants import KEY_A, KEY_B, tenant_server  # noqa: F401  (the module's server fixture)


def _problem(r: httpx.Response, status: int) -> dict:
    assert r.status_code == status, (r.status_code, r.text)
    assert r.headers["content-type"].startswith(PROBLEM_JSON), r.headers
    return r.json()


def _job_files(server, job_id: str) -> set:
    return files_under(server.data_dir / "jobs" / job_id) if (server.data_dir / "jobs" / job_id).exists() else set()


def test_delete_a_finished_pair_job(shared_server):
    with shared_server.client() as c:
        src, tgt = upload_pair(c)
        job = wait_for(c, submit(c, src, tgt, FAST)["id"])
        assert job["status"] == "succeeded"
        assert {p.name for p in _job_files(shared_server, job["id"])} == {"result.glb", "result.json"}

        r = c.delete(f"/v1/jobs/{job['id']}")
        assert r.status_code == 204 and r.content == b""
        body = _problem(c.get(f"/v1/jobs/{job['id']}"), 404)
        assert body["detail"] == f"no job with id '{job['id']}'"
        for link in ("result_glb", "result_json", "preview_png"):
            _problem(c.get(job["links"][link]), 404)
        assert not (shared_server.data_dir / "jobs" / job["id"]).exists()
        assert job["id"] not in {j["id"] for j in c.get("/v1/jobs", params={"limit": 200}).json()["items"]}
        _problem(c.delete(f"/v1/jobs/{job['id']}"), 404)        # twice: gone
        assert c.get(f"/v1/geometries/{src}").status_code == 200   # its geometries stay


def test_delete_failed_and_cancelled_jobs_and_cancel_only(shared_server):
    with shared_server.client() as c:
        src, tgt = upload_pair(c)
        cancelled = submit(c, src, tgt, ENDLESS)
        wait_running_with_progress(c, cancelled["id"])
        assert c.delete(f"/v1/jobs/{cancelled['id']}").status_code == 202
        assert wait_for(c, cancelled["id"], timeout=30)["status"] == "cancelled"
        body = _problem(c.delete(f"/v1/jobs/{cancelled['id']}", params={"cancel_only": "true"}), 409)
        assert body["detail"] == "the job was already cancelled; nothing to cancel (DELETE without cancel_only " \
                                 "deletes it)"
        assert c.get(f"/v1/jobs/{cancelled['id']}").status_code == 200  # kept
        assert c.delete(f"/v1/jobs/{cancelled['id']}").status_code == 204
        _problem(c.get(f"/v1/jobs/{cancelled['id']}"), 404)

        done = wait_for(c, submit(c, src, tgt, FAST)["id"])
        body = _problem(c.delete(f"/v1/jobs/{done['id']}", params={"cancel_only": "true"}), 409)
        assert body["detail"].startswith("the job has already succeeded; nothing to cancel")


def test_delete_a_finished_sequence_job(shared_server):
    template = sphere(2)
    with shared_server.client() as c:
        fids = [upload(c, ply_bytes(_pose(template, k)), f"f{k}.ply").json()["id"] for k in range(3)]
        r = c.post("/v1/sequence-jobs", json={"frames": fids, "params": SEQ_FAST})
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        deadline = time.monotonic() + 90
        while (job := c.get(f"/v1/sequence-jobs/{job_id}").json())["status"] not in ("succeeded", "failed"):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert job["status"] == "succeeded", job
        assert _job_files(shared_server, job_id)
        _problem(c.delete(f"/v1/jobs/{job_id}"), 404)                   # not a registration job
        assert c.delete(f"/v1/sequence-jobs/{job_id}").status_code == 204
        _problem(c.get(f"/v1/sequence-jobs/{job_id}"), 404)
        _problem(c.get(job["links"]["result_glb"]), 404)
        assert not (shared_server.data_dir / "jobs" / job_id).exists()
        _problem(c.delete(f"/v1/sequence-jobs/{job_id}"), 404)


def test_delete_running_and_queued_jobs_cancels_them(make_server):
    server = make_server(DEFORMREG_WORKERS=1)
    with server.client() as c:
        src, tgt = upload_pair(c)
        running = submit(c, src, tgt, ENDLESS)
        queued = submit(c, src, tgt, FAST)
        wait_running_with_progress(c, running["id"])
        r = c.delete(f"/v1/jobs/{queued['id']}")
        assert r.status_code == 200 and r.json()["status"] == "cancelled"
        r = c.delete(f"/v1/jobs/{running['id']}")
        assert r.status_code == 202 and r.json()["cancel_requested"] is True and "retry-after" in r.headers
        assert wait_for(c, running["id"], timeout=30)["status"] == "cancelled"
        for job in (queued, running):       # now finished: deleted
            assert c.delete(f"/v1/jobs/{job['id']}").status_code == 204
            _problem(c.get(f"/v1/jobs/{job['id']}"), 404)


def test_another_key_cannot_delete_my_job(tenant_server):  # noqa: F811
    alice = tenant_server.client(headers={"X-API-Key": KEY_A})
    bob = tenant_server.client(headers={"X-API-Key": KEY_B})
    with alice, bob:
        src, tgt = upload_pair(alice)
        job = wait_for(alice, submit(alice, src, tgt, FAST)["id"])
        foreign = _problem(bob.delete(f"/v1/jobs/{job['id']}"), 404)
        assert foreign["detail"] == f"no job with id '{job['id']}'"
        assert alice.get(f"/v1/jobs/{job['id']}").status_code == 200
        assert _job_files(tenant_server, job["id"])
        assert alice.delete(f"/v1/jobs/{job['id']}").status_code == 204
        _problem(alice.get(f"/v1/jobs/{job['id']}"), 404)


def test_a_deleted_jobs_idempotency_key_submits_a_new_job(shared_server):
    with shared_server.client() as c:
        src, tgt = upload_pair(c)
        body = {"source": src, "target": tgt, "params": FAST}
        first = c.post("/v1/jobs", json=body, headers={"Idempotency-Key": "delete-me"}).json()
        wait_for(c, first["id"])
        replay = c.post("/v1/jobs", json=body, headers={"Idempotency-Key": "delete-me"})
        assert replay.json()["id"] == first["id"] and replay.headers["idempotent-replayed"] == "true"
        assert c.delete(f"/v1/jobs/{first['id']}").status_code == 204
        again = c.post("/v1/jobs", json=body, headers={"Idempotency-Key": "delete-me"})
        assert again.status_code == 202 and again.json()["id"] != first["id"]
        assert "idempotent-replayed" not in again.headers
        wait_for(c, again.json()["id"])


def test_client_delete_job_and_cancel(shared_server):
    with sc.Client(shared_server.url) as client:
        src, tgt = (client.upload(io.BytesIO(ply_bytes(m)), "m.ply") for m in (sphere(), squashed(sphere())))
        job = client.wait(client.submit(src, tgt, FAST).id, poll_s=0.05, timeout=60)
        with pytest.raises(sc.Conflict) as caught:           # cancel() never deletes
            client.cancel(job.id)
        assert "already succeeded" in caught.value.detail
        assert client.job(job.id).status is JobStatus.SUCCEEDED
        assert client.delete_job(job.id) is None
        with pytest.raises(sc.NotFound):
            client.job(job.id)
        with pytest.raises(sc.NotFound):
            client.delete_job(job.id)


def test_deleted_while_the_results_are_written(tmp_path, monkeypatch):
    """A DELETE while the runner writes a job's results is a cancel request (the job is still running); the job
    finishes with its results, and a DELETE then removes row and files for good."""
    writing, release = threading.Event(), threading.Event()
    real = runner_module.write_results

    def slow_write(*args, **kwargs):
        writing.set()
        assert release.wait(30)
        return real(*args, **kwargs)

    monkeypatch.setattr(runner_module, "write_results", slow_write)
    data = tmp_path / "data"

    async def scenario(client: httpx.AsyncClient) -> None:
        ids = []
        for mesh in (sphere(), squashed(sphere())):
            r = await client.post("/v1/geometries", files={"file": ("m.ply", ply_bytes(mesh))})
            ids.append(r.json()["id"])
        job = (await client.post("/v1/jobs", json={"source": ids[0], "target": ids[1], "params": FAST})).json()
        assert await asyncio.to_thread(writing.wait, 60)
        r = await client.delete(f"/v1/jobs/{job['id']}")
        assert r.status_code == 202 and r.json()["status"] == "running"
        release.set()
        for _ in range(600):
            state = (await client.get(f"/v1/jobs/{job['id']}")).json()
            if state["status"] != "running":
                break
            await asyncio.sleep(0.05)
        assert state["status"] == "succeeded", state      # its results were already made
        assert (await client.delete(f"/v1/jobs/{job['id']}")).status_code == 204
        await asyncio.sleep(1.0)                         # the runner's ticks: nothing brings it back
        assert (await client.get(f"/v1/jobs/{job['id']}")).status_code == 404
        assert not (data / "jobs" / job["id"]).exists()

    run_app(tmp_path, scenario)


def test_store_a_deleted_row_stays_deleted(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite3")
    try:
        new = NewJob(job_id="a" * 32, source_id="", target_id="", params={}, landmarks=None, idempotency_key="k",
                     request_hash="h", owner="o", kind="sequence", frame_ids=[], frame_rate=10.0)
        store.create_job(new, max_queued=10)
        assert store.stop_or_delete(new.job_id, owner="someone else", delete_finished=True) == (None, "")
        claimed = store.claim_next()
        assert claimed.status is JobStatus.RUNNING
        job, outcome = store.stop_or_delete(new.job_id, owner="o", delete_finished=True)
        assert outcome == "stopping" and job.stop_requested is StopReason.CANCEL
        store.finish(new.job_id, JobStatus.CANCELLED)
        job, outcome = store.stop_or_delete(new.job_id, owner="o", delete_finished=False)
        assert outcome == "finished" and job.status is JobStatus.CANCELLED
        job, outcome = store.stop_or_delete(new.job_id, owner="o", delete_finished=True)
        assert outcome == "deleted" and job.id == new.job_id
        # what the runner and the solver processes may still write: nothing recreates the row
        assert store.finish(new.job_id, JobStatus.SUCCEEDED) is None
        store.set_progress(new.job_id, {"stage": "track"})
        store.requeue(new.job_id, runner_module.JobError("interrupted", "x"))
        assert store.request_stop(new.job_id, StopReason.CANCEL) is None
        assert store.get_job(new.job_id) is None and store.list_jobs(limit=10) == []
        assert store.stop_or_delete(new.job_id, owner="o", delete_finished=True) == (None, "")
        _, created = store.create_job(new, max_queued=10)   # the key is free again
        assert created
    finally:
        store.close()
