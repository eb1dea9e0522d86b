"""kill -9 during an upload leaves no object; earlier objects survive and are queried again."""

from __future__ import annotations

import copy
import json
import threading
import time

import httpx
import numpy as np

from .conftest import FAKE_MODULE, Server
from .helpers import pose_parts


def test_kill_9_mid_upload_then_restart(tmp_path, lmo_ape):
    server = Server(tmp_path / "store", tmp_path, env={
        "CAS6D_ESTIMATOR": "test-oracle", "CAS6D_ESTIMATOR_MODULES": FAKE_MODULE}).start()
    try:
        data, files = lmo_ape.upload_parts()
        with server.client() as c:
            assert c.post("/objects", data=data, files=files).status_code == 201

        slow = copy.deepcopy(lmo_ape.manifest)
        slow["id"] = "slowbuild-1"  # the test estimator sleeps 5 s while preparing this one
        outcome = {}

        def upload():
            try:
                with server.client() as c:
                    outcome["r"] = c.post("/objects", data={"manifest": json.dumps(slow)},
                                          files=files)
            except httpx.HTTPError as exc:
                outcome["error"] = exc

        t = threading.Thread(target=upload)
        t.start()
        time.sleep(1.5)  # the upload is now being prepared in a worker thread
        server.stop(kill=True)
        t.join(30)
        assert "error" in outcome, outcome  # the connection died with the server

        server.start()  # same store
        with server.client() as c:
            assert c.get("/objects/slowbuild-1").status_code == 404
            ids = [o["id"] for o in c.get("/objects").json()["objects"]]
            assert ids == [lmo_ape.object_id]
            a = lmo_ape.support[0]  # a support frame: the oracle returns its exact pose
            d, f = pose_parts(a.image_path.read_bytes(), a.K)
            r = c.post(f"/objects/{lmo_ape.object_id}/pose", data=d, files=f)
            assert r.status_code == 200, r.text
            assert np.allclose(np.asarray(r.json()["pose"]["matrix"])[:3], a.pose, atol=1e-9)
        store = tmp_path / "store"
        assert list((store / "tmp").iterdir()) == []
        assert len(list((store / "objects").iterdir())) == 1
    finally:
        server.stop()
