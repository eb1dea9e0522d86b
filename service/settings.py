"""Service settings: environment variables with the prefix ``CAS6D_`` (pydantic-settings).

Every field can be set as ``CAS6D_<NAME>`` (case-insensitive), e.g. ``CAS6D_STORE=/data``,
``CAS6D_ESTIMATOR=sift-pnp``, ``CAS6D_API_KEY=...``.  ``python -m service serve`` turns its
command-line flags into these variables so that every uvicorn worker process sees the same values.
"""

from __future__ import annotations

import json
import os
from collections.abc import Container
from functools import lru_cache
from typing import TYPE_CHECKING

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

if TYPE_CHECKING:
    from .estimators.base import EstimatorParams

MiB = 1024 * 1024


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CAS6D_", extra="ignore")

    # --- server ---------------------------------------------------------------------------
    host: str = Field("127.0.0.1", description="bind address")
    port: int = Field(8000, ge=0, le=65535, description="TCP port")
    workers: int = Field(1, ge=1, le=64, description="uvicorn worker processes")
    threads: int = Field(2, ge=1, le=256, description="threads for CPU-bound work per process")
    queue_size: int = Field(
        8, ge=0, le=10_000,
        description="CPU jobs that may wait for a thread; beyond threads + queue_size -> 503")
    retry_after_s: int = Field(2, ge=1, le=3600, description="Retry-After sent with 503")
    log_level: str = Field("info", description="uvicorn log level")

    # --- store ----------------------------------------------------------------------------
    store: str = Field(
        "cas6d-store",
        description="store directory, or a PostgreSQL URL postgresql://user:password@host/db "
                    "(replicas on several hosts share one database)")
    store_backend: str = Field(
        "auto", pattern="^(auto|filesystem|postgresql)$",
        description="auto: PostgreSQL for a postgresql:// store, else the directory store")
    store_timeout_s: float = Field(
        5.0, gt=0, le=300, description="PostgreSQL connection timeout; unreachable -> 503")
    cache_bytes: int = Field(
        1024 * MiB, ge=0,
        description="bytes of prepared objects kept in memory per process (LRU, with "
                    "estimator_cache_size); 0: no byte bound")

    # --- estimator ------------------------------------------------------------------------
    estimator: str = Field("cascade", description="registered estimator name")
    estimator_modules: str = Field(
        "", description="comma-separated extra modules to import (they register estimators)")
    estimator_cache_size: int = Field(16, ge=1, le=10_000,
                                      description="prepared estimators kept in memory (LRU)")
    default_top_k: int = Field(3, ge=1, le=64,
                               description="candidates per query when the query does not say")
    estimator_options: str = Field(
        "{}", description="JSON object of the estimator's options (checked at start: "
                          "docs/configuration.md), e.g. for the cascade "
                          '{"min_score": 0.5, "featuremetric_sizes": [320]}')

    # --- limits ---------------------------------------------------------------------------
    max_body_bytes: int = Field(256 * MiB, ge=1024, description="request body limit (413)")
    max_image_pixels: int = Field(4096 * 4096, ge=64 * 64, description="per-image pixel limit")
    min_views: int = Field(4, ge=4, le=10_000, description="fewest support views per object")
    max_views: int = Field(128, ge=4, le=10_000, description="most support views per object")
    principal_point_tolerance: float = Field(
        0.25, gt=0, le=0.5,
        description="|cx - W/2| <= tol*W and |cy - H/2| <= tol*H (and inside the image)")

    # --- security -------------------------------------------------------------------------
    api_key: SecretStr | None = Field(None, description="when set, required in X-API-Key")

    @field_validator("estimator_options")
    @classmethod
    def _json_object(cls, v: str) -> str:
        try:
            doc = json.loads(v)
        except ValueError as exc:
            raise ValueError(f"estimator_options is not JSON: {exc}") from exc
        if not isinstance(doc, dict):
            raise ValueError("estimator_options must be a JSON object")
        return v

    def estimator_extra(self, known: Container[str]) -> dict:
        """The estimator's options from the JSON, after onnxruntime's threads per worker (the
        cores shared between the workers) and no spinning (`service.cascade.onnx_runners`)
        for an estimator that has those options (`known`: its option names)."""
        cores = os.cpu_count() or 1
        runtime = {"threads": max(1, cores // self.workers), "spinning": False}
        extra = {k: v for k, v in runtime.items() if k in known}
        extra.update(json.loads(self.estimator_options))
        return extra

    def estimator_params(self) -> EstimatorParams:
        """The configured estimator's options checked against its `Options` model (modules
        in `estimator_modules` imported first); raises KeyError for an unknown estimator and
        `OptionsError` (one line naming the key) for refused options."""
        import importlib

        from .estimators.base import estimator_class, parse_options

        for mod in self.extra_modules():
            importlib.import_module(mod)
        cls = estimator_class(self.estimator)
        return parse_options(cls, self.estimator_extra(cls.Options.model_fields))

    def extra_modules(self) -> list[str]:
        return [m.strip() for m in self.estimator_modules.split(",") if m.strip()]


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()
