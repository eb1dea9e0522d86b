"""`diagnose.translation_response`: the shipped refiner moves a true LM-O pose that was
displaced in depth or sideways back towards the truth (hole puncher, 3 queries, 32 shots,
onnxruntime sessions).  The full tables are in the README."""

from __future__ import annotations

import pytest

pytest.importorskip("torch")

from model_export.diagnose import TRANSLATION_STARTS, translation_response  # noqa: E402
from tests.shared_data import LMO, needs_lmo  # noqa: E402

pytestmark = [pytest.mark.slow, needs_lmo]


@pytest.fixture(scope="module")
def rows():
    from service.cascade.manifest import load_manifest
    from service.cascade.onnx_runners import OnnxRunners
    from service.estimators.cascade import MODEL_DIR

    runners = OnnxRunners(load_manifest(MODEL_DIR), threads=2)
    return translation_response(runners, str(LMO), [12], 32, 3)


def _row(rows, start, stage):
    (r,) = [r for r in rows if r["start"] == start and r["stage"] == stage]
    return r


def test_rows_cover_every_start_and_stage(rows):
    assert [(r["start"], r["stage"]) for r in rows] == [
        (name, s) for name, _, _ in TRANSLATION_STARTS for s in (1, 2, 3)]
    assert all(r["n"] == 3 and r["object"] == 12 for r in rows)
    # from the true pose there is nothing to undo, only drift
    assert all(r["right_sign"] is None and r["gain"] is None
               for r in rows if r["start"] == "true")


@pytest.mark.parametrize("start, stage, key, change, gain", [
    # stage 1 undoes a depth error, in depth, with the sign that undoes the move
    ("depth -0.15", 1, "median_depth_change_log2", 0.05, 0.3),
    ("depth +0.15", 1, "median_depth_change_log2", -0.05, 0.3),
    # two stages move a sideways error back
    ("x -0.2", 2, "median_x_change_radii", 0.04, 0.2),
    ("x +0.2", 2, "median_x_change_radii", -0.04, 0.2),
])
def test_a_moved_start_is_moved_back(rows, start, stage, key, change, gain):
    r = _row(rows, start, stage)
    assert r["right_sign"] >= 2 / 3 and r["gain"] > gain
    assert r[key] / change > 1.0  # same sign as `change`, and larger
