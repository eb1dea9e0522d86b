"""Best of K by agreement (`service.cascade.ranking`): hand-computed kernel scores, the
selector weighting, and the pipeline putting the agreed-on candidate first."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from service.cascade import CascadeConfig, CascadePipeline
from service.cascade.pipeline import Candidate, Detection, Selection
from service.cascade.ranking import consensus_order, consensus_scores, pairwise_rotation_deg
from service.geometry import rotation_angle
from service.geometry.rotations import axis_angle_to_matrix
from tests.shared_data import LMO, needs_lmo


def rz(deg: float) -> np.ndarray:
    return axis_angle_to_matrix(np.array([0.0, 0.0, math.radians(deg)]))


def test_pairwise_angles_match_the_geometry():
    rng = np.random.default_rng(0)
    R = np.stack([axis_angle_to_matrix(rng.normal(size=3)) for _ in range(5)])
    d = pairwise_rotation_deg(R)
    for i in range(5):
        for j in range(5):
            assert d[i, j] == pytest.approx(math.degrees(rotation_angle(R[i], R[j])), abs=1e-6)
    assert pairwise_rotation_deg(np.stack([rz(0), rz(40)]))[0, 1] == pytest.approx(40.0)


def test_scores_by_hand():
    # two candidates one kernel width apart, equal logits: 0.5 * 1 + 0.5 * e^-1 each
    s = consensus_scores(np.stack([rz(0), rz(30)]), [0.0, 0.0], 30.0)
    assert s == pytest.approx([0.5 + 0.5 / math.e] * 2)
    # selector probabilities 0.75 / 0.25 weight the kernel
    s = consensus_scores(np.stack([rz(0), rz(30)]), [math.log(3.0), 0.0], 30.0)
    assert s == pytest.approx([0.75 + 0.25 / math.e, 0.75 / math.e + 0.25])


def test_the_lone_candidate_goes_last_even_when_the_selector_liked_it_most():
    R = np.stack([rz(90), rz(0), rz(8)])
    order = consensus_order(R, [0.3, 0.2, 0.0], 30.0)
    assert list(order) == [1, 2, 0]
    # ties keep the order given
    assert list(consensus_order(np.stack([rz(0), rz(0)]), [0.0, 0.0], 30.0)) == [0, 1]
    # without selector logits for every candidate (external priors) the order is kept
    assert list(consensus_order(R, [float("nan")] * 3, 30.0)) == [0, 1, 2]
    assert list(consensus_order(R, [0.3, float("nan"), 0.0], 30.0)) == [0, 1, 2]


def test_a_confident_selector_still_wins_against_weak_agreement():
    # the first view has 20x the others' probability; the other two agree only loosely
    R = np.stack([rz(90), rz(0), rz(45)])
    assert consensus_order(R, [3.0, 0.0, 0.0], 30.0)[0] == 0


class _SelectorOnly:
    """Stand-in for the pipeline's learned front end: K fixed candidates with logits."""

    def __init__(self, rotations, logits, view_scores=None):
        self.rotations, self.logits = rotations, logits
        self.view_scores = view_scores or [float("nan")] * len(logits)

    def __call__(self, prep, image, K, det, top_k, selected=None):
        return [Candidate(i, 0.0, lg, np.hstack([r, [[0.0], [0.0], [5.0]]]), [], view_score=vs)
                for i, (r, lg, vs) in enumerate(zip(self.rotations, self.logits,
                                                    self.view_scores, strict=True))]


def _front_end_only(monkeypatch, cfg: CascadeConfig, select) -> CascadePipeline:
    """A pipeline whose detector, check and search pass one box through and whose selector
    is `select` (no networks)."""
    pipe = CascadePipeline(SimpleNamespace(refiner_sizes=()), cfg)
    monkeypatch.setattr(pipe, "detect", lambda *a: [Detection(np.zeros(2), 1.0, 1.0)])
    monkeypatch.setattr(pipe, "verify",
                        lambda prep, image, K, dets: (dets[0], Selection(None, None, None)))
    monkeypatch.setattr(pipe, "search_box", lambda prep, image, K, det, lg: det)
    monkeypatch.setattr(pipe, "select", select)
    return pipe


def test_pipeline_puts_the_agreed_pose_first(monkeypatch):
    # the selector liked the lone 90° candidate a little more; the middle of the three that
    # agree (4°) is the mode
    for rank, first in (("consensus", 4.0), ("initial", 90.0)):
        pipe = _front_end_only(monkeypatch, CascadeConfig(rank=rank),
                               _SelectorOnly([rz(90), rz(0), rz(4), rz(8)], [0.4, 0.2, 0.1, 0.0]))
        best = pipe.run(None, None, None, stages=0)["candidates"][0].pose
        assert math.degrees(rotation_angle(best[:, :3], rz(0))) == pytest.approx(first)


def test_pipeline_keeps_the_order_of_external_priors():
    poses = np.stack([np.hstack([r, [[0.0], [0.0], [5.0]]])
                      for r in (rz(90), rz(0), rz(4), rz(8))])
    pipe = CascadePipeline(SimpleNamespace(refiner_sizes=()), CascadeConfig())
    best = pipe.run(None, None, None, stages=0, prior_pose=poses)["candidates"][0].pose
    assert math.degrees(rotation_angle(best[:, :3], rz(0))) == pytest.approx(90.0)


@pytest.mark.parametrize("kw", [{"rank": "vote"}, {"rank": "confidence"},
                                {"rank": "appearance"}, {"consensus_deg": 0.0},
                                {"consensus_deg": float("nan")}])
def test_bad_rank_options_are_refused(kw):
    with pytest.raises(ValueError, match=next(iter(kw))):
        CascadeConfig(**kw)


@needs_lmo
def test_cascade_estimator_takes_the_rank_options():
    from service.datasets import bop
    from service.estimators import EstimatorOptions, OptionsError, build_estimator

    support = bop.prepare_task(LMO, 2, 5, 16, limit=1).support
    est = build_estimator("learned-cascade", support, EstimatorOptions(
        extra={"rank": "initial", "consensus_deg": 20, "trunk_weight": 1.5}))
    assert est.pipeline.cfg.rank == "initial" and est.pipeline.cfg.consensus_deg == 20.0
    assert est.pipeline.cfg.trunk_weight == 1.5
    # options measured and not adopted are gone: refused by name, before any work
    for gone in ("consensus_weights", "evidence_trunk_weight", "appearance_views",
                 "grey_surroundings", "grey_box_scale", "depth_calibration_views",
                 "fixed_depth_stages"):
        with pytest.raises(OptionsError, match=f"option '{gone}': unknown option"):
            build_estimator("learned-cascade", support, EstimatorOptions(extra={gone: 1}))
