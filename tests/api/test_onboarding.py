"""Uploads without poses over HTTP: 202 and a build job, status while building, 409 for
pose queries until ready, failed builds, a kill -9 during a build (resumed at restart).

The real structure from motion runs on 12 DTU scan 24 views at 480 px (about 4 s); the
server prepares the test oracle, so the build is the SfM plus the store writes.
"""

from __future__ import annotations

import json
import time

import cv2
import httpx
import numpy as np
import pytest

from tests.shared_data import DTU, needs_dtu

from .conftest import FAKE_MODULE, Server
from .helpers import assert_problem, pose_parts

pytest.importorskip("pycolmap")
from service.sfm.align import aligned_pose_errors, ring_radius  # noqa: E402

WIDTH, VIEWS = 480, 12


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("onboarding")
    s = Server(d / "store", d, env={"CAS6D_ESTIMATOR": "test-oracle",
                                    "CAS6D_ESTIMATOR_MODULES": FAKE_MODULE}).start()
    yield s
    s.stop()


@pytest.fixture(scope="module")
def dtu_upload():
    """12 farthest-point DTU views at 480 px: (manifest without poses, JPEG bytes, true poses)."""
    from service.datasets import dtu

    views = dtu.split_support_queries(dtu.load_scene(DTU), VIEWS)[0]
    manifest = {"id": "dtu-unposed", "views": []}
    images, truth = {}, {}
    for v in views:
        img = cv2.imread(str(v.image_path))
        s = WIDTH / img.shape[1]
        img = cv2.resize(img, (WIDTH, round(img.shape[0] * s)), interpolation=cv2.INTER_AREA)
        K = v.K.copy()
        K[:2] *= s
        K[:2, 2] = (v.K[:2, 2] + 0.5) * s - 0.5
        images[v.name] = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
        manifest["views"].append({"image": v.name, "K": K.tolist()})
        truth[v.name] = v.pose
    return manifest, images, truth


def upload(c: httpx.Client, manifest: dict, images: dict[str, bytes]) -> httpx.Response:
    return c.post("/objects", data={"manifest": json.dumps(manifest)},
                  files=[("images", (n, b, "image/jpeg")) for n, b in images.items()])


def wait_for(c: httpx.Client, oid: str, done, timeout: float = 90.0) -> tuple[dict, float]:
    """Poll GET /objects/{oid} until `done(info)`; also the slowest /healthz answer meanwhile."""
    slowest, deadline = 0.0, time.monotonic() + timeout
    while time.monotonic() < deadline:
        t = time.perf_counter()
        assert c.get("/healthz").status_code == 200
        slowest = max(slowest, time.perf_counter() - t)
        info = c.get(f"/objects/{oid}").json()
        if done(info):
            return info, slowest
        time.sleep(0.05)
    raise AssertionError(f"timed out; last: {info}")


