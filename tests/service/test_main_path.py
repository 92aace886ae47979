"""Upload, submit, poll, download: the results are reloaded and checked against the source."""
from __future__ import annotations

import json
import struct

import numpy as np
import trimesh

from .helpers import (
    ENDLESS,
    FAST,
    load_glb,
    long_pair,
    ply_bytes,
    sphere,
    squashed,
    submit,
    upload,
    upload_pair,
    wait_for,
)


def _glb_json_chunk(data: bytes) -> dict:
    length = struct.unpack("<I", data[12:16])[0]
    return json.loads(data[20:20 + length])


def test_mesh_job_end_to_end(shared_server):
    source = sphere()
    with shared_server.client() as c:
        src_id, tgt_id = upload_pair(c, source, squashed(source))
        geom = c.get(f"/v1/geometries/{src_id}").json()
        assert geom["kind"] == "mesh" and geom["num_vertices"] == len(source.vertices)
        assert geom["num_faces"] == len(source.faces)

        r = c.post("/v1/jobs", json={"source": src_id, "target": tgt_id, "params": FAST})
        assert r.status_code == 202
        job = r.json()
        assert r.headers["location"] == f"/v1/jobs/{job['id']}"
        assert job["status"] == "queued"
        early = c.get(f"/v1/jobs/{job['id']}/result.glb")
        if early.status_code != 200:  # the job may already have finished on a fast machine
            assert early.status_code == 409
            assert early.headers["content-type"].startswith("application/problem+json")

        polled = c.get(job["links"]["self"])
        if polled.json()["status"] in ("queued", "running"):
            assert int(polled.headers["retry-after"]) >= 1
        done = wait_for(c, job["id"])
        assert done["status"] == "succeeded", done
        assert "retry-after" not in c.get(job["links"]["self"]).headers
        assert done["progress"]["fraction"] == 1.0
        assert done["metrics"]["num_vertices"] == len(source.vertices)

        glb = c.get(done["links"]["result_glb"])
        assert glb.status_code == 200 and glb.headers["content-type"] == "model/gltf-binary"
        mesh = load_glb(glb.content)
        assert isinstance(mesh, trimesh.Trimesh)
        assert len(mesh.vertices) == len(source.vertices)
        np.testing.assert_array_equal(mesh.faces, source.faces)

        res = c.get(done["links"]["result_json"])
        assert res.status_code == 200
        doc = res.json()
        vertices = np.asarray(doc["vertices"])
        assert vertices.shape == (len(source.vertices), 3)
        assert np.asarray(doc["correspondences"]["target_points"]).shape == vertices.shape
        weights = np.asarray(doc["correspondences"]["weights"])
        assert weights.shape == (len(source.vertices),) and ((weights >= 0) & (weights <= 1)).all()
        assert doc["metrics"]["num_vertices"] == len(source.vertices)
        # same order in both files, and the deformation moved the source towards the target
        np.testing.assert_allclose(mesh.vertices, vertices, atol=1e-5)
        target = squashed(source)
        assert np.linalg.norm(vertices - target.vertices, axis=1).mean() < \
            np.linalg.norm(source.vertices - target.vertices, axis=1).mean()

        for url in (done["links"]["result_glb"], done["links"]["result_json"]):
            first = c.get(url)
            etag = first.headers["etag"]
            assert etag.startswith('"') and len(etag) > 10
            again = c.get(url, headers={"If-None-Match": etag})
            assert again.status_code == 304 and again.headers["etag"] == etag and again.content == b""
            assert c.get(url, headers={"If-None-Match": '"other"'}).status_code == 200


def test_point_cloud_job_writes_gltf_points(shared_server):
    rng = np.random.default_rng(3)
    points = sphere(3).vertices[rng.permutation(642)]
    xyz = "\n".join(f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in points).encode()
    with shared_server.client() as c:
        r = upload(c, xyz, "cloud.xyz")
        assert r.status_code == 201, r.text
        assert r.json()["kind"] == "points" and r.json()["num_faces"] == 0
        cloud_id = r.json()["id"]
        tgt_id = upload(c, ply_bytes(squashed(sphere())), "t.ply").json()["id"]
        job = wait_for(c, submit(c, cloud_id, tgt_id, FAST)["id"])
        assert job["status"] == "succeeded", job
        data = c.get(job["links"]["result_glb"]).content
        prims = _glb_json_chunk(data)["meshes"][0]["primitives"]
        assert [p["mode"] for p in prims] == [0]  # glTF POINTS
        cloud = load_glb(data)
        assert isinstance(cloud, trimesh.PointCloud) and len(cloud.vertices) == len(points)
        doc = c.get(job["links"]["result_json"]).json()
        np.testing.assert_allclose(cloud.vertices, doc["vertices"], atol=1e-5)


