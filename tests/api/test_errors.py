"""Every malformed request -> 4xx application/problem+json (fake-estimator server)."""

from __future__ import annotations

import copy
import json
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

from .conftest import API_KEY
from .helpers import assert_problem, png_bytes, pose_parts, raw_multipart, zip_folder

pytestmark = pytest.mark.usefixtures("ape_on_fake")


def small_upload(ape, n: int = 4, object_id: str = "small"):
    """A valid 4-view manifest + images (subset of the ape support set)."""
    m = copy.deepcopy(ape.manifest)
    m["id"] = object_id
    m["views"] = m["views"][:n]
    names = [v["image"] for v in m["views"]]
    return m, {k: ape.images[k] for k in names}


def post_upload(client, manifest, images, path="/objects", method="post", **kw):
    text = manifest if isinstance(manifest, str) else json.dumps(manifest)
    if not images:  # httpx would send urlencoded
        body, headers = raw_multipart([("manifest", text, None)])
        return client.request(method.upper(), path, content=body, headers=headers, **kw)
    files = [("images", (n, b, "image/jpeg")) for n, b in images.items()]
    return client.request(method.upper(), path, data={"manifest": text}, files=files, **kw)


# ----------------------------------------------------------------------------------- auth
def test_api_key_required(fake_server):
    with fake_server.client() as c:
        assert_problem(c.get("/objects"), 401, "header.X-API-Key")
        r = c.get("/objects", headers={"X-API-Key": "wrong"})
        assert_problem(r, 401, "header.X-API-Key")
        assert "WWW-Authenticate" in r.headers
        assert c.get("/healthz").status_code == 200
        assert c.get("/readyz").status_code == 200


def test_version_reads_model_manifest(fake):
    v = fake.get("/version").json()
    assert v["estimator"] == "test-oracle"
    assert v["models"] == {"detector": "abc123"} and v["model_manifest_version"] == "test-1"


# ----------------------------------------------------------------------------------- routing
def test_unknown_route_and_method(fake):
    assert_problem(fake.get("/nope"), 404)
    assert_problem(fake.patch("/objects"), 405)


@pytest.mark.parametrize("bad", ["-starts-with-dash", "a" * 65, "has space", "ümlaut",
                                 "..", "a%2F..%2Fb", ".hidden"])
def test_bad_object_ids(fake, bad):
    r = fake.get(f"/objects/{bad}")
    assert r.status_code in (404, 422), r.text
    assert_problem(r, r.status_code)
    r = fake.delete(f"/objects/{bad}")
    assert r.status_code in (404, 405, 422)
    assert_problem(r, r.status_code)


def test_path_traversal_raw(fake_server):
    with httpx.Client(base_url=fake_server.url, headers={"X-API-Key": API_KEY}) as c:
        for raw in ("/objects/%2e%2e%2f%2e%2e%2fetc%2fpasswd", "/objects/..%5c..%5cwin.ini",
                    "/objects/%2e%2e"):
            r = c.send(c.build_request("GET", httpx.URL(fake_server.url + raw)))
            assert r.status_code in (404, 422)
            assert_problem(r, r.status_code)


def test_query_parameter_validation(fake):
    assert_problem(fake.get("/objects", params={"limit": 0}), 422, "query.limit")
    assert_problem(fake.get("/objects", params={"offset": "x"}), 422, "query.offset")


def test_unknown_object(fake, lmo_ape):
    assert_problem(fake.get("/objects/nope"), 404, "path.object_id")
    assert_problem(fake.delete("/objects/nope"), 404, "path.object_id")
    a = lmo_ape.queries[0]
    data, files = pose_parts(a.image_path.read_bytes(), a.K)
    assert_problem(fake.post("/objects/nope/pose", data=data, files=files), 404,
                   "path.object_id")


# ----------------------------------------------------------------------------------- uploads
def test_upload_wrong_content_type(fake, lmo_ape):
    m, _ = small_upload(lmo_ape)
    assert_problem(fake.post("/objects", json=m), 415, "header.Content-Type")
    assert_problem(fake.post("/objects", content=b"xx",
                             headers={"content-type": "application/zip"}), 415)


