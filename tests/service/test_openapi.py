"""openapi/openapi.json is generated from the app; regenerate with `deformreg openapi`."""
from __future__ import annotations

from pathlib import Path

import httpx

from service.api.openapi_spec import DEFAULT_PATH, openapi_text

REPO = Path(__file__).resolve().parents[2]


def test_committed_openapi_is_up_to_date():
    committed = (REPO / DEFAULT_PATH).read_text()
    assert committed == openapi_text(), "openapi/openapi.json is out of date: run `deformreg openapi`"


def test_docs_and_spec_are_served(shared_server):
    docs = httpx.get(f"{shared_server.url}/docs")
    assert docs.status_code == 200 and "swagger" in docs.text.lower()
    spec = httpx.get(f"{shared_server.url}/openapi.json").json()
    assert "/v1/jobs/{job_id}/result.glb" in spec["paths"]
    assert spec["paths"]["/v1/geometries"]["post"]["requestBody"]["content"]["multipart/form-data"]
