"""What the operator endpoints show: with API keys, /healthz is status only and /metrics 401 unless the
request carries the operator key; a tenant's key shows no more than no key. Without API keys both stay
open (covered by test_operations.py)."""
from __future__ import annotations

import asyncio

import httpx

from service.api.app import create_app
from service.settings import Settings

from .helpers import PROBLEM_JSON


def test_counts_only_for_the_operator_key(tmp_path):
    async def main() -> None:
        app = create_app(Settings(_env_file=None, data_dir=tmp_path / "data", workers=1, api_keys=["tenant"],
                                  operator_key="op-secret"))
        async with app.router.lifespan_context(app):
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://app") as c:
                for headers in ({}, {"X-API-Key": "tenant"}, {"X-API-Key": "wrong"}):
                    r = await c.get("/healthz", headers=headers)
                    assert r.status_code == 200 and r.json() == {"status": "ok"}, (headers, r.text)
                    r = await c.get("/metrics", headers=headers)
                    assert r.status_code == 401 and r.headers["content-type"].startswith(PROBLEM_JSON), headers
                    assert "operator key" in r.json()["detail"]
                for headers in ({"X-API-Key": "op-secret"}, {"Authorization": "Bearer op-secret"}):
                    health = (await c.get("/healthz", headers=headers)).json()
                    assert health["workers"] == 1 and health["jobs"] == {}, health  # no job yet
                    r = await c.get("/metrics", headers=headers)
                    assert r.status_code == 200 and "deformreg_jobs{" in r.text
                # the operator key is no API key: it opens no tenant's data
                assert (await c.get("/v1/jobs", headers={"X-API-Key": "op-secret"})).status_code == 401
    asyncio.run(main())


def test_with_keys_and_no_operator_key_nobody_sees_the_counts(tmp_path):
    async def main() -> None:
        app = create_app(Settings(_env_file=None, data_dir=tmp_path / "data", workers=1, api_keys=["tenant"]))
        async with app.router.lifespan_context(app):
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://app") as c:
                assert (await c.get("/healthz", headers={"X-API-Key": "tenant"})).json() == {"status": "ok"}
                assert (await c.get("/metrics", headers={"X-API-Key": "tenant"})).status_code == 401
                assert (await c.get("/readyz")).status_code == 200
    asyncio.run(main())