def test_upload_malformed_multipart(fake):
    r = fake.post("/objects", content=b"garbage",
                  headers={"content-type": "multipart/form-data"})
    assert_problem(r, 400, "body")
    r = fake.post("/objects", content=b"--x\r\nnot a header\r\n\r\n",
                  headers={"content-type": "multipart/form-data; boundary=x"})
    assert r.status_code == 400 and r.headers["content-type"].startswith(
        "application/problem+json")


def test_upload_missing_and_bad_parts(fake, lmo_ape):
    m, imgs = small_upload(lmo_ape)
    files = [("images", (n, b, "image/jpeg")) for n, b in imgs.items()]
    assert_problem(fake.post("/objects", files=files), 400, "manifest")
    assert_problem(post_upload(fake, "{not json", imgs), 400, "manifest")
    assert_problem(post_upload(fake, "[1, 2]", imgs), 422, "manifest")
    r = fake.post("/objects", data={"manifest": json.dumps(m), "extra": "x"}, files=files)
    assert_problem(r, 400, "extra")
    body, headers = raw_multipart([("manifest", json.dumps(m), None),
                                   ("images", "not a file", None)])
    assert_problem(fake.post("/objects", content=body, headers=headers), 400, "images")
    r = fake.post("/objects", data={"manifest": json.dumps(m)},
                  files=[*files, ("archive", ("a.zip", b"PK", "application/zip"))])
    assert_problem(r, 400, "archive")


def _bad_manifests(m):
    def mod(fn):
        x = copy.deepcopy(m)
        fn(x)
        return x

    yield "manifest.id", mod(lambda x: x.update(id="../etc"))
    yield "manifest.views[0].K", mod(lambda x: x["views"][0].update(
        K=[[-500, 0, 320], [0, 500, 240], [0, 0, 1]]))
    yield "manifest.views[1].K", mod(lambda x: x["views"][1].update(
        K=[[500, 0, 320], [0, 0, 240], [0, 0, 1]]))
    yield "manifest.views[2].K", mod(lambda x: x["views"][2].update(K=[[1, 2], [3, 4]]))
    yield "manifest.views[0].pose", mod(lambda x: x["views"][0].update(
        pose=[[1, 0, 0, 0], [0, 2, 0, 0], [0, 0, 1, 500]]))
    yield "manifest.views[3].pose", mod(lambda x: x["views"][3].update(
        pose=[[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 500]]))  # reflection
    yield "manifest.views", mod(lambda x: x.update(views=x["views"][:3]))
    yield "manifest.views[0].image", mod(lambda x: x["views"][0].update(image="../x.jpg"))
    yield "manifest.extent", mod(lambda x: x.update(extent={"center": [0, 0, 0]}))
    yield "manifest.extent", mod(lambda x: x["extent"].update(size=[1, -1, 1]))
    yield "manifest.unknown", mod(lambda x: x.update(unknown=1))


def test_upload_invalid_manifests(fake, lmo_ape):
    m, imgs = small_upload(lmo_ape)
    for field, bad in _bad_manifests(m):
        assert_problem(post_upload(fake, bad, imgs), 422, field)
    # Non-finite K: the JSON token NaN (Python's json accepts it; the service rejects it).
    text = json.dumps(m).replace("572.4114", "NaN", 1)
    assert "NaN" in text
    assert_problem(post_upload(fake, text, imgs), 422, "manifest.views[0].K")


def test_upload_too_many_views(fake, lmo_ape):
    m, _ = small_upload(lmo_ape)
    v = m["views"][0]
    m["views"] = [dict(v, image=f"v{i:02d}.jpg") for i in range(21)]  # server max_views=20
    assert_problem(post_upload(fake, m, {}), 422, "manifest.views")


def test_upload_unknown_and_missing_files(fake, lmo_ape):
    m, imgs = small_upload(lmo_ape)
    names = list(imgs)
    missing = {k: imgs[k] for k in names[1:]}
    body = assert_problem(post_upload(fake, m, missing), 422, f"images[{names[0]}]")
    assert "missing" in body["errors"][0]["message"]
    extra = dict(imgs, **{"stray.jpg": imgs[names[0]]})
    assert_problem(post_upload(fake, m, extra), 422, "images[stray.jpg]")
    dup = [("images", (n, imgs[n], "image/jpeg")) for n in [*names, names[0]]]
    r = fake.post("/objects", data={"manifest": json.dumps(m)}, files=dup)
    assert_problem(r, 400, f"images[{names[0]}]")


