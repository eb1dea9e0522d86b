"""Operations: /healthz, /readyz, /metrics, /version."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, PlainTextResponse

from .. import __version__
from .deps import require_api_key, svc_of
from .metrics import CONTENT_TYPE
from .openapi_doc import errors
from .schemas import Health, Ready, VersionInfo

router = APIRouter(tags=["operations"])


@router.get("/healthz", response_model=Health, summary="Liveness")
def healthz() -> Health:
    return Health()


@router.get("/readyz", response_model=Ready, summary="Readiness: estimator loaded, store writable",
            responses={503: {"description": "not ready", "model": Ready}})
def readyz(request: Request):
    svc = svc_of(request)
    checks: dict[str, str] = {}
    if svc.estimator_error and svc.settings.estimator in svc.estimators:
        svc.check_estimator_ready()  # models may have been installed since
    checks["estimator"] = svc.estimator_error or "ok"
    try:
        svc.store.check_writable()
        checks["store"] = "ok"
    except Exception as exc:
        checks["store"] = f"not writable: {type(exc).__name__}: {exc}"
    ok = all(v == "ok" for v in checks.values())
    body = Ready(status="ready" if ok else "not ready", checks=checks)
    return JSONResponse(body.model_dump(), status_code=200 if ok else 503)


@router.get("/metrics", summary="Prometheus metrics", response_class=PlainTextResponse,
            dependencies=[Depends(require_api_key)],
            responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}},
                             "description": "Prometheus text exposition 0.0.4"},
                       **errors(401)})
def metrics(request: Request) -> PlainTextResponse:
    return PlainTextResponse(svc_of(request).metrics.render(), media_type=CONTENT_TYPE)


@router.get("/version", response_model=VersionInfo,
            summary="Service, estimator and model versions",
            dependencies=[Depends(require_api_key)], responses=errors(401))
def version(request: Request) -> VersionInfo:
    svc = svc_of(request)
    models, manifest_version = svc.model_versions()
    return VersionInfo(service="cas6d-service", version=__version__,
                       estimator=svc.estimator_name, estimators_available=svc.estimators,
                       models=models, model_manifest_version=manifest_version)
