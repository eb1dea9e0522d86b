"""The cascade's detection verification and box search (`CascadePipeline.verify`,
`search_box`) and heat-map peak decoding, on hand-built scenes.

The fake networks make the selector's evidence the (negative) squared difference between
a query crop and the object's canonical crop, so the search has one right answer: the box
whose crop frames the object as the support crops do.
"""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from service.cascade import CascadeConfig, CascadePipeline
from service.cascade.pipeline import Detection, decode_detection, decode_peaks
from service.geometry import CROP_FILL
from tests.shared_data import LMO, needs_lmo

SIZE = 128
K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
CENTRE = np.array([331.0, 247.0])  # true object centre, px
DIAMETER = 100.0  # px
TRUE_SCALE = DIAMETER / (CROP_FILL * SIZE)
VIEW_SCORE = np.zeros(6)  # the selector's view scores on the first crop: any views will do


def _disk(shape, centre, diameter) -> np.ndarray:
    """A disk whose brightness falls off from its centre, on a dark background (RGB)."""
    yy, xx = np.indices(shape)
    r = np.hypot(xx - centre[0], yy - centre[1]) / (diameter / 2)
    g = np.where(r <= 1, 255 * (1 - 0.6 * r), 20).astype(np.uint8)
    return np.repeat(g[..., None], 3, -1)


class FakeRunners:
    """features: 8×8-averaged grey crop; select: minus the squared distance to the
    canonical crop's features (every support view and rotation alike)."""

    refiner_sizes, refiner_match, detector_colour = (), (), False
    feature_outputs = ("f8", "f4", "f2")

    def __init__(self):
        self.crops = 0

    def features(self, images):
        self.crops += len(images)
        grey = images.mean(1)
        f8 = grey.reshape(len(images), 16, 8, 16, 8).mean((2, 4))[:, None] / 255.0
        return f8, None, None

    def select(self, query_f8, support_f8, view_dirs):
        d = ((support_f8 - query_f8[:, None, None]) ** 2).sum((3, 4, 5))
        return -40.0 * d, np.zeros_like(d)


@pytest.fixture
def scene():
    canonical = _disk((SIZE, SIZE), ((SIZE - 1) / 2, (SIZE - 1) / 2), CROP_FILL * SIZE)
    runners = FakeRunners()
    f8 = runners.features(canonical.transpose(2, 0, 1)[None].astype(np.float32))[0]
    prep = SimpleNamespace(selector_f8=np.broadcast_to(f8[0], (6, 5, *f8.shape[1:])).copy(),
                           view_dirs=np.tile([0.0, 0.0, 1.0], (6, 1)), rot_t16=np.zeros(0))
    runners.crops = 0
    return runners, prep, _disk((480, 640), CENTRE, DIAMETER)


def test_search_moves_the_box_onto_the_object(scene):
    runners, prep, image = scene
    start = Detection(CENTRE + [6.0, -5.0], TRUE_SCALE * 2.0 ** 0.2, 0.9)
    found = CascadePipeline(runners).search_box(prep, image, K, start, VIEW_SCORE)
    err0 = np.linalg.norm(start.center - CENTRE)
    err = np.linalg.norm(found.center - CENTRE)
    assert err < 0.4 * err0 and err < 3.0
    assert abs(np.log2(found.scale / TRUE_SCALE)) < 0.06
    assert found.score == start.score
    assert runners.crops == 2 * 27  # two rounds of 3 x 3 centres x 3 scales


def test_search_keeps_a_box_that_is_already_right(scene):
    runners, prep, image = scene
    start = Detection(CENTRE.copy(), TRUE_SCALE, 0.5)
    found = CascadePipeline(runners).search_box(prep, image, K, start, VIEW_SCORE)
    np.testing.assert_allclose(found.center, CENTRE)
    assert found.scale == pytest.approx(TRUE_SCALE)


def test_search_off_returns_the_detection(scene):
    runners, prep, image = scene
    start = Detection(CENTRE + 9.0, TRUE_SCALE, 0.5)
    found = CascadePipeline(runners, CascadeConfig(box_search=())).search_box(
        prep, image, K, start, VIEW_SCORE)
    assert found is start and runners.crops == 0


@pytest.mark.parametrize("bad", [((0.1,),), ((0.1, -0.2),), ((float("nan"), 0.1),)])
def test_bad_search_rounds_are_refused(bad):
    with pytest.raises(ValueError, match="box_search"):
        CascadeConfig(box_search=bad)


