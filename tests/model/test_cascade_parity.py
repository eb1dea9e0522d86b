"""Export path and orchestration: ONNX stages equal torch, and the NumPy cascade runs the same
on both back ends (a freshly initialised model, `conftest.exported_model`, so this checks the
plumbing, not accuracy)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.export import stage_specs  # noqa: E402
from model_export.runners_torch import TorchRunners  # noqa: E402
from service import geometry as g  # noqa: E402
from service.cascade import CascadePipeline, PreparedSupport, prepare_support  # noqa: E402
from service.cascade.manifest import ManifestError, load_manifest  # noqa: E402
from service.cascade.onnx_runners import OnnxRunners  # noqa: E402

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
LMO = SHARED / "data" / "lmo"


def test_manifest_is_checked(exported_model, tmp_path):
    _, out = exported_model
    m = load_manifest(out)
    assert m.refiner_sizes == (8, 16, 32)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "manifest.json").write_text('{"format": "cas6d-onnx", "format_version": 99}')
    with pytest.raises(ManifestError, match="version 99"):
        load_manifest(bad)


def test_each_stage_matches_torch(exported_model):
    model, out = exported_model
    runners = OnnxRunners(load_manifest(out))
    torch.manual_seed(1)
    for name, (module, args, _, _, _) in stage_specs(model).items():
        session = runners.sessions[name]
        feeds = {i.name: a.numpy() for i, a in zip(session.get_inputs(), args, strict=True)}
        got = session.run(None, feeds)
        with torch.no_grad():
            want = module(*args)
        for a, b in zip(got, want, strict=True):
            scale = float(b.abs().max()) + 1e-6
            assert np.abs(a - b.numpy()).max() <= 1e-4 * scale, name


@pytest.mark.slow
@pytest.mark.skipif(not LMO.exists(), reason="needs ../shared/data/lmo")
def test_pipeline_onnx_equals_torch_on_real_images(exported_model, tmp_path):
    from service.datasets import bop
    from service.support import read_image

    model, out = exported_model
    task = bop.prepare_task(LMO, 2, 1, 16, limit=3)
    onnx_r, torch_r = OnnxRunners(load_manifest(out)), TorchRunners(model)
    prep_o = prepare_support(task.support, onnx_r)
    prep_t = prepare_support(task.support, torch_r)
    assert np.abs(prep_o.rot_f8 - prep_t.rot_f8).max() < 1e-3
    prep_o.save(tmp_path / "prep.npz")
    again = PreparedSupport.load(tmp_path / "prep.npz")
    np.testing.assert_array_equal(again.wide_crops, prep_o.wide_crops)
    for q in task.queries:
        image = read_image(q.image_path)
        ro = CascadePipeline(onnx_r).run(prep_o, image, q.K)
        rt = CascadePipeline(torch_r).run(prep_t, image, q.K)
        po, pt = ro["candidates"][0].pose, rt["candidates"][0].pose
        assert len(ro["candidates"][0].stage_poses) == 1 + len(onnx_r.refiner_sizes)
        assert np.degrees(g.rotation_angle(po[:, :3], pt[:, :3])) < 0.5
        assert np.linalg.norm(po[:, 3] - pt[:, 3]) < 0.005 * np.linalg.norm(pt[:, 3])
        assert set(ro["timing_ms"]) >= {"detector", "selector", "refiner", "total"}