def test_upload_bad_images(fake, lmo_ape):
    m, imgs = small_upload(lmo_ape)
    names = list(imgs)
    jpeg = imgs[names[1]]
    cases = {
        "garbage": b"this is not an image" * 10,
        "empty": b"",
        "truncated-jpeg": jpeg[: len(jpeg) // 2],
        "jpeg-header-only": jpeg[:200],
        "truncated-png": png_bytes(np.full((480, 640, 3), 7, np.uint8))[:-30],
        "gif": b"GIF89a" + b"\0" * 100,
    }
    for label, data in cases.items():
        bad = dict(imgs, **{names[1]: data})
        body = assert_problem(post_upload(fake, m, bad), 422, f"images[{names[1]}]")
        assert len(body["errors"]) == 1, (label, body)
    # Several bad images are all reported.
    bad = dict(imgs, **{names[0]: b"x", names[2]: jpeg[:100]})
    body = assert_problem(post_upload(fake, m, bad), 422)
    assert {e["field"] for e in body["errors"]} == {f"images[{names[0]}]", f"images[{names[2]}]"}


def test_upload_image_over_pixel_limit(fake, lmo_ape):
    m, imgs = small_upload(lmo_ape)
    names = list(imgs)
    big = png_bytes(np.zeros((1100, 1000, 3), np.uint8))  # server limit: 1024*1024 pixels
    body = assert_problem(post_upload(fake, m, dict(imgs, **{names[0]: big})), 422,
                          f"images[{names[0]}]")
    assert "limit" in body["errors"][0]["message"]


def test_upload_principal_point_mismatch(fake, lmo_ape):
    m, imgs = small_upload(lmo_ape)
    m["views"][2]["K"] = [[572.4, 0, 100.0], [0, 573.6, 242.0], [0, 0, 1]]  # cx far off-centre
    assert_problem(post_upload(fake, m, imgs), 422, "manifest.views[2].K")
    m, imgs = small_upload(lmo_ape)
    m["views"][0]["K"] = [[572.4, 0, 1325.3], [0, 573.6, 1242.0], [0, 0, 1]]  # K of a 2x image
    assert_problem(post_upload(fake, m, imgs), 422, "manifest.views[0].K")


def test_upload_unusable_support_set(fake, lmo_ape):
    m, _ = small_upload(lmo_ape, object_id="flat")
    flat = png_bytes(np.full((480, 640, 3), 128, np.uint8))
    for v in m["views"]:
        v["image"] = v["image"].replace(".jpg", ".png")
    imgs = {v["image"]: flat for v in m["views"]}
    files = [("images", (n, b, "image/png")) for n, b in imgs.items()]
    r = fake.post("/objects", data={"manifest": json.dumps(m)}, files=files)
    body = assert_problem(r, 422)
    assert body["type"].endswith("unusable-support-set")
    assert_problem(fake.get("/objects/flat"), 404)


def test_upload_conflict_and_replace(fake, lmo_ape):
    m, imgs = small_upload(lmo_ape, object_id="dup")
    r = post_upload(fake, m, imgs)
    assert r.status_code == 201 and r.headers["location"] == "/objects/dup"
    first = r.json()
    assert_problem(post_upload(fake, m, imgs), 409, "manifest.id")
    r = post_upload(fake, m, imgs, params={"replace": "true"})
    assert r.status_code == 200, r.text
    assert r.json()["version"] != first["version"]
    assert r.json()["created_at"] == first["created_at"]
    r = post_upload(fake, m, imgs, path="/objects/dup", method="put")
    assert r.status_code == 200
    assert_problem(post_upload(fake, m, imgs, path="/objects/other", method="put"), 422,
                   "manifest.id")
    assert fake.delete("/objects/dup").status_code == 204


def test_body_too_large(fake, lmo_ape):
    m, imgs = small_upload(lmo_ape)
    big = {**imgs, "pad.jpg": b"\xff\xd8\xff" + b"\0" * (5 * 1024 * 1024)}  # server: 4 MiB
    assert_problem(post_upload(fake, m, big), 413, "body")

    # Without Content-Length (chunked): the limit applies while streaming.
    boundary = "b0undary"
    head = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"manifest\"\r\n\r\n"
            f"{json.dumps(m)}\r\n--{boundary}\r\nContent-Disposition: form-data; "
            f"name=\"images\"; filename=\"x.jpg\"\r\nContent-Type: image/jpeg\r\n\r\n").encode()

    def chunks():
        yield head
        for _ in range(6):
            yield b"\0" * (1024 * 1024)
        yield f"\r\n--{boundary}--\r\n".encode()

    r = fake.post("/objects", content=chunks(),
                  headers={"content-type": f"multipart/form-data; boundary={boundary}"})
    assert_problem(r, 413, "body")


