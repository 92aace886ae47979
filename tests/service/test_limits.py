"""Resource limits: a per-process memory cap, and retention of results and geometries (RESULT_TTL_S)."""
from __future__ import annotations

import time

from .helpers import ENDLESS, FAST, ply_bytes, sphere, squashed, submit, upload, upload_pair, wait_for


def test_a_job_over_the_memory_cap_fails_and_the_service_stays_up(make_server):
    # an idle solver process maps about 450 MB, a small job stays under 600 MB; the big one needs about 800 MB
    server = make_server(DEFORMREG_WORKERS=1, DEFORMREG_WORKER_MEMORY_MB=650, DEFORMREG_MAX_ATTEMPTS=1)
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
        busy_src, busy_tgt = upload_pair(c)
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
