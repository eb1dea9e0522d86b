"""The object-store interface the API talks to (a directory with SQLite, or PostgreSQL)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import IO, TypeVar

T = TypeVar("T")


class StoreError(Exception):
    """Base class of store errors."""


class StoreUnavailable(StoreError):
    """The store cannot be reached now (e.g. the database is down); retrying may succeed."""


class ObjectExists(StoreError):
    def __init__(self, object_id: str) -> None:
        super().__init__(f"object {object_id!r} already exists")
        self.object_id = object_id


class ObjectNotFound(StoreError):
    def __init__(self, object_id: str) -> None:
        super().__init__(f"object {object_id!r} not found")
        self.object_id = object_id


class ObjectChanged(StoreError):
    """A write made for one version of an object found another version, or none, stored."""

    def __init__(self, object_id: str, version: str) -> None:
        super().__init__(f"object {object_id!r} is no longer at version {version}")
        self.object_id = object_id
        self.version = version


def check_expected(object_id: str, current: str | None, expected: str | None) -> None:
    """Raise ObjectChanged when a write expects version `expected` and `current` differs
    (the compare-and-set of `put(expect_version=...)`, shared by the stores)."""
    if expected is not None and current != expected:
        raise ObjectChanged(object_id, expected)


STATUSES = ("building", "ready", "failed")


@dataclass(frozen=True)
class ObjectRecord:
    """Index entry of one complete stored object."""

    id: str
    version: str  # changes on every (re)upload; caches key on (id, version)
    num_views: int
    units: str
    created_at: str  # ISO 8601 UTC; kept when an object is replaced
    updated_at: str
    size_bytes: int
    meta: dict = field(default_factory=dict)  # extent, up, diameter, estimator, image sizes, ...

    @property
    def status(self) -> str:
        """"ready" (posed and prepared), "building" (a build job is making its poses) or
        "failed" (the build stopped; `meta["build"]["reason"]` says why)."""
        return str(self.meta.get("status", "ready"))


@dataclass
class StoredObject:
    """Everything needed to rebuild a support set: the manifest and the encoded images."""

    record: ObjectRecord
    manifest: dict  # the Manifest as JSON (views[].image are the user's names)
    images: dict[str, bytes]  # keyed by views[].image
    support_data: dict  # precomputed at upload (object frame, FPS order, image sizes)


class ObjectStore(ABC):
    """A store of support sets.  All methods are blocking; call them from a worker thread.

    Implementations guarantee that an object is visible (get/list/load) only once it has
    been written completely, that `put` with the same id is serialised, and that a crash
    mid-`put` leaves the previous state (no object, or the old version) intact.
    """

    @abstractmethod
    def put(self, manifest: dict, images: dict[str, bytes], support_data: dict, *,
            replace: bool = False, meta: dict | None = None,
            expect_version: str | None = None) -> tuple[ObjectRecord, bool]:
        """Store an object; returns (record, created).  Raises ObjectExists unless `replace`;
        with `expect_version`, raises ObjectChanged unless that version is the current one
        (checked and written under the id's write lock: a build's result never overwrites an
        object replaced or deleted meanwhile)."""

    @abstractmethod
    def update_meta(self, object_id: str, version: str, meta: dict) -> bool:
        """Replace the record's `meta` of this version (status, build progress); False when
        the object is no longer at `version`.  One atomic write."""

    @abstractmethod
    def get(self, object_id: str) -> ObjectRecord | None: ...

    @abstractmethod
    def list(self, *, limit: int = 100, offset: int = 0) -> list[ObjectRecord]: ...

    @abstractmethod
    def count(self) -> int: ...

    @abstractmethod
    def load(self, object_id: str) -> StoredObject:
        """Manifest and images of the current version; raises ObjectNotFound."""

    @abstractmethod
    def delete(self, object_id: str) -> bool:
        """Remove an object; False when there was none."""

    @abstractmethod
    def save_prepared(self, object_id: str, version: str, key: str,
                      write: Callable[[IO[bytes]], None]) -> None:
        """Keep an estimator's per-object preparation of this object version: `write` fills
        a binary file; `key` names what the data depends on besides the object (the
        estimator's model).  Readers see no file or the whole new one; kept data goes with
        the object on `delete`.  Raises OSError when it cannot be written."""

    @abstractmethod
    def load_prepared(self, object_id: str, version: str, key: str,
                      read: Callable[[IO[bytes]], T]) -> T | None:
        """`read` of the kept preparation (a binary file), or None when none is kept."""

    @abstractmethod
    def check_writable(self) -> None:
        """Raise when the store cannot accept writes (used by /readyz)."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release resources."""
