"""Sample generators: determinism, ground truth vs rendered masks, crop geometry, refiner delta."""

from __future__ import annotations

import numpy as np
import pytest

from model_export.synth.mesh import normalise
from model_export.synth.objects import ObjectLibrary, SynthObject
from model_export.synth.render import Instance, silhouette
from model_export.synth.samples import (
    DetectorSample,
    SynthConfig,
    from_arrays,
    make_generator,
    to_arrays,
)
from model_export.synth.shapes import superquadric
from service.geometry import (
    CROP_FILL,
    CROP_SIZE,
    apparent_scale,
    camera_center,
    compose,
    initial_pose,
    project_points,
    ray_crop,
    rot_z,
    rotation_angle,
)
from tests.shared_data import LMO, needs_lmo

SMALL = SynthConfig(group_size=4, detector_views=8, selector_views=12, refiner_support_views=12,
                    refiner_views=4)


class SphereLibrary:
    """A library whose every object is a (textured) sphere: centroids are then exact."""

    def __init__(self) -> None:
        self.photos = ObjectLibrary("train").photos
        rng = np.random.default_rng(0)
        m = superquadric(rng, axes=(1, 1, 1), e1=1.0, e2=1.0, res=(48, 96), deform=False)
        m.texture = (rng.integers(60, 200, (64, 64, 3))).astype(np.uint8)
        self.obj = SynthObject("sphere", normalise(m), {})

    def sample_id(self, rng):
        return f"s{int(rng.integers(10))}"

    def get(self, object_id):
        return self.obj


@pytest.fixture(scope="module")
def gens():
    return {m: make_generator(m, 7, SMALL) for m in ("detector", "selector", "refiner")}


def _assert_same(a, b):
    da, db = to_arrays(a), to_arrays(b)
    assert da.keys() == db.keys()
    for k in da:
        assert np.array_equal(da[k], db[k]), k


@pytest.mark.parametrize("module", ["detector", "selector", "refiner"])
def test_deterministic_from_seed(gens, module):
    fresh = make_generator(module, 7, SMALL)
    _assert_same(fresh(5), gens[module](5))  # other group first: caches don't matter
    _assert_same(fresh(1), gens[module](1))
    other = make_generator(module, 8, SMALL)(1)
    img = "image" if module == "detector" else "query"
    assert not np.array_equal(getattr(other, img), getattr(gens[module](1), img))


