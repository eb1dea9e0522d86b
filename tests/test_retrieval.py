"""View retrieval scores (`service.cascade.retrieval`) by hand, and their place in the
pipeline's ranking of the support views."""

from __future__ import annotations

import numpy as np
import pytest

from service.cascade.retrieval import (
    central_disk,
    feature_cosine,
    fused_view_scores,
    unit_channels,
    unit_cosine,
)


def test_feature_cosine_by_hand():
    """`feature_cosine`, the untrained baseline of the selector table: the mean
    cell-by-cell cosine over the central disk."""
    rng = np.random.default_rng(0)
    q = rng.normal(size=(4, 8, 8))
    sup = rng.normal(size=(3, 2, 4, 8, 8))
    sup[2, 1] = 3.0 * q  # the same features, scaled: cosine 1 in every cell
    sup[0, 0] = -q
    c = feature_cosine(q, sup)
    assert c.shape == (3, 2)
    assert c[2, 1] == pytest.approx(1.0, abs=1e-5) and c[0, 0] == pytest.approx(-1.0, abs=1e-5)
    assert np.unravel_index(np.argmax(c), c.shape) == (2, 1)
    # only the disk counts: a support equal to the query inside it scores 1 whatever lies outside
    yy, xx = np.mgrid[0:8, 0:8]
    outside = np.hypot((yy - 3.5) / 4, (xx - 3.5) / 4) > 0.8
    other = np.where(outside, rng.normal(size=(4, 8, 8)), q)
    assert feature_cosine(q, other[None, None])[0, 0] == pytest.approx(1.0, abs=1e-5)


def test_fused_view_scores_by_hand():
    """`fused_view_scores`: each view's best logit and best trunk cosine, standardised
    over the views, summed with the weight on the cosine."""
    logits = np.array([[0.0, 2.0], [1.0, 1.0], [4.0, -1.0]])  # best per view: 2, 1, 4
    cosine = np.array([[0.1, 0.9], [0.5, 0.2], [0.3, 0.3]])  # best per view: 0.9, 0.5, 0.3
    z = lambda x: (x - x.mean()) / x.std()  # noqa: E731
    want = z(np.array([2.0, 1.0, 4.0])) + 0.5 * z(np.array([0.9, 0.5, 0.3]))
    got = fused_view_scores(logits, cosine, 0.5)
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert int(np.argmax(fused_view_scores(logits, cosine, 0.0))) == 2  # the selector alone
    assert int(np.argmax(fused_view_scores(logits, cosine, 10.0))) == 0  # the cosine decides


def test_central_disk_by_hand():
    # 4 x 4 cells, radius 0.8 half-widths: the cell centres sit at ±0.25 and ±0.75 half-widths,
    # so the 4 inner cells (0.35) and the 8 edge-middle ones (0.79) are in, the corners out
    disk = central_disk(4, 4)
    assert disk.sum() == 12 and not disk[0, 0] and disk[1, 1] and disk[0, 1]


class _FixedSelector:
    """select: fixed logits (N,R) whatever the crop; the feature stage exports t16."""

    refiner_sizes, refiner_match, detector_colour = (), (), False
    feature_outputs = ("f8", "f4", "f2", "t16")

    def __init__(self, logits):
        self.logits = np.asarray(logits, np.float32)

    def select(self, query_f8, support_f8, view_dirs):
        n = support_f8.shape[1]
        assert query_f8.shape[0] == 1 and view_dirs.shape[1] == n
        lg = self.logits[:n][None]
        return lg, np.zeros_like(lg)


def _prep(n: int, t16: np.ndarray):
    from types import SimpleNamespace

    K = np.array([[200.0, 0, 63.5], [0, 200.0, 63.5], [0, 0, 1]])
    pose = np.hstack([np.eye(3), [[0.0], [0.0], [3.0]]])
    return SimpleNamespace(selector_f8=np.zeros((n, 2, 1, 16, 16), np.float32), rot_t16=t16,
                           unit_t16=unit_channels(t16, 2) if t16.size else t16,
                           view_dirs=np.tile([0.0, 0.0, 1.0], (n, 1)).astype(np.float32),
                           rotations=np.radians([0.0, 45.0]), crop_pose=np.stack([pose] * n),
                           crop_K=np.stack([K] * n))


