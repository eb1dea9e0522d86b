"""The PostgreSQL store against a real server: round trip, one-transaction writes, concurrent
uploads of one id, kept preparations, schema migration, an unreachable database."""

from __future__ import annotations

import threading

import psycopg
import pytest

from service.store import ObjectExists, ObjectNotFound, StoreError, StoreUnavailable, open_store
from service.store.pg_server import LocalPostgres, find_pg_bin
from service.store.postgres import SCHEMA_VERSION, PostgresStore

from .test_store import check_build_status, images, manifest, put


def read(f):
    return f.read()


def test_roundtrip_replace_delete(pg_url):
    s = open_store("auto", pg_url)
    assert isinstance(s, PostgresStore)
    rec, created = put(s, "ape")
    assert created and rec.num_views == 4 and rec.meta == {"tag": "a"}
    assert s.get("ape") == rec and s.count() == 1 and [r.id for r in s.list()] == ["ape"]
    obj = s.load("ape")
    assert obj.images == images(b"a") and obj.manifest == manifest("ape")
    assert obj.support_data == {"fps_order": [0, 1, 2, 3]} and obj.record == rec
    with pytest.raises(ObjectExists):
        put(s, "ape")
    rec2, created = put(s, "ape", b"b", replace=True)
    assert not created and rec2.version != rec.version and rec2.created_at == rec.created_at
    assert s.load("ape").images == images(b"b")
    with psycopg.connect(pg_url) as c:  # the old version and its images are gone
        assert c.execute("SELECT version FROM cas6d_object_versions").fetchall() == [
            (rec2.version,)]
        assert c.execute("SELECT count(*) FROM cas6d_images").fetchone()[0] == 4
    assert s.delete("ape") and not s.delete("ape") and s.get("ape") is None
    with pytest.raises(ObjectNotFound):
        s.load("ape")
    with psycopg.connect(pg_url) as c:
        for table in ("cas6d_objects", "cas6d_object_versions", "cas6d_images"):
            assert c.execute(f"SELECT count(*) FROM {table}").fetchone()[0] == 0, table
    for bad in ("../x", "", "a/b", "x" * 65):
        assert s.get(bad) is None and not s.delete(bad)
    s.check_writable()
    s.close()


def test_build_status(pg_url):
    s = PostgresStore(pg_url)
    check_build_status(s)
    with psycopg.connect(pg_url) as c:  # one version left: the plain object's
        assert c.execute("SELECT count(*) FROM cas6d_object_versions").fetchone()[0] == 1
    s.close()


def test_prepared_blobs_are_kept_per_version_and_key_and_go_with_the_version(pg_url):
    s = PostgresStore(pg_url)
    rec, _ = put(s, "ape")
    assert s.load_prepared("ape", rec.version, "net1", read) is None
    s.save_prepared("ape", rec.version, "net1", lambda f: f.write(b"maps-1"))
    assert s.load_prepared("ape", rec.version, "net1", read) == b"maps-1"
    assert s.load_prepared("ape", rec.version, "net2", read) is None
    s.save_prepared("ape", rec.version, "net1", lambda f: f.write(b"maps-2"))
    other = PostgresStore(pg_url)  # another replica reads what this one saved
    assert other.load_prepared("ape", rec.version, "net1", read) == b"maps-2"
    rec2, _ = put(s, "ape", b"b", replace=True)
    assert s.load_prepared("ape", rec.version, "net1", read) is None  # went with version 1
    with pytest.raises(StoreError, match="no longer stored"):  # late save for the old version
        s.save_prepared("ape", rec.version, "net1", lambda f: f.write(b"late"))
    s.save_prepared("ape", rec2.version, "net1", lambda f: f.write(b"v2"))
    assert s.delete("ape")
    with psycopg.connect(pg_url) as c:
        assert c.execute("SELECT count(*) FROM cas6d_prepared").fetchone()[0] == 0
    with pytest.raises(StoreError):
        s.save_prepared("ape", "../x", "net1", lambda f: f.write(b""))


