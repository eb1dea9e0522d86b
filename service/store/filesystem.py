"""Embedded object store: one directory per object version plus an SQLite index.

Layout under the store root::

    index.sqlite3            ids -> current version directory + metadata (WAL mode)
    objects/<id>@<version>/  manifest.json, support.json, object.json, images/0000.jpg ...
    prepared/<id>@<version>-<key>.npz   an estimator's kept per-object preparation
    tmp/                     staging directories of uploads in progress
    locks/                   flock files: store.lock (maintenance vs writers), <id>.lock

Writing an object: the files are written and fsynced into ``tmp/<version>``, the directory is
renamed into ``objects/`` with ``os.replace`` (atomic) and the parent fsynced, then the index
row is committed.  The committed index row is the single point where an object (or its new
version) becomes visible, so a crash at any moment leaves either the old state or the new one.
Directories that no index row points to, and everything in ``tmp/``, are removed when the store
is opened (writers hold ``store.lock`` shared, the cleanup takes it exclusively, so several
worker processes can share one store).  Per-id ``flock`` locks serialise writers of one id and
keep readers from seeing a directory that is being removed.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import shutil
import sqlite3
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from datetime import datetime, timezone
from pathlib import Path
from typing import IO, TypeVar

from .base import (
    ObjectExists,
    ObjectNotFound,
    ObjectRecord,
    ObjectStore,
    StoredObject,
    StoreError,
    check_expected,
)

try:  # POSIX
    import fcntl
except ImportError:  # pragma: no cover - non-POSIX: in-process locks only
    fcntl = None

log = logging.getLogger(__name__)
T = TypeVar("T")
KEY_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")

ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def checked_id(manifest: dict, images: dict[str, bytes]) -> str:
    """The manifest's object id, once it is a valid id and every view has its image;
    raises StoreError otherwise (the checks every store makes before a `put`)."""
    oid = manifest["id"]
    if not ID_RE.match(oid):
        raise StoreError(f"invalid object id {oid!r}")
    missing = [v["image"] for v in manifest["views"] if v["image"] not in images]
    if missing:
        raise StoreError(f"no image for views {missing[:5]}")
    return oid

_SCHEMA = """
CREATE TABLE IF NOT EXISTS objects (
    id TEXT PRIMARY KEY,
    version TEXT NOT NULL,
    dir TEXT NOT NULL,
    num_views INTEGER NOT NULL,
    units TEXT NOT NULL,
    created_at TEXT NOT NULL,
    updated_at TEXT NOT NULL,
    size_bytes INTEGER NOT NULL,
    meta TEXT NOT NULL
)
"""


def utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_file(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _image_ext(data: bytes) -> str:
    if data.startswith(b"\x89PNG"):
        return ".png"
    if data.startswith(b"\xff\xd8"):
        return ".jpg"
    return ".img"


class FilesystemStore(ObjectStore):
    def __init__(self, root: str | Path, *, cleanup: bool = True) -> None:
        self.root = Path(root).resolve()
        self.objects_dir = self.root / "objects"
        self.tmp_dir = self.root / "tmp"
        self.locks_dir = self.root / "locks"
        self.prepared_dir = self.root / "prepared"
        for d in (self.root, self.objects_dir, self.tmp_dir, self.locks_dir, self.prepared_dir):
            d.mkdir(parents=True, exist_ok=True)
        self.db_path = self.root / "index.sqlite3"
        fresh_index = not self.db_path.exists()
        self._local = threading.local()
        self._conns: list[sqlite3.Connection] = []
        self._conns_lock = threading.Lock()
        self._thread_locks: dict[str, threading.Lock] = {}
        self._thread_locks_guard = threading.Lock()
        with self._conn() as db:
            db.execute(_SCHEMA)
        if cleanup:
            self._recover(rebuild=fresh_index)

    # ----------------------------------------------------------------------------- sqlite
    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(self.db_path, timeout=30.0, isolation_level=None,
                                   check_same_thread=False)
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=FULL")
            conn.execute("PRAGMA busy_timeout=30000")
            self._local.conn = conn
            with self._conns_lock:
                self._conns.append(conn)
        return conn

    def close(self) -> None:
        with self._conns_lock:
            for c in self._conns:
                with contextlib.suppress(Exception):
                    c.close()
            self._conns.clear()
        self._local = threading.local()

    # ----------------------------------------------------------------------------- locks
    @contextlib.contextmanager
    def _flock(self, name: str, exclusive: bool, thread_key: str | None = None) -> Iterator[None]:
        """A file lock (across processes); writers of one key also share a thread lock."""
        tl = None
        if thread_key is not None and exclusive:
            with self._thread_locks_guard:
                tl = self._thread_locks.setdefault(thread_key, threading.Lock())
            tl.acquire()
        try:
            if fcntl is None:
                yield
                return
            fd = os.open(self.locks_dir / name, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
                yield
            finally:
                os.close(fd)  # releases the flock
        finally:
            if tl is not None:
                tl.release()

    def _writer(self, object_id: str):
        """Held while writing one id: store.lock shared + <id>.lock exclusive."""
        stack = contextlib.ExitStack()
        stack.enter_context(self._flock("store.lock", exclusive=False))
        stack.enter_context(self._flock(f"{object_id}.lock", exclusive=True, thread_key=object_id))
        return stack

    # ----------------------------------------------------------------------------- recovery
    def _recover(self, rebuild: bool) -> None:
        """Remove staging and unreferenced directories (exclusive store lock)."""
        if fcntl is not None:
            fd = os.open(self.locks_dir / "store.lock", os.O_RDWR | os.O_CREAT, 0o644)
            deadline = time.monotonic() + 30.0
            try:
                while True:
                    try:
                        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                        break
                    except BlockingIOError:
                        if time.monotonic() > deadline:
                            log.warning("store busy; skipping stale-directory cleanup")
                            return
                        time.sleep(0.05)
                self._recover_locked(rebuild)
            finally:
                os.close(fd)
        else:  # pragma: no cover
            self._recover_locked(rebuild)

    def _recover_locked(self, rebuild: bool) -> None:
        for p in self.tmp_dir.iterdir():
            log.info("removing stale staging entry %s", p.name)
            _remove(p)
        if rebuild:
            self._rebuild_index()
        with self._conn() as db:
            rows = db.execute("SELECT id, dir FROM objects").fetchall()
        referenced = {d for _, d in rows}
        for oid, d in rows:
            if not (self.objects_dir / d / "object.json").is_file():
                log.warning("index row %s points to missing directory %s; dropping it", oid, d)
                with self._conn() as db:
                    db.execute("DELETE FROM objects WHERE id = ? AND dir = ?", (oid, d))
        for p in self.objects_dir.iterdir():
            if p.name not in referenced:
                log.info("removing unreferenced object directory %s", p.name)
                _remove(p)

    def _rebuild_index(self) -> None:
        """A new index next to existing object directories: index the newest version of each id."""
        best: dict[str, dict] = {}
        for p in self.objects_dir.iterdir():
            try:
                info = json.loads((p / "object.json").read_text())
                oid = info["id"]
                if p.name != f"{oid}@{info['version']}":
                    continue
            except (OSError, ValueError, KeyError, TypeError):
                continue
            if oid not in best or info["updated_at"] > best[oid]["updated_at"]:
                best[oid] = info
        for info in best.values():
            log.info("re-indexing object %s from %s", info["id"], info["dir"])
            self._insert(info)

    # ----------------------------------------------------------------------------- api
    def put(self, manifest: dict, images: dict[str, bytes], support_data: dict, *,
            replace: bool = False, meta: dict | None = None,
            expect_version: str | None = None) -> tuple[ObjectRecord, bool]:
        oid = checked_id(manifest, images)
        names = [v["image"] for v in manifest["views"]]
        with self._writer(oid):
            existing = self.get(oid)
            check_expected(oid, existing.version if existing else None, expect_version)
            if existing is not None and not replace:
                raise ObjectExists(oid)
            version = f"{time.time_ns():x}-{uuid.uuid4().hex[:8]}"
            now = utc_now()
            files = {n: f"images/{i:04d}{_image_ext(images[n])}" for i, n in enumerate(names)}
            info = {
                "id": oid, "version": version, "dir": f"{oid}@{version}",
                "num_views": len(names), "units": manifest.get("units", "mm"),
                "created_at": existing.created_at if existing else now, "updated_at": now,
                "size_bytes": sum(len(images[n]) for n in names),
                "meta": dict(meta or {}), "files": files,
            }
            staging = self.tmp_dir / version
            (staging / "images").mkdir(parents=True)
            try:
                for n in names:
                    _write_file(staging / files[n], images[n])
                _fsync_dir(staging / "images")
                _write_file(staging / "manifest.json", json.dumps(manifest).encode())
                _write_file(staging / "support.json", json.dumps(support_data).encode())
                _write_file(staging / "object.json", json.dumps(info).encode())
                _fsync_dir(staging)
                final = self.objects_dir / info["dir"]
                os.replace(staging, final)
                _fsync_dir(self.objects_dir)
                _fsync_dir(self.tmp_dir)
            except BaseException:
                _remove(staging)
                raise
            try:
                self._insert(info)  # the commit point
            except BaseException:
                _remove(final)
                raise
            if existing is not None:
                _remove(self.objects_dir / f"{oid}@{existing.version}")
        return _record(info), existing is None

    def _insert(self, info: dict) -> None:
        with self._conn() as db:
            db.execute(
                "INSERT OR REPLACE INTO objects (id, version, dir, num_views, units, created_at,"
                " updated_at, size_bytes, meta) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (info["id"], info["version"], info["dir"], info["num_views"], info["units"],
                 info["created_at"], info["updated_at"], info["size_bytes"],
                 json.dumps(info["meta"])))

    def update_meta(self, object_id: str, version: str, meta: dict) -> bool:
        if not ID_RE.match(object_id):
            return False
        with self._writer(object_id), self._conn() as db:
            cur = db.execute("UPDATE objects SET meta = ? WHERE id = ? AND version = ?",
                             (json.dumps(meta), object_id, version))
            return cur.rowcount == 1

    def get(self, object_id: str) -> ObjectRecord | None:
        if not ID_RE.match(object_id):
            return None
        with self._conn() as db:
            row = db.execute("SELECT id, version, num_views, units, created_at, updated_at,"
                             " size_bytes, meta FROM objects WHERE id = ?",
                             (object_id,)).fetchone()
        return _row_record(row) if row else None

    def list(self, *, limit: int = 100, offset: int = 0) -> list[ObjectRecord]:
        with self._conn() as db:
            rows = db.execute("SELECT id, version, num_views, units, created_at, updated_at,"
                              " size_bytes, meta FROM objects ORDER BY id LIMIT ? OFFSET ?",
                              (int(limit), int(offset))).fetchall()
        return [_row_record(r) for r in rows]

    def count(self) -> int:
        with self._conn() as db:
            return int(db.execute("SELECT COUNT(*) FROM objects").fetchone()[0])

    def load(self, object_id: str) -> StoredObject:
        if not ID_RE.match(object_id):
            raise ObjectNotFound(object_id)
        with self._flock(f"{object_id}.lock", exclusive=False):
            rec = self.get(object_id)
            if rec is None:
                raise ObjectNotFound(object_id)
            d = self.objects_dir / f"{object_id}@{rec.version}"
            try:
                info = json.loads((d / "object.json").read_text())
                manifest = json.loads((d / "manifest.json").read_text())
                support = json.loads((d / "support.json").read_text())
                images = {n: (d / rel).read_bytes() for n, rel in info["files"].items()}
            except FileNotFoundError as exc:  # deleted between get and read (no lock: non-POSIX)
                raise ObjectNotFound(object_id) from exc
        return StoredObject(rec, manifest, images, support)

    def delete(self, object_id: str) -> bool:
        if not ID_RE.match(object_id):
            return False
        with self._writer(object_id):
            rec = self.get(object_id)
            if rec is None:
                return False
            with self._conn() as db:
                db.execute("DELETE FROM objects WHERE id = ?", (object_id,))
            _remove(self.objects_dir / f"{object_id}@{rec.version}")
            for p in self.prepared_dir.glob(f"{object_id}@*"):
                _remove(p)
        return True

    def _prepared_path(self, object_id: str, version: str, key: str) -> Path:
        if not (ID_RE.match(object_id) and KEY_RE.match(str(version)) and KEY_RE.match(key)):
            raise StoreError(f"invalid prepared-data name {object_id!r}@{version!r}-{key!r}")
        return self.prepared_dir / f"{object_id}@{version}-{key}.npz"

    def save_prepared(self, object_id: str, version: str, key: str,
                      write: Callable[[IO[bytes]], None]) -> None:
        path = self._prepared_path(object_id, version, key)
        tmp = self.tmp_dir / f"prepared-{uuid.uuid4().hex}.npz"
        with self._writer(object_id):  # not while the object is being replaced or deleted
            try:
                with open(tmp, "wb") as f:
                    write(f)
                    f.flush()
                    os.fsync(f.fileno())
                os.replace(tmp, path)  # readers see the old file or the whole new one
            finally:
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()

    def load_prepared(self, object_id: str, version: str, key: str,
                      read: Callable[[IO[bytes]], T]) -> T | None:
        path = self._prepared_path(object_id, version, key)
        with self._flock(f"{object_id}.lock", exclusive=False):
            try:
                f = open(path, "rb")  # noqa: SIM115 - closed below
            except FileNotFoundError:
                return None
            with f:
                return read(f)

    def check_writable(self) -> None:
        probe = self.tmp_dir / f".probe-{uuid.uuid4().hex}"
        try:
            _write_file(probe, b"ok")
        finally:
            with contextlib.suppress(FileNotFoundError):
                probe.unlink()
        with self._conn() as db:
            db.execute("BEGIN IMMEDIATE")
            db.execute("ROLLBACK")


def _record(info: dict) -> ObjectRecord:
    return ObjectRecord(info["id"], info["version"], int(info["num_views"]), info["units"],
                        info["created_at"], info["updated_at"], int(info["size_bytes"]),
                        dict(info["meta"]))


def _row_record(row) -> ObjectRecord:
    oid, version, n, units, created, updated, size, meta = row
    return ObjectRecord(oid, version, int(n), units, created, updated, int(size), json.loads(meta))


def _remove(path: Path) -> None:
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
    except FileNotFoundError:
        pass
    except OSError as exc:  # leave it for the next startup's cleanup
        log.warning("could not remove %s: %s", path, exc)
