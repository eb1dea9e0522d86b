"""service.onboarding: the object frame and extent of a reconstruction (hand-made cases)."""

from __future__ import annotations

import numpy as np
import pytest

from service.geometry import camera_center, look_at_pose, project_points, rot_x, rot_z
from service.onboarding.extent import box_of, seen_by_all
from service.onboarding.frame import convergence_point, object_frame

K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])


def ring(n: int = 12, radius: float = 3.0, height: float = 1.0, target=(0.0, 0.0, 0.0)):
    """Object -> camera poses on a ring above `target`, upright (z up)."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    eyes = np.stack([radius * np.cos(a), radius * np.sin(a), np.full(n, height)], 1)
    return [look_at_pose(e + target, target, (0, 0, 1)) for e in eyes]


def to_sfm(poses, scale: float, R: np.ndarray, t: np.ndarray):
    """The same cameras in a frame x_sfm = scale * R x + t (what an SfM run could give)."""
    out = []
    for p in poses:
        Rc, tc = p[:, :3], p[:, 3]
        out.append(np.hstack([Rc @ R.T, (scale * tc - Rc @ R.T @ t)[:, None]]))
    return out


def test_frame_origin_up_and_scale_from_a_ring_in_any_sfm_frame():
    target = np.array([0.2, -0.1, 0.3])
    truth = ring(target=target)
    R, t, s = rot_x(0.7) @ rot_z(-1.2), np.array([5.0, -2.0, 1.0]), 0.37
    sfm = to_sfm(truth, s, R, t)
    np.testing.assert_allclose(convergence_point(sfm), s * R @ target + t, atol=1e-9)
    f = object_frame(sfm)
    np.testing.assert_allclose(f.points(s * R @ target + t), [[0, 0, 0]], atol=1e-9)
    np.testing.assert_allclose(f.R @ R @ [0, 0, 1], [0, 0, 1], atol=1e-9)  # z is the true up
    centres = np.stack([camera_center(f.pose(p)) for p in sfm])
    np.testing.assert_allclose(np.median(np.linalg.norm(centres, axis=1)), 1.0)
    assert abs(centres[0, 1]) < 1e-9 and centres[0, 0] > 0  # x towards the first camera
    # the object's points project where they did
    x = np.random.default_rng(0).normal(size=(20, 3)) * 0.1 + target
    for p_true, p_sfm in zip(truth, sfm, strict=True):
        np.testing.assert_allclose(project_points(K, f.pose(p_sfm), f.points(s * x @ R.T + t)),
                                   project_points(K, p_true, x), atol=1e-6)


def test_a_known_camera_distance_gives_metric_units():
    truth = ring()
    sfm = to_sfm(truth, 0.05, np.eye(3), np.zeros(3))
    d = float(np.linalg.norm(camera_center(truth[0]) - camera_center(truth[3])))
    f = object_frame(sfm, (0, 3, d))
    np.testing.assert_allclose([camera_center(f.pose(p)) for p in sfm],
                               [camera_center(p) for p in truth], atol=1e-9)


def test_parallel_cameras_have_no_convergence_point():
    poses = [np.hstack([np.eye(3), [[x], [0.0], [5.0]]]) for x in range(4)]
    with pytest.raises(ValueError, match="do not converge"):
        convergence_point(poses)


def test_extent_keeps_the_points_every_camera_sees():
    poses = ring(16, radius=2.0, height=0.8)
    rng = np.random.default_rng(1)
    obj = rng.uniform([-0.2, -0.1, 0.0], [0.2, 0.1, 0.3], (400, 3))
    background = rng.uniform(-6, 6, (400, 3)) * [1, 1, 0.1]
    background = background[np.linalg.norm(background[:, :2], axis=1) > 2.5]  # behind cameras
    pts = np.concatenate([obj, background])
    keep = seen_by_all(pts, poses, [K] * len(poses), [(640, 480)] * len(poses))
    assert keep[:400].all() and not keep[400:].any()
    center, size = box_of(pts[keep], pad=0.0)
    np.testing.assert_allclose(center, [0, 0, 0.15], atol=0.02)
    np.testing.assert_allclose(size, [0.38, 0.19, 0.29], atol=0.02)
    with pytest.raises(ValueError, match="at least 8"):
        box_of(obj[:5])


def test_contact_sheet_draws_the_box_on_every_tile():
    from service.preview import contact_sheet

    poses = ring(5)
    images = [np.full((480, 640, 3), 40, np.uint8) for _ in poses]
    sheet = contact_sheet(images, [K] * 5, poses, [0, 0, 0], [1, 1, 1], tile=160, columns=4)
    assert sheet.shape == (2 * 120, 4 * 160, 3)
    for i in range(5):
        r, c = divmod(i, 4)
        t = sheet[r * 120:(r + 1) * 120, c * 160:(c + 1) * 160]
        assert (t[..., 1] > 150).sum() > 100, i  # green box edges
    assert sheet[120:, 160:].max() == 0  # the empty cells stay black


def test_a_build_interrupted_by_every_restart_fails_on_its_fourth_start(tmp_path):
    from types import SimpleNamespace

    from service.api.builds import MAX_ATTEMPTS, Builds
    from service.store import FilesystemStore

    store = FilesystemStore(tmp_path)
    views = [{"image": f"v{i}.png", "K": K.tolist()} for i in range(4)]
    rec, _ = store.put({"id": "cut", "views": views}, {v["image"]: b"\x89PNG" for v in views},
                       {}, meta={"status": "building",
                                 "build": {"method": "sfm", "stage": "structure from motion",
                                           "progress": 0.05, "views": 4,
                                           "attempts": MAX_ATTEMPTS}})
    builds = Builds(SimpleNamespace(store=store))
    assert builds._run("cut", rec.version) == "failed"
    got = store.get("cut")
    assert got.status == "failed" and got.meta["build"]["attempts"] == MAX_ATTEMPTS + 1
    assert "each of 3 attempts" in got.meta["build"]["reason"]
    assert builds._run("cut", rec.version) == "dropped"  # no longer building
    builds.shutdown()
    store.close()