def test_concurrent_uploads_of_one_id_create_it_once(pg_url):
    """8 stores (as 8 replicas) upload one new id at once: exactly one creates it."""
    stores = [PostgresStore(pg_url) for _ in range(8)]
    barrier = threading.Barrier(len(stores))
    outcomes: list = []

    def upload(i):
        barrier.wait()
        try:
            outcomes.append(put(stores[i], "cat", bytes([65 + i]))[1])
        except ObjectExists:
            outcomes.append("exists")

    threads = [threading.Thread(target=upload, args=(i,)) for i in range(len(stores))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert sorted(outcomes, key=str) == [True] + ["exists"] * 7
    assert stores[0].count() == 1


def test_readers_never_see_half_an_object(pg_url):
    """While one store replaces an object 20 times, readers on another always load one
    complete version: every image carries the same tag, and the record matches."""
    writer, reader = PostgresStore(pg_url), PostgresStore(pg_url)
    put(writer, "ape", b"0")
    stop = threading.Event()
    seen: set[str] = set()
    bad: list = []

    def read_loop():
        while not stop.is_set():
            obj = reader.load("ape")
            tags = {img[4:5] for img in obj.images.values()}
            if len(tags) != 1 or obj.record.meta["tag"].encode() not in tags:
                bad.append((obj.record.version, tags))
            seen.add(obj.record.version)

    t = threading.Thread(target=read_loop)
    t.start()
    try:
        for i in range(1, 21):
            put(writer, "ape", str(i % 10).encode(), replace=True)
    finally:
        stop.set()
        t.join(30)
    assert not bad, bad[:3]
    assert len(seen) >= 2


def test_schema_is_versioned_and_migrated_once(pg_url):
    stores = [PostgresStore(pg_url) for _ in range(3)]  # three replicas starting together
    assert all(s.schema_version() == SCHEMA_VERSION for s in stores)
    with psycopg.connect(pg_url) as c:
        assert c.execute("SELECT version FROM cas6d_schema").fetchall() == [(SCHEMA_VERSION,)]
        c.execute("INSERT INTO cas6d_schema (version) VALUES (%s)", (SCHEMA_VERSION + 1,))
    with pytest.raises(StoreError, match="schema version"):
        PostgresStore(pg_url).get("ape")  # a database migrated by a newer service


@pytest.mark.skipif(find_pg_bin() is None, reason="PostgreSQL binaries not found")
def test_unreachable_database_then_back():
    """No server: each call raises StoreUnavailable at once; once the server is up (same
    port), the same store object migrates the schema and works."""
    pg = LocalPostgres().start()
    try:
        pg.stop_server()
        s = PostgresStore(pg.url, timeout_s=2)
        for call in (lambda: s.get("ape"), s.count, s.check_writable, lambda: put(s, "ape")):
            with pytest.raises(StoreUnavailable, match="unreachable"):
                call()
        pg.start_server()
        put(s, "ape")
        assert s.get("ape").id == "ape"
        pg.stop_server()  # a restart while connections are open: reads reconnect
        pg.start_server()
        assert s.count() == 1
    finally:
        pg.stop()


def test_any_text_in_names_and_units_round_trips(pg_url):
    """Image names and units are user text: NUL and other control characters included."""
    s = PostgresStore(pg_url)
    m = manifest("odd")
    m["units"] = "m\x00m"
    names = ["a\x00.png", "b\n\t.png", "c\u00e9\U0001f600.png", "d.png"]
    for v, n in zip(m["views"], names, strict=True):
        v["image"] = n
    imgs = {n: b"\x89PNG" + bytes([i]) for i, n in enumerate(names)}
    rec, _ = s.put(m, imgs, {"note": "\x00"}, meta={"image_names": names})
    assert rec.units == "m\x00m" and s.get("odd") == rec
    obj = s.load("odd")
    assert obj.images == imgs and obj.manifest == m and obj.support_data == {"note": "\x00"}
    assert obj.record.meta == {"image_names": names}


def test_invalid_url_is_refused():
    with pytest.raises(ValueError, match="invalid PostgreSQL URL"):
        PostgresStore("postgresql://h/db?bogus_option=1")
