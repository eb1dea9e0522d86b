"""openapi.yaml is the published contract: equal to the app's schema, and fuzzed (schemathesis)."""

from __future__ import annotations

import json

from service.api.app import create_app

from .conftest import REPO

OPENAPI = REPO / "openapi.yaml"
REGENERATE = "python -m service openapi > openapi.yaml"


def load_published() -> dict:
    text = OPENAPI.read_text()
    try:
        import yaml
    except ImportError:  # the generator falls back to JSON, which is YAML too
        return json.loads(text)
    return yaml.safe_load(text)


def test_openapi_yaml_is_current():
    generated = json.loads(json.dumps(create_app(start=False).openapi()))
    assert load_published() == generated, f"openapi.yaml is stale: run `{REGENERATE}`"


def test_openapi_documents_the_contract():
    doc = load_published()
    paths = doc["paths"]
    assert {"/objects", "/objects/{object_id}", "/objects/{object_id}/pose", "/healthz",
            "/readyz", "/metrics", "/version"} <= set(paths)
    assert set(paths["/objects"]) == {"get", "post"}
    assert set(paths["/objects/{object_id}"]) == {"get", "put", "delete"}
    pose = paths["/objects/{object_id}/pose"]["post"]
    body = pose["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert set(body["required"]) == {"image", "camera"}
    assert set(pose["responses"]["200"]["content"]) == {"application/json", "image/png"}
    for methods in paths.values():
        for op in methods.values():
            for code, resp in op["responses"].items():
                if int(code) >= 400 and op["operationId"] != "readyz_readyz_get":
                    assert list(resp["content"]) == ["application/problem+json"], (op, code)
    assert "Problem" in doc["components"]["schemas"]
    assert "Manifest" in doc["components"]["schemas"]