def test_landmarks_idempotency_and_listing(shared_server):
    source = sphere()
    with shared_server.client() as c:
        src_id, tgt_id = upload_pair(c, source, squashed(source))
        body = {"source": src_id, "target": tgt_id, "params": FAST,
                "landmarks": {"source_indices": [0, 5], "target_points": [[0, 0, 1.0], [0.1, 0.2, 0.3]]}}
        first = c.post("/v1/jobs", json=body, headers={"Idempotency-Key": "abc-123"})
        assert first.status_code == 202 and first.json()["num_landmarks"] == 2
        replay = c.post("/v1/jobs", json=body, headers={"Idempotency-Key": "abc-123"})
        assert replay.status_code == 202 and replay.json()["id"] == first.json()["id"]
        assert replay.headers["idempotent-replayed"] == "true"
        other = c.post("/v1/jobs", json={**body, "params": {**FAST, "max_iterations": 6}},
                       headers={"Idempotency-Key": "abc-123"})
        assert other.status_code == 409 and other.headers["content-type"] == "application/problem+json"
        assert wait_for(c, first.json()["id"])["status"] == "succeeded"

        ids = {submit(c, src_id, tgt_id, FAST)["id"] for _ in range(3)} | {first.json()["id"]}
        seen: list[str] = []
        cursor = None
        while True:
            page = c.get("/v1/jobs", params={"limit": 2, **({"cursor": cursor} if cursor else {})}).json()
            assert len(page["items"]) <= 2
            seen += [j["id"] for j in page["items"]]
            cursor = page["next_cursor"]
            if cursor is None:
                break
        assert ids <= set(seen) and len(seen) == len(set(seen))
        for job_id in ids:
            wait_for(c, job_id)


def test_status_calls_stay_fast_while_workers_are_busy(shared_server):
    with shared_server.client() as c:
        src_id, tgt_id = long_pair(c, 4)  # still running when the latencies are measured and the jobs cancelled
        jobs = [submit(c, src_id, tgt_id, ENDLESS)["id"] for _ in range(2)]
        for job_id in jobs:
            wait_for(c, job_id, ("running",), predicate=lambda j: j["progress"] is not None)
        assert c.get("/healthz").json()["busy_workers"] == 2
        timings = []
        for _ in range(50):
            r = c.get(f"/v1/jobs/{jobs[0]}")
            assert r.status_code == 200
            timings.append(r.elapsed.total_seconds())
        timings.sort()
        print(f"status latency with all workers busy: median {timings[25] * 1e3:.1f} ms, "
              f"p95 {timings[47] * 1e3:.1f} ms, max {timings[-1] * 1e3:.1f} ms")
        assert timings[25] < 0.1
        for job_id in jobs:
            c.delete(f"/v1/jobs/{job_id}")
        for job_id in jobs:
            assert wait_for(c, job_id, timeout=30)["status"] == "cancelled"


def _embedded_gltf(mesh) -> bytes:
    files = trimesh.exchange.gltf.export_gltf(trimesh.Scene(mesh), embed_buffers=True)
    return files["model.gltf"]


def test_every_supported_format_uploads(shared_server):
    mesh = sphere(2)
    n = len(mesh.vertices)
    cases = {
        "m.ply": (ply_bytes(mesh), n), "m.obj": (mesh.export(file_type="obj"), n),
        "m.off": (mesh.export(file_type="off"), n), "m.glb": (mesh.export(file_type="glb"), n),
        "m.gltf": (_embedded_gltf(mesh), n), "m.stl": (mesh.export(file_type="stl"), 3 * len(mesh.faces)),
        "no-extension-ply": (ply_bytes(mesh), n), "M.PLY": (ply_bytes(mesh), n),
    }
    with shared_server.client() as c:
        for filename, (data, vertices) in cases.items():
            r = upload(c, data, filename)
            assert r.status_code == 201, (filename, r.text)
            body = r.json()
            assert body["kind"] == "mesh" and body["num_vertices"] == vertices, (filename, body)
            assert body["num_faces"] == len(mesh.faces)
            assert c.get(f"/v1/geometries/{body['id']}").json() == body
