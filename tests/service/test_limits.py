"""Resource limits: a per-process memory cap, and retention of results and geometries (RESULT_TTL_S)."""
from __future__ import annotations

import sqlite3
import time

import httpx

from service.jobs.store import JobStore

from .helpers import (
    ENDLESS,
    FAST,
    long_pair,
    ply_bytes,
    run_app,
    sphere,
    squashed,
    submit,
    upload,
    upload_pair,
    wait_for,
)


def test_a_job_over_the_memory_cap_fails_and_the_service_stays_up(make_server):
    # with one BLAS thread per process (SOLVER_BLAS_THREADS=1, the default) a small job peaks at about 430 MB of
    # address space and the big one at about 690 MB (VmPeak; OpenBLAS's per-thread buffers add ~200 MB more)
    server = make_server(DEFORMREG_WORKERS=1, DEFORMREG_WORKER_MEMORY_MB=560, DEFORMREG_MAX_ATTEMPTS=1)
    big = sphere(6)  # 40962 vertices
    with server.client() as c:
        small_src, small_tgt = upload_pair(c)
        assert wait_for(c, submit(c, small_src, small_tgt, FAST)["id"])["status"] == "succeeded"
        src, tgt = upload_pair(c, big, squashed(big))
        job = wait_for(c, submit(c, src, tgt, {"node_spacing": 0.02})["id"], timeout=120)
        assert job["status"] == "failed", job
        assert job["error"]["code"] in ("out_of_memory", "worker_died"), job["error"]
        assert "memory" in job["error"]["detail"]
        assert c.get("/healthz").status_code == 200
        assert wait_for(c, submit(c, small_src, small_tgt, FAST)["id"])["status"] == "succeeded"


def test_retention_deletes_old_results_and_geometries_but_nothing_in_use(make_server):
    server = make_server(DEFORMREG_WORKERS=1, DEFORMREG_RESULT_TTL_S=3, DEFORMREG_KILL_GRACE_S=2)
    geometries = server.data_dir / "geometries"
    with server.client() as c:
        busy_src, busy_tgt = long_pair(c)  # still running when the TTL has passed
        running = submit(c, busy_src, busy_tgt, ENDLESS)
        queued_geom = upload(c, ply_bytes(sphere(2))).json()["id"]
        queued = submit(c, queued_geom, queued_geom, FAST)
        loose = upload(c, ply_bytes(squashed(sphere(2)))).json()["id"]
        # a finished job's results and an unused geometry go once they are older than the TTL
        wait_for(c, running["id"], ("running",))
        deadline = time.monotonic() + 15
        while c.get(f"/v1/geometries/{loose}").status_code != 404 or (geometries / f"{loose}.npz").exists():
            assert time.monotonic() < deadline, "an unused old geometry was never deleted"
            time.sleep(0.2)
        # ... while the geometries of the running and of the queued job stay, and so do their files
        for gid in (busy_src, busy_tgt, queued_geom):
            assert c.get(f"/v1/geometries/{gid}").status_code == 200, gid
            assert (geometries / f"{gid}.npz").exists()
        assert c.get(f"/v1/jobs/{running['id']}").json()["status"] == "running"
        assert c.get(f"/v1/jobs/{queued['id']}").json()["status"] == "queued"
        # once nothing needs them, they go too; the job records stay readable
        c.delete(f"/v1/jobs/{running['id']}")
        done = wait_for(c, queued["id"], timeout=30)
        assert done["status"] == "succeeded", done
        deadline = time.monotonic() + 15
        while (c.get(done["links"]["result_glb"]).status_code != 410
               or c.get(f"/v1/geometries/{queued_geom}").status_code != 404 or list(geometries.iterdir())):
            assert time.monotonic() < deadline, "results or geometries of finished jobs were never deleted"
            time.sleep(0.2)
        assert c.get(f"/v1/jobs/{queued['id']}").json()["results_expired"] is True
        assert not (server.data_dir / "jobs" / queued["id"] / "result.glb").exists()


