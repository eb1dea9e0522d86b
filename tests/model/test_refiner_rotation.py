"""The shipped refiner turns poses the right way: on held-out synthetic objects, the true
pose turned about each camera axis is turned back by stage 1, in sign and in a good part of
the amount.  (`cpu-2`, before rotation matching, answered every such turn with the same
~2°: this test is what it failed.)"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.estimator_torch import DEFAULT_CHECKPOINT  # noqa: E402
from model_export.nets import Cas6D  # noqa: E402
from model_export.train.data import torch_loader  # noqa: E402
from model_export.train.objectives import _chw  # noqa: E402
from service.cascade.config import refiner_matching  # noqa: E402
from service.cascade.pipeline import stack_grids, stage_inputs  # noqa: E402
from service.geometry import CROP_SIZE  # noqa: E402
from service.geometry.cascade import pose_update, stage_camera  # noqa: E402

pytestmark = pytest.mark.slow
TURN = 0.25  # radians (14°), inside stage 1's ±30°
AGREE, GAIN = 0.75, 0.3  # share turned the right way; mean correction / turn


def _turned(pose_gt, K, axis, angle):
    cam = stage_camera(K, pose_gt, CROP_SIZE)
    r = np.zeros(6)
    r[axis] = angle
    return cam.pose_from_crop(pose_update(cam.pose_to_crop(pose_gt), r, cam.K))


def test_stage_one_turns_rotation_back():
    torch.set_num_threads(2)
    model, _ = Cas6D.load(DEFAULT_CHECKPOINT)
    model.eval()
    stage = model.refiner.stages[0]
    match = refiner_matching(asdict(model.cfg.refiner))[0]
    b = next(iter(torch_loader("refiner", 999, 8, 0, split="val")))
    n = len(b["query"])
    supports = b["supports"].reshape(-1, *b["supports"].shape[2:])
    with torch.no_grad():
        maps = model.features(torch.cat([_chw(b["query"]), _chw(supports)]))
    q_map, s_map = maps[0][:n], maps[0][n:].reshape(n, -1, *maps[0].shape[1:])
    pred, true = [], []
    for axis in range(3):
        for angle in (-TURN, TURN):
            inputs = [stage_inputs(_turned(b["pose_gt"][i], b["query_K"][i], axis, angle),
                                   b["query_K"][i], b["support_K"][i], b["support_poses"][i],
                                   stage.n, CROP_SIZE, match) for i in range(n)]
            with torch.no_grad():
                res = stage(q_map, s_map, *[torch.from_numpy(x) for x in stack_grids(inputs)])[0]
            pred.append(res[:, axis].numpy())
            true.append(np.array([x.target(b["pose_gt"][i])[axis] for i, x in enumerate(inputs)]))
    pred, true = np.concatenate(pred), np.concatenate(true)
    np.testing.assert_allclose(np.abs(true), TURN, rtol=1e-6)  # the target undoes the turn
    agree = np.mean(np.sign(pred) == np.sign(true))
    gain = float(np.mean(pred * np.sign(true))) / TURN
    print(f"sign agreement {agree:.2f}, mean gain {gain:.2f}")
    assert agree >= AGREE, agree
    assert gain >= GAIN, gain

