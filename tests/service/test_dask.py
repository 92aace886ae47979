"""DEFORMREG_EXECUTOR=dask://HOST:PORT against a real distributed.LocalCluster on this machine (2 worker
processes, 1 thread each, nannies): a job end to end with progress, cancellation, and a Dask worker killed
mid-job (retried, then failed when no attempt is left), each driven over HTTP against `deformreg serve`.

Needs the dask extra (`pip install -e '.[dask]'`; .ci/run installs it). Skipped without it, except under
CI=true, where a missing Dask fails instead of hiding the tests.
"""
from __future__ import annotations

import hashlib
import os
import signal
import time

import numpy as np
import pytest

from .helpers import (
    ENDLESS,
    FAST,
    MEDIUM,
    REPO,
    load_glb,
    sphere,
    submit,
    upload_pair,
    wait_for,
    wait_running_with_progress,
)

try:
    import distributed
except ImportError:
    distributed = None

if distributed is None and os.environ.get("CI") != "true":
    pytest.skip("Dask is not installed (pip install -e '.[dask]')", allow_module_level=True)

WORKERS = 2


@pytest.fixture(scope="module")
def cluster():
    """One LocalCluster for the module; its scheduler runs in this process, so tests can look at it."""
    if distributed is None:  # under CI=true: each test fails, the rest of the run goes on
        pytest.fail("CI=true but dask[distributed] is not installed: .ci/run should have installed it",
                    pytrace=False)
    import dask

    saved = dict(os.environ)  # the nannies (in this process) set OMP_NUM_THREADS=1 etc. here and keep them
    try:
        os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)
        # LocalCluster closes a nanny whose worker is missing lost-worker-timeout (15 s) after any earlier
        # loss of it, which can fall in a later restart: the tests kill and restart workers on purpose
        with dask.config.set({"distributed.deploy.lost-worker-timeout": "1h"}):
            c = distributed.LocalCluster(n_workers=WORKERS, threads_per_worker=1, processes=True,
                                         dashboard_address=":0", host="127.0.0.1")
            try:
                yield c
            finally:
                c.close()
    finally:
        os.environ.clear()
        os.environ.update(saved)


@pytest.fixture
def dask_server(cluster, make_server):
    """`deformreg serve` on the cluster, once both workers are up (a previous test may have killed one)."""
    _wait_for_workers(cluster)

    def make(**env):
        server = make_server(DEFORMREG_EXECUTOR=cluster.scheduler_address.replace("tcp://", "dask://"),
                             log_level="info", **env)
        with server.client() as c:
            deadline = time.monotonic() + 60
            while c.get("/readyz").status_code != 200 or c.get("/healthz").json()["workers"] != WORKERS:
                assert time.monotonic() < deadline, (f"the service sees {c.get('/healthz').json()['workers']} "
                                                     f"Dask worker threads; the scheduler: {_worker_states(cluster)}")
                time.sleep(0.1)
        return server
    return make


def _worker_states(cluster) -> dict[str, str]:
    return {address: ws.status.name for address, ws in list(cluster.scheduler.workers.items())}


