"""Incremental structure from motion with COLMAP (pycolmap) on XFeat features.

Every view becomes a PINHOLE camera with its given intrinsics (one rig and frame
each, as COLMAP's feature extractor writes them) in a fresh pycolmap database, with
its keypoints.  The pairs to match are all pairs, or each view's `pairs_per_view`
views with the most mutual nearest neighbours; `verify` matches them (LighterGlue
by default) and keeps those COLMAP's calibrated two-view geometry verifies.
`pycolmap.incremental_mapping` then builds the reconstruction with the principal
point held fixed, and the focal length too unless `refine_focal` says otherwise;
the model with the most registered views is the answer.

The mapper does not see every verified pair at once: one false pair (the front and
back of a near-symmetric object) can fold the whole model.  The first mapping uses
each view's strongest pairs; each later one the pairs the last model supports
(`selection`), until the set stops changing or `growth_rounds` are done.

COLMAP puts pixel centres at half-integers; the service at integers.  Keypoints and
principal points are shifted by half a pixel on the way in, so poses are unchanged.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from ..features.xfeat import XFeat
from .features import ViewKeypoints, extract_keypoints
from .matching import all_pairs, mutual_counts, nearest_pairs
from .selection import MappedModel, SelectionOptions, strongest, supported
from .verify import VerifiedPair, VerifyOptions, verify_pairs

MAX_ALL_PAIRS_VIEWS = 64  # the most views one call takes


@dataclass(frozen=True)
class SfmView:
    image: np.ndarray  # (H, W, 3) RGB uint8
    K: np.ndarray  # (3, 3); fixed unless SfmOptions.refine_focal
    mask: np.ndarray | None = None  # (H, W), keypoints kept where > 0


@dataclass(frozen=True)
class SfmOptions:
    keypoints: int = 1024  # XFeat keypoints per view
    matcher: str = "lighterglue"  # or "mnn" (mutual nearest neighbours)
    pairs_per_view: int = 6  # pairs matched: each view's best by MNN count (n - 1: all)
    retrieval_keypoints: int = 1024  # keypoints per view for those MNN counts
    min_score: float = 0.1  # LighterGlue: a match's assignment probability (its default)
    confident_score: float = 0.5  # LighterGlue: a confident match's probability
    min_confident: int = 10  # LighterGlue: confident inliers a pair needs
    min_similarity: float = 0.82  # MNN: cosine floor (XFeat's own)
    ratio: float = 0.9  # MNN: Lowe's ratio test on top (1: off)
    max_error_px: float = 4.0  # RANSAC threshold of the two-view verification
    ransac_trials: int = 2000  # most RANSAC iterations per pair (COLMAP's default: 10,000)
    min_inliers: int = 15  # verified matches for a pair to count
    seed_pairs: int = 2  # each view's strongest pairs in the first mapping (`selection`)
    growth_rounds: int = 6  # mappings after it with the pairs the last model supports
    min_agreement: float = 0.5  # share of a posed pair's inliers that must fit the model
    pose_agreement_deg: float = 10.0  # one view's PnP rotations from two pairs that agree
    min_pnp_inliers: int = 12  # PnP inliers of a view's pose from one pair
    min_abs_pose_inliers: int = 15  # COLMAP's 2D-3D inliers to register a view (its: 30)
    min_init_inliers: int = 100  # COLMAP's inliers of the initial pair (its default)
    two_view_tracks: bool = True  # triangulate points seen in two views only (COLMAP: no)
    refine_focal: bool = False  # let bundle adjustment refine each view's focal length
    threads: int = -1  # COLMAP threads (-1: all cores)
    seed: int = 0  # COLMAP's random seed (runs repeat exactly with one thread)
    verbose: bool = False  # COLMAP's progress log on stderr

    def verify_options(self) -> VerifyOptions:
        return VerifyOptions(self.matcher, self.min_score, self.confident_score,
                             self.min_confident, self.min_similarity, self.ratio,
                             self.max_error_px, self.ransac_trials, self.min_inliers, self.seed)

    def selection_options(self) -> SelectionOptions:
        return SelectionOptions(self.seed_pairs, self.min_agreement, self.max_error_px,
                                self.pose_agreement_deg, self.min_pnp_inliers)


@dataclass
class SfmResult:
    poses: list[np.ndarray | None]  # per input view: SfM frame -> camera (3x4), None unregistered
    points: np.ndarray  # (P, 3) 3D points, SfM frame
    K: list[np.ndarray]  # per input view: the intrinsics used (refined with `refine_focal`)
    pairs_verified: int  # view pairs that passed the two-view verification
    models: int  # reconstructions COLMAP made (disconnected parts)
    timing_s: dict[str, float] = field(default_factory=dict)
    pairs_matched: int = 0  # view pairs the matcher saw
    pairs_dropped: int = 0  # verified pairs not in the final mapping
    pairs_used: list[tuple[int, int]] = field(default_factory=list)  # in the final mapping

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


def _write_database(path: Path, views: list[SfmView], feats: list[ViewKeypoints],
                    pairs: list[VerifiedPair]) -> list[int]:
    """A COLMAP database of the views, their keypoints and the verified pairs; the image
    id of each view."""
    db = pycolmap.Database.open(path)
    try:
        image_ids = []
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
        for p in pairs:
            db.write_matches(image_ids[p.i], image_ids[p.j], p.matches)
            db.write_two_view_geometry(image_ids[p.i], image_ids[p.j], p.geometry)
    finally:
        db.close()
    return image_ids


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
    o.mapper.abs_pose_min_num_inliers = opts.min_abs_pose_inliers
    o.mapper.init_min_num_inliers = opts.min_init_inliers
    o.triangulation.ignore_two_view_tracks = not opts.two_view_tracks
    o.num_threads = opts.threads
    o.random_seed = opts.seed
    return o


def _map(views: list[SfmView], feats: list[ViewKeypoints], pairs: list[VerifiedPair],
         opts: SfmOptions) -> MappedModel:
    """COLMAP's incremental mapping of the verified pairs; its largest model."""
    poses: list[np.ndarray | None] = [None] * len(views)
    Ks = [np.asarray(v.K, float) for v in views]
    with tempfile.TemporaryDirectory(prefix="cas6d-sfm-") as tmp:
        tmp = Path(tmp)
        image_ids = _write_database(tmp / "database.db", views, feats, pairs)
        (tmp / "images").mkdir()
        (tmp / "sparse").mkdir()
        level = pycolmap.logging.minloglevel
        pycolmap.logging.minloglevel = level if opts.verbose else max(level, 2)  # errors up
        try:
            models = pycolmap.incremental_mapping(tmp / "database.db", tmp / "images",
                                                  tmp / "sparse", _mapper_options(opts))
        finally:
            pycolmap.logging.minloglevel = level
    points = np.zeros((0, 3))
    point_of: list[np.ndarray | None] = [None] * len(views)
    if models:
        best = max(models.values(), key=lambda r: r.num_reg_images())
        row_of = {pid: r for r, pid in enumerate(best.points3D)}
        points = np.array([p.xyz for p in best.points3D.values()], float).reshape(-1, 3)
        index_of = {iid: k for k, iid in enumerate(image_ids)}
        for iid, image in best.images.items():
            if image.has_pose:
                k = index_of[iid]
                poses[k] = np.asarray(image.cam_from_world().matrix(), float)
                Ks[k] = _calibration(best.cameras[image.camera_id])
                point_of[k] = np.array([row_of[p.point3D_id] if p.has_point3D() else -1
                                        for p in image.points2D], np.int64)
    return MappedModel(poses, Ks, points, point_of, len(models))


