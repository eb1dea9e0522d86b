"""The shipped model: `service/models` (ONNX) against the committed torch weights it was
exported from, stage by stage on the real inputs of LM-O queries, and end to end on 4 LM-O
queries (design card: ONNX pose within 0.5° and 0.5 % of the camera distance of torch)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.estimator_torch import DEFAULT_CHECKPOINT  # noqa: E402
from model_export.nets import Cas6D  # noqa: E402
from model_export.runners_torch import TorchRunners  # noqa: E402
from service import geometry as g  # noqa: E402
from service.cascade import CascadePipeline, prepare_support  # noqa: E402
from service.cascade.manifest import load_manifest  # noqa: E402
from service.cascade.onnx_runners import OnnxRunners  # noqa: E402
from service.estimators.learned_cascade import MODEL_DIR  # noqa: E402
from tests.shared_data import LMO  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.skipif(not LMO.exists(), reason="needs LM-O")]

# queries of objects 1, 5, 12 (16-shot supports)
QUERIES = {1: 1, 5: 2, 12: 1}  # the learned estimator is not the default: a short parity check


class Recording:
    """Runners wrapper that keeps every call's inputs, to replay them on the other back end."""

    def __init__(self, inner):
        self.inner, self.calls = inner, []
        self.refiner_sizes = inner.refiner_sizes
        self.refiner_match = inner.refiner_match
        self.detector_colour = inner.detector_colour
        self.feature_outputs = inner.feature_outputs

    def __getattr__(self, name):
        fn = getattr(self.inner, name)

        def call(*args):
            self.calls.append((name, args))
            return fn(*args)

        return call


@pytest.fixture(scope="module")
def backends():
    model, _ = Cas6D.load(DEFAULT_CHECKPOINT)
    manifest = load_manifest(MODEL_DIR)  # checks format and every file's sha256
    assert manifest.refiner_sizes == tuple(model.cfg.refiner.volume_sizes)
    return OnnxRunners(manifest), TorchRunners(model)


@pytest.fixture(scope="module")
def tasks():
    from service.datasets import bop

    return {o: bop.prepare_task(LMO, 2, o, 16, limit=n) for o, n in QUERIES.items()}


def test_manifest_records_training(backends):
    m = backends[0].manifest
    prov = m.data["provenance"]
    assert prov["steps"] > 0 and "synthetic" in prov["data"]
    assert prov["commit"]


def test_each_stage_matches_torch_on_real_inputs(backends, tasks):
    from service.support import read_image

    onnx_r, torch_r = backends
    task = tasks[5]
    rec = Recording(torch_r)
    prep = prepare_support(task.support, rec)
    CascadePipeline(rec).run(prep, read_image(task.queries[0].image_path), task.queries[0].K)
    seen = set()
    for name, args in rec.calls:
        key = (name, args[0]) if name == "refine" else name
        if key in seen:
            continue
        seen.add(key)
        want = getattr(torch_r, name)(*args)
        got = getattr(onnx_r, name)(*args)
        for a, b in zip(got, want, strict=True):
            scale = float(np.abs(b).max()) + 1e-6
            assert np.abs(a - b).max() <= 2e-4 * scale, key
    assert {"features", "detect", "select", ("refine", 0), ("refine", 1), ("refine", 2)} <= seen


def test_pipeline_onnx_equals_torch_on_4_queries(backends, tasks):
    from service.support import read_image

    onnx_r, torch_r = backends
    n = 0
    for task in tasks.values():
        prep_o = prepare_support(task.support, onnx_r)
        prep_t = prepare_support(task.support, torch_r)
        for q in task.queries:
            image = read_image(q.image_path)
            po = CascadePipeline(onnx_r).run(prep_o, image, q.K)["candidates"][0].pose
            pt = CascadePipeline(torch_r).run(prep_t, image, q.K)["candidates"][0].pose
            assert np.degrees(g.rotation_angle(po[:, :3], pt[:, :3])) < 0.5, q.image_id
            assert np.linalg.norm(po[:, 3] - pt[:, 3]) < 0.005 * np.linalg.norm(pt[:, 3])
            n += 1
    assert n == 4


def test_best_of_k_ranking_modes(backends, tasks):
    """rank="initial" keeps the selector's order; rank="consensus" (the default) orders by
    the agreement of the refined rotations; the same refined candidates either way."""
    from service.cascade import CascadeConfig
    from service.cascade.ranking import consensus_order
    from service.support import read_image

    onnx_r = backends[0]
    task = tasks[5]
    prep = prepare_support(task.support, onnx_r)
    image, K = read_image(task.queries[1].image_path), task.queries[1].K
    runs = {r: CascadePipeline(onnx_r, CascadeConfig(rank=r)).run(prep, image, K)["candidates"]
            for r in ("initial", "consensus")}
    assert CascadeConfig().rank == "consensus"
    logits = [c.select_logit for c in runs["initial"]]
    assert logits == sorted(logits, reverse=True) and len(logits) == 3
    order = consensus_order(np.stack([c.pose[:, :3] for c in runs["initial"]]), logits, 30.0)
    assert [c.view for c in runs["consensus"]] == [runs["initial"][i].view for i in order]
    key = lambda c: c.view  # noqa: E731
    for other in ("consensus",):
        for a, b in zip(sorted(runs["initial"], key=key), sorted(runs[other], key=key),
                        strict=True):
            np.testing.assert_allclose(a.pose, b.pose, atol=1e-9)
