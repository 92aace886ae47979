"""Request bodies against the real server: every body over its limit is 413, chunked or not; a body that
stalls is cut off with 408 (its socket and temp file released); uploads in flight are capped in all and
per key."""
from __future__ import annotations

import os
import socket
import time

import httpx

from .helpers import PROBLEM_JSON, ply_bytes, sphere, upload

SMALL = ply_bytes(sphere(2))


def _raw(server, request: bytes, timeout: float = 10.0) -> bytes:
    with socket.create_connection(("127.0.0.1", server.port), timeout=timeout) as s:
        s.sendall(request)
        out = b""
        while True:
            try:
                data = s.recv(65536)
            except TimeoutError:
                break
            if not data:
                break
            out += data
        return out


def _chunked(body: bytes, piece: int = 1000) -> bytes:
    out = b""
    for i in range(0, len(body), piece):
        part = body[i:i + piece]
        out += b"%x\r\n" % len(part) + part + b"\r\n"
    return out + b"0\r\n\r\n"


def test_a_chunked_json_body_over_the_limit_is_413(shared_server):
    limit = 100_000  # the shared server's MAX_REQUEST_BYTES
    body = b'{"source": "' + b"a" * (limit + 10) + b'"}'
    head = (b"POST /v1/jobs HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Transfer-Encoding: chunked\r\nConnection: close\r\n\r\n")
    reply = _raw(shared_server, head + _chunked(body))
    status_line, _, rest = reply.partition(b"\r\n")
    assert b" 413 " in status_line, reply[:300]
    assert PROBLEM_JSON.encode() in rest and b"exceeds the limit of 100000 bytes" in rest
    # under the limit, chunked, it reaches the app (and is judged on its content)
    small = b'{"source": "nope", "target": "nope", "params": {}}'
    reply = _raw(shared_server, head + _chunked(small, 10))
    assert reply.split(b"\r\n", 1)[0].split()[1] in (b"404", b"422"), reply[:300]
    with shared_server.client() as c:
        assert c.get("/healthz").status_code == 200


def _open_stalled_upload(server, key: str | None, sent: int = 1024) -> socket.socket:
    """An upload that declares 1 MB and stops after `sent` bytes of its body."""
    boundary = b"b0undary"
    part = (b"--" + boundary + b'\r\nContent-Disposition: form-data; name="file"; filename="m.ply"\r\n'
            b"Content-Type: application/octet-stream\r\n\r\n")
    body = part + b"p" * (sent - len(part))
    head = (b"POST /v1/geometries HTTP/1.1\r\nHost: x\r\nContent-Length: 1000000\r\n"
            b"Content-Type: multipart/form-data; boundary=" + boundary + b"\r\n"
            + (b"X-API-Key: " + key.encode() + b"\r\n" if key else b"") + b"\r\n")
    s = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    s.sendall(head + body)
    return s


def _reply(s: socket.socket) -> bytes:
    out = b""
    while True:
        data = s.recv(65536)
        if not data:  # the server closed the connection
            return out
        out += data


def _fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def test_stalled_bodies_get_408_and_uploads_in_flight_are_capped(make_server):
    server = make_server(DEFORMREG_BODY_TIMEOUT_S=1.5, DEFORMREG_MAX_CONCURRENT_UPLOADS=4,
                         DEFORMREG_MAX_CONCURRENT_UPLOADS_PER_KEY=2, DEFORMREG_API_KEYS='["k1","k2","k3"]')
    with httpx.Client(base_url=server.url, headers={"X-API-Key": "k1"}) as c:
        assert upload(c, SMALL).status_code == 201  # the parser process exists: fds settle
    baseline = _fds(server.proc.pid)
    t0 = time.monotonic()
    stalled = [_open_stalled_upload(server, k) for k in ("k1", "k1", "k2", "k2")]
    time.sleep(0.3)
    assert len(list((server.data_dir / "tmp").glob("upload-*.part"))) == 4
    with httpx.Client(base_url=server.url) as c:
        r = c.post("/v1/geometries", headers={"X-API-Key": "k3"}, files={"file": ("m.ply", SMALL)})
        assert r.status_code == 503 and r.headers["retry-after"], r.text  # 4 in flight: the most in all
    # a JSON body that stalls gets its 408 as well
    json_stall = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    json_stall.sendall(b"POST /v1/jobs HTTP/1.1\r\nHost: x\r\nX-API-Key: k3\r\nContent-Type: application/json\r\n"
                       b"Content-Length: 5000\r\n\r\n{\"source\": ")
    replies = [_reply(s) for s in (*stalled, json_stall)]
    took = time.monotonic() - t0
    for reply in replies:
        assert reply.startswith(b"HTTP/1.1 408 "), reply[:200]
        assert PROBLEM_JSON.encode() in reply and b"no byte of the request body arrived" in reply
    assert took < 6, took
    for s in (*stalled, json_stall):
        s.close()
    deadline = time.monotonic() + 5
    while _fds(server.proc.pid) > baseline or list((server.data_dir / "tmp").glob("upload-*.part")):
        assert time.monotonic() < deadline, (baseline, _fds(server.proc.pid),
                                             list((server.data_dir / "tmp").iterdir()))
        time.sleep(0.1)
    # one key's cap: k1 with two uploads stalled has its third refused (429), k2 is served meanwhile
    stalled = [_open_stalled_upload(server, "k1") for _ in range(2)]
    time.sleep(0.3)
    with httpx.Client(base_url=server.url) as c:
        r = c.post("/v1/geometries", headers={"X-API-Key": "k1"}, files={"file": ("m.ply", SMALL)})
        assert r.status_code == 429 and r.headers["retry-after"], r.text
        assert r.headers["content-type"].startswith(PROBLEM_JSON)
        r = c.post("/v1/geometries", headers={"X-API-Key": "k2"}, files={"file": ("m.ply", SMALL)})
        assert r.status_code == 201, r.text
    for s in stalled:
        s.close()
