"""Translation matching (`RefinerConfig.match_translation`): the offset and scale bins
scored by comparing the query, read where each bin's moved pose would show the match cube,
with the supports.  Checked: ONNX equals torch, a warm start from a checkpoint without it
begins exactly where that checkpoint was, and the untrained scores already point a depth
error back on held-out synthetic samples (shipped features)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.export import export_stage, stage_specs  # noqa: E402
from model_export.nets import Cas6D  # noqa: E402
from model_export.nets.config import PROFILES  # noqa: E402

SHIPPED = "model_export/weights/cas6d-cpu.pt"


def _cfg():
    cpu = PROFILES["cpu"]
    return replace(cpu, refiner=replace(cpu.refiner, match_translation=True))


@pytest.fixture(scope="module")
def batch():
    from model_export.train.data import torch_loader

    return next(iter(torch_loader("refiner", 7, 8, 0, split="val")))


def test_onnx_stage_with_translation_matching_equals_torch(tmp_path):
    import onnxruntime as ort

    torch.manual_seed(0)
    model = Cas6D(_cfg(), pretrained=False).eval()
    stage = model.refiner.stages[0]
    with torch.no_grad():
        stage.shift.weight.uniform_(-1.0, 1.0)
    name, spec = "refiner_stage1", stage_specs(model)["refiner_stage1"]
    assert spec[2][-2:] == ["shift_query_grid", "shift_support_grid"]
    export_stage(name, *spec, tmp_path)
    sess = ort.InferenceSession(str(tmp_path / f"{name}.onnx"),
                                providers=["CPUExecutionProvider"])
    args = spec[1]
    got = sess.run(None, {i.name: a.numpy() for i, a in zip(sess.get_inputs(), args,
                                                             strict=True)})
    with torch.no_grad():
        want = stage(*args)
    for a, b in zip(got, want, strict=True):
        assert np.abs(a - b.numpy()).max() <= 1e-4 * (float(b.abs().max()) + 1e-6)


def test_warm_start_begins_where_the_checkpoint_was(batch):
    from model_export.train.loop import warm_start
    from model_export.train.objectives import refiner_loss

    base, _ = Cas6D.load(SHIPPED)
    model = Cas6D(_cfg())
    warm_start(model, SHIPPED)
    rec0, rec1 = [], []
    with torch.no_grad():
        refiner_loss(base.eval(), batch, rng=np.random.default_rng(1), record=rec0)
        refiner_loss(model.eval(), batch, rng=np.random.default_rng(1), record=rec1)
    for (s0, r0, _), (s1, r1, _) in zip(rec0, rec1, strict=True):
        assert s0 == s1
        np.testing.assert_array_equal(r0, r1)


def test_scale_scores_point_a_depth_error_back(batch):
    """With the shift layer reading the weighted cosine alone, the best scale bin of stage 1
    undoes a ±0.2 log2 depth move for most samples: the matching carries the cue."""
    from dataclasses import asdict

    from model_export.train.objectives import _chw, moved_pose
    from service.cascade.config import refiner_matching
    from service.cascade.pipeline import stack_grids, stage_inputs
    from service.geometry import CROP_SIZE

    model = Cas6D(_cfg())
    from model_export.train.loop import warm_start

    warm_start(model, SHIPPED)
    model.eval()
    stage = model.refiner.stages[0]
    with torch.no_grad():
        stage.shift.weight.zero_()
        stage.shift.weight[0, 1, 1] = 1.0
    match = refiner_matching(asdict(model.cfg.refiner))[0]
    n = len(batch["query"])
    sup = batch["supports"].reshape(-1, *batch["supports"].shape[2:])
    with torch.no_grad():
        maps = model.features(torch.cat([_chw(batch["query"]), _chw(sup)]))[0]
    q_map, s_map = maps[:n], maps[n:].reshape(n, -1, *maps.shape[1:])
    right = []
    for sigma in (-0.2, 0.2):
        inputs = [stage_inputs(moved_pose(batch["pose_gt"][i], batch["query_K"][i],
                                          np.r_[0, 0, 0, 0, 0, sigma]),
                               batch["query_K"][i], batch["support_K"][i],
                               batch["support_poses"][i], stage.n, CROP_SIZE, match)
                  for i in range(n)]
        grids = [torch.from_numpy(g) for g in stack_grids(inputs)]
        with torch.no_grad():
            logits = stage.shift_logits(*stage.match_features(q_map, s_map), *grids[4:])
        best = stage.centres[5][logits[:, 2].argmax(-1)].numpy()
        right += list(np.sign(best) == -np.sign(sigma))
    assert np.mean(right) >= 0.75, right
