"""API keys as tenants: each key sees only its own geometries and jobs; per-key job and storage limits."""
from __future__ import annotations

import hashlib

import httpx
import pytest

from .helpers import ENDLESS, FAST, PROBLEM_JSON, ply_bytes, sphere, submit, upload, upload_pair, wait_for

KEY_A, KEY_B, KEY_C = "key-alice-0123456789", "key-bob-9876543210", "key-carol-5555"
PLY = ply_bytes(sphere(2))
BIG_PLY = ply_bytes(sphere(5))  # 10242 vertices, about 390 kB
QUOTA = 1_000_000


def _problem(r: httpx.Response, status: int) -> dict:
    assert r.status_code == status, (r.status_code, r.text)
    assert r.headers["content-type"].startswith(PROBLEM_JSON), r.headers
    return r.json()


@pytest.fixture(scope="module")
def tenant_server(tmp_path_factory):
    from .helpers import Server

    root = tmp_path_factory.mktemp("tenants")
    (root / "data").mkdir()
    server = Server(data_dir=root / "data", log_path=root / "server.log", env={
        "DEFORMREG_WORKERS": "1", "DEFORMREG_API_KEYS": f'["{KEY_A}", "{KEY_B}", "{KEY_C}"]',
        "DEFORMREG_MAX_ACTIVE_JOBS_PER_KEY": "2",
        "DEFORMREG_MAX_STORED_BYTES_PER_KEY": str(QUOTA),
        "DEFORMREG_KILL_GRACE_S": "2"})
    server.start()
    yield server
    server.stop()


def test_every_v1_call_needs_a_valid_key(tenant_server):
    assert httpx.get(f"{tenant_server.url}/healthz").status_code == 200
    with tenant_server.client() as anon:
        calls = [("GET", "/v1/jobs"), ("POST", "/v1/jobs"), ("GET", "/v1/jobs/" + "0" * 32),
                 ("DELETE", "/v1/jobs/" + "0" * 32), ("GET", "/v1/jobs/" + "0" * 32 + "/result.glb"),
                 ("POST", "/v1/geometries"), ("GET", "/v1/geometries/" + "0" * 32)]
        for headers in ({}, {"X-API-Key": "wrong"}, {"Authorization": "Bearer wrong"},
                        {"Authorization": f"Basic {KEY_A}"}, {"X-API-Key": KEY_A[:-1]}):
            for method, url in calls:
                body = _problem(anon.request(method, url, headers=headers), 401)
                assert "API key" in body["detail"]
        assert anon.get("/v1/jobs", headers={"Authorization": f"Bearer {KEY_B}"}).status_code == 200
        assert anon.get("/v1/jobs", headers={"X-API-Key": KEY_A}).status_code == 200


