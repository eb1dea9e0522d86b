"""The app on Ray Serve (`python -m service.rayserve`, the `scale` extra): a local Ray cluster
with 2 replicas on one PostgreSQL database answers the contract's upload and pose requests,
routes the queries for an object to the replica that holds it (multiplexing by object id,
seen in each replica's /metrics), and a replica killed with SIGKILL mid-run loses none of the
requests that follow.  Skipped where Ray Serve is not installed."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import httpx
import numpy as np
import pytest

from .conftest import FAKE_MODULE, REPO, clean_env, free_port
from .helpers import assert_problem, check_pose_result, pose_parts

pytest.importorskip("ray.serve", reason="Ray Serve is not installed (the scale extra)")

MUX = "serve_multiplexed_model_id"


@pytest.fixture(scope="module")
def ray_url(postgres, tmp_path_factory):
    d = tmp_path_factory.mktemp("ray")
    port = free_port()
    env = clean_env(CAS6D_STORE=postgres.create_database("cas6d_ray"),
                    CAS6D_ESTIMATOR="test-oracle", CAS6D_ESTIMATOR_MODULES=FAKE_MODULE,
                    CAS6D_THREADS="1", CAS6D_QUEUE_SIZE="4", RAY_DEDUP_LOGS="0")
    log = open(d / "ray.log", "wb")  # noqa: SIM115 - closed below
    proc = subprocess.Popen([sys.executable, "-m", "service.rayserve", "--replicas", "2",
                             "--port", str(port), "--num-cpus", "2", "--replica-cpus", "0.5"],
                            cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            assert proc.poll() is None, (d / "ray.log").read_text()[-3000:]
            try:
                if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, (d / "ray.log").read_text()[-3000:]
            time.sleep(0.3)
        yield url
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
        log.close()


def pose(client: httpx.Client, object_id: str, ann, options=None, mux: bool = True):
    data, files = pose_parts(ann.image_path.read_bytes(), ann.K, options)
    headers = {MUX: object_id} if mux else {}
    return client.post(f"/objects/{object_id}/pose", data=data, files=files, headers=headers)


def replica_metrics(client: httpx.Client, replica: str, tries: int = 40) -> str:
    """/metrics of one replica (the proxy picks a replica per request)."""
    for _ in range(tries):
        r = client.get("/metrics")
        if r.headers.get("x-cas6d-replica") == replica:
            return r.text
    raise AssertionError(f"/metrics never answered by {replica}")


def sample(text: str, name: str) -> float:
    m = re.search(rf"^{name} (\S+)$", text, re.M)
    return float(m.group(1)) if m else 0.0


@pytest.fixture(scope="module")
def ape_on_ray(ray_url, lmo_ape):
    data, files = lmo_ape.upload_parts()
    with httpx.Client(base_url=ray_url, timeout=60) as c:
        r = c.post("/objects", data=data, files=files)
        assert r.status_code == 201, r.text
        assert r.headers["location"] == f"/objects/{lmo_ape.object_id}"
    return lmo_ape


def test_contract_upload_and_pose(ray_url, ape_on_ray):
    a = ape_on_ray.support[2]
    with httpx.Client(base_url=ray_url, timeout=60) as c:
        info = c.get(f"/objects/{ape_on_ray.object_id}").json()
        assert info["num_views"] == 16 and info["units"] == "mm"
        for mux in (True, False):  # with and without the multiplexing header
            r = pose(c, ape_on_ray.object_id, a, {"top_k": 2}, mux=mux)
            assert r.status_code == 200, r.text
            res = check_pose_result(r.json())
            assert np.allclose(np.asarray(res.pose.matrix)[:3], a.pose, atol=1e-9)
            assert len(res.candidates) == 2
        assert_problem(pose(c, "no-such-object", a), 404, "path.object_id")
        data, files = pose_parts(a.image_path.read_bytes(), np.eye(3))
        assert_problem(c.post(f"/objects/{ape_on_ray.object_id}/pose", data=data,
                              files=files), 422, "camera")


def test_queries_for_an_object_go_to_the_replica_holding_it(ray_url, ape_on_ray):
    """A new object, queried once (one replica takes it on), then 8 times: Ray's proxy
    sends all 8 to that replica, whose /metrics count them as held and as cache hits."""
    a = ape_on_ray.support[0]
    _, files = ape_on_ray.upload_parts()
    m = dict(ape_on_ray.manifest, id="ape-mux")
    with httpx.Client(base_url=ray_url, timeout=60) as c:
        r = c.post("/objects", data={"manifest": json.dumps(m)}, files=files)
        assert r.status_code == 201, r.text
        first = pose(c, "ape-mux", a)
        assert first.status_code == 200, first.text
        holder = first.headers["x-cas6d-replica"]
        before = replica_metrics(c, holder)
        time.sleep(2.5)  # the replica reports the objects it holds to Ray's controller
        answered_by = [pose(c, "ape-mux", a).headers["x-cas6d-replica"] for _ in range(8)]
        assert answered_by == [holder] * 8, answered_by
        after = replica_metrics(c, holder)
        for name in ("cas6d_multiplexed_held_total", "cas6d_estimator_cache_hits_total"):
            assert sample(after, name) - sample(before, name) == 8, name
        assert sample(after, "cas6d_multiplexed_loads_total") == sample(
            before, "cas6d_multiplexed_loads_total")


def test_a_replica_killed_mid_run_loses_no_following_request(ray_url, ape_on_ray):
    """SIGKILL to the replica holding the object while it answers a 2 s query: the query in
    flight fails (its connection to the replica is gone; reported below), every query after
    it is answered by the other replica or by the one Ray starts in its place."""
    a = ape_on_ray.support[1]
    _, files = ape_on_ray.upload_parts()
    m = dict(ape_on_ray.manifest, id="ape-kill")
    with httpx.Client(base_url=ray_url, timeout=60) as c:
        r = c.post("/objects", data={"manifest": json.dumps(m)}, files=files)
        assert r.status_code == 201, r.text
        r = pose(c, "ape-kill", a)  # one replica takes the object on
        assert r.status_code == 200, r.text
        replica = r.headers["x-cas6d-replica"]
        time.sleep(2.5)  # ... and Ray's proxy learns it, so the next query goes there
        pid = int(replica.rsplit(":", 1)[1])
        in_flight: dict = {}

        def slow():
            try:
                in_flight["r"] = pose(c, "ape-kill", a, {"stages": 8})
            except httpx.HTTPError as exc:
                in_flight["error"] = repr(exc)

        t = threading.Thread(target=slow)
        t.start()
        time.sleep(0.8)
        os.kill(pid, signal.SIGKILL)
        t.join(60)
        r = in_flight.get("r")
        print("in flight at the kill:", in_flight.get("error") or (r.status_code, r.text[:200]))
        assert "error" in in_flight or r.status_code == 500  # Ray's proxy: 500, plain text
        codes, answered_by = [], set()
        for _ in range(6):
            r = pose(c, "ape-kill", a)
            codes.append(r.status_code)
            answered_by.add(r.headers.get("x-cas6d-replica"))
            if r.status_code == 200:
                assert np.allclose(np.asarray(r.json()["pose"]["matrix"])[:3], a.pose,
                                   atol=1e-9)
        assert codes == [200] * 6, codes
        assert replica not in answered_by
