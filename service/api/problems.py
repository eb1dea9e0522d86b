"""RFC 9457 problem details (``application/problem+json``) for every error the API returns."""

from __future__ import annotations

import logging

from fastapi import Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger("service.api")

PROBLEM_MEDIA_TYPE = "application/problem+json"
TYPE_PREFIX = "urn:cas6d:problem:"

# status -> (slug, title) for problems raised without an explicit type.
_DEFAULTS = {
    400: ("bad-request", "Malformed request"),
    401: ("unauthorized", "Missing or invalid API key"),
    404: ("not-found", "Not found"),
    405: ("method-not-allowed", "Method not allowed"),
    406: ("not-acceptable", "Not acceptable"),
    409: ("conflict", "Object already exists"),
    413: ("payload-too-large", "Request body too large"),
    415: ("unsupported-media-type", "Unsupported media type"),
    422: ("validation-error", "Invalid request content"),
    500: ("internal-error", "Internal server error"),
    503: ("overloaded", "Service overloaded"),
}


class FieldError(BaseModel):
    field: str = Field(description="where the problem is: 'manifest.views[2].K', "
                                   "'images[000003.jpg]', 'camera.K', 'path.object_id', 'body'")
    message: str


class Problem(BaseModel):
    """RFC 9457 problem details, plus `errors` naming each offending field."""

    type: str = Field(description="URI identifying the problem type, urn:cas6d:problem:<slug>")
    title: str
    status: int
    detail: str
    instance: str | None = Field(None, description="the request path")
    errors: list[FieldError] = Field(default_factory=list)


class ApiProblem(Exception):
    """Raise anywhere in a request to answer with a problem document."""

    def __init__(self, status: int, detail: str, errors: list[tuple[str, str]] | None = None, *,
                 slug: str | None = None, title: str | None = None,
                 headers: dict[str, str] | None = None) -> None:
        super().__init__(detail)
        d_slug, d_title = _DEFAULTS.get(status, ("error", "Error"))
        self.status = status
        self.detail = detail
        self.errors = [FieldError(field=f, message=m) for f, m in (errors or [])]
        self.slug = slug or d_slug
        self.title = title or d_title
        self.headers = headers or {}


class BodyTooLarge(Exception):
    def __init__(self, limit: int) -> None:
        super().__init__(f"request body exceeds {limit} bytes")
        self.limit = limit


def problem_response(status: int, detail: str, errors: list[FieldError] | None = None, *,
                     slug: str | None = None, title: str | None = None,
                     instance: str | None = None,
                     headers: dict[str, str] | None = None) -> JSONResponse:
    d_slug, d_title = _DEFAULTS.get(status, ("error", "Error"))
    body = Problem(type=TYPE_PREFIX + (slug or d_slug), title=title or d_title, status=status,
                   detail=detail, instance=instance, errors=errors or [])
    return JSONResponse(body.model_dump(mode="json"), status_code=status, headers=headers,
                        media_type=PROBLEM_MEDIA_TYPE)


def loc_to_field(loc, prefix: str = "") -> str:
    """('views', 2, 'K') -> 'views[2].K' (with an optional 'manifest' prefix)."""
    out = prefix
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out or "body"


def _clean_msg(msg: str) -> str:
    for p in ("Value error, ", "Assertion failed, "):
        if msg.startswith(p):
            return msg[len(p):]
    return msg


def pydantic_errors(exc: ValidationError, prefix: str) -> list[tuple[str, str]]:
    return [(loc_to_field(e.get("loc", ()), prefix), _clean_msg(str(e.get("msg", "invalid"))))
            for e in exc.errors(include_url=False)]


# ----------------------------------------------------------------------------------- handlers
async def _api_problem(request: Request, exc: ApiProblem) -> JSONResponse:
    return problem_response(exc.status, exc.detail, exc.errors, slug=exc.slug, title=exc.title,
                            instance=request.url.path, headers=exc.headers)


async def _request_validation(request: Request, exc: RequestValidationError) -> JSONResponse:
    errors = []
    for e in exc.errors():
        loc = list(e.get("loc", ()))
        where = loc[0] if loc else "body"
        field = loc_to_field(loc[1:], where) if len(loc) > 1 else str(where)
        errors.append(FieldError(field=field, message=_clean_msg(str(e.get("msg", "invalid")))))
    return problem_response(422, "request parameters failed validation", errors,
                            instance=request.url.path)


async def _http_exception(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    status = exc.status_code
    if status == 404:
        detail = f"no route {request.url.path}"
    elif status == 405:
        detail = f"method {request.method} not allowed on {request.url.path}"
    else:
        detail = str(exc.detail) if exc.detail else _DEFAULTS.get(status, ("", "Error"))[1]
    field = "body" if status == 400 else "request"
    headers = dict(exc.headers) if getattr(exc, "headers", None) else None
    return problem_response(status, detail, [FieldError(field=field, message=detail)],
                            instance=request.url.path, headers=headers)


async def _body_too_large(request: Request, exc: BodyTooLarge) -> JSONResponse:
    detail = f"request body is larger than the limit of {exc.limit} bytes"
    return problem_response(413, detail, [FieldError(field="body", message=detail)],
                            instance=request.url.path, headers={"Connection": "close"})


async def _unhandled(request: Request, exc: Exception) -> JSONResponse:
    log.exception("unhandled error on %s %s", request.method, request.url.path)
    return problem_response(500, "unexpected server error; see the server log",
                            instance=request.url.path)


def install_handlers(app) -> None:
    app.add_exception_handler(ApiProblem, _api_problem)
    app.add_exception_handler(RequestValidationError, _request_validation)
    app.add_exception_handler(StarletteHTTPException, _http_exception)
    app.add_exception_handler(BodyTooLarge, _body_too_large)
    app.add_exception_handler(Exception, _unhandled)