@needs_dtu
def test_unposed_upload_is_built_through_a_kill_9(server, dtu_upload):
    manifest, images, truth = dtu_upload
    name = manifest["views"][0]["image"]
    with server.client() as c:
        r = upload(c, manifest, images)
        assert r.status_code == 202, r.text
        assert r.headers["location"] == "/objects/dtu-unposed"
        body = r.json()
        assert body["status"] == "building" and body["extent"] is None
        assert body["units"] == "sfm"  # no scale given: the units the object will have
        assert body["build"]["stage"] == "queued" and body["build"]["views"] == VIEWS
        d, f = pose_parts(images[name], manifest["views"][0]["K"])
        p = assert_problem(c.post("/objects/dtu-unposed/pose", data=d, files=f), 409,
                           "path.object_id")
        assert p["type"].endswith("object-not-ready") and "building" in p["errors"][0]["message"]
        wait_for(c, "dtu-unposed",
                 lambda i: i["build"]["stage"].startswith("structure from motion"))
    server.stop(kill=True)  # mid-reconstruction
    server.start()
    with server.client() as c:
        info = c.get("/objects/dtu-unposed").json()
        assert info["status"] == "building", info  # resumed, nothing half-built served
        t0 = time.perf_counter()
        info, slowest = wait_for(c, "dtu-unposed", lambda i: i["status"] != "building")
        built = time.perf_counter() - t0
        assert info["status"] == "ready", info
        assert slowest < 1.0, f"/healthz took {slowest:.2f} s during the build"
        b = info["build"]
        assert b["stage"] == "done" and b["progress"] == 1.0 and b["extent_estimated"]
        assert b["attempts"] == 2  # the one cut off by kill -9, and the resumed one
        assert b["registered_views"] >= 9 and info["num_views"] == b["registered_views"]
        assert info["units"] == "sfm" and info["extent"]["diameter"] > 0
        assert sorted(info["image_names"] + b["unregistered_views"]) == sorted(images)
        stored = c.get("/objects/dtu-unposed/manifest").json()
        poses = {v["image"]: np.asarray(v["pose"]) for v in stored["views"]}
        given = [truth[n] for n in poses]
        err = aligned_pose_errors(list(poses.values()), given)
        rot = float(np.median(err.rotation_deg))
        centre = float(np.median(err.centre)) / ring_radius(given)
        assert rot < 2.0 and centre < 0.04, (rot, centre)
        r = c.get("/objects/dtu-unposed/preview.png", params={"views": 5, "tile": 160})
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        sheet = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
        assert sheet.shape == (2 * 120, 4 * 160, 3)
        v = next(v for v in stored["views"] if v["image"] == info["image_names"][0])
        d, f = pose_parts(images[v["image"]], v["K"])
        r = c.post("/objects/dtu-unposed/pose", data=d, files=f)
        assert r.status_code == 200, r.text
        assert np.allclose(np.asarray(r.json()["pose"]["matrix"])[:3], v["pose"], atol=1e-9)
        print(f"resumed build: {built:.1f} s, rotation {rot:.2f} deg, centre {100 * centre:.2f} "
              f"% of the ring radius, slowest /healthz {1000 * slowest:.0f} ms")
    assert list((server.store / "tmp").iterdir()) == []
    assert len(list((server.store / "objects").glob("dtu-unposed@*"))) == 1


def test_mixed_poses_and_failed_builds(server, dtu_upload):
    manifest, images, truth = dtu_upload
    mixed = json.loads(json.dumps(manifest))
    mixed["views"][0]["pose"] = truth[mixed["views"][0]["image"]].tolist()
    mixed["extent"] = {"center": [0, 0, 0], "size": [1, 1, 1]}
    noise = np.random.default_rng(0)
    flat = {f"n{i}.jpg": cv2.imencode(".jpg", noise.integers(0, 255, (180, 240, 3), np.uint8))[1]
            .tobytes() for i in range(6)}
    K = [[200.0, 0, 119.5], [0, 200.0, 89.5], [0, 0, 1]]
    with server.client() as c:
        assert_problem(upload(c, mixed, images), 422, "manifest.views[1].pose")
        posed = {"id": "no-extent", "views": [dict(v, pose=truth[v["image"]].tolist())
                                              for v in manifest["views"]]}
        assert_problem(upload(c, posed, images), 422, "manifest.extent")
        bad_scale = dict(manifest, scale={"view_a": "x.jpg", "view_b": name_of(manifest),
                                          "distance": 1.0})
        assert_problem(upload(c, bad_scale, images), 422, "manifest.scale.view_a")
        many = {"id": "many", "views": [{"image": f"m{i}.jpg", "K": K} for i in range(65)]}
        assert_problem(upload(c, many, {f"m{i}.jpg": flat["n0.jpg"] for i in range(65)}),
                       422, "manifest.views")  # structure from motion takes at most 64
        r = upload(c, {"id": "noise", "views": [{"image": n, "K": K} for n in flat]}, flat)
        assert r.status_code == 202, r.text
        info, _ = wait_for(c, "noise", lambda i: i["status"] != "building", 60)
        assert info["status"] == "failed", info
        assert info["build"]["reason"].startswith("too few views registered"), info
        d, f = pose_parts(flat["n0.jpg"], K)
        p = assert_problem(c.post("/objects/noise/pose", data=d, files=f), 409, "path.object_id")
        assert "too few views registered" in p["detail"]
        assert_problem(c.get("/objects/noise/preview.png"), 409, "path.object_id")
        assert c.get("/objects/noise/manifest").json()["views"][0]["image"] == "n0.jpg"
        assert [o["status"] for o in c.get("/objects").json()["objects"]
                if o["id"] == "noise"] == ["failed"]
        assert c.delete("/objects/noise").status_code == 204


def name_of(manifest: dict) -> str:
    return manifest["views"][0]["image"]


BOARD = {"squares_x": 7, "squares_y": 5, "square": 30.0, "marker": 22.0,
         "dictionary": "DICT_5X5_100"}


