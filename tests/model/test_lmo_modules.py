"""The shipped detector and selector on real LM-O photos (evaluation data, never trained on).

Detector: the heat-map peak must fall within one stride-8 cell of the true object centre
for most queries: on these 30 queries `cpu-4` scores 0 / 100 / 100 % (mean 67 %), and
`cpu-3`, before the colour input, 0 / 40 / 80 % (mean 40 %), which fails.
Selector: given the true box, its first three views must hold the support view nearest
the true viewpoint far more often than chance (3 of 32 views: 9 %), alone and fused with
the frozen trunk's cosine as the pipeline ranks the views.
Framing: the box search must bring the box the initial poses are built on closer to the
true size on the can and the hole puncher (the ape's peaks are too often off the object
for a size to mean anything) without losing its centre.
"""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.diagnose import (  # noqa: E402
    detector_report,
    framing_report,
    selector_report,
)
from model_export.estimator_torch import DEFAULT_CHECKPOINT  # noqa: E402
from model_export.nets import Cas6D  # noqa: E402
from service.cascade import CascadeConfig  # noqa: E402
from tests.shared_data import LMO  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.skipif(not LMO.exists(), reason="needs LM-O")]
OBJECTS, SHOTS, LIMIT = (1, 5, 12), 32, 10
PEAK_NEAR = 0.5  # mean over the objects of the share of peaks within one cell
SELECT_TOP3 = 0.3  # mean share of true-box queries whose nearest view is in the first three


@pytest.fixture(scope="module")
def model():
    torch.set_num_threads(2)
    m, _ = Cas6D.load(DEFAULT_CHECKPOINT)
    return m.eval()


def test_detector_peak_finds_the_object(model):
    with torch.no_grad():
        rows = detector_report(model, str(LMO), OBJECTS, SHOTS, LIMIT)
    print(rows)
    assert [r["n"] for r in rows] == [LIMIT] * 3
    assert np.mean([r["peak_within_1_cell"] for r in rows]) >= PEAK_NEAR, rows


def test_selector_ranks_the_nearest_view_high(model):
    with torch.no_grad():
        rows = selector_report(model, str(LMO), OBJECTS, SHOTS, LIMIT)
    print(rows)
    assert all(r["chance_top1"] == 1 / SHOTS for r in rows)
    assert np.mean([r["top3"] for r in rows]) >= SELECT_TOP3, rows
    # the pipeline's own ranking: fused with the frozen trunk's cosine at the served weight
    assert all(r["fuse_weight"] == CascadeConfig().trunk_weight for r in rows)
    assert np.mean([r["fused_top3"] for r in rows]) >= SELECT_TOP3, rows


def test_box_search_frames_the_object_better():
    """On the shipped onnxruntime sessions (equal to torch, tested elsewhere), for speed: on
    these 20 queries the median size error goes 0.27 -> 0.15 (can) and 0.06 -> 0.05 (hole
    puncher), the centre within 0.1 diameter 80 -> 90 % and 100 -> 100 %."""
    from service.cascade.manifest import load_manifest
    from service.cascade.onnx_runners import OnnxRunners
    from service.estimators.learned_cascade import MODEL_DIR

    rows = framing_report(OnnxRunners(load_manifest(MODEL_DIR), threads=2), str(LMO), (5, 12),
                          SHOTS, LIMIT)
    print(rows)
    by = {(r["object"], r["box"]): r for r in rows}
    size = {b: np.mean([by[o, b]["median_abs_log2_size_err"] for o in (5, 12)])
            for b in ("verified", "searched")}
    assert size["searched"] <= 0.8 * size["verified"], rows
    for obj in (5, 12):
        assert by[obj, "searched"]["centre_within_0.1d"] >= by[obj, "verified"][
            "centre_within_0.1d"] - 0.1, rows
