"""`diagnose.synthetic_framing_report`: the box table on held-out synthetic scenes, through
the shipped onnxruntime sessions (the numbers themselves are in the README)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch")

from model_export.diagnose import synthetic_framing_report  # noqa: E402

pytestmark = pytest.mark.slow


def test_synthetic_framing_rows_cover_every_box():
    from service.cascade.manifest import load_manifest
    from service.cascade.onnx_runners import OnnxRunners
    from service.estimators.cascade import MODEL_DIR

    runners = OnnxRunners(load_manifest(MODEL_DIR), threads=2)
    rows = synthetic_framing_report(runners, 1, 3, synth={"detector_session_bg": 1.0})
    assert [r["box"] for r in rows] == ["peak", "verified", "searched"]
    for r in rows:
        assert r["object"] == "synthetic" and r["n"] == 3
        assert 0.0 <= r["centre_within_0.1d"] <= 1.0
        assert np.isfinite(r["median_centre_err_d"]) and r["median_abs_log2_size_err"] >= 0
    # the search starts from the checked peak and only moves it by small steps
    assert abs(rows[2]["median_centre_err_d"] - rows[1]["median_centre_err_d"]) < 0.3
