"""`diagnose.synthetic_framing_report` and `synthetic_translation_response`: the box and
translation tables on held-out synthetic scenes, through the shipped onnxruntime sessions
(the numbers themselves are in the README)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch")

from model_export.diagnose import (  # noqa: E402
    TRANSLATION_STARTS,
    synthetic_framing_report,
    synthetic_translation_response,
)
from tests.shared_data import LMO, needs_lmo  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def runners():
    from service.cascade.manifest import load_manifest
    from service.cascade.onnx_runners import OnnxRunners
    from service.estimators.learned_cascade import MODEL_DIR

    return OnnxRunners(load_manifest(MODEL_DIR), threads=2)


def test_synthetic_framing_rows_cover_every_box(runners):
    rows = synthetic_framing_report(runners, 1, 3, synth={"detector_session_bg": 1.0})
    assert [r["box"] for r in rows] == ["peak", "verified", "searched"]
    for r in rows:
        assert r["object"] == "synthetic" and r["n"] == 3
        assert 0.0 <= r["centre_within_0.1d"] <= 1.0
        assert np.isfinite(r["median_centre_err_d"]) and r["median_abs_log2_size_err"] >= 0
    # the search starts from the checked peak and only moves it by small steps
    assert abs(rows[2]["median_centre_err_d"] - rows[1]["median_centre_err_d"]) < 0.3


def test_synthetic_translation_undoes_depth_moves_on_renders_like_its_training(runners):
    """On 3 held-out renders (nested overrides reach the support photos' config), stage 1
    moves both depth-displaced starts back by more than half the move, with the right
    sign on each query: the renders the refiner was trained on carry the depth cue that
    LM-O's photos are measured against."""
    rows = synthetic_translation_response(runners, 1, 3, synth={"support.clutter_prob": 0.0},
                                          label="no support clutter")
    assert [(r["start"], r["stage"]) for r in rows] == [
        (name, s) for name, _, _ in TRANSLATION_STARTS for s in (1, 2, 3)]
    assert all(r["n"] == 3 and r["object"] == "no support clutter" for r in rows)
    for start in ("depth -0.15", "depth +0.15"):
        (r,) = [r for r in rows if r["start"] == start and r["stage"] == 1]
        assert r["right_sign"] == 1.0 and r["gain"] > 0.5


@needs_lmo
def test_lmo_tables_take_the_held_out_queries_with_skip():
    """`diagnose --skip 50` reads the report's held-out queries, with the same supports."""
    from model_export.diagnose import _lmo_objects
    from service.cascade.manifest import load_manifest
    from service.cascade.onnx_runners import OnnxRunners
    from service.datasets.bop import prepare_task
    from service.estimators.learned_cascade import MODEL_DIR

    runners = OnnxRunners(load_manifest(MODEL_DIR), threads=2)
    ((obj, task, _prep, _pipe),) = _lmo_objects(runners, str(LMO), [12], 16, 2, skip=50)
    first = prepare_task(LMO, 2, 12, 16, limit=52)
    assert obj == 12
    assert [q.image_id for q in task.queries] == [q.image_id for q in first.queries[50:]]
    assert [a.image_id for a in task.support_annotations] == [
        a.image_id for a in first.support_annotations]
