"""Structure from motion for unposed views (`service.sfm`): the similarity alignment and
matching on hand-made cases, and poses recovered from real DTU photos."""

from __future__ import annotations

import numpy as np
import pytest

from service.geometry import camera_center, make_pose
from service.sfm import (
    SfmOptions,
    SfmView,
    Similarity,
    aligned_pose_errors,
    estimate_poses,
    umeyama,
)
from service.sfm.align import ring_radius
from service.sfm.evaluate import measure, select_views
from service.sfm.matching import all_pairs, mutual_nearest
from tests.shared_data import DTU, needs_dtu


def _rotation(axis, angle_deg) -> np.ndarray:
    import cv2

    axis = np.asarray(axis, float)
    return cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(angle_deg))[0]


def test_umeyama_recovers_a_hand_made_similarity():
    R = _rotation([1.0, 2.0, -0.5], 73.0)
    truth = Similarity(2.5, R, np.array([10.0, -3.0, 0.5]))
    src = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], float)
    sim = umeyama(src, truth.apply(src))
    assert sim.scale == pytest.approx(2.5, abs=1e-9)
    np.testing.assert_allclose(sim.R, R, atol=1e-9)
    np.testing.assert_allclose(sim.t, truth.t, atol=1e-9)


def test_umeyama_gives_a_rotation_for_mirrored_points():
    src = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3]], float)
    sim = umeyama(src, src * np.array([1.0, 1.0, -1.0]))  # a reflection is not a similarity
    assert np.linalg.det(sim.R) == pytest.approx(1.0)


def test_umeyama_rejects_coincident_points():
    with pytest.raises(ValueError):
        umeyama(np.ones((4, 3)), np.random.default_rng(0).normal(size=(4, 3)))


def test_aligned_pose_errors_are_zero_for_poses_of_a_transformed_frame():
    """Poses of a ring of cameras, expressed in another frame (scaled, turned, moved): after
    alignment the rotations and centres agree; a turned camera shows its angle."""
    given = []
    for a in np.linspace(0, 300, 6):
        R = _rotation([0, 1, 0], a) @ _rotation([1, 0, 0], 20)
        given.append(make_pose(R, np.array([0.0, 0.0, 5.0])))
    to_sfm = Similarity(0.3, _rotation([0.2, -1, 0.4], 140), np.array([1.0, 2.0, 3.0]))
    sfm = [to_sfm.apply_to_pose(p) for p in given]
    for p, q in zip(given, sfm, strict=True):  # the same camera seen from the other frame
        np.testing.assert_allclose(to_sfm.apply(camera_center(p)), camera_center(q), atol=1e-9)
    err = aligned_pose_errors(sfm, given)
    assert err.rotation_deg.max() < 1e-4 and err.centre.max() < 1e-9
    assert err.similarity.scale == pytest.approx(1 / 0.3)
    turned = sfm.copy()
    roll = _rotation([0, 0, 1], 2.0)  # about the camera's own axis: the centre stays
    turned[2] = make_pose(roll @ sfm[2][:, :3], roll @ sfm[2][:, 3])
    err = aligned_pose_errors(turned, given)
    assert err.rotation_deg[2] == pytest.approx(2.0, abs=1e-4)
    assert np.delete(err.rotation_deg, 2).max() < 1e-4 and err.centre.max() < 1e-9
    assert ring_radius(given) == pytest.approx(5.0)


def test_mutual_nearest_keeps_mutual_pairs_above_the_floor():
    d1 = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    d2 = np.array([[0, 1, 0], [0.8, 0.6, 0], [-1, 0, 0]], np.float32)
    m = mutual_nearest(d1, d2, 0.7)
    # 0<->1 (0.8), 1<->0 (1.0); 2 has no partner above 0.7; d2[2] is nobody's nearest
    assert sorted(map(tuple, m.tolist())) == [(0, 1), (1, 0)]
    assert len(mutual_nearest(d1, d2, 0.9)) == 1
    assert all_pairs(4) == [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]


def test_estimate_poses_wants_2_to_64_views():
    view = SfmView(np.zeros((64, 64, 3), np.uint8), np.eye(3))
    for n in (1, 65):
        with pytest.raises(ValueError, match="2..64"):
            estimate_poses([view] * n)


@needs_dtu
@pytest.mark.slow
def test_sfm_recovers_the_poses_of_unposed_dtu_views():
    """10 DTU views (the support split's farthest-point order), poses dropped.  Measured:
    10/10 registered, median rotation error 0.33 deg, median centre error 0.83 % of the ring
    radius, 836 points, 6.3 s on 2 cores; the limits are about 3x those."""
    m = measure("dtu", select_views("dtu", DTU, 10), SfmOptions(threads=1))
    assert m.registered == 10
    assert m.median_rotation_deg < 1.0
    assert m.median_centre_pct < 2.5
    assert m.points > 400
