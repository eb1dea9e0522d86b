"""SIFT + PnP (OnePose-style, classical): triangulate a sparse model from the posed supports.

Prepare (per object, normalised frame):

1. SIFT keypoints (RootSIFT descriptors, low contrast threshold) on every
   support image, restricted to a disk around the projected object sphere.
2. Each support view is matched with its nearest views by viewing direction
   (up to `neighbours`, within `max_pair_angle_deg`) by *guided* matching: the
   known relative pose gives the epipolar geometry, and the mutual nearest
   neighbour + ratio test run among epipolar-consistent candidates only.
   Matches are chained into tracks (union-find); a track holding two
   keypoints of one view falls back to its pairwise matches.
3. Tracks are triangulated with all their observations (linear DLT on the
   known projection matrices); observations that reproject badly are dropped,
   and a point is kept when ≥ 2 observations remain, it lies inside the object
   sphere and the rays meet at ≥ 2°.  Every observation's descriptor is kept,
   labelled with its 3D point.

Query: SIFT on the full image, FLANN nearest neighbours in the model's
descriptors with a ratio test against the nearest descriptor of a *different*
3D point (more than `same_point` away), RANSAC PnP (`cv2.solvePnPRansac`,
AP3P) and Levenberg–Marquardt refinement on the inliers.  Fewer than
`min_inliers` inliers -> no pose.  Score = inliers / (inliers + 20).

On LM-O this is weak (few textured points on small objects, wide baselines
between 16-32 supports), as published OnePose numbers on LM-O are.
"""

from __future__ import annotations

import time
from typing import Literal

import cv2
import numpy as np
from pydantic import Field

from ..features.sparse_model import (
    UnionFind,
    guided_matches,
    place_tracks,
    pnp,
    sampson_matrix,
    view_pairs,
)
from ..geometry import (
    CROP_FILL,
    CROP_SIZE,
    apparent_scale,
    camera_centers,
    crop_disk_mask,
    fundamental_matrix,
    object_crop,
    project_points,
    ray_crop,
)
from ..support import SupportSet
from .base import Candidate, Estimator, EstimatorOptions, EstimatorParams, PoseEstimate, register
from .nearest_view import NearestViewEstimator, NearestViewOptions, extent_corners, projected_box


