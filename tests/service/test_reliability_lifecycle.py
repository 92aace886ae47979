"""SIGTERM: no job starts after it, running jobs get SHUTDOWN_GRACE_S (a stalled upload does not hold the
server longer), what is still running then is queued again without counting as an attempt."""
from __future__ import annotations

import signal
import socket
import time

from .helpers import FAST, MEDIUM, submit, upload_pair, wait_running_with_progress


def test_sigterm_stops_dispatching_at_once_and_ends_within_the_grace(make_server):
    grace = 6.0
    server = make_server(DEFORMREG_WORKERS=1, DEFORMREG_SHUTDOWN_GRACE_S=grace, DEFORMREG_BODY_TIMEOUT_S=120)
    with server.client() as c:
        src, tgt = upload_pair(c)
        running = submit(c, src, tgt, MEDIUM)
        queued = submit(c, src, tgt, FAST)
        wait_running_with_progress(c, running["id"])
    stalled = socket.create_connection(("127.0.0.1", server.port), timeout=30)  # an upload that never ends
    stalled.sendall(b"POST /v1/geometries HTTP/1.1\r\nHost: x\r\nContent-Length: 1000000\r\n"
                    b"Content-Type: multipart/form-data; boundary=b\r\n\r\n--b\r\n")
    time.sleep(0.3)
    t0 = time.monotonic()
    server.proc.send_signal(signal.SIGTERM)
    assert server.proc.wait(grace + 10) in (0, -signal.SIGTERM)
    took = time.monotonic() - t0
    stalled.close()
    print(f"SIGTERM to exit: {took:.1f} s (grace {grace:g} s)")
    assert took < grace + 4, took
    log = server.log_path.read_text()
    assert "Traceback" not in log and "never retrieved" not in log, log
    with server.db() as db:
        rows = dict((r[0], r[1:]) for r in db.execute("SELECT id, status, attempts, started_at FROM jobs"))
    # the queued job was never claimed after the signal, though the running one left its slot free
    assert rows[queued["id"]] == ("queued", 0, None), rows[queued["id"]]
    status, attempts, _ = rows[running["id"]]
    # the running job finished within the grace, or was queued again with its attempt given back
    assert (status, attempts) in (("succeeded", 1), ("queued", 0)), rows[running["id"]]
    assert list((server.data_dir / "tmp").glob("upload-*.part")) == []



def test_the_shutdown_discards_the_uploads_it_cut_off(tmp_path):
    """The app's shutdown deletes tmp/upload-*.part (uploads a cancelled connection left; the loop can end before
    their own cleanup runs) and keeps the stored geometries."""
    from .helpers import ply_bytes, run_app, sphere

    kept = {}

    async def scenario(client):
        response = await client.post("/v1/geometries", files={"file": ("s.ply", ply_bytes(sphere(2)))})
        assert response.status_code == 201, response.text
        kept["geometries"] = sorted(p.name for p in (tmp_path / "data" / "geometries").iterdir())
        (tmp_path / "data" / "tmp" / "upload-open-abc.part").write_bytes(b"--b\r\n")

    run_app(tmp_path, scenario)
    assert list((tmp_path / "data" / "tmp").glob("upload-*.part")) == []
    assert sorted(p.name for p in (tmp_path / "data" / "geometries").iterdir()) == kept["geometries"] != []
