"""HTTP API (FastAPI): support-set upload, pose queries, operations endpoints."""

from .app import create_app

__all__ = ["create_app"]
