"""The default cascade on real photos (DTU scan 24, 16 posed views): poses, the per-query
`top_k` / `stages` options and `min_score`, the same poses with its steps run in turn
as on its thread pool, and its kept preparation: saved, loaded and
used without rebuilding, with the same poses."""

from __future__ import annotations

import copy
import io

import numpy as np
import pytest

from service.datasets import dtu
from service.estimators import EstimatorOptions, build_estimator
from service.estimators.cascade import FeaturePrepared
from service.evaluate import dtu_queries, score_estimate
from service.support import read_image
from tests.shared_data import DTU, needs_dtu

pytestmark = [pytest.mark.slow, needs_dtu]


@pytest.fixture(scope="module")
def dtu_case():
    scene = dtu.load_scene(DTU)
    sup, qviews = dtu.split_support_queries(scene, 16, limit=6)
    support = dtu.build_support_set(scene, sup)
    queries, target = dtu_queries(scene, qviews)
    target.frame = support.frame
    return support, queries, target


def test_poses_on_dtu_and_the_kept_preparation(dtu_case):
    support, queries, target = dtu_case
    est = build_estimator("cascade", support)
    assert len(est.model) > 200  # triangulated points inside the extent box, and adjusted
    # points that would leave it keep their triangulated place
    box = est._box()
    assert np.all(est.model.points >= box[0]) and np.all(est.model.points <= box[1])

    results = [est.estimate(read_image(q.image_path), q.K) for q in queries]
    scores = [score_estimate(r, q, target) for r, q in zip(results, queries, strict=True)]
    # 8 first queries measured: ADD 87.5 %, median rotation error 2.9 degrees
    assert sum(s["add01"] for s in scores) >= 4
    assert np.median([s["rot_err_deg"] for s in scores]) < 6.0
    # start, the PnP stage and the two featuremetric stages
    assert all(r.found and len(r.stage_poses) == 4 for r in results)
    assert all(len(r.candidates) == 3 for r in results)  # top_k = 3 refined

    q = queries[0]
    short = copy.copy(est)
    short.options = EstimatorOptions(top_k=1, stages=1)
    r = short.estimate(read_image(q.image_path), q.K)
    assert len(r.candidates) == 1 and len(r.stage_poses) == 2

    buf = io.BytesIO()
    est.save_prepared(buf)
    buf.seek(0)
    kept = type(est).load_prepared(buf)
    assert isinstance(kept, FeaturePrepared)
    np.testing.assert_array_equal(kept.model.points, est.model.points)
    # the model points' descriptors at the 640-px featuremetric stage, unit length
    assert set(kept.scaled) == {640}
    np.testing.assert_array_equal(kept.scaled[640], est.scaled[640])
    np.testing.assert_allclose(np.linalg.norm(kept.scaled[640], axis=1), 1.0, atol=1e-4)
    again = build_estimator("cascade", support, EstimatorOptions(prepared=kept))
    assert again.model is kept.model  # used, not rebuilt
    r = again.estimate(read_image(q.image_path), q.K)
    np.testing.assert_allclose(r.pose, results[0].pose, atol=1e-6)

    # the steps run one after the other give the same poses as on the pool
    serial = build_estimator("cascade", support, EstimatorOptions(
        prepared=kept, extra={"parallel": 1}))
    assert serial._pool is None and est._pool is not None
    for q, want in zip(queries[:2], results[:2], strict=True):
        r = serial.estimate(read_image(q.image_path), q.K)
        np.testing.assert_array_equal(r.pose, want.pose)
        assert [c.score for c in r.candidates] == [c.score for c in want.candidates]

    # below min_score the object is not found, and the candidates are still given
    strict = build_estimator("cascade", support, EstimatorOptions(
        prepared=kept, extra={"min_score": 0.99}))
    r = strict.estimate(read_image(q.image_path), q.K)
    assert not r.found and r.box is None and r.score < 0.99 and r.candidates

    # a preparation made with other model-building options is not used
    other = build_estimator("cascade", support, EstimatorOptions(
        prepared=kept, extra={"reproj_px": 1.5}))
    assert other.model is not kept.model
