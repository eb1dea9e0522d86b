"""How well a view pair's verified matches agree with a reconstruction's poses.

A pair between two views of a near-symmetric object (front and back of the cape) can
pass the two-view verification with dozens of inliers: its matches fit *an*
epipolar geometry, the one of a mirrored camera.  Once the true pairs place both
cameras, that pair's matches no longer fit the epipolar geometry between them.
`agreement` is the share of a pair's matches within `max_error_px` (Sampson distance)
of the epipolar geometry the reconstruction gives the two views.
"""

from __future__ import annotations

import cv2
import numpy as np


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def fundamental(pose1: np.ndarray, K1: np.ndarray, pose2: np.ndarray,
                K2: np.ndarray) -> np.ndarray:
    """F with x2^T F x1 = 0 for two world -> camera poses (3x4) and their intrinsics."""
    R1, t1 = pose1[:, :3], pose1[:, 3]
    R2, t2 = pose2[:, :3], pose2[:, 3]
    R = R2 @ R1.T
    E = _skew(t2 - R @ t1) @ R
    return np.linalg.inv(K2).T @ E @ np.linalg.inv(K1)


def sampson(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Sampson distances (pixels) of point pairs (N, 2) under F."""
    h1 = np.c_[x1, np.ones(len(x1))]
    h2 = np.c_[x2, np.ones(len(x2))]
    Fx1, Ftx2 = h1 @ F.T, h2 @ F
    num = np.sum(h2 * Fx1, 1) ** 2
    den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-30))


def agreement(pose1, K1, pose2, K2, x1: np.ndarray, x2: np.ndarray,
              max_error_px: float) -> float:
    """Share of the matches (x1[k], x2[k]) that fit the poses' epipolar geometry."""
    if len(x1) == 0:
        return 0.0
    F = fundamental(np.asarray(pose1, float), np.asarray(K1, float),
                    np.asarray(pose2, float), np.asarray(K2, float))
    return float(np.mean(sampson(F, np.asarray(x1, float), np.asarray(x2, float))
                         < max_error_px))


def pose_from_pair(points3d: np.ndarray, point_of: np.ndarray, matches: np.ndarray,
                   keypoints_u: np.ndarray, K_u: np.ndarray, max_error_px: float,
                   min_inliers: int) -> tuple[np.ndarray, int] | None:
    """The pose (3x4) of an unposed view u from one pair's matches (M, 2) (posed view,
    u): the posed view's keypoints with a reconstructed point (`point_of` >= 0 indexes
    `points3d`) give 2D-3D correspondences in u, solved by PnP RANSAC; with its inlier
    count, or None under `min_inliers`."""
    idx = point_of[matches[:, 0]]
    has = idx >= 0
    if has.sum() < max(min_inliers, 6):
        return None
    obj = points3d[idx[has]].astype(np.float64)
    img = keypoints_u[matches[has, 1]].astype(np.float64)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, np.asarray(K_u, float), None,
                                             iterationsCount=500,
                                             reprojectionError=max_error_px,
                                             flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < min_inliers:
        return None
    return np.c_[cv2.Rodrigues(rvec)[0], tvec.reshape(3)], len(inl)
