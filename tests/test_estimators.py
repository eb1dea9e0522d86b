"""Classical baselines: nearest-view (synthetic round trips) and sift-pnp (real LM-O frames)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from service.estimators import EstimatorOptions, PoseEstimate, available, build_estimator
from service.geometry import (
    ObjectFrame,
    look_at_pose,
    make_pose,
    project_points,
    rot_z,
    rotation_angle,
)
from service.support import SupportSet, SupportView

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
LMO = SHARED / "data" / "lmo"

K_SYN = np.array([[320.0, 0.0, 160.0], [0.0, 320.0, 120.0], [0.0, 0.0, 1.0]])
_W, _H = 320, 240


# -- a tiny painter's renderer: a textured box on a cluttered background ---------------------

def _texture(seed: int, size: int = 64) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tex = np.full((size, size, 3), rng.integers(60, 230, 3), np.uint8)
    for _ in range(12):
        c = tuple(int(v) for v in rng.integers(0, 256, 3))
        p = tuple(int(v) for v in rng.integers(0, size, 2))
        cv2.circle(tex, p, int(rng.integers(3, 12)), c, -1)
    cv2.rectangle(tex, (4, 4), (size - 5, size - 5), (20, 20, 20), 2)
    return tex


_FACES = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
_HALF = np.array([0.45, 0.35, 0.55])  # box half sizes inside the unit sphere
_VERTS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * _HALF
_TEXTURES = [_texture(100 + i) for i in range(6)]


def render(pose: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.full((_H, _W, 3), 110, np.uint8)
    for _ in range(50):  # background clutter, different in every image
        c = tuple(int(v) for v in rng.integers(0, 256, 3))
        cv2.circle(img, (int(rng.integers(0, _W)), int(rng.integers(0, _H))),
                   int(rng.integers(3, 14)), c, -1)
    cam = _VERTS @ pose[:, :3].T + pose[:, 3]
    uv = project_points(K_SYN, pose, _VERTS)
    centre = pose[:, 3]
    for f, idx in enumerate(_FACES):
        idx = list(idx)
        normal = np.cross(cam[idx[1]] - cam[idx[0]], cam[idx[3]] - cam[idx[0]])
        face_c = cam[idx].mean(0)
        # visible when the outward normal faces the camera
        outward = normal if normal @ (face_c - centre) > 0 else -normal
        if outward @ face_c >= 0:
            continue
        tex = _TEXTURES[f]
        s = tex.shape[0] - 1
        src = np.float32([[0, 0], [s, 0], [s, s], [0, s]])
        H = cv2.getPerspectiveTransform(src, uv[idx].astype(np.float32))
        warped = cv2.warpPerspective(tex, H, (_W, _H))
        mask = cv2.warpPerspective(np.full(tex.shape[:2], 255, np.uint8), H, (_W, _H))
        img[mask > 127] = warped[mask > 127]
    return img


def synthetic_support(n: int = 16) -> SupportSet:
    frame = ObjectFrame(np.zeros(3), 2.0, np.array([0.0, 0.0, 1.0]))
    views = []
    for i in range(n):
        az = 2 * np.pi * i / n
        el = np.radians(15 + 20 * (i % 3))
        d = 5.0 + 0.6 * (i % 2)
        eye = d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        pose = look_at_pose(eye, (0.05 * (i % 3), -0.05 * (i % 2), 0.0), (0.0, 0.0, 1.0))
        views.append(SupportView(render(pose, seed=i), K_SYN.copy(), pose, f"{i:03d}"))
    return SupportSet("box", frame, views, "u")


@pytest.fixture(scope="module")
def syn_support() -> SupportSet:
    return synthetic_support()


@pytest.fixture(scope="module")
def nearest(syn_support):
    return build_estimator("nearest-view", syn_support)


def _rot_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(rotation_angle(a[:3, :3], b[:3, :3])))


def _depth_rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(abs(np.linalg.norm(a[:, 3]) / np.linalg.norm(b[:, 3]) - 1.0))


# -- registry ---------------------------------------------------------------------------------

def test_both_registered_and_constructible(syn_support):
    names = available()
    assert "nearest-view" in names and "sift-pnp" in names
    for name in ("nearest-view", "sift-pnp"):
        est = build_estimator(name, syn_support, EstimatorOptions(top_k=2))
        assert est.name == name
        out = est.estimate(syn_support.views[0].image, K_SYN)
        assert isinstance(out, PoseEstimate)
        assert "total" in out.timing_ms
        if out.pose is not None:
            assert out.pose.shape == (3, 4)
            assert out.box is not None and out.box.shape == (4,)
            assert 1 <= len(out.candidates) <= 2


# -- nearest-view -------------------------------------------------------------------------------

@pytest.mark.parametrize("k", [0, 5, 10])
def test_nearest_view_recovers_a_support_view(nearest, syn_support, k):
    view = syn_support.views[k]
    out = nearest.estimate(view.image, view.K)
    assert out.found
    assert out.candidates[0].view_index == k
    assert _rot_deg(out.pose, view.pose) < 3.0
    assert _depth_rel(out.pose, view.pose) < 0.04
    centre_px = project_points(view.K, out.pose, np.zeros((1, 3)))[0]
    assert np.linalg.norm(centre_px - project_points(view.K, view.pose, np.zeros((1, 3)))[0]) < 4
    box = out.box
    assert box[0] < centre_px[0] < box[2] and box[1] < centre_px[1] < box[3]
    assert set(out.timing_ms) >= {"detect", "select", "pose", "total"}


@pytest.mark.parametrize("roll_deg", [-40.0, 30.0])
def test_nearest_view_inplane_angle_sign(nearest, syn_support, roll_deg):
    """A support image with the camera rolled about its axis: the angle must come out right."""
    view = syn_support.views[3]
    R = rot_z(np.radians(roll_deg))
    H = K_SYN @ R @ np.linalg.inv(K_SYN)  # pure camera rotation = homography
    img = cv2.warpPerspective(view.image, H, (_W, _H), borderValue=(110, 110, 110))
    pose = make_pose(R @ view.pose[:, :3], R @ view.pose[:, 3])
    out = nearest.estimate(img, K_SYN)
    assert out.found
    assert out.candidates[0].view_index == 3
    # A wrong sign convention would be off by 2 x roll (60-80 deg).
    assert _rot_deg(out.pose, pose) < 3.0
    assert _depth_rel(out.pose, pose) < 0.05


def test_nearest_view_new_viewpoint(nearest):
    """A view between supports: no refiner, so only within about the support spacing."""
    eye = 5.3 * np.array([np.cos(0.5) * np.cos(0.2), np.cos(0.5) * np.sin(0.2), np.sin(0.5)])
    pose = look_at_pose(eye, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    out = nearest.estimate(render(pose, seed=999), K_SYN)
    assert out.found
    assert _rot_deg(out.pose, pose) < 30.0  # measured 19 deg
    assert _depth_rel(out.pose, pose) < 0.25  # measured 15 %


def test_nearest_view_poses_one_per_view_best_first(nearest, syn_support):
    """`poses` (the cascade's template hypotheses): distinct support views in order of
    similarity, the first being `estimate`'s answer, each in the normalised frame."""
    view = syn_support.views[5]
    found = nearest.locate(view.image, view.K)
    poses = nearest.poses(view.K, found, 4)
    views = [v for _, _, v in poses]
    sims = [s for _, s, _ in poses]
    assert len(set(views)) == 4 and views[0] == 5
    assert sims == sorted(sims, reverse=True)
    out = nearest.estimate(view.image, view.K)
    np.testing.assert_allclose(syn_support.frame.denormalise_pose(poses[0][0]), out.pose)
    assert [c.view_index for c in out.candidates] == views[: len(out.candidates)]


# -- sift-pnp on real LM-O --------------------------------------------------------------------

# Object 5 (can), 32-shot support (design §7 split): well-visible frames where sift-pnp
# works; measured rotation errors 0.5-2.8 deg, mean reprojection errors 0.5-2.4 px.  On
# LM-O as a whole it mostly fails (ADD-0.1d ~ 0-6 %), so this guards the pipeline, not
# a benchmark number.
LMO_FRAMES = (58, 61, 764, 769, 894, 1107)


@pytest.fixture(scope="module")
def lmo_task():
    if not (LMO / "test" / "000002" / "scene_gt.json").exists():
        pytest.skip(f"LM-O data not found under {LMO}")
    from service.datasets import bop

    return bop.prepare_task(LMO, 2, 5, 32)


def test_best_correlation_matches_match_template_per_template():
    from service.estimators.nearest_view import best_correlation

    rng = np.random.default_rng(0)
    cells = rng.random((13, 17, 9), dtype=np.float32)
    templates = [rng.standard_normal((6, 6, 9)).astype(np.float32) for _ in range(5)]
    expected = np.max([cv2.matchTemplate(cells, t, cv2.TM_CCORR) for t in templates], axis=0)
    got = best_correlation(cells, np.stack([t.ravel() for t in templates], axis=1), 6)
    assert got.shape == (8, 12)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    # one window by hand: the best template's sum of products at (y, x) = (2, 3)
    window = cells[2:8, 3:9]
    assert got[2, 3] == pytest.approx(max(float((window * t).sum()) for t in templates),
                                      rel=1e-5)


@pytest.mark.slow
def test_sift_pnp_on_lmo_visible_frames(lmo_task):
    est = build_estimator("sift-pnp", lmo_task.support)
    assert len(est.points) > 100
    by_id = {a.image_id: a for a in lmo_task.queries}
    rot, prj = [], []
    for fid in LMO_FRAMES:
        q = by_id[fid]
        assert q.visib_fract > 0.8
        out = est.estimate(q.read_image(), q.K)
        if out.pose is None:
            rot.append(180.0)
            prj.append(np.inf)
            continue
        rot.append(_rot_deg(out.pose, q.pose))
        pts = lmo_task.obj.points
        prj.append(float(np.linalg.norm(project_points(q.K, out.pose, pts)
                                        - project_points(q.K, q.pose, pts), axis=1).mean()))
        assert out.timing_ms["total"] < 3000
    assert np.median(rot) < 5.0
    assert np.sum(np.asarray(prj) < 5.0) >= 4


def test_sift_pnp_returns_none_without_matches(syn_support):
    est = build_estimator("sift-pnp", syn_support)
    blank = np.full((_H, _W, 3), 128, np.uint8)
    out = est.estimate(blank, K_SYN)
    assert out.pose is None
    assert out.score < 0.3