def test_search_views_must_be_positive():
    with pytest.raises(ValueError, match="box_search_views"):
        CascadeConfig(box_search_views=0)


def test_canonical_crop_is_what_the_search_aims_for(scene):
    """The fixture's premise: the true box's crop is the canonical crop (up to resampling)."""
    from service.geometry import ray_crop

    runners, prep, image = scene
    crop = ray_crop(K, CENTRE, TRUE_SCALE, size=SIZE).warp(image)
    canonical = _disk((SIZE, SIZE), ((SIZE - 1) / 2, (SIZE - 1) / 2), CROP_FILL * SIZE)
    diff = cv2.absdiff(crop, canonical).mean()
    assert diff < 3.0


def test_verify_takes_the_peak_the_selector_recognises(scene):
    runners, prep, image = scene
    blob = Detection(np.array([80.0, 400.0]), TRUE_SCALE, 0.95, 3.0)  # empty background
    obj = Detection(CENTRE + 2.0, TRUE_SCALE, 0.7, 0.8)
    det, sel = CascadePipeline(runners).verify(prep, image, K, [blob, obj])
    assert det is obj and sel.logits.shape == sel.residual.shape == (6, 5)
    # no trunk map: the selector alone
    np.testing.assert_array_equal(sel.view_score, sel.logits.max(1))
    det, _ = CascadePipeline(runners).verify(prep, image, K, [blob])
    assert det is blob


def _heat(peaks: dict, shape=(6, 8)):
    heat = np.full((1, *shape), -5.0, np.float32)
    for (i, j), v in peaks.items():
        heat[0, i, j] = v
    log2s = np.zeros((1, *shape), np.float32)
    log2s[0, 1, 2], log2s[0, 4, 6] = 1.0, -1.0
    off = np.zeros((1, 2, *shape), np.float32)
    off[0, :, 1, 2] = [0.25, -0.5]
    return heat, log2s, off


def test_peaks_are_local_maxima_highest_first():
    heat, log2s, off = _heat({(1, 2): 2.0, (1, 3): 1.5, (4, 6): 1.0})
    dets = decode_peaks(heat, log2s, off, 0.5, 5)
    # (1, 3) is next to the higher (1, 2): not a peak of its own
    assert [round(d.logit, 1) for d in dets[:2]] == [2.0, 1.0]
    # cell (i=1, j=2), offset (0.25, -0.5) cells, stride 8, image resized by 0.5
    u, v = 8 * (2 + 0.5 + 0.25) - 0.5, 8 * (1 + 0.5 - 0.5) - 0.5
    np.testing.assert_allclose(dets[0].center, [(u + 0.5) / 0.5 - 0.5, (v + 0.5) / 0.5 - 0.5])
    assert dets[0].scale == pytest.approx(2.0 / 0.5)
    assert dets[1].scale == pytest.approx(0.5 / 0.5)
    assert dets[0].score == pytest.approx(1 / (1 + np.exp(-2.0)))
    one = decode_detection(heat, log2s, off, 0.5)
    np.testing.assert_allclose(one.center, dets[0].center)
    assert len(decode_peaks(heat, log2s, off, 0.5, 1)) == 1


def test_detect_peaks_must_be_positive():
    with pytest.raises(ValueError, match="detect_peaks"):
        CascadeConfig(detect_peaks=0)


@needs_lmo
def test_cascade_estimator_takes_the_options():
    from service.datasets import bop
    from service.estimators import EstimatorOptions, build_estimator

    support = bop.prepare_task(LMO, 2, 5, 16, limit=1).support
    est = build_estimator("learned-cascade", support, EstimatorOptions(
        extra={"box_search": [], "detect_peaks": 1}))
    assert est.pipeline.cfg.box_search == () and est.pipeline.cfg.detect_peaks == 1
    est = build_estimator("learned-cascade", support, EstimatorOptions(
        extra={"box_search": [[0.1, 0.2], [0.05, 0.1]], "box_search_views": 2}))
    assert est.pipeline.cfg.box_search == ((0.1, 0.2), (0.05, 0.1))
    assert est.pipeline.cfg.box_search_views == 2
    with pytest.raises(ValueError, match="box_search"):
        build_estimator("learned-cascade", support, EstimatorOptions(extra={"box_search": [[0.1]]}))
