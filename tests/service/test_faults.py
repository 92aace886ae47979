"""Faults: a solver process that dies, and a service killed with SIGKILL and restarted."""
from __future__ import annotations

import os
import signal

import numpy as np

from .helpers import ENDLESS, FAST, MEDIUM, load_glb, submit, upload_pair, wait_for, wait_running_with_progress


def _kill_worker(server, job_id) -> int:
    pid = server.worker_pid(job_id)
    assert pid is not None and pid != server.proc.pid
    os.kill(pid, signal.SIGKILL)
    return pid


def test_killed_worker_fails_the_job_and_the_next_job_runs(make_server):
    server = make_server(DEFORMREG_WORKERS=1, DEFORMREG_MAX_ATTEMPTS=1)
    with server.client() as c:
        src, tgt = upload_pair(c)
        victim = submit(c, src, tgt, ENDLESS)
        nxt = submit(c, src, tgt, FAST)
        wait_running_with_progress(c, victim["id"])
        _kill_worker(server, victim["id"])
        failed = wait_for(c, victim["id"], timeout=30)
        assert failed["status"] == "failed"
        assert failed["error"]["code"] == "worker_died"
        assert "died unexpectedly" in failed["error"]["detail"]
        assert wait_for(c, nxt["id"], timeout=60)["status"] == "succeeded"
        assert c.get("/healthz").status_code == 200


def test_killed_worker_is_retried(make_server):
    server = make_server(DEFORMREG_WORKERS=1, DEFORMREG_MAX_ATTEMPTS=2)
    with server.client() as c:
        src, tgt = upload_pair(c)
        job = submit(c, src, tgt, MEDIUM)
        wait_running_with_progress(c, job["id"])
        first_pid = _kill_worker(server, job["id"])
        done = wait_for(c, job["id"], timeout=90)
        assert done["status"] == "succeeded", done
        assert done["attempts"] == 2
        assert server.worker_pid(job["id"]) != first_pid


def test_crash_and_restart_loses_nothing(make_server, tmp_path):
    data_dir = tmp_path / "data"
    server = make_server(data_dir, DEFORMREG_WORKERS=1)
    with server.client() as c:
        src, tgt = upload_pair(c)
        finished = wait_for(c, submit(c, src, tgt, FAST)["id"])
        assert finished["status"] == "succeeded"
        glb_before = c.get(finished["links"]["result_glb"])
        running = submit(c, src, tgt, MEDIUM)
        queued = submit(c, src, tgt, FAST)
        wait_running_with_progress(c, running["id"])
        old_worker = server.worker_pid(running["id"])
    server.kill_hard()

    restarted = make_server(data_dir, DEFORMREG_WORKERS=1)
    with restarted.client() as c:
        for job in (running, queued):
            done = wait_for(c, job["id"], timeout=90)
            assert done["status"] == "succeeded", done
        assert c.get(f"/v1/jobs/{running['id']}").json()["attempts"] == 2
        glb_after = c.get(finished["links"]["result_glb"])
        assert glb_after.status_code == 200
        assert glb_after.headers["etag"] == glb_before.headers["etag"] and glb_after.content == glb_before.content
        mesh = load_glb(c.get(f"/v1/jobs/{running['id']}/result.glb").content)
        assert len(mesh.vertices) == 642
        assert np.isfinite(mesh.vertices).all()
        listed = {j["id"] for j in c.get("/v1/jobs", params={"limit": 200}).json()["items"]}
        assert {finished["id"], running["id"], queued["id"]} <= listed
    # the old service's solver process did not outlive it
    try:
        os.kill(old_worker, 0)
        alive = True
    except ProcessLookupError:
        alive = False
    assert not alive, f"solver process {old_worker} of the killed service is still running"


def test_a_dying_worker_leaves_the_other_workers_jobs_alone(make_server):
    server = make_server(DEFORMREG_WORKERS=2, DEFORMREG_MAX_ATTEMPTS=1)
    with server.client() as c:
        src, tgt = upload_pair(c)
        victim = submit(c, src, tgt, ENDLESS)
        bystander = submit(c, src, tgt, MEDIUM)
        wait_running_with_progress(c, victim["id"])
        wait_running_with_progress(c, bystander["id"])
        _kill_worker(server, victim["id"])
        assert wait_for(c, victim["id"], timeout=30)["error"]["code"] == "worker_died"
        done = wait_for(c, bystander["id"], timeout=60)
        assert done["status"] == "succeeded" and done["attempts"] == 1


def test_graceful_stop_requeues_the_running_job(make_server, tmp_path):
    data_dir = tmp_path / "data"
    server = make_server(data_dir, DEFORMREG_WORKERS=1)
    with server.client() as c:
        src, tgt = upload_pair(c)
        job = submit(c, src, tgt, MEDIUM)
        wait_running_with_progress(c, job["id"])
    server.proc.send_signal(signal.SIGTERM)
    assert server.proc.wait(20) in (0, -signal.SIGTERM)  # uvicorn re-raises the signal after its shutdown
    assert "Traceback" not in server.log_path.read_text()
    restarted = make_server(data_dir, DEFORMREG_WORKERS=1)
    with restarted.client() as c:
        done = wait_for(c, job["id"], timeout=90)
        assert done["status"] == "succeeded" and done["attempts"] == 1  # a stop by the service costs no attempt


def _children(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = open(f"/proc/{entry}/stat").read()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry))
    return out


def _cmdline(pid: int) -> str:
    return open(f"/proc/{pid}/cmdline", "rb").read().replace(b"\0", b" ").decode()


def test_an_idle_worker_that_died_costs_no_attempt(make_server):
    server = make_server(DEFORMREG_WORKERS=1, DEFORMREG_MAX_ATTEMPTS=1)
    forkserver = [p for p in _children(server.proc.pid) if "forkserver" in _cmdline(p)]
    assert len(forkserver) == 1
    idle = _children(forkserver[0])
    assert len(idle) == 1  # the solver slot's process, warmed up at start; no upload has been parsed yet
    os.kill(idle[0], signal.SIGKILL)
    with server.client() as c:
        src, tgt = upload_pair(c)
        job = wait_for(c, submit(c, src, tgt, FAST)["id"], timeout=60)
        assert job["status"] == "succeeded", job
        assert job["attempts"] == 1
    log = server.log_path.read_text()
    assert "died while idle" in log or "gone before the job started" in log
