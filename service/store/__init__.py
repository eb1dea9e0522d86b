"""Support-set storage behind a small interface (`ObjectStore`)."""

from __future__ import annotations

from pathlib import Path

from .base import ObjectExists, ObjectNotFound, ObjectRecord, ObjectStore, StoredObject, StoreError
from .filesystem import FilesystemStore


def open_store(backend: str, path: str | Path) -> ObjectStore:
    """The configured store (only the filesystem backend exists today)."""
    if backend in ("filesystem", "fs", "local"):
        return FilesystemStore(path)
    raise ValueError(f"unknown store backend {backend!r}")


__all__ = ["FilesystemStore", "ObjectExists", "ObjectNotFound", "ObjectRecord", "ObjectStore",
           "StoreError", "StoredObject", "open_store"]
