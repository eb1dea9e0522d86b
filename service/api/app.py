"""The FastAPI application factory (`uvicorn --factory service.api.app:create_app`)."""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request

from .. import __version__
from ..settings import Settings
from ..store import ObjectNotFound, StoreUnavailable
from . import routes_boards, routes_objects, routes_ops, routes_pose
from .metrics import MetricsMiddleware
from .middleware import BodyLimitMiddleware
from .openapi_doc import build_openapi
from .problems import FieldError, install_handlers, problem_response
from .state import Service

log = logging.getLogger("service.api")


def create_app(settings: Settings | None = None, *, start: bool = True) -> FastAPI:
    """`start=False` builds the routes only (for the OpenAPI document): no store is opened."""
    settings = settings or Settings()
    svc = Service(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if start:
            svc.start()
            log.info("cas6d %s: estimator %s, store %s, %d thread(s), queue %d",
                     __version__, settings.estimator, svc.store_name, settings.threads,
                     settings.queue_size)
        try:
            yield
        finally:
            if start:
                svc.stop()

    app = FastAPI(title="Cas6D pose service", version=__version__, lifespan=lifespan,
                  docs_url="/docs", redoc_url=None)
    app.state.svc = svc
    install_handlers(app)

    async def _gone(request: Request, exc: ObjectNotFound):
        return problem_response(404, str(exc), [FieldError(field="path.object_id",
                                                           message="unknown object")],
                                instance=request.url.path)

    async def _store_down(request: Request, exc: StoreUnavailable):
        return problem_response(503, str(exc), [FieldError(field="store", message=str(exc))],
                                slug="store-unavailable", title="Store unavailable",
                                instance=request.url.path,
                                headers={"Retry-After": str(settings.retry_after_s)})

    app.add_exception_handler(ObjectNotFound, _gone)
    app.add_exception_handler(StoreUnavailable, _store_down)
    app.include_router(routes_objects.router)
    app.include_router(routes_pose.router)
    app.include_router(routes_boards.router)
    app.include_router(routes_ops.router)
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    app.add_middleware(MetricsMiddleware, metrics=svc.metrics)

    def openapi() -> dict:
        if app.openapi_schema is None:
            app.openapi_schema = build_openapi(app)
        return app.openapi_schema

    app.openapi = openapi
    return app
