"""Pose metrics (BOP-toolkit equivalents) on hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service import geometry as g
from service import metrics as m

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
I3 = np.eye(3)
SQUARE = np.array([[1.0, 1, 0], [-1, 1, 0], [-1, -1, 0], [1, -1, 0]])  # symmetric under Rz(180°)


def test_add_of_a_pure_translation_is_its_length():
    t = np.array([0.0, 0, 1000])
    assert m.add(I3, t + [3, 0, 0], I3, t, SQUARE) == pytest.approx(3.0)
    assert m.add(I3, t + [0, 3, 4], I3, t, SQUARE) == pytest.approx(5.0)
    assert m.add(I3, t, I3, t, SQUARE) == 0.0


def test_add_s_is_zero_for_a_symmetry_while_add_is_not():
    t = np.array([0.0, 0, 1000])
    Rz = g.rot_z(np.pi)
    assert m.adi(Rz, t, I3, t, SQUARE) == pytest.approx(0.0, abs=1e-9)
    assert m.add_s(Rz, t, I3, t, SQUARE) == pytest.approx(0.0, abs=1e-9)
    assert m.add(Rz, t, I3, t, SQUARE) == pytest.approx(2 * math.sqrt(2))  # (1,1) -> (-1,-1)


def test_add_s_matches_brute_force_nearest_neighbour():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(300, 3)) * [30, 20, 10]
    R = g.random_rotation(rng)
    t_est, t_gt = np.array([5.0, -3, 800]), np.array([0.0, 0, 800])
    a = pts @ R.T + t_est
    b = pts + t_gt
    brute = np.linalg.norm(b[:, None] - a[None], axis=2).min(1).mean()
    assert m.adi(R, t_est, I3, t_gt, pts) == pytest.approx(brute, rel=1e-12)
    assert m.adi(R, t_est, I3, t_gt, pts) <= m.add(R, t_est, I3, t_gt, pts)


def test_projection_error_of_a_known_pixel_shift():
    # a planar object at depth 1000 moved by 10 mm in x: fx * 10 / 1000 = 5 px for every point
    t = np.array([0.0, 0, 1000])
    assert m.proj(I3, t + [10, 0, 0], I3, t, K, SQUARE) == pytest.approx(5.0)
    assert m.proj(I3, t + [0, -8, 0], I3, t, K, SQUARE) == pytest.approx(4.0)
    assert not m.prj5(I3, t + [10, 0, 0], I3, t, K, SQUARE)  # strict: 5 px is not < 5
    assert m.prj5(I3, t + [0, -8, 0], I3, t, K, SQUARE)


def test_rotation_error_of_a_known_axis_angle():
    axis = np.array([1.0, 1, 0]) / math.sqrt(2)
    R_gt = g.random_rotation(np.random.default_rng(1))
    for deg in (0.0, 1.0, 30.0, 90.0, 179.0):
        R_est = g.axis_angle_to_matrix(axis * math.radians(deg)) @ R_gt
        assert m.re(R_est, R_gt) == pytest.approx(deg, abs=1e-4)  # arccos near 0
    assert m.re(g.rot_z(math.pi), I3) == pytest.approx(180.0)


def test_translation_error():
    assert m.te([3, 4, 0], [0, 0, 0]) == pytest.approx(5.0)
    assert m.te(np.array([[1], [2], [3]]), [1, 2, 3]) == 0.0


def test_box_iou_known_values():
    assert m.iou([0, 0, 2, 2], [1, 1, 3, 3]) == pytest.approx(1 / 7)
    assert m.iou([0, 0, 2, 2], [0, 0, 2, 2]) == pytest.approx(1.0)
    assert m.iou([0, 0, 4, 2], [0, 0, 2, 2]) == pytest.approx(0.5)
    assert m.iou([0, 0, 1, 1], [2, 2, 3, 3]) == 0.0
    assert m.iou([0, 0, 0, 0], [0, 0, 0, 0]) == 0.0
    assert m.iou([0, 0, 1, 1], [np.nan, 0, 1, 1]) == 0.0


def test_projected_box_and_behind_camera():
    pose = g.make_pose(I3, [0.0, 0, 1000])
    assert np.allclose(m.projected_box(K, pose, SQUARE), [319.5, 239.5, 320.5, 240.5])
    assert m.projected_box(K, g.make_pose(I3, [0.0, 0, -5]), SQUARE) is None
    assert m.projected_box(K, None, SQUARE) is None


def test_is_symmetric():
    assert not m.is_symmetric({"diameter": 100.0, "min_x": 0})
    assert not m.is_symmetric({"diameter": 100.0, "symmetries_discrete": []})
    assert m.is_symmetric({"symmetries_discrete": [list(np.eye(4).ravel())]})
    assert m.is_symmetric({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]})


def test_add_s_01d_uses_add_s_only_for_symmetric_objects():
    t = np.array([0.0, 0, 1000])
    Rz = g.rot_z(np.pi)
    diameter = 2 * math.sqrt(2)  # threshold 0.283
    assert m.add_s_01d(Rz, t, I3, t, SQUARE, diameter, symmetric=True)
    assert not m.add_s_01d(Rz, t, I3, t, SQUARE, diameter, symmetric=False)
    assert m.add_s_01d(I3, t + [0.2, 0, 0], I3, t, SQUARE, diameter, symmetric=False)
    assert not m.add_s_01d(I3, t + [0.3, 0, 0], I3, t, SQUARE, diameter, symmetric=False)


def test_pose_errors_and_missing_estimate():
    gt = g.make_pose(I3, [0.0, 0, 1000])
    est = g.make_pose(I3, [3.0, 0, 1000])
    e = m.pose_errors(est, gt, K, SQUARE, diameter=100.0)
    assert e["add"] == pytest.approx(3.0) and e["trans_err"] == pytest.approx(3.0)
    assert e["proj"] == pytest.approx(1.5) and e["rot_err_deg"] == pytest.approx(0.0)
    assert e["add01"] and e["prj5"]
    for bad in (None, np.full((3, 4), np.nan)):
        e = m.pose_errors(bad, gt, K, SQUARE, diameter=100.0)
        assert all(math.isinf(e[k]) for k in ("add", "proj", "rot_err_deg", "trans_err"))
        assert not e["add01"] and not e["prj5"]