def test_detector_gt_matches_rendered_mask(gens):
    g = gens["detector"]
    for i in range(3):
        s = g(i)
        S = s.image.shape[0]
        assert s.image.shape == (512, 512, 3) and s.image.dtype == np.uint8
        full = silhouette(s.K, (S, S), Instance(g.group(i // SMALL.group_size).target.mesh,
                                                s.pose))
        ys, xs = np.nonzero(full)
        x0, y0, x1, y1 = s.box
        # pixel centres covered by the silhouette lie within the projected-vertex box ...
        assert x0 - 1e-6 <= xs.min() and xs.max() <= x1 + 1e-6
        assert y0 - 1e-6 <= ys.min() and ys.max() <= y1 + 1e-6
        # ... and reach it to within a pixel where it is inside the image
        for got, want, lo in ((xs.min(), x0, 0), (ys.min(), y0, 0)):
            if want > lo:
                assert got - want < 1.0
        for got, want in ((xs.max(), x1), (ys.max(), y1)):
            if want < S - 1:
                assert want - got < 1.0
        assert (s.mask <= full).all()  # visible part of the silhouette
        assert s.visib_fract == pytest.approx(s.mask.sum() / full.sum())
        assert s.visib_fract >= 0.5
        if s.mask.any():
            ys, xs = np.nonzero(s.mask)
            assert np.array_equal(s.box_visible, [xs.min(), ys.min(), xs.max(), ys.max()])
        assert np.allclose(s.center, project_points(s.K, s.pose, np.zeros((1, 3)))[0])
        assert s.support.images.shape == (SMALL.detector_views, 128, 128, 3)
        assert np.array_equal(s.support.indices, np.arange(SMALL.detector_views))
        assert s.n_distractors >= 2


def test_detector_center_is_the_sphere_centroid():
    g = make_generator("detector", 3, SynthConfig(occluder_prob=0.0, detector_views=4),
                       library=SphereLibrary())
    checked = 0
    for i in range(6):
        s = g(i)
        full = silhouette(s.K, s.image.shape[1::-1], Instance(g.group(0).target.mesh, s.pose))
        ys, xs = np.nonzero(full)
        if xs.min() == 0 or ys.min() == 0 or xs.max() == 511 or ys.max() == 511:
            continue  # truncated by the canvas border
        checked += 1
        # the silhouette of a sphere is an ellipse centred on the radial line through the
        # projected centre, midway between the images of the rays at theta ± alpha
        f, pp = s.K[0, 0], s.K[:2, 2]
        v = s.center - pp
        rho = np.linalg.norm(v)
        theta = np.arctan(rho / f)
        radius = np.linalg.norm(g.group(0).target.mesh.vertices, axis=1).max()
        alpha = np.arcsin(radius / np.linalg.norm(s.pose[:, 3]))
        mid = f * (np.tan(theta + alpha) + np.tan(theta - alpha)) / 2
        expected = pp + (v / rho if rho > 0 else 0) * mid
        assert np.hypot(xs.mean() - expected[0], ys.mean() - expected[1]) < 0.5
        assert np.hypot(xs.mean() - s.center[0], ys.mean() - s.center[1]) < 0.05 * rho + 1
    assert checked >= 3


def test_detector_scale_matches_crop_geometry(gens):
    for i in range(4):
        s = gens["detector"](i)
        lo, hi = SMALL.query_scale_log2
        assert 2 ** lo - 1e-9 <= s.scale <= 2 ** hi + 1e-9
        assert s.scale == pytest.approx(apparent_scale(s.K, s.pose), rel=1e-12)
        w = ray_crop(s.K, s.center, s.scale)
        pc = w.pose_to_crop(s.pose)
        # the ray crop at the gt centre and scale puts the object centre at the principal point
        # and makes the unit sphere's diameter span CROP_FILL * CROP_SIZE pixels along the ray
        assert np.allclose(project_points(w.K, pc, np.zeros((1, 3)))[0], w.K[:2, 2], atol=1e-9)
        assert w.K[0, 0] * 2.0 / np.linalg.norm(pc[:, 3]) == pytest.approx(CROP_FILL * CROP_SIZE)
        # and the support crops are the same geometry: object spans 0.95*128 there too
        for K, P in zip(s.support.K, s.support.poses, strict=True):
            assert K[0, 0] * 2.0 / np.linalg.norm(P[:, 3]) == pytest.approx(CROP_FILL * CROP_SIZE)


def test_detector_scale_in_rendered_pixels():
    """Sphere target: its warped silhouette in the ray crop has the expected diameter."""
    g = make_generator("detector", 4, SynthConfig(occluder_prob=0.0, detector_views=4),
                       library=SphereLibrary())
    s = g(0)
    w = ray_crop(s.K, s.center, s.scale)
    full = silhouette(s.K, (512, 512), Instance(g.group(0).target.mesh, s.pose))
    crop = w.warp(full.astype(np.float32)) > 0.5
    d = 2 * np.sqrt(crop.sum() / np.pi)
    # from_box normalisation: the unit-radius sphere has radius 1/sqrt(3) of the frame's sphere
    assert d == pytest.approx(CROP_FILL * CROP_SIZE / np.sqrt(3), rel=0.03)


def test_selector_gt_convention(gens):
    g = gens["selector"]
    for i in range(4):
        s = g(i)
        assert s.query.shape == (128, 128, 3)
        sup = s.support
        vi = s.view_index
        dq = camera_center(s.query_pose)
        dirs = np.stack([camera_center(p) for p in sup.poses])
        cos = dirs @ dq / np.linalg.norm(dirs, axis=1) / np.linalg.norm(dq)
        assert np.allclose(cos, s.view_cos) and vi == int(np.argmax(cos))
        assert abs(s.angle) <= np.pi
        lo, hi = SMALL.selector_rot_deg, SMALL.selector_scale_log2
        assert abs(s.crop_rotation) <= np.radians(lo) + 1e-12
        # query crop ≈ support crop .rotated(angle): R_q ≈ rot_z(angle) R_s, off only by the
        # viewpoint difference
        delta_view = np.arccos(np.clip(cos[vi], -1, 1))
        err = rotation_angle(s.query_pose[:, :3], rot_z(s.angle) @ sup.poses[vi][:, :3])
        assert err <= delta_view + 1e-6
        # and geometry.initial_pose from the crop's centre/scale + (view, angle) recovers the
        # query pose's translation exactly and its rotation up to the viewpoint difference
        P0 = initial_pose(s.query_K, s.query_K[:2, 2], s.scale, sup.poses[vi], sup.K[vi],
                          s.angle)
        assert np.allclose(P0[:, 3], s.query_pose[:, 3], atol=1e-9)
        assert rotation_angle(P0[:, :3], s.query_pose[:, :3]) <= delta_view + 1e-6
        # the crop is the ray crop around the true centre, scaled by 2^U(±0.3)
        assert 2 ** -hi - 1e-9 <= s.scale <= 2 ** hi + 1e-9
        s_img = apparent_scale(s.K_image, s.pose_image)
        w = ray_crop(s.K_image, project_points(s.K_image, s.pose_image, np.zeros((1, 3)))[0],
                     s_img / s.scale).rotated(s.crop_rotation)
        assert np.allclose(w.H / w.H[2, 2], s.crop_H / s.crop_H[2, 2], atol=1e-9)
        assert s.query_mask[60:68, 60:68].any() or s.visib_fract < 0.8


def test_refiner_delta_recovers_true_pose(gens):
    g = gens["refiner"]
    for i in range(4):
        s = g(i)
        assert np.abs(compose(s.delta, s.pose_init) - s.pose_gt).max() < 1e-6
        assert s.support.images.shape == (SMALL.refiner_views, 128, 128, 3)
        # the crop looks at the perturbed pose: its centre at the crop's principal point
        c = project_points(s.query_K, s.pose_init, np.zeros((1, 3)))[0]
        assert np.allclose(c, s.query_K[:2, 2], atol=1e-9)
        # perturbation sizes: scale within 2^±0.3, centre offset of a few crop pixels
        r = apparent_scale(s.query_K, s.pose_gt) / apparent_scale(s.query_K, s.pose_init)
        assert 2 ** -0.3 - 1e-3 <= r <= 2 ** 0.3 + 1e-3
        c_gt = project_points(s.query_K, s.pose_gt, np.zeros((1, 3)))[0]
        assert np.linalg.norm(c_gt - c) < 40
        assert s.init_rot_err_deg < 120
        # aligned supports: each is turned so its in-plane angle to the current pose is ~0
        from service.geometry import inplane_angle
        for P in s.support.poses:
            assert abs(inplane_angle(s.pose_init[:, :3], P[:, :3])) < 1e-9
        # nearest supports by viewpoint of the current (perturbed) pose, best first
        d0 = camera_center(s.pose_init)
        d0 /= np.linalg.norm(d0)
        cos = [camera_center(P) @ d0 / np.linalg.norm(camera_center(P)) for P in s.support.poses]
        assert np.all(np.diff(cos) <= 1e-9)


def test_serialisation_round_trip(gens):
    s = gens["detector"](2)
    back = from_arrays(DetectorSample, to_arrays(s))
    _assert_same(s, back)
    assert isinstance(back.object_id, str) and isinstance(back.index, int)


def test_support_set_is_fps_ordered_and_service_compatible(gens):
    from service.geometry import farthest_point_sampling
    from service.support import manifest_for

    grp = gens["selector"].group(0)
    sup = grp.support
    n = len(sup)
    assert n == SMALL.selector_views
    order = farthest_point_sampling(np.stack([camera_center(p) for p in sup.poses]), n,
                                    start=0, directions=True)
    assert np.array_equal(order, np.arange(n))  # every prefix is an FPS prefix
    ss = sup.to_support_set(grp.target)
    manifest_for(ss)  # validates K and poses
    for v, P in zip(ss.views, sup.poses, strict=True):
        assert np.allclose(ss.frame.normalise_pose(v.pose), P)
    assert np.allclose(ss.frame.up, grp.target.up)


def test_refiner_start_from_support_views():
    cfg = SynthConfig(group_size=2, refiner_support_views=8, refiner_views=3,
                      refiner_start="support", refiner_nearest=4)
    s = make_generator("refiner", 2, cfg)(0)
    assert 0 <= s.start_view < 8
    assert np.abs(compose(s.delta, s.pose_init) - s.pose_gt).max() < 1e-6


@needs_lmo
def test_named_targets_replace_only_the_target():
    """`SynthConfig.targets` (diagnostics) puts the named meshes in turn in the groups' scenes;
    the other objects of each scene are the ones the default draw gives."""
    from dataclasses import replace

    can = f"ply:{LMO / 'models' / 'obj_000005.ply'}"
    named = make_generator("detector", 7, replace(SMALL, targets=(can, "hope:obj_000001")))
    plain = make_generator("detector", 7, SMALL)
    assert [named.group(g).target.id for g in range(3)] == [can, "hope:obj_000001", can]
    for g in range(3):
        assert [o.id for o in named.group(g).others] == [o.id for o in plain.group(g).others]
    sample = named(0)
    assert sample.object_id == can and sample.mask.any()


def test_refiner_scale_from_crop_decouples_crop_scale_from_its_error():
    """`refiner_scale_from_crop`: the crop's scale stays inside `query_scale_log2` and its
    error inside ±`refiner_scale_log2` (the default perturbs a true scale drawn in the range,
    so the crop's scale can leave it by the error)."""
    from dataclasses import replace

    cfg = replace(SMALL, refiner_scale_from_crop=True, query_scale_log2=(-0.2, 0.2),
                  refiner_scale_log2=0.3)
    crop, err = [], []
    for i in range(12):
        s = make_generator("refiner", 3, cfg)(i)
        sp = apparent_scale(s.K_image, s.pose_init_image)
        crop.append(np.log2(sp))
        err.append(np.log2(sp / apparent_scale(s.K_image, s.pose_gt_image)))
        assert np.abs(compose(s.delta, s.pose_init) - s.pose_gt).max() < 1e-6
    crop, err = np.array(crop), np.array(err)
    assert np.all(np.abs(crop) <= 0.2 + 1e-6)
    assert np.all(np.abs(err) <= 0.3 + 1e-6) and err.std() > 0.05
    # the true scale leaves the range where the error is large
    assert np.abs(crop - err).max() > 0.25


def test_crop_effects_change_only_the_query_crop():
    """`crop_effects` runs camera effects on the selector/refiner query crop at crop size: with
    blur always on, the same sample is the same scene, softer (less Laplacian energy), with
    the same pose and supports; the default (`EffectConfig.none`) draws nothing."""
    from dataclasses import replace

    import cv2

    from model_export.synth.augment import EffectConfig

    assert not EffectConfig.none().active and EffectConfig().active
    soft = replace(SMALL, crop_effects=replace(EffectConfig.none(), blur_prob=1.0,
                                               blur_sigma=(2.0, 2.0)))
    a, b = make_generator("refiner", 5, SMALL)(1), make_generator("refiner", 5, soft)(1)
    assert np.array_equal(a.pose_gt, b.pose_gt) and np.array_equal(a.query_mask, b.query_mask)
    assert np.array_equal(a.support.images, b.support.images)

    def energy(img):
        return cv2.Laplacian(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cv2.CV_64F).var()

    assert energy(b.query) < 0.5 * energy(a.query)
    assert np.abs(b.query.astype(int) - cv2.GaussianBlur(a.query, (0, 0), 2.0)).max() <= 1


def test_refiner_grey_box_greys_both_sides_outside_the_extent_box():
    """`refiner_grey_box`: the same scene, with the query crop greyed outside the target's
    extent box at the starting pose and each support crop outside it at its own pose, as
    the runtime's `grey_surroundings` does; the override is part of the input format, so
    validation applies it too."""
    from dataclasses import replace

    from model_export.synth.samples import grey_box
    from model_export.train.data import input_format
    from service.geometry import GREY, hull_mask

    gen = make_generator("refiner", 5, SMALL)
    a = gen(1)
    b = make_generator("refiner", 5, replace(SMALL, refiner_grey_box=1.1))(1)
    assert np.array_equal(a.pose_init, b.pose_init) and np.array_equal(a.pose_gt, b.pose_gt)
    box = grey_box(gen.group(0).target, 1.1)
    v = gen.group(0).target.mesh.vertices
    np.testing.assert_allclose(box.max(0) - box.min(0), 1.1 * (v.max(0) - v.min(0)))
    sides = [(a.query, b.query, a.query_K, a.pose_init)] + list(zip(
        a.support.images, b.support.images, a.support.K, a.support.poses, strict=True))
    for before, after, K, pose in sides:
        inside = hull_mask(before.shape[:2], K, pose, box)
        assert 0.05 < inside.mean() < 0.95
        np.testing.assert_array_equal(after[inside], before[inside])
        assert np.all(after[~inside] == GREY)
    assert input_format({"refiner_grey_box": 1.1, "mesh_prob": 0.6}) == {"refiner_grey_box": 1.1}
