"""Poses from real-photo features and the support set's geometry (XFeat + triangulation + PnP).

Prepare (per object): every support view is cut as a look-at crop of the object
sphere (`crop_size` px, the sphere spanning `fill` of it), XFeat finds keypoints
inside the sphere, and `features.sparse_model` matches nearby views under their
known epipolar geometry and triangulates the tracks into a sparse model of
the object (points inside the extent box only, so the scene around it is left out);
`features.point_refinement` then moves each point, and re-reads its descriptor, so that
the dense maps of the support views looking at it agree (triangulated keypoints sit
outside the surface on average, which the featuremetric stages would read as depth).

Query:

1. **Proposals**: object centres and sizes from the learned detector (its
   strongest heat-map peak) and from `nearest-view`'s template detection (its
   refined best and its raw peak); the learned detector runs beside the template
   detector, and each proposal's hypothesis starts as soon as it is known.
2. **Hypotheses**: for each proposal, a ray crop at the supports' scale, XFeat,
   matching to the model's descriptors, PnP by OpenCV's USAC (MAGSAC++ scoring, which
   holds at the low inlier ratios that clutter leaves); and `nearest-view`'s pose at its
   refined detection (its most similar support view, turned and scaled to the detection),
   which holds where the sparse matches do not (few model points, weak texture).  Each
   hypothesis is a candidate.
3. **Verification**: a candidate's score is the share of the model points it
   should see (points observed by support views near its viewing direction)
   whose dense XFeat descriptor in a crop cut at the candidate's pose agrees
   with the point's descriptor.  Only the object's projected points are read,
   never the photo around them.
4. **Cascade** (the best `top_k` candidates, those verified at least `refine_share` of the
   best one's score, three stages coarse to fine): a PnP
   stage re-cuts the crop at the current pose and matches keypoints only to model
   points projecting within `stage_radii` (24 crop px) of where that pose puts
   them; then two featuremetric stages (`features.featuremetric`) move the pose
   so that XFeat's dense descriptors at the projected model points agree with
   the points' own, on a 320-px crop (descriptor stride 8 px) and a 640-px crop
   (stride 4 px of the 320-px crop): the search narrows from a 24-px match radius
   to one 8-px descriptor cell, then to half of one.
   The featuremetric stages pin the depth down far better than sparse matches.
   A refined pose is kept only when its verification score is not lower.
5. **Best of K** by the verification share read in the last featuremetric stage's
   finer map (stride 4 px of the 320-px crop; it tells a right pose from a near one
   better than the 320-px crop's share), averaged with the candidates that converged
   to the same solution (within `consensus_deg` and `consensus_depth`); below
   `min_score` of the chosen candidate's verification score the object counts as not
   found (the candidates are still returned).

A query's `prior_pose` (one or more poses) replaces steps 1-2: the given poses are the
hypotheses.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import IO

import numpy as np
from pydantic import Field

from ..cascade.prepare import PreparedSupport
from ..features.featuremetric import align
from ..features.point_refinement import DenseView, refine_points
from ..features.sparse_model import (
    SparseModel,
    ViewFeatures,
    build_sparse_model,
    match_to_model,
    mnn_pair_matcher,
    pnp,
    view_pairs,
)
from ..features.xfeat import MANIFEST_NAME, MODELS, XFeat, sample_map
from ..geometry import (
    CROP_FILL,
    CROP_SIZE,
    CropWarp,
    camera_center,
    camera_centers,
    crop_disk_mask,
    grey_outside_box,
    mean_pose,
    object_crop,
    project_points,
    ray_crop,
    rotation_angle,
)
from ..support import SupportSet
from .base import (
    Candidate,
    Estimator,
    EstimatorOptions,
    EstimatorParams,
    PoseEstimate,
    register,
)
from .learned_cascade import OnnxCascadeEstimator
from .nearest_view import NearestViewEstimator, extent_corners, projected_box


class FeatureCascadeOptions(EstimatorParams):
    crop_size: int = Field(320, ge=64, le=1024, description="look-at crop side, px (a "
                                                              "multiple of 32)")
    fill: float = Field(0.8, gt=0, le=1, description="share of the crop the object sphere "
                                                      "spans (supports and queries)")
    support_keypoints: int = Field(1024, ge=16, le=8192, description="XFeat keypoints per "
                                                                      "support crop")
    query_keypoints: int = Field(1024, ge=16, le=8192, description="XFeat keypoints per "
                                                                    "query crop")
    threshold: float = Field(0.02, gt=0, lt=1, description="XFeat keypoint heat threshold")
    neighbours: int = Field(8, ge=1, le=64, description="support views each view is matched "
                                                         "with")
    min_pair_deg: float = Field(3.0, ge=0, le=90, description="smallest angle between two "
                                                               "matched support views")
    max_pair_deg: float = Field(45.0, gt=0, le=180, description="largest angle between two "
                                                                 "matched support views")
    ratio: float = Field(0.9, gt=0, le=1, description="ratio test between support views")
    epipolar_px: float = Field(3.0, gt=0, description="Sampson distance gate of support "
                                                       "matches, crop px")
    reproj_px: float = Field(2.0, gt=0, description="triangulation reprojection gate, crop px")
    box_margin: float = Field(0.05, ge=-1, le=1, description="model points are kept inside "
                              "the extent box widened by this share of its size (< 0: "
                              "inside the sphere only)")
    min_views: int = Field(2, ge=2, le=64, description="observations a model point needs")
    point_rounds: int = Field(3, ge=0, le=10, description="featuremetric adjustments of the "
                              "model points over the support views' dense maps, the "
                              "descriptors re-read between two (0: the points as "
                              "triangulated)")
    point_cone_deg: float = Field(50.0, gt=0, le=180, description="support views a point is "
                                  "adjusted over: those within this angle of its observing "
                                  "views' mean direction")
    query_ratio: float = Field(0.95, gt=0, le=1, description="ratio test of query matches")
    ransac_px: float = Field(6.0, gt=0, description="PnP RANSAC threshold, crop px")
    ransac_iters: int = Field(2000, ge=10, le=100_000, description="PnP RANSAC iterations")
    stage_ransac_iters: int = Field(300, ge=10, le=100_000, description="PnP RANSAC "
                                    "iterations in the cascade stages (matches gated by "
                                    "the stage radius are mostly inliers)")
    min_inliers: int = Field(8, ge=4, description="PnP inliers a pose needs")
    proposals: int = Field(1, ge=0, le=16, description="raw template peaks tried besides the "
                                                        "refined detection")
    template_poses: int = Field(1, ge=0, le=16, description="`nearest-view`'s poses at its "
                                "refined detection (its most similar support views) taken "
                                "as hypotheses beside the PnP ones")
    learned_peaks: int = Field(1, ge=0, le=16, description="learned detector peaks; with "
                               "more than one, the one its selector verifies first is the "
                               "proposal (1: the strongest peak; 0: the learned detector is "
                               "off)")
    refine_share: float = Field(0.5, ge=0, le=1, description="hypotheses verified below this "
                                "share of the best one's score are not refined")
    stage_radii: tuple[float, ...] = Field((24.0,), description="per PnP stage, "
                                           "how far (crop px) a keypoint may lie from a model "
                                           "point's projection to match it")
    verify_views_deg: float = Field(35.0, gt=0, le=180, description="model points verified: "
                                    "those seen by support views this close to the pose's "
                                    "viewing direction")
    verify_cos: float = Field(0.8, gt=-1, lt=1, description="descriptor cosine a verified "
                                                             "point must reach")
    featuremetric_iters: int = Field(30, ge=0, le=500, description="function evaluations of "
                                     "the featuremetric alignment after the stages (0: off)")
    featuremetric_sizes: tuple[int, ...] = Field((320, 640), description="crop side (px) of each "
                                                 "featuremetric stage after the PnP stages")
    featuremetric_scale: float = Field(0.3, gt=0, description="robust loss scale of the "
                                       "featuremetric residuals (descriptor units)")
    consensus_deg: float = Field(15.0, ge=0, le=180, description="candidates within this "
                                 "rotation (and `consensus_depth`) of the best are averaged "
                                 "with it (0: the best alone)")
    consensus_depth: float = Field(0.1, ge=0, le=1, description="largest relative depth "
                                   "difference of a candidate averaged with the best")
    min_score: float = Field(0.25, ge=0, le=1, description="the chosen candidate's verification "
                             "score below which the object counts as not found "
                             "(docs/model.md, confidence)")
    parallel: int = Field(2, ge=1, le=16, description="pool threads the independent steps "
                          "of a query (the learned detector beside the template detector, "
                          "the hypotheses, the K refinements) run on beside the query's own "
                          "thread; 1: one after the other")
    threads: int | None = Field(None, ge=1, le=256, description="onnxruntime threads")
    spinning: bool = Field(False, description="let onnxruntime's idle threads spin")


FORMAT_VERSION = 3
log = logging.getLogger(__name__)


@functools.cache
def _pool(workers: int) -> ThreadPoolExecutor | None:
    """One thread pool per size, shared by the estimators of every object (no pool for 1).
    Its tasks never wait on the pool themselves, so queries in flight together cannot
    deadlock it."""
    return None if workers <= 1 else ThreadPoolExecutor(workers, thread_name_prefix="cascade")


def consensus(stage_lists: list[list[np.ndarray]], max_deg: float,
              max_depth: float) -> list[np.ndarray]:
    """The answer after each stage from candidates ranked best first (each a list of
    poses, one per stage): the best one's pose averaged (`mean_pose`) with those whose
    final pose lies within `max_deg` of its rotation and `max_depth` (relative) of its
    depth.  Candidates from different proposals that converge to one solution land at
    slightly different depths and rotations; their mean is closer to the truth than the
    best one alone (docs/model.md)."""
    best = stage_lists[0][-1]
    agree = [s for s in stage_lists
             if len(s) == len(stage_lists[0]) and s[-1][2, 3] > 0 < best[2, 3]
             and np.degrees(rotation_angle(s[-1][:, :3], best[:, :3])) <= max_deg
             and abs(np.log(s[-1][2, 3] / best[2, 3])) <= max_depth]
    if len(agree) < 2:
        return stage_lists[0]
    return [mean_pose([s[i] for s in agree]) for i in range(len(stage_lists[0]))]


def _map_K(K: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """A crop camera's intrinsics in the pixels XFeat's maps are sampled at (the crop resized
    by `scale`, input pixels per resized pixel)."""
    return np.diag([1.0 / scale[0], 1.0 / scale[1], 1.0]) @ K


@dataclass
class FeaturePrepared:
    """What the feature cascade keeps per object: the sparse model, its points' descriptors
    read at each featuremetric crop size other than the model's own (`scaled`), the learned
    detector's prepared support, and the options the model was built with."""

    model: SparseModel
    scaled: dict[int, np.ndarray]  # crop size -> (P, D) unit descriptors
    learned: PreparedSupport | None
    build: str  # JSON of the model-building options

    def save(self, f) -> None:
        arrays = {f"model.{k}": v for k, v in self.model.to_arrays().items()}
        arrays.update({f"scaled.{k}": v for k, v in self.scaled.items()})
        if self.learned is not None:
            arrays.update({f"learned.{k}": v for k, v in self.learned.to_arrays().items()})
        np.savez(f, format_version=FORMAT_VERSION, build=np.asarray(self.build), **arrays)

    @staticmethod
    def load(f) -> FeaturePrepared:
        with np.load(f) as z:
            if int(z["format_version"]) != FORMAT_VERSION:
                raise ValueError(f"feature model format {int(z['format_version'])} is not "
                                 f"{FORMAT_VERSION}; prepare the object again")
            part = {k: {n.split(".", 1)[1]: z[n] for n in z.files if n.startswith(k + ".")}
                    for k in ("model", "scaled", "learned")}
            return FeaturePrepared(SparseModel.from_arrays(part["model"]),
                                   {int(k): np.asarray(v, np.float32)
                                    for k, v in part["scaled"].items()},
                                   PreparedSupport.from_arrays(part["learned"])
                                   if part["learned"] else None, str(z["build"]))


