"""Matches of chosen view pairs and their two-view verification (COLMAP, calibrated).

Each pair is matched (LighterGlue, or mutual nearest neighbours), then COLMAP's
calibrated two-view geometry (essential matrix RANSAC) keeps the inliers.  With
LighterGlue, a pair also needs `min_confident` inliers whose assignment probability
reaches `confident_score`: pairs of views from opposite sides of a near-symmetric
object pass the RANSAC with as many inliers as true neighbours do, but the matcher
is rarely sure of them (on the cape: median 3 such inliers against 46 on true pairs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap

from .features import ViewKeypoints
from .lighterglue import LighterGlue
from .matching import mutual_nearest


@dataclass(frozen=True)
class VerifyOptions:
    matcher: str  # "lighterglue" or "mnn"
    min_score: float  # LighterGlue: assignment probability of a match
    confident_score: float  # LighterGlue: probability of a confident match
    min_confident: int  # LighterGlue: confident inliers a pair needs
    min_similarity: float  # MNN: cosine floor
    ratio: float  # MNN: Lowe's ratio (1: off)
    max_error_px: float  # RANSAC threshold
    ransac_trials: int
    min_inliers: int
    seed: int


@dataclass
class VerifiedPair:
    i: int
    j: int
    matches: np.ndarray  # (M, 2) uint32, every match of the pair
    geometry: pycolmap.TwoViewGeometry  # its inlier_matches are the verified ones
    confident: int  # inliers at confident_score or above (-1 for MNN)

    @property
    def inliers(self) -> np.ndarray:
        return np.asarray(self.geometry.inlier_matches, np.int64).reshape(-1, 2)


def _geometry_options(o: VerifyOptions) -> pycolmap.TwoViewGeometryOptions:
    g = pycolmap.TwoViewGeometryOptions()
    g.min_num_inliers = o.min_inliers
    g.ransac.max_error = o.max_error_px
    g.ransac.max_num_trials = o.ransac_trials
    g.ransac.random_seed = o.seed
    return g


def match_pair(feats: list[ViewKeypoints], sizes: list[tuple[int, int]], i: int, j: int,
               o: VerifyOptions, glue: LighterGlue | None) -> tuple[np.ndarray, np.ndarray | None]:
    """(M, 2) matches of views i and j and, with LighterGlue, their probabilities."""
    a, b = feats[i], feats[j]
    if o.matcher == "lighterglue":
        return glue.match(a.keypoints, a.descriptors, sizes[i], b.keypoints, b.descriptors,
                          sizes[j], o.min_score)
    return mutual_nearest(a.descriptors, b.descriptors, o.min_similarity, o.ratio), None


def verify_pairs(feats: list[ViewKeypoints], sizes: list[tuple[int, int]],
                 cameras: list[pycolmap.Camera], pairs: list[tuple[int, int]],
                 o: VerifyOptions, done=None) -> list[VerifiedPair]:
    """The `pairs` (i < j) that pass; `sizes` are the views' (width, height), `cameras`
    COLMAP's (pixel centres at half-integers, as the keypoints are shifted here).
    `done(k)`, when given, is called after the k-th pair."""
    if o.matcher not in ("lighterglue", "mnn"):
        raise ValueError(f"unknown matcher {o.matcher!r}")
    glue = LighterGlue() if o.matcher == "lighterglue" else None
    geo = _geometry_options(o)
    out = []
    for k, (i, j) in enumerate(pairs):
        if done is not None and k:
            done(k)
        m, score = match_pair(feats, sizes, i, j, o, glue)
        if len(m) < o.min_inliers:
            continue
        tvg = pycolmap.estimate_calibrated_two_view_geometry(
            cameras[i], feats[i].keypoints + 0.5, cameras[j], feats[j].keypoints + 0.5, m, geo)
        inl = np.asarray(tvg.inlier_matches, np.int64).reshape(-1, 2)
        if len(inl) < o.min_inliers:
            continue
        confident = -1
        if score is not None:
            prob = np.zeros(len(feats[i].keypoints), np.float32)
            prob[m[:, 0]] = score
            confident = int(np.sum(prob[inl[:, 0]] >= o.confident_score))
            if confident < o.min_confident:
                continue
        out.append(VerifiedPair(i, j, m, tvg, confident))
    return out
