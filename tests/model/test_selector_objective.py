"""The selector's training objective (`model_export.train.objectives`): soft view targets by
hand, the soft loss against the one-hot one, and the view-error statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.train.objectives import selector_objective, soft_view_targets  # noqa: E402


def _batch(view_deg, target_view, target_rot=1, residual=0.0):
    cos = np.cos(np.radians(np.asarray(view_deg, float)))[None]
    return {"view_cos": cos.astype(np.float32), "target_view": np.array([target_view]),
            "target_rot": np.array([target_rot]),
            "target_residual": np.array([residual], np.float32)}


def test_soft_targets_by_hand():
    # views 0, 15 and 90 degrees from the query: weights 1, e^-1, e^-36
    cos = torch.from_numpy(np.cos(np.radians([[0.0, 15.0, 90.0]])).astype(np.float32))
    t = soft_view_targets(cos, 15.0)
    w = np.array([1.0, math.exp(-1.0), math.exp(-36.0)])
    assert t.numpy()[0] == pytest.approx(w / w.sum(), rel=1e-4, abs=1e-12)
    assert float(t.sum()) == pytest.approx(1.0)


def test_soft_loss_by_hand_and_its_statistics():
    b = _batch([0.0, 15.0, 90.0], target_view=0)
    logits = torch.zeros(1, 3, 3)
    logits[0, 1, 1] = 2.0  # the runner-up view, at the right rotation, scored highest
    residual = torch.zeros(1, 3, 3)
    loss, stats = selector_objective(logits, residual, b, soft_deg=15.0)
    views = torch.logsumexp(logits, 2)[0]
    t = soft_view_targets(torch.from_numpy(b["view_cos"]), 15.0)[0]
    view_ce = -(t * torch.log_softmax(views, 0)).sum()
    rot_ce = torch.nn.functional.cross_entropy(logits[0, 0][None], torch.tensor([1]))
    assert float(loss) == pytest.approx(float(view_ce + rot_ce), rel=1e-5)
    assert stats["top1"] == 0.0 and stats["top3"] == 1.0
    assert stats["view_err_deg"] == pytest.approx(15.0, abs=1e-3)
    assert stats["view_err_best_deg"] == pytest.approx(0.0, abs=0.1)


def test_the_near_miss_costs_less_under_soft_targets():
    """One-hot: choosing the view 15° away costs as much as choosing the far side; soft: the
    near miss costs clearly less."""
    b = _batch([0.0, 15.0, 90.0], target_view=0)
    near, far = torch.zeros(1, 3, 3), torch.zeros(1, 3, 3)
    near[0, 1, 1] = far[0, 2, 1] = 4.0
    res = torch.zeros(1, 3, 3)
    hard = [float(selector_objective(x, res, b)[0]) for x in (near, far)]
    soft = [float(selector_objective(x, res, b, soft_deg=15.0)[0]) for x in (near, far)]
    assert hard[0] == pytest.approx(hard[1])
    assert soft[0] < soft[1] - 0.5  # 3.35 against 4.14


def test_the_residual_term_and_the_default_loss():
    b = _batch([0.0, 40.0], target_view=0, target_rot=1, residual=0.1)
    logits = torch.zeros(1, 2, 3)
    residual = torch.zeros(1, 2, 3)
    residual[0, 0, 1] = 0.3  # 0.2 rad off the target residual
    loss, stats = selector_objective(logits, residual, b)
    assert float(loss) == pytest.approx(math.log(6.0) + 2.0 * 0.2, rel=1e-5)
    assert stats["res_err_deg"] == pytest.approx(math.degrees(0.2), rel=1e-4)
