"""`diagnose.translation_response`: the shipped refiner moves a true LM-O pose that was
displaced in depth or sideways back towards the truth (hole puncher, 3 queries, 32 shots,
onnxruntime sessions); `diagnose.photo_edit_response` on the same queries."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch")

from model_export.diagnose import (  # noqa: E402
    PHOTO_EDITS,
    TRANSLATION_STARTS,
    _outside_box_grey,
    _rank_correlation,
    _render_over,
    drift_by_visibility,
    photo_edit_response,
    rendered_object_translation,
    translation_response,
)
from tests.shared_data import LMO, needs_lmo  # noqa: E402

pytestmark = [pytest.mark.slow, needs_lmo]


@pytest.fixture(scope="module")
def runners():
    from service.cascade.manifest import load_manifest
    from service.cascade.onnx_runners import OnnxRunners
    from service.estimators.learned_cascade import MODEL_DIR

    return OnnxRunners(load_manifest(MODEL_DIR), threads=2)


@pytest.fixture(scope="module")
def rows(runners):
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


def test_photo_edits_change_the_photo_as_named():
    """Each edit keeps the image's shape and type and does what its name says, measured on
    a textured test image: blur lowers the Laplacian's energy, sharpening raises it, noise
    and contrast widen the spread of values, JPEG 30 changes pixels."""
    import cv2

    rng = np.random.default_rng(0)
    img = cv2.resize(rng.integers(40, 215, (30, 40, 3)).astype(np.uint8), (160, 120),
                     interpolation=cv2.INTER_LINEAR)
    out = {name: edit(img, np.random.default_rng(1)) for name, edit in PHOTO_EDITS.items()}
    assert all(o.shape == img.shape and o.dtype == np.uint8 for o in out.values())

    def energy(x):
        return float(cv2.Laplacian(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).astype(np.float32),
                                   cv2.CV_32F).var())

    assert np.array_equal(out["none"], img)
    assert energy(out["blur 1 px"]) < 0.8 * energy(img) < energy(img) * 1.25 < energy(
        out["sharpen"])
    assert out["noise 8"].std() > img.std() and out["contrast 1.4"].std() > 1.2 * img.std()
    assert np.abs(out["jpeg 30"].astype(int) - img).mean() > 0.5


def test_photo_edit_none_is_the_true_start_of_the_translation_table(runners, rows):
    """The unedited photo gives the translation table's drift from the true pose (the same
    refinement, one candidate per batch instead of five: float32 rounding apart), and
    every edit gets a row with finite changes."""
    edits = photo_edit_response(runners, str(LMO), [12], 32, 3)
    assert [r["edit"] for r in edits] == list(PHOTO_EDITS)
    assert all(r["n"] == 3 and np.isfinite(r["median_depth_change_log2_last"]) for r in edits)
    none = edits[0]
    assert none["median_depth_change_log2_stage1"] == pytest.approx(
        _row(rows, "true", 1)["median_depth_change_log2"], abs=1e-5)
    assert none["median_depth_change_log2_last"] == pytest.approx(
        _row(rows, "true", 3)["median_depth_change_log2"], abs=1e-5)


def test_drift_by_visibility_bands_partition_the_true_start(runners, rows):
    """The visibility table's bands hold every query once, and over all queries its drift is
    the translation table's drift from the true pose (the same refinement)."""
    vis = drift_by_visibility(runners, str(LMO), [12], 32, 3)
    bands, total = vis[:-1], vis[-1]
    assert total["visible"] == "all" and total["n"] == 3
    assert sum(r["n"] for r in bands) == 3
    assert all(r["rank_corr_stage1"] is None for r in bands)
    assert total["median_depth_change_log2_stage1"] == pytest.approx(
        _row(rows, "true", 1)["median_depth_change_log2"], abs=1e-5)
    assert total["median_depth_change_log2_last"] == pytest.approx(
        _row(rows, "true", 3)["median_depth_change_log2"], abs=1e-5)


