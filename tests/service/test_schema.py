"""Schemathesis over the OpenAPI schema: no 500s, every answer matches the schema (the one
error schema included)."""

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

_api = {}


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
@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                 HealthCheck.function_scoped_fixture])
def test_api_conforms_to_its_schema(case, token):
    case.headers = {**(case.headers or {}), "Authorization": f"Bearer {token}"}
    case.call_and_validate(checks=[not_a_server_error, status_code_conformance,
                                   content_type_conformance, response_schema_conformance])