def test_the_pipeline_ranks_views_by_the_fused_score():
    """The selector likes view 2 best; the trunk's map of the query crop equals view 0's (at
    its second rotation).  Weight 0 or no trunk map: the selector's order; a large weight:
    the trunk's view first; between, `fused_view_scores` itself."""
    from service.cascade import CascadeConfig, CascadePipeline
    from service.cascade.pipeline import Detection

    rng = np.random.default_rng(1)
    logits = np.array([[0.5, 1.0], [0.2, 0.1], [3.0, 2.0], [0.0, -1.0]])
    t16 = rng.normal(size=(4, 2, 6, 8, 8)).astype(np.float16)
    crop = {"f8": np.zeros((1, 1, 16, 16), np.float32),
            "t16": t16[0, 1][None].astype(np.float32)}
    prep = _prep(4, t16)
    runners = _FixedSelector(logits)

    def order(cfg, crop=crop, prep=prep):
        pipe = CascadePipeline(runners, cfg)
        sel = pipe.selector_logits(prep, crop)
        np.testing.assert_array_equal(sel.logits, logits.astype(np.float32))
        det = Detection(np.array([320.0, 240.0]), 1.0, 1.0)
        K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
        cands = pipe.select(prep, np.zeros((480, 640, 3), np.uint8), K, det, 4, sel)
        best = [logits[c.view].max() for c in cands]  # consensus weights: the raw logits
        assert [c.select_logit for c in cands] == pytest.approx(best)
        return sel.view_score, [c.view for c in cands]

    score, views = order(CascadeConfig(trunk_weight=0.0))
    np.testing.assert_array_equal(score, logits.max(1).astype(np.float32))
    assert views == [2, 0, 1, 3]
    assert order(CascadeConfig(), crop={"f8": crop["f8"]})[1] == [2, 0, 1, 3]  # no t16 output
    assert order(CascadeConfig(), prep=_prep(4, np.zeros(0)))[1] == [2, 0, 1, 3]  # none kept
    assert order(CascadeConfig(trunk_weight=20.0))[1][0] == 0
    score, views = order(CascadeConfig(trunk_weight=1.0))
    want = fused_view_scores(logits, feature_cosine(crop["t16"][0], t16), 1.0)
    np.testing.assert_allclose(score, want, atol=1e-5)
    assert views == list(np.argsort(-want, kind="stable"))
    # against a subset of the views (the box search) the score is the selector's alone
    sub = CascadePipeline(runners, CascadeConfig(trunk_weight=20.0)).selector_logits(
        prep, crop, np.array([1, 3]))
    np.testing.assert_array_equal(sub.view_score, sub.logits.max(1))
    assert sub.view_score.shape == (2,)


def test_unit_cosine_is_feature_cosine_of_scaled_maps():
    rng = np.random.default_rng(2)
    q, sup = rng.normal(size=(5, 8, 8)), rng.normal(size=(3, 2, 5, 8, 8))
    np.testing.assert_array_equal(unit_cosine(unit_channels(q, 0), unit_channels(sup, 2)),
                                  feature_cosine(q, sup))


@pytest.mark.parametrize("bad", [-0.5, float("nan")])
def test_bad_trunk_weight_is_refused(bad):
    from service.cascade import CascadeConfig

    with pytest.raises(ValueError, match="trunk_weight"):
        CascadeConfig(trunk_weight=bad)


def test_crop_evidence_by_hand():
    """`crop_evidence`: the log-sum-exp of the selector's logits; against a subset of the
    views (the box search) the trunk's cosine is not computed, whatever its weight."""
    from service.cascade import CascadeConfig, CascadePipeline
    from service.cascade.pipeline import crop_evidence

    rng = np.random.default_rng(3)
    logits = np.array([[0.5, 1.0], [0.2, 0.1], [3.0, 2.0]])
    t16 = rng.normal(size=(3, 2, 6, 8, 8)).astype(np.float16)
    crop = {"f8": np.zeros((1, 1, 16, 16), np.float32),
            "t16": t16[1, 0][None].astype(np.float32)}
    prep, runners, views = _prep(3, t16), _FixedSelector(logits), np.array([0, 1])
    lse = float(np.log(np.exp(logits[:2]).sum()))
    pipe = CascadePipeline(runners, CascadeConfig(trunk_weight=20.0))
    sub = pipe.selector_logits(prep, crop, views)
    assert crop_evidence(sub) == pytest.approx(lse, abs=1e-6)
    np.testing.assert_allclose(sub.view_score, logits[:2].max(1), rtol=1e-6)


class _BrightSpotFeatures(_FixedSelector):
    """The trunk map of a crop is support view 0's (rotation 0) mixed with noise, the more of
    view 0's the brighter the crop: the evidence peaks on crops over the image's bright spot."""

    def __init__(self, logits, target, noise):
        super().__init__(logits)
        self.target, self.noise = target, noise

    def features(self, chw):
        a = chw.reshape(len(chw), -1).mean(1) / 255.0
        t16 = a[:, None, None, None] * self.target + (1 - a[:, None, None, None]) * self.noise
        n = len(chw)
        return (np.zeros((n, 1, 16, 16), np.float32), np.zeros((n, 1, 32, 32), np.float32),
                np.zeros((n, 1, 64, 64), np.float32), t16.astype(np.float32))


def test_box_search_reads_the_selector_not_the_trunk():
    """With the selector's logits the same for every crop, the crops' trunk maps (here the
    more like a support view's the nearer the bright spot) do not move the box: nothing the
    search reads tells the crops apart, and the box is the first round's first tie."""
    from service.cascade import CascadeConfig, CascadePipeline
    from service.cascade.pipeline import Detection

    rng = np.random.default_rng(4)
    t16 = rng.normal(size=(3, 2, 6, 8, 8)).astype(np.float16)
    runners = _BrightSpotFeatures(np.zeros((3, 2)), t16[0, 0].astype(np.float32),
                                  rng.normal(size=(6, 8, 8)).astype(np.float32))
    image = np.zeros((480, 640, 3), np.uint8)
    image[200:280, 380:460] = 255  # the bright spot, centred at (419.5, 239.5)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    det = Detection(np.array([390.0, 240.0]), 0.8, 0.9)
    cfg = CascadeConfig(box_search=((0.08, 0.15),), box_search_views=2, trunk_weight=5.0)
    tied = CascadePipeline(runners, cfg).search_box(_prep(3, t16), image, K, det,
                                                    np.array([3.0, 2.0, 1.0]))
    diam = det.scale * 0.95 * 128
    np.testing.assert_allclose(tied.center, det.center - 0.08 * diam, atol=1e-9)
