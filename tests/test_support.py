"""Support-set manifest: validation messages, object frame and folder round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pydantic import ValidationError

from service import geometry as g
from service.support import Manifest, decode_image, load_support_folder, write_support_folder

K = [[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]


def _views(n=4):
    poses = [g.look_at_pose([3 * np.cos(a), 3 * np.sin(a), 1.0], up=(0, 0, 1))
             for a in np.linspace(0, 2 * np.pi, n, endpoint=False)]
    return [{"image": f"{i:06d}.png", "K": K, "pose": p.tolist()} for i, p in enumerate(poses)]


def _manifest(**over):
    m = {"id": "ape", "extent": {"center": [0, 0, 0], "size": [1, 1, 1]}, "units": "mm",
         "views": _views()}
    m.update(over)
    return m


def _error_fields(exc: ValidationError) -> list[str]:
    return [".".join(str(p) for p in e["loc"]) for e in exc.errors()]


def test_valid_manifest_and_frame():
    m = Manifest.model_validate(_manifest())
    frame = m.object_frame()
    assert frame.diameter == pytest.approx(np.sqrt(3))
    assert frame.up[2] > 0.9  # estimated from upright cameras


def test_points_extent_and_explicit_up():
    m = Manifest.model_validate(_manifest(extent={"points": [[0, 0, 0], [2, 0, 0]]}, up=[0, 1, 0]))
    frame = m.object_frame()
    np.testing.assert_allclose(frame.center, [1, 0, 0])
    np.testing.assert_allclose(frame.up, [0, 1, 0])


@pytest.mark.parametrize(
    ("override", "field", "needle"),
    [
        ({"id": "../etc"}, "id", "pattern"),
        ({"views": _views(3)}, "views", "at least 4"),
        ({"extent": {"center": [0, 0, 0]}}, "extent", "center and size"),
        ({"extent": {"center": [0, 0, 0], "size": [1, -1, 1]}}, "extent", "positive"),
        ({"up": [0, 0, 0]}, "up", "non-zero"),
    ],
)
def test_manifest_errors_name_the_field(override, field, needle):
    with pytest.raises(ValidationError) as exc:
        Manifest.model_validate(_manifest(**override))
    assert any(f.startswith(field) for f in _error_fields(exc.value))
    assert needle in str(exc.value)


@pytest.mark.parametrize(
    ("key", "value", "needle"),
    [
        ("K", [[-500.0, 0, 320], [0, 500, 240], [0, 0, 1]], "positive"),
        ("K", [[float("nan"), 0, 320], [0, 500, 240], [0, 0, 1]], "non-finite"),
        ("K", [[500.0, 0], [0, 500]], "3x3"),
        ("pose", [[1, 0, 0, 0], [0, 2, 0, 0], [0, 0, 1, 5]], "orthonormal"),
        ("pose", [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 5]], "orthonormal"),
        ("image", "../x.png", "plain file name"),
    ],
)
def test_view_errors_name_the_field(key, value, needle):
    views = _views()
    views[2][key] = value
    with pytest.raises(ValidationError) as exc:
        Manifest.model_validate(_manifest(views=views))
    assert f"views.2.{key}" in _error_fields(exc.value)
    assert needle in str(exc.value)


def _skewed(eps: float) -> list[list[float]]:
    """A pose whose rotation is off a rotation by `eps` (|R^T R - I| = 2 eps + eps^2)."""
    R = np.eye(3)
    R[0, 0] += eps
    return np.hstack([R, [[0.0], [0.0], [5.0]]]).tolist()


def test_near_rotations_are_accepted_projected_and_reported():
    """Within the tolerance (2e-2) a rotation is accepted: the support set uses the nearest
    rotation, the manifest keeps the upload and reports the deviation per view; rotations
    within 1e-6 are used as given."""
    from service.geometry import is_rotation, project_to_so3
    from service.support import (
        POSE_EXACT,
        POSE_TOLERANCE,
        rotation_deviation,
        support_set_from_manifest,
    )

    views = _views()
    views[1]["pose"] = _skewed(0.0048)  # as far off as BOP LM-O's worst (0.0096)
    m = Manifest.model_validate(_manifest(views=views))
    dev = m.pose_deviations()
    assert dev[1] == pytest.approx(2 * 0.0048 + 0.0048**2) and dev[1] < POSE_TOLERANCE
    assert all(d <= POSE_EXACT for i, d in enumerate(dev) if i != 1)
    assert m.views[1].pose == views[1]["pose"]  # the upload as sent
    images = {v["image"]: np.zeros((480, 640, 3), np.uint8) for v in views}
    support = support_set_from_manifest(m, images)
    R = support.views[1].pose[:, :3]
    assert is_rotation(R, tol=1e-12) and rotation_deviation(R) < 1e-12
    np.testing.assert_allclose(R, project_to_so3(np.asarray(views[1]["pose"])[:, :3]))
    np.testing.assert_array_equal(support.views[1].pose[:, 3], [0.0, 0.0, 5.0])
    np.testing.assert_array_equal(support.views[0].pose, np.asarray(views[0]["pose"]))


def test_rotations_beyond_the_tolerance_are_refused_with_the_deviation():
    views = _views()
    views[2]["pose"] = _skewed(0.011)
    with pytest.raises(ValidationError) as exc:
        Manifest.model_validate(_manifest(views=views))
    assert "views.2.pose" in _error_fields(exc.value)
    assert "deviates by 0.0221" in str(exc.value) and "0.02 accepted" in str(exc.value)


def test_duplicate_image_names_rejected():
    views = _views()
    views[1]["image"] = views[0]["image"]
    with pytest.raises(ValidationError, match="unique"):
        Manifest.model_validate(_manifest(views=views))


def test_decode_image_rejects_garbage_and_truncation(tmp_path):
    import cv2

    img = (np.random.default_rng(0).uniform(0, 255, (40, 60, 3))).astype(np.uint8)
    ok, png = cv2.imencode(".png", img)
    np.testing.assert_array_equal(decode_image(png.tobytes())[..., ::-1], img)
    for bad in (b"", b"not an image", png.tobytes()[: len(png) // 3]):
        with pytest.raises(ValueError):
            decode_image(bad)


def test_support_folder_round_trip(tmp_path):
    m = Manifest.model_validate(_manifest())
    rng = np.random.default_rng(1)
    images = {v.image: rng.integers(0, 255, (480, 640, 3), dtype=np.uint8) for v in m.views}
    from service.support import support_set_from_manifest

    support = support_set_from_manifest(m, images)
    folder = write_support_folder(support, tmp_path / "ape", box=([0, 0, 0], [1, 1, 1]))
    again = load_support_folder(folder)
    assert again.id == "ape" and len(again.views) == 4
    for a, b in zip(support.views, again.views, strict=True):
        np.testing.assert_array_equal(a.image, b.image)
        np.testing.assert_allclose(a.pose, b.pose)
    assert again.frame.diameter == pytest.approx(support.frame.diameter)
    assert json.loads((folder / "manifest.json").read_text())["extent"]["size"] == [1, 1, 1]