def _grow(views: list[SfmView], feats: list[ViewKeypoints], verified: list[VerifiedPair],
          opts: SfmOptions) -> tuple[MappedModel, list[VerifiedPair]]:
    """Mappings from each view's strongest pairs through the pairs each model supports,
    until the set of pairs stops changing; the last model and its pairs."""
    seeds = strongest(verified, len(views), opts.seed_pairs)
    used = seeds
    model = _map(views, feats, used, opts)
    for _ in range(opts.growth_rounds):
        nxt = supported(model, feats, verified, seeds, opts.selection_options())
        if {(p.i, p.j) for p in nxt} == {(p.i, p.j) for p in used}:
            break
        used = nxt
        model = _map(views, feats, used, opts)
    return model, used


Progress = Callable[[str, float], None]
PROGRESS_SHARES = {"features": 0.0, "pairs": 0.1, "matching": 0.15, "mapping": 0.9}


def estimate_poses(views: list[SfmView], options: SfmOptions | None = None, *,
                   xfeat: XFeat | None = None, progress: Progress | None = None) -> SfmResult:
    """Poses of `views` (2..64) in one SfM frame; views outside the largest model are None.
    `progress(stage, fraction)`, when given, hears each stage start (`PROGRESS_SHARES`)
    and each matched pair, the fraction of the whole done (rough shares of the time)."""
    opts = options or SfmOptions()
    if not 2 <= len(views) <= MAX_ALL_PAIRS_VIEWS:
        raise ValueError(f"need 2..{MAX_ALL_PAIRS_VIEWS} views, got {len(views)}")

    def report(stage: str, within: float = 0.0) -> None:
        if progress is not None:
            stages = list(PROGRESS_SHARES)
            start = PROGRESS_SHARES[stage]
            end = (PROGRESS_SHARES[stages[stages.index(stage) + 1]]
                   if stage != stages[-1] else 1.0)
            progress(stage, start + within * (end - start))

    timing = {}
    report("features")
    t0 = time.perf_counter()
    feats = extract_keypoints([v.image for v in views], opts.keypoints,
                              masks=[v.mask for v in views], xfeat=xfeat)
    timing["features"] = time.perf_counter() - t0
    report("pairs")
    t0 = time.perf_counter()
    if opts.pairs_per_view >= len(views) - 1:
        candidates = all_pairs(len(views))
    else:
        counts = mutual_counts([f.descriptors[:opts.retrieval_keypoints] for f in feats],
                               opts.min_similarity)
        candidates = nearest_pairs(counts, opts.pairs_per_view)
    timing["pairs"] = time.perf_counter() - t0
    report("matching")
    t0 = time.perf_counter()
    sizes = [(v.image.shape[1], v.image.shape[0]) for v in views]
    cameras = [_camera(v.K, v.image.shape) for v in views]
    verified = verify_pairs(feats, sizes, cameras, candidates, opts.verify_options(),
                            lambda k: report("matching", k / len(candidates)))
    timing["matching"] = time.perf_counter() - t0
    report("mapping")
    t0 = time.perf_counter()
    model, used = _grow(views, feats, verified, opts)
    timing["mapping"] = time.perf_counter() - t0
    return SfmResult(model.poses, model.points, model.Ks, len(verified), model.models, timing,
                     len(candidates), len(verified) - len(used), [(p.i, p.j) for p in used])
