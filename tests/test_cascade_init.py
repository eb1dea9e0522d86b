"""Where the cascade's initial poses come from (`init`): the learned front end, the
classical `nearest-view` candidates, or `nearest-view`'s box with the learned selector's
views, on a real LM-O query and the shipped model."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.geometry import project_points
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

    return build_estimator("cascade", support, EstimatorOptions(top_k=3, stages=0, extra=extra))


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


def test_template_box_init_takes_the_views_on_the_nearest_view_box(lmo_query):
    """init="template_box": `nearest-view`'s located centre and scale, then the learned
    selector's K views on that crop.  Every initial pose puts the object centre on the
    located centre (`initial_pose` keeps the box centre), and the box reported is that box;
    the views are the selector's K best on that very crop."""
    from service.cascade.pipeline import Detection

    support, image, K = lmo_query
    est = _build(support, init="template_box")
    sims, centre, scale = est.initialiser.locate(image, K)
    out = est.estimate(image, K)
    frame = est.prepared.frame
    for c in out.candidates:
        uv = project_points(K, frame.normalise_pose(c.pose), np.zeros((1, 3)))[0]
        np.testing.assert_allclose(uv, centre, atol=1e-6)
    det = Detection(np.asarray(centre, float), float(scale), 1.0)
    np.testing.assert_allclose(out.box, det.box(est.pipeline.cfg.crop_size), atol=1e-9)
    sel = est.pipeline.select(est.prepared, image, K, det, 3)
    # the same K views (the agreement may then reorder them)
    assert sorted(c.view_index for c in out.candidates) == sorted(c.view for c in sel)
    assert "template_detect" in out.timing_ms and "detector" not in out.timing_ms
    assert 0.0 <= out.score <= 1.0


def test_unknown_init_is_refused(lmo_query):
    with pytest.raises(ValueError, match="option init must be one of"):
        _build(lmo_query[0], init="classical")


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


def test_fixed_depth_stage_keeps_the_distance_and_moves_the_rest(lmo_query):
    """fixed_depth_stages=[1]: stage 1's log2 scale output is not applied.  From the same
    starts, the rotations are the full stage's, each pose keeps its start's distance from
    the camera and lies on the ray through the full stage's image position."""
    starts, runs = _stage1_from_template(lmo_query, "fixed_depth_stages")
    for full, kept, start in zip(runs[()], runs[(1,)], starts, strict=True):
        np.testing.assert_allclose(kept.pose[:, :3], full.pose[:, :3], atol=1e-9)
        t_full, t_kept = full.pose[:, 3], kept.pose[:, 3]
        assert np.linalg.norm(t_kept) == pytest.approx(np.linalg.norm(start[:, 3]), rel=1e-9)
        np.testing.assert_allclose(t_kept / np.linalg.norm(t_kept),
                                   t_full / np.linalg.norm(t_full), atol=1e-9)
        assert abs(np.linalg.norm(t_full) / np.linalg.norm(start[:, 3]) - 1) > 1e-4


@pytest.mark.parametrize("name", ["rotation_only_stages", "fixed_depth_stages"])
def test_bad_stage_lists_are_refused(name):
    from service.cascade import CascadeConfig

    with pytest.raises(ValueError, match=f"option {name}"):
        CascadeConfig(**{name: (0,)})


class _RecordingRunners:
    """The runners, with every batch the feature stage is given kept."""

    def __init__(self, inner):
        self.inner, self.batches = inner, []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def features(self, images):
        self.batches.append(np.array(images))
        return self.inner.features(images)


def test_grey_surroundings_greys_the_refiners_crops_only(lmo_query, tmp_path):
    """grey_surroundings: the refiner's support maps come from crops greyed outside the
    projected extent box (its own stride-8 copy; the detector's and selector's maps stay
    the photos'), and the query crop it reads is greyed outside the box at the starting
    pose, pixel for pixel the photo's crop inside.  Kept on disk and read back whole."""
    from service.cascade import CascadeConfig, CascadePipeline, PreparedSupport
    from service.geometry import GREY, hull_mask, object_crop

    support, image, K = lmo_query
    plain = _build(support, init="template").prepared
    est = _build(support, init="template", grey_surroundings=True)
    prep = est.prepared
    assert prep.grey_box_scale == 1.1 and plain.grey_box_scale == 0.0
    assert plain.refine_f8.size == 0 and prep.refine_f8.shape == plain.rot_f8.shape
    np.testing.assert_array_equal(prep.rot_f8, plain.rot_f8)
    np.testing.assert_array_equal(prep.rot_s8, plain.rot_s8)
    assert not np.allclose(prep.refine_f8, plain.rot_f8, atol=1e-2)
    assert not np.allclose(prep.rot_f4.astype(float), plain.rot_f4.astype(float), atol=1e-2)
    prep.save(tmp_path / "prep.npz")
    again = PreparedSupport.load(tmp_path / "prep.npz")
    np.testing.assert_array_equal(again.refine_f8, prep.refine_f8)
    np.testing.assert_allclose(again.frame.corners, support.frame.corners, atol=1e-9)
    assert again.grey_box_scale == 1.1

    first = est.initialiser.estimate(image, K)
    frame = prep.frame
    starts = np.stack([frame.normalise_pose(c.pose) for c in first.candidates])
    rec = _RecordingRunners(est.runners)
    grey = CascadePipeline(rec, CascadeConfig(grey_surroundings=True, rank="initial"))
    moved = grey.run(prep, image, K, stages=1, prior_pose=starts)["candidates"]
    query = rec.batches[0].transpose(0, 2, 3, 1)  # the refiner's query crops, one per start
    box = prep.grey_box(1.1)
    for crop, start in zip(query, starts, strict=True):
        w = object_crop(K, start, size=128)
        inside = hull_mask((128, 128), w.K, w.pose_to_crop(start), box)
        assert 0.1 < inside.mean() < 0.9
        np.testing.assert_array_equal(crop[inside], w.warp(image)[inside])
        assert np.all(crop[~inside] == GREY)
    unmasked = CascadePipeline(est.runners, CascadeConfig(rank="initial")).run(
        plain, image, K, stages=1, prior_pose=starts)["candidates"]
    assert max(np.abs(a.pose - b.pose).max() for a, b in zip(moved, unmasked,
                                                             strict=True)) > 1e-4