def test_rank_correlation_by_hand():
    a = np.array([0.1, 0.4, 0.2, 0.9])
    assert _rank_correlation(a, 2 * a + 1) == pytest.approx(1.0)
    assert _rank_correlation(a, -a ** 3) == pytest.approx(-1.0)
    # ranks 0 2 1 3 against 0 1 3 2: 1 - 6 * (0 + 1 + 4 + 1) / (4 * 15) = 0.4
    assert _rank_correlation(a, np.array([1.0, 2.0, 4.0, 3.0])) == pytest.approx(0.4)
    assert _rank_correlation(a[:2], a[:2]) is None


def test_render_over_paints_the_object_where_it_is_annotated():
    """The can's mesh rendered at a query's annotated pose covers the BOP box of the whole
    object (`bbox_obj`) to within 2 px, and nothing outside it changes."""
    from model_export.synth.loaders import load_ply
    from service.datasets.bop import prepare_task

    q = prepare_task(str(LMO), 2, 5, 16, limit=1).queries[0]
    image = q.read_image()
    out = _render_over(image, q.K, q.pose, load_ply(LMO / "models" / "obj_000005.ply"))
    ys, xs = np.nonzero(np.abs(out.astype(int) - image).sum(-1) > 0)
    box = np.array([xs.min(), ys.min(), xs.max(), ys.max()])
    np.testing.assert_allclose(box, q.bbox_obj, atol=2)


def test_rendered_supports_give_a_table_like_the_photos(runners, rows):
    """With the supports' object rendered, the table has the same starts and stages, and a
    depth move is still undone with the right sign at stage 1."""
    out = rendered_object_translation(runners, str(LMO), [12], 32, 3,
                                      sides=("rendered supports",))
    assert [(r["start"], r["stage"]) for r in out] == [(r["start"], r["stage"]) for r in rows]
    assert all(r["object"] == "12 rendered supports" and r["n"] == 3 for r in out)
    (near,) = [r for r in out if r["start"] == "depth -0.15" and r["stage"] == 1]
    assert near["median_depth_change_log2"] > 0 and near["right_sign"] >= 2 / 3


def test_outside_box_grey_keeps_the_projected_extent_box():
    """Greying outside the projected extent box keeps every projected vertex of the mesh
    (which lies inside its extent box) and greys the image's far corners."""
    from model_export.synth.loaders import load_ply
    from service.datasets.bop import prepare_task
    from service.geometry import project_points

    task = prepare_task(str(LMO), 2, 5, 16, limit=1)
    q = task.queries[0]
    image = q.read_image()
    out = _outside_box_grey(image, q.K, q.pose, task.obj)
    grey = np.all(out == 128, axis=-1)
    kept = ~grey | np.all(image == 128, axis=-1)
    uv = np.round(project_points(q.K, q.pose, load_ply(LMO / "models" / "obj_000005.ply")
                                 .vertices)).astype(int)
    assert kept[uv[:, 1], uv[:, 0]].mean() > 0.99
    assert grey[0, 0] and grey[-1, -1] and grey.mean() > 0.5


def test_the_pipeline_settings_reach_the_translation_table(runners, rows):
    """`cfg`: the same starts and stages under other refiner settings; with stage 1 turning
    the pose only, stage 1 leaves every start's depth where it was."""
    from service.cascade import CascadeConfig

    out = translation_response(runners, str(LMO), [12], 32, 3,
                               cfg=CascadeConfig(rotation_only_stages=(1,)))
    assert [(r["start"], r["stage"]) for r in out] == [(r["start"], r["stage"]) for r in rows]
    assert all(abs(r["median_depth_change_log2"]) < 1e-9 for r in out if r["stage"] == 1)
    assert max(abs(a["median_depth_change_log2"] - b["median_depth_change_log2"])
               for a, b in zip(out, rows, strict=True)) > 1e-3
