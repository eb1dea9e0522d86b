"""The differentiable pose update used in training equals the service's NumPy one."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.nets.losses import apply_residual, axis_angle_to_matrix, bin_targets, point_loss  # noqa: E402
from service import geometry as g  # noqa: E402
from service.geometry.cascade import pose_update  # noqa: E402


def test_apply_residual_matches_numpy():
    rng = np.random.default_rng(0)
    poses, res, Ks, expected = [], [], [], []
    for _ in range(16):
        K = g.crop_intrinsics(rng.uniform(200, 800))
        pose = g.make_pose(g.random_rotation(rng), [0, 0, rng.uniform(3, 10)])
        r = np.concatenate(
            [rng.normal(0, 0.3, 3), rng.uniform(-0.3, 0.3, 2), rng.uniform(-0.4, 0.4, 1)]
        )
        poses.append(pose), res.append(r), Ks.append(K), expected.append(pose_update(pose, r, K))
    out = apply_residual(
        torch.tensor(np.stack(poses)), torch.tensor(np.stack(res)), torch.tensor(np.stack(Ks))
    )
    np.testing.assert_allclose(out.numpy(), np.stack(expected), atol=1e-9)


def test_axis_angle_near_zero_and_gradients():
    v = torch.tensor(
        [[0.0, 0.0, 0.0], [1e-8, 0, 0], [0.3, -0.2, 0.1]], dtype=torch.float64, requires_grad=True
    )
    R = axis_angle_to_matrix(v)
    np.testing.assert_allclose(
        R[2].detach().numpy(), g.axis_angle_to_matrix([0.3, -0.2, 0.1]), atol=1e-12
    )
    R.sum().backward()
    assert torch.isfinite(v.grad).all()


def test_point_loss_and_bins():
    pose = torch.tensor(g.make_pose(np.eye(3), [0, 0, 5.0]))[None]
    moved = pose.clone()
    moved[0, 0, 3] += 0.5
    pts = torch.randn(100, 3, dtype=torch.float64)
    assert point_loss(moved, pose, pts).item() == pytest.approx(0.5)
    centres = torch.linspace(-1, 1, 5)[None].expand(6, 5)
    idx = bin_targets(torch.tensor([[0.1, 0.6, -1.0, 2.0, -0.3, 0.0]]), centres)
    assert idx.tolist() == [[2, 3, 0, 4, 1, 2]]


def test_fresh_perturbation_stays_inside_the_stage_range():
    """Stage-2/3 training starts: the residual back to the truth is inside that stage's range
    (so its bins can express it) and is not trivially zero."""
    from model_export.nets.config import CPU
    from model_export.train.objectives import perturb_in_range
    from service.cascade.pipeline import stage_inputs

    rng = np.random.default_rng(3)
    K = g.crop_intrinsics(300.0)
    sup_K, sup_poses = K[None], g.make_pose(np.eye(3), [0, 0, 5.0])[None]
    for stage in (1, 2):
        ranges = np.asarray(CPU.refiner.ranges(stage))
        worst = np.zeros(6)
        for _ in range(50):
            gt = g.make_pose(g.random_rotation(rng), [*rng.uniform(-0.3, 0.3, 2), 5.0])
            start = perturb_in_range(gt, K, ranges, rng)
            target = stage_inputs(start, K, sup_K, sup_poses, 4, g.CROP_SIZE).target(gt)
            worst = np.maximum(worst, np.abs(target) / ranges)
        assert (worst < 1.0).all(), worst  # every component reachable by the stage's bins
        assert (worst > 0.5).all(), worst  # and the draws span the range


def test_disentangled_point_loss_isolates_each_component():
    """Zero at the truth; with one component wrong it equals the full point loss, so each
    output is judged by its own effect on the cube."""
    from model_export.train.objectives import disentangled_point_loss

    rng = np.random.default_rng(5)
    K = torch.tensor(np.stack([g.crop_intrinsics(300.0)] * 4))
    pose = torch.tensor(np.stack([g.make_pose(g.random_rotation(rng), [0, 0, 5.0])
                                  for _ in range(4)]))
    target = torch.tensor(rng.uniform(-0.2, 0.2, (4, 6)))
    truth = apply_residual(pose, target, K)
    pts = torch.tensor(rng.uniform(-1, 1, (27, 3)))
    zero = disentangled_point_loss(pose, target, target, K, truth, pts)
    assert float(zero) < 1e-9
    for lo, hi in ((0, 3), (3, 5), (5, 6)):
        wrong = target.clone()
        wrong[:, lo:hi] += 0.1
        full = point_loss(apply_residual(pose, wrong, K), truth, pts)
        split = disentangled_point_loss(pose, wrong, target, K, truth, pts)
        assert float(full) > 1e-3
        assert float(split) == pytest.approx(float(full), rel=1e-9)
        # a component weight scales only that component's term
        weights = [2.0 if (lo, hi) == (0, 3) else 1.0 for lo, hi in ((0, 3), (3, 5), (5, 6))]
        weighted = disentangled_point_loss(pose, wrong, target, K, truth, pts, tuple(weights))
        expect = 2.0 * float(full) if (lo, hi) == (0, 3) else float(full)
        assert float(weighted) == pytest.approx(expect, rel=1e-9)