def test_request_limits_landmarks_and_parameter_ranges(tmp_path):
    async def scenario(client: httpx.AsyncClient) -> None:
        r = await client.post("/v1/geometries", files={"file": ("m.ply", ply_bytes(sphere(2)))})
        src = r.json()["id"]
        base = {"source": src, "target": src, "params": FAST}
        three = {"source_indices": [0, 1, 2], "target_points": [[0, 0, 0]] * 3}
        r = await client.post("/v1/jobs", json={**base, "landmarks": three})
        assert r.status_code == 422 and "exceed the limit of 2" in r.json()["detail"], r.text
        r = await client.post("/v1/jobs", json={**base, "landmarks": {"source_indices": [0, 1],
                                                                      "target_points": [[0, 0, 0]] * 2}})
        assert r.status_code == 202, r.text
        assert (await client.post("/v1/jobs", content=b"{" + b" " * 5000 + b"}",
                                  headers={"content-type": "application/json"})).status_code == 413
        for field, value in (("max_iterations", 10**6), ("node_count", 10**7), ("stiffness_stages", 1000),
                             ("max_data_points", 10**9), ("node_spacing", 0), ("tolerance", 2),
                             ("arap_robust_strain", 0), ("arap_robust_strain", -1)):
            r = await client.post("/v1/jobs", json={**base, "params": {field: value}})
            assert r.status_code == 422 and field in r.text, (field, r.text)
        r = await client.post("/v1/jobs", json={**base, "params": {**FAST, "arap_robust_strain": None}})
        assert r.status_code == 202, r.text          # null: least-squares ARAP

    run_app(tmp_path, scenario, max_landmarks=2, max_request_bytes=4096)


def test_a_database_from_before_owners_is_upgraded_on_open(tmp_path):
    """Columns added since the first release (owner, result_bytes) are added to an old database; old rows
    belong to the open (keyless) owner."""
    db = tmp_path / "jobs.sqlite3"
    with sqlite3.connect(db) as c:
        c.executescript("""
            CREATE TABLE geometries (id TEXT PRIMARY KEY, kind TEXT NOT NULL, num_vertices INTEGER NOT NULL,
                num_faces INTEGER NOT NULL, bounds TEXT NOT NULL, format TEXT NOT NULL, filename TEXT NOT NULL,
                size_bytes INTEGER NOT NULL, created_at REAL NOT NULL);
            INSERT INTO geometries VALUES ('%s', 'points', 4, 0, '[[0,0,0],[1,1,1]]', 'xyz', 'p.xyz', 10, 0);
            CREATE TABLE jobs (seq INTEGER PRIMARY KEY AUTOINCREMENT, id TEXT NOT NULL UNIQUE, status TEXT NOT NULL,
                source_id TEXT NOT NULL, target_id TEXT NOT NULL, params TEXT NOT NULL, landmarks TEXT,
                idempotency_key TEXT UNIQUE, request_hash TEXT NOT NULL, created_at REAL NOT NULL, started_at REAL,
                finished_at REAL, attempts INTEGER NOT NULL DEFAULT 0, progress TEXT, error TEXT, metrics TEXT,
                stop_requested TEXT, result_etags TEXT, results_expired INTEGER NOT NULL DEFAULT 0,
                worker_pid INTEGER);
            INSERT INTO jobs (id, status, source_id, target_id, params, request_hash, created_at)
                VALUES ('%s', 'queued', '%s', '%s', '{}', 'h', 0);
        """ % ("a" * 32, "b" * 32, "a" * 32, "a" * 32))  # noqa: UP031 (SQL text with its quotes)
    store = JobStore(db)
    try:
        geom = store.get_geometry("a" * 32, owner="")
        assert geom is not None and geom.owner == ""
        assert store.get_geometry("a" * 32, owner="someone-else") is None
        assert store.stored_bytes("") == 10
        assert store.get_job("b" * 32, owner="").owner == "" and store.get_job("b" * 32, owner="x") is None
        assert [j.id for j in store.list_jobs(limit=10, owner="")] == ["b" * 32]
    finally:
        store.close()
