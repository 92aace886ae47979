"""Request bodies against the real server: every body over its limit is 413, chunked or not."""
from __future__ import annotations

import socket

from .helpers import PROBLEM_JSON


def _raw(server, request: bytes, timeout: float = 10.0) -> bytes:
    with socket.create_connection(("127.0.0.1", server.port), timeout=timeout) as s:
        s.sendall(request)
        out = b""
        while True:
            try:
                data = s.recv(65536)
            except socket.timeout:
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
