"""One freshly initialised model exported to ONNX for the tests of the export path and the
NumPy orchestration (plumbing, not accuracy): exporting takes about a minute, so the
parity and retrieval-path tests share it."""

from __future__ import annotations

from dataclasses import replace

import pytest


@pytest.fixture(scope="session")
def exported_model(tmp_path_factory):
    """(torch model, export folder): the CPU profile with the selector's own stride-8 path
    (`FeatureConfig.retrieval`, so the feature stage has its fourth output), non-trivial
    GroupNorm affine parameters (a wrong layout in export would show) and a moved
    retrieval path (so its map differs from f8)."""
    torch = pytest.importorskip("torch")
    from model_export.export import export
    from model_export.nets import Cas6D
    from model_export.nets.config import PROFILES

    torch.manual_seed(0)
    cpu = PROFILES["cpu"]
    model = Cas6D(replace(cpu, feature=replace(cpu.feature, retrieval=True))).eval()
    with torch.no_grad():
        for mod in model.modules():
            if isinstance(mod, torch.nn.GroupNorm):
                mod.weight.uniform_(0.5, 1.5)
                mod.bias.uniform_(-0.2, 0.2)
        model.features.ret.lat8.bias.add_(0.3)
    out = tmp_path_factory.mktemp("models")
    export(model, out, provenance={"data": "random init (test)"})
    return model, out
