"""Incremental structure from motion with COLMAP (pycolmap) on XFeat matches.

Every view becomes a PINHOLE camera with its given intrinsics (one rig and frame
each, as COLMAP's feature extractor writes them) in a fresh pycolmap database, with
its keypoints.  Each pair's mutual nearest neighbours are verified by COLMAP's
calibrated two-view geometry (essential matrix RANSAC); pairs with enough inliers
get their two-view geometry written.  `pycolmap.incremental_mapping` then builds
the reconstruction with the principal point held fixed, and the focal length too
unless `refine_focal` says otherwise; the model with the most registered views is
the answer.

COLMAP puts pixel centres at half-integers; the service at integers.  Keypoints and
principal points are shifted by half a pixel on the way in, so poses are unchanged.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from ..features.xfeat import XFeat
from .features import ViewKeypoints, extract_keypoints
from .matching import all_pairs, mutual_nearest

MAX_ALL_PAIRS_VIEWS = 64  # beyond this, all-pairs matching is too slow


@dataclass(frozen=True)
class SfmView:
    image: np.ndarray  # (H, W, 3) RGB uint8
    K: np.ndarray  # (3, 3); fixed unless SfmOptions.refine_focal
    mask: np.ndarray | None = None  # (H, W), keypoints kept where > 0


@dataclass(frozen=True)
class SfmOptions:
    keypoints: int = 4096  # XFeat keypoints per view
    min_similarity: float = 0.82  # cosine floor of a mutual nearest neighbour (XFeat's own)
    ratio: float = 0.9  # Lowe's ratio test on top (1: off)
    max_error_px: float = 4.0  # RANSAC threshold of the two-view verification
    ransac_trials: int = 2000  # most RANSAC iterations per pair (COLMAP's default: 10,000)
    min_inliers: int = 25  # verified matches for a pair to count
    refine_focal: bool = False  # let bundle adjustment refine each view's focal length
    threads: int = -1  # COLMAP threads (-1: all cores)
    seed: int = 0  # COLMAP's random seed (runs repeat exactly with one thread)
    verbose: bool = False  # COLMAP's progress log on stderr


@dataclass
class SfmResult:
    poses: list[np.ndarray | None]  # per input view: SfM frame -> camera (3x4), None unregistered
    points: np.ndarray  # (P, 3) 3D points, SfM frame
    K: list[np.ndarray]  # per input view: the intrinsics used (refined with `refine_focal`)
    pairs_verified: int  # view pairs that passed the two-view verification
    models: int  # reconstructions COLMAP made (disconnected parts)
    timing_s: dict[str, float] = field(default_factory=dict)

    @property
    def registered(self) -> np.ndarray:
        return np.array([p is not None for p in self.poses])


def _camera(K: np.ndarray, shape: tuple[int, ...]) -> pycolmap.Camera:
    K = np.asarray(K, float)
    cam = pycolmap.Camera(model="PINHOLE", width=int(shape[1]), height=int(shape[0]),
                          params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])
    cam.has_prior_focal_length = True  # calibrated: the verifier tries E as well as F
    return cam


def _calibration(cam: pycolmap.Camera) -> np.ndarray:
    """The 3x3 K of a PINHOLE camera, pixel centres back at integers."""
    fx, fy, cx, cy = cam.params
    return np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])


def _write_views(db: pycolmap.Database, views: list[SfmView],
                 feats: list[ViewKeypoints]) -> tuple[list[int], list[pycolmap.Camera]]:
    image_ids, cameras = [], []
    for i, (view, f) in enumerate(zip(views, feats, strict=True)):
        cam = _camera(view.K, view.image.shape)
        cam.camera_id = db.write_camera(cam)
        rig = pycolmap.Rig()
        rig.add_ref_sensor(cam.sensor_id)
        rig_id = db.write_rig(rig)
        image = pycolmap.Image(name=f"{i:04d}", camera_id=cam.camera_id)
        image.image_id = db.write_image(image)
        frame = pycolmap.Frame()
        frame.rig_id = rig_id
        frame.add_data_id(image.data_id)
        db.write_frame(frame)
        db.write_keypoints(image.image_id, (f.keypoints + 0.5).astype(np.float32))
        image_ids.append(image.image_id)
        cameras.append(cam)
    return image_ids, cameras


def _match_and_verify(db: pycolmap.Database, feats: list[ViewKeypoints], image_ids: list[int],
                      cameras: list[pycolmap.Camera], opts: SfmOptions) -> int:
    tvg_opts = pycolmap.TwoViewGeometryOptions()
    tvg_opts.min_num_inliers = opts.min_inliers
    tvg_opts.ransac.max_error = opts.max_error_px
    tvg_opts.ransac.max_num_trials = opts.ransac_trials
    tvg_opts.ransac.random_seed = opts.seed
    verified = 0
    for i, j in all_pairs(len(feats)):
        m = mutual_nearest(feats[i].descriptors, feats[j].descriptors, opts.min_similarity,
                           opts.ratio)
        if len(m) < opts.min_inliers:
            continue
        db.write_matches(image_ids[i], image_ids[j], m)
        tvg = pycolmap.estimate_calibrated_two_view_geometry(
            cameras[i], feats[i].keypoints + 0.5, cameras[j], feats[j].keypoints + 0.5, m,
            tvg_opts)
        if len(tvg.inlier_matches) >= opts.min_inliers:
            db.write_two_view_geometry(image_ids[i], image_ids[j], tvg)
            verified += 1
    return verified


def _mapper_options(opts: SfmOptions) -> pycolmap.IncrementalPipelineOptions:
    o = pycolmap.IncrementalPipelineOptions()
    o.ba_refine_focal_length = opts.refine_focal
    o.ba_refine_principal_point = False
    o.ba_refine_extra_params = False
    o.mapper.abs_pose_refine_focal_length = opts.refine_focal
    o.mapper.abs_pose_refine_extra_params = False
    o.extract_colors = False
    o.min_model_size = 3
    o.min_num_matches = opts.min_inliers
    o.num_threads = opts.threads
    o.random_seed = opts.seed
    return o


def estimate_poses(views: list[SfmView], options: SfmOptions | None = None, *,
                   xfeat: XFeat | None = None) -> SfmResult:
    """Poses of `views` (2..64) in one SfM frame; views outside the largest model are None."""
    opts = options or SfmOptions()
    if not 2 <= len(views) <= MAX_ALL_PAIRS_VIEWS:
        raise ValueError(f"need 2..{MAX_ALL_PAIRS_VIEWS} views, got {len(views)}")
    timing = {}
    t0 = time.perf_counter()
    feats = extract_keypoints([v.image for v in views], opts.keypoints,
                              masks=[v.mask for v in views], xfeat=xfeat)
    timing["features"] = time.perf_counter() - t0
    with tempfile.TemporaryDirectory(prefix="cas6d-sfm-") as tmp:
        tmp = Path(tmp)
        db = pycolmap.Database.open(tmp / "database.db")
        try:
            t0 = time.perf_counter()
            image_ids, cameras = _write_views(db, views, feats)
            verified = _match_and_verify(db, feats, image_ids, cameras, opts)
            timing["matching"] = time.perf_counter() - t0
        finally:
            db.close()
        t0 = time.perf_counter()
        (tmp / "images").mkdir()
        (tmp / "sparse").mkdir()
        level = pycolmap.logging.minloglevel
        pycolmap.logging.minloglevel = level if opts.verbose else max(level, 1)  # warnings up
        try:
            models = pycolmap.incremental_mapping(tmp / "database.db", tmp / "images",
                                                  tmp / "sparse", _mapper_options(opts))
        finally:
            pycolmap.logging.minloglevel = level
        timing["mapping"] = time.perf_counter() - t0
    poses: list[np.ndarray | None] = [None] * len(views)
    Ks = [np.asarray(v.K, float) for v in views]
    points = np.zeros((0, 3))
    if models:
        best = max(models.values(), key=lambda r: r.num_reg_images())
        index_of = {iid: k for k, iid in enumerate(image_ids)}
        for iid, image in best.images.items():
            if image.has_pose:
                k = index_of[iid]
                poses[k] = np.asarray(image.cam_from_world().matrix(), float)
                Ks[k] = _calibration(best.cameras[image.camera_id])
        points = np.array([p.xyz for p in best.points3D.values()], float).reshape(-1, 3)
    return SfmResult(poses, points, Ks, verified, len(models), timing)
