"""A full disk during a job: the job ends failed with storage_full, nothing is left 'running', no task
exception goes unretrieved.

The job function (run in the solver process; this module is importable there) raises the error SQLite
gives when its disk is full, as the job's own progress write would; the service's store refuses the
outcome's write too, twice, as a full disk does, then takes it ("space returns").
"""
from __future__ import annotations

import asyncio
import gc
import logging
import sqlite3

import httpx

from service.jobs import worker
from service.jobs.store import JobStore

from .helpers import FAST, ply_bytes, run_app, sphere


def job_on_a_full_disk(spec, channel):
    raise sqlite3.OperationalError("database or disk is full")


def test_a_full_disk_during_a_job_fails_it_as_storage_full(tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(worker, "run_job", job_on_a_full_disk)
    real_finish = JobStore.finish
    refused = []

    def finish_on_a_full_disk(self, job_id, status, **kw):
        if len(refused) < 2:
            refused.append(job_id)
            raise sqlite3.OperationalError("database or disk is full")
        return real_finish(self, job_id, status, **kw)

    monkeypatch.setattr(JobStore, "finish", finish_on_a_full_disk)
    caplog.set_level(logging.INFO)

    async def scenario(client: httpx.AsyncClient) -> None:
        src = (await client.post("/v1/geometries", files={"file": ("m.ply", ply_bytes(sphere(2)))})).json()["id"]
        job = (await client.post("/v1/jobs", json={"source": src, "target": src, "params": FAST})).json()
        for _ in range(200):
            status = (await client.get(f"/v1/jobs/{job['id']}")).json()
            if status["status"] != "running" and status["status"] != "queued":
                break
            await asyncio.sleep(0.05)
        assert status["status"] == "failed", status
        assert status["error"]["code"] == "storage_full", status["error"]
        assert "data directory" in status["error"]["detail"]
        assert status["attempts"] == 1  # not run again and again into the same full disk
        assert refused == [job["id"]] * 2

    run_app(tmp_path, scenario)
    gc.collect()
    assert "never retrieved" not in caplog.text
    assert "could not be stored" in caplog.text and "is stored now" in caplog.text
