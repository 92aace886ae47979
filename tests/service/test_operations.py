"""Operations: /readyz, /metrics (Prometheus text), JSON logs with the job id, graceful shutdown on SIGTERM."""
from __future__ import annotations

import json
import os
import re
import signal
import sqlite3

import httpx

from .helpers import ENDLESS, FAST, MEDIUM, submit, upload_pair, wait_for, wait_running_with_progress


def _metric(text: str, name: str, **labels) -> float:
    label = ",".join(f'{k}="{v}"' for k, v in labels.items())
    pattern = rf"^{re.escape(name)}{re.escape('{' + label + '}') if label else ''} (\S+)$"
    m = re.search(pattern, text, re.MULTILINE)
    assert m, f"{name} {labels} not in:\n{text}"
    return float(m.group(1))


def test_readyz_metrics_and_json_logs(make_server):
    server = make_server(log_level="info", DEFORMREG_WORKERS=1, DEFORMREG_LOG_FORMAT="json",
                         DEFORMREG_API_KEYS='["k"]', DEFORMREG_OPERATOR_KEY="op")
    assert httpx.get(f"{server.url}/readyz").json() == {"status": "ready"}  # open, like /healthz
    with server.client(headers={"X-API-Key": "k"}) as c:
        src, tgt = upload_pair(c)
        job = wait_for(c, submit(c, src, tgt, FAST)["id"])
        assert job["status"] == "succeeded"
        running = submit(c, src, tgt, ENDLESS)
        queued = submit(c, src, tgt, FAST)
        wait_running_with_progress(c, running["id"])
        # solver processes run niced, so the event loop gets the CPU first (status calls stay fast under load)
        assert os.getpriority(os.PRIO_PROCESS, server.worker_pid(running["id"])) >= 10
        assert httpx.get(f"{server.url}/metrics").status_code == 401  # with API keys: the operator's key only
        r = httpx.get(f"{server.url}/metrics", headers={"X-API-Key": "op"})
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain; version=0.0.4")
        text = r.text
        assert "# TYPE deformreg_jobs gauge" in text and "# TYPE deformreg_job_duration_seconds histogram" in text
        assert _metric(text, "deformreg_jobs", state="succeeded") == 1
        assert _metric(text, "deformreg_jobs", state="running") == 1
        assert _metric(text, "deformreg_queue_length") == 1
        assert _metric(text, "deformreg_busy_workers") == 1 and _metric(text, "deformreg_workers") == 1
        assert _metric(text, "deformreg_job_duration_seconds_count", status="succeeded") == 1
        assert _metric(text, "deformreg_job_duration_seconds_bucket", status="succeeded", le="+Inf") == 1
        assert 0 < _metric(text, "deformreg_job_duration_seconds_sum", status="succeeded") < 60
        c.delete(f"/v1/jobs/{running['id']}")
        wait_for(c, queued["id"])

    lines = [json.loads(line) for line in server.log_path.read_text().splitlines() if line.startswith("{")]
    assert lines and all({"ts", "level", "logger", "msg"} <= set(line) for line in lines)
    events = {(line.get("event"), line.get("status")) for line in lines if line.get("job_id") == job["id"]}
    assert ("started", None) in events and ("finished", "succeeded") in events, lines
    finished = [line for line in lines if line.get("job_id") == job["id"] and line.get("event") == "finished"]
    assert finished[0]["duration_s"] >= 0
    assert any(line.get("job_id") == running["id"] and line.get("status") == "cancelled" for line in lines)


def test_sigterm_lets_the_running_job_finish_within_the_grace(make_server):
    server = make_server(DEFORMREG_WORKERS=1, DEFORMREG_SHUTDOWN_GRACE_S=60)
    with server.client() as c:
        src, tgt = upload_pair(c)
        job = submit(c, src, tgt, MEDIUM)
        wait_running_with_progress(c, job["id"])
        queued = submit(c, src, tgt, FAST)
    server.proc.send_signal(signal.SIGTERM)
    assert server.proc.wait(60) in (0, -signal.SIGTERM)
    with sqlite3.connect(server.data_dir / "jobs.sqlite3") as db:
        rows = dict(db.execute("SELECT id, status FROM jobs").fetchall())
    assert rows == {job["id"]: "succeeded", queued["id"]: "queued"}  # finished; the queued one was not started


def test_sigterm_past_the_grace_queues_the_running_job_again(make_server):
    server = make_server(DEFORMREG_WORKERS=1, DEFORMREG_SHUTDOWN_GRACE_S=0.5)
    with server.client() as c:
        src, tgt = upload_pair(c)
        job = submit(c, src, tgt, ENDLESS)
        wait_running_with_progress(c, job["id"])
    server.proc.send_signal(signal.SIGTERM)
    assert server.proc.wait(30) in (0, -signal.SIGTERM)
    assert "Traceback" not in server.log_path.read_text()
    with sqlite3.connect(server.data_dir / "jobs.sqlite3") as db:
        status, error = db.execute("SELECT status, error FROM jobs WHERE id = ?", (job["id"],)).fetchone()
    assert status == "queued" and json.loads(error)["code"] == "interrupted"  # committed before the exit
