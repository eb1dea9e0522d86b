"""Schemathesis fuzz run of openapi.yaml against the real server: no 5xx, no schema violation.

Positive and negative examples for every documented operation; responses must have a
documented status code, content type, headers and schema.  `positive_data_acceptance` is left
out: the schema cannot say that `images` must be decodable photos that match `K`, so
schema-valid random bytes are rightly refused with 4xx.
"""

from __future__ import annotations

import zlib

import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, settings  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.specs.openapi.checks import (  # noqa: E402
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from .conftest import REPO  # noqa: E402

schema = schemathesis.openapi.from_path(REPO / "openapi.yaml")
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance,
          response_headers_conformance, response_schema_conformance]

# The directory store only: the HTTP layer's answers to random input do not depend on the
# store, and the PostgreSQL store's own edge cases are in test_postgres_store.py.
pytestmark = [pytest.mark.slow,
              pytest.mark.parametrize("real_server", ["directory"], indirect=True)]


@pytest.fixture(scope="module")
def fuzz_target(real_server, lmo_ape):
    """An existing object, so that pose requests also get past the object lookup."""
    data, files = lmo_ape.upload_parts()
    with real_server.client() as c:
        r = c.put("/objects/fuzz-target", data={"manifest": data["manifest"].replace(
            f'"{lmo_ape.object_id}"', '"fuzz-target"', 1)}, files=files)
        assert r.status_code in (200, 201), r.text
    return "fuzz-target"


@schema.parametrize()
@settings(max_examples=30, deadline=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
def test_fuzz(case, real_server, fuzz_target):
    pose = case.path.endswith("/pose") and case.path_parameters
    if pose and zlib.crc32(repr(case.body).encode()) % 2:
        case.path_parameters["object_id"] = fuzz_target
    case.call_and_validate(base_url=real_server.url, checks=CHECKS, timeout=60)
