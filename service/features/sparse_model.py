"""A sparse 3D model of the object from its posed support views, and PnP against it.

Build (per object, normalised frame, hloc-style plain steps):

1. Each pair of support views that see the object from nearby directions is
   matched (a learned matcher, or `guided_matches`: mutual nearest neighbours
   with a ratio test among the candidates that satisfy the pair's epipolar
   geometry), and only matches consistent with that geometry, which the known
   poses give exactly, are kept.
2. Matches are chained into tracks (union-find); a track holding two keypoints
   of one view falls back to its pairwise matches.
3. `triangulate` (linear DLT on the known projection matrices) places each
   track; observations that reproject worse than `reproj_px` are dropped, and
   a point is kept with at least `min_views` observations left, inside the
   object sphere, and with rays meeting at >= 2 degrees.

Every observation's descriptor is kept with its point id (matching), and each
point's mean descriptor (verification).  Query side: `match_to_model` (nearest
model descriptor, ratio against the best descriptor of another point) and
`pnp` (RANSAC, then Levenberg-Marquardt on the inliers).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import camera_centers, fundamental_matrix, make_pose, project_points


@dataclass
class ViewFeatures:
    """Keypoints of one support view in the camera they were found in (a crop's, normalised
    object frame)."""

    K: np.ndarray
    pose: np.ndarray  # 3x4 normalised object -> this camera
    keypoints: np.ndarray  # (N, 2)
    descriptors: np.ndarray  # (N, D) unit


@dataclass
class SparseModel:
    points: np.ndarray  # (P, 3) normalised object frame
    descriptors: np.ndarray  # (M, D) every observation's descriptor
    point_of: np.ndarray  # (M,) its point
    view_of: np.ndarray  # (M,) the support view it was seen in
    point_descriptors: np.ndarray  # (P, D) unit mean of each point's observations

    def __len__(self) -> int:
        return len(self.points)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"points": self.points, "descriptors": self.descriptors,
                "point_of": self.point_of, "view_of": self.view_of,
                "point_descriptors": self.point_descriptors}

    @staticmethod
    def from_arrays(a) -> SparseModel:
        return SparseModel(np.asarray(a["points"], float), np.asarray(a["descriptors"],
                           np.float32), np.asarray(a["point_of"], int),
                           np.asarray(a["view_of"], int),
                           np.asarray(a["point_descriptors"], np.float32))


def sampson_matrix(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """(n1, n2) squared Sampson distances (pixels²) of every pair of points under F."""
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], 1)
    h2 = np.concatenate([x2, np.ones((len(x2), 1))], 1)
    Fx1 = (h1 @ F.T).astype(np.float32)  # (n1,3) epipolar lines in image 2
    Ftx2 = (h2 @ F).astype(np.float32)  # (n2,3) epipolar lines in image 1
    num = np.square(Fx1 @ h2.T.astype(np.float32))
    den = (Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2)[:, None] + (Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2)[None]
    return num / np.maximum(den, 1e-12)


def guided_matches(d1: np.ndarray, d2: np.ndarray, allowed: np.ndarray, ratio: float,
                   max_dist: float) -> np.ndarray:
    """(M, 2) mutual nearest neighbours among the `allowed` (n1, n2) pairs, with a ratio test.

    The ratio test compares the best to the second-best *allowed* candidate, which keeps
    many more correct matches than an unconstrained ratio test.
    """
    if len(d1) == 0 or len(d2) == 0:
        return np.zeros((0, 2), int)
    # Squared distances of unit descriptors; the tests compare squares (ratio²).
    dist = np.where(allowed, 2.0 - 2.0 * (d1 @ d2.T), np.float32(np.inf))
    j1 = np.argmin(dist, 1)
    rows = np.arange(len(d1))
    best = dist[rows, j1]
    if dist.shape[1] > 1:
        second = np.partition(dist, 1, axis=1)[:, 1]
    else:
        second = np.full(len(d1), np.inf, np.float32)
    i_back = np.argmin(dist, 0)
    ok = (np.isfinite(best) & (best < max_dist ** 2) & (best < ratio ** 2 * second)
          & (i_back[j1] == rows))
    return np.stack([rows[ok], j1[ok]], 1)


class UnionFind:
    def __init__(self, n: int) -> None:
        self.parent = np.arange(n)

    def find(self, a: int) -> int:
        p = self.parent
        root = a
        while p[root] != root:
            root = p[root]
        while p[a] != root:
            p[a], a = root, p[a]
        return root

    def union(self, a: int, b: int) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[max(ra, rb)] = min(ra, rb)


def triangulate(Ps: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """Batched DLT: Ps (T, n, 3, 4) projection matrices, uvs (T, n, 2) -> (T, 3) points."""
    rows = np.concatenate([uvs[..., 0:1] * Ps[..., 2, :] - Ps[..., 0, :],
                           uvs[..., 1:2] * Ps[..., 2, :] - Ps[..., 1, :]], axis=1)  # (T,2n,4)
    rows = rows / (np.linalg.norm(rows, axis=-1, keepdims=True) + 1e-12)
    _, _, vt = np.linalg.svd(rows)
    X = vt[:, -1, :]
    return X[:, :3] / np.where(np.abs(X[:, 3:4]) < 1e-12, 1e-12, X[:, 3:4])


def view_pairs(poses: list[np.ndarray], neighbours: int, max_angle_deg: float,
               min_angle_deg: float = 0.0) -> list[tuple[int, int]]:
    """Pairs of views whose viewing directions are min..max degrees apart, up to
    `neighbours` nearest per view."""
    dirs = camera_centers(poses)
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(dirs @ dirs.T, -1.0, 1.0)))
    pairs = set()
    for i in range(len(dirs)):
        order = [j for j in np.argsort(ang[i]) if j != i and ang[i, j] >= min_angle_deg]
        for j in order[:neighbours]:
            if ang[i, j] <= max_angle_deg:
                pairs.add((min(i, j), max(i, j)))
    return sorted(pairs)


PairMatcher = Callable[[ViewFeatures, ViewFeatures, np.ndarray], np.ndarray]


def mnn_pair_matcher(ratio: float, max_dist: float) -> PairMatcher:
    """Mutual nearest neighbours with a ratio test among the epipolar-consistent pairs."""

    def match(a: ViewFeatures, b: ViewFeatures, epi: np.ndarray) -> np.ndarray:
        return guided_matches(a.descriptors, b.descriptors, epi, ratio, max_dist)

    return match


def _tracks(views: list[ViewFeatures], pairs, match_pair: PairMatcher, epipolar_px):
    """Tracks (keypoint ids) from the pairs' matches, joined greedily: two tracks are joined
    only when they share no view, so a track holds at most one keypoint per view."""
    offsets = np.cumsum([0] + [len(v.keypoints) for v in views])
    n_total = int(offsets[-1])
    view_of = np.repeat(np.arange(len(views)), np.diff(offsets))
    uf = UnionFind(max(n_total, 1))
    views_in = {k: {int(view_of[k])} for k in range(n_total)}  # per root
    for i, j in pairs:
        a, b = views[i], views[j]
        if len(a.keypoints) == 0 or len(b.keypoints) == 0:
            continue
        F = fundamental_matrix(a.K, a.pose, b.K, b.pose)
        epi = sampson_matrix(F, a.keypoints, b.keypoints) < epipolar_px ** 2
        m = match_pair(a, b, epi)
        for p, q in m[epi[m[:, 0], m[:, 1]]] if len(m) else m:
            ra, rb = uf.find(int(offsets[i] + p)), uf.find(int(offsets[j] + q))
            if ra == rb or views_in[ra] & views_in[rb]:
                continue
            uf.union(ra, rb)
            root = uf.find(ra)
            views_in[root] = views_in.pop(ra if root == rb else rb) | views_in[root]
    members_of: dict[int, list[int]] = {}
    for k in range(n_total):
        members_of.setdefault(uf.find(k), []).append(k)
    return [np.asarray(m) for m in members_of.values() if len(m) >= 2], view_of


def place_tracks(group, view_of, all_uv, Pm, centres, reproj_px, min_views, min_angle_deg,
                 box=None) -> list[tuple[np.ndarray, np.ndarray]]:
    """(point, observation ids) of same-length tracks (T, n keypoint ids): each triangulated,
    observations reprojecting worse than `reproj_px` dropped (three rounds), and kept with
    `min_views` left, inside the unit sphere (and `box`), rays meeting at `min_angle_deg`."""
    out = []
    views = view_of[group]
    uvs = all_uv[group]
    X = triangulate(Pm[views], uvs)
    for t in range(len(group)):
        members, vs, uv, x = group[t], views[t], uvs[t], X[t]
        accepted = False
        for _ in range(3):
            P = Pm[vs]
            cam = np.einsum("nij,j->ni", P[:, :, :3], x) + P[:, :, 3]
            front = cam[:, 2] > 1e-6
            err = np.full(len(vs), np.inf)
            err[front] = np.linalg.norm(cam[front, :2] / cam[front, 2:3] - uv[front], axis=1)
            keep = err < reproj_px
            if keep.all():
                accepted = True
                break
            if keep.sum() < 2:
                break
            members, vs, uv = members[keep], vs[keep], uv[keep]
            x = triangulate(Pm[vs][None], uv[None])[0]
        if not accepted or len(vs) < min_views or np.linalg.norm(x) > 1.0:
            continue
        if box is not None and (np.any(x < box[0]) or np.any(x > box[1])):
            continue
        rays = centres[vs] - x
        rays = rays / np.linalg.norm(rays, axis=1, keepdims=True)
        if np.degrees(np.arccos(np.clip((rays @ rays.T).min(), -1, 1))) < min_angle_deg:
            continue
        out.append((x, members))
    return out


def build_sparse_model(views: list[ViewFeatures], pairs: list[tuple[int, int]], *,
                       match_pair: PairMatcher | None = None, epipolar_px: float = 3.0,
                       reproj_px: float = 3.0, min_views: int = 2,
                       min_angle_deg: float = 2.0,
                       box: tuple[np.ndarray, np.ndarray] | None = None) -> SparseModel:
    """The sparse model of `views` matched in `pairs` by `match_pair` (given the pair's
    epipolar-consistency mask; mutual nearest neighbours by default), only matches within
    `epipolar_px` of their epipolar lines kept; `box` (lowest, highest corner) keeps only
    points inside that axis-aligned box of the object frame."""
    dim = views[0].descriptors.shape[1] if views else 64
    tracks, view_of = _tracks(views, pairs, match_pair or mnn_pair_matcher(0.9, 1.0),
                              epipolar_px)
    all_uv = np.concatenate([v.keypoints for v in views]) if views else np.zeros((0, 2))
    all_desc = np.concatenate([v.descriptors for v in views]) if views else np.zeros((0, dim))
    Pm = np.asarray([v.K @ v.pose for v in views])
    centres = camera_centers([v.pose for v in views])
    by_len: dict[int, list[np.ndarray]] = {}
    for t in tracks:
        by_len.setdefault(len(t), []).append(t)
    points, obs, obs_pid = [], [], []
    for _, group in sorted(by_len.items()):
        for x, members in place_tracks(np.stack(group), view_of, all_uv, Pm, centres, reproj_px,
                                 min_views, min_angle_deg, box):
            obs_pid += [len(points)] * len(members)
            obs += list(members)
            points.append(x)
    obs = np.asarray(obs, int)
    pid = np.asarray(obs_pid, int)
    desc = all_desc[obs].astype(np.float32).reshape(-1, dim)
    mean = np.zeros((len(points), dim), np.float32)
    np.add.at(mean, pid, desc)
    mean /= np.linalg.norm(mean, axis=1, keepdims=True) + 1e-9
    return SparseModel(np.asarray(points, float).reshape(-1, 3), desc, pid,
                       view_of[obs] if len(obs) else np.zeros(0, int), mean)


def match_to_model(model: SparseModel, descriptors: np.ndarray, ratio: float,
                   points: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(query index, point id) pairs: each query descriptor's most similar observation, kept
    when its distance is below `ratio` times that to the best observation of another
    point.  `points` (ids) restricts the model to the points a pose can see."""
    keep = np.ones(len(model.point_of), bool) if points is None else np.isin(model.point_of,
                                                                              points)
    obs_pid = model.point_of[keep]
    n = len(descriptors)
    if n == 0 or len(np.unique(obs_pid)) < 2:
        return np.zeros(0, int), np.zeros(0, int)
    sim = model.descriptors[keep] @ descriptors.T  # (M, n)
    rows = np.arange(n)
    best = np.argmax(sim, 0)
    s1, pid = sim[best, rows], obs_pid[best]
    # the best observation of any other point
    s2 = np.where(obs_pid[:, None] == pid[None, :], -2.0, sim).max(0)
    ok = (2.0 - 2.0 * s1) < ratio ** 2 * (2.0 - 2.0 * s2)
    return rows[ok], pid[ok]


