"""The shipped detector and selector on real LM-O photos (evaluation data, never trained on).

Detector: the heat-map peak must fall within one stride-8 cell of the true object centre
for most queries: on these 30 queries `cpu-4` scores 0 / 100 / 100 % (mean 67 %), and
`cpu-3`, before the colour input, 0 / 40 / 80 % (mean 40 %), which fails.
Selector: given the true box, its first three views must hold the support view nearest
the true viewpoint far more often than chance (3 of 32 views: 9 %).
"""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.diagnose import detector_report, selector_report  # noqa: E402
from model_export.estimator_torch import DEFAULT_CHECKPOINT  # noqa: E402
from model_export.nets import Cas6D  # noqa: E402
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
