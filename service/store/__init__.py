"""Support-set storage behind a small interface (`ObjectStore`)."""

from __future__ import annotations

from pathlib import Path

from .base import (
    STATUSES,
    ObjectChanged,
    ObjectExists,
    ObjectNotFound,
    ObjectRecord,
    ObjectStore,
    StoredObject,
    StoreError,
    StoreUnavailable,
)
from .filesystem import FilesystemStore

POSTGRES_SCHEMES = ("postgresql://", "postgres://")


def open_store(backend: str, location: str | Path, *, timeout_s: float = 5.0) -> ObjectStore:
    """The configured store: PostgreSQL for a `postgresql://` URL (or backend "postgresql"),
    else the directory store at `location`."""
    loc = str(location)
    if backend in ("postgresql", "postgres") or (backend == "auto"
                                                  and loc.startswith(POSTGRES_SCHEMES)):
        try:
            from .postgres import PostgresStore
        except ImportError as exc:
            raise ValueError("a PostgreSQL store needs psycopg: pip install "
                             "'cas6d-service[postgres]'") from exc
        return PostgresStore(loc, timeout_s=timeout_s)
    if backend in ("auto", "filesystem", "fs", "local"):
        return FilesystemStore(Path(loc))
    raise ValueError(f"unknown store backend {backend!r}")


__all__ = ["STATUSES", "FilesystemStore", "ObjectChanged", "ObjectExists", "ObjectNotFound",
           "ObjectRecord", "ObjectStore", "StoreError", "StoreUnavailable", "StoredObject",
           "open_store"]
