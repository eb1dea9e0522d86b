"""Cascade refiner geometry (design §5): the 6-component pose residual and the volume grids.

Each stage works in a *stage camera*: the query crop camera turned (rotation
only, about its centre) to look straight at the current object centre, with
the focal that makes the unit sphere span the crop (`object_crop`).  In that
frame the current pose is `[R | (0, 0, d)]` and the residual is

    omega (3)  rotation increment, axis-angle (radians), applied in the camera frame
    delta (2)  image-plane offset of the object centre, in units of half the crop size
    sigma (1)  log2 scale change; depth becomes d / 2**sigma

`pose_update` applies a residual, `pose_residual` is its exact inverse, so a
network trained on `pose_residual` targets is decoded with `pose_update`.
"""

from __future__ import annotations

import numpy as np

from .crops import CROP_SIZE, CropWarp, object_crop
from .poses import make_pose, project_points
from .rotations import axis_angle_to_matrix, matrix_to_axis_angle


def stage_camera(K_crop: np.ndarray, pose: np.ndarray, size: int = CROP_SIZE) -> CropWarp:
    """The stage camera for `pose` (normalised object -> query crop camera)."""
    return object_crop(K_crop, pose, size=size)


def pose_update(pose_stage: np.ndarray, residual: np.ndarray, K_stage: np.ndarray) -> np.ndarray:
    """Apply a 6-vector residual to a pose given in its stage camera (returns that frame)."""
    residual = np.asarray(residual, float).reshape(6)
    pose_stage = np.asarray(pose_stage, float)
    R = axis_angle_to_matrix(residual[:3]) @ pose_stage[:, :3]
    half = K_stage[0, 2]
    uv = K_stage[:2, 2] + residual[3:5] * half
    ray = np.linalg.solve(K_stage, np.array([uv[0], uv[1], 1.0]))
    depth = float(np.linalg.norm(pose_stage[:, 3])) / 2.0 ** residual[5]
    return make_pose(R, ray / np.linalg.norm(ray) * depth)


def pose_residual(pose_stage: np.ndarray, target: np.ndarray, K_stage: np.ndarray) -> np.ndarray:
    """The residual that `pose_update` turns `pose_stage` into `target` with (same frame)."""
    pose_stage, target = np.asarray(pose_stage, float), np.asarray(target, float)
    omega = matrix_to_axis_angle(target[:, :3] @ pose_stage[:, :3].T)
    uv = (K_stage @ target[:, 3])[:2] / target[2, 3]
    delta = (uv - K_stage[:2, 2]) / K_stage[0, 2]
    sigma = np.log2(np.linalg.norm(pose_stage[:, 3]) / np.linalg.norm(target[:, 3]))
    return np.concatenate([omega, delta, [sigma]])


def cube_points(n: int) -> np.ndarray:
    """(n³, 3) cell centres of the cube [-1, 1]³, x fastest (matches a (z, y, x) volume)."""
    c = (np.arange(n) + 0.5) / n * 2.0 - 1.0
    z, y, x = np.meshgrid(c, c, c, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), z.ravel()], 1)


def volume_points(pose_stage: np.ndarray, n: int) -> np.ndarray:
    """Object-frame points of the stage cube: axes of the stage camera, centred on the object."""
    pose_stage = np.asarray(pose_stage, float)
    R, t = pose_stage[:, :3], pose_stage[:, 3]
    cam = cube_points(n) + np.array([0.0, 0.0, np.linalg.norm(t)])
    return (cam - t) @ R  # R^T (x_cam - t), row-wise


def _one_component_hypotheses(ranges, bins: int, width: int, first: int) -> np.ndarray:
    """(len(ranges)·bins, width) vectors: component `first + c` alone at each of `bins`
    centres over ±ranges[c] (component-major), the rest zero."""
    out = np.zeros((len(ranges), bins, width))
    for c, r in enumerate(ranges):
        out[c, :, first + c] = np.linspace(-r, r, bins)
    return out.reshape(-1, width)


def rotation_hypotheses(range_rot: float, bins: int) -> np.ndarray:
    """(3·bins, 3) axis-angle residuals: each rotation component alone at each bin centre
    (component-major), the candidates a stage's rotation bins choose between."""
    return _one_component_hypotheses((range_rot,) * 3, bins, 3, 0)


def translation_hypotheses(range_offset: float, range_scale: float, bins: int) -> np.ndarray:
    """(3·bins, 6) residuals: the image-plane offset x, offset y and log2 scale alone at each
    bin centre (component-major), the candidates a stage's translation bins choose between."""
    return _one_component_hypotheses((range_offset, range_offset, range_scale), bins, 6, 3)


def hypothesis_points(pose_stage: np.ndarray, n: int, omegas: np.ndarray) -> np.ndarray:
    """(H, n³, 3) object-frame points of the stage cube under each rotation hypothesis.

    Hypothesis h turns the current pose by `omegas[h]` in the stage camera (as `pose_update`
    applies a rotation residual); the cube stays camera-aligned, so its query-crop grid is
    the same for every hypothesis and only the support grids move.
    """
    pose_stage = np.asarray(pose_stage, float)
    R, t = pose_stage[:, :3], pose_stage[:, 3]
    return np.stack([volume_points(make_pose(axis_angle_to_matrix(w) @ R, t), n)
                     for w in np.asarray(omegas, float)])


def sampling_grid(points: np.ndarray, K: np.ndarray, pose: np.ndarray, size: int) -> np.ndarray:
    """grid_sample coordinates (align_corners=False) of object points in a `size`² view.

    Points behind the camera get coordinates far outside [-1, 1] (zero padding).
    """
    cam_z = points @ np.asarray(pose, float)[2, :3] + pose[2, 3]
    uv = project_points(K, pose, points)
    grid = (2.0 * uv + 1.0) / size - 1.0
    grid[cam_z <= 1e-6] = -4.0
    return grid.astype(np.float32)