def test_grey_surroundings_needs_maps_greyed_alike(lmo_query):
    """A preparation greyed otherwise (or not at all) is refused by the pipeline and
    rebuilt by the estimator; one greyed alike is kept."""
    from service.cascade import CascadeConfig, CascadePipeline

    support, image, K = lmo_query
    plain = _build(support).prepared
    start = plain.crop_pose[0][None]
    with pytest.raises(ValueError, match="prepare the object again"):
        CascadePipeline(_build(support, prepared=plain).runners,
                        CascadeConfig(grey_surroundings=True)).run(
            plain, image, K, stages=1, prior_pose=start)
    assert _build(support, prepared=plain).prepared is plain
    rebuilt = _build(support, prepared=plain, grey_surroundings=True).prepared
    assert rebuilt is not plain and rebuilt.grey_box_scale == 1.1
    assert _build(support, prepared=rebuilt, grey_surroundings=True).prepared is rebuilt
    with pytest.raises(ValueError, match="grey_box_scale"):
        CascadeConfig(grey_box_scale=0.0)


def test_nearest_views_leave_out_the_excluded_views():
    """The refiner's references are the views nearest in direction, nearest first; an
    excluded view (a support photo refined as a query) is skipped, the next one taken."""
    from types import SimpleNamespace

    from service.cascade.pipeline import nearest_views
    from service.geometry import look_at_pose

    dirs = np.array([[0, 0, 1], [0, 0.3, 1], [0, 1, 0.1], [1, 0, -0.5], [0, 0.6, 1.0]], float)
    prep = SimpleNamespace(view_dirs=dirs / np.linalg.norm(dirs, axis=1, keepdims=True))
    pose = look_at_pose(np.array([0.0, 0.0, 5.0]), up=(0.0, 1.0, 0.0))
    np.testing.assert_array_equal(nearest_views(prep, pose, 3), [0, 1, 4])
    np.testing.assert_array_equal(nearest_views(prep, pose, 3, [0]), [1, 4, 2])
    np.testing.assert_array_equal(nearest_views(prep, pose, 2, [1, 4]), [0, 2])


def test_depth_calibration_divides_out_the_support_photos_drift(lmo_query):
    """depth_calibration_views=4: the first 4 support photos of the FPS order are refined
    from their known poses, each left out of its own references; the median of their log2
    depth changes is taken off every refined pose along its ray, so the answer is the
    uncalibrated one with the same rotation and the object centre's camera position scaled
    by 2^-bias (the last stage's pose too)."""
    from service.cascade.pipeline import Candidate
    from service.estimators import EstimatorOptions, build_estimator

    support, image, K = lmo_query

    def build(**extra):
        return build_estimator("cascade", support, EstimatorOptions(top_k=1, extra=extra))

    plain, cal = build(), build(depth_calibration_views=4)
    assert plain.depth_bias == 0.0 and len(cal.depth_drift) == 4
    assert cal.depth_bias == float(np.median(cal.depth_drift)) and cal.depth_bias != 0.0
    i = int(cal.prepared.order[0])
    truth = support.frame.normalise_pose(support.views[i].pose)
    c = Candidate(i, 0.0, float("nan"), truth.copy(), [truth])
    cal.pipeline.refine(cal.prepared, support.views[i].image, support.views[i].K, [c], 3,
                        exclude_views=[i])
    assert cal.depth_drift[0] == pytest.approx(
        np.log2(np.linalg.norm(c.pose[:, 3]) / np.linalg.norm(truth[:, 3])), abs=1e-9)

    a, b = plain.estimate(image, K), cal.estimate(image, K)
    frame = support.frame
    pa, pb = frame.normalise_pose(a.pose), frame.normalise_pose(b.pose)
    np.testing.assert_allclose(pb[:, :3], pa[:, :3], atol=1e-9)
    np.testing.assert_allclose(pb[:, 3], pa[:, 3] * 2.0 ** -cal.depth_bias, rtol=1e-9)
    np.testing.assert_allclose(frame.normalise_pose(b.stage_poses[-1]), pb, atol=1e-9)


def test_bad_depth_calibration_is_refused():
    from service.cascade import CascadeConfig

    with pytest.raises(ValueError, match="depth_calibration_views"):
        CascadeConfig(depth_calibration_views=-1)
