"""The published contract against a real server running the default estimator.

LM-O object 1 (ape), 16 support views by FPS over camera centres among frames with
visib_fract >= 0.7 (service.datasets.bop), queries: six other frames with visib_fract >= 0.9.
"""

from __future__ import annotations

import base64
import json
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import pytest

from service.estimators import EstimatorOptions, build_estimator
from service.features.xfeat import MODELS
from service.geometry import rotation_angle
from service.support import Manifest, decode_image, support_set_from_manifest

from .helpers import assert_problem, check_pose_result, pose_parts, zip_folder

# Accuracy floor per estimator: the fraction of the six well-visible LM-O ape queries whose
# pose is within 30 deg rotation and 0.5 object diameters translation of the ground truth.
# Measured (the estimators are deterministic): nearest-view 1/6 (frame 362: 28.8 deg, 0.34 d;
# frame 207 just misses at 32.1 deg); sift-pnp 0/6 (it finds few inliers on the small ape).
# LM-O is heavily occluded and the classical baselines are weak (README); the learned
# cascade will raise these floors.
MIN_SUCCESS = {"nearest-view": 1 / 6, "sift-pnp": 0.0}
ROT_DEG, TRANS_DIAMETERS = 30.0, 0.5

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def ape_real(real_server, lmo_ape):
    data, files = lmo_ape.upload_parts()
    with real_server.client() as c:
        r = c.post("/objects", data=data, files=files)
    assert r.status_code == 201, r.text
    assert r.headers["location"] == f"/objects/{lmo_ape.object_id}"
    return r.json()


@pytest.fixture(scope="module")
def estimator_name(real_server):
    with real_server.client() as c:
        return c.get("/version").json()["estimator"]


@pytest.fixture(scope="module")
def in_process(lmo_ape, estimator_name):
    """The same estimator built in this process from the same manifest and image bytes."""
    m = Manifest.model_validate(lmo_ape.manifest)
    support = support_set_from_manifest(m, {k: decode_image(v) for k, v in lmo_ape.images.items()})
    return build_estimator(estimator_name, support, EstimatorOptions(top_k=3))


def query(client, object_id, ann, options=None, **kw):
    data, files = pose_parts(ann.image_path.read_bytes(), ann.K, options)
    return client.post(f"/objects/{object_id}/pose", data=data, files=files, **kw)


@pytest.fixture(scope="module")
def answers(real_server, ape_real, lmo_ape):
    out = []
    with real_server.client() as c:
        for a in lmo_ape.queries:
            r = query(c, lmo_ape.object_id, a)
            assert r.status_code == 200, r.text
            out.append(r.json())
    return out


def test_upload_reply(ape_real, lmo_ape, estimator_name):
    assert ape_real["id"] == lmo_ape.object_id
    assert ape_real["num_views"] == 16
    assert ape_real["status"] == "ready"
    assert ape_real["units"] == "mm"
    assert ape_real["estimator"] == estimator_name
    assert ape_real["created_at"].endswith("Z")
    assert np.allclose(ape_real["extent"]["size"], lmo_ape.manifest["extent"]["size"])
    assert sorted(ape_real["image_names"]) == sorted(lmo_ape.images)


def test_pose_schema(answers, lmo_ape, estimator_name):
    for body in answers:
        res = check_pose_result(body)
        assert res.units == "mm" and res.object_id == lmo_ape.object_id
        assert res.estimator == estimator_name
        assert res.image_size == [640, 480]
        assert {"decode", "prepare", "estimate", "request"} <= set(res.timing_ms)


def test_pose_equals_in_process_estimator(answers, lmo_ape, in_process):
    """The service returns exactly what the estimator computes: same decoding, K, units."""
    for body, a in zip(answers, lmo_ape.queries, strict=True):
        est = in_process.estimate(decode_image(a.image_path.read_bytes()), a.K)
        assert body["found"] == (est.pose is not None), a.image_id
        if est.pose is not None:
            assert np.allclose(np.asarray(body["pose"]["matrix"])[:3], est.pose, rtol=1e-6,
                               atol=1e-6), a.image_id
        assert body["score"] == pytest.approx(float(est.score), rel=1e-6)


def test_pose_accuracy(answers, lmo_ape, estimator_name, record_property):
    ok = 0
    rows = []
    for body, a in zip(answers, lmo_ape.queries, strict=True):
        if not body["found"]:
            rows.append((a.image_id, None, None))
            continue
        P = np.asarray(body["pose"]["matrix"])[:3]
        rot = np.degrees(rotation_angle(P[:, :3], a.pose[:, :3]))
        trans = float(np.linalg.norm(P[:, 3] - a.pose[:, 3])) / lmo_ape.diameter
        rows.append((a.image_id, round(float(rot), 1), round(trans, 2)))
        ok += bool(rot < ROT_DEG and trans < TRANS_DIAMETERS)
    rate = ok / len(answers)
    record_property("pose_accuracy", {"estimator": estimator_name, "success": rate, "rows": rows})
    print(f"{estimator_name}: {ok}/{len(answers)} within {ROT_DEG} deg / {TRANS_DIAMETERS} d:",
          rows)
    assert rate >= MIN_SUCCESS.get(estimator_name, 0.0), rows


