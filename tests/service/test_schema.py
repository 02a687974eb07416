"""Schemathesis over the OpenAPI schema: no 500s, every answer matches the schema (the one
error schema included). Every operation gets ``EXAMPLES`` generated cases (schemathesis's
generators include non-finite and extreme values where the schema allows them); the last
test checks that at least ``MIN_CASES`` were sent in all and none was answered 5xx."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from tests.service.inproc import make_inproc

EXAMPLES = 60
MIN_CASES = 1000
_api = {}
SENT = {"cases": 0, "5xx": 0}


def _app():
    import tempfile
    from pathlib import Path

    if "api" not in _api:
        _api["api"] = make_inproc(Path(tempfile.mkdtemp(prefix="flightmet-schema-")))
    return _api["api"].client.app


schema = schemathesis.openapi.from_asgi("/openapi.json", _app())


@pytest.fixture(scope="module")
def token():
    return _api["api"].tokens["admin"]


@schema.parametrize()
@settings(max_examples=EXAMPLES, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                 HealthCheck.function_scoped_fixture])
def test_api_conforms_to_its_schema(case, token):
    case.headers = {**(case.headers or {}), "Authorization": f"Bearer {token}"}
    response = case.call()
    SENT["cases"] += 1
    SENT["5xx"] += response.status_code >= 500
    case.validate_response(response, checks=[not_a_server_error, status_code_conformance,
                                             content_type_conformance,
                                             response_schema_conformance])


def test_fuzz_sent_enough_cases_and_no_5xx():
    """Runs after the generated tests (file order); the counts are the fuzz's figures."""
    print(f"schemathesis: {SENT['cases']} cases, {SENT['5xx']} answered 5xx")
    assert SENT["cases"] >= MIN_CASES and SENT["5xx"] == 0, SENT
