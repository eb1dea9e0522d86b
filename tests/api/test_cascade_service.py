"""The learned cascade behind the HTTP API: a real server on the shipped ONNX model.

Upload keeps the per-object preprocessing (crops, rotations, all support features) on disk
beside the store; after a restart the first query loads it instead of recomputing, and the
pose is the same; deleting the object removes it."""

from __future__ import annotations

import numpy as np
import pytest

from service.geometry import rotation_angle

from .conftest import Server
from .helpers import check_pose_result, pose_parts

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cascade_server(tmp_path_factory):
    d = tmp_path_factory.mktemp("cascade")
    server = Server(d / "store", d, env={"CAS6D_ESTIMATOR": "learned-cascade",
                                         "CAS6D_THREADS": "1"})
    server.start(timeout=120)
    yield server
    server.stop()


def _pose(client, object_id, ann):
    data, files = pose_parts(ann.image_path.read_bytes(), ann.K)
    r = client.post(f"/objects/{object_id}/pose", data=data, files=files)
    assert r.status_code == 200, r.text
    return r.json()


def test_cascade_prepared_support_survives_restart(cascade_server, lmo_ape):
    data, files = lmo_ape.upload_parts()
    with cascade_server.client() as c:
        assert c.get("/version").json()["estimator"] == "learned-cascade"
        models = c.get("/version").json()["models"]
        assert models and "refiner_stage3" in models
        r = c.post("/objects", data=data, files=files)
        assert r.status_code == 201, r.text
        before = _pose(c, lmo_ape.object_id, lmo_ape.queries[0])
    check_pose_result(before)
    assert {"detector", "selector", "refiner"} <= set(before["timing_ms"])
    saved = list((cascade_server.store / "prepared").glob(f"{lmo_ape.object_id}@*.npz"))
    assert len(saved) == 1

    cascade_server.restart()
    with cascade_server.client() as c:
        after = _pose(c, lmo_ape.object_id, lmo_ape.queries[0])
        metrics = c.get("/metrics").text
        assert 'trigger="disk"' in metrics
        assert c.delete(f"/objects/{lmo_ape.object_id}").status_code == 204
    a, b = np.asarray(before["pose"]["R"]), np.asarray(after["pose"]["R"])
    assert np.degrees(rotation_angle(a, b)) < 1e-3
    np.testing.assert_allclose(after["pose"]["t"], before["pose"]["t"], rtol=1e-5, atol=1e-6)
    assert not list((cascade_server.store / "prepared").glob(f"{lmo_ape.object_id}@*.npz"))


def test_a_kept_preparation_for_other_settings_is_rebuilt_and_kept(cascade_server, lmo_ape):
    """Restarted with other prepared rotations (`rotations_deg`, here the model's in the
    reverse order), the server does not serve the kept preparation: it rebuilds it (a
    "stale" build in the metrics) and keeps the rebuilt one in its place through the
    store, so the next restart reads it."""
    import json

    from service.cascade import PreparedSupport

    def kept_path():
        (path,) = (cascade_server.store / "prepared").glob(f"{lmo_ape.object_id}@*.npz")
        return path

    def kept():
        return PreparedSupport.load(kept_path())

    data, files = lmo_ape.upload_parts()
    with cascade_server.client() as c:
        assert c.post("/objects", data=data, files=files).status_code == 201
        _pose(c, lmo_ape.object_id, lmo_ape.queries[0])
    model = np.degrees(kept().rotations)
    reverse = [float(a) for a in model[::-1]]
    assert not np.allclose(model, reverse)
    cascade_server.env["CAS6D_ESTIMATOR_OPTIONS"] = json.dumps({"rotations_deg": reverse})
    try:
        cascade_server.restart()
        with cascade_server.client() as c:
            check_pose_result(_pose(c, lmo_ape.object_id, lmo_ape.queries[0]))
            metrics = c.get("/metrics").text
        assert 'trigger="stale"' in metrics and 'trigger="disk"' not in metrics
        np.testing.assert_allclose(np.degrees(kept().rotations), reverse, atol=1e-9)
        written = kept_path().stat().st_mtime_ns
        cascade_server.restart()
        with cascade_server.client() as c:
            _pose(c, lmo_ape.object_id, lmo_ape.queries[0])
            assert 'trigger="disk"' in c.get("/metrics").text
        assert kept_path().stat().st_mtime_ns == written  # read, not rebuilt and rewritten
    finally:
        cascade_server.env.pop("CAS6D_ESTIMATOR_OPTIONS")
        cascade_server.restart()
        with cascade_server.client() as c:
            assert c.delete(f"/objects/{lmo_ape.object_id}").status_code == 204
