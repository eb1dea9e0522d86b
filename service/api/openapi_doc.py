"""OpenAPI details FastAPI cannot infer: multipart bodies parsed by hand, problem+json errors."""

from __future__ import annotations

from fastapi.openapi.utils import get_openapi

from .. import __version__
from ..support import Manifest
from .problems import PROBLEM_MEDIA_TYPE, Problem
from .schemas import Camera, PoseOptions

_DESCRIPTIONS = {
    400: "malformed request (multipart, JSON, missing or unexpected parts)",
    401: "missing or invalid X-API-Key",
    404: "unknown object",
    409: "the id exists (use PUT or ?replace=true); for a pose query or a preview: the "
         "object is not ready (building or failed)",
    413: "request body over the configured limit",
    415: "not multipart/form-data",
    422: "invalid content (manifest, K, poses, images, views)",
    503: "work queue full or store unreachable (see Retry-After), or estimator unavailable",
}

_BINARY = {"type": "string", "format": "binary"}


def errors(*codes: int) -> dict:
    return {c: {"description": _DESCRIPTIONS[c]} for c in codes}


UPLOAD_BODY = {"requestBody": {
    "required": True,
    "description": "Either `manifest` (JSON) plus one `images` file part per view (matched to "
                   "`views[].image` by filename), or one `archive` part: a zip of a support-set "
                   "folder (manifest.json + images).",
    "content": {"multipart/form-data": {
        "schema": {"type": "object", "properties": {
            "manifest": {"$ref": "#/components/schemas/Manifest"},
            "images": {"type": "array", "items": _BINARY, "minItems": 1},
            "archive": _BINARY,
        }, "anyOf": [{"required": ["manifest", "images"]}, {"required": ["archive"]}]},
        "encoding": {"manifest": {"contentType": "application/json"},
                     "images": {"contentType": "image/png, image/jpeg"},
                     "archive": {"contentType": "application/zip"}},
    }},
}}

POSE_BODY = {"requestBody": {
    "required": True,
    "description": "`image` (PNG/JPEG file), `camera` (JSON {K}), optional `options` (JSON).",
    "content": {"multipart/form-data": {
        "schema": {"type": "object", "required": ["image", "camera"], "properties": {
            "image": _BINARY,
            "camera": {"$ref": "#/components/schemas/Camera"},
            "options": {"$ref": "#/components/schemas/PoseOptions"},
        }},
        "encoding": {"image": {"contentType": "image/png, image/jpeg"},
                     "camera": {"contentType": "application/json"},
                     "options": {"contentType": "application/json"}},
    }},
}}


def _add_model(components: dict, model, name: str) -> None:
    schema = model.model_json_schema(ref_template="#/components/schemas/{model}",
                                     mode="validation")
    for k, v in schema.pop("$defs", {}).items():
        components.setdefault(k, v)
    components[name] = schema


def build_openapi(app) -> dict:
    """The published contract (openapi.yaml is this, as YAML)."""
    doc = get_openapi(title="Cas6D pose service", version=__version__,
                      description="Few-shot 6DoF object pose estimation. Upload a support set "
                                  "of posed RGB photos of an object, then post query photos to "
                                  "get the object -> camera pose in the object's units. Errors "
                                  "are RFC 9457 problem documents (application/problem+json).",
                      routes=app.routes)
    components = doc.setdefault("components", {}).setdefault("schemas", {})
    _add_model(components, Manifest, "Manifest")
    _add_model(components, Camera, "Camera")
    _add_model(components, PoseOptions, "PoseOptions")
    _add_model(components, Problem, "Problem")
    problem = {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}}
    for methods in doc.get("paths", {}).values():
        for op in methods.values():
            for code, resp in op.get("responses", {}).items():
                if code.isdigit() and int(code) >= 400 and not (
                        code == "503" and op.get("operationId", "").startswith("readyz")):
                    resp["content"] = problem
                    if code == "503":
                        resp["headers"] = {"Retry-After": {
                            "description": "seconds to wait", "schema": {"type": "integer"}}}
    return doc
