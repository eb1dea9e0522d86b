"""Where the cascade's initial poses come from (`init`): the learned front end or the
classical `nearest-view` candidates, and which refiner outputs each stage applies, on a
real LM-O query and the shipped model."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tests.shared_data import LMO, needs_lmo

pytestmark = needs_lmo


@pytest.fixture(scope="module")
def lmo_query():
    from service.datasets import bop

    task = bop.prepare_task(LMO, 2, 5, 16, limit=1)
    q = task.queries[0]
    image = cv2.cvtColor(cv2.imread(str(q.image_path)), cv2.COLOR_BGR2RGB)
    return task.support, image, np.asarray(q.K, float)


def _build(support, **extra):
    from service.estimators import EstimatorOptions, build_estimator

    return build_estimator("learned-cascade", support,
                           EstimatorOptions(top_k=3, stages=0, extra=extra))


def test_template_init_starts_from_the_nearest_view_candidates(lmo_query):
    """init="template", no refiner stage: the answer is `nearest-view`'s K candidates, in
    the initialiser's order."""
    support, image, K = lmo_query
    est = _build(support, init="template")
    want = est.initialiser.estimate(image, K)
    got = est.estimate(image, K)
    assert len(got.candidates) == len(want.candidates) == 3
    for g, w in zip(got.candidates, want.candidates, strict=True):
        np.testing.assert_allclose(g.pose, w.pose, atol=1e-9)
    np.testing.assert_array_equal(got.box, want.box)


def test_unknown_init_is_refused(lmo_query):
    from service.estimators import OptionsError

    with pytest.raises(OptionsError, match="option 'init': Input should be 'learned' or"):
        _build(lmo_query[0], init="classical")
    with pytest.raises(OptionsError, match="option 'init'"):
        _build(lmo_query[0], init="template_box")


def _stage1_from_template(lmo_query, option: str):
    """The template's starts, and stage 1 run from them with every output applied (`()`)
    and with `option` = [1] (`(1,)`), candidates in the initialiser's order."""
    from service.cascade import CascadeConfig, CascadePipeline

    support, image, K = lmo_query
    est = _build(support, init="template")
    first = est.initialiser.estimate(image, K)
    frame = est.prepared.frame
    starts = np.stack([frame.normalise_pose(c.pose) for c in first.candidates])
    runs = {}
    for stages in ((), (1,)):
        pipe = CascadePipeline(est.runners, CascadeConfig(**{option: stages}, rank="initial"))
        runs[stages] = pipe.run(est.prepared, image, K, stages=1,
                                prior_pose=starts)["candidates"]
    return starts, runs


def test_rotation_only_stage_turns_the_pose_and_keeps_its_position(lmo_query):
    """rotation_only_stages=[1]: stage 1's offset and scale outputs are not applied.  From
    the same starts, its rotations are those of the full stage 1 and its translations are
    the starts' own."""
    from service.geometry import rotation_angle

    starts, runs = _stage1_from_template(lmo_query, "rotation_only_stages")
    for full, turned, start in zip(runs[()], runs[(1,)], starts, strict=True):
        np.testing.assert_allclose(turned.pose[:, 3], start[:, 3], atol=1e-9)
        np.testing.assert_allclose(turned.pose[:, :3], full.pose[:, :3], atol=1e-9)
        assert np.linalg.norm(full.pose[:, 3] - start[:, 3]) > 1e-4  # the full stage moves it
    assert max(rotation_angle(t.pose[:, :3], s[:, :3]) for t, s in zip(runs[(1,)], starts,
                                                                       strict=True)) > 1e-3


def test_bad_stage_lists_are_refused():
    from service.cascade import CascadeConfig

    with pytest.raises(ValueError, match="rotation_only_stages"):
        CascadeConfig(rotation_only_stages=(0,))
    with pytest.raises(ValueError, match="rotation_only_stages"):
        CascadeConfig(rotation_only_stages=(1.5,))


def test_nearest_views_are_nearest_in_direction_first():
    """The refiner's references are the views nearest in viewing direction, nearest
    first."""
    from types import SimpleNamespace

    from service.cascade.pipeline import nearest_views
    from service.geometry import look_at_pose

    dirs = np.array([[0, 0, 1], [0, 0.3, 1], [0, 1, 0.1], [1, 0, -0.5], [0, 0.6, 1.0]], float)
    prep = SimpleNamespace(view_dirs=dirs / np.linalg.norm(dirs, axis=1, keepdims=True))
    pose = look_at_pose(np.array([0.0, 0.0, 5.0]), up=(0.0, 1.0, 0.0))
    np.testing.assert_array_equal(nearest_views(prep, pose, 3), [0, 1, 4])
    np.testing.assert_array_equal(nearest_views(prep, pose, 5), [0, 1, 4, 2, 3])
