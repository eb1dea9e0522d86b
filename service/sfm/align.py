"""Similarity alignment of camera centres (Umeyama) and pose errors after it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import camera_center, make_pose, rotation_angle


@dataclass(frozen=True)
class Similarity:
    """x_dst = scale * R @ x_src + t."""

    scale: float
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points, float) @ self.R.T + self.t

    def apply_to_pose(self, pose: np.ndarray) -> np.ndarray:
        """The object -> camera pose of the source frame as a pose of the destination frame,
        in the destination's units."""
        Rp, tp = np.asarray(pose, float)[:, :3], np.asarray(pose, float)[:, 3]
        R = Rp @ self.R.T
        return make_pose(R, self.scale * tp - R @ self.t)


def umeyama(src: np.ndarray, dst: np.ndarray) -> Similarity:
    """The least-squares similarity mapping `src` (N, 3) onto `dst` (N, 3), N >= 3 points
    not all on one line (Umeyama 1991)."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"need two (N>=3, 3) point sets, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = float((xs ** 2).sum()) / len(src)
    if var_s < 1e-20:
        raise ValueError("the source points coincide")
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    scale = float(np.trace(np.diag(D) @ S)) / var_s
    return Similarity(scale, R, mu_d - scale * R @ mu_s)


@dataclass(frozen=True)
class PoseErrors:
    rotation_deg: np.ndarray  # (N,) geodesic angle between aligned and given rotations
    centre: np.ndarray  # (N,) distance between aligned and given camera centres (given units)
    similarity: Similarity


def aligned_pose_errors(estimated: list[np.ndarray], given: list[np.ndarray]) -> PoseErrors:
    """Errors of `estimated` poses (one SfM frame) against `given` ones of the same views
    after the similarity that best maps the estimated camera centres onto the given."""
    src = np.stack([camera_center(p) for p in estimated])
    dst = np.stack([camera_center(p) for p in given])
    sim = umeyama(src, dst)
    aligned = [sim.apply_to_pose(p) for p in estimated]
    rot = np.degrees([rotation_angle(a[:, :3], g[:, :3]) for a, g in zip(aligned, given,
                                                                         strict=True)])
    centre = np.linalg.norm(np.stack([camera_center(a) for a in aligned]) - dst, axis=1)
    return PoseErrors(np.asarray(rot), centre, sim)


def ring_radius(poses: list[np.ndarray]) -> float:
    """Mean distance of the cameras' centres from their centroid."""
    c = np.stack([camera_center(p) for p in poses])
    return float(np.linalg.norm(c - c.mean(0), axis=1).mean())
