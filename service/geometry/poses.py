"""Rigid poses (3x4 [R|t], object -> camera), projection and similarity transforms."""

from __future__ import annotations

import numpy as np

from .rotations import project_to_so3, skew


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.concatenate(
        [np.asarray(R, float).reshape(3, 3), np.asarray(t, float).reshape(3, 1)], 1
    )


def mean_pose(poses, weights=None) -> np.ndarray:
    """The weighted mean of 3x4 poses: the rotation nearest (Frobenius) to the weighted sum
    of the rotation matrices (the chordal L2 mean) and the weighted mean translation."""
    P = np.asarray(poses, float).reshape(-1, 3, 4)
    w = np.ones(len(P)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    return make_pose(project_to_so3(np.einsum("n,nij->ij", w, P[:, :, :3])), w @ P[:, :, 3])


def to_homogeneous(pose: np.ndarray) -> np.ndarray:
    """3x4 -> 4x4."""
    out = np.eye(4)
    out[:3, :] = np.asarray(pose, float)[:3, :]
    return out


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`a ∘ b`: apply `b` first, then `a` (both 3x4)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return make_pose(a[:, :3] @ b[:, :3], a[:, :3] @ b[:, 3] + a[:, 3])


def invert(pose: np.ndarray) -> np.ndarray:
    pose = np.asarray(pose, float)
    R, t = pose[:, :3], pose[:, 3]
    return make_pose(R.T, -R.T @ t)


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,3) object points -> (N,3) camera points."""
    pose = np.asarray(pose, float)
    return np.asarray(points, float) @ pose[:, :3].T + pose[:, 3]


def project(K: np.ndarray, points_cam: np.ndarray) -> np.ndarray:
    """(N,3) camera points -> (N,2) pixels (pixel centres at integer coordinates)."""
    p = np.asarray(points_cam, float) @ np.asarray(K, float).T
    return p[:, :2] / p[:, 2:3]


def projection_jacobian(K: np.ndarray, points_cam: np.ndarray) -> np.ndarray:
    """(N, 2, 3) derivatives of `project(K, P)` by the camera points P (N, 3): for
    P = (x, y, z), [[fx / z, 0, -fx x / z²], [0, fy / z, -fy y / z²]] (no skew)."""
    P = np.asarray(points_cam, float)
    z = P[:, 2]
    J = np.zeros((len(P), 2, 3))
    J[:, 0, 0], J[:, 1, 1] = K[0, 0] / z, K[1, 1] / z
    J[:, 0, 2] = -K[0, 0] * P[:, 0] / z ** 2
    J[:, 1, 2] = -K[1, 1] * P[:, 1] / z ** 2
    return J


def project_points(K: np.ndarray, pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Project object points with pose and intrinsics."""
    return project(K, transform_points(pose, points))


def camera_center(pose: np.ndarray) -> np.ndarray:
    """Camera centre in the object frame: c = -Rᵀt."""
    pose = np.asarray(pose, float)
    return -pose[:, :3].T @ pose[:, 3]


def pixel_ray(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Unit viewing ray (camera frame) through pixel `uv`."""
    d = np.linalg.solve(np.asarray(K, float), np.array([uv[0], uv[1], 1.0]))
    return d / np.linalg.norm(d)


def similarity_to_rigid(scale: float, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, float]:
    """`x_cam = s·R·x + t` -> rigid pose in a camera frame scaled by 1/s, plus that s.

    Projection is unchanged by scaling camera coordinates, so the rigid pose
    `[R | t/s]` renders the same image as the similarity transform.
    """
    return make_pose(R, np.asarray(t, float) / scale), float(scale)


def rigid_to_similarity(pose: np.ndarray, scale: float) -> tuple[float, np.ndarray, np.ndarray]:
    """Inverse of `similarity_to_rigid`: returns (s, R, t·s)."""
    pose = np.asarray(pose, float)
    return float(scale), pose[:, :3].copy(), pose[:, 3] * scale


def fundamental_matrix(K1: np.ndarray, P1: np.ndarray, K2: np.ndarray,
                       P2: np.ndarray) -> np.ndarray:
    """F with x2ᵀ F x1 = 0 between two views given by object -> camera poses."""
    R = P2[:, :3] @ P1[:, :3].T
    t = P2[:, 3] - R @ P1[:, 3]
    return np.linalg.inv(K2).T @ skew(t) @ R @ np.linalg.inv(K1)