def _wait_for_workers(cluster, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while list(_worker_states(cluster).values()).count("running") < WORKERS:
        assert time.monotonic() < deadline, f"Dask workers: {_worker_states(cluster)}"
        time.sleep(0.1)


def _dask_leftovers(cluster) -> list[str]:
    """This service's stop events and variables still held by the scheduler (they are removed after each job)."""
    events = cluster.scheduler.extensions["events"]._events
    variables = cluster.scheduler.extensions["variables"].variables
    return [name for name in [*events, *variables] if str(name).startswith("deformreg-")]


def _worker_pids(cluster) -> set[int]:
    return {ws.pid for ws in cluster.scheduler.workers.values()}


def _dask_worker_pid(server, job_id: str) -> int:
    deadline = time.monotonic() + 10
    while (pid := server.worker_pid(job_id)) is None:
        assert time.monotonic() < deadline, "the job's Dask worker pid never reached the store"
        time.sleep(0.05)
    return pid


def test_job_end_to_end_with_progress(cluster, dask_server, make_server):
    server = dask_server()
    with server.client() as c:
        src, tgt = upload_pair(c)
        job = submit(c, src, tgt, MEDIUM)
        running = wait_running_with_progress(c, job["id"])
        assert 0 <= running["progress"]["fraction"] < 1
        assert _dask_worker_pid(server, job["id"]) in _worker_pids(cluster)  # it ran on the cluster
        seen = [running["progress"]["fraction"]]
        while (now := c.get(f"/v1/jobs/{job['id']}").json())["status"] == "running":
            seen.append(now["progress"]["fraction"])
            time.sleep(0.05)
        assert now["status"] == "succeeded", now
        assert now["progress"]["fraction"] == 1.0 and seen == sorted(seen)
        glb = c.get(now["links"]["result_glb"])
        doc = c.get(now["links"]["result_json"])
        assert glb.status_code == 200 and doc.status_code == 200
        assert glb.headers["etag"].strip('"') == hashlib.sha256(glb.content).hexdigest()
        mesh = load_glb(glb.content)
        vertices = np.asarray(doc.json()["vertices"])
        assert vertices.shape == (642, 3) and np.allclose(mesh.vertices, vertices, atol=1e-6)
        assert np.sqrt(np.mean(np.asarray(doc.json()["correspondences"]["weights"]) > 0)) > 0.9
        assert now["metrics"]["iterations"] > 0
    assert (server.data_dir / "jobs" / job["id"] / "result.glb").read_bytes() == glb.content

    # the same job on the local pool: the same function, hence the same bytes
    local = make_server(server.data_dir.parent / "local", DEFORMREG_WORKERS=1)
    with local.client() as c:
        src, tgt = upload_pair(c)
        same = wait_for(c, submit(c, src, tgt, MEDIUM)["id"])
        assert c.get(same["links"]["result_glb"]).content == glb.content


def test_cancel_on_dask(cluster, dask_server):
    server = dask_server()
    with server.client() as c:
        src, tgt = upload_pair(c)
        running = submit(c, src, tgt, ENDLESS)
        wait_running_with_progress(c, running["id"])
        t0 = time.monotonic()
        r = c.delete(f"/v1/jobs/{running['id']}")
        assert r.status_code == 202 and r.json()["cancel_requested"] is True
        done = wait_for(c, running["id"], timeout=20)
        elapsed = time.monotonic() - t0
        assert done["status"] == "cancelled" and done["error"] is None
        assert elapsed < 5, f"cancellation took {elapsed:.1f} s"  # at the next iteration, not via a kill
        assert c.get(done["links"]["result_glb"]).status_code == 409
        assert "killing" not in server.log_path.read_text()
        # both workers are free: two jobs at once run and succeed
        jobs = [submit(c, src, tgt, FAST)["id"] for _ in range(2)]
        assert [wait_for(c, j)["status"] for j in jobs] == ["succeeded", "succeeded"]
        assert c.get("/healthz").json()["busy_workers"] == 0
    deadline = time.monotonic() + 10
    while _dask_leftovers(cluster):
        assert time.monotonic() < deadline, _dask_leftovers(cluster)
        time.sleep(0.1)


def test_a_killed_dask_worker_is_retried(cluster, dask_server):
    """SIGKILL the worker process mid-job. The scheduler (allowed-failures 3, Dask's default) starts the task
    again on the other worker; the service sees the second start, counts it as the lost attempt and runs
    the job again under its own max_attempts."""
    assert cluster.scheduler.allowed_failures > 0
    server = dask_server(DEFORMREG_MAX_ATTEMPTS=2)
    with server.client() as c:
        src, tgt = upload_pair(c)
        job = submit(c, src, tgt, MEDIUM)
        wait_running_with_progress(c, job["id"])
        first = _dask_worker_pid(server, job["id"])
        os.kill(first, signal.SIGKILL)
        done = wait_for(c, job["id"], timeout=90)
        assert done["status"] == "succeeded" and done["attempts"] == 2, done
        assert server.worker_pid(job["id"]) not in (None, first)  # the second attempt ran in another process
        assert "was lost" in server.log_path.read_text()


def test_a_killed_dask_worker_fails_the_job_when_no_attempt_is_left(cluster, dask_server):
    """With the scheduler's allowed-failures at 0 (as docker/compose.yaml runs it) the task errs with
    KilledWorker at once; with max_attempts 1 the job fails, saying which worker died."""
    _wait_for_workers(cluster)
    before = cluster.scheduler.allowed_failures
    cluster.scheduler.allowed_failures = 0
    try:
        server = dask_server(DEFORMREG_MAX_ATTEMPTS=1)
        with server.client() as c:
            src, tgt = upload_pair(c)
            victim = submit(c, src, tgt, ENDLESS)
            wait_running_with_progress(c, victim["id"])
            os.kill(_dask_worker_pid(server, victim["id"]), signal.SIGKILL)
            failed = wait_for(c, victim["id"], timeout=30)
            assert failed["status"] == "failed" and failed["error"]["code"] == "worker_died", failed
            assert "Dask worker tcp://127.0.0.1:" in failed["error"]["detail"], failed["error"]
            assert "gave up after 1 attempt" in failed["error"]["detail"]
            assert wait_for(c, submit(c, src, tgt, FAST)["id"], timeout=60)["status"] == "succeeded"
    finally:
        cluster.scheduler.allowed_failures = before


def _busy(dask_worker) -> int:
    return sum(ts.state in ("executing", "cancelled", "long-running") for ts in dask_worker.state.tasks.values())


def _executing(cluster) -> dict[str, int]:
    """Tasks each worker process is running right now, by its own state: a task the scheduler released
    ("cancelled") keeps its thread until the function returns."""
    with distributed.Client(cluster, set_as_default=False) as client:
        return client.run(_busy)


def test_a_crashed_service_leaves_no_solve_running_on_the_cluster(cluster, dask_server):
    """SIGKILL the service mid-job: the scheduler drops its client's tasks, and the solve on the worker sees
    its task released at its next iteration and ends, rather than running on for minutes."""
    _wait_for_workers(cluster)
    server = dask_server()
    with server.client() as c:
        src, tgt = upload_pair(c)
        job = submit(c, src, tgt, ENDLESS)
        wait_running_with_progress(c, job["id"])
    assert sum(_executing(cluster).values()) == 1
    t0 = time.monotonic()
    server.kill_hard()
    while sum(_executing(cluster).values()):
        assert time.monotonic() - t0 < 3, f"still solving on the cluster: {_executing(cluster)}"
        time.sleep(0.1)


def test_a_job_that_ignores_its_timeout_gets_its_dask_worker_restarted(cluster, dask_server):
    """Timeout, then no progress callback within the grace period (a long set-up): the job's task is cancelled
    and its worker restarted through its nanny; the job fails with the timeout and the cluster runs the next."""
    from .helpers import squashed

    _wait_for_workers(cluster)
    server = dask_server(DEFORMREG_JOB_TIMEOUT_S=0.2, DEFORMREG_KILL_GRACE_S=0.2)
    big = sphere(6)  # 40962 vertices: without rigid steps, the set-up before the first callback takes seconds
    with server.client() as c:
        src, tgt = upload_pair(c, big, squashed(big))
        job = submit(c, src, tgt, {"node_spacing": 0.003, "rigid_prealign": False})
        pid = _dask_worker_pid(server, job["id"])
        done = wait_for(c, job["id"], timeout=60)
        assert done["status"] == "failed" and done["error"]["code"] == "timeout", done
        assert "(restarted by its nanny)" in server.log_path.read_text()
        deadline = time.monotonic() + 30
        while pid in _worker_pids(cluster) or len(cluster.scheduler.workers) < WORKERS:
            assert time.monotonic() < deadline, "the worker was not restarted"
            time.sleep(0.1)
        small_src, small_tgt = upload_pair(c)
        nxt = wait_for(c, submit(c, small_src, small_tgt, FAST)["id"])  # a restarted worker runs it
        assert nxt["status"] == "succeeded" or nxt["error"]["code"] == "timeout", nxt  # 0.2 s, under load
        assert c.get("/healthz").json()["busy_workers"] == 0


def test_sequence_job_on_dask(cluster, dask_server):
    """A sequence job (template + frames) runs on the cluster the same way: progress in frames, the frames'
    ground truth met, the animated GLB's morph targets equal to the per-frame result."""
    from service.exports.gltf_animation import accessor_array, read_glb

    from .test_sequence_jobs import SEQ_FAST, _poll, _pose, _upload

    _wait_for_workers(cluster)
    server = dask_server()
    template = sphere(2)
    poses = [_pose(template, k) for k in range(4)]
    diagonal = float(np.linalg.norm(np.ptp(template.vertices, axis=0)))
    with server.client() as c:
        tid = _upload(c, template, "template.ply")
        fids = [_upload(c, p, f"frame{k}.ply") for k, p in enumerate(poses)]
        r = c.post("/v1/sequence-jobs", json={"template": tid, "frames": fids, "params": SEQ_FAST})
        assert r.status_code == 202, r.text
        done, seen = _poll(c, r.json()["id"])
        assert done["status"] == "succeeded", done
        assert server.worker_pid(done["id"]) in _worker_pids(cluster)
        assert seen and [p["frames_done"] for p in seen] == sorted(p["frames_done"] for p in seen)
        assert done["progress"]["frames_done"] == 4 and done["progress"]["fraction"] == 1.0
        doc = c.get(done["links"]["result_json"]).json()
        for k, (frame, pose) in enumerate(zip(doc["frames"], poses)):
            error = np.linalg.norm(np.asarray(frame["vertices"]) - pose.vertices, axis=1).mean() / diagonal
            assert error < 0.01, f"frame {k}: mean error {100 * error:.2f} % of the diagonal"
        gltf, binary = read_glb(c.get(done["links"]["result_glb"]).content)
        prim = gltf["meshes"][0]["primitives"][0]
        base = accessor_array(gltf, binary, prim["attributes"]["POSITION"])
        for k, target in enumerate(prim["targets"]):
            morphed = base + accessor_array(gltf, binary, target["POSITION"])
            np.testing.assert_allclose(morphed, doc["frames"][k]["vertices"], atol=1e-5)


def _cluster_on(port: int, workers: int = 1):
    """A LocalCluster whose scheduler listens on `port` (this process's environment kept as it was)."""
    import dask

    saved = dict(os.environ)
    try:
        with dask.config.set({"distributed.deploy.lost-worker-timeout": "1h"}):
            return distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                            dashboard_address=":0", host="127.0.0.1", scheduler_port=port)
    finally:
        os.environ.clear()
        os.environ.update(saved)