def test_list_and_get(real, ape_real, lmo_ape):
    r = real.get("/objects")
    assert r.status_code == 200
    body = r.json()
    assert lmo_ape.object_id in [o["id"] for o in body["objects"]]
    assert body["total"] >= 1
    r = real.get(f"/objects/{lmo_ape.object_id}")
    assert r.status_code == 200
    info = r.json()
    assert info["num_views"] == 16 and info["loaded"] is True
    assert info["extent"]["diameter"] == pytest.approx(
        float(np.linalg.norm(lmo_ape.manifest["extent"]["size"])))


def test_overlay(real, ape_real, lmo_ape):
    a = lmo_ape.queries[0]
    r = query(real, lmo_ape.object_id, a, {"overlay": True})
    assert r.status_code == 200
    png = base64.b64decode(r.json()["overlay_png"])
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (480, 640, 3)
    r = query(real, lmo_ape.object_id, a, headers={"Accept": "image/png"})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.content.startswith(b"\x89PNG")
    assert r.headers["x-cas6d-found"] in ("true", "false")
    if r.headers["x-cas6d-found"] == "true":
        assert np.asarray(json.loads(r.headers["x-cas6d-pose"])).shape == (3, 4)


def test_concurrent_queries(real_server, ape_real, answers, lmo_ape):
    """8 queries from 4 client threads at once: all 200 and equal to the sequential answers."""
    jobs = [i % 2 for i in range(8)]

    def call(i):
        with real_server.client() as c:
            return i, query(c, lmo_ape.object_id, lmo_ape.queries[i])

    with ThreadPoolExecutor(4) as ex:
        results = list(ex.map(call, jobs))
    for i, r in results:
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["found"] == answers[i]["found"]
        if body["found"]:
            assert np.allclose(body["pose"]["matrix"], answers[i]["pose"]["matrix"])


def test_archive_upload(real, ape_real, lmo_ape, answers):
    m = dict(lmo_ape.manifest, id="lmo-ape-zip")
    archive = zip_folder(m, lmo_ape.images, folder="lmo-ape-zip")
    r = real.post("/objects", files={"archive": ("ape.zip", archive, "application/zip")})
    assert r.status_code == 201, r.text
    assert r.json()["num_views"] == 16
    r = query(real, "lmo-ape-zip", lmo_ape.queries[0])
    assert r.status_code == 200
    assert r.json()["found"] == answers[0]["found"]
    if answers[0]["found"]:
        assert np.allclose(r.json()["pose"]["matrix"], answers[0]["pose"]["matrix"])
    assert real.delete("/objects/lmo-ape-zip").status_code == 204


def test_ops_endpoints(real, ape_real, answers, estimator_name):
    assert real.get("/healthz").json() == {"status": "ok"}
    r = real.get("/readyz")
    assert r.status_code == 200 and r.json()["status"] == "ready"
    v = real.get("/version").json()
    assert v["estimator"] == estimator_name and estimator_name in v["estimators_available"]
    assert v["version"]
    xfeat = json.loads((MODELS / "xfeat.json").read_text())["sha256"]
    assert v["models"]["xfeat"] == xfeat and "refiner_stage3" in v["models"]
    text = real.get("/metrics").text
    assert real.get("/metrics").headers["content-type"].startswith("text/plain")
    assert 'cas6d_http_requests_total{method="POST",route="/objects/{object_id}/pose",' \
           'status="200"}' in text
    assert "cas6d_pose_stage_duration_seconds_bucket{stage=\"estimate\"" in text
    assert "cas6d_objects_stored " in text


def test_restart_keeps_objects(real_server, ape_real, answers, lmo_ape):
    real_server.restart()
    with real_server.client() as c:
        info = c.get(f"/objects/{lmo_ape.object_id}").json()
        assert info["version"] == ape_real["version"] and info["loaded"] is False
        r = query(c, lmo_ape.object_id, lmo_ape.queries[0])  # estimator rebuilt lazily
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["found"] == answers[0]["found"]
        if body["found"]:
            assert np.allclose(body["pose"]["matrix"], answers[0]["pose"]["matrix"])
        assert c.get(f"/objects/{lmo_ape.object_id}").json()["loaded"] is True


def test_delete(real, ape_real, lmo_ape):
    assert real.delete(f"/objects/{lmo_ape.object_id}").status_code == 204
    assert_problem(real.get(f"/objects/{lmo_ape.object_id}"), 404)
    assert_problem(query(real, lmo_ape.object_id, lmo_ape.queries[0]), 404)
    assert lmo_ape.object_id not in [o["id"] for o in real.get("/objects").json()["objects"]]
