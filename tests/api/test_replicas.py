"""Two service replicas on one PostgreSQL database: what one writes the other answers from at
once (upload, replace, delete), a preparation made by one is read by the other, concurrent
uploads of one id create it once, SIGKILL in the middle of an upload's transaction leaves
nothing, and an unreachable database gives /readyz 503 and 503 + Retry-After."""

from __future__ import annotations

import copy
import json
import re
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import psycopg
import pytest

from service.store.pg_server import LocalPostgres

from .conftest import FAKE_MODULE, Server
from .helpers import assert_problem, pose_parts

ENV = {"CAS6D_ESTIMATOR": "test-kept", "CAS6D_ESTIMATOR_MODULES": FAKE_MODULE}


def metric(client: httpx.Client, name: str, labels: str = "") -> float:
    """A sample of /metrics (0 when the series is absent)."""
    text = client.get("/metrics").text
    m = re.search(rf"^{re.escape(name + labels)} (\S+)$", text, re.M)
    return float(m.group(1)) if m else 0.0


def query(client: httpx.Client, object_id: str, ann) -> httpx.Response:
    data, files = pose_parts(ann.image_path.read_bytes(), ann.K)
    return client.post(f"/objects/{object_id}/pose", data=data, files=files)


def shifted(manifest: dict, dz: float) -> dict:
    """The manifest with every support pose moved `dz` along the camera's z axis."""
    m = copy.deepcopy(manifest)
    for v in m["views"]:
        v["pose"][2][3] += dz
    return m


@pytest.fixture(scope="module")
def replicas(postgres, tmp_path_factory):
    d = tmp_path_factory.mktemp("replicas")
    url = postgres.create_database("cas6d_replicas")
    servers = [Server(url, d, env=ENV) for _ in range(2)]
    with ThreadPoolExecutor(2) as ex:
        list(ex.map(lambda s: s.start(), servers))
    yield servers
    for s in servers:
        s.stop()


@pytest.fixture
def ab(replicas):
    with replicas[0].client() as a, replicas[1].client() as b:
        yield a, b


def test_upload_on_one_query_on_the_other_reuses_its_preparation(ab, lmo_ape):
    a, b = ab
    data, files = lmo_ape.upload_parts()
    r = a.post("/objects", data=data, files=files)
    assert r.status_code == 201, r.text
    assert b.get(f"/objects/{lmo_ape.object_id}").json()["loaded"] is False
    ann = lmo_ape.support[3]  # a support frame: the oracle answers its exact pose
    for _ in range(2):
        r = query(b, lmo_ape.object_id, ann)
        assert r.status_code == 200, r.text
        assert np.allclose(np.asarray(r.json()["pose"]["matrix"])[:3], ann.pose, atol=1e-9)
    # b read the preparation a saved at upload instead of building it, then hit its cache
    assert metric(b, "cas6d_estimator_build_duration_seconds_count", '{trigger="disk"}') == 1
    assert metric(b, "cas6d_estimator_build_duration_seconds_count", '{trigger="lazy"}') == 0
    assert metric(b, "cas6d_estimator_cache_hits_total") == 1
    assert metric(b, "cas6d_estimator_cache_bytes") > 0
    assert b.get(f"/objects/{lmo_ape.object_id}").json()["loaded"] is True


def test_replace_on_one_the_other_answers_from_the_new_version(ab, lmo_ape):
    a, b = ab
    ann = lmo_ape.support[3]
    assert query(b, lmo_ape.object_id, ann).status_code == 200  # b holds version 1
    _, files = lmo_ape.upload_parts()
    m2 = shifted(lmo_ape.manifest, 100.0)
    r = a.put(f"/objects/{lmo_ape.object_id}", data={"manifest": json.dumps(m2)}, files=files)
    assert r.status_code == 200, r.text
    r = query(b, lmo_ape.object_id, ann)
    assert r.status_code == 200, r.text
    want = ann.pose.copy()
    want[2, 3] += 100.0
    assert np.allclose(np.asarray(r.json()["pose"]["matrix"])[:3], want, atol=1e-9)
    info = b.get(f"/objects/{lmo_ape.object_id}").json()
    assert info["version"] == a.get(f"/objects/{lmo_ape.object_id}").json()["version"]


def test_delete_on_one_the_other_answers_404_at_once(ab, lmo_ape):
    a, b = ab
    ann = lmo_ape.support[3]
    assert query(b, lmo_ape.object_id, ann).status_code == 200  # cached on b
    assert a.delete(f"/objects/{lmo_ape.object_id}").status_code == 204
    assert_problem(query(b, lmo_ape.object_id, ann), 404, "path.object_id")
    assert_problem(b.get(f"/objects/{lmo_ape.object_id}"), 404)
    assert b.get("/objects").json()["total"] == 0


