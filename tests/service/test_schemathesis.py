"""A bounded schemathesis run against a live server, from the server's own /openapi.json.

Every operation gets generated requests (valid and invalid bodies, parameters, headers); every
answer must be no 5xx, a documented status code, a documented content type and a body that
matches its schema. Bounded (EXAMPLES per operation, derandomized) so it runs in CI in seconds;
SCHEMATHESIS_EXAMPLES=500 python -m pytest tests/service/test_schemathesis.py for a longer run.
"""
from __future__ import annotations

import os

import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from .helpers import Server

EXAMPLES = int(os.environ.get("SCHEMATHESIS_EXAMPLES", "15"))
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance,
          response_headers_conformance]


def test_api_answers_by_its_schema(tmp_path):
    (tmp_path / "data").mkdir()
    server = Server(data_dir=tmp_path / "data", log_path=tmp_path / "server.log",
                    env={"DEFORMREG_WORKERS": "1", "DEFORMREG_MAX_UPLOAD_BYTES": "100000",
                         "DEFORMREG_MAX_REQUEST_BYTES": "100000"})
    server.start()
    try:
        schema = schemathesis.openapi.from_url(f"{server.url}/openapi.json")
        operations = [result.ok() for result in schema.get_all_operations()]
        assert len(operations) >= 8
        calls = 0
        for operation in operations:  # schemathesis' pytest plugin does not run under pytest 9; drive it here

            @given(case=operation.as_strategy())
            @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                      suppress_health_check=list(HealthCheck))
            def check(case):
                nonlocal calls
                calls += 1
                case.call_and_validate(checks=CHECKS, timeout=30)

            check()
        print(f"schemathesis: {calls} requests over {len(operations)} operations, no failure")
        assert server.proc.poll() is None
    finally:
        server.stop()
    assert "Traceback" not in (tmp_path / "server.log").read_text()
