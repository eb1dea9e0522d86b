"""The selector's own stride-8 path (`FeatureConfig.retrieval`): it starts as a copy of the f8
path, trains alone under `--freeze fpn`, exports as the feature stage's fourth output, and is
what the pipeline's selector reads, while the detector and refiner keep reading f8."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.nets import Cas6D  # noqa: E402
from model_export.nets.config import PROFILES  # noqa: E402

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
LMO = SHARED / "data" / "lmo"


def _retrieval_model(seed: int = 0, pretrained: bool = False) -> Cas6D:
    torch.manual_seed(seed)
    cpu = PROFILES["cpu"]
    return Cas6D(replace(cpu, feature=replace(cpu.feature, retrieval=True)), pretrained)


def test_copied_path_gives_f8_and_a_moved_one_does_not():
    model = _retrieval_model().eval()
    x = torch.rand(2, 3, 128, 128) * 255
    model.features.init_retrieval_from_fpn()
    with torch.no_grad():
        f8, f4, f2, s8 = model.features(x)
        assert torch.equal(s8, f8) and f4.shape[1:] == (32, 32, 32)
        model.features.ret.lat16.bias.add_(0.5)
        f8b, *_, s8b = model.features(x)
    assert torch.equal(f8b, f8) and not torch.allclose(s8b, f8)
    without = Cas6D(PROFILES["cpu"], pretrained=False).eval()
    with torch.no_grad():
        assert len(without.features(x)) == 3


def test_freeze_fpn_trains_only_the_retrieval_path_and_the_selector(tmp_path):
    from model_export.train.loop import main

    out = tmp_path / "run"
    main(["--out", str(out), "--modules", "selector", "--batch", "selector=2", "--steps", "2",
          "--log-every", "1", "--val-every", "100", "--val-batches", "1", "--lr", "1e-2",
          "--freeze", "fpn,detector,refiner", "--retrieval-head", "--threads", "1"])
    torch.manual_seed(0)  # the loop seeds before building the model: the same initial weights
    init = _retrieval_model(0, pretrained=True).state_dict()
    trained, ckpt = Cas6D.load(out / "model.pt")
    assert trained.cfg.feature.retrieval and ckpt["provenance"]["retrieval_head"]
    moved = {k for k, v in trained.state_dict().items()
             if v.is_floating_point() and not torch.equal(v, init[k])}
    assert any(k.startswith("features.ret.") for k in moved)
    assert moved and all(k.startswith(("features.ret.", "selector.")) for k in moved), \
        sorted(moved)[:5]


def test_selector_training_reads_the_retrieval_maps():
    """The objective's support maps are the retrieval path's (with gradient, from cached trunk
    taps), not the shared f8."""
    from model_export.train.objectives import _support_f8

    model = _retrieval_model(3)
    with torch.no_grad():
        model.features.ret.out8[0].weight.mul_(-1.0)
    for p in model.features.fpn_parameters():
        p.requires_grad_(False)
    sup = np.random.default_rng(0).integers(0, 255, (2, 3, 128, 128, 3), dtype=np.uint8)
    got = _support_f8(model, sup, selector=True)
    assert got.requires_grad
    x = torch.from_numpy(sup.reshape(-1, 128, 128, 3).transpose(0, 3, 1, 2).copy()).float()
    with torch.no_grad():
        f8, *_, s8 = model.features(x)
    torch.testing.assert_close(got.detach(), s8)
    assert not torch.allclose(got.detach(), f8)
    assert not _support_f8(model, sup).requires_grad  # f8 with the FPN frozen: cached


@pytest.mark.skipif(not LMO.exists(), reason="needs ../shared/data/lmo")
def test_exported_retrieval_maps_reach_the_selector(exported_model, tmp_path):
    """ONNX features give s8 as a fourth output equal to torch's; the prepared support keeps
    the s8 of every rotated view (and through a save and load); the pipeline's selector
    compares the query crop's s8 with them, the detector's kernels stay f8."""
    from model_export.runners_torch import TorchRunners
    from service.cascade import CascadePipeline, PreparedSupport, prepare_support
    from service.cascade.manifest import load_manifest
    from service.cascade.onnx_runners import OnnxRunners
    from service.datasets import bop

    model, out = exported_model  # the retrieval path on, and moved away from f8
    onnx_r, torch_r = OnnxRunners(load_manifest(out)), TorchRunners(model)
    task = bop.prepare_task(LMO, 2, 1, 16, limit=1)
    prep = prepare_support(task.support, onnx_r)
    assert prep.rot_s8.shape == prep.rot_f8.shape
    assert prep.selector_f8 is prep.rot_s8
    assert np.abs(prep.rot_s8 - prep.rot_f8).max() > 1e-2
    prep.save(tmp_path / "prep.npz")
    np.testing.assert_array_equal(PreparedSupport.load(tmp_path / "prep.npz").rot_s8,
                                  prep.rot_s8)

    q = task.queries[0]
    pipe = CascadePipeline(onnx_r)
    image = q.read_image()
    centre, scale = np.array([320.0, 240.0]), 1.0
    crop_maps = pipe.crop_features(image, q.K, [(centre, scale)])
    crop = pipe._crop(image, q.K, centre, scale)
    maps = torch_r.features(crop.transpose(2, 0, 1)[None].astype(np.float32))
    assert np.abs(crop_maps["s8"] - maps[3]).max() < 1e-3
    logits = pipe.selector_logits(prep, crop_maps).logits
    want, _ = torch_r.select(maps[3], prep.rot_s8[None], prep.view_dirs[None])
    np.testing.assert_allclose(logits, want[0], atol=1e-3)
    kernels = pipe.detector_kernels(prep)
    upright = int(np.argmin(np.abs(prep.rotations)))
    np.testing.assert_array_equal(kernels, prep.rot_f8[prep.order[:len(kernels)], upright])
