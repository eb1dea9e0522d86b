"""Shared surroundings: one static scene around the target, seen consistently by every camera."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from model_export.synth.mesh import normalise
from model_export.synth.objects import SynthObject
from model_export.synth.render import Lights
from model_export.synth.samples import SynthConfig, make_generator
from model_export.synth.scene import (
    Surroundings,
    _upright,
    build_layout,
    render_layout,
)
from model_export.synth.shapes import superquadric
from service.geometry import crop_intrinsics, is_rotation, look_at_pose, make_pose, project_points


def _sphere(name: str) -> SynthObject:
    rng = np.random.default_rng(0)
    m = superquadric(rng, axes=(1, 1, 1), e1=1.0, e2=1.0, res=(48, 96), deform=False)
    m.texture = np.full((8, 8, 3), 150, np.uint8)
    return SynthObject(name, normalise(m), {})


@pytest.fixture(scope="module")
def scene():
    """A unit-sphere target and a half-size sphere standing 2.5 radii from it along x."""
    target, other = _sphere("target"), _sphere("other")
    return target, Surroundings([other], [make_pose(np.eye(3), [2.5, 0.0, 0.0])], [0.5])


def _render(target, surroundings, eye):
    K = crop_intrinsics(300.0, 256)
    pose = look_at_pose(np.asarray(eye, float), up=(0.0, 0.0, 1.0))
    lay = build_layout(np.random.default_rng(0), K, (256, 256), target, pose, [],
                       n_distractors=0, occluder_prob=0.0, surroundings=surroundings)
    img = render_layout(np.random.default_rng(0), K, (256, 256), lay, Lights(),
                        np.zeros((256, 256, 3), np.uint8))
    return K, pose, lay, img


def test_surroundings_keep_their_place_from_camera_to_camera(scene):
    """Seen from the side, the other sphere's centre pixel is the other sphere, at the depth
    of its front surface (|c| - r along the ray, r = 0.5 x the mesh's radius); seen from
    along x it stands in front of the target, hides its centre, and the target's full
    silhouette stays the unoccluded one."""
    target, sur = scene
    r = 0.5 * np.linalg.norm(sur.objects[0].mesh.vertices, axis=1).max()  # the box's sphere
    K, pose, lay, img = _render(target, sur, (0.0, -6.0, 0.0))
    assert lay.roles == ["target", "surrounding"]
    c_cam = pose[:, :3] @ np.array([2.5, 0.0, 0.0]) + pose[:, 3]
    u, v = np.round(project_points(K, pose, np.array([[2.5, 0.0, 0.0]]))[0]).astype(int)
    assert img.ids[v, u] == 1
    dist = np.linalg.norm(c_cam)  # sqrt(2.5² + 6²) = 6.5
    assert dist == pytest.approx(6.5)
    assert img.depth[v, u] == pytest.approx((dist - r) * c_cam[2] / dist, rel=0.005)
    assert img.visib_fract == pytest.approx(1.0)

    K, pose, lay, img = _render(target, sur, (6.0, 0.0, 0.0))
    assert img.ids[128, 128] == 1 and img.depth[128, 128] == pytest.approx(3.5 - r, rel=0.005)
    full = img.target_full
    assert full[128, 128] and not (img.ids == 0)[128, 128]
    assert img.visib_fract < 0.95


def test_surroundings_at_or_behind_the_camera_are_left_out(scene):
    _, sur = scene
    pose = look_at_pose(np.array([3.0, 0.0, 0.0]), up=(0.0, 0.0, 1.0))  # inside the other
    assert sur.instances(pose) == []
    pose = look_at_pose(np.array([-6.0, 0.0, 0.0]), up=(0.0, 0.0, 1.0))
    (obj, inst), = sur.instances(pose)
    np.testing.assert_allclose(inst.pose[:, 3], [0.0, 0.0, 8.5], atol=1e-9)
    assert inst.scale == 0.5 and obj.id == "other"


@pytest.mark.parametrize("obj_up, up", [((0, 0, 1), (0, 0, 1)), ((0, 0, 1), (0, 0, -1)),
                                        ((0, 1, 0), (0, 0, 1)), ((1, 2, 3), (-1, 0.5, 0.2))])
def test_upright_stands_the_object_along_up(obj_up, up):
    a = np.asarray(obj_up, float) / np.linalg.norm(obj_up)
    b = np.asarray(up, float) / np.linalg.norm(up)
    for spin in (0.0, 1.0, -2.5):
        R = _upright(a, b, spin)
        assert is_rotation(R)
        np.testing.assert_allclose(R @ a, b, atol=1e-9)


def test_shared_surroundings_change_the_photos_and_nothing_else():
    """`shared_surroundings=1`: every group has 2-4 other objects fixed around the target; the
    target and the query poses are the default's (the scene has its own random stream; the
    support photos draw no per-view clutter, so their later draws move), and the photos
    differ."""
    small = SynthConfig(group_size=4, refiner_support_views=8, refiner_views=4)
    plain = make_generator("refiner", 5, small)
    shared = make_generator("refiner", 5, replace(small, shared_surroundings=1.0))
    a, b = plain(1), shared(1)
    ga, gb = plain.group(0), shared.group(0)
    assert ga.surroundings is None and 2 <= len(gb.surroundings) <= 4
    assert {o.id for o in gb.surroundings.objects} <= {o.id for o in gb.others}
    assert ga.target.id == gb.target.id
    assert len(ga.support) == len(gb.support)
    np.testing.assert_array_equal(a.pose_gt, b.pose_gt)
    np.testing.assert_array_equal(a.pose_init, b.pose_init)
    assert not np.array_equal(ga.support.images[0], gb.support.images[0])
    assert not np.array_equal(a.query, b.query)


def test_detector_scenes_show_the_same_surroundings():
    """A detector query of a shared-scene group shows the group's surroundings and no random
    distractors, on one of the capture's background photos."""
    small = SynthConfig(group_size=4, detector_views=8, shared_surroundings=1.0)
    gen = make_generator("detector", 5, small)
    s = gen(1)
    assert s.n_distractors == 0 and np.all(s.distractor_boxes == -1)
    assert 2 <= len(gen.group(0).surroundings) <= 4
    plain = make_generator("detector", 5, replace(small, shared_surroundings=0.0))(1)
    np.testing.assert_array_equal(s.pose, plain.pose)
    assert not np.array_equal(s.image, plain.image)