def test_archive_errors(fake, lmo_ape):
    m, imgs = small_upload(lmo_ape, object_id="zipbad")

    def up(data: bytes):
        return fake.post("/objects", files={"archive": ("s.zip", data, "application/zip")})

    assert_problem(up(b"not a zip at all"), 422, "archive")
    assert_problem(up(zip_folder({"x": 1}, {}, folder="")[:-1] + b""), 422, "archive")
    no_manifest = zip_folder(m, imgs)
    import io
    import zipfile
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for n, b in imgs.items():
            zf.writestr(n, b)
    assert_problem(up(buf.getvalue()), 422, "archive")
    missing = {k: v for k, v in list(imgs.items())[1:]}
    assert_problem(up(zip_folder(m, missing)), 422, f"images[{next(iter(imgs))}]")
    bad = copy.deepcopy(m)
    bad["views"][0]["K"] = [[0, 0, 320], [0, 500, 240], [0, 0, 1]]
    assert_problem(up(zip_folder(bad, imgs)), 422, "archive.manifest.json.views[0].K")
    assert no_manifest  # the valid archive itself is tested in test_contract
    body, headers = raw_multipart([("archive", "text, not a file", None)])
    assert_problem(fake.post("/objects", content=body, headers=headers), 400, "archive")


# ----------------------------------------------------------------------------------- poses
def test_pose_bad_requests(fake, lmo_ape):
    oid = lmo_ape.object_id
    a = lmo_ape.queries[0]
    jpeg = a.image_path.read_bytes()
    url = f"/objects/{oid}/pose"
    K = a.K.tolist()

    assert_problem(fake.post(url, json={"K": K}), 415, "header.Content-Type")
    data, files = pose_parts(jpeg, K)
    body, headers = raw_multipart([("camera", data["camera"], None)])
    assert_problem(fake.post(url, content=body, headers=headers), 400, "image")
    assert_problem(fake.post(url, files=files), 400, "camera")
    assert_problem(fake.post(url, data={"camera": "{", **{}}, files=files), 400, "camera")
    assert_problem(fake.post(url, data={**data, "options": "nope"}, files=files), 400,
                   "options")
    body, headers = raw_multipart([("camera", data["camera"], None), ("image", "text", None)])
    assert_problem(fake.post(url, content=body, headers=headers), 400, "image")
    assert_problem(fake.post(url, data={**data, "bogus": "1"}, files=files), 400, "bogus")
    two = [("image", ("a.jpg", jpeg, "image/jpeg")), ("image", ("b.jpg", jpeg, "image/jpeg"))]
    assert_problem(fake.post(url, data=data, files=two), 400, "image")

    def with_camera(cam, options=None):
        d = {"camera": json.dumps(cam)}
        if options is not None:
            d["options"] = json.dumps(options)
        return fake.post(url, data=d, files=files)

    assert_problem(with_camera({}), 422, "camera.K")
    assert_problem(with_camera({"K": [[0, 0, 320], [0, 500, 240], [0, 0, 1]]}), 422, "camera.K")
    assert_problem(with_camera({"K": [[500, 0, 320], [0, 500, 240], [0, 1, 1]]}), 422,
                   "camera.K")
    assert_problem(with_camera({"K": K, "extra": 1}), 422, "camera.extra")
    text = json.dumps({"K": K}).replace("572.4114", "Infinity", 1)
    assert_problem(fake.post(url, data={"camera": text}, files=files), 422, "camera.K")
    # Principal point implausible for this 640x480 image.
    assert_problem(with_camera({"K": [[572, 0, 900], [0, 573, 242], [0, 0, 1]]}), 422,
                   "camera.K")
    assert_problem(with_camera({"K": [[572, 0, 20], [0, 573, 30], [0, 0, 1]]}), 422, "camera.K")

    assert_problem(with_camera({"K": K}, {"top_k": 0}), 422, "options.top_k")
    assert_problem(with_camera({"K": K}, {"bogus": True}), 422, "options.bogus")
    assert_problem(with_camera({"K": K}, {"prior_pose": [[1, 0, 0, 0], [0, 1, 0, 0]]}), 422,
                   "options.prior_pose")
    assert_problem(with_camera({"K": K}, {"prior_pose": [[1, 1, 0, 0], [0, 1, 0, 0],
                                                         [0, 0, 1, 0]]}), 422,
                   "options.prior_pose")

    # Images: undecodable, truncated, too many pixels, size not matching K.
    for bad in (b"garbage", jpeg[: len(jpeg) // 2], b""):
        d, f = pose_parts(bad, K)
        assert_problem(fake.post(url, data=d, files=f), 422, "image")
    d, f = pose_parts(png_bytes(np.zeros((1100, 1000, 3), np.uint8)), K, name="q.png",
                      mime="image/png")
    assert_problem(fake.post(url, data=d, files=f), 422, "image")
    small = png_bytes(np.zeros((240, 320, 3), np.uint8))
    d, f = pose_parts(small, K, name="q.png", mime="image/png")
    assert_problem(fake.post(url, data=d, files=f), 422, "camera.K")


def test_pose_prior_pose_reaches_estimator(fake, lmo_ape):
    a = lmo_ape.queries[0]
    prior = a.pose.tolist()
    data, files = pose_parts(a.image_path.read_bytes(), a.K, {"prior_pose": prior})
    r = fake.post(f"/objects/{lmo_ape.object_id}/pose", data=data, files=files)
    assert r.status_code == 200, r.text
    assert np.allclose(np.asarray(r.json()["pose"]["matrix"])[:3], prior)


@pytest.mark.parametrize("fake_server", ["directory"], indirect=True)  # store-independent
def test_work_queue_full_503(fake_server, lmo_ape):
    """threads=1, queue_size=1: with 4 slow queries at once, some get 503 + Retry-After."""
    a = lmo_ape.queries[0]
    data, files = pose_parts(a.image_path.read_bytes(), a.K, {"stages": 6})  # 1.5 s each

    def call(_):
        with fake_server.client(headers={"X-API-Key": API_KEY}) as c:
            return c.post(f"/objects/{lmo_ape.object_id}/pose", data=data, files=files)

    t0 = time.monotonic()
    with ThreadPoolExecutor(4) as ex:
        rs = list(ex.map(call, range(4)))
    codes = sorted(r.status_code for r in rs)
    assert codes.count(200) >= 1 and codes.count(503) >= 1, codes
    for r in rs:
        if r.status_code == 503:
            assert_problem(r, 503)
            assert int(r.headers["retry-after"]) >= 1
    assert time.monotonic() - t0 < 10
    with fake_server.client(headers={"X-API-Key": API_KEY}) as c:
        assert "cas6d_work_rejected_total" in c.get("/metrics").text


def test_upload_point_cloud_extent_and_file_manifest(fake, lmo_ape):
    """extent as points; manifest sent as a file part (curl -F manifest=@manifest.json)."""
    m, imgs = small_upload(lmo_ape, object_id="pts")
    m["extent"] = {"points": [[-30, -30, -40], [30, 30, 40], [0, 10, 0]]}
    files = [("manifest", ("manifest.json", json.dumps(m).encode(), "application/json")),
             *[("images", (n, b, "image/jpeg")) for n, b in imgs.items()]]
    r = fake.post("/objects", files=files)
    assert r.status_code == 201, r.text
    ext = r.json()["extent"]
    assert ext["from_points"] and ext["center"] == [0, 0, 0] and ext["size"] == [60, 60, 80]
    assert ext["diameter"] == pytest.approx(2 * np.linalg.norm([30, 30, 40]))
    assert fake.delete("/objects/pts").status_code == 204
