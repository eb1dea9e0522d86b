"""Route dependencies: the service state and the optional API key."""

from __future__ import annotations

import hmac

from fastapi import Request, Security
from fastapi.security import APIKeyHeader

from .problems import ApiProblem
from .state import Service

api_key_header = APIKeyHeader(name="X-API-Key", auto_error=False,
                              description="required when the server sets CAS6D_API_KEY")


def svc_of(request: Request) -> Service:
    return request.app.state.svc


def require_api_key(request: Request, key: str | None = Security(api_key_header)) -> None:
    expected = svc_of(request).settings.api_key
    if expected is None:
        return
    if key is None or not hmac.compare_digest(key.encode(), expected.get_secret_value().encode()):
        raise ApiProblem(401, "missing or invalid X-API-Key header",
                         [("header.X-API-Key", "missing" if key is None else "invalid")],
                         headers={"WWW-Authenticate": 'ApiKey header="X-API-Key"'})