def test_another_key_sees_nothing_of_mine(tenant_server):
    alice = tenant_server.client(headers={"X-API-Key": KEY_A})
    bob = tenant_server.client(headers={"Authorization": f"Bearer {KEY_B}"})
    with alice, bob:
        src, tgt = upload_pair(alice)
        job = wait_for(alice, submit(alice, src, tgt, FAST)["id"])
        assert job["status"] == "succeeded"
        running = submit(alice, src, tgt, ENDLESS)
        bob_src = upload(bob, PLY, "b.ply").json()["id"]

        # reading, listing, cancelling, downloading: as if the rows did not exist
        for url in (f"/v1/geometries/{src}", f"/v1/geometries/{src}/file.glb", f"/v1/jobs/{job['id']}",
                    job["links"]["result_glb"], job["links"]["result_json"], f"/v1/jobs/{job['id']}/preview.png",
                    f"/v1/jobs/{running['id']}"):
            foreign = _problem(bob.get(url), 404)
            unknown = _problem(bob.get(url.replace(src, "0" * 32).replace(job["id"], "0" * 32)
                                       .replace(running["id"], "0" * 32)), 404)
            assert foreign["title"] == unknown["title"]  # indistinguishable from an id that does not exist
        _problem(bob.delete(f"/v1/jobs/{running['id']}"), 404)
        _problem(bob.delete(f"/v1/geometries/{src}"), 404)
        listed = bob.get("/v1/jobs", params={"limit": 200}).json()["items"]
        assert not {j["id"] for j in listed} & {job["id"], running["id"]}
        # using Alice's geometry in a job: 404, whether as source or as target
        for body in ({"source": src, "target": tgt}, {"source": bob_src, "target": tgt},
                     {"source": src, "target": bob_src}):
            _problem(bob.post("/v1/jobs", json={**body, "params": FAST}), 404)

        # the same Idempotency-Key in two tenants names two different jobs
        first = alice.post("/v1/jobs", json={"source": src, "target": tgt, "params": FAST},
                           headers={"Idempotency-Key": "shared-key"})
        second = bob.post("/v1/jobs", json={"source": bob_src, "target": bob_src, "params": FAST},
                          headers={"Idempotency-Key": "shared-key"})
        assert first.status_code == 202 and second.status_code == 202, (first.text, second.text)
        assert first.json()["id"] != second.json()["id"] and "idempotent-replayed" not in second.headers

        # Alice still sees and controls her own
        assert alice.get(f"/v1/geometries/{src}").status_code == 200
        assert {job["id"], running["id"]} <= {j["id"] for j in alice.get("/v1/jobs").json()["items"]}
        assert alice.delete(f"/v1/jobs/{running['id']}").status_code in (200, 202)
        for j in (running["id"], first.json()["id"]):
            wait_for(alice, j, timeout=30)
        wait_for(bob, second.json()["id"], timeout=30)

    # only the keys' hashes are stored, never the keys
    digest = hashlib.sha256(KEY_A.encode()).hexdigest()
    with tenant_server.db() as db:
        owners = {r[0] for r in db.execute("SELECT owner FROM geometries WHERE id = ?", (src,))}
    assert owners == {digest}
    for path in tenant_server.data_dir.iterdir():
        if path.is_file():
            assert KEY_A.encode() not in path.read_bytes()


def test_per_key_limits_on_active_jobs_and_stored_bytes(tenant_server):
    alice = tenant_server.client(headers={"X-API-Key": KEY_A})
    bob = tenant_server.client(headers={"X-API-Key": KEY_B})
    with alice, bob:
        for j in alice.get("/v1/jobs", params={"limit": 200}).json()["items"]:
            wait_for(alice, j["id"], timeout=30)
        src = upload(alice, PLY).json()["id"]
        busy = [submit(alice, src, src, ENDLESS)["id"] for _ in range(2)]
        body = _problem(alice.post("/v1/jobs", json={"source": src, "target": src, "params": FAST}), 429)
        assert "2 queued or running" in body["detail"]
        bob_src = upload(bob, PLY).json()["id"]
        bobs = submit(bob, bob_src, bob_src, FAST)  # Bob is not limited by Alice's jobs
        for j in busy:
            alice.delete(f"/v1/jobs/{j}")
        for j in busy:
            assert wait_for(alice, j, timeout=30)["status"] == "cancelled"
        wait_for(bob, bobs["id"], timeout=30)
        assert alice.post("/v1/jobs", json={"source": src, "target": src, "params": FAST}).status_code == 202

    # storage: uploads until the quota, then 507; deleting frees room; Bob's quota is his own
    with tenant_server.client(headers={"X-API-Key": KEY_C}) as carol, \
            tenant_server.client(headers={"X-API-Key": KEY_B}) as bob:
        stored = [upload(carol, BIG_PLY).json()["id"] for _ in range(QUOTA // len(BIG_PLY))]
        body = _problem(upload(carol, BIG_PLY), 507)
        assert "quota" in body["detail"]
        assert upload(bob, PLY).status_code == 201
        assert carol.delete(f"/v1/geometries/{stored[-1]}").status_code == 204
        assert upload(carol, BIG_PLY).status_code == 201
