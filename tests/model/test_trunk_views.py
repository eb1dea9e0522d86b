"""The frozen trunk's stride-16 map as a feature-stage output (`FeatureConfig.trunk16`,
`export --trunk16`): it is the trunk's own tap, named t16 last, equal in ONNX, and kept per
object for the pipeline's view ranking (`service.cascade.retrieval`)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.export import stage_specs, with_trunk16  # noqa: E402
from model_export.nets import Cas6D  # noqa: E402
from model_export.nets.config import PROFILES  # noqa: E402

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
LMO = SHARED / "data" / "lmo"


def _model(retrieval: bool = False) -> Cas6D:
    torch.manual_seed(0)
    cpu = PROFILES["cpu"]
    return Cas6D(replace(cpu, feature=replace(cpu.feature, retrieval=retrieval)),
                 pretrained=False).eval()


def test_trunk16_adds_the_trunk_tap_last_and_no_weights():
    model = _model(retrieval=True)
    keys = set(model.state_dict())
    x = torch.rand(2, 3, 128, 128) * 255
    with torch.no_grad():
        before = model.features(x)
        with_trunk16(model)
        after = model.features(x)
        tap = model.features.trunk_taps(x)[16]
    assert model.features.output_names == ("f8", "f4", "f2", "s8", "t16")
    assert model.cfg.feature.trunk16 and set(model.state_dict()) == keys
    assert len(before) == 4 and len(after) == 5
    for a, b in zip(before, after[:4], strict=True):
        torch.testing.assert_close(a, b)
    assert tuple(after[4].shape) == (2, 112, 8, 8)
    torch.testing.assert_close(after[4], tap)


def test_trunk16_survives_a_checkpoint(tmp_path):
    model = with_trunk16(_model())
    model.save(tmp_path / "m.pt", half=True)
    again, _ = Cas6D.load(tmp_path / "m.pt")
    assert again.cfg.feature.trunk16
    assert again.features.output_names == ("f8", "f4", "f2", "t16")


def test_onnx_features_give_the_same_t16(tmp_path):
    import onnxruntime as ort

    from model_export.export import export_stage

    model = with_trunk16(_model())
    spec = stage_specs(model)["features"]
    export_stage("features", *spec, tmp_path)
    sess = ort.InferenceSession(str(tmp_path / "features.onnx"),
                                providers=["CPUExecutionProvider"])
    assert [o.name for o in sess.get_outputs()] == ["f8", "f4", "f2", "t16"]
    x = np.random.default_rng(0).uniform(0, 255, (3, 3, 128, 160)).astype(np.float32)
    got = sess.run(None, {"image": x})
    with torch.no_grad():
        want = model.features(torch.from_numpy(x))
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w.numpy(), atol=1e-3)


@pytest.mark.skipif(not LMO.exists(), reason="needs ../shared/data/lmo")
def test_prepared_support_keeps_t16_and_the_pipeline_fuses_it(tmp_path):
    """Every rotated view's t16 is kept (float16, through a save and load); the pipeline's
    view scores on a query crop are the selector's fused with that crop's trunk cosine."""
    from model_export.runners_torch import TorchRunners
    from service.cascade import CascadeConfig, CascadePipeline, PreparedSupport, prepare_support
    from service.cascade.retrieval import feature_cosine, fused_view_scores, unit_channels
    from service.datasets import bop

    runners = TorchRunners(with_trunk16(_model()))
    task = bop.prepare_task(LMO, 2, 1, 16, limit=1)
    prep = prepare_support(task.support, runners)
    n, r = prep.rot_f8.shape[:2]
    assert prep.rot_t16.shape == (n, r, 112, 8, 8) and prep.rot_t16.dtype == np.float16
    assert prep.rot_s8.size == 0
    np.testing.assert_array_equal(prep.unit_t16, unit_channels(prep.rot_t16, 2))
    prep.save(tmp_path / "prep.npz")
    np.testing.assert_array_equal(PreparedSupport.load(tmp_path / "prep.npz").rot_t16,
                                  prep.rot_t16)
    q = task.queries[0]
    image = q.read_image()
    box = (np.array([320.0, 240.0]), 1.0)
    for weight in (0.0, 1.5):
        pipe = CascadePipeline(runners, CascadeConfig(trunk_weight=weight))
        maps = pipe.crop_features(image, q.K, [box])
        sel = pipe.selector_logits(prep, maps)
        want = sel.logits.max(1) if weight == 0 else fused_view_scores(
            sel.logits, feature_cosine(maps["t16"][0], prep.rot_t16), weight)
        np.testing.assert_allclose(sel.view_score, want, atol=1e-6)
