"""Featuremetric point adjustment over posed views, on a textured plane whose dense
descriptor maps are computed exactly (the plane's descriptor field sampled where each
map cell's ray meets it)."""

from __future__ import annotations

import numpy as np

from service.features.point_refinement import (
    DenseView,
    adjust_points,
    point_views,
    refine_points,
    view_descriptors,
)
from service.geometry import camera_centers, look_at_pose

K = np.array([[300.0, 0, 128], [0, 300.0, 128], [0, 0, 1]])
SIZE, STRIDE, C = 256, 8, 16


def _field(rng):
    """A smooth unit descriptor field on the plane z = 0 (wavelengths about 0.8 units)."""
    w = rng.normal(size=(C, 2))
    w *= (2 * np.pi / 0.8) / np.linalg.norm(w, axis=1, keepdims=True)
    phase = rng.uniform(0, 2 * np.pi, C)

    def f(xy):
        d = np.cos(xy @ w.T + phase)
        return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)

    return f


def _view(pose, f) -> DenseView:
    """The view's stride-8 map: the field where each cell centre's ray meets the plane."""
    n = SIZE // STRIDE
    jj, ii = np.meshgrid(np.arange(n), np.arange(n))
    uv1 = np.stack([STRIDE * jj + 3.5, STRIDE * ii + 3.5, np.ones_like(jj, float)], -1)
    rays = uv1.reshape(-1, 3) @ np.linalg.inv(K).T @ pose[:, :3]  # object frame
    centre = -pose[:, :3].T @ pose[:, 3]
    s = -centre[2] / rays[:, 2]
    xy = (centre + s[:, None] * rays)[:, :2]
    return DenseView(f(xy).T.reshape(C, n, n).copy(), K, pose)


def _scene(seed=0, n_points=200, tilt_deg=(0, 15, 30)):
    rng = np.random.default_rng(seed)
    f = _field(rng)
    poses = []
    for t in np.radians(tilt_deg):
        for p in np.radians([0, 120, 240]) if t > 0 else [0.0]:
            eye = 4.0 * np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])
            poses.append(look_at_pose(eye, up=(0.0, 1.0, 0.0)))
    views = [_view(p, f) for p in poses]
    X = np.c_[rng.uniform(-0.5, 0.5, (n_points, 2)), np.zeros(n_points)]
    dirs = camera_centers(poses)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return rng, f, views, X, dirs


def test_point_views_are_the_views_within_the_cone():
    dirs = np.array([[0, 0, 1.0], [np.sin(0.5), 0, np.cos(0.5)], [1.0, 0, 0]])
    see = point_views(np.array([[0, 0, 1.0]]), dirs, 30.0)  # 0°, 28.6°, 90° away
    np.testing.assert_array_equal(see, [[True, True, False]])


def test_adjustment_moves_displaced_points_back_onto_the_plane():
    rng, f, views, X, dirs = _scene()
    D = f(X[:, :2])
    start = X + rng.normal(0, 0.03, X.shape)  # 0.05 units off in median, a tenth of a wave
    see = point_views(np.tile([0, 0, 1.0], (len(X), 1)), dirs, 60.0)
    got = adjust_points(start, D, views, see, iters=15)
    before = np.median(np.linalg.norm(start - X, axis=1))
    after = np.median(np.linalg.norm(got - X, axis=1))
    assert after < 0.2 * before, (before, after)
    # out of the plane, which only the views' disagreement reveals
    assert np.median(np.abs(got[:, 2])) < 0.2 * np.median(np.abs(start[:, 2]))


def test_view_descriptors_read_the_views_and_keep_disagreeing_points():
    _, f, views, X, dirs = _scene(1, 50)
    D = f(X[:, :2])
    see = point_views(np.tile([0, 0, 1.0], (len(X), 1)), dirs, 60.0)
    got = view_descriptors(X, D, views, see)
    assert np.median(np.einsum("ij,ij->i", got, D)) > 0.99
    wrong = -D  # no view agrees with the opposite descriptor: it is kept as it was
    np.testing.assert_array_equal(view_descriptors(X, wrong, views, see), wrong)


def test_refine_points_alternates_and_keeps_true_points_in_place():
    _, f, views, X, dirs = _scene(2, 80)
    pdirs = np.tile([0, 0, 1.0], (len(X), 1))
    got, D = refine_points(X, f(X[:, :2]), views, pdirs, dirs, cone_deg=60.0, rounds=2)
    assert np.median(np.linalg.norm(got - X, axis=1)) < 0.01  # a tenth of a map cell (0.107)
    assert D.dtype == np.float32 and D.shape == (len(X), C)