@register("cascade")
class FeatureCascadeEstimator(Estimator):
    Options = FeatureCascadeOptions
    params: FeatureCascadeOptions

    def __init__(self, support: SupportSet, options: EstimatorOptions | None = None) -> None:
        super().__init__(support, options)
        t0 = time.perf_counter()
        self.cfg = self.params
        kept = self.options.prepared
        if not (isinstance(kept, FeaturePrepared) and kept.build == self._build_settings()):
            kept = None
        self.xfeat = XFeat(threads=self.cfg.threads, spinning=self.cfg.spinning)
        # The template detector's local search verifies its two best detections: after the
        # search the best is the first in 93 % of LM-O's first-50 queries and the second in
        # 7 % (docs/experiments.md), and the search is most of that detector's time.
        self.detector = NearestViewEstimator(support, EstimatorOptions(
            top_k=1, extra={"n_candidates": max(2, self.cfg.proposals)}))
        self.learned = None
        if self.cfg.learned_peaks > 0:
            self.learned = OnnxCascadeEstimator(support, EstimatorOptions(
                extra={"threads": self.cfg.threads, "spinning": self.cfg.spinning,
                       "detect_peaks": self.cfg.learned_peaks},
                prepared=None if kept is None else kept.learned))
        self.corners = extent_corners(support)
        self.frame = support.frame
        # the model points' box (the extent widened by `box_margin`), else the cube
        # inscribed in the sphere
        box = self._box()
        self._box_corners = self.corners if box is None else np.array(
            [[x, y, z] for x in (box[0][0], box[1][0]) for y in (box[0][1], box[1][1])
             for z in (box[0][2], box[1][2])])
        poses_n = support.normalised_poses()
        dirs = camera_centers(poses_n)
        self.view_dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        self.model: SparseModel = kept.model if kept is not None else self._build_model(poses_n)
        self.scaled = kept.scaled if kept is not None else {
            size: self._scaled_descriptors(poses_n, size)
            for size in self.cfg.featuremetric_sizes if size != self.cfg.crop_size}
        self.prepared = FeaturePrepared(self.model, self.scaled, None if self.learned is None
                                        else self.learned.prepared, self._build_settings())
        self._pool = _pool(self.cfg.parallel)
        self.build_ms = (time.perf_counter() - t0) * 1000.0

    _BUILD_FIELDS = ("crop_size", "fill", "support_keypoints", "threshold", "neighbours",
                     "min_pair_deg", "max_pair_deg", "ratio", "epipolar_px", "reproj_px",
                     "box_margin", "min_views", "point_rounds", "point_cone_deg",
                     "featuremetric_sizes")

    def _build_settings(self) -> str:
        """The options the sparse model depends on, as kept with it."""
        return json.dumps({k: getattr(self.cfg, k) for k in self._BUILD_FIELDS},
                          sort_keys=True)

    def _build_model(self, poses_n: list[np.ndarray]) -> SparseModel:
        t0 = time.perf_counter()
        views, dense = [], []
        n = len(poses_n)
        for i, (view, pose_n) in enumerate(zip(self.support.views, poses_n, strict=True)):
            warp = self._crop_at(view.K, pose_n)
            maps = self.xfeat.dense(self._crop_image(view.image, warp, pose_n))
            feats = self._features(view.image, warp, self.cfg.support_keypoints, maps=maps)
            pose_c = warp.pose_to_crop(pose_n)
            views.append(ViewFeatures(warp.K, pose_c, feats.keypoints, feats.descriptors))
            dense.append(DenseView(maps[0], _map_K(warp.K, maps[3]), pose_c))
            if (i + 1) % 8 == 0 or i + 1 == n:
                log.info("object %s: features of %d / %d support views (%.1f s)",
                         self.support.id, i + 1, n, time.perf_counter() - t0)
        pairs = view_pairs([v.pose for v in views], self.cfg.neighbours, self.cfg.max_pair_deg,
                           self.cfg.min_pair_deg)
        model = build_sparse_model(
            views, pairs, match_pair=mnn_pair_matcher(self.cfg.ratio, 1.0),
            epipolar_px=self.cfg.epipolar_px, reproj_px=self.cfg.reproj_px,
            min_views=self.cfg.min_views, box=self._box())
        log.info("object %s: %d model points from %d view pairs (%.1f s)", self.support.id,
                 len(model), len(pairs), time.perf_counter() - t0)
        if self.cfg.point_rounds and len(model):
            model = self._adjusted(model, dense)
            log.info("object %s: model points adjusted over the support views (%.1f s)",
                     self.support.id, time.perf_counter() - t0)
        return model

    def _adjusted(self, model: SparseModel, dense: list[DenseView]) -> SparseModel:
        """The model with its points and their descriptors refined over the support views'
        dense maps (`features.point_refinement`)."""
        point_dirs = np.zeros((len(model), 3))
        np.add.at(point_dirs, model.point_of, self.view_dirs[model.view_of])
        point_dirs /= np.linalg.norm(point_dirs, axis=1, keepdims=True) + 1e-12
        points, descriptors = refine_points(model.points, model.point_descriptors, dense,
                                            point_dirs, self.view_dirs,
                                            cone_deg=self.cfg.point_cone_deg,
                                            rounds=self.cfg.point_rounds)
        box = self._box()
        if box is not None:  # a point moved out of the box keeps its triangulated place
            out = np.any((points < box[0]) | (points > box[1]), axis=1)
            points[out], descriptors[out] = model.points[out], model.point_descriptors[out]
        return dataclasses.replace(model, points=points, point_descriptors=descriptors)

    def _scaled_descriptors(self, poses_n: list[np.ndarray], size: int) -> np.ndarray:
        """(P, D) each model point's descriptor as a `size`-px crop sees it: the dense maps
        of the support views' `size`-px crops sampled where the views observed the point
        project it, averaged and renormalised.  XFeat's descriptors change with scale,
        so a featuremetric stage on a larger crop compares the query with these, not with
        the model's own (read at `crop_size`)."""
        m = self.model
        acc = np.zeros(m.point_descriptors.shape, np.float64)
        for v, (view, pose_n) in enumerate(zip(self.support.views, poses_n, strict=True)):
            pts = m.point_of[m.view_of == v]
            if len(pts) == 0:
                continue
            warp = self._crop_at(view.K, pose_n, size)
            desc, _, _, scale = self.xfeat.dense(self._crop_image(view.image, warp, pose_n))
            uv = project_points(warp.K, warp.pose_to_crop(pose_n), m.points[pts])
            np.add.at(acc, pts, sample_map(desc, uv / scale))
        acc /= np.linalg.norm(acc, axis=1, keepdims=True) + 1e-9
        return acc.astype(np.float32)

    # -- the preparation kept by the store ----------------------------------------------------

    @classmethod
    def check_ready(cls) -> None:
        """Load the bundled graphs; raises with the reason when they are unusable."""
        XFeat()
        OnnxCascadeEstimator.check_ready()

    @classmethod
    def prepared_key(cls) -> str:
        """XFeat's and the learned feature stage's sha256 (12 hex digits each)."""
        xfeat = "none"
        with contextlib.suppress(OSError, ValueError, KeyError):
            xfeat = str(json.loads((MODELS / MANIFEST_NAME).read_text())["sha256"])[:12]
        return f"{xfeat}-{OnnxCascadeEstimator.prepared_key()[:12]}"

    def save_prepared(self, f: IO[bytes]) -> None:
        self.prepared.save(f)

    @classmethod
    def load_prepared(cls, f: IO[bytes]) -> FeaturePrepared:
        return FeaturePrepared.load(f)

    def _box(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The uploaded extent box in the normalised frame, widened by `box_margin` of its
        size; None when only the sphere is known."""
        if self.frame.corners is None or self.cfg.box_margin < 0:
            return None
        c = self.frame.normalise_points(self.frame.corners)
        lo, hi = c.min(0), c.max(0)
        pad = self.cfg.box_margin * (hi - lo)
        return lo - pad, hi + pad

    # -- crops and features -------------------------------------------------------------------

    def _crop_at(self, K: np.ndarray, pose_n: np.ndarray, size: int | None = None):
        return object_crop(K, pose_n, up=self.frame.up, size=size or self.cfg.crop_size,
                           fill=self.cfg.fill)

    def _crop_image(self, image: np.ndarray, warp, pose_n: np.ndarray | None) -> np.ndarray:
        """The crop; cut at a pose (a support view's, a candidate's), grey outside the
        projected box of the model points, so the descriptors read the object and what lies
        inside its box, never the scene around it (docs/experiments.md: a ring of 10 % of
        the box around it gained on LM-O's first 50 queries, whose supports share their
        scene, and lost 18 points of ADD(S)-0.1d with that scene greyed)."""
        crop = warp.warp(image)
        if pose_n is None:
            return crop
        uv = project_points(warp.K, warp.pose_to_crop(pose_n), self._box_corners)
        return grey_outside_box(crop, np.r_[uv.min(0), uv.max(0)])

    def _features(self, image: np.ndarray, warp, top_k: int, pose_n: np.ndarray | None = None,
                  maps: tuple | None = None):
        """XFeat keypoints in the crop's disk; `maps`: XFeat's maps of this very crop, when
        already computed."""
        mask = crop_disk_mask(warp, image.shape, 0.5 * warp.size * min(1.0, 1.15 * self.cfg.fill))
        if maps is None:
            maps = self.xfeat.dense(self._crop_image(image, warp, pose_n))
        return self.xfeat.keypoints(maps, top_k, self.cfg.threshold, mask)

    def _maps(self, image: np.ndarray, K: np.ndarray, pose_n: np.ndarray,
              size: int | None = None) -> tuple:
        """XFeat's maps of the `size`-px crop cut at the pose."""
        return self.xfeat.dense(self._crop_image(image, self._crop_at(K, pose_n, size), pose_n))

    # -- hypotheses, verification, refinement -------------------------------------------------

    def _solve(self, feats, warp, points: np.ndarray | None = None, pose_n=None,
               radius: float | None = None, px: float | None = None,
               iters: int | None = None):
        """The pose by PnP (None: too few inliers) from the crop's features matched to the model
        (to `points` only when given);
        with `pose_n` and `radius`, only matches within `radius` crop px of the point's
        projection under `pose_n` are kept."""
        qi, pi = match_to_model(self.model, feats.descriptors, self.cfg.query_ratio, points)
        if pose_n is not None and radius is not None and len(qi):
            proj = project_points(warp.K, warp.pose_to_crop(pose_n), self.model.points[pi])
            near = np.linalg.norm(proj - feats.keypoints[qi], axis=1) < radius
            qi, pi = qi[near], pi[near]
        pose_c, _ = pnp(self.model.points[pi], feats.keypoints[qi], warp.K,
                        px=px or self.cfg.ransac_px, iters=iters or self.cfg.ransac_iters,
                        min_inliers=self.cfg.min_inliers, usac=True)
        return None if pose_c is None else warp.pose_from_crop(pose_c)

    def _visible_points(self, pose_n: np.ndarray) -> np.ndarray:
        d = camera_center(pose_n)
        d = d / (np.linalg.norm(d) + 1e-12)
        near = np.flatnonzero(self.view_dirs @ d >= np.cos(np.radians(self.cfg.verify_views_deg)))
        if len(near) == 0:
            near = np.array([int(np.argmax(self.view_dirs @ d))])
        return np.unique(self.model.point_of[np.isin(self.model.view_of, near)])

    def verify(self, image: np.ndarray, K: np.ndarray, pose_n: np.ndarray,
               maps: tuple | None = None, warp: CropWarp | None = None) -> float:
        """Share of the model points the pose should see whose dense descriptor, in a crop
        cut at the pose (`maps`: its XFeat maps when already computed; with `warp`, the
        maps of that crop instead), agrees with theirs (cosine above `verify_cos`)."""
        if pose_n[2, 3] <= 0 or len(self.model) == 0:
            return 0.0
        pts = self._visible_points(pose_n)
        if len(pts) == 0:
            return 0.0
        cos = self.point_cosines(image, K, pose_n, pts, maps=maps, warp=warp)
        return float(np.mean(cos > self.cfg.verify_cos))

    def point_cosines(self, image: np.ndarray, K: np.ndarray, pose_n: np.ndarray,
                      pts: np.ndarray, size: int | None = None,
                      maps: tuple | None = None,
                      warp: CropWarp | None = None) -> np.ndarray:
        """(len(pts),) cosines between the model points' descriptors (those read at `size`
        for a size with its own, `scaled`) and XFeat's dense map of a `size`-px crop cut at
        the pose, at the points' projections; `maps` and `warp`: the maps of a crop already
        cut (at this pose, or the crop `warp` when given)."""
        if warp is None:
            warp = self._crop_at(K, pose_n, size)
        desc, _, _, scale = maps if maps is not None else self._maps(image, K, pose_n, size)
        uv = project_points(warp.K, warp.pose_to_crop(pose_n), self.model.points[pts])
        own = self.scaled.get(warp.size, self.model.point_descriptors)
        return np.einsum("ij,ij->i", sample_map(desc, uv / scale), own[pts])

    def refine(self, image: np.ndarray, K: np.ndarray, pose_n: np.ndarray,
               maps: tuple | None = None) -> list[np.ndarray]:
        """The pose after each cascade stage.  A PnP stage re-cuts the crop at the current
        pose, matches its keypoints to the model points that pose sees, keeps the matches
        within the stage's radius of their point's projection and solves PnP with a quarter
        of it; a featuremetric stage aligns the dense descriptors (`featuremetric`).
        `maps`: XFeat's maps of the `crop_size` crop cut at `pose_n` (its verification's)."""
        return self._refine(image, K, pose_n, maps)[0]

    def _refine(self, image: np.ndarray, K: np.ndarray, pose_n: np.ndarray,
                maps: tuple | None = None) -> tuple[list[np.ndarray], tuple | None]:
        """`refine`'s poses, and (crop, XFeat maps) of its last featuremetric stage (None
        without one)."""
        out, last = [], None
        radii, sizes = self._stages()
        for r in radii:
            warp = self._crop_at(K, pose_n)
            if maps is None:
                maps = self._maps(image, K, pose_n)
            feats = self._features(image, warp, self.cfg.query_keypoints, pose_n, maps)
            if len(feats) and len(self.model):
                new = self._solve(feats, warp, self._visible_points(pose_n), pose_n, r,
                                  px=max(r / 4.0, 1.5), iters=self.cfg.stage_ransac_iters)
                if new is not None and new[2, 3] > 0:  # its maps serve the next stage
                    pose_n, maps = new, self._maps(image, K, new)
            out.append(pose_n)
        for size in sizes:
            pose_n, last = self._featuremetric(image, K, pose_n, size,
                                               maps if size == self.cfg.crop_size else None)
            maps = None
            out.append(pose_n)
        return out, last

    def _stages(self) -> tuple[tuple[float, ...], tuple[int, ...]]:
        """The PnP stages' radii and the featuremetric stages' crop sizes to run: the first
        `options.stages` of them (all when None)."""
        radii = tuple(self.cfg.stage_radii)
        sizes = tuple(self.cfg.featuremetric_sizes) if self.cfg.featuremetric_iters else ()
        n = self.options.stages
        if n is None:
            return radii, sizes
        return radii[:n], sizes[:max(0, n - len(radii))]

    def featuremetric(self, image: np.ndarray, K: np.ndarray, pose_n: np.ndarray,
                      size: int | None = None) -> np.ndarray:
        """The pose that best aligns the visible model points' descriptors with the query's
        dense XFeat map, in a crop cut at the pose (`features.featuremetric.align`)."""
        return self._featuremetric(image, K, pose_n, size)[0]

    def _featuremetric(self, image: np.ndarray, K: np.ndarray, pose_n: np.ndarray,
                       size: int | None = None,
                       maps: tuple | None = None) -> tuple[np.ndarray, tuple | None]:
        """(`featuremetric`'s pose, (the crop, its XFeat maps)); the pose as it was and None
        when too few model points are visible.  `maps`: XFeat's maps of the `size`-px crop
        cut at the pose, when already computed."""
        pts = self._visible_points(pose_n)
        if len(pts) < 6:
            return pose_n, None
        warp = self._crop_at(K, pose_n, size)
        if maps is None:
            maps = self._maps(image, K, pose_n, size)
        desc, _, _, scale = maps
        K_map = _map_K(warp.K, scale)
        descriptors = self.scaled.get(warp.size, self.model.point_descriptors)
        pose_c = align(desc, K_map, warp.pose_to_crop(pose_n), self.model.points[pts],
                       descriptors[pts],
                       iters=self.cfg.featuremetric_iters,
                       loss_scale=self.cfg.featuremetric_scale)
        return warp.pose_from_crop(pose_c), (warp, maps)

    def _template_proposals(self, image: np.ndarray, K: np.ndarray
                            ) -> tuple[list[tuple[np.ndarray, float]], list[np.ndarray]]:
        """The template detector's proposals, (centre px, sphere diameter px) of its refined
        best and its raw peaks, and its poses at the refined best (`template_poses`)."""
        cands = self.detector.candidates(image, K)
        found = self.detector.locate(image, K, cands=cands)
        out, poses = [], []
        if found is not None:
            out.append((found[1], found[2] * CROP_FILL * CROP_SIZE))
            if self.cfg.template_poses:
                poses = [p for p, _, _ in self.detector.poses(K, found, self.cfg.template_poses)]
        for _, centre, scale in cands[: self.cfg.proposals]:
            out.append((centre, scale * CROP_FILL * CROP_SIZE))
        return out, poses

    def _learned_hypotheses(self, image: np.ndarray, K: np.ndarray) -> list:
        """The hypothesis from the learned detector's strongest peak, or with several
        (`learned_peaks`) the one its selector verifies first; nothing without a peak."""
        pipe, prep = self.learned.pipeline, self.learned.prepared
        dets = pipe.detect(prep, image, peaks=self.cfg.learned_peaks)
        if not dets:
            return []
        best = dets[0] if len(dets) == 1 else pipe.verify(prep, image, K, dets)[0]
        return [self._hypothesis(image, K, (best.center,
                                            best.scale * CROP_FILL * pipe.cfg.crop_size))]

    def _map(self, fn, items: list) -> list:
        """`fn` over `items` in order: with a pool, the first item in the calling thread
        while the pool runs the others, so no thread waits idle on the pool.  Every step is
        deterministic (OpenCV's USAC is seeded per call), so the results do not depend on
        which thread ran them."""
        if self._pool is None or len(items) < 2:
            return [fn(x) for x in items]
        rest = [self._pool.submit(fn, x) for x in items[1:]]
        return [fn(items[0])] + [f.result() for f in rest]

    def _proposed_hypotheses(self, image: np.ndarray, K: np.ndarray,
                             timing: dict[str, float]) -> list[tuple]:
        """The hypotheses from both detectors' proposals (`timing`: detect, the template
        detector's ms, and hypotheses, the rest).  With a pool the learned detector and its
        hypothesis run beside the template detector, whose proposals' hypotheses start as
        soon as it is done."""
        t = time.perf_counter()
        learned = None
        if self.learned is not None and self._pool is not None:
            learned = self._pool.submit(self._learned_hypotheses, image, K)
        props, poses = self._template_proposals(image, K)
        timing["detect"] = (time.perf_counter() - t) * 1000.0
        t = time.perf_counter()
        steps = ([functools.partial(self._hypothesis, image, K, p) for p in props]
                 + [functools.partial(self._verified, image, K, p) for p in poses])
        hyps = self._map(lambda step: step(), steps)
        if self.learned is not None:
            hyps = (learned.result() if learned is not None
                    else self._learned_hypotheses(image, K)) + hyps
        timing["hypotheses"] = (time.perf_counter() - t) * 1000.0
        return [h for h in hyps if h is not None]

    def _hypothesis(self, image: np.ndarray, K: np.ndarray,
                    proposal: tuple[np.ndarray, float]) -> tuple[float, np.ndarray, tuple] | None:
        """(score, pose, the XFeat maps it was verified on) by PnP on a ray crop around a
        proposal; None when PnP fails."""
        centre, diam = proposal
        s = self.cfg.crop_size
        warp = ray_crop(K, centre, diam / (self.cfg.fill * s), size=s)
        pose_n = self._solve(self._features(image, warp, self.cfg.query_keypoints), warp)
        return None if pose_n is None else self._verified(image, K, pose_n)

    def _verified(self, image: np.ndarray, K: np.ndarray,
                  pose_n: np.ndarray) -> tuple[float, np.ndarray, tuple | None]:
        if pose_n[2, 3] <= 0:
            return 0.0, pose_n, None
        maps = self._maps(image, K, pose_n)
        return self.verify(image, K, pose_n, maps), pose_n, maps

    def _refined(self, image: np.ndarray, K: np.ndarray,
                 hyp: tuple[float, np.ndarray, tuple | None]
                 ) -> tuple[float, float, list[np.ndarray]]:
        """(rank, score, [hypothesis pose, pose after each stage]) of one hypothesis; the
        stages' poses are the hypothesis' when the refined pose verifies worse.  The rank
        is the verification share in the last featuremetric stage's finer map, read at the
        kept pose (the score without that stage)."""
        score0, pose0, maps = hyp
        stages, last = self._refine(image, K, pose0, maps)
        if not stages:  # stages = 0: the hypothesis as it is
            return score0, score0, [pose0]
        score = self.verify(image, K, stages[-1])
        poses = [pose0] * (len(stages) + 1) if score < score0 else [pose0, *stages]
        score = max(score, score0)
        if last is None:
            return score, score, poses
        warp, fm_maps = last
        return self.verify(image, K, poses[-1], fm_maps, warp), score, poses

    def estimate(self, image: np.ndarray, K: np.ndarray) -> PoseEstimate:
        K = np.asarray(K, float)
        image = np.asarray(image)
        timing: dict[str, float] = {}
        prior = self.options.prior_pose
        if prior is not None:  # the caller's poses replace the proposals
            t = time.perf_counter()
            hyps = [self._verified(image, K, self.frame.normalise_pose(p))
                    for p in np.asarray(prior, float).reshape(-1, 3, 4)]
            timing["hypotheses"] = (time.perf_counter() - t) * 1000.0
        else:
            hyps = self._proposed_hypotheses(image, K, timing)
        if not hyps:
            timing["total"] = sum(timing.values())
            return PoseEstimate(None, 0.0, timing_ms=timing)

        t = time.perf_counter()
        hyps.sort(key=lambda h: -h[0])
        # a hypothesis far below the best one verifies seldom wins after refinement
        top = [h for h in hyps[: self.options.top_k]
               if h[0] >= self.cfg.refine_share * hyps[0][0]]
        cands = self._map(lambda h: self._refined(image, K, h), top)
        cands.sort(key=lambda c: -c[0])
        score = cands[0][1]
        stages = consensus([c[2] for c in cands], self.cfg.consensus_deg,
                           self.cfg.consensus_depth)
        timing["refine"] = (time.perf_counter() - t) * 1000.0
        timing["total"] = sum(timing.values())
        candidates = [Candidate(self.frame.denormalise_pose(c[2][-1]), c[1]) for c in cands]
        if score < self.cfg.min_score:  # the candidates are kept for the caller to inspect
            return PoseEstimate(None, score, candidates=candidates, timing_ms=timing)
        pose_n = stages[-1]
        pose = self.frame.denormalise_pose(pose_n)
        return PoseEstimate(pose, score, projected_box(K, pose_n, self.corners), candidates,
                            timing, [self.frame.denormalise_pose(p) for p in stages])
