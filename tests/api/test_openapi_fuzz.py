"""Schemathesis: property-based requests generated from the OpenAPI spec, against the live server.

Every operation gets bounded examples (so the run stays well under a minute); bodies are built from
the wire schemas, so most are rejected (422) and some are stored (202, with the clock-skew check off
so random times are admissible). No request may produce a 5xx, and every response must match the
status codes and schemas the spec documents.
"""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error, response_schema_conformance, status_code_conformance
from service_live import CAV_TOKEN, SUB_TOKEN, service_settings, start_api

EXAMPLES_PER_OPERATION = 40


def fuzz_operation(op, url: str, headers: dict[str, str]) -> None:
    @given(case=op.as_strategy())
    @settings(
        max_examples=EXAMPLES_PER_OPERATION,
        deadline=None,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    def check(case) -> None:
        response = case.call(base_url=url, headers=headers)
        assert response.status_code < 500, (case.method, case.path, case.body, response.text[:300])
        case.validate_response(
            response, checks=[not_a_server_error, status_code_conformance, response_schema_conformance]
        )

    check()


@pytest.mark.slow
def test_no_server_errors_anywhere_in_the_spec(redis_url: str) -> None:
    server, thread, url = start_api(service_settings(redis_url, max_clock_skew_s=0))
    try:
        schema = schemathesis.openapi.from_url(f"{url}/openapi.json")
        operations = [result.ok() for result in schema.get_all_operations()]
        assert {(op.method.upper(), op.path) for op in operations} >= {
            ("POST", "/v1/shares"),
            ("POST", "/v1/shares:batch"),
            ("GET", "/v1/targets/{target_id}"),
            ("GET", "/healthz"),
            ("GET", "/readyz"),
            ("GET", "/metrics"),
        }
        for op in operations:
            token = SUB_TOKEN if op.path.startswith("/v1/targets") else CAV_TOKEN
            fuzz_operation(op, url, {"Authorization": f"Bearer {token}"})
    finally:
        server.should_exit = True
        thread.join(timeout=10)
