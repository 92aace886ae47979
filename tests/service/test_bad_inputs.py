"""Bad inputs get a 4xx problem+json with a clear detail: never a 500, never a file outside the data dir."""
from __future__ import annotations

import json

import numpy as np
import pytest

from .helpers import FAST, PROBLEM_JSON, files_under, ply_bytes, sphere, submit, upload, upload_pair, wait_for


def _assert_problem(r, status):
    assert r.status_code == status, (r.status_code, r.text)
    assert r.headers["content-type"].startswith(PROBLEM_JSON), r.headers
    body = r.json()
    assert body["status"] == status and body["title"] and body["detail"], body
    return body


def _binary_ply() -> bytes:
    return sphere(2).export(file_type="ply", encoding="binary")


def _glb_with_external_buffer() -> bytes:
    gltf = {"asset": {"version": "2.0"}, "buffers": [{"uri": "../../../../etc/passwd", "byteLength": 36}],
            "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36}],
            "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"}],
            "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "mode": 0}]}],
            "nodes": [{"mesh": 0}], "scenes": [{"nodes": [0]}], "scene": 0}
    return json.dumps(gltf).encode()


def _off_out_of_range() -> bytes:
    return b"OFF\n4 2 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 1 99\n"


UPLOADS = {
    # name: (filename, content, expected status, a word the detail must contain)
    "garbage bytes as ply": ("mesh.ply", bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8)),
                             422, "PLY"),
    "garbage bytes, no extension": ("blob", b"\x00\x01\x02garbage" * 100, 415, "recognised"),
    "truncated binary ply": ("mesh.ply", _binary_ply()[: len(_binary_ply()) // 2], 422, "PLY"),
    "truncated glb": ("mesh.glb", sphere(2).export(file_type="glb")[:400], 422, "GLB"),
    "empty file": ("mesh.ply", b"", 422, "empty"),
    "nan coordinates (obj)": ("m.obj", b"v 0 0 0\nv 1 0 0\nv 0 nan 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\n", 422, "NaN"),
    "inf coordinates (xyz)": ("p.xyz", b"0 0 0\n1 0 0\n0 1 0\n0 0 inf\n1 1 1\n", 422, "infinite"),
    "out-of-range faces (off)": ("m.off", _off_out_of_range(), 422, "face"),
    "too few points": ("p.xyz", b"0 0 0\n1 0 0\n0 1 0\n", 422, "at least"),
    "coincident points": ("p.xyz", b"1 1 1\n" * 10, 422, "coincide"),
    "non-numeric xyz": ("p.xyz", b"1 2 3\na b c\n4 5 6\n7 8 9\n", 422, "numeric"),
    "unknown extension": ("mesh.exe", ply_bytes(sphere(2)), 415, "unsupported"),
    "gltf with an external buffer uri": ("evil.gltf", _glb_with_external_buffer(), 422, "external"),
    "too many vertices": ("big.xyz", b"\n".join(b"%d 0 %d" % (i, i % 7) for i in range(6000)), 422, "limit"),
}


@pytest.mark.parametrize("name", list(UPLOADS))
def test_bad_upload(shared_server, name):
    filename, content, status, word = UPLOADS[name]
    before = files_under(shared_server.data_dir.parent)
    with shared_server.client() as c:
        body = _assert_problem(upload(c, content, filename), status)
    assert word.lower() in body["detail"].lower(), body
    new = files_under(shared_server.data_dir.parent) - before
    assert all(shared_server.data_dir in p.parents for p in new), new
    # nothing of a rejected upload is kept: no geometry file, no temp file
    assert not [p for p in new if p.suffix in (".npz", ".part")], new


def test_oversized_upload_gets_413(shared_server):
    with shared_server.client() as c:
        _assert_problem(upload(c, b"0 0 0\n" * 50_000, "big.xyz"), 413)  # 300 kB > 200 kB
        # without a Content-Length the stream is cut off at the limit as it arrives
        def chunks():
            head = b'--b\r\nContent-Disposition: form-data; name="file"; filename="big.xyz"\r\n\r\n'
            yield head
            for _ in range(40):
                yield b"0 0 0\n" * 2000
            yield b"\r\n--b--\r\n"
        r = c.post("/v1/geometries", content=chunks(), headers={"content-type": "multipart/form-data; boundary=b"})
        _assert_problem(r, 413)
    assert not list((shared_server.data_dir / "tmp").iterdir())


@pytest.mark.parametrize("filename", ["../../x.ply", "/etc/x.ply", "..\\..\\x.ply", "a/../../../x.ply",
                                      "....//x.ply", ".ply", "x.ply\x00.txt"])
def test_hostile_filenames_are_never_paths(shared_server, filename):
    before = files_under(shared_server.data_dir.parent)
    with shared_server.client() as c:
        r = upload(c, ply_bytes(sphere(2)), filename)
    assert r.status_code in (201, 415), r.text
    if r.status_code == 201:
        assert "/" not in r.json()["filename"] and "\\" not in r.json()["filename"]
        assert not r.json()["filename"].startswith(".")
    else:
        _assert_problem(r, 415)
    new = files_under(shared_server.data_dir.parent) - before
    assert all(shared_server.data_dir in p.parents for p in new), new
    assert not [p for p in new if p.name.endswith("x.ply")]


def test_malformed_upload_requests(shared_server):
    with shared_server.client() as c:
        _assert_problem(c.post("/v1/geometries", content=b"0 0 0\n", headers={"content-type": "text/plain"}), 415)
        _assert_problem(c.post("/v1/geometries", files={"other": ("a.ply", b"ply")}), 422)
        _assert_problem(c.post("/v1/geometries", content=b"--b\r\nnot a part",
                               headers={"content-type": "multipart/form-data; boundary=b"}), 400)
        _assert_problem(c.post("/v1/geometries", content=b"x", headers={"content-type": "multipart/form-data"}), 400)


def test_unknown_ids_and_routes(shared_server):
    with shared_server.client() as c:
        for url in ("/v1/jobs/" + "0" * 32, "/v1/jobs/not-an-id", "/v1/jobs/..%2F..%2Fetc",
                    "/v1/jobs/" + "0" * 32 + "/result.glb", "/v1/jobs/" + "0" * 32 + "/result.json",
                    "/v1/geometries/" + "f" * 32, "/v1/geometries/nope", "/v1/nothing", "/nothing"):
            _assert_problem(c.get(url), 404)
        _assert_problem(c.delete("/v1/jobs/" + "0" * 32), 404)
        _assert_problem(c.delete("/v1/geometries/" + "0" * 32), 404)
        _assert_problem(c.put("/v1/jobs"), 405)


@pytest.fixture(scope="module")
def pair(shared_server):
    with shared_server.client() as c:
        return upload_pair(c)


def test_bad_job_requests(shared_server, pair):
    src, tgt = pair
    cases = {
        "malformed json": (b'{"source": ', 422),
        "not an object": (b"[1, 2, 3]", 422),
        "missing target": (json.dumps({"source": src}).encode(), 422),
        "unknown top-level field": (json.dumps({"source": src, "target": tgt, "colour": "red"}).encode(), 422),
        "unknown param": (json.dumps({"source": src, "target": tgt, "params": {"speed": 11}}).encode(), 422),
        "param out of range": (json.dumps({"source": src, "target": tgt,
                                           "params": {"max_iterations": -1}}).encode(), 422),
        "param of the wrong type": (json.dumps({"source": src, "target": tgt,
                                                "params": {"max_iterations": "many"}}).encode(), 422),
        "inconsistent params": (json.dumps({"source": src, "target": tgt,
                                            "params": {"stiffness_start": 1, "stiffness_end": 10}}).encode(), 422),
        "unknown source": (json.dumps({"source": "0" * 32, "target": tgt}).encode(), 404),
        "hostile geometry id": (json.dumps({"source": "../../etc/passwd", "target": tgt}).encode(), 404),
        "landmark index out of range": (json.dumps({"source": src, "target": tgt, "landmarks": {
            "source_indices": [10_000], "target_points": [[0, 0, 0]]}}).encode(), 422),
        "landmark lengths differ": (json.dumps({"source": src, "target": tgt, "landmarks": {
            "source_indices": [1, 2], "target_points": [[0, 0, 0]]}}).encode(), 422),
        "landmark NaN": (b'{"source": "%s", "target": "%s", "landmarks": {"source_indices": [1], '
                         b'"target_points": [[NaN, 0, 0]]}}' % (src.encode(), tgt.encode()), 422),
        "landmark beyond the coordinate bound": (json.dumps({"source": src, "target": tgt, "landmarks": {
            "source_indices": [1], "target_points": [[1e300, 0, 0]]}}).encode(), 422),
        "landmark point of 2 values": (json.dumps({"source": src, "target": tgt, "landmarks": {
            "source_indices": [1], "target_points": [[0, 0]]}}).encode(), 422),
    }
    with shared_server.client() as c:
        for name, (content, status) in cases.items():
            r = c.post("/v1/jobs", content=content, headers={"content-type": "application/json"})
            body = _assert_problem(r, status)
            assert name and body["detail"]
        for params in ({"limit": 0}, {"limit": 10_000}, {"cursor": "abc"}, {"status": "bogus"}):
            _assert_problem(c.get("/v1/jobs", params=params), 422)
        typo = {"source": src, "target": tgt, "params": {"stifness_end": 0.1}, "landmark": None}
        body = _assert_problem(c.post("/v1/jobs", json=typo), 422)
        assert "params.stifness_end: Extra inputs are not permitted (did you mean 'stiffness_end'?)" in body["detail"]
        assert "(did you mean 'landmarks'?)" in body["detail"]
        assert all("did you mean" not in e["msg"] for e in _assert_problem(c.post("/v1/jobs", json={
            "source": src, "target": tgt, "params": {"speed": 11}}), 422)["errors"])


def test_finished_job_cannot_be_cancelled(shared_server, pair):
    with shared_server.client() as c:
        job = wait_for(c, submit(c, *pair, FAST)["id"])
        assert job["status"] == "succeeded"
        _assert_problem(c.delete(f"/v1/jobs/{job['id']}", params={"cancel_only": "true"}), 409)
        _assert_problem(c.delete(f"/v1/jobs/{job['id']}", params={"cancel_only": "maybe"}), 422)
        assert c.delete(f"/v1/jobs/{job['id']}").status_code == 204  # without cancel_only: deleted



def test_oversized_json_body_gets_413(shared_server, pair):
    src, tgt = pair
    big = {"source": src, "target": tgt,
           "landmarks": {"source_indices": [1] * 20_000, "target_points": [[0.0, 0.0, 0.0]] * 20_000}}
    with shared_server.client() as c:
        _assert_problem(c.post("/v1/jobs", json=big), 413)

        def chunks():
            data = json.dumps(big).encode()
            for i in range(0, len(data), 8192):
                yield data[i:i + 8192]
        r = c.post("/v1/jobs", content=chunks(), headers={"content-type": "application/json"})
        assert r.status_code in (400, 413) and r.headers["content-type"] == PROBLEM_JSON