def reprojection_errors(K: np.ndarray, pose: np.ndarray, X: np.ndarray,
                        uv: np.ndarray) -> np.ndarray:
    """Pixel distances of `uv` to the projections of `X`; inf behind the camera."""
    cam = X @ pose[:, :3].T + pose[:, 3]
    err = np.full(len(X), np.inf)
    front = cam[:, 2] > 1e-6
    err[front] = np.linalg.norm(project_points(K, pose, X[front]) - uv[front], axis=1)
    return err


def _usac(px: float, iters: int) -> cv2.UsacParams:
    """OpenCV's USAC with the MAGSAC++ score, seeded (the same result on every call)."""
    p = cv2.UsacParams()
    p.threshold, p.maxIterations, p.confidence = float(px), int(iters), 0.9999
    p.score, p.randomGeneratorState, p.isParallel = cv2.SCORE_METHOD_MAGSAC, 0, False
    return p


def pnp(X: np.ndarray, uv: np.ndarray, K: np.ndarray, *, px: float, iters: int,
        min_inliers: int, usac: bool = False) -> tuple[np.ndarray | None, np.ndarray]:
    """RANSAC PnP (AP3P; with `usac`, OpenCV's USAC with MAGSAC++ scoring),
    Levenberg-Marquardt on the inliers, inliers re-collected under the refined pose and,
    when enough, refined on once more.  Returns (pose or None, inlier indices; RANSAC's
    when they were too few)."""
    if len(X) < max(min_inliers, 4):
        return None, np.zeros(0, int)
    X64, uv64 = X.astype(np.float64), uv.astype(np.float64)
    if usac:
        ok, _, rvec, tvec, inl = cv2.solvePnPRansac(X64, uv64, K, None,
                                                    params=_usac(px, iters))
    else:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            X64, uv64, K, None, iterationsCount=iters, reprojectionError=px,
            confidence=0.9999, flags=cv2.SOLVEPNP_AP3P)
    if inl is None:
        return None, np.zeros(0, int)
    inl = inl.ravel()
    if not ok or len(inl) < min_inliers:
        return None, inl
    rvec, tvec = cv2.solvePnPRefineLM(X64[inl], uv64[inl], K, None, rvec, tvec)
    again = np.flatnonzero(reprojection_errors(K, make_pose(cv2.Rodrigues(rvec)[0],
                                                            tvec.ravel()), X, uv) < px)
    if len(again) >= min_inliers:
        rvec, tvec = cv2.solvePnPRefineLM(X64[again], uv64[again], K, None, rvec, tvec)
        inl = again
    pose = make_pose(cv2.Rodrigues(rvec)[0], tvec.ravel())
    if pose[2, 3] <= 0:
        return None, inl
    return pose, inl
