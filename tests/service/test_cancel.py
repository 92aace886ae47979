"""DELETE /v1/jobs/{id}: a queued job is cancelled at once, a running one at its next iteration."""
from __future__ import annotations

import time

from .helpers import ENDLESS, FAST, sphere, squashed, submit, upload_pair, wait_for, wait_running_with_progress


def test_cancel_queued_and_running(make_server):
    server = make_server(DEFORMREG_WORKERS=1)
    with server.client() as c:
        src, tgt = upload_pair(c)
        running = submit(c, src, tgt, ENDLESS)
        queued = submit(c, src, tgt, FAST)
        wait_running_with_progress(c, running["id"])
        assert c.get(f"/v1/jobs/{queued['id']}").json()["status"] == "queued"

        # a geometry cannot be deleted while a job needs it
        r = c.delete(f"/v1/geometries/{src}")
        assert r.status_code == 409 and r.headers["content-type"] == "application/problem+json"

        r = c.delete(f"/v1/jobs/{queued['id']}")
        assert r.status_code == 200 and r.json()["status"] == "cancelled"
        assert c.get(f"/v1/jobs/{queued['id']}").json()["status"] == "cancelled"

        t0 = time.monotonic()
        r = c.delete(f"/v1/jobs/{running['id']}")
        assert r.status_code == 202, r.text
        assert r.json()["status"] == "running" and r.json()["cancel_requested"] is True
        done = wait_for(c, running["id"], timeout=20)
        elapsed = time.monotonic() - t0
        assert done["status"] == "cancelled" and done["error"] is None
        assert elapsed < 5, f"cancellation took {elapsed:.1f} s"  # at the next iteration, not via the kill
        assert c.get(done["links"]["result_glb"]).status_code == 409

        # the worker is free again and the next job runs
        nxt = wait_for(c, submit(c, src, tgt, FAST)["id"])
        assert nxt["status"] == "succeeded"
        assert c.delete(f"/v1/geometries/{src}").status_code == 204
        assert c.get(f"/v1/geometries/{src}").status_code == 404
        assert not (server.data_dir / "geometries" / f"{src}.npz").exists()


def test_timeout_fails_the_job(make_server):
    server = make_server(DEFORMREG_WORKERS=1, DEFORMREG_JOB_TIMEOUT_S=1.5)
    with server.client() as c:
        src, tgt = upload_pair(c)
        job = wait_for(c, submit(c, src, tgt, ENDLESS)["id"], timeout=30)
        assert job["status"] == "failed"
        assert job["error"]["code"] == "timeout" and "1.5 s" in job["error"]["detail"]


def test_a_solver_that_does_not_reach_its_next_iteration_is_killed(make_server):
    """Timeout, then no progress callback within the grace period: the process is killed, the job fails
    with the timeout, and the slot's pool is rebuilt for the next job."""
    server = make_server(DEFORMREG_WORKERS=1, DEFORMREG_JOB_TIMEOUT_S=0.2, DEFORMREG_KILL_GRACE_S=0.2)
    big = sphere(6)  # 40962 vertices: without rigid steps, the set-up before the first callback takes seconds
    with server.client() as c:
        src, tgt = upload_pair(c, big, squashed(big))
        job = wait_for(c, submit(c, src, tgt, {"node_spacing": 0.003, "rigid_prealign": False})["id"], timeout=60)
        assert job["status"] == "failed" and job["error"]["code"] == "timeout", job
        assert "killing pid" in server.log_path.read_text()
        small_src, small_tgt = upload_pair(c)
        nxt = wait_for(c, submit(c, small_src, small_tgt, FAST)["id"])  # the rebuilt pool runs it
        assert nxt["status"] == "succeeded" or nxt["error"]["code"] == "timeout", nxt
        assert c.get("/healthz").json()["busy_workers"] == 0