def _gray(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def _root_sift(desc: np.ndarray | None) -> np.ndarray:
    if desc is None or len(desc) == 0:
        return np.zeros((0, 128), np.float32)
    d = desc.astype(np.float32)
    d /= np.abs(d).sum(1, keepdims=True) + 1e-7
    return np.sqrt(d)


class SiftPnPOptions(EstimatorParams):
    """Options of `sift-pnp` (defaults tuned on LM-O)."""

    neighbours: int = Field(10, ge=1, description="support views matched with each view")
    max_pair_angle_deg: float = Field(70.0, gt=0, le=180, allow_inf_nan=False,
                                      description="widest angle between matched views")
    ratio: float = Field(0.9, gt=0, le=1, allow_inf_nan=False,
                         description="ratio test between support views")
    max_desc_dist: float = Field(0.7, gt=0, allow_inf_nan=False,
                                 description="largest RootSIFT distance of a match")
    query_ratio: float = Field(0.8, gt=0, le=1, allow_inf_nan=False,
                               description="ratio test of query matches")
    epipolar_px: float = Field(3.0, gt=0, allow_inf_nan=False,
                               description="epipolar gate of support matches, pixels")
    reproj_px: float = Field(4.0, gt=0, allow_inf_nan=False,
                             description="triangulation reprojection gate, pixels")
    ransac_px: float = Field(5.0, gt=0, allow_inf_nan=False,
                             description="PnP RANSAC reprojection threshold, pixels")
    min_inliers: int = Field(6, ge=4, description="fewest PnP inliers of an answer")
    same_point: float = Field(0.05, gt=0, allow_inf_nan=False,
                              description="3D points merged within this distance "
                                          "(normalised units)")
    mask_margin: float = Field(1.15, gt=0, allow_inf_nan=False,
                               description="support features kept within this x the sphere")
    ransac_iters: int = Field(3000, ge=1, description="PnP RANSAC iterations")
    query_features: int = Field(0, ge=0, description="SIFT features per query; 0: all")
    contrast: float = Field(0.02, gt=0, allow_inf_nan=False,
                            description="SIFT contrast threshold")
    crop_size: int = Field(320, ge=32, description="query crop about the detection, pixels")
    crop_fill: float = Field(0.6, gt=0, le=1, allow_inf_nan=False,
                             description="share of the query crop the object fills")
    detector: Literal["nearest-view", "none"] = Field(
        "nearest-view", description="2D detection first (nearest-view), or SIFT on the "
                                    "whole query (none)")
    detector_options: NearestViewOptions = Field(
        default_factory=NearestViewOptions, description="options of the nearest-view detector")
    support_crop: int = Field(
        256, ge=0, description="support features on a look-at crop of this size; 0: native "
                               "images")


@register("sift-pnp")
class SiftPnPEstimator(Estimator):
    """Sparse SIFT model triangulated from the support views, PnP on the query."""

    Options = SiftPnPOptions

    def __init__(self, support: SupportSet, options: EstimatorOptions | None = None) -> None:
        super().__init__(support, options)
        t0 = time.perf_counter()
        p = self.params
        self.sift = cv2.SIFT_create(nfeatures=p.query_features, contrastThreshold=p.contrast)
        self.corners = extent_corners(support)
        # Optional 2D detection first (OnePose runs a detector too): SIFT then runs on an
        # upsampled look-at crop around the detected object instead of the full image.
        self.detector = None
        if p.detector == "nearest-view":
            self.detector = NearestViewEstimator(
                support, EstimatorOptions(top_k=1, extra=p.detector_options))

        # Support features: on a look-at crop of the object sphere (`support_crop` px, which
        # upsamples small objects), triangulated in the crop cameras; 0 = native images.
        self.poses_n, self.Ks = [], []
        self.kps: list[np.ndarray] = []
        self.descs: list[np.ndarray] = []
        for view, pose_n in zip(support.views, support.normalised_poses(), strict=True):
            gray = _gray(view.image)
            K = np.asarray(view.K, float)
            if self.params.support_crop > 0 and float(np.linalg.norm(pose_n[:, 3])) > 1.0:
                warp = object_crop(K, pose_n, size=self.params.support_crop,
                                   fill=CROP_FILL / self.params.mask_margin)
                crop = warp.warp(gray)
                mask = crop_disk_mask(warp, gray.shape,
                                      CROP_FILL * (self.params.support_crop // 2))
                kp, desc = self.sift.detectAndCompute(crop, mask)
                kp = np.array([k.pt for k in kp], float).reshape(-1, 2)
                desc = _root_sift(desc)
                K, pose_n = warp.K, warp.pose_to_crop(pose_n)
            else:
                kp, desc = self._features_in_sphere(gray, K, pose_n)
            self.poses_n.append(pose_n)
            self.Ks.append(K)
            self.kps.append(kp)
            self.descs.append(desc)
        self._build_model()
        self.build_ms = (time.perf_counter() - t0) * 1000.0

    # -- model building -----------------------------------------------------------------------

    def _features_in_sphere(self, gray: np.ndarray, K: np.ndarray, pose_n: np.ndarray):
        """SIFT in a disk around the projected object sphere (run on that region only)."""
        h, w = gray.shape[:2]
        c = pose_n[:, 3]
        d = float(np.linalg.norm(c))
        if c[2] <= 1e-6 or d <= 1.0:
            x0, y0, x1, y1 = 0, 0, w, h
            mask = None
        else:
            uv = project_points(K, pose_n, np.zeros((1, 3)))[0]
            f = float(np.sqrt(K[0, 0] * K[1, 1]))
            r = f * self.params.mask_margin / np.sqrt(d * d - 1.0) * d / c[2]
            pad = 16  # SIFT needs some context around the disk
            x0, y0 = max(0, int(uv[0] - r) - pad), max(0, int(uv[1] - r) - pad)
            x1, y1 = min(w, int(uv[0] + r) + pad + 1), min(h, int(uv[1] + r) + pad + 1)
            if x1 - x0 < 8 or y1 - y0 < 8:
                return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
            mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
            cv2.circle(mask, (int(round(uv[0])) - x0, int(round(uv[1])) - y0), int(np.ceil(r)),
                       255, -1)
        kp, desc = self.sift.detectAndCompute(np.ascontiguousarray(gray[y0:y1, x0:x1]), mask)
        pts = np.array([k.pt for k in kp], float).reshape(-1, 2) + np.array([x0, y0], float)
        return pts, _root_sift(desc)

    def _build_model(self) -> None:
        offsets = np.cumsum([0] + [len(k) for k in self.kps])
        n_total = int(offsets[-1])
        uf = UnionFind(max(n_total, 1))
        edges: list[tuple[int, int]] = []
        Pm = [K @ P for K, P in zip(self.Ks, self.poses_n, strict=True)]
        for i, j in view_pairs(self.poses_n, self.params.neighbours,
                               self.params.max_pair_angle_deg):
            if len(self.kps[i]) == 0 or len(self.kps[j]) == 0:
                continue
            F = fundamental_matrix(self.Ks[i], self.poses_n[i], self.Ks[j], self.poses_n[j])
            epi = sampson_matrix(F, self.kps[i], self.kps[j]) < self.params.epipolar_px ** 2
            m = guided_matches(self.descs[i], self.descs[j], epi, self.params.ratio,
                                self.params.max_desc_dist)
            for a, b in m:
                ka, kb = int(offsets[i] + a), int(offsets[j] + b)
                uf.union(ka, kb)
                edges.append((ka, kb))

        view_of = np.repeat(np.arange(len(self.kps)), np.diff(offsets))
        roots = np.array([uf.find(int(k)) for k in range(n_total)], int)
        tracks: dict[int, list[int]] = {}
        for k, r in enumerate(roots):
            tracks.setdefault(int(r), []).append(k)
        tracks_list = []
        conflicted: set[int] = set()
        for root, members in tracks.items():
            if len(members) < 2:
                continue
            views = view_of[members]
            if len(set(views.tolist())) != len(members):
                # Two keypoints of one view in a track: some match is wrong.  Fall back to
                # the track's pairwise matches, each verified on its own.
                conflicted.add(root)
                continue
            tracks_list.append(np.asarray(members))
        tracks_list += [np.asarray(e) for e in edges if int(roots[e[0]]) in conflicted]

        points, obs_desc, obs_pid = [], [], []
        all_uv = np.concatenate(self.kps) if n_total else np.zeros((0, 2))
        all_desc = np.concatenate(self.descs) if n_total else np.zeros((0, 128), np.float32)
        centres = camera_centers(self.poses_n)
        by_len: dict[int, list[np.ndarray]] = {}
        for t in tracks_list:
            by_len.setdefault(len(t), []).append(t)
        for _, group in sorted(by_len.items()):
            for members in place_tracks(np.stack(group), view_of, all_uv, np.asarray(Pm),
                                        centres, self.params.reproj_px, 2, 2.0):
                pid = len(points)
                points.append(members[0])
                for k in members[1]:
                    obs_desc.append(all_desc[k])
                    obs_pid.append(pid)
        self.points = np.asarray(points, float).reshape(-1, 3)
        self.model_desc = np.asarray(obs_desc, np.float32).reshape(-1, 128)
        self.model_pid = np.asarray(obs_pid, int)
        # FLANN (randomised kd-trees) keeps query matching fast for models of many points.
        self._matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})
        if len(self.model_desc):
            self._matcher.add([self.model_desc])
            self._matcher.train()

    # -- query --------------------------------------------------------------------------------

    def _match(self, qdesc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(query index, 3D point id) pairs passing a ratio test across distinct points."""
        if len(qdesc) == 0 or len(self.model_desc) < 2:
            return np.zeros(0, int), np.zeros(0, int)
        k = min(8, len(self.model_desc))
        knn = self._matcher.knnMatch(qdesc, k=k)
        qi, pi = [], []
        for ms in knn:
            if not ms:
                continue
            first = ms[0]
            pid = self.model_pid[first.trainIdx]
            x = self.points[pid]
            # The second neighbour must be another physical point: the same point can be
            # stored several times (observations, split tracks), a few cm apart.
            second = next((m for m in ms[1:] if np.linalg.norm(
                self.points[self.model_pid[m.trainIdx]] - x) > self.params.same_point), None)
            if second is None or first.distance < self.params.query_ratio * second.distance:
                qi.append(first.queryIdx)
                pi.append(pid)
        return np.asarray(qi, int), np.asarray(pi, int)

    def estimate(self, image: np.ndarray, K: np.ndarray) -> PoseEstimate:
        K = np.asarray(K, float)
        image = np.asarray(image)
        gray = _gray(image)
        timing: dict[str, float] = {}
        warp = None
        if self.detector is not None:
            t = time.perf_counter()
            det = self.detector.estimate(image, K)
            timing["detect"] = (time.perf_counter() - t) * 1000.0
            if det.pose is not None:
                det_n = self.support.frame.normalise_pose(det.pose)
                centre = project_points(K, det_n, np.zeros((1, 3)))[0]
                diam_px = apparent_scale(K, det_n) * CROP_FILL * CROP_SIZE
                p = self.params
                warp = ray_crop(K, centre, diam_px / (p.crop_fill * p.crop_size), size=p.crop_size)

        t = time.perf_counter()
        if warp is None:
            kp, desc = self.sift.detectAndCompute(gray, None)
            K_use = K
        else:
            crop = warp.warp(gray)
            valid = cv2.erode(warp.valid(gray.shape), np.ones((5, 5), np.uint8))
            kp, desc = self.sift.detectAndCompute(crop, valid)
            K_use = warp.K
        quv = np.array([k.pt for k in kp], float).reshape(-1, 2)
        qdesc = _root_sift(desc)
        timing["features"] = (time.perf_counter() - t) * 1000.0

        t = time.perf_counter()
        qi, pi = self._match(qdesc)
        timing["match"] = (time.perf_counter() - t) * 1000.0

        t = time.perf_counter()
        pose_n, n_inl = self._pnp(self.points[pi], quv[qi], K_use)
        if pose_n is not None and warp is not None:
            pose_n = warp.pose_from_crop(pose_n)
        timing["pnp"] = (time.perf_counter() - t) * 1000.0
        timing["total"] = sum(timing.values())
        score = n_inl / (n_inl + 20.0)
        if pose_n is None:
            return PoseEstimate(None, score, timing_ms=timing)
        pose = self.support.frame.denormalise_pose(pose_n)
        box = projected_box(K, pose_n, self.corners)
        return PoseEstimate(pose, score, box, [Candidate(pose, score)], timing, [pose])

    def _pnp(self, X: np.ndarray, uv: np.ndarray, K: np.ndarray):
        pose, inl = pnp(X, uv, K, px=self.params.ransac_px, iters=self.params.ransac_iters,
                        min_inliers=self.params.min_inliers)
        return pose, len(inl)
