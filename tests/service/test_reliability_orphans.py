"""Files a crash leaves behind are deleted at startup and by the sweep; until then quotas count them.

The leftovers are made as the crash leaves them: a complete geometries/<id>.npz with no row (a crash
between the parser's rename and the row insert), a `.<id>.npz.*.tmp` (a crash a moment earlier), a
half-received tmp/upload-*.part, result files of a job with no row. Real geometries and results stay.
"""
from __future__ import annotations

import asyncio
import os
import shutil
import sqlite3
import time

import httpx

from service.files.layout import new_id

from .helpers import FAST, ply_bytes, run_app, sphere

PLY = ply_bytes(sphere(2))


def _leftovers(data, old: bool) -> list:
    """Make one of each kind of leftover (their mtime an hour back when `old`); returns their paths."""
    some_npz = next((data / "geometries").glob("*.npz"))
    orphan_id, job_id = new_id(), new_id()
    paths = [data / "geometries" / f"{orphan_id}.npz", data / "geometries" / f".{orphan_id}.npz.x1y2.tmp",
             data / "tmp" / "upload-open-abcd.part", data / "jobs" / job_id / "result.glb",
             data / "jobs" / job_id / ".result.json.q9.tmp"]
    shutil.copy(some_npz, paths[0])
    paths[1].write_bytes(b"half a file")
    paths[2].write_bytes(b"x" * 50_000)
    paths[3].parent.mkdir()
    paths[3].write_bytes(b"glTF....")
    paths[4].write_bytes(b"{")
    if old:
        for p in paths:
            os.utime(p, (time.time() - 3600, time.time() - 3600))
    return paths


def test_leftovers_go_at_startup_and_in_the_sweep_and_count_against_the_quota(tmp_path, monkeypatch):
    data = tmp_path / "data"
    kept: dict[str, object] = {}

    async def first_run(client: httpx.AsyncClient) -> None:
        src = (await client.post("/v1/geometries", files={"file": ("m.ply", PLY)})).json()["id"]
        job = (await client.post("/v1/jobs", json={"source": src, "target": src, "params": FAST})).json()
        for _ in range(400):
            if (await client.get(f"/v1/jobs/{job['id']}")).json()["status"] == "succeeded":
                break
            await asyncio.sleep(0.05)
        kept.update(src=src, job=job["id"])

    run_app(tmp_path, first_run)
    leftovers = _leftovers(data, old=False)  # as a crash leaves them (their age does not matter at startup)
    real = [data / "geometries" / f"{kept['src']}.npz", data / "jobs" / kept["job"] / "result.glb"]

    async def second_run(client: httpx.AsyncClient) -> None:
        assert not any(p.exists() for p in leftovers), [p for p in leftovers if p.exists()]
        assert not leftovers[3].parent.exists()  # the job folder left empty went too
        assert all(p.exists() for p in real)
        assert (await client.get(f"/v1/jobs/{kept['job']}/result.glb")).status_code == 200

        # while it runs: old leftovers go at the next sweep, a fresh file without a row yet stays
        old = _leftovers(data, old=True)
        fresh = data / "geometries" / f"{new_id()}.npz"
        shutil.copy(real[0], fresh)
        # until it goes, the old upload's temp file (50 000 bytes, the open key's) counts against the quota
        r = await client.post("/v1/geometries", files={"file": ("m.ply", PLY)})
        assert r.status_code == 507, r.text
        assert "quota" in r.json()["detail"]
        runner = client._transport.app.state.services.runner  # the sweep's step (it runs every ORPHAN_SWEEP_S)
        assert await runner.remove_orphans(60) == len(old)
        assert not any(p.exists() for p in old), [p for p in old if p.exists()]
        assert fresh.exists() and all(p.exists() for p in real)
        assert (await client.post("/v1/geometries", files={"file": ("m.ply", PLY)})).status_code == 201

    with sqlite3.connect(data / "jobs.sqlite3") as db:  # what the open key stores: its upload and its results
        stored = db.execute("SELECT SUM(result_bytes) FROM jobs").fetchone()[0] + len(PLY)
    run_app(tmp_path, second_run, stale_file_s=60, max_stored_bytes_per_key=stored + len(PLY) + 10_000)