@pytest.fixture(scope="module")
def board_upload():
    """6 renders of a HOPE object on the board: (captures, PNG bytes, views without poses)."""
    pytest.importorskip("numba")
    from model_export.synth.board_scene import board_captures
    from service.board import BoardSpec

    caps = board_captures(BoardSpec(**BOARD), 6, size=(480, 360), focal=450.0, seed=5)
    images = {f"b{i}.png": cv2.imencode(".png", cv2.cvtColor(c.image, cv2.COLOR_RGB2BGR))[1]
              .tobytes() for i, c in enumerate(caps)}
    views = [{"image": n, "K": c.K.tolist()} for n, c in zip(images, caps, strict=True)]
    return caps, images, views


def test_board_upload_builds_in_the_board_frame_and_prints(server, board_upload):
    from service.board import BoardSpec, board_pose
    from service.geometry import rotation_angle

    spec = BoardSpec(**BOARD)
    caps, images, views = board_upload
    with server.client() as c:
        r = c.get(f"/boards/{spec.name()}.png", params={"dpi": 100})
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        printed = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
        assert printed.shape[:2] == (7 * 118, 9 * 118)  # 30 mm at 100 dpi: 118 px a square
        assert_problem(c.get("/boards/7x5-30-40-DICT_5X5_100.png"), 422, "path.spec")
        assert_problem(c.get("/boards/seven.png"), 422, "path.spec")
        r = upload(c, {"id": "on-board", "units": "mm", "board": BOARD, "views": views}, images)
        assert r.status_code == 202 and r.json()["build"]["method"] == "board", r.text
        wrong = dict(BOARD, dictionary="DICT_4X4_50")
        assert upload(c, {"id": "wrong-board", "board": wrong, "views": views},
                      images).status_code == 202
        info, _ = wait_for(c, "on-board", lambda i: i["status"] != "building", 60)
        assert info["status"] == "ready" and info["units"] == "mm", info
        assert info["build"]["registered_views"] == 6 and info["build"]["extent_estimated"]
        stored = c.get("/objects/on-board/manifest").json()
        for v, cap in zip(stored["views"], caps, strict=True):
            assert np.degrees(rotation_angle(np.asarray(v["pose"])[:, :3], cap.pose[:, :3])) < 0.5
        lo, hi = caps[0].object_box
        ext = info["extent"]
        assert np.all(np.abs(np.asarray(ext["center"]) - (lo + hi) / 2) < 10.0), ext
        info, _ = wait_for(c, "wrong-board", lambda i: i["status"] != "building", 60)
        assert info["status"] == "failed" and info["build"]["reason"].startswith("no board found")
    assert board_pose(cv2.cvtColor(printed, cv2.COLOR_BGR2RGB),
                      np.array([[2000.0, 0, 530], [0, 2000.0, 412], [0, 0, 1]]), spec) is not None


def test_builds_on_the_postgresql_store(request, tmp_path, board_upload):
    """The same status flow with the objects in PostgreSQL: a board build gets ready, a
    build without any board fails, and a restart serves both as they were."""
    from .conftest import store_location

    _, images, views = board_upload
    pg = Server(store_location("postgresql", tmp_path, request), tmp_path, env={
        "CAS6D_ESTIMATOR": "test-oracle", "CAS6D_ESTIMATOR_MODULES": FAKE_MODULE}).start()
    try:
        with pg.client() as c:
            assert upload(c, {"id": "pg-board", "board": BOARD, "views": views},
                          images).status_code == 202
            wrong = dict(BOARD, dictionary="DICT_4X4_50")
            assert upload(c, {"id": "pg-none", "board": wrong, "views": views},
                          images).status_code == 202
            assert c.get("/objects/pg-board").json()["status"] in ("building", "ready")
            for oid, status in (("pg-board", "ready"), ("pg-none", "failed")):
                info, _ = wait_for(c, oid, lambda i: i["status"] != "building", 60)
                assert info["status"] == status, info
        pg.restart()
        with pg.client() as c:
            got = {o["id"]: o["status"] for o in c.get("/objects").json()["objects"]}
            assert got == {"pg-board": "ready", "pg-none": "failed"}
            d, f = pose_parts(images["b0.png"], views[0]["K"])
            assert c.post("/objects/pg-board/pose", data=d, files=f).status_code == 200
            assert_problem(c.post("/objects/pg-none/pose", data=d, files=f), 409)
    finally:
        pg.stop()
