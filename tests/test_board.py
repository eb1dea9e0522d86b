"""service.board and the board path of onboarding, on renders of an object standing on a
ChArUco board over real photos (model_export.synth.board_scene)."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from service.board import BoardSpec, board_pose, render_board
from service.geometry import camera_center, rotation_angle
from service.onboarding import BuildFailed, build_posed_manifest
from service.support import Manifest

SPEC = BoardSpec(squares_x=7, squares_y=5, square=30, marker=22, dictionary="DICT_5X5_100")


def test_spec_checks_and_path_form():
    assert BoardSpec.parse(SPEC.name()) == SPEC and SPEC.name() == "7x5-30-22-DICT_5X5_100"
    for bad, needle in [(dict(marker=30), "smaller"), (dict(dictionary="DICT_NOPE"), "ArUco"),
                        (dict(squares_x=20, squares_y=20, dictionary="DICT_4X4_50"),
                         "needs 200 markers")]:
        with pytest.raises(ValidationError, match=needle):
            BoardSpec(**{**SPEC.model_dump(), **bad})
    with pytest.raises(ValueError, match="expected"):
        BoardSpec.parse("7x5-30-DICT_5X5_100")
    img = render_board(SPEC, 50, 25)
    assert img.shape == (5 * 50 + 50, 7 * 50 + 50) and img.dtype == np.uint8


def test_a_straight_photo_of_the_printed_board_gives_its_pose():
    """The printed image seen by a camera 1 px per mm at 600 mm: the board frame's origin at
    the image centre, z towards the camera, every inner corner found."""
    img = render_board(SPEC, 60, 60)  # 60 px per 30 mm square: 2 px per mm
    h, w = img.shape
    f = 2.0 * 600.0  # a camera 600 mm away sees 2 px per mm at this focal length
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    v = board_pose(np.repeat(img[..., None], 3, 2), K, SPEC)
    assert v is not None and v.corners == (7 - 1) * (5 - 1) and v.rms_px < 0.2
    np.testing.assert_allclose(v.pose[:, 3], [0.25, -0.25, 600], atol=0.5)  # half-pixel grid
    assert np.degrees(rotation_angle(v.pose[:, :3], np.diag([1.0, -1.0, -1.0]))) < 0.1


@pytest.fixture(scope="module")
def captures():
    pytest.importorskip("numba")
    from model_export.synth.board_scene import board_captures

    return board_captures(SPEC, 8, size=(640, 480), seed=3)


def _manifest(captures, board: BoardSpec) -> tuple[Manifest, dict]:
    views = [{"image": f"{i:02d}.png", "K": c.K.tolist()} for i, c in enumerate(captures)]
    m = Manifest.model_validate({"id": "on-board", "board": board.model_dump(), "views": views})
    return m, {v["image"]: c.image for v, c in zip(views, captures, strict=True)}


def test_board_renders_give_poses_within_half_a_degree_and_1_percent(captures):
    m, images = _manifest(captures, SPEC)
    r = build_posed_manifest(m, images)
    assert r.info["method"] == "board" and r.info["registered_views"] == len(captures)
    assert r.manifest.units == "mm" and r.manifest.up == [0.0, 0.0, 1.0]
    rot, dist = [], []
    for v, c in zip(r.manifest.views, captures, strict=True):
        P = np.asarray(v.pose)
        rot.append(np.degrees(rotation_angle(P[:, :3], c.pose[:, :3])))
        d = np.linalg.norm(camera_center(c.pose))
        dist.append(np.linalg.norm(camera_center(P) - camera_center(c.pose)) / d)
    assert max(rot) < 0.5 and max(dist) < 0.01, (rot, dist)
    # the estimated extent holds the object and reaches little beyond it
    assert r.info["extent_estimated"]
    lo, hi = captures[0].object_box
    c, s = np.asarray(r.manifest.extent.center), np.asarray(r.manifest.extent.size)
    got_lo, got_hi = c - s / 2, c + s / 2
    true = hi - lo
    assert np.all(got_lo <= lo + 0.1 * true) and np.all(got_hi >= hi - 0.1 * true), (
        got_lo, got_hi, lo, hi)
    assert np.all(s <= 1.5 * true + 10.0), (s, true)  # 10 mm: two voxels
    print(f"board: rotation max {max(rot):.3f} deg, centre max {100 * max(dist):.3f} %, extent "
          f"{np.round(s, 1)} for an object of {np.round(true, 1)} mm")


def test_no_board_found_fails_the_build(captures):
    other = BoardSpec(**{**SPEC.model_dump(), "dictionary": "DICT_4X4_50"})
    m, images = _manifest(captures[:4], other)
    with pytest.raises(BuildFailed, match="no board found"):
        build_posed_manifest(m, images)


def test_board_manifests_refuse_poses_and_scale():
    views = [{"image": f"{i}.png", "K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]]}
             for i in range(4)]
    with pytest.raises(ValidationError) as exc:
        Manifest.model_validate({"id": "b", "board": SPEC.model_dump(), "views": views,
                                 "scale": {"view_a": "0.png", "view_b": "1.png",
                                           "distance": 1}})
    assert [e["loc"] for e in exc.value.errors()] == [("scale",)]
