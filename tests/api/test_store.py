"""The filesystem store: atomic visibility, crash recovery, concurrency, restarts."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest

from service.store import FilesystemStore, ObjectExists, ObjectNotFound

from .conftest import REPO


def manifest(oid: str, n: int = 4) -> dict:
    return {"id": oid, "units": "mm", "extent": {"center": [0, 0, 0], "size": [1, 1, 1]},
            "views": [{"image": f"v{i}.png", "K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]],
                       "pose": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 5]]} for i in range(n)]}


def images(tag: bytes, n: int = 4) -> dict[str, bytes]:
    return {f"v{i}.png": b"\x89PNG" + tag + bytes([i]) * 100 for i in range(n)}


def put(store, oid, tag=b"a", replace=False):
    return store.put(manifest(oid), images(tag), {"fps_order": [0, 1, 2, 3]}, replace=replace,
                     meta={"tag": tag.decode()})


def dirs(root: Path, sub: str) -> list[str]:
    return sorted(p.name for p in (root / sub).iterdir())


def test_roundtrip(tmp_path):
    s = FilesystemStore(tmp_path)
    rec, created = put(s, "ape")
    assert created and rec.num_views == 4 and rec.meta == {"tag": "a"}
    assert s.get("ape") == rec and s.count() == 1 and [r.id for r in s.list()] == ["ape"]
    obj = s.load("ape")
    assert obj.images == images(b"a") and obj.manifest == manifest("ape")
    assert obj.support_data == {"fps_order": [0, 1, 2, 3]}
    with pytest.raises(ObjectExists):
        put(s, "ape")
    rec2, created = put(s, "ape", b"b", replace=True)
    assert not created and rec2.version != rec.version and rec2.created_at == rec.created_at
    assert s.load("ape").images == images(b"b")
    assert dirs(tmp_path, "objects") == [f"ape@{rec2.version}"]  # old version removed
    assert s.delete("ape") and not s.delete("ape") and s.get("ape") is None
    with pytest.raises(ObjectNotFound):
        s.load("ape")
    assert dirs(tmp_path, "objects") == [] and dirs(tmp_path, "tmp") == []
    for bad in ("../x", "", "a/b", "x" * 65):
        assert s.get(bad) is None and not s.delete(bad)
    s.check_writable()
    s.close()


def test_prepared_data_is_kept_per_version_and_key_and_goes_with_the_object(tmp_path):
    """An estimator's kept preparation: written whole through a temporary file, read back by
    (id, version, key) only, and removed when the object is deleted."""
    from service.store import StoreError

    s = FilesystemStore(tmp_path)
    rec, _ = put(s, "ape")

    def read(f):
        return f.read()

    assert s.load_prepared("ape", rec.version, "net1", read) is None
    s.save_prepared("ape", rec.version, "net1", lambda f: f.write(b"maps-1"))
    assert s.load_prepared("ape", rec.version, "net1", read) == b"maps-1"
    assert s.load_prepared("ape", rec.version, "net2", read) is None  # another model's
    s.save_prepared("ape", rec.version, "net1", lambda f: f.write(b"maps-2"))
    assert s.load_prepared("ape", rec.version, "net1", read) == b"maps-2"

    def fails(f):
        f.write(b"half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        s.save_prepared("ape", rec.version, "net1", fails)
    assert s.load_prepared("ape", rec.version, "net1", read) == b"maps-2"  # the old one whole
    assert dirs(tmp_path, "tmp") == []
    with pytest.raises(StoreError):
        s.save_prepared("ape", rec.version, "../x", lambda f: None)
    assert s.delete("ape")
    assert dirs(tmp_path, "prepared") == []


def test_survives_reopen_and_rebuilds_lost_index(tmp_path):
    s = FilesystemStore(tmp_path)
    put(s, "a")
    put(s, "b", b"x")
    s.close()
    s = FilesystemStore(tmp_path)
    assert [r.id for r in s.list()] == ["a", "b"]
    s.close()
    for p in tmp_path.glob("index.sqlite3*"):
        p.unlink()
    s = FilesystemStore(tmp_path)
    assert [r.id for r in s.list()] == ["a", "b"] and s.load("b").images == images(b"x")
    s.close()


CRASH = textwrap.dedent("""
    import os, sys
    sys.path.insert(0, {repo!r})
    from service.store import filesystem as fs
    from tests.api.test_store import put
    where = sys.argv[1]
    store = fs.FilesystemStore(sys.argv[2])
    if where == "staging":          # some files written, nothing renamed yet
        fs._fsync_dir = lambda p: os._exit(9)
    elif where == "before-commit":  # directory renamed into objects/, index not updated
        fs.FilesystemStore._insert = lambda self, info: os._exit(9)
    elif where == "after-commit":   # index updated, old version directory not removed
        fs._remove = lambda p: os._exit(9)
    put(store, "ape", b"new", replace=True)
    os._exit(0)
