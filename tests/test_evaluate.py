"""Evaluation loop and CLI, driven by the test-only oracle estimator (tests/oracle_estimator.py)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from service import evaluate as ev
from service.datasets import bop, dtu
from service.estimators import EstimatorOptions, available
from service.estimators import base as est_base
from service.support import read_image

sys.path.insert(0, str(Path(__file__).resolve().parent))
import oracle_estimator as oracle  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
from shared_data import DTU, LMO, needs_dtu, needs_lmo  # noqa: E402


@pytest.fixture(autouse=True)
def _builtin_estimators_optional(monkeypatch):
    """nearest_view / sift_pnp may be missing or mid-edit; the oracle needs neither."""
    try:
        est_base._load_builtin()
    except Exception:  # noqa: BLE001
        monkeypatch.setattr(est_base, "_load_builtin", lambda: None)


def _gt_map(paths_poses) -> dict[str, list]:
    return {oracle.image_key(read_image(p)): np.asarray(pose).tolist() for p, pose in paths_poses}


def _bop_gt(obj_id=1, shots=16, limit=3):
    anns = bop.load_scene_annotations(LMO, 2, obj_id)
    obj = bop.load_object(LMO, obj_id)
    _, queries = bop.split_support_queries(anns, shots, obj.box_center, limit=limit)
    return _gt_map((a.image_path, a.pose) for a in queries)


ROW_KEYS = {"object", "shots", "estimator", "n_queries", "add01", "prj5", "rot_err_median_deg",
            "trans_err_median", "iou50", "ms_per_query"}


def test_oracle_is_registered():
    assert oracle.NAME in available()


def _record(add01, prj5, rot, proj, iou=1.0, stages=()):
    return {"add01": add01, "prj5": prj5, "rot_err_deg": rot, "trans_err": rot, "proj": proj,
            "add": proj, "iou": iou, "ms": 2.0, "found": math.isfinite(rot), "error": None,
            "stages": list(stages)}


def test_summarise_counts_failures_as_inf():
    inf = math.inf
    recs = [_record(True, True, 1.0, 1.0), _record(False, False, inf, inf, 0.0),
            _record(False, False, inf, inf, 0.0)]
    row = ev.summarise(recs, object=1, shots=16, estimator="x")
    assert row["n_queries"] == 3 and row["n_found"] == 1
    assert row["add01"] == pytest.approx(1 / 3) and row["iou50"] == pytest.approx(1 / 3)
    assert math.isinf(row["rot_err_median_deg"]) and "stages" not in row
    assert "| inf |" in ev.markdown_table([row])
    assert ev.to_jsonable(row)["rot_err_median_deg"] is None
    json.dumps(ev.to_jsonable(row), allow_nan=False)
    recs[0]["stages"] = [{"rot_err_deg": 9.0, "proj": 8.0, "add01": False, "prj5": False},
                         {"rot_err_deg": 1.0, "proj": 1.0, "add01": True, "prj5": True}]
    for r in recs[1:]:
        r["stages"] = [{"rot_err_deg": 5.0, "proj": 4.0, "add01": False, "prj5": True}]
    st = ev.summarise(recs, object=1, shots=16, estimator="x")["stages"]
    assert "best_of_k_add01" not in ev.summarise(recs, object=1, shots=16, estimator="x")
    assert [s["name"] for s in st] == ["init", "stage 1"]
    assert st[0]["rot_err_median_deg"] == 5.0 and st[0]["prj5"] == pytest.approx(2 / 3)
    assert math.isinf(st[1]["rot_err_median_deg"])  # missing stage counts as inf


def test_best_of_k_is_the_best_any_candidate_reaches():
    """Best of K: a query succeeds when any of its candidates does, with the smallest
    rotation error; a query without an answer counts as a miss."""
    from service.estimators.base import Candidate, PoseEstimate
    from service.geometry import rot_z

    pts = np.random.default_rng(0).normal(0, 50, (200, 3))
    gt = np.hstack([np.eye(3), [[0.0], [0.0], [800.0]]])
    target = ev.EvalTarget(points=pts, diameter=200.0, symmetric=False)
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    query = ev.EvalQuery("q", Path("q.png"), K, gt, np.array([200.0, 120, 440, 360]))
    turned = gt.copy()
    turned[:, :3] = rot_z(np.radians(30.0))
    far = gt.copy()
    far[2, 3] = 1000.0
    est = PoseEstimate(turned, 1.0, candidates=[Candidate(turned, 1.0), Candidate(far, 0.5),
                                                Candidate(gt, 0.1)])
    e = ev.score_estimate(est, query, target)
    assert not e["add01"] and e["best_of_k"]["add01"] and e["best_of_k"]["prj5"]
    assert e["best_of_k"]["k"] == 3 and e["best_of_k"]["rot_err_deg"] == pytest.approx(0, abs=1e-4)
    assert e["rot_err_deg"] == pytest.approx(30.0)
    missed = ev.score_estimate(None, query, target)
    assert missed["best_of_k"] is None
    for r in (e, missed):
        r.update({"ms": 1.0, "found": r["best_of_k"] is not None, "error": None})
    row = ev.summarise([e, missed], object=1, shots=16, estimator="x")
    assert row["add01"] == 0.0 and row["best_of_k_add01"] == 0.5
    assert row["best_of_k_rot_median_deg"] == math.inf  # the miss is inf, so is the median


@needs_lmo
def test_bop_object_with_exact_oracle():
    opts = EstimatorOptions(top_k=1, extra={"gt_map": _bop_gt()})
    row, recs = ev.evaluate_bop_object(LMO, 2, 1, 16, oracle.NAME, limit=3, options=opts)
    assert row.keys() >= ROW_KEYS and row["n_queries"] == 3 and len(recs) == 3
    assert row["add01"] == 1.0 and row["prj5"] == 1.0 and row["iou50"] == 1.0
    assert row["rot_err_median_deg"] == pytest.approx(0.0, abs=1e-4)  # arccos near 0
    assert row["trans_err_median"] == pytest.approx(0.0, abs=1e-9)
    assert row["top_k"] == 1 and row["build_ms"] >= 0 and row["ms_per_query"] >= 0
    assert all(r["iou"] > 0.8 for r in recs)  # projected model box vs bbox_obj
    assert [r["image_id"] for r in recs] == sorted(r["image_id"] for r in recs)


@needs_lmo
def test_bop_object_with_perturbed_failing_staged_oracle():
    extra = {"gt_map": _bop_gt(12, 16, 4), "noise_deg": 2.0, "fail_every": 2,
             "stage_noise_deg": [20.0, 8.0, 2.0]}
    row, recs = ev.evaluate_bop_object(LMO, 2, 12, 16, oracle.NAME, limit=4,
                                       options=EstimatorOptions(extra=extra))
    assert row["n_found"] == 2 and [r["found"] for r in recs] == [True, False, True, False]
    assert row["rot_err_median_deg"] == math.inf  # half failed: the median is inf
    assert [r["rot_err_deg"] for r in recs if r["found"]] == pytest.approx([2.0, 2.0])
    assert row["add01"] <= 0.5 and row["prj5"] <= 0.5
    stages = row["stages"]
    assert len(stages) == 3
    found = [r for r in recs if r["found"]]
    for s, deg in enumerate((20.0, 8.0, 2.0)):
        assert [r["stages"][s]["rot_err_deg"] for r in found] == pytest.approx([deg, deg])
    text = ev.stage_table([row])
    assert "init" in text and "stage 2" in text


@needs_lmo
def test_estimator_exception_counts_as_failure(monkeypatch):
    def boom(self, image, K):
        raise RuntimeError("kaputt")

    monkeypatch.setattr(oracle.OracleEstimator, "estimate", boom)
    row, recs = ev.evaluate_bop_object(LMO, 2, 5, 16, oracle.NAME, limit=2)
    assert row["n_errors"] == 2 and row["add01"] == 0.0 and "kaputt" in recs[0]["error"]
    with pytest.raises(RuntimeError):
        ev.evaluate_bop_object(LMO, 2, 5, 16, oracle.NAME, limit=1, fail_fast=True)


@needs_dtu
def test_dtu_with_oracle():
    scene = dtu.load_scene(DTU)
    _, q = dtu.split_support_queries(scene, 16, limit=3)
    opts = EstimatorOptions(extra={"gt_map": _gt_map((v.image_path, v.pose) for v in q)})
    row, recs = ev.evaluate_dtu(DTU, 16, oracle.NAME, limit=3, options=opts)
    assert row.keys() >= ROW_KEYS and row["n_queries"] == 3
    assert row["prj5"] == 1.0 and row["add01"] == 1.0 and row["iou50"] == 1.0
    assert row["object"] == "dtu_scan24"


@needs_lmo
def test_cli_bop_end_to_end(tmp_path):
    gt_file = tmp_path / "gt.json"
    gt_file.write_text(json.dumps(_bop_gt(1, 16, 3)))
    out, pq = tmp_path / "out.json", tmp_path / "pq.jsonl"
    cmd = [sys.executable, "-m", "service.evaluate", "bop", "--root", str(LMO), "--scene", "2",
           "--objects", "1", "--shots", "16", "--estimator", oracle.NAME,
           "--estimator-module", "tests.oracle_estimator", "--option", f"gt_file={gt_file}",
           "--limit", "3", "--top-k", "1", "--json", str(out), "--per-query", str(pq)]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    rows = json.loads(out.read_text())
    assert len(rows) == 1 and rows[0].keys() >= ROW_KEYS
    r = rows[0]
    assert (r["object"], r["shots"], r["estimator"], r["n_queries"]) == (1, 16, oracle.NAME, 3)
    assert r["add01"] == 1.0 and r["prj5"] == 1.0 and r["iou50"] == 1.0
    lines = [json.loads(x) for x in pq.read_text().splitlines()]
    assert len(lines) == 3 and all(x["found"] and x["object"] == 1 for x in lines)
    assert "| object | shots |" in res.stdout and "oracle-test" in res.stdout
    assert "3/3" in res.stderr  # progress bar


def test_grey_outside_box_keeps_only_the_box():
    from service.geometry import grey_outside_box

    img = np.arange(20 * 30 * 3, dtype=np.uint8).reshape(20, 30, 3)
    out = grey_outside_box(img, np.array([4.2, 5.0, 10.0, 12.5]))
    np.testing.assert_array_equal(out[5:13, 4:10], img[5:13, 4:10])
    keep = np.zeros((20, 30), bool)
    keep[5:13, 4:10] = True
    assert np.all(out[~keep] == 128)
    # a box partly outside the photo keeps what lies inside
    out = grey_outside_box(img, np.array([-5.0, -5.0, 3.0, 40.0]))
    np.testing.assert_array_equal(out[:, :3], img[:, :3])
    assert np.all(out[:, 3:] == 128)
    # a box with a corner projected through the camera plane keeps nothing
    for bad in (np.nan, np.inf):
        assert np.all(grey_outside_box(img, np.array([2.0, 2.0, bad, 9.0])) == 128)


@needs_lmo
def test_grey_outside_queries_keep_the_true_extent_box(monkeypatch):
    """With `grey`, each query is painted outside its object's true projected extent box
    (the estimator sees that photo), and the box holds the object's projected centre."""
    seen = []

    def record(estimator, queries, target, **kw):
        seen.extend(queries)
        return []

    monkeypatch.setattr(ev, "evaluate_queries", record)
    monkeypatch.setattr(ev, "summarise", lambda records, **keys: {})
    ev.evaluate_bop_object(LMO, 2, 1, 16, "nearest-view", limit=3, grey=True)
    assert len(seen) == 3
    for q in seen:
        c = q.K @ q.pose_gt[:, 3]
        c = c[:2] / c[2]  # the object frame's origin, inside its extent box
        assert q.keep_box[0] < c[0] < q.keep_box[2] and q.keep_box[1] < c[1] < q.keep_box[3]