def test_a_scheduler_that_is_not_there_yet_and_then_restarts(make_server):
    """The service starts before its scheduler: not ready (503), jobs are accepted and stay queued; once a
    scheduler listens on the address, the service connects and runs them. The scheduler is then replaced
    by a new one on the same address: the service reconnects, subscribes to the new one's job events
    (progress is seen again) and runs the next job."""
    from .helpers import free_port

    port = free_port()
    server = make_server(DEFORMREG_EXECUTOR=f"dask://127.0.0.1:{port}", DEFORMREG_DASK_CONNECT_TIMEOUT_S=1,
                         log_level="info")
    with server.client() as c:
        assert c.get("/readyz").status_code == 503 and c.get("/healthz").json()["workers"] == 0
        src, tgt = upload_pair(c)
        job = submit(c, src, tgt, FAST)
        time.sleep(1.5)
        assert c.get(f"/v1/jobs/{job['id']}").json()["status"] == "queued"
        first = _cluster_on(port)
        try:
            done = wait_for(c, job["id"], timeout=60)
            assert done["status"] == "succeeded" and done["attempts"] == 1, done
            assert c.get("/readyz").status_code == 200 and c.get("/healthz").json()["workers"] == 1
        finally:
            first.close()
        second = _cluster_on(port)
        try:
            deadline = time.monotonic() + 60
            while c.get("/readyz").status_code != 200 or c.get("/healthz").json()["workers"] != 1:
                assert time.monotonic() < deadline, "the service did not reconnect"
                time.sleep(0.1)
            nxt = submit(c, src, tgt, MEDIUM)
            assert wait_running_with_progress(c, nxt["id"], timeout=30)["progress"]["fraction"] < 1
            assert wait_for(c, nxt["id"], timeout=60)["status"] == "succeeded"
            assert "is a new one" in server.log_path.read_text()
        finally:
            second.close()
