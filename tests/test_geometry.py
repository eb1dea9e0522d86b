"""Geometry core: hand-computed cases, round trips and property-based checks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service import geometry as g

# ---------- strategies ----------

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
quats = st.tuples(finite, finite, finite, finite).filter(lambda q: np.linalg.norm(q) > 0.1)
angles = st.floats(-np.pi, np.pi, allow_nan=False)


@st.composite
def cameras(draw):
    """Intrinsics with any principal point (not only the image centre) and an image size."""
    w = draw(st.integers(160, 1600))
    h = draw(st.integers(120, 1200))
    f = draw(st.floats(150.0, 3000.0))
    aspect = draw(st.floats(0.9, 1.1))
    cx = draw(st.floats(0.3 * w, 0.7 * w))
    cy = draw(st.floats(0.3 * h, 0.7 * h))
    return np.array([[f, 0, cx], [0, f * aspect, cy], [0, 0, 1.0]]), (w, h)


@st.composite
def posed_objects(draw):
    """A pose whose object centre projects anywhere in the image, border included."""
    K, (w, h) = draw(cameras())
    R = g.quat_to_matrix(np.array(draw(quats)))
    u = draw(st.floats(0.0, float(w)))
    v = draw(st.floats(0.0, float(h)))
    depth = draw(st.floats(2.5, 40.0))  # unit-sphere object: always in front of the camera
    ray = np.linalg.solve(K, [u, v, 1.0])
    t = ray / ray[2] * depth
    return K, (w, h), g.make_pose(R, t)


# ---------- rotations ----------


def test_quaternion_hand_computed():
    s = np.sqrt(0.5)
    R = g.quat_to_matrix([s, 0, 0, s])  # 90 degrees about z
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(g.matrix_to_quat(R), [s, 0, 0, s], atol=1e-12)
    np.testing.assert_allclose(g.rot_z(np.pi / 2), R, atol=1e-12)


def test_axis_angle_hand_computed():
    R = g.axis_angle_to_matrix([np.pi / 2, 0, 0])
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(g.rot_x(np.pi / 2), R, atol=1e-12)
    np.testing.assert_allclose(g.rot_y(0.3), g.axis_angle_to_matrix([0, 0.3, 0]), atol=1e-12)


@given(quats)
def test_quaternion_round_trip(q):
    R = g.quat_to_matrix(np.array(q))
    assert g.is_rotation(R, 1e-9)
    q2 = g.matrix_to_quat(R)
    q1 = np.array(q) / np.linalg.norm(q)
    assert min(np.abs(q1 - q2).max(), np.abs(q1 + q2).max()) < 1e-8


@given(st.tuples(finite, finite, finite), st.floats(0.0, np.pi - 1e-6))
def test_axis_angle_round_trip(axis, angle):
    axis = np.array(axis)
    if np.linalg.norm(axis) < 1e-3:
        axis = np.array([0.0, 0.0, 1.0])
    v = axis / np.linalg.norm(axis) * angle
    R = g.axis_angle_to_matrix(v)
    np.testing.assert_allclose(g.axis_angle_to_matrix(g.matrix_to_axis_angle(R)), R, atol=1e-8)
    assert abs(g.rotation_angle(np.eye(3), R) - angle) < 1e-6


def test_project_to_so3_and_is_rotation():
    R = g.rot_z(0.4) @ g.rot_x(1.0)
    assert g.is_rotation(R)
    np.testing.assert_allclose(g.project_to_so3(R + 1e-3 * np.ones((3, 3))), R, atol=5e-3)
    assert not g.is_rotation(np.diag([1.0, 1.0, -1.0]))  # reflection
    assert not g.is_rotation(2 * np.eye(3))
    assert not g.is_rotation(np.full((3, 3), np.nan))


def test_mean_pose_hand_computed():
    """Rotations ±0.3 rad about one axis average to no rotation; translations to their mean
    (weighted: 3:1); a single pose is its own mean."""
    a = g.make_pose(g.rot_z(0.3), [0.0, 0.0, 10.0])
    b = g.make_pose(g.rot_z(-0.3), [4.0, 0.0, 14.0])
    m = g.mean_pose([a, b])
    np.testing.assert_allclose(m[:, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(m[:, 3], [2.0, 0.0, 12.0])
    w = g.mean_pose([a, b], [3.0, 1.0])
    np.testing.assert_allclose(w[:, 3], [1.0, 0.0, 11.0])
    # the weighted chordal mean of two rotations about one axis lies on that axis,
    # nearer the heavier one
    angle = np.arctan2(w[1, 0], w[0, 0])
    assert 0.0 < angle < 0.3 and g.is_rotation(w[:, :3])
    np.testing.assert_allclose(g.mean_pose([a]), a)


# ---------- poses and projection ----------


def test_projection_hand_computed():
    K = np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
    pose = g.make_pose(np.eye(3), [0, 0, 10])
    np.testing.assert_allclose(g.project_points(K, pose, [[1, 2, 0]]), [[60, 60]])
    np.testing.assert_allclose(g.camera_center(pose), [0, 0, -10])


def test_projection_jacobian_hand_computed_and_by_differences():
    K = np.array([[100.0, 0, 50], [0, 120, 40], [0, 0, 1]])
    P = np.array([[1.0, 2.0, 10.0], [-0.5, 0.3, 4.0]])
    J = g.projection_jacobian(K, P)
    # (x, y, z) = (1, 2, 10): fx / z = 10, fy / z = 12, -fx x / z² = -1, -fy y / z² = -2.4
    np.testing.assert_allclose(J[0], [[10.0, 0.0, -1.0], [0.0, 12.0, -2.4]])
    h = 1e-6
    for a in range(3):
        d = np.zeros(3)
        d[a] = h
        numeric = (g.project(K, P + d) - g.project(K, P - d)) / (2 * h)
        np.testing.assert_allclose(J[:, :, a], numeric, rtol=1e-6, atol=1e-6)


@given(quats, quats, st.tuples(finite, finite, finite))
def test_compose_invert(q1, q2, t):
    a = g.make_pose(g.quat_to_matrix(np.array(q1)), np.array(t) * 5)
    b = g.make_pose(g.quat_to_matrix(np.array(q2)), [1.0, -2.0, 3.0])
    x = np.array([[0.3, -0.2, 0.5], [1.0, 2.0, -1.0]])
    np.testing.assert_allclose(
        g.transform_points(g.compose(a, b), x),
        g.transform_points(a, g.transform_points(b, x)),
        atol=1e-9,
    )
    np.testing.assert_allclose(
        g.compose(g.invert(a), a), g.make_pose(np.eye(3), np.zeros(3)), atol=1e-9
    )
    np.testing.assert_allclose(
        g.to_homogeneous(g.invert(a)), np.linalg.inv(g.to_homogeneous(a)), atol=1e-9
    )


def test_similarity_rigid_round_trip():
    R = g.rot_y(0.7)
    s, t = 3.5, np.array([1.0, 2.0, 30.0])
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    x = np.array([[0.1, 0.2, 0.3], [-0.5, 0.4, 0.0]])
    pose, scale = g.similarity_to_rigid(s, R, t)
    # The rigid pose in the scaled camera frame projects exactly like the similarity.
    np.testing.assert_allclose(g.project(K, s * x @ R.T + t), g.project_points(K, pose, x))
    s2, R2, t2 = g.rigid_to_similarity(pose, scale)
    assert s2 == s
    np.testing.assert_allclose(R2, R)
    np.testing.assert_allclose(t2, t)


# ---------- object frame normalisation ----------


def test_object_frame_from_box_hand_computed():
    frame = g.ObjectFrame.from_box([1, 2, 3], [6, 2, 3])
    assert frame.diameter == pytest.approx(7.0)  # sqrt(36 + 4 + 9)
    np.testing.assert_allclose(
        frame.normalise_points([[1, 2, 3], [4, 3, 4.5]]), [[0, 0, 0], [3 / 3.5, 1 / 3.5, 1.5 / 3.5]]
    )
    pts_frame = g.ObjectFrame.from_points([[0, 0, 0], [2, 0, 0], [1, 1, 0]])
    np.testing.assert_allclose(pts_frame.center, [1, 0.5, 0])
    assert pts_frame.diameter == pytest.approx(2 * np.sqrt(1.25))
    # the extent box is kept: the box given, or the points' bounding box
    np.testing.assert_allclose(frame.corners.min(0), [-2, 1, 1.5])
    np.testing.assert_allclose(frame.corners.max(0), [4, 3, 4.5])
    np.testing.assert_allclose(pts_frame.corners.min(0), [0, 0, 0])
    np.testing.assert_allclose(pts_frame.corners.max(0), [2, 1, 0])


# ---------- the extent box in images ----------


def test_box_corners_order_and_scaling_hand_computed():
    c = g.box_corners([1, 2, 3], [2, 4, -6])  # a negative size is its magnitude
    np.testing.assert_allclose(c[0], [0, 0, 0])
    np.testing.assert_allclose(c[1], [0, 0, 6])  # bit 0: z
    np.testing.assert_allclose(c[2], [0, 4, 0])  # bit 1: y
    np.testing.assert_allclose(c[4], [2, 0, 0])  # bit 2: x
    np.testing.assert_allclose(c[7], [2, 4, 6])
    np.testing.assert_allclose(g.scaled_box(c, 1.5)[7], [2.5, 5, 7.5])
    np.testing.assert_allclose(g.scaled_box(c, 1.5).mean(0), [1, 2, 3])


def test_grey_outside_keeps_the_projected_box_hand_computed():
    """A cube of side 2 at depth 10 seen by f = 100, c = (50, 50): its near face (z = 9)
    spans 50 ± 100/9 = 38.9..61.1 px, which bounds the hull of all eight corners."""
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    pose = g.make_pose(np.eye(3), [0.0, 0.0, 10.0])
    corners = g.box_corners([0, 0, 0], [2, 2, 2])
    image = np.random.default_rng(0).integers(0, 256, (100, 100, 3), dtype=np.uint8)
    out = g.grey_outside(image, K, pose, corners)
    inside = g.hull_mask((100, 100), K, pose, corners)
    ys, xs = np.nonzero(inside)
    assert xs.min() in (39, 40) and xs.max() in (60, 61)
    assert ys.min() in (39, 40) and ys.max() in (60, 61)
    np.testing.assert_array_equal(out[inside], image[inside])
    assert np.all(out[~inside] == g.GREY)
    assert not np.shares_memory(out, image)
    # a box around the camera has no image: nothing is greyed
    behind = g.make_pose(np.eye(3), [0.0, 0.0, 0.5])
    assert g.hull_mask((100, 100), K, behind, corners) is None
    np.testing.assert_array_equal(g.grey_outside(image, K, behind, corners), image)


@given(quats, st.tuples(finite, finite, finite), st.floats(0.01, 1000.0))
def test_normalisation_round_trip_keeps_projection(q, c, diameter):
    frame = g.ObjectFrame(np.array(c) * 100, diameter, np.array([0.0, 0, 1]))
    R = g.quat_to_matrix(np.array(q))
    pose = g.make_pose(R, -R @ frame.center + [0.1 * diameter, 0, 5 * diameter])
    x = frame.center + np.array([[0.1, 0.2, -0.3], [0.4, -0.1, 0.2]]) * diameter
    xn, pn = frame.normalise_points(x), frame.normalise_pose(pose)
    np.testing.assert_allclose(frame.denormalise_points(xn), x, rtol=1e-9, atol=1e-9 * diameter)
    np.testing.assert_allclose(frame.denormalise_pose(pn), pose, rtol=1e-9, atol=1e-7 * diameter)
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    np.testing.assert_allclose(g.project_points(K, pn, xn), g.project_points(K, pose, x), atol=1e-6)
    assert np.linalg.norm(xn, axis=1).max() <= 1.0 + 1e-9


def test_estimate_up_from_upright_cameras():
    poses = [
        g.look_at_pose([4 * np.cos(a), 4 * np.sin(a), 1.0], up=(0, 0, 1))
        for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)
    ]
    up = g.estimate_up(poses)
    assert up[2] > 0.95


def test_look_at_pose_hand_computed():
    pose = g.look_at_pose([0, -5, 0], up=(0, 0, 1))
    np.testing.assert_allclose(g.camera_center(pose), [0, -5, 0], atol=1e-12)
    np.testing.assert_allclose(g.transform_points(pose, [[0, 0, 0]]), [[0, 0, 5]], atol=1e-12)
    # object +z (up) goes to camera -y (up on screen); object +x goes to camera +x (right)
    np.testing.assert_allclose(pose[:, :3] @ [0, 0, 1], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(pose[:, :3] @ [1, 0, 0], [1, 0, 0], atol=1e-12)


# ---------- look-at crops ----------


def _sphere_points(n=64, seed=0):
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_object_crop_hand_computed():
    """Object straight ahead at distance 10: crop focal = 0.95·128·10/2, centre at (64, 64)."""
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    pose = g.make_pose(np.eye(3), [0, 0, 10])
    warp = g.object_crop(K, pose)
    np.testing.assert_allclose(warp.K, [[608, 0, 64], [0, 608, 64], [0, 0, 1]])
    np.testing.assert_allclose(warp.R_align, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(warp.to_crop_pixels([[320, 240]]), [[64, 64]])
    # A sphere point beside the centre lands fill*size/2 = 60.8 px away.
    crop_pose = warp.pose_to_crop(pose)
    np.testing.assert_allclose(g.project_points(warp.K, crop_pose, [[1, 0, 0]]), [[124.8, 64]])


@settings(max_examples=200, deadline=None)
@given(posed_objects(), st.tuples(finite, finite, finite))
def test_object_crop_properties(cam, up):
    K, _, pose = cam
    up = np.array(up) if np.linalg.norm(up) > 0.1 else np.array([0.0, 0, 1])
    warp = g.object_crop(K, pose, up=up)
    crop_pose = warp.pose_to_crop(pose)
    # centre at the crop centre, on the optical axis
    np.testing.assert_allclose(
        g.project_points(warp.K, crop_pose, [[0, 0, 0]]), [[64, 64]], atol=1e-6
    )
    np.testing.assert_allclose(crop_pose[:2, 3], 0, atol=1e-9)
    # diameter spans 0.95 * size across the optical axis
    dist = crop_pose[2, 3]
    right = crop_pose[:, :3].T @ np.array([1.0, 0, 0])  # crop x axis in the object frame
    span = np.diff(g.project_points(warp.K, crop_pose, [-right, right])[:, 0])[0]
    assert span == pytest.approx(0.95 * 128, rel=1e-9)
    assert warp.K[0, 0] == pytest.approx(0.95 * 128 * dist / 2.0)
    # object up points up (towards -y) in the crop
    up_cam = crop_pose[:, :3] @ up
    if np.linalg.norm(up_cam[:2]) > 1e-3 * np.linalg.norm(up):
        assert abs(up_cam[0]) < 1e-6 and up_cam[1] < 0
    # the homography agrees with projecting through the crop camera, and inverts
    x = _sphere_points()
    uv_src = g.project_points(K, pose, x)
    uv_crop = g.project_points(warp.K, crop_pose, x)
    np.testing.assert_allclose(warp.to_crop_pixels(uv_src), uv_crop, atol=1e-6 * 128)
    np.testing.assert_allclose(warp.to_source_pixels(uv_crop), uv_src, rtol=1e-7, atol=1e-5)
    np.testing.assert_allclose(warp.pose_from_crop(crop_pose), pose, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(posed_objects(), angles)
def test_rotated_crop_consistent(cam, angle):
    K, _, pose = cam
    warp = g.object_crop(K, pose).rotated(angle)
    crop_pose = warp.pose_to_crop(pose)
    x = _sphere_points(16)
    np.testing.assert_allclose(
        warp.to_crop_pixels(g.project_points(K, pose, x)),
        g.project_points(warp.K, crop_pose, x),
        atol=1e-6 * 128,
    )
    # rotating by +angle turns crop content about (64, 64) by +angle (clockwise on screen)
    base = g.object_crop(K, pose)
    p0 = g.project_points(base.K, base.pose_to_crop(pose), x) - 64
    p1 = g.project_points(warp.K, crop_pose, x) - 64
    c, s = np.cos(angle), np.sin(angle)
    np.testing.assert_allclose(p1, p0 @ np.array([[c, -s], [s, c]]).T, atol=1e-6 * 128)


def test_warp_image_moves_pixels_like_points():
    K = np.array([[400.0, 0, 200], [0, 400, 150], [0, 0, 1]])
    pose = g.make_pose(g.rot_y(0.3) @ g.rot_x(-0.2), [1.5, -1.0, 8.0])  # off-axis object
    warp = g.object_crop(K, pose, up=(0, 0, 1)).rotated(0.5)
    marker = np.array([[0.5, 0.3, -0.2]])
    u, v = g.project_points(K, pose, marker)[0]
    img = np.zeros((300, 400), np.float32)
    cv2.circle(img, (int(round(u * 16)), int(round(v * 16))), 3 * 16, 1.0, -1, cv2.LINE_AA, 4)
    crop = warp.warp(img)
    ys, xs = np.nonzero(crop > 0.5)
    expected = g.project_points(warp.K, warp.pose_to_crop(pose), marker)[0]
    assert np.hypot(xs.mean() - expected[0], ys.mean() - expected[1]) < 0.5


@settings(max_examples=200, deadline=None)
@given(posed_objects())
def test_ray_crop_matches_object_crop(cam):
    """Detection-style crop (centre pixel + scale) equals the pose-based crop."""
    K, _, pose = cam
    uv = g.project_points(K, pose, [[0, 0, 0]])[0]
    scale = g.apparent_scale(K, pose)
    a, b = g.ray_crop(K, uv, scale), g.object_crop(K, pose)
    np.testing.assert_allclose(a.K, b.K, rtol=1e-9)
    np.testing.assert_allclose(a.R_align, b.R_align, atol=1e-9)


def test_apparent_scale_hand_computed():
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    pose = g.make_pose(np.eye(3), [0, 0, 10])
    # diameter 2 at distance 10 spans 100 px; scale = 100 / (0.95 * 128)
    assert g.apparent_scale(K, pose) == pytest.approx(100 / 121.6)
    assert g.focal_along_ray(K, (320, 240)) == pytest.approx(500)
    assert g.focal_along_ray(K, (820, 240)) == pytest.approx(500 * np.sqrt(2))


# ---------- initial pose (design §4) ----------


@settings(max_examples=200, deadline=None)
@given(posed_objects(), posed_objects(), angles)
def test_initial_pose_reprojects_detection(query, support, angle):
    """Initial pose puts the object centre on the detected pixel at the detected scale."""
    Kq, _, _ = query
    Ks, _, pose_s = support
    s_warp = g.object_crop(Ks, pose_s, up=(0, 0, 1))
    uv = np.array([Kq[0, 2] * 1.3, Kq[1, 2] * 0.6])
    scale = 0.7
    pose = g.initial_pose(Kq, uv, scale, s_warp.pose_to_crop(pose_s), s_warp.K, angle)
    assert g.is_rotation(pose[:, :3], 1e-9)
    np.testing.assert_allclose(g.project_points(Kq, pose, [[0, 0, 0]])[0], uv, atol=1e-6)
    assert g.apparent_scale(Kq, pose) == pytest.approx(scale, rel=1e-9)
    # In the query crop the object looks like the support crop turned by `angle`.
    q_warp = g.ray_crop(Kq, uv, scale)
    R_expected = g.rot_z(angle) @ s_warp.pose_to_crop(pose_s)[:, :3]
    np.testing.assert_allclose(q_warp.pose_to_crop(pose)[:, :3], R_expected, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(posed_objects())
def test_initial_pose_recovers_a_view_from_itself(cam):
    """Support = the query view, angle = roll between the two crops -> exact pose back."""
    K, _, pose = cam
    s_warp = g.object_crop(K, pose, up=(0, 0, 1))
    uv = g.project_points(K, pose, [[0, 0, 0]])[0]
    scale = g.apparent_scale(K, pose)
    q_warp = g.ray_crop(K, uv, scale)
    Rz = q_warp.R_align @ s_warp.R_align.T  # rotation about the shared optical axis
    angle = np.arctan2(Rz[1, 0], Rz[0, 0])
    est = g.initial_pose(K, uv, scale, s_warp.pose_to_crop(pose), s_warp.K, angle)
    np.testing.assert_allclose(est, pose, atol=1e-7 * np.linalg.norm(pose[:, 3]) + 1e-9)


# ---------- farthest-point sampling ----------


def test_fps_hand_computed():
    pts = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [10, 0, 0]], float)
    np.testing.assert_array_equal(g.farthest_point_sampling(pts, 4), [3, 0, 2, 1])
    np.testing.assert_array_equal(g.farthest_point_sampling(pts, 2, start=1), [1, 3])
    with pytest.raises(ValueError):
        g.farthest_point_sampling(pts, 5)


def test_fps_prefix_is_spread():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    order = g.farthest_point_sampling(pts, 32)
    assert len(set(order.tolist())) == 32
    for k in (8, 16, 32):
        sel = pts[order[:k]]
        d = np.linalg.norm(sel[:, None] - sel[None], axis=2) + np.eye(k) * 9
        rsel = pts[rng.choice(500, k, replace=False)]
        rd = np.linalg.norm(rsel[:, None] - rsel[None], axis=2) + np.eye(k) * 9
        assert d.min() > rd.min()  # FPS prefixes are better spread than random subsets
    # direction mode ignores distance: scaled copies give the same order
    scaled = pts * rng.uniform(1, 5, size=(500, 1))
    np.testing.assert_array_equal(
        g.farthest_point_sampling(scaled, 16, start=0, directions=True),
        g.farthest_point_sampling(pts, 16, start=0),
    )


# ---------- cascade residuals and volume grids ----------

@settings(max_examples=200, deadline=None)
@given(posed_objects(), quats, st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-0.5, 0.5))
def test_pose_residual_inverts_update(cam, q, dx, dy, sigma):
    from service.geometry.cascade import pose_residual, pose_update, stage_camera

    K, _, pose = cam
    crop = g.object_crop(K, pose)
    K_crop, pose_crop = crop.K, crop.pose_to_crop(pose)
    stage = stage_camera(K_crop, pose_crop)
    current = stage.pose_to_crop(pose_crop)
    omega = g.matrix_to_axis_angle(g.quat_to_matrix(np.array(q))) * 0.3
    res = np.concatenate([omega, [dx, dy, sigma]])
    moved = pose_update(current, res, stage.K)
    np.testing.assert_allclose(pose_residual(current, moved, stage.K), res, atol=1e-8)
    np.testing.assert_allclose(pose_update(current, pose_residual(current, moved, stage.K),
                                           stage.K), moved, atol=1e-8)


def test_pose_update_hand_computed():
    from service.geometry.cascade import pose_update

    K = g.crop_intrinsics(100.0)
    pose = g.make_pose(np.eye(3), [0, 0, 4.0])
    # shift the centre right by half the half-size (32 px) and halve the distance
    moved = pose_update(pose, [0, 0, 0, 0.5, 0, 1.0], K)
    np.testing.assert_allclose(g.project_points(K, moved, [[0, 0, 0]]), [[96, 64]])
    assert np.linalg.norm(moved[:, 3]) == pytest.approx(2.0)
    np.testing.assert_allclose(moved[:, :3], np.eye(3))


def test_volume_grid_centre_and_extent():
    from service.geometry.cascade import cube_points, sampling_grid, volume_points

    pts = cube_points(4)
    assert pts.shape == (64, 3)
    np.testing.assert_allclose(pts[1] - pts[0], [0.5, 0, 0])  # x fastest
    K = g.crop_intrinsics(0.95 * 128 * 5 / 2)
    pose = g.make_pose(g.rot_x(0.4), [0, 0, 5.0])
    vol = volume_points(pose, 2)
    # the cube is centred on the object and aligned with the camera axes
    np.testing.assert_allclose(vol.mean(0), 0, atol=1e-12)
    cam = g.transform_points(pose, vol)
    np.testing.assert_allclose(np.abs(cam[:, :2]), 0.5, atol=1e-12)
    grid = sampling_grid(np.zeros((1, 3)), K, pose, 128)
    np.testing.assert_allclose(grid, [[1 / 128, 1 / 128]], atol=1e-6)  # pixel 64 -> (2·64+1)/128-1
    behind = sampling_grid(np.array([[0, 0, -10.0]]), K, pose, 128)
    assert np.all(behind == -4)


def test_rotation_hypotheses_and_their_cubes():
    """Hypothesis h is rotation component h // bins alone at bin centre h % bins; its cube is
    the stage cube of the pose turned by it, so the query grid does not move and the cube
    under the true residual is the cube of the true pose."""
    from service.geometry.cascade import (
        hypothesis_points,
        pose_update,
        rotation_hypotheses,
        sampling_grid,
        volume_points,
    )

    hyps = rotation_hypotheses(0.5, 4)
    assert hyps.shape == (12, 3)
    np.testing.assert_allclose(hyps[:4, 0], [-0.5, -1 / 6, 1 / 6, 0.5])
    np.testing.assert_allclose(hyps[4:8, 1], [-0.5, -1 / 6, 1 / 6, 0.5])
    assert np.count_nonzero(hyps, axis=1).max() == 1
    K = g.crop_intrinsics(150.0)
    pose = g.make_pose(g.rot_x(0.4) @ g.rot_y(-0.2), [0, 0, 5.0])
    omegas = np.array([[0, 0, 0], [0.1, -0.2, 0.05], [0, 0, np.pi / 2]])
    pts = hypothesis_points(pose, 3, omegas)
    assert pts.shape == (3, 27, 3)
    np.testing.assert_allclose(pts[0], volume_points(pose, 3), atol=1e-12)
    for h, w in enumerate(omegas):
        turned = pose_update(pose, np.r_[w, 0, 0, 0], K)
        np.testing.assert_allclose(pts[h], volume_points(turned, 3), atol=1e-12)
        # seen from the query under its own hypothesis, every cube is the same
        np.testing.assert_allclose(sampling_grid(pts[h], K, turned, 128),
                                   sampling_grid(pts[0], K, pose, 128), atol=1e-5)
    # a quarter turn about the viewing axis maps the cube's x axis onto its y axis
    step = volume_points(pose, 3)[1] - volume_points(pose, 3)[0]
    turned_step = pts[2][1] - pts[2][0]
    np.testing.assert_allclose(pose[:, :3] @ step, [2 / 3, 0, 0], atol=1e-12)
    R2 = pose_update(pose, [0, 0, np.pi / 2, 0, 0, 0], K)[:, :3]
    np.testing.assert_allclose(R2 @ turned_step, [2 / 3, 0, 0], atol=1e-12)
    np.testing.assert_allclose(pose[:, :3] @ turned_step, [0, -2 / 3, 0], atol=1e-12)


def test_fundamental_matrix_epipolar_constraint():
    K1 = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    K2 = np.array([[700.0, 0, 300], [0, 650, 200], [0, 0, 1]])
    P1 = g.look_at_pose([0, -5, 1], up=(0, 0, 1))
    P2 = g.look_at_pose([4, -3, 2], up=(0, 0, 1))
    x = np.random.default_rng(0).normal(size=(20, 3))
    u1 = np.c_[g.project_points(K1, P1, x), np.ones(20)]
    u2 = np.c_[g.project_points(K2, P2, x), np.ones(20)]
    F = g.fundamental_matrix(K1, P1, K2, P2)
    assert np.abs(np.einsum("ni,ij,nj->n", u2, F, u1)).max() < 1e-9 * np.abs(F).max() * 1e6


def test_refiner_matching_read_from_the_model_config():
    """Both back ends build the matching grids from the config the model was saved with; a
    config from before matching existed gives none."""
    from service.cascade.config import refiner_matching

    old = {"volume_sizes": [8, 16, 32], "bins": [16, 8, 4], "range_rot": 0.5, "anneal": 0.5}
    assert refiner_matching(old) == (None, None, None)
    spec = refiner_matching({**old, "match_sizes": [6, 8, 0]})
    assert spec[2] is None
    (m1, h1, t1), (m2, h2, t2) = spec[:2]
    assert (m1, m2) == (6, 8)
    assert h1.shape == (48, 3) and h2.shape == (24, 3)
    assert h1.max() == pytest.approx(0.5) and h2.max() == pytest.approx(0.25)
    assert t1 is None and t2 is None  # no translation matching unless the config asks
    ranges = {"range_offset": 0.25, "range_scale": 0.3}
    spec = refiner_matching({**old, **ranges, "match_sizes": [6, 8, 0], "match_translation": True})
    t1, t2 = spec[0].translations, spec[1].translations
    assert t1.shape == (48, 6) and t2.shape == (24, 6)
    assert np.abs(t1[:32, 3:5]).max() == pytest.approx(0.25)  # offsets, halved per stage
    assert np.abs(t2[:16, 3:5]).max() == pytest.approx(0.125)
    assert np.abs(t1[32:, 5]).max() == pytest.approx(0.3) and np.abs(t2[16:, 5]).max() == 0.15


def test_translation_hypotheses_one_component_each():
    from service.geometry.cascade import translation_hypotheses

    t = translation_hypotheses(0.2, 0.3, 4)
    assert t.shape == (12, 6)
    assert np.count_nonzero(t[:, :3]) == 0  # no rotation
    assert np.count_nonzero(t, axis=1).max() == 1
    np.testing.assert_allclose(t[:4, 3], [-0.2, -0.2 / 3, 0.2 / 3, 0.2])
    np.testing.assert_allclose(t[4:8, 4], [-0.2, -0.2 / 3, 0.2 / 3, 0.2])
    np.testing.assert_allclose(t[8:, 5], [-0.3, -0.1, 0.1, 0.3])


def test_shift_grids_read_the_cube_where_the_moved_pose_shows_it():
    """Translation matching: the query grid of hypothesis h is where the pose the stage would
    output for residual h projects the match cube's object points; the supports' grid is the
    cube where they see it; a zero residual reads the query where the rotation matching does."""
    from service.cascade.config import Matching
    from service.cascade.pipeline import stage_inputs
    from service.geometry.cascade import sampling_grid, translation_hypotheses, volume_points

    K = g.crop_intrinsics(150.0)
    pose = g.make_pose(g.rot_x(0.4) @ g.rot_y(-0.2), [0.3, -0.2, 5.0])
    sup_K = [g.crop_intrinsics(160.0)] * 2
    sup_P = [g.make_pose(g.rot_y(0.3), [0, 0, 4.5]), g.make_pose(g.rot_x(-0.3), [0, 0, 5.5])]
    shifts = np.vstack([np.zeros((1, 6)), translation_hypotheses(0.2, 0.3, 4)])
    m = 3
    x = stage_inputs(pose, K, sup_K, sup_P, 4, 128, Matching(m, np.zeros((1, 3)), shifts))
    assert x.shift_query_grid.shape == (13, m**3, 2) and x.shift_support_grid.shape == (2, 27, 2)
    cube = volume_points(x.pose_stage, m)  # object-frame points of the match cube
    for h, r in enumerate(shifts):
        np.testing.assert_allclose(x.shift_query_grid[h], sampling_grid(cube, K, x.apply(r), 128),
                                   atol=1e-6)
    np.testing.assert_allclose(x.shift_query_grid[0], x.match_query_grid, atol=1e-6)
    for k, p, grid in zip(sup_K, sup_P, x.shift_support_grid, strict=True):
        np.testing.assert_allclose(grid, sampling_grid(cube, k, p, 128), atol=1e-6)
    # moving the object nearer (log2 scale +0.3) spreads its points out in the query
    near = x.shift_query_grid[12]
    assert x.apply(shifts[12])[2, 3] < pose[2, 3]
    spread = lambda a: np.linalg.norm(a - a.mean(0), axis=1).mean()  # noqa: E731
    assert spread(near) == pytest.approx(spread(x.shift_query_grid[0]) * 2**0.3, rel=0.05)


def test_crop_valid_equals_the_warp_of_an_all_white_image():
    from service.geometry import ray_crop

    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    shape = (480, 640)
    ones = np.full(shape, 255, np.uint8)
    # inside, across the border, mostly off the image, and larger than the image
    for uv, scale in (((320, 240), 1.0), ((40, 200), 1.0), ((-150, 500), 0.8),
                      ((320, 240), 6.0), ((600, 30), 0.3)):
        warp = ray_crop(K, uv, scale)
        np.testing.assert_array_equal(warp.valid(shape), warp.warp(ones))
        np.testing.assert_array_equal(warp.rotated(0.4).valid(shape),
                                      warp.rotated(0.4).warp(ones))
