"""PostgreSQL object store (psycopg 3), shared by any number of service processes and hosts.

Tables (schema version in ``cas6d_schema``, migrated by the service at start)::

    cas6d_object_versions  (object_id, version) -> manifest, support data
    cas6d_images           (object_id, version, idx) -> the encoded image of views[idx]
    cas6d_objects          id -> current version + the record's fields (the visible index)
    cas6d_prepared         (object_id, version, key) -> an estimator's kept preparation

An upload inserts the new version and its images, then inserts or moves the ``cas6d_objects``
row and drops the previous version, all in one transaction, so a reader sees the old object or
the whole new one and a writer that dies mid-upload leaves nothing (the server rolls the open
transaction back).  A delete is one transaction too.  Writers of one id are serialised by a
transaction-scoped advisory lock, so of several concurrent uploads of a new id exactly one
creates it and the others get `ObjectExists`.  Kept preparations reference their object
version (foreign key, ON DELETE CASCADE): they go with the version, and one saved for a
version that has just been replaced or deleted is refused.

User-given strings (image names, units) are kept inside `json` values, which hold any text
(a `text` column refuses NUL characters); ids and versions are checked before they reach SQL.

Connection failures raise `StoreUnavailable` (the API answers 503 with Retry-After); the schema
is created or migrated on the first successful connection.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from typing import IO, TypeVar

import psycopg
from psycopg import errors as pg_errors
from psycopg.types.json import Json

from .base import (
    ObjectExists,
    ObjectNotFound,
    ObjectRecord,
    ObjectStore,
    StoredObject,
    StoreError,
    StoreUnavailable,
    check_expected,
)
from .filesystem import ID_RE, KEY_RE, checked_id, utc_now

log = logging.getLogger(__name__)
T = TypeVar("T")

# Advisory-lock key of schema migrations (any fixed 64-bit number).
_MIGRATION_LOCK = 0x6361733664  # "cas6d"

# (schema version, statements); applied in order, each in the migration transaction.
MIGRATIONS: list[tuple[int, list[str]]] = [
    (1, [
        """CREATE TABLE cas6d_object_versions (
               object_id text NOT NULL,
               version text NOT NULL,
               manifest json NOT NULL,
               support_data json NOT NULL,
               PRIMARY KEY (object_id, version))""",
        """CREATE TABLE cas6d_images (
               object_id text NOT NULL,
               version text NOT NULL,
               idx integer NOT NULL,
               data bytea NOT NULL,
               PRIMARY KEY (object_id, version, idx),
               FOREIGN KEY (object_id, version)
                   REFERENCES cas6d_object_versions ON DELETE CASCADE)""",
        """CREATE TABLE cas6d_objects (
               id text PRIMARY KEY,
               version text NOT NULL,
               num_views integer NOT NULL,
               units json NOT NULL,
               created_at text NOT NULL,
               updated_at text NOT NULL,
               size_bytes bigint NOT NULL,
               meta json NOT NULL,
               FOREIGN KEY (id, version)
                   REFERENCES cas6d_object_versions (object_id, version))""",
        """CREATE TABLE cas6d_prepared (
               object_id text NOT NULL,
               version text NOT NULL,
               key text NOT NULL,
               data bytea NOT NULL,
               saved_at timestamptz NOT NULL DEFAULT now(),
               PRIMARY KEY (object_id, version, key),
               FOREIGN KEY (object_id, version)
                   REFERENCES cas6d_object_versions ON DELETE CASCADE)""",
    ]),
]
SCHEMA_VERSION = MIGRATIONS[-1][0]

_RECORD_COLUMNS = "id, version, num_views, units, created_at, updated_at, size_bytes, meta"


def redact(url: str) -> str:
    """The URL without its password (for logs and errors)."""
    try:
        info = psycopg.conninfo.conninfo_to_dict(url)
    except psycopg.ProgrammingError:
        return "postgresql://(unparsable URL)"
    host, port, db = info.get("host", ""), info.get("port", ""), info.get("dbname", "")
    user = info.get("user")
    return f"postgresql://{user + '@' if user else ''}{host}{':' + port if port else ''}/{db}"


class PostgresStore(ObjectStore):
    """`url`: a libpq connection URL.  `timeout_s` bounds each connection attempt; at most
    `max_idle` connections are kept open between calls."""

    def __init__(self, url: str, *, timeout_s: float = 5.0, max_idle: int = 16,
                 application_name: str = "cas6d") -> None:
        try:
            psycopg.conninfo.conninfo_to_dict(url)
        except psycopg.ProgrammingError as exc:
            raise ValueError(f"invalid PostgreSQL URL {redact(url)}: {exc}") from exc
        self.url = url
        self.name = redact(url)
        self.timeout_s = timeout_s
        self.max_idle = max_idle
        self.application_name = application_name
        self._idle: list[psycopg.Connection] = []
        self._lock = threading.Lock()
        self._schema_ok = False
        self._schema_lock = threading.Lock()
        try:
            self._ensure_schema()
        except StoreUnavailable as exc:  # not reachable yet: retried on each use
            log.warning("%s; the schema is checked again on each request", exc)

    # ------------------------------------------------------------------------ connections
    def _connect(self) -> psycopg.Connection:
        try:
            # TCP keepalives: a database host that vanished is noticed in about 20 s
            return psycopg.connect(self.url, connect_timeout=max(1, round(self.timeout_s)),
                                   application_name=self.application_name, keepalives=1,
                                   keepalives_idle=10, keepalives_interval=5,
                                   keepalives_count=2)
        except psycopg.OperationalError as exc:
            raise StoreUnavailable(f"database {self.name} unreachable: "
                                   f"{str(exc).strip().splitlines()[0]}") from exc

    @contextlib.contextmanager
    def _conn(self, reused: list[bool] | None = None) -> Iterator[psycopg.Connection]:
        """A connection, idle and outside a transaction; back to the idle list afterwards
        unless it broke or was left inside a transaction.  `reused` gets whether it was an
        idle one (which may have died with a server restart)."""
        with self._lock:
            conn = self._idle.pop() if self._idle else None
        if conn is None or conn.closed:
            conn = self._connect()
        elif reused is not None:
            reused.append(True)
        try:
            yield conn
        except psycopg.OperationalError as exc:
            conn.close()
            raise StoreUnavailable(f"database {self.name}: "
                                   f"{str(exc).strip().splitlines()[0]}") from exc
        finally:
            self._release(conn)

    def _release(self, conn: psycopg.Connection) -> None:
        if not conn.closed and conn.info.transaction_status == psycopg.pq.TransactionStatus.IDLE:
            with self._lock:
                if len(self._idle) < self.max_idle:
                    self._idle.append(conn)
                    return
        conn.close()

    def _run(self, fn: Callable[[psycopg.Connection], T], *, read_only: bool = False) -> T:
        """`fn(conn)` inside one transaction.  When a reused idle connection turns out dead
        (the server restarted), the idle connections are dropped and the call is run once
        more on a new one, unless the failure came at a write's commit (it may have been
        applied)."""
        self._ensure_schema()
        for attempt in (0, 1):
            reused: list[bool] = []
            committing = False
            try:
                with self._conn(reused) as conn:
                    if read_only:
                        conn.isolation_level = psycopg.IsolationLevel.REPEATABLE_READ
                        conn.read_only = True
                    else:
                        conn.isolation_level = None
                        conn.read_only = None
                    with conn.transaction():
                        result = fn(conn)
                        committing = True
                    return result
            except StoreUnavailable:
                if attempt == 1 or not reused or (committing and not read_only):
                    raise
                self.close()
        raise AssertionError("unreachable")

    def close(self) -> None:
        with self._lock:
            idle, self._idle = self._idle, []
        for c in idle:
            with contextlib.suppress(Exception):
                c.close()

    # ------------------------------------------------------------------------ schema
    def _ensure_schema(self) -> None:
        if self._schema_ok:
            return
        with self._schema_lock:
            if self._schema_ok:
                return
            with self._conn() as conn, conn.transaction():
                self._migrate(conn)
            self._schema_ok = True

    def _migrate(self, conn: psycopg.Connection) -> None:
        """Bring the schema to SCHEMA_VERSION; several processes starting at once take turns
        (advisory lock), and a schema newer than this code is refused."""
        conn.execute("SELECT pg_advisory_xact_lock(%s)", (_MIGRATION_LOCK,))
        conn.execute("CREATE TABLE IF NOT EXISTS cas6d_schema ("
                     " version integer PRIMARY KEY,"
                     " applied_at timestamptz NOT NULL DEFAULT now())")
        row = conn.execute("SELECT coalesce(max(version), 0) FROM cas6d_schema").fetchone()
        current = int(row[0])
        if current > SCHEMA_VERSION:
            raise StoreError(f"database {self.name} has schema version {current}; this service"
                             f" knows versions up to {SCHEMA_VERSION} (upgrade the service)")
        for version, statements in MIGRATIONS:
            if version <= current:
                continue
            log.info("migrating %s to schema version %d", self.name, version)
            for sql in statements:
                conn.execute(sql)
            conn.execute("INSERT INTO cas6d_schema (version) VALUES (%s)", (version,))

    def schema_version(self) -> int:
        return self._run(lambda c: int(c.execute(
            "SELECT coalesce(max(version), 0) FROM cas6d_schema").fetchone()[0]), read_only=True)

    # ------------------------------------------------------------------------ objects
    @staticmethod
    def _lock_id(conn: psycopg.Connection, object_id: str) -> None:
        """Serialise the writers of one id until the end of the transaction."""
        conn.execute("SELECT pg_advisory_xact_lock(hashtextextended(%s, 0))",
                     (f"cas6d-object:{object_id}",))

    def put(self, manifest: dict, images: dict[str, bytes], support_data: dict, *,
            replace: bool = False, meta: dict | None = None,
            expect_version: str | None = None) -> tuple[ObjectRecord, bool]:
        oid = checked_id(manifest, images)
        names = [v["image"] for v in manifest["views"]]
        version = f"{time.time_ns():x}-{uuid.uuid4().hex[:8]}"

        def write(conn: psycopg.Connection) -> tuple[ObjectRecord, bool]:
            self._lock_id(conn, oid)
            old = conn.execute("SELECT version, created_at FROM cas6d_objects WHERE id = %s",
                               (oid,)).fetchone()
            check_expected(oid, old[0] if old else None, expect_version)
            if old is not None and not replace:
                raise ObjectExists(oid)
            now = utc_now()
            rec = ObjectRecord(oid, version, len(names), manifest.get("units", "mm"),
                               old[1] if old else now, now,
                               sum(len(images[n]) for n in names), dict(meta or {}))
            conn.execute("INSERT INTO cas6d_object_versions (object_id, version, manifest,"
                         " support_data) VALUES (%s, %s, %s, %s)",
                         (oid, version, Json(manifest), Json(support_data)))
            with conn.cursor() as cur:
                cur.executemany("INSERT INTO cas6d_images (object_id, version, idx, data)"
                                " VALUES (%s, %s, %s, %s)",
                                [(oid, version, i, images[n]) for i, n in enumerate(names)])
            values = (rec.version, rec.num_views, Json(rec.units), rec.created_at,
                      rec.updated_at, rec.size_bytes, Json(rec.meta))
            if old is None:
                conn.execute(f"INSERT INTO cas6d_objects ({_RECORD_COLUMNS}) VALUES"
                             " (%s, %s, %s, %s, %s, %s, %s, %s)", (oid, *values))
            else:
                conn.execute("UPDATE cas6d_objects SET version = %s, num_views = %s, units = %s,"
                             " created_at = %s, updated_at = %s, size_bytes = %s, meta = %s"
                             " WHERE id = %s", (*values, oid))
                conn.execute("DELETE FROM cas6d_object_versions WHERE object_id = %s"
                             " AND version = %s", (oid, old[0]))
            return rec, old is None

        return self._run(write)

    def update_meta(self, object_id: str, version: str, meta: dict) -> bool:
        if not ID_RE.match(object_id):
            return False
        return self._run(lambda c: c.execute(
            "UPDATE cas6d_objects SET meta = %s WHERE id = %s AND version = %s RETURNING id",
            (Json(meta), object_id, version)).fetchone() is not None)

    def get(self, object_id: str) -> ObjectRecord | None:
        if not ID_RE.match(object_id):
            return None
        row = self._run(lambda c: c.execute(f"SELECT {_RECORD_COLUMNS} FROM cas6d_objects"
                                            " WHERE id = %s", (object_id,)).fetchone(),
                        read_only=True)
        return _row_record(row) if row else None

    def list(self, *, limit: int = 100, offset: int = 0) -> list[ObjectRecord]:
        rows = self._run(lambda c: c.execute(f"SELECT {_RECORD_COLUMNS} FROM cas6d_objects"
                                             " ORDER BY id LIMIT %s OFFSET %s",
                                             (int(limit), int(offset))).fetchall(),
                         read_only=True)
        return [_row_record(r) for r in rows]

    def count(self) -> int:
        return self._run(lambda c: int(c.execute(
            "SELECT count(*) FROM cas6d_objects").fetchone()[0]), read_only=True)

    def load(self, object_id: str) -> StoredObject:
        if not ID_RE.match(object_id):
            raise ObjectNotFound(object_id)

        def read(conn: psycopg.Connection) -> StoredObject:  # one snapshot (REPEATABLE READ)
            row = conn.execute(f"SELECT {_RECORD_COLUMNS} FROM cas6d_objects WHERE id = %s",
                               (object_id,)).fetchone()
            if row is None:
                raise ObjectNotFound(object_id)
            rec = _row_record(row)
            manifest, support = conn.execute(
                "SELECT manifest, support_data FROM cas6d_object_versions"
                " WHERE object_id = %s AND version = %s", (object_id, rec.version)).fetchone()
            names = [v["image"] for v in manifest["views"]]
            images = {names[i]: bytes(data) for i, data in conn.execute(
                "SELECT idx, data FROM cas6d_images WHERE object_id = %s AND version = %s"
                " ORDER BY idx", (object_id, rec.version))}
            return StoredObject(rec, manifest, images, support)

        return self._run(read, read_only=True)

    def delete(self, object_id: str) -> bool:
        if not ID_RE.match(object_id):
            return False

        def remove(conn: psycopg.Connection) -> bool:
            self._lock_id(conn, object_id)
            gone = conn.execute("DELETE FROM cas6d_objects WHERE id = %s RETURNING version",
                                (object_id,)).fetchone()
            conn.execute("DELETE FROM cas6d_object_versions WHERE object_id = %s", (object_id,))
            return gone is not None

        return self._run(remove)

    # ------------------------------------------------------------------------ prepared
    def save_prepared(self, object_id: str, version: str, key: str,
                      write: Callable[[IO[bytes]], None]) -> None:
        if not (ID_RE.match(object_id) and KEY_RE.match(str(version)) and KEY_RE.match(key)):
            raise StoreError(f"invalid prepared-data name {object_id!r}@{version!r}-{key!r}")
        buf = io.BytesIO()
        write(buf)
        data = buf.getvalue()

        def save(conn: psycopg.Connection) -> None:
            try:
                conn.execute("INSERT INTO cas6d_prepared (object_id, version, key, data)"
                             " VALUES (%s, %s, %s, %s) ON CONFLICT (object_id, version, key)"
                             " DO UPDATE SET data = EXCLUDED.data, saved_at = now()",
                             (object_id, version, key, data))
            except pg_errors.ForeignKeyViolation as exc:
                raise StoreError(f"object {object_id!r} version {version} is no longer"
                                 " stored") from exc

        self._run(save)

    def load_prepared(self, object_id: str, version: str, key: str,
                      read: Callable[[IO[bytes]], T]) -> T | None:
        if not (ID_RE.match(object_id) and KEY_RE.match(str(version)) and KEY_RE.match(key)):
            raise StoreError(f"invalid prepared-data name {object_id!r}@{version!r}-{key!r}")
        row = self._run(lambda c: c.execute(
            "SELECT data FROM cas6d_prepared WHERE object_id = %s AND version = %s"
            " AND key = %s", (object_id, version, key)).fetchone(), read_only=True)
        return None if row is None else read(io.BytesIO(bytes(row[0])))

    def check_writable(self) -> None:
        def probe(conn: psycopg.Connection) -> None:
            if conn.execute("SELECT pg_is_in_recovery()").fetchone()[0]:
                raise StoreError(f"database {self.name} is a read-only standby")

        self._run(probe)


def _row_record(row) -> ObjectRecord:
    oid, version, n, units, created, updated, size, meta = row
    if isinstance(meta, str):
        meta = json.loads(meta)
    return ObjectRecord(oid, version, int(n), units, created, updated, int(size), dict(meta))