""")


@pytest.mark.parametrize("where", ["staging", "before-commit", "after-commit"])
@pytest.mark.parametrize("existing", [False, True])
def test_crash_mid_put_leaves_no_partial_object(tmp_path, where, existing):
    if existing:
        s = FilesystemStore(tmp_path)
        old, _ = put(s, "ape", b"old")
        s.close()
    script = tmp_path.parent / f"crash_{tmp_path.name}.py"
    script.write_text(CRASH.format(repo=str(REPO)))
    rc = subprocess.run([sys.executable, str(script), where, str(tmp_path)], cwd=REPO,
                        timeout=60).returncode
    if where == "after-commit" and not existing:
        assert rc == 0  # nothing to remove: the put completed
    else:
        assert rc == 9
    s = FilesystemStore(tmp_path)  # startup recovery
    rec = s.get("ape")
    if where == "after-commit":
        assert rec is not None and s.load("ape").images == images(b"new")
    elif existing:
        assert rec == old and s.load("ape").images == images(b"old")
    else:
        assert rec is None and s.count() == 0
    assert dirs(tmp_path, "tmp") == []
    expected = [f"ape@{rec.version}"] if rec else []
    assert dirs(tmp_path, "objects") == expected
    s.close()


def test_concurrent_writers_and_readers(tmp_path):
    s = FilesystemStore(tmp_path)
    results = []

    def create(i):
        try:
            put(s, "same", f"{i}".encode())
            results.append("ok")
        except ObjectExists:
            results.append("exists")

    threads = [threading.Thread(target=create, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(results) == ["exists"] * 7 + ["ok"]

    errors = []
    stop = threading.Event()

    def writer(i):
        for k in range(10):
            put(s, "hot", f"w{i}-{k}".encode(), replace=True)

    def reader():
        while not stop.is_set():
            try:
                obj = s.load("hot")
            except ObjectNotFound:
                continue
            tags = {b[4:-100] for b in obj.images.values()}
            if len(tags) != 1 or obj.record.meta["tag"].encode() not in tags:
                errors.append(tags)

    put(s, "hot", b"start")
    readers = [threading.Thread(target=reader) for _ in range(3)]
    writers = [threading.Thread(target=writer, args=(i,)) for i in range(3)]
    for t in readers + writers:
        t.start()
    for t in writers:
        t.join()
    stop.set()
    for t in readers:
        t.join()
    assert errors == []
    assert len(dirs(tmp_path, "objects")) == 2  # "same" and "hot", one version each
    s.close()


def test_two_processes_share_a_store(tmp_path):
    code = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(REPO)!r})
        from service.store import FilesystemStore
        from tests.api.test_store import put
        s = FilesystemStore(sys.argv[1])
        for k in range(5):
            put(s, sys.argv[2] + str(k))
            put(s, "shared", sys.argv[2].encode(), replace=True)
    """)
    FilesystemStore(tmp_path).close()
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path), tag], cwd=REPO)
             for tag in ("p", "q")]
    assert [p.wait(60) for p in procs] == [0, 0]
    s = FilesystemStore(tmp_path)
    assert s.count() == 11
    assert json.loads(json.dumps(s.load("shared").manifest))["id"] == "shared"
    assert len(dirs(tmp_path, "objects")) == 11
    s.close()


def check_build_status(s) -> None:
    """A store keeps an object's status in its record's meta: `update_meta` writes one
    version's meta, `put(expect_version=...)` writes only over that version (both stores)."""
    from service.store import ObjectChanged

    rec, _ = s.put(manifest("cap"), images(b"u"), {}, meta={"status": "building",
                                                            "build": {"progress": 0.0}})
    assert s.get("cap").status == "building" and rec.status == "building"
    assert s.update_meta("cap", rec.version, {"status": "building", "build": {"progress": 0.5}})
    assert s.get("cap").meta["build"] == {"progress": 0.5}
    assert not s.update_meta("cap", "0-other", {"status": "failed"})
    assert not s.update_meta("nothing", rec.version, {"status": "failed"})
    newer, _ = put(s, "cap", b"n", replace=True)  # the user replaced it during the build
    with pytest.raises(ObjectChanged):
        s.put(manifest("cap"), images(b"r"), {}, replace=True, meta={"status": "ready"},
              expect_version=rec.version)
    assert s.get("cap") == newer and s.load("cap").images == images(b"n")
    done, created = s.put(manifest("cap"), images(b"r"), {}, replace=True,
                          meta={"status": "ready"}, expect_version=newer.version)
    assert not created and s.get("cap").status == "ready" and done.status == "ready"
    assert not s.update_meta("cap", newer.version, {"status": "failed"})  # version gone
    assert s.delete("cap")
    with pytest.raises(ObjectChanged):
        s.put(manifest("cap"), images(b"r"), {}, replace=True, expect_version=done.version)
    assert s.get("cap") is None and put(s, "plain")[0].status == "ready"


def test_build_status(tmp_path):
    s = FilesystemStore(tmp_path)
    check_build_status(s)
    assert dirs(tmp_path, "tmp") == [] and len(dirs(tmp_path, "objects")) == 1
    s.close()