def test_concurrent_uploads_across_replicas_create_the_id_once(replicas, lmo_ape):
    m = dict(lmo_ape.manifest, id="dup")
    _, files = lmo_ape.upload_parts()

    def upload(i):
        with replicas[i % 2].client() as c:
            return c.post("/objects", data={"manifest": json.dumps(m)}, files=files).status_code

    with ThreadPoolExecutor(6) as ex:
        codes = list(ex.map(upload, range(6)))
    assert sorted(codes) == [201] + [409] * 5, codes
    with replicas[1].client() as c:
        assert c.delete("/objects/dup").status_code == 204


def _backends(conn: psycopg.Connection) -> list[tuple]:
    return conn.execute("SELECT pid, wait_event_type, backend_xid IS NOT NULL"
                        " FROM pg_stat_activity WHERE application_name = 'cas6d'"
                        " AND datname = current_database()").fetchall()


def test_sigkill_inside_the_upload_transaction_leaves_nothing(tmp_path, pg_url, lmo_ape):
    """The test holds a SHARE lock on cas6d_objects, so the upload's transaction stops at its
    last insert after writing the version and its images; the replica is then killed with
    SIGKILL.  The database rolls the transaction back: no row of the object remains, and
    the same upload succeeds on the restarted replica."""
    server = Server(pg_url, tmp_path, env=ENV).start()
    data, files = lmo_ape.upload_parts()
    outcome: dict = {}

    def upload():
        try:
            with server.client() as c:
                outcome["r"] = c.post("/objects", data=data, files=files)
        except httpx.HTTPError as exc:
            outcome["error"] = exc

    try:
        with psycopg.connect(pg_url, autocommit=True) as watch, psycopg.connect(pg_url) as lock:
            lock.execute("LOCK TABLE cas6d_objects IN SHARE MODE")  # held until rollback
            t = threading.Thread(target=upload)
            t.start()
            deadline = time.monotonic() + 30
            while not any(w == "Lock" and wrote for _, w, wrote in _backends(watch)):
                assert time.monotonic() < deadline, _backends(watch)
                time.sleep(0.02)
            server.stop(kill=True)
            t.join(30)
            assert "error" in outcome, outcome  # the connection died with the replica
            lock.rollback()
            deadline = time.monotonic() + 30
            while _backends(watch):  # the killed replica's sessions end
                assert time.monotonic() < deadline, _backends(watch)
                time.sleep(0.05)
            for table in ("cas6d_objects", "cas6d_object_versions", "cas6d_images",
                          "cas6d_prepared"):
                assert watch.execute(f"SELECT count(*) FROM {table}").fetchone()[0] == 0, table
        server.start()
        with server.client() as c:
            assert_problem(c.get(f"/objects/{lmo_ape.object_id}"), 404)
            r = c.post("/objects", data=data, files=files)
            assert r.status_code == 201, r.text
            ann = lmo_ape.support[0]
            r = query(c, lmo_ape.object_id, ann)
            assert r.status_code == 200, r.text
            assert np.allclose(np.asarray(r.json()["pose"]["matrix"])[:3], ann.pose, atol=1e-9)
    finally:
        server.stop()


def test_unreachable_database_gives_503_with_retry_after(tmp_path, lmo_ape):
    """The database stops under a running replica: /readyz 503 naming the store, object and
    pose requests 503 + Retry-After; a replica started meanwhile comes up not ready; both
    answer again once the database is back."""
    pg = LocalPostgres().start()
    env = dict(ENV, CAS6D_STORE_TIMEOUT_S="2", CAS6D_RETRY_AFTER_S="3")
    server = Server(pg.url, tmp_path, env=env).start()
    late = Server(pg.url, tmp_path, env=env)
    try:
        data, files = lmo_ape.upload_parts()
        ann = lmo_ape.support[0]
        with server.client() as c:
            assert c.post("/objects", data=data, files=files).status_code == 201
            pg.stop_server()
            r = c.get("/readyz")
            assert r.status_code == 503 and "unreachable" in r.json()["checks"]["store"], r.text
            for r in (query(c, lmo_ape.object_id, ann), c.get("/objects"),
                      c.get(f"/objects/{lmo_ape.object_id}"),
                      c.delete(f"/objects/{lmo_ape.object_id}"),
                      c.post("/objects", data=data, files=files)):
                body = assert_problem(r, 503, "store")
                assert r.headers["retry-after"] == "3", r.headers
                assert body["type"].endswith("store-unavailable")
            assert c.get("/healthz").status_code == 200
            late.start(wait_for="/healthz")
            with late.client() as c2:
                assert c2.get("/readyz").status_code == 503
            pg.start_server()
            assert c.get("/readyz").status_code == 200
            r = query(c, lmo_ape.object_id, ann)
            assert r.status_code == 200, r.text
            with late.client() as c2:
                assert c2.get("/readyz").status_code == 200
                assert query(c2, lmo_ape.object_id, ann).status_code == 200
    finally:
        late.stop()
        server.stop()
        pg.stop()
